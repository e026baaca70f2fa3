"""ts2c.Session against a real ts2c server: gymnasium's Pendulum-v1 trains
through it; a client killed mid-episode and restarted loses and duplicates
nothing; bad input gets the server's status and the session goes on."""

from __future__ import annotations

import math
import signal
import subprocess
import textwrap
import time
from concurrent import futures

import grpc
import gymnasium as gym
import numpy as np
import pytest

import ts2c
from conftest import kill_running
from ts2c.v1 import ts2c_pb2 as pb
from ts2c.v1 import ts2c_pb2_grpc as pb_grpc


def test_gymnasium_pendulum_trains_through_a_session(server):
    env = gym.make("Pendulum-v1")
    with ts2c.Session(server.url, server.run_id, "gym-train") as session:
        assert session.last_tick == 0 and session.worker_id.startswith("gym-train-")
        first_version = None
        episodes = ts2c.Episodes()
        for _ in range(3):
            if first_version is None:
                episodes = ts2c.run(env, session, 200, seed=0)
                first_version = session.policy_version
            else:
                episodes = ts2c.run(env, session, 400)
        # 1000 env steps (5 episodes of 200), each stored once under the session's id.
        assert server.wait_stored(session.worker_id, 1000) == 1000
        assert session.policy_version > first_version, "the learner trained and published new policies"
        assert not session.warmup
    stats = server.stats()
    assert stats.updates > 0 and stats.rejected == 0
    assert (server.run_dir / "config.toml").exists()
    assert all(len(r) for r in [episodes.returns]) and all(n == 200 for n in episodes.lengths)


CLIENT = textwrap.dedent(
    """
    import sys, gymnasium as gym, ts2c
    url, run, log = sys.argv[1:4]
    env = gym.make("Pendulum-v1")
    s = ts2c.Session(url, run, "gym-killed")
    low, high = env.action_space.low, env.action_space.high
    obs, _ = env.reset(seed=int(s.last_tick))
    with open(log, "a") as f:
        # Every report is logged (tick and steps in it) before it is sent.
        f.write(f"{s.last_tick + 1} 0\\n"); f.flush()
        a = s.reset(obs)
        while True:
            obs, r, term, trunc, _ = env.step(a.scaled(low, high))
            f.write(f"{s.last_tick + 1} 1\\n"); f.flush()
            if term or trunc:
                first, _ = env.reset()
                a = s.step(obs, r, term, trunc, reset_obs=first)
            else:
                a = s.step(obs, r, term, trunc)
    """
)


def test_a_client_killed_mid_episode_and_restarted_loses_and_duplicates_nothing(server, python, tmp_path):
    script = tmp_path / "client.py"
    script.write_text(CLIENT)
    log = tmp_path / "ticks.log"
    for run_for in (3.0, 2.0):
        client = subprocess.Popen([python, str(script), server.url, server.run_id, str(log)])
        time.sleep(run_for)
        assert client.poll() is None, "the client runs until killed"
        client.send_signal(signal.SIGKILL)
        client.wait()
    # The restarted session resumes where the server stands: the ticks it applied.
    with ts2c.Session(server.url, server.run_id, "gym-killed") as session:
        applied = session.last_tick
        worker_id = session.worker_id
    steps = {}
    for line in log.read_text().split("\n"):
        if line:
            tick, n = map(int, line.split())
            steps[tick] = n  # a tick the killed client logged but never sent is sent again
    sent = sum(n for tick, n in steps.items() if tick <= applied)
    assert sent > 100, f"the clients stepped ({sent} steps in {applied} ticks)"
    assert server.wait_stored(worker_id, sent) == sent
    time.sleep(0.5)
    assert server.stored(worker_id) == sent, "nothing twice"


