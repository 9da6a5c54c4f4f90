"""How long a new solver worker takes to be ready: older revisions and this tree, in one run.

Run: ``.venv/bin/python benchmarks/bench_startup.py [--rev REV ...] [--runs 3]``. Each tree
(``--rev``, default the commit before the integrators were cached, and this tree) gets its
own JIT cache folder (``SCARA_INSERT_JIT_CACHE``); a first process per tree fills it, untimed,
as the first worker on a machine does. Then ``--runs`` rounds, each starting one new process
per tree in turn (the order rotating), time what a worker does before it says "ready"
(``app.jobs.warm_up``: the default shape's solvers, every verifier integrator, the default
plan without baselines, the step response's integrators) and, inside it, the verifier's
integrators alone (``solver.verify.prepare``), as the process reports them. Prints a table:
per tree the median and range of both, and the ratio of the first tree's median to each.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from trees import worktrees

BEFORE_CACHED_JIT = "9a0785f"  # the tree before solver.model.cached_jit

# what one worker does before it is ready, timed in a new process of the tree in its cwd
_PROBE = """
import json, time
t0 = time.perf_counter()
from solver import verify
t = time.perf_counter(); verify.prepare(); integrators = time.perf_counter() - t
from app import jobs
t = time.perf_counter(); jobs.warm_up(); warm = time.perf_counter() - t
print(json.dumps({"integrators": integrators, "warm_up": warm + integrators}))
"""


def probe(tree: Path, cache: Path) -> dict[str, float]:
    """One new process of ``tree`` with its JIT cache ``cache``: its timings, s."""
    env = {**os.environ, "SCARA_INSERT_JIT_CACHE": str(cache),
           "SCARA_INSERT_LOG_LEVEL": "warning"}
    out = subprocess.run([sys.executable, "-c", _PROBE], cwd=tree, env=env, capture_output=True,
                         text=True, timeout=900)
    if out.returncode != 0:
        raise SystemExit(f"{tree}: exit {out.returncode}\n{out.stderr[-2000:]}")
    result: dict[str, float] = json.loads(out.stdout.strip().splitlines()[-1])
    return result


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rev", action="append", default=None,
                    help=f"an older revision (repeatable; default {BEFORE_CACHED_JIT})")
    ap.add_argument("--runs", type=int, default=3)
    args = ap.parse_args()
    with worktrees(args.rev or [BEFORE_CACHED_JIT], "bench_startup_") as trees, \
            tempfile.TemporaryDirectory(prefix="bench_startup_cache_") as tmp:
        caches = {label: Path(tmp) / f"cache{i}" for i, (label, _) in enumerate(trees)}
        for label, tree in trees:  # the machine's first worker fills the cache (untimed)
            probe(tree, caches[label])
        times: dict[str, list[dict[str, float]]] = {label: [] for label, _ in trees}
        for k in range(args.runs):
            for label, tree in trees[k % len(trees):] + trees[:k % len(trees)]:
                times[label].append(probe(tree, caches[label]))
                print(f"run {k + 1}, {label}: {times[label][-1]}", file=sys.stderr, flush=True)
    first = statistics.median(t["warm_up"] for t in times[trees[0][0]])
    print(f"\n## A new worker until ready ({args.runs} runs per tree, its JIT cache filled by a "
          "first process)\n")
    print("| tree | warm-up p50 | range | verifier integrators p50 | range | first tree / this |"
          "\n|---|---|---|---|---|---|")
    for label, _ in trees:
        warm = [t["warm_up"] for t in times[label]]
        integ = [t["integrators"] for t in times[label]]
        print(f"| {label} | {statistics.median(warm):.2f} s | {min(warm):.2f}-{max(warm):.2f} s "
              f"| {statistics.median(integ):.2f} s | {min(integ):.2f}-{max(integ):.2f} s | "
              f"{first / statistics.median(warm):.2f} |")


if __name__ == "__main__":
    main()
