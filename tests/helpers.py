"""Shared test doubles and helpers for the service tests."""

from __future__ import annotations

import asyncio
import socket
import subprocess
import time
from typing import Any

import httpx
import pytest


async def started(pool: Any) -> None:
    """Start ``pool`` and wait until its workers are ready (a pool test's first step)."""
    await pool.start()
    while not pool.ready:
        await asyncio.sleep(0.05)


def free_port(ports: range) -> int | None:
    """The first port of ``ports`` free on 127.0.0.1 (None if all are taken)."""
    for port in ports:
        with socket.socket() as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
            return port
    return None


def wait_ready(url: str, proc: subprocess.Popen[bytes], seconds: float, *,
               poll: float = 0.5) -> None:
    """Wait until ``GET url/readyz`` is 200; fail the test (and kill ``proc``) if the server
    exits first or is not ready within ``seconds``, with its stderr tail if it was captured."""
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        try:
            if httpx.get(f"{url}/readyz", timeout=2).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        if proc.poll() is not None:
            break
        time.sleep(poll)
    exited = proc.poll() is not None
    proc.kill()
    err = proc.communicate()[1]  # reaps it; None unless stderr was a pipe
    tail = err.decode(errors="replace")[-2000:] if err else ""
    pytest.fail(("the server exited before it was ready" if exited else
                 f"the server was not ready within {seconds:g} s") + (f": {tail}" if tail else ""))


class FakePool:
    """A ready pool that answers (or fails, or waits) on demand and records every job."""

    def __init__(self, result: Any = None, exc: Exception | None = None, delay: float = 0.0,
                 ready: bool = True) -> None:
        self.result, self.exc, self.delay, self.ready = result, exc, delay, ready
        self.jobs: list[tuple[str, dict[str, Any]]] = []
        self.costs: list[tuple[float | None, float | None]] = []  # (estimate, limit) per job
        self.cancelled = 0
        self.pace_prior: float | None = None  # what the start-up measured, once it has

    async def start(self) -> None:
        await asyncio.sleep(0)

    async def submit(self, kind: str, payload: dict[str, Any], estimate: float | None = None,
                     limit: float | None = None) -> dict[str, Any]:
        self.jobs.append((kind, payload))
        self.costs.append((estimate, limit))
        if self.exc is not None:
            raise self.exc
        try:
            await asyncio.sleep(self.delay)
        except asyncio.CancelledError:
            self.cancelled += 1
            raise
        r = self.result
        return dict(r(kind, payload) if callable(r) else (r or {"ok": 1}))

    async def stop(self) -> None:
        await asyncio.sleep(0)

    def depth(self) -> int:
        return 0

    def pace(self) -> float:
        return 1.0

    def set_pace_prior(self, pace: float) -> None:
        self.pace_prior = pace

    def worker_pids(self) -> list[int]:
        return []
