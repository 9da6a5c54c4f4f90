"""Load test and latency benchmark of the real service on loopback. Prints tables.

Run: ``.venv/bin/python benchmarks/bench_service.py [--duration 60] [--workers 2]
[--clients 32] [--kills 2] [--sections LA] [--rev REV ...]``. With ``--rev`` (repeatable) each
older revision is checked out into a temporary git worktree and served from there beside this
tree, in the same run (see each section for how).

* Load: a uvicorn server with a pool of worker processes on 127.0.0.1 (port 8611 or
  ``--port``); clients (default 4x the worker count) ramp up over the first quarter of the run,
  then hold, for a bounded time, with a mix of cached (the default request) and fresh requests
  (small random changes). ``--kills N`` SIGKILLs a busy worker N times, evenly spread over the
  run. Reports throughput, every status, latency percentiles of cached and fresh 200s, any 5xx
  outside 503/504, any malformed response, any plan reported as passed that is not, and the RSS
  of the server and its workers before and after (workers killed or replaced included). Trees
  are loaded one after the other (a load saturates the machine), the same seed for each.
* Latency: end-to-end HTTP p50/p95 for the default plan, cached, uncached (a neighbour of the
  default, which each worker's warm-start memory holds) and uncached with both baselines, beside
  this tree's solver-only time measured in the same run, so the web layer's overhead is a
  difference. With older trees, one single-worker server per tree runs throughout, and every
  request goes to each of them in turn (the order rotating), so that the machine's drift over
  the run is spread over all of them.

* Stops (``D``): what a solve that is not wanted any more costs its worker. Per tree, a
  one-worker server with a ``--stop-limit`` s time limit (long enough for the default plan that
  makes it ready) gets, ``--stop-rounds`` times each, (1) a fresh plan on the largest NLP shape
  (16 ψ x 160 intervals) with both baselines, which runs past the limit (504), and (2) a fresh
  plan from a client that hangs up after 1 s. Right after each, a fresh step-response request
  (a job of ~0.1 s) measures how long until the worker serves again, and the worker's pid says
  whether it was replaced. Trees one after the other.

* Hostile (``H``): rows 1-4 of the hostile-requests issue replayed against a one-worker
  server per tree: (1) a verification of 2048 samples dwelling in the chamfer for 9.9 s at 144
  directions; (2) while an admitted long verification runs (a 0.5 s dwell at 72 directions),
  ``--hostile-plans`` fresh ``POST /v1/plans``, each timed with its status and Retry-After,
  beside the time the long job really had left; (3) 14 step responses of 401 samples at
  59-72 directions, then ``POST {}`` (cached or not); (4) as (2) while the largest plan runs
  (16 ψ x 160 intervals, 144 verification directions, both baselines).

* Estimates (``E``): fresh jobs of every kind (plans of several shapes, a stiff contact, the
  damped arm; verifications; step responses), one after the other to a one-worker server per
  tree: the wait estimate the pool counted for each beside its wall time in the worker (the
  server's "job cost" log lines), and per kind the ratios' median and range.

* Held plans (``P``): valid plans whose cost the estimate cannot see well, fresh, against a
  one-worker server per tree: each one's wall time beside the limit it was held to.

Traffic goes to 127.0.0.1 only; every loop is bounded in count and time and stops by itself.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import math
import os
import random
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx
import numpy as np
from trees import ROOT, worktrees

sys.path.insert(0, str(ROOT))

from schemas.plan import PlanRequest, PlanResponse


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def worker_pids(server: int) -> list[int]:
    out = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                ppid = int((entry / "stat").read_text().split()[3])
                cmd = (entry / "cmdline").read_bytes()
            except OSError:
                continue
            if ppid == server and b"spawn_main" in cmd:
                out.append(int(entry.name))
    return out


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def start_server(workers: int, queue: int, port: int | None = None,
                 max_wait: float | None = None, tree: Path = ROOT,
                 solve_timeout: float | None = None, log_path: Path | None = None
                 ) -> tuple[subprocess.Popen[bytes], str]:
    """A server from ``tree``, once ready; one that exits or is not ready within 600 s ends
    the benchmark with the tail of its stderr (``log_path``: its log, at level info, kept
    there)."""
    port = port or free_port()
    env = {**os.environ, "SCARA_INSERT_WORKERS": str(workers),
           **({} if solve_timeout is None else
              {"SCARA_INSERT_SOLVE_TIMEOUT": str(solve_timeout)}),
           "SCARA_INSERT_QUEUE_SIZE": str(queue),
           "SCARA_INSERT_LOG_LEVEL": "warning" if log_path is None else "info",
           "SCARA_INSERT_WORKER_MODE": "process"}
    if max_wait is not None:
        env["SCARA_INSERT_MAX_WAIT"] = str(max_wait)
    with (tempfile.TemporaryFile() if log_path is None else open(log_path, "w+b")) as log:
        # the child keeps writing to its own descriptor
        proc = subprocess.Popen([sys.executable, "-m", "uvicorn", "--factory",
                                 "app.main:app_factory", "--host", "127.0.0.1", "--port",
                                 str(port), "--log-level", "warning",
                                 "--timeout-graceful-shutdown", "10"],
                                cwd=tree, env=env, stdout=subprocess.DEVNULL, stderr=log)
        url = f"http://127.0.0.1:{port}"
        deadline = time.monotonic() + 600
        while time.monotonic() < deadline and proc.poll() is None:
            try:
                if httpx.get(f"{url}/readyz", timeout=2).status_code == 200:
                    return proc, url
            except httpx.HTTPError:
                pass
            time.sleep(0.5)
        stop_server(proc, signal.SIGTERM)
        log.seek(0)
        tail = log.read().decode(errors="replace")[-2000:]
    raise SystemExit(f"the server from {tree} did not become ready (exit {proc.poll()}):\n{tail}")


def stop_server(proc: subprocess.Popen[bytes], sig: int, timeout: float = 60.0) -> None:
    """Signal a server and wait for it (it stops its workers); killed if it does not stop."""
    if proc.poll() is None:
        proc.send_signal(sig)
    try:
        proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(timeout=10)


def fresh_body(rng: random.Random) -> dict:
    return {"part": {"misalignment": rng.uniform(4.0e-5, 6.0e-5)},
            "robot": {"joint_stiffness": [2e4 * rng.uniform(0.9, 1.1), 1e4, 150.0]},
            "options": {"baselines": False}}


CACHED = {"options": {"baselines": False}}


def total_rss(server: int) -> tuple[float, int]:
    """RSS of the server and its workers, MB, and the number of workers."""
    pids = worker_pids(server)
    return rss_mb(server) + sum(rss_mb(p) for p in pids), len(pids)


async def kill_workers(server: int, kills: int, duration: float, log: list[str]) -> None:
    """SIGKILL one worker at each of ``kills`` evenly spaced moments of the run."""
    for k in range(kills):
        await asyncio.sleep(duration / (kills + 1))
        pids = worker_pids(server)
        if pids:
            os.kill(pids[0], signal.SIGKILL)
            log.append(f"killed worker {pids[0]} at {(k + 1) * duration / (kills + 1):.0f} s")


async def load(url: str, workers: int, duration: float, max_requests: int,
               clients: int | None = None, kills: int = 0, server: int = 0,
               schema: bool = True) -> dict:
    clients = clients or 4 * workers
    killed: list[str] = []
    rng = random.Random(5)
    stats: dict[str, list] = {"lat": [], "status": [], "kind": []}
    bad = {"malformed": 0, "undocumented_5xx": 0, "false_pass": 0}
    stop_at = time.monotonic() + duration
    sent = 0

    async def client(i: int, start_delay: float) -> None:
        nonlocal sent
        await asyncio.sleep(start_delay)
        async with httpx.AsyncClient(timeout=120) as c:
            while time.monotonic() < stop_at and sent < max_requests:
                sent += 1
                cached = rng.random() < 0.5
                body = CACHED if cached else fresh_body(rng)
                t0 = time.perf_counter()
                try:
                    r = await c.post(f"{url}/v1/plans", json=body)
                except httpx.HTTPError:
                    bad["malformed"] += 1
                    continue
                stats["lat"].append(time.perf_counter() - t0)
                stats["status"].append(r.status_code)
                stats["kind"].append("cached" if cached else "fresh")
                if r.status_code >= 500 and r.status_code not in (503, 504):
                    bad["undocumented_5xx"] += 1
                if r.status_code == 200:
                    try:  # an older tree's answers are read, not checked against this schema
                        raw = r.json()
                        if schema:
                            PlanResponse.model_validate(raw)
                        v = raw["verification"]
                        passed, peak, bound = (v["passed"], v["peak_contact_force"],
                                               v["force_bound"])
                    except Exception:
                        bad["malformed"] += 1
                        continue
                    if (passed and peak > bound * 1.01) or \
                            (raw["status"] == "optimal" and not passed):
                        bad["false_pass"] += 1
                elif r.status_code == 503:
                    await asyncio.sleep(min(1.0, float(r.headers.get("retry-after", 1)) / 5))

    ramp = duration / 4
    await asyncio.gather(kill_workers(server, kills, duration, killed),
                         *[client(i, ramp * i / clients) for i in range(clients)])
    return {"stats": stats, "bad": bad, "clients": clients, "killed": killed}


def pct(xs: list[float], q: float) -> float:
    return float(np.percentile(xs, q)) if xs else float("nan")


def section_load(trees: list[tuple[str, Path]], workers: int, duration: float,
                 clients: int | None = None, kills: int = 0, port: int | None = None,
                 max_wait: float | None = None) -> None:
    n_clients = clients or 4 * workers
    wait = "the service's default" if max_wait is None else f"{max_wait:g} s"
    print(f"\n## Load: {n_clients} clients, {workers} workers, {duration:.0f} s, "
          f"50 % cached / 50 % fresh, {kills} worker kill(s), queue {2 * workers}, "
          f"max_wait {wait}; trees one after the other\n")
    results = []
    for label, tree in trees:
        proc, url = start_server(workers, queue=2 * workers, port=port, max_wait=max_wait,
                                 tree=tree)
        try:
            httpx.post(f"{url}/v1/plans", json=CACHED, timeout=300)  # seed the cache
            before, n_before = total_rss(proc.pid)
            t0 = time.perf_counter()
            res = asyncio.run(load(url, workers, duration, max_requests=20_000,
                                   clients=clients, kills=kills, server=proc.pid,
                                   schema=tree == ROOT))
            wall = time.perf_counter() - t0
            time.sleep(2.0)
            after, n_after = total_rss(proc.pid)
        finally:
            stop_server(proc, signal.SIGTERM)
        results.append((label, res, wall, before, n_before, after, n_after))
        for line in res["killed"]:
            print(f"- {label}: {line}")
    print("\n| tree | requests | throughput | statuses | other 5xx | malformed | false pass |"
          "\n|---|---|---|---|---|---|---|")
    for label, res, wall, *_ in results:
        st, bad = np.array(res["stats"]["status"]), res["bad"]
        codes = ", ".join(f"{c}: {int(np.sum(st == c))}" for c in sorted(set(st.tolist())))
        print(f"| {label} | {len(st)} | {len(st) / wall:.1f}/s | {codes} | "
              f"{bad['undocumented_5xx']} | {bad['malformed']} | {bad['false_pass']} |")
    print("\n| tree | 200s | count | p50 | p95 |\n|---|---|---|---|---|")
    for label, res, *_ in results:
        st, lat = np.array(res["stats"]["status"]), np.array(res["stats"]["lat"])
        kinds = np.array(res["stats"]["kind"])
        for kind in ("cached", "fresh"):
            ok = (kinds == kind) & (st == 200)
            print(f"| {label} | {kind} | {int(ok.sum())} | {pct(list(lat[ok]), 50) * 1e3:.1f} ms "
                  f"| {pct(list(lat[ok]), 95) * 1e3:.1f} ms |")
    print("\n| tree | RSS, server + workers | before | after | change |\n|---|---|---|---|---|")
    for label, _, _, before, n_before, after, n_after in results:
        print(f"| {label} | {n_before} -> {n_after} workers | {before:.0f} MB | {after:.0f} MB | "
              f"{(after / before - 1) * 100:+.1f} % |")


def _interleaved(clients: list[httpx.Client], urls: list[str], count: int,
                 body: object) -> list[list[float]]:
    """``count`` rounds of one POST /v1/plans per server, the order rotating per round;
    seconds per server. ``body`` is a dict, or a callable giving one per round (the same
    body for every server in a round)."""
    times: list[list[float]] = [[] for _ in urls]
    for k in range(count):
        payload = body() if callable(body) else body
        for i in [*range(k % len(urls), len(urls)), *range(k % len(urls))]:
            t0 = time.perf_counter()
            r = clients[i].post(f"{urls[i]}/v1/plans", json=payload)
            times[i].append(time.perf_counter() - t0)
            assert r.status_code == 200, r.text
    return times


def section_latency(trees: list[tuple[str, Path]], n: int, baseline_requests: int) -> None:
    print(f"\n## Latency: default plan, {n} requests each, 1 worker per tree, measured in one "
          "run\n")
    from solver.params import Chamfer, Limits, ibm7545
    from solver.plan import Planner

    planner = Planner()
    planner.plan(ibm7545(), Chamfer(), Limits())
    solver_only = []
    rng = random.Random(7)
    for _ in range(n):
        e = rng.uniform(4.9e-5, 5.1e-5)
        t0 = time.perf_counter()
        planner.plan(ibm7545(), Chamfer(misalignment=e), Limits())
        solver_only.append(time.perf_counter() - t0)
    servers = []
    try:
        for _, tree in trees:  # started one after the other: start-ups do not overlap
            servers.append(start_server(1, queue=4, tree=tree))
        urls = [url for _, url in servers]
        clients = [httpx.Client(timeout=600) for _ in urls]
        try:
            _interleaved(clients, urls, 1, CACHED)  # the default, cached from here on
            cached = _interleaved(clients, urls, n, CACHED)
            uncached = _interleaved(clients, urls, n, lambda: {
                "part": {"misalignment": rng.uniform(4.9e-5, 5.1e-5)},
                "options": {"baselines": False}})
            with_baselines = _interleaved(clients, urls, baseline_requests, lambda: {
                "part": {"misalignment": rng.uniform(4.9e-5, 5.1e-5)}})
        finally:
            for c in clients:
                c.close()
    finally:
        for proc, _ in servers:
            stop_server(proc, signal.SIGINT, timeout=30)
    labels = [label for label, _ in trees]
    print(f"| path | {' | '.join(labels)} |\n|{'---|' * (len(labels) + 1)}")

    def row(name: str, runs: list[list[float]], digits: int = 0) -> None:
        cells = [f"{pct(r, 50) * 1e3:.{digits}f} / {pct(r, 95) * 1e3:.{digits}f} ms" for r in runs]
        print(f"| {name} | {' | '.join(cells)} |")

    row("HTTP uncached, p50 / p95", uncached)
    row("HTTP cached", cached, 1)
    row(f"HTTP uncached with both baselines ({baseline_requests} requests)", with_baselines)
    print(f"\nthis tree's solver only (plan + verification, in process, measured before the "
          f"servers started, not interleaved): "
          f"p50 {pct(solver_only, 50) * 1e3:.0f} ms, p95 {pct(solver_only, 95) * 1e3:.0f} ms; "
          f"web-layer overhead (HTTP p50 − solver p50): "
          f"{(pct(uncached[-1], 50) - pct(solver_only, 50)) * 1e3:+.0f} ms")


def section_stops(trees: list[tuple[str, Path]], limit: float, rounds: int) -> None:
    print(f"\n## Stops: 1 worker, time limit {limit:g} s, {rounds} round(s) of a timed-out plan "
          "and of a plan whose client hangs up after 1 s; trees one after the other\n")
    rng = random.Random(11)
    rows = []
    for label, tree in trees:
        proc, url = start_server(1, queue=4, tree=tree, solve_timeout=limit)
        out: dict[str, list] = {"timeout": [], "drop": []}
        try:
            with httpx.Client(timeout=600) as c:
                for _ in range(rounds):
                    for case in ("timeout", "drop"):
                        before = worker_pids(proc.pid)
                        body = fresh_body(rng) | ({"options": {
                            "baselines": True, "psi_count": 16, "intervals": 160}}
                            if case == "timeout" else {})
                        t0 = time.perf_counter()
                        try:
                            r = c.post(f"{url}/v1/plans", json=body,
                                       timeout=None if case == "timeout" else 1.0)
                            answer = f"{r.status_code}"
                        except httpx.TimeoutException:
                            answer = "hung up"
                        t1 = time.perf_counter()
                        served = None
                        deadline = t1 + 300
                        while time.perf_counter() < deadline:  # 503 while a worker rebuilds
                            r = c.post(f"{url}/v1/responses",
                                       json={"psi": [rng.uniform(0.0, 6.28)]})
                            if r.status_code == 200:
                                served = time.perf_counter() - t1
                                break
                            time.sleep(0.1)
                        time.sleep(1.0)  # let a replaced worker's pid settle
                        out[case].append((answer, t1 - t0, served,
                                          worker_pids(proc.pid) != before))
        finally:
            stop_server(proc, signal.SIGTERM)
        rows.append((label, out))
    print("| tree | case | answer, after | next job served after | worker replaced |"
          "\n|---|---|---|---|---|")
    for label, out in rows:
        for case, runs in out.items():
            answers = ", ".join(f"{a} {t:.1f} s" for a, t, _, _ in runs)
            served = ", ".join("never" if s is None else f"{s:.2f} s" for _, _, s, _ in runs)
            replaced = ", ".join("yes" if x else "no" for *_, x in runs)
            print(f"| {label} | {case} | {answers} | {served} | {replaced} |")


def dwell(seconds: float, psi_count: int, samples: int = 2040) -> dict:
    """A verification body: ``samples`` samples dwelling at z = 20 µm (in the chamfer) for
    ``seconds``, then 8 more to the seat (2048 in all by default: row 1's shape)."""
    held = np.linspace(0.0, seconds, samples)
    t = np.concatenate([held, seconds + np.linspace(0.01, 0.09, 8)])
    z = np.concatenate([np.minimum(held / 0.01, 1.0) * 20e-6, np.linspace(20e-6, 0.01, 9)[1:]])
    return {"profile": {"t": t.tolist(), "z": z.tolist()}, "verify_psi_count": psi_count}


ROW4 = {"options": {"psi_count": 16, "intervals": 160, "verify_psi_count": 144}}  # largest


def _hold(url: str, path: str, body: dict, out: dict[str, object]) -> None:
    """A long job held by the one worker (row 2's verification, row 4's largest plan): its
    answer and when it came (perf_counter s)."""
    t = time.perf_counter()
    r = httpx.post(f"{url}{path}", json=body, timeout=700)
    out["end"] = time.perf_counter()
    raw = r.json()
    what = raw.get("status", raw.get("error", ""))
    out["answer"] = f"{r.status_code} {what} after {out['end'] - t:.1f} s"


def _meanwhile(c: httpx.Client, url: str, path: str, body: dict, plans: int,
               friction: float = 0.16) -> tuple[str, list[str]]:
    """Hold the worker with ``body`` and send ``plans`` fresh plans meanwhile, 0.5 s apart
    (frictions from ``friction`` up, so that another row's plans, answered and cached, are
    not these): each one's status and latency, and for a 503 its Retry-After beside the time
    the long job really had left when it was refused."""
    long: dict[str, object] = {}
    holder = threading.Thread(target=_hold, args=(url, path, body, long))
    holder.start()
    time.sleep(1.0)
    refused = []
    for i in range(plans):
        t = time.perf_counter()
        r = c.post(f"{url}/v1/plans", json={"part": {"friction": friction + 0.001 * i},
                                            "options": {"baselines": False}})
        refused.append((t, r.status_code, time.perf_counter() - t,
                        r.headers.get("retry-after")))
        time.sleep(0.5)
    holder.join()
    end = float(long.get("end", math.nan))  # type: ignore[arg-type]
    answers = [f"{code} in {took:.2f} s" + (f" (Retry-After {after} s, {end - t:.1f} s left)"
                                              if after is not None else "")
               for t, code, took, after in refused]
    return str(long.get("answer", "?")), answers


def section_hostile(trees: list[tuple[str, Path]], plans: int) -> None:
    print("\n## Hostile rows 1-4: one worker per tree (max_wait 5 s), trees one after the "
          "other\n")
    rows = []
    for label, tree in trees:
        proc, url = start_server(1, queue=8, tree=tree, max_wait=5.0, solve_timeout=600)
        try:
            with httpx.Client(timeout=700) as c:
                t0 = time.perf_counter()
                r = c.post(f"{url}/v1/verifications", json=dwell(9.9, 144))
                row1 = (f"{r.status_code} {r.json().get('error', '')} after "
                        f"{time.perf_counter() - t0:.2f} s")
                row2 = _meanwhile(c, url, "/v1/verifications", dwell(0.5, 72), plans)
                for k in range(14):
                    c.post(f"{url}/v1/responses", json={"samples": 401, "psi_count": 59 + k})
                r = c.post(f"{url}/v1/plans", json={})
                row3 = f"{r.status_code}, X-Cache {r.headers.get('x-cache')}"
                row4 = _meanwhile(c, url, "/v1/plans", ROW4, plans, friction=0.17)
        finally:
            stop_server(proc, signal.SIGTERM)
        rows.append((label, row1, row2, row3, row4))
    print("| tree | row 1: 9.9 s dwell x 144 | row 2: long verification | row 2: fresh plans "
          "meanwhile | row 3: POST {} after 14 large responses | row 4: largest plan | "
          "row 4: fresh plans meanwhile |\n|---|---|---|---|---|---|---|")
    for label, row1, (held2, answers2), row3, (held4, answers4) in rows:
        print(f"| {label} | {row1} | {held2} | {'; '.join(answers2)} | {row3} | {held4} | "
              f"{'; '.join(answers4)} |")


# Valid plans whose cost the estimate cannot see well (measured this session on the Planner
# itself, unheld: k_c 3e7 took a 130 s loop and 93 s of baselines; 7e7 ended unverified after
# 135-232 s; the damped arm's plan and baselines took 73 s)
HELD_PLANS = (
    {"part": {"contact_stiffness": 3e7}},
    {"robot": {"preset": "ibm7545-damped"}, "part": {"friction": 0.16}},
    {"part": {"contact_stiffness": 7e7}},
    {"part": {"contact_stiffness": 1e8}, "options": {"baselines": False}},
)


def section_held(trees: list[tuple[str, Path]], count: int) -> None:
    """Plans held to twice their estimate and 5 s (``P``), one worker per tree: the first
    ``count`` of HELD_PLANS fresh, each one's wall time beside the limit the service held it
    to (the estimate of app.precheck scaled by the machine's speed factor, which /metrics
    reports)."""
    from app import precheck  # this tree's estimate and limit; an older tree's are not read
    from app.precheck import JOB_LIMIT_FACTOR, JOB_LIMIT_MARGIN

    print("\n## Plans held to 2 x estimate + 5 s: one worker per tree, trees one after the "
          "other\n")
    print("| tree | request | speed factor | estimate | limit | wall | HTTP | status | "
          "verification | constant speed | message (start) |\n"
          "|---|---|---|---|---|---|---|---|---|---|---|")
    for label, tree in trees:
        proc, url = start_server(1, queue=4, tree=tree, solve_timeout=600)
        try:
            with httpx.Client(timeout=700) as c:
                speed = next((float(line.split()[-1]) for line in
                              c.get(f"{url}/metrics").text.splitlines()
                              if line.startswith("scara_machine_speed_factor ")), 1.0)
                for body in HELD_PLANS[:count]:
                    estimate = speed * precheck.plan(PlanRequest.model_validate(body))
                    limit = JOB_LIMIT_FACTOR * estimate + JOB_LIMIT_MARGIN
                    t0 = time.perf_counter()
                    r = c.post(f"{url}/v1/plans", json=body)
                    wall = time.perf_counter() - t0
                    raw = r.json()
                    status = raw.get("status", raw.get("error", "?"))
                    v = raw.get("verification") or {}
                    verdict = (f"{'passed' if v.get('passed') else 'failed'}, peak "
                               f"{v.get('peak_contact_force', float('nan')):.2f} N" if v else "-")
                    cs = ((raw.get("baselines") or {}).get("constant_speed") or {})
                    cs_t = cs.get("duration")
                    print(f"| {label} | `{json.dumps(body)}` | {speed:.2f} | {estimate:.1f} s | "
                          f"{limit:.1f} s | {wall:.1f} s | {r.status_code} | "
                          f"{status} | {verdict} | "
                          f"{'-' if cs_t is None else f'{cs_t * 1e3:.2f} ms'} | "
                          f"{str(raw.get('message', ''))[:90]} |", flush=True)
        finally:
            stop_server(proc, signal.SIGTERM)


# Fresh jobs of every kind whose cost the estimates must follow: plans of each shape, stiffness
# and damping, verifications of dwells and directions, step responses (each body its own, so
# none is a cache hit)
ESTIMATED = (
    ("/v1/plans", {"part": {"friction": 0.151}}),
    ("/v1/plans", {"part": {"friction": 0.152}, "options": {"baselines": False}}),
    ("/v1/plans", {"part": {"friction": 0.153},
                   "options": {"psi_count": 16, "intervals": 80, "baselines": False}}),
    ("/v1/plans", {"part": {"friction": 0.154},
                   "options": {"intervals": 160, "baselines": False}}),
    ("/v1/plans", {"part": {"contact_stiffness": 3e7}, "options": {"baselines": False}}),
    ("/v1/plans", {"robot": {"preset": "ibm7545-damped"}, "part": {"friction": 0.155},
                   "options": {"baselines": False}}),
    ("/v1/plans", {"part": {"friction": 0.156}, **ROW4}),
    ("/v1/verifications", dwell(0.5, 72)),
    ("/v1/verifications", dwell(0.2, 144, 510)),
    ("/v1/verifications", dwell(0.05, 72, 200)),
    ("/v1/responses", {"samples": 401, "psi_count": 72}),
    ("/v1/responses", {"samples": 201, "psi_count": 36}),
)


def _label(body: dict) -> str:
    """A short name of an ESTIMATED body (a verification's profile by its dwell)."""
    if "profile" in body:
        t = body["profile"]["t"]
        return f"dwell {t[-9]:.2f} s x {len(t)} samples, {body['verify_psi_count']} ψ"
    return json.dumps(body)


def section_estimates(trees: list[tuple[str, Path]]) -> None:
    """Each tree's estimates against what its jobs took (``E``): the ESTIMATED requests, one
    after the other, to a one-worker server per tree, and from its log ("job cost") the wait
    estimate the pool counted for each job beside its wall time in the worker; per kind, the
    ratios' median and range. What a Retry-After is made of."""
    print("\n## Estimates against wall time: one worker per tree, jobs one after the other\n")
    print("| tree | request | HTTP | wait estimate | wall in worker | ratio | pace after |\n"
          "|---|---|---|---|---|---|---|")
    summary = []
    for label, tree in trees:
        with tempfile.TemporaryDirectory() as tmp:
            log_path = Path(tmp) / "server.log"
            proc, url = start_server(1, queue=4, tree=tree, solve_timeout=600,
                                     log_path=log_path)
            codes = []
            try:
                with httpx.Client(timeout=700) as c:
                    for path, body in ESTIMATED:
                        codes.append(c.post(f"{url}{path}", json=body).status_code)
            finally:
                stop_server(proc, signal.SIGTERM)
            costs = []
            for line in log_path.read_text(errors="replace").splitlines():
                with contextlib.suppress(ValueError):
                    entry = json.loads(line)
                    if entry.get("message") == "job cost":
                        costs.append(entry)
        # one line per job answered, after the start-up's own (the default plan): pair them
        # only where every request was answered
        if codes.count(200) != len(ESTIMATED) or len(costs) < len(ESTIMATED):
            print(f"| {label} | (not every request was answered 200 with a job cost: "
                  f"{codes}, {len(costs)} cost lines; not paired) | | | | | |")
            continue
        costs = costs[-len(ESTIMATED):]
        ratios: dict[str, list[float]] = {}
        for (path, body), code, cost in zip(ESTIMATED, codes, costs, strict=True):
            # the wait the pool counted (older trees log it as estimated_s)
            wait = cost.get("expected_s", cost.get("estimated_s", math.nan))
            ratio = cost["seconds"] / wait if wait > 0 else math.nan
            ratios.setdefault(cost["kind"], []).append(ratio)
            # the pace the wait scales expected times by once this job is done (older trees
            # have none: their waits counted the expected times alone)
            pace = cost.get("pace")
            print(f"| {label} | `{path}` {_label(body)} | {code} | {wait:.2f} s "
                  f"| {cost['seconds']:.2f} s | {ratio:.2f} | "
                  f"{'—' if pace is None else f'{pace:.2f}'} |", flush=True)
        summary += [(label, kind, r) for kind, r in ratios.items()]
    print("\n| tree | kind | jobs | ratio median | min | max |\n|---|---|---|---|---|---|")
    for label, kind, r in summary:
        print(f"| {label} | {kind} | {len(r)} | {np.median(r):.2f} | {min(r):.2f} | "
              f"{max(r):.2f} |")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--latency-requests", type=int, default=20)
    ap.add_argument("--baseline-requests", type=int, default=5,
                    help="uncached requests with both baselines in the latency section")
    ap.add_argument("--sections", default="LA")
    ap.add_argument("--clients", type=int, default=None, help="default: 4x workers")
    ap.add_argument("--kills", type=int, default=0, help="workers SIGKILLed during the load")
    ap.add_argument("--port", type=int, default=8611)
    ap.add_argument("--max-wait", type=float, default=None,
                    help="SCARA_INSERT_MAX_WAIT for the load section (0: no limit)")
    ap.add_argument("--stop-limit", type=float, default=30.0,
                    help="SCARA_INSERT_SOLVE_TIMEOUT of the stops section, s")
    ap.add_argument("--stop-rounds", type=int, default=3)
    ap.add_argument("--hostile-plans", type=int, default=5,
                    help="fresh plans sent during row 2 of the hostile section")
    ap.add_argument("--held-plans", type=int, default=len(HELD_PLANS),
                    help="how many of HELD_PLANS the held-plans section sends")
    ap.add_argument("--rev", action="append", default=[],
                    help="an older revision to serve beside this tree (repeatable)")
    args = ap.parse_args()
    with worktrees(args.rev, "bench_service_") as trees:
        if "A" in args.sections:
            section_latency(trees, args.latency_requests, args.baseline_requests)
        if "D" in args.sections:
            section_stops(trees, args.stop_limit, args.stop_rounds)
        if "H" in args.sections:
            section_hostile(trees, args.hostile_plans)
        if "E" in args.sections:
            section_estimates(trees)
        if "P" in args.sections:
            section_held(trees, args.held_plans)
        if "L" in args.sections:
            section_load(trees, args.workers, args.duration, args.clients, args.kills,
                         args.port, args.max_wait)


if __name__ == "__main__":
    main()
