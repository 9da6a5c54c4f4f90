"""Bodies of ``POST /v1/responses`` and ``POST /v1/verifications`` and their answers."""

from __future__ import annotations

import math

from pydantic import Field, StrictInt, model_validator

from schemas.plan import (
    LimitsIn,
    PartIn,
    PlanRequest,
    Real,
    RobotIn,
    Strict,
    VerificationSummary,
)


class ResponseRequest(Strict):
    """The paper's Sect. IV-V step response: a held lateral force along each ψ."""

    robot: RobotIn = Field(default_factory=RobotIn)
    part: PartIn = Field(default_factory=PartIn, description="For Δz_compat (Eq. 2-7).")
    limits: LimitsIn = Field(default_factory=LimitsIn, description="max_contact_force sets "
                             "the default force.")
    force: Real | None = Field(None, gt=0.0, le=1e4, description="Lateral step force, N "
                                "(default N_max (sin α − μ cos α)).")
    psi: list[Real] | None = Field(None, min_length=1, max_length=72, description="Force "
                                    "directions in {H}, rad (or give psi_count).")
    psi_count: StrictInt = Field(8, ge=1, le=72, description="Uniform directions over [0, 2π) "
                           "when psi is not given.")
    duration: Real | None = Field(None, gt=0.0, le=1.0, description="Horizon, s (default: "
                                   "one period of the lowest natural frequency).")
    samples: StrictInt = Field(201, ge=2, le=2001, description="Time samples.")

    @model_validator(mode="after")
    def _finite_psi(self) -> ResponseRequest:
        if self.psi is not None and not all(math.isfinite(x) and abs(x) <= 2 * math.pi
                                            for x in self.psi):
            raise ValueError("psi must hold finite angles within ±2π rad")
        return self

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

    t: list[Real] = Field(min_length=2, max_length=100_000, description="s, from 0, "
                           "increasing.")
    z: list[Real] = Field(min_length=2, max_length=100_000, description="m, z[0] = 0.")
    z_velocity: list[Real] | None = Field(None, description="m/s (optional).")
    z_acceleration: list[Real] | None = Field(None, description="m/s² (optional, needs "
                                               "z_velocity).")

    @model_validator(mode="after")
    def _lengths(self) -> ProfileIn:
        n = len(self.t)
        for name in ("z", "z_velocity", "z_acceleration"):
            value = getattr(self, name)
            if value is not None and len(value) != n:
                raise ValueError(f"{name} must have as many entries as t ({n})")
        return self


class VerificationRequest(Strict):
    """Verify any profile (e.g. the motion the cell runs today) for a robot and part."""

    robot: RobotIn = Field(default_factory=RobotIn)
    part: PartIn = Field(default_factory=PartIn)
    limits: LimitsIn = Field(default_factory=LimitsIn)
    profile: ProfileIn
    verify_psi_count: StrictInt = Field(72, ge=36, le=720, description="Directions over [0, 2π).")
    force_tolerance: Real = Field(0.0, ge=0.0, le=0.05, description="Relative excess over "
                                  "max_contact_force that still passes.")

    def as_plan_request(self) -> PlanRequest:
        return PlanRequest(robot=self.robot, part=self.part, limits=self.limits)


class VerificationResult(VerificationSummary):
    reached_end: bool = Field(description="Whether the profile reaches Δz_end = (e − c)·tan α.")
    reached_depth: bool = Field(description="Whether it reaches the seated depth "
                                "(part.insertion_depth) and stays in the bore.")
    horizon: float = Field(description="End of the simulated motion, s (after it the energy "
                           "certificate bounds the force).")
    psi: list[float] = Field(description="rad")
    peak_contact_force_per_psi: list[float] = Field(description="N")
