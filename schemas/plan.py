"""The public JSON contract (SI units). Every field is optional; defaults are preset ``ibm7545``.

Bounds are physical sanity limits (a SCARA, a chamfered bore, a z axis), wide enough for any
real cell and narrow enough to catch unit slips (mm for m, degrees for rad).
"""

from __future__ import annotations

import math
from typing import Annotated, Literal, cast, get_args

from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    StrictBool,
    StrictFloat,
    model_validator,
)
from pydantic_core import PydanticCustomError

from solver.constants import MAX_CONTACT_STIFFNESS, MIN_MISALIGNMENT, NLP_DEFAULT_METHOD

TWO_PI = 2 * math.pi

Real = StrictFloat
"""A JSON number (integers accepted); strings and booleans are refused, not coerced, and
NaN/Infinity are refused by :class:`Strict`. Strict validation also keeps every bound a
standard JSON Schema keyword (``minimum``, ``exclusiveMaximum``, ...) in the published contract.
"""

# The solver builds one NLP per (psi_count, intervals) (about 0.3-2.5 GB each; the most recently
# used few are kept): requests choose among these few shapes, so none can make a worker build an
# unbounded one. They are the shapes benchmarks/bench_plan.py measures. The verifier runs any
# direction count on its one compiled shape; the set below keeps the cost of a request bounded.
_PlanPsiCounts = Literal[4, 8, 16]
Method = Literal["auto", "collocation", "shooting", "servo"]  # solver.constants.PLAN_METHODS
_PlanIntervals = Literal[20, 40, 80, 160]
_VerifyPsiCounts = Literal[36, 72, 144]
PLAN_PSI_COUNTS: tuple[int, ...] = get_args(_PlanPsiCounts)
PLAN_INTERVALS: tuple[int, ...] = get_args(_PlanIntervals)
VERIFY_PSI_COUNTS: tuple[int, ...] = get_args(_VerifyPsiCounts)


def _whole(value: object) -> object:
    """A count is a JSON integer: 8.0 (equal to 8, so a Literal alone takes it) and true are
    refused, not read as 8 and 1."""
    if isinstance(value, bool) or not isinstance(value, int):
        raise ValueError("must be an integer (no fraction, no exponent, not a boolean)")
    return value


PlanPsiCount = Annotated[_PlanPsiCounts, BeforeValidator(_whole)]
PlanIntervals = Annotated[_PlanIntervals, BeforeValidator(_whole)]
VerifyPsiCount = Annotated[_VerifyPsiCounts, BeforeValidator(_whole)]
# Fastest servo period accepted, s: a finer one multiplies the samples the verifier must
# integrate (its cost grows with the piece count) without any executable benefit.
MIN_SAMPLE_PERIOD = 1e-4


