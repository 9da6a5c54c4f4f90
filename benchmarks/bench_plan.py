"""Benchmarks of the optimizer (issue: the fastest verified insertion). Prints tables.

Run: ``.venv/bin/python benchmarks/bench_plan.py [--quick]``. Sections:

1. build time of the default shape, then >= 20 solves with varied parameters (warm start from
   the planner's memory): NLP solve and whole-plan (solve + verification) p50 / p95;
2. the same NLP rebuilt per request with Opti, IPOPT defaults and SI units, side by side;
3. scaling: ψ count 4/8/16 x intervals 20/40/80 (cold planner per cell);
4. mesh convergence: T at 40 vs 160 intervals;
5. robustness: >= 50 varied robots and parts, each must end verified or correctly diagnosed.

Times are wall-clock on this machine, measured in one run; compare ratios, not absolutes.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import casadi as ca

from solver.bounds import static_travel
from solver.errors import InfeasibleProblem
from solver.model import linearize
from solver.nlp import Shape, get_nlp
from solver.params import Chamfer, Limits, RobotParams, ibm7545
from solver.plan import Planner


def pct(xs: list[float], q: float) -> float:
    return float(np.percentile(np.array(xs), q))


def varied(rng: np.random.Generator, base: RobotParams, spread: float) -> RobotParams:
    f = rng.uniform(1 - spread, 1 + spread, size=3)
    g = rng.uniform(1 - spread, 1 + spread, size=3)
    return base.replace(joint_stiffness=tuple(np.array(base.joint_stiffness) * f),
                        link_masses=tuple(np.array(base.link_masses) * g))


def section_solves(n: int) -> None:
    print("\n## 1. Build once, solve many (8 ψ x 40 intervals, default robot ± 15 %)\n")
    t0 = time.perf_counter()
    nlp = get_nlp(Shape(8, 40))
    print(f"build (cold and warm IPOPT instances): {time.perf_counter() - t0:.2f} s "
          f"(formulation + expansion: {nlp.build_time:.2f} s)")
    planner = Planner()
    rng = np.random.default_rng(1)
    first = planner.plan(ibm7545(), Chamfer(), Limits())
    print(f"first (cold) plan: {first.solver.iterations} iterations in {first.solver.attempts} "
          f"solves, solve {first.solver.solve_time:.2f} s, T = {first.duration * 1e3:.3f} ms, "
          f"{first.status}")
    solve, total, its, att, ok = [], [], [], [], 0
    for _ in range(n):
        robot = varied(rng, ibm7545(), 0.15)
        t0 = time.perf_counter()
        p = planner.plan(robot, Chamfer(), Limits())
        total.append(time.perf_counter() - t0)
        solve.append(p.solver.solve_time)
        its.append(p.solver.iterations)
        att.append(p.solver.attempts)
        ok += p.status == "optimal"
    print(f"\n| {n} varied requests | p50 | p95 |\n|---|---|---|")
    print(f"| NLP solve time (all attempts) | {pct(solve, 50) * 1e3:.0f} ms | "
          f"{pct(solve, 95) * 1e3:.0f} ms |")
    print(f"| whole plan (solve + 72-ψ verification) | {pct(total, 50) * 1e3:.0f} ms | "
          f"{pct(total, 95) * 1e3:.0f} ms |")
    print(f"| IPOPT iterations | {pct(its, 50):.0f} | {pct(its, 95):.0f} |")
    print(f"| solves per plan | {pct(att, 50):.0f} | {pct(att, 95):.0f} |")
    print(f"\nverified optimal: {ok}/{n}")
    return None


def naive_solve(robot: RobotParams, chamfer: Chamfer, limits: Limits, n_psi: int = 8,
                N: int = 40, max_iter: int = 3000) -> tuple[float, float, str, int]:
    """The same NLP, rebuilt per request with Opti, IPOPT defaults, SI units, joint space."""
    t0 = time.perf_counter()
    lin = linearize(robot)
    M, K, D, J = lin.M, lin.K, lin.D, lin.J_H[:2, :]
    alpha, R = chamfer.chamfer_angle, chamfer.radius
    kc, f_lat = chamfer.contact_stiffness, chamfer.lateral_factor
    depth, n_max = chamfer.end_depth, limits.max_contact_force
    tau = np.array(ca.collocation_points(3, "radau"))
    taus = np.append(0.0, tau)
    C = np.zeros((4, 4))
    for r in range(4):
        coeff = np.array([1.0])
        for m in range(4):
            if m != r:
                coeff = np.convolve(coeff, [1.0, -taus[m]]) / (taus[r] - taus[m])
        C[r] = np.polyval(np.polyder(coeff), taus)
    opti = ca.Opti()
    h = opti.variable(N)
    Z = opti.variable(3, N + 1)
    jk = opti.variable(N)
    psis = np.arange(n_psi) * math.pi / n_psi
    T_guess = 2 * depth / limits.max_z_velocity * 0 + 0.02
    opti.subject_to(Z[:, 0] == 0)
    opti.subject_to(Z[0, N] == depth)
    opti.subject_to(opti.bounded(-limits.max_z_velocity, Z[1, :], limits.max_z_velocity))
    opti.subject_to(opti.bounded(-limits.max_z_acceleration, Z[2, :],
                                 limits.max_z_acceleration))
    j_max = limits.max_z_jerk or limits.max_z_acceleration / 1e-3
    opti.subject_to(opti.bounded(-j_max, jk, j_max))
    opti.subject_to(h >= 1e-6)
    for k in range(N):
        z0, v0, a0 = Z[0, k], Z[1, k], Z[2, k]
        hk = h[k]
        opti.subject_to(Z[0, k + 1] == z0 + v0 * hk + a0 * hk**2 / 2 + jk[k] * hk**3 / 6)
        opti.subject_to(Z[1, k + 1] == v0 + a0 * hk + jk[k] * hk**2 / 2)
        opti.subject_to(Z[2, k + 1] == a0 + jk[k] * hk)
        if k + 1 < N:
            opti.subject_to(h[k + 1] == hk)
    for psi in psis:
        u = np.array([math.cos(psi), math.sin(psi)])
        X = opti.variable(6, N + 1)
        opti.subject_to(X[:, 0] == 0)
        for k in range(N):
            Xc = opti.variable(6, 3)
            Fn = opti.variable(3)
            opti.subject_to(opti.bounded(0, Fn, n_max))
            pts = [X[:, k]] + [Xc[:, m] for m in range(3)]
            for m in range(3):
                tm = tau[m] * h[k]
                zz = Z[0, k] + Z[1, k] * tm + Z[2, k] * tm**2 / 2 + jk[k] * tm**3 / 6
                d = J @ pts[m + 1][0:3]
                r_l = ca.dot(d, u)
                r_t = -d[0] * u[1] + d[1] * u[0]
                zc = (r_l - (ca.sqrt(R**2 + r_t**2) - R)) * math.tan(alpha)
                x = kc * math.cos(alpha) * (zz - zc)
                opti.subject_to(Fn[m] == 0.5 * (x + ca.sqrt(x**2 + (0.01 * n_max) ** 2)))
                dX = sum(C[r, m + 1] * pts[r] for r in range(4))
                tau_c = J.T @ (Fn[m] * f_lat * u)
                opti.subject_to(dX[0:3] == h[k] * pts[m + 1][3:6])
                opti.subject_to(M @ dX[3:6] == h[k] * (tau_c - D @ pts[m + 1][3:6]
                                                       - K @ pts[m + 1][0:3]))
            opti.subject_to(X[:, k + 1] == Xc[:, 2])
            opti.set_initial(Fn, 0.5 * n_max)
    opti.set_initial(h, T_guess / N)
    s = np.linspace(0, 1, N + 1)
    opti.set_initial(Z[0, :], depth * s**3 * (10 - 15 * s + 6 * s**2))
    opti.minimize(ca.sum1(h))
    opti.solver("ipopt", {"print_time": False}, {"print_level": 0, "max_iter": max_iter})
    try:
        sol = opti.solve()
        T = float(np.sum(sol.value(h)))
        status = "Solve_Succeeded"
    except RuntimeError:
        T = float(np.sum(opti.debug.value(h)))
        status = str(opti.stats().get("return_status", "failed"))
    return time.perf_counter() - t0, T, status, int(opti.stats().get("iter_count", -1))


def section_naive(n: int) -> None:
    print("\n## 2. Side by side: this solver vs the same NLP rebuilt per request (Opti, IPOPT "
          "defaults, SI units)\n")
    planner = Planner()
    planner.plan(ibm7545(), Chamfer(), Limits())  # build + seed, not timed
    rng = np.random.default_rng(2)
    print("| request | this: plan (build amortised) | T | naive: build + solve | T | naive "
          "status (iterations) | ratio |\n|---|---|---|---|---|---|---|")
    ratios = []
    for i in range(n):
        robot = varied(rng, ibm7545(), 0.15)
        t0 = time.perf_counter()
        p = planner.plan(robot, Chamfer(), Limits())
        ours = time.perf_counter() - t0
        naive, T, status, iters = naive_solve(robot, Chamfer(), Limits())
        ratios.append(naive / ours)
        print(f"| {i} | {ours:.2f} s | {p.duration * 1e3:.3f} ms | {naive:.1f} s | "
              f"{T * 1e3:.3f} ms | {status} ({iters}) | {naive / ours:.0f}x |")
    print(f"\nmedian ratio naive/ours: {np.median(ratios):.0f}x (the naive T is unverified: no "
          "exchange, so it ignores ψ between its grid points)")


def section_scaling() -> None:
    print("\n## 3. Scaling (default robot, cold planner per cell)\n")
    print("| ψ count | intervals | build | solve (all attempts) | attempts | T | verified "
          "peak | status |\n|---|---|---|---|---|---|---|---|")
    for n_psi in (4, 8, 16):
        for N in (20, 40, 80):
            t0 = time.perf_counter()
            get_nlp(Shape(n_psi, N))
            build = time.perf_counter() - t0
            p = Planner().plan(ibm7545(), Chamfer(), Limits(), psi_count=n_psi, intervals=N)
            print(f"| {n_psi} | {N} | {build:.1f} s | {p.solver.solve_time:.2f} s | "
                  f"{p.solver.attempts} | {p.duration * 1e3:.3f} ms | "
                  f"{p.verification.peak:.2f} N | {p.status} |")


def section_convergence() -> None:
    print("\n## 4. Mesh convergence (8 ψ)\n")
    res = {}
    for N in (40, 80, 160):
        p = Planner().plan(ibm7545(), Chamfer(), Limits(), intervals=N)
        res[N] = p.duration
        print(f"- {N} intervals: T = {p.duration * 1e3:.4f} ms ({p.status}, verified peak "
              f"{p.verification.peak:.2f} N)")
    print(f"\nT(40) / T(160) − 1 = {(res[40] / res[160] - 1) * 100:+.2f} % (target within 2 %)")


def random_case(rng: np.random.Generator, feasible: bool = False
                ) -> tuple[RobotParams, Chamfer, Limits]:
    base = ibm7545()
    robot = base.replace(
        joint_stiffness=tuple(np.array(base.joint_stiffness) * rng.uniform(0.5, 2.0, 3)),
        link_masses=tuple(np.array(base.link_masses) * rng.uniform(0.5, 2.0, 3)),
        link_inertias=tuple(np.array(base.link_inertias) * rng.uniform(0.5, 2.0, 3)),
        joint_angles=(0.0, math.radians(rng.uniform(30.0, 150.0)), base.joint_angles[2]),
    )
    chamfer = Chamfer(misalignment=rng.uniform(0.02e-3, 0.2e-3),
                      contact_stiffness=10 ** rng.uniform(6.0, 8.0))
    limits = Limits(max_contact_force=rng.uniform(10.0, 100.0))
    if feasible:  # e drawn below what the arm can absorb at the bound
        cap = float(static_travel(robot, chamfer, limits,
                                  np.linspace(0.0, 2 * math.pi, 360, endpoint=False)).min())
        e_max = min(0.2e-3, 0.9 * cap)
        e_min = min(0.02e-3, 0.5 * e_max)
        chamfer = chamfer.replace(misalignment=rng.uniform(e_min, e_max))
    return robot, chamfer, limits


def section_robustness(n: int, feasible: bool = False) -> None:
    print(f"\n## 5{'b' if feasible else 'a'}. Robustness: {n} varied robots and parts"
          f"{' (misalignment below each arm static capacity)' if feasible else ''}\n")
    print("stiffness, masses, inertias x0.5-2; θ2 30-150°; e 0.02-0.2 mm; N_max 10-100 N; "
          "k_c 1e6-1e8 N/m\n")
    rng = np.random.default_rng(4 if feasible else 3)
    planner = Planner()
    outcomes: dict[str, int] = {}
    times = []
    failures = []
    for i in range(n):
        robot, chamfer, limits = random_case(rng, feasible)
        t0 = time.perf_counter()
        try:
            p = planner.plan(robot, chamfer, limits)
            key = p.status
            if p.status != "optimal":
                failures.append((i, p.status, p.message))
        except InfeasibleProblem as exc:
            key = f"diagnosed: {exc.code}"
        times.append(time.perf_counter() - t0)
        outcomes[key] = outcomes.get(key, 0) + 1
    print("| outcome | count |\n|---|---|")
    for k, v in sorted(outcomes.items()):
        print(f"| {k} | {v} |")
    good = sum(v for k, v in outcomes.items() if k == "optimal" or k.startswith("diagnosed"))
    print(f"\nverified plan or diagnosis: {good}/{n} = {100 * good / n:.0f} % "
          f"(plan time p50 {pct(times, 50):.1f} s, p95 {pct(times, 95):.1f} s)")
    for i, status, msg in failures:
        print(f"- case {i}: {status}: {msg}")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="fewer repetitions")
    ap.add_argument("--sections", default="12345")
    args = ap.parse_args()
    if "1" in args.sections:
        section_solves(8 if args.quick else 24)
    if "2" in args.sections:
        section_naive(1 if args.quick else 3)
    if "3" in args.sections:
        section_scaling()
    if "4" in args.sections:
        section_convergence()
    if "5" in args.sections:
        section_robustness(10 if args.quick else 60)
        section_robustness(10 if args.quick else 50, feasible=True)


if __name__ == "__main__":
    main()
