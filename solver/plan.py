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
from contextlib import AbstractContextManager
from dataclasses import dataclass, field, replace

import numpy as np

from solver import budget
from solver.axis import Motion, at_rest, effective_jerk, run_to_rest
from solver.baselines import ConstantSpeedBaseline, constant_speed_motion
from solver.bounds import (
    LowerBound,
    check_motion_time,
    check_static_feasibility,
    hand_space,
    lower_bound,
)
from solver.certificate import bore_energy
from solver.constants import (
    BASELINE_SPEED_RTOL,
    DEFAULT_SAMPLE_PERIOD,
    MAX_STAGE_DURATION,
    NLP_DEFAULT_INTERVALS,
    NLP_DEFAULT_METHOD,
    NLP_DEFAULT_PSI_COUNT,
    NLP_ENERGY_PENALTY,
    NLP_SHAPE_CACHE,
    NLP_WARM_MEMORY,
    PLAN_AUTO_SUBSTEPS,
    PLAN_CALM_GAIN,
    PLAN_CALM_MIN_STEP,
    PLAN_CAP_EXCESS,
    PLAN_CREDIT_MAX,
    PLAN_ENERGY_MARGIN,
    PLAN_ENERGY_SHRINK,
    PLAN_EXCHANGE_MIN_GAP,
    PLAN_FLOOR_TRIALS,
    PLAN_MAX_ATTEMPTS,
    PLAN_MAX_EXCHANGES,
    PLAN_METHODS,
    PLAN_MIN_BUDGET,
    PLAN_PENALTY_GROWTH,
    PLAN_PENALTY_MAX,
    PLAN_RELAX_ENERGY,
    PLAN_RELAX_FORCE,
    PLAN_RELAX_SLACK,
    PLAN_TIGHTEN_MARGIN,
    PLAN_WARM_DISTANCE,
    SERVO_FIRST_BOUND,
    SERVO_GUESS_FACTOR,
    SERVO_MAX_PERIODS,
    SERVO_PSI_FACTOR,
    SERVO_WARM_DISTANCE,
    VERIFY_PSI_COUNT,
    VERIFY_REFINE_RESOLUTION,
)
from solver.errors import (
    InfeasibleProblem,
    InsertionTooSlow,
    InvalidParameter,
    NotConverged,
)
from solver.model import jit_available, linearize
from solver.nlp import (
    BUDGET_STOP,
    VECTOR_MATRICES,
    BuiltNLP,
    ProblemData,
    Shape,
    Solution,
    SolverRecord,
    WarmStart,
    energy_excess,
    get_nlp,
    graded_mesh,
    point_forces,
    shooting_substeps,
    solve,
)
from solver.params import Chamfer, Limits, RobotParams, nearest_key, relative_distance
from solver.planning_model import PlanningModel
from solver.profile import Profile, servo_samples
from solver.servo import ServoSolution, ZLimits, fewest_periods, polish
from solver.verify import (
    MAX_FORCE_TOLERANCE,
    Verification,
    chamfer_vector,
    damped,
    refine,
    verify,
)


def problem_data(robot: RobotParams, chamfer: Chamfer, limits: Limits, *,
                 sample_period: float, time_scale: float, horizon_depth: float
                 ) -> ProblemData:
    """Nondimensionalise one request for the NLP (see :class:`solver.nlp.ProblemData`).

    ``horizon_depth`` (m) is where the NLP's horizon ends: past the chamfer's corner.
    """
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
    alpha = chamfer.chamfer_angle
    depth = e * math.tan(alpha)  # depth scale: the chamfer's end without clearance
    a_max = limits.max_z_acceleration
    j_max = effective_jerk(limits.max_z_jerk, a_max, sample_period)
    energy = e * n_max
    return ProblemData(
        A=W @ M_H @ S / ts**2, B=W @ D_H @ S / ts, C=W @ K_H @ S,
        M_E=S @ M_H @ S / (ts**2 * energy), K_E=S @ K_H @ S / energy,
        lateral_factor=chamfer.lateral_factor,
        kappa=e * chamfer.contact_stiffness / n_max,
        sin_alpha=math.sin(alpha),
        damping=chamfer.contact_damping / (chamfer.contact_stiffness * ts),
        rho=e / chamfer.radius,
        clearance=chamfer.clearance / e,
        edge=chamfer.geometry == "edge",
        z_final=horizon_depth / depth,
        v_max=limits.max_z_velocity * ts / depth,
        a_max=a_max * ts**2 / depth,
        j_max=j_max * ts**3 / depth,
        time_scale=ts,
    )


def energy_cap(robot: RobotParams, chamfer: Chamfer, force: float, psi: np.ndarray,
               margin: float, unit: float, credit: float = 1.0) -> np.ndarray:
    """Cap on each planning direction's lateral energy at the horizon's end, units e·``unit``.

    The rest level plus (1 − margin) of the way to the safe level at ``force`` (N, the force
    the verifier's certificate must stay within), so that the bore's energy certificate
    (solver.certificate) holds with room for the verifier's sampled profile and nonlinear arm
    (with a ``credit`` above 1, past the safe level: the bore's windows must then bring it
    down).
    The rest level is the linear model's (the lowest terminal energy the NLP can reach), not
    the certificate's, which is lower by its proven kinematic floor: from there a cap, and
    every lower cap after a failed certificate, stays above what the NLP can reach (under the
    flat 1 % allowance the floor replaced, the certificate's rest level at 1e8 N/m sat 73 % of
    the way up, and lowered caps fell below the NLP's floor).
    ``unit`` (N) is the NLP's force scale (its working bound). ``credit`` (>= 1) scales the
    way up: on a damped arm, the share of the entry energy the verifier's bore windows showed
    is taken out (:func:`decay_credit`); 1 assumes none is, as the certificate alone does.
    """
    rest, safe = bore_energy(linearize(robot), chamfer, psi, force, model_rest=True)
    return (rest + (1 - margin) * credit * (safe - rest)) / (chamfer.misalignment * unit)


def decay_credit(robot: RobotParams, chamfer: Chamfer, psi: np.ndarray, force: float,
                 verification: Verification, margin: float, credit: float) -> float:
    """The energy caps' credit for a damped arm's bore, from a verified plan planned with
    ``margin`` and ``credit`` (:func:`energy_cap`) whose bore bound came out at
    ``verification.bore_bound`` (N), under ``force`` (N).

    The certificate alone assumes the bore keeps the energy the peg enters it with. On a
    damped arm the verifier simulates the bore's windows until the energy has decayed, and
    its bound (the windows' sup, then the certificate at their end) is below what the entry
    energy would certify: the windows took out a share of it. The plan entered with at most
    the cap, rest + (1 − margin)·credit·(safe − rest), and its bound is that of an energy
    safe(B) at the bore's entry; the least ratio over ``psi`` of the two above-rest parts,
    times the credit it was planned with, is the credit for planning up to the safe level
    after the decay: entry energy ≈ rest + (1 − margin)·credit'·(safe − rest). It is never
    below ``credit`` (a bound that came out higher is the calm step's business), and on an
    undamped arm it is ``credit``: its energy cannot fall. It is at most PLAN_CREDIT_MAX. The
    verifier judges the plan; a relaxed plan that fails is not kept.
    """
    bound = verification.bore_bound
    if not damped(robot, chamfer) or not (math.isfinite(bound) and 0 < bound < force):
        return credit
    lin = linearize(robot)
    rest, safe = bore_energy(lin, chamfer, psi, force, model_rest=True)
    _, reached = bore_energy(lin, chamfer, psi, bound, model_rest=True)
    above = reached - rest
    if not np.all(above > 0):  # a bound at the rest level measures no decay
        return credit
    ratio = (1 - margin) * credit * (safe - rest) / above
    return min(max(credit, float(np.min(ratio))), PLAN_CREDIT_MAX)


