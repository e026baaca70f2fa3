"""The committed stubs (src/ts2c/v1) are what grpcio-tools makes of proto/."""

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[3]
STUBS = ROOT / "client/python/src/ts2c/v1"


def test_stubs_match_the_schema(tmp_path):
    protoc = pytest.importorskip("grpc_tools.protoc")
    args = [
        "protoc",
        f"-I{ROOT / 'proto'}",
        f"--python_out={tmp_path}",
        f"--pyi_out={tmp_path}",
        f"--grpc_python_out={tmp_path}",
        str(ROOT / "proto/ts2c/v1/ts2c.proto"),
    ]
    assert protoc.main(args) == 0
    for name in ("ts2c_pb2.py", "ts2c_pb2.pyi", "ts2c_pb2_grpc.py"):
        fresh = (tmp_path / "ts2c/v1" / name).read_text()
        assert (STUBS / name).read_text() == fresh, (
            f"{name} is stale: regenerate with "
            "python -m grpc_tools.protoc -I proto --python_out=client/python/src "
            "--pyi_out=client/python/src --grpc_python_out=client/python/src proto/ts2c/v1/ts2c.proto"
        )
