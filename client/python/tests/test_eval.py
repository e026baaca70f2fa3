"""``python -m ts2c eval``: a saved policy scored on a gymnasium env here, with no
server: the Pendulum teacher shipped in teachers/, on the same seeds twice."""

from __future__ import annotations

import json
import subprocess
import sys

import gymnasium as gym
import numpy as np

import ts2c

from conftest import ROOT

TEACHER = ROOT / "teachers" / "pendulum-low.safetensors"


def test_a_saved_policy_is_scored_reproducibly():
    cmd = [sys.executable, "-m", "ts2c", "eval", "Pendulum-v1", "--policy", str(TEACHER), "--episodes", "3"]
    first = json.loads(subprocess.run(cmd, check=True, capture_output=True, text=True).stdout)
    again = json.loads(subprocess.run(cmd, check=True, capture_output=True, text=True).stdout)
    assert first["episodes"] == 3 and first["returns"] == again["returns"]
    assert first["mean"] == np.mean(first["returns"])
    # Better than doing nothing, worse than a solved Pendulum: the weak teacher.
    zero = []
    env = gym.make("Pendulum-v1")
    for k in range(3):
        env.reset(seed=1_000_000 + k)
        ret, done = 0.0, False
        while not done:
            _, r, term, trunc, _ = env.step(np.zeros(1, dtype=np.float32))
            ret += r
            done = term or trunc
        zero.append(ret)
    policy = ts2c.Policy.from_safetensors(TEACHER.read_bytes())
    assert ts2c.score(gym.make("Pendulum-v1"), policy, 3) == first["returns"]
    assert first["mean"] > np.mean(zero) and first["mean"] < -100, (first, zero)


def test_a_missing_policy_file_is_a_clear_error():
    out = subprocess.run(
        [sys.executable, "-m", "ts2c", "eval", "Pendulum-v1", "--policy", "no-such.safetensors"],
        capture_output=True,
        text=True,
    )
    assert out.returncode == 2 and "no-such.safetensors" in out.stderr
