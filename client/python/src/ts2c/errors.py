"""Typed errors carrying the server's gRPC status code and message."""

from __future__ import annotations

import grpc


class Ts2cError(Exception):
    """A ts2c server refused a request or could not answer it.

    ``code`` is the gRPC status code (``grpc.StatusCode``), ``message`` the
    server's message, as a Rust client would see them.
    """

    code: grpc.StatusCode = grpc.StatusCode.UNKNOWN

    def __init__(self, message: str, code: grpc.StatusCode | None = None):
        super().__init__(message)
        self.message = message
        if code is not None:
            self.code = code

    def __str__(self) -> str:
        return f"{self.code.name}: {self.message}"


class InvalidArgument(Ts2cError):
    """Malformed input: wrong lengths, NaN or infinite values, out-of-range actions."""

    code = grpc.StatusCode.INVALID_ARGUMENT


class NotFound(Ts2cError):
    """An unknown run id or env id."""

    code = grpc.StatusCode.NOT_FOUND


class FailedPrecondition(Ts2cError):
    """A request that does not fit the session's state (a step before the env's reset)."""

    code = grpc.StatusCode.FAILED_PRECONDITION


class OutOfOrder(Ts2cError):
    """A tick out of order (ABORTED): the message says which tick to send."""

    code = grpc.StatusCode.ABORTED


class SessionLost(OutOfOrder):
    """The server holds the session at an earlier tick than this client's (it
    restarted, say with ``ts2c train --resume``, or dropped the session after it
    idled): the actions it gave for the envs' current states are gone. Reset
    the envs (their episodes are cut) and go on; :func:`ts2c.run` does so."""


class ResourceExhausted(Ts2cError):
    """Too large a request, or too many sessions open."""

    code = grpc.StatusCode.RESOURCE_EXHAUSTED


class Unavailable(Ts2cError):
    """The server is not reachable, or is stopping."""

    code = grpc.StatusCode.UNAVAILABLE


class DeadlineExceeded(Ts2cError):
    """The server could not answer in time (its arbiter or learner was late) and
    went on doing so after the session's retries."""

    code = grpc.StatusCode.DEADLINE_EXCEEDED


class Unauthenticated(Ts2cError):
    """The server requires a bearer token (``[security]``) and got none, or another one."""

    code = grpc.StatusCode.UNAUTHENTICATED


_BY_CODE = {
    cls.code: cls
    for cls in (
        InvalidArgument,
        NotFound,
        FailedPrecondition,
        OutOfOrder,
        ResourceExhausted,
        Unavailable,
        DeadlineExceeded,
        Unauthenticated,
    )
}


def from_rpc_error(e: grpc.RpcError) -> Ts2cError:
    """The typed error for a failed call."""
    code = e.code() if hasattr(e, "code") else grpc.StatusCode.UNKNOWN
    message = e.details() if hasattr(e, "details") else str(e)
    cls = _BY_CODE.get(code, Ts2cError)
    return cls(message or "", code)
