"""Issue 10: every input answered honestly, quickly and within bounded resources.

One test (or a few) per numbered item of the issue. None of them solves anything: the app is
driven with a fake pool, the process pool with a fake worker (tests/fake_worker.py), so the
whole file runs in well under a minute.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from fastapi.testclient import TestClient

from app import fastclock
from app.main import PRIME_RETRY, create_app
from app.pool import (
    PACE_BOUNDS,
    PACE_JOB_WEIGHT,
    PACE_MIN_WEIGHT,
    PACE_PRIOR,
    PACE_WINDOW,
    JobTimeout,
    PoolBusy,
    PoolNotReady,
    ProcessPool,
    WorkerCrashed,
    Workload,
)
from app.settings import Settings
from schemas.plan import PlanRequest
from solver import nlp
from tests import fake_worker
from tests.helpers import FakePool, free_port, wait_ready

ROOT = Path(__file__).resolve().parents[1]
PORTS = range(8610, 8620)  # this worktree's ports for live servers


def _app(pool: FakePool, **settings: Any) -> Any:
    base: dict[str, Any] = {"worker_mode": "inline", "log_level": "warning", "warm_up": False}
    return create_app(Settings(**(base | settings)), pool=pool)


def _alive(pid: int) -> bool:
    """Running (not a zombie) process."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return False
    return state != "Z"


def _wait_dead(pid: int, seconds: float) -> bool:
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        if not _alive(pid):
            return True
        time.sleep(0.05)
    return not _alive(pid)


async def _asgi(app: Any, method: str, path: str, receive: Any,
                headers: list[tuple[bytes, bytes]] | None = None) -> list[dict[str, Any]]:
    """Call the ASGI app once with a custom ``receive``; the messages it sent."""
    sent: list[dict[str, Any]] = []
    scope = {"type": "http", "asgi": {"version": "3.0"}, "http_version": "1.1",
             "method": method, "path": path, "raw_path": path.encode(), "query_string": b"",
             "root_path": "", "scheme": "http", "server": ("127.0.0.1", 80),
             "client": ("127.0.0.1", 1234),
             "headers": headers or [(b"content-type", b"application/json")]}

    async def send(message: dict[str, Any]) -> None:
        sent.append(message)

    await app(scope, receive, send)
    return sent


def _status(sent: list[dict[str, Any]]) -> int:
    return int(next(m["status"] for m in sent if m["type"] == "http.response.start"))


def _body(sent: list[dict[str, Any]]) -> dict[str, Any]:
    return dict(json.loads(b"".join(m.get("body", b"") for m in sent
                                    if m["type"] == "http.response.body")))


# --- 1. False pass: physically absurd profiles are refused at the edge ---------------------

ABSURD = [
    ({"t": [0, 1e-300, 2e-300], "z": [0, 1e-5, 1e-4]}, ["profile", "t"]),
    ({"t": [0, 0.001, 0.002], "z": [0, 1e308, 1e308], "z_velocity": [0, 1e308, -1e308]},
     ["profile", "z"]),
    ({"t": [0, 0.001, 0.002], "z": [0, 1e-4, 2e-4], "z_velocity": [0, 50.0, 0]},
     ["profile", "z_velocity"]),
    ({"t": [0, 0.001, 0.002], "z": [0, 1e-4, 2e-4], "z_velocity": [0, 0.1, 0],
      "z_acceleration": [0, 1e6, 0]}, ["profile", "z_acceleration"]),
    ({"t": [0, 0.001, 0.002], "z": [0, 0.5, 1e-4]}, ["profile", "z"]),  # 500 m/s between samples
]


@pytest.mark.parametrize(("profile", "loc"), ABSURD)
def test_absurd_profiles_are_refused_at_the_edge(profile: dict[str, Any],
                                                 loc: list[str]) -> None:
    pool = FakePool(result={"passed": True})
    with TestClient(_app(pool)) as c:
        r = c.post("/v1/verifications", json={"profile": profile})
    assert r.status_code == 422, r.text
    assert r.json()["loc"][:2] == loc, r.json()
    assert loc[1] in r.json()["message"]
    assert not pool.jobs  # never simulated


# --- 2 and 14. A worker and its children die together; its scratch folder goes with it ----

@pytest.fixture
def fake_workers(monkeypatch: pytest.MonkeyPatch) -> None:
    import app.pool

    monkeypatch.setattr(app.pool, "_worker_main", fake_worker.sleepy_worker)


def test_timeout_kills_the_workers_children_and_scratch(fake_workers: None) -> None:
    """A job deaf to the stop request (stuck in one step): answered 504 at the limit, its
    worker killed (with its children and scratch) once the grace has passed."""
    async def scenario() -> tuple[dict[str, Any], list[int], list[int]]:
        pool = ProcessPool(workers=1, queue_size=1, timeout=1.0, stop_grace=0.5)
        await pool.start()
        try:
            while not pool.ready:
                await asyncio.sleep(0.05)
            info = await pool.submit("spawn", {})
            with pytest.raises(JobTimeout):
                await pool.submit("sleep", {"seconds": 30})
            answered = pool.worker_pids()
            await asyncio.sleep(1.5)  # the grace, and the kill
            return info, answered, pool.worker_pids()
        finally:
            await pool.stop()

    info, answered, after = asyncio.run(scenario())
    assert info["pid"] in answered  # the 504 does not wait for the grace
    assert info["pid"] not in after
    assert _wait_dead(info["pid"], 5)
    assert _wait_dead(info["child"], 5), "the worker's child (a JIT compiler) outlived it"
    scratch = Path(info["cwd"])
    assert scratch.is_relative_to(tempfile.gettempdir()) and scratch != ROOT
    assert not scratch.exists(), "the killed worker's scratch folder was left behind"


