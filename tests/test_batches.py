"""Batches (/v1/batches, scara-insert batch): the SQLite store, the runner on the service's pool,
a server killed mid-batch, and a real Dask cluster (a scheduler and two workers on 127.0.0.1).

Most holes here are of a part with clearance >= misalignment: nothing touches, so a hole is
planned (inverse kinematics, the z motion to the seated depth, its verification) in ~0.1 s and
the batch machinery can be exercised on many of them. Holes with contact, planned by the NLP,
are in the slow tests.
"""

from __future__ import annotations

import csv
import io
import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from fastapi.testclient import TestClient
from pydantic import ValidationError

from app.main import create_app
from app.settings import Settings
from app.store import BatchStore
from schemas.batch import BatchRequest, GridIn
from tests.helpers import free_port, started, wait_ready

ROOT = Path(__file__).resolve().parents[1]
FREE_PART = {"misalignment": 1e-4, "clearance": 2e-4}  # c >= e: no contact, no NLP
FAST = {"part": FREE_PART, "options": {"baselines": False}}
UNREACHABLE = {"x": 3.0, "y": 3.0}


def _same(row: dict[str, Any]) -> dict[str, Any]:
    """A summary row without what differs between runs (where, how long)."""
    return {k: v for k, v in row.items() if k not in ("worker", "seconds")}


def _wait_done(get: Any, batch: str, seconds: float) -> dict[str, Any]:
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        out = get(f"/v1/batches/{batch}").json()
        if out["state"] != "running":
            return dict(out)
        time.sleep(0.2)
    pytest.fail(f"batch {batch} not done within {seconds} s: {out['done']}/{out['total']}")


# --- the contract ---------------------------------------------------------------------------


def test_grid_expands_x_fastest_with_both_ends() -> None:
    holes = GridIn(x=(0.2, 0.4, 3), y=(0.1, 0.1, 1)).holes()
    assert [(h.x, h.y) for h in holes] == [(0.2, 0.1), (pytest.approx(0.3), 0.1), (0.4, 0.1)]
    assert len(GridIn(x=(0.0, 1.0, 4), y=(0.0, 1.0, 5)).holes()) == 20


@pytest.mark.parametrize(("body", "where"), [
    ({}, "holes or grid"),
    ({"holes": [{"x": 0.4, "y": 0.2}], "grid": {"x": [0, 1, 2], "y": [0, 1, 2]}},
     "holes or grid"),
    ({"grid": {"x": [0.5, 0.1, 3], "y": [0, 1, 2]}}, "grid.x\n  max (0.1) is below min (0.5)"),
    ({"grid": {"x": [0, 1, 100], "y": [0, 1, 101]}}, "less than or equal to 100"),
    ({"holes": [{"x": 0.4, "y": 0.2}], "robot": {"joint_angles": [0, 1, 0]}},
     "robot\n  a batch's holes determine the joint angles: robot.joint_angles must not be"),
    ({"holes": [{"x": 0.4, "y": 0.2, "z": 0.1}]}, "Extra inputs"),
    ({"holes": [{"x": 0.4, "y": 0.2, "hole": {}}]}, "Extra inputs"),
])
def test_bad_batches_are_refused_naming_the_reason(body: dict[str, Any], where: str) -> None:
    with pytest.raises(ValidationError, match=re.escape(where)):
        BatchRequest.model_validate(body)


# --- the store ------------------------------------------------------------------------------


def test_store_keeps_finished_holes_across_reopening(tmp_path: Path) -> None:
    store = BatchStore(str(tmp_path))
    batch = store.create({"holes": []}, [(0.1 * k, 0.0, {"hole": {"x": 0.1 * k, "y": 0.0}})
                                         for k in range(4)], "pool")
    store.finish(batch, 1, "done", {"k": 1}, b'{"plan": 1}')
    store.finish(batch, 2, "error", {"k": 2, "error": {"error": "x", "message": "y"}}, None)
    store.close()  # as a killed server leaves it: no shutdown step of any kind
    again = BatchStore(str(tmp_path))
    info = again.info(batch)
    assert info is not None and (info.total, info.done, info.failed, info.pending) == (4, 2, 1, 2)
    assert [h.k for h in again.next_pending(batch, set(), 10)] == [0, 3]
    assert [h.k for h in again.next_pending(batch, {0}, 10)] == [3]
    assert again.plan(batch, 1) == ("done", b'{"plan": 1}')
    assert again.plan(batch, 2) == ("error", None)
    assert again.running() == [batch]
    # a hole is stored once: a second result for it (a duplicate in flight) changes nothing
    again.finish(batch, 1, "done", {"k": 1, "other": True}, b"{}")
    assert again.plan(batch, 1) == ("done", b'{"plan": 1}')
    again.finish(batch, 0, "done", {"k": 0}, b"{}")
    assert again.cancel(batch)
    info = again.info(batch)
    assert info is not None and info.state == "cancelled" and info.done == 3
    assert [r[3] for r in again.rows(batch)] == ["done", "done", "error", "cancelled"]
    assert not again.cancel("no-such-batch") and again.info("no-such-batch") is None
    # retention: a batch that ended before the cutoff goes, with its holes; a running one stays
    running = again.create({"holes": []}, [(0.0, 0.0, {"hole": {"x": 0.0, "y": 0.0}})], "pool")
    assert again.purge(time.time() - 3600) == 0  # ended just now
    assert again.purge(time.time() + 1) == 1
    assert again.info(batch) is None and again.rows(batch) == [] and again.plan(batch, 1) is None
    assert again.info(running) is not None


