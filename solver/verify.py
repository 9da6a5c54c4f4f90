"""Independent verification of an insertion profile over the whole motion (MODEL.md §2a, §3).

A plan is simulated, not trusted. For directions ψ over all of [0, 2π) (a uniform grid, then
every local maximum within 1 − VERIFY_REFINE_SHARE of the largest refined to
VERIFY_REFINE_RESOLUTION), the full nonlinear arm (Eq. 8, M(θ),
V(θ, θ̇), exact kinematics) is driven by the non-smooth compliant contact of the chosen law:

    p = min(p_cone, p_wall)                      (the chamfer-and-bore wedge, solver.geometry)
    N = max(0, k_c p + c_c ṗ)  if p > 0, else 0  (normal force; the bound applies to it)
    F = N (sin α − μ cos α) n  on the cone,  N n  on the wall (its friction acts along z)

with an adaptive integrator (CasADi cvodes, error-controlled; kinks are handled by step
rejection): Adams where the arm in contact is not stiff (at a tighter tolerance, for
comparable accuracy), BDF where it is, or where Adams fails. The profile is the cell's: the
quintic (cubic, linear) Hermite through its samples, held at its last sample afterwards (the
axis stops).

The motion is simulated in two windows:

1. from first contact until z is past the corner for good (Chamfer.corner_depth): chamfer face,
   corner and any wall contact on the way, with the profile's z(t);
2. the bore, where (while the bound holds) only the wall touches and z no longer matters: the
   lateral motion is autonomous and its energy never grows, so the energy certificate of
   :mod:`solver.certificate` at the bore's entry bounds the wall force for all later time.
   Where that bound fails (on a damped arm: where it exceeds VERIFY_BORE_SHARE of the limit)
   the bore is simulated in windows of half a slowest lateral period: after each, its simulated
   sup so far and the certificate at its end bound the bore for all later time, and the least
   of those bounds is kept. On a damped arm the windows go on while the certificate keeps
   coming down towards the simulated force (VERIFY_BORE_CLOSE, VERIFY_BORE_MIN_DECAY, at most
   VERIFY_BORE_MAX_WINDOWS); an undamped arm's energy does not fall, and it stops after one.
   (Measured on the default and robustness cases 0-5, all undamped: the simulated rebounds
   stayed below the entry certificate, which equals the window end's to 1e-5. Damped default:
   benchmarks/check_bore.py.) The contact histories always include the windows.

Up to the bore's entry the force is sampled at most 62.5 µs apart (VERIFY_MAX_PIECE,
VERIFY_CHUNK_POINTS; the bore window has VERIFY_BORE_POINTS over its length), and the peak is
estimated between the samples (:func:`_continuous_peak`): the corner where the contact passes
from the cone to the wall, and the jump where damped contact starts, are located and valued
from the force's rates, smooth maxima by a cubic Hermite.

So the peak per direction is the simulated peak up to the bore's entry, and the bore bound
covers the bore; the verdict compares both with the limit, and the refinement locates the
maxima over ψ of both.

A profile passes only if it reaches the seated depth and goes no deeper than
VERIFY_SEATED_OVERSHOOT past it (the bore has no bottom here), every number is finite, the
simulated peak is within the bound (times 1 + tolerance, default 0) and so is the
certificate's bound.

Nothing here is shared with the NLP except the model equations: no collocation, no smoothing,
no linearisation, no symmetry.
"""

from __future__ import annotations

import functools
import itertools
import math
import os
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace
from typing import TypeVar

import casadi as ca
import numpy as np

from solver import budget
from solver.certificate import force_after
from solver.constants import (
    ANGLE_SCALE,
    MIN_SAMPLE_SPACING,
    TIME_SCALE,
    VERIFY_ATOL,
    VERIFY_BATCH,
    VERIFY_BORE_CLOSE,
    VERIFY_BORE_MAX_WINDOWS,
    VERIFY_BORE_MIN_DECAY,
    VERIFY_BORE_POINTS,
    VERIFY_BORE_SHARE,
    VERIFY_CALL_MAX,
    VERIFY_CHUNK_PIECES,
    VERIFY_CHUNK_POINTS,
    VERIFY_COST_BUDGET,
    VERIFY_COST_OVERHEAD,
    VERIFY_COST_PER_DIRECTION_SECOND,
    VERIFY_DAMPED_SAMPLED_SHARE,
    VERIFY_MAX_PIECE,
    VERIFY_MAX_PIECES,
    VERIFY_MAX_STEPS,
    VERIFY_NONSTIFF_OPTIONS,
    VERIFY_NONSTIFF_RATE,
    VERIFY_NONSTIFF_TOL_FACTOR,
    VERIFY_PEAK_CANDIDATE_SHARE,
    VERIFY_PSI_COUNT,
    VERIFY_PSI_MAX_FACTOR,
    VERIFY_PSI_RATE,
    VERIFY_REFINE_EXTRA_TRACKS,
    VERIFY_REFINE_FIRST_SPACING,
    VERIFY_REFINE_FLOOR,
    VERIFY_REFINE_POINTS,
    VERIFY_REFINE_RESOLUTION,
    VERIFY_REFINE_SHARE,
    VERIFY_REFINE_VALUE_RTOL,
    VERIFY_REFINE_VERTEX_STEP,
    VERIFY_RTOL,
    VERIFY_SEATED_OVERSHOOT,
    VERIFY_SETTLE_PERIODS,
    VERIFY_THREADS,
)
from solver.errors import InvalidParameter, NotConverged, TooExpensive
from solver.geometry import offset, penetration
from solver.model import (
    Linearization,
    cached_jit_copies,
    eliminated,
    get_model,
    integrated,
    linearize,
)
from solver.params import ROBOT_PARAM_COUNT, Chamfer, Limits, RobotParams
from solver.profile import POLY_ORDER, Profile
from solver.vectorize import Vectorized

_CHAMFER_PARAMS = 8  # α, μ, R, k_c, c_c, e, c, edge (1) or paper (0)
_DENSE_PER_PIECE = 32  # samples per profile piece to find where z stays past the corner
_NO_KNOT = 1e12  # start time (TIME_SCALE units) of padding pieces: never reached
_ROUNDING_PIECE = 1e-9  # of the piece before it: a last piece this short is the entry's rounding
# of a sample interval: no curvature from an outer neighbour this close (the curvature's term
# grows a force sample's own error by (interval / spacing)²: 1e4 at this ratio)
_NEAR_NEIGHBOUR = 1e-2
MAX_FORCE_TOLERANCE = 0.05  # largest accepted options.force_tolerance
_T = TypeVar("_T")


def chamfer_vector(chamfer: Chamfer) -> np.ndarray:
    """The contact parameters of the verifier's integrators, shape (8,)."""
    return np.array([chamfer.chamfer_angle, chamfer.friction, chamfer.radius,
                     chamfer.contact_stiffness, chamfer.contact_damping, chamfer.misalignment,
                     chamfer.clearance, 1.0 if chamfer.geometry == "edge" else 0.0])


def _contact_terms(d: ca.SX, d_rate: ca.SX, z: ca.SX, z_rate: ca.SX, psi: ca.SX,
                   chamfer: ca.SX, *, wall_only: bool = False
                   ) -> tuple[ca.SX, ca.SX, ca.SX, ca.SX]:
    """:func:`contact_force_expr`'s terms and its events (2,): p_cone − p_wall (m), where the
    face that carries the contact changes (a corner of N(t): the wedge is the smaller of the
    two penetrations), and the penetration p (m), where contact starts or ends (with contact
    damping N jumps there). Arguments as for :func:`contact_force_expr`.
    """
    alpha, mu, radius, k_c, c_c, e, c, edge = (chamfer[i] for i in range(_CHAMFER_PARAMS))
    dsym = ca.SX.sym("d", 2)
    laws = []
    for name in ("edge", "paper"):
        rho_of_d, nx, ny = offset(dsym[0], dsym[1], psi, e, radius, name)
        rate = ca.jtimes(rho_of_d, dsym, d_rate)
        if name == "edge":  # |o| has no derivative at o = 0; there the force is zero anyway
            rate = ca.if_else(rho_of_d > 0, rate, 0)
        laws.append([ca.substitute(v, dsym, d) for v in (rho_of_d, rate, nx, ny)])
    rho, rho_rate, nx, ny = (ca.if_else(edge > 0.5, a, b) for a, b in zip(*laws, strict=True))
    p_cone, p_wall = penetration(rho, z, alpha, e, c)
    if wall_only:
        on_cone = ca.SX(0)
        p, p_rate = p_wall, rho_rate
    else:
        on_cone = p_cone < p_wall
        cone_rate = (rho_rate + z_rate * ca.cos(alpha) / ca.sin(alpha)) * ca.sin(alpha)
        p = ca.if_else(on_cone, p_cone, p_wall)
        p_rate = ca.if_else(on_cone, cone_rate, rho_rate)
    normal = ca.if_else(p > 0, ca.fmax(k_c * p + c_c * p_rate, 0), 0)
    factor = ca.if_else(on_cone, ca.sin(alpha) - mu * ca.cos(alpha), 1)
    return normal, normal * factor * ca.vertcat(nx, ny), p_wall, ca.vertcat(p_cone - p_wall, p)


def contact_force_expr(d: ca.SX, d_rate: ca.SX, z: ca.SX, z_rate: ca.SX, psi: ca.SX,
                       chamfer: ca.SX, *, wall_only: bool = False
                       ) -> tuple[ca.SX, ca.SX, ca.SX]:
    """Exact non-smooth normal force N (N), lateral force F in {H0} (N), wall penetration (m).

    Parameters
    ----------
    d, d_rate : SX (2,)
        Hand deflection (m) and rate (m/s) in {H0}.
    z, z_rate : SX
        Insertion depth (m) and rate (m/s); unused with ``wall_only``.
    psi : SX
        Direction of the initial misalignment (rad).
    chamfer : SX (8,)
        :func:`chamfer_vector`.
    wall_only : bool
        Only the bore wall (z is past the corner). Where the bound holds this is the exact law;
        elsewhere it over-states the force (the wedge's force is the smaller of the two).
    """
    normal, lateral, p_wall, _ = _contact_terms(d, d_rate, z, z_rate, psi, chamfer,
                                                wall_only=wall_only)
    return normal, lateral, p_wall


def _profile_at(t: ca.SX, knots: ca.SX, coef: ca.SX) -> tuple[ca.SX, ca.SX]:
    """z (m) and ż (m per TIME_SCALE) of a chunk of pieces at t (TIME_SCALE units): the
    active piece's coefficients selected (one-hot), then one Horner evaluation. (Evaluating
    every piece's power sum and selecting the result cost the right-hand side 470 of its
    1,491 instructions; issue 29.)"""
    n = knots.numel()
    active = []
    for k in range(n):
        nxt = knots[k + 1] if k + 1 < n else _NO_KNOT
        active.append(ca.if_else(ca.logic_and(t >= knots[k], t < nxt), 1, 0))
    c = [sum((w * coef[i, k] for k, w in enumerate(active)), ca.SX(0))
         for i in range(POLY_ORDER)]
    tau = t - sum((w * knots[k] for k, w in enumerate(active)), ca.SX(0))
    z, z_rate = c[-1], (POLY_ORDER - 1) * c[-1]
    for i in range(POLY_ORDER - 2, -1, -1):
        z = z * tau + c[i]
        if i:
            z_rate = z_rate * tau + i * c[i]
    return z, z_rate


