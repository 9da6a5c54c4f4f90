"""The planner's methods side by side: Radau collocation, multiple shooting, servo (issue 29).

Run: ``.venv/bin/python benchmarks/bench_methods.py [--cases N] [--suite a|b]
[--methods collocation,shooting]``; ``--methods auto,servo`` compares today's default with
the servo-sample planner (solver.servo), whose "IPOPT s" column is its sequential QP's time.

One process; both methods' solvers are built first (not timed in the table; the build times are
printed), then every case is planned cold by each method in turn, the order alternating from
case to case so that this noisy machine's drift falls on both. The cases are the default robot
and N cases of the robustness suite (benchmarks/bench_plan.py, misalignment below each arm's
static capacity; the same cases as benchmarks/bench_speed.py; ``--suite a``: section 5a's,
any misalignment). Per case and method:

* plan: a fresh Planner (no warm-start memory), wall time of the whole planning loop with its
  verification (a shooting case whose sub-step count differs from the default's builds its
  shape first: that build is in its time, as in a service); IPOPT's iterations and time over
  every attempt; the loop's actions;
* status, chamfer stage T, verified peak and bore bound (the product's own verifier judges
  both methods' plans the same way);
* warm: the same Planner again with the joint stiffness changed by 5 % (a neighbour).

The ratio columns are the second method's T over the first's and the first's plan time over
the second's (``--methods collocation,shooting``: collocation's plan time over shooting's).
Times are wall-clock seconds on this machine: compare the columns, not the absolutes.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np
from bench_plan import random_case

from solver.errors import InfeasibleProblem
from solver.nlp import get_nlp
from solver.params import Chamfer, Limits, ibm7545
from solver.plan import Planner, plan_shape


def _row(name: str, method: str, robot, part, limits) -> dict[str, object]:
    planner = Planner()
    row: dict[str, object] = {"case": name, "method": method}
    t0 = time.perf_counter()
    try:
        plan = planner.plan(robot, part, limits, method=method)
    except InfeasibleProblem as exc:
        row["status"] = f"diagnosed: {exc.code}"
        return row
    row.update(plan=time.perf_counter() - t0, status=plan.status, T=plan.duration * 1e3,
               total=plan.total_duration * 1e3,
               solver=plan.solver.name,
               peak=plan.verification.peak, bore=plan.verification.bore_bound,
               limit=plan.verification.limit, iterations=plan.solver.iterations,
               ipopt=plan.solver.solve_time,
               actions=",".join(a.action for a in plan.attempts))
    neighbour = robot.replace(joint_stiffness=tuple(1.05 * k for k in robot.joint_stiffness))
    t0 = time.perf_counter()
    warm = planner.plan(neighbour, part, limits, method=method)
    row.update(warm=time.perf_counter() - t0, warm_status=warm.status,
               warm_iterations=warm.solver.iterations)
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", type=int, default=6, help="robustness cases (default 6)")
    parser.add_argument("--methods", default="collocation,shooting")
    parser.add_argument("--suite", choices=("a", "b"), default="b",
                        help="robustness suite 5a (any misalignment; some are diagnosed) or 5b "
                        "(below each arm's static capacity; default)")
    args = parser.parse_args()
    methods = args.methods.split(",")
    for method in methods:  # the default robot's shape (shooting: its sub-steps)
        if method == "servo":  # no NLP: its period function is compiled on first use
            continue
        t0 = time.perf_counter()
        shape = plan_shape(ibm7545(), Chamfer(), Limits(), method=method)
        get_nlp(shape)
        print(f"build {shape}: {time.perf_counter() - t0:.1f} s", flush=True)
    rng = np.random.default_rng(4 if args.suite == "b" else 3)  # bench_plan's seeds
    cases = [("default", ibm7545(), Chamfer(), Limits())]
    cases += [(f"5{args.suite} case {i}", *random_case(rng, feasible=args.suite == "b"))
              for i in range(args.cases)]
    rows: list[dict[str, object]] = []
    print("\n| case | method | status | T ms | seated ms | peak / bore / limit N | iterations | "
          "IPOPT s | plan s | loop | warm s (it) |\n|---|---|---|---|---|---|---|---|---|---|---|",
          flush=True)
    for i, (name, robot, part, limits) in enumerate(cases):
        order = methods if i % 2 == 0 else methods[::-1]
        for method in order:
            row = _row(name, method, robot, part, limits)
            rows.append(row)
            if "plan" not in row:
                print(f"| {name} | {method} | {row['status']} | | | | | | | | |", flush=True)
                continue
            print(f"| {name} | {method} | {row['status']} | {row['T']:.3f} | "
                  f"{row['total']:.3f} | "
                  f"{row['peak']:.2f} / {row['bore']:.2f} / {row['limit']:.2f} | "
                  f"{row['iterations']} | {row['ipopt']:.2f} | {row['plan']:.2f} | "
                  f"{row['actions']} | {row['warm']:.2f} ({row['warm_iterations']}) |",
                  flush=True)
    if len(methods) == 2:
        first, second = methods
        print(f"\n| case | T {second} / {first} | seated {second} / {first} | "
              f"plan time {first} / {second} |\n|---|---|---|---|")
        ratios = []
        for name, *_ in cases:
            a, b = (next(r for r in rows if r["case"] == name and r["method"] == m)
                    for m in methods)
            if "plan" in a and "plan" in b:
                ratios.append(float(a["plan"]) / float(b["plan"]))  # type: ignore[arg-type]
                print(f"| {name} | {float(b['T']) / float(a['T']):.4f} | "  # type: ignore[arg-type]
                      f"{float(b['total']) / float(a['total']):.4f} | "  # type: ignore[arg-type]
                      f"{ratios[-1]:.2f} |")
        if ratios:
            print(f"\nplan time ratio p50 {statistics.median(ratios):.2f}, "
                  f"min {min(ratios):.2f}, max {max(ratios):.2f}")


if __name__ == "__main__":
    main()
