"""Physical limits of an insertion: static feasibility and a lower bound on its duration.

Lower bound (rigorous for the arm linearised about θ0)
------------------------------------------------------
The lateral force along u = (cos ψ, sin ψ) is F(t) = N(t)(sin α − μ cos α) with
0 <= N <= N_max (a chamfer can push, never pull). For a linear arm at rest, the lateral
deflection along u is d_l(t) = ∫ h(t − s) F(s) ds with h the impulse response along u, so

    d_l(t) <= F_max ∫_0^t max(0, h(σ)) dσ.

The chamfer stage ends when z = e tan α; the contact may then still be compressed by at most
δ_max = N_max / (k_c cos α), so the peg must have moved at least e_eff = e − N_max/(k_c sin α)
sideways. T is at least the first t at which the right-hand side reaches e_eff, in every
direction, and at least the z axis's own rest-to-Δz_end time. For one degree of freedom this is
MODEL.md §3's t = acos(1 − e k / F) / √(k/m).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from solver.constants import BOUND_TIME_STEPS, MAX_STAGE_DURATION, STATIC_CHECK_PSI_COUNT
from solver.errors import InsertionTooSlow, MisalignmentTooLarge
from solver.geometry import tangential_rise
from solver.model import Linearization, linearize
from solver.params import Chamfer, Limits, RobotParams


def hand_space(lin: Linearization) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """M_H, D_H, K_H: the linearised arm in hand coordinates y = J_H(θ0) Δθ, each (3, 3)."""
    Jinv = np.linalg.inv(lin.J_H)
    return (Jinv.T @ lin.M @ Jinv, Jinv.T @ lin.D @ Jinv, Jinv.T @ lin.K @ Jinv)


def effective_misalignment(chamfer: Chamfer, limits: Limits) -> float:
    """e_eff = e − c − N_max / (k_c sin α), m: lateral travel the peg needs at the least."""
    return chamfer.misalignment - chamfer.clearance - limits.max_contact_force / (
        chamfer.contact_stiffness * math.sin(chamfer.chamfer_angle))


def kinematic_time(depth: float, limits: Limits) -> float:
    """Shortest rest-to-depth time of the z axis alone (speed, acceleration, jerk), s."""
    v, a, j = limits.max_z_velocity, limits.max_z_acceleration, limits.max_z_jerk
    lo, hi = 0.0, 1.0
    for _ in range(200):  # the limits are validated >= their floors: this ends in a few steps
        if _reach(hi, v, a, j) >= depth:
            break
        hi *= 2.0
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if _reach(mid, v, a, j) < depth else (lo, mid)
    return hi


def _reach(t: float, v: float, a: float, j: float | None) -> float:
    """Furthest the z axis gets from rest in time t (no stop required at the end)."""
    if j is None:
        t_a = min(t, v / a)
        return 0.5 * a * t_a**2 + v * (t - t_a)
    # jerk up to a (or less), hold, until the speed limit; integrate the optimal bang profile
    steps = 2000
    dt = t / steps
    z = vel = acc = 0.0
    for _ in range(steps):
        # accelerate as hard as the limits allow, ramping down in time to arrive at v exactly
        ramping_up = vel + acc**2 / (2 * j) < v
        acc = min(a, acc + j * dt) if ramping_up else max(0.0, acc - j * dt)
        vel = min(v, vel + acc * dt)
        z += vel * dt
    return z


def impulse_response(lin: Linearization, psi: np.ndarray, t: np.ndarray, *,
                     vector: bool = False) -> np.ndarray:
    """Lateral impulse response of the linearised arm to a unit impulse along u(ψ), m/(N·s).

    Returns h(t) = uᵀ d(t), shape (n_psi, n_t), or with ``vector`` the whole deflection d(t),
    shape (n_psi, 2, n_t).
    """
    M_H, D_H, K_H = hand_space(lin)
    n = 3
    Minv = np.linalg.inv(M_H)
    A = np.block([[np.zeros((n, n)), np.eye(n)], [-Minv @ K_H, -Minv @ D_H]])
    lam, V = np.linalg.eig(A)
    Vinv = np.linalg.inv(V)
    u = np.stack([np.cos(psi), np.sin(psi), np.zeros_like(psi)])  # (3, n_psi)
    b = np.vstack([np.zeros((n, psi.size)), Minv @ u])  # input matrix columns
    right = (Vinv @ b)  # (6, n_psi)
    modes = np.exp(np.outer(lam, t))  # (6, n_t)
    if vector:  # outputs Δx, Δy
        return np.real(np.einsum("im,mp,mt->pit", V[0:2, :], right, modes))
    c = np.vstack([u, np.zeros((n, psi.size))])  # output d_l = uᵀ y
    left = (c.T @ V)  # (n_psi, 6)
    return np.real(np.einsum("pm,mp,mt->pt", left, right, modes))


@dataclass(frozen=True)
class LowerBound:
    """Lower bound on the insertion time and its parts, s."""

    time: float
    kinematic: float
    dynamic: float
    dynamic_psi: float


def lower_bound(robot: RobotParams, chamfer: Chamfer, limits: Limits,
                psi: np.ndarray | None = None) -> LowerBound:
    """Lower bound on T for the directions ``psi`` (default: a fine grid over [0, π))."""
    lin = linearize(robot)
    kin = kinematic_time(chamfer.end_depth, limits)
    e_eff = effective_misalignment(chamfer, limits)
    if psi is None:
        psi = np.linspace(0.0, math.pi, STATIC_CHECK_PSI_COUNT // 2, endpoint=False)
    psi = np.atleast_1d(np.asarray(psi, dtype=float))
    if e_eff <= 0:
        return LowerBound(kin, kin, 0.0, float(psi[0]))
    f_max = limits.max_contact_force * chamfer.lateral_factor
    # horizon: generous multiple of the slowest natural period
    horizon = 4.0 / float(lin.natural_frequencies()[0])
    t = np.linspace(0.0, horizon, BOUND_TIME_STEPS)
    if chamfer.geometry == "edge":
        # The push n(t) is not along u; with |n| = 1 and G symmetric (reciprocity),
        # uᵀd(t) <= F_max ∫ |G(σ) u| dσ, and |o| <= c + compression needs uᵀd >= e_eff.
        gu = impulse_response(lin, psi, t, vector=True)
        h = np.sqrt(np.sum(gu**2, axis=1))
    else:
        h = np.maximum(impulse_response(lin, psi, t), 0.0)
    reach = f_max * np.cumsum(h, axis=1) * (t[1] - t[0])
    times = np.full(psi.size, np.inf)
    for j in range(psi.size):
        idx = np.flatnonzero(reach[j] >= e_eff)
        if idx.size:
            k = int(idx[0])
            frac = (e_eff - reach[j, k - 1]) / (reach[j, k] - reach[j, k - 1]) if k else 0.0
            times[j] = t[k - 1] + frac * (t[k] - t[k - 1]) if k else 0.0
    j_worst = int(np.argmax(times))
    dyn = float(times[j_worst])
    return LowerBound(max(kin, dyn), kin, dyn, float(psi[j_worst]))


def static_travel(robot: RobotParams, chamfer: Chamfer, limits: Limits, psi: np.ndarray
                  ) -> np.ndarray:
    """Largest static lateral travel toward the hole (m) at the force bound, per ψ (rad).

    ``"paper"``: Δr_l − (√(R² + Δr_t²) − R) of the deflection d = C u F_max under
    F_max = N_max (sin α − μ cos α) along u(ψ).

    ``"edge"``: the peg rests at the bore's edge, o = c·n, pressed along n with F <= F_max, so
    e·u = (F C + c I) n; the misalignments that can be absorbed fill the ellipse
    (F_max C + c I)·disk. Its radius along u, minus c, is the travel (comparable with e − c).
    """
    f_max = limits.max_contact_force * chamfer.lateral_factor
    u = np.stack([np.cos(psi), np.sin(psi)])
    compliance = linearize(robot).compliance
    if chamfer.geometry == "edge":
        ellipse = np.linalg.inv(f_max * compliance + chamfer.clearance * np.eye(2))
        radius = 1.0 / np.sqrt(np.sum((ellipse @ u) ** 2, axis=0))
        return np.asarray(radius - chamfer.clearance)
    d = compliance @ u * f_max
    r_l = np.sum(d * u, axis=0)
    r_t = -d[0] * u[1] + d[1] * u[0]
    return np.asarray(r_l - tangential_rise(r_t, chamfer.radius))


def check_motion_time(chamfer: Chamfer, limits: Limits, duration: float | None = None) -> None:
    """Raise InsertionTooSlow if the motion to the seated depth cannot end within
    MAX_STAGE_DURATION: at least insertion_depth / max_z_velocity, or ``duration`` (s) if given.
    """
    least = chamfer.insertion_depth / limits.max_z_velocity
    need = least if duration is None else duration
    if need > MAX_STAGE_DURATION:
        raise InsertionTooSlow(
            f"the motion to the seated depth {chamfer.insertion_depth:.4g} m takes "
            f"{'at least ' if duration is None else ''}{need:.3g} s at max_z_velocity "
            f"{limits.max_z_velocity:.4g} m/s, more than {MAX_STAGE_DURATION:g} s: check the "
            "units of part.insertion_depth and limits.max_z_velocity",
            field="max_z_velocity")


def check_static_feasibility(robot: RobotParams, chamfer: Chamfer, limits: Limits) -> None:
    """Raise unless, in every ψ, the bound force can hold the peg at the end of the chamfer.

    At the bound, the static travel (:func:`static_travel`) must reach e − c in every ψ, or
    the peg cannot be pushed across the chamfer there without exceeding N_max, however slowly
    it goes.

    Raises
    ------
    SelfLockingChamfer
        tan α <= μ.
    MisalignmentTooLarge
        With the worst ψ and the shortfall.
    """
    psi = np.linspace(0.0, 2 * math.pi, STATIC_CHECK_PSI_COUNT, endpoint=False)
    _ = chamfer.lateral_factor  # raises on a self-locking chamfer
    check_motion_time(chamfer, limits)
    if not chamfer.touches:
        return
    travel = static_travel(robot, chamfer, limits, psi)
    j = int(np.argmin(travel))
    need = chamfer.misalignment - chamfer.clearance
    if travel[j] < need:
        short = need - travel[j]
        raise MisalignmentTooLarge(
            f"misalignment too large: at ψ = {math.degrees(psi[j]):.1f}° the arm deflects only "
            f"{travel[j] * 1e6:.4g} µm under the force bound ({limits.max_contact_force:.4g} N), "
            f"{short * 1e6:.3g} µm short of the misalignment less the clearance, "
            f"{need * 1e6:.4g} µm",
            field="misalignment",
        )
