"""gymnasium envs through a ts2c session: a training loop that also runs the
evaluations the run asks for, and a test-episode helper."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from .credentials import Credentials
from .errors import SessionLost
from .policy import Policy
from .session import Action, EvalDue, Session

#: ``teacher(obs) -> action in [-1, 1]``: a client's own teacher.
TeacherFn = Callable[[np.ndarray], np.ndarray]


@dataclass
class Episodes:
    """What a loop's finished episodes scored."""

    returns: list[float] = field(default_factory=list)
    lengths: list[int] = field(default_factory=list)
    takeover_rates: list[float] = field(default_factory=list)
    #: The evaluations run for the server (their steps), in order.
    evaluations: list[int] = field(default_factory=list)
    #: The run's final evaluation is in (the server asks for no more steps).
    finished: bool = False


def _bounds(env):
    space = env.action_space
    if not hasattr(space, "low"):
        raise TypeError(f"ts2c needs a Box action space, not {space}")
    return np.asarray(space.low, dtype=np.float32), np.asarray(space.high, dtype=np.float32)


def episodes(
    env,
    session: Session,
    n: int,
    seed: int | None = None,
    cost_key: str = "cost",
    teacher: TeacherFn | None = None,
) -> list[float]:
    """Runs ``n`` whole episodes of ``env`` with the session's actions (a test
    or teacher session: nothing is stored); their returns. ``teacher`` sends
    the client's own teacher's action with each state."""
    low, high = _bounds(env)
    act = (lambda o: None) if teacher is None else teacher
    returns = []
    for k in range(n):
        obs, _ = env.reset(seed=None if seed is None else seed + k)
        action: Action | None = session.reset(obs, teacher_action=act(obs))
        ret = 0.0
        while action is not None:
            obs, reward, terminated, truncated, info = env.step(action.scaled(low, high))
            ret += float(reward)
            cost = float(info.get(cost_key, 0.0))
            ended = terminated or truncated
            action = session.step(
                obs, reward, terminated, truncated, cost=cost, teacher_action=None if ended else act(obs)
            )
        returns.append(ret)
    return returns


def score(env, policy: Policy, n: int, seed: int = 1_000_000) -> list[float]:
    """Runs ``n`` episodes of ``env`` with ``policy``'s deterministic action,
    here, without a server (episode ``k`` seeded ``seed + k``, as the runs'
    evaluations are); their returns. Scores a saved policy, e.g. a teacher."""
    return _drive(env, policy, n, seed, lambda obs: None)


def _drive(env, policy: Policy, n: int, seed: int, seen: Callable[[np.ndarray], None]) -> list[float]:
    """:func:`score`'s episodes, showing ``seen`` every state the policy acts in."""
    low, high = _bounds(env)
    returns = []
    for k in range(n):
        obs, _ = env.reset(seed=seed + k)
        ret, done = 0.0, False
        while not done:
            state = np.asarray(obs, dtype=np.float32)[None, :]
            seen(state)
            action = policy.deterministic(state)[0]
            obs, reward, terminated, truncated, _ = env.step(low + (action + 1.0) * 0.5 * (high - low))
            ret += float(reward)
            done = terminated or truncated
        returns.append(ret)
    return returns


def peak_density(std: np.ndarray) -> np.ndarray:
    """The density of a Gaussian with pre-tanh ``std`` (last axis: action dims)
    at its own mean, ``prod_j 1 / (std_j sqrt(2 pi))``: the most any action has."""
    return np.prod(1.0 / (np.asarray(std, dtype=np.float64) * np.sqrt(2.0 * np.pi)), axis=-1)


