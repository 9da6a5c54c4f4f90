"""The planner on the servo samples: the planning model's jerks per period, by sequential QP.

The cell executes a servo-sampled plan exactly as constant jerk per period (the quintic
Hermite through (z, ż, z̈) samples is the cubic itself, :mod:`solver.axis`), so the variables
here are those jerks and nothing finer than the servo period is planned that the cell would
lose. The model is :class:`solver.planning_model.PlanningModel` (the arm linearised about θ0,
discretised exactly, under the verifier's own contact law): one simulation of every planning
direction gives the normal forces at every sub-step node, the lateral energy at the end and
their forward sensitivities to every jerk.

For a fixed number of periods n, :func:`deepest` finds the motion from rest that gets deepest
by the end, up to the chamfer's corner, with

* N_j(t) <= the working force bound at every node of every planning direction ψ_j,
* E_j(n·P) <= cap_j, the bore's energy caps (:func:`solver.plan.energy_cap`), which the
  certificate needs the horizon to end past the corner for,
* 0 <= ż <= v_max and |z̈| <= a_max at every sample (downwards only: the run to the seated
  depth starts from the horizon's end), |jerk| within its own limit.

Each iteration solves one dense QP (CasADi's qpOASES interface) on the linearised force and
energy rows that a step within the trust region can reach, with an elastic variable on those
rows (an ℓ∞ penalty, as in Sℓ1QP), so that a start over the bound or a cap still has steps; the
z axis's rows are linear and held exactly (the start's jerks are clipped to their limit), and
the end is at z̈ = 0, as the NLP's horizon ends (the run to rest then starts within the speed
limit). Its Hessian is the Gauss-Newton curvature of the energy rows weighted by their last
multipliers: the energy is quadratic in
the arm's state, and without that term the iterates creep along the curved cap with a
shrinking radius (measured on the default arm: 39 iterations stalled at 0.977 of the corner
without it, 11 to the corner with it). Steps are accepted on the merit −depth + weight ·
violation by the ratio of actual to predicted change (a trust-region method).

:func:`fewest_periods` searches n: feasibility is monotone in n (waiting at rest is always
allowed), so the fewest periods that reach the corner is the servo-sampled minimum time,
searched down from a guess one period at a time with each solve started from the last
(time-dilated onto the new grid).

Only numpy and casadi are used; the verifier (:mod:`solver.verify`) judges what comes out.
"""

from __future__ import annotations

import contextlib
import ctypes
import math
import os
import sys
import time
from collections import OrderedDict
from dataclasses import dataclass

import casadi as ca
import numpy as np

from solver import budget
from solver.constants import (
    SERVO_ACCEPT_RATIO,
    SERVO_CONVERGED_GAIN,
    SERVO_EXPAND_RATIO,
    SERVO_EXPAND_REACH,
    SERVO_GROWTH,
    SERVO_MAX_ITERATIONS,
    SERVO_MAX_PERIODS,
    SERVO_MAX_SENSITIVITY_BYTES,
    SERVO_MERIT_WEIGHT,
    SERVO_PROBE_ITERATIONS,
    SERVO_QP_CACHE,
    SERVO_QP_ROW_BUCKET,
    SERVO_REGULARISATION,
    SERVO_ROW_AIM,
    SERVO_ROW_REACH,
    SERVO_ROW_TOLERANCE,
    SERVO_TOLERANCE,
    SERVO_TRUST_GROWTH,
    SERVO_TRUST_MAX,
    SERVO_TRUST_MIN,
    SERVO_TRUST_RADIUS,
    SERVO_TRUST_SHRINK,
)
from solver.errors import InvalidParameter
from solver.planning_model import PlanningModel, Prediction, sample_maps

_QP_CACHE: OrderedDict[tuple[int, int], ca.Function] = OrderedDict()  # LRU, SERVO_QP_CACHE


@dataclass(frozen=True)
class ZLimits:
    """The z axis's limits as the servo planner applies them (SI units)."""

    velocity: float  # m/s, at the samples
    acceleration: float  # m/s², at the samples
    jerk: float  # m/s³, per period


