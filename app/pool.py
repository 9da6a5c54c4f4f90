"""Solver worker pools: solving never blocks the event loop, and a worker's failure is contained.

``ProcessPool`` keeps N worker processes, each holding its own built solvers (CasADi solver
instances are not thread-safe, and a process can be killed). A job that exceeds its time limit
is answered with an error at the limit, and a job nobody awaits any more is dropped; either is
told to stop and stops itself at its next step (:mod:`solver.budget`), keeping its worker.
Only a worker that has not answered :data:`STOP_GRACE` later, or that died, is replaced.
``InlinePool`` runs jobs on one thread of the server process (tests, tiny deployments).

Each worker leads its own process group, with its temporary files in its own scratch folder:
killing it (a job that did not stop, shutdown) kills the group, so the C compilers CasADi's JIT
starts die with it, and the pool removes the folder. A worker whose server has died (even by
SIGKILL) notices within :data:`ORPHAN_POLL` seconds and kills its group itself.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import heapq
import logging
import math
import multiprocessing as mp
import os
import shutil
import signal
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from multiprocessing.connection import Connection
from typing import Any, Protocol

import numpy as np

from app import fastclock

log = logging.getLogger("scara_insert")


class PoolError(Exception):
    """Base class of the pool's failures (mapped to HTTP responses by the app)."""


class PoolNotReady(PoolError):
    """No worker has finished building its solvers yet."""


class PoolBusy(PoolError):
    """The queue of requests waiting for a worker is full, or its expected wait too long;
    ``retry_after`` (s), where known, is when a worker is expected to be free."""

    def __init__(self, message: str, retry_after: float | None = None) -> None:
        super().__init__(message)
        self.retry_after = retry_after


class JobTimeout(PoolError):
    """The job exceeded the solve time limit: answered at the limit, then told to stop."""


class WorkerCrashed(PoolError):
    """The worker died while solving; it was replaced."""


class Pool(Protocol):
    @property
    def ready(self) -> bool: ...

    async def start(self) -> None: ...
    async def submit(self, kind: str, payload: dict[str, Any], estimate: float | None = None,
                     limit: float | None = None) -> dict[str, Any]: ...
    async def stop(self) -> None: ...
    def depth(self) -> int: ...
    def pace(self) -> float: ...
    def set_pace_prior(self, pace: float) -> None: ...
    def worker_pids(self) -> list[int]: ...


ORPHAN_POLL = 1.0  # s: how often a worker checks that its server is still alive
WAIT_SMOOTHING = 0.3  # weight of the newest job in the running mean of job times
SCRATCH_PREFIX = "scara_insert_worker_"
KILL_JOIN_TIMEOUT = 5.0  # s: wait for a killed worker to be reaped
# s: how long a process worker's job past its time limit, or asked to stop, has to answer
# before the worker is killed. It stops by itself within one IPOPT iteration or one verifier
# chunk (milliseconds to a fraction of a second, see solver.budget), but not while it builds
# a new NLP shape: measured alone 10 s for 16 x 80, 15 s for 8 x 160, 28 s for 16 x 160, about
# twice that with both workers building. Killing pays only for a step longer than the ~16 s
# the replacement takes to rebuild the default shape (and it loses the shape built so far):
# with 10 s here, a client hanging up during a build had both workers killed (attack test).
STOP_GRACE = 60.0
# s a worker waits for its next job before it drops the solvers of shapes other than the
# default (app.jobs.idle): a run of requests of one shape builds it once, an idle worker
# holds the default shape's memory only
WORKER_IDLE_RELEASE = 30.0
MIN_JOB_TIME = 1e-3  # s: the time limit of an inline job that starts at its deadline


def _answer(result: dict[str, Any]) -> dict[str, Any]:
    """A job's answer, or the pool's error if the job stopped itself (solver.budget): at its
    time limit, or told to because the pool is stopping."""
    error = result.get("error")
    if error == "timeout":
        raise JobTimeout(f"{result['message']} (the job stopped itself)")
    if error == "cancelled":
        raise PoolNotReady("the solver stopped this job: the server is shutting down")
    return result


