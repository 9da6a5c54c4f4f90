"""Plan the fastest verified insertion: scaling, initial guess, NLP solve, sampling, verification.

:func:`plan` is the product's main entry point. It never returns an unverified plan as safe:
every plan is simulated by :func:`solver.verify.verify`; if the check fails the plan is
re-solved with a tightened internal bound, and if that fails too it is returned with status
``"unverified"`` and the reason.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from solver.bounds import (
    LowerBound,
    check_static_feasibility,
    hand_space,
    lower_bound,
)
from solver.constants import (
    NLP_DEFAULT_INTERVALS,
    NLP_DEFAULT_PSI_COUNT,
    NLP_WARM_MEMORY,
    PLAN_EXCHANGE_MIN_GAP,
    PLAN_MAX_ATTEMPTS,
    PLAN_TIGHTEN_MARGIN,
    PLAN_TIME_SCALE_FACTOR,
    VERIFY_PSI_COUNT,
)
from solver.errors import InvalidParameter
from solver.model import linearize
from solver.nlp import BuiltNLP, ProblemData, Shape, get_nlp
from solver.params import Chamfer, Limits, RobotParams
from solver.profile import Profile, servo_samples
from solver.verify import Verification, verify

DEFAULT_SAMPLE_PERIOD = 1e-3  # s


def problem_data(robot: RobotParams, chamfer: Chamfer, limits: Limits, *,
                 sample_period: float, time_scale: float) -> ProblemData:
    """Nondimensionalise one request for the NLP (see :class:`solver.nlp.ProblemData`)."""
    lin = linearize(robot)
    M_H, D_H, K_H = hand_space(lin)
    e = chamfer.misalignment
    reach = robot.link_lengths[0] + robot.link_lengths[1]
    n_max = limits.max_contact_force
    S = np.diag([e, e, e / reach])  # deflection scales (m, m, rad)
    # Row scales: lateral rows by the force bound; the hand-rotation row by its own stiffness,
    # which is ~1000x smaller and would otherwise leave that row near zero.
    W = np.diag([1 / n_max, 1 / n_max, 1 / (K_H[2, 2] * S[2, 2])])
    ts = time_scale
    depth = chamfer.end_depth
    a_max = limits.max_z_acceleration
    j_max = limits.max_z_jerk if limits.max_z_jerk is not None else a_max / sample_period
    return ProblemData(
        A=W @ M_H @ S / ts**2, B=W @ D_H @ S / ts, C=W @ K_H @ S,
        lateral_factor=chamfer.lateral_factor,
        gain=e * chamfer.contact_stiffness * math.sin(chamfer.chamfer_angle) / n_max,
        damping=chamfer.contact_damping / (chamfer.contact_stiffness * ts),
        rho=e / chamfer.radius,
        v_max=limits.max_z_velocity * ts / depth,
        a_max=a_max * ts**2 / depth,
        j_max=j_max * ts**3 / depth,
        jerk_limited=limits.max_z_jerk is not None,
        time_scale=ts,
    )


def _bounds(nlp: BuiltNLP, data: ProblemData) -> tuple[np.ndarray, np.ndarray]:
    lay = nlp.layout
    lbx = np.full(lay.size, -np.inf)
    ubx = np.full(lay.size, np.inf)
    N = nlp.shape.intervals
    h_nom = PLAN_TIME_SCALE_FACTOR / N
    lbx[lay.h], ubx[lay.h] = 1e-3 * h_nom, 50.0 * h_nom
    lbx[lay.z[:, 1]], ubx[lay.z[:, 1]] = -data.v_max, data.v_max
    lbx[lay.z[:, 2]], ubx[lay.z[:, 2]] = -data.a_max, data.a_max
    lbx[lay.jerk], ubx[lay.jerk] = -data.j_max, data.j_max
    lbx[lay.z[0]] = ubx[lay.z[0]] = 0.0  # from rest at first contact
    lbx[lay.z[-1, 0]] = ubx[lay.z[-1, 0]] = 1.0  # Δz_end
    if data.jerk_limited:
        lbx[lay.z[-1, 2]] = ubx[lay.z[-1, 2]] = 0.0  # so extending at constant speed is smooth
    lbx[lay.x_knot[:, 0, :].ravel()] = ubx[lay.x_knot[:, 0, :].ravel()] = 0.0  # arm at rest
    lbx[lay.force.ravel()], ubx[lay.force.ravel()] = 0.0, 1.0  # 0 <= N <= N_max
    return lbx, ubx


def _initial_guess(nlp: BuiltNLP, data: ProblemData, psi: np.ndarray) -> np.ndarray:
    """A smooth rest-to-rest ramp over a slow horizon, the arm quasi-statically following it."""
    lay = nlp.layout
    N = nlp.shape.intervals
    T0 = PLAN_TIME_SCALE_FACTOR
    h = T0 / N
    w = np.zeros(lay.size)
    w[lay.h] = h
    t_knot = np.arange(N + 1) * h
    s = t_knot / T0
    w[lay.z[:, 0]] = s**2 * (3 - 2 * s)
    w[lay.z[:, 1]] = 6 * s * (1 - s) / T0
    w[lay.z[:, 2]] = (6 - 12 * s) / T0**2
    w[lay.jerk] = -12 / T0**3
    u = np.stack([np.cos(psi), np.sin(psi)], axis=1)  # (n, 2)
    for k in range(N):
        for m, tau in enumerate(nlp.tau):
            sc = (k + tau) * h / T0
            zc = sc**2 * (3 - 2 * sc)
            vc = 6 * sc * (1 - sc) / T0
            idx = lay.x_col[:, k, m, :]
            w[idx[:, 0]] = u[:, 0] * zc
            w[idx[:, 1]] = u[:, 1] * zc
            w[idx[:, 3]] = u[:, 0] * vc
            w[idx[:, 4]] = u[:, 1] * vc
    w[lay.force.ravel()] = 0.5
    return w


@dataclass(frozen=True)
class SolverRecord:
    """How the NLP went (status, iterations, timings), like scipy's OdeResult."""

    name: str
    status: str
    success: bool
    iterations: int
    solve_time: float
    build_time: float
    message: str
    attempts: int = 1