@dataclass(frozen=True)
class Attempt:
    """One solve of the planning loop and what the verifier said of it."""

    psi: tuple[float, ...]  # planning directions, rad
    force_bound: float  # bound the NLP enforced, N
    duration: float  # s
    # N and rad, of the attempt's check: where it stopped at a bore verdict (_check), the
    # peak is a lower bound and its ψ is located to the grid or that refinement round
    verified_peak: float
    worst_psi: float
    # "accept", "relax", "exchange", "move" (the servo method: a planning direction onto a
    # worst one just beside it), "tighten", "calm", "give up", "out of time" (the time
    # budget passed before the repair it needed); after a relaxed re-solve "accept" or "keep
    # the first"; the servo method's polish of its verified plan "polish" (kept) or "keep the
    # first"
    action: str


@dataclass(frozen=True)
class Plan:
    """A time-sampled insertion plan and how it was verified (SI units).

    Attributes
    ----------
    status : str
        ``"optimal"`` (solved and verified), ``"unverified"`` (solved, failed verification),
        ``"not_converged"`` (the NLP did not converge; the returned profile is its last iterate,
        and it is verified all the same so that nothing unsafe is hidden), ``"constant_speed"``
        (the best verified constant speed, returned by :meth:`Planner.floor` because it beat
        the optimised plan or that plan was not verified; verified).
    message : str
        A sentence on the status.
    duration : s
        The chamfer stage: first time z reaches Δz_end = (e − c)·tan α, where the contact
        leaves the chamfer face (0 if c >= e).
    total_duration : s
        Until the peg is at rest at the seated depth (not rounded).
    stages : tuple of (name, start s, end s)
        ``chamfer`` and ``bore``.
    t, z, z_velocity, z_acceleration : (n,) s, m, m/s, m/s²
        Samples at ``sample_period`` from first contact to rest at the seated depth (the
        total duration rounded up to whole periods; the last samples are at rest).
    predicted_psi : (m,) rad
        Planning directions over [0, π).
    predicted_force : (m, n) N
        Predicted contact force for each planning ψ at the sample times (up to T).
    predicted_deflection : (m, n, 2) m
        Predicted hand deflection (Δx, Δy) in {H0}; (m, 0, 2) for the servo method, whose
        planning model keeps only the end state.
    verification : Verification
    solver : SolverRecord
    lower_bound : LowerBound
    attempts : tuple of Attempt
        The planning loop's history (exchange of ψ, tightening), for diagnosis.
    """

    status: str
    message: str
    duration: float
    total_duration: float
    stages: tuple[tuple[str, float, float], ...]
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
    motion: Motion = field(repr=False)  # the exact piecewise-cubic z(t) that was sampled

    @property
    def profile(self) -> Profile:
        """The sampled profile as the cell runs it."""
        return Profile(self.t, self.z, self.z_velocity, self.z_acceleration)


@dataclass(frozen=True)
class _Memory:
    """A solution the planner remembers, and what its planning loop had learned by then."""

    key: np.ndarray  # the request's NLP parameters at its own N_max (what requests are matched by)
    solution: Solution
    force_ratio: float  # the bound the NLP enforced, over the request's N_max
    margin: float  # the energy caps' margin
    penalty: float  # the caps' penalty weight
    credit: float = 1.0  # the caps' damped-bore credit (decay_credit)


def _copy_slot(nlp: BuiltNLP, sol: Solution, src: int, dst: int) -> Solution:
    """Start a newly exchanged-in direction from its nearest neighbour's trajectory."""
    lay = nlp.layout
    x, lam_x = sol.x.copy(), sol.lam_x.copy()
    for idx in (lay.x_col, lay.force):
        x[idx[dst]] = x[idx[src]]
        lam_x[idx[dst]] = lam_x[idx[src]]
    return Solution(sol.key, sol.psi, x, sol.lam_g, lam_x)


def calmed(margin: float, bore_ratio: float) -> float:
    """The energy caps' margin after a failed bore certificate whose bound is ``bore_ratio``
    times the limit: the caps' share of the way from rest to the safe level, ``1 − margin``,
    shrunk in proportion to the excess (PLAN_CALM_GAIN times it, at least PLAN_CALM_MIN_STEP,
    at most the full step PLAN_ENERGY_SHRINK). A calm for another reason (a bound within the
    limit, or none) takes the full step."""
    full = 1.0 - PLAN_ENERGY_SHRINK
    excess = bore_ratio - 1.0
    step = min(max(PLAN_CALM_GAIN * excess, PLAN_CALM_MIN_STEP), full) \
        if math.isfinite(excess) and excess > 0 else full
    return 1.0 - (1.0 - margin) * (1.0 - step)


def _tighten_margin(history: list[Attempt]) -> float:
    """The factor below the verified excess that a tightening takes the bound to: one
    PLAN_TIGHTEN_MARGIN more for each tightening so far, this one (already in ``history``)
    counted, so that the first takes 2 of them."""
    tightenings = sum(a.action == "tighten" for a in history)
    return 1 - PLAN_TIGHTEN_MARGIN * (1 + tightenings)


def _angle_distances(a: float, grid: np.ndarray) -> np.ndarray:
    """Distances (rad) from a to each grid angle, modulo π (the ψ ↔ ψ + π symmetry)."""
    d = np.mod(a - grid, math.pi)
    return np.minimum(d, math.pi - d)


def _angle_gap(a: float, grid: np.ndarray) -> float:
    """Smallest distance (rad) from a to the grid, modulo π."""
    return float(np.min(_angle_distances(a, grid)))