class Strict(BaseModel):
    """Unknown fields are rejected; NaN and ±Infinity are rejected everywhere."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=True)


Length = Annotated[Real, Field(ge=0.0, le=2.0)]
Mass = Annotated[Real, Field(ge=0.0, le=500.0)]
Offset = Annotated[Real, Field(ge=-2.0, le=2.0)]
Inertia = Annotated[Real, Field(ge=0.0, le=100.0)]
Stiffness = Annotated[Real, Field(gt=0.0, le=1e8)]
Damping = Annotated[Real, Field(ge=0.0, le=1e5)]
Angle = Annotated[Real, Field(ge=-TWO_PI, le=TWO_PI)]


class RobotIn(Strict):
    """The arm: a planar 3R SCARA with torsional-spring joints (paper Eq. 8-11)."""

    preset: Literal["ibm7545", "ibm7545-damped"] = Field(
        "ibm7545", description="Preset whose values fill every field not given: ibm7545, "
        "undamped; ibm7545-damped, the same arm with joint damping estimated at 2 % of "
        "critical in each free-arm mode.")
    link_lengths: tuple[Length, Length, Length] | None = Field(
        None, description="l1, l2, l3, m (l3 = 0: peg on the roll axis); l1, l2 > 0.",
        examples=[[0.40, 0.25, 0.0]])
    link_masses: tuple[Mass, Mass, Mass] | None = Field(
        None, description="m1, m2, m3, kg.", examples=[[10.0, 8.0, 2.5]])
    link_com: tuple[Offset, Offset, Offset] | None = Field(
        None, description="Centre of mass of each link along it, from its joint, m.",
        examples=[[0.24, 0.15, 0.0]])
    link_inertias: tuple[Inertia, Inertia, Inertia] | None = Field(
        None, description="Inertia of each link about its centre of mass (vertical axis), "
        "kg·m².", examples=[[0.152, 0.051, 0.005]])
    payload_mass: Real | None = Field(
        None, ge=0.0, le=100.0, description="Point mass at the peg, kg.", examples=[0.0])
    payload_inertia: Real | None = Field(
        None, ge=0.0, le=10.0, description="Payload inertia about the peg axis, kg·m².",
        examples=[0.0])
    joint_stiffness: tuple[Stiffness, Stiffness, Stiffness] | None = Field(
        None, description="k1, k2, k3, N·m/rad.", examples=[[2.0e4, 1.0e4, 150.0]])
    joint_damping: tuple[Damping, Damping, Damping] | None = Field(
        None, description="d1, d2, d3, N·m·s/rad (not in the paper; 0 is undamped).",
        examples=[[0.0, 0.0, 0.0]])
    joint_angles: tuple[Angle, Angle, Angle] | None = Field(
        None, description="θ0, held motor angles at first contact, rad; sin θ2 must not be "
        "~0.", examples=[[0.0, 1.5707963, -0.7171558]])


class PartIn(Strict):
    """The chamfered hole and the peg-chamfer contact (paper Sect. II)."""

    chamfer_angle: Real | None = Field(None, gt=0.0, lt=math.pi / 2, description="α, from the "
                                          "horizontal, rad.", examples=[0.7853982])
    friction: Real | None = Field(None, ge=0.0, le=2.0, description="μ, Coulomb friction "
                                     "peg-chamfer.", examples=[0.1])
    radius: Real | None = Field(None, gt=0.0, le=0.5, description="R, nominal radius of the "
                                   "mating parts, m.", examples=[0.005])
    misalignment: Real | None = Field(None, ge=MIN_MISALIGNMENT, le=0.01, description="e, "
                                         "lateral offset the chamfer must absorb, m (at "
                                         "least a micrometre).", examples=[5e-5])
    contact_stiffness: Real | None = Field(None, ge=1e3, le=MAX_CONTACT_STIFFNESS,
                                           description="k_c: N = k_c cos α max(0, δ) for a "
                                           "vertical penetration δ, N/m (stiffer contacts are "
                                           "not resolved by the planner's mesh).",
                                           examples=[1e7])
    contact_damping: Real | None = Field(None, ge=0.0, le=1e6, description="c_c, contact "
                                            "damping (acts only in contact), N·s/m.",
                                            examples=[0.0])
    clearance: Real | None = Field(None, ge=0.0, le=0.01, description="c, radial clearance "
                                   "between peg and bore below the chamfer, m. Default 10 µm "
                                   "(a Ø10 mm H7/g6 sliding fit, 2.5-14.5 µm radial): give your "
                                   "fit's smallest clearance. With c >= e nothing touches.",
                                   examples=[1e-5])
    insertion_depth: Real | None = Field(None, gt=0.0, le=0.5, description="Seated depth below "
                                         "first contact, m; the plan ends there at rest. Must be "
                                         "deeper than the chamfer's end, (e − c)·tan α. Default "
                                         "10 mm.", examples=[0.01])
    geometry: Literal["edge", "paper"] | None = Field(
        None, description="Contact law. edge (default): the exact contact of the peg's sharp "
        "bottom edge with the cone, depth (e − |o|)·tan α and force along o/|o|, o = e·u − d. "
        "paper: the paper's Eq. 4 with R(t) = R and the force along ψ (under-predicts real "
        "parts' forces 2-3x; kept to reproduce the paper).", examples=["edge"])


class LimitsIn(Strict):
    """The force bound and the z axis's limits."""

    max_contact_force: Real | None = Field(None, ge=1e-2, le=1e4, description="N_max, bound on "
                                              "the normal contact force, N.",
                                              examples=[35.36])
    max_z_velocity: Real | None = Field(None, ge=1e-6, le=5.0, description="m/s.",
                                           examples=[0.05])
    max_z_acceleration: Real | None = Field(None, ge=1e-3, le=1e3, description="m/s².",
                                               examples=[50.0])
    max_z_jerk: Real | None = Field(None, ge=1.0, le=1e8, description="m/s³; null: the "
                                       "acceleration may change by a_max per sample period.",
                                       examples=[None])


