"""Baselines an optimal plan is compared with, each checked by the same verifier.

* Constant speed: the z axis accelerates from rest as hard as its limits allow to a speed v,
  then holds it. The best v is the largest whose verified peak force is within the bound,
  found by bisection (the speed just above it fails, and is reported).
* The paper's step synthesis (Sect. V): the worst-case envelope over ψ of the compatible
  depth under a step lateral force of the allowed size, N_max (sin α − μ cos α). It assumes the
  force is there from the first instant; with a stiff contact it is not, and its verified peak
  shows by how much that assumption misleads.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from solver.constants import (
    BASELINE_HORIZON_FACTOR,
    BASELINE_SPEED_HALVINGS,
    BASELINE_SPEED_RTOL,
    PSI_STUDY_COUNT,
    SYNTHESIS_PIECES,
    SYNTHESIS_SAMPLES,
    VERIFY_PSI_COUNT,
)
from solver.errors import NotConverged
from solver.params import Chamfer, Limits
from solver.profile import Profile
from solver.response import paper_synthesis, step_responses
from solver.verify import Verification, verify


def constant_speed_profile(velocity: float, depth: float, limits: Limits) -> Profile:
    """Rest-to-``velocity`` ramp at the axis limits (S-curve with a jerk limit), then cruise.

    Knots only at the phase changes: every piece is a polynomial of degree <= 3, which the
    quintic Hermite form of :class:`Profile` reproduces exactly.
    """
    a_max, j_max = limits.max_z_acceleration, limits.max_z_jerk
    if j_max is None:
        t_a = velocity / a_max
        phases = [(t_a, 0.0, a_max)]  # (duration, jerk, start acceleration)
    else:
        a_peak = min(a_max, math.sqrt(velocity * j_max))
        t_j = a_peak / j_max
        t_c = max(0.0, velocity / a_peak - t_j)
        phases = [(t_j, j_max, 0.0), (t_c, 0.0, a_peak), (t_j, -j_max, a_peak)]
    t, z, v, a = [0.0], [0.0], [0.0], [0.0 if j_max is not None else a_max]
    for dur, jerk, a0 in phases:
        if dur <= 0:
            continue
        z0, v0 = z[-1], v[-1]
        t.append(t[-1] + dur)
        z.append(z0 + v0 * dur + a0 * dur**2 / 2 + jerk * dur**3 / 6)
        v.append(v0 + a0 * dur + jerk * dur**2 / 2)
        a.append(a0 + jerk * dur)
    a[-1] = 0.0
    if z[-1] >= depth:  # the ramp alone reaches the depth: one accelerating piece suffices
        return _ramp_only(velocity, depth, limits)
    t.append(t[-1] + (depth - z[-1]) / velocity)
    z.append(depth)
    v.append(velocity)
    a.append(0.0)
    return Profile(np.array(t), np.array(z), np.array(v), np.array(a))


def _ramp_only(velocity: float, depth: float, limits: Limits) -> Profile:
    n = 64
    t_end = 2 * depth / velocity  # generous; trimmed at the crossing by the verifier
    t = np.linspace(0.0, t_end, n)
    a_max = limits.max_z_acceleration
    t_a = velocity / a_max
    z = np.where(t < t_a, 0.5 * a_max * t**2, 0.5 * a_max * t_a**2 + velocity * (t - t_a))
    v = np.where(t < t_a, a_max * t, velocity)
    return Profile(t, z, v)


@dataclass(frozen=True)
class ConstantSpeedBaseline:
    """The fastest constant-speed insertion the verifier accepts (SI units).

    Attributes
    ----------
    velocity : m/s
        Largest speed found safe (0 if none within BASELINE_SPEED_HALVINGS halvings).
    duration : s
        Its time to Δz_end.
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


def best_constant_speed(robot: object, chamfer: Chamfer, limits: Limits, *,
                        psi_count: int = VERIFY_PSI_COUNT) -> ConstantSpeedBaseline:
    """Bisection on the cruise speed with the full verifier (see module docstring)."""
    depth = chamfer.end_depth
    evaluations = 0

    def check(v: float) -> Verification:
        nonlocal evaluations
        evaluations += 1
        return verify(robot, chamfer, limits, constant_speed_profile(v, depth, limits),  # type: ignore[arg-type]
                      psi_count=psi_count)

    hi = limits.max_z_velocity
    top = check(hi)
    if top.passed:
        return ConstantSpeedBaseline(hi, top.horizon, top, None, evaluations)
    lo, lo_ver = hi, None
    for _ in range(BASELINE_SPEED_HALVINGS):
        lo /= 2
        ver = check(lo)
        if ver.passed:
            lo_ver = ver
            break
        hi = lo
    if lo_ver is None:
        return ConstantSpeedBaseline(0.0, math.inf, None, lo, evaluations)
    while (hi - lo) / lo > BASELINE_SPEED_RTOL:
        mid = 0.5 * (lo + hi)
        ver = check(mid)
        if ver.passed:
            lo, lo_ver = mid, ver
        else:
            hi = mid
    return ConstantSpeedBaseline(lo, lo_ver.horizon, lo_ver, hi, evaluations)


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
    """

    duration: float
    step_force: float
    profile: Profile | None
    verification: Verification | None


@dataclass(frozen=True)
class StepSynthesisComparison:
    """The paper's synthesis as published and with its step force reduced until it is safe."""

    published: StepSynthesisBaseline
    safe: StepSynthesisBaseline | None
    evaluations: int


