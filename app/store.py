"""Batches and their results in an embedded SQLite database (one file under the data directory).

Every finished hole is committed on its own, so a server killed at any moment (SIGKILL
included) loses at most the holes that were being solved: a hole in flight is still
``pending`` in the database, so the next start plans it again. WAL journaling: readers (GET)
do not block the writer, and a process crash loses no committed transaction.
"""

from __future__ import annotations

import json
import os
import sqlite3
import threading
import time
import uuid
import zlib
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

DB_NAME = "batches.sqlite3"
PLAN_COMPRESSION = 6  # zlib level of the stored plans (a plan's JSON shrinks ~4x)

_SCHEMA = """
CREATE TABLE IF NOT EXISTS batches (
    id TEXT PRIMARY KEY,
    created REAL NOT NULL,
    state TEXT NOT NULL,          -- running, done, cancelled
    executor TEXT NOT NULL,
    request TEXT NOT NULL         -- the batch request, JSON
);
CREATE TABLE IF NOT EXISTS holes (
    batch TEXT NOT NULL REFERENCES batches(id),
    k INTEGER NOT NULL,
    x REAL NOT NULL,
    y REAL NOT NULL,
    payload TEXT NOT NULL,        -- the hole's plan request, JSON
    state TEXT NOT NULL,          -- pending, done, error, cancelled
    row TEXT,                     -- the summary row, JSON (done or error)
    plan BLOB,                    -- the full plan response, zlib-compressed JSON
    finished REAL,
    PRIMARY KEY (batch, k)
);
CREATE INDEX IF NOT EXISTS pending ON holes (state, batch, k);
"""


@dataclass(frozen=True)
class BatchInfo:
    """A batch's header and counts."""

    id: str
    created: float
    state: str
    executor: str
    total: int
    done: int
    failed: int
    pending: int


@dataclass(frozen=True)
class Hole:
    """A hole waiting to be planned."""

    batch: str
    k: int
    payload: dict[str, Any]


