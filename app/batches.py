"""Batches: many holes of one request, planned one by one on the service's pool or on a Dask
cluster, each result stored as it finishes (:mod:`app.store`).

The runner keeps at most ``concurrency`` holes in flight (by default one worker fewer than the
pool has, so an interactive ``POST /v1/plans`` always finds a worker or waits behind one job,
never behind a batch's thousands of holes), takes the running batches in turn (one batch
cannot starve another) and, after a restart, carries on with every hole not yet stored.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import os
import shutil
import tempfile
import time
from collections.abc import Callable
from typing import Any, Protocol

from distributed.diagnostics.plugin import WorkerPlugin

from app.convert import json_safe
from app.pool import WAIT_SMOOTHING, JobTimeout, Pool, PoolBusy, PoolNotReady, WorkerCrashed
from app.precheck import hole_cost, job_limit, plan_cost
from app.store import BatchStore, Hole
from schemas.batch import BatchRequest, finite_or_none
from schemas.plan import OptionsIn
from solver.errors import SolverError

log = logging.getLogger("scara_insert")

BATCH_RETRY = 1.0  # s: wait before a hole the pool turned away (busy, not ready) is tried again
BATCH_RETENTION = 7 * 86400.0  # s a finished or cancelled batch is kept (default)
BATCH_SWEEP_INTERVAL = 3600.0  # s between deletions of expired batches
ETA_WINDOW = 32  # most recent finished holes the rate (and ETA) is measured over


class Retry(Exception):
    """The executor cannot take the hole now; it stays pending."""


class Executor(Protocol):
    name: str

    async def start(self) -> None: ...
    async def plan(self, payload: dict[str, Any]) -> dict[str, Any]: ...
    async def stop(self) -> None: ...


def hole_estimate(payload: dict[str, Any], speed: float | None
                  ) -> tuple[float, float | None]:
    """A hole's estimated wall time on this machine (s) and the limit it is held to: twice
    that and 5 s, as every job (app.main), once the machine's ``speed`` factor is measured;
    None before (an estimate in the reference machine's seconds could cut holes short on a
    slower one, and the pool's solve timeout holds them then).

    A hole is held by that limit only, never by a budget that would make it optimise less:
    a plan cut short by time would depend on the machine and its load, and a batch gives the
    same plans on every pool and cluster. So a hole either gets the plan it gets everywhere,
    or, past its limit, the row's error ``timeout``, which says so.
    """
    try:
        cost = hole_cost(payload)
    except SolverError:  # the worker refuses it at once, with the row's error
        cost = plan_cost(OptionsIn.model_validate(payload.get("options", {})), cold=True)
    estimate = cost * (speed or 1.0)
    return estimate, job_limit(estimate) if speed is not None else None


class PoolExecutor:
    """Holes as jobs on the service's own worker pool; ``speed`` gives this machine's speed
    factor (None until the default plan at start-up has measured it)."""

    name = "pool"

    def __init__(self, pool: Callable[[], Pool],
                 speed: Callable[[], float | None] = lambda: None) -> None:
        self._pool = pool
        self._speed = speed

    async def start(self) -> None:
        return None

    async def plan(self, payload: dict[str, Any]) -> dict[str, Any]:
        estimate, limit = hole_estimate(payload, self._speed())
        try:
            result = await self._pool().submit("batch_plan", payload, estimate, limit)
        except (PoolBusy, PoolNotReady) as exc:
            raise Retry(str(exc)) from exc
        except JobTimeout as exc:
            return {"error": "timeout", "message": str(exc)}
        except WorkerCrashed as exc:
            return {"error": "worker_crashed", "message": str(exc)}
        if "pid" in result:
            result["worker"] = f"pool:{result['host']}:{result['pid']}"
        return result

    async def stop(self) -> None:
        return None


def dask_task(payload: dict[str, Any], seconds: float) -> dict[str, Any]:
    """A batch hole on a Dask worker (its solvers built once by :class:`SolverPlugin`)."""
    from distributed import get_worker

    from app import jobs

    result = jobs.run("batch_plan", payload, seconds)
    return result | {"worker": f"dask:{get_worker().address}"}


class SolverPlugin(WorkerPlugin):
    """Dask worker plugin: build the solvers once per worker process, before its first task.

    Run the workers with one thread each (``dask worker ADDR --nthreads 1``): a process's
    solvers take one job at a time (their lock would queue the others anyway).
    """

    name = "scara-insert-solvers"

    def setup(self, worker: Any) -> None:
        from app import fastclock, jobs

        # a worker started with LD_PRELOAD=$(scara-insert fast-clock) has it loaded: the
        # processes it starts (the JIT's compilers) get the system's clock(), as the pool's do
        fastclock.drop_ours()

        # CasADi's JIT writes its C sources to the working directory (solver.model): a worker
        # killed before its exit handlers would leave them wherever it was started, so it
        # works in a scratch folder of its own, as the pool's workers do
        self._scratch = tempfile.mkdtemp(prefix="scara_insert_dask_")
        os.chdir(self._scratch)
        jobs.prepare()

    def teardown(self, worker: Any) -> None:
        shutil.rmtree(getattr(self, "_scratch", ""), ignore_errors=True)


class DaskExecutor:
    """Holes as tasks on a Dask distributed cluster (``SCARA_INSERT_DASK_SCHEDULER``), each
    held to the sooner of ``timeout`` and its limit (:func:`hole_estimate`, with this
    machine's ``speed``: the cluster's workers are taken to be as fast)."""

    def __init__(self, address: str, timeout: float,
                 speed: Callable[[], float | None] = lambda: None) -> None:
        self.address = address
        self.name = f"dask:{address}"
        self._timeout = timeout
        self._speed = speed
        self._client: Any = None

    async def start(self) -> None:
        from distributed import Client

        self._client = await Client(self.address, asynchronous=True)
        await self._client.register_plugin(SolverPlugin())

    async def plan(self, payload: dict[str, Any]) -> dict[str, Any]:
        if self._client is None:
            raise Retry("the Dask client is not connected yet")
        _, limit = hole_estimate(payload, self._speed())
        seconds = self._timeout if limit is None else min(self._timeout, limit)
        future = self._client.submit(dask_task, payload, seconds, pure=False)
        try:
            return dict(await future)
        except asyncio.CancelledError:
            await future.cancel()
            raise
        except Exception as exc:  # the task raised on the worker, or the worker died
            return {"error": "worker_crashed", "message": f"{type(exc).__name__}: {exc}"}

    async def stop(self) -> None:
        if self._client is not None:
            await self._client.close()


def summary_row(k: int, x: float, y: float, result: dict[str, Any]) -> tuple[str, dict[str, Any]]:
    """The stored state and summary row (schemas.batch.BatchRow) of a hole's job result."""
    base = {"k": k, "x": x, "y": y, "worker": result.get("worker"),
            "seconds": finite_or_none(result.get("seconds"))}
    if "error" in result:
        return "error", base | {"state": "error", "error": {
            "error": result["error"], "message": result["message"]}}
    plan = result["plan"]
    v = plan["verification"]
    cs = ((plan.get("baselines") or {}).get("constant_speed") or {}).get("duration")
    speedup = cs / plan["duration"] if cs and plan["duration"] > 0 else None
    return "done", base | {
        "state": "done", "joint_angles": (plan.get("hole") or {}).get("joint_angles"),
        "status": plan["status"], "duration": plan["duration"],
        "total_duration": plan["total_duration"],
        "peak_contact_force": finite_or_none(v.get("peak_contact_force")),
        "bore_force_bound": finite_or_none(v.get("bore_force_bound")),
        "force_bound": finite_or_none(v.get("force_bound")), "speedup": speedup}


def expand(request: BatchRequest) -> list[tuple[float, float, dict[str, Any]]]:
    """(x, y, plan request) of every hole of ``request``."""
    return [(h.x, h.y, request.plan_request(h).model_dump(mode="json"))
            for h in request.hole_list()]


class QueueFull(Exception):
    """More holes would be pending than the service takes; ``retry_after`` (s) is when that
    many will have been planned, at the recent rate."""

    def __init__(self, message: str, retry_after: float) -> None:
        super().__init__(message)
        self.retry_after = retry_after


class BatchRunner:
    """Plans the stored batches' pending holes on ``executor``, ``concurrency`` at a time."""

    def __init__(self, store: BatchStore, executor: Executor, concurrency: int,
                 max_pending: int, retention: float = BATCH_RETENTION) -> None:
        self.store = store
        self.executor = executor
        self.concurrency = max(1, concurrency)
        self.max_pending = max_pending
        self.retention = retention
        # a hole's wall time, running mean (starts at a cold plan's estimate)
        self.hole_seconds = plan_cost(OptionsIn(), cold=True)
        self._flight: dict[tuple[str, int], asyncio.Task[None]] = {}
        self._wake = asyncio.Event()
        self._task: asyncio.Task[None] | None = None
        self._sweeper: asyncio.Task[None] | None = None
        self._turn = 0
        self._retry_at = 0.0

    async def start(self) -> None:
        await self.executor.start()
        self._task = asyncio.create_task(self._loop())
        self._sweeper = asyncio.create_task(self._sweep())

    async def _sweep(self) -> None:
        """Delete the batches that ended more than ``retention`` s ago, now and hourly."""
        while True:
            gone = await asyncio.to_thread(self.store.purge, time.time() - self.retention)
            if gone:
                log.info("old batches deleted", extra={"fields": {"batches": gone}})
            await asyncio.sleep(BATCH_SWEEP_INTERVAL)

    async def stop(self) -> None:
        """Stop dispatching and cancel the holes in flight (they stay pending: the next start
        plans them)."""
        for task in (self._task, self._sweeper):
            if task is not None:
                task.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await task
        for task in list(self._flight.values()):
            task.cancel()
        await asyncio.gather(*self._flight.values(), return_exceptions=True)
        await self.executor.stop()

    async def submit(self, request: BatchRequest) -> str:
        """Store a new batch and start it; its id. Raises QueueFull over ``max_pending``, with
        the time the holes ahead take to drain below it as ``retry_after``. The count is
        checked before anything is expanded; expanding and storing run on a thread."""
        count = request.hole_count()
        pending = await asyncio.to_thread(self.store.pending_count)
        excess = pending + count - self.max_pending
        if excess > 0:
            raise QueueFull(f"{pending} holes are pending; {count} more would exceed the "
                            f"limit of {self.max_pending}",
                            retry_after=excess * self.hole_seconds / self.concurrency)
        batch = await asyncio.to_thread(self._store, request)
        self._wake.set()
        return batch

    def _store(self, request: BatchRequest) -> str:
        return self.store.create(request.model_dump(mode="json"), expand(request),
                                 self.executor.name)

    def in_flight(self, batch: str) -> set[int]:
        """Indices of ``batch``'s holes being planned now."""
        return {k for (b, k) in list(self._flight) if b == batch}

    def cancel(self, batch: str) -> bool:
        """Cancel ``batch``'s pending holes and stop those in flight; finished ones stay."""
        if not self.store.cancel(batch):
            return False
        for (b, _), task in list(self._flight.items()):
            if b == batch:
                task.cancel()
        return True

    def eta(self, batch: str, pending: int, created: float) -> float | None:
        """Seconds to finish ``batch`` at its recent rate (None before its first hole)."""
        times = self.store.finished_times(batch, ETA_WINDOW)
        if not times or pending == 0:
            return None if not times else 0.0
        # the interval between its recent finishes already counts the holes in flight and the
        # other batches sharing the workers
        span = times[0] - (times[-1] if len(times) > 1 else created)
        return pending * span / max(len(times) - 1, 1)

    def _next(self) -> list[Hole]:
        """Holes to start now: round-robin over the running batches, oldest first."""
        free = self.concurrency - len(self._flight)
        batches = self.store.running()
        if free <= 0 or not batches or time.monotonic() < self._retry_at:
            return []
        chosen: list[Hole] = []
        exhausted: set[str] = set()
        while len(chosen) < free and len(exhausted) < len(batches):
            b = batches[self._turn % len(batches)]
            self._turn += 1
            if b in exhausted:
                continue
            busy = self.in_flight(b) | {h.k for h in chosen if h.batch == b}
            got = self.store.next_pending(b, busy, 1)
            if got:
                chosen.extend(got)
            else:
                exhausted.add(b)
        return chosen

    async def _loop(self) -> None:
        while True:
            for hole in self._next():
                self._flight[(hole.batch, hole.k)] = asyncio.create_task(self._run(hole))
            self._wake.clear()
            waiter = asyncio.create_task(self._wake.wait())
            delay = max(0.0, self._retry_at - time.monotonic()) or None
            await asyncio.wait({waiter, *self._flight.values()}, timeout=delay,
                               return_when=asyncio.FIRST_COMPLETED)
            waiter.cancel()

    async def _run(self, hole: Hole) -> None:
        try:
            result = await self.executor.plan(hole.payload)
        except Retry as exc:
            log.info("batch hole deferred", extra={"fields": {"batch": hole.batch,
                                                              "k": hole.k, "why": str(exc)}})
            self._retry_at = time.monotonic() + BATCH_RETRY
            return
        except asyncio.CancelledError:
            return
        except Exception as exc:  # a bug: the hole gets the error, the batch goes on
            log.exception("batch hole failed")
            result = {"error": "internal_error", "message": f"{type(exc).__name__}: {exc}"}
        finally:
            self._flight.pop((hole.batch, hole.k), None)
            self._wake.set()
        hole_in = hole.payload["hole"]
        state, row = summary_row(hole.k, hole_in["x"], hole_in["y"], result)
        if isinstance(result.get("seconds"), float):
            self.hole_seconds += WAIT_SMOOTHING * (result["seconds"] - self.hole_seconds)
        plan = None
        if state == "done":
            body = {k: v for k, v in result["plan"].items() if k != "request_id"}
            plan = json.dumps(json_safe(body), allow_nan=False).encode()
        self.store.finish(hole.batch, hole.k, state, row, plan)
