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


def test_a_teachers_spread_is_inspected_as_egpo_reads_it():
    # The margin is where the teacher's density falls to EGPO's threshold.
    std = np.array([0.2, 0.5, 0.3])
    d = ts2c.egpo_margin(std, 0.95)
    density = np.prod(np.exp(-0.5 * (d / std) ** 2) / (std * np.sqrt(2 * np.pi)))
    assert abs(density - 0.05) < 1e-12
    assert ts2c.egpo_margin(np.full(2, 7.39), 0.95) is None, "the PPO teachers' clamp: no room at all"
    cmd = [sys.executable, "-m", "ts2c", "inspect", "Pendulum-v1", "--policy", str(TEACHER), "--episodes", "2"]
    spread = json.loads(subprocess.run(cmd, check=True, capture_output=True, text=True).stdout)
    assert spread["states"] == 400 and spread["free_level"] == 0.95
    (low, mid, high), = spread["std_quantiles"]
    assert 0 < low <= mid <= high
    policy = ts2c.Policy.from_safetensors(TEACHER.read_bytes())
    assert spread["returns"] == ts2c.score(gym.make("Pendulum-v1"), policy, 2), "the episodes eval drives"
    assert spread["own_mean_taken_over"] == 0.0 and spread["margin_quantiles"][0] > 0
    strict = subprocess.run(cmd + ["--free-level", "0.0"], check=True, capture_output=True, text=True)
    assert json.loads(strict.stdout)["own_mean_taken_over"] > 0, "at free level 0 (threshold density 1) some states leave no room"
    bad = subprocess.run(cmd + ["--free-level", "1.5"], capture_output=True, text=True)
    assert bad.returncode == 2 and "--free-level 1.5" in bad.stderr
    none = subprocess.run(cmd + ["--episodes", "0"], capture_output=True, text=True)
    assert none.returncode == 2 and "--episodes 0" in none.stderr


def test_a_student_beside_the_teacher_is_inspected_as_egpos_switch_reads_it():
    teacher = ts2c.Policy.from_safetensors(TEACHER.read_bytes())
    # The teacher as its own student: its deterministic action is tanh(mean), no offset,
    # and the switch keeps every state the teacher's own mean keeps.
    same = ts2c.inspect_student(gym.make("Pendulum-v1"), teacher, teacher, 2)
    own = ts2c.inspect_teacher(gym.make("Pendulum-v1"), teacher, 2)
    assert same["states"] == own["states"] == 400
    assert same["returns"] == own["returns"], "the same episodes"
    assert max(same["offset_quantiles"]) < 1e-3
    assert same["taken_over_deterministic"] == own["own_mean_taken_over"] == 0.0
    assert same["margin_quantiles"] == own["margin_quantiles"]
    # A student whose pre-tanh mean sits 3 units off the teacher's: beyond every margin.
    shifted = ts2c.Policy(
        [w.copy() for w in teacher.weights], [b.copy() for b in teacher.biases], teacher.log_std_min, teacher.log_std_max
    )
    shifted.biases[-1][0] += 3.0
    off = ts2c.inspect_student(gym.make("Pendulum-v1"), teacher, shifted, 1)
    assert off["offset_quantiles"][1] > same["offset_quantiles"][1]
    assert off["taken_over_deterministic"] > 0.5, off
    cmd = [sys.executable, "-m", "ts2c", "inspect", "Pendulum-v1", "--policy", str(TEACHER), "--episodes", "2"]
    out = subprocess.run(cmd + ["--student", str(TEACHER)], check=True, capture_output=True, text=True)
    assert json.loads(out.stdout)["returns"] == same["returns"]
    missing = subprocess.run(cmd + ["--student", "no-such.safetensors"], capture_output=True, text=True)
    assert missing.returncode == 2 and "no-such.safetensors" in missing.stderr
