"""Batch throughput on a real local Dask cluster: plans per hour on 1 and 2 workers.

Prints one table: per worker count, the plugin's solver build per worker, the batch's wall
time, plans per hour, per-plan wall and CPU seconds and each worker's memory after the batch;
then the scheduler's overhead per task (no-op tasks) and the projection for N workers.

    .venv/bin/python benchmarks/bench_batches.py [--holes 6] [--baselines]

The holes are a row through the default robot's hole (0.4, 0.25) m, x from 0.37 to 0.43 m:
all reachable and feasible, with contact (farther out the arm is too stiff for the default
part: misalignment_too_large).
Each is planned cold (app.jobs.batch_plan_job), as a batch hole always is.
"""

from __future__ import annotations

import argparse
import statistics
import time

import psutil
from distributed import Client, LocalCluster

from app.batches import SolverPlugin, dask_task, expand
from schemas.batch import BatchRequest


def _rss() -> int:
    return int(psutil.Process().memory_info().rss)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--holes", type=int, default=6)
    ap.add_argument("--baselines", action="store_true")
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    args = ap.parse_args()
    req = BatchRequest.model_validate({
        "options": {"baselines": args.baselines},
        "holes": [{"x": 0.37 + 0.06 * k / max(args.holes - 1, 1), "y": 0.25}
                  for k in range(args.holes)]})
    payloads = [p for _, _, p in expand(req)]
    rows = []
    overhead = float("nan")
    for n in args.workers:
        with LocalCluster(n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1",
                          dashboard_address=None) as cluster, Client(cluster) as client:
            t0 = time.perf_counter()
            client.register_plugin(SolverPlugin())
            build = time.perf_counter() - t0
            t0 = time.perf_counter()
            results = client.gather(client.map(dask_task, payloads, [600.0] * len(payloads),
                                               pure=False))
            wall = time.perf_counter() - t0
            rss = client.run(_rss)
            failed = [r for r in results if "error" in r]
            assert not failed, failed[0]
            t0 = time.perf_counter()
            client.gather(client.map(lambda i: i, range(500), pure=False))
            overhead = (time.perf_counter() - t0) / 500
            rows.append((n, build, wall, 3600 * len(payloads) / wall,
                         statistics.median(r["seconds"] for r in results),
                         statistics.mean(r["cpu_seconds"] for r in results),
                         max(rss.values()) / 2**20,
                         sorted({r["plan"]["status"] for r in results})))
    print(f"{len(payloads)} holes, baselines {'on' if args.baselines else 'off'}, cold plans\n")
    print("| workers | plugin build (all workers) s | batch wall s | plans/hour | "
          "plan wall p50 s | CPU-s/plan | worker RSS MB | statuses |")
    print("|---|---|---|---|---|---|---|---|")
    for n, build, wall, rate, p50, cpu, rss_mb, statuses in rows:
        print(f"| {n} | {build:.1f} | {wall:.1f} | {rate:.0f} | {p50:.2f} | {cpu:.2f} | "
              f"{rss_mb:.0f} | {', '.join(statuses)} |")
    per_plan = rows[0][4]
    print(f"\nscheduler overhead per task: {overhead * 1e3:.2f} ms (500 no-op tasks, last "
          "cluster)")
    print(f"projection: N single-threaded workers on N free cores give ~N x "
          f"{3600 / per_plan:.0f} plans/hour (one plan {per_plan:.2f} s of wall); the "
          f"scheduler's {overhead * 1e3:.1f} ms per task is {overhead / per_plan * 100:.3f} % "
          "of a plan, so it limits only past thousands of workers; each worker pays the "
          "solver build once.")


if __name__ == "__main__":
    main()
