"""The bore windows against a long simulation and a halved tolerance (issue: damped arms).

Run: ``.venv/bin/python benchmarks/check_bore.py [--seconds S] [--figure PNG]``. For the
default arm and the damped default (``ibm7545-damped``), its plan and its best constant
speed. For each it prints the verifier's bore bound (on the damped arm, its windows
until the certificate comes down, solver.verify) beside:

* the sup of the wall force over S seconds (default 2) after the bore's entry, simulated by
  the same integrator without the windows' stopping rules (every window run, 0.04 s each);
* the windows' bound again with the integrator's tolerances halved (the figure must move by
  less than 0.1 %).

The sup of the long run must stay below the bound on every direction, or the bound is wrong.
Directions: the verifier's 72-direction grid, and its refined worst ones. One table; with
``--figure`` also the wall force over the S seconds at each plan's worst direction
(docs/figures/bore_wall_force.png).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import solver.verify as verifier
from solver.baselines import best_constant_speed, constant_speed_profile
from solver.params import Chamfer, Limits, ibm7545, ibm7545_damped
from solver.plan import Planner
from solver.profile import Profile


def _long_sup(robot: object, part: Chamfer, limits: Limits, profile: Profile,
              psi: np.ndarray, seconds: float, entry: float
              ) -> tuple[np.ndarray, verifier.History]:
    """Sup of the wall force per ψ over ``seconds`` after the bore's entry at ``entry`` (s)
    (N), and the simulated history."""
    settle = verifier._window_bounds(robot, part, limits, 0.0)[2]  # type: ignore[arg-type]
    names = ("VERIFY_BORE_MAX_WINDOWS", "VERIFY_BORE_CLOSE", "VERIFY_BORE_SHARE",
             "VERIFY_BORE_MIN_DECAY", "damped")
    saved = [getattr(verifier, name) for name in names]
    # every window run, on either arm: no stopping rule
    for name, value in zip(names, (math.ceil(seconds / settle), -1.0, 0.0, -math.inf,
                                   lambda *_: True), strict=True):
        setattr(verifier, name, value)
    try:
        history = verifier.force_histories(robot, part, limits, profile, psi)  # type: ignore
    finally:
        for name, value in zip(names, saved, strict=True):
            setattr(verifier, name, value)
    after = history.t >= entry
    return np.asarray(history.normal[:, after].max(axis=1)), history


def _halved(robot: object, part: Chamfer, limits: Limits, profile: Profile) -> float:
    """The verifier's bore bound with its integrators' tolerances halved (N)."""
    saved = verifier.VERIFY_RTOL, verifier.VERIFY_ATOL
    verifier.VERIFY_RTOL, verifier.VERIFY_ATOL = saved[0] / 2, saved[1] / 2
    verifier._integrator.cache_clear()
    try:
        return verifier.verify(robot, part, limits, profile).bore_bound  # type: ignore
    finally:
        verifier.VERIFY_RTOL, verifier.VERIFY_ATOL = saved
        verifier._integrator.cache_clear()


def _figure(curves: list[tuple[str, verifier.History, int, float, float, float]],
            limit: float, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(curves), 1, figsize=(9, 3.2 * len(curves)), sharex=True)
    for ax, (name, hist, k, entry, bound, psi) in zip(np.atleast_1d(axes), curves, strict=True):
        after = hist.t >= entry
        ax.plot((hist.t[after] - entry), hist.normal[k, after], lw=0.4, color="tab:blue",
                label=f"wall force at ψ = {math.degrees(psi):.1f}°")
        ax.axhline(limit, color="tab:red", lw=1, label=f"limit {limit:.2f} N")
        ax.axhline(bound, color="tab:green", lw=1, ls="--",
                   label=f"verified bore bound {bound:.2f} N")
        ax.set_title(name)
        ax.set_ylabel("N")
        ax.set_ylim(0, limit * 1.08)
        ax.grid(alpha=0.3)
        ax.legend(loc="lower right", fontsize=8)
    np.atleast_1d(axes)[-1].set_xlabel("time after the bore's entry, s")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=2.0)
    ap.add_argument("--figure", type=Path, help="write the wall-force figure here")
    args = ap.parse_args()
    part, limits = Chamfer(), Limits()
    verifier.prepare()
    cases = []
    for arm_name, robot in (("default", ibm7545()), ("damped default", ibm7545_damped())):
        plan = Planner().plan(robot, part, limits)
        cases.append((f"{arm_name}: plan, T {plan.duration * 1e3:.3f} ms", robot, plan.profile))
        # both arms' speeds: the undamped one's bound is the certificate at its tightest
        speed = best_constant_speed(robot, part, limits)
        cases.append((f"{arm_name}: best constant speed {speed.velocity * 1e3:.4f} mm/s",
                      robot, constant_speed_profile(speed.velocity, part, limits)))
    rows, curves = [], []
    for name, robot, profile in cases:
        t0 = time.perf_counter()
        ver = verifier.verify(robot, part, limits, profile)
        took = time.perf_counter() - t0
        psi = np.unique(np.concatenate([ver.psi, ver.refined_psi, [ver.bore_worst_psi]]))
        sup, hist = _long_sup(robot, part, limits, profile, psi, args.seconds, ver.bore_entry)
        halved = _halved(robot, part, limits, profile)
        k = int(np.argmax(sup))
        span = float(hist.t[-1] - ver.bore_entry)
        rows.append((name, ver, took, float(sup[k]), psi[k], span, halved,
                     int(np.sum(sup > ver.bore_bound))))
        if "plan" in name:
            curves.append((name, hist, k, ver.bore_entry, ver.bore_bound, psi[k]))
    print("\n| profile | verdict | bore bound N | verify s | long sup N (span s, at ψ) "
          "| bound / sup | bound, tolerances halved | change | directions above the bound |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name, ver, took, sup_k, at, span, halved, above in rows:
        print(f"| {name} | {'pass' if ver.passed else 'fail'} | {ver.bore_bound:.3f} | "
              f"{took:.1f} | {sup_k:.3f} ({span:.2f}, {math.degrees(at):.1f}°) | "
              f"{ver.bore_bound / sup_k:.4f} | {halved:.3f} | "
              f"{abs(halved / ver.bore_bound - 1) * 100:.3f} % | {above} |")
    if args.figure is not None:
        _figure(curves, limits.max_contact_force, args.figure)
        print(f"\nwrote {args.figure}")


if __name__ == "__main__":
    main()
