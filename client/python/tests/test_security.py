"""A server with ``[security]``: the bearer token is required on every call
(Session, teacher, local policy), and TLS with a CA made here by openssl."""

from __future__ import annotations

import shutil
import subprocess
import time

import numpy as np
import pytest

import ts2c

from conftest import Server

TOKEN = "correct horse battery staple"


def test_the_token_is_required_and_the_right_one_is_served(tmp_path):
    server = Server(
        tmp_path,
        "py-token",
        settings={"security.token_env": "TS2C_TEST_TOKEN"},
        env={"TS2C_TEST_TOKEN": TOKEN},
    )
    try:
        with pytest.raises(ts2c.Unauthenticated) as refused:
            ts2c.Session(server.url, server.run_id, "no-token").close()
        assert "bearer token" in refused.value.message
        with pytest.raises(ts2c.Unauthenticated) as refused:
            ts2c.Session(server.url, server.run_id, "wrong", credentials=ts2c.Credentials(token="Tr0ub4dor")).close()
        assert refused.value.message == "wrong bearer token"

        good = ts2c.Credentials(token=TOKEN)
        assert TOKEN not in repr(good)
        teacher = ts2c.serve_teacher(lambda obs: np.full((len(obs), 1), 0.75), server.url, "tokened", good)
        try:
            with ts2c.Session(server.url, server.run_id, "tokened", credentials=good) as s:
                deadline = time.monotonic() + 20
                action = s.reset([1.0, 0.0, 0.0])
                while action.teacher_action[0] != 0.75:
                    assert time.monotonic() < deadline, f"the teacher with the token never answered: {action}"
                    action = s.reset([1.0, 0.0, 0.0])
            policy = ts2c.LocalPolicy(server.url, server.run_id, credentials=good)
            assert policy.act(np.zeros((1, 3), dtype=np.float32)).shape == (1, 1)
        finally:
            teacher.stop()
    finally:
        server.stop()


def _openssl(*args: str, cwd) -> None:
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True)


@pytest.mark.skipif(shutil.which("openssl") is None, reason="no openssl to make certificates with")
def test_tls_with_the_servers_ca_is_served_and_without_it_refused(tmp_path):
    d = tmp_path
    _openssl("req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes",
             "-keyout", "ca.key", "-out", "ca.pem", "-days", "2", "-subj", "/CN=ts2c test CA", cwd=d)
    _openssl("req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes",
             "-keyout", "other.key", "-out", "other.pem", "-days", "2", "-subj", "/CN=another CA", cwd=d)
    (d / "ext.cnf").write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\n")
    _openssl("req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes",
             "-keyout", "server.key", "-out", "server.csr", "-subj", "/CN=localhost", cwd=d)
    _openssl("x509", "-req", "-in", "server.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial",
             "-out", "server.pem", "-days", "2", "-extfile", "ext.cnf", cwd=d)
    server = Server(
        tmp_path,
        "py-tls",
        settings={"security.tls_cert": str(d / "server.pem"), "security.tls_key": str(d / "server.key")},
    )
    try:
        url = f"localhost:{server.port}"
        with pytest.raises(ts2c.Unavailable):
            # Plain text to a TLS port: no answer within the timeout.
            ts2c.Session(url, server.run_id, "plain", connect_timeout=3).close()
        stranger = ts2c.Credentials(root_certificates=(d / "other.pem").read_bytes())
        with pytest.raises(ts2c.Unavailable):
            # A server certificate this client's CA did not sign.
            ts2c.Session(url, server.run_id, "stranger", connect_timeout=3, credentials=stranger).close()
        tls = ts2c.Credentials(root_certificates=(d / "ca.pem").read_bytes())
        with ts2c.Session(url, server.run_id, "tls", credentials=tls) as s:
            assert s.reset([1.0, 0.0, 0.0]).action.shape == (1,)
    finally:
        server.stop()