def egpo_margin(std: np.ndarray, free_level: float) -> float | None:
    """How far EGPO's switch lets a student stray from a teacher of pre-tanh
    ``std`` (one per action dim): the offset ``d``, the same in every dim, at
    which the teacher's density falls to ``1 - free_level``, from
    ``prod_j N(m_j + d; m_j, std_j^2) = 1 - free_level``; ``None`` when even
    the teacher's own mean has less (EGPO then takes over whatever the student
    does). ``ts2c teacher inspect``'s formula, for the tasks that live in Python."""
    std = np.asarray(std, dtype=np.float64)
    log_peak = float(np.log(peak_density(std)))
    log_threshold = float(np.log(1.0 - free_level))
    if log_peak < log_threshold:
        return None
    return float(np.sqrt(2.0 * (log_peak - log_threshold) / np.sum(1.0 / std**2)))


def _quantiles(values: list[float]) -> list[float]:
    """The 5th, 50th and 95th percentiles by nearest rank (as ts2c's own,
    halves rounded away from zero as Rust's ``f64::round``)."""
    v = sorted(values)
    return [v[int((len(v) - 1) * p + 0.5)] for p in (0.05, 0.5, 0.95)]


def inspect_teacher(env, policy: Policy, n: int, seed: int = 1_000_000, free_level: float = 0.95) -> dict:
    """What EGPO's switch makes of a policy teacher on ``n`` episodes it
    drives itself (as :func:`score`): quantiles of its pre-tanh std per action
    dim, of the density at its own mean, the share of its states where even
    that mean is below ``1 - free_level`` (EGPO takes them all over), and the
    margin :func:`egpo_margin` leaves elsewhere: the spread keys of ``ts2c
    teacher inspect --json``, with the episodes' returns, for the MuJoCo teachers."""
    if n < 1:
        raise ValueError(f"inspecting a teacher needs at least one episode, not {n}")
    stds: list[np.ndarray] = []
    returns = _drive(env, policy, n, seed, lambda state: stds.append(policy.gaussian(state)[1][0]))
    per_dim = np.asarray(stds, dtype=np.float64)
    peaks = peak_density(per_dim)
    margins = [egpo_margin(s, free_level) for s in per_dim]
    allowed = [m for m in margins if m is not None]
    return {
        "episodes": n,
        "states": len(stds),
        "free_level": free_level,
        "std_quantiles": [_quantiles(per_dim[:, j].tolist()) for j in range(per_dim.shape[1])],
        "peak_density_quantiles": _quantiles(peaks.tolist()),
        "own_mean_taken_over": (len(stds) - len(allowed)) / max(len(stds), 1),
        "margin_quantiles": _quantiles(allowed) if allowed else None,
        "returns": returns,
        "mean": float(np.mean(returns)),
        "std": float(np.std(returns)),
    }


def switch_density(action: np.ndarray, mean: np.ndarray, std: np.ndarray) -> float:
    """EGPO's switch: the teacher's pre-tanh Gaussian density at ``atanh(action)``
    (clamped as ts2c's rule clamps a saturated action); the switch takes over
    below ``1 - free_level``."""
    u = np.arctanh(np.clip(np.asarray(action, dtype=np.float64), -(1.0 - 1e-6), 1.0 - 1e-6))
    mean, std = np.asarray(mean, dtype=np.float64), np.asarray(std, dtype=np.float64)
    z = (u - mean) / std
    return float(np.prod(np.exp(-0.5 * z * z) / (std * np.sqrt(2.0 * np.pi))))


