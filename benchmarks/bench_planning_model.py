"""The planning model (solver.planning_model) beside the verifier, on the same z(t): a table.

    .venv/bin/python benchmarks/bench_planning_model.py [--repeat 5]

For the default robot and part, a motion of constant jerk per 1 ms servo period (up to a
constant speed in two periods, held), and directions over [0, π): the model's build, one
simulation, one with forward sensitivities to every period's jerk, and the verifier's
nonlinear simulation of the same motion over the same directions (solver.verify.peak_forces,
no refinement); with the largest force of each and their difference.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from solver.axis import at_rest, run_to_rest
from solver.params import Chamfer, Limits, ibm7545
from solver.planning_model import PlanningModel
from solver.verify import peak_forces, prepare

PERIOD = 1e-3


def _jerk(n: int, speed: float) -> np.ndarray:
    jerk = np.zeros(n)
    jerk[0], jerk[1] = speed / PERIOD**2, -speed / PERIOD**2
    return jerk


def _best(fn, repeat: int) -> float:  # type: ignore[no-untyped-def]
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=5)
    args = parser.parse_args()
    robot, chamfer, limits = ibm7545(), Chamfer(), Limits()
    prepare()
    t0 = time.perf_counter()
    model = PlanningModel(robot, chamfer, PERIOD)
    model.simulate(_jerk(4, 1e-3), np.zeros(2), sensitivities=True)  # compiles the period
    build = time.perf_counter() - t0
    print(f"planning model: Q = {model.q} sub-steps per {PERIOD * 1e3:g} ms period; first "
          f"build and call (JIT compile of the period) {build:.2f} s\n")
    print("| directions | periods | speed mm/s | model ms | with sensitivities ms | "
          "verifier ms | model peak N | verifier peak N | difference |")
    print("|---|---|---|---|---|---|---|---|---|")
    corner = chamfer.corner_depth(limits.max_contact_force)
    for m, speed in ((8, 1.2e-3), (16, 1.2e-3), (8, 0.8e-3), (16, 0.8e-3)):
        n = math.ceil(corner / (speed * PERIOD)) + 3
        jerk = _jerk(n, speed)
        psi = np.linspace(0.0, math.pi, m, endpoint=False)
        model.simulate(jerk, psi, sensitivities=True)  # the horizon function for this shape
        plain = _best(lambda: model.simulate(jerk, psi), args.repeat)  # noqa: B023
        sens = _best(lambda: model.simulate(jerk, psi, sensitivities=True),  # noqa: B023
                     args.repeat)
        peak = model.simulate(jerk, psi).peak()
        motion = at_rest().then([(PERIOD, float(j)) for j in jerk])
        seated = run_to_rest(motion, chamfer.insertion_depth, limits.max_z_velocity,
                             limits.max_z_acceleration, limits.max_z_acceleration / PERIOD)
        t0 = time.perf_counter()
        ref = peak_forces(robot, chamfer, limits, seated.profile(), psi)
        verify_time = time.perf_counter() - t0
        diff = (peak.max() - ref.max()) / ref.max()
        print(f"| {m} | {n} | {speed * 1e3:.1f} | {plain * 1e3:.1f} | {sens * 1e3:.1f} | "
              f"{verify_time * 1e3:.0f} | {peak.max():.2f} | {ref.max():.2f} | "
              f"{diff * 100:+.1f} % |")


if __name__ == "__main__":
    main()
