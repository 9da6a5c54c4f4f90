"""Valid but hostile use (issue: fair and bounded under hostile requests): regression tests."""

from __future__ import annotations

import asyncio
import contextlib
import http.client
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from fastapi.testclient import TestClient

from app import jobs, precheck
from app.main import MACHINE_SPEED_MAX, SharedJobs, create_app
from app.settings import Settings
from schemas.plan import PlanRequest
from solver import baselines as baselines_module
from solver import budget
from solver.baselines import best_constant_speed, constant_speed_profile
from solver.budget import time_limit
from solver.constants import VERIFY_COST_BUDGET
from solver.errors import Cancelled, InfeasibleProblem, TooExpensive
from solver.params import Chamfer, Limits, ibm7545
from solver.profile import Profile
from solver.verify import check_cost, estimated_cost
from tests.helpers import FakePool, free_port, started, wait_ready

PORTS = range(8640, 8650)  # this file's ports for live servers
ROOT = Path(__file__).resolve().parents[1]


# The app on a real uvicorn in its own process, configured as ``scara-insert serve`` runs it
# (app.cli._serve), with a fake pool: what reaches its stderr is what an operator's log gets.
_SERVE = """
import sys, uvicorn
from app.main import configure_logging, create_app
from app.settings import Settings
from tests.helpers import FakePool
def factory():  # built by uvicorn after its own logging set-up, as app.main:app_factory is
    return create_app(Settings(worker_mode="inline", log_level="info", warm_up=False),
                      pool=FakePool())
configure_logging("info")
uvicorn.run(factory, factory=True, host="127.0.0.1", port=int(sys.argv[1]), log_level="info",
            access_log=False, log_config=None)
"""