def test_bad_input_gets_the_servers_status_and_the_session_goes_on(server):
    with ts2c.Session(server.url, server.run_id, "gym-bad") as s:
        cases = [
            (lambda: s.step([0.0, 1.0, 0.0], 0.0, False, False), ts2c.FailedPrecondition, "reset the env first"),
            (lambda: s.reset([0.0, 1.0]), ts2c.InvalidArgument, "env 0: obs has 2 values, expected 3"),
            (lambda: s.reset([0.0, math.nan, 0.0]), ts2c.InvalidArgument, "env 0: obs[1] is NaN"),
            (lambda: s.reset([1.0, 0.0, 0.0], env_id=3), ts2c.NotFound, "env 3 of a session of 1 envs"),
            (
                lambda: s.reset([1.0, 0.0, 0.0], teacher_action=[2.0]),
                ts2c.InvalidArgument,
                "teacher action[0] = 2 is outside [-1, 1]",
            ),
        ]
        for call, error, message in cases:
            with pytest.raises(error) as e:
                call()
            assert message in e.value.message, e.value
            assert e.value.code == error.code
        action = s.reset([1.0, 0.0, 0.0])
        assert action.action.shape == (1,) and -1.0 <= action.action[0] <= 1.0
        assert s.step([1.0, 0.0, 0.1], -0.5, False, False) is not None
    with pytest.raises(ts2c.NotFound) as e:
        ts2c.Session(server.url, "no-such-run", "gym-bad")
    assert 'run "no-such-run"' in e.value.message
    with pytest.raises(ts2c.InvalidArgument):
        ts2c.Session(server.url, server.run_id, "gym bad name")


def test_a_second_client_under_a_sessions_name_is_told_apart_from_the_first(server):
    # Two clients left at one name (say both at `--name gym`): the last to open
    # the session drives it, and the other is refused with a reason, instead of
    # getting actions computed for the other's states.
    first = ts2c.Session(server.url, server.run_id, "gym-twice")
    second = None
    try:
        first.reset([1.0, 0.0, 0.0])
        second = ts2c.Session(server.url, server.run_id, "gym-twice")
        assert second.last_tick == 1 and second.worker_id == first.worker_id
        with pytest.raises(ts2c.FailedPrecondition) as e:
            first.step([1.0, 0.0, 0.1], -0.5, False, False)
        assert "opened again by another stream" in e.value.message, e.value
        assert second.step([1.0, 0.0, 0.2], -0.5, False, False) is not None
    finally:
        first.close()
        if second is not None:
            second.close()