@dataclass(frozen=True)
class Plan:
    """A time-sampled insertion plan and how it was verified (SI units).

    Attributes
    ----------
    status : str
        ``"optimal"`` (solved and verified), ``"unverified"`` (solved, failed verification),
        ``"not_converged"`` (the NLP did not converge; the returned profile is its last iterate,
        and it is verified all the same so that nothing unsafe is hidden).
    message : str
        A sentence on the status.
    duration : s
        Time to reach Δz_end (the optimum T, not rounded).
    t, z, z_velocity, z_acceleration : (n,) s, m, m/s, m/s²
        Samples at ``sample_period``; duration rounded up to whole periods; after T the axis
        continues at its final speed (the peg is in the bore).
    predicted_psi : (m,) rad
        Planning directions over [0, π).
    predicted_force : (m, n) N
        Predicted contact force for each planning ψ at the sample times (up to T).
    predicted_deflection : (m, n, 2) m
        Predicted hand deflection (Δx, Δy) in {H0}.
    verification : Verification
    solver : SolverRecord
    lower_bound : LowerBound
    """

    status: str
    message: str
    duration: float
    sample_period: float
    t: np.ndarray
    z: np.ndarray
    z_velocity: np.ndarray
    z_acceleration: np.ndarray
    predicted_psi: np.ndarray
    predicted_force: np.ndarray
    predicted_deflection: np.ndarray
    verification: Verification
    solver: SolverRecord
    lower_bound: LowerBound
    knots: np.ndarray = field(repr=False)
    knot_states: np.ndarray = field(repr=False)
    knot_jerk: np.ndarray = field(repr=False)

    @property
    def profile(self) -> Profile:
        """The sampled profile as the cell runs it."""
        return Profile(self.t, self.z, self.z_velocity, self.z_acceleration)