@dataclass(frozen=True)
class ServoSolution:
    """One solve of :func:`deepest` (SI units).

    Attributes
    ----------
    jerk : (n,) m/s³
        Constant jerk of each servo period from rest.
    reached : bool
        Whether the end is at the corner (within SERVO_TOLERANCE), the axis rows hold (within
        SERVO_TOLERANCE) and the model's force and energy rows within SERVO_ROW_TOLERANCE.
    depth : m
        z at the end (at most the corner).
    violation : float
        Largest relative excess over a force bound, energy cap or axis limit (0 if none).
    iterations, evaluations : int
        QPs solved and model simulations run.
    solve_time : s
    prediction : Prediction
        The model's forces and energy along the final jerks.
    """

    jerk: np.ndarray
    reached: bool
    depth: float
    violation: float
    iterations: int
    evaluations: int
    solve_time: float
    prediction: Prediction

    @property
    def periods(self) -> int:
        return int(self.jerk.size)


def _qp(variables: int, rows: int) -> ca.Function:
    """A dense qpOASES QP of this size, built once (its sparsity is all that is fixed).

    qpOASES prints its copyright banner to the process's stdout when an instance is built,
    whatever its print level; the service's stdout is one JSON line per event, so the build
    (once per size and process) runs with file descriptor 1 on /dev/null. Another thread's
    write in those milliseconds would be lost with it.
    """
    key = (variables, rows)
    if key not in _QP_CACHE:
        h = ca.Sparsity.dense(variables, variables)
        a = ca.Sparsity.dense(rows, variables)
        sys.stdout.flush()
        _libc_flush()
        saved = os.dup(1)
        try:
            with open(os.devnull, "w") as null:
                os.dup2(null.fileno(), 1)
                qp = ca.conic("servo_qp", "qpoases", {"h": h, "a": a},
                              {"printLevel": "none", "error_on_fail": False})
                sys.stdout.flush()  # what Python buffered of the banner goes to /dev/null too
                _libc_flush()
        finally:
            os.dup2(saved, 1)
            os.close(saved)
        _QP_CACHE[key] = qp
        while len(_QP_CACHE) > SERVO_QP_CACHE:
            _QP_CACHE.popitem(last=False)
    _QP_CACHE.move_to_end(key)
    return _QP_CACHE[key]


def _libc_flush() -> None:
    """fflush(NULL): C's buffered stdout, where a library's printf waits."""
    with contextlib.suppress(OSError, AttributeError):  # no C library to flush here
        ctypes.CDLL(None).fflush(None)


def dilated_start(jerk: np.ndarray, periods: int, period: float, depth: float) -> np.ndarray:
    """``jerk`` (the old grid's, m/s³) run on ``periods`` periods instead, scaled to end at
    ``depth`` (m): the same path slower or faster, a start for a neighbouring n."""
    jerk = np.asarray(jerk, dtype=float)
    if jerk.ndim != 1 or jerk.size < 1:
        raise InvalidParameter("jerk must be a vector, shape (n,), n >= 1", field="jerk")
    factor = periods / jerk.size
    src = np.minimum(((np.arange(periods) + 0.5) / factor).astype(int), jerk.size - 1)
    out = jerk[src] / factor**3
    end = float(sample_maps(periods, period)[periods, 0] @ out)
    return out * (depth / end) if end > 0 else out


def rest_to_speed(periods: int, period: float, depth: float) -> np.ndarray:
    """A cold start: up to the constant speed that reaches ``depth`` (m) at the end, in two
    periods, then held."""
    if periods < 3:
        raise InvalidParameter("periods must be at least 3", field="periods")
    speed = depth / ((periods - 1) * period)
    jerk = np.zeros(periods)
    jerk[0], jerk[1] = speed / period**2, -speed / period**2
    return jerk


