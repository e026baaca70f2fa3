"""ts2c from Python: remote environments for a ts2c run.

A gymnasium env trains a run's student under its teacher's guard::

    import gymnasium as gym
    import ts2c

    env = gym.make("Pendulum-v1")
    with ts2c.Session("127.0.0.1:50051", run_id="pendulum-ts2c", name="laptop") as s:
        obs, _ = env.reset(seed=0)
        action = s.reset(obs)
        for _ in range(10_000):
            obs, r, term, trunc, info = env.step(action.scaled(env.action_space.low, env.action_space.high))
            if term or trunc:
                first, _ = env.reset()
                action = s.step(obs, r, term, trunc, reset_obs=first)
            else:
                action = s.step(obs, r, term, trunc)

or, the same loop: ``ts2c.train(env, url, run_id, steps)``. An external teacher
(a function of ``[batch, obs_dim]`` observations) guards the run with
``ts2c.serve_teacher(fn, url)``.
"""

from .credentials import Credentials
from .errors import (
    DeadlineExceeded,
    FailedPrecondition,
    InvalidArgument,
    NotFound,
    OutOfOrder,
    ResourceExhausted,
    SessionLost,
    Ts2cError,
    Unauthenticated,
    Unavailable,
)
from .gym import Episodes, egpo_margin, episodes, evaluate, inspect_student, inspect_teacher, run, score, train
from .policy import LocalPolicy, Policy
from .session import Action, EvalDue, Report, Session
from .teacher import ServedTeacher, serve_teacher

__all__ = [
    "Action",
    "Credentials",
    "DeadlineExceeded",
    "Episodes",
    "EvalDue",
    "FailedPrecondition",
    "InvalidArgument",
    "LocalPolicy",
    "NotFound",
    "OutOfOrder",
    "Policy",
    "Report",
    "ResourceExhausted",
    "SessionLost",
    "ServedTeacher",
    "Session",
    "Ts2cError",
    "Unauthenticated",
    "Unavailable",
    "egpo_margin",
    "episodes",
    "evaluate",
    "inspect_student",
    "inspect_teacher",
    "run",
    "score",
    "serve_teacher",
    "train",
]
