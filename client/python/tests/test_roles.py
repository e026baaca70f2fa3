"""A remote task run as role processes, as `docker compose` or hosts of their own
run it: `ts2c learner` and `ts2c arbiter --grpc` joined over zenoh on loopback,
no sim worker, and gymnasium's Pendulum-v1 stepped by the package's command
line against the arbiter's `Env.Run`. The roles wait for the remote env, the
learner records the client's evaluations, and both processes end by themselves
when the budget is spent."""

from __future__ import annotations

import csv
import json
import subprocess
from pathlib import Path

from conftest import ROOT, free_port, kill_running, train_with_the_cli, ts2c_binary

CONFIG = "deploy/configs/remote-pendulum-ts2c.toml"
SMALL = {
    "total_steps": 2000,
    "warmup_steps": 400,
    "learning_starts": 300,
    "eval_every": 1000,
    "eval_episodes": 1,
    "final_eval_episodes": 2,
    "checkpoint_every": 0,
    "sac.hidden": "[32]",
    "sac.batch_size": 32,
    "ensemble.members": 2,
    "ensemble.hidden": "[32]",
    "ensemble.batch_size": 32,
}


def role(tmp: Path, name: str, which: str, *extra: str) -> tuple[subprocess.Popen, Path]:
    """`ts2c ROLE` of run ``name`` (its runs under ``tmp``), its output in a log file."""
    settings = {"name": name, "runs_dir": str(tmp), **SMALL}
    args = [ts2c_binary(), which, "--config", str(ROOT / CONFIG)]
    for key, value in settings.items():
        args += ["--set", f"{key}={value}"]
    log = tmp / f"{which}.log"
    with open(log, "w") as out:
        proc = subprocess.Popen([*args, *extra], stdout=out, stderr=subprocess.STDOUT, cwd=ROOT)
    return proc, log


def test_a_remote_task_runs_as_learner_and_arbiter_processes_to_its_end(tmp_path):
    name = "py-roles"
    learner_zenoh, arbiter_zenoh = (f"tcp/127.0.0.1:{free_port()}" for _ in range(2))
    grpc = f"127.0.0.1:{free_port()}"
    learner, learner_log = role(tmp_path, name, "learner", "--listen", learner_zenoh)
    arbiter, arbiter_log = role(
        tmp_path, name, "arbiter", "--listen", arbiter_zenoh, "--connect", learner_zenoh, "--grpc", grpc
    )
    try:
        # The client retries until the arbiter serves and the first policy is out.
        done = train_with_the_cli("Pendulum-v1", grpc, name, context=arbiter_log.read_text)
        assert learner.wait(120) == 0, learner_log.read_text()
        assert arbiter.wait(120) == 0, arbiter_log.read_text()
    finally:
        kill_running([learner, arbiter])
    run_dir = tmp_path / name
    report = json.loads((run_dir / "report.json").read_text())
    # Whole episodes of 200 steps, each stored once.
    assert 2000 <= report["env_steps"] < 2000 + 200, report["env_steps"]
    assert report["decisions"]["warmup"] >= 400, report["decisions"]
    assert report["updates"] > 0 and report["policy_version"] > 0, report
    # The evaluation at 1000 steps and the final one, from the client's test episodes.
    with open(run_dir / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    assert [int(r["step"]) // 1000 for r in rows][:1] == [1], rows
    assert len(done["evaluations"]) == len(rows) >= 2, (done, rows)
    assert report["teacher"]["reward"] < 0 and report["student"]["reward"] < 0, report
    assert (run_dir / "report.md").exists()
    # Each role checkpointed its own part on the way out.
    assert (run_dir / "checkpoints" / "learner").is_dir()
    assert (run_dir / "checkpoints" / "arbiter").is_dir()
