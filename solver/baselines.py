"""Baselines an optimal plan is compared with, each checked by the same verifier.

* Constant speed: the z axis accelerates from rest as hard as its limits allow to a speed v,
  then holds it. The best v is the largest found whose verified peak force is within the
  bound, bracketed to 1 % (the speed just above it fails, and is reported). The verified peak
  is not monotone in v (a stage that ends in step with the arm's ringing leaves it calmer),
  so "largest found" is what the search can promise (see :func:`largest_passing`).
* The paper's step synthesis (Sect. V): the worst-case envelope over ψ of the compatible
  depth under a step lateral force of the allowed size, N_max (sin α − μ cos α). It assumes the
  force is there from the first instant; with a stiff contact it is not, and its verified peak
  shows by how much that assumption misleads.
"""

from __future__ import annotations

import itertools
import math
import threading
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from solver import budget
from solver.axis import Motion, at_rest, effective_jerk, run_to_rest, velocity_change
from solver.certificate import force_after
from solver.constants import (
    BASELINE_HORIZON_FACTOR,
    BASELINE_ISLAND_PROBES,
    BASELINE_ISLAND_SCORE,
    BASELINE_MAX_EVALUATIONS,
    BASELINE_MEMORY,
    BASELINE_MEMORY_DISTANCE,
    BASELINE_MEMORY_SPREAD,
    BASELINE_MODEL_DIRECTIONS,
    BASELINE_MODEL_FIRST,
    BASELINE_MODEL_GUARD,
    BASELINE_MODEL_RTOL,
    BASELINE_MODEL_SPREAD,
    BASELINE_MODEL_STEP,
    BASELINE_MODEL_TRIALS,
    BASELINE_REFINE_NEAR,
    BASELINE_SPEED_RTOL,
    DEFAULT_SAMPLE_PERIOD,
    MIN_Z_VELOCITY,
    PSI_STUDY_COUNT,
    SERVO_MAX_PERIODS,
    SYNTHESIS_PIECES,
    SYNTHESIS_SAMPLES,
    VERIFY_PSI_COUNT,
)
from solver.errors import InfeasibleProblem, InvalidParameter, NotConverged
from solver.model import linearize
from solver.params import Chamfer, Limits, RobotParams, nearest_key
from solver.planning_model import PlanningModel, substeps
from solver.profile import Profile
from solver.response import paper_synthesis, step_responses
from solver.verify import Verification, damped, grid_count, refine, verify


@dataclass(frozen=True)
class Search:
    """Outcome of :func:`largest_passing`."""

    value: float  # largest x found to pass (0 if none)
    passed: Verification | None  # its verification
    rejected: float | None  # smallest x found to fail above it (None if the top passes)
    evaluations: int


class BelowRange(Exception):
    """Raised by a search's check: nothing exists to verify at this x, nor at any smaller x.

    (The paper's synthesis with a step too small to move the arm by e never reaches Δz_end.)
    """


def _score(ver: Verification | None) -> float:
    """How far a verification is from its limit: the larger of peak and bore bound over it."""
    if ver is None:
        return math.inf
    return max(ver.peak, ver.bore_bound) / ver.limit


