"""An environment session over ``Env.Run``: the client steps its own envs, the
server proposes the student's action, asks the arbiter whether the teacher
takes over, and stores the transitions.

One :class:`Session` is one named session of a run. It survives lost
connections and late decisions: on a broken stream, or a tick the server
refused because its arbiter answered too late, it reopens the session under
the same name and sends its last tick again, which the server answers
unchanged and never stores twice. A refused request raises a
:class:`~ts2c.errors.Ts2cError` with the server's status and message; the
next call reopens the session and goes on.
"""

from __future__ import annotations

import queue
import time
from dataclasses import dataclass
from typing import Iterable, Iterator, Sequence

import grpc
import numpy as np

from .credentials import Credentials, make_channel
from .errors import OutOfOrder, SessionLost, Ts2cError, Unavailable, from_rpc_error
from .v1 import ts2c_pb2 as pb
from .v1 import ts2c_pb2_grpc as pb_grpc

#: Status codes after which the stream is reopened and the tick sent again: a
#: lost connection, and a tick the server could not decide in time, which it
#: refuses without applying (DEADLINE_EXCEEDED: the arbiter's answer came late,
#: on a machine stalled or overloaded), so the same tick is safe to send again.
_RECONNECT_CODES = (
    grpc.StatusCode.UNAVAILABLE,
    grpc.StatusCode.CANCELLED,
    grpc.StatusCode.DEADLINE_EXCEEDED,
)

_MODES = {"train": pb.ENV_MODE_TRAIN, "test": pb.ENV_MODE_TEST, "teacher": pb.ENV_MODE_TEACHER}


@dataclass(frozen=True)
class EvalDue:
    """The evaluation the run waits for (remote tasks, whose envs only the
    clients have): ``episodes`` test episodes of the student (a session in
    ``mode="test"``), then ``teacher_episodes`` of the teacher
    (``mode="teacher"``). ``step`` 0: none due."""

    step: int = 0
    episodes: int = 0
    teacher_episodes: int = 0
    #: The final evaluation: the run ends once it is in.
    final_eval: bool = False
    #: The run is finished and its report written.
    run_finished: bool = False
    #: The student's and the teacher's test episodes counted so far (which
    #: episode a test session's env runs next is its ``eval_episode``).
    episodes_in: int = 0
    teacher_episodes_in: int = 0

    @staticmethod
    def from_pb(d: pb.EvalDue) -> "EvalDue":
        return EvalDue(
            d.step,
            d.episodes,
            d.teacher_episodes,
            d.final_eval,
            d.run_finished,
            d.episodes_in,
            d.teacher_episodes_in,
        )


@dataclass
class Action:
    """The server's answer for one env: the action to apply and why."""

    env_id: int
    #: The behaviour action in [-1, 1] (the teacher's where it took over).
    action: np.ndarray
    #: The teacher took over at this state.
    takeover: bool
    #: What decided: ``student``, ``value_gap``, ``uncertainty``, ``warmup``, ...
    reason: str
    #: The teacher's action (empty in test mode).
    teacher_action: np.ndarray
    #: The student's proposal.
    student_action: np.ndarray
    #: ``mean_i[Q_i(s, a_t) - Q_i(s, a_s)]`` (0 where the rule does not compute it).
    mean_dq: float = 0.0
    #: ``var_i Q_i(s, a_s)``.
    q_student_var: float = 0.0

    def scaled(self, low: np.ndarray, high: np.ndarray) -> np.ndarray:
        """The action mapped from [-1, 1] to the env's bounds ``[low, high]``."""
        low = np.asarray(low, dtype=np.float32)
        high = np.asarray(high, dtype=np.float32)
        return low + (self.action + 1.0) * 0.5 * (high - low)


