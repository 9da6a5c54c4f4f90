"""Soak benchmark: N mixed requests against a live server; is memory flat?

Run: ``.venv/bin/python benchmarks/bench_soak.py [--requests 1000] [--workers 2] [--port 8612]``.

The mix is what a service sees all day, weighted to what is cheap to answer so that the run
ends in minutes while still exercising every path that could hold memory: the cached default
plan, step responses over many (bucketed) shapes and forces (each answer cached, so the byte
bound of the response cache is what limits it), verifications of a few profiles (mostly cached,
some fresh), bad requests of every documented kind (400, 413, 422), and the odd fresh plan.
RSS of the server and each worker is sampled after a warm-up tenth of the run and at the end;
the README's claim is "flat within 10 %".

Traffic goes to 127.0.0.1 only; the loop is bounded in count and time.
"""

from __future__ import annotations

import argparse
import asyncio
import random
import signal
import sys
import time
from collections import Counter
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.bench_service import start_server, total_rss  # noqa: E402

CLIENTS = 8
REQUEST_TIMEOUT = 300.0  # s
MAX_WALL = 3600.0  # s: the soak stops by itself


def request(rng: random.Random) -> tuple[str, str, dict | bytes]:
    """(kind, route, body) of one request of the mix."""
    x = rng.random()
    if x < 0.30:
        return "cached_plan", "/v1/plans", {}
    if x < 0.60:
        return "responses", "/v1/responses", {
            "psi_count": rng.choice([1, 4, 8, 12, 24, 40, 72]),
            "samples": rng.choice([51, 101, 201, 401]),
            "force": round(rng.uniform(5.0, 30.0), 1)}
    if x < 0.75:
        speed = rng.choice([0.002, 0.004, 0.005, 0.008])
        return "verification", "/v1/verifications", {
            "part": {"insertion_depth": 1e-4},
            "profile": {"t": [0.0, 5e-5 / speed, 1e-4 / speed], "z": [0.0, 5e-5, 1e-4],
                        "z_velocity": [speed, speed, 0.0]}}
    if x < 0.99:
        bad = rng.choice([
            b'{"options":', b'{"part": {"friction": 0.1, "friction": 0.2}}',
            b'{"part": {"chamfer_angle": 2.0}}', b'{"part": {"misalignment": "5e-5"}}',
            b'{"profile": {"t": [0, 0], "z": [0, 0]}}', b"{" + b" " * 1_100_000 + b"}"])
        return "bad", "/v1/plans", bad
    return "fresh_plan", "/v1/plans", {
        "part": {"misalignment": round(rng.uniform(4.0e-5, 6.0e-5), 7)},
        "options": {"baselines": False}}


async def soak(url: str, n: int) -> tuple[Counter[tuple[str, int]], float]:
    rng = random.Random(11)
    plan = [request(rng) for _ in range(n)]
    seen: Counter[tuple[str, int]] = Counter()
    stop_at = time.monotonic() + MAX_WALL
    t0 = time.perf_counter()

    async def client(c: httpx.AsyncClient) -> None:
        while plan and time.monotonic() < stop_at:
            kind, route, body = plan.pop()
            try:
                if isinstance(body, bytes):
                    r = await c.post(f"{url}{route}", content=body,
                                     headers={"content-type": "application/json"})
                else:
                    r = await c.post(f"{url}{route}", json=body)
                seen[(kind, r.status_code)] += 1
                if r.status_code == 503:
                    await asyncio.sleep(0.5)
            except httpx.HTTPError:
                seen[(kind, -1)] += 1

    async with httpx.AsyncClient(timeout=REQUEST_TIMEOUT) as c:
        await asyncio.gather(*[client(c) for _ in range(CLIENTS)])
    return seen, time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--requests", type=int, default=1000)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--port", type=int, default=8612)
    args = ap.parse_args()
    proc, url = start_server(args.workers, queue=4 * args.workers, port=args.port)
    try:
        warm = max(1, args.requests // 10)
        asyncio.run(soak(url, warm))
        before, n_before = total_rss(proc.pid)
        seen, wall = asyncio.run(soak(url, args.requests))
        after, n_after = total_rss(proc.pid)
        metrics = httpx.get(f"{url}/metrics", timeout=10).text
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=60)
    cache = [line for line in metrics.splitlines()
             if line.startswith(("scara_cache_bytes ", "scara_cache_entries "))]
    print(f"\n## Soak: {args.requests} mixed requests, {CLIENTS} clients, {args.workers} "
          f"workers, {wall:.0f} s (after a warm-up of {warm})\n")
    print("| kind | status | count |\n|---|---|---|")
    for (kind, status), count in sorted(seen.items()):
        print(f"| {kind} | {status} | {count} |")
    print(f"\n{'; '.join(cache)}\n")
    print("| RSS, server + workers | after warm-up | at the end | change |\n|---|---|---|---|")
    print(f"| {n_before} -> {n_after} workers | {before:.0f} MB | {after:.0f} MB | "
          f"{(after / before - 1) * 100:+.1f} % |")


if __name__ == "__main__":
    main()
