"""``python -m ts2c train ENV_ID --url URL --run RUN``: a gymnasium env joins a
ts2c run (a remote task, or beside a native one's workers) and trains it until
its final evaluation is in, running the evaluations it asks for.
``python -m ts2c eval ENV_ID --policy FILE``: scores a saved policy (a teacher)
on the env here, with no server."""

from __future__ import annotations

import argparse
import json
import sys

from .errors import FailedPrecondition, Ts2cError


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m ts2c", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    train = sub.add_parser("train", help="train a run from a gymnasium env")
    train.add_argument("env", help="gymnasium env id, e.g. Pendulum-v1 or Hopper-v5")
    train.add_argument("--url", default="127.0.0.1:50051", help="the run's gRPC address")
    train.add_argument("--run", required=True, help="the run's name (its run_id)")
    train.add_argument("--name", default="gym", help="the session's name (resumed if the server holds it)")
    train.add_argument("--seed", type=int, default=0, help="seed of the first training episode")
    train.add_argument("--steps", type=int, default=None, help="stop after this many steps (default: the run's end)")
    train.add_argument(
        "--teacher",
        choices=["run", "zero"],
        default="run",
        help="run: the run's own teacher (a policy the server hosts); zero: this client's teacher is the "
        "zero action, sent with each state (for a run whose teacher is `client`, e.g. SAC training a teacher)",
    )
    train.add_argument(
        "--connect-timeout", type=float, default=120.0, help="seconds to wait for the server (it may be restoring)"
    )
    train.add_argument("--token-file", help="file holding the server's bearer token ([security])")
    train.add_argument("--token-env", help="environment variable holding that token instead")
    train.add_argument("--ca-cert", help="PEM CA that signed the server's certificate (TLS)")
    train.add_argument("--client-cert", help="PEM certificate of this client (mutual TLS)")
    train.add_argument("--client-key", help="PEM key of --client-cert")
    score = sub.add_parser("eval", help="score a saved policy on a gymnasium env, here")
    score.add_argument("env", help="gymnasium env id, e.g. Hopper-v5")
    score.add_argument("--policy", required=True, help="a policy safetensors file (a run's checkpoints/policy-*.safetensors)")
    score.add_argument("--episodes", type=int, default=10)
    score.add_argument("--seed", type=int, default=1_000_000, help="seed of the first episode (then +1 each)")
    inspect = sub.add_parser("inspect", help="what EGPO's switch makes of a saved policy teacher, here")
    inspect.add_argument("env", help="gymnasium env id, e.g. Hopper-v5")
    inspect.add_argument("--policy", required=True, help="the teacher's policy safetensors file")
    inspect.add_argument("--episodes", type=int, default=3)
    inspect.add_argument("--seed", type=int, default=1_000_000, help="seed of the first episode (then +1 each)")
    inspect.add_argument(
        "--free-level", type=float, default=0.95, help="EGPO's free level: it takes over below density 1 - this"
    )
    inspect.add_argument(
        "--student",
        help="a student's policy file: it drives, and the report says how often EGPO's switch takes it over",
    )
    args = parser.parse_args(argv)
    if args.command == "eval":
        return _eval(args)
    if args.command == "inspect":
        return _inspect(args)
    from .credentials import Credentials

    try:
        credentials = Credentials.from_files(
            args.token_file, args.token_env, args.ca_cert, args.client_cert, args.client_key
        )
    except (OSError, ValueError) as e:
        print(f"ts2c: {e}", file=sys.stderr)
        return 2

    import gymnasium as gym
    import numpy as np

    from .gym import train as train_env

    env = gym.make(args.env)
    teacher = None
    if args.teacher == "zero":
        zero = np.zeros(env.action_space.shape, dtype=np.float32)
        teacher = lambda obs: zero  # noqa: E731

    try:
        done = train_env(
            env,
            args.url,
            args.run,
            args.steps,
            name=args.name,
            seed=args.seed,
            connect_timeout=args.connect_timeout,
            credentials=credentials,
            teacher=teacher,
        )
    except Ts2cError as e:
        print(f"ts2c: {e}", file=sys.stderr)
        if isinstance(e, FailedPrecondition) and "opened again by another stream" in e.message:
            print(
                f"ts2c: another client opened session {args.name!r} of this run: start each client "
                "with a --name of its own",
                file=sys.stderr,
            )
        return 1
    summary = {
        "episodes": len(done.returns),
        "mean_return_last_10": sum(done.returns[-10:]) / max(1, len(done.returns[-10:])),
        "evaluations": done.evaluations,
        "finished": done.finished,
    }
    print(json.dumps(summary))
    return 0


def _policy(path: str):
    """The policy in file ``path``, or None with the reason printed."""
    from .policy import Policy

    try:
        with open(path, "rb") as f:
            return Policy.from_safetensors(f.read())
    except (OSError, ValueError, KeyError) as e:
        print(f"ts2c: {path}: {e}", file=sys.stderr)
        return None


def _inspect(args) -> int:
    import gymnasium as gym

    from .gym import inspect_student, inspect_teacher

    if not 0.0 <= args.free_level < 1.0:
        print(f"ts2c: --free-level {args.free_level} is not in [0, 1)", file=sys.stderr)
        return 2
    if args.episodes < 1:
        print(f"ts2c: --episodes {args.episodes}: at least one episode", file=sys.stderr)
        return 2
    policy = _policy(args.policy)
    if policy is None:
        return 2
    if args.student is not None:
        student = _policy(args.student)
        if student is None:
            return 2
        seen = inspect_student(gym.make(args.env), policy, student, args.episodes, args.seed, args.free_level)
        print(json.dumps({"env": args.env, "policy": args.policy, "student": args.student, **seen}))
        return 0
    spread = inspect_teacher(gym.make(args.env), policy, args.episodes, args.seed, args.free_level)
    print(json.dumps({"env": args.env, "policy": args.policy, **spread}))
    return 0


def _eval(args) -> int:
    import gymnasium as gym
    import numpy as np

    from .gym import score

    policy = _policy(args.policy)
    if policy is None:
        return 2
    returns = score(gym.make(args.env), policy, args.episodes, args.seed)
    print(
        json.dumps(
            {
                "env": args.env,
                "policy": args.policy,
                "episodes": len(returns),
                "seed": args.seed,
                "mean": float(np.mean(returns)),
                "std": float(np.std(returns)),
                "returns": returns,
            }
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
