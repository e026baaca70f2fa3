"""Speed of the remote path: one Python client stepping gymnasium's Pendulum-v1
through ts2c.Session against a real `ts2c train` (the release build), with the
student training and without (updates held off), and the round trip per step.

    python client/python/bench/remote.py [--steps 3000] [--json]

Prints one JSON object per line with --json ({"bench", "value", "unit"}), as
`ts2c bench` does. With training on, the learner's update rate in the same run
says which side bounds the loop: at one update per env step, a client faster
than the learner is held back by the learner's back-pressure, not by the session.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import gymnasium as gym
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
import conftest  # noqa: E402  (the tests' server harness)

import ts2c  # noqa: E402


def measure(server: conftest.Server, steps: int, name: str) -> dict:
    env = gym.make("Pendulum-v1")
    low, high = env.action_space.low, env.action_space.high
    with ts2c.Session(server.url, server.run_id, name) as s:
        obs, _ = env.reset(seed=0)
        action = s.reset(obs)
        before = server.stats()
        rtts = []
        start = time.perf_counter()
        for _ in range(steps):
            obs, r, term, trunc, _ = env.step(action.scaled(low, high))
            t = time.perf_counter()
            if term or trunc:
                first, _ = env.reset()
                action = s.step(obs, r, term, trunc, reset_obs=first)
            else:
                action = s.step(obs, r, term, trunc)
            rtts.append(time.perf_counter() - t)
        wall = time.perf_counter() - start
        after = server.stats()
    rtts_ms = np.array(rtts) * 1e3
    return {
        "steps_per_s": steps / wall,
        "rtt_p50_ms": float(np.percentile(rtts_ms, 50)),
        "rtt_p99_ms": float(np.percentile(rtts_ms, 99)),
        "updates_per_s": (after.updates - before.updates) / wall,
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    release = conftest.ROOT / "target/release/ts2c"
    if not release.exists():
        sys.exit("build the release binary first: cargo build --release -p ts2c")
    out = []
    with tempfile.TemporaryDirectory() as tmp:
        for training, learning_starts in (("off", 10**9), ("on", 100)):
            server = conftest.Server(
                Path(tmp),
                f"bench-{training}",
                settings={"learning_starts": learning_starts, "sac.hidden": "[256, 256]", "sac.batch_size": 256},
                binary=str(release),
            )
            try:
                m = measure(server, args.steps, f"bench-{training}")
            finally:
                server.stop()
            out += [
                (f"remote_steps_per_s_training_{training}", m["steps_per_s"], "steps/s"),
                (f"remote_rtt_p50_training_{training}", m["rtt_p50_ms"], "ms"),
                (f"remote_rtt_p99_training_{training}", m["rtt_p99_ms"], "ms"),
            ]
            if training == "on":
                out.append(("learner_updates_per_s_same_run", m["updates_per_s"], "updates/s"))
    for bench, value, unit in out:
        if args.json:
            print(json.dumps({"bench": bench, "value": round(value, 3), "unit": unit}))
        else:
            print(f"{bench:40s} {value:10.2f} {unit}")


if __name__ == "__main__":
    main()