# Jobs that may take every worker but one (with two or more): an interactive POST /v1/plans
# always finds a worker free of them, or waits behind plans only
BACKGROUND_KINDS = frozenset({"verifications", "responses", "batch_plan"})
MIN_REMAINING = 0.5  # s: the least a running job past its estimate is still expected to take
OVERRUN_SHARE = 0.5  # ... and this share of the time it has run (a job past its estimate is
# likely a long one: a cold batch hole estimated at 10.7 s was seen to run 45 s)
# The pace: the wall time of recent jobs over what each was expected to take, their median
# weighted over the last PACE_WINDOW s of weight together with PACE_PRIOR s at the start-up's
# measurement (Workload.set_prior; 1 until then), bounded to PACE_BOUNDS. Every expected time
# the wait counts is multiplied by it, so the wait follows the machine's drift (2x within an
# hour here, which the machine speed factor, measured once and never below 1, cannot follow).
# A job weighs the least of its expected time, the time it took and PACE_JOB_WEIGHT: what it
# cost the worker, never more than a share of the prior. So to move the pace at all a
# client's jobs must outweigh the prior in worker time actually spent: cheap requests answered
# at once (five 0.1 s plans before a 40 s job's wait is asked, or a plan estimated at 90 s
# whose part never touches, answered in 0.25 s) leave it where it was, one long job cannot set
# it alone, and the bounds cap what any mix can do.
PACE_WINDOW = 300.0  # s of weight
PACE_PRIOR = 60.0  # s of weight at the prior's pace that every median includes
PACE_JOB_WEIGHT = PACE_PRIOR / 4  # s: the most one job weighs
# s: a job that cost the worker less is no sample (its time is mostly the pool's own round
# trip): without this floor a flood of near-free jobs grew the window by one entry each, up to
# PACE_WINDOW over their tiny weights (20,000 jobs of 2 ms: 20,000 entries, 2.9 ms for every
# wait asked), where now it holds at most PACE_WINDOW / PACE_MIN_WEIGHT + 1
PACE_MIN_WEIGHT = 0.5
PACE_BOUNDS = (0.5, 2.0)


@dataclass
class _Job:
    kind: str
    estimate: float  # s of wall time it is expected to take in a worker; 0: nothing known
    modelled: bool = False  # the estimate is its cost model's (not a kind's running mean)
    started: float | None = None  # time.monotonic() when it got a worker
    limit: float | None = None  # its own time limit, s (the pool's when None)
    seconds: float | None = None  # its wall time in the worker, once it has answered