# --- the service, on its own (inline) worker -------------------------------------------------


@pytest.fixture
def client(tmp_path: Path) -> Iterator[TestClient]:
    app = create_app(Settings(worker_mode="inline", warm_up=False, log_level="warning",
                              data_dir=str(tmp_path), batch_max_pending=50))
    with TestClient(app) as c:
        yield c


def test_a_batch_is_planned_hole_by_hole_with_errors_per_row(client: TestClient) -> None:
    holes = [{"x": 0.4, "y": 0.25}, UNREACHABLE, {"x": 0.5, "y": 0.1, "elbow": "right"}]
    r = client.post("/v1/batches", json=FAST | {"holes": holes})
    assert r.status_code == 202, r.text
    batch = r.json()["id"]
    assert r.headers["location"] == f"/v1/batches/{batch}" and r.json()["total"] == 3
    out = _wait_done(client.get, batch, 120)
    assert (out["state"], out["done"], out["failed"], out["eta"]) == ("done", 3, 1, None)
    rows = out["results"]
    assert [r["state"] for r in rows] == ["done", "error", "done"]
    assert rows[1]["error"]["error"] == "unreachable_hole"
    assert "annulus" in rows[1]["error"]["message"]
    for row in (rows[0], rows[2]):
        assert row["status"] == "optimal" and row["worker"].startswith("pool:")
        assert row["peak_contact_force"] == 0.0  # nothing touches
    # a hole's plan is the plan POST /v1/plans gives for that hole
    plan = client.get(f"/v1/batches/{batch}/plans/2").json()
    assert plan["hole"]["elbow"] == "right" and plan["hole"]["joint_angles"] == \
        rows[2]["joint_angles"]
    direct = client.post("/v1/plans", json=FAST | {"hole": holes[2]}).json()
    assert {k: v for k, v in direct.items() if k != "request_id"} == plan
    assert client.get(f"/v1/batches/{batch}/plans/1").status_code == 404
    assert client.get(f"/v1/batches/{batch}/plans/7").status_code == 404
    for k in ("99999999999999999999", "-1", "10000", "1.5"):  # review: 2**64 was a 500
        r = client.get(f"/v1/batches/{batch}/plans/{k}")
        assert r.status_code == 422 and r.json()["loc"] == ["path", "k"], (k, r.text)
    r = client.get("/v1/batches/" + "z" * 5000)  # review: echoed back in full in a 404
    assert r.status_code == 422 and r.json()["loc"] == ["path", "batch_id"]
    assert len(r.text) < 1000
    table = list(csv.DictReader(io.StringIO(client.get(
        f"/v1/batches/{batch}", headers={"accept": "text/csv"}).text)))
    assert [t["state"] for t in table] == ["done", "error", "done"]
    assert table[1]["error"] == "unreachable_hole" and float(table[2]["theta1"]) == \
        pytest.approx(rows[2]["joint_angles"][0])
    assert client.get(f"/v1/batches/{'0' * 32}").status_code == 404


