"""Independent verification of an insertion profile (MODEL.md §3).

A plan is simulated, not trusted: for many contact directions ψ over all of [0, 2π) (not the
planning grid), the full nonlinear arm (Eq. 8, M(θ), V(θ, θ̇), exact kinematics) is driven by
the non-smooth compliant contact

    δ = z(t) − Δz_compat(d, ψ),   N = cos α · max(0, k_c δ + c_c δ̇)  if δ > 0, else 0,

and the lateral force N (sin α − μ cos α) along ψ (Eq. 1), with an adaptive integrator (CasADi
cvodes, BDF, error-controlled; the kinks of the contact law are handled by step rejection).
The peak N over the chamfer stage, [0, T] with z(T) = Δz_end, is compared with the bound.

Nothing here is shared with the NLP except the model equations: no collocation, no smoothing,
no linearisation, no symmetry.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import casadi as ca
import numpy as np

from solver.constants import (
    ANGLE_SCALE,
    TIME_SCALE,
    VERIFY_ATOL,
    VERIFY_FORCE_TOLERANCE,
    VERIFY_MAX_STEPS,
    VERIFY_OUTPUT_POINTS,
    VERIFY_PSI_COUNT,
    VERIFY_RTOL,
)
from solver.errors import InvalidParameter, NotConverged
from solver.geometry import compat_depth
from solver.model import get_model, jit_options, linearize
from solver.params import ROBOT_PARAM_COUNT, Chamfer, Limits, RobotParams
from solver.profile import POLY_ORDER, Profile

_CHAMFER_PARAMS = 5  # α, μ, R, k_c, c_c
_NO_KNOT = 1e12  # start time (TIME_SCALE units) of padding pieces: never reached


def contact_force_expr(d: ca.SX, d_rate: ca.SX, z: ca.SX, z_rate: ca.SX, psi: ca.SX,
                       chamfer: ca.SX) -> tuple[ca.SX, ca.SX]:
    """Exact non-smooth normal contact force N (N) and lateral force F in {H0} (N).

    Parameters
    ----------
    d, d_rate : SX (2,)
        Hand deflection (m) and rate (m/s) in {H0}.
    z, z_rate : SX
        Insertion depth (m) and rate (m/s).
    psi : SX
        Contact direction (rad).
    chamfer : SX (5,)
        (α, μ, R, k_c, c_c).
    """
    alpha, mu, radius, k_c, c_c = (chamfer[i] for i in range(_CHAMFER_PARAMS))
    dsym = ca.SX.sym("d", 2)
    zc_of_d = compat_depth(dsym[0], dsym[1], psi, alpha, radius)
    zc = ca.substitute(zc_of_d, dsym, d)
    zc_rate = ca.substitute(ca.jtimes(zc_of_d, dsym, d_rate), dsym, d)
    delta = z - zc
    raw = ca.cos(alpha) * (k_c * delta + c_c * (z_rate - zc_rate))
    normal = ca.if_else(delta > 0, ca.fmax(raw, 0), 0)
    lateral = normal * (ca.sin(alpha) - mu * ca.cos(alpha))
    return normal, lateral * ca.vertcat(ca.cos(psi), ca.sin(psi))


def _pieces(n_pieces: int) -> int:
    """Bucket a piece count to a power of two (>= 8) so few integrators are ever built."""
    return max(8, 1 << (n_pieces - 1).bit_length())


@functools.cache
def _verifier(n_pieces: int, n_psi: int) -> ca.Function:
    """Integrator over the chamfer stage for a profile of ``n_pieces`` pieces, mapped over ψ.

    The active piece is selected inside the right-hand side, so one cvodes call covers the
    whole stage; the polynomial pieces join with continuous z and ż, which error control
    handles without restarts.
    """
    model = get_model()
    x = ca.SX.sym("x", 6)
    s = ca.SX.sym("s")  # normalised time over the horizon
    p = ca.SX.sym("p", ROBOT_PARAM_COUNT)
    ch = ca.SX.sym("chamfer", _CHAMFER_PARAMS)
    psi = ca.SX.sym("psi")
    horizon = ca.SX.sym("horizon")  # TIME_SCALE units
    knots = ca.SX.sym("knots", n_pieces)  # piece start times, TIME_SCALE units
    coef = ca.SX.sym("coef", POLY_ORDER, n_pieces)  # per piece, local time in TIME_SCALE units

    t = s * horizon
    z = ca.SX(0)
    z_rate = ca.SX(0)
    for k in range(n_pieces):  # one-hot selection of the active piece
        nxt = knots[k + 1] if k + 1 < n_pieces else _NO_KNOT
        w = ca.if_else(ca.logic_and(t >= knots[k], t < nxt), 1, 0)
        tau = t - knots[k]
        z += w * sum(coef[i, k] * tau**i for i in range(POLY_ORDER))
        z_rate += w * sum(i * coef[i, k] * tau ** (i - 1) for i in range(1, POLY_ORDER))
    z_rate = z_rate / TIME_SCALE  # m per TIME_SCALE -> m/s

    dq, dqd = x[0:3] * ANGLE_SCALE, x[3:6] * (ANGLE_SCALE / TIME_SCALE)
    d = model.deflection(dq, p)
    d_rate = model.deflection_rate(dq, dqd, p)
    _, lateral = contact_force_expr(d, d_rate, z, z_rate, psi, ch)
    ode = horizon * model.ode_scaled(x, lateral, p)
    par = ca.vertcat(p, ch, psi, horizon, knots, ca.vec(coef))
    grid = np.linspace(0.0, 1.0, VERIFY_OUTPUT_POINTS)[1:]
    integ = ca.integrator(
        f"verify_{n_pieces}", "cvodes", {"x": x, "t": s, "p": par, "ode": ode}, 0.0, grid,
        {"reltol": VERIFY_RTOL, "abstol": VERIFY_ATOL, "max_num_steps": VERIFY_MAX_STEPS,
         "show_eval_warnings": False, **jit_options()},
    )
    return integ.map(n_psi)


@functools.cache
def _force_evaluator(n_points: int) -> ca.Function:
    """N at ``n_points`` states, from z(t), ż(t) evaluated outside (no piece selection)."""
    model = get_model()
    x = ca.SX.sym("x", 6)
    p = ca.SX.sym("p", ROBOT_PARAM_COUNT)
    ch = ca.SX.sym("chamfer", _CHAMFER_PARAMS)
    psi, z, z_rate = ca.SX.sym("psi"), ca.SX.sym("z"), ca.SX.sym("z_rate")
    dq, dqd = x[0:3] * ANGLE_SCALE, x[3:6] * (ANGLE_SCALE / TIME_SCALE)
    normal, _ = contact_force_expr(model.deflection(dq, p), model.deflection_rate(dq, dqd, p),
                                   z, z_rate, psi, ch)
    f = ca.Function("verify_force", [x, p, ch, psi, z, z_rate], [normal])
    return f.map(n_points)


@dataclass(frozen=True)
class Verification:
    """Outcome of simulating a profile on a fine ψ grid with the non-smooth contact law.

    Attributes
    ----------
    psi : (n,) rad
        Directions simulated, uniform over [0, 2π).
    peak_contact_force : (n,) N
        Largest normal contact force for each ψ over the chamfer stage.
    peak_time : (n,) s
        When it occurred.
    peak : N
        Largest over all ψ.
    worst_psi : rad
        Where it occurred.
    force_bound : N
        N_max.
    tolerance : 1
        Relative tolerance of the pass test (peak <= N_max·(1 + tolerance)).
    horizon : s
        End of the simulated chamfer stage: first time z reaches Δz_end (or the profile's end).
    reached_end : bool
        Whether the profile reaches Δz_end at all.
    passed : bool
        reached_end and peak within the bound.
    """

    psi: np.ndarray
    peak_contact_force: np.ndarray
    peak_time: np.ndarray
    peak: float
    worst_psi: float
    force_bound: float
    tolerance: float
    horizon: float
    reached_end: bool
    passed: bool

    @property
    def psi_count(self) -> int:
        """Number of directions simulated."""
        return int(self.psi.size)


def verify(robot: RobotParams, chamfer: Chamfer, limits: Limits, profile: Profile, *,
           psi_count: int = VERIFY_PSI_COUNT,
           tolerance: float = VERIFY_FORCE_TOLERANCE) -> Verification:
    """Simulate ``profile`` on ``psi_count`` directions over [0, 2π) and check the force bound.

    Raises
    ------
    InvalidParameter
        psi_count < 1, or an invalid robot configuration.
    SelfLockingChamfer
        tan α <= μ.
    NotConverged
        The integrator failed (reported, never hidden).
    """
    if psi_count < 1:
        raise InvalidParameter("verify_psi_count must be >= 1", field="verify_psi_count")
    linearize(robot)
    _ = chamfer.lateral_factor  # raises on a self-locking chamfer
    t_end = profile.crossing_time(chamfer.end_depth)
    reached = t_end is not None
    horizon = float(t_end if t_end is not None else profile.duration)
    if horizon <= 0:
        raise InvalidParameter("profile must take time to reach the chamfer's end depth",
                               field="z")
    n_real = int(np.searchsorted(profile.t, horizon, side="left"))
    n_real = max(1, min(n_real, profile.t.size - 1))
    n_pieces = _pieces(n_real)
    knots = np.full(n_pieces, _NO_KNOT)
    knots[:n_real] = profile.t[:n_real] / TIME_SCALE
    coef = np.zeros((POLY_ORDER, n_pieces))
    coef[:, :n_real] = (profile.coefficients()[:n_real] * TIME_SCALE ** np.arange(POLY_ORDER)).T

    psis = np.linspace(0.0, 2 * math.pi, psi_count, endpoint=False)
    ch = [chamfer.chamfer_angle, chamfer.friction, chamfer.radius,
          chamfer.contact_stiffness, chamfer.contact_damping]
    par = np.vstack([
        np.repeat(robot.vector()[:, None], psi_count, axis=1),
        np.repeat(np.array(ch)[:, None], psi_count, axis=1),
        psis[None, :],
        np.full((1, psi_count), horizon / TIME_SCALE),
        np.repeat(knots[:, None], psi_count, axis=1),
        np.repeat(coef.reshape(-1, order="F")[:, None], psi_count, axis=1),
    ])
    integ = _verifier(n_pieces, psi_count)
    try:
        xf = np.array(integ(x0=np.zeros((6, psi_count)), p=par)["xf"])
    except RuntimeError as exc:
        raise NotConverged(f"verification integrator failed: {exc}",
                           status="integrator_failed") from exc
    n_out = VERIFY_OUTPUT_POINTS - 1
    s_grid = np.linspace(0.0, 1.0, VERIFY_OUTPUT_POINTS)[1:]
    z, z_rate, _ = profile.evaluate(s_grid * horizon)
    normal = np.array(_force_evaluator(psi_count * n_out)(
        xf, robot.vector(), ch, np.repeat(psis, n_out), np.tile(z, psi_count),
        np.tile(z_rate, psi_count))).reshape(psi_count, n_out)
    k_peak = np.argmax(normal, axis=1)
    peaks = normal[np.arange(psi_count), k_peak]
    worst = int(np.argmax(peaks))
    peak = float(peaks[worst])
    bound = limits.max_contact_force
    return Verification(
        psi=psis, peak_contact_force=peaks, peak_time=s_grid[k_peak] * horizon,
        peak=peak, worst_psi=float(psis[worst]), force_bound=bound, tolerance=tolerance,
        horizon=horizon, reached_end=reached,
        passed=bool(reached and peak <= bound * (1 + tolerance)),
    )