def inspect_student(
    env,
    teacher: Policy,
    student: Policy,
    n: int,
    seed: int = 1_000_000,
    free_level: float = 0.95,
    sample_seed: int = 0,
) -> dict:
    """What EGPO's switch makes of a student beside a policy teacher, on ``n``
    episodes the student drives (its deterministic action, as :func:`score`):
    the share of its states where the switch takes over its deterministic
    action and a sampled one (training proposes samples), and how far, in
    pre-tanh units, its action is from the teacher's mean there (the root mean
    square over dims, which is :func:`egpo_margin`'s offset when the offsets
    are equal): the question :func:`inspect_teacher`'s margin leaves open."""
    if n < 1:
        raise ValueError(f"inspecting a student needs at least one episode, not {n}")
    rng = np.random.default_rng(sample_seed)
    threshold = 1.0 - free_level
    offsets: list[float] = []
    margins: list[float] = []
    taken = {"deterministic": 0, "sampled": 0}

    def seen(state: np.ndarray) -> None:
        mean, std = (x[0] for x in teacher.gaussian(state))
        own = student.deterministic(state)[0]
        u = np.arctanh(np.clip(own.astype(np.float64), -(1.0 - 1e-6), 1.0 - 1e-6))
        offsets.append(float(np.sqrt(np.mean((u - mean) ** 2))))
        margin = egpo_margin(std, free_level)
        margins.append(0.0 if margin is None else margin)
        taken["deterministic"] += switch_density(own, mean, std) < threshold
        taken["sampled"] += switch_density(student.sample(state, rng)[0], mean, std) < threshold

    returns = _drive(env, student, n, seed, seen)
    states = max(len(offsets), 1)
    return {
        "episodes": n,
        "states": len(offsets),
        "free_level": free_level,
        "taken_over_deterministic": taken["deterministic"] / states,
        "taken_over_sampled": taken["sampled"] / states,
        "offset_quantiles": _quantiles(offsets),
        "margin_quantiles": _quantiles(margins),
        "returns": returns,
        "mean": float(np.mean(returns)),
        "std": float(np.std(returns)),
    }


def evaluate(
    eval_env,
    url: str,
    run_id: str,
    name: str,
    due: EvalDue,
    seed: int | None = None,
    cost_key: str = "cost",
    teacher: TeacherFn | None = None,
    credentials: Credentials | None = None,
    wait: bool = False,
) -> None:
    """Runs the evaluation ``due`` asks for on ``eval_env``: the student's test
    episodes in session ``<name>-test``, then the teacher's in ``<name>-teacher``,
    the episodes the server gives this client (``Session.eval_episode``), until
    it has none left for it; episode ``k`` seeded ``seed + k``. Clients that
    evaluate side by side are given different episodes, so no seed counts
    twice; a client restarted in the middle of one runs it again (the
    restart's reset cut it, and a cut episode is not scored), then the rest.
    With ``wait``, it returns only once the run has counted every episode of
    each kind (other clients' included), asking again every ``EVAL_POLL_S``:
    an episode held by a client that went silent is given out again after a
    while, and this client runs it."""
    for mode, wanted in (("test", due.episodes), ("teacher", due.teacher_episodes)):
        if not wanted:
            continue
        while True:
            with Session(url, run_id, f"{name}-{mode}", mode=mode, credentials=credentials) as s:
                if not s.eval_episode:
                    # A server that gives out no episodes (one older than
                    # EnvReply.eval_episode): the rest from its count, as then.
                    done = min(_counted(s.eval, mode), wanted)
                    first = None if seed is None else seed + done
                    act = teacher if mode == "teacher" else None
                    episodes(eval_env, s, wanted - done, seed=first, cost_key=cost_key, teacher=act)
                    break
                while s.eval.step == due.step and s.eval_episode and s.eval_episode[0] >= 0:
                    k = s.eval_episode[0]
                    try:
                        episodes(
                            eval_env,
                            s,
                            1,
                            seed=None if seed is None else seed + k,
                            cost_key=cost_key,
                            teacher=teacher if mode == "teacher" else None,
                        )
                    except SessionLost:
                        # The server restarted: the reopened session says which
                        # episode to run now (this one is cut, not scored).
                        continue
                now = s.eval
            if not wait or now.step != due.step or _counted(now, mode) >= wanted:
                break
            time.sleep(EVAL_POLL_S)


#: How often a client waiting for other clients' test episodes asks again (s).
EVAL_POLL_S = 0.5
#: How often a training client looks again for episodes of an evaluation that
#: is still short of them (s): one held by a client that went silent is given
#: out again after a while.
EVAL_RETRY_S = 1.0


def _counted(due: EvalDue, mode: str) -> int:
    """The test episodes of the session kind ``mode`` the run has counted for ``due``."""
    return due.episodes_in if mode == "test" else due.teacher_episodes_in


