"""Conversion between the JSON contract (schemas) and the solver's value objects."""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Iterable
from typing import Any

import numpy as np

from schemas.batch import BatchError, BatchRow
from schemas.plan import (
    BaselinesOut,
    BaselineTrajectories,
    ConstantSpeedOut,
    ContactHistories,
    ContactHistory,
    Curve,
    HoleIn,
    HoleOut,
    HoleOutline,
    OptionsIn,
    PlanRequest,
    PlanResponse,
    PlotData,
    Predicted,
    ProfileSamples,
    SolverOut,
    Stage,
    StepSynthesisOut,
    Trajectory,
    VerificationOut,
    VerifiedPeaks,
)
from solver.baselines import Baselines, constant_speed_profile
from solver.constants import VERIFY_REFINE_RESOLUTION, VERIFY_REFINE_SHARE
from solver.errors import SolverError
from solver.geometry import tangential_rise
from solver.kinematics import elbow_of, inverse_kinematics
from solver.params import PRESETS, Chamfer, Limits, RobotParams
from solver.plan import Plan
from solver.profile import Profile
from solver.verify import Verification, force_histories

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
    **{f: "options" for f in ("psi_count", "intervals", "method", "sample_period",
                              "verify_psi_count", "force_tolerance")},
    **{f: "profile" for f in ("t", "z", "z_velocity", "z_acceleration")},
}


def baseline_settings(options: OptionsIn) -> dict[str, Any]:
    """The verification settings both baselines are searched and verified with: the
    request's own (its verification directions, force tolerance and servo period)."""
    return {"psi_count": options.verify_psi_count, "tolerance": options.force_tolerance,
            "sample_period": options.sample_period}


def error_location(field: str | None) -> list[str | int]:
    """Request path of a solver argument name, e.g. ``joint_angles[1]`` -> robot.joint_angles.1."""
    if not field:
        return []
    if field == "hole":  # the request's own top-level field
        return ["hole"]
    name, _, index = field.partition("[")
    loc: list[str | int] = [_SECTION.get(name, "body"), name]
    if index:
        loc.append(int(index.rstrip("]")))
    return loc


def to_domain(req: PlanRequest) -> tuple[RobotParams, Chamfer, Limits]:
    """Fill the preset's values into every field the request leaves out; a ``hole`` gives the
    joint angles by inverse kinematics (:func:`hole_joint_angles`)."""
    robot = requested_robot(req)
    if req.hole is not None:
        robot = robot.replace(joint_angles=hole_joint_angles(req.hole, robot)[1])
    chamfer = Chamfer().replace(**req.part.model_dump(exclude_none=True))
    limits = Limits().replace(**req.limits.model_dump(exclude_none=True))
    return robot, chamfer, limits


def requested_robot(req: PlanRequest) -> RobotParams:
    """The preset with the request's robot fields (before a hole's joint angles)."""
    robot = PRESETS[req.robot.preset]()
    changes = req.robot.model_dump(exclude={"preset"}, exclude_none=True)
    return robot.replace(**changes) if changes else robot


def hole_joint_angles(hole: HoleIn, robot: RobotParams
                      ) -> tuple[HoleOut, tuple[float, float, float]]:
    """θ0 for a hole in the base frame (elbow and tool angle default to ``robot``'s θ0),
    and the echo of the hole with them. Raises UnreachableHole (solver.kinematics)."""
    elbow = hole.elbow or elbow_of(robot.joint_angles)
    tool = hole.tool_angle if hole.tool_angle is not None else sum(robot.joint_angles)
    angles = inverse_kinematics(robot.link_lengths, hole.x, hole.y, elbow=elbow,
                                tool_angle=tool)
    return HoleOut(x=hole.x, y=hole.y, elbow=elbow, tool_angle=tool,
                   joint_angles=angles), angles


def hole_out(req: PlanRequest) -> HoleOut | None:
    """The response's echo of the request's hole (None without one)."""
    if req.hole is None:
        return None
    return hole_joint_angles(req.hole, requested_robot(req))[0]


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def verification_fields(v: Verification) -> dict[str, Any]:
    """The fields every verification reports (schemas.plan.VerificationSummary)."""
    return {"psi_count": v.psi_count, "peak_contact_force": v.peak, "worst_psi": v.worst_psi,
            "force_bound": v.force_bound, "force_limit": v.limit,
            "bore_force_bound": _finite(v.bore_bound),
            "bore_worst_psi": v.bore_worst_psi if math.isfinite(v.bore_bound) else None,
            "bore_entry_time": _finite(v.bore_entry), "geometry": v.geometry,
            "integration": v.integration, "passed": v.passed, "reason": v.reason}


_INTEGRATION = {"adams": "adaptive Adams (cvodes; the arm in contact is not stiff)",
                "bdf": "adaptive BDF (cvodes; the arm in contact is stiff, or Adams failed)"}