def test_stop_kills_every_child(fake_workers: None) -> None:
    async def scenario() -> dict[str, Any]:
        pool = ProcessPool(workers=1, queue_size=1, timeout=30.0)
        await pool.start()
        while not pool.ready:
            await asyncio.sleep(0.05)
        info = await pool.submit("spawn", {})
        await pool.stop()
        return info

    info = asyncio.run(scenario())
    assert _wait_dead(info["pid"], 5)
    assert _wait_dead(info["child"], 5)
    assert not Path(info["cwd"]).exists()


def test_workers_run_with_the_fast_clock_and_their_children_without(fake_workers: None
                                                                   ) -> None:
    """The pool starts its workers with app.fastclock's library preloaded (CasADi's per-call
    timing, see there); the worker drops it from its environment, so the processes it starts
    (JIT compilers) do not get it, and the server's own environment is as it was."""
    if fastclock.compiled() is None:
        pytest.skip("no C compiler for app.fastclock")
    before = os.environ.get("LD_PRELOAD")

    async def scenario(fast: bool) -> tuple[dict[str, Any], str, str]:
        pool = ProcessPool(workers=1, queue_size=1, timeout=30.0, fast_clock=fast)
        await pool.start()
        try:
            while not pool.ready:
                await asyncio.sleep(0.05)
            info = await pool.submit("spawn", {})
            maps = Path(f"/proc/{info['pid']}/maps").read_text()
            child_env = Path(f"/proc/{info['child']}/environ").read_bytes().decode()
            return info, maps, child_env
        finally:
            await pool.stop()

    info, maps, child_env = asyncio.run(scenario(True))
    library = str(Path(info["cwd"]) / fastclock.LIBRARY)
    assert library in maps  # loaded into the worker
    assert "fastclock" not in child_env  # not preloaded into what it starts
    assert os.environ.get("LD_PRELOAD") == before
    info, maps, _ = asyncio.run(scenario(False))
    assert "fastclock" not in maps


# --- 3. Bounded builds: fixed shapes at the edge; a cancelled job frees its worker --------

@pytest.mark.parametrize(
    ("route", "body", "loc"),
    [
        ("/v1/plans", {"options": {"verify_psi_count": 685}}, ["options", "verify_psi_count"]),
        ("/v1/plans", {"options": {"psi_count": 9}}, ["options", "psi_count"]),
        ("/v1/plans", {"options": {"intervals": 41}}, ["options", "intervals"]),
        ("/v1/plans", {"options": {"sample_period": 1e-5}}, ["options", "sample_period"]),
        ("/v1/verifications", {"verify_psi_count": 100,
                               "profile": {"t": [0, 0.01], "z": [0, 1e-4]}},
         ["verify_psi_count"]),
        ("/v1/verifications", {"profile": {"t": [i * 1e-3 for i in range(5000)],
                                           "z": [i * 1e-7 for i in range(5000)]}},
         ["profile", "t"]),
        ("/v1/responses", {"samples": 2001}, ["samples"]),
    ],
)
def test_request_shapes_come_from_a_fixed_set(route: str, body: dict[str, Any],
                                              loc: list[str]) -> None:
    pool = FakePool()
    with TestClient(_app(pool)) as c:
        r = c.post(route, json=body)
    assert r.status_code == 422, r.text
    assert r.json()["loc"][: len(loc)] == loc
    assert not pool.jobs


def test_the_wait_is_the_work_ahead_by_each_jobs_own_estimate() -> None:
    w = Workload(workers=1, limit=3.0)
    first = w.admit("sleep", None)  # nothing known yet: counts as nothing, refused never
    assert w.expected_wait() == 0.0
    w.start(first)
    w.finish(first, 2.0)
    assert w.mean("sleep") == 2.0
    running = w.admit("verifications", 40.0)  # its own estimate, not the mean of others
    w.start(running)
    with pytest.raises(PoolBusy, match="expected wait") as refused:
        w.admit("plan", 5.0)
    assert refused.value.retry_after == pytest.approx(40.0, abs=0.5)
    w.finish(running, None)
    # two workers: the queued job goes to the one free first
    two = Workload(workers=2, limit=10.0)
    for estimate in (10.0, 4.0):
        two.start(two.admit("plan", estimate))
    assert two.expected_wait() == pytest.approx(4.0, abs=0.1)
    two.admit("plan", 3.0)  # queued: starts in ~4 s, on the worker that is then free
    assert two.expected_wait() == pytest.approx(7.0, abs=0.1)
    Workload(workers=1, limit=None).admit("plan", 1e6)  # no limit set