def largest_passing(check: Callable[[float], Verification | None], top: float, *,
                    rtol: float = BASELINE_SPEED_RTOL,
                    at_top: Verification | None = None,
                    start: float | None = None,
                    confirm: Callable[[float, Verification], Verification] | None = None
                    ) -> Search:
    """The largest x in (0, top] whose verification passes, bracketed to ``rtol``.

    For a speed (or a step size) the verified peak force grows like a power of x, close to
    the first: the arm is linear near θ0 and so is the contact while it holds. So each new
    trial is where the line through the bracket's ends in log(score)-log(x) meets score 1
    (score = peak or bore bound over the limit, whichever is larger; before a pass is found,
    the power from the last two failures; after two refined passes in a row, the line through
    those two), placed just inside the bracket so that one trial on each side closes it, or,
    where that crossing is within 0.9 ``rtol`` of a pass, just above the pass (predicted to
    fail, which closes the bracket: a failure costs a screened grid, a pass its refinement).
    A power law is found exactly that way; a linear secant in x crept up one side for convex
    scores (24 trials without a bracket for score ∝ x³ from 60x above). Bisection in log(x)
    takes over when the model misleads (three trials in a row on one side, a score that is
    not finite or not positive, a trial outside the bracket), so the search is never much
    slower than bisection. ``check`` returns None when the verifier could not run (counted
    as failing). ``at_top`` is a verification of ``top`` the caller already has (then
    ``check(top)`` is not run); ``evaluations`` counts calls of ``check``.

    ``check`` raises :class:`BelowRange` where no candidate exists (and none below): that x
    becomes a floor, and the search keeps above it. When nothing has passed and the floor
    and the smallest failure are ``rtol`` apart, no x passes (to that resolution) and the
    search ends. Without this a search for a pass below the floor halved x (and, for the
    synthesis, doubled its simulated horizon) for all BASELINE_MAX_EVALUATIONS trials.

    ``start`` in (0, top) is an estimate of the answer to try first. It only moves the first
    trial: a failure there bounds the bracket from above (``top`` is then never run), a pass
    from below (``top`` is run next, as without it). A first trial at ``top`` far above the
    answer misleads the power model (at v_max the chamfer time is mostly the ramp).

    The score need not grow with x everywhere: a constant speed whose chamfer stage ends in
    step with the arm's ringing leaves it calmer at the corner (robustness case 4: 89.9-98 ms
    pass, 101 ms fails, 103.5 ms passes). Once the bracket is closed, the middles of the
    widest gaps between two failures above it whose scores are both within
    BASELINE_ISLAND_SCORE of the limit are tried (BASELINE_ISLAND_PROBES of them at most); a
    pass there is bracketed in turn. So the answer is the largest pass found, not a proof
    that nothing faster passes: an island the samples do not hint at can be missed.

    ``check`` may return provisional results (``final`` False: a uniform grid that passed,
    ``verify(..., grid_only=True)``) when ``confirm(x, provisional)`` completes them. The
    refinement can only raise a score, and near the limit it decides the verdict (on the
    robustness suite it raised near-limit trials' scores by up to 1.3 %, more than the
    bracket's width): a provisional pass scoring above 1 / (1 + BASELINE_REFINE_NEAR) is
    confirmed at once.
    One further below stays provisional, and is confirmed only if it ends as the answer (a
    trial's refinement costs as much as its grid). If the answer then fails, it becomes the
    smallest failure and the search resumes below it. The answer returned is always
    confirmed.

    Past the answer-by time (:func:`solver.budget.overdue`) the search stops as at
    BASELINE_MAX_EVALUATIONS: the largest pass so far, confirmed, is the answer, and the
    smallest failure above it (``rejected``) says how wide the bracket was left.
    """
    evaluations = 0
    failures: list[tuple[float, float]] = []  # every failing trial, (x, score)
    passes: list[tuple[float, float, Verification]] = []  # every (provisional) pass

    def holds(ver: Verification | None) -> bool:
        """A pass, or a provisional one (its uniform grid passed)."""
        return ver is not None and (ver.passed or not ver.final)

    def refined(x: float, provisional: Verification) -> Verification:
        nonlocal evaluations
        if confirm is None:
            raise ValueError("check returned a provisional pass and there is no confirm")
        evaluations += 1
        return confirm(x, provisional)

    def run(x: float) -> tuple[float, Verification | None]:
        nonlocal evaluations
        evaluations += 1
        ver = check(x)
        if ver is not None and not ver.final and \
                _score(ver) * (1 + BASELINE_REFINE_NEAR) > 1.0:
            ver = refined(x, ver)
        score = _score(ver)
        if holds(ver):
            passes.append((x, score, ver))  # type: ignore[arg-type]
        else:
            failures.append((x, score))
        return score, ver

    floor = 0.0  # largest x known to have no candidate
    lo, lo_ver, s_lo = 0.0, None, 0.0
    hi, s_hi = top, math.nan

    def confirmed() -> bool:
        """Refine the answer lo if it is provisional; if it then fails, fall back to the
        largest pass below it. True when lo is confirmed or there is no pass at all."""
        nonlocal lo, lo_ver, s_lo, hi, s_hi
        while lo_ver is not None and not lo_ver.final:
            full = refined(lo, lo_ver)
            passes[:] = [p for p in passes if p[0] != lo]
            if full.passed:
                lo_ver, s_lo = full, _score(full)
                passes.append((lo, s_lo, full))
                return True
            failures.append((lo, _score(full)))
            hi, s_hi = lo, _score(full)
            lo, s_lo, lo_ver = max(passes, key=lambda p: p[0], default=(0.0, 0.0, None))
            if evaluations < BASELINE_MAX_EVALUATIONS:
                return False  # search the new bracket
        return True

    if at_top is None and start is not None and 0.0 < start < top:
        try:
            s, ver = run(start)
        except BelowRange:
            floor = start
        else:
            if holds(ver):
                lo, lo_ver, s_lo = start, ver, s
            else:
                hi, s_hi = start, s
    if hi == top:
        if at_top is None:
            try:
                s_hi, ver = run(top)
            except BelowRange:
                while not confirmed():  # settle on a confirmed pass below, if any
                    pass
                return Search(lo, lo_ver, top if lo_ver is not None else None, evaluations)
        else:
            s_hi, ver = _score(at_top), at_top
            if holds(at_top):
                passes.append((top, s_hi, at_top))
            else:
                failures.append((top, s_hi))
        if holds(ver):
            lo, lo_ver, s_lo = top, ver, s_hi
            if confirmed() and lo == top:
                return Search(top, lo_ver, None, evaluations)
    probed: set[tuple[float, float]] = set()
    while True:
        far: tuple[float, float] | None = None  # the failure before hi, (x, score)
        below: tuple[float, float] | None = None  # the pass before lo, (x, score)
        last, streak = False, 0  # outcome of the last trial and how many in a row had it
        while evaluations < BASELINE_MAX_EVALUATIONS and not budget.overdue() and \
                (lo_ver is None or hi - lo > rtol * lo) and \
                not (lo_ver is None and floor > 0.0 and hi - floor <= rtol * floor):
            # A bracket within (1 + rtol)² closes at its middle in log(x) whichever way that
            # trial goes; a guess just below the crossing closes it only if it passes
            # (measured: one trial of eight saved on the default arm).
            closing = lo_ver is not None and hi <= lo * (1 + rtol) ** 2
            modelled = not closing and math.isfinite(s_hi) and s_hi > 1.0 and streak < 3
            cross = math.nan
            if modelled and lo_ver is None:
                # score ∝ x^b: b from the last two failures (1 after the first)
                b = 1.0
                if far is not None and math.isfinite(far[1]) and far[1] > s_hi:
                    b = min(max(math.log(far[1] / s_hi) / math.log(far[0] / hi), 0.25), 4.0)
                cross = hi * math.exp(-math.log(s_hi) / b)
            elif modelled and 0.0 < s_lo < 1.0:
                g_lo, g_hi = math.log(s_lo), math.log(s_hi)
                cross = math.exp(math.log(lo) + g_lo * math.log(lo / hi) / (g_hi - g_lo))
                if last and below is not None and 0.0 < below[1] < s_lo:
                    # After a pass, the line through the last two passes, not to hi (regula
                    # falsi): with hi far above (v_max after a passing start) and a score
                    # flatter near the limit than over the bracket, the line to hi placed
                    # each guess just above the last pass, and the search crept up in passes,
                    # each a refinement (0.76, 0.30, 0.12 % steps on a default neighbour).
                    # A crossing at or above hi, whose trial failed, refutes that line: the
                    # line to hi stays (capped at hi, its guesses were failures just below it,
                    # a review found, each moving hi by 0.45 %).
                    b = min(max(math.log(s_lo / below[1]) / math.log(lo / below[0]), 0.25),
                            4.0)
                    through = lo * math.exp(-g_lo / b)
                    if through < hi:
                        cross = through
            if math.isfinite(cross):
                # just below the crossing (to pass), or, where the crossing lies below the
                # trial that closes the bracket above a pass, that trial (predicted to fail:
                # a screened grid, where a pass costs its refinement)
                above_pass = lo * (1 + 0.9 * rtol)
                near = lo_ver is not None and cross <= above_pass
                guess = above_pass if near else cross * (1 - 0.45 * rtol)
            else:  # the model misleads: bisect log(x) (x itself while nothing has passed)
                guess = math.sqrt(lo * hi) if lo > 0 else 0.5 * hi
                streak = 0
            base = max(lo, floor)
            if not base < guess < hi:
                guess = math.sqrt(base * hi) if base > 0 else 0.5 * hi
            try:
                s, ver = run(guess)
            except BelowRange:
                floor = guess
                continue
            passed = holds(ver)
            streak = streak + 1 if passed == last else 1
            last = passed
            if passed:
                # refined scores only: a grid's, far below the limit, is no slope near it
                final = ver is not None and ver.final
                below = (lo, s_lo) if lo_ver is not None and lo_ver.final and final else None
                lo, lo_ver, s_lo = guess, ver, s
            else:
                far, hi, s_hi = (hi, s_hi), guess, s
        if lo_ver is None or evaluations >= BASELINE_MAX_EVALUATIONS or budget.overdue():
            if confirmed():
                break
            continue
        # a pass between two near-failures above the bracket (see above)
        above = sorted(f for f in failures if f[0] > lo)
        gaps = [(a, b, sb) for (a, sa), (b, sb) in itertools.pairwise(above)
                if b > a * (1 + rtol) ** 2 and (a, b) not in probed
                and max(sa, sb) <= 1 + BASELINE_ISLAND_SCORE]
        if not gaps or len(probed) >= BASELINE_ISLAND_PROBES or budget.overdue():
            if confirmed():
                break
            continue
        a, b, s_b = max(gaps, key=lambda g: g[1] / g[0])  # the widest first
        probed.add((a, b))
        try:
            s, ver = run(math.sqrt(a * b))
        except BelowRange:  # pragma: no cover - no floor lies above a pass
            continue
        if holds(ver):  # bracket the island: (this pass, b)
            lo, lo_ver, s_lo, hi, s_hi = math.sqrt(a * b), ver, s, b, s_b
    smallest_above = min((f[0] for f in failures if f[0] > lo), default=None)
    return Search(lo, lo_ver, hi if lo_ver is None else smallest_above, evaluations)