def _cubic_eval(knots: np.ndarray, states: np.ndarray, jerk: np.ndarray, t: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The exact piecewise-cubic profile (z, ż, z̈) at t; constant speed after the last knot."""
    k = np.clip(np.searchsorted(knots, t, side="right") - 1, 0, jerk.size - 1)
    tau = t - knots[k]
    z0, v0, a0, j = states[k, 0], states[k, 1], states[k, 2], jerk[k]
    z = z0 + v0 * tau + a0 * tau**2 / 2 + j * tau**3 / 6
    v = v0 + a0 * tau + j * tau**2 / 2
    a = a0 + j * tau
    after = t > knots[-1]
    tail = t[after] - knots[-1]
    z[after] = states[-1, 0] + states[-1, 1] * tail
    v[after] = states[-1, 1]
    a[after] = 0.0
    return z, v, a


@dataclass
class _Solution:
    key: np.ndarray  # request's NLP parameters without ψ (nondimensional)
    psi: np.ndarray  # planning directions it ended with
    x: np.ndarray
    lam_g: np.ndarray
    lam_x: np.ndarray


def _copy_slot(nlp: BuiltNLP, sol: _Solution, src: int, dst: int) -> _Solution:
    """Start a newly exchanged-in direction from its nearest neighbour's trajectory."""
    lay = nlp.layout
    x, lam_x = sol.x.copy(), sol.lam_x.copy()
    for idx in (lay.x_col, lay.force):
        x[idx[dst]] = x[idx[src]]
        lam_x[idx[dst]] = lam_x[idx[src]]
    return _Solution(sol.key, sol.psi, x, sol.lam_g, lam_x)


def _angle_gap(a: float, grid: np.ndarray) -> float:
    """Smallest distance (rad) from a to the grid, modulo π (the ψ ↔ ψ + π symmetry)."""
    d = np.mod(a - grid, math.pi)
    return float(np.min(np.minimum(d, math.pi - d)))


class Planner:
    """Holds the built NLP solvers (one pair per shape) and a warm-start memory.

    CasADi solver instances are not safe to call from several threads at once, so a call of
    :meth:`plan` holds the planner's lock while it solves.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._memory: dict[Shape, list[_Solution]] = {}

    def prepare(self, shape: Shape) -> BuiltNLP:
        """Build (or fetch) the solvers for ``shape``."""
        return get_nlp(shape)

    def _nearest(self, shape: Shape, key: np.ndarray) -> _Solution | None:
        memory = self._memory.get(shape, [])
        if not memory:
            return None
        dist = [float(np.linalg.norm((m.key - key) / (np.abs(m.key) + np.abs(key) + 1e-9)))
                for m in memory]
        return memory[int(np.argmin(dist))]

    def _remember(self, shape: Shape, sol: _Solution) -> None:
        memory = self._memory.setdefault(shape, [])
        memory.append(sol)
        del memory[:-NLP_WARM_MEMORY]

    def _solve(self, nlp: BuiltNLP, data: ProblemData, psi: np.ndarray,
               start: _Solution | None) -> tuple[_Solution, SolverRecord]:
        lbx, ubx = _bounds(nlp, data)
        args = {"p": np.concatenate([data.vector(), psi]), "lbx": lbx, "ubx": ubx,
                "lbg": nlp.lbg, "ubg": nlp.ubg}
        if start is not None:
            solver, kind = nlp.warm_solver, "warm"
            args.update(x0=np.clip(start.x, lbx, ubx), lam_g0=start.lam_g, lam_x0=start.lam_x)
        else:
            solver, kind = nlp.solver, "cold"
            args.update(x0=np.clip(_initial_guess(nlp, data, psi), lbx, ubx))
        t0 = time.perf_counter()
        out = solver(**args)
        elapsed = time.perf_counter() - t0
        stats = solver.stats()
        status = str(stats.get("return_status", "unknown"))
        success = bool(stats.get("success", False)) or status == "Solved_To_Acceptable_Level"
        sol = _Solution(data.vector(), psi.copy(), np.array(out["x"]).ravel(),
                        np.array(out["lam_g"]).ravel(), np.array(out["lam_x"]).ravel())
        rec = SolverRecord(name=f"ipopt (mumps, {kind} start)", status=status, success=success,
                           iterations=int(stats.get("iter_count", -1)), solve_time=elapsed,
                           build_time=nlp.build_time, message=status)
        return sol, rec

    def plan(self, robot: RobotParams, chamfer: Chamfer, limits: Limits, *,
             psi_count: int = NLP_DEFAULT_PSI_COUNT, intervals: int = NLP_DEFAULT_INTERVALS,
             sample_period: float = DEFAULT_SAMPLE_PERIOD,
             verify_psi_count: int = VERIFY_PSI_COUNT, warm_start: bool = True) -> Plan:
        """Fastest insertion for one robot, part and limits, verified on ``verify_psi_count`` ψ.

        The force bound must hold for every ψ in [0, 2π), a semi-infinite constraint. It is
        enforced on ``psi_count`` planning directions; when the verifier finds the bound
        exceeded at a ψ between them, that ψ replaces the least-loaded planning direction
        (an exchange method) and the NLP is solved again from the last solution; only a
        violation at a planning direction itself tightens the bound instead.

        Raises
        ------
        InvalidParameter, SingularConfiguration
            Bad numbers or a singular arm.
        SelfLockingChamfer, MisalignmentTooLarge
            Physically impossible requests (diagnosis, not failure).
        """
        if not (math.isfinite(sample_period) and 0 < sample_period <= 0.1):
            raise InvalidParameter("sample_period must be in (0, 0.1] s", field="sample_period")
        shape = Shape(psi_count, intervals)
        check_static_feasibility(robot, chamfer, limits)
        bound = lower_bound(robot, chamfer, limits, shape.psi)
        scale = max(bound.time, 1e-4)
        nlp = self.prepare(shape)
        working = limits
        iterations = 0
        solve_time = 0.0
        with self._lock:
            data = problem_data(robot, chamfer, working, sample_period=sample_period,
                                time_scale=scale)
            start = self._nearest(shape, data.vector()) if warm_start else None
            # A neighbour's final directions are where this arm's bound is likely to bind.
            psi = start.psi.copy() if start is not None else shape.psi.copy()
            for attempt in range(1, PLAN_MAX_ATTEMPTS + 1):
                sol, rec = self._solve(nlp, data, psi, start)
                if not rec.success and start is not None:
                    sol, rec = self._solve(nlp, data, psi, None)  # cold retry
                iterations += rec.iterations
                solve_time += rec.solve_time
                rec = SolverRecord(rec.name, rec.status, rec.success, iterations, solve_time,
                                   rec.build_time, rec.message, attempt)
                result = self._assemble(nlp, data, sol.x, rec, robot, chamfer, limits, psi,
                                        sample_period, verify_psi_count, bound)
                v = result.verification
                done = result.status == "optimal" or not rec.success or not v.reached_end
                if done or attempt == PLAN_MAX_ATTEMPTS:
                    if rec.success:
                        self._remember(shape, sol)
                    return result
                worst = float(np.mod(v.worst_psi, math.pi))
                start = sol
                if _angle_gap(worst, psi) > PLAN_EXCHANGE_MIN_GAP:
                    slot = int(np.argmin(result.predicted_force.max(axis=1)))
                    gaps = np.abs(np.angle(np.exp(2j * (psi - worst))))
                    gaps[slot] = np.inf
                    start = _copy_slot(nlp, sol, int(np.argmin(gaps)), slot)
                    psi = psi.copy()
                    psi[slot] = worst
                else:
                    ratio = limits.max_contact_force / v.peak * (1 - PLAN_TIGHTEN_MARGIN)
                    working = working.replace(
                        max_contact_force=working.max_contact_force * ratio)
                    data = problem_data(robot, chamfer, working, sample_period=sample_period,
                                        time_scale=scale)
        raise AssertionError("unreachable")  # pragma: no cover

    def _assemble(self, nlp: BuiltNLP, data: ProblemData, w: np.ndarray, rec: SolverRecord,
                  robot: RobotParams, chamfer: Chamfer, limits: Limits, psi: np.ndarray,
                  sample_period: float, verify_psi_count: int, bound: LowerBound) -> Plan:
        lay = nlp.layout
        ts, depth = data.time_scale, chamfer.end_depth
        h = w[lay.h] * ts
        knots = np.concatenate([[0.0], np.cumsum(h)])
        states = w[lay.z] * np.array([depth, depth / ts, depth / ts**2])
        jerk = w[lay.jerk] * depth / ts**3
        T = float(knots[-1])
        t = servo_samples(T, sample_period)
        z, v, a = _cubic_eval(knots, states, jerk, t)
        ver = verify(robot, chamfer, limits, Profile(t, z, v, a), psi_count=verify_psi_count)
        # Predictions at the sample times, linear between collocation points.
        n_psi = psi.size
        t_all = np.concatenate([[0.0], (knots[:-1, None] + np.outer(h, nlp.tau)).ravel()])
        force = np.concatenate([np.zeros((n_psi, 1)), w[lay.force].reshape(n_psi, -1)], axis=1)
        defl = np.concatenate([np.zeros((n_psi, 1, 2)),
                               w[lay.x_col[..., 0:2]].reshape(n_psi, -1, 2)], axis=1)
        inside = np.minimum(t, T)
        pred_f = limits.max_contact_force * np.stack(
            [np.interp(inside, t_all, force[j]) for j in range(n_psi)])
        pred_d = chamfer.misalignment * np.stack(
            [np.stack([np.interp(inside, t_all, defl[j, :, i]) for i in range(2)], axis=1)
             for j in range(n_psi)])
        if not rec.success:
            status, msg = "not_converged", f"NLP did not converge: {rec.status}"
        elif ver.passed:
            status, msg = "optimal", (
                f"minimum-time plan verified on {ver.psi_count} directions: peak "
                f"{ver.peak:.2f} N <= {limits.max_contact_force:.2f} N")
        elif ver.reached_end:
            status, msg = "unverified", (
                f"verification failed: peak {ver.peak:.2f} N at ψ = "
                f"{math.degrees(ver.worst_psi):.1f}° exceeds {limits.max_contact_force:.2f} N")
        else:
            status, msg = "unverified", "verification failed: the profile never reaches Δz_end"
        return Plan(status=status, message=msg, duration=T, sample_period=sample_period,
                    t=t, z=z, z_velocity=v, z_acceleration=a, predicted_psi=psi,
                    predicted_force=pred_f, predicted_deflection=pred_d, verification=ver,
                    solver=rec, lower_bound=bound, knots=knots, knot_states=states,
                    knot_jerk=jerk)


_DEFAULT_PLANNER = Planner()


def plan(robot: RobotParams, chamfer: Chamfer, limits: Limits, **options: object) -> Plan:
    """Plan with the process-wide :class:`Planner`; see :meth:`Planner.plan` for options."""
    return _DEFAULT_PLANNER.plan(robot, chamfer, limits, **options)  # type: ignore[arg-type]