def test_the_wait_follows_the_pace_of_recent_jobs_weighted_by_their_cost_and_bounded() -> None:
    """Issue 32: this machine's pace drifted 2x within an hour, and a wait scaled only by
    the start-up measurement told Retry-After 99-100 s with 47-49 s left. Expected times are
    scaled by recent jobs' wall time over expected time; a job weighs what it cost the worker
    (the least of expected, taken and PACE_JOB_WEIGHT), against a prior of PACE_PRIOR s at 1;
    bounded; only jobs with a cost model count."""
    w = Workload(workers=1, limit=None)

    def done(estimate: float | None, seconds: float, count: int = 1) -> None:
        for _ in range(count):
            job = w.admit("plan", estimate)
            w.start(job)
            w.finish(job, seconds)

    assert w.pace() == 1.0
    done(0.1, 0.0, 50)  # fifty cheap jobs answered at once weigh nothing
    done(90.0, 0.25, 4)  # jobs expected long, answered at once (a part that never touches)
    assert w.pace() == 1.0
    done(61.0, 122.0)  # one long job, slow: it weighs PACE_JOB_WEIGHT, not 61 s
    assert w.pace() == 1.0
    done(None, 70.0, 10)  # no cost model: a running mean only, no pace
    assert w.pace() == 1.0
    # a little more worker time than the prior and the slow job
    jobs = math.ceil((PACE_PRIOR + PACE_JOB_WEIGHT) / 7.0) + 1
    done(10.0, 7.0, jobs)
    assert w.pace() == pytest.approx(0.7)
    w.start(w.admit("plan", 20.0))
    assert w.expected_wait() == pytest.approx(14.0, abs=0.1)  # 0.7 x 20 s left
    queued = w.admit("plan", 10.0)
    assert w.expected_wait() == pytest.approx(21.0, abs=0.1)  # and 0.7 x 10 s queued
    # no mix moves it past its bounds
    done(10.0, 100.0, 3 * jobs)
    assert w.pace() == PACE_BOUNDS[1]
    done(10.0, 0.1, 300)  # 30 s of worker time at 0.01: outweighed by the slow jobs still
    assert w.pace() == PACE_BOUNDS[1]
    done(30.0, 1.0, 200)  # 200 s of worker time at 0.03: most of the window's newest 300 s
    assert w.pace() == PACE_BOUNDS[0]
    # the window keeps the newest PACE_WINDOW s of weight: the old ratios leave it
    done(10.0, 12.0, math.ceil(PACE_WINDOW / 10.0) + 1)
    assert w.pace() == pytest.approx(1.2)
    assert PACE_JOB_WEIGHT < PACE_PRIOR
    w.finish(queued, None)


def test_the_pace_starts_at_what_the_start_up_measured_past_the_speed_factor() -> None:
    """The start-up's own plan sets the prior (bounded), replacing what came before it; a
    client's cheap jobs then leave the pace there, as they left it at 1."""
    w = Workload(workers=1, limit=None)
    job = w.admit("plan", 7.12)  # the start-up plan, its expected time not scaled yet
    w.start(job)
    w.finish(job, 3.6)
    w.set_prior(0.45)  # measured: 3.6 s against its 8 s estimate, the factor reading 1
    assert w.pace() == PACE_BOUNDS[0]  # bounded; the start-up job itself is gone
    w.set_prior(0.7)
    assert w.pace() == pytest.approx(0.7)
    for _ in range(50):
        job = w.admit("plan", 0.1)
        w.start(job)
        w.finish(job, 0.0)
    assert w.pace() == pytest.approx(0.7)
    w.start(w.admit("verifications", 40.0))
    assert w.expected_wait() == pytest.approx(28.0, abs=0.1)
    w.set_prior(float("nan"))
    assert w.pace() == 1.0
    w.set_prior(9.0)
    assert w.pace() == PACE_BOUNDS[1]


def test_the_paces_window_stays_small_under_a_flood_of_near_free_jobs() -> None:
    """Review of this change: a job's weight is the time it cost, so jobs answered in
    milliseconds added an entry each while hardly filling the window (20,000 of them: 20,000
    entries, sorted for every wait asked). A job cheaper than PACE_MIN_WEIGHT is no sample."""
    w = Workload(workers=1, limit=None)
    for _ in range(20_000):
        job = w.admit("plan", 1.0)
        w.start(job)
        w.finish(job, 0.002)
    assert len(w._paces) == 0 and w.pace() == 1.0
    for _ in range(2_000):
        job = w.admit("plan", 1.0)
        w.start(job)
        w.finish(job, PACE_MIN_WEIGHT)  # each weighs the floor: the window's most entries
    assert len(w._paces) <= PACE_WINDOW / PACE_MIN_WEIGHT + 1
    assert w.pace() == pytest.approx(PACE_MIN_WEIGHT)


def test_background_jobs_queued_for_their_lane_do_not_hold_back_a_plan() -> None:
    """Review finding: with 2 workers, a batch hole running and two verifications queued
    behind it (they may take one worker only), fresh plans were refused while the other
    worker sat idle, and the verifications were admitted to wait 35 s."""
    w = Workload(workers=2, limit=None, background=frozenset({"verifications", "batch_plan"}))
    w.start(w.admit("batch_plan", 10.7))
    for _ in range(2):  # queued before the limit was set, as under a longer max_wait
        w.admit("verifications", 10.4)
    w.limit = 5.0
    assert w.expected_wait("plan") == 0.0  # the free worker is the plans' lane
    with pytest.raises(PoolBusy) as refused:  # behind the hole and both: ~31.5 s
        w.admit("verifications", 10.4)
    assert refused.value.retry_after == pytest.approx(31.5, abs=0.3)
    # a job past its estimate still counts: half the time it has run
    late = Workload(workers=1, limit=None)
    job = late.admit("plan", 4.8)
    late.start(job)
    job.started = time.monotonic() - 45.0  # it has run 45 s
    assert late.expected_wait("plan") == pytest.approx(22.5, abs=0.1)


