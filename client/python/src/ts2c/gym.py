"""gymnasium envs through a ts2c session: a training loop and a wrapper."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .session import Action, Session


@dataclass
class Episodes:
    """What a loop's finished episodes scored."""

    returns: list[float] = field(default_factory=list)
    lengths: list[int] = field(default_factory=list)
    takeover_rates: list[float] = field(default_factory=list)


def _bounds(env):
    space = env.action_space
    if not hasattr(space, "low"):
        raise TypeError(f"ts2c needs a Box action space, not {space}")
    return np.asarray(space.low, dtype=np.float32), np.asarray(space.high, dtype=np.float32)


def run(
    env,
    session: Session,
    steps: int,
    seed: int | None = None,
    cost_key: str = "cost",
    teacher=None,
) -> Episodes:
    """Steps ``env`` ``steps`` times with the session's actions (scaled to the
    env's bounds); the cost of a step is ``info[cost_key]`` (0 without it).
    ``teacher(obs) -> action in [-1, 1]``, when given, is the client's own
    teacher, sent with each state."""
    low, high = _bounds(env)
    done = Episodes()
    ret, length, takeovers = 0.0, 0, 0
    obs, _ = env.reset(seed=seed)
    act = lambda o: None if teacher is None else teacher(o)  # noqa: E731
    action: Action = session.reset(obs, teacher_action=act(obs))
    for _ in range(steps):
        obs, reward, terminated, truncated, info = env.step(action.scaled(low, high))
        ret += float(reward)
        length += 1
        takeovers += int(action.takeover)
        cost = float(info.get(cost_key, 0.0))
        if terminated or truncated:
            done.returns.append(ret)
            done.lengths.append(length)
            done.takeover_rates.append(takeovers / length)
            ret, length, takeovers = 0.0, 0, 0
            first, _ = env.reset()
            next_action = session.step(
                obs, reward, terminated, truncated, cost=cost, reset_obs=first, teacher_action=act(first)
            )
        else:
            next_action = session.step(obs, reward, terminated, truncated, cost=cost, teacher_action=act(obs))
        if next_action is None:
            raise RuntimeError("the server gave no action for a state that needs one")
        action = next_action
    return done


def train(env, url: str, run_id: str, steps: int, name: str = "gym", **kwargs) -> Episodes:
    """Trains run ``run_id`` at ``url`` on ``env`` for ``steps`` env steps
    through the session ``name`` (resumed if the server holds it)."""
    with Session(url, run_id, name) as session:
        return run(env, session, steps, **kwargs)