INTEGRATION_METHODS = ("adams", "bdf")  # cvodes' linear multistep methods (see _method)


def _method(lin: Linearization, chamfer: Chamfer) -> str:
    """cvodes' method for this arm and contact: Adams where it is not stiff (its fastest
    mode in contact at most VERIFY_NONSTIFF_RATE), BDF otherwise (also for a rate that is not
    a number). Adams runs VERIFY_NONSTIFF_TOL_FACTOR tighter, for comparable accuracy; the
    choice is for the cost. |λ| errs towards BDF: the contact acts along one normal only, and
    the cone's gain k_c sin α (sin α − μ cos α) is below k_c."""
    rate = lin.fastest_rate(chamfer.contact_stiffness, chamfer.contact_damping)
    return "adams" if rate <= VERIFY_NONSTIFF_RATE else "bdf"


def _grid_count(lin: Linearization, chamfer: Chamfer, psi_count: int) -> int:
    """Directions of the uniform grid: ``psi_count``, or where the arm in contact has a mode
    faster than VERIFY_PSI_RATE (a stiff contact), proportionally more, in whole batches, at
    most VERIFY_PSI_MAX_FACTOR times as many: its maxima over ψ then have structure finer than
    a 72-direction grid resolves (see VERIFY_PSI_RATE). The undamped contact's rate: damping
    adds fast modes that decay (a stiff ODE) but no ringing, so no structure over ψ (1e6
    N·s/m would have asked for 8952 directions). A rate that is not a number takes the
    largest grid."""
    rate = lin.fastest_rate(chamfer.contact_stiffness, 0.0)
    most = VERIFY_PSI_MAX_FACTOR * psi_count
    if not math.isfinite(rate):
        return most
    if not rate > VERIFY_PSI_RATE:
        return psi_count
    return min(most, max(psi_count, VERIFY_BATCH * math.ceil(
        psi_count * rate / VERIFY_PSI_RATE / VERIFY_BATCH)))


def grid_count(robot: RobotParams, chamfer: Chamfer, psi_count: int = VERIFY_PSI_COUNT) -> int:
    """How many uniform directions :func:`verify` simulates when asked for ``psi_count``: more
    for a stiff contact (see :func:`_grid_count`)."""
    return _grid_count(linearize(robot), chamfer, psi_count)


def estimated_cost(robot: RobotParams, chamfer: Chamfer, limits: Limits, profile: Profile,
                   psi_count: int = VERIFY_PSI_COUNT, tolerance: float = 0.0
                   ) -> tuple[float, float, int]:
    """Estimated CPU time of :func:`verify` (s on the reference machine), from what drives it.

    Returns
    -------
    cost : s
        VERIFY_COST_OVERHEAD + VERIFY_COST_PER_DIRECTION_SECOND · window · directions.
    window : s
        First contact until z is past the corner for good, on the interpolated profile (the
        verifier's own window, settling included where it never gets there): the part that
        is simulated finely. Samples past the corner with the curve between them back in
        the chamfer count as the verifier counts them. On a damped arm, plus the most bore
        windows the verifier may simulate (VERIFY_BORE_MAX_WINDOWS of them): an upper bound,
        as the windows stop once the certificate has come down.
    directions : int
        :func:`grid_count` for ``psi_count``.
    """
    lin, corner, settle, _ = _window_bounds(robot, chamfer, limits, tolerance)
    window = _first_window(profile, corner, settle, exact=False)[0]
    if damped(robot, chamfer):
        window += VERIFY_BORE_MAX_WINDOWS * settle
    directions = _grid_count(lin, chamfer, psi_count)
    return (VERIFY_COST_OVERHEAD + VERIFY_COST_PER_DIRECTION_SECOND * window * directions,
            window, directions)


def chunk_count(robot: RobotParams, chamfer: Chamfer, limits: Limits, profile: Profile,
                tolerance: float = 0.0) -> int:
    """How many integrator chunks (cvodes restarts, VERIFY_CHUNK_POINTS samples each) the
    first window of ``profile`` is cut into: short profile pieces make many."""
    return int(_setup(robot, chamfer, limits, profile, tolerance)[1].starts.size)


def check_cost(robot: RobotParams, chamfer: Chamfer, limits: Limits, profile: Profile,
               psi_count: int = VERIFY_PSI_COUNT, tolerance: float = 0.0) -> float:
    """:func:`estimated_cost`, or :class:`~solver.errors.TooExpensive` over VERIFY_COST_BUDGET.

    Raises
    ------
    TooExpensive
        Naming the profile (field ``t``: how long it stays above the corner) and
        ``verify_psi_count``, which drive the cost.
    """
    cost, window, directions = estimated_cost(robot, chamfer, limits, profile, psi_count,
                                              tolerance)
    if cost > VERIFY_COST_BUDGET:
        raise TooExpensive(
            f"verifying this profile would take about {cost:.0f} CPU-s, over the budget of "
            f"{VERIFY_COST_BUDGET:g}: it stays above the chamfer's corner for {window:.3g} s "
            f"(profile.t, profile.z) and is simulated on {directions} directions "
            f"(verify_psi_count); shorten its stay in the chamfer or use fewer directions",
            field="t")
    return cost


def prepare() -> None:
    """Build (and JIT-compile) every integrator the verifier can use, e.g. at start-up, so
    that no request compiles one."""
    for window, method in itertools.product(("chunk", "bore"), INTEGRATION_METHODS):
        _integrator(window, method)


_POOL: tuple[int, ThreadPoolExecutor] | None = None  # (the pid that made it, the pool)


def _pool() -> ThreadPoolExecutor:
    """The threads of lanes 1.. (lane 0 is the caller's), made again in a forked child (a
    pool's threads do not survive a fork, and one inherited would never run its work)."""
    global _POOL
    if _POOL is None or _POOL[0] != os.getpid():
        _POOL = (os.getpid(), ThreadPoolExecutor(max(1, VERIFY_THREADS - 1),
                                                 thread_name_prefix="verify-lane"))
    return _POOL[1]


class _Lanes:
    """One integrator as VERIFY_THREADS independent copies, one per thread: a call's
    directions are split into contiguous parts, each integrated by its own copy at once (as
    many parts as :func:`solver.budget.threads` allows the job's part that calls).

    Not CasADi's thread map of one Function: its threads contend for that Function's memory
    (a mutex taken on every right-hand-side evaluation), and on this 2-core machine a thread
    map of 24 default directions took 0.049-0.054 s against 0.048-0.049 s serial, with 1.6
    times the CPU; two copies (:func:`solver.model.cached_jit_copies`: loaded from the JIT
    cache's file, so they share its compiled library, not its memory) from two threads took
    0.026-0.033 s. A whole verification of the default plan, the three interleaved in one
    process: 0.53 s (median of 5) against 0.63 thread-mapped and 0.67 serial. Each direction
    is the same computation either way, so the numbers do not depend on the split. Without
    the JIT cache there is one copy (a second would be compiled again): serial.
    """

    def __init__(self, copies: tuple[ca.Function, ...],
                 expand: Vectorized | None = None) -> None:
        self.copies = copies
        self.expand = expand  # the call's parameters → the integrators' (see _integrator)
        self._maps: dict[tuple[int, int], ca.Function] = {}

    def _mapped(self, lane: int, size: int) -> ca.Function:
        key = (lane, size)
        if key not in self._maps:  # a map compiles nothing: it calls the copy in a loop
            self._maps[key] = self.copies[lane].map(size)
        return self._maps[key]

    def run(self, x0: np.ndarray, par: np.ndarray) -> np.ndarray:
        """``x0`` (6, m) and ``par`` (·, m) per direction; the outputs of every direction
        side by side, (6, m · outputs), as one map over m directions gives them."""
        m = x0.shape[1]
        if self.expand is not None:
            par = self.expand(par)[0]
        # as many lanes as the job part may keep busy (a search beside the plan: one, which
        # leaves IPOPT its core; solver.budget.Background)
        lanes = min(len(self.copies), m, budget.threads() or len(self.copies))
        parts = np.array_split(np.arange(m), lanes)

        def call(lane: int, cols: np.ndarray) -> np.ndarray:
            f = self._mapped(lane, cols.size)
            return integrated(f, x0[:, cols], par[:, cols])

        # submitted outside the try: an executor shut down (the interpreter exiting) is
        # not an integrator's failure
        others = [_pool().submit(call, lane, cols) for lane, cols in enumerate(parts[1:], start=1)]
        try:
            first = call(0, parts[0])
            return np.concatenate([first, *(f.result() for f in others)], axis=1)
        except RuntimeError as exc:
            raise NotConverged(f"verification integrator failed: {exc}",
                               status="integrator_failed") from exc


def _dae(window: str) -> tuple[dict[str, ca.SX], int]:
    """The verifier's ODE over a chunk of the profile or the bore window, as written (before
    :func:`_integrator` eliminates its common subexpressions), and its number of time points
    from s = 0 (the integrator's outputs are the points after it)."""
    model = get_model()
    x = ca.SX.sym("x", 6)
    s = ca.SX.sym("s")  # normalised time over the piece or window
    p = ca.SX.sym("p", ROBOT_PARAM_COUNT)
    ch = ca.SX.sym("chamfer", _CHAMFER_PARAMS)
    psi, length = ca.SX.sym("psi"), ca.SX.sym("length")
    dq, dqd = x[0:3] * ANGLE_SCALE, x[3:6] * (ANGLE_SCALE / TIME_SCALE)
    d = model.deflection(dq, p)
    d_rate = model.deflection_rate(dq, dqd, p)
    if window == "chunk":
        knots = ca.SX.sym("knots", VERIFY_CHUNK_PIECES)  # piece starts in the chunk, TIME_SCALE
        coef = ca.SX.sym("coef", POLY_ORDER, VERIFY_CHUNK_PIECES)
        z, z_rate = _profile_at(s * length, knots, coef)
        _, lateral, _ = contact_force_expr(d, d_rate, z, z_rate / TIME_SCALE, psi, ch)
        points = VERIFY_CHUNK_POINTS
        par = ca.vertcat(p, ch, psi, length, knots, ca.vec(coef))
    else:
        _, lateral, _ = contact_force_expr(d, d_rate, ca.SX(0), ca.SX(0), psi, ch,
                                           wall_only=True)
        points = VERIFY_BORE_POINTS
        par = ca.vertcat(p, ch, psi, length)
    return {"x": x, "t": s, "p": par, "ode": length * model.ode_scaled(x, lateral, p)}, points