def _closest(scores: np.ndarray | None, ver: Verification, psi_count: int) -> np.ndarray:
    """Per grid direction, the latest trial's larger of peak force and bore bound there (N):
    its directions are grid directions, all of them or the screened ones."""
    out = np.zeros(psi_count) if scores is None else scores.copy()
    index = np.rint(ver.psi * psi_count / (2 * math.pi)).astype(int) % psi_count
    # a non-finite peak or bound (a failed simulation, no bound had) ranks first; the others
    # keep an older trial's scores after a screened failure (they only order the next screen)
    score = np.maximum(ver.peak_contact_force, ver.grid_bore_bound)
    out[index] = np.where(np.isfinite(score), score, np.finfo(float).max)
    return out


def constant_speed_profile(velocity: float, chamfer: Chamfer, limits: Limits, *,
                           sample_period: float = DEFAULT_SAMPLE_PERIOD) -> Profile:
    """:func:`constant_speed_motion`'s exact profile (its samples at the phase changes)."""
    return constant_speed_motion(velocity, chamfer, limits, sample_period=sample_period).profile()


def constant_speed_motion(velocity: float, chamfer: Chamfer, limits: Limits, *,
                          sample_period: float = DEFAULT_SAMPLE_PERIOD) -> Motion:
    """Up to ``velocity`` at the axis limits, held until the peg is in the bore, then seated.

    The speed is reached by a jerk-limited S-curve (the jerk limit, or a_max per servo period
    without one) and held until z is past the chamfer's corner; from there the axis runs to
    the seated depth and stops as fast as it can (:func:`solver.axis.run_to_rest`), as a plan
    does. Knots only at the phase changes: every piece is a cubic, which the quintic Hermite
    form of :class:`Profile` reproduces exactly.
    """
    a_max = limits.max_z_acceleration
    j_max = effective_jerk(limits.max_z_jerk, a_max, sample_period)
    motion = at_rest().then(velocity_change(0.0, velocity, a_max, j_max))
    corner = chamfer.corner_depth(limits.max_contact_force)
    z_ramp = float(motion.states[-1, 0])
    if z_ramp < corner:
        motion = motion.then([((corner - z_ramp) / velocity, 0.0)])
    return run_to_rest(motion, chamfer.insertion_depth, limits.max_z_velocity, a_max, j_max)