class Workload:
    """The jobs a pool has queued and running, each with its own estimated cost, and how long
    a new request would wait for a worker.

    A job's estimate is the time the request is expected to take (its cost model,
    :func:`app.precheck.expected_wall`; its limit is set apart from it); without one,
    the running mean of that kind of job. The wait is found by handing the queued jobs out in
    order, each to the worker free first, as the pool does: a running job frees its worker
    after its remaining estimate (one past its estimate after OVERRUN_SHARE of the time it
    has run, at least MIN_REMAINING), and ``background`` kinds take at most all workers but
    one (the pool's lane for interactive plans), so a plan does not count the background jobs
    queued for that lane as ahead of it, and a background job waits for a lane slot. Above
    ``limit`` (s) a request is turned away at once (503 with that wait as Retry-After)
    instead of waiting in the queue: cheap requests cannot talk a long job's wait down, as a
    mean over recent jobs could. Before anything is known, nothing is refused. Every expected
    time counted is scaled by :meth:`pace`.
    """

    def __init__(self, workers: int, limit: float | None,
                 background: frozenset[str] = frozenset()) -> None:
        self.workers = workers
        self.limit = limit
        self.background = background
        self._jobs: list[_Job] = []  # in arrival order
        self._means: dict[str, float] = {}
        self._paces: collections.deque[tuple[float, float]] = collections.deque()  # ratio, s
        self._prior = 1.0

    def set_prior(self, pace: float) -> None:
        """The start-up's measurement of this machine's pace (its default plan's wall time over
        its estimate, past what the machine speed factor already scales: a machine faster than
        the reference reads 1 there, never less, because that factor also sets the jobs'
        limits). It replaces what the pace had (the start-up plan itself, whose expected time
        was not yet scaled), bounded to PACE_BOUNDS. The server's own job: no client's."""
        self._prior = min(max(pace, PACE_BOUNDS[0]), PACE_BOUNDS[1]) \
            if math.isfinite(pace) else 1.0
        self._paces.clear()

    def pace(self) -> float:
        """Recent jobs' wall time over their expected time (see PACE_WINDOW)."""
        ranked = sorted([*self._paces, (self._prior, PACE_PRIOR)])
        weights = np.cumsum([w for _, w in ranked])
        median = ranked[int(np.searchsorted(weights, 0.5 * weights[-1]))][0]
        return min(max(median, PACE_BOUNDS[0]), PACE_BOUNDS[1])

    def mean(self, kind: str) -> float | None:
        """Running mean wall time of ``kind``'s jobs, s (None before the first)."""
        return self._means.get(kind)

    def _remaining(self, job: _Job, now: float, pace: float) -> float:
        if not job.estimate or job.started is None:
            return 0.0
        ran = now - job.started
        left = pace * job.estimate - ran
        return left if left > 0 else max(OVERRUN_SHARE * ran, MIN_REMAINING)

    def expected_wait(self, kind: str = "") -> float:
        """s until a worker is expected to be free for a new job of ``kind``."""
        now = time.monotonic()
        pace = self.pace()
        lane = self.workers - 1 if self.workers > 1 else self.workers  # background slots
        running = [j for j in self._jobs if j.started is not None]
        free = [self._remaining(j, now, pace) for j in running]
        free += [0.0] * max(self.workers - len(free), 0)
        heapq.heapify(free)
        lane_busy = [self._remaining(j, now, pace) for j in running if j.kind in self.background]
        queue = [(j.kind, pace * j.estimate) for j in self._jobs if j.started is None]
        queue.append((kind, -1.0))  # the new job: its wait is what is asked
        t = 0.0
        while True:
            t = max(t, free[0])
            in_lane = sum(1 for x in lane_busy if x > t)
            pick = next((i for i, (k, _) in enumerate(queue)
                         if k not in self.background or in_lane < lane), None)
            if pick is None:  # only background jobs wait, and the lane is full
                t = min(x for x in lane_busy if x > t)
                continue
            job_kind, estimate = queue.pop(pick)
            if estimate < 0:
                return t
            heapq.heapreplace(free, t + estimate)
            if job_kind in self.background:
                lane_busy.append(t + estimate)

    def admit(self, kind: str, estimate: float | None) -> _Job:
        """Queue a job of ``kind`` (``estimate`` s, or the kind's mean); PoolBusy if a worker
        is not expected to be free within the limit."""
        wait = self.expected_wait(kind)
        if self.limit is not None and wait > self.limit:
            raise PoolBusy(f"every worker is busy: the expected wait (~{wait:.0f} s, from the "
                           "estimates of the jobs running and queued) is longer than the "
                           f"limit of {self.limit:g} s", retry_after=wait)
        job = _Job(kind, estimate if estimate is not None else self._means.get(kind, 0.0),
                   modelled=estimate is not None and estimate > 0)
        self._jobs.append(job)
        return job

    def start(self, job: _Job) -> None:
        job.started = time.monotonic()

    def finish(self, job: _Job, seconds: float | None) -> None:
        """The job is done (``seconds`` of wall time in its worker, None if it did not run
        to an answer)."""
        with contextlib.suppress(ValueError):
            self._jobs.remove(job)
        if seconds is not None:
            old = self._means.get(job.kind)
            self._means[job.kind] = seconds if old is None else (
                WAIT_SMOOTHING * seconds + (1 - WAIT_SMOOTHING) * old)
            weight = min(job.estimate, seconds, PACE_JOB_WEIGHT)
            if job.modelled and weight >= PACE_MIN_WEIGHT:
                self._paces.append((seconds / job.estimate, weight))
                while sum(w for _, w in self._paces) - self._paces[0][1] >= PACE_WINDOW:
                    self._paces.popleft()  # the window keeps PACE_WINDOW s of the newest

    @contextlib.contextmanager
    def accounted(self, kind: str, estimate: float | None, limit: float | None,
                  timeout: float, on_cost: CostObserver | None) -> Iterator[_Job]:
        """One job from admission to its answer: admitted (PoolBusy as :meth:`admit`), with
        its own time limit if shorter than ``timeout``; finished however it ends, its wall
        time (``job.seconds``, set by the pool when it answers) observed if it answered."""
        job = self.admit(kind, estimate)
        job.limit = min(limit, timeout) if limit is not None else None
        try:
            yield job
        finally:
            self.finish(job, job.seconds)
        if on_cost is not None and job.seconds is not None:
            on_cost(kind, job.estimate, job.seconds)


