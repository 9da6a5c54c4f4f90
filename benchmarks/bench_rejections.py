"""How long the edge takes to refuse a request it can refuse without a worker: a table.

Run: ``.venv/bin/python benchmarks/bench_rejections.py [--repeat 21]``. For each of the
cases of tests/test_hardening.py::CHEAP_REJECTIONS (every worker busy and the queue full, so
anything that reached the queue would be a 503), posts the body ``--repeat`` times to an
in-process app after one call that pays for imports and caches, and prints the median and
the slowest latency with the error. The test checks that these are refused before the queue
and without a solver; this table is how cheap that is on this machine (the target was a
median under 20 ms on an idle machine).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fastapi.testclient import TestClient

from app.pool import PoolBusy
from tests.helpers import FakePool
from tests.test_hardening import CHEAP_REJECTIONS, _app


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=21)
    args = ap.parse_args()
    print("| route | refused as | at | median ms | max ms |")
    print("|---|---|---|---|---|")
    for route, body, error, loc in CHEAP_REJECTIONS:
        pool = FakePool(exc=PoolBusy("all workers are busy and the queue is full"))
        with TestClient(_app(pool)) as c:  # the test's own in-process app
            c.post(route, json=body)
            times = []
            for _ in range(args.repeat):
                t0 = time.perf_counter()
                r = c.post(route, json=body)
                times.append(time.perf_counter() - t0)
        got = r.json().get("error")
        mark = "" if (r.status_code, got) == (422, error) and not pool.jobs else " (UNEXPECTED)"
        print(f"| {route} | {got}{mark} | {'.'.join(map(str, loc))} | "
              f"{1e3 * statistics.median(times):.1f} | {1e3 * max(times):.1f} |")


if __name__ == "__main__":
    main()