@dataclass(frozen=True)
class ConstantSpeedBaseline:
    """The fastest constant-speed insertion the verifier accepts (SI units).

    Attributes
    ----------
    velocity : m/s
        Largest speed found safe (0 if none within BASELINE_MAX_EVALUATIONS verifier runs).
    duration : s
        Its time to Δz_end (the chamfer stage).
    verification : Verification
        Its verification.
    rejected_velocity : m/s
        The smallest speed found unsafe above it (None if v_max itself is safe).
    evaluations : int
        Verifier runs spent on the bisection.
    """

    velocity: float
    duration: float
    verification: Verification | None
    rejected_velocity: float | None
    evaluations: int


def _model_scores(robot: RobotParams, chamfer: Chamfer, limits: Limits, *,
                  sample_period: float, tolerance: float
                  ) -> Callable[[float, np.ndarray], np.ndarray] | None:
    """The planning model's score of a constant speed v (m/s) per direction ψ (rad, (m,)):
    the larger of its predicted peak force and the certificate of its predicted energy at the
    bore's entry, (m,) N (see :func:`predicted_constant_speed`). None where the model does not
    apply; the function raises _NoPrediction where it cannot run that speed."""
    if damped(robot, chamfer) or not chamfer.touches:
        return None
    lin = linearize(robot)
    try:
        q = substeps(lin, chamfer, sample_period)  # the sub-step the contact needs
    except InvalidParameter:
        return None
    corner = chamfer.corner_depth(limits.max_contact_force * (1 + tolerance))  # the verifier's

    def scores(v: float, psi: np.ndarray) -> np.ndarray:
        budget.check()
        motion = constant_speed_motion(v, chamfer, limits, sample_period=sample_period)
        crossing = motion.crossing_time(corner)
        if crossing is None:
            raise _NoPrediction
        # periods that end exactly at the corner, where the certificate takes the energy: the
        # linear model's bore is not energy-exact, and a horizon ending a period past it
        # made the score jump with the period count (the speed found moved by 2 %)
        n = max(1, math.ceil(crossing / sample_period))
        if n > SERVO_MAX_PERIODS:
            raise _NoPrediction
        period = crossing / n
        at = PlanningModel(robot, chamfer, period, substep_count=q)
        z, rate, acc = motion.evaluate(np.arange(n + 1) * period)
        pred = at.predict(np.stack([z[:-1], rate[:-1], acc[:-1]], axis=1),
                          np.diff(acc) / period, psi, interpreted=True)
        bore = force_after(lin, chamfer, psi, pred.energy)
        return np.maximum(np.max(pred.normal, axis=1), bore)

    return scores


def predicted_constant_speed(robot: RobotParams, chamfer: Chamfer, limits: Limits, *,
                             sample_period: float = DEFAULT_SAMPLE_PERIOD,
                             tolerance: float = 0.0) -> float | None:
    """The planning model's largest constant speed (m/s): where its predicted peak force and
    the certificate of its predicted energy at the bore's entry stay within the limit.

    The model (:class:`solver.planning_model.PlanningModel`: the linearised arm, discretised
    exactly, and the verifier's contact law) runs :func:`constant_speed_motion` from first
    contact to the corner's crossing, in as many periods as the servo's, each a little shorter
    so that the last ends there, on BASELINE_MODEL_DIRECTIONS directions over [0, π) (the linear
    arm is symmetric under ψ -> ψ + π); its score is max(peak, certificate) / limit, and the
    speed where it crosses 1 is found by false position in log-log (from
    BASELINE_MODEL_FIRST of v_max), to BASELINE_MODEL_RTOL. It predicts where the verified
    answer is; it proves nothing (the search verifies every trial). None where it does not
    apply: a damped arm (its bore's decay is the verifier's windows, which the model does
    not run), a servo period too long for the contact, a chamfer stage of more than
    SERVO_MAX_PERIODS periods, or no crossing within BASELINE_MODEL_TRIALS simulations.
    """
    scores = _model_scores(robot, chamfer, limits, sample_period=sample_period,
                           tolerance=tolerance)
    if scores is None:
        return None
    psi = np.arange(BASELINE_MODEL_DIRECTIONS) * (math.pi / BASELINE_MODEL_DIRECTIONS)
    limit = limits.max_contact_force * (1 + tolerance)
    top = limits.max_z_velocity

    def log_score(v: float) -> float:
        worst = float(np.max(scores(v, psi)))
        if math.isnan(worst):
            raise _NoPrediction  # never a pass
        return math.log(worst / limit) if worst > 0 else -math.inf

    v = BASELINE_MODEL_FIRST * top
    trials = 0
    try:
        f = log_score(v)
        trials += 1
        lo, f_lo, hi, f_hi = (v, f, math.nan, math.nan) if f <= 0 else (math.nan, math.nan, v, f)
        while (math.isnan(lo) or math.isnan(hi)) and trials < BASELINE_MODEL_TRIALS:
            if math.isnan(hi) and lo >= top:
                return top  # passes at v_max: nothing to bracket
            v = min(BASELINE_MODEL_STEP * lo, top) if math.isnan(hi) else hi / BASELINE_MODEL_STEP
            f = log_score(v)
            trials += 1
            if f <= 0:
                lo, f_lo = v, f
            else:
                hi, f_hi = v, f
        side = 0  # Illinois: halve the value of an end kept twice in a row
        while not (math.isnan(lo) or math.isnan(hi)) and hi > lo * (1 + BASELINE_MODEL_RTOL) \
                and trials < BASELINE_MODEL_TRIALS:
            a, b = math.log(lo), math.log(hi)
            # false position where both ends' scores are finite (force_after is inf where it
            # has no bound), the middle otherwise; never closer to an end than the guard
            x = b - f_hi * (b - a) / (f_hi - f_lo) \
                if math.isfinite(f_lo) and math.isfinite(f_hi) else 0.5 * (a + b)
            guard = BASELINE_MODEL_GUARD * (b - a)
            v = math.exp(min(max(x, a + guard), b - guard))
            f = log_score(v)
            trials += 1
            if f <= 0:
                lo, f_lo = v, f
                if side == -1:
                    f_hi /= 2
                side = -1
            else:
                hi, f_hi = v, f
                if side == 1:
                    f_lo /= 2
                side = 1
    except _NoPrediction:
        return None
    if not math.isnan(lo) and lo >= top:
        return top
    return None if math.isnan(lo) or math.isnan(hi) else lo


