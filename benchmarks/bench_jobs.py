"""The service's whole plan job, fresh, in process: an older revision and this tree side by side.

Run: ``.venv/bin/python benchmarks/bench_jobs.py [--rev REV ...] [--rounds N] [--body JSON ...]``.
What a worker does for one ``POST /v1/plans`` that no memory holds: :func:`app.jobs.plan_job`
(the plan, the best constant speed, the floor and the paper's synthesis made safe), timed
around that call alone, without HTTP. Every measurement is its own process, started with the
service's coarse clock preloaded (``scara-insert fast-clock``, this tree's) and prepared as a
worker is (``app.jobs.prepare``: the NLP built, the verifier's integrators loaded), so every plan
is cold and no tree inherits another's compiled functions. Each revision (default: the tree
before the constant-speed search ran beside the plan) is checked out into a temporary git
worktree; the trees alternate request by request, the order rotating each round, so that the
machine's drift falls on all of them. Per request body: each tree's median wall time over the
rounds, and what it answered (status, chamfer T, best constant speed), which must agree.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

from trees import ROOT, worktrees

BODIES = ['{}', '{"robot": {"joint_stiffness": [21000, 10000, 150]}}',
          '{"part": {"friction": 0.16}}', '{"robot": {"preset": "ibm7545-damped"}}']
DEFAULT_REV = "df163cd"  # issue 29, stop 48's final tree: the search after the plan

_JOB = """
import json, sys, time
sys.path.insert(0, ".")
from app import jobs
jobs.prepare()
body = json.loads(sys.argv[1])
t0 = time.perf_counter()
out = jobs.plan_job(body)
wall = time.perf_counter() - t0
base = (out.get("baselines") or {}).get("constant_speed") or {}
print(json.dumps({"wall": wall, "status": out.get("status", out.get("error")),
                  "T": out.get("duration"), "v": base.get("velocity")}))
"""


def _clock() -> dict[str, str]:
    """The environment with this tree's coarse clock() preloaded, as the service's workers run."""
    env = dict(os.environ)
    made = subprocess.run([str(ROOT / ".venv" / "bin" / "scara-insert"), "fast-clock"],
                          capture_output=True, text=True, check=False)
    library = made.stdout.strip()
    if made.returncode == 0 and library:
        env["LD_PRELOAD"] = library
    return env


def _run(tree: Path, body: str, env: dict[str, str]) -> dict[str, object]:
    done = subprocess.run([sys.executable, "-c", _JOB, body], cwd=tree, env=env,
                          capture_output=True, text=True, timeout=900, check=False)
    lines = done.stdout.strip().splitlines()
    if done.returncode != 0 or not lines:
        raise RuntimeError(f"{tree}: {body}: {done.stderr.strip()[-2000:]}")
    return json.loads(lines[-1])  # type: ignore[no-any-return]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rev", action="append", default=[], help=f"default {DEFAULT_REV}")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--body", action="append", default=[], help="request bodies (JSON)")
    args = ap.parse_args()
    bodies = args.body or BODIES
    env = _clock()
    with worktrees(args.rev or [DEFAULT_REV], "bench-jobs-") as trees:
        results: dict[tuple[str, str], list[dict[str, object]]] = {}
        for r in range(args.rounds):
            for b, body in enumerate(bodies):
                shift = (r + b) % len(trees)
                for name, tree in trees[shift:] + trees[:shift]:
                    out = _run(tree, body, env)
                    results.setdefault((name, body), []).append(out)
                    print(f"round {r + 1} {name}: {body} {out}", file=sys.stderr, flush=True)
        names = [name for name, _ in trees]
        print(f"\n## Fresh plan job with both baselines (app.jobs.plan_job), median of "
              f"{args.rounds} rounds, seconds\n")
        print("| request | " + " | ".join(names) + " | ratio | answered (status, T ms, "
              "constant speed mm/s) per tree |")
        print("|---|" + "---|" * (len(names) + 2))
        for body in bodies:
            walls = [statistics.median(float(o["wall"]) for o in results[(n, body)])
                     for n in names]
            said = []
            for n in names:
                o = results[(n, body)][-1]
                t = "-" if o["T"] is None else f"{float(o['T']) * 1e3:.3f}"  # type: ignore[arg-type]
                v = "-" if o["v"] is None else f"{float(o['v']) * 1e3:.4f}"  # type: ignore[arg-type]
                said.append(f"{o['status']}, {t}, {v}")
            print(f"| `{body}` | " + " | ".join(f"{w:.2f}" for w in walls) +
                  f" | {walls[0] / walls[-1]:.2f}x | " + "; ".join(said) + " |")
        print("\nratio: the first revision's median over this tree's.")


if __name__ == "__main__":
    main()
