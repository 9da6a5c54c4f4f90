"""The two contact laws side by side, through the whole motion (issue: plans safe in the real
geometry). Prints one table.

Run: ``.venv/bin/python benchmarks/bench_laws.py [--cases N]``. For the default robot and N cases
of the robustness suite (benchmarks/bench_plan.py, misalignment below each arm's static capacity),
under ``geometry="edge"`` and ``"paper"``: the plan's status, chamfer stage T, total duration to
rest at the seated depth, verified peak / bound, worst ψ (refined), the bore's proven bound, and
the speed-up against the best constant speed under the same law (verified the same way).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_plan import random_case

from solver.baselines import best_constant_speed
from solver.errors import InfeasibleProblem
from solver.params import Chamfer, Limits, RobotParams, ibm7545
from solver.plan import Planner


def row(planner: Planner, name: str, robot: RobotParams, part: Chamfer, limits: Limits) -> str:
    t0 = time.perf_counter()
    try:
        p = planner.plan(robot, part, limits)
    except InfeasibleProblem as exc:
        return f"| {name} | {part.geometry} | diagnosed: {exc.code} | | | | | | | |"
    plan_s = time.perf_counter() - t0
    v = p.verification
    base = best_constant_speed(robot, part, limits)
    cs = base.duration
    speedup = f"{cs / p.duration:.2f}x" if math.isfinite(cs) and p.duration > 0 else "n/a"
    return (f"| {name} | {part.geometry} | {p.status} | {p.duration * 1e3:.2f} | "
            f"{p.total_duration * 1e3:.1f} | {v.peak:.2f} / {v.force_bound:.2f} | "
            f"{math.degrees(v.worst_psi):.1f}° | {v.bore_bound:.2f} | "
            f"{base.velocity * 1e3:.3f} mm/s, {cs * 1e3:.2f} ms | {speedup} | {plan_s:.0f} s |")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--cases", type=int, default=6, help="robustness cases besides the default")
    args = ap.parse_args()
    rng = np.random.default_rng(4)
    cases: list[tuple[str, RobotParams, Chamfer, Limits]] = [
        ("default", ibm7545(), Chamfer(), Limits())]
    for i in range(args.cases):
        robot, part, limits = random_case(rng, feasible=True)
        cases.append((f"case {i}", robot, part, limits))
    print("| case | law | status | chamfer T [ms] | total [ms] | verified peak / bound [N] | "
          "worst ψ | bore bound [N] | best constant speed (chamfer) | speed-up | plan time |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    planners = {"edge": Planner(), "paper": Planner()}
    for name, robot, part, limits in cases:
        for law in ("edge", "paper"):
            print(row(planners[law], name, robot, part.replace(geometry=law), limits),
                  flush=True)


if __name__ == "__main__":
    main()
