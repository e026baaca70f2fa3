"""A remote task (`task = "remote"`, no envs on the server) trained from
gymnasium's Pendulum-v1 through `ts2c.train`: the server asks its client for
each evaluation, and the run directory is as complete as a native run's. A
client killed mid-episode and started again loses and duplicates nothing."""

from __future__ import annotations

import contextlib
import csv
import json
import signal
import subprocess
import sys
import time
from collections.abc import Iterator

import gymnasium as gym
import ts2c
from conftest import Server, kill_running, train_with_the_cli

CONFIG = "deploy/configs/remote-pendulum-ts2c.toml"
SMALL = {
    "total_steps": 3000,
    "warmup_steps": 500,
    "learning_starts": 300,
    "eval_every": 1000,
    "eval_episodes": 2,
    "final_eval_episodes": 3,
    "checkpoint_every": 0,
}


# The figures every run directory has (test reward, training cost, takeover rate).
FIGURES = ["test_reward", "train_cost", "takeover_rate"]


def run_python(*args: str) -> subprocess.CompletedProcess:
    """This Python run with ``args`` to its end (five minutes at most), its output kept."""
    return subprocess.run([sys.executable, *args], capture_output=True, text=True, timeout=300)


def rows(run_dir) -> list[dict]:
    with open(run_dir / "metrics.csv") as f:
        return list(csv.DictReader(f))