def _model_priority(robot: RobotParams, chamfer: Chamfer, limits: Limits, v: float,
                    count: int, *, sample_period: float, tolerance: float
                    ) -> np.ndarray | None:
    """The planning model's score of constant speed ``v`` (m/s) at each of the verifier's
    ``count`` grid directions, (count,) N, finite (no bound ranks first, as in _closest);
    None where the model does not run it, or ``v`` is not below v_max (the search then
    starts at v_max, which a model prediction within BASELINE_MODEL_SPREAD of it gives)."""
    if not 0.0 < v < limits.max_z_velocity:  # no trial there (largest_passing: none)
        return None
    scores = _model_scores(robot, chamfer, limits, sample_period=sample_period,
                           tolerance=tolerance)
    if scores is None:
        return None
    try:
        out = scores(v, np.linspace(0.0, 2 * math.pi, count, endpoint=False))
    except (_NoPrediction, InfeasibleProblem, InvalidParameter):  # nothing to order by
        return None
    return np.where(np.isfinite(out), out, np.finfo(float).max)


class _NoPrediction(Exception):
    """The planning model cannot run this constant speed (see predicted_constant_speed)."""


def speed_key(robot: RobotParams, chamfer: Chamfer, limits: Limits, *, psi_count: int,
              tolerance: float, sample_period: float) -> tuple[str, np.ndarray]:
    """What :class:`SpeedMemory` matches searches by: the contact law, and every number of the
    request that the search depends on, shape (38,) (a jerk limit of None as 0)."""
    numbers = [robot.vector(),
               [chamfer.chamfer_angle, chamfer.friction, chamfer.radius, chamfer.misalignment,
                chamfer.contact_stiffness, chamfer.contact_damping, chamfer.clearance,
                chamfer.insertion_depth],
               [limits.max_contact_force, limits.max_z_velocity, limits.max_z_acceleration,
                limits.max_z_jerk or 0.0, psi_count, tolerance, sample_period]]
    return chamfer.geometry, np.concatenate([np.asarray(x, dtype=float) for x in numbers])


@dataclass(frozen=True)
class _Remembered:
    law: str
    key: np.ndarray
    answer: float  # the verified best constant speed, m/s
    closest: np.ndarray | None  # its search's last per-direction scores (N), see _closest


class SpeedMemory:
    """What the constant-speed searches of one process found, for the next similar request.

    Each search that closed its bracket leaves its request's :func:`speed_key`, the verified
    answer and the per-direction scores of its last trial (the last BASELINE_MEMORY of them).
    A request within BASELINE_MEMORY_DISTANCE of one (the same law; every number by its change
    relative to its size, the 2-norm over them) searches from the nearest's answer
    (:func:`best_constant_speed`). Only where the first trial falls changes, never what decides
    a trial; the answer can differ from a search without memory as any two starts can: within
    the bracket (BASELINE_SPEED_RTOL) where the verified score rises with the speed, further
    where it does not (a stage ending in step with the arm's ringing, see
    :func:`largest_passing`). Thread-safe: the service searches beside its plans.
    """

    def __init__(self, size: int = BASELINE_MEMORY) -> None:
        if size < 1:
            raise InvalidParameter("a speed memory holds at least one search", field="size")
        self._size = size
        self._lock = threading.Lock()
        self._entries: list[_Remembered] = []

    def nearest(self, law: str, key: np.ndarray) -> _Remembered | None:
        """The remembered search nearest ``key`` under ``law``, if within
        BASELINE_MEMORY_DISTANCE (none for a key that is not finite)."""
        with self._lock:
            entries = [e for e in self._entries if e.law == law]
        k = nearest_key([e.key for e in entries], key, BASELINE_MEMORY_DISTANCE)
        return None if k is None else entries[k]

    def remember(self, law: str, key: np.ndarray, answer: float,
                 closest: np.ndarray | None = None) -> None:
        """Keep one answered search: its speed (m/s, positive and finite) and its last
        trial's score per grid direction (N), if it had one."""
        if not (math.isfinite(answer) and answer > 0):
            raise InvalidParameter("a remembered search needs a positive, finite answer",
                                   field="answer")
        if not np.all(np.isfinite(key)):
            raise InvalidParameter("a remembered search needs a finite key", field="key")
        with self._lock:
            self._entries.append(_Remembered(
                law, key.copy(), answer, None if closest is None else closest.copy()))
            del self._entries[:-self._size]

    def __len__(self) -> int:
        with self._lock:
            return len(self._entries)


