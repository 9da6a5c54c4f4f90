"""The planner on the servo samples: (z, ż, z̈) at every servo period, by sequential QP.

The cell runs a servo-sampled plan as the quintic Hermite through its (z, ż, z̈) samples
(docs/execution.md), so the variables here are those samples: nothing finer than the servo
period is planned that the cell would lose, and nothing the cell runs is left out. (Until
issue 29's second stop the variables were one jerk per period, a cubic per period: one degree
of freedom where the samples have three, and plans 4-60 % slower than the NLP's on six of
seven benchmark rows.) The model is :class:`solver.planning_model.PlanningModel` (the arm
linearised about θ0, discretised exactly, under the verifier's own contact law): one
simulation of every planning direction gives the normal forces at every sub-step node, the
lateral energy at the end and their sensitivities to every sample.

For a fixed number of periods n, :func:`deepest` finds the motion from rest that gets deepest
by the end, up to the chamfer's corner, with

* N_j(t) <= the working force bound at every node of every planning direction ψ_j,
* E_j(n·P) <= cap_j, the bore's energy caps (:func:`solver.plan.energy_cap`), which the
  certificate needs the horizon to end past the corner for,
* ż <= v_max and |z̈| <= a_max over the whole of every period (through the Bernstein
  coefficients of the quintic's derivatives, :func:`hermite_bernstein`), |Δz̈| <= j_max·P per
  period (the execution contract's jerk), 0 <= ż at the samples (downwards only: the run to
  the seated depth starts from the horizon's end), z̈ = 0 at the end.

Each iteration solves one dense QP (CasADi's DAQP interface) on the linearised force and
energy rows that a step within the trust region can reach, with an elastic variable on those
rows (an ℓ∞ penalty, as in Sℓ1QP), so that a start over the bound or a cap still has steps; the
z axis's rows are linear and held exactly (the start is projected onto them), and the end is
at z̈ = 0, as the NLP's horizon ends (the run to rest then starts within the speed limit). Its
Hessian is the Gauss-Newton curvature of the energy rows weighted by their last multipliers:
the energy is quadratic in the arm's state, and without that term the iterates creep along
the curved cap with a shrinking radius (measured on the default arm: 39 iterations stalled at
0.977 of the corner without it, 11 to the corner with it). Steps are accepted on the merit
−depth + weight · violation by the ratio of actual to predicted change (a trust-region
method).

:func:`fewest_periods` searches n: feasibility is monotone in n (waiting at rest is always
allowed), so the fewest periods that reach the corner is the servo-sampled minimum time,
searched down from a guess one period at a time with each solve started from the last
(time-dilated onto the new grid), or cold where that start does not reach the corner.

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
    SERVO_ENERGY_TOLERANCE,
    SERVO_EXPAND_RATIO,
    SERVO_EXPAND_REACH,
    SERVO_GROWTH,
    SERVO_MAX_ITERATIONS,
    SERVO_MAX_PERIODS,
    SERVO_MAX_SENSITIVITY_BYTES,
    SERVO_MERIT_WEIGHT,
    SERVO_POLISH_EXTRA,
    SERVO_POLISH_ITERATIONS,
    SERVO_POLISH_ROUNDS,
    SERVO_PROBE_ITERATIONS,
    SERVO_QP_CACHE,
    SERVO_QP_PRIMAL_TOL,
    SERVO_QP_ROW_BUCKET,
    SERVO_REGULARISATION,
    SERVO_ROW_AIM,
    SERVO_ROW_NEIGHBOURS,
    SERVO_ROW_REACH,
    SERVO_ROW_TOLERANCE,
    SERVO_TOLERANCE,
    SERVO_TRUST_GROWTH,
    SERVO_TRUST_MAX,
    SERVO_TRUST_MIN,
    SERVO_TRUST_RADIUS,
    SERVO_TRUST_SHRINK,
    SERVO_WARM_STEPS,
)
from solver.errors import InvalidParameter
from solver.planning_model import PlanningModel, Prediction, sample_maps
from solver.profile import QUINTIC, Profile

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
    samples : (n + 1, 3) m, m/s, m/s²
        (z, ż, z̈) at the servo samples 0, P, ..., n·P, from rest; the motion is their quintic
        Hermite.
    reached : bool
        Whether the end is at the corner (within SERVO_TOLERANCE), the axis rows hold (within
        SERVO_TOLERANCE) and the model's force rows within SERVO_ROW_TOLERANCE, its energy
        rows within SERVO_ENERGY_TOLERANCE.
    depth : m
        z at the end (at most the corner).
    violation : float
        Largest relative excess over a force bound, energy cap or axis limit (0 if none).
    iterations, evaluations : int
        QPs solved and model simulations run.
    solve_time : s
    prediction : Prediction
        The model's forces and energy along the final samples.
    """

    samples: np.ndarray
    reached: bool
    depth: float
    violation: float
    iterations: int
    evaluations: int
    solve_time: float
    prediction: Prediction

    @property
    def periods(self) -> int:
        return int(self.samples.shape[0] - 1)