def test_the_pending_cap_and_cancel(client: TestClient) -> None:
    big = client.post("/v1/batches", json=FAST | {"grid": {"x": [0.3, 0.5, 8], "y": [0.1, 0.3, 5]}})
    assert big.status_code == 202
    over = client.post("/v1/batches", json=FAST | {"grid": {"x": [0.3, 0.5, 4], "y": [0, 1, 4]}})
    assert over.status_code == 503 and over.json()["error"] == "busy"
    assert "limit of 50" in over.json()["message"]
    # when the 16 holes over the limit are planned: at a cold plan's 10.7 s each, one a time
    assert int(over.headers["retry-after"]) == pytest.approx(16 * 10.7, rel=0.5)
    batch = big.json()["id"]
    deadline = time.monotonic() + 60
    while client.get(f"/v1/batches/{batch}?results=false").json()["done"] < 2:
        assert time.monotonic() < deadline
        time.sleep(0.1)
    gone = client.delete(f"/v1/batches/{batch}").json()
    assert gone["state"] == "cancelled" and gone["done"] >= 2
    time.sleep(0.5)
    after = client.get(f"/v1/batches/{batch}").json()
    states = [r["state"] for r in after["results"]]
    assert after["done"] == states.count("done") + states.count("error") >= gone["done"]
    assert states.count("cancelled") == 40 - after["done"]  # what was done stays, nothing else
    assert client.delete(f"/v1/batches/{'f' * 32}").status_code == 404


def test_batches_take_turns(client: TestClient, tmp_path: Path) -> None:
    """Two batches share the worker hole by hole: the second does not wait for the first."""
    ids = [client.post("/v1/batches", json=FAST | {
        "holes": [{"x": 0.35 + 0.02 * k, "y": 0.2} for k in range(6)]}).json()["id"]
        for _ in range(2)]
    for b in ids:
        _wait_done(client.get, b, 120)
    store = BatchStore(str(tmp_path))  # the client's data directory
    order = sorted((t, b) for b in ids for t in store.finished_times(b, 100))
    first_of_second = [b for _, b in order].index(ids[1])
    assert first_of_second <= 2, [b[:4] for _, b in order]


# --- a server killed mid-batch ----------------------------------------------------------------


def _serve(port: int, data: Path) -> subprocess.Popen[bytes]:
    env = os.environ | {"SCARA_INSERT_WORKER_MODE": "inline", "SCARA_INSERT_WARM_UP": "false",
                        "SCARA_INSERT_DATA_DIR": str(data), "SCARA_INSERT_PORT": str(port),
                        "SCARA_INSERT_LOG_LEVEL": "warning"}
    # in the data directory: CasADi's JIT writes its sources to the working directory, and a
    # server killed by SIGKILL cannot remove them (the next compiling process sweeps them)
    proc = subprocess.Popen([sys.executable, "-m", "app.cli", "serve"], cwd=data, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    wait_ready(f"http://127.0.0.1:{port}", proc, 120)
    return proc


def _killed_mid_batch(data: Path, body: dict[str, Any], far_enough: Any, seconds: float
                      ) -> tuple[dict[str, Any], dict[str, Any]]:
    """Post ``body`` to a real server, SIGKILL it once ``far_enough(batch)`` holds, start it
    again on the same data directory: the batch just before the kill, and once done."""
    port = free_port(range(8790, 8890))
    if port is None:
        pytest.skip("no free port")
    url = f"http://127.0.0.1:{port}"
    proc = _serve(port, data)
    try:
        batch = httpx.post(f"{url}/v1/batches", json=body).json()["id"]
        deadline = time.monotonic() + seconds
        while not far_enough(before := httpx.get(f"{url}/v1/batches/{batch}").json()):
            assert time.monotonic() < deadline
            time.sleep(0.05)
        os.kill(proc.pid, signal.SIGKILL)  # no shutdown, no flush: as a power cut of the process
        proc.wait(10)
    finally:
        proc.kill()
        proc.communicate()
    assert before["state"] == "running", "killed too late to test"
    proc = _serve(port, data)
    try:
        after = _wait_done(lambda path: httpx.get(url + path), batch, seconds)
    finally:
        proc.terminate()
        proc.communicate(timeout=30)
    kept = {r["k"]: r for r in before["results"] if r["state"] in ("done", "error")}
    for row in after["results"]:
        if row["k"] in kept:  # finished before the kill: stored then, not planned again
            assert row == kept[row["k"]]
    return before, after


def test_a_killed_server_resumes_and_loses_nothing(tmp_path: Path) -> None:
    body = FAST | {"grid": {"x": [0.3, 0.5, 6], "y": [0.1, 0.3, 4]}}
    before, after = _killed_mid_batch(tmp_path, body, lambda b: b["done"] >= 3, 180)
    assert before["done"] < 24
    assert (after["state"], after["done"], after["failed"]) == ("done", 24, 0)
    assert all(row["status"] == "optimal" for row in after["results"])


@pytest.mark.slow  # a 3 x 3 grid of the default robot, killed after its first plan: minutes
def test_a_killed_server_resumes_a_grid_of_the_default_robot(tmp_path: Path) -> None:
    body = {"options": {"baselines": False},
            "grid": {"x": [-0.45, 0.45, 3], "y": [-0.45, 0.45, 3]}}
    before, after = _killed_mid_batch(
        tmp_path, body, lambda b: any(r.get("status") for r in b["results"]), 900)
    assert sum(r["state"] == "done" for r in before["results"]) < 4
    assert (after["state"], after["done"], after["failed"]) == ("done", 9, 5)
    assert [r["status"] for r in after["results"] if r["state"] == "done"] == ["optimal"] * 4


# --- a real Dask cluster --------------------------------------------------------------------


@pytest.fixture(scope="module")
def cluster() -> Iterator[str]:
    """A Dask scheduler and two single-threaded worker processes on 127.0.0.1."""
    port = free_port(range(8890, 8990))
    if port is None:
        pytest.skip("no free port")
    address = f"tcp://127.0.0.1:{port}"
    procs = [subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_scheduler", "--host",
                               "127.0.0.1", "--port", str(port), "--no-dashboard"],
                              cwd=ROOT, stderr=subprocess.DEVNULL)]
    procs += [subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_worker", address,
                                "--nthreads", "1", "--host", "127.0.0.1", "--no-dashboard",
                                "--name", f"w{i}"], cwd=ROOT, stderr=subprocess.DEVNULL)
              for i in range(2)]
    try:
        from distributed import Client

        with Client(address, timeout=60) as c:
            c.wait_for_workers(2, timeout=120)
        yield address
    finally:  # killed: a graceful Dask shutdown takes seconds and tests nothing here
        for p in procs:
            p.kill()
            p.wait(20)