def verification_method(v: Verification) -> str:
    """How a profile was verified, in one sentence."""
    return (f"full nonlinear arm (Eq. 8) with the non-smooth compliant contact "
            f"({v.geometry} law: chamfer face, corner wedge and bore wall), "
            f"{_INTEGRATION[v.integration]}, {v.psi_count} directions over [0, 2π) with "
            f"every local maximum within "
            f"{1 - VERIFY_REFINE_SHARE:.0%} of the largest refined to "
            f"{math.degrees(VERIFY_REFINE_RESOLUTION):g}°, the sampled trajectory "
            f"interpolated by quintic Hermite and held at its last sample, simulated to "
            f"{v.horizon * 1e3:.1f} ms (force sampled at most {v.sample_spacing * 1e6:.3g} µs "
            f"apart up to the bore, its peak located between samples from dN/dt, the "
            f"cone-to-wall corner included) and "
            f"bounded for all later time by the arm's energy; "
            f"pass: peak <= N_max·(1 + {v.tolerance:g})")

def to_response(plan: Plan, base: Baselines | None, request_id: str, *,
                domain: tuple[RobotParams, Chamfer, Limits] | None = None,
                tolerance: float = 0.0, hole: HoleOut | None = None) -> PlanResponse:
    """The response body for a plan and (optionally) its baselines.

    With ``domain`` (the robot, part and limits planned for) and the request's force
    tolerance, ``plots`` is filled too (:func:`plot_data`); without, it is null.
    """
    v = plan.verification
    baselines_out = None
    if base is not None:
        cs = base.constant_speed
        pub, safe = base.step_synthesis.published, base.step_synthesis.safe
        baselines_out = BaselinesOut(
            constant_speed=ConstantSpeedOut(
                velocity=cs.velocity, duration=_finite(cs.duration),
                peak_contact_force=cs.verification.peak if cs.verification else None,
                reason=cs.verification.reason if cs.verification else None),
            paper_step_synthesis=StepSynthesisOut(
                duration=_finite(pub.duration),
                peak_contact_force=pub.verification.peak if pub.verification else None,
                safe_duration=_finite(safe.duration) if safe else None,
                safe_peak_contact_force=safe.verification.peak
                if safe and safe.verification else None,
                reason=pub.reason or None),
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
        hole=hole,
        request_id=request_id,
        plots=None if domain is None else plot_data(plan, base, *domain, tolerance=tolerance),
    )


def json_safe(value: Any) -> Any:
    """``value`` with every non-finite float replaced by None (JSON has no NaN/Infinity)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    return value


def trajectory_csv(t: Iterable[float], z: Iterable[float], z_velocity: Iterable[float],
                   z_acceleration: Iterable[float]) -> str:
    """The trajectory table as CSV with header ``t,z,z_velocity,z_acceleration``."""
    rows = ["t,z,z_velocity,z_acceleration"]
    rows += [f"{ti:.9g},{zi:.9g},{vi:.9g},{ai:.9g}" for ti, zi, vi, ai in
             zip(t, z, z_velocity, z_acceleration, strict=True)]
    return "\n".join(rows) + "\n"


_BATCH_COLUMNS = ("k", "x", "y", "state", "theta1", "theta2", "theta3", "status", "duration",
                  "total_duration", "peak_contact_force", "bore_force_bound", "force_bound",
                  "speedup", "error", "worker", "seconds")


def batch_csv(rows: Iterable[BatchRow]) -> str:
    """A batch's summary table as CSV (header _BATCH_COLUMNS; empty cells where there is no
    value, the error's code in ``error``)."""
    def cell(value: object) -> str:
        if value is None:
            return ""
        if isinstance(value, float):
            return f"{value:.9g}"
        return str(value).replace(",", ";")

    out = [",".join(_BATCH_COLUMNS)]
    for r in rows:
        angles = r.joint_angles or (None, None, None)
        out.append(",".join(cell(v) for v in (
            r.k, r.x, r.y, r.state, *angles, r.status, r.duration, r.total_duration,
            r.peak_contact_force, r.bore_force_bound, r.force_bound, r.speedup,
            r.error.error if r.error else None, r.worker, r.seconds)))
    return "\n".join(out) + "\n"


def batch_rows(table: str) -> list[BatchRow]:
    """The rows of a :func:`batch_csv` table (an error's message is not in it)."""
    def num(text: str) -> float | None:
        return float(text) if text else None

    rows = []
    for r in csv.DictReader(io.StringIO(table)):
        angles = [num(r[f"theta{i}"]) for i in (1, 2, 3)]
        rows.append(BatchRow(
            k=int(r["k"]), x=float(r["x"]), y=float(r["y"]), state=r["state"],
            joint_angles=tuple(angles) if None not in angles else None,
            status=r["status"] or None, duration=num(r["duration"]),
            total_duration=num(r["total_duration"]),
            peak_contact_force=num(r["peak_contact_force"]),
            bore_force_bound=num(r["bore_force_bound"]), force_bound=num(r["force_bound"]),
            speedup=num(r["speedup"]), worker=r["worker"] or None, seconds=num(r["seconds"]),
            error=BatchError(error=r["error"], message="") if r["error"] else None))
    return rows


# --- what the planner page plots (schemas.plan.PlotData) -------------------------------------

