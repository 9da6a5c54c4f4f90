"""Shared test doubles and helpers for the service tests."""

from __future__ import annotations

import asyncio
import socket
from typing import Any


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


class FakePool:
    """A ready pool that answers (or fails, or waits) on demand and records every job."""

    def __init__(self, result: Any = None, exc: Exception | None = None, delay: float = 0.0,
                 ready: bool = True) -> None:
        self.result, self.exc, self.delay, self.ready = result, exc, delay, ready
        self.jobs: list[tuple[str, dict[str, Any]]] = []
        self.cancelled = 0

    async def start(self) -> None:
        await asyncio.sleep(0)

    async def submit(self, kind: str, payload: dict[str, Any]) -> dict[str, Any]:
        self.jobs.append((kind, payload))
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

    def worker_pids(self) -> list[int]:
        return []
