"""Conversion between the JSON contract (schemas) and the solver's value objects."""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import Any

import numpy as np

from schemas.plan import (
    BaselinesOut,
    ConstantSpeedOut,
    PlanRequest,
    PlanResponse,
    Predicted,
    SolverOut,
    Stage,
    StepSynthesisOut,
    Trajectory,
    VerificationOut,
)
from solver.baselines import Baselines
from solver.constants import VERIFY_REFINE_RESOLUTION, VERIFY_REFINE_SHARE
from solver.params import PRESETS, Chamfer, Limits, RobotParams
from solver.plan import Plan
from solver.verify import Verification

# where each solver argument lives in the request, for error paths
_SECTION = {
    **{f: "robot" for f in ("link_lengths", "link_masses", "link_com", "link_inertias",
                            "payload_mass", "payload_inertia", "joint_stiffness",
                            "joint_damping", "joint_angles")},
    **{f: "part" for f in ("chamfer_angle", "friction", "radius", "misalignment",
                           "contact_stiffness", "contact_damping", "clearance",
                           "insertion_depth", "geometry")},
    **{f: "limits" for f in ("max_contact_force", "max_z_velocity", "max_z_acceleration",
                             "max_z_jerk")},
    **{f: "options" for f in ("psi_count", "intervals", "sample_period", "verify_psi_count",
                              "force_tolerance")},
    **{f: "profile" for f in ("t", "z", "z_velocity", "z_acceleration")},
}


def error_location(field: str | None) -> list[str | int]:
    """Request path of a solver argument name, e.g. ``joint_angles[1]`` -> robot.joint_angles.1."""
    if not field:
        return []
    name, _, index = field.partition("[")
    loc: list[str | int] = [_SECTION.get(name, "body"), name]
    if index:
        loc.append(int(index.rstrip("]")))
    return loc


def to_domain(req: PlanRequest) -> tuple[RobotParams, Chamfer, Limits]:
    """Fill the preset's values into every field the request leaves out."""
    robot = PRESETS[req.robot.preset]()
    changes = req.robot.model_dump(exclude={"preset"}, exclude_none=True)
    if changes:
        robot = robot.replace(**changes)
    chamfer = Chamfer().replace(**req.part.model_dump(exclude_none=True))
    limits = Limits().replace(**req.limits.model_dump(exclude_none=True))
    return robot, chamfer, limits


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def verification_fields(v: Verification) -> dict[str, Any]:
    """The fields every verification reports (schemas.plan.VerificationSummary)."""
    return {"psi_count": v.psi_count, "peak_contact_force": v.peak, "worst_psi": v.worst_psi,
            "force_bound": v.force_bound, "force_limit": v.limit,
            "bore_force_bound": _finite(v.bore_bound), "geometry": v.geometry,
            "passed": v.passed, "reason": v.reason}


def verification_method(v: Verification) -> str:
    """How a profile was verified, in one sentence."""
    return (f"full nonlinear arm (Eq. 8) with the non-smooth compliant contact "
            f"({v.geometry} law: chamfer face, corner wedge and bore wall), adaptive BDF "
            f"(cvodes), {v.psi_count} directions over [0, 2π) with every local maximum within "
            f"{1 - VERIFY_REFINE_SHARE:.0%} of the largest refined to "
            f"{math.degrees(VERIFY_REFINE_RESOLUTION):g}°, the sampled trajectory "
            f"interpolated by quintic Hermite and held at its last sample, simulated to "
            f"{v.horizon * 1e3:.1f} ms and bounded for all later time by the arm's energy; "
            f"pass: peak <= N_max·(1 + {v.tolerance:g})")

def to_response(plan: Plan, base: Baselines | None, request_id: str) -> PlanResponse:
    """The response body for a plan and (optionally) its baselines."""
    v = plan.verification
    baselines_out = None
    if base is not None:
        cs = base.constant_speed
        pub, safe = base.step_synthesis.published, base.step_synthesis.safe
        baselines_out = BaselinesOut(
            constant_speed=ConstantSpeedOut(
                velocity=cs.velocity, duration=_finite(cs.duration),
                peak_contact_force=cs.verification.peak if cs.verification else None),
            paper_step_synthesis=StepSynthesisOut(
                duration=_finite(pub.duration),
                peak_contact_force=pub.verification.peak if pub.verification else None,
                safe_duration=_finite(safe.duration) if safe else None,
                safe_peak_contact_force=safe.verification.peak
                if safe and safe.verification else None),
        )
    return PlanResponse(
        status=plan.status,
        message=plan.message,
        duration=plan.duration,
        total_duration=plan.total_duration,
        stages=[Stage(name=n, start=a, end=b) for n, a, b in plan.stages],
        lower_bound=plan.lower_bound.time,
        trajectory=Trajectory(
            sample_period=plan.sample_period, t=plan.t.tolist(), z=plan.z.tolist(),
            z_velocity=plan.z_velocity.tolist(), z_acceleration=plan.z_acceleration.tolist()),
        predicted=Predicted(psi=plan.predicted_psi.tolist(),
                            peak_contact_force=np.max(plan.predicted_force, axis=1,
                                                      initial=0.0).tolist()),
        verification=VerificationOut(**verification_fields(v), method=verification_method(v)),
        baselines=baselines_out,
        solver=SolverOut(name=plan.solver.name, status=plan.solver.status,
                         iterations=plan.solver.iterations, solve_time=plan.solver.solve_time,
                         build_time=plan.solver.build_time, attempts=plan.solver.attempts),
        request_id=request_id,
    )


def trajectory_csv(t: Iterable[float], z: Iterable[float], z_velocity: Iterable[float],
                   z_acceleration: Iterable[float]) -> str:
    """The trajectory table as CSV with header ``t,z,z_velocity,z_acceleration``."""
    rows = ["t,z,z_velocity,z_acceleration"]
    rows += [f"{ti:.9g},{zi:.9g},{vi:.9g},{ai:.9g}" for ti, zi, vi, ai in
             zip(t, z, z_velocity, z_acceleration, strict=True)]
    return "\n".join(rows) + "\n"