def _qp(variables: int, rows: int) -> ca.Function:
    """A dense DAQP QP of this size, built once (its sparsity is all that is fixed).

    DAQP (a dual active-set method for dense, strictly convex QPs) solved the default plan's
    93 QPs in 1.6-1.9 s where qpOASES took 6.1-6.2 s, with the same steps to 1e-7 at its
    primal tolerance SERVO_QP_PRIMAL_TOL (at DAQP's default a row came out 6e-4 over). The
    Hessian must be positive definite: the elastic variable carries the regularisation too.

    The build runs with file descriptor 1 on /dev/null: the service's stdout is one JSON line
    per event, and a QP library that prints a banner when an instance is built (qpOASES did,
    whatever its print level) must not write there. Another thread's write in those
    milliseconds would be lost with it.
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
                qp = ca.conic("servo_qp", "daqp", {"h": h, "a": a},
                              {"error_on_fail": False,
                               "daqp": {"primal_tol": SERVO_QP_PRIMAL_TOL}})
                sys.stdout.flush()  # what Python buffered goes to /dev/null too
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


def _near_maxima(force: np.ndarray) -> np.ndarray:
    """(m, N) bool: nodes within SERVO_ROW_NEIGHBOURS of a local maximum in time of their
    row (a plateau's nodes all count). Between maxima a row's force is lower on both sides,
    so a step that keeps every maximum and its neighbours under the bound keeps the others
    unless it moves a maximum further than that: the step's ratio test then rejects it."""
    up = np.ones(force.shape, dtype=bool)
    up[:, 1:] = force[:, 1:] >= force[:, :-1]
    down = np.ones(force.shape, dtype=bool)
    down[:, :-1] = force[:, :-1] >= force[:, 1:]
    peak = up & down
    out = peak.copy()
    for shift in range(1, SERVO_ROW_NEIGHBOURS + 1):
        out[:, shift:] |= peak[:, :-shift]
        out[:, :-shift] |= peak[:, shift:]
    return out


def hermite_bernstein(period: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """ż, z̈ and the jerk of one period's quintic Hermite in Bernstein form, as rows over the
    period's two end samples s = (z₀, ż₀, z̈₀, z₁, ż₁, z̈₁) in SI.

    Returns (5 x 6, 4 x 6, 3 x 6): row k of each times s is the k-th Bernstein coefficient of
    ż (a quartic in σ = t/P), z̈ (a cubic) and the jerk (a quadratic). A polynomial on [0, 1]
    lies in the hull of its Bernstein coefficients, so bounds on them bound the derivative
    over the whole period, not only at the samples (the first and last coefficients are the
    values at the samples themselves).
    """
    unit = np.array([1.0, period, period**2, 1.0, period, period**2])
    mono = QUINTIC.T * unit[None, :]  # (6 powers, 6 samples): z(σ) = Σ_i mono[i] · s σ^i
    out = []
    for order in (1, 2, 3):
        degree = 5 - order
        deriv = np.array([math.perm(i + order, order) * mono[i + order]
                          for i in range(degree + 1)]) / period**order
        convert = np.array([[math.comb(k, i) / math.comb(degree, i) if i <= k else 0.0
                             for i in range(degree + 1)] for k in range(degree + 1)])
        out.append(convert @ deriv)
    return out[0], out[1], out[2]


def dilated_start(samples: np.ndarray, periods: int, period: float, depth: float
                  ) -> np.ndarray:
    """``samples`` (the old grid's, (n + 1, 3) in m, m/s, m/s²) run on ``periods`` periods
    instead, scaled to end at ``depth`` (m): the same path slower or faster, a start for a
    neighbouring n. Shape (periods + 1, 3)."""
    samples = np.asarray(samples, dtype=float)
    if samples.ndim != 2 or samples.shape[0] < 2 or samples.shape[1] != 3 or \
            not np.all(np.isfinite(samples)):
        raise InvalidParameter("samples must be finite, shape (n + 1, 3), n >= 1",
                               field="samples")
    old = samples.shape[0] - 1
    factor = old / periods  # new time t runs the old path at t · factor
    path = Profile(np.arange(old + 1) * period, samples[:, 0] - samples[0, 0], samples[:, 1],
                   samples[:, 2])
    z, v, a = path.evaluate(np.arange(periods + 1) * period * factor)
    out = np.stack([z, v * factor, a * factor**2], axis=1)
    out[0] = 0.0
    out[-1, 2] = 0.0  # the horizon ends at z̈ = 0
    end = float(out[-1, 0])
    return out * (depth / end) if end > 0 else out


def rest_to_speed(periods: int, period: float, depth: float) -> np.ndarray:
    """A cold start: up to the constant speed that reaches ``depth`` (m) at the end, in two
    periods of constant jerk, then held. Samples, shape (periods + 1, 3)."""
    if periods < 3:
        raise InvalidParameter("periods must be at least 3", field="periods")
    speed = depth / ((periods - 1) * period)
    jerk = np.zeros(periods)
    jerk[0], jerk[1] = speed / period**2, -speed / period**2
    return sample_maps(periods, period) @ jerk


def deepest(model: PlanningModel, psi: np.ndarray, start: np.ndarray, corner: float,
            force_bound: float, caps: np.ndarray, axis: ZLimits, *,
            max_iterations: int = SERVO_MAX_ITERATIONS, early: int | None = None
            ) -> ServoSolution:
    """The deepest motion (up to ``corner``) in ``start.shape[0] - 1`` servo periods (see
    module doc); with ``early``, the motion that ends at the corner and is deepest at sample
    ``early`` (a polish: what brings a shallower depth, the chamfer's end, sooner).

    Parameters
    ----------
    model : PlanningModel
    psi : (m,) rad
        Planning directions.
    start : (n + 1, 3) m, m/s, m/s²
        Starting samples (z, ż, z̈) at 0, P, ..., n·P; n is the number of periods. The first
        is the rest at first contact whatever it says.
    corner : m
        Depth the horizon must end at (past the chamfer's corner).
    force_bound : N
    caps : (m,) J
        Energy cap per direction at the end.
    axis : ZLimits
    early : int, optional
        1 <= early < n: the end is held at the corner (``start`` should reach it) and z at
        sample ``early`` is maximised instead.
    """
    t0 = time.perf_counter()
    psi = np.atleast_1d(np.asarray(psi, dtype=float))
    caps = np.asarray(caps, dtype=float)
    start = np.asarray(start, dtype=float)
    m = psi.size
    if caps.shape != (m,) or not np.all(caps > 0):
        raise InvalidParameter("caps must be positive, shape (m,) like psi", field="caps")
    if not (math.isfinite(corner) and corner > 0):
        raise InvalidParameter("corner must be positive and finite", field="corner")
    if not (math.isfinite(force_bound) and force_bound > 0):
        raise InvalidParameter("force_bound must be positive and finite", field="force_bound")
    if start.ndim != 2 or start.shape[1] != 3 or \
            not 3 <= start.shape[0] - 1 <= SERVO_MAX_PERIODS or not np.all(np.isfinite(start)):
        raise InvalidParameter(f"start must be finite samples, shape (n + 1, 3), 3 <= n <= "
                               f"{SERVO_MAX_PERIODS}", field="start")
    n = start.shape[0] - 1
    k = 3 * n
    if early is not None and not (isinstance(early, int) and 1 <= early < n):
        raise InvalidParameter(f"early must be an integer in [1, {n - 1}]", field="early")
    lay = _SampleLayout(n, model.sample_period, corner, axis, at_corner=early is not None)
    u = lay.feasible(lay.scaled(start))
    z_row = lay.z_end
    if early is None:
        goal, goal_cap = z_row, 1.0
    else:
        goal, goal_cap = np.zeros(k), np.inf
        goal[3 * (early - 1)] = 1.0
    weight = np.zeros((6, 6))  # the energy's Hessian in the state (y, ẏ)
    weight[:3, :3] = model.arm.stiffness
    weight[3:, 3:] = model.arm.mass

    def violation(pred: Prediction, x: np.ndarray) -> float:
        # the axis rows are linear and the QP keeps them exactly: a machine limit, held
        # strictly; the model's rows within SERVO_ROW_TOLERANCE (see constants)
        return max(0.0, float(pred.normal.max()) / force_bound - 1 - SERVO_ROW_TOLERANCE,
                   float(np.max(pred.energy / caps)) - 1 - SERVO_ENERGY_TOLERANCE,
                   lay.axis_violation(x) - SERVO_TOLERANCE)

    def merit(x: np.ndarray, viol: float) -> float:
        return -min(float(goal @ x), goal_cap) + SERVO_MERIT_WEIGHT * viol

    def simulate(x: np.ndarray, sensitivities: bool = False) -> Prediction:
        return model.simulate_samples(lay.samples(x), psi,
                                      basis=lay.basis if sensitivities else None)

    pred = simulate(u, True)
    evaluations = 1
    viol = violation(pred, u)
    radius = SERVO_TRUST_RADIUS
    multipliers = np.zeros(m)
    iterations = 0
    lin_a, lin_lo, lin_hi = lay.rows, lay.rows_lo, lay.rows_hi
    lin_reach = np.abs(lin_a).sum(axis=1)  # the most a unit step changes each axis row
    for iterations in range(1, max_iterations + 1):  # noqa: B007 (the count is reported)
        budget.check()  # a cancelled job or one past its hard limit stops here
        if budget.overdue():
            break
        assert pred.d_normal is not None and pred.d_energy is not None
        assert pred.d_state is not None
        g_force = pred.d_normal[:, 1:, :].reshape(-1, k) / force_bound
        force = pred.normal[:, 1:].reshape(-1) / force_bound - 1.0
        # only rows a step in the trust region can bring near the bound, and of those the
        # ones at or beside a local maximum in time of their direction's force
        near = (force + np.abs(g_force).sum(axis=1) * radius > -SERVO_ROW_REACH) & \
            _near_maxima(pred.normal[:, 1:]).reshape(-1)
        g_force, force = g_force[near], force[near]
        g_energy = pred.d_energy / caps[:, None]
        energy = pred.energy / caps - 1.0
        nonlinear = force.size + m
        # the axis rows a step within the trust region can reach (the others hold whatever
        # the step: they are linear, so this drops nothing that could bind)
        here = lin_a @ u
        live = (np.minimum(here - lin_lo, lin_hi - here) <= lin_reach * radius)
        rows = nonlinear + int(live.sum())
        bucket = -(-rows // SERVO_QP_ROW_BUCKET) * SERVO_QP_ROW_BUCKET
        a = np.zeros((bucket, k + 1))
        a[:force.size, :k] = g_force
        a[force.size:nonlinear, :k] = g_energy
        a[:nonlinear, k] = -1.0  # the elastic variable
        a[nonlinear:rows, :k] = lin_a[live]
        lba = np.full(bucket, -1.0)  # padding rows 0 <= 1 hold
        uba = np.ones(bucket)
        lba[:nonlinear] = -np.inf
        # the model's rows aim inside their tolerance: within what the merit accepts, with
        # room for the linearisation's error (aimed at the bound itself, a row within the
        # tolerance made the QP pay to fix what the merit accepts, so that no step gained
        # depth: bench 5b case 2 stalled at 0.998 of the corner)
        uba[:force.size] = SERVO_ROW_AIM * SERVO_ROW_TOLERANCE - force
        uba[force.size:nonlinear] = SERVO_ROW_AIM * SERVO_ENERGY_TOLERANCE - energy
        lba[nonlinear:rows] = lin_lo[live] - here[live]
        uba[nonlinear:rows] = lin_hi[live] - here[live]
        hess = np.eye(k + 1) * SERVO_REGULARISATION  # the elastic's too: DAQP needs it
        for j in np.flatnonzero(multipliers > 0):
            st = pred.d_state[j]
            hess[:k, :k] += multipliers[j] / caps[j] * st.T @ weight @ st
        grad = np.concatenate([-goal, [SERVO_MERIT_WEIGHT]])
        lbx = np.concatenate([np.maximum(-radius, lay.lo - u), [0.0]])
        ubx = np.concatenate([np.minimum(radius, lay.hi - u), [np.inf]])
        qp = _qp(k + 1, bucket)
        out = qp(h=hess, g=grad, a=a, lba=lba, uba=uba, lbx=lbx, ubx=ubx)
        if not qp.stats()["success"]:  # its x is not a step: try a smaller region
            radius *= SERVO_TRUST_SHRINK
            if radius < SERVO_TRUST_MIN:
                break
            continue
        x = np.asarray(out["x"]).ravel()
        step, elastic = x[:k], max(float(x[k]), 0.0)
        lam = np.asarray(out["lam_a"]).ravel()[force.size:nonlinear]
        predicted = -float(goal @ step) + SERVO_MERIT_WEIGHT * (elastic - viol)
        length = float(np.max(np.abs(step), initial=0.0))
        if length < SERVO_TRUST_MIN:
            break
        trial = u + step
        trial_pred = simulate(trial)
        evaluations += 1
        trial_viol = violation(trial_pred, trial)
        actual = merit(trial, trial_viol) - merit(u, viol)
        ratio = actual / predicted if predicted < 0 else (1.0 if actual <= 0 else -1.0)
        if ratio > SERVO_ACCEPT_RATIO:
            u, viol = trial, trial_viol
            pred = simulate(u, True)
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
    return ServoSolution(lay.samples(u), reached, depth, viol, iterations, evaluations,
                         time.perf_counter() - t0, pred)


class _SampleLayout:
    """The QP's variables for n periods: the samples 1..n, (z, ż, z̈) each, scaled.

    u[3(k−1) + c] is component c of sample k in units of the corner, the mean speed that
    reaches it over the horizon and that speed per horizon (sample 0 is the rest at first
    contact). Held exactly from the first QP on: ż <= v_max and |z̈| <= a_max through every
    period's Bernstein coefficients (:func:`hermite_bernstein`), so over the whole quintic
    the cell runs, not only at its samples; |Δz̈| <= j_max·P per period (the execution
    contract's jerk: without max_z_jerk, a_max per period); 0 <= ż at the samples (downwards
    only, as before), z <= the corner and z̈ = 0 at the end. With bounds at the samples alone
    the quintic between them is free: an axis of 0.5 m/s² "reached" a corner it needs 13 ms
    for in 3 periods, accelerating at 12 m/s² inside the first.
    """

    def __init__(self, n: int, period: float, corner: float, axis: ZLimits, *,
                 at_corner: bool = False) -> None:
        horizon = n * period
        self.unit = np.array([corner, corner / horizon, corner / horizon**2])
        k = 3 * n
        self.basis = np.zeros((n + 1, 3, k))
        for p in range(1, n + 1):
            for c in range(3):
                self.basis[p, c, 3 * (p - 1) + c] = self.unit[c]
        self.basis.setflags(write=False)
        self.z_end = np.zeros(k)
        self.z_end[k - 3] = 1.0
        inf = np.inf
        lo = np.tile([-inf, 0.0, -axis.acceleration], n) / np.tile(self.unit, n)
        hi = np.tile([inf, axis.velocity, axis.acceleration], n) / np.tile(self.unit, n)
        hi[k - 3] = 1.0  # up to the corner (``at_corner``: at it)
        if at_corner:
            lo[k - 3] = 1.0
        lo[k - 1] = hi[k - 1] = 0.0  # z̈ = 0 at the end, as the NLP's horizon ends
        self.lo, self.hi = lo, hi
        bv, ba, _ = hermite_bernstein(period)
        ends = np.concatenate([self.basis[:-1], self.basis[1:]], axis=1)  # (n, 6, k)
        # the interior coefficients: the first and last are the samples, bounded above
        speed = np.einsum("ri,pik->prk", bv[1:-1], ends).reshape(-1, k)
        accel = np.einsum("ri,pik->prk", ba[1:-1], ends).reshape(-1, k)
        # the jerk as the execution contract states it: the change of z̈ over a period (the
        # NLP's executed plans, quintics through samples of jerk-limited cubics, reach 2.2-3.2
        # times the limit in their jerk's Bernstein hull; held to that hull, the servo plan
        # of bench 5b case 2 took 34 periods to the corner, the NLP's 32)
        jerk = ends[:, 5] - ends[:, 2]
        self.rows = np.vstack([speed, accel, jerk])
        v, a, j = axis.velocity, axis.acceleration, axis.jerk * period
        self.rows_lo = np.concatenate([np.full(speed.shape[0], -v),
                                       np.full(accel.shape[0], -a), np.full(jerk.shape[0], -j)])
        self.rows_hi = -self.rows_lo
        # a bound's excess in u, relative to its limit
        self._bound_scale = np.tile(self.unit / [corner, axis.velocity, axis.acceleration], n)

    def scaled(self, samples: np.ndarray) -> np.ndarray:
        return (samples[1:] / self.unit).ravel()

    def samples(self, u: np.ndarray) -> np.ndarray:
        """The samples (n + 1, 3) of u: the rest at first contact, then u in SI."""
        return np.vstack([np.zeros((1, 3)), u.reshape(-1, 3) * self.unit])

    def axis_violation(self, u: np.ndarray) -> float:
        """Largest excess over an axis row or bound, relative to its limit."""
        here = self.rows @ u
        rows = np.maximum(self.rows_lo - here, here - self.rows_hi) / self.rows_hi
        bounds = np.maximum(self.lo - u, u - self.hi) * self._bound_scale
        return max(0.0, float(np.max(rows)), float(np.max(bounds)))

    def feasible(self, u0: np.ndarray) -> np.ndarray:
        """The nearest point to ``u0`` (scaled least squares) that keeps every axis row."""
        if self.axis_violation(u0) == 0.0:
            return u0
        k = u0.size
        qp = _qp(k, self.rows.shape[0])
        out = qp(h=np.eye(k), g=-u0, a=self.rows, lba=self.rows_lo, uba=self.rows_hi,
                 lbx=self.lo, ubx=self.hi)
        return np.asarray(out["x"]).ravel() if qp.stats()["success"] else \
            np.clip(u0, self.lo, self.hi)


def sensitivity_bytes(model: PlanningModel, directions: int, periods: int) -> int:
    """Bytes of one simulation's force sensitivities (the largest array of a QP iteration;
    the QP's constraint matrix is at most as large)."""
    return 8 * directions * (model.q * periods + 1) * 3 * periods


def fitting_periods(model: PlanningModel, directions: int) -> int:
    """The most periods (at least 3) whose sensitivities fit SERVO_MAX_SENSITIVITY_BYTES."""
    n = SERVO_MAX_PERIODS
    while n > 3 and sensitivity_bytes(model, directions, n) > SERVO_MAX_SENSITIVITY_BYTES:
        n -= 1
    return n


class _Search:
    """:func:`deepest` on one problem, its QPs and model simulations counted over calls."""

    def __init__(self, model: PlanningModel, psi: np.ndarray, corner: float,
                 force_bound: float, caps: np.ndarray, axis: ZLimits) -> None:
        self.model, self.psi, self.corner = model, psi, corner
        self.force_bound, self.caps, self.axis = force_bound, caps, axis
        self.iterations = self.evaluations = 0

    def run(self, samples: np.ndarray, cap: int, early: int | None = None) -> ServoSolution:
        sol = deepest(self.model, self.psi, samples, self.corner, self.force_bound, self.caps,
                      self.axis, max_iterations=cap, early=early)
        self.iterations += sol.iterations
        self.evaluations += sol.evaluations
        return sol


def fewest_periods(model: PlanningModel, psi: np.ndarray, corner: float, force_bound: float,
                   caps: np.ndarray, axis: ZLimits, guess: int, start: np.ndarray | None = None
                   ) -> tuple[ServoSolution, int, int]:
    """The fewest servo periods whose deepest motion reaches ``corner``, and that motion.

    Starts at ``guess`` periods (from ``start``'s samples, dilated onto them, then cold if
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
    search = _Search(model, psi, corner, force_bound, caps, axis)
    run = search.run
    most = fitting_periods(model, psi.size)
    n = min(guess, most)
    first = dilated_start(start, n, period, corner) if start is not None \
        else rest_to_speed(n, period, corner)
    # a start that reached the corner before (a neighbour's, the last attempt's) reaches it
    # again within a probe's iterations or needs another period or two: a solve that fails
    # runs to its cap, 60 QPs, 1.5 s on the default arm
    sol = run(first, SERVO_MAX_ITERATIONS if start is None else SERVO_PROBE_ITERATIONS)
    if not sol.reached and start is not None and not budget.overdue():
        # a neighbour's samples can start in a region the QPs do not leave (measured: all
        # joint stiffnesses x1.05 stalled at the neighbour's 26 periods): start cold there
        sol = run(rest_to_speed(n, period, corner), SERVO_PROBE_ITERATIONS)
    steps = 0
    while not sol.reached:
        steps += 1
        # from a start that reached the corner, a period at a time (at most
        # SERVO_WARM_STEPS of them); then, or from rest, SERVO_GROWTH at a time, cold: the
        # given start may be in a region the QPs do not leave
        warm = start is not None and steps <= SERVO_WARM_STEPS
        grown = min(SERVO_MAX_PERIODS,
                    n + 1 if warm else max(n + 1, math.ceil(n * SERVO_GROWTH)))
        if n >= SERVO_MAX_PERIODS or budget.overdue() or grown > most:
            return sol, search.iterations, search.evaluations
        n = grown
        # from the start run slower, not from the failed iterate (which may be far off)
        sol = run(dilated_start(first, n, period, corner) if warm
                  else rest_to_speed(n, period, corner),
                  SERVO_PROBE_ITERATIONS if warm else SERVO_MAX_ITERATIONS)
    best = sol
    while best.periods > 3 and not budget.overdue():
        fewer = best.periods - 1
        probe = run(dilated_start(best.samples, fewer, period, corner), SERVO_PROBE_ITERATIONS)
        if not probe.reached and not budget.overdue():
            # the last motion run faster can start in a basin the QPs do not leave (a cold
            # start reached 33 and 35 periods on bench 5b case 2, where the dilated one
            # stopped at 36): try the cold start too before giving up on fewer periods
            probe = run(rest_to_speed(fewer, period, corner), SERVO_PROBE_ITERATIONS)
        if not probe.reached:
            break
        best = probe
    return best, search.iterations, search.evaluations


def polish(model: PlanningModel, psi: np.ndarray, best: ServoSolution, corner: float,
           force_bound: float, caps: np.ndarray, axis: ZLimits, target: float
           ) -> tuple[ServoSolution, int, int]:
    """``best`` (a motion that reaches ``corner``) polished toward an earlier crossing of
    ``target`` (m, below the corner: the chamfer's end, where a plan's T is read).

    Its end held at the corner, the depth at the last sample before the motion crosses
    ``target`` is maximised (:func:`deepest`'s ``early``), and again from there while the
    crossing comes sooner (at most SERVO_POLISH_ROUNDS). That is done on best's periods and
    on SERVO_POLISH_EXTRA more, and the motion that crosses ``target`` first is returned
    (``best`` if nothing crosses it sooner): the fewest periods decide when the corner is
    reached, and a horizon a period longer can reach the chamfer's end sooner (bench 5b case
    2: 28.11 ms at its fewest 30 periods, 26.13 ms at 31; the NLP's 26.01). Returns (the
    motion, QP iterations, model simulations).
    """
    if not 0 < target < corner:
        raise InvalidParameter("target must be positive and below the corner", field="target")
    period = model.sample_period
    search = _Search(model, psi, corner, force_bound, caps, axis)

    def crossing(sol: ServoSolution) -> float:
        t = Profile(np.arange(sol.periods + 1) * period, sol.samples[:, 0], sol.samples[:, 1],
                    sol.samples[:, 2]).crossing_time(target)
        return math.inf if t is None else t

    def polished(sol: ServoSolution) -> ServoSolution:
        for _ in range(SERVO_POLISH_ROUNDS):
            below = np.flatnonzero(sol.samples[:, 0] < target)
            last = int(below[-1]) if below.size else 0
            if budget.overdue() or not 1 <= last < sol.periods:
                break
            out = search.run(sol.samples, SERVO_POLISH_ITERATIONS, last)
            if not out.reached or crossing(out) >= crossing(sol):
                break
            sol = out
        return sol

    fastest = polished(best)
    for extra in range(1, SERVO_POLISH_EXTRA + 1):
        more = best.periods + extra
        if budget.overdue() or more > fitting_periods(model, psi.size):
            break
        longer = search.run(dilated_start(best.samples, more, period, corner),
                            SERVO_PROBE_ITERATIONS)
        if longer.reached:
            longer = polished(longer)
            if crossing(longer) < crossing(fastest):
                fastest = longer
    return fastest, search.iterations, search.evaluations