CostObserver = Callable[[str, float, float], None]  # (kind, estimate s, wall s)


class StopFlag:
    """"Stop the running job", shared by the pool and one worker process.

    Plain shared memory: a multiprocessing Event's semaphores were reported leaked by the
    resource tracker when the server exited with its workers killed.
    """

    def __init__(self, ctx: Any) -> None:
        self._value = ctx.RawValue("b", 0)

    def set(self) -> None:
        self._value.value = 1

    def clear(self) -> None:
        self._value.value = 0

    def is_set(self) -> bool:
        return bool(self._value.value)


def _worker_process(conn: Connection, stop: StopFlag, scratch: str, server: int,
                    main: Callable[[Connection, StopFlag], None]) -> None:
    """Entry point of a worker process: own process group, own scratch folder, then ``main``.

    ``main`` (normally :func:`_worker_main`) is passed in by the pool, so that tests can stand
    in a job loop that does not build solvers. ``stop`` is the pool's flag for "stop the
    running job".
    """
    os.setpgrp()  # the worker and everything it starts (JIT compilers) die together
    # A worker may be killed at any moment: run it in its own scratch folder, with its
    # temporary files in it too, so that nothing it writes (CasADi's JIT sources and objects)
    # is left behind; the pool removes the folder.
    os.chdir(scratch)
    os.environ["TMPDIR"] = scratch
    fastclock.drop(os.path.join(scratch, fastclock.LIBRARY))  # not into the JIT's compilers
    tempfile.tempdir = None  # forget the cached temp dir: use TMPDIR from now on
    threading.Thread(target=_die_with_server, args=(server, scratch), daemon=True,
                     name="orphan-watch").start()
    main(conn, stop)


def _die_with_server(server: int, scratch: str) -> None:
    """Runs on a worker's thread: once the server is gone (it can no longer clean up after
    this worker), remove the scratch folder and kill this worker's whole group."""
    while os.getppid() == server:
        time.sleep(ORPHAN_POLL)
    shutil.rmtree(scratch, ignore_errors=True)
    os.killpg(os.getpgrp(), signal.SIGKILL)


def _worker_main(conn: Connection, stop: StopFlag) -> None:
    """Worker job loop: build the solvers, then answer jobs until the pipe closes.

    A job is ``(kind, payload, seconds)``: it stops by itself after ``seconds`` or once the
    pool sets ``stop`` (which the pool clears before it sends the next job)."""
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    from app import jobs  # imported here: the parent never loads CasADi state for workers

    jobs.warm_up()
    conn.send(("ready", os.getpid()))
    idle = False  # released what the last jobs built since the last job
    while True:
        try:
            if not idle and not conn.poll(WORKER_IDLE_RELEASE):
                jobs.idle()  # nothing to do for a while: back to the default shape's memory
                idle = True
            kind, payload, seconds = conn.recv()
            idle = False
        except (EOFError, OSError):
            return
        conn.send(("result", jobs.run(kind, payload, seconds, stop.is_set)))
        jobs.tidy()  # after the answer: the next job waits for it, the client does not


_ENVIRONMENT = threading.Lock()  # held while the server's environment names a worker's library


@contextlib.contextmanager
def _preloading(library: str | None) -> Iterator[None]:
    """``LD_PRELOAD`` with ``library`` added, for the process started meanwhile (spawn: the
    new interpreter inherits the environment), then as it was. Workers are started on the
    event loop's thread only; the lock makes two starts never overlap all the same."""
    if library is None:
        yield
        return
    with _ENVIRONMENT:
        before = os.environ.get("LD_PRELOAD")
        os.environ["LD_PRELOAD"] = fastclock.preload(library)
        try:
            yield
        finally:
            if before is None:
                os.environ.pop("LD_PRELOAD", None)
            else:
                os.environ["LD_PRELOAD"] = before