def _on_pool_and_dask(data: Path, cluster: str, body: dict[str, Any], seconds: float,
                      plans: int = 0) -> dict[str, tuple[dict[str, Any], list[Any]]]:
    """The batch ``body`` run by a service on its own worker and by one on ``cluster``: per
    executor, the finished batch and its first ``plans`` holes' plans."""
    out = {}
    for name, extra in (("pool", {}), ("dask", {"dask_scheduler": cluster})):
        app = create_app(Settings(worker_mode="inline", warm_up=False, log_level="warning",
                                  data_dir=str(data / name), **extra))
        with TestClient(app) as c:
            batch = c.post("/v1/batches", json=body).json()["id"]
            done = _wait_done(c.get, batch, seconds)
            out[name] = (done, [c.get(f"/v1/batches/{batch}/plans/{k}").json()
                                for k in range(plans)])
    return out


def test_a_dask_cluster_gives_the_local_pools_results(tmp_path: Path, cluster: str) -> None:
    body = FAST | {"holes": [{"x": 0.3 + 0.03 * k, "y": 0.2} for k in range(8)] + [UNREACHABLE]}
    (pool, pool_plans), (dask, dask_plans) = _on_pool_and_dask(
        tmp_path, cluster, body, 240, plans=8).values()
    assert dask["executor"] == f"dask:{cluster}"
    assert [_same(r) for r in dask["results"]] == [_same(r) for r in pool["results"]]
    assert dask_plans == pool_plans
    workers = {r["worker"] for r in dask["results"]}
    assert all(w.startswith("dask:tcp://127.0.0.1:") for w in workers), workers
    assert len(workers) == 2, workers  # both workers took holes


def test_the_cli_runs_a_batch_on_the_cluster_or_here(tmp_path: Path, cluster: str) -> None:
    request = tmp_path / "batch.json"
    request.write_text(BatchRequest.model_validate(
        FAST | {"holes": [{"x": 0.4, "y": 0.25}, UNREACHABLE]}).model_dump_json())
    tables = {}
    for name, extra in (("here", []), ("dask", ["--scheduler", cluster])):
        out = tmp_path / f"{name}.csv"
        run = subprocess.run([sys.executable, "-m", "app.cli", "batch", str(request), "--out",
                              str(out), *extra], cwd=ROOT, capture_output=True, text=True,
                             timeout=300)
        assert run.returncode == 1, run.stderr  # one hole is unreachable
        assert "2/2" in run.stderr  # the progress bar finished
        tables[name] = list(csv.DictReader(out.open()))
    strip = [{k: v for k, v in r.items() if k not in ("worker", "seconds")}
             for r in tables["here"]]
    assert strip == [{k: v for k, v in r.items() if k not in ("worker", "seconds")}
                     for r in tables["dask"]]
    assert tables["here"][1]["error"] == "unreachable_hole"
    assert tables["here"][0]["worker"].startswith("local:")
    assert tables["dask"][0]["worker"].startswith("dask:tcp://127.0.0.1:")