@dataclass
class Report:
    """One env's part of a tick: its reset, or the outcome of the action it was given."""

    env_id: int
    #: Reset: the first observation. Step: the observation after the action (s').
    obs: Sequence[float]
    reward: float = 0.0
    cost: float = 0.0
    terminated: bool = False
    truncated: bool = False
    reset: bool = False
    #: A step that ended the episode with the env reset at once: the next first observation.
    reset_obs: Sequence[float] | None = None
    #: The client's own teacher's action at the new state, in [-1, 1].
    teacher_action: Sequence[float] | None = None

    def to_pb(self) -> pb.EnvReport:
        return pb.EnvReport(
            env_id=self.env_id,
            reset=self.reset,
            obs=_floats(self.obs),
            reward=float(self.reward),
            cost=float(self.cost),
            terminated=bool(self.terminated),
            truncated=bool(self.truncated),
            reset_obs=_floats(self.reset_obs) if self.reset_obs is not None else [],
            teacher_action=_floats(self.teacher_action) if self.teacher_action is not None else [],
        )


def _floats(values: Iterable[float]) -> list[float]:
    return [float(v) for v in np.asarray(values, dtype=np.float32).ravel()]


@dataclass
class _Stream:
    requests: "queue.Queue[pb.EnvRequest | None]"
    responses: Iterator[pb.EnvReply]


