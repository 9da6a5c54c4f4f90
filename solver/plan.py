"""Plan the fastest verified insertion: scaling, initial guess, NLP solve, sampling, verification.

:func:`plan` is the product's main entry point. It never returns an unverified plan as safe:
every plan is simulated by :func:`solver.verify.verify`; if the check fails the plan is
re-solved with a tightened internal bound, and if that fails too it is returned with status
``"unverified"`` and the reason.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass, field, replace

import numpy as np

from solver.bounds import (
    LowerBound,
    check_static_feasibility,
    hand_space,
    lower_bound,
)
from solver.constants import (
    MAX_STAGE_DURATION,
    NLP_DEFAULT_INTERVALS,
    NLP_DEFAULT_PSI_COUNT,
    NLP_WARM_MEMORY,
    PLAN_EXCHANGE_MIN_GAP,
    PLAN_MAX_ATTEMPTS,
    PLAN_MAX_EXCHANGES,
    PLAN_TIGHTEN_MARGIN,
    VERIFY_PSI_COUNT,
)
from solver.errors import InsertionTooSlow, InvalidParameter
from solver.model import linearize
from solver.nlp import (
    BuiltNLP,
    ProblemData,
    Shape,
    Solution,
    SolverRecord,
    get_nlp,
    graded_mesh,
    solve,
)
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


@dataclass(frozen=True)
class Attempt:
    """One solve of the planning loop and what the verifier said of it."""

    psi: tuple[float, ...]  # planning directions, rad
    force_bound: float  # bound the NLP enforced, N
    duration: float  # s
    verified_peak: float  # N
    worst_psi: float  # rad
    action: str  # "accept", "exchange", "tighten", "give up"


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
    attempts : tuple of Attempt
        The planning loop's history (exchange of ψ, tightening), for diagnosis.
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
    attempts: tuple[Attempt, ...] = field(repr=False)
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


def _copy_slot(nlp: BuiltNLP, sol: Solution, src: int, dst: int) -> Solution:
    """Start a newly exchanged-in direction from its nearest neighbour's trajectory."""
    lay = nlp.layout
    x, lam_x = sol.x.copy(), sol.lam_x.copy()
    for idx in (lay.x_col, lay.force):
        x[idx[dst]] = x[idx[src]]
        lam_x[idx[dst]] = lam_x[idx[src]]
    return Solution(sol.key, sol.psi, x, sol.lam_g, lam_x)


def _angle_distances(a: float, grid: np.ndarray) -> np.ndarray:
    """Distances (rad) from a to each grid angle, modulo π (the ψ ↔ ψ + π symmetry)."""
    d = np.mod(a - grid, math.pi)
    return np.minimum(d, math.pi - d)


def _angle_gap(a: float, grid: np.ndarray) -> float:
    """Smallest distance (rad) from a to the grid, modulo π."""
    return float(np.min(_angle_distances(a, grid)))