def best_constant_speed(robot: object, chamfer: Chamfer, limits: Limits, *,
                        psi_count: int = VERIFY_PSI_COUNT, tolerance: float = 0.0,
                        sample_period: float = DEFAULT_SAMPLE_PERIOD,
                        memory: SpeedMemory | None = None) -> ConstantSpeedBaseline:
    """The largest verified cruise speed, to BASELINE_SPEED_RTOL (see :func:`largest_passing`).

    The search's first trial (``start`` in :func:`largest_passing`) is BASELINE_MODEL_SPREAD
    above the planning model's prediction (:func:`predicted_constant_speed`); where it makes
    none (a damped arm; see there), v_max. Only the trials move: every answer is verified as
    before. Nothing of a plan is used, so the answer is the request's alone, whichever plan
    came before it or runs beside it (the service and ``scara-insert`` search it while the
    plan is optimised, app.jobs.plan_job).

    ``memory`` (:class:`SpeedMemory`): where it holds a similar request's search, the first
    trial is BASELINE_MEMORY_SPREAD above that one's answer, screened by its last trial's
    directions, and the model's prediction is not made. As with the model's start, only the
    first trial moves: a failure there bounds the bracket from above, a pass is followed by
    v_max, and the answer is verified as without memory; it depends on what the memory held
    (where the verified score is not monotone in the speed, two starts can end on different
    passes). A search that closed its bracket is remembered (one stopped by its trial cap or
    its answer-by time is not), a damped arm's too.

    (The search on a damped arm once started at the speed that covers Δz_end in the plan's
    chamfer time. On the damped preset and four variants of it (friction 0.2, misalignment
    x0.8, contact 2e7 N/m, damping x2), from v_max it took 8-13 trials and 14.9 s in all
    against 6-16 and 18.9 s, its answers within 1.1 % of the others, and it no longer has to
    wait for the plan; measured when the start was dropped, issue 29.)
    """

    def profile(v: float) -> Profile:
        return constant_speed_profile(v, chamfer, limits, sample_period=sample_period)

    # where the trials so far came closest to the limit, per grid direction: the next trial
    # simulates those first and stops there if they fail (see ``priority`` in verify)
    closest: np.ndarray | None = None
    count = grid_count(robot, chamfer, psi_count)  # type: ignore[arg-type]

    def check(v: float) -> Verification:
        nonlocal closest
        ver = verify(robot, chamfer, limits, profile(v),  # type: ignore[arg-type]
                     psi_count=psi_count, tolerance=tolerance, grid_only=True,
                     priority=closest)
        closest = _closest(closest, ver, count)
        return ver

    def confirm(v: float, grid: Verification) -> Verification:
        return refine(robot, chamfer, limits, profile(v), grid,  # type: ignore[arg-type]
                      stop_at_failure=True)

    start = None
    law, key = speed_key(robot, chamfer, limits, psi_count=psi_count,  # type: ignore[arg-type]
                         tolerance=tolerance, sample_period=sample_period)
    similar = memory.nearest(law, key) if memory is not None else None
    top = limits.max_z_velocity
    if similar is not None:
        # just above a similar request's answer (its v_max: none, v_max is tried first), its
        # last trial's directions screened first
        start = similar.answer * (1 + BASELINE_MEMORY_SPREAD)
        if similar.closest is not None and similar.closest.shape == (count,):
            closest = similar.closest.copy()
    else:
        predicted = predicted_constant_speed(robot, chamfer, limits,  # type: ignore[arg-type]
                                             sample_period=sample_period, tolerance=tolerance)
        if predicted is not None:
            # just above the model's crossing: a failure there is cheap (its first batch of
            # directions fails) and bounds the bracket close above the answer
            start = predicted * (1 + BASELINE_MODEL_SPREAD)
            # the first trial screens the directions the model scores highest there (a trial's
            # own scores order the later ones): a first failure costs one batch, not the grid
            closest = _model_priority(robot, chamfer, limits,  # type: ignore[arg-type]
                                      start, count, sample_period=sample_period,
                                      tolerance=tolerance)
    found = largest_passing(check, top, start=start, confirm=confirm)  # a start >= top: none
    closed = found.rejected is None or found.rejected <= found.value * (1 + BASELINE_SPEED_RTOL)
    if memory is not None and found.passed is not None and closed and not budget.overdue():
        memory.remember(law, key, found.value, closest)
    if found.passed is None:
        return ConstantSpeedBaseline(0.0, math.inf, None, found.rejected, found.evaluations)
    return ConstantSpeedBaseline(found.value, found.passed.chamfer_time, found.passed,
                                 found.rejected, found.evaluations)