def paper_step_synthesis(robot: object, chamfer: Chamfer, limits: Limits, *,
                         horizon: float, psi_count: int = VERIFY_PSI_COUNT,
                         step_scale: float = 1.0) -> StepSynthesisBaseline:
    """Synthesise (paper Sect. V) and verify; ``horizon`` (s) bounds the step simulation.

    The step is ``step_scale`` times the allowed lateral force N_max (sin α − μ cos α).
    """
    magnitude = step_scale * limits.max_contact_force * chamfer.lateral_factor
    psis = np.linspace(0.0, 2 * math.pi, PSI_STUDY_COUNT, endpoint=False)
    study = step_responses(robot, magnitude, psis, chamfer=chamfer,  # type: ignore[arg-type]
                           duration=horizon, samples=SYNTHESIS_SAMPLES)
    syn = paper_synthesis(study, chamfer.end_depth)
    if not syn.complete:
        return StepSynthesisBaseline(math.inf, magnitude, None, None)
    # Resample the envelope on a few pieces with slopes from the fine envelope: the verifier's
    # cost grows with the piece count, and the envelope is smooth.
    t = np.linspace(0.0, syn.duration, SYNTHESIS_PIECES + 1)
    v_fine = np.gradient(syn.z, syn.t)
    profile = Profile(t, np.interp(t, syn.t, syn.z), np.interp(t, syn.t, v_fine))
    try:
        ver = verify(robot, chamfer, limits, profile, psi_count=psi_count)  # type: ignore[arg-type]
    except NotConverged:
        ver = None
    return StepSynthesisBaseline(syn.duration, magnitude, profile, ver)


def paper_step_synthesis_made_safe(robot: object, chamfer: Chamfer, limits: Limits, *,
                                   horizon: float, psi_count: int = VERIFY_PSI_COUNT
                                   ) -> StepSynthesisComparison:
    """The published synthesis and the largest step scale (<= 1) whose plan verifies.

    Peak force scales almost linearly with the step size (linear arm, contact held), so the
    search starts at bound/peak and bisects to BASELINE_SPEED_RTOL.
    """
    published = paper_step_synthesis(robot, chamfer, limits, horizon=horizon,
                                     psi_count=psi_count)
    evaluations = 1
    ver = published.verification
    if ver is None or ver.passed:
        return StepSynthesisComparison(published, published if ver else None, evaluations)
    hi, lo = 1.0, 0.0
    best: StepSynthesisBaseline | None = None
    s = limits.max_contact_force / ver.peak
    while hi - lo > BASELINE_SPEED_RTOL * max(lo, s):
        trial = paper_step_synthesis(robot, chamfer, limits, horizon=2 * horizon / s,
                                     psi_count=psi_count, step_scale=s)
        evaluations += 1
        if trial.verification is not None and trial.verification.passed:
            lo, best = s, trial
        else:
            hi = s
        s = 0.5 * (lo + hi)
        if evaluations > BASELINE_SPEED_HALVINGS + 2:
            break
    return StepSynthesisComparison(published, best, evaluations)


@dataclass(frozen=True)
class Baselines:
    """Both baselines of one request."""

    constant_speed: ConstantSpeedBaseline
    step_synthesis: StepSynthesisComparison


def baselines(robot: object, chamfer: Chamfer, limits: Limits, *, plan_duration: float,
              psi_count: int = VERIFY_PSI_COUNT) -> Baselines:
    """Compute and verify both baselines for a plan that takes ``plan_duration`` (s).

    The step simulation of the synthesis covers BASELINE_HORIZON_FACTOR plan durations.
    """
    return Baselines(
        best_constant_speed(robot, chamfer, limits, psi_count=psi_count),
        paper_step_synthesis_made_safe(robot, chamfer, limits,
                                       horizon=BASELINE_HORIZON_FACTOR * plan_duration,
                                       psi_count=psi_count),
    )
