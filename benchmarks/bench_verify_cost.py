"""The verifier's cost model against what verifications take (issue: hostile requests).

Run: ``.venv/bin/python benchmarks/bench_verify_cost.py [--psi N]``. Verifies, one after the
other in this process, constant-speed profiles of the default arm (windows from ~20 ms to
~0.5 s), and profiles that dwell at z = 20 µm in the chamfer sampled 2040 or 510 times (the
shape of the service's row 1), and prints for each its window in the chamfer, the integrator
chunks it is cut into, the CPU time it took (all threads) whole and as the service's
verification job runs it (``refine_failures=False``: a failing grid is not refined), and the
estimate of :func:`solver.verify.estimated_cost`, with the ratios. Then a least-squares fit of
CPU − VERIFY_COST_OVERHEAD = directions · (a · window + b · chunks): the two coefficients the
cost model uses. Run it on an otherwise idle machine.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import bench_service

import solver.verify as verifier
from solver.baselines import constant_speed_profile
from solver.constants import VERIFY_COST_OVERHEAD, VERIFY_PSI_COUNT
from solver.params import Chamfer, Limits, ibm7545
from solver.profile import Profile


def dwell(seconds: float, samples: int) -> Profile:
    """bench_service's row-1 profile: ``samples`` samples dwelling at z = 20 µm for
    ``seconds``, then 8 more to the seat."""
    body = bench_service.dwell(seconds, VERIFY_PSI_COUNT, samples)["profile"]
    return Profile(np.array(body["t"]), np.array(body["z"]))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--psi", type=int, default=72, help="verify_psi_count")
    args = ap.parse_args()
    robot, part, limits = ibm7545(), Chamfer(), Limits()
    verifier.prepare()
    cases: list[tuple[str, Profile]] = [
        (f"constant {v * 1e3:g} mm/s", constant_speed_profile(v, part, limits))
        for v in (2e-3, 0.8e-3, 0.3e-3, 0.15e-3, 0.08e-3)]
    cases += [(f"dwell {s:g} s, {n} samples", dwell(s, n))
              for s, n in ((0.1, 2040), (0.25, 2040), (0.5, 2040), (0.5, 510))]
    verifier.verify(robot, part, limits, cases[0][1], psi_count=args.psi)  # warm caches
    rows = []
    for name, profile in cases:
        estimate, window, directions = verifier.estimated_cost(robot, part, limits, profile,
                                                               args.psi)
        chunks = verifier.chunk_count(robot, part, limits, profile)
        c0, w0 = time.process_time(), time.perf_counter()
        verifier.verify(robot, part, limits, profile, psi_count=args.psi)
        cpu, wall = time.process_time() - c0, time.perf_counter() - w0
        c0 = time.process_time()
        job = verifier.verify(robot, part, limits, profile, psi_count=args.psi,
                              refine_failures=False)
        job_cpu = time.process_time() - c0
        rows.append((name, window, chunks, directions, cpu, wall, estimate, job_cpu,
                     job.passed))
        print(f"{name}: {cpu:.1f} CPU-s, as a job {job_cpu:.1f}", flush=True)
    print("\n| profile | verdict | window s | chunks | directions | CPU s | wall s | estimate s "
          "| CPU / estimate | job CPU s | job / estimate |\n|---|---|---|---|---|---|---|---|---|"
          "---|---|")
    for name, window, chunks, directions, cpu, wall, estimate, job_cpu, passed in rows:
        print(f"| {name} | {'pass' if passed else 'fail'} | {window:.3f} | {chunks} | "
              f"{directions} | {cpu:.1f} | {wall:.1f} | {estimate:.1f} | {cpu / estimate:.2f} | "
              f"{job_cpu:.1f} | {job_cpu / estimate:.2f} |")
    a = np.array([[row[3] * row[1], row[3] * row[2]] for row in rows])
    b = np.array([row[4] - VERIFY_COST_OVERHEAD for row in rows])
    coef, *_ = np.linalg.lstsq(a, b, rcond=None)
    ratio = (a @ coef + VERIFY_COST_OVERHEAD) / (b + VERIFY_COST_OVERHEAD)
    print(f"\nfit: {coef[0]:.3f} CPU-s per direction-second, {coef[1] * 1e3:.2f} CPU-ms per "
          f"direction-chunk; fitted over measured {ratio.min():.2f}-{ratio.max():.2f}")


if __name__ == "__main__":
    main()