class OptionsIn(Strict):
    """How to plan and verify."""

    psi_count: PlanPsiCount = Field(
        8, description="Planning contact directions over [0, π) (the linear planning model is "
        "mirror-symmetric); one of a fixed set, each a prebuilt NLP shape.")
    intervals: PlanIntervals = Field(
        40, description="NLP intervals of the z profile (a cubic each); one of a fixed set "
        "(NLP shapes).")
    method: Method = Field(
        cast(Method, NLP_DEFAULT_METHOD), description="How the planner discretises the arm "
        "inside an interval: Radau collocation, or multiple shooting (classical Runge-Kutta "
        "sub-steps that resolve the arm's fastest mode in contact, each sub-step's end state a "
        "variable); auto: shooting where 2 sub-steps resolve the contact (the default arm and "
        "softer), collocation for stiffer contacts; servo: no NLP, the jerk of every servo period "
        "planned on the exactly discretised linear arm by sequential QP, on twice psi_count "
        "directions (intervals unused; opt-in while it is measured against auto). Every "
        "method's plan is verified by the same independent simulation; the solver's name says "
        "which ran (docs/methods.md).")
    sample_period: Real = Field(0.001, ge=MIN_SAMPLE_PERIOD, le=0.01, description="Servo "
                                "period of the returned trajectory, s; its duration is rounded "
                                "up to whole periods.")
    verify_psi_count: VerifyPsiCount = Field(
        72, description="Directions over [0, 2π) on which the plan is simulated "
        "independently (a stiff contact gets proportionally more: verification.psi_count); "
        "every local maximum is then refined to 0.1°. One of a fixed set.")
    force_tolerance: Real = Field(0.0, ge=0.0, le=0.05, description="Relative excess over "
                                  "max_contact_force that still passes verification (0: the "
                                  "bound is a bound).")
    baselines: StrictBool = Field(True, description="Also compute and verify the best "
                                  "constant-speed insertion and the paper's step synthesis "
                                  "(seconds more).")


Position = Annotated[Real, Field(ge=-5.0, le=5.0)]


class HoleIn(Strict):
    """Where the hole is, in the robot's base frame: inverse kinematics gives θ0."""

    x: Position = Field(description="Hole axis in the robot's base frame, m.", examples=[0.4])
    y: Position = Field(description="m", examples=[0.25])
    elbow: Literal["left", "right"] | None = Field(
        None, description="left: the arm bends counter-clockwise at the elbow seen from above "
        "(θ2 > 0, as the default robot); right: clockwise (θ2 < 0). Default: the preset's.")
    tool_angle: Angle | None = Field(
        None, description="The hand's absolute orientation θ1 + θ2 + θ3, rad. Default: the "
        "preset's.", examples=[0.8536405])


