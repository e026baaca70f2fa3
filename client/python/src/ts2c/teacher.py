"""An external teacher over ``Teacher.Connect``: a Python function answers the
arbiter's queries (``[batch, obs_dim]`` observations -> ``[batch, act_dim]``
actions in [-1, 1]) within the run's deadline; where it is late or gone, the
run's fallback drives."""

from __future__ import annotations

import queue
import threading
import time
from typing import Callable

import grpc
import numpy as np

from .credentials import Credentials, make_channel
from .v1 import ts2c_pb2 as pb
from .v1 import ts2c_pb2_grpc as pb_grpc

TeacherFn = Callable[[np.ndarray], np.ndarray]


class ServedTeacher:
    """A teacher serving in a background thread until :meth:`stop`; it dials
    again (0.1 s doubling to 5 s) when its stream is lost."""

    def __init__(self, fn: TeacherFn, url: str, name: str, credentials: Credentials | None = None):
        self._fn = fn
        self._name = name
        self._channel = make_channel(url, credentials)
        self._stub = pb_grpc.TeacherStub(self._channel)
        self._stopped = threading.Event()
        self._call = None
        self._lock = threading.Lock()
        #: Queries answered so far.
        self.answered = 0
        #: The last error of a stream, if any.
        self.last_error: Exception | None = None
        self._thread = threading.Thread(target=self._serve, name=f"ts2c-teacher-{name}", daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        wait = 0.1
        while not self._stopped.is_set():
            replies: queue.Queue = queue.Queue()
            replies.put(pb.TeacherReply(name=self._name))
            try:
                call = self._stub.Connect(iter(replies.get, None))
                with self._lock:
                    self._call = call
                for q in call:
                    obs = np.asarray(q.obs, dtype=np.float32).reshape(q.batch, q.obs_dim)
                    actions = np.asarray(self._fn(obs), dtype=np.float32).reshape(q.batch, -1)
                    replies.put(pb.TeacherReply(query_id=q.query_id, action=actions.ravel().tolist()))
                    self.answered += 1
                    wait = 0.1
            except grpc.RpcError as e:
                self.last_error = e
            except Exception as e:  # the teacher's own function failed: stop answering
                self.last_error = e
                replies.put(None)
                break
            replies.put(None)
            if self._stopped.wait(wait):
                break
            wait = min(wait * 2, 5.0)

    def stop(self) -> None:
        """Disconnects; the arbiter's fallback drives from the next query on."""
        self._stopped.set()
        with self._lock:
            if self._call is not None:
                self._call.cancel()
        self._thread.join(timeout=10)
        self._channel.close()


def serve_teacher(
    fn: TeacherFn, url: str, name: str = "python-teacher", credentials: Credentials | None = None
) -> ServedTeacher:
    """Serves ``fn`` as the external teacher of the run at ``url`` (in a
    background thread) and returns the handle that stops it."""
    return ServedTeacher(fn, url, name, credentials)
