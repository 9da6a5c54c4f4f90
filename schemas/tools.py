"""Bodies of ``POST /v1/responses`` and ``POST /v1/verifications`` and their answers."""

from __future__ import annotations

from typing import Annotated, Literal, get_args

from pydantic import Field, StrictInt, ValidationInfo, field_validator

from schemas.plan import (
    TWO_PI,
    LimitsIn,
    PartIn,
    PlanRequest,
    Real,
    RobotIn,
    Strict,
    VerificationSummary,
    VerifyPsiCount,
)
from solver.constants import (
    MAX_PROFILE_ACCELERATION,
    MAX_PROFILE_DEPTH,
    MAX_PROFILE_SPEED,
    MAX_STAGE_DURATION,
    MIN_SAMPLE_SPACING,
)

# Time samples of a step response: one integrator per count, and the response grows with
# samples × directions (72 × 401 series ≈ 5 MB of JSON at most).
ResponseSamples = Literal[51, 101, 201, 401]
RESPONSE_SAMPLES: tuple[int, ...] = get_args(ResponseSamples)
MAX_RESPONSE_DIRECTIONS = 72
# Samples of a caller's profile: the verifier's cost grows with the piece count (it compiles
# nothing new, but integrates VERIFY_CHUNK_PIECES pieces per call).
MAX_PROFILE_SAMPLES = 2048

Psi = Annotated[Real, Field(ge=-TWO_PI, le=TWO_PI)]
ProfileTime = Annotated[Real, Field(ge=0.0, le=MAX_STAGE_DURATION)]
ProfileDepth = Annotated[Real, Field(ge=-MAX_PROFILE_DEPTH, le=MAX_PROFILE_DEPTH)]
ProfileSpeed = Annotated[Real, Field(ge=-MAX_PROFILE_SPEED, le=MAX_PROFILE_SPEED)]
ProfileAcceleration = Annotated[Real, Field(ge=-MAX_PROFILE_ACCELERATION,
                                            le=MAX_PROFILE_ACCELERATION)]


class ResponseRequest(Strict):
    """The paper's Sect. IV-V step response: a held lateral force along each ψ."""

    robot: RobotIn = Field(default_factory=RobotIn)
    part: PartIn = Field(default_factory=PartIn, description="For Δz_compat (Eq. 2-7).")
    limits: LimitsIn = Field(default_factory=LimitsIn, description="max_contact_force sets "
                             "the default force.")
    force: Real | None = Field(None, gt=0.0, le=1e4, description="Lateral step force, N "
                                "(default N_max (sin α − μ cos α)).")
    psi: list[Psi] | None = Field(None, min_length=1, max_length=MAX_RESPONSE_DIRECTIONS,
                                  description="Force directions in {H}, rad (or give "
                                  "psi_count).", examples=[[0.0, 0.7853982]])
    psi_count: StrictInt = Field(8, ge=1, le=MAX_RESPONSE_DIRECTIONS, description="Uniform "
                                 "directions over [0, 2π) when psi is not given.")
    duration: Real | None = Field(None, gt=0.0, le=1.0, description="Horizon, s (default: "
                                   "one period of the lowest natural frequency).")
    samples: ResponseSamples = Field(201, description="Time samples; one of a fixed set.")

    def as_plan_request(self) -> PlanRequest:
        return PlanRequest(robot=self.robot, part=self.part, limits=self.limits)


class ResponseSeries(Strict):
    psi: float = Field(description="rad")
    dx: list[float] = Field(description="Hand deflection Δx in {H}, m.")
    dy: list[float] = Field(description="Hand deflection Δy in {H}, m.")
    dr: list[float] = Field(description="Δr (Eq. 12), m.")
    phi: list[float] = Field(description="Discrepancy angle φ, rad, in (−π, π].")
    dz_compat: list[float] = Field(description="Insertion depth the deflection allows on the "
                                   "chamfer face under part.geometry (Eq. 4; edge: "
                                   "(e − |e·u − d|)·tan α), m.")
    tau: list[list[float]] = Field(description="Joint torques τ1, τ2, τ3 (Eq. 10), N·m.")