class _Worker:
    def __init__(self, ctx: Any, clock: bytes | None = None) -> None:
        self.conn, child = ctx.Pipe()
        self.stop = StopFlag(ctx)  # set: the running job should stop (cleared before each job)
        self.scratch = tempfile.mkdtemp(prefix=SCRATCH_PREFIX)
        self.process = ctx.Process(target=_worker_process, daemon=True,
                                   args=(child, self.stop, self.scratch, os.getpid(),
                                         _worker_main))
        library = None if clock is None else fastclock.install(clock, self.scratch)
        with _preloading(library):  # the spawned interpreter inherits the environment
            self.process.start()
        child.close()

    def kill(self) -> None:
        """Kill the worker's process group (the worker and its compilers), remove its scratch."""
        pid = self.process.pid
        if pid is not None:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(pid, signal.SIGKILL)
        with contextlib.suppress(Exception):
            self.process.kill()  # in case it died before leading its own group
            self.process.join(timeout=KILL_JOIN_TIMEOUT)
        with contextlib.suppress(Exception):
            self.conn.close()
        shutil.rmtree(self.scratch, ignore_errors=True)


class ProcessPool:
    """N worker processes, a bounded wait queue, a per-job time limit.

    A job past its limit, or one nobody awaits any more, is asked to stop and keeps its
    worker if it answers within ``stop_grace`` s; otherwise the worker is killed and replaced.
    """

    def __init__(self, workers: int, queue_size: int, timeout: float,
                 ready_timeout: float = 600.0, max_wait: float | None = None,
                 stop_grace: float = STOP_GRACE, fast_clock: bool = True,
                 on_cost: CostObserver | None = None) -> None:
        self._n = workers
        self._fast_clock = fast_clock
        self._clock: bytes | None = None  # app.fastclock's library, compiled at start
        self._grace = stop_grace
        self._queue_size = queue_size
        self.workload = Workload(workers, max_wait, BACKGROUND_KINDS)
        self._on_cost = on_cost
        self._background: asyncio.Semaphore | None = None
        self._timeout = timeout
        self._ready_timeout = ready_timeout
        self._ctx = mp.get_context("spawn")
        self._idle: asyncio.Queue[_Worker] | None = None
        self._all: set[_Worker] = set()
        self._waiting = 0
        self._running = 0
        self._threads = ThreadPoolExecutor(max_workers=workers * 2 + 2,
                                           thread_name_prefix="pool")
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stopped = False
        self._reclaims: set[asyncio.Task[None]] = set()
        self._live: set[_Worker] = set()  # built and not killed since

    async def start(self) -> None:
        self._loop = asyncio.get_running_loop()
        # the worker freed last takes the next job: one client's requests (an integrator on
        # the planner page, a request at a time) go to the same worker, whose warm-start
        # memory holds their last plans; a queue in turn sent every second one to the other
        # worker, cold (app.jobs.plan_job; each worker remembers only what it planned)
        self._idle = asyncio.LifoQueue()
        self._background = asyncio.Semaphore(max(1, self._n - 1))
        if self._fast_clock:
            self._clock = await self._loop.run_in_executor(self._threads, fastclock.compiled)
        for _ in range(self._n):
            self._spawn()

    def _spawn(self) -> None:
        worker = _Worker(self._ctx, self._clock)
        self._all.add(worker)
        threading.Thread(target=self._await_ready, args=(worker,), daemon=True).start()

    def _await_ready(self, worker: _Worker) -> None:
        """Runs on a thread: wait for the worker's "ready", then hand it to the loop."""
        try:
            ok = worker.conn.poll(self._ready_timeout) and worker.conn.recv()[0] == "ready"
        except (EOFError, OSError):
            ok = False
        if self._stopped or self._loop is None:
            return
        if ok:
            self._loop.call_soon_threadsafe(self._became_ready, worker)
        else:  # died or hung while building: replace it
            worker.kill()
            self._loop.call_soon_threadsafe(self._replace, worker)

    @property
    def ready(self) -> bool:
        """Some worker has its solvers built: False again while every worker is being
        replaced, so that /readyz and new requests (503 not_ready) show the outage."""
        return bool(self._live) and not self._stopped

    def _became_ready(self, worker: _Worker) -> None:
        assert self._idle is not None
        self._live.add(worker)
        self._idle.put_nowait(worker)

    def _replace(self, worker: _Worker) -> None:
        self._all.discard(worker)
        self._live.discard(worker)
        if not self._stopped:
            self._spawn()

    def depth(self) -> int:
        """Requests waiting for a worker plus those being solved."""
        return self._waiting + self._running

    def pace(self) -> float:
        """:meth:`Workload.pace`."""
        return self.workload.pace()

    def set_pace_prior(self, pace: float) -> None:
        """:meth:`Workload.set_prior`."""
        self.workload.set_prior(pace)

    def worker_pids(self) -> list[int]:
        return [w.process.pid for w in self._all if w.process.pid is not None]

    def _roundtrip(self, worker: _Worker, kind: str, payload: dict[str, Any], seconds: float
                   ) -> tuple[str, dict[str, Any] | None]:
        """Runs on a thread: send a job and wait for its answer (or its time limit)."""
        try:
            worker.conn.send((kind, payload, seconds))
        except (EOFError, OSError, BrokenPipeError):
            return "crashed", None
        return self._collect(worker, seconds)

    @staticmethod
    def _collect(worker: _Worker, seconds: float) -> tuple[str, dict[str, Any] | None]:
        """Runs on a thread: the worker's answer, if it comes within ``seconds``."""
        try:
            if not worker.conn.poll(seconds):
                return "timeout", None
            tag, result = worker.conn.recv()
            return tag, result
        except (EOFError, OSError, BrokenPipeError):
            return "crashed", None

    async def submit(self, kind: str, payload: dict[str, Any], estimate: float | None = None,
                     limit: float | None = None) -> dict[str, Any]:
        """Run one job: ``estimate`` (s) is its expected wall time in a worker, for the wait
        estimate of the requests after it (:class:`Workload`); ``limit`` (s) its own time
        limit, if shorter than the pool's."""
        if not self.ready:
            raise PoolNotReady("the solvers are still being built")
        if self._waiting >= self._queue_size + max(0, self._n - self._running):
            raise PoolBusy("all workers are busy and the queue is full")
        assert self._idle is not None and self._loop is not None
        assert self._background is not None
        with self.workload.accounted(kind, estimate, limit, self._timeout,
                                     self._on_cost) as job:
            if kind in BACKGROUND_KINDS:
                async with self._background:
                    return await self._run(job, kind, payload)
            return await self._run(job, kind, payload)

    async def _run(self, job: _Job, kind: str, payload: dict[str, Any]) -> dict[str, Any]:
        """Wait for a worker, run the job on it; the answer (its wall time in job.seconds)."""
        assert self._idle is not None and self._loop is not None
        self._waiting += 1
        try:
            worker = await self._idle.get()
        finally:
            self._waiting -= 1
        self._running += 1
        self.workload.start(job)
        t0 = time.perf_counter()
        worker.stop.clear()  # here, on the loop's thread, so that a cancel is never lost
        seconds_allowed = job.limit if job.limit is not None else self._timeout
        answer = self._loop.run_in_executor(self._threads, self._roundtrip, worker, kind,
                                            payload, seconds_allowed)
        try:
            tag, result = await asyncio.shield(answer)
        except asyncio.CancelledError:
            # nobody waits for this answer any more (client gone, shutdown): stop the job now
            # instead of letting it solve for minutes
            self._stop_job(worker, answer)
            raise
        except BaseException:
            self._running -= 1
            raise
        seconds = time.perf_counter() - t0
        if tag == "timeout":  # answered now; the job is stopping (by itself, at its limit)
            self._stop_job(worker, self._loop.run_in_executor(
                self._threads, self._collect, worker, self._grace))
            raise JobTimeout(f"the solve exceeded the time limit of {seconds_allowed:g} s")
        self._running -= 1
        if tag == "result" and result is not None:
            self._idle.put_nowait(worker)
            reply = _answer(result)  # raises for a job that stopped itself: not timed
            job.seconds = seconds
            return reply
        worker.kill()
        self._replace(worker)
        raise WorkerCrashed("the solver worker died while solving this request")

    def _stop_job(self, worker: _Worker, answer: asyncio.Future[Any]) -> None:
        """Ask the worker's job to stop; the worker counts as running until
        :meth:`_reclaim` has its ``answer`` (or has killed it)."""
        assert self._loop is not None
        worker.stop.set()
        task = self._loop.create_task(self._reclaim(worker, answer))
        self._reclaims.add(task)
        task.add_done_callback(self._reclaims.discard)

    async def _reclaim(self, worker: _Worker, answer: asyncio.Future[Any]) -> None:
        """A stopped job's worker: idle again once the job has answered, killed and
        replaced if it does not answer within the grace."""
        try:
            tag, _ = await asyncio.wait_for(answer, self._grace)
        except (TimeoutError, asyncio.CancelledError):
            tag = "timeout"
        finally:
            self._running -= 1
        if tag == "result" and not self._stopped:
            assert self._idle is not None
            self._idle.put_nowait(worker)
            return
        worker.kill()
        self._replace(worker)

    async def stop(self) -> None:
        self._stopped = True
        for task in list(self._reclaims):
            task.cancel()
        for w in list(self._all):
            w.kill()
        self._all.clear()
        self._live.clear()
        self._threads.shutdown(wait=False, cancel_futures=True)