class Planner:
    """Holds the built NLP solvers (one pair per shape) and a warm-start memory.

    A request within PLAN_WARM_DISTANCE of a remembered solution starts from it (primal and
    dual point, planning directions) and from what that plan's loop learned (working force
    bound, energy margin, penalty), so a neighbour is not tightened and calmed again solve by
    solve. Farther requests start cold: from a far solution IPOPT needs more iterations.

    CasADi solver instances are not safe to call from several threads at once, so a call of
    :meth:`plan` holds the planner's lock while it solves.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._memory: dict[Shape, list[_Memory]] = {}
        self._servo_memory: list[_ServoMemory] = []

    def forget(self, shapes: set[Shape]) -> None:
        """Drop the warm-start memory of ``shapes`` (their solvers were dropped)."""
        with self._lock:
            for shape in shapes:
                self._memory.pop(shape, None)

    def prepare(self, shape: Shape) -> BuiltNLP:
        """Build (or fetch) the solvers for ``shape``."""
        return get_nlp(shape)

    def _nearest(self, shape: Shape, key: np.ndarray) -> tuple[_Memory, float] | None:
        """The remembered solution closest to ``key`` and its distance (:func:`_key_distance`)."""
        memory = self._memory.get(shape, [])
        if not memory:
            return None
        dist = [_key_distance(m.key, key) for m in memory]
        k = int(np.argmin(dist))
        return memory[k], dist[k]

    def _neighbour(self, shape: Shape, key: np.ndarray) -> _Memory | None:
        """The remembered solution to warm-start from: the nearest, if within
        PLAN_WARM_DISTANCE (from a farther one the plan ends in another local optimum than a
        cold one more often: the constant's comment)."""
        near = self._nearest(shape, key)
        return near[0] if near is not None and near[1] <= PLAN_WARM_DISTANCE else None

    def _remember(self, shape: Shape, entry: _Memory) -> None:
        memory = self._memory.pop(shape, [])
        memory.append(entry)
        del memory[:-NLP_WARM_MEMORY]
        self._memory[shape] = memory  # most recently used last
        while len(self._memory) > NLP_SHAPE_CACHE:  # as many shapes as get_nlp keeps
            del self._memory[next(iter(self._memory))]

    def plan(self, robot: RobotParams, chamfer: Chamfer, limits: Limits, *,
             psi_count: int = NLP_DEFAULT_PSI_COUNT, intervals: int = NLP_DEFAULT_INTERVALS,
             sample_period: float = DEFAULT_SAMPLE_PERIOD,
             verify_psi_count: int = VERIFY_PSI_COUNT, force_tolerance: float = 0.0,
             warm_start: bool = True, method: str = NLP_DEFAULT_METHOD,
             time_budget: float | None = None) -> Plan:
        """Fastest insertion to the seated depth, verified on ``verify_psi_count`` ψ and refined.

        The NLP plans from first contact until z is past the chamfer's corner, with the bore's
        energy capped so that the arm's ringing afterwards provably stays within the bound
        (:mod:`solver.certificate`); the z axis then runs to the seated depth and stops as fast
        as its limits allow (:func:`solver.axis.run_to_rest`).

        The force bound must hold for every ψ in [0, 2π), a semi-infinite constraint. It is
        enforced on ``psi_count`` planning directions; when the verifier finds the bound
        exceeded at a ψ between them, that ψ replaces the least-loaded planning direction
        (an exchange method) and the NLP is solved again from the last solution. A violation
        at a planning direction itself, or one left after PLAN_MAX_EXCHANGES exchanges,
        tightens the bound by the observed excess (plus a growing margin) instead; a bore
        whose energy certificate fails tightens the energy cap.

        ``time_budget`` (s from the call, the solver's build and the planner's lock included;
        None for none) bounds the optimisation: once it has passed, IPOPT
        stops at its next iteration and the loop makes no further attempt. The plan is then
        the last solve's, verified whole as always: ``not_converged`` if IPOPT was stopped,
        ``unverified`` if the loop still had a repair to make, ``optimal`` only if it passed
        (a relaxed re-solve that was stopped keeps the verified plan before it); the message
        says the budget was reached. Only the optimisation is bounded: the verification of
        the answer after it takes what it takes (the caller leaves room for it).

        Raises
        ------
        InvalidParameter, SingularConfiguration
            Bad numbers or a singular arm.
        SelfLockingChamfer, MisalignmentTooLarge
            Physically impossible requests (diagnosis, not failure).
        """
        entered = time.monotonic()  # the time budget counts from here, the build included
        if not (math.isfinite(sample_period) and 0 < sample_period <= 0.1):
            raise InvalidParameter("sample_period must be in (0, 0.1] s", field="sample_period")
        if not (math.isfinite(force_tolerance) and 0 <= force_tolerance <= MAX_FORCE_TOLERANCE):
            raise InvalidParameter(f"force_tolerance must be in [0, {MAX_FORCE_TOLERANCE}]",
                                   field="force_tolerance")
        shape = Shape(psi_count, intervals)
        _check_method(method)
        check_static_feasibility(robot, chamfer, limits)
        bound = lower_bound(robot, chamfer, limits, shape.psi)
        if bound.time > MAX_STAGE_DURATION:
            raise InsertionTooSlow(
                f"the chamfer stage cannot take less than {bound.time:.3g} s with these limits "
                f"(more than {MAX_STAGE_DURATION:g} s): check the units of the z-axis limits "
                "and the force bound", field="max_z_velocity")
        limit = limits.max_contact_force * (1 + force_tolerance)
        corner = chamfer.checked_corner(limit)
        options = _Options(sample_period, verify_psi_count, force_tolerance)
        if not chamfer.touches:  # c >= e: the peg drops in; only the z axis limits the motion
            motion = self._seat(at_rest(), chamfer, limits, sample_period)
            rec = SolverRecord("none", "no_contact", True, 0, 0.0, 0.0,
                               "clearance >= misalignment: no contact, no NLP")
            return self._assemble(motion, None, rec, robot, chamfer, limits, options, bound)
        if method == "servo":
            return self._plan_servo(robot, chamfer, limits, options, bound, corner,
                                    psi_count * SERVO_PSI_FACTOR, warm_start, entered,
                                    time_budget)
        scale = max(bound.time, 1e-4)
        data = problem_data(robot, chamfer, limits, sample_period=sample_period,
                            time_scale=scale, horizon_depth=corner)
        shape = _resolved(psi_count, intervals, method, data)
        nlp = self.prepare(shape)
        working = limits
        margin = PLAN_ENERGY_MARGIN
        penalty = NLP_ENERGY_PENALTY
        credit = 1.0
        iterations = 0
        solve_time = 0.0
        history: list[Attempt] = []
        best: tuple[Plan, _Memory] | None = None  # a verified plan before a relaxed re-solve
        warm: WarmStart = "duals"  # how the next solve starts from ``start`` (solver.nlp.solve)
        # The loop's checks only decide its next step: one that fails in the bore stops at its
        # verdict (_check), so its peak is a lower bound and the loop calms the bore before
        # it tightens for a peak the refinement would have found (its next check finds it).
        # A failed plan the loop returns is verified whole again.
        with self._lock, _answer_by(time_budget, entered):
            key = data.vector()
            learned = self._neighbour(shape, key) if warm_start else None
            start = learned.solution if learned is not None else None
            if learned is not None:
                # A close neighbour's loop already found how far its NLP's margins must give
                # (tightened bound, calmer bore, dearer penalty): start there rather than
                # repeat those solves (robustness case 0 at joint stiffness x1.05: 3 solves).
                margin, penalty = learned.margin, learned.penalty
                # its solution solved another problem: μ adaptive (NLP_IPOPT_FAR_WARM_OPTIONS)
                warm = "far"
                # a damped neighbour's credit is no undamped arm's (its energy cannot fall)
                credit = learned.credit if damped(robot, chamfer) else 1.0
                working = limits.replace(
                    max_contact_force=limits.max_contact_force * learned.force_ratio)
                data = problem_data(robot, chamfer, working, sample_period=sample_period,
                                    time_scale=scale, horizon_depth=corner)
            # A neighbour's final directions are where this arm's bound is likely to bind.
            psi = start.psi.copy() if start is not None else shape.psi.copy()

            def memory(sol: Solution) -> _Memory:  # the loop's state as it is now
                return _Memory(key, sol, working.max_contact_force / limits.max_contact_force,
                               margin, penalty, credit)

            # Intervals estimated at ~1.3x the lower bound; none shorter than a servo period.
            mesh = graded_mesh(intervals, floor=sample_period * intervals / (1.3 * scale))
            for attempt in range(1, PLAN_MAX_ATTEMPTS + 1):
                budget.check()
                cap = energy_cap(robot, chamfer, limit, psi, margin, working.max_contact_force,
                                 credit)
                sol, rec = solve(nlp, data, psi, start, mesh, cap, warm=warm,
                                 energy_penalty=penalty)
                warm = "duals"
                if not rec.success and start is not None and not budget.overdue():
                    # cold retry; both are counted
                    iterations += rec.iterations
                    solve_time += rec.solve_time
                    sol, rec = solve(nlp, data, psi, None, mesh, cap, energy_penalty=penalty)
                iterations += rec.iterations
                solve_time += rec.solve_time
                rec = SolverRecord(rec.name, rec.status, rec.success, iterations, solve_time,
                                   rec.build_time, rec.message, attempt)
                horizon, slower = _within_speed(_horizon_motion(nlp, data, sol.x, chamfer),
                                                limits.max_z_velocity)
                motion = self._seat(horizon, chamfer, limits, sample_period)
                final_check = budget.overdue()  # then the check is the verdict (_check)
                result = self._assemble(motion, (nlp, data, sol.x, psi, slower), rec, robot,
                                        chamfer, limits, options, bound, quick=True)
                v = result.verification
                if best is not None:  # the relaxed re-solve: keep whichever verified is faster
                    if result.status == "optimal" and result.duration < best[0].duration:
                        best = (result, memory(sol))
                    history.append(Attempt(tuple(float(x) for x in psi),
                                           working.max_contact_force, result.duration, v.peak,
                                           v.worst_psi, "accept" if best[0] is result
                                           else "keep the first"))
                    self._remember(shape, best[1])
                    return replace(best[0], attempts=tuple(history))
                done = result.status == "optimal" or not rec.success or not v.reached_depth
                worst = float(np.mod(v.worst_psi, math.pi))
                exchanges = sum(a.action == "exchange" for a in history)
                force_ok = v.peak <= v.limit
                exchange = not force_ok and _angle_gap(worst, psi) > PLAN_EXCHANGE_MIN_GAP and \
                    exchanges < PLAN_MAX_EXCHANGES
                slack = min(v.limit / max(v.peak, 1e-12), v.limit / max(v.bore_bound, 1e-12))
                relax = result.status == "optimal" and slack > 1 + PLAN_RELAX_SLACK and \
                    attempt < PLAN_MAX_ATTEMPTS
                action = "relax" if relax else "accept" if done else \
                    "give up" if attempt == PLAN_MAX_ATTEMPTS else \
                    "exchange" if exchange else "tighten" if not force_ok else "calm"
                wanted = action
                if budget.overdue() and action not in ("accept", "give up"):  # no more
                    action = "accept" if action == "relax" else "out of time"
                history.append(Attempt(tuple(float(x) for x in psi),
                                       working.max_contact_force, result.duration, v.peak,
                                       v.worst_psi, action))
                if action in ("accept", "give up", "out of time"):
                    if not (v.passed or v.peak > v.limit or final_check):  # stopped early
                        result = self._assemble(motion, (nlp, data, sol.x, psi, slower), rec,
                                                robot, chamfer, limits, options, bound)
                    if rec.success:
                        self._remember(shape, memory(sol))
                    if action == "out of time":
                        result = _out_of_time(result, time_budget, attempt, wanted)
                    return replace(result, attempts=tuple(history))
                start = sol
                if action == "relax":
                    # Verified with room in force and in the bore: the NLP's own margins (the
                    # energy cap's, the sampled profile's) cost time. Plan once more with them
                    # eased by what the verifier measured; the faster verified plan is kept.
                    best = (result, memory(sol))
                    # a damped arm's bore windows took out a share of the entry energy:
                    # plan on it (issue 31: the damped default's bore bound was 32.3 N
                    # against 35.4, its caps binding)
                    raised = decay_credit(robot, chamfer, psi, limit, v, margin, credit)
                    # caps that credit raised are far from the verified point: IPOPT crept
                    # there from a monotone μ = 1e-6 (the damped preset's re-solve: 74
                    # iterations; with NLP_IPOPT_FAR_WARM_OPTIONS' adaptive μ 31)
                    if raised != credit:
                        warm = "far"
                    credit = raised
                    # but not an energy margin that failed certificates raised (here or in
                    # the neighbour it was learned from): on robustness case 5 (3 calms)
                    # easing it failed the bore again, a solve of 173 iterations for nothing;
                    # kept, the relaxed solve took 16
                    if margin <= PLAN_ENERGY_MARGIN:
                        margin *= PLAN_RELAX_ENERGY
                    ratio = min(v.limit / max(v.peak, 1e-12), 1 + PLAN_RELAX_FORCE)
                    working = working.replace(
                        max_contact_force=working.max_contact_force * ratio *
                        (1 - PLAN_TIGHTEN_MARGIN))
                    data = problem_data(robot, chamfer, working, sample_period=sample_period,
                                        time_scale=scale, horizon_depth=corner)
                elif action == "exchange":
                    slot = int(np.argmin(result.predicted_force.max(axis=1)))
                    gaps = _angle_distances(worst, psi)
                    gaps[slot] = np.inf
                    start = _copy_slot(nlp, sol, int(np.argmin(gaps)), slot)
                    psi = psi.copy()
                    psi[slot] = worst
                # the bore's certificate failed, alone or with the force: less energy at T.
                # With the force, in the same re-solve as its repair (one at a time, robustness
                # case 4 took five solves, exchange, tighten, calm, calm; together three, the
                # same T).
                if action == "calm" or (action in ("exchange", "tighten") and
                                        v.bore_bound > v.limit):
                    if energy_excess(nlp, sol, cap) > PLAN_CAP_EXCESS and \
                            penalty < PLAN_PENALTY_MAX:
                        # the NLP paid the penalty rather than meet the cap (a stiff contact
                        # makes the cap dear): a lower cap would be ignored the same way
                        penalty *= PLAN_PENALTY_GROWTH
                    else:
                        margin = calmed(margin, v.bore_bound / v.limit)
                    # the old point breaks the lower cap: a warm start from it (μ = 1e-6)
                    # ran 1000 iterations, 52 s; the cold instance starts from its primal point
                    warm = "primal"
                if action == "tighten":
                    ratio = limit / v.peak * _tighten_margin(history)
                    working = working.replace(
                        max_contact_force=working.max_contact_force * ratio)
                    data = problem_data(robot, chamfer, working, sample_period=sample_period,
                                        time_scale=scale, horizon_depth=corner)
        raise AssertionError("unreachable")  # pragma: no cover

    def _plan_servo(self, robot: RobotParams, chamfer: Chamfer, limits: Limits,
                    options: _Options, bound: LowerBound, corner: float, psi_count: int,
                    warm_start: bool, entered: float, time_budget: float | None) -> Plan:
        """:meth:`plan` with ``method="servo"``: the servo samples planned on the planning
        model by sequential QP (:mod:`solver.servo`), verified the same way.

        The loop is the NLP's on SERVO_PSI_FACTOR times the directions: a verdict's worst
        direction that no planning direction is near joins them (at most PLAN_MAX_EXCHANGES
        beyond the grid, carried over from a neighbour included), a peak over the bound
        tightens the working bound by its excess (one within PLAN_EXCHANGE_MIN_GAP of a planning
        direction, but not on it, moves that direction onto it first), a failed bore
        certificate shrinks the energy
        caps' margin, a plan with room relaxes once, each re-solve from the last samples. The
        verified plan is then polished toward an earlier chamfer end (:func:`solver.servo.
        polish`), kept only if that verifies and is faster. A remembered neighbour
        (SERVO_WARM_DISTANCE) gives the first samples, their number of periods, its directions
        and what its loop learned.
        """
        period = options.sample_period
        limit = limits.max_contact_force * (1 + options.force_tolerance)
        psi = np.arange(psi_count) * (math.pi / psi_count)
        grid = psi.size
        model = PlanningModel(robot, chamfer, period)
        a_max = limits.max_z_acceleration
        axis = ZLimits(limits.max_z_velocity, a_max,
                       effective_jerk(limits.max_z_jerk, a_max, period))
        key = _servo_key(robot, chamfer, limits, period, psi_count)
        working, margin, credit = limit * SERVO_FIRST_BOUND, PLAN_ENERGY_MARGIN, 1.0
        start: np.ndarray | None = None
        if bound.time / period > SERVO_MAX_PERIODS:
            raise InvalidParameter(
                f"the servo method plans at most {SERVO_MAX_PERIODS} servo periods, and this "
                f"chamfer stage takes at least {bound.time:.3g} s ({bound.time / period:.0f} "
                "periods): use a longer sample_period or another method", field="sample_period")
        guess = min(SERVO_MAX_PERIODS, max(3, math.ceil(SERVO_GUESS_FACTOR * bound.time /
                                                        period)))
        with self._lock, _answer_by(time_budget, entered):
            near = self._servo_neighbour(key) if warm_start else None
            if near is not None:
                start, guess = near.samples, near.samples.shape[0] - 1
                working, margin = limit * near.force_ratio, near.margin
                # its directions, unless it planned on another grid
                if near.psi.size <= grid + PLAN_MAX_EXCHANGES:
                    psi = near.psi.copy()
                credit = near.credit if damped(robot, chamfer) else 1.0
            history: list[Attempt] = []
            iterations = evaluations = 0
            solve_time = 0.0
            best: tuple[Plan, _ServoMemory] | None = None  # verified, before a relaxed solve
            solved: tuple[ServoSolution, float, np.ndarray, np.ndarray] | None = None

            def remembered(sol: ServoSolution) -> _ServoMemory:
                """``sol`` and what the loop has learned so far, for a neighbour."""
                return _ServoMemory(key, sol.samples, working / limit, margin, credit,
                                    psi.copy())

            def polished(result: Plan, inputs: tuple[ServoSolution, float, np.ndarray,
                                                     np.ndarray]) -> Plan:
                """``result``, or its motion polished toward an earlier chamfer end
                (:func:`solver.servo.polish`) where that verifies and is faster."""
                nonlocal iterations, evaluations, solve_time
                sol, bound_used, caps_used, psi_used = inputs
                if result.status != "optimal" or budget.overdue() or \
                        not 0 < chamfer.end_depth < corner:
                    return result
                t0 = time.perf_counter()
                out, its, evals = polish(model, psi_used, sol, corner, bound_used, caps_used,
                                         axis, chamfer.end_depth)
                solve_time += time.perf_counter() - t0
                iterations += its
                evaluations += evals
                done = f"{result.solver.message}; a polish toward the chamfer's end " \
                    f"({out.periods} periods, {its} QPs)"

                def unpolished(why: str) -> Plan:
                    return replace(result, solver=replace(
                        result.solver, iterations=iterations, solve_time=solve_time,
                        message=f"{done} {why}: the plan is the unpolished one"))

                if out is sol:
                    return unpolished("found no earlier crossing")
                try:
                    motion, slower = self._servo_seated(out, chamfer, limits, period)
                except InfeasibleProblem as exc:
                    return unpolished(f"cannot be run to the seated depth ({exc})")
                rec = replace(result.solver, iterations=iterations, solve_time=solve_time,
                              message=f"{done} is the plan")
                plan = self._assemble(motion, None, rec, robot, chamfer, limits, options, bound)
                v = plan.verification
                keep = plan.status == "optimal" and plan.duration < result.duration
                history.append(Attempt(tuple(float(x) for x in psi_used), bound_used,
                                       plan.duration, v.peak, v.worst_psi,
                                       "polish" if keep else "keep the first"))
                if not keep:
                    return unpolished("failed its verification" if plan.status != "optimal"
                                      else "was no faster")
                return _with_servo_predictions(plan, out, psi_used, slower)

            for attempt in range(1, PLAN_MAX_ATTEMPTS + 1):
                budget.check()
                caps = energy_cap(robot, chamfer, limit, psi, margin, 1.0, credit) * \
                    chamfer.misalignment
                t0 = time.perf_counter()
                sol, its, evals = fewest_periods(model, psi, corner, working, caps, axis,
                                                 guess, start)
                cut = budget.overdue()  # the search may have stopped above the fewest periods
                solve_time += time.perf_counter() - t0
                iterations += its
                evaluations += evals
                status = "Reached_Corner" if sol.reached else (
                    BUDGET_STOP if cut else "Corner_Not_Reached")
                rec = SolverRecord(
                    "servo-sqp (daqp)", status, sol.reached, iterations, solve_time, 0.0,
                    f"{sol.periods} servo periods to the corner, {iterations} QPs, "
                    f"{evaluations} model simulations of {psi.size} directions, "
                    f"{'from a remembered neighbour' if near is not None else 'cold'}" +
                    ("; the period search stopped at its time budget: fewer periods may reach "
                     "the corner" if cut else "")
                    if sol.reached else
                    f"no motion of {sol.periods} servo periods reached the corner within the "
                    f"bounds (depth {sol.depth / corner:.4g} of it, rows over by "
                    f"{sol.violation:.3g})", attempt)
                try:
                    motion, slower = self._servo_seated(sol, chamfer, limits, period)
                except InfeasibleProblem as exc:  # not the request's diagnosis: the iterate's
                    if best is not None:  # the relaxed solve's: the verified plan stands
                        history.append(Attempt(tuple(float(x) for x in psi), working, math.nan,
                                               math.nan, math.nan, "keep the first"))
                        assert solved is not None
                        return replace(polished(best[0], solved), attempts=tuple(history))
                    if sol.reached:
                        raise
                    raise NotConverged(f"the servo planner found no motion to the corner "
                                       f"({rec.message}), and its last iterate cannot be run "
                                       f"to the seated depth: {exc}", status=status) from exc
                final_check = budget.overdue()

                def assembled(quick: bool, sol: ServoSolution = sol, motion: Motion = motion,
                              rec: SolverRecord = rec, slower: float = slower,
                              planned: np.ndarray = psi) -> Plan:
                    out = self._assemble(motion, None, rec, robot, chamfer, limits, options,
                                         bound, quick=quick)
                    return _with_servo_predictions(out, sol, planned, slower)

                result = assembled(quick=True)
                v = result.verification
                if best is not None:  # the relaxed re-solve: keep whichever verified is faster
                    if result.status == "optimal" and result.duration < best[0].duration:
                        best = (result, remembered(sol))
                    history.append(Attempt(tuple(float(x) for x in psi), working,
                                           result.duration, v.peak, v.worst_psi,
                                           "accept" if best[0] is result else "keep the first"))
                    self._servo_remember(best[1])
                    assert solved is not None
                    final = polished(best[0], (sol, working, caps, psi) if best[0] is result
                                     else solved)
                    return replace(final, attempts=tuple(history))
                done = result.status == "optimal" or not sol.reached or not v.reached_depth
                slack = min(v.limit / max(v.peak, 1e-12), v.limit / max(v.bore_bound, 1e-12))
                relax = result.status == "optimal" and slack > 1 + PLAN_RELAX_SLACK and \
                    attempt < PLAN_MAX_ATTEMPTS
                # the worst direction's exchange or move comes before a tighter bound or
                # energy margin everywhere (_direction_repair says why)
                over = v.peak > v.limit
                repair, worst, nearest = _direction_repair(v, psi, grid, history)
                action = "relax" if relax else "accept" if done else \
                    "give up" if attempt == PLAN_MAX_ATTEMPTS else \
                    repair or ("tighten" if over else "calm")
                wanted = action
                if budget.overdue() and action not in ("accept", "give up"):  # no more
                    action = "accept" if action == "relax" else "out of time"
                history.append(Attempt(tuple(float(x) for x in psi), working, result.duration,
                                       v.peak, v.worst_psi, action))
                if action in ("accept", "give up", "out of time"):
                    if not (v.passed or v.peak > v.limit or final_check):  # stopped early
                        result = assembled(quick=False)
                    if sol.reached:
                        self._servo_remember(remembered(sol))
                    if action == "out of time":
                        result = _out_of_time(result, time_budget, attempt, wanted)
                    elif action == "accept":
                        result = polished(result, (sol, working, caps, psi))
                    return replace(result, attempts=tuple(history))
                start, guess = sol.samples, sol.periods
                if action == "relax":
                    # verified with room in force and in the bore: the caps' margin and the
                    # working bound cost time, as in the NLP's loop, at its PLAN_RELAX_SLACK
                    # (at 2 % the relaxed plan was kept on 2 of 7 bench_methods rows, and the
                    # extra verification made the median plan 1.5x slower)
                    best = (result, remembered(sol))
                    solved = (sol, working, caps, psi)
                    credit = decay_credit(robot, chamfer, psi, limit, v, margin, credit)
                    if margin <= PLAN_ENERGY_MARGIN:
                        margin *= PLAN_RELAX_ENERGY
                    working *= min(v.limit / max(v.peak, 1e-12), 1 + PLAN_RELAX_FORCE) * \
                        (1 - PLAN_TIGHTEN_MARGIN)
                elif action in ("exchange", "move"):
                    psi = _redirected(psi, action, worst, nearest)
                elif action == "tighten":
                    # from what the model predicted at the planning direction nearest the
                    # verdict's worst, where that is below the working bound: scaling the
                    # bound alone left such a plan unchanged (default arm, joints x1.05: five
                    # tightenings, the same T, the verified peak over each time)
                    predicted = float(result.predicted_force[nearest].max())
                    base = min(working, predicted) if predicted > 0 else working
                    working = base * limit / v.peak * _tighten_margin(history)
                else:
                    margin = calmed(margin, v.bore_bound / v.limit)
        raise AssertionError("unreachable")  # pragma: no cover

    def _servo_seated(self, sol: ServoSolution, chamfer: Chamfer, limits: Limits,
                      period: float) -> tuple[Motion, float]:
        """A servo solution's horizon, run slower where it exceeds v_max between samples,
        then to the seated depth, and that slow-down factor (InfeasibleProblem where the
        axis cannot stop in time)."""
        horizon, slower = _within_speed(_servo_motion(sol.samples, period),
                                        limits.max_z_velocity)
        return self._seat(horizon, chamfer, limits, period), slower

    def _servo_neighbour(self, key: np.ndarray) -> _ServoMemory | None:
        k = nearest_key([m.key for m in self._servo_memory], key, SERVO_WARM_DISTANCE)
        return None if k is None else self._servo_memory[k]

    def _servo_remember(self, entry: _ServoMemory) -> None:
        self._servo_memory.append(entry)
        del self._servo_memory[:-NLP_WARM_MEMORY]

    def floor(self, plan: Plan, baseline: ConstantSpeedBaseline, robot: RobotParams,
              chamfer: Chamfer, limits: Limits, *, sample_period: float = DEFAULT_SAMPLE_PERIOD,
              verify_psi_count: int = VERIFY_PSI_COUNT, force_tolerance: float = 0.0) -> Plan:
        """``plan``, or the best verified constant speed where that is the better plan.

        A planner whose job is the fastest plan must not return one slower than a verified
        constant speed it has computed (:func:`solver.baselines.best_constant_speed`), nor an
        unverified one when that speed is verified. The constant speed's motion is sampled at
        the servo period and verified as the cell runs it (its phase changes fall between
        samples, so the samples are not the baseline's exact profile); only if that passes and
        is faster (or ``plan`` is not ``optimal``) is it returned, with status
        ``"constant_speed"`` and the reason in ``message``. The NLP's record and attempts stay.
        """
        if baseline.verification is None or not baseline.verification.passed or \
                baseline.velocity <= 0 or not chamfer.touches:
            return plan
        # Only an optimal plan is kept: a not-converged iterate whose contact verification
        # passed need not keep the z axis's own limits, nor be continuous at its knots (the
        # NLP's motion equations hold only at convergence), and the verifier checks neither
        verified = plan.status == "optimal"
        if verified and baseline.duration >= plan.duration:
            return plan
        rec = replace(plan.solver, success=True)  # the floor does not depend on the NLP's
        options = _Options(sample_period, verify_psi_count, force_tolerance)
        # the baseline is verified as its exact profile, whose phase changes fall between
        # servo samples; sampled, it can fail by a hair (default arm: bore bound 35.18 ->
        # 35.39 N): step down by the search's bracket until the samples verify
        velocity = baseline.velocity
        for _ in range(PLAN_FLOOR_TRIALS):
            budget.check()
            try:
                motion = constant_speed_motion(velocity, chamfer, limits,
                                               sample_period=sample_period)
                with self._lock:  # a failing trial only steps down: its grid's verdict
                    at_speed = self._assemble(motion, None, rec, robot, chamfer, limits,
                                              options, plan.lower_bound, settle=True)
            except InfeasibleProblem:  # a motion over the time limit: keep the plan
                return plan
            if at_speed.status == "optimal" or not at_speed.verification.reached_depth:
                break
            velocity *= 1 - BASELINE_SPEED_RTOL
        if at_speed.status != "optimal" or (verified and at_speed.duration >= plan.duration):
            return plan
        why = (f"faster than the optimised plan ({plan.duration * 1e3:.4g} ms)"
               if verified else
               f"verified where the optimised plan is {plan.status} ({plan.message})")
        return replace(
            at_speed, status="constant_speed", solver=plan.solver, attempts=plan.attempts,
            message=(f"the best verified constant speed ({baseline.velocity * 1e3:.4g} mm/s; "
                     f"{velocity * 1e3:.4g} mm/s as servo samples) is {why}: its servo "
                     f"samples are returned, verified the same way "
                     f"({at_speed.message.split(': ', 1)[-1]})"))

    @staticmethod
    def _seat(motion: Motion, chamfer: Chamfer, limits: Limits, sample_period: float
              ) -> Motion:
        a_max = limits.max_z_acceleration
        return run_to_rest(motion, chamfer.insertion_depth, limits.max_z_velocity, a_max,
                           effective_jerk(limits.max_z_jerk, a_max, sample_period))

    def _assemble(self, motion: Motion,
                  nlp_point: tuple[BuiltNLP, ProblemData, np.ndarray, np.ndarray, float]
                  | None,
                  rec: SolverRecord, robot: RobotParams, chamfer: Chamfer, limits: Limits,
                  options: _Options, bound: LowerBound, *, quick: bool = False,
                  settle: bool = False) -> Plan:
        """The plan of ``motion``, verified (``quick``, ``settle``: see :func:`_check`)."""
        total = motion.duration
        check_motion_time(chamfer, limits, total)  # a Profile would refuse it, naming its t
        t = servo_samples(total, options.sample_period)
        z, v, a = motion.evaluate(t)
        ver = _check(robot, chamfer, limits, Profile(t, z, v, a), options, quick, settle)
        # on the exact cubic pieces (the run to rest can leave one shorter than a servo could
        # run, which a Profile refuses: a servo horizon's end state did, bench_methods case 0)
        crossing = motion.crossing_time(chamfer.end_depth) if chamfer.touches else 0.0
        T = float(crossing) if crossing is not None else motion.duration
        if nlp_point is None:
            pred_psi, pred_f, pred_d = np.zeros(0), np.zeros((0, t.size)), np.zeros((0, t.size, 2))
        else:
            pred_psi, pred_f, pred_d = _predictions(*nlp_point, t, limits, chamfer)
        if not rec.success:
            status, msg = "not_converged", (
                f"{'the servo planner' if rec.name.startswith('servo') else 'NLP'} did not "
                f"converge: {rec.message}; not to be run (a not-converged "
                "iterate need not keep the z axis's limits); its last iterate's contact "
                f"verification {'passed' if ver.passed else 'failed'} ({ver.reason})")
        elif ver.passed:
            status, msg = "optimal", (
                f"minimum-time plan verified ({chamfer.geometry} contact law, {ver.psi_count} "
                f"directions refined to {math.degrees(VERIFY_REFINE_RESOLUTION):g}°): "
                f"{ver.reason}")
        else:
            status, msg = "unverified", f"verification failed: {ver.reason}"
        if nlp_point is not None and nlp_point[4] > 1.0:
            msg += (f"; the NLP's horizon is stretched in time by {(nlp_point[4] - 1) * 100:.2g} "
                    "% to keep the speed limit between its knots")
        return Plan(status=status, message=msg, duration=T, total_duration=total,
                    stages=(("chamfer", 0.0, T), ("bore", T, total)),
                    sample_period=options.sample_period, t=t, z=z, z_velocity=v,
                    z_acceleration=a, predicted_psi=pred_psi, predicted_force=pred_f,
                    predicted_deflection=pred_d, verification=ver, solver=rec,
                    lower_bound=bound, attempts=(), motion=motion)


@dataclass(frozen=True)
class _Options:
    sample_period: float
    verify_psi_count: int
    force_tolerance: float


def _check(robot: RobotParams, chamfer: Chamfer, limits: Limits, profile: Profile,
           options: _Options, quick: bool, settle: bool = False) -> Verification:
    """The verification of ``profile``; ``quick``: enough of it for the planning loop.

    A quick check is the uniform grid, then its refinement stopped at the first round that
    fails (:func:`solver.verify.refine`). One that passes is the whole verification, the same
    directions in the same batches. One that fails in the bore, or does not reach the seated
    depth or goes past it, stops at that verdict, which the whole verification shares (it
    only adds directions and rounds); its peak is then a lower bound. A peak over the bound
    is refined whole: the loop moves a planning direction to its ψ or tightens by its excess.
    Where the refinement fell back to BDF, all of it is verified again as :func:`verify`
    does. Past the plan's answer-by time (:func:`solver.budget.overdue`) either is the
    uniform grid's verdict where it fails, unrefined (its peak and bore bound then lower
    bounds, as the reason says; nothing remains to decide), the whole verification where it
    passes. So is ``settle``'s, for a caller that needs only the verdict of a failure (the
    floor's trials step down).
    """
    if settle or budget.overdue():
        return verify(robot, chamfer, limits, profile, psi_count=options.verify_psi_count,
                      tolerance=options.force_tolerance, refine_failures=False)

    def whole() -> Verification:
        return verify(robot, chamfer, limits, profile, psi_count=options.verify_psi_count,
                      tolerance=options.force_tolerance)

    if not quick:
        return whole()
    grid = verify(robot, chamfer, limits, profile, psi_count=options.verify_psi_count,
                  tolerance=options.force_tolerance, grid_only=True)
    ver = refine(robot, chamfer, limits, profile, grid, stop_at_failure=True)
    if ver.peak > ver.limit:
        ver = refine(robot, chamfer, limits, profile, grid, failed_grid=grid.final)
    return whole() if ver.integration != grid.integration else ver


def _answer_by(time_budget: float | None, entered: float) -> AbstractContextManager[None]:
    """The planning loop's :func:`solver.budget.answer_by`: what is left of ``time_budget``
    (s) since the call ``entered`` (monotonic s), at least PLAN_MIN_BUDGET; the messages name
    the budget as given."""
    return budget.answer_by(None if time_budget is None else max(
        time_budget - (time.monotonic() - entered), PLAN_MIN_BUDGET), stated=time_budget)


def _key_distance(a: np.ndarray, b: np.ndarray) -> float:
    """How far two NLP parameter vectors (:meth:`solver.nlp.ProblemData.vector`) are apart:
    each matrix by its change relative to its size (Frobenius norms), each scalar relative to
    its own, the 2-norm over them all.

    Not entry by entry: an entry near zero that changes by a large fraction of itself counts
    up to 1 that way however small it is beside its matrix. The default arm's x-y stiffness
    coupling in hand coordinates (K_E[0, 1], -1.7e-3 beside 0.39 on the diagonal) crosses
    zero between joint 1 at 2.00e4 and 2.04e4 N·m/rad, and other small entries move by large
    fractions too, so a neighbour that differed in joint 1 or 2 by 2-10 % was 1.1-2.0 away
    (measured) and planned cold."""
    cuts = np.cumsum(VECTOR_MATRICES)
    parts = [np.linalg.norm(x - y) / (np.linalg.norm(x) + np.linalg.norm(y) + 1e-300)
             for x, y in zip(np.split(a[:cuts[-1]], cuts[:-1]), np.split(b[:cuts[-1]], cuts[:-1]),
                             strict=True)]
    return float(np.linalg.norm([*parts, relative_distance(a[cuts[-1]:], b[cuts[-1]:])]))


def _out_of_time(result: Plan, time_budget: float | None, attempt: int, wanted: str) -> Plan:
    """``result`` with its message saying the loop stopped at its budget before ``wanted``."""
    return replace(result, message=(
        f"{result.message}; the planning loop stopped at its time budget of "
        f"{time_budget:.3g} s after {attempt} solve(s), before the next ({wanted})"))


@dataclass(frozen=True)
class _ServoMemory:
    """A servo plan the planner remembers: its request, samples and what its loop learned."""

    key: np.ndarray
    samples: np.ndarray
    force_ratio: float
    margin: float
    credit: float
    psi: np.ndarray  # its planning directions, exchanged-in ones included


def _servo_key(robot: RobotParams, chamfer: Chamfer, limits: Limits, period: float,
               psi_count: int) -> np.ndarray:
    """What servo requests are matched by: every number of the request, and the grid."""
    return np.concatenate([robot.vector(), chamfer_vector(chamfer),
                           [limits.max_contact_force, limits.max_z_velocity,
                            limits.max_z_acceleration, limits.max_z_jerk or 0.0, period,
                            float(psi_count)]])


def _servo_motion(samples: np.ndarray, period: float) -> Motion:
    """The quintic Hermite through servo samples from rest: the knots are the samples."""
    states = np.array(samples, dtype=float)
    states[0] = 0.0
    n = states.shape[0] - 1
    return Motion(np.arange(n + 1) * period, states, np.diff(states[:, 2]) / period, n)


def _with_servo_predictions(plan: Plan, sol: ServoSolution, psi: np.ndarray, slower: float
                            ) -> Plan:
    """``plan`` with the planning model's forces along ``sol`` at its directions ``psi``
    (no deflections: the servo method predicts none)."""
    return replace(plan, predicted_psi=psi.copy(),
                   predicted_force=_servo_forces(sol, plan.t, slower),
                   predicted_deflection=np.zeros((psi.size, 0, 2)))


def _servo_forces(sol: ServoSolution, t: np.ndarray, slower: float) -> np.ndarray:
    """The planning model's normal force (N) per direction at times t, held after the
    horizon; on the executed time axis, ``slower`` (>= 1) times the model's."""
    pred = sol.prediction
    inside = np.minimum(t, pred.t[-1] * slower)
    return np.stack([np.interp(inside, pred.t * slower, row) for row in pred.normal])


def _horizon_motion(nlp: BuiltNLP, data: ProblemData, w: np.ndarray, chamfer: Chamfer
                    ) -> Motion:
    """The NLP's z(t) over its horizon, in SI units."""
    lay = nlp.layout
    ts, depth = data.time_scale, chamfer.misalignment * math.tan(chamfer.chamfer_angle)
    knots = np.concatenate([[0.0], np.cumsum(w[lay.h] * ts)])
    states = w[lay.z] * np.array([depth, depth / ts, depth / ts**2])
    states[0] = 0.0
    return Motion(knots, states, w[lay.jerk] * depth / ts**3)


def _within_speed(horizon: Motion, v_max: float) -> tuple[Motion, float]:
    """The horizon, all of it run slower if its speed exceeds ``v_max`` between knots, and the
    factor (>= 1).

    The NLP bounds ż at its knots only; inside a piece whose z̈ changes sign ż peaks at
    v0 + z̈0²/(2|j|), measured up to 6e-5 relative over v_max on kinematic-bound plans. Running
    the whole horizon peak/v_max times slower (:meth:`Motion.dilated`) meets every z-axis limit
    at a cost in T of that same ratio. Per-interval rows in the NLP cost up to 2.5x in IPOPT
    iterations on the robustness suite (issue 9's note), for the same 6e-5.
    """
    peak = horizon.peak_speed()
    if not peak > v_max:  # within the limit, or not finite (refused downstream, by field)
        return horizon, 1.0
    factor = peak / v_max
    return horizon.dilated(factor), factor


def _predictions(nlp: BuiltNLP, data: ProblemData, w: np.ndarray, psi: np.ndarray,
                 slower: float, t: np.ndarray, limits: Limits, chamfer: Chamfer
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """NLP-predicted force (N) and deflection (m) per planning ψ at times t, linear between
    collocation points and held after the horizon; on the time axis of the executed horizon,
    ``slower`` (>= 1) times the NLP's (:func:`_within_speed`)."""
    lay = nlp.layout
    h = w[lay.h] * data.time_scale * slower
    knots = np.concatenate([[0.0], np.cumsum(h)])
    n_psi = psi.size
    t_all = np.concatenate([[0.0], (knots[:-1, None] + np.outer(h, nlp.tau)).ravel()])
    force = np.concatenate([np.zeros((n_psi, 1)),
                            point_forces(nlp, data, w, psi).reshape(n_psi, -1)], axis=1)
    defl = np.concatenate([np.zeros((n_psi, 1, 2)),
                           w[lay.x_col[..., 0:2]].reshape(n_psi, -1, 2)], axis=1)
    inside = np.minimum(t, knots[-1])
    pred_f = limits.max_contact_force * np.stack(
        [np.interp(inside, t_all, force[j]) for j in range(n_psi)])
    pred_d = chamfer.misalignment * np.stack(
        [np.stack([np.interp(inside, t_all, defl[j, :, i]) for i in range(2)], axis=1)
         for j in range(n_psi)])
    return psi.copy(), pred_f, pred_d


def _direction_repair(v: Verification, psi: np.ndarray, grid: int,
                      history: list[Attempt]) -> tuple[str | None, float, int]:
    """What the servo loop does about a failed verdict's worst direction: ``"exchange"`` (a
    planning direction more, there), ``"move"`` (the nearest planning direction onto it) or
    None (a tighter bound or energy margin instead); with that direction (rad, modulo π: the
    servo planner's directions are a list of its own, not NLP slots) and the index of the
    planning direction nearest it.

    The worst direction is the peak's where the peak is over the limit, else the bore
    bound's. A worst direction more than PLAN_EXCHANGE_MIN_GAP from every planning direction
    joins them,
    while they number fewer than ``grid`` + PLAN_MAX_EXCHANGES (so that directions carried
    over from neighbour to neighbour stay bounded): the default arm with all joints x1.05
    moved its verified peak from 36.15 to 36.04 N in two tightenings. A peak over the limit
    just beside a planning direction (more than the verifier's resolution away) sits on a
    steep maximum over ψ, the edge law's cusp at the corner: from its flank a tighter bound
    need not reach the top (the same neighbour's plan came back the same three times,
    22.633-22.634 ms at 36.2 N), so that direction moves onto it, PLAN_MAX_EXCHANGES times
    at most.
    """
    over = v.peak > v.limit
    worst = float(np.mod(v.worst_psi if over else v.bore_worst_psi, math.pi))
    distances = _angle_distances(worst, psi)
    nearest = int(np.argmin(distances))
    gap = float(distances[nearest])
    if gap > PLAN_EXCHANGE_MIN_GAP and psi.size < grid + PLAN_MAX_EXCHANGES:
        return "exchange", worst, nearest
    if over and VERIFY_REFINE_RESOLUTION < gap <= PLAN_EXCHANGE_MIN_GAP and \
            sum(a.action == "move" for a in history) < PLAN_MAX_EXCHANGES:
        return "move", worst, nearest
    return None, worst, nearest


def _redirected(psi: np.ndarray, action: str, worst: float, nearest: int) -> np.ndarray:
    """The servo loop's planning directions (rad, sorted) after :func:`_direction_repair`'s
    ``action``: ``worst`` added ("exchange"), or put in place of direction ``nearest``
    ("move")."""
    if action == "exchange":
        return np.sort(np.append(psi, worst))
    if action != "move":
        raise ValueError(f"no directions to change for {action!r}")
    out = np.array(psi, dtype=float)
    out[nearest] = worst
    return np.sort(out)


def _check_method(method: str) -> None:
    if method not in PLAN_METHODS:
        raise InvalidParameter(f"method must be one of {', '.join(PLAN_METHODS)}",
                               field="method")


def _resolved(psi_count: int, intervals: int, method: str, data: ProblemData) -> Shape:
    """The NLP shape of ``method`` for the request ``data`` describes: shooting with the
    sub-steps that resolve its fastest mode in contact (:func:`solver.nlp.shooting_substeps`);
    ``"auto"``: shooting where PLAN_AUTO_SUBSTEPS of them do and functions are compiled,
    collocation otherwise."""
    _check_method(method)
    if method == "collocation" or (method == "auto" and not jit_available()):
        # interpreted, shooting's sub-step Hessian (22k operations) costs more than
        # collocation's interval (6k)
        return Shape(psi_count, intervals, "collocation")
    try:
        q = shooting_substeps(data, intervals)
    except InvalidParameter:
        if method == "shooting":
            raise
        return Shape(psi_count, intervals, "collocation")  # too stiff for shooting here
    if method == "auto" and q > PLAN_AUTO_SUBSTEPS:
        return Shape(psi_count, intervals, "collocation")
    return Shape(psi_count, intervals, "shooting", q)


def plan_shape(robot: RobotParams, chamfer: Chamfer, limits: Limits, *,
               psi_count: int = NLP_DEFAULT_PSI_COUNT, intervals: int = NLP_DEFAULT_INTERVALS,
               method: str = NLP_DEFAULT_METHOD, sample_period: float = DEFAULT_SAMPLE_PERIOD,
               force_tolerance: float = 0.0) -> Shape:
    """The NLP shape :meth:`Planner.plan` solves this request with (what a service builds
    before it is ready: the default robot's)."""
    bound = lower_bound(robot, chamfer, limits, Shape(psi_count, intervals).psi)
    corner = chamfer.checked_corner(limits.max_contact_force * (1 + force_tolerance))
    return _resolved(psi_count, intervals, method, problem_data(
        robot, chamfer, limits, sample_period=sample_period,
        time_scale=max(bound.time, 1e-4), horizon_depth=corner))


_DEFAULT_PLANNER = Planner()


def plan(robot: RobotParams, chamfer: Chamfer, limits: Limits, **options: object) -> Plan:
    """Plan with the process-wide :class:`Planner`; see :meth:`Planner.plan` for options."""
    return _DEFAULT_PLANNER.plan(robot, chamfer, limits, **options)  # type: ignore[arg-type]


def floor(plan: Plan, baseline: ConstantSpeedBaseline, robot: RobotParams, chamfer: Chamfer,
          limits: Limits, **options: object) -> Plan:
    """:meth:`Planner.floor` with the process-wide :class:`Planner`."""
    return _DEFAULT_PLANNER.floor(plan, baseline, robot, chamfer, limits,
                                  **options)  # type: ignore[arg-type]
