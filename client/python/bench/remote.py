"""Speed of the remote path: one Python client stepping gymnasium's Hopper-v5
(MuJoCo) through ts2c.Session against a real `ts2c train` of a remote task (the
release build), with the student training (one SAC update per env step) and
without, the round trip per step, and the learner alone (`ts2c bench learn`'s
`sac_update_hopper`) measured in the same run.

    python client/python/bench/remote.py [--steps 3000] [--threads 2] [--rounds 3] [--binary PATH] [--json]

Prints one JSON object per line with --json ({"bench", "value", "unit"}), as
`ts2c bench` does. At one update per env step the client cannot go faster than
the learner: `remote_vs_learner_alone` (steps/s with training on over the
learner's updates/s alone) says how much the session path costs on top. The
host's speed drifts by more than that within minutes, so each of `--rounds`
rounds measures the learner alone right before the run with training on, and
the ratio is the median of the rounds' ratios (each round's is printed too);
the other figures are medians over the rounds.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import gymnasium as gym
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
import conftest  # noqa: E402  (the tests' server harness)

import ts2c  # noqa: E402

CONFIG = "deploy/configs/remote-hopper-sac.toml"
ZERO = np.zeros(3, dtype=np.float32)


def measure(server: conftest.Server, steps: int, warm: int, name: str) -> dict:
    """Steps/s over `steps` steps after `warm` steps (the learner's first updates)."""
    env = gym.make("Hopper-v5")
    low, high = env.action_space.low, env.action_space.high
    with ts2c.Session(server.url, server.run_id, name) as s:
        obs, _ = env.reset(seed=0)
        action = s.reset(obs, teacher_action=ZERO)
        rtts = []
        for i in range(warm + steps):
            if i == warm:
                before = server.stats()
                start = time.perf_counter()
                rtts.clear()
            obs, r, term, trunc, _ = env.step(action.scaled(low, high))
            t = time.perf_counter()
            if term or trunc:
                first, _ = env.reset()
                action = s.step(obs, r, term, trunc, reset_obs=first, teacher_action=ZERO)
            else:
                action = s.step(obs, r, term, trunc, teacher_action=ZERO)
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


def learner_alone(release: Path, threads: int) -> float:
    out = subprocess.run(
        [str(release), "bench", "learn", "--json", "--threads", str(threads), "--seconds", "5"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    for line in out.splitlines():
        fig = json.loads(line)
        if fig["bench"] == "sac_update_hopper" and fig["threads"] == threads:
            return float(fig["value"])
    raise RuntimeError(f"no sac_update_hopper in:\n{out}")


def serve(tmp: Path, release: Path, training: str, round_: int) -> conftest.Server:
    """A `ts2c train` of the Hopper SAC config, its student training (from 200
    steps) or not."""
    return conftest.Server(
        tmp,
        f"bench-{training}-{round_}",
        settings={
            "learning_starts": 200 if training == "on" else 10**9,
            "warmup_steps": 0,
            "total_steps": 10**9,
            "sac.hidden": "[256, 256]",
            "sac.batch_size": 256,
        },
        binary=str(release),
        config=CONFIG,
    )


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--threads", type=int, default=2, help="the learner's threads (RAYON_NUM_THREADS)")
    p.add_argument("--rounds", type=int, default=3, help="alternations of the learner alone and the remote run")
    p.add_argument("--json", action="store_true")
    p.add_argument(
        "--binary",
        type=Path,
        default=conftest.ROOT / "target/release/ts2c",
        help="the ts2c binary to measure (default: the release build)",
    )
    args = p.parse_args()
    release = args.binary
    if not release.exists():
        sys.exit(f"no {release}: build the release binary first: cargo build --release -p ts2c")
    if args.rounds < 1:
        sys.exit("--rounds must be at least 1")
    import os

    os.environ["RAYON_NUM_THREADS"] = str(args.threads)
    warm = 500
    figures: dict[str, list[float]] = {}
    units: dict[str, str] = {}

    def keep(bench: str, value: float, unit: str) -> None:
        figures.setdefault(bench, []).append(value)
        units[bench] = unit

    with tempfile.TemporaryDirectory() as tmp:
        for round_ in range(args.rounds):
            for training in ("off", "on"):
                alone = learner_alone(release, args.threads) if training == "on" else None
                server = serve(Path(tmp), release, training, round_)
                try:
                    m = measure(server, args.steps, warm, f"bench-{training}-{round_}")
                finally:
                    server.stop()
                keep(f"remote_hopper_steps_per_s_training_{training}", m["steps_per_s"], "steps/s")
                keep(f"remote_hopper_rtt_p50_training_{training}", m["rtt_p50_ms"], "ms")
                keep(f"remote_hopper_rtt_p99_training_{training}", m["rtt_p99_ms"], "ms")
                if alone is not None:
                    keep("learner_updates_per_s_same_run", m["updates_per_s"], "updates/s")
                    keep("sac_update_hopper_alone", alone, "updates/s")
                    keep("remote_vs_learner_alone", m["steps_per_s"] / alone, "ratio")
    out = [(bench, float(np.median(values)), units[bench]) for bench, values in figures.items()]
    out += [
        (f"remote_vs_learner_alone_round_{k}", ratio, "ratio")
        for k, ratio in enumerate(figures["remote_vs_learner_alone"])
    ]
    for bench, value, unit in out:
        if args.json:
            print(json.dumps({"bench": bench, "value": round(value, 3), "unit": unit}))
        else:
            print(f"{bench:40s} {value:10.2f} {unit}")


if __name__ == "__main__":
    main()