def test_a_request_that_would_wait_too_long_is_turned_away_at_once(fake_workers: None) -> None:
    async def scenario() -> tuple[dict[str, Any], float, dict[str, Any]]:
        pool = ProcessPool(workers=1, queue_size=8, timeout=30.0, max_wait=1.5)
        await pool.start()
        try:
            while not pool.ready:
                await asyncio.sleep(0.05)
            await pool.submit("sleep", {"seconds": 1.0})  # the mean job time: ~1 s
            busy = asyncio.create_task(pool.submit("sleep", {"seconds": 1.0}))
            await asyncio.sleep(0.1)
            queued = asyncio.create_task(pool.submit("sleep", {"seconds": 0}))  # ~1 s wait
            await asyncio.sleep(0.1)
            t0 = time.monotonic()
            with pytest.raises(PoolBusy):  # two ahead of it: ~2 s > 1.5 s
                await pool.submit("sleep", {"seconds": 0})
            refused_after = time.monotonic() - t0
            await busy
            return await queued, refused_after, await pool.submit("sleep", {"seconds": 0})
        finally:
            await pool.stop()

    queued, refused_after, later = asyncio.run(scenario())
    assert queued == {"slept": 0.0} and later == {"slept": 0.0}  # the queue still serves
    assert refused_after < 0.5  # at once, not after waiting


async def _cancel_a_long_job(pool: ProcessPool) -> tuple[list[int], float]:
    """Start ``pool``, submit a 30 s job and cancel it after 0.5 s (its client gone): the
    worker pids before, and when the cancel was delivered (time.monotonic)."""
    await pool.start()
    while not pool.ready:
        await asyncio.sleep(0.05)
    before = pool.worker_pids()
    job = asyncio.create_task(pool.submit("sleep", {"seconds": 30}))
    await asyncio.sleep(0.5)
    job.cancel()
    t0 = time.monotonic()
    with pytest.raises(asyncio.CancelledError):
        await job
    return before, t0


def test_cancelled_job_frees_its_worker(fake_workers: None) -> None:
    """A worker deaf to the stop request (stuck in one step) is killed after the grace."""
    async def scenario() -> tuple[list[int], list[int], dict[str, Any], float]:
        pool = ProcessPool(workers=1, queue_size=1, timeout=60.0, stop_grace=0.5)
        try:
            before, t0 = await _cancel_a_long_job(pool)
            while not pool.ready or not pool.worker_pids() or \
                    pool.worker_pids() == before:
                await asyncio.sleep(0.05)
            ok = await asyncio.wait_for(pool.submit("sleep", {"seconds": 0}), 20)
            return before, pool.worker_pids(), ok, time.monotonic() - t0
        finally:
            await pool.stop()

    before, after, ok, waited = asyncio.run(scenario())
    assert _wait_dead(before[0], 5), "the cancelled job's worker was left solving"
    assert after != before and ok == {"slept": 0.0}
    assert waited < 20


@pytest.fixture
def polite_workers(monkeypatch: pytest.MonkeyPatch) -> None:
    import app.pool

    monkeypatch.setattr(app.pool, "_worker_main", fake_worker.polite_worker)


def test_a_job_past_its_limit_stops_itself_and_keeps_its_worker(polite_workers: None) -> None:
    """Answered JobTimeout at the limit; the worker's job stops by itself (solver.budget),
    well within the grace, and the same worker serves the next job."""
    async def scenario() -> tuple[list[int], str, dict[str, Any], list[int]]:
        pool = ProcessPool(workers=1, queue_size=1, timeout=0.5, stop_grace=20.0)
        await pool.start()
        try:
            while not pool.ready:
                await asyncio.sleep(0.05)
            before = pool.worker_pids()
            with pytest.raises(JobTimeout) as info:
                await pool.submit("sleep", {"seconds": 30})
            ok = await pool.submit("sleep", {"seconds": 0})
            return before, str(info.value), ok, pool.worker_pids()
        finally:
            await pool.stop()

    before, message, ok, after = asyncio.run(scenario())
    assert "time limit of 0.5 s" in message, message
    assert after == before and ok["pid"] == before[0]


def test_one_clients_requests_go_to_the_worker_that_served_it_last(polite_workers: None
                                                                   ) -> None:
    """The worker freed last takes the next job (its warm-start memory holds that client's
    last plans): sequential requests all go to one worker, where a queue in turn alternated
    them; jobs at once still use every worker."""
    async def scenario() -> tuple[list[int], list[int], list[int]]:
        pool = ProcessPool(workers=2, queue_size=2, timeout=30.0, stop_grace=20.0)
        await pool.start()
        try:
            while len(pool._live) < 2:  # both workers ready and idle
                await asyncio.sleep(0.05)
            one_by_one = [(await pool.submit("sleep", {"seconds": 0}))["pid"]
                          for _ in range(4)]
            together = await asyncio.gather(*(pool.submit("sleep", {"seconds": 0.5})
                                              for _ in range(2)))
            return one_by_one, [r["pid"] for r in together], pool.worker_pids()
        finally:
            await pool.stop()

    one_by_one, together, pids = asyncio.run(scenario())
    assert len(set(one_by_one)) == 1 and one_by_one[0] in pids
    assert sorted(together) == sorted(pids)


def test_a_cancelled_job_stops_and_its_worker_serves_again(polite_workers: None) -> None:
    """Nobody awaits the answer (client gone): the pool asks the job to stop, and the
    worker, which answers within the grace, is idle again instead of killed and rebuilt."""
    async def scenario() -> tuple[list[int], dict[str, Any], list[int]]:
        pool = ProcessPool(workers=1, queue_size=1, timeout=60.0, stop_grace=20.0)
        try:
            before, _ = await _cancel_a_long_job(pool)
            ok = await asyncio.wait_for(pool.submit("sleep", {"seconds": 0}), 15)
            return before, ok, pool.worker_pids()
        finally:
            await pool.stop()

    before, ok, after = asyncio.run(scenario())
    assert after == before and ok["pid"] == before[0]