class ResponsesOut(Strict):
    force: float = Field(description="Lateral step force, N.")
    t: list[float] = Field(description="s")
    responses: list[ResponseSeries] = Field(description="One time series per ψ.")


class ProfileIn(Strict):
    """A caller's insertion profile: depth below first contact vs time from first contact."""

    t: list[ProfileTime] = Field(
        min_length=2, max_length=MAX_PROFILE_SAMPLES, description="s, from 0, increasing, "
        f"samples at least {MIN_SAMPLE_SPACING:g} s apart.", examples=[[0.0, 0.01, 0.02]])
    z: list[ProfileDepth] = Field(
        min_length=2, max_length=MAX_PROFILE_SAMPLES, description="m, z[0] = 0; between "
        f"samples at most {MAX_PROFILE_SPEED:g} m/s on average.",
        examples=[[0.0, 5e-5, 1e-4]])
    z_velocity: list[ProfileSpeed] | None = Field(
        None, min_length=2, max_length=MAX_PROFILE_SAMPLES, description="m/s (optional).",
        examples=[[0.005, 0.005, 0.0]])
    z_acceleration: list[ProfileAcceleration] | None = Field(
        None, min_length=2, max_length=MAX_PROFILE_SAMPLES, description="m/s² (optional, "
        "needs z_velocity).", examples=[None])

    @field_validator("t")
    @classmethod
    def _spacing(cls, t: list[float]) -> list[float]:
        for k in range(len(t) - 1):
            if t[k + 1] - t[k] < MIN_SAMPLE_SPACING:
                raise ValueError(f"t must increase by at least {MIN_SAMPLE_SPACING:g} s per "
                                 f"sample (t[{k}] = {t[k]:g} s, t[{k + 1}] = {t[k + 1]:g} s)")
        return t

    @field_validator("z", "z_velocity", "z_acceleration")
    @classmethod
    def _same_length(cls, value: list[float] | None, info: ValidationInfo
                     ) -> list[float] | None:
        t = info.data.get("t")
        if value is not None and t is not None and len(value) != len(t):
            raise ValueError(f"{info.field_name} must have as many entries as t ({len(t)})")
        return value

    @field_validator("z")
    @classmethod
    def _mean_speed(cls, z: list[float], info: ValidationInfo) -> list[float]:
        t = info.data.get("t")
        if t is None:
            return z
        for k in range(min(len(z), len(t)) - 1):
            if abs(z[k + 1] - z[k]) > MAX_PROFILE_SPEED * (t[k + 1] - t[k]):
                raise ValueError(f"z must not move faster than {MAX_PROFILE_SPEED:g} m/s on "
                                 f"average between samples (t[{k}] to t[{k + 1}])")
        return z


class VerificationRequest(Strict):
    """Verify any profile (e.g. the motion the cell runs today) for a robot and part."""

    robot: RobotIn = Field(default_factory=RobotIn)
    part: PartIn = Field(default_factory=PartIn)
    limits: LimitsIn = Field(default_factory=LimitsIn)
    profile: ProfileIn
    verify_psi_count: VerifyPsiCount = Field(72, description="Directions over [0, 2π), more "
                                             "for a stiff contact; one of a fixed set.")
    force_tolerance: Real = Field(0.0, ge=0.0, le=0.05, description="Relative excess over "
                                  "max_contact_force that still passes.")

    def as_plan_request(self) -> PlanRequest:
        return PlanRequest(robot=self.robot, part=self.part, limits=self.limits)


class VerificationResult(VerificationSummary):
    reached_end: bool = Field(description="Whether the profile reaches Δz_end = (e − c)·tan α.")
    reached_depth: bool = Field(description="Whether it reaches the seated depth "
                                "(part.insertion_depth) and stays in the bore.")
    horizon: float = Field(description="End of the simulated motion, s: the bore's entry, or "
                           "the end of the last bore window simulated where the entry's energy "
                           "certificate did not pass (on a damped arm: where it was above 90 % "
                           "of the limit), half a slowest lateral period each.")
    psi: list[float] = Field(description="rad")
    peak_contact_force_per_psi: list[float | None] = Field(description="N; null where the "
                                                           "simulation was not finite.")