_OUTLINE_POINTS = 181  # points per outline curve
_CHAMFER_PLOT_POINTS = 200  # baseline samples over the chamfer stage, besides the servo grid


def _series(values: np.ndarray) -> list[float]:
    """Plot series: 6 significant digits (µN on forces, nm on µm deflections). Formatted from
    Python floats (a numpy scalar's format is ~40 % dearer; the same digits)."""
    return [float(s) for s in map("{:.6g}".format, np.asarray(values, dtype=float).tolist())]


def _samples(profile: Profile, chamfer_time: float, period: float) -> ProfileSamples:
    """A profile on _CHAMFER_PLOT_POINTS over its chamfer stage, then every servo period."""
    end = profile.duration
    t = np.unique(np.concatenate([
        np.linspace(0.0, min(chamfer_time, end), _CHAMFER_PLOT_POINTS + 1),
        np.arange(0.0, end, period), [end]]))
    z, v, a = profile.evaluate(t)
    return ProfileSamples(t=_series(t), z=_series(z), z_velocity=_series(v),
                          z_acceleration=_series(a))


def _baseline_trajectories(base: Baselines, chamfer: Chamfer, limits: Limits, period: float
                           ) -> BaselineTrajectories:
    cs = base.constant_speed
    const = None
    if cs.verification is not None and cs.velocity > 0 and math.isfinite(cs.duration):
        const = _samples(constant_speed_profile(cs.velocity, chamfer, limits,
                                                sample_period=period), cs.duration, period)
    pub, safe = base.step_synthesis.published, base.step_synthesis.safe
    return BaselineTrajectories(
        constant_speed=const,
        paper_step_synthesis=None if pub.profile is None else
        _samples(pub.profile, pub.duration, period),
        paper_step_synthesis_safe=None if safe is None or safe.profile is None else
        _samples(safe.profile, safe.duration, period))


def _outline(chamfer: Chamfer, psi: float, reach: float) -> HoleOutline:
    """Curves ρ = e and ρ = c of the chosen law in deflection coordinates for direction ψ.

    ``reach`` (m): half-width of the paper law's open curves along u⊥.
    """
    e, c = chamfer.misalignment, chamfer.clearance
    u = np.array([math.cos(psi), math.sin(psi)])
    w = np.array([-u[1], u[0]])

    def curve(rho: float) -> Curve:
        if chamfer.geometry == "edge":  # o = e·u − d on a circle of radius ρ
            beta = np.linspace(0.0, 2 * math.pi, _OUTLINE_POINTS)
            d = e * u[:, None] - rho * (np.outer(u, np.cos(beta)) + np.outer(w, np.sin(beta)))
        else:  # paper: e − (Δr_l − rise(Δr_t)) = ρ
            r_t = np.linspace(-reach, reach, _OUTLINE_POINTS)
            r_l = e - rho + tangential_rise(r_t, chamfer.radius)
            d = np.outer(u, r_l) + np.outer(w, r_t)
        return Curve(x=_series(d[0]), y=_series(d[1]))

    return HoleOutline(psi=psi, hole_axis=_series(e * u), chamfer_top=curve(e),
                       bore=curve(max(c, 0.0)))


def plot_data(plan: Plan, base: Baselines | None, robot: RobotParams, chamfer: Chamfer,
              limits: Limits, *, tolerance: float = 0.0) -> PlotData:
    """The series the planner page draws (schemas.plan.PlotData).

    The contact histories are the verifier's own simulation (solver.verify.force_histories:
    same windows, law and integrator) of the sampled plan for the worst ψ and the final
    planning directions; a solver error there leaves them null rather than failing the plan.
    """
    v = plan.verification
    period = plan.sample_period
    history = None
    reach = 2 * chamfer.misalignment
    if chamfer.touches:
        psi = np.concatenate([[v.worst_psi], plan.predicted_psi])
        try:
            h = force_histories(robot, chamfer, limits, plan.profile, psi, tolerance=tolerance)
        except SolverError:
            h = None
        if h is not None:
            d = h.deflection[0]
            u = np.array([math.cos(v.worst_psi), math.sin(v.worst_psi)])
            across = np.abs(d @ np.array([-u[1], u[0]]))
            reach = max(reach, 1.2 * float(np.max(across, initial=0.0)))
            history = ContactHistories(
                t=_series(h.t),
                worst=ContactHistory(psi=v.worst_psi, normal_force=_series(h.normal[0]),
                                     deflection_x=_series(d[:, 0]),
                                     deflection_y=_series(d[:, 1])),
                planning=[ContactHistory(psi=float(p), normal_force=_series(f))
                          for p, f in zip(psi[1:], h.normal[1:], strict=True)])
    return PlotData(
        baseline_trajectories=None if base is None else
        _baseline_trajectories(base, chamfer, limits, period),
        verified_peaks=VerifiedPeaks(
            psi=v.psi.tolist(), peak_contact_force=v.peak_contact_force.tolist(),
            refined_psi=v.refined_psi.tolist(),
            refined_peak_contact_force=v.refined_peak.tolist()),
        contact_history=history,
        hole_outline=_outline(chamfer, v.worst_psi, reach),
    )