def _short(due: EvalDue) -> bool:
    """The run still waits for episodes of evaluation ``due``."""
    return due.episodes_in < due.episodes or due.teacher_episodes_in < due.teacher_episodes


def _eval_env_of(env):
    import gymnasium

    if env.spec is None:
        raise ValueError("the run asks for test episodes: pass eval_env (this env has no spec to copy)")
    return gymnasium.make(env.spec)


def run(
    env,
    session: Session,
    steps: int | None,
    seed: int | None = None,
    cost_key: str = "cost",
    teacher: TeacherFn | None = None,
    eval_env=None,
    eval_seed: int | None = 1_000_000,
    url: str | None = None,
) -> Episodes:
    """Steps ``env`` with the session's actions (scaled to the env's bounds)
    ``steps`` times, or (``steps=None``) until the run's final evaluation is
    in. The cost of a step is ``info[cost_key]`` (0 without it);
    ``teacher(obs) -> action in [-1, 1]``, when given, is the client's own
    teacher, sent with each state. When the run asks for an evaluation (a
    remote task), its test episodes run on ``eval_env`` (default: a copy of
    ``env`` from its spec) through sessions at ``url`` (default: the
    session's), seeded from ``eval_seed``. A reconnect that finds the session
    gone (:class:`SessionLost`: the server restarted) cuts the episode there
    and starts a new one from a reset."""
    low, high = _bounds(env)
    done = Episodes()
    ret, length, takeovers = 0.0, 0, 0
    obs, _ = env.reset(seed=seed)
    act = (lambda o: None) if teacher is None else teacher
    action: Action = session.reset(obs, teacher_action=act(obs))
    taken = 0
    # When this client last ran its part of an evaluation (by the evaluation's step).
    tried: dict[int, float] = {}
    while steps is None or taken < steps:
        due = session.eval
        if due.run_finished:
            done.finished = True
            break
        if (
            due.step
            and (due.step not in tried or _short(due))
            and time.monotonic() - tried.get(due.step, float("-inf")) >= EVAL_RETRY_S
        ):
            if eval_env is None:
                eval_env = _eval_env_of(env)
            # The final evaluation is waited for: the run ends with it.
            evaluate(
                eval_env,
                url or session.url,
                session.run_id,
                session.name,
                due,
                eval_seed,
                cost_key,
                teacher,
                session.credentials,
                wait=due.final_eval,
            )
            tried[due.step] = time.monotonic()
            if due.step not in done.evaluations:
                done.evaluations.append(due.step)
            if due.final_eval:
                done.finished = True
                break
        obs, reward, terminated, truncated, info = env.step(action.scaled(low, high))
        taken += 1
        ret += float(reward)
        length += 1
        takeovers += int(action.takeover)
        cost = float(info.get(cost_key, 0.0))
        try:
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
        except SessionLost:
            # The server restarted (or dropped the idle session): the episode is
            # cut there, and a new one starts from a reset.
            ret, length, takeovers = 0.0, 0, 0
            obs, _ = env.reset()
            next_action = session.reset(obs, teacher_action=act(obs))
        if next_action is None:
            raise RuntimeError("the server gave no action for a state that needs one")
        action = next_action
    return done


def train(
    env,
    url: str,
    run_id: str,
    steps: int | None = None,
    name: str = "gym",
    connect_timeout: float = 30.0,
    credentials: Credentials | None = None,
    **kwargs,
) -> Episodes:
    """Trains run ``run_id`` at ``url`` on ``env`` through the session ``name``
    (resumed if the server holds it): ``steps`` env steps, or until the run's
    final evaluation is in (``steps=None``, for a remote task), running the
    evaluations it asks for on the way (see :func:`run`); ``credentials`` for a
    server with ``[security]``."""
    with Session(url, run_id, name, connect_timeout=connect_timeout, credentials=credentials) as session:
        return run(env, session, steps, url=url, **kwargs)