@contextlib.contextmanager
def _serve() -> Iterator[tuple[str, list[str]]]:
    """The _SERVE server on a free port: its URL, and its stderr once it has stopped."""
    port = free_port(PORTS)
    if port is None:
        pytest.skip("no free port")
    proc = subprocess.Popen([sys.executable, "-c", _SERVE, str(port)], cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    url = f"http://127.0.0.1:{port}"
    err: list[str] = []
    try:
        wait_ready(url, proc, 30, poll=0.1)
        yield url, err
    finally:
        proc.send_signal(signal.SIGINT)
        err.append(proc.communicate(timeout=20)[1].decode())


def test_a_request_is_logged_once_without_its_query_string() -> None:
    """Row 8: uvicorn's access lines (client ip:port, full query string) came on top of the
    app's own line, though ``serve`` passes ``access_log=False``."""
    with _serve() as (url, stderr):
        r = httpx.get(f"{url}/healthz?token=s3cret-token", timeout=5)
        assert r.status_code == 200
        time.sleep(0.3)  # the app logs after the response is sent
    err = stderr[0]
    assert "s3cret-token" not in err and "token=" not in err
    lines = [json.loads(line) for line in err.splitlines() if line.startswith("{")]
    requests = [e for e in lines if e.get("message") == "request"
                and e.get("path") == "/healthz"]
    assert len(requests) == 1, err[-2000:]
    assert not [e for e in lines if e.get("logger") == "uvicorn.access"], err[-2000:]
    assert not [line for line in err.splitlines() if not line.startswith("{")], err[-2000:]


def test_a_body_too_large_gets_a_readable_413() -> None:
    """Row 9: a chunked 5 MB body (Python's http.client) had its connection reset before the
    413 could be read. The server now reads and drops the rest of the body (up to
    MAX_DRAIN_BYTES) before it answers and closes; declared or streamed, every try reads it."""
    with _serve() as (url, _):
        host, port = url.removeprefix("http://").split(":")
        chunk = b"x" * 65_536
        for attempt in range(12):
            conn = http.client.HTTPConnection(host, int(port), timeout=20)
            if attempt % 2:  # chunked: the limit is found while streaming
                conn.request("POST", "/v1/plans", body=iter([chunk] * 80),
                             headers={"Content-Type": "application/json"},
                             encode_chunked=True)
            else:  # declared: refused from the header, the body still on its way
                conn.request("POST", "/v1/plans", body=chunk * 80,
                             headers={"Content-Type": "application/json"})
            r = conn.getresponse()
            assert r.status == 413
            assert json.loads(r.read())["error"] == "body_too_large"
            conn.close()


def _until_ready(client: TestClient, seconds: float = 10.0) -> None:
    """Wait for /readyz 200 (the app's start-up plan of the default, on its pool)."""
    deadline = time.monotonic() + seconds
    while client.get("/readyz").status_code != 200:
        assert time.monotonic() < deadline
        time.sleep(0.05)


def test_the_docs_page_does_not_keep_the_token() -> None:
    """Row 6: Swagger UI's persistAuthorization wrote the bearer token to localStorage, in
    plain text, for good. The docs page must keep it in memory only."""
    app = create_app(Settings(worker_mode="inline", log_level="warning", warm_up=False,
                              token="x" * 16), pool=FakePool())
    with TestClient(app) as client:
        html = client.get("/docs").text
    assert '"persistAuthorization": false' in html
    assert '"persistAuthorization": true' not in html


def test_large_valid_answers_never_evict_the_default_plan() -> None:
    """Row 3: 14 valid 4 MB step responses evicted ``{}`` from a 64 MB cache while /readyz
    stayed 200; the next ``POST {}`` was a fresh plan. The default is pinned, and no single
    answer may take more than cache_entry_bytes."""
    big = [0.5] * 60_000  # ~0.3 MB of JSON per answer

    def answer(kind: str, payload: dict[str, Any]) -> dict[str, Any]:
        if kind == "plan":
            return {"status": "optimal", "duration": 0.025}
        return {"force": payload["force"], "t": big, "responses": []}

    pool = FakePool(result=answer)
    app = create_app(Settings(worker_mode="inline", log_level="warning", warm_up=True,
                              cache_bytes=1_000_000, cache_entry_bytes=400_000), pool=pool)
    with TestClient(app) as c:
        _until_ready(c)
        for i in range(12):  # 12 x 0.3 MB through a 1 MB cache
            r = c.post("/v1/responses", json={"force": 1.0 + i})
            assert r.status_code == 200
        assert c.get("/readyz").status_code == 200
        default = c.post("/v1/plans", json={})
        assert default.status_code == 200 and default.headers["x-cache"] == "hit"
        recent = c.post("/v1/responses", json={"force": 12.0})
        assert recent.headers["x-cache"] == "hit"  # the LRU still works around the pin
        held = next(float(line.split()[-1]) for line in c.get("/metrics").text.splitlines()
                    if line.startswith("scara_cache_bytes "))
        assert 0 < held <= 1_000_000
    plans = [job for job in pool.jobs if job[0] == "plan"]
    assert len(plans) == 1  # the default was planned once, at start-up


def test_an_answer_over_the_entry_cap_is_not_cached() -> None:
    big = [0.5] * 200_000  # ~1 MB

    def answer(kind: str, payload: dict[str, Any]) -> dict[str, Any]:
        return {"force": payload["force"], "t": big, "responses": []}

    pool = FakePool(result=answer)
    app = create_app(Settings(worker_mode="inline", log_level="warning", warm_up=False,
                              cache_bytes=64_000_000, cache_entry_bytes=500_000), pool=pool)
    with TestClient(app) as c:
        first = c.post("/v1/responses", json={"force": 3.0})
        again = c.post("/v1/responses", json={"force": 3.0})
    assert first.status_code == again.status_code == 200
    assert again.headers["x-cache"] == "miss" and len(pool.jobs) == 2


@pytest.mark.parametrize("steps", [0, 1, 2, 3])
def test_joining_a_job_its_last_waiter_just_cancelled_gets_an_answer(steps: int) -> None:
    """Row 7: a request joining a shared job just as its last waiter cancelled it got the
    CancelledError (uvicorn's plain-text 500). Whichever step of the cancel it joins at,
    it now gets the answer of a new job."""
    started: list[int] = []

    async def scenario() -> bytes:
        jobs = SharedJobs()

        async def job() -> bytes:
            started.append(1)
            await asyncio.sleep(0.05)
            return b"answer"

        first = asyncio.create_task(jobs.join("k", job))
        await asyncio.sleep(0.01)  # the job runs
        first.cancel()  # its only waiter leaves: it cancels the job
        for _ in range(steps):
            await asyncio.sleep(0)
        second = asyncio.create_task(jobs.join("k", job))
        with pytest.raises(asyncio.CancelledError):
            await first
        return await second

    assert asyncio.run(scenario()) == b"answer"
    assert len(started) == 2  # the cancelled job, and a new one for the joiner


def _dwell_request(seconds: float, psi_count: int) -> dict[str, Any]:
    """Row 1's shape: 2048 samples that dwell at z = 20 µm (inside the chamfer), then seat."""
    dwell = np.linspace(0.0, seconds, 2040)
    seat = seconds + np.linspace(0.01, 0.09, 8)
    t = np.concatenate([dwell, seat])
    z = np.concatenate([np.minimum(dwell / 0.01, 1.0) * 20e-6, np.full(8, 0.01)])
    z[-8:] = np.linspace(20e-6, 0.01, 9)[1:]
    return {"profile": {"t": t.tolist(), "z": z.tolist()}, "verify_psi_count": psi_count}


def test_a_verification_over_its_cost_budget_is_refused_at_once() -> None:
    """Row 1: 2048 samples dwelling in the chamfer for 9.9 s at 144 directions held a worker
    for 288 CPU-s and were answered 504 after 300 s. The estimate (solver.verify) refuses it
    before it is queued, naming what drives the cost; an ordinary profile is admitted."""
    pool = FakePool(result={"passed": True})
    app = create_app(Settings(worker_mode="inline", log_level="warning", warm_up=False),
                     pool=pool)
    with TestClient(app) as c:
        t0 = time.perf_counter()
        r = c.post("/v1/verifications", json=_dwell_request(9.9, 144))
        took = time.perf_counter() - t0
        assert r.status_code == 422, r.text
        body = r.json()
        assert body["error"] == "too_expensive" and body["loc"] == ["profile", "t"]
        assert "verify_psi_count" in body["message"] and "144 directions" in body["message"]
        assert not pool.jobs  # never queued
        assert took < 5  # answered from the server process (a verification takes seconds)
    robot, chamfer, limits = ibm7545(), Chamfer(), Limits()
    slow = constant_speed_profile(0.2e-3, chamfer, limits)  # 0.2 mm/s: 0.21 s in the chamfer
    cost, window, directions = estimated_cost(robot, chamfer, limits, slow, 72)
    assert window == pytest.approx(chamfer.corner_depth(limits.max_contact_force) / 0.2e-3,
                                   rel=0.05)
    assert directions == 72 and cost < VERIFY_COST_BUDGET
    assert check_cost(robot, chamfer, limits, slow, 72) == cost
    with pytest.raises(TooExpensive):  # the same dwell, shorter, at the stiffest grid
        check_cost(robot, chamfer.replace(contact_stiffness=1e8), limits,
                   constant_speed_profile(0.02e-3, chamfer, limits), 144)


def test_samples_past_the_corner_do_not_hide_a_dwell_in_the_chamfer() -> None:
    """Review finding: the window is the interpolated profile's, as the verifier simulates
    it. Three samples, all past the corner but the last two 10 s apart, with rates that
    take the quintic back into the chamfer in between, were estimated at 1.5 CPU-s."""
    robot, chamfer, limits = ibm7545(), Chamfer(), Limits()
    corner = chamfer.corner_depth(limits.max_contact_force)
    profile = Profile(np.array([0.0, 0.01, 9.9, 9.95]),
                      np.array([0.0, 1.05 * corner, 1.05 * corner, 0.01]),
                      np.array([0.0, -0.02, 0.02, 0.0]))
    cost, window, _ = estimated_cost(robot, chamfer, limits, profile, 144)
    assert window > 9.0 and cost > VERIFY_COST_BUDGET
    with pytest.raises(TooExpensive):
        check_cost(robot, chamfer, limits, profile, 144)


def test_a_client_waiting_for_100_continue_is_refused_without_uploading() -> None:
    """Review finding: draining a too-large declared body made uvicorn send 100 Continue and
    invited the whole upload only to drop it; the 413 now comes first."""
    with _serve() as (url, _):
        host, port = url.removeprefix("http://").split(":")
        with socket.create_connection((host, int(port)), timeout=10) as s:
            s.sendall(b"POST /v1/plans HTTP/1.1\r\nHost: x\r\nContent-Type: application/json"
                      b"\r\nContent-Length: 5000000\r\nExpect: 100-continue\r\n\r\n")
            head = s.recv(4096)
    assert head.startswith(b"HTTP/1.1 413"), head[:200]


# --- row 2: admission on the work queued and running, by each job's own estimate ------------


@pytest.fixture
def fake_workers(monkeypatch: pytest.MonkeyPatch) -> None:
    """Worker processes whose jobs sleep ``payload["seconds"]`` (tests/fake_worker.py)."""
    import app.pool
    from tests import fake_worker

    monkeypatch.setattr(app.pool, "_worker_main", fake_worker.sleepy_worker)


def test_a_long_job_turns_a_fresh_plan_away_at_once_with_its_remaining_time(
        fake_workers: None) -> None:
    """One worker runs a job estimated at 40 s (row 1's verification): a fresh plan gets 503
    in milliseconds with Retry-After from that estimate, although every job before was cheap
    (the old running mean, ~0 s, let it queue for the whole long job)."""
    from app.pool import PoolBusy, ProcessPool

    async def scenario() -> tuple[PoolBusy, float, dict[str, Any]]:
        pool = ProcessPool(workers=1, queue_size=8, timeout=60.0, max_wait=5.0)
        await started(pool)
        try:
            for _ in range(5):  # a cheap history
                await pool.submit("plan", {"seconds": 0.0}, 0.1)
            long = asyncio.create_task(pool.submit("verifications", {"seconds": 2.0}, 40.0))
            await asyncio.sleep(0.3)
            t0 = time.monotonic()
            try:
                await pool.submit("plan", {"seconds": 0.0}, 5.0)
            except PoolBusy as exc:
                refused, after = exc, time.monotonic() - t0
            else:
                pytest.fail("the plan was queued behind a 40 s job")
            await long
            return refused, after, await pool.submit("plan", {"seconds": 0.0}, 5.0)
        finally:
            await pool.stop()

    refused, after, later = asyncio.run(scenario())
    assert after < 0.5
    assert refused.retry_after == pytest.approx(39.7, abs=1.0)
    assert "expected wait (~40 s" in str(refused)
    assert later == {"slept": 0.0}  # the worker serves again once it is free


def test_background_jobs_leave_one_worker_to_plans(fake_workers: None) -> None:
    """Two workers, two verifications of 1.5 s queued first: a plan starts at once on the
    worker they may not both take, and the verifications run one after the other."""
    from app.pool import ProcessPool

    async def scenario() -> tuple[float, float]:
        pool = ProcessPool(workers=2, queue_size=8, timeout=60.0, max_wait=None)
        await started(pool)
        try:
            t0 = time.monotonic()
            background = [asyncio.create_task(pool.submit("verifications", {"seconds": 1.5},
                                                          1.5)) for _ in range(2)]
            await asyncio.sleep(0.2)
            t1 = time.monotonic()
            assert await pool.submit("plan", {"seconds": 0.0}, 0.1) == {"slept": 0.0}
            plan_wait = time.monotonic() - t1
            await asyncio.gather(*background)
            return plan_wait, time.monotonic() - t0
        finally:
            await pool.stop()

    plan_wait, both = asyncio.run(scenario())
    assert plan_wait < 0.5  # not behind a verification
    assert both >= 3.0  # one worker for both: they did not take the plans' worker


def test_a_busy_answer_says_when_to_come_back() -> None:
    from app.pool import PoolBusy

    pool = FakePool(exc=PoolBusy("every worker is busy", retry_after=41.2))
    app = create_app(Settings(worker_mode="inline", log_level="warning", warm_up=False),
                     pool=pool)
    with TestClient(app) as c:
        r = c.post("/v1/plans", json={"part": {"friction": 0.16}})
    assert r.status_code == 503 and r.json()["error"] == "busy"
    assert r.headers["retry-after"] == "42"


# --- row 4: an idle worker gives back what its last jobs built ---------------------------------

_IDLE = """
import json
from app import jobs
from solver.nlp import Shape, built_shapes, get_nlp
get_nlp(jobs.default_shape())
get_nlp(Shape(1, 4))  # what a request of another shape built
jobs._PLANNER._memory[Shape(1, 4)] = []  # and remembered
jobs.idle()
print(json.dumps({"built": [[s.psi_count, s.intervals] for s in built_shapes()],
                  "remembered": [[s.psi_count, s.intervals] for s in jobs._PLANNER._memory]}))
"""


@pytest.mark.parametrize("keep", [False, True])
def test_an_idle_worker_drops_every_shape_but_the_default(keep: bool) -> None:
    env = {**os.environ, "SCARA_INSERT_KEEP_SHAPES": str(keep).lower()}
    run = subprocess.run([sys.executable, "-c", _IDLE], cwd=ROOT, env=env, capture_output=True,
                         text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-2000:]
    out = json.loads(run.stdout.strip().splitlines()[-1])
    if keep:
        assert out["built"] == [[8, 40], [1, 4]] and out["remembered"] == [[1, 4]]
    else:
        assert out["built"] == [[8, 40]] and out["remembered"] == []


def test_every_job_is_held_to_twice_its_estimate_and_5_s() -> None:
    """Target: no job holds a worker longer than twice its admitted estimate plus 5 s. Step
    responses: their cost model is simple and sound. Verifications: their failing grid is
    their verdict unrefined (a dwelling profile's refinement took 16x its grid;
    benchmarks/bench_verify_cost.py). Plans: their cost varies tenfold with the arm and part,
    so the job stops optimising in time to answer within the limit (app.jobs.plan_job); the
    estimate sees the arm (a damped one's is larger). Plans are held once the default plan
    at start-up has measured this machine (here a pool that answers at once: factor 1);
    without that measurement they keep the solve timeout."""
    robot, chamfer, limits = ibm7545(), Chamfer(), Limits()
    slow = constant_speed_profile(0.2e-3, chamfer, limits)
    assert slow.v is not None and slow.a is not None
    body = {"profile": {"t": slow.t.tolist(), "z": slow.z.tolist(), "z_velocity": slow.v.tolist(),
                        "z_acceleration": slow.a.tolist()}}
    pool = FakePool(result={"passed": True})
    app = create_app(Settings(worker_mode="inline", log_level="warning", warm_up=True),
                     pool=pool)
    with TestClient(app) as c:
        _until_ready(c)
        c.post("/v1/verifications", json=body)
        c.post("/v1/responses", json={"samples": 401, "psi_count": 72})
        c.post("/v1/plans", json={"part": {"friction": 0.16}})
        c.post("/v1/plans", json={"robot": {"preset": "ibm7545-damped"}})
    (_, prime_limit), (v_wait, v_limit), (r_wait, r_limit), (p_wait, p_limit), \
        (d_wait, d_limit) = pool.costs
    assert prime_limit is None
    share = precheck.EXPECTED_SHARE
    # the limit from its estimated CPU time; the wait from the wall time it is expected to
    # take, its threads at once
    cpu = check_cost(robot, chamfer, limits, slow, 72)
    assert v_limit == pytest.approx(2 * cpu + 5)
    assert v_wait == pytest.approx(share["verifications"] * precheck.verification_wall(
        cpu, precheck.verification_parallelism(1)))
    assert v_wait < cpu
    # as many workers as cores: each verification has one core, its wall time its CPU time
    assert precheck.verification_parallelism(len(os.sched_getaffinity(0))) == 1
    assert precheck.verification_wall(cpu, 1) == pytest.approx(cpu)
    r_est = 0.05 + 2.5e-5 * 72 * 401
    assert r_limit == pytest.approx(2 * r_est + 5) and r_wait == pytest.approx(
        share["responses"] * r_est)
    assert p_wait is not None and d_wait is not None
    p_est, d_est = p_wait / share["plan"], d_wait / share["plan"]
    assert p_est > 4 and p_limit == pytest.approx(2 * p_est + 5)
    assert d_est > 2 * p_est and d_limit == pytest.approx(2 * d_est + 5)
    unmeasured = FakePool(result={"passed": True})
    with TestClient(create_app(Settings(worker_mode="inline", log_level="warning",
                                        warm_up=False), pool=unmeasured)) as c:
        c.post("/v1/plans", json={"part": {"friction": 0.16}})
    assert unmeasured.costs == [(p_wait, None)]


def test_the_wait_counts_the_time_expected_not_the_estimate_that_sets_the_limit() -> None:
    """Row 2's Retry-After: the estimates are upper-side because they set the limits, and a
    wait that counted them whole was 1.9-2.9x the time really left (bench_service H). The
    wait counts each kind's measured share of its estimate, never more than the estimate, and
    a kind that is not measured (batch holes) whole."""
    for kind, share in precheck.EXPECTED_SHARE.items():
        assert 0.25 <= share < 1.0, kind
        assert precheck.expected_wall(kind, 10.0, 1) == pytest.approx(share * 10.0)
    assert precheck.expected_wall("batch_plan", 10.0, 2) == 10.0
    # a verification's: the share of its wall time, which its parallel threads shorten
    two = precheck.expected_wall("verifications", 24.4, 2)
    assert two == pytest.approx(precheck.EXPECTED_SHARE["verifications"] *
                                precheck.verification_wall(24.4, 2))
    assert two < precheck.expected_wall("verifications", 24.4, 1)


def _primed(monkeypatch: pytest.MonkeyPatch, prime_cost: float, delay: float,
            plan: dict[str, Any] | None = None) -> FakePool:
    """A server on a pool whose every job takes ``delay`` s, its start-up plan estimated at
    ``prime_cost`` s, started until ready (and ``plan`` then posted, answered 200)."""
    monkeypatch.setattr(precheck, "prime_cost", lambda: prime_cost)
    pool = FakePool(delay=delay, result={"status": "optimal"})
    app = create_app(Settings(worker_mode="inline", log_level="warning", warm_up=True),
                     pool=pool)
    with TestClient(app) as c:
        _until_ready(c)
        if plan is not None:
            assert c.post("/v1/plans", json=plan).status_code == 200
    return pool


def test_estimates_are_this_machines_seconds_measured_by_the_default_plan(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """The default plan at start-up is not held to its estimate: it measures this machine
    against its own estimate (warm: the workers' warm-up planned it already). A pool that
    takes 0.3 s for a plan estimated at 0.1 s is 3x slower than the
    reference (counted as at most MACHINE_SPEED_MAX, never below 1), and every later job's
    estimate, so its limit and the wait it is admitted by (its expected share of it), is
    scaled by that."""
    monkeypatch.setattr(precheck, "plan", lambda req: 0.1)
    pool = _primed(monkeypatch, 0.1, 0.3, {"part": {"friction": 0.16}})
    (prime_wait, prime_limit), (wait, limit) = pool.costs
    share = precheck.EXPECTED_SHARE["plan"]
    assert prime_wait == pytest.approx(share * 0.1) and prime_limit is None
    assert limit is not None and wait is not None
    est = (limit - 5) / 2  # the estimate on this machine, what the limit is made of
    assert 0.3 <= est <= 0.1 * MACHINE_SPEED_MAX
    assert wait == pytest.approx(share * est)  # the wait: the time expected, as fast
    # 3x slower, within the factor's range: nothing is left for the pace's prior
    assert pool.pace_prior == pytest.approx(1.0)


def test_a_machine_faster_than_the_reference_starts_the_waits_pace_below_one(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """The machine speed factor never goes below 1 (it also sets every job's limit, and a
    fast hour would otherwise cut plans short in the next slow one), so on a machine faster
    than the reference the start-up plan's measurement starts the wait's pace instead: a
    plan estimated at 1 s that takes ~0.4 s gives a prior of ~0.4 (the pace bounds it)."""
    pool = _primed(monkeypatch, 1.0, 0.4)
    assert pool.pace_prior is not None and 0.4 <= pool.pace_prior < 0.6


def test_a_plan_jobs_steps_share_its_limit_by_their_estimates() -> None:
    """app.jobs: the planning loop gets the share of the job's time left that its estimate is
    of the loop's, the answer's verification's and the baselines'; no limit, no budget. The
    estimate sees the arm: a damped arm's bore windows, a stiff contact's verifier
    directions."""
    req = PlanRequest()
    loop, answer, base = precheck.plan_parts(req)
    assert jobs._share(loop, answer + base) is None
    with time_limit(30.0):
        share = jobs._share(loop, answer + base)
    assert share is not None and share == pytest.approx(30 * loop / (loop + answer + base),
                                                        rel=1e-3)
    assert precheck.plan(req) == pytest.approx(loop + base)
    damped = precheck.plan_parts(PlanRequest.model_validate(
        {"robot": {"preset": "ibm7545-damped"}}))
    assert damped[0] > 3 * loop and damped[2] > base
    stiff = precheck.plan_parts(PlanRequest.model_validate(
        {"part": {"contact_stiffness": 7e7}}))
    assert stiff[1] > 2 * answer and stiff[2] > 2 * base  # the verifier's 192 directions


def _searching() -> list[str]:
    return [t.name for t in threading.enumerate() if t.name == "constant-speed"]


def test_a_plan_jobs_constant_speed_is_searched_beside_its_plan_and_ends_with_it(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """app.jobs.plan_job: the best constant speed's search runs while the plan is optimised (a
    thread of its own, on one verifier lane while the plan runs), on an undamped
    arm and a damped one, and its answer is the one searched alone. A plan that fails leaves
    no search running: it is stopped (Cancelled) and waited for before the error goes up."""
    during: list[list[str]] = []
    lanes: list[int | None] = []
    outcome: list[str] = []
    memories: list[object] = []
    real_plan, real_search = jobs._PLANNER.plan, baselines_module.best_constant_speed
    # the worker's memory of searches, empty: what the module's other tests searched would
    # move this search's start (solver.baselines.SpeedMemory)
    monkeypatch.setattr(jobs, "_SPEEDS", baselines_module.SpeedMemory())

    def plan(*args: Any, **kwargs: Any) -> Any:
        during.append(_searching())
        return real_plan(*args, **kwargs)

    def search(*args: Any, **kwargs: Any) -> Any:
        memories.append(kwargs.get("memory"))
        lanes.append(budget.threads())
        try:
            found = real_search(*args, **kwargs)
        except Cancelled:
            outcome.append("cancelled")
            raise
        lanes.append(budget.threads())
        outcome.append("done")
        return found

    monkeypatch.setattr(jobs._PLANNER, "plan", plan)
    # the job searches through solver.baselines.constant_speed_beside
    monkeypatch.setattr(baselines_module, "best_constant_speed", search)
    out = jobs.plan_job({"options": {"psi_count": 4, "intervals": 20}})
    assert during == [["constant-speed"]] and _searching() == []
    # one lane beside the plan (every lane after it: widen(), tested in test_plan; whether the
    # search is still running then depends on the machine)
    assert lanes[0] == 1 and outcome == ["done"]
    alone = best_constant_speed(ibm7545(), Chamfer(), Limits())
    assert out["baselines"]["constant_speed"]["velocity"] == pytest.approx(alone.velocity,
                                                                           rel=1e-12)
    # searched with the worker's memory, and remembered there
    assert memories == [jobs._SPEEDS] and len(jobs._SPEEDS) == 1

    def fails(*args: Any, **kwargs: Any) -> Any:
        during.append(_searching())
        time.sleep(0.05)  # the search is under way
        raise InfeasibleProblem("no plan", field="part")

    monkeypatch.setattr(jobs._PLANNER, "plan", fails)
    for body in ({}, {"robot": {"preset": "ibm7545-damped"}}):
        during.clear()
        outcome.clear()
        with pytest.raises(InfeasibleProblem):
            jobs.plan_job(body)
        assert during == [["constant-speed"]] and _searching() == []
        assert outcome == ["cancelled"]  # stopped, not searched to its end
    # a batch hole's job (warm_start False) searches without the worker's memory
    memories.clear()
    with pytest.raises(InfeasibleProblem):
        jobs.plan_job({}, warm_start=False, held=False)
    assert memories == [None]
