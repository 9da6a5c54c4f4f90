"""Stand-ins for the solver worker's job loop (``app.pool._worker_main``), for pool tests.

They answer at once instead of building solvers, so the pool's process handling (time limits,
cancellation, process groups, scratch folders, shutdown) can be tested in seconds.
"""

from __future__ import annotations

import os
import subprocess
import time
from multiprocessing.connection import Connection


def sleepy_worker(conn: Connection) -> None:
    """Ready at once. Jobs: ``spawn`` starts a long-lived child (like CasADi's gcc) and reports
    its pid and the worker's cwd; anything else sleeps ``payload["seconds"]``, or 60 s for a
    plan that sets ``part.misalignment`` (a live server's slow request), else 0 s."""
    conn.send(("ready", os.getpid()))
    children = []
    while True:
        try:
            kind, payload = conn.recv()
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