class InlinePool:
    """One solver thread in this process; the same contract as :class:`ProcessPool`.

    Nothing can kill the thread: a job past its time limit, or unwanted, is answered at once
    and told to stop, and stops by itself (:mod:`solver.budget`). It counts as pending until
    its thread has finished it, so the queue never mistakes a stopping job for a free solver.
    """

    def __init__(self, queue_size: int, timeout: float, warm: bool = True,
                 max_wait: float | None = None, on_cost: CostObserver | None = None) -> None:
        self._queue_size = queue_size
        self.workload = Workload(1, max_wait)
        self._on_cost = on_cost
        self._timeout = timeout
        self._warm = warm
        self._threads = ThreadPoolExecutor(max_workers=1, thread_name_prefix="solver")
        self._stops: set[threading.Event] = set()  # one per job its thread has not finished
        self.ready = False

    async def start(self) -> None:
        """Start (or restart after :meth:`stop`: an ASGI lifespan may run more than once)."""
        self._threads = ThreadPoolExecutor(max_workers=1, thread_name_prefix="solver")
        loop = asyncio.get_running_loop()
        if self._warm:
            from app import jobs

            await loop.run_in_executor(self._threads, jobs.warm_up)
        self.ready = True

    def depth(self) -> int:
        return len(self._stops)

    def pace(self) -> float:
        return self.workload.pace()

    def set_pace_prior(self, pace: float) -> None:
        self.workload.set_prior(pace)

    def worker_pids(self) -> list[int]:
        return [os.getpid()]

    async def submit(self, kind: str, payload: dict[str, Any], estimate: float | None = None,
                     limit: float | None = None) -> dict[str, Any]:
        if not self.ready:
            raise PoolNotReady("the solvers are still being built")
        pending = len(self._stops)
        if pending > self._queue_size:
            raise PoolBusy("the solver is busy and the queue is full")
        with self.workload.accounted(kind, estimate, limit, self._timeout,
                                     self._on_cost) as work:
            return await self._run(work, kind, payload)

    async def _run(self, work: _Job, kind: str, payload: dict[str, Any]) -> dict[str, Any]:
        from app import jobs

        loop = asyncio.get_running_loop()
        stop = threading.Event()
        allowed = work.limit if work.limit is not None else self._timeout
        deadline = time.monotonic() + allowed

        def job() -> dict[str, Any]:  # on the solver thread, once the jobs before it are done
            if stop.is_set():  # answered (timeout) or abandoned while it waited: never run
                return {"error": "cancelled", "message": "stopped before it started", "loc": []}
            self.workload.start(work)  # one attribute: safe from this thread
            # the pool's own deadline, so the job's verdict is the pool's (timeout)
            # the message names the request's limit, not what the queue left of it (the
            # job stopping a hair before the pool answered said "0.49971 s")
            return jobs.run(kind, payload, max(deadline - time.monotonic(), MIN_JOB_TIME),
                            stop.is_set, stated=allowed)

        answer = loop.run_in_executor(self._threads, job)
        self._stops.add(stop)
        answer.add_done_callback(lambda _: self._stops.discard(stop))
        t0 = time.perf_counter()
        try:
            result = await asyncio.wait_for(asyncio.shield(answer), allowed)
        except TimeoutError:  # answered now; the job stops at its next step
            stop.set()
            raise JobTimeout(f"the solve exceeded the time limit of {allowed:g} s "
                             f"({time.perf_counter() - t0:.0f} s)") from None
        except asyncio.CancelledError:
            stop.set()
            raise
        reply = _answer(result)  # raises for a job that stopped itself: not timed
        if work.started is not None:  # set by the solver thread when the job began
            work.seconds = time.monotonic() - work.started
        return reply

    async def stop(self) -> None:
        self.ready = False
        for stop in list(self._stops):
            stop.set()  # a running job ends within one solver step, so shutdown does not wait
        self._threads.shutdown(wait=False, cancel_futures=True)
