"""Stand-ins for the solver worker's job loop (``app.pool._worker_main``), for pool tests.

They answer at once instead of building solvers, so the pool's process handling (time limits,
cancellation, process groups, scratch folders, shutdown) can be tested in seconds.
"""

from __future__ import annotations

import os
import subprocess
import time
from multiprocessing.connection import Connection
from typing import Any

from solver import budget
from solver.errors import Stopped


def sleepy_worker(conn: Connection, stop: Any = None) -> None:
    """Ready at once; deaf to its time limit and to ``stop``, like a job stuck in one step.
    Jobs: ``spawn`` starts a long-lived child (like CasADi's gcc) and reports
    its pid and the worker's cwd; anything else sleeps ``payload["seconds"]``, or 60 s for a
    plan that sets ``part.misalignment`` (a live server's slow request), else 0 s."""
    conn.send(("ready", os.getpid()))
    children = []
    while True:
        try:
            kind, payload, *_ = conn.recv()
        except (EOFError, OSError):
            return
        if kind == "spawn":
            child = subprocess.Popen(["sleep", "600"])
            children.append(child)
            conn.send(("result", {"child": child.pid, "cwd": os.getcwd(), "pid": os.getpid()}))
            continue
        part = payload.get("part") or {}
        seconds = float(payload.get("seconds", 60 if part.get("misalignment") else 0))
        time.sleep(seconds)
        conn.send(("result", {"slept": seconds}))


def polite_worker(conn: Connection, stop: Any) -> None:
    """Ready at once. Jobs sleep ``payload["seconds"]`` in 10 ms steps as a solver job does its
    steps: under :func:`solver.budget.time_limit` (the job's limit and the pool's ``stop``),
    answering a stop as :func:`app.jobs.run` does (``{"error": code, ...}``)."""
    conn.send(("ready", os.getpid()))
    while True:
        try:
            _, payload, seconds = conn.recv()
        except (EOFError, OSError):
            return
        try:
            with budget.time_limit(seconds, stop.is_set):
                end = time.monotonic() + float(payload.get("seconds", 0))
                while time.monotonic() < end:
                    budget.check()
                    time.sleep(0.01)
            answer: dict[str, Any] = {"slept": payload.get("seconds", 0), "pid": os.getpid()}
        except Stopped as exc:
            answer = {"error": exc.code, "message": exc.message, "loc": []}
        conn.send(("result", answer))


def slow_start_worker(conn: Connection, stop: Any = None) -> None:
    """:func:`sleepy_worker`, ready only after 1 s (a worker building its solvers)."""
    time.sleep(1.0)
    sleepy_worker(conn, stop)
