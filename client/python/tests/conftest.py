"""A real ts2c server for the tests: `ts2c train` (the embedded run) on a
Pendulum config with small nets, gRPC on a free loopback port, in a temporary
run directory; stopped with SIGTERM after the test."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import grpc
import pytest

from ts2c.v1 import ts2c_pb2 as pb
from ts2c.v1 import ts2c_pb2_grpc as pb_grpc

ROOT = Path(__file__).resolve().parents[3]


def ts2c_binary() -> str:
    """`TS2C_BIN`, or the workspace's debug or release build."""
    if "TS2C_BIN" in os.environ:
        return os.environ["TS2C_BIN"]
    for profile in ("debug", "release"):
        path = ROOT / "target" / profile / "ts2c"
        if path.exists():
            return str(path)
    pytest.skip("no ts2c binary: build it (cargo build -p ts2c) or set TS2C_BIN")


def kill_running(procs: list[subprocess.Popen]) -> None:
    """Kills and reaps the processes of ``procs`` that are still running (a
    test's clients, on its way out)."""
    for p in procs:
        if p.poll() is None:
            p.kill()
            p.wait()


def train_with_the_cli(
    env_id: str, url: str, run_id: str, limit: float = 300.0, context: Callable[[], str] = str
) -> dict:
    """Trains ``env_id`` on the remote run ``run_id`` with the package's command
    line (`python -m ts2c train ENV --url --run`) to its end; the summary it
    prints last, which must say the run finished. ``context`` (a server's log,
    say, read when it is called) is shown when the client fails or overruns."""
    try:
        client = subprocess.run(
            [sys.executable, "-m", "ts2c", "train", env_id, "--url", url, "--run", run_id],
            capture_output=True,
            text=True,
            timeout=limit,
        )
    except subprocess.TimeoutExpired as e:
        err = e.stderr.decode(errors="replace") if isinstance(e.stderr, bytes) else e.stderr or ""
        raise AssertionError(f"the client ran past {limit} s:\n{err}\n{context()}") from e
    assert client.returncode == 0, client.stderr + context()
    done = json.loads(client.stdout.strip().splitlines()[-1])
    assert done["finished"], done
    return done


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    """A running `ts2c train` and how to reach it."""

    def __init__(
        self,
        tmp: Path,
        name: str,
        settings: dict | None = None,
        binary: str | None = None,
        config: str = "deploy/configs/pendulum-ts2c.toml",
        env: dict | None = None,
    ):
        self.run_id = name
        self.port = free_port()
        self.url = f"127.0.0.1:{self.port}"
        self.run_dir = tmp / name
        self.log = open(tmp / f"{name}.log", "w+")
        settings = {
            "name": name,
            "runs_dir": str(tmp),
            "total_steps": 1_000_000,
            "warmup_steps": 200,
            "learning_starts": 100,
            "eval_every": 1_000_000,
            "grpc": self.url,
            "sac.hidden": "[32]",
            "sac.batch_size": 32,
            "ensemble.members": 2,
            "ensemble.hidden": "[32]",
            "ensemble.batch_size": 32,
            **(settings or {}),
        }
        args = [binary or ts2c_binary(), "train", "--config", str(ROOT / config)]
        for key, value in settings.items():
            args += ["--set", f"{key}={value}"]
        self._args, self._env, self._tls = args, {**os.environ, **(env or {})}, "security.tls_cert" in settings
        self.proc = subprocess.Popen(args, stdout=self.log, stderr=subprocess.STDOUT, cwd=ROOT, env=self._env)
        self._wait_ready(tls=self._tls)

    def restart(self) -> None:
        """Stops the run (SIGTERM: its learner checkpoints) and starts it again
        with ``--resume`` on the same port, as an operator restarting a server."""
        self._terminate()
        self.proc = subprocess.Popen(
            [*self._args, "--resume"], stdout=self.log, stderr=subprocess.STDOUT, cwd=ROOT, env=self._env
        )
        self._wait_ready(tls=self._tls)

    def _wait_ready(self, limit: float = 120.0, tls: bool = False) -> None:
        deadline = time.monotonic() + limit
        if tls:
            # A plain-text probe cannot talk to a TLS port: wait for it to accept.
            while time.monotonic() < deadline:
                if self.proc.poll() is not None:
                    raise RuntimeError(f"ts2c train exited with {self.proc.returncode}:\n{self.output()}")
                try:
                    socket.create_connection(("127.0.0.1", self.port), timeout=1.0).close()
                    return
                except OSError:
                    time.sleep(0.2)
            raise RuntimeError(f"ts2c train did not listen within {limit} s:\n{self.output()}")
        channel = grpc.insecure_channel(self.url)
        stub = pb_grpc.LearnerStub(channel)
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"ts2c train exited with {self.proc.returncode}:\n{self.output()}")
            try:
                stub.Stats(pb.StatsRequest(run_id=self.run_id), timeout=1.0)
                channel.close()
                return
            except grpc.RpcError as e:
                # A server with a token or TLS answers, if only to refuse: it is up.
                if e.code() == grpc.StatusCode.UNAUTHENTICATED:
                    channel.close()
                    return
                time.sleep(0.2)
        channel.close()
        raise RuntimeError(f"ts2c train did not serve gRPC within {limit} s:\n{self.output()}")

    def stats(self) -> pb.LearnerStats:
        with grpc.insecure_channel(self.url) as channel:
            return pb_grpc.LearnerStub(channel).Stats(pb.StatsRequest(run_id=self.run_id), timeout=10.0)

    def stored(self, worker_id: str) -> int:
        return self.stats().stored_by_worker.get(worker_id, 0)

    def wait_stored(self, worker_id: str, n: int, limit: float = 30.0) -> int:
        """Transitions stored from `worker_id`, once `n` are or after `limit` s."""
        deadline = time.monotonic() + limit
        while (got := self.stored(worker_id)) < n and time.monotonic() < deadline:
            time.sleep(0.1)
        return got

    def output(self) -> str:
        self.log.flush()
        self.log.seek(0)
        return self.log.read()

    def wait(self, limit: float) -> int:
        """Waits for the run to end by itself; its exit status."""
        try:
            return self.proc.wait(timeout=limit)
        except subprocess.TimeoutExpired:
            raise RuntimeError(f"ts2c train still running after {limit} s:\n{self.output()}") from None

    def stop(self) -> None:
        self._terminate()
        self.log.close()

    def _terminate(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    s = Server(tmp_path_factory.mktemp("runs"), "py-pendulum")
    yield s
    s.stop()


@pytest.fixture
def python() -> str:
    return sys.executable