class BatchStore:
    """The batch database. Thread-safe: one connection behind a lock (every call is a short
    transaction; the event loop calls it directly)."""

    def __init__(self, directory: str) -> None:
        os.makedirs(directory, exist_ok=True)
        self.path = os.path.join(directory, DB_NAME)
        self._lock = threading.Lock()
        self._db = sqlite3.connect(self.path, check_same_thread=False, isolation_level=None)
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=NORMAL")  # WAL: durable across a process crash
        self._db.executescript(_SCHEMA)

    @contextmanager
    def _tx(self) -> Iterator[sqlite3.Connection]:
        with self._lock:
            self._db.execute("BEGIN IMMEDIATE")
            try:
                yield self._db
            except BaseException:
                self._db.execute("ROLLBACK")
                raise
            self._db.execute("COMMIT")

    def close(self) -> None:
        with self._lock:
            self._db.close()

    def create(self, request: dict[str, Any], holes: list[tuple[float, float, dict[str, Any]]],
               executor: str) -> str:
        """Store a new batch with its holes (x m, y m, plan request), all pending; its id."""
        batch = uuid.uuid4().hex
        with self._tx() as db:
            db.execute("INSERT INTO batches VALUES (?, ?, 'running', ?, ?)",
                       (batch, time.time(), executor, json.dumps(request)))
            db.executemany(
                "INSERT INTO holes (batch, k, x, y, payload, state) VALUES (?, ?, ?, ?, ?, "
                "'pending')", ((batch, k, x, y, json.dumps(p)) for k, (x, y, p) in
                               enumerate(holes)))
        return batch

    def pending_count(self) -> int:
        with self._lock:
            return int(self._db.execute(
                "SELECT COUNT(*) FROM holes WHERE state = 'pending'").fetchone()[0])

    def next_pending(self, batch: str, skip: set[int], limit: int) -> list[Hole]:
        """Up to ``limit`` pending holes of ``batch`` in order, not in ``skip`` (in flight)."""
        with self._lock:
            rows = self._db.execute(
                "SELECT k, payload FROM holes WHERE batch = ? AND state = 'pending' "
                "ORDER BY k LIMIT ?", (batch, limit + len(skip))).fetchall()
        return [Hole(batch, k, json.loads(p)) for k, p in rows if k not in skip][:limit]

    def running(self) -> list[str]:
        """Ids of the batches with pending holes, oldest first."""
        with self._lock:
            return [r[0] for r in self._db.execute(
                "SELECT id FROM batches WHERE state = 'running' ORDER BY created")]

    def finish(self, batch: str, k: int, state: str, row: dict[str, Any],
               plan: bytes | None) -> None:
        """Record hole k's result (``state`` done or error), committed at once; the batch is
        done when it was the last pending hole. A cancelled hole keeps its state."""
        blob = zlib.compress(plan, PLAN_COMPRESSION) if plan is not None else None
        with self._tx() as db:
            db.execute("UPDATE holes SET state = ?, row = ?, plan = ?, finished = ? "
                       "WHERE batch = ? AND k = ? AND state = 'pending'",
                       (state, json.dumps(row), blob, time.time(), batch, k))
            left = db.execute("SELECT COUNT(*) FROM holes WHERE batch = ? AND state = "
                              "'pending'", (batch,)).fetchone()[0]
            if left == 0:
                db.execute("UPDATE batches SET state = 'done' WHERE id = ? AND state = "
                           "'running'", (batch,))

    def cancel(self, batch: str) -> bool:
        """Cancel the pending holes of ``batch`` (finished ones stay); False if unknown."""
        with self._tx() as db:
            if db.execute("SELECT 1 FROM batches WHERE id = ?", (batch,)).fetchone() is None:
                return False
            db.execute("UPDATE holes SET state = 'cancelled' WHERE batch = ? AND state = "
                       "'pending'", (batch,))
            db.execute("UPDATE batches SET state = 'cancelled' WHERE id = ? AND state = "
                       "'running'", (batch,))
        return True

    def info(self, batch: str) -> BatchInfo | None:
        with self._lock:
            head = self._db.execute("SELECT created, state, executor FROM batches WHERE "
                                    "id = ?", (batch,)).fetchone()
            if head is None:
                return None
            counts = dict(self._db.execute(
                "SELECT state, COUNT(*) FROM holes WHERE batch = ? GROUP BY state",
                (batch,)).fetchall())
        total = sum(counts.values())
        finished = counts.get("done", 0) + counts.get("error", 0)
        return BatchInfo(batch, head[0], head[1], head[2], total, finished,
                         counts.get("error", 0), counts.get("pending", 0))

    def rows(self, batch: str) -> list[tuple[int, float, float, str, dict[str, Any] | None]]:
        """(k, x, y, state, summary row or None) of every hole, in order."""
        with self._lock:
            rows = self._db.execute("SELECT k, x, y, state, row FROM holes WHERE batch = ? "
                                    "ORDER BY k", (batch,)).fetchall()
        return [(k, x, y, s, json.loads(r) if r else None) for k, x, y, s, r in rows]

    def plan(self, batch: str, k: int) -> tuple[str, bytes | None] | None:
        """(state, the plan's JSON) of hole k; None if there is no such hole."""
        with self._lock:
            row = self._db.execute("SELECT state, plan FROM holes WHERE batch = ? AND k = ?",
                                   (batch, k)).fetchone()
        if row is None:
            return None
        return row[0], zlib.decompress(row[1]) if row[1] is not None else None

    def purge(self, before: float) -> int:
        """Delete the batches that are not running and whose last hole finished (or that
        were created, if none did) before ``before`` (Unix time), with their holes; how many."""
        with self._tx() as db:
            old = [r[0] for r in db.execute(
                "SELECT b.id FROM batches b WHERE b.state != 'running' AND "
                "COALESCE((SELECT MAX(finished) FROM holes h WHERE h.batch = b.id), b.created)"
                " < ?", (before,))]
            for batch in old:
                db.execute("DELETE FROM holes WHERE batch = ?", (batch,))
                db.execute("DELETE FROM batches WHERE id = ?", (batch,))
        return len(old)

    def finished_times(self, batch: str, last: int) -> list[float]:
        """Finish times of the batch's ``last`` most recent holes (for its rate)."""
        with self._lock:
            return [r[0] for r in self._db.execute(
                "SELECT finished FROM holes WHERE batch = ? AND finished IS NOT NULL "
                "ORDER BY finished DESC LIMIT ?", (batch, last))]