class Planner:
    """Holds the built NLP solvers (one pair per shape) and a warm-start memory.

    CasADi solver instances are not safe to call from several threads at once, so a call of
    :meth:`plan` holds the planner's lock while it solves.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._memory: dict[Shape, list[Solution]] = {}

    def prepare(self, shape: Shape) -> BuiltNLP:
        """Build (or fetch) the solvers for ``shape``."""
        return get_nlp(shape)

    def _nearest(self, shape: Shape, key: np.ndarray) -> Solution | None:
        memory = self._memory.get(shape, [])
        if not memory:
            return None
        dist = [float(np.linalg.norm((m.key - key) / (np.abs(m.key) + np.abs(key) + 1e-9)))
                for m in memory]
        return memory[int(np.argmin(dist))]

    def _remember(self, shape: Shape, sol: Solution) -> None:
        memory = self._memory.setdefault(shape, [])
        memory.append(sol)
        del memory[:-NLP_WARM_MEMORY]

    def plan(self, robot: RobotParams, chamfer: Chamfer, limits: Limits, *,
             psi_count: int = NLP_DEFAULT_PSI_COUNT, intervals: int = NLP_DEFAULT_INTERVALS,
             sample_period: float = DEFAULT_SAMPLE_PERIOD,
             verify_psi_count: int = VERIFY_PSI_COUNT, warm_start: bool = True) -> Plan:
        """Fastest insertion for one robot, part and limits, verified on ``verify_psi_count`` ψ.

        The force bound must hold for every ψ in [0, 2π), a semi-infinite constraint. It is
        enforced on ``psi_count`` planning directions; when the verifier finds the bound
        exceeded at a ψ between them, that ψ replaces the least-loaded planning direction
        (an exchange method) and the NLP is solved again from the last solution. A violation
        at a planning direction itself, or one left after PLAN_MAX_EXCHANGES exchanges,
        tightens the bound by the observed excess (plus a growing margin) instead.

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
        if bound.time > MAX_STAGE_DURATION:
            raise InsertionTooSlow(
                f"the chamfer stage cannot take less than {bound.time:.3g} s with these limits "
                f"(more than {MAX_STAGE_DURATION:g} s): check the units of the z-axis limits "
                "and the force bound", field="max_z_velocity")
        scale = max(bound.time, 1e-4)
        nlp = self.prepare(shape)
        working = limits
        iterations = 0
        solve_time = 0.0
        history: list[Attempt] = []
        with self._lock:
            data = problem_data(robot, chamfer, working, sample_period=sample_period,
                                time_scale=scale)
            start = self._nearest(shape, data.vector()) if warm_start else None
            # A neighbour's final directions are where this arm's bound is likely to bind.
            psi = start.psi.copy() if start is not None else shape.psi.copy()
            # Intervals estimated at ~1.3x the lower bound; none shorter than a servo period.
            mesh = graded_mesh(intervals, floor=sample_period * intervals / (1.3 * scale))
            for attempt in range(1, PLAN_MAX_ATTEMPTS + 1):
                sol, rec = solve(nlp, data, psi, start, mesh)
                if not rec.success and start is not None:
                    sol, rec = solve(nlp, data, psi, None, mesh)  # cold retry
                iterations += rec.iterations
                solve_time += rec.solve_time
                rec = SolverRecord(rec.name, rec.status, rec.success, iterations, solve_time,
                                   rec.build_time, rec.message, attempt)
                result = self._assemble(nlp, data, sol.x, rec, robot, chamfer, limits, psi,
                                        sample_period, verify_psi_count, bound)
                v = result.verification
                done = result.status == "optimal" or not rec.success or not v.reached_end
                worst = float(np.mod(v.worst_psi, math.pi))
                exchanges = sum(a.action == "exchange" for a in history)
                exchange = _angle_gap(worst, psi) > PLAN_EXCHANGE_MIN_GAP and \
                    exchanges < PLAN_MAX_EXCHANGES
                action = "accept" if done else "give up" if attempt == PLAN_MAX_ATTEMPTS \
                    else "exchange" if exchange else "tighten"
                history.append(Attempt(tuple(float(x) for x in psi),
                                       working.max_contact_force, result.duration, v.peak,
                                       v.worst_psi, action))
                if action in ("accept", "give up"):
                    if rec.success:
                        self._remember(shape, sol)
                    return replace(result, attempts=tuple(history))
                start = sol
                if exchange:
                    slot = int(np.argmin(result.predicted_force.max(axis=1)))
                    gaps = _angle_distances(worst, psi)
                    gaps[slot] = np.inf
                    start = _copy_slot(nlp, sol, int(np.argmin(gaps)), slot)
                    psi = psi.copy()
                    psi[slot] = worst
                else:
                    tightenings = sum(a.action == "tighten" for a in history)
                    margin = PLAN_TIGHTEN_MARGIN * (1 + tightenings)
                    ratio = limits.max_contact_force / v.peak * (1 - margin)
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
            within = "within" if ver.peak <= ver.force_bound else \
                f"within {ver.tolerance:.0%} of"
            status, msg = "optimal", (
                f"minimum-time plan verified on {ver.psi_count} directions: peak "
                f"{ver.peak:.2f} N is {within} the bound {ver.force_bound:.2f} N")
        elif ver.reached_end:
            status, msg = "unverified", (
                f"verification failed: peak {ver.peak:.2f} N at ψ = "
                f"{math.degrees(ver.worst_psi):.1f}° exceeds {limits.max_contact_force:.2f} N")
        else:
            status, msg = "unverified", "verification failed: the profile never reaches Δz_end"
        return Plan(status=status, message=msg, duration=T, sample_period=sample_period,
                    t=t, z=z, z_velocity=v, z_acceleration=a, predicted_psi=psi,
                    predicted_force=pred_f, predicted_deflection=pred_d, verification=ver,
                    solver=rec, lower_bound=bound, attempts=(), knots=knots, knot_states=states,
                    knot_jerk=jerk)


_DEFAULT_PLANNER = Planner()


def plan(robot: RobotParams, chamfer: Chamfer, limits: Limits, **options: object) -> Plan:
    """Plan with the process-wide :class:`Planner`; see :meth:`Planner.plan` for options."""
    return _DEFAULT_PLANNER.plan(robot, chamfer, limits, **options)  # type: ignore[arg-type]