def constant_speed_beside(robot: object, chamfer: Chamfer, limits: Limits, *,
                          answer_seconds: float | None = None, psi_count: int = VERIFY_PSI_COUNT,
                          tolerance: float = 0.0, sample_period: float = DEFAULT_SAMPLE_PERIOD,
                          memory: SpeedMemory | None = None
                          ) -> budget.Background[ConstantSpeedBaseline]:
    """:func:`best_constant_speed` searched in a thread of its own beside the caller's plan
    (:class:`solver.budget.Background`), on one lane (the core IPOPT leaves free) until the
    caller widens it, with ``answer_seconds`` of its own (None: the caller's)."""
    return budget.Background(
        lambda: best_constant_speed(robot, chamfer, limits, psi_count=psi_count,
                                    tolerance=tolerance, sample_period=sample_period,
                                    memory=memory),
        answer_seconds=answer_seconds, threads=1, name="constant-speed")


@dataclass(frozen=True)
class StepSynthesisBaseline:
    """The paper's Sect. V profile and its verification.

    Attributes
    ----------
    duration : s
        Time for the envelope to reach Δz_end (inf if it never does).
    step_force : N
        The lateral step force the synthesis assumed.
    profile : Profile or None
        The synthesised z(t) (None if incomplete).
    verification : Verification or None
    reason : str
        Why there is no profile or no verification ("" when there are both).
    """

    duration: float
    step_force: float
    profile: Profile | None
    verification: Verification | None
    reason: str = ""


@dataclass(frozen=True)
class StepSynthesisComparison:
    """The paper's synthesis as published and with its step force reduced until it is safe."""

    published: StepSynthesisBaseline
    safe: StepSynthesisBaseline | None
    evaluations: int


def paper_step_synthesis(robot: object, chamfer: Chamfer, limits: Limits, *,
                         horizon: float, psi_count: int = VERIFY_PSI_COUNT,
                         step_scale: float = 1.0, tolerance: float = 0.0,
                         sample_period: float = DEFAULT_SAMPLE_PERIOD,
                         grid_only: bool = False, priority: np.ndarray | None = None
                         ) -> StepSynthesisBaseline:
    """Synthesise (paper Sect. V) and verify; ``horizon`` (s) bounds the step simulation.

    ``grid_only`` and ``priority`` are passed to :func:`solver.verify.verify`: a search's
    trial needs the verdict on the grid (its answer is refined), screened by an earlier
    trial's scores; the published synthesis its worst direction.

    The step is ``step_scale`` times the allowed lateral force N_max (sin α − μ cos α). The
    paper stops at Δz_end; here the axis then holds its final speed until the peg is past the
    corner and runs to the seated depth as a plan does, so that the whole motion is verified.
    """
    magnitude = step_scale * limits.max_contact_force * chamfer.lateral_factor
    psis = np.linspace(0.0, 2 * math.pi, PSI_STUDY_COUNT, endpoint=False)
    study = step_responses(robot, magnitude, psis, chamfer=chamfer,  # type: ignore[arg-type]
                           duration=horizon, samples=SYNTHESIS_SAMPLES)
    syn = paper_synthesis(study, chamfer.end_depth)
    if not syn.complete:
        deepest = f"{float(np.max(syn.z, initial=0.0)) * 1e6:.3g} µm"
        short = f"short of Δz_end = {chamfer.end_depth * 1e6:.3g} µm"
        turns = syn.duration < study[0].t[-1]  # a first peak before the horizon's end
        return StepSynthesisBaseline(math.inf, magnitude, None, None, (
            f"under a {magnitude:.3g} N step the worst-case compatible depth turns back at "
            f"{deepest} (ψ = {math.degrees(syn.worst_psi) % 360:.0f}°), {short}: the paper's "
            "synthesis ends there, before the chamfer's end" if turns else
            f"under a {magnitude:.3g} N step the worst-case compatible depth reaches only "
            f"{deepest} in the simulated {horizon:.3g} s, {short}"))
    # Resample the envelope on a few pieces with slopes from the fine envelope: the verifier's
    # cost grows with the piece count, and the envelope is smooth.
    t = np.linspace(0.0, syn.duration, SYNTHESIS_PIECES + 1)
    v_fine = np.gradient(syn.z, syn.t)
    z, v = np.interp(t, syn.t, syn.z), np.interp(t, syn.t, v_fine)
    v_end = max(float(v[-1]), MIN_Z_VELOCITY)
    corner = chamfer.corner_depth(limits.max_contact_force * (1 + tolerance))
    start = Motion(np.array([t[-1]]), np.array([[z[-1], v_end, 0.0]]), np.zeros(0))
    if corner > z[-1]:
        start = start.then([((corner - z[-1]) / v_end, 0.0)])
    a_max = limits.max_z_acceleration
    tail = run_to_rest(start, chamfer.insertion_depth, limits.max_z_velocity, a_max,
                       effective_jerk(limits.max_z_jerk, a_max, sample_period))
    # every tail piece is a cubic: the cubic Hermite through (z, ż) at its knots is exact
    profile = Profile(np.concatenate([t, tail.knots[1:]]),
                      np.concatenate([z, tail.states[1:, 0]]),
                      np.concatenate([v[:-1], [v_end], tail.states[1:, 1]]))
    try:
        ver = verify(robot, chamfer, limits, profile,  # type: ignore[arg-type]
                     psi_count=psi_count, tolerance=tolerance, grid_only=grid_only,
                     priority=priority if grid_only else None)
    except NotConverged as exc:
        return StepSynthesisBaseline(syn.duration, magnitude, profile, None, exc.message)
    return StepSynthesisBaseline(syn.duration, magnitude, profile, ver)