@functools.cache
def _integrator(window: str, method: str) -> _Lanes:
    """cvodes over VERIFY_CHUNK_PIECES pieces of the profile (``"chunk"``) or over the bore
    window (``"bore"``), with ``method`` "adams" (VERIFY_NONSTIFF_OPTIONS) or "bdf" (cvodes'
    default, with Newton), one copy per thread lane (:class:`_Lanes`).

    These four are the only integrators the verifier ever builds, whatever the profile or the
    direction count: a request cannot make it compile anything. A profile is integrated a
    chunk at a time (the pieces are selected inside the right-hand side; they join with
    continuous z and ż, and cvodes restarts between chunks). Parameters: robot (23), contact
    (8), ψ, the length (TIME_SCALE units), and for a chunk its piece starts (TIME_SCALE units
    from the chunk's start; padding pieces start at _NO_KNOT) and POLY_ORDER coefficients each
    in local time (TIME_SCALE units).
    """
    dae, expand, points = _compiled_dae(window)
    grid = np.linspace(0.0, 1.0, points)[1:]
    adams = {**VERIFY_NONSTIFF_OPTIONS, "reltol": VERIFY_RTOL * VERIFY_NONSTIFF_TOL_FACTOR,
             "abstol": VERIFY_ATOL * VERIFY_NONSTIFF_TOL_FACTOR}
    return _Lanes(cached_jit_copies(lambda jit: ca.integrator(
        f"verify_{window}", "cvodes", dae, 0.0, grid,
        {"reltol": VERIFY_RTOL, "abstol": VERIFY_ATOL, "max_num_steps": VERIFY_MAX_STEPS,
         "show_eval_warnings": False, **(adams if method == "adams" else {}), **jit},
    ), VERIFY_THREADS), expand)


def _compiled_dae(window: str) -> tuple[dict[str, ca.SX], Vectorized, int]:
    """:func:`_dae` as its integrator compiles it, the evaluator of its parameters, and its
    number of time points.

    The right-hand side's common subexpressions are eliminated
    (:func:`solver.model.eliminated`), and every part of it that depends on the parameters
    alone (the robot's inertial sums, sin and cos of θ0 and ψ, the chamfer's constants) is
    taken out (``casadi.extract_parametric``) into further parameters: ``expand`` computes
    them from a call's parameters (rows, m), once per direction instead of at every step.
    The same operations in the same order, so the right-hand side's values are the written
    one's to the bit (tests/test_vectorize.py); on the default arm it ran 498 ns per
    evaluation instead of 644 (issue 29).
    """
    dae, points = _dae(window)
    ode, symbols, values = ca.extract_parametric(eliminated(dae)["ode"], dae["p"])
    expand = Vectorized(ca.Function(f"verify_{window}_parameters", [dae["p"]],
                                    [ca.vertcat(dae["p"], *values)]))
    return ({**dae, "p": ca.vertcat(dae["p"], *symbols), "ode": ca.cse(ode)}, expand,
            points)


@functools.cache
def _force_function(wall_only: bool) -> Vectorized:
    """Normal force N at many states, from z, ż evaluated outside (numpy over all points:
    several times faster than CasADi's map here, see :mod:`solver.vectorize`)."""
    model = get_model()
    x = ca.SX.sym("x", 6)
    p = ca.SX.sym("p", ROBOT_PARAM_COUNT)
    ch = ca.SX.sym("chamfer", _CHAMFER_PARAMS)
    psi, z, z_rate = ca.SX.sym("psi"), ca.SX.sym("z"), ca.SX.sym("z_rate")
    dq, dqd = x[0:3] * ANGLE_SCALE, x[3:6] * (ANGLE_SCALE / TIME_SCALE)
    normal, _, _ = contact_force_expr(
        model.deflection(dq, p), model.deflection_rate(dq, dqd, p), z, z_rate, psi, ch,
        wall_only=wall_only)
    return Vectorized(ca.Function("verify_force", [x, p, ch, psi, z, z_rate], [normal]))


def _forces(wall_only: bool, x: np.ndarray, p: np.ndarray, ch: np.ndarray, psi: np.ndarray,
            z: np.ndarray | float, z_rate: np.ndarray | float) -> np.ndarray:
    """N at the states x (6, n) (n = psi.size; z, ż of shape (n,) or scalars)."""
    return _force_function(wall_only)(x, p, ch, psi, z, z_rate)[0].ravel()


@functools.cache
def _rate_function(wall_only: bool) -> Vectorized:
    """dN/dt (N/s) and the events (2,) of :func:`_contact_terms` (m) at many states,
    from z, ż, z̈ evaluated outside: the derivative along the arm's own dynamics (ẋ from the
    ODE) and the profile.

    Differentiating the non-smooth law gives the derivative of the branch active at the
    state, which is what a one-sided extrapolation to a corner of N(t) needs.
    """
    model = get_model()
    x = ca.SX.sym("x", 6)
    p = ca.SX.sym("p", ROBOT_PARAM_COUNT)
    ch = ca.SX.sym("chamfer", _CHAMFER_PARAMS)
    psi, z, z_rate, z_acc = (ca.SX.sym(k) for k in ("psi", "z", "z_rate", "z_acc"))
    dq, dqd = x[0:3] * ANGLE_SCALE, x[3:6] * (ANGLE_SCALE / TIME_SCALE)
    normal, lateral, _, events = _contact_terms(
        model.deflection(dq, p), model.deflection_rate(dq, dqd, p), z, z_rate, psi, ch,
        wall_only=wall_only)
    x_rate = model.ode_scaled(x, lateral, p) / TIME_SCALE  # x per second
    rate = ca.jtimes(normal, x, x_rate) + ca.jacobian(normal, z) * z_rate + \
        ca.jacobian(normal, z_rate) * z_acc
    if wall_only:  # one face: no corner
        events = ca.vertcat(1.0, events[1])
    return Vectorized(ca.Function("verify_force_rate", [x, p, ch, psi, z, z_rate, z_acc],
                                  [rate, events]))


