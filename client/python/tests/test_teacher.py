"""A Python external teacher guards the run over Teacher.Connect, then stops:
the run's fallback drives within the deadline."""

from __future__ import annotations

import time

import numpy as np

import ts2c

from conftest import Server


def test_a_python_teacher_answers_then_stops_and_the_fallback_drives(tmp_path):
    server = Server(tmp_path, "py-teacher")
    try:
        teacher = ts2c.serve_teacher(lambda obs: np.full((len(obs), 1), 0.75), server.url, "constant")
        with ts2c.Session(server.url, server.run_id, "teacher-probe") as s:
            # The teacher's action at each state is the Python teacher's once it is connected.
            deadline = time.monotonic() + 20
            action = s.reset([1.0, 0.0, 0.0])
            while action.teacher_action[0] != 0.75:
                assert time.monotonic() < deadline, f"the Python teacher never answered: {action}"
                action = s.reset([1.0, 0.0, 0.0])
            assert teacher.answered > 0
            teacher.stop()
            # Gone: the run's own teacher (the fallback) answers instead, within the deadline
            # (pendulum-ts2c: 50 ms) of each query.
            start = time.monotonic()
            action = s.reset([1.0, 0.0, 0.0])
            while action.teacher_action[0] == 0.75:
                assert time.monotonic() - start < 10, f"no fallback: {action}"
                action = s.reset([1.0, 0.0, 0.0])
            timed = time.monotonic()
            action = s.reset([1.0, 0.0, 0.0])
            assert action.teacher_action[0] != 0.75
            assert time.monotonic() - timed < 1.0

    finally:
        server.stop()