class PlanRequest(Strict):
    """Body of ``POST /v1/plans``; every field is optional."""

    robot: RobotIn = Field(default_factory=RobotIn)
    part: PartIn = Field(default_factory=PartIn)
    limits: LimitsIn = Field(default_factory=LimitsIn)
    options: OptionsIn = Field(default_factory=OptionsIn)
    hole: HoleIn | None = Field(
        None, description="The hole's position instead of robot.joint_angles (not both): "
        "θ0 is solved for it (422 unreachable_hole outside the workspace or near its "
        "boundary), and echoed in the response's hole.joint_angles.")

    @model_validator(mode="after")
    def _hole_or_joint_angles(self) -> PlanRequest:
        if self.hole is not None and self.robot.joint_angles is not None:
            raise PydanticCustomError(
                "hole_and_joint_angles", "give hole or robot.joint_angles, not both: the "
                "hole's position determines the joint angles")
        return self


class HoleOut(BaseModel):
    x: float = Field(description="m")
    y: float = Field(description="m")
    elbow: Literal["left", "right"]
    tool_angle: float = Field(description="θ1 + θ2 + θ3, rad.")
    joint_angles: tuple[float, float, float] = Field(description="θ0 used for the plan, rad.")


# ---------------------------------------------------------------------------------------------
# Responses


class Trajectory(BaseModel):
    sample_period: float = Field(description="s")
    t: list[float] = Field(description="Time from first contact, s.")
    z: list[float] = Field(description="Insertion depth below first contact (positive down), m.")
    z_velocity: list[float] = Field(description="m/s")
    z_acceleration: list[float] = Field(description="m/s²")


class Predicted(BaseModel):
    psi: list[float] = Field(description="Planning directions, rad.")
    peak_contact_force: list[float] = Field(description="Predicted peak normal force per "
                                            "planning direction, N.")


class VerificationSummary(BaseModel):
    """What every verification reports (plans and caller-supplied profiles alike)."""

    psi_count: int = Field(description="Uniform directions simulated over [0, 2π) before the "
                           "local maxima are refined to 0.1°: options.verify_psi_count, or "
                           "more for a stiff contact (finer structure over ψ).")
    peak_contact_force: float | None = Field(description="Largest simulated normal force "
                                             "(chamfer face, corner and any wall contact on "
                                             "the way) up to the bore's entry, over all of ψ, "
                                             "N; null if the simulation produced non-finite "
                                             "forces (never passed). The predicted worst "
                                             "force is the larger of this and "
                                             "bore_force_bound.")
    worst_psi: float = Field(description="Where it occurred (refined), rad.")
    force_bound: float = Field(description="N_max, N.")
    force_limit: float = Field(description="The largest force that passes, "
                               "N_max·(1 + force_tolerance), N.")
    bore_force_bound: float | None = Field(description="Proven bound on the bore wall's force "
                                           "for all time from the bore's entry (energy "
                                           "certificate; where it fails, a simulated bore "
                                           "window and the certificate at its end), N; null if "
                                           "the peg never gets into the bore, or if no finite "
                                           "bound was found (the verification then fails).")
    bore_worst_psi: float | None = Field(description="Where bore_force_bound occurred "
                                         "(refined), rad; null if the peg never gets into "
                                         "the bore.")
    bore_entry_time: float | None = Field(description="When z passes the corner for good, s "
                                          "from first contact: peak_contact_force covers the "
                                          "motion up to here, bore_force_bound from here on; "
                                          "null if the peg never gets into the bore.")
    geometry: Literal["edge", "paper"] = Field(description="Contact law simulated.")
    integration: Literal["adams", "bdf"] = Field(
        description="cvodes' method: adams (rtol 1e-9) where the arm in contact is not stiff, "
        "bdf (rtol 1e-8) where it is or where Adams failed.")
    passed: bool = Field(description="Seated depth reached, every number finite, peak and "
                         "bore bound within force_limit.")
    reason: str = Field(description="A sentence on the verdict.")


class VerificationOut(VerificationSummary):
    method: str = Field(description="How the plan was verified.")


class ConstantSpeedOut(BaseModel):
    velocity: float = Field(description="Largest verified-safe cruise speed, m/s.")
    duration: float | None = Field(description="Its time to Δz_end, s (null: none found).")
    peak_contact_force: float | None = Field(description="Its verified peak force up to the "
                                             "bore's entry, N (the bore's bound passed too).")
    reason: str | None = Field(default=None, description="Its verification's verdict in words "
                               "(null: none found); on a damped arm near the limit it says "
                               "that the bore's bound is sampled over ψ.")