def _corner_peak(t: np.ndarray, force: np.ndarray, rate: np.ndarray, events: np.ndarray,
                 kinked: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Largest N(t) inside each sample interval [t_1, t_2], and where it occurs.

    Parameters
    ----------
    t, force : (k, 4)
        Times (s) and N (N) of the samples 0..3: the interval's ends 1, 2 and their outer
        neighbours 0, 3 (a missing neighbour repeats its end).
    rate : (k, 4)
        dN/dt (N/s) at the same samples.
    events : (k, 4, 2)
        p_cone − p_wall and the penetration (m): where one changes sign inside the interval,
        N(t) has a corner (the contact changes face) or a jump (contact starts with damping).
    kinked : bool
        N' may have corners between samples (contact damping: N depends on ż, so N'' jumps
        with the profile's jerk at its knots).

    Candidates, all taken (never below the end samples):

    * without an event inside, the maximum of the cubic Hermite through both ends (a smooth
      maximum);
    * with ``kinked``, where N rises at one end and falls at the other, the intersection of
      the ends' tangents: an upper bound wherever N is concave between them, exact for a
      corner between two straight sides (a review measured the Hermite 0.43 % short at a
      knot with damping); without, this would over-state a smooth maximum by ~N''h²/8;
    * at each event (located by linear interpolation of its smooth indicator), each side's
      value extrapolated from its end to the event, to first and second order (the curvature
      from the outer neighbour, if it lies on the same side): the larger, since contact
      damping makes N jump there. Sampling alone missed such a corner by 0.1 N of 41.9 N at
      62.5 µs spacing (slopes of +48 and −10 N/ms either side).

    This is an estimate, not a bound: a side that is convex beyond what its neighbour shows
    can still lie above it, by its curvature times the squared distance to a sample.
    """
    t0, ta, tb, t3 = (t[:, i] for i in range(4))
    f0, fa, fb, f3 = (force[:, i] for i in range(4))
    ra, rb = rate[:, 1], rate[:, 2]
    h = tb - ta
    cands: list[tuple[np.ndarray, np.ndarray]] = [(fa, ta), (fb, tb)]
    # an event inside: N is not smooth there, and a Hermite through a corner overshoots it
    smooth = np.all((events[:, 1] < 0) == (events[:, 2] < 0), axis=-1)
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        # cubic Hermite in s = (t − ta)/h: f(s) = fa + m_a s + c2 s² + c3 s³
        ma, mb = ra * h, rb * h
        c2 = 3 * (fb - fa) - 2 * ma - mb
        c3 = 2 * (fa - fb) + ma + mb
        qa, qb, qc = 3 * c3, 2 * c2, ma  # f'(s) h = qc + qb s + qa s²
        disc = qb * qb - 4 * qa * qc
        root = np.sqrt(np.maximum(disc, 0.0))
        linear = np.abs(qa) < 1e-12 * (np.abs(qb) + np.abs(qc) + 1e-300)
        for sc in ((-qb + root) / (2 * qa), (-qb - root) / (2 * qa)):
            sc = np.where(linear, -qc / qb, sc)
            ok = smooth & np.isfinite(sc) & (sc > 0) & (sc < 1) & (linear | (disc >= 0))
            cands.append((np.where(ok, fa + ma * sc + c2 * sc**2 + c3 * sc**3, -np.inf),
                          ta + np.where(ok, sc, 0.0) * h))
        # the ends' tangents, where N rises at one and falls at the other
        tx = np.clip((fb - fa + ra * ta - rb * tb) / (ra - rb), ta, tb)
        cands.append((np.where(kinked & (ra > 0) & (rb < 0), fa + ra * (tx - ta), -np.inf), tx))
        # the curvature from an outer neighbour only where it is not much closer than the
        # interval is long (_NEAR_NEIGHBOUR): from one 1e-17 s away it is rounding over its
        # spacing squared
        h0, h3 = ta - t0, t3 - tb
        same0 = np.all((events[:, 0] < 0) == (events[:, 1] < 0), axis=-1) & \
            (h0 > _NEAR_NEIGHBOUR * h)
        same3 = np.all((events[:, 3] < 0) == (events[:, 2] < 0), axis=-1) & \
            (h3 > _NEAR_NEIGHBOUR * h)
        k0 = np.where(same0, 2 * (f0 - fa + ra * h0) / h0**2, 0.0)  # curvature left of ta
        k3 = np.where(same3, 2 * (f3 - fb - rb * h3) / h3**2, 0.0)  # right of tb
        # events: each side extrapolated to where its indicator changes sign
        for e in range(events.shape[-1]):
            ga, gb = events[:, 1, e], events[:, 2, e]
            te = ta + h * np.clip(ga / (ga - gb), 0.0, 1.0)
            da, db = te - ta, te - tb
            side_a = fa + ra * da + np.maximum(0.0, k0 * da * da / 2)
            side_b = fb + rb * db + np.maximum(0.0, k3 * db * db / 2)
            cands.append((np.where((ga < 0) != (gb < 0), np.maximum(side_a, side_b), -np.inf),
                          te))
    values = np.stack([np.where(np.isfinite(v), v, -np.inf) for v, _ in cands], axis=-1)
    times = np.stack([w for _, w in cands], axis=-1)
    best = np.argmax(values, axis=-1)
    rows = np.arange(values.shape[0])
    value = values[rows, best]
    # NaN ends stay NaN (the worst value, later inf), never a finite candidate
    value = np.where(np.isnan(fa) | np.isnan(fb), np.nan, value)
    return value, times[rows, best]


@functools.cache
def _deflection() -> Vectorized:
    """The exact hand deflection (Δx, Δy) at many joint deflections (numpy over all points)."""
    return Vectorized(get_model().deflection)


@functools.cache
def _bore_energy() -> Vectorized:
    """Lateral energy (J) of bore states (numpy over all points): the arm's plus the wall's
    spring."""
    model = get_model()
    x = ca.SX.sym("x", 6)
    p = ca.SX.sym("p", ROBOT_PARAM_COUNT)
    ch = ca.SX.sym("chamfer", _CHAMFER_PARAMS)
    psi = ca.SX.sym("psi")
    dq, dqd = x[0:3] * ANGLE_SCALE, x[3:6] * (ANGLE_SCALE / TIME_SCALE)
    _, _, p_wall = contact_force_expr(
        model.deflection(dq, p), model.deflection_rate(dq, dqd, p), ca.SX(0), ca.SX(0), psi,
        ch, wall_only=True)
    energy = model.energy(dq, dqd, ca.SX.zeros(2), p) + \
        0.5 * ch[3] * ca.fmax(p_wall, 0) ** 2
    return Vectorized(ca.Function("verify_energy", [x, p, ch, psi], [energy]))


def _continuous_peak(force: np.ndarray, t: np.ndarray,
                     rates: Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]],
                     kinked: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Per-row largest N(t) between the samples (n, m) at times t (m,), and when.

    Around every sampled local maximum of at least VERIFY_PEAK_CANDIDATE_SHARE of its row's
    largest, both adjacent intervals are searched (:func:`_corner_peak`) with the rates (k,)
    and events (k, 2) ``rates(rows, cols)`` returns at those samples and their neighbours
    (``kinked``: see :func:`_corner_peak`). Never below the sampled maximum (a parabola
    through the samples is not: it overshot a 41.9 N corner at 41.97 N); a non-finite sample
    stays the row's (worst) value.
    """
    n, m = force.shape
    k = np.argmax(force, axis=1)  # a NaN sample is its row's maximum
    peak, when = force[np.arange(n), k], t[k]
    if m < 2:
        return peak, when
    inner = np.zeros((n, m), dtype=bool)
    inner[:, 1:-1] = (force[:, 1:-1] >= force[:, :-2]) & (force[:, 1:-1] >= force[:, 2:])
    inner[:, 0] = force[:, 0] >= force[:, 1]
    inner[:, -1] = force[:, -1] >= force[:, -2]
    top = np.max(force, axis=1, keepdims=True)
    rows, cols = np.nonzero(inner & (force >= VERIFY_PEAK_CANDIDATE_SHARE * top) & (top > 0))
    if rows.size == 0:
        return peak, when
    # the intervals (c − 1, c) and (c, c + 1), where they exist, with their outer neighbours
    r = np.concatenate([rows, rows])
    a = np.concatenate([cols - 1, cols])
    keep = (a >= 0) & (a + 1 < m)
    r, a = r[keep], a[keep]
    cols4 = np.stack([np.maximum(a - 1, 0), a, a + 1, np.minimum(a + 2, m - 1)], axis=1)
    pts, back = np.unique(np.stack([np.repeat(r, 4), cols4.ravel()], axis=1), axis=0,
                          return_inverse=True)
    rate, events = rates(pts[:, 0], pts[:, 1])
    back = back.reshape(-1, 4)
    value, at = _corner_peak(t[cols4], force[r[:, None], cols4], rate[back], events[back],
                             kinked)
    # the largest candidate of each row (NaN first: a NaN row keeps its sampled NaN)
    order = np.lexsort((np.nan_to_num(value, nan=np.inf), r))
    last = order[np.r_[r[order][1:] != r[order][:-1], True]]
    best = np.full(n, -np.inf)
    best_t = np.zeros(n)
    best[r[last]] = value[last]
    best_t[r[last]] = at[last]
    better = best > peak
    return np.where(better, best, peak), np.where(better, best_t, when)


@dataclass(frozen=True)
class Verification:
    """Outcome of simulating a profile over all ψ with the non-smooth contact law (SI units).

    Attributes
    ----------
    psi : (n,) rad
        The uniform grid simulated over [0, 2π).
    peak_contact_force : (n,) N
        Largest simulated normal contact force per grid ψ up to the bore's entry (chamfer face,
        corner and any wall contact on the way; ``bore_bound`` covers the bore).
    peak_time : (n,) s
        When it occurred.
    peak : N
        Largest over all of ψ: the grid, and every grid maximum (of the peak or of the bore
        bound) refined to VERIFY_REFINE_RESOLUTION.
    worst_psi : rad
        Where it occurred.
    force_bound : N
        N_max.
    tolerance : 1
        The pass test is peak <= N_max·(1 + tolerance) (default 0: the bound is a bound).
    horizon : s
        End of the simulated motion (the bore's entry, or the end of its window where one
        was simulated).
    reached_end : bool
        Whether the profile reaches Δz_end (the end of the chamfer face).
    reached_depth : bool
        Whether it reaches the seated depth and stays past the corner.
    chamfer_time : s
        First time z reaches Δz_end (the profile's end if never).
    bore_bound : N
        Bound on the wall force for all time from the bore's entry, over all ψ (energy
        certificate, or a simulated bore window and the certificate at its end; inf where the
        peg never gets into the bore).
    grid_bore_bound : (n,) N
        The bound per grid ψ.
    bore_worst_psi : rad
        Where ``bore_bound`` occurred (grid or refined; the first grid ψ if the peg never gets
        into the bore).
    bore_entry : s
        When z passes the corner for good (inf if never): ``peak`` covers the motion up to
        here, ``bore_bound`` from here on.
    sample_spacing : s
        The largest time between the force samples up to the bore's entry.
    integration : str
        cvodes' method, "adams" (the arm in contact is not stiff) or "bdf" (it is, or Adams
        failed).
    geometry : str
        The contact law simulated.
    passed : bool
    reason : str
        A sentence on the verdict.
    refined_psi, refined_peak : (m,) rad, N
        Every direction simulated beyond the grid and its peak.
    final : bool
        False for a grid that passed under ``verify(..., grid_only=True)``: not a verdict
        until :func:`refine` completes it (``passed`` is False meanwhile).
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
    reached_depth: bool
    chamfer_time: float
    bore_bound: float
    grid_bore_bound: np.ndarray
    bore_worst_psi: float
    bore_entry: float
    sample_spacing: float
    integration: str
    geometry: str
    passed: bool
    reason: str
    refined_psi: np.ndarray
    refined_peak: np.ndarray
    final: bool = True

    @property
    def psi_count(self) -> int:
        """Number of grid directions simulated."""
        return int(self.psi.size)

    @property
    def limit(self) -> float:
        """The largest force that passes, N_max·(1 + tolerance), N."""
        return self.force_bound * (1 + self.tolerance)


@dataclass(frozen=True)
class _Windows:
    """Where the simulated motion is split (s) and the first window's pieces."""

    bore_start: float  # z is past the corner for good from here (= chamfer_end if never)
    settle: float  # length of one bore window
    limit: float  # N: the largest force that passes (see bore_floor)
    in_bore: bool
    starts: np.ndarray  # (k,) s: start of each chunk of the first window
    lengths: np.ndarray  # (k,) s
    knots: np.ndarray  # (k, VERIFY_CHUNK_PIECES): piece starts from the chunk's, TIME_SCALE
    coef: np.ndarray  # (k, POLY_ORDER, VERIFY_CHUNK_PIECES): local time in TIME_SCALE units
    deepest: float  # m: the largest z of the interpolated profile
    method: str  # cvodes' method for this arm and contact (see _method)
    damped: bool = False  # joint or contact damping: the bore's energy can fall
    min_windows: int = 1  # bore windows simulated at least, where any is (aligned histories)

    @property
    def bore_floor(self) -> float:
        """N: a bore window is simulated only where the entry's certificate exceeds this, and
        the windows go on only while a certificate does: the limit, or on a damped arm
        VERIFY_BORE_SHARE of it (so that the bound reported is the simulated force)."""
        return self.limit * (VERIFY_BORE_SHARE if self.damped else 1.0)

    def horizon(self, windows: int) -> float:
        """End of the simulated motion (s): the bore's entry, or the end of its last window
        where ``windows`` were simulated."""
        return self.bore_start + self.settle * windows

    @property
    def sample_spacing(self) -> float:
        """Largest time between the first window's output times, s (uniform per chunk)."""
        return float(np.max(self.lengths, initial=0.0)) / (VERIFY_CHUNK_POINTS - 1)

    def times(self) -> np.ndarray:
        """Output times (s) of the first window: VERIFY_CHUNK_POINTS − 1 per chunk."""
        s = np.linspace(0.0, 1.0, VERIFY_CHUNK_POINTS)[1:]
        return (self.starts[:, None] + self.lengths[:, None] * s[None, :]).ravel()


def _split_pieces(starts: list[float], ends: list[float], coef: list[np.ndarray]
                  ) -> tuple[list[float], list[float], list[np.ndarray]]:
    """Pieces no longer than VERIFY_MAX_PIECE (s), each in its own local time (longer ones
    only where that would make more than about VERIFY_MAX_PIECES).

    The force is sampled VERIFY_CHUNK_POINTS times per chunk of VERIFY_CHUNK_PIECES pieces, so
    the pieces' length sets the sampling: a constant-speed baseline of a few long pieces was
    sampled every 0.8 ms, coarser than the contact's own period, and its peak was off by up to
    11 % (against a 16x denser sampling). Splitting a polynomial is exact: its coefficients are
    re-expanded about each new start (TIME_SCALE units, as ``coef``).
    """
    out_s: list[float] = []
    out_e: list[float] = []
    out_c: list[np.ndarray] = []
    # a caller's profile may last 10 s: no more than VERIFY_MAX_PIECES pieces in all (2x the
    # 2048 samples a profile may have), coarser pieces rather than unbounded work
    longest = max(VERIFY_MAX_PIECE, (ends[-1] - starts[0]) / VERIFY_MAX_PIECES if starts else 0.0)
    powers = np.arange(POLY_ORDER)
    binom = np.array([[math.comb(k, i) for k in powers] for i in powers], dtype=float)
    for t0, t1, c in zip(starts, ends, coef, strict=True):
        parts = max(1, math.ceil((t1 - t0) / longest * (1 - 1e-12)))
        edges = np.linspace(t0, t1, parts + 1)
        for a, b in itertools.pairwise(edges):
            shift = (a - t0) / TIME_SCALE
            # c'_i = Σ_k c_k C(k, i) shift^(k − i)
            pw = np.where(powers[None, :] >= powers[:, None],
                          shift ** np.maximum(powers[None, :] - powers[:, None], 0), 0.0)
            out_s.append(float(a))
            out_e.append(float(b))
            out_c.append((binom * pw) @ c)
    return out_s, out_e, out_c


def _chunks(lengths: np.ndarray) -> list[list[int]]:
    """Consecutive pieces grouped into integrator chunks of at most VERIFY_CHUNK_PIECES, none
    longer than VERIFY_CHUNK_PIECES times its shortest piece.

    A chunk is sampled uniformly (VERIFY_CHUNK_POINTS over its length), so every piece gets
    at least (VERIFY_CHUNK_POINTS − 1) / VERIFY_CHUNK_PIECES = 16 sample intervals: a 10 µs
    jab between 1 ms pieces fell wholly between two samples 47 µs apart and a 70.8 N spike
    passed as 20.2 N (an attack on the service found it). Pieces shorter than
    MIN_SAMPLE_SPACING (only the cut at the bore's entry can be) do not count as shortest.
    """
    groups: list[list[int]] = []
    total = shortest = 0.0
    for j, length in enumerate(lengths):
        size = max(float(length), MIN_SAMPLE_SPACING)
        if groups and len(groups[-1]) < VERIFY_CHUNK_PIECES and \
                total + length <= VERIFY_CHUNK_PIECES * min(shortest, size) * (1 + 1e-9):
            groups[-1].append(j)
            total += length
            shortest = min(shortest, size)
        else:
            groups.append([j])
            total, shortest = float(length), size
    return groups


def _first_window(profile: Profile, corner: float, settle: float, *, exact: bool = True
                  ) -> tuple[float, bool, float]:
    """Where the first window ends (s), whether z gets past ``corner`` for good, and the
    largest z (m) of the dense points (_DENSE_PER_PIECE per piece, np.linspace's values,
    and the last sample).

    The window ends where z stays past the corner: at 0 if it always is, at the end of the
    profile plus ``settle`` where it never gets there (stuck). Between the last dense point
    short of it and the next, the crossing is bisected on the interpolant; without ``exact``
    (a cost estimate) the next dense point is taken.
    """
    t = profile.t
    step = (t[1:] - t[:-1]) / _DENSE_PER_PIECE
    dense = np.concatenate([(np.arange(_DENSE_PER_PIECE)[None, :] * step[:, None]
                             + t[:-1, None]).ravel(), t[-1:]])
    z_dense = profile.evaluate(dense)[0]
    z_max = float(np.max(z_dense))
    short = np.flatnonzero(z_dense < corner)
    if short.size == 0:
        return 0.0, True, z_max
    if short[-1] == dense.size - 1:
        return profile.duration + settle, False, z_max
    lo, hi = float(dense[short[-1]]), float(dense[short[-1] + 1])
    for _ in range(50 if exact else 0):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if profile.z_at(mid) < corner else (lo, mid)
    return hi, True, z_max


def _windows(profile: Profile, corner: float, settle: float, limit: float, method: str,
             damped: bool = False
             ) -> _Windows:
    coef_si = profile.coefficients()
    n = profile.t.size - 1
    bore_start, in_bore, z_max = _first_window(profile, corner, settle)
    used = min(n, int(np.searchsorted(profile.t, bore_start, side="left")))
    starts = list(profile.t[:used])
    ends = list(np.minimum(profile.t[1:used + 1], bore_start))
    coef = [c * TIME_SCALE ** np.arange(POLY_ORDER) for c in coef_si[:used]]
    if used > 1 and ends[-1] - starts[-1] <= _ROUNDING_PIECE * (ends[-2] - starts[-2]):
        # the entry bisected a rounding past a sample (a plan that ends at the corner there):
        # a piece of ~1e-17 s moves nothing, and its samples 1e-17 s apart made the corner
        # estimate divide by their spacing squared (a 35 N peak reported as 6e10 N)
        del starts[-1], ends[-1], coef[-1]
    if bore_start > profile.duration:  # held at the last sample afterwards (the axis stops)
        starts.append(profile.duration)
        ends.append(bore_start)
        coef.append(np.eye(POLY_ORDER)[0] * profile.z[-1])
    starts, ends, coef = _split_pieces(starts, ends, coef)
    q = VERIFY_CHUNK_PIECES
    groups = _chunks(np.array(ends) - np.array(starts))
    count = len(groups)
    chunk_start = np.array([starts[g[0]] for g in groups])
    chunk_end = np.array([ends[g[-1]] for g in groups])
    knots = np.full((count, q), _NO_KNOT)
    coefs = np.zeros((count, POLY_ORDER, q))
    for i, g in enumerate(groups):
        for slot, j in enumerate(g):
            knots[i, slot] = (starts[j] - chunk_start[i]) / TIME_SCALE
            coefs[i, :, slot] = coef[j]
    return _Windows(bore_start, settle, limit, in_bore, chunk_start,
                    chunk_end - chunk_start, knots, coefs, z_max, method, damped)


def _simulate(robot: RobotParams, chamfer: Chamfer, lin: Linearization, profile: Profile,
              win: _Windows, psis: np.ndarray, histories: list[History] | None = None
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Peak force, its time and the bore bound for each ψ (in batches, see :func:`_batches`),
    and the most bore windows any batch simulated (at least one with ``histories``)."""
    n = psis.size
    sizes = _batches(n, win.starts.size * (VERIFY_CHUNK_POINTS - 1))
    peaks, times, bounds = [], [], []
    ch = chamfer_vector(chamfer)
    p = robot.vector()
    windows = 0
    for i, size in zip(np.cumsum([0, *sizes])[:-1], sizes, strict=True):
        pk, tk, bk, window = _simulate_batch(p, ch, chamfer, lin, profile, win,
                                             psis[i:i + size], histories)
        peaks.append(pk)
        times.append(tk)
        bounds.append(bk)
        windows = max(windows, window)
    if not sizes:
        return np.zeros(0), np.zeros(0), np.zeros(0), 0
    return np.concatenate(peaks), np.concatenate(times), np.concatenate(bounds), windows


# the direction-samples of one call of VERIFY_BATCH directions over the longest window
_CALL_SAMPLES = (VERIFY_BATCH * (VERIFY_MAX_PIECES // VERIFY_CHUNK_PIECES) *
                 (VERIFY_CHUNK_POINTS - 1))


def _batches(n: int, samples: int = 0) -> list[int]:
    """Integrator calls for ``n`` directions whose chamfer window has ``samples`` force
    samples: as few as VERIFY_CALL_MAX directions each, and no more direction-samples than
    _CALL_SAMPLES, allow (at least one direction), their sizes within one of each other.

    The lanes take any size, so nothing is padded. (Calls of fixed sizes 24, 12, 6 and 2,
    which CasADi's thread map needed, made a verification 12 calls of the post-processing
    and the lanes' dispatch instead of 4: measured side by side on the default plan and its
    best constant speed, 1.44-1.91 s against 1.30-1.66 s for both, the same numbers.)"""
    if n <= 0:
        return []
    per = max(1, min(VERIFY_CALL_MAX, _CALL_SAMPLES // max(samples, 1)))
    return [len(part) for part in np.array_split(np.arange(n), -(-n // per))]


@dataclass(frozen=True)
class History:
    """Simulated contact of one batch of directions over the verified motion (SI units).

    Attributes
    ----------
    t : (n,) s
    normal : (m, n) N
        Normal contact force per ψ.
    deflection : (m, n, 2) m
        Exact hand deflection (Δx, Δy) in {H0} per ψ.
    """

    t: np.ndarray
    normal: np.ndarray
    deflection: np.ndarray


def _simulate_batch(p: np.ndarray, ch: np.ndarray, chamfer: Chamfer, lin: Linearization,
                    profile: Profile, win: _Windows, psis: np.ndarray,
                    histories: list[History] | None
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    m = psis.size
    common = [np.repeat(p[:, None], m, axis=1), np.repeat(ch[:, None], m, axis=1), psis[None, :]]
    per_chunk = VERIFY_CHUNK_POINTS - 1
    t1 = win.times()
    n1 = t1.size
    x_end = np.zeros((6, m))
    states = []
    chunk = _integrator("chunk", win.method)
    for k in range(win.starts.size):  # cvodes restarts between chunks
        budget.check()  # a job past its limit stops here (a chunk takes milliseconds)
        par = np.vstack([*common, np.full((1, m), win.lengths[k] / TIME_SCALE),
                         np.repeat(win.knots[k][:, None], m, axis=1),
                         np.repeat(win.coef[k].reshape(-1, order="F")[:, None], m, axis=1)])
        xk = chunk.run(x_end, par).reshape(6, m, per_chunk)
        states.append(xk)
        x_end = xk[:, :, -1]
    if n1:
        x1 = np.concatenate(states, axis=2)  # (6, m, n1)
        z, z_rate, z_acc = profile.evaluate(np.minimum(t1, profile.duration))
        held = t1 > profile.duration
        z_rate = np.where(held, 0.0, z_rate)
        z = np.where(held, profile.z[-1], z)
        z_acc = np.where(held, 0.0, z_acc)
        f1 = _forces(False, x1.reshape(6, -1), p, ch, np.repeat(psis, n1), np.tile(z, m),
                     np.tile(z_rate, m)).reshape(m, n1)

        def chamfer_rates(rows: np.ndarray, cols: np.ndarray
                          ) -> tuple[np.ndarray, np.ndarray]:
            rate, events = _rate_function(False)(x1[:, rows, cols], p, ch, psis[rows],
                                                  z[cols], z_rate[cols], z_acc[cols])
            return rate.ravel(), events.T

        peak, when = _continuous_peak(f1, t1, chamfer_rates, chamfer.contact_damping > 0)
    else:
        f1 = np.zeros((m, 0))
        peak, when = np.zeros(m), np.zeros(m)
    bound = np.full(m, np.inf)
    simulated = False  # the bore window
    if win.in_bore:
        # From the bore's entry on, the lateral motion is autonomous and its energy never
        # grows (solver.certificate): the certificate of the entry state bounds the wall
        # force for all later time. Only where that bound is above _Windows.bore_floor
        # (damping may take enough energy out) are the bore windows simulated: their
        # simulated force, then the certificate at their end, bound the bore instead, where
        # that is lower (_bore_windows).
        bound = force_after(lin, chamfer, psis,
                            _bore_energy()(x_end, p, ch, psis)[0].ravel())
        need = ~(bound <= win.bore_floor)
        simulated = histories is not None or bool(np.any(need))
    windows: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    count = 0  # bore windows simulated
    if simulated:
        after, rebound, count = _bore_windows(p, ch, lin, chamfer, win, common, psis, x_end,
                                              windows if histories is not None else None)
        # every window's bound holds, and so does the entry's; a simulated rebound is
        # evidence (never above the entry's bound, unless the certificate were wrong)
        bound = np.maximum(np.minimum(bound, after), rebound)
    if histories is not None:
        parts = ([(x1, t1, f1)] if n1 else []) + windows
        x_all = np.concatenate([s for s, _, _ in parts], axis=2)
        dq = x_all[0:3].reshape(3, -1) * ANGLE_SCALE
        defl = _deflection()(dq, p)[0].reshape(2, m, -1)
        histories.append(History(np.concatenate([t for _, t, _ in parts]),
                                 np.concatenate([f for _, _, f in parts], axis=1),
                                 np.moveaxis(defl, 0, -1)))
    bad = ~np.isfinite(peak)
    peak[bad] = np.inf  # NaN counts as the worst, never as zero
    return peak, when, np.where(np.isnan(bound), np.inf, bound), count


def _bore_windows(p: np.ndarray, ch: np.ndarray, lin: Linearization, chamfer: Chamfer,
                  win: _Windows, common: list[np.ndarray], psis: np.ndarray,
                  x_entry: np.ndarray,
                  kept: list[tuple[np.ndarray, np.ndarray, np.ndarray]] | None = None
                  ) -> tuple[np.ndarray, np.ndarray, int]:
    """Simulate the bore from its entry, window by window, and bound the wall force after it.

    Each window is ``win.settle`` long (VERIFY_SETTLE_PERIODS of the slowest lateral mode)
    and sampled VERIFY_BORE_POINTS times; its sup is located between the samples
    (:func:`_continuous_peak`, the interval from the previous window's last sample included).
    After window w, max(simulated sup up to w, certificate of the energy at w's end) bounds
    the wall force for all later time (the lateral motion is autonomous and its energy never
    grows), so the least of those over the windows is a bound too. The first window is
    simulated where some direction's entry certificate fails (on a damped arm: exceeds
    VERIFY_BORE_SHARE of the limit). A damped arm's energy falls from window to window, and
    the windows go on while a direction still has a certificate above that share and more
    than VERIFY_BORE_CLOSE above its sup, or a bound over the limit with its sup under it,
    and an energy that fell by VERIFY_BORE_MIN_DECAY or more over the last window, for
    VERIFY_BORE_MAX_WINDOWS at most. An undamped arm stops
    after the first window, as before.

    Returns the bound and the simulated sup per direction (N, (m,) each) and how many windows
    were simulated; each window's (states (6, m, k), times (k,) s, wall forces (m, k) N) is
    appended to ``kept`` where given (otherwise only one window is held at a time, not up to
    VERIFY_BORE_MAX_WINDOWS).
    """
    m = psis.size
    n2 = VERIFY_BORE_POINTS - 1
    par = np.vstack([*common, np.full((1, m), win.settle / TIME_SCALE)])
    integ = _integrator("bore", win.method)
    x_prev = x_entry
    f_prev = _forces(True, x_entry, p, ch, psis, 0.0, 0.0)
    t_prev = win.bore_start
    energy_prev = _bore_energy()(x_entry, p, ch, psis)[0].ravel()
    sup = np.zeros(m)
    best = np.full(m, np.inf)
    count = 0
    for _ in range(VERIFY_BORE_MAX_WINDOWS):
        budget.check()
        x2 = integ.run(x_prev, par).reshape(6, m, n2)
        f2 = _forces(True, x2.reshape(6, -1), p, ch, np.repeat(psis, n2), 0.0,
                     0.0).reshape(m, n2)
        t2 = t_prev + np.linspace(0.0, win.settle, VERIFY_BORE_POINTS)[1:]
        # the previous window's last sample starts this one: the interval up to the next
        # sample is searched too (the chamfer window ends at the entry)
        x2e = np.concatenate([x_prev[:, :, None], x2], axis=2)

        def bore_rates(rows: np.ndarray, cols: np.ndarray, x2e: np.ndarray = x2e
                       ) -> tuple[np.ndarray, np.ndarray]:
            rate, events = _rate_function(True)(x2e[:, rows, cols], p, ch, psis[rows], 0.0,
                                                 0.0, 0.0)
            return rate.ravel(), events.T

        sup = np.maximum(sup, _continuous_peak(np.concatenate([f_prev[:, None], f2], axis=1),
                                               np.concatenate([[t_prev], t2]), bore_rates)[0])
        energy = _bore_energy()(x2[:, :, -1], p, ch, psis)[0].ravel()
        certificate = force_after(lin, chamfer, psis, energy)
        best = np.minimum(best, np.maximum(sup, certificate))
        count += 1
        if kept is not None:
            kept.append((x2, t2, f2))
        # on while a direction's certificate is well above its sup and near the limit, or its
        # bound is over the limit with the sup under it (the damped default at 1.02 mm/s, ψ =
        # 211.4°: after one window the sup was 34.95 N and the certificate 35.96 N, within
        # VERIFY_BORE_CLOSE of it but over the 35.36 N limit, a failure further windows can
        # remove), and the energy still falls
        failing = (best > win.limit) & (sup <= win.limit)
        open_ = ((certificate > np.maximum(sup * (1 + VERIFY_BORE_CLOSE), win.bore_floor))
                 | failing) & (energy < energy_prev * (1 - VERIFY_BORE_MIN_DECAY))
        if not np.any(open_) and count >= win.min_windows:
            break
        x_prev, f_prev, t_prev, energy_prev = x2[:, :, -1], f2[:, -1], float(t2[-1]), energy
    return best, sup, count


def force_histories(robot: RobotParams, chamfer: Chamfer, limits: Limits, profile: Profile,
                    psi: np.ndarray, *, tolerance: float = 0.0) -> History:
    """The verifier's simulated normal force and deflection for given directions ψ (rad).

    Same windows and contact law as :func:`verify` (for plots and cross-checks). Where the
    directions' batches stopped their bore windows at different counts (a damped arm), they
    are simulated again with as many windows as the longest, so that all share one time grid.
    """
    psi = np.atleast_1d(np.asarray(psi, dtype=float))
    lin, win = _setup(robot, chamfer, limits, profile, tolerance)

    def run(w: _Windows) -> tuple[list[History], int]:
        out: list[History] = []
        windows = _simulate(robot, chamfer, lin, profile, w, psi, out)[3]
        return out, windows

    out, most = _adams_or_bdf(win, run)
    if len({h.t.size for h in out}) > 1:  # batches stopped their bore windows apart: align
        out = _adams_or_bdf(replace(win, min_windows=most), run)[0]
    n = psi.size
    return History(out[0].t, np.concatenate([h.normal for h in out])[:n],
                   np.concatenate([h.deflection for h in out])[:n])


def peak_forces(robot: RobotParams, chamfer: Chamfer, limits: Limits, profile: Profile,
                psi: np.ndarray, *, tolerance: float = 0.0) -> np.ndarray:
    """The verifier's peak normal force (N) for each direction ψ (rad), no refinement."""
    psi = np.atleast_1d(np.asarray(psi, dtype=float))
    lin, win = _setup(robot, chamfer, limits, profile, tolerance)
    return _adams_or_bdf(win, lambda w: _simulate(robot, chamfer, lin, profile, w, psi)[0])


def _setup(robot: RobotParams, chamfer: Chamfer, limits: Limits, profile: Profile,
           tolerance: float) -> tuple[Linearization, _Windows]:
    """The linearisation (which validates the arm) and the simulated windows of a profile."""
    lin, corner, settle, limit = _window_bounds(robot, chamfer, limits, tolerance)
    return lin, _windows(profile, corner, settle, limit, _method(lin, chamfer),
                         damped(robot, chamfer))


def damped(robot: RobotParams, chamfer: Chamfer) -> bool:
    """Whether joint or contact damping can take energy out of the bore."""
    return any(d > 0 for d in robot.joint_damping) or chamfer.contact_damping > 0


def _window_bounds(robot: RobotParams, chamfer: Chamfer, limits: Limits, tolerance: float
                   ) -> tuple[Linearization, float, float, float]:
    """The linearisation, the corner (m) past which z leaves the first window, the settling
    time (s) of a profile that never gets there, and the force limit (N)."""
    lin = linearize(robot)
    settle = VERIFY_SETTLE_PERIODS / float(lin.natural_frequencies()[0])
    limit = limits.max_contact_force * (1 + tolerance)
    return lin, chamfer.checked_corner(limit), settle, limit


def _adams_or_bdf(win: _Windows, run: Callable[[_Windows], _T]) -> _T:
    """``run(win)`` with its method; where Adams fails (a stiffness the linearised arm did
    not show), all of it again with BDF: a verdict is never lost to the choice of method."""
    if win.method == "adams":
        try:
            return run(win)
        except NotConverged:
            win = replace(win, method="bdf")
    return run(win)


def _screen(priority: np.ndarray, count: int) -> np.ndarray:
    """``count`` grid indices around the local maxima of ``priority`` (circular): every
    maximum, then the neighbours of each at distance 1, 2, ..., the higher maxima first, so
    that every hump of the scores over ψ is represented, not only the highest one."""
    n = priority.size
    peaks = _local_maxima(priority)
    if peaks.size == 0:  # a constant: no maximum
        peaks = np.array([int(np.argmax(priority))])
    peaks = peaks[np.argsort(-priority[peaks], kind="stable")]
    chosen: dict[int, None] = {}  # insertion-ordered set
    for width in range(n):
        for k in peaks:
            for j in ((k - width) % n, (k + width) % n):
                chosen.setdefault(int(j))
                if len(chosen) == count:
                    return np.sort(np.fromiter(chosen, dtype=int))
    return np.sort(np.fromiter(chosen, dtype=int))  # pragma: no cover - count <= n


def _local_maxima(values: np.ndarray) -> np.ndarray:
    """Indices of the circular grid's local maxima (plateaus count once)."""
    left, right = np.roll(values, 1), np.roll(values, -1)
    return np.flatnonzero((values >= left) & (values > right))


def verify(robot: RobotParams, chamfer: Chamfer, limits: Limits, profile: Profile, *,
           psi_count: int = VERIFY_PSI_COUNT, tolerance: float = 0.0,
           grid_only: bool = False, priority: np.ndarray | None = None,
           refine_failures: bool = True) -> Verification:
    """Simulate ``profile`` over all ψ ∈ [0, 2π) through the whole motion; check the bound.

    Parameters
    ----------
    robot, chamfer, limits
        The arm, the part (its ``geometry`` selects the contact law) and the bound N_max.
    profile : Profile
        z(t) from first contact, as the cell runs it.
    psi_count : int
        Uniform directions over [0, 2π) before the maxima are refined; a stiff contact gets
        proportionally more (:func:`grid_count`).
    tolerance : float
        Relative excess over N_max that still passes, in [0, MAX_FORCE_TOLERANCE].
    grid_only : bool
        Stop after the uniform grid, for searches that need many verdicts and one verified
        answer. A grid that fails (a peak or a bore bound over the limit, or the seated depth
        not reached) is the final verdict: the refinement only adds directions, so it can only
        raise the peak and the bore bound; the reported peak is the grid's (a lower bound). A
        grid that passes gives a provisional result (``final`` and ``passed`` False) that
        :func:`refine` completes.
    refine_failures : bool
        False: a grid that fails is the verdict as it is, its maxima not refined (the reason
        says so; the peak and the bore bound are then lower bounds). The verdict is the same:
        the refinement can only raise what fails. It bounds the cost of a failing
        verification by its grid's: a profile dwelling 0.35 s in the chamfer took 5.6 CPU-s
        on its grid and 74 CPU-s refined, its many maxima over ψ each tracked
        (benchmarks/bench_verify_cost.py). A grid that passes is refined either way.
    priority : (grid_count(robot, chamfer, psi_count),) array, optional
        With ``grid_only``: a score per grid direction (e.g. a similar profile's peak force or
        bore bound there). VERIFY_BATCH directions around its local maxima (each maximum, then
        their neighbours, the higher first) are simulated first, and if they already fail,
        that is the final verdict (more directions could only raise what fails); ``psi`` and
        the per-direction arrays then hold only those directions. Otherwise the rest of the
        grid follows: the same directions as without it, with the same peaks; a bore bound
        can differ where a batch simulated its bore window (a rebound above the entry's
        certificate raises it), so batches differ. A search's failing trials, most of them
        close to the limit where the last trial was, cost a third as much.

    Raises
    ------
    InvalidParameter
        psi_count < 1, a tolerance out of range, a seated depth inside the corner, or an invalid
        robot configuration.
    SelfLockingChamfer
        tan α <= μ.
    NotConverged
        The integrator failed (reported, never hidden).
    """
    if psi_count < 1:
        raise InvalidParameter("verify_psi_count must be >= 1", field="verify_psi_count")
    if not (math.isfinite(tolerance) and 0.0 <= tolerance <= MAX_FORCE_TOLERANCE):
        raise InvalidParameter(f"force_tolerance must be in [0, {MAX_FORCE_TOLERANCE}]",
                               field="force_tolerance")
    _ = chamfer.lateral_factor  # raises on a self-locking chamfer
    lin, win = _setup(robot, chamfer, limits, profile, tolerance)
    psi_count = _grid_count(lin, chamfer, psi_count)
    if priority is not None:
        priority = np.asarray(priority, dtype=float)
        if priority.shape != (psi_count,) or not np.all(np.isfinite(priority)):
            raise InvalidParameter(f"priority must hold {psi_count} finite numbers, one per "
                                   "grid direction (grid_count)", field="priority")
    psis = np.linspace(0.0, 2 * math.pi, psi_count, endpoint=False)

    def run(win: _Windows) -> Verification:
        if grid_only and priority is not None and psi_count > VERIFY_BATCH:
            first = _screen(priority, VERIFY_BATCH)
            screened = _simulate(robot, chamfer, lin, profile, win, psis[first])
            part = _verdict(chamfer, limits, profile, win, tolerance, psis[first], screened[0],
                            screened[1], screened[2],
                            win.horizon(screened[3]), np.zeros(0), np.zeros(0), np.zeros(0))
            if not part.passed:
                return part  # final: the other directions could only raise what fails
            rest = np.setdiff1d(np.arange(psi_count), first)
            others = _simulate(robot, chamfer, lin, profile, win, psis[rest])
            peaks, times, bores = (np.empty(psi_count) for _ in range(3))
            for out, i in ((screened, first), (others, rest)):
                peaks[i], times[i], bores[i] = out[0], out[1], out[2]
            window = max(screened[3], others[3])
        else:
            peaks, times, bores, window = _simulate(robot, chamfer, lin, profile, win, psis)
        grid = _verdict(chamfer, limits, profile, win, tolerance, psis, peaks, times, bores,
                        win.horizon(window), np.zeros(0), np.zeros(0), np.zeros(0))
        if not grid_only:
            if grid.passed or refine_failures:
                return _refined(robot, chamfer, limits, profile, lin, win, grid)
            return replace(grid, reason=(
                f"{grid.reason} (on the grid of {psi_count} directions: it fails already, so "
                "its maxima over ψ are not refined, and the peak and bore bound are the "
                "grid's, lower bounds of the refined ones)"))
        if not grid.passed:
            return grid  # final: the refinement could only raise what already fails
        return replace(grid, passed=False, final=False, reason=(
            f"passes on the grid of {psi_count} directions (peak {grid.peak:.2f} N); its maxima "
            "over ψ are not refined yet"))

    return _adams_or_bdf(win, run)


def refine(robot: RobotParams, chamfer: Chamfer, limits: Limits, profile: Profile,
           grid: Verification, *, stop_at_failure: bool = False,
           failed_grid: bool = False) -> Verification:
    """Complete a provisional ``verify(..., grid_only=True)`` of the same ``profile``: refine
    its maxima over ψ and give the verdict. (A final verification is returned as it is.)

    ``stop_at_failure``: stop refining after the first round that finds a peak or a bore
    bound over the limit (the verdict, for a search that needs only that; the reported peak
    is then a lower bound of the refined one, and its direction located to that round's
    spacing).

    ``failed_grid``: ``grid`` is a grid-only verification that failed (final, not refined):
    refine it too, to locate its maxima as :func:`verify` would, without simulating the grid
    again. (Not for a whole verification: its maxima are refined already.)"""
    if grid.final and not failed_grid:
        return grid
    lin, win = _setup(robot, chamfer, limits, profile, grid.tolerance)
    # the grid's method: Adams, or BDF where Adams failed on the grid
    return _adams_or_bdf(replace(win, method=grid.integration), lambda w: _refined(
        robot, chamfer, limits, profile, lin, w, grid, grid.limit if stop_at_failure else math.inf))


def _refined(robot: RobotParams, chamfer: Chamfer, limits: Limits, profile: Profile,
             lin: Linearization, win: _Windows, grid: Verification,
             stop_above: float = math.inf) -> Verification:
    """The grid's verification with every significant maximum over ψ refined."""
    psi, pk, bore, window = _refine(robot, chamfer, lin, profile, win, grid.psi,
                                    grid.peak_contact_force, grid.grid_bore_bound, stop_above)
    horizon = max(grid.horizon, win.horizon(window))
    return _verdict(chamfer, limits, profile, win, grid.tolerance, grid.psi,
                    grid.peak_contact_force, grid.peak_time, grid.grid_bore_bound, horizon,
                    psi, pk, bore)


def _verdict(chamfer: Chamfer, limits: Limits, profile: Profile, win: _Windows,
             tolerance: float, psis: np.ndarray, peaks: np.ndarray, times: np.ndarray,
             bores: np.ndarray, horizon: float, refined_psi: np.ndarray,
             refined_peak: np.ndarray, refined_bore: np.ndarray) -> Verification:
    """The verification of simulated peaks and bore bounds (grid, per ψ, and refined)."""
    all_bore = np.concatenate([bores, refined_bore])
    bore_worst = int(np.argmax(all_bore))
    bore_bound = float(all_bore[bore_worst])
    bound = limits.max_contact_force
    limit = bound * (1 + tolerance)
    t_end = profile.crossing_time(chamfer.end_depth)
    reached_depth = win.in_bore and profile.z[-1] >= chamfer.insertion_depth * (1 - 1e-9)
    all_psi = np.concatenate([psis, refined_psi])
    all_peak = np.concatenate([peaks, refined_peak])
    worst = int(np.argmax(all_peak))
    peak = float(all_peak[worst])
    if not np.all(np.isfinite(all_peak)):
        passed, reason = False, "the simulation produced non-finite forces"
    elif not reached_depth:
        passed, reason = False, (
            "the profile stops in the chamfer" if not win.in_bore else
            f"the profile does not reach the seated depth {chamfer.insertion_depth:.4g} m")
    elif win.deepest > chamfer.insertion_depth + VERIFY_SEATED_OVERSHOOT:
        # the bore model has no bottom: what the peg does there is not verified
        passed, reason = False, (
            f"the profile goes {(win.deepest - chamfer.insertion_depth) * 1e6:.4g} µm past the "
            f"seated depth {chamfer.insertion_depth:.4g} m (into the hole's bottom)")
    elif peak > limit:
        passed, reason = False, (f"peak {peak:.2f} N at ψ = {math.degrees(all_psi[worst]):.1f}° "
                                 f"exceeds {limit:.2f} N")
    elif bore_bound > limit:
        passed, reason = False, (
            f"in the bore the arm may ring against the wall: the bound from its energy is "
            f"{bore_bound:.2f} N > {limit:.2f} N at ψ = {math.degrees(all_psi[bore_worst]):.1f}°")
    else:
        passed, reason = True, (
            f"peak {peak:.2f} N at ψ = {math.degrees(all_psi[worst]):.1f}° within {limit:.2f} N; "
            f"from the bore's entry at {win.bore_start:.4g} s the wall force is proven below "
            f"{bore_bound:.2f} N for all time")
        if win.damped and horizon > win.bore_start and \
                bore_bound > VERIFY_DAMPED_SAMPLED_SHARE * limit:
            reason += (
                " at every direction simulated; a damped bore's wall force has teeth over ψ "
                "narrower than the directions' spacing, and this close to the limit one may "
                "exceed it between them (docs/contact.md, 'Between the sampled directions')")
    return Verification(
        psi=psis, peak_contact_force=peaks, peak_time=times, peak=peak,
        worst_psi=float(all_psi[worst]), force_bound=bound, tolerance=tolerance,
        horizon=horizon,
        reached_end=t_end is not None, reached_depth=bool(reached_depth),
        chamfer_time=float(t_end if t_end is not None else profile.duration),
        bore_bound=bore_bound, grid_bore_bound=bores, bore_worst_psi=float(all_psi[bore_worst]),
        bore_entry=win.bore_start if win.in_bore else math.inf,
        sample_spacing=win.sample_spacing, integration=win.method, geometry=chamfer.geometry,
        passed=passed, reason=reason, refined_psi=refined_psi, refined_peak=refined_peak,
    )


def _refine(robot: RobotParams, chamfer: Chamfer, lin: Linearization, profile: Profile,
            win: _Windows, psis: np.ndarray, peaks: np.ndarray, bores: np.ndarray,
            stop_above: float = math.inf
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Locate each significant maximum over ψ of the peak force and of the bore bound: every
    local maximum of either within VERIFY_REFINE_SHARE of its own largest, to the resolution
    in ψ and to VERIFY_REFINE_VALUE_RTOL in value.

    A round simulates directions spread over the bracket around every tracked maximum (one
    grid spacing a side at first). Every local maximum among a bracket's samples becomes a
    tracked maximum of the next round, whose bracket is the new spacing a side: at a stiff
    contact the bore bound over ψ is a sawtooth whose teeth are narrower than the grid (1e8
    N/m: 0.5° wide at 90 %, 6° apart), and following only the best sample of each bracket
    settled on the wrong tooth, up to 1.4 % under the maximum. Maxima that can no longer
    overtake the largest of their kind are dropped. A maximum is located when its bracket is
    within the resolution and its samples either side are within VERIFY_REFINE_VALUE_RTOL of
    it: a steep tooth's top lies between samples 0.1° apart and up to 0.3 % above the
    better one (measured at 1e8 N/m). After the first round, a round of three directions
    about each interior maximum's parabola vertex (:func:`_vertex_round`) locates the smooth
    ones at once; not where bore windows were simulated (a damped arm), whose teeth over ψ
    only the ordinary rounds' scans come across (a located maximum forgoes the second round's
    finer scan of its bracket). Returns the directions, their peak forces and bore
    bounds, and whether a bore window was simulated. A round that finds a value over
    ``stop_above`` (N) is the last.
    """
    out_psi: list[np.ndarray] = []
    out_peak: list[np.ndarray] = []
    out_bore: list[np.ndarray] = []
    empty = np.zeros(0)
    if psis.size < 3 or not np.all(np.isfinite(peaks)):
        return empty, empty, empty, 0
    # tracks: (kind, grid index); kind 0 follows the peak force, 1 the bore bound
    tracks = [(kind, k) for kind, values in ((0, peaks), (1, bores))
              if np.all(np.isfinite(values)) and np.max(values) > 0
              for k in _local_maxima(values) if values[k] >= VERIFY_REFINE_SHARE * values.max()]
    if not tracks:
        return empty, empty, empty, 0
    kinds = np.array([kind for kind, _ in tracks])
    best_psi = psis[[k for _, k in tracks]].astype(float)
    best_val = np.where(kinds == 0, peaks[[k for _, k in tracks]],
                        bores[[k for _, k in tracks]]).astype(float)
    tops = np.array([np.max(v) if np.all(np.isfinite(v)) else 0.0 for v in (peaks, bores)])
    half = grid_half = 2 * math.pi / psis.size  # bracket half-width: one grid spacing a side
    # first round: VERIFY_REFINE_FIRST_SPACING across the whole bracket (the peak over ψ can
    # have several humps between grid points); then VERIFY_REFINE_POINTS per round. Both even:
    # the bracket's centre (its best so far) is not simulated again.
    count = max(VERIFY_REFINE_POINTS, math.ceil(2 * half / VERIFY_REFINE_FIRST_SPACING))
    count += count % 2
    windows = 0

    def simulated(trial: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
        """Peaks, bore bounds and windows of ``trial``'s directions, kept for the output."""
        nonlocal windows
        pk, _, bd, window = _simulate(robot, chamfer, lin, profile, win, trial)
        windows = max(windows, window)
        out_psi.append(trial)
        out_peak.append(pk)
        out_bore.append(bd)
        return pk, bd, window

    vertex_round = True
    # Every track left is not located yet (located ones are dropped below). A jump over ψ (a
    # contact that is lost from one direction to the next) keeps its spread at any spacing:
    # below VERIFY_REFINE_FLOOR the best sample is what is reported.
    while kinds.size and half > VERIFY_REFINE_FLOOR:
        offsets = np.linspace(-half, half, count + 2)[1:-1]
        wanted = np.mod(best_psi[:, None] + offsets[None, :], 2 * math.pi)
        # a peak's and a bore bound's maximum often share a direction: simulate it once
        trial, where = np.unique(wanted, return_inverse=True)
        pk, bd, _ = simulated(trial)
        where = where.reshape(wanted.shape)
        value = np.where(kinds[:, None] == 0, pk[where], bd[where])
        if not np.all(value <= stop_above):
            break
        # each bracket's samples in order, its best so far at the centre (offset 0)
        centre = np.searchsorted(offsets, 0.0)
        vals = np.insert(value, centre, best_val, axis=1)
        at = np.insert(wanted, centre, best_psi, axis=1)
        lower = np.full((kinds.size, 1), -np.inf)
        left = np.concatenate([lower, vals[:, :-1]], axis=1)
        right = np.concatenate([vals[:, 1:], lower], axis=1)
        row, col = np.nonzero((vals >= left) & (vals > right))  # a plateau's last sample
        best = vals[row, col] == vals.max(axis=1)[row]  # the bracket's best (ties included)
        # A maximum's samples either side bound how much higher it may be between them. At a
        # bracket's edge the far side is unsampled this round: the inner one estimates it,
        # and a maximum there is never located.
        edge = (col == 0) | (col == vals.shape[1] - 1)
        lft, rgt = left[row, col], right[row, col]  # at an edge, one of them is -inf
        side = np.where(edge, np.maximum(lft, rgt), np.minimum(lft, rgt))
        half = offsets[1] - offsets[0]
        count = VERIFY_REFINE_POINTS
        kinds, best_psi, best_val = kinds[row], at[row, col], vals[row, col]
        spread = best_val - side  # how far a track's best may be under its maximum
        # the best sample's neighbours' distances, for the vertex round (the centre's are half
        # a spacing from it; at an edge one neighbour's value is -inf and the round skips it)
        off = np.insert(offsets, centre, 0.0)
        gap_l = off[col] - off[np.maximum(col - 1, 0)]
        gap_r = off[np.minimum(col + 1, off.size - 1)] - off[col]
        np.maximum.at(tops, kinds, best_val)
        # The same maximum found from two brackets is tracked once: its highest sample, a
        # bracket's best if either was (bins of the new spacing, around the circle).
        bins = np.round(best_psi / half).astype(int) % max(1, round(2 * math.pi / half))
        order = np.lexsort((-best_val, bins, kinds))
        kinds, best_psi, best_val, spread, best, edge, bins, lft, rgt, gap_l, gap_r = (
            a[order] for a in (kinds, best_psi, best_val, spread, best, edge, bins, lft, rgt,
                               gap_l, gap_r))
        _, first, group = np.unique(np.stack([kinds, bins]), axis=1, return_index=True,
                                    return_inverse=True)
        any_best = np.zeros(first.size, dtype=bool)
        np.logical_or.at(any_best, group.ravel(), best)
        kinds, best_psi, best_val, spread, edge, lft, rgt, gap_l, gap_r = (
            a[first] for a in (kinds, best_psi, best_val, spread, edge, lft, rgt, gap_l, gap_r))
        best = any_best
        # A maximum cannot overtake the largest of its kind from further below than the share
        # rule allows a grid cell to hide, scaled down linearly (a cusp, not a parabola) to
        # the new bracket: 10 % over one grid cell is 1.8 % over 0.18 of it.
        top = tops[kinds.astype(np.intp)]
        keep = best_val + spread >= (1 - (1 - VERIFY_REFINE_SHARE) * half / grid_half) * top
        # and one located already is done
        keep &= (half > VERIFY_REFINE_RESOLUTION) | edge | \
            (spread > VERIFY_REFINE_VALUE_RTOL * best_val)
        # each bracket's best goes on (as a single track would), and the
        # VERIFY_REFINE_EXTRA_TRACKS most promising other maxima
        extra = np.flatnonzero(keep & ~best)
        extra = extra[np.argsort(-(best_val + spread)[extra] / top[extra],
                                 kind="stable")][:VERIFY_REFINE_EXTRA_TRACKS]
        keep = np.union1d(np.flatnonzero(keep & best), extra)
        kinds, best_psi, best_val, lft, rgt, gap_l, gap_r = (
            a[keep] for a in (kinds, best_psi, best_val, lft, rgt, gap_l, gap_r))
        if vertex_round:  # once, after the first round's scan of the whole bracket
            vertex_round = False
            # Not where bore windows were simulated (a damped arm, or an entry certificate
            # over the windows' floor): the wall force they simulate has teeth over ψ ~0.3°
            # wide, which only the ordinary rounds' scans can come across, a peak track's
            # bracket as well as a bore track's. (A located track also forgoes the second
            # round's 0.26° scan of its ±0.9° bracket: structure narrower than the first
            # round's spacing right beside a smooth maximum is not looked for.)
            done = None if windows else _vertex_round(
                simulated, kinds, best_psi, best_val, lft, rgt, gap_l, gap_r, stop_above)
            if done is None:
                continue
            located, best_psi, best_val, over = done
            if over:
                break
            np.maximum.at(tops, kinds, best_val)
            kinds, best_psi, best_val = kinds[~located], best_psi[~located], best_val[~located]
    return (np.concatenate(out_psi), np.concatenate(out_peak), np.concatenate(out_bore),
            windows)


def _vertex_round(simulate: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray, int]],
                  kinds: np.ndarray, best_psi: np.ndarray, best_val: np.ndarray,
                  lft: np.ndarray, rgt: np.ndarray, gap_l: np.ndarray, gap_r: np.ndarray,
                  stop_above: float
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, bool] | None:
    """One round aimed at each interior maximum's parabola vertex (what :func:`_refine` runs
    once, after its first round).

    For every track whose best sample has both neighbours, ``gap_l`` and ``gap_r`` (rad) from
    it, with finite values ``lft``, ``rgt``, three directions VERIFY_REFINE_VERTEX_STEP apart
    around the vertex of the parabola through the three samples are simulated. A track is
    located when the highest of its six samples has both neighbours within
    VERIFY_REFINE_RESOLUTION and within VERIFY_REFINE_VALUE_RTOL of it: the rule the ordinary
    rounds locate by, which a smooth maximum then meets in one round of three directions
    instead of two of six (its bracket 0.9° → 0.26° → 0.07°). A tooth narrower than the
    parabola does not meet it and goes on as before: a track not located keeps its bracket,
    centred on its best sample so far. Where its own directions simulate bore windows, it
    locates none (see :func:`_refine`).

    ``simulate`` gives the peaks, bore bounds and bore windows of given directions (rad).
    Returns None where no track is interior; else which tracks are located, every track's
    best direction and value, and whether a value exceeds ``stop_above``.
    """
    inner = np.isfinite(lft) & np.isfinite(rgt)
    if not np.any(inner):
        return None
    left, mid, right = lft[inner], best_val[inner], rgt[inner]
    dl, dr = gap_l[inner], gap_r[inner]
    # f(x) = mid + a x + c x² through (−dl, left), (0, mid), (dr, right); c < 0 as mid is
    # above right and not below left (or a plateau: c = 0, no vertex, probe at the best)
    c = ((right - mid) * dl - (mid - left) * dr) / (dl * dr * (dl + dr))
    a = (mid - left + c * dl**2) / dl
    vertex = np.where(c < 0, np.clip(-a / (2 * np.where(c < 0, c, -1.0)), -dl, dr), 0.0)
    step = VERIFY_REFINE_VERTEX_STEP
    # a vertex on the best sample itself: half a step aside, so that no probe repeats it
    vertex = np.where(np.abs(vertex) < 1e-3 * step, 0.5 * step, vertex)
    probe = vertex[:, None] + np.array([-step, 0.0, step])[None, :]  # offsets from the best
    trial, where = np.unique(np.mod(best_psi[inner, None] + probe, 2 * math.pi),
                             return_inverse=True)
    pk, bd, window = simulate(trial)
    where = where.reshape(probe.shape)
    value = np.where(kinds[inner, None] == 0, pk[where], bd[where])
    over = not np.all(value <= stop_above)
    # each track's six samples in order of direction: the last round's three and the probes
    at = np.concatenate([np.stack([-dl, np.zeros(mid.size), dr], axis=1), probe], axis=1)
    vals = np.concatenate([np.stack([left, mid, right], axis=1), value], axis=1)
    order = np.argsort(at, axis=1, kind="stable")
    at, vals = np.take_along_axis(at, order, 1), np.take_along_axis(vals, order, 1)
    top = np.argmax(vals, axis=1)
    rows = np.arange(top.size)
    interior = (top > 0) & (top < vals.shape[1] - 1)
    lo, hi = np.maximum(top - 1, 0), np.minimum(top + 1, vals.shape[1] - 1)
    reach = VERIFY_REFINE_RESOLUTION * (1 + 1e-9)
    near = (at[rows, top] - at[rows, lo] <= reach) & (at[rows, hi] - at[rows, top] <= reach)
    best = vals[rows, top]
    flat = np.minimum(vals[rows, lo], vals[rows, hi]) >= best - VERIFY_REFINE_VALUE_RTOL * best
    located = np.zeros(kinds.size, dtype=bool)
    located[inner] = interior & near & flat & (window == 0)
    new_psi, new_val = best_psi.copy(), best_val.copy()
    new_psi[inner] = np.mod(best_psi[inner] + at[rows, top], 2 * math.pi)
    new_val[inner] = best
    return located, new_psi, new_val, over


__all__ = ["INTEGRATION_METHODS", "MAX_FORCE_TOLERANCE", "History", "Verification",
           "chamfer_vector", "chunk_count", "contact_force_expr", "force_histories",
           "grid_count", "peak_forces", "prepare", "refine", "verify"]