def test_the_inline_pool_counts_a_job_until_its_thread_has_stopped(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """In one process nothing can kill the solving thread: a job past its limit (answered
    504 at once, its own limit the pool's) or cancelled stops itself (solver.budget), and
    counts as pending until it has, so the queue never mistakes a stopping job for a free
    solver and shutdown never waits for a solve."""
    import app.jobs
    from app.pool import InlinePool
    from solver import budget

    seen: list[str] = []

    def plan_job(payload: dict[str, Any]) -> dict[str, Any]:  # a solve of many small steps
        try:
            end = time.monotonic() + float(payload["seconds"])
            while time.monotonic() < end:
                budget.check()
                time.sleep(0.01)
        except Exception as exc:
            seen.append(type(exc).__name__)
            raise
        return {"slept": payload["seconds"]}

    monkeypatch.setattr(app.jobs, "plan_job", plan_job)

    async def scenario() -> tuple[str, int, dict[str, Any]]:
        pool = InlinePool(queue_size=2, timeout=0.5, warm=False)
        await pool.start()
        try:
            with pytest.raises(JobTimeout) as info:
                await pool.submit("plan", {"seconds": 30})
            job = asyncio.create_task(pool.submit("plan", {"seconds": 30}))
            await asyncio.sleep(0.2)
            job.cancel()
            with pytest.raises(asyncio.CancelledError):
                await job
            pending = pool.depth()  # the cancelled job's thread may still be stopping
            ok = await pool.submit("plan", {"seconds": 0})
            running = asyncio.create_task(pool.submit("plan", {"seconds": 30}))
            await asyncio.sleep(0.2)
            threads = pool._threads
            await pool.stop()  # with a job running
            running.cancel()
            threads.shutdown(wait=True)  # returns once that job has stopped
            return str(info.value), pending, ok
        finally:
            await pool.stop()

    message, pending, ok = asyncio.run(scenario())
    assert "time limit of 0.5 s" in message, message
    assert pending in (0, 1) and ok == {"slept": 0}
    assert seen == ["TimeLimitExceeded", "Cancelled", "Cancelled"]


def test_the_inline_pool_answers_at_the_limit_whatever_the_job_does(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """A step that cannot stop (building a new NLP shape takes seconds): the request is
    answered 504 at its limit, while the thread finishes that step (the long fuzz's read
    timeout when the pool waited for the job instead). A job whose limit passed while it
    waited behind it never runs."""
    import app.jobs
    from app.pool import InlinePool

    ran: list[float] = []

    def plan_job(payload: dict[str, Any]) -> dict[str, Any]:
        time.sleep(float(payload["seconds"]))  # one long step, no check
        ran.append(payload["seconds"])
        return {"slept": payload["seconds"]}

    monkeypatch.setattr(app.jobs, "plan_job", plan_job)

    async def scenario() -> list[float]:
        pool = InlinePool(queue_size=2, timeout=0.3, warm=False)
        await pool.start()
        try:
            results = await asyncio.gather(pool.submit("plan", {"seconds": 1.0}),
                                           pool.submit("plan", {"seconds": 0.0}),
                                           return_exceptions=True)
            assert all(isinstance(r, JobTimeout) for r in results), results
            done_when_answered = list(ran)
            while pool.depth():
                await asyncio.sleep(0.05)
            return done_when_answered
        finally:
            await pool.stop()

    assert asyncio.run(scenario()) == []  # both answered before the long step ended
    assert ran == [1.0]  # and the one queued behind it, past its limit, never ran


def test_the_pool_is_not_ready_while_its_only_worker_is_replaced(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """A killed worker takes its rebuild to come back: until then /readyz and new requests
    say not ready (503 not_ready), instead of ready and busy (the attack test's outage)."""
    import app.pool

    monkeypatch.setattr(app.pool, "_worker_main", fake_worker.slow_start_worker)

    async def scenario() -> tuple[bool, bool, bool, dict[str, Any]]:
        pool = ProcessPool(workers=1, queue_size=1, timeout=0.3, stop_grace=0.2)
        await pool.start()
        try:
            while not pool.ready:
                await asyncio.sleep(0.05)
            was_ready = pool.ready
            with pytest.raises(JobTimeout):  # the deaf worker is killed after the grace
                await pool.submit("sleep", {"seconds": 30})
            await asyncio.sleep(0.5)
            replacing = pool.ready
            with pytest.raises(PoolNotReady):
                await pool.submit("sleep", {"seconds": 0})
            while not pool.ready:
                await asyncio.sleep(0.05)
            return was_ready, replacing, pool.ready, await pool.submit("sleep", {"seconds": 0})
        finally:
            await pool.stop()

    was_ready, replacing, back, ok = asyncio.run(scenario())
    assert was_ready and not replacing and back and ok == {"slept": 0.0}


def test_client_disconnect_cancels_its_job() -> None:
    pool = FakePool(delay=30.0)
    app = _app(pool)
    body = json.dumps({"options": {"baselines": False}}).encode()

    async def scenario() -> None:
        first = True

        async def receive() -> dict[str, Any]:
            nonlocal first
            if first:
                first = False
                return {"type": "http.request", "body": body, "more_body": False}
            await asyncio.sleep(0.3)
            return {"type": "http.disconnect"}

        await asyncio.wait_for(_asgi(app, "POST", "/v1/plans", receive), 5)

    asyncio.run(scenario())
    assert pool.cancelled == 1


# --- 4. Memory: the response cache is bounded by bytes -----------------------------------

def test_response_cache_is_bounded_by_bytes() -> None:
    big = [0.5] * 100_000  # ~0.5 MB of JSON per response

    def answer(kind: str, payload: dict[str, Any]) -> dict[str, Any]:
        return {"force": payload["force"], "t": big, "responses": []}

    pool = FakePool(result=answer)
    with TestClient(_app(pool, cache_bytes=2_000_000, cache_size=256)) as c:
        for i in range(10):
            r = c.post("/v1/responses", json={"force": 1.0 + i})
            assert r.status_code == 200 and r.headers["x-cache"] == "miss"
        again = c.post("/v1/responses", json={"force": 1.0})
        metrics = c.get("/metrics").text
    assert again.headers["x-cache"] == "miss"  # evicted: 10 x 0.5 MB do not fit in 2 MB
    held = next(float(line.split()[-1]) for line in metrics.splitlines()
                if line.startswith("scara_cache_bytes "))
    assert 0 < held <= 2_000_000


def test_step_response_size_is_bounded() -> None:
    pool = FakePool()
    with TestClient(_app(pool)) as c:
        r = c.post("/v1/responses", json={"psi_count": 72, "samples": 2001})
    assert r.status_code == 422 and r.json()["loc"] == ["samples"]


# --- 6. Authorization --------------------------------------------------------------------

@pytest.mark.parametrize("header", [b"Bearer \xff", b"Bearer", b"Bearer ", b"Basic czNjcmV0",
                                    b"s3cret", b"Bearer s3cret extra", b"Bearer nope"])
def test_malformed_authorization_is_401(header: bytes) -> None:
    with TestClient(_app(FakePool(), token="s3cret"), raise_server_exceptions=False) as c:
        r = c.get("/v1/presets", headers={"Authorization": header})
    assert r.status_code == 401, r.text
    assert r.json()["error"] == "unauthorized" and r.json()["request_id"]
    assert r.headers["www-authenticate"] == "Bearer"


@pytest.mark.parametrize("scheme", ["Bearer", "bearer", "BEARER"])
def test_bearer_scheme_is_case_insensitive(scheme: str) -> None:
    with TestClient(_app(FakePool(), token="s3cret")) as c:
        r = c.get("/v1/presets", headers={"Authorization": f"{scheme} s3cret"})
    assert r.status_code == 200


def test_metrics_can_be_protected() -> None:
    with TestClient(_app(FakePool(), token="s3cret", protect_metrics=True)) as c:
        assert c.get("/metrics").status_code == 401
        ok = c.get("/metrics", headers={"Authorization": "Bearer s3cret"})
        assert ok.status_code == 200 and "scara_requests_total" in ok.text
        assert c.get("/healthz").status_code == 200


# --- 7. Cheap rejections never queue ----------------------------------------------------

# (route, body, error, loc): refused by the edge's checks, never by a worker.
# benchmarks/bench_rejections.py times them (a timed assertion here failed on a loaded machine)
CHEAP_REJECTIONS: list[tuple[str, dict[str, Any], str, list[Any]]] = [
    ("/v1/verifications", {"profile": {"t": [0, 0], "z": [0, 0]}}, "invalid_request",
     ["profile", "t"]),  # the case: now refused by the schema (sample spacing)
    ("/v1/verifications", {"profile": {"t": [0.1, 1], "z": [0, 1e-4]}},
     "invalid_parameter", ["profile", "t"]),
    ("/v1/plans", {"part": {"insertion_depth": 2e-5}}, "invalid_parameter",
     ["part", "insertion_depth"]),
    ("/v1/plans", {"part": {"chamfer_angle": 0.3, "friction": 0.5}},
     "self_locking_chamfer", ["part", "friction"]),
    ("/v1/plans", {"part": {"misalignment": 0.0003}}, "misalignment_too_large",
     ["part", "misalignment"]),
    ("/v1/plans", {"robot": {"joint_angles": [0, 0, 0]}}, "singular_configuration",
     ["robot", "joint_angles", 1]),
    # an arm below 1 Hz (1 N·m/rad joints) once took 91 s, 1e-3 N·m/rad the 300 s limit
    ("/v1/plans", {"robot": {"joint_stiffness": [1.0, 1.0, 1.0]}}, "invalid_parameter",
     ["robot", "joint_stiffness"]),
    # 50 s to the seated depth: once an error about a "profile.t" the request never sent
    ("/v1/plans", {"part": {"insertion_depth": 0.5}, "limits": {"max_z_velocity": 0.01}},
     "insertion_too_slow", ["limits", "max_z_velocity"]),
    ("/v1/plans", {"part": {"clearance": 1e-4, "insertion_depth": 0.1},
                   "limits": {"max_z_velocity": 0.001}},
     "insertion_too_slow", ["limits", "max_z_velocity"]),
    ("/v1/verifications", {"robot": {"joint_stiffness": [2e4, 1e4, 1e-6]},
                           "profile": {"t": [0, 1e-3], "z": [0, 1e-6]}},
     "invalid_parameter", ["robot", "joint_stiffness"]),
]


@pytest.mark.parametrize(("route", "body", "error", "loc"), CHEAP_REJECTIONS)
def test_cheap_rejections_skip_the_full_queue(route: str, body: dict[str, Any], error: str,
                                              loc: list[Any]) -> None:
    pool = FakePool(exc=PoolBusy("all workers are busy and the queue is full"))
    shapes = nlp.built_shapes()
    with TestClient(_app(pool)) as c:
        r = c.post(route, json=body)
    # a 422 although every worker is busy and the queue full: refused before the queue,
    # and without building a solver on the way
    assert r.status_code == 422, r.text
    assert r.json()["error"] == error and r.json()["loc"][: len(loc)] == loc
    assert not pool.jobs
    assert nlp.built_shapes() == shapes


# --- 8, 9, 10. Status codes as documented, all with request_id -------------------------

def test_oversize_chunked_body_is_413() -> None:
    def chunks() -> Iterator[bytes]:
        yield b'{"part": {"friction": 0.1}, "pad": "'
        for _ in range(50):
            yield b"x" * 100_000
        yield b'"}'

    with TestClient(_app(FakePool())) as c:
        r = c.post("/v1/plans", content=chunks(), headers={"content-type": "application/json"})
    assert r.status_code == 413, r.text
    assert r.json()["error"] == "body_too_large" and r.json()["request_id"]


def test_oversize_declared_body_is_413_with_request_id() -> None:
    with TestClient(_app(FakePool())) as c:
        r = c.post("/v1/plans", content=b"{" + b" " * 2_000_000 + b"}",
                   headers={"content-type": "application/json", "x-request-id": "big-1"})
    assert r.status_code == 413
    assert r.json()["request_id"] == "big-1" and r.headers["x-request-id"] == "big-1"


@pytest.mark.parametrize("raw", [b'{"options":', b'{"part": {"friction": 0.1,}}', b"\xff\xfe",
                                 b'{"part": ' + b"[" * 5000 + b"]" * 5000 + b"}",  # was a 500

                                 b'{"part": {"friction": 0.1}, "part": {"friction": 0.2}}',
                                 b'{"part": {"friction": 0.1, "friction": 0.2}}'])
def test_malformed_json_and_duplicate_keys_are_400(raw: bytes) -> None:
    pool = FakePool()
    with TestClient(_app(pool)) as c:
        r = c.post("/v1/plans", content=raw, headers={"content-type": "application/json"})
    assert r.status_code == 400, r.text
    assert r.json()["error"] in ("malformed_json", "duplicate_key")
    assert r.json()["request_id"]
    assert not pool.jobs


def test_body_read_timeout_is_408() -> None:
    app = _app(FakePool(), body_timeout=0.3)

    async def scenario() -> list[dict[str, Any]]:
        first = True

        async def receive() -> dict[str, Any]:
            nonlocal first
            if first:
                first = False
                return {"type": "http.request", "body": b'{"part": ', "more_body": True}
            await asyncio.sleep(3600)  # the client never sends the rest
            return {"type": "http.disconnect"}

        headers = [(b"content-type", b"application/json"), (b"content-length", b"100")]
        return await asyncio.wait_for(_asgi(app, "POST", "/v1/plans", receive, headers), 5)

    sent = asyncio.run(scenario())
    assert _status(sent) == 408
    assert _body(sent)["error"] == "body_timeout" and _body(sent)["request_id"]


@pytest.mark.parametrize(
    ("body", "loc"),
    [({"part": {"misalignment": "5e-5"}}, ["part", "misalignment"]),
     ({"limits": {"max_contact_force": "30"}}, ["limits", "max_contact_force"]),
     ({"options": {"sample_period": "0.001"}}, ["options", "sample_period"]),
     ({"robot": {"link_lengths": ["0.4", 0.25, 0.0]}}, ["robot", "link_lengths", 0]),
     ({"part": {"friction": True}}, ["part", "friction"])],
)
def test_numbers_sent_as_strings_are_422(body: dict[str, Any], loc: list[Any]) -> None:
    pool = FakePool()
    with TestClient(_app(pool)) as c:
        r = c.post("/v1/plans", json=body)
    assert r.status_code == 422, r.text
    assert r.json()["loc"] == loc
    assert not pool.jobs


# --- 11 and 14. A live server: graceful shutdown within the grace period, JSON logs ------

def _port() -> int:
    port = free_port(PORTS)
    if port is None:
        pytest.skip("no free port in 8610-8619")
    return port


def _serve_fake(port: int, **env: str) -> subprocess.Popen[bytes]:
    """``scara-insert serve`` with fake workers (tests/fake_worker.py)."""
    code = ("import app.pool, tests.fake_worker as f; app.pool._worker_main = f.sleepy_worker; "
            f"from app.cli import main; main(['serve', '--port', '{port}'])")
    full = {**os.environ, "SCARA_INSERT_WORKERS": "1", "SCARA_INSERT_ANNOUNCE": "0",
            "SCARA_INSERT_LOG_LEVEL": "info", **env}
    return subprocess.Popen([sys.executable, "-c", code], cwd=ROOT, env=full,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)


def test_sigterm_cancels_in_flight_work_within_the_grace_period() -> None:
    port = _port()
    url = f"http://127.0.0.1:{port}"
    proc = _serve_fake(port, SCARA_INSERT_SHUTDOWN_GRACE="1")
    try:
        wait_ready(url, proc, 30, poll=0.1)
        slow: dict[str, Any] = {}

        def post() -> None:  # the fake worker sleeps 60 s on a plan that sets misalignment
            try:
                slow["r"] = httpx.post(f"{url}/v1/plans", json={"part": {"misalignment": 5e-5}},
                                       timeout=90)
            except httpx.HTTPError as exc:
                slow["r"] = exc

        t = threading.Thread(target=post)
        t.start()
        time.sleep(1.0)
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=8)
        except subprocess.TimeoutExpired:
            pytest.fail("SIGTERM waited for the in-flight solve instead of the grace period")
        took = time.monotonic() - t0
        t.join(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    _, err = proc.communicate()
    assert took < 5.0
    # the request still in flight gets the documented JSON 503, not uvicorn's plain-text 500
    r = slow["r"]
    assert isinstance(r, httpx.Response), r
    assert r.status_code == 503 and r.json()["error"] == "shutting_down", r.text
    assert r.headers["retry-after"]
    lines = [line for line in err.decode().splitlines() if line.strip()]
    assert lines, "the server logged nothing"
    plain = []
    for line in lines:
        try:
            json.loads(line)
        except ValueError:
            plain.append(line)
    assert not plain, plain[:5]


def test_killed_server_takes_its_workers_along() -> None:
    port = _port()
    url = f"http://127.0.0.1:{port}"
    proc = _serve_fake(port)
    try:
        wait_ready(url, proc, 30, poll=0.1)
        workers = [int(e.name) for e in Path("/proc").iterdir() if e.name.isdigit()
                   and _ppid(int(e.name)) == proc.pid
                   and b"spawn_main" in (e / "cmdline").read_bytes()]
        assert workers
        scratch = [Path(os.readlink(f"/proc/{pid}/cwd")) for pid in workers]
        assert all(d.name.startswith("scara_insert_worker_") for d in scratch)
        # keep the worker busy (the fake sleeps 60 s on this plan), as a solving one is
        t = threading.Thread(target=lambda: _quietly(httpx.post, f"{url}/v1/plans",
                                                      json={"part": {"misalignment": 5e-5}},
                                                      timeout=30), daemon=True)
        t.start()
        time.sleep(1.0)
        proc.kill()
        proc.wait()
        for pid in workers:
            assert _wait_dead(pid, 5), "a worker outlived its server"
        assert not any(d.exists() for d in scratch), "a dead server's worker left its scratch"
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def _quietly(call: Any, *args: Any, **kwargs: Any) -> None:
    with contextlib.suppress(httpx.HTTPError):
        call(*args, **kwargs)


def _ppid(pid: int) -> int:
    try:
        return int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[1])
    except (OSError, IndexError, ValueError):
        return -1


# --- 12. Docs are self-hosted -------------------------------------------------------------

def test_docs_reference_no_external_host() -> None:
    import re

    with TestClient(_app(FakePool())) as c:
        for page in ("/docs", "/redoc"):
            r = c.get(page)
            assert r.status_code == 200
            external = re.findall(r"(?:https?:)?//[A-Za-z0-9.-]+\.[A-Za-z]{2,}", r.text)
            assert not external, (page, external)
            assets = re.findall(r'(?:src|href)=["\']([^"\']+)["\']', r.text)
            assert assets, page
            for asset in assets:
                assert c.get(asset).status_code == 200, asset


# --- 13. /readyz means the default plan is cached ----------------------------------------

def test_readyz_waits_for_the_default_plan() -> None:
    pool = FakePool(result={"status": "optimal"}, delay=0.3)
    with TestClient(_app(pool, warm_up=True)) as c:
        deadline = time.monotonic() + 10
        while c.get("/readyz").status_code != 200 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert c.get("/readyz").status_code == 200
        r = c.post("/v1/plans", json={})
    assert r.status_code == 200 and r.headers["x-cache"] == "hit"
    assert pool.jobs == [("plan", PlanRequest().model_dump(mode="json"))]


def test_a_default_plan_over_the_time_limit_is_not_retried_and_the_service_turns_ready(
        capsys: pytest.CaptureFixture[str]) -> None:
    """Worker processes retry a crashed priming job (503), and a timed-out one (504) once; a
    second timeout would only time out again: with a solve_timeout shorter than the default
    plan the server used to retry it forever and never turn ready."""

    class Flaky(FakePool):
        """Crashes on the first job, then times out."""

        async def submit(self, kind: str, payload: dict[str, Any],
                         estimate: float | None = None, limit: float | None = None
                         ) -> dict[str, Any]:
            self.exc = WorkerCrashed("gone") if not self.jobs else JobTimeout("over 3 s")
            return await super().submit(kind, payload, estimate, limit)

    pool = Flaky()
    with TestClient(_app(pool, worker_mode="process")) as c:
        deadline = time.monotonic() + 10
        while c.get("/readyz").status_code != 200 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert c.get("/readyz").status_code == 200
        time.sleep(2 * PRIME_RETRY)  # no further attempt comes
        r = c.post("/v1/plans", json={})
    assert len(pool.jobs) == 4  # the crash, two timeouts, then this request (not cached)
    assert r.status_code == 504 and r.json()["error"] == "timeout"
    assert "default plan exceeds solve_timeout: ready without it cached" in capsys.readouterr().err


# --- 14. Request ids are capped ------------------------------------------------------------

def test_request_id_is_capped() -> None:
    with TestClient(_app(FakePool())) as c:
        r = c.get("/healthz", headers={"X-Request-ID": "x" * 50_000})
        ok = c.get("/healthz", headers={"X-Request-ID": "cell-7:run-42"})
    assert 0 < len(r.headers["x-request-id"]) <= 128
    assert ok.headers["x-request-id"] == "cell-7:run-42"


def test_non_finite_results_are_null_in_valid_json() -> None:
    """A verification whose simulation blew up reports failure; its JSON stays JSON."""
    failed = {"passed": False, "reason": "the simulation produced non-finite forces",
              "peak_contact_force": float("inf"), "peak_contact_force_per_psi": [1.0, math.nan]}
    with TestClient(_app(FakePool(result=failed))) as c:
        r = c.post("/v1/verifications", json={"profile": {"t": [0, 0.01], "z": [0, 1e-4]}})
    assert r.status_code == 200

    def refuse(token: str) -> None:
        raise ValueError(f"{token} is not JSON")

    body = json.loads(r.content, parse_constant=refuse)
    assert body["passed"] is False and body["peak_contact_force"] is None
    assert body["peak_contact_force_per_psi"] == [1.0, None]
