"""The best constant speed's search with and without the planning model's prediction.

Run: ``.venv/bin/python benchmarks/bench_baselines.py [--cases N]``. For the default arm, the
damped preset and N robustness cases (benchmarks/bench_plan.py, misalignment below each arm's
static capacity), in one process: the case is planned once (the default method), then
:func:`solver.baselines.best_constant_speed` runs twice, as the service runs it: with its
first trial just above the planning model's prediction (today), and with the prediction
switched off (its first trial at v_max, as on a damped arm; until issue 29's stop 49 it
started from the plan's chamfer time). The two alternate which goes first from case to
case, so the machine's drift falls on both. Per case: the prediction and what it cost,
each search's answer, trials (verifier runs) and wall time, and the ratio of the times.
Every answer is verified by the search either way; the table shows whether the two agree
(within the search's 1 % bracket, or an island of the chaotic bore apart).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_plan import random_case

import solver.baselines as baselines
import solver.verify as verifier
from solver.params import Chamfer, Limits, ibm7545, ibm7545_damped
from solver.plan import Planner


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--cases", type=int, default=6)
    args = ap.parse_args()
    verifier.prepare()
    rng = np.random.default_rng(4)
    cases = [("default", ibm7545(), Chamfer(), Limits()),
             ("damped preset", ibm7545_damped(), Chamfer(), Limits())]
    cases += [(f"5b case {i}", *random_case(rng, feasible=True)) for i in range(args.cases)]
    predict = baselines.predicted_constant_speed
    print("| case | plan T ms | model's speed mm/s (s) | with model: mm/s, trials, s | "
          "without: mm/s, trials, s | time without / with |\n|---|---|---|---|---|---|",
          flush=True)
    ratios = []
    for k, (name, robot, part, limits) in enumerate(cases):
        plan = Planner().plan(robot, part, limits)
        t0 = time.perf_counter()
        guess = predict(robot, part, limits)
        took = time.perf_counter() - t0
        runs = {}
        for with_model in ((True, False) if k % 2 == 0 else (False, True)):
            baselines.predicted_constant_speed = predict if with_model else (  # type: ignore
                lambda *a, **kw: None)
            try:
                t0 = time.perf_counter()
                found = baselines.best_constant_speed(robot, part, limits)
                runs[with_model] = (found, time.perf_counter() - t0)
            finally:
                baselines.predicted_constant_speed = predict  # type: ignore[assignment]
        (new, t_new), (old, t_old) = runs[True], runs[False]
        ratios.append(t_old / t_new)
        model = "-" if guess is None else f"{guess * 1e3:.4f} ({took:.2f})"
        print(f"| {name} | {plan.duration * 1e3:.3f} | {model} | {new.velocity * 1e3:.4f}, "
              f"{new.evaluations}, {t_new:.1f} | {old.velocity * 1e3:.4f}, {old.evaluations}, "
              f"{t_old:.1f} | {t_old / t_new:.2f} |", flush=True)
    print(f"\nTime without / with the model: median {statistics.median(ratios):.2f}, "
          f"range {min(ratios):.2f}-{max(ratios):.2f}")


if __name__ == "__main__":
    main()
