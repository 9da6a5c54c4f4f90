"""Memory of a worker per NLP shape: what a built shape holds, what a plan of it peaks at, and
what an idle worker keeps after app.jobs.idle(). One fresh process per shape; prints a table.

    .venv/bin/python benchmarks/bench_memory.py [--shapes 8x40 16x80 16x160] [--plan]

RSS from /proc/self/status (VmRSS; VmHWM for the peak). ``--plan`` also plans the default
robot with each shape (baselines off), which takes minutes for the largest.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

_ONE = """
import json, sys, time
from app import jobs
from schemas.plan import PlanRequest
from solver.nlp import Shape, get_nlp

def rss(field="VmRSS"):
    for line in open("/proc/self/status"):
        if line.startswith(field):
            return int(line.split()[1]) / 1024
n, N, plan = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3] == "1"
jobs.prepare()  # the default shape and the verifier, as a worker at start-up
out = {"default": rss()}
t0 = time.perf_counter()
get_nlp(Shape(n, N))
out["build_s"] = time.perf_counter() - t0
out["built"] = rss()
if plan:
    t0 = time.perf_counter()
    body = PlanRequest().model_dump(mode="json")
    body["options"] |= {"psi_count": n, "intervals": N, "baselines": False}
    result = jobs.run("plan", body)
    out["plan_s"] = time.perf_counter() - t0
    out["status"] = result.get("status", result.get("error"))
    jobs.tidy()
    out["after_plan"] = rss()
jobs.idle()
out["idle"] = rss()
out["peak"] = rss("VmHWM")
print(json.dumps(out))
"""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--shapes", nargs="+", default=["16x80", "8x160", "16x160"])
    ap.add_argument("--plan", action="store_true")
    args = ap.parse_args()
    rows = []
    for spec in args.shapes:
        n, N = spec.split("x")
        run = subprocess.run([sys.executable, "-c", _ONE, n, N, "1" if args.plan else "0"],
                             cwd=ROOT, capture_output=True, text=True, timeout=3600)
        if run.returncode:
            raise SystemExit(run.stderr[-2000:])
        rows.append((spec, json.loads(run.stdout.strip().splitlines()[-1])))
    print("| shape | worker with the default shape MB | + this shape built MB | build s | "
          "plan s (status) | after the plan MB | peak MB | idle (app.jobs.idle) MB |")
    print("|---|---|---|---|---|---|---|---|")
    for spec, r in rows:
        plan = f"{r['plan_s']:.0f} ({r['status']})" if "plan_s" in r else "-"
        after = f"{r['after_plan']:.0f}" if "after_plan" in r else "-"
        print(f"| {spec} | {r['default']:.0f} | {r['built']:.0f} | {r['build_s']:.1f} | {plan} "
              f"| {after} | {r['peak']:.0f} | {r['idle']:.0f} |")


if __name__ == "__main__":
    main()