def deepest(model: PlanningModel, psi: np.ndarray, start: np.ndarray, corner: float,
            force_bound: float, caps: np.ndarray, axis: ZLimits, *,
            max_iterations: int = SERVO_MAX_ITERATIONS) -> ServoSolution:
    """The deepest motion (up to ``corner``) in ``start.size`` servo periods (see module doc).

    Parameters
    ----------
    model : PlanningModel
    psi : (m,) rad
        Planning directions.
    start : (n,) m/s³
        Starting jerks; n is the number of periods.
    corner : m
        Depth the horizon must end at (past the chamfer's corner).
    force_bound : N
    caps : (m,) J
        Energy cap per direction at the end.
    axis : ZLimits
    """
    t0 = time.perf_counter()
    psi = np.atleast_1d(np.asarray(psi, dtype=float))
    caps = np.asarray(caps, dtype=float)
    start = np.asarray(start, dtype=float)
    n, m = start.size, psi.size
    if caps.shape != (m,) or not np.all(caps > 0):
        raise InvalidParameter("caps must be positive, shape (m,) like psi", field="caps")
    if not (math.isfinite(corner) and corner > 0):
        raise InvalidParameter("corner must be positive and finite", field="corner")
    if not (math.isfinite(force_bound) and force_bound > 0):
        raise InvalidParameter("force_bound must be positive and finite", field="force_bound")
    if start.ndim != 1 or not 3 <= start.size <= SERVO_MAX_PERIODS or \
            not np.all(np.isfinite(start)):
        raise InvalidParameter(f"start must be finite jerks, shape (n,), 3 <= n <= "
                               f"{SERVO_MAX_PERIODS}", field="start")
    maps = sample_maps(n, model.sample_period)
    scale = 6 * corner / (n * model.sample_period) ** 3  # jerk unit: reaches the corner
    j_box = axis.jerk / scale
    u = np.clip(start / scale, -j_box, j_box)  # a start outside the jerk box would have no step
    z_row = maps[n, 0] * scale / corner
    v_rows = maps[1:, 1] * scale / axis.velocity
    a_rows = maps[1:, 2] * scale / axis.acceleration
    weight = np.zeros((6, 6))  # the energy's Hessian in the state (y, ẏ)
    weight[:3, :3] = model.arm.stiffness
    weight[3:, 3:] = model.arm.mass

    def violation(pred: Prediction, x: np.ndarray) -> float:
        # the axis rows are linear and the QP keeps them exactly: a machine limit, held
        # strictly; the model's rows within SERVO_ROW_TOLERANCE (see constants)
        return max(0.0, float(pred.normal.max()) / force_bound - 1 - SERVO_ROW_TOLERANCE,
                   float(np.max(pred.energy / caps)) - 1 - SERVO_ROW_TOLERANCE,
                   float(np.max(np.abs(v_rows @ x - 0.5), initial=0.0)) - 0.5 - SERVO_TOLERANCE,
                   float(np.max(np.abs(a_rows @ x), initial=0.0)) - 1 - SERVO_TOLERANCE,
                   abs(float(a_rows[-1] @ x)) - SERVO_TOLERANCE)

    def merit(x: np.ndarray, viol: float) -> float:
        return -min(float(z_row @ x), 1.0) + SERVO_MERIT_WEIGHT * viol

    pred = model.simulate(u * scale, psi, sensitivities=True)
    evaluations = 1
    viol = violation(pred, u)
    radius = SERVO_TRUST_RADIUS
    multipliers = np.zeros(m)
    iterations = 0
    for iterations in range(1, max_iterations + 1):  # noqa: B007 (the count is reported)
        budget.check()  # a cancelled job or one past its hard limit stops here
        if budget.overdue():
            break
        assert pred.d_normal is not None and pred.d_energy is not None
        assert pred.d_state is not None
        g_force = pred.d_normal[:, 1:, :].reshape(-1, n) * scale / force_bound
        force = pred.normal[:, 1:].reshape(-1) / force_bound - 1.0
        # only rows a step in the trust region can bring near the bound
        near = force + np.abs(g_force).sum(axis=1) * radius > -SERVO_ROW_REACH
        g_force, force = g_force[near], force[near]
        g_energy = pred.d_energy * scale / caps[:, None]
        energy = pred.energy / caps - 1.0
        nonlinear = force.size + m
        rows = nonlinear + 2 + 2 * n
        bucket = -(-rows // SERVO_QP_ROW_BUCKET) * SERVO_QP_ROW_BUCKET
        a = np.zeros((bucket, n + 1))
        a[:force.size, :n] = g_force
        a[force.size:nonlinear, :n] = g_energy
        a[:nonlinear, n] = -1.0  # the elastic variable
        a[nonlinear, :n] = z_row
        a[nonlinear + 1:nonlinear + 1 + n, :n] = v_rows
        a[nonlinear + 1 + n:rows - 1, :n] = a_rows
        a[rows - 1, :n] = a_rows[-1]  # z̈ = 0 at the end, as the NLP's horizon ends
        lba = np.full(bucket, -1.0)  # padding rows 0 <= 1 hold
        uba = np.ones(bucket)
        lba[:nonlinear + 1] = -np.inf
        # the model's rows aim inside their tolerance: within what the merit accepts, with
        # room for the linearisation's error (aimed at the bound itself, a row within the
        # tolerance made the QP pay to fix what the merit accepts, so that no step gained
        # depth: bench 5b case 2 stalled at 0.998 of the corner)
        uba[:force.size] = SERVO_ROW_AIM * SERVO_ROW_TOLERANCE - force
        uba[force.size:nonlinear] = SERVO_ROW_AIM * SERVO_ROW_TOLERANCE - energy
        uba[nonlinear] = 1.0 - z_row @ u
        lba[nonlinear + 1:nonlinear + 1 + n] = -v_rows @ u  # downwards only: 0 <= ż
        uba[nonlinear + 1:nonlinear + 1 + n] = 1 - v_rows @ u
        lba[nonlinear + 1 + n:rows - 1] = -1 - a_rows @ u
        uba[nonlinear + 1 + n:rows - 1] = 1 - a_rows @ u
        lba[rows - 1] = uba[rows - 1] = -a_rows[-1] @ u
        hess = np.zeros((n + 1, n + 1))
        hess[:n, :n] = np.eye(n) * SERVO_REGULARISATION
        for j in np.flatnonzero(multipliers > 0):
            s = pred.d_state[j] * scale
            hess[:n, :n] += multipliers[j] / caps[j] * s.T @ weight @ s
        grad = np.concatenate([-z_row, [SERVO_MERIT_WEIGHT]])
        lbx = np.concatenate([np.maximum(-radius, -j_box - u), [0.0]])
        ubx = np.concatenate([np.minimum(radius, j_box - u), [np.inf]])
        qp = _qp(n + 1, bucket)
        out = qp(h=hess, g=grad, a=a, lba=lba, uba=uba, lbx=lbx, ubx=ubx)
        if not qp.stats()["success"]:  # its x is not a step: try a smaller region
            radius *= SERVO_TRUST_SHRINK
            if radius < SERVO_TRUST_MIN:
                break
            continue
        x = np.asarray(out["x"]).ravel()
        step, elastic = x[:n], max(float(x[n]), 0.0)
        lam = np.asarray(out["lam_a"]).ravel()[force.size:nonlinear]
        predicted = -float(z_row @ step) + SERVO_MERIT_WEIGHT * (elastic - viol)
        length = float(np.max(np.abs(step), initial=0.0))
        if length < SERVO_TRUST_MIN:
            break
        trial = u + step
        trial_pred = model.simulate(trial * scale, psi)
        evaluations += 1
        trial_viol = violation(trial_pred, trial)
        actual = merit(trial, trial_viol) - merit(u, viol)
        ratio = actual / predicted if predicted < 0 else (1.0 if actual <= 0 else -1.0)
        if ratio > SERVO_ACCEPT_RATIO:
            u, viol = trial, trial_viol
            pred = model.simulate(u * scale, psi, sensitivities=True)
            evaluations += 1
            multipliers = np.maximum(lam, 0.0)
            if ratio > SERVO_EXPAND_RATIO and length > SERVO_EXPAND_REACH * radius:
                radius = min(SERVO_TRUST_GROWTH * radius, SERVO_TRUST_MAX)
            if viol == 0 and -predicted < SERVO_CONVERGED_GAIN:
                break
        else:
            multipliers = np.maximum(multipliers, lam)
            radius = SERVO_TRUST_SHRINK * length
            if radius < SERVO_TRUST_MIN:
                break
    depth = float(z_row @ u) * corner
    reached = viol == 0 and depth >= corner * (1 - SERVO_TOLERANCE)
    return ServoSolution(u * scale, reached, depth, viol, iterations, evaluations,
                         time.perf_counter() - t0, pred)


def sensitivity_bytes(model: PlanningModel, directions: int, periods: int) -> int:
    """Bytes of one simulation's force sensitivities (the largest array of a QP iteration;
    the QP's constraint matrix is at most as large)."""
    return 8 * directions * (model.q * periods + 1) * periods


def fewest_periods(model: PlanningModel, psi: np.ndarray, corner: float, force_bound: float,
                   caps: np.ndarray, axis: ZLimits, guess: int, start: np.ndarray | None = None
                   ) -> tuple[ServoSolution, int, int]:
    """The fewest servo periods whose deepest motion reaches ``corner``, and that motion.

    Starts at ``guess`` periods (from ``start``'s jerks, dilated onto them, then cold if
    that does not reach the corner; or at rest to a constant speed). Up by SERVO_GROWTH
    until a solve reaches the corner, then down one period at a time, each probe started
    from the last success and given SERVO_PROBE_ITERATIONS, until one does not. Returns (the
    solution with the fewest periods that reached the corner, or the last failure if none
    did; QP iterations of all solves; model simulations of all solves).
    """
    if not (isinstance(guess, int) and 3 <= guess <= SERVO_MAX_PERIODS):
        raise InvalidParameter(f"guess must be an integer in [3, {SERVO_MAX_PERIODS}]",
                               field="guess")
    period = model.sample_period
    iterations = evaluations = 0

    def run(n: int, jerk: np.ndarray, cap: int) -> ServoSolution:
        nonlocal iterations, evaluations
        sol = deepest(model, psi, jerk, corner, force_bound, caps, axis, max_iterations=cap)
        iterations += sol.iterations
        evaluations += sol.evaluations
        return sol

    n = guess
    first = dilated_start(start, n, period, corner) if start is not None \
        else rest_to_speed(n, period, corner)
    sol = run(n, first, SERVO_MAX_ITERATIONS)
    if not sol.reached and start is not None and not budget.overdue():
        # a neighbour's jerks can start in a region the QPs do not leave (measured: all
        # joint stiffnesses x1.05 stalled at the neighbour's 26 periods): start cold there
        first = rest_to_speed(n, period, corner)
        sol = run(n, first, SERVO_MAX_ITERATIONS)
    while not sol.reached:
        grown = min(SERVO_MAX_PERIODS, max(n + 1, math.ceil(n * SERVO_GROWTH)))
        if n >= SERVO_MAX_PERIODS or budget.overdue() or \
                sensitivity_bytes(model, psi.size, grown) > SERVO_MAX_SENSITIVITY_BYTES:
            return sol, iterations, evaluations
        n = grown
        # from the first start run slower, not from the failed iterate (which may be far off)
        sol = run(n, dilated_start(first, n, period, corner), SERVO_MAX_ITERATIONS)
    best = sol
    while best.periods > 3 and not budget.overdue():
        probe = run(best.periods - 1,
                    dilated_start(best.jerk, best.periods - 1, period, corner),
                    SERVO_PROBE_ITERATIONS)
        if not probe.reached:
            break
        best = probe
    return best, iterations, evaluations