def test_the_command_line_says_to_name_each_client_when_two_share_a_name(server, python):
    args = [python, "-m", "ts2c", "train", "Pendulum-v1", "--url", server.url, "--run", server.run_id]
    args += ["--name", "cli-twice", "--steps", "1000000"]
    clients = [subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)]
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not any(
            w.startswith("cli-twice-") and n >= 50 for w, n in server.stats().stored_by_worker.items()
        ):
            time.sleep(0.1)
        clients.append(subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
        _, err = clients[0].communicate(timeout=60)
        assert clients[0].returncode == 1, err
        assert "opened again by another stream" in err, err
        assert "start each client with a --name of its own" in err, err
    finally:
        kill_running(clients)


def test_test_sessions_act_deterministically_and_store_nothing(server):
    with ts2c.Session(server.url, server.run_id, "gym-eval", mode="test") as s:
        # The learner may still be training on what earlier tests stored, and each
        # answer comes from the newest policy: compare two answers of one version.
        for _ in range(50):
            a = s.reset([1.0, 0.0, 0.0])
            version = s.policy_version
            b = s.step([1.0, 0.0, 0.0], -1.0, False, False)
            assert b is not None and not a.takeover and a.reason == "student"
            one_version = s.policy_version == version
            assert s.step([1.0, 0.0, 0.0], -1.0, True, False) is None
            if one_version:
                break
        assert one_version, "a new policy at every step"
        np.testing.assert_allclose(a.action, b.action)
        time.sleep(0.3)
        assert server.stored(s.worker_id) == 0
    with pytest.raises(ValueError):
        ts2c.Session(server.url, server.run_id, "x", mode="eval")


def test_errors_carry_status_codes():
    err = ts2c.errors.from_rpc_error(_FakeError(grpc.StatusCode.ABORTED, "tick 5 after tick 3: send tick 4"))
    assert isinstance(err, ts2c.OutOfOrder) and "send tick 4" in str(err)


class _FakeError(grpc.RpcError):
    def __init__(self, code, details):
        self._code, self._details = code, details

    def code(self):
        return self._code

    def details(self):
        return self._details


def test_local_inference_equals_the_servers_to_1e_5(server):
    local = ts2c.LocalPolicy(server.url, server.run_id, refresh_s=0.0)
    assert local.policy is not None and local.policy.obs_dim == 3 and local.policy.act_dim == 1
    rng = np.random.default_rng(0)
    states = rng.uniform(-1.0, 1.0, size=(20, 3)).astype(np.float32)
    with ts2c.Session(server.url, server.run_id, "local-check", num_envs=20, mode="test") as s:
        # The learner publishes new versions as it trains: compare answers of one version.
        for _ in range(50):
            local.refresh(force=True)
            actions = s.tick([ts2c.Report(i, states[i], reset=True) for i in range(20)])
            if s.policy_version == local.version:
                break
        assert s.policy_version == local.version, (s.policy_version, local.version)
    served = np.stack([a.action for a in actions])
    np.testing.assert_allclose(local.policy.deterministic(states), served, atol=1e-5)
    sampled = local.act(states, deterministic=False, rng=rng)
    assert sampled.shape == (20, 1) and np.all(np.abs(sampled) <= 1.0)
    local.close()


class _LateEnv(pb_grpc.EnvServicer):
    """An Env peer that refuses its first ``late`` ticks as a ts2c server does when
    its arbiter answers too late (DEADLINE_EXCEEDED, the tick not applied), then
    answers: it records every stream's requests."""

    def __init__(self, late: int):
        self.late = late
        self.streams: list[list[pb.EnvRequest]] = []

    def Run(self, requests, context):
        seen: list[pb.EnvRequest] = []
        self.streams.append(seen)
        for req in requests:
            seen.append(req)
            if req.WhichOneof("body") == "open":
                yield pb.EnvReply(worker_id="env-late", tick=0)
                continue
            if self.late > 0:
                self.late -= 1
                context.abort(grpc.StatusCode.DEADLINE_EXCEEDED, "arbiter did not answer in time")
            yield pb.EnvReply(
                tick=req.tick.tick,
                envs=[pb.EnvAction(env_id=e.env_id, action=[0.25]) for e in req.tick.envs],
            )


def _serve(servicer):
    srv = grpc.server(futures.ThreadPoolExecutor(max_workers=2))
    pb_grpc.add_EnvServicer_to_server(servicer, srv)
    port = srv.add_insecure_port("127.0.0.1:0")
    srv.start()
    return srv, f"127.0.0.1:{port}"


def test_a_tick_refused_for_a_late_decision_is_sent_again_on_a_reopened_stream():
    env = _LateEnv(late=1)
    srv, url = _serve(env)
    try:
        with ts2c.Session(url, "run", "late", reconnects=2) as s:
            action = s.reset([0.0, 1.0, 0.0])
        assert action.action.tolist() == [0.25]
        # The first stream: open, the refused tick; the second: open, the same tick again.
        kinds = [[r.WhichOneof("body") for r in stream] for stream in env.streams]
        assert kinds[:2] == [["open", "tick"], ["open", "tick"]], kinds
        assert env.streams[0][1].tick == env.streams[1][1].tick
        assert env.streams[1][0].open.session == "late"
    finally:
        srv.stop(0)


def test_decisions_late_beyond_the_retries_raise_deadline_exceeded():
    env = _LateEnv(late=10)
    srv, url = _serve(env)
    try:
        with ts2c.Session(url, "run", "late", reconnects=2) as s:
            with pytest.raises(ts2c.DeadlineExceeded, match="arbiter did not answer in time"):
                s.reset([0.0, 1.0, 0.0])
        assert len(env.streams) == 3, "the first try and two reopens"
    finally:
        srv.stop(0)


class _OlderEnv(pb_grpc.EnvServicer):
    """An Env peer as a ts2c server from before `EnvReply.eval_episode`: it asks
    for an evaluation of 3 test episodes, 1 of them counted, and numbers none;
    it records the test episodes' resets."""

    def __init__(self):
        self.due = pb.EvalDue(step=1000, episodes=3, episodes_in=1)
        self.resets = 0

    def Run(self, requests, context):
        for req in requests:
            if req.WhichOneof("body") == "open":
                yield pb.EnvReply(worker_id="env-older", tick=0, eval=self.due)
                continue
            self.resets += sum(e.reset for e in req.tick.envs)
            yield pb.EnvReply(
                tick=req.tick.tick,
                eval=self.due,
                envs=[
                    pb.EnvAction(env_id=e.env_id, action=[] if e.terminated or e.truncated else [0.25])
                    for e in req.tick.envs
                ],
            )


def test_an_evaluation_against_a_server_that_numbers_no_episodes_runs_the_rest_of_its_count():
    # Before the server gave out episode numbers, a client ran the episodes not
    # yet counted; against such a server it still does, instead of waiting for numbers.
    env = _OlderEnv()
    srv, url = _serve(env)
    try:
        eval_env = gym.make("Pendulum-v1", max_episode_steps=5)
        ts2c.evaluate(eval_env, url, "run", "older", ts2c.EvalDue(step=1000, episodes=3))
        assert env.resets == 2, "the 2 episodes of 3 not counted yet"
    finally:
        srv.stop(0)