class StepSynthesisOut(BaseModel):
    duration: float | None = Field(description="Time to Δz_end of the synthesis as published, "
                                   "s.")
    peak_contact_force: float | None = Field(description="Its verified peak force up to the "
                                             "bore's entry, N (above the bound for a stiff "
                                             "contact).")
    safe_duration: float | None = Field(description="The same synthesis with its step force "
                                        "reduced until it verifies, s.")
    safe_peak_contact_force: float | None = Field(description="Its verified peak force up to "
                                                  "the bore's entry, N.")
    reason: str | None = Field(None, description="Why the published synthesis has no verified "
                               "duration (e.g. its worst-case depth never reaches Δz_end); "
                               "null when it has one.")


class BaselinesOut(BaseModel):
    constant_speed: ConstantSpeedOut
    paper_step_synthesis: StepSynthesisOut


class SolverOut(BaseModel):
    name: str = Field(description="NLP solver and linear solver.")
    status: str = Field(description="IPOPT's return status of the last solve.")
    iterations: int = Field(description="IPOPT iterations over all solves of the plan.")
    solve_time: float = Field(description="s")
    build_time: float = Field(description="s")
    attempts: int = Field(description="Solves of the plan/verify loop.")


class Stage(BaseModel):
    name: Literal["chamfer", "bore"] = Field(description="chamfer: first contact until the "
                                             "contact leaves the chamfer face (z = Δz_end); "
                                             "bore: from there to rest at the seated depth.")
    start: float = Field(description="s")
    end: float = Field(description="s")


class PlanResponse(BaseModel):
    status: Literal["optimal", "constant_speed", "unverified", "not_converged"] = Field(
        description="optimal: solved and verified; constant_speed: verified, the best "
        "verified constant speed, returned because it beat the optimised plan or that plan "
        "did not verify (only when baselines are computed; the message says which); "
        "unverified: solved, but the independent verification failed (never safe to run); "
        "not_converged: the NLP did not converge, or was stopped at the plan's time "
        "budget (the message says which; its last iterate is verified all the same, and is "
        "safe to run only if that verification passed).")
    message: str = Field(description="A sentence on the status.")
    duration: float = Field(description="The chamfer stage: time to reach Δz_end = "
                            "(e − c)·tan α, where the contact leaves the chamfer face, s (not "
                            "rounded; 0 when c >= e).")
    total_duration: float = Field(description="Until the peg is at rest at the seated depth, "
                                  "s (not rounded).")
    stages: list[Stage] = Field(description="The chamfer and bore stages.")
    lower_bound: float = Field(description="Physical lower bound on the duration, s.")
    trajectory: Trajectory
    predicted: Predicted
    verification: VerificationOut
    baselines: BaselinesOut | None = Field(description="Both baselines, verified the same "
                                           "way (null when options.baselines is false).")
    solver: SolverOut
    hole: HoleOut | None = Field(None, description="The request's hole with the joint angles "
                                 "solved for it (null when the request gave none).")
    request_id: str = Field(description="Echoes X-Request-ID, or a new UUID.")
    plots: PlotData | None = Field(None, description="What the planner page (GET /) plots: "
                                   "baseline profiles, verified peak per ψ, the worst ψ's "
                                   "force and deflection over time, the hole's outline.")


# ---------------------------------------------------------------------------------------------
# What the planner page plots (filled by the service; null where a field cannot be had). Series
# are rounded to 6 significant digits.


class ProfileSamples(BaseModel):
    """A baseline's depth profile sampled for plotting (not a servo table)."""

    t: list[float] = Field(description="Time from first contact, s: 200 points over its "
                           "chamfer stage, then every sample_period, to rest.")
    z: list[float] = Field(description="Insertion depth below first contact, m.")
    z_velocity: list[float] = Field(description="m/s")
    z_acceleration: list[float] = Field(description="m/s²")


