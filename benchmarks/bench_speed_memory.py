"""The best constant speed's search for a neighbour, with and without a worker's memory.

Run: ``.venv/bin/python benchmarks/bench_speed_memory.py [--cases N]``. For the default arm, the
damped preset (no model prediction: without memory its search starts at v_max) and N robustness
cases (benchmarks/bench_plan.py, misalignment below each arm's static capacity),
in one process: the case's search seeds a :class:`solver.baselines.SpeedMemory` (as a service
worker's search of a request does), then each of NEIGHBOURS (one joint stiffness changed) is
searched twice, without memory and with a memory holding only that seed, the order alternating
from neighbour to neighbour so that the machine's drift falls on both. Per neighbour: each
search's answer, trials (verifier runs) and wall time; then the totals and their ratio. Every
answer is verified by the search either way; the last column is how far the two answers are
apart (the search brackets each to 1 %, so up to about that).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_plan import random_case

import solver.verify as verifier
from solver.baselines import SpeedMemory, best_constant_speed, constant_speed_profile, speed_key
from solver.constants import DEFAULT_SAMPLE_PERIOD, VERIFY_PSI_COUNT
from solver.params import Chamfer, Limits, RobotParams, ibm7545, ibm7545_damped

NEIGHBOURS = ((0, 1.05), (0, 1.1), (1, 0.95), (2, 1.02))  # (joint, factor on its stiffness)


def _changed(robot: RobotParams, joint: int, factor: float) -> RobotParams:
    k = list(robot.joint_stiffness)
    k[joint] *= factor
    return robot.replace(joint_stiffness=tuple(k))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--cases", type=int, default=5)
    args = ap.parse_args()
    verifier.prepare()
    verifier.verify(ibm7545(), Chamfer(), Limits(),
                    constant_speed_profile(1e-3, Chamfer(), Limits()))  # integrators loaded
    rng = np.random.default_rng(4)
    cases = [("default", ibm7545(), Chamfer(), Limits()),
             ("damped preset", ibm7545_damped(), Chamfer(), Limits())]
    cases += [(f"5b case {i}", *random_case(rng, feasible=True)) for i in range(args.cases)]
    print("| case | neighbour | without memory: mm/s, trials, s | with memory: mm/s, trials, s "
          "| answers apart |\n|---|---|---|---|---|", flush=True)
    totals = {False: [0, 0.0], True: [0, 0.0]}
    turn = 0
    for name, robot, part, limits in cases:
        seed = SpeedMemory()
        best_constant_speed(robot, part, limits, memory=seed)
        entry = seed.nearest(*speed_key(robot, part, limits, psi_count=VERIFY_PSI_COUNT,
                                        tolerance=0.0, sample_period=DEFAULT_SAMPLE_PERIOD))
        for joint, factor in NEIGHBOURS:
            neighbour = _changed(robot, joint, factor)
            runs = {}
            for remembered in ((False, True) if turn % 2 == 0 else (True, False)):
                memory = None
                if remembered and entry is not None:
                    memory = SpeedMemory()
                    memory.remember(entry.law, entry.key, entry.answer, entry.closest)
                t0 = time.perf_counter()
                found = best_constant_speed(neighbour, part, limits, memory=memory)
                runs[remembered] = (found, time.perf_counter() - t0)
                totals[remembered][0] += found.evaluations
                totals[remembered][1] += runs[remembered][1]
            turn += 1
            cells = [f"{f.velocity * 1e3:.5f}, {f.evaluations}, {s:.2f}"
                     for f, s in (runs[False], runs[True])]
            apart = runs[True][0].velocity / runs[False][0].velocity - 1
            print(f"| {name} | joint {joint + 1} x{factor:g} | {cells[0]} | {cells[1]} | "
                  f"{apart * 100:+.2f} % |", flush=True)
    (t_off, s_off), (t_on, s_on) = totals[False], totals[True]
    print(f"\nall neighbours: {t_off} trials in {s_off:.2f} s without memory, {t_on} trials in "
          f"{s_on:.2f} s with it: {s_on / s_off:.2f}x the time")


if __name__ == "__main__":
    main()