def paper_step_synthesis_made_safe(robot: object, chamfer: Chamfer, limits: Limits, *,
                                   horizon: float, psi_count: int = VERIFY_PSI_COUNT,
                                   tolerance: float = 0.0,
                                   sample_period: float = DEFAULT_SAMPLE_PERIOD
                                   ) -> StepSynthesisComparison:
    """The published synthesis and the largest step scale (<= 1) whose plan verifies.

    Peak force scales almost linearly with the step size (linear arm, contact held):
    :func:`largest_passing` (the published synthesis is its first trial, scale 1). A step too
    small to move the arm by e never completes the synthesis; the search stays above the
    largest such scale it met, and when that and the smallest failing scale are within
    BASELINE_SPEED_RTOL, there is no safe synthesis (``safe`` is None).
    """
    if not chamfer.touches:  # c >= e: nothing to synthesise
        nothing = StepSynthesisBaseline(0.0, 0.0, None, None,
                                        "the clearance absorbs the misalignment: no contact")
        return StepSynthesisComparison(nothing, None, 0)
    extra: dict[str, Any] = {"psi_count": psi_count, "tolerance": tolerance,
                             "sample_period": sample_period}
    published = paper_step_synthesis(robot, chamfer, limits, horizon=horizon, **extra)
    evaluations = 1
    ver = published.verification
    if ver is None or ver.passed:
        return StepSynthesisComparison(published, published if ver else None, evaluations)
    trials: dict[float, StepSynthesisBaseline] = {}
    # as the constant speed's: each trial simulates first the grid directions where the
    # trials before it (the published synthesis first) came closest to the limit, and a
    # failure there is its verdict (the published synthesis failing at 4.8x the bound under
    # the paper's law, its trials' grids took 1.9-2.6 s each)
    count = grid_count(robot, chamfer, psi_count)  # type: ignore[arg-type]
    closest = _closest(None, ver, count)

    def check(scale: float) -> Verification | None:
        nonlocal closest
        trial = paper_step_synthesis(robot, chamfer, limits, horizon=2 * horizon / scale,
                                     step_scale=scale, grid_only=True, priority=closest,
                                     **extra)
        if trial.profile is None:
            # the envelope never reached Δz_end within the (longer) horizon: the response to a
            # smaller step is smaller still (the arm is linear near θ0), so none below does
            raise BelowRange
        trials[scale] = trial
        if trial.verification is not None:
            closest = _closest(closest, trial.verification, count)
        return trial.verification

    def confirm(scale: float, grid: Verification) -> Verification:
        trial = trials[scale]
        full = refine(robot, chamfer, limits, trial.profile, grid,  # type: ignore[arg-type]
                      stop_at_failure=True)
        trials[scale] = replace(trial, verification=full)
        return full

    # the published synthesis is the search's first trial, scale 1: not verified twice
    found = largest_passing(check, 1.0, at_top=ver, confirm=confirm)
    best = trials[found.value] if found.passed is not None else None
    return StepSynthesisComparison(published, best, evaluations + found.evaluations)


@dataclass(frozen=True)
class Baselines:
    """Both baselines of one request."""

    constant_speed: ConstantSpeedBaseline
    step_synthesis: StepSynthesisComparison


def baselines(robot: object, chamfer: Chamfer, limits: Limits, *, plan_duration: float,
              psi_count: int = VERIFY_PSI_COUNT, tolerance: float = 0.0,
              sample_period: float = DEFAULT_SAMPLE_PERIOD,
              constant_speed: ConstantSpeedBaseline | None = None) -> Baselines:
    """Compute and verify both baselines for a plan whose chamfer stage takes
    ``plan_duration`` (s), with the plan's contact law, tolerance and servo period.

    The step simulation of the synthesis covers BASELINE_HORIZON_FACTOR plan durations.
    ``constant_speed``: the best constant speed, already searched with these settings (e.g.
    beside the plan); otherwise it is searched here.
    """
    extra: dict[str, Any] = {"psi_count": psi_count, "tolerance": tolerance,
                             "sample_period": sample_period}
    if constant_speed is None:
        constant_speed = best_constant_speed(robot, chamfer, limits, **extra)
    return Baselines(
        constant_speed,
        step_synthesis_baseline(robot, chamfer, limits, plan_duration=plan_duration, **extra),
    )


def step_synthesis_baseline(robot: object, chamfer: Chamfer, limits: Limits, *,
                            plan_duration: float, psi_count: int = VERIFY_PSI_COUNT,
                            tolerance: float = 0.0,
                            sample_period: float = DEFAULT_SAMPLE_PERIOD
                            ) -> StepSynthesisComparison:
    """The synthesis baseline of a plan whose chamfer stage takes ``plan_duration`` (s): its
    step simulation covers BASELINE_HORIZON_FACTOR plan durations."""
    return paper_step_synthesis_made_safe(robot, chamfer, limits,
                                          horizon=BASELINE_HORIZON_FACTOR * plan_duration,
                                          psi_count=psi_count, tolerance=tolerance,
                                          sample_period=sample_period)


def synthesis_not_computed(chamfer: Chamfer, limits: Limits, reason: str
                           ) -> StepSynthesisComparison:
    """The synthesis baseline's place when it was not computed, with the reason (e.g. a
    plan's time limit spent on the plan and its floor first)."""
    magnitude = limits.max_contact_force * chamfer.lateral_factor
    nothing = StepSynthesisBaseline(math.inf, magnitude, None, None, f"not computed: {reason}")
    return StepSynthesisComparison(nothing, None, 0)