def test_a_gymnasium_pendulum_trains_a_remote_run_and_runs_its_evaluations(tmp_path):
    server = Server(tmp_path, "py-remote", SMALL, config=CONFIG)
    try:
        # The package's command line: `python -m ts2c train ENV --url --run`.
        done = train_with_the_cli("Pendulum-v1", server.url, server.run_id)
        assert server.wait(120) == 0, server.output()
    finally:
        server.stop()
    report = json.loads((server.run_dir / "report.json").read_text())
    # Whole episodes of 200 steps, stored once each (plus the few the client
    # sent before it saw the final evaluation).
    assert 3000 <= report["env_steps"] < 3000 + 200, report["env_steps"]
    assert report["episodes"] >= 15
    assert report["updates"] > 0 and report["policy_version"] > 0
    # Evaluations every 1000 steps and at the end, from the client's test episodes.
    got = rows(server.run_dir)
    assert [int(r["step"]) // 1000 for r in got][:2] == [1, 2], got
    assert len(done["evaluations"]) == len(got), (done, got)
    assert all(float(r["test_reward"]) < 0 for r in got), got
    # The teacher's score comes from the client's teacher session (hosted policy).
    assert report["teacher"]["reward"] < 0 and report["student"]["reward"] < 0
    assert report["decisions"]["warmup"] >= 500, report["decisions"]
    # The run directory is a native run's: its resolved config, the report, and
    # the figures of its evaluations.
    for name in ["config.toml", "report.md"] + [f"{m}.{ext}" for m in FIGURES for ext in ("png", "svg")]:
        assert (server.run_dir / name).stat().st_size > 0, name
    assert 'task = "remote"' in (server.run_dir / "config.toml").read_text()
    assert (server.run_dir / "checkpoints" / "policy.safetensors").exists()
    # One policy per evaluation, for choosing a teacher saved early.
    snapshots = sorted((server.run_dir / "checkpoints").glob("policy-*.safetensors"))
    assert len(snapshots) == len(got), snapshots


CLIENT = """
import json, sys
import gymnasium as gym
import ts2c
url, run_id, limit = sys.argv[1], sys.argv[2], sys.argv[3]
with ts2c.Session(url, run_id, "killed") as s:
    opened_at = s.last_tick
    done = ts2c.run(gym.make("Pendulum-v1"), s, None if limit == "none" else int(limit), seed=1)
    print(json.dumps({"opened_at": opened_at, "last_tick": s.last_tick, "worker_id": s.worker_id}), flush=True)
"""


def test_a_client_killed_mid_episode_and_started_again_loses_and_duplicates_nothing(tmp_path):
    server = Server(tmp_path, "py-remote-kill", SMALL, config=CONFIG)
    try:
        first = subprocess.Popen([sys.executable, "-c", CLIENT, server.url, server.run_id, "none"])
        deadline = time.monotonic() + 120
        # Mid-episode: Pendulum's episodes are 200 steps.
        while server.stats().env_steps < 730 and time.monotonic() < deadline:
            time.sleep(0.05)
        first.send_signal(signal.SIGKILL)
        first.wait()
        again = run_python("-c", CLIENT, server.url, server.run_id, "none")
        assert again.returncode == 0, again.stderr
        seen = json.loads(again.stdout.strip().splitlines()[-1])
        assert server.wait(120) == 0, server.output()
    finally:
        server.stop()
    report = json.loads((server.run_dir / "report.json").read_text())
    # Every tick but the two resets (the first client's and the second's)
    # carried one step; the server applied ticks 1..last_tick, the learner
    # stored each of their steps once.
    assert seen["opened_at"] > 700, seen
    assert report["env_steps"] == seen["last_tick"] - 2, (report["env_steps"], seen)


EVAL_CRASH_CLIENT = """
import json, os, sys
import gymnasium as gym
import ts2c
# crash: die in the episode of seed 1_000_001; crash-first: in the first test episode.
url, run_id, crash = sys.argv[1], sys.argv[2], sys.argv[3]
name = sys.argv[4] if len(sys.argv) > 4 else "evalcrash"

class SeedReward(gym.Wrapper):
    # Every step's reward is the episode's seed less 1_000_000, whatever the
    # action: a test episode's return names its seed.
    def reset(self, *, seed=None, options=None):
        self.offset = 0.0 if seed is None else float(seed - 1_000_000)
        self.steps = 0
        if (crash == "crash" and seed == 1_000_001) or (crash == "crash-first" and seed is not None):
            self.dies = True
        return self.env.reset(seed=seed, options=options)

    def step(self, action):
        self.steps += 1
        if getattr(self, "dies", False) and self.steps == 5:
            os._exit(3)  # five steps into the episode it dies in
        obs, _, terminated, truncated, info = self.env.step(action)
        return obs, self.offset, terminated, truncated, info

eval_env = SeedReward(gym.make("Pendulum-v1", max_episode_steps=20))
done = ts2c.train(gym.make("Pendulum-v1"), url, run_id, name=name, eval_env=eval_env)
print(json.dumps({"evaluations": done.evaluations, "finished": done.finished}), flush=True)
"""


@contextlib.contextmanager
def eval_clients(server: Server, *modes_names: tuple[str, str]) -> Iterator[list[subprocess.Popen]]:
    """EVAL_CRASH_CLIENT processes training ``server``'s run side by side, one
    per ``(crash mode, session name)``; on the way out, those still running
    are killed and the server is stopped."""
    clients: list[subprocess.Popen] = []
    try:
        for mode, name in modes_names:
            clients.append(
                subprocess.Popen(
                    [sys.executable, "-c", EVAL_CRASH_CLIENT, server.url, server.run_id, mode, name],
                    stdout=subprocess.PIPE,
                    stderr=subprocess.PIPE,
                    text=True,
                )
            )
        yield clients
    finally:
        kill_running(clients)
        server.stop()


def assert_each_seed_counted_once(server: Server) -> None:
    """Episode k of EVAL_CRASH_CLIENT returns 20 k (20 steps of reward k): rows
    of 2 then 3 episodes from seeds 0..n-1 once each read 10.0 and 20.0, and
    the teacher's 3 episodes 20.0."""
    got = rows(server.run_dir)
    assert [round(float(r["test_reward"]), 6) for r in got] == [10.0, 20.0], got
    report = json.loads((server.run_dir / "report.json").read_text())
    assert report["teacher"]["reward"] == 20.0, report["teacher"]


def test_a_client_restarted_in_the_middle_of_an_evaluation_runs_only_its_rest(tmp_path):
    # Two test episodes an evaluation, three at the end (and three of the teacher).
    server = Server(tmp_path, "py-remote-evalcrash", {**SMALL, "total_steps": 1500}, config=CONFIG)
    try:
        first = run_python("-c", EVAL_CRASH_CLIENT, server.url, server.run_id, "crash")
        assert first.returncode == 3, (first.returncode, first.stderr)
        again = run_python("-c", EVAL_CRASH_CLIENT, server.url, server.run_id, "no")
        assert again.returncode == 0, again.stderr
        assert json.loads(again.stdout.strip().splitlines()[-1])["finished"]
        assert server.wait(120) == 0, server.output()
    finally:
        server.stop()
    # The evaluation the first client died in counts seeds 0 (that client's)
    # and 1 (the second's), not seed 0 twice.
    assert_each_seed_counted_once(server)


def test_clients_evaluating_side_by_side_run_each_seed_once(tmp_path):
    # Two clients train one run and run each of its evaluations together: the
    # server gives them different episodes, so the rows are those of seeds 0..n-1
    # as from one client (both running from the first seed made them 0.0).
    server = Server(tmp_path, "py-remote-evalpair", {**SMALL, "total_steps": 1500}, config=CONFIG)
    with eval_clients(server, ("no", "pair0"), ("no", "pair1")) as clients:
        for c in clients:
            out, err = c.communicate(timeout=300)
            assert c.returncode == 0, err
            assert json.loads(out.strip().splitlines()[-1])["finished"]
        assert server.wait(120) == 0, server.output()
    assert_each_seed_counted_once(server)


def test_a_client_that_dies_for_good_in_an_evaluation_leaves_its_episode_to_the_others(tmp_path):
    # Two clients evaluate side by side and one dies in its first test episode,
    # holding it: once it has been silent for 30 s (the server's HOLD_STALE) the
    # other client is given a further episode, and the run ends.
    server = Server(tmp_path, "py-remote-evaldead", {**SMALL, "total_steps": 1500}, config=CONFIG)
    with eval_clients(server, ("crash-first", "dead"), ("no", "alive")) as clients:
        outs = [c.communicate(timeout=300) for c in clients]
        assert clients[0].returncode == 3, outs[0][1]
        assert clients[1].returncode == 0, outs[1][1]
        assert json.loads(outs[1][0].strip().splitlines()[-1])["finished"]
        assert server.wait(120) == 0, server.output()
    got = [round(float(r["test_reward"]), 6) for r in rows(server.run_dir)]
    # Each row is the mean of n episodes (2, then 3 at the end) of seeds 0..n,
    # the one the dead client held left out where it died (episode k returns 20 k).
    def means(n):
        return {round(20 * (sum(range(n + 1)) - k) / n, 6) for k in range(n + 1)}

    assert len(got) == 2 and got[0] in means(2) and got[1] in means(3), got


def test_a_server_restarted_in_the_middle_of_a_run_leaves_its_client_going(tmp_path):
    # The run is stopped (SIGTERM) and resumed on the same port while its client
    # trains: the client reconnects, finds the session gone (the new process
    # holds none), resets its env and goes on, and the run ends with its rows.
    server = Server(tmp_path, "py-remote-restart", {**SMALL, "checkpoint_every": 500}, config=CONFIG)
    with eval_clients(server, ("no", "restart")) as (client,):
        deadline = time.monotonic() + 120
        while server.stats().env_steps < 1500 and time.monotonic() < deadline:
            time.sleep(0.2)
        server.restart()
        out, err = client.communicate(timeout=300)
        assert client.returncode == 0, err
        assert json.loads(out.strip().splitlines()[-1])["finished"]
        assert server.wait(120) == 0, server.output()
    got = rows(server.run_dir)
    assert [int(r["step"]) // 1000 for r in got] == [1, 2, 3], got
    # Episode k returns 20 k: every evaluation ran seeds 0..n-1 once.
    assert [round(float(r["test_reward"]), 6) for r in got] == [10.0, 10.0, 20.0], got


def test_steps_a_client_sends_past_the_budget_without_evaluating_train_nothing(tmp_path):
    # A user's own Session loop that runs no test episodes: the learner stops
    # updating at the budget (its policy stays the budget's) while the steps
    # sent on are stored; the server says what the run waits for, and the
    # final evaluation, once run, ends it.
    server = Server(tmp_path, "py-remote-noeval", {**SMALL, "eval_every": 1_000_000}, config=CONFIG)
    try:
        env = gym.make("Pendulum-v1")
        low, high = env.action_space.low, env.action_space.high
        with ts2c.Session(server.url, server.run_id, "noeval") as s:
            obs, _ = env.reset(seed=3)
            action = s.reset(obs)
            while s.last_tick < 4500:
                obs, reward, terminated, truncated, _ = env.step(action.scaled(low, high))
                action = s.step(obs, float(reward), terminated, truncated)
                if action is None:
                    obs, _ = env.reset()
                    action = s.reset(obs)
            due = s.eval
        stats = server.stats()
        assert due.final_eval and stats.env_steps > 4000, (due, stats)
        # The budget's updates: (3000 - learning_starts 300) at one per step.
        assert stats.updates == 2700, stats
        deadline = time.monotonic() + 60
        waiting = "the run waits for the remote envs' evaluation"
        while waiting not in server.output() and time.monotonic() < deadline:
            time.sleep(0.5)
        assert waiting in server.output(), server.output()
        ts2c.evaluate(env, server.url, server.run_id, "noeval", due, seed=1_000_000, wait=True)
        assert server.wait(120) == 0, server.output()
    finally:
        server.stop()
    report = json.loads((server.run_dir / "report.json").read_text())
    assert report["updates"] == 2700 and report["env_steps"] > 4000, report