@pytest.mark.slow  # four cold NLP plans on each of the pool and the cluster, ~3 min
def test_a_grid_of_the_default_robot_is_the_same_on_dask(tmp_path: Path, cluster: str) -> None:
    """The default robot and part over a 3 x 3 grid of its workspace: four holes planned with
    contact, four too stiff for the misalignment (at the rim), one unreachable (the base)."""
    body = {"options": {"baselines": False},
            "grid": {"x": [-0.45, 0.45, 3], "y": [-0.45, 0.45, 3]}}
    rows = {name: done["results"] for name, (done, _) in
            _on_pool_and_dask(tmp_path, cluster, body, 900).items()}
    pool = rows["pool"]
    assert [r["state"] for r in pool] == ["error", "done", "error", "done", "error", "done",
                                          "error", "done", "error"]
    assert {pool[k]["error"]["error"] for k in (0, 2, 6, 8)} == {"misalignment_too_large"}
    assert pool[4]["error"]["error"] == "unreachable_hole"
    assert all(pool[k]["status"] == "optimal" and pool[k]["peak_contact_force"] > 10
               for k in (1, 3, 5, 7))
    assert [_same(r) for r in rows["dask"]] == [_same(r) for r in pool]


# --- holds (issue: hostile requests) ---------------------------------------------------------


def test_a_hole_is_estimated_from_its_own_request_and_held_once_the_machine_is_measured(
        ) -> None:
    """A hole's estimate is its own request's (a stiff contact's is larger than the
    default's), scaled by this machine's speed factor, and its limit is twice that and 5 s,
    as every other job's; before the factor is measured, no limit (the pool's timeout)."""
    import asyncio

    from app.batches import PoolExecutor
    from app.precheck import hole_cost
    from tests.helpers import FakePool

    default = {"hole": {"x": 0.4, "y": 0.25}}
    stiff = {"hole": {"x": 0.4, "y": 0.25}, "part": {"contact_stiffness": 3e7}}
    pool = FakePool(result={"plan": {}})
    speed: list[float | None] = [2.0]
    executor = PoolExecutor(lambda: pool, lambda: speed[0])  # type: ignore[arg-type, return-value]

    async def holes() -> None:
        for payload in (default, stiff):
            await executor.plan(payload)
        speed[0] = None
        await executor.plan(default)

    asyncio.run(holes())
    (d_est, d_limit), (s_est, s_limit), (u_est, u_limit) = pool.costs
    assert d_est == pytest.approx(2.0 * hole_cost(default)) and d_limit == 2 * d_est + 5
    assert s_est is not None and s_est > 3 * d_est and s_limit == 2 * s_est + 5
    assert u_est == pytest.approx(hole_cost(default)) and u_limit is None


def test_a_hole_past_its_limit_is_the_rows_timeout_and_its_worker_serves_on(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """A real pool (workers that run their jobs under the job's limit as a solver job does):
    a hole estimated at 0.5 s is held to 6 s; one that would take 30 s is the row's error
    ``timeout`` at that limit, never a plan cut short, and the same worker plans the next."""
    import asyncio

    import app.batches
    import app.pool
    from app.batches import PoolExecutor
    from app.pool import ProcessPool
    from tests import fake_worker

    monkeypatch.setattr(app.pool, "_worker_main", fake_worker.polite_worker)
    monkeypatch.setattr(app.batches, "hole_cost", lambda payload: 0.5)

    async def scenario() -> tuple[dict[str, Any], float, dict[str, Any], list[int], list[int]]:
        pool = ProcessPool(workers=1, queue_size=4, timeout=300.0, stop_grace=20.0)
        await started(pool)
        try:
            before = pool.worker_pids()
            executor = PoolExecutor(lambda: pool, lambda: 1.0)
            t0 = time.monotonic()
            late = await executor.plan({"seconds": 30})
            took = time.monotonic() - t0
            quick = await pool.submit("batch_plan", {"seconds": 0.1})
            return late, took, quick, before, pool.worker_pids()
        finally:
            await pool.stop()

    late, took, quick, before, after = asyncio.run(scenario())
    assert late["error"] == "timeout" and "time limit of 6 s" in late["message"], late
    assert 5.5 < took < 15
    assert quick["slept"] == 0.1 and quick["pid"] == before[0] and after == before
