"""The paper's MuJoCo tasks through the package, as `experiments/hopper.toml` and
`experiments/walker2d.toml` run them, at a test's size: gymnasium's Hopper-v5
and Walker2d-v5 train a remote TS2C run guarded by the shipped SAC teacher
(`teachers/*-sac.safetensors`, hosted by the server), with the package's
command line as the client. The teacher's own test episodes (its checkpoint
driving the client's MuJoCo env) must score as `teachers/README.md` says it
does, which they can only do if observations and actions cross the wire in the
env's order and scale."""

from __future__ import annotations

import json

import pytest

from conftest import Server, train_with_the_cli

pytest.importorskip("mujoco", reason="the MuJoCo tests need gymnasium[mujoco] (the package's test extra)")

# Each env with its shipped teacher and the sizes `experiments/walker2d.toml`
# sets over the Hopper config.
TASKS = {
    "Hopper-v5": {"teacher": "teachers/hopper-sac.safetensors", "remote.obs_dim": 11, "remote.act_dim": 3},
    "Walker2d-v5": {"teacher": "teachers/walker2d-sac.safetensors", "remote.obs_dim": 17, "remote.act_dim": 6},
}
SMALL = {
    "total_steps": 1500,
    "warmup_steps": 500,
    "learning_starts": 300,
    "eval_every": 1000,
    "eval_episodes": 1,
    "final_eval_episodes": 2,
    "checkpoint_every": 0,
}


@pytest.mark.parametrize("env_id", sorted(TASKS))
def test_a_mujoco_task_trains_a_remote_ts2c_run_with_its_shipped_teacher(tmp_path, env_id):
    name = "py-" + env_id.split("-")[0].lower()
    server = Server(tmp_path, name, {**SMALL, **TASKS[env_id]}, config="deploy/configs/remote-hopper-ts2c.toml")
    try:
        done = train_with_the_cli(env_id, server.url, server.run_id, limit=600)
        assert server.wait(120) == 0, server.output()
    finally:
        server.stop()
    report = json.loads((server.run_dir / "report.json").read_text())
    # Whole episodes (1000 steps at the most), each stored once.
    assert 1500 <= report["env_steps"] < 1500 + 1000, report["env_steps"]
    assert report["decisions"]["warmup"] >= 500, report["decisions"]
    assert report["updates"] > 0 and report["policy_version"] > 0, report
    # An evaluation at 1000 steps and the final one, from the client's episodes.
    assert len(done["evaluations"]) == 2, done
    # The shipped teachers score 1364.2 (Hopper) and 1799.9 (Walker2d) over 20
    # held-out episodes; over 30 more (seeds 0-29) their lowest episodes scored
    # 899 and 303. A teacher fed its observations in the wrong order or its
    # actions at the wrong scale falls within a few dozen steps, as the
    # untrained student here does.
    assert report["teacher"]["reward"] > 250, report["teacher"]
    assert report["student"]["reward"] < report["teacher"]["reward"], report
    assert (server.run_dir / "report.md").exists()
    assert (server.run_dir / "metrics.csv").exists()