class Session:
    """A named session of run ``run_id`` at ``url`` with ``num_envs`` envs.

    ``mode="test"`` runs test episodes: the student's deterministic action, no
    teacher, nothing stored; ``mode="teacher"`` the teacher's test episodes
    (the hosted policy teacher's action, or the ``teacher_action`` the client
    sends). ``connect_timeout`` bounds the wait for the
    server; ``reconnects`` how often a broken stream is reopened per call
    (waiting 0.1 s, doubling to 5 s, in between); ``credentials`` the TLS
    material and token of a server with ``[security]``.
    """

    def __init__(
        self,
        url: str,
        run_id: str,
        name: str,
        num_envs: int = 1,
        mode: str = "train",
        connect_timeout: float = 30.0,
        reconnects: int = 8,
        credentials: Credentials | None = None,
    ):
        if mode not in _MODES:
            raise ValueError(f"mode must be one of {sorted(_MODES)}, not {mode!r}")
        self.url = url
        self.run_id = run_id
        self.name = name
        self.num_envs = num_envs
        self.mode = mode
        self.reconnects = reconnects
        #: What the session's channel presents (evaluation sessions reuse it).
        self.credentials = credentials
        self._channel = make_channel(url, credentials)
        try:
            grpc.channel_ready_future(self._channel).result(timeout=connect_timeout)
        except grpc.FutureTimeoutError as e:
            self._channel.close()
            raise Unavailable(f"no ts2c server at {url} within {connect_timeout} s") from e
        self._stub = pb_grpc.EnvStub(self._channel)
        self._stream: _Stream | None = None
        #: The id the session's transitions carry on the learner.
        self.worker_id = ""
        #: The last tick the server answered (0 before the first).
        self.last_tick = 0
        #: The policy version of the last answer.
        self.policy_version = 0
        #: The last answer was decided in warmup.
        self.warmup = False
        #: The evaluation the run waits for, as of the last answer.
        self.eval = EvalDue()
        #: A test or teacher session's envs (by env_id): the episode of that
        #: evaluation each runs next (seed it with the first eval seed plus
        #: it), -1 where none is left; the server gives clients evaluating
        #: side by side different ones. Empty in a training session.
        self.eval_episode: tuple[int, ...] = ()
        self._call(lambda: None)

    # -- one env -------------------------------------------------------------

    def reset(self, obs: Sequence[float], env_id: int = 0, teacher_action=None) -> Action:
        """Env ``env_id`` was reset to ``obs``: the action to apply there."""
        (action,) = self.tick([Report(env_id, obs, reset=True, teacher_action=teacher_action)])
        if action is None:
            raise Ts2cError(f"the server gave no action for the reset of env {env_id}")
        return action

    def step(
        self,
        obs: Sequence[float],
        reward: float,
        terminated: bool,
        truncated: bool,
        cost: float = 0.0,
        env_id: int = 0,
        reset_obs: Sequence[float] | None = None,
        teacher_action=None,
    ) -> Action | None:
        """Env ``env_id`` applied its action and reached ``obs``: the next action,
        or ``None`` when the episode ended and no ``reset_obs`` was given (call
        :meth:`reset` next)."""
        report = Report(env_id, obs, reward, cost, terminated, truncated, False, reset_obs, teacher_action)
        return self.tick([report])[0]

    # -- many envs -----------------------------------------------------------

    def tick(self, reports: Sequence[Report]) -> list[Action | None]:
        """One tick of some or all envs; one answer per report, in order."""
        number = self.last_tick + 1
        request = pb.EnvRequest(tick=pb.EnvTick(tick=number, envs=[r.to_pb() for r in reports]))
        reply = self._call(lambda: self._send(self._checked(request, number)))
        self.last_tick = reply.tick
        self.policy_version = reply.policy_version
        self.warmup = reply.warmup
        self.eval = EvalDue.from_pb(reply.eval)
        self.eval_episode = tuple(reply.eval_episode)
        return [_action(a) for a in reply.envs]

    def close(self) -> None:
        """Ends the stream (the server keeps the session for a later reopen)."""
        self._drop_stream()
        self._channel.close()

    def __enter__(self) -> "Session":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- the stream ----------------------------------------------------------

    def _call(self, fn):
        """Runs ``fn`` on an open stream, reopening it after a lost connection."""
        wait = 0.1
        for attempt in range(self.reconnects + 1):
            try:
                if self._stream is None:
                    self._open_stream()
                return fn()
            except grpc.RpcError as e:
                self._drop_stream()
                if e.code() in _RECONNECT_CODES and attempt < self.reconnects:
                    time.sleep(wait)
                    wait = min(wait * 2, 5.0)
                    continue
                raise from_rpc_error(e) from None
            except _StreamEnded:
                self._drop_stream()
                if attempt < self.reconnects:
                    time.sleep(wait)
                    wait = min(wait * 2, 5.0)
                    continue
                raise Unavailable("the server ended the session's stream") from None
        raise Ts2cError("unreachable")

    def _open_stream(self) -> pb.EnvReply:
        requests: queue.Queue = queue.Queue()
        requests.put(
            pb.EnvRequest(
                open=pb.EnvOpen(
                    run_id=self.run_id,
                    session=self.name,
                    num_envs=self.num_envs,
                    mode=_MODES[self.mode],
                )
            )
        )
        responses = self._stub.Run(iter(requests.get, None))
        self._stream = _Stream(requests, responses)
        opened = self._next()
        self.worker_id = opened.worker_id
        self.last_tick = opened.tick
        self.eval = EvalDue.from_pb(opened.eval)
        self.eval_episode = tuple(opened.eval_episode)
        return opened

    def _checked(self, request: pb.EnvRequest, number: int) -> pb.EnvRequest:
        """``request`` (tick ``number``) if the server's session can take it
        after a reopen: at tick ``number - 1`` (not applied yet) or ``number``
        (applied, answered again)."""
        if self.last_tick < number - 1:
            raise SessionLost(
                f"the server holds session {self.name!r} at tick {self.last_tick}, not "
                f"{number - 1}: it restarted or dropped the session; reset the envs "
                "(their episodes are cut) and go on"
            )
        if self.last_tick > number:
            raise OutOfOrder(
                f"session {self.name!r} is at tick {self.last_tick}, past this client's "
                f"{number}: another client drives it"
            )
        return request

    def _send(self, request: pb.EnvRequest) -> pb.EnvReply:
        if self._stream is None:
            raise _StreamEnded()
        self._stream.requests.put(request)
        return self._next()

    def _next(self) -> pb.EnvReply:
        if self._stream is None:
            raise _StreamEnded()
        try:
            return next(self._stream.responses)
        except StopIteration:
            raise _StreamEnded() from None

    def _drop_stream(self) -> None:
        if self._stream is not None:
            self._stream.requests.put(None)
            cancel = getattr(self._stream.responses, "cancel", None)
            if cancel is not None:
                cancel()
            self._stream = None


class _StreamEnded(Exception):
    pass


def _action(a: pb.EnvAction) -> Action | None:
    if not a.action:
        return None
    d = a.decision
    return Action(
        env_id=a.env_id,
        action=np.asarray(a.action, dtype=np.float32),
        takeover=d.takeover,
        reason=d.reason,
        teacher_action=np.asarray(d.teacher_action, dtype=np.float32),
        student_action=np.asarray(a.student_action, dtype=np.float32),
        mean_dq=d.mean_dq,
        q_student_var=d.q_student_var,
    )