class BaselineTrajectories(BaseModel):
    """z(t) of both baselines (the same profiles their verifications simulated)."""

    constant_speed: ProfileSamples | None = Field(
        None, description="The best constant speed (null if none was found safe).")
    paper_step_synthesis: ProfileSamples | None = Field(
        None, description="The paper's step synthesis as published (null if incomplete).")
    paper_step_synthesis_safe: ProfileSamples | None = Field(
        None, description="The synthesis with its step force reduced until it verifies (null "
        "if none did).")


class VerifiedPeaks(BaseModel):
    """The verifier's peak normal contact force per direction ψ (the polar plot)."""

    psi: list[float] = Field(description="The uniform grid over [0, 2π) "
                             "(verification.psi_count directions), rad.")
    peak_contact_force: list[float] = Field(description="Largest simulated normal force up "
                                            "to the bore's entry per grid ψ, N.")
    refined_psi: list[float] = Field(description="Every direction simulated beyond the grid "
                                     "while refining the maxima, rad.")
    refined_peak_contact_force: list[float] = Field(description="Its peak, N.")


class ContactHistory(BaseModel):
    """One direction's simulated contact over the verified motion."""

    psi: float = Field(description="Direction of the initial misalignment, rad.")
    normal_force: list[float] = Field(description="Normal contact force (chamfer face, corner "
                                      "or bore wall) at contact_history.t, N.")
    deflection_x: list[float] | None = Field(None, description="Hand deflection Δx in {H0} at "
                                             "contact_history.t, m (worst ψ only).")
    deflection_y: list[float] | None = Field(None, description="Hand deflection Δy in {H0}, m "
                                             "(worst ψ only).")


class ContactHistories(BaseModel):
    """The verifier's simulation (same windows and law) for the worst ψ and the planning ψ."""

    t: list[float] = Field(description="Output times, s: the chamfer window (from first "
                           "contact until z is past the corner for good) then the bore window "
                           "(half a slowest lateral period), as the verifier samples them; "
                           "t = 0 (no force) is not included.")
    worst: ContactHistory = Field(description="At verification.worst_psi, with its deflection.")
    planning: list[ContactHistory] = Field(description="At the final planning directions "
                                           "(predicted.psi, over [0, π)), force only.")


class Curve(BaseModel):
    x: list[float] = Field(description="Δx in {H0}, m.")
    y: list[float] = Field(description="Δy in {H0}, m.")


class HoleOutline(BaseModel):
    """The hole as seen by the peg axis, in hand-deflection coordinates d = (Δx, Δy) in {H0},
    for the worst ψ: d = 0 is the peg at first contact, e·u the hole axis."""

    psi: float = Field(description="The direction drawn (verification.worst_psi), rad.")
    hole_axis: list[float] = Field(description="(Δx, Δy) at which the peg axis is on the hole "
                                   "axis (edge law: e·u), m.")
    chamfer_top: Curve = Field(description="Where the chamfer face is first touched (z = 0): "
                               "offset ρ = e from the hole axis.")
    bore: Curve = Field(description="Where the chamfer face ends and the bore wall begins: "
                        "ρ = c. Inside it the peg no longer touches the wall.")


class PlotData(BaseModel):
    """Everything the planner page plots beyond the trajectory and the summaries."""

    baseline_trajectories: BaselineTrajectories | None = Field(
        None, description="z(t) of both baselines (null when options.baselines is false).")
    verified_peaks: VerifiedPeaks = Field(description="The verifier's peak force per ψ.")
    contact_history: ContactHistories | None = Field(
        None, description="Force (and, for the worst ψ, deflection) over time (null if the "
        "peg never touches, c >= e).")
    hole_outline: HoleOutline = Field(description="Chamfer and bore outline for the worst ψ.")


PlanResponse.model_rebuild()  # plots refers to PlotData, defined after it
