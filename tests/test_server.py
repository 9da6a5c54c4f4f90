"""The real server: uvicorn on a free loopback port with a process pool of solver workers."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from tests.helpers import wait_ready

ROOT = Path(__file__).resolve().parents[1]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _workers(server_pid: int) -> list[int]:
    """Worker processes of the server (spawned multiprocessing children), from /proc."""
    pids = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text().split()
            cmd = (entry / "cmdline").read_bytes().replace(b"\0", b" ")
        except OSError:
            continue
        if int(stat[3]) == server_pid and b"spawn_main" in cmd:
            pids.append(int(entry.name))
    return pids


@pytest.fixture(scope="module")
def server() -> Iterator[tuple[str, subprocess.Popen[bytes]]]:
    port = _free_port()
    env = {**os.environ, "SCARA_INSERT_WORKERS": "1", "SCARA_INSERT_WORKER_MODE": "process",
           "SCARA_INSERT_LOG_LEVEL": "warning", "SCARA_INSERT_SOLVE_TIMEOUT": "300"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "uvicorn", "--factory", "app.main:app_factory",
         "--host", "127.0.0.1", "--port", str(port), "--log-level", "warning"],
        cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        try:
            if httpx.get(f"{url}/healthz", timeout=1).status_code == 200:
                break
        except httpx.HTTPError:
            time.sleep(0.2)
    else:
        proc.kill()
        pytest.fail("server did not start")
    yield url, proc
    proc.send_signal(signal.SIGINT)
    try:
        proc.wait(timeout=20)
    except subprocess.TimeoutExpired:
        proc.kill()


def test_startup_flood_is_answered_503_then_plans(server: tuple[str, subprocess.Popen[bytes]]
                                                 ) -> None:
    url, proc = server
    early = [httpx.post(f"{url}/v1/plans", json={}, timeout=10) for _ in range(5)]
    # solvers take seconds to build: every early request is answered at once, none hangs
    assert all(r.status_code in (200, 503) for r in early)
    if httpx.get(f"{url}/readyz", timeout=2).status_code != 200:
        assert any(r.status_code == 503 and r.headers.get("retry-after") for r in early)
    wait_ready(url, proc, 300)
    r = httpx.post(f"{url}/v1/plans", json={"options": {"baselines": False}}, timeout=120)
    assert r.status_code == 200, r.text
    assert r.json()["status"] == "optimal" and r.json()["verification"]["passed"]


def test_killed_worker_is_replaced(server: tuple[str, subprocess.Popen[bytes]]) -> None:
    url, proc = server
    wait_ready(url, proc, 300)
    workers = _workers(proc.pid)
    assert len(workers) == 1
    result: dict[str, httpx.Response] = {}

    def post() -> None:  # a fresh (uncached) request that takes a while to solve
        body = {"part": {"misalignment": 6.1e-5}, "options": {"baselines": True}}
        result["r"] = httpx.post(f"{url}/v1/plans", json=body, timeout=120)

    t = threading.Thread(target=post)
    t.start()
    time.sleep(1.0)
    os.kill(workers[0], signal.SIGKILL)
    t.join(timeout=60)
    assert not t.is_alive(), "the request hung after its worker died"
    r = result["r"]
    assert r.status_code == 503 and r.json()["error"] == "worker_crashed"
    assert r.headers.get("retry-after")
    # the replacement builds its solvers, then serves
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline:
        ok = httpx.post(f"{url}/v1/plans", json={"options": {"baselines": False}}, timeout=120)
        if ok.status_code == 200:
            break
        time.sleep(1.0)
    assert ok.status_code == 200 and ok.json()["status"] == "optimal"
    new = _workers(proc.pid)
    assert len(new) == 1 and new != workers


# slow: the default run must fit 10 minutes on a clean 2-core machine (CI); the
# in-process stop tests of test_hardening.py stay; runs with -m slow
@pytest.mark.slow
def test_a_job_over_the_time_limit_stops_itself_and_its_worker_stays() -> None:
    """A real plan over the limit is answered JobTimeout and stops within one solver step
    (solver.budget); its worker, solvers built, serves the next job. (Before, the worker
    was killed and rebuilt: tens of seconds without it.)"""
    import asyncio

    from app.pool import JobTimeout, ProcessPool

    async def scenario() -> tuple[str, dict, list[int], list[int]]:
        pool = ProcessPool(workers=1, queue_size=2, timeout=1.0)
        await pool.start()
        try:
            while not pool.ready:
                await asyncio.sleep(0.2)
            first = pool.worker_pids()
            with pytest.raises(JobTimeout) as info:  # plan + baselines take far longer
                await pool.submit("plan", {"part": {"misalignment": 5.5e-5}})
            ok = await pool.submit("responses", {})  # compiled at warm-up: well within 1 s
            return str(info.value), ok, first, pool.worker_pids()
        finally:
            await pool.stop()

    message, ok, before, after = asyncio.run(scenario())
    assert "time limit of 1 s" in message, message
    assert len(ok.get("t", [])) == 201, ok  # the same worker serves
    assert before == after
