"""The batch contract: one robot, part, limits and options, planned at many holes (SI units)."""

from __future__ import annotations

import math
from typing import Annotated, Literal

from pydantic import BaseModel, Field, StrictInt, field_validator, model_validator
from pydantic_core import PydanticCustomError

from schemas.plan import (
    Angle,
    HoleIn,
    LimitsIn,
    OptionsIn,
    PartIn,
    PlanRequest,
    Position,
    RobotIn,
    Strict,
)

MAX_BATCH_HOLES = 10_000
MAX_GRID_POINTS = 100  # per axis

GridCount = Annotated[StrictInt, Field(ge=1, le=MAX_GRID_POINTS)]


class GridIn(Strict):
    """A rectangular grid of holes in the robot's base frame: n points from min to max (both
    included; n = 1 is the midpoint) on each axis."""

    x: tuple[Position, Position, GridCount] = Field(
        description="[min m, max m, n]", examples=[[0.1, 0.7, 13]])
    y: tuple[Position, Position, GridCount] = Field(
        description="[min m, max m, n]", examples=[[-0.5, 0.7, 13]])
    elbow: Literal["left", "right"] | None = Field(
        None, description="As a hole's elbow; default: the preset's.")
    tool_angle: Angle | None = Field(None, description="As a hole's tool_angle, rad; default: "
                                     "the preset's.")

    @field_validator("x", "y")
    @classmethod
    def _ordered(cls, axis: tuple[float, float, int]) -> tuple[float, float, int]:
        if axis[1] < axis[0]:
            raise PydanticCustomError("grid_order", "max ({hi}) is below min ({lo})",
                                      {"hi": axis[1], "lo": axis[0]})
        return axis

    @model_validator(mode="after")
    def _not_too_many(self) -> GridIn:
        count = self.x[2] * self.y[2]
        if count > MAX_BATCH_HOLES:
            raise PydanticCustomError("too_many_holes", "the grid has {count} points, more "
                                      "than {limit}", {"count": count, "limit": MAX_BATCH_HOLES})
        return self

    def holes(self) -> list[HoleIn]:
        """The grid's holes, x fastest."""
        def axis(lo: float, hi: float, n: int) -> list[float]:
            return [(lo + hi) / 2] if n == 1 else [lo + (hi - lo) * i / (n - 1)
                                                   for i in range(n)]
        return [HoleIn(x=x, y=y, elbow=self.elbow, tool_angle=self.tool_angle)
                for y in axis(*self.y) for x in axis(*self.x)]


class BatchRequest(Strict):
    """Body of ``POST /v1/batches``: a plan request without ``hole``, and the holes, as a list
    or a grid (one of the two)."""

    robot: RobotIn = Field(default_factory=RobotIn)
    part: PartIn = Field(default_factory=PartIn)
    limits: LimitsIn = Field(default_factory=LimitsIn)
    options: OptionsIn = Field(default_factory=OptionsIn)
    holes: list[HoleIn] | None = Field(None, min_length=1, max_length=MAX_BATCH_HOLES)
    grid: GridIn | None = None

    @field_validator("robot")
    @classmethod
    def _no_joint_angles(cls, robot: RobotIn) -> RobotIn:
        if robot.joint_angles is not None:
            raise PydanticCustomError(
                "hole_and_joint_angles", "a batch's holes determine the joint angles: "
                "robot.joint_angles must not be given")
        return robot

    @model_validator(mode="after")
    def _holes_or_grid(self) -> BatchRequest:
        if (self.holes is None) == (self.grid is None):
            raise PydanticCustomError("holes_or_grid", "give holes or grid (one of the two)")
        return self

    def hole_count(self) -> int:
        """How many holes the batch has, without expanding a grid."""
        return len(self.holes) if self.holes is not None else \
            self.grid.x[2] * self.grid.y[2]  # type: ignore[union-attr]

    def hole_list(self) -> list[HoleIn]:
        """Every hole of the batch, in order (a grid's x fastest)."""
        return list(self.holes) if self.holes is not None else self.grid.holes()  # type: ignore[union-attr]

    def plan_request(self, hole: HoleIn) -> PlanRequest:
        """The plan request of one of its holes."""
        return PlanRequest(robot=self.robot, part=self.part, limits=self.limits,
                           options=self.options, hole=hole)


BatchState = Literal["running", "done", "cancelled"]


class BatchError(BaseModel):
    error: str = Field(description="The code a POST /v1/plans would have answered with.")
    message: str


class BatchRow(BaseModel):
    """One hole's summary."""

    k: int = Field(description="Index of the hole in the batch (GET .../plans/{k}).")
    x: float = Field(description="m")
    y: float = Field(description="m")
    state: Literal["pending", "running", "done", "error", "cancelled"]
    joint_angles: tuple[float, float, float] | None = Field(
        None, description="θ0 from the inverse kinematics, rad (None until done, or if "
        "unreachable).")
    status: str | None = Field(None, description="The plan's status (optimal, "
                               "constant_speed, unverified, not_converged).")
    duration: float | None = Field(None, description="Chamfer stage T, s.")
    total_duration: float | None = Field(None, description="To rest at the seated depth, s.")
    peak_contact_force: float | None = Field(None, description="Verified peak, N.")
    bore_force_bound: float | None = Field(None, description="The bore certificate's bound, N.")
    force_bound: float | None = Field(None, description="N")
    speedup: float | None = Field(None, description="Best verified constant speed's T over "
                                  "the plan's (None without baselines).")
    error: BatchError | None = None
    worker: str | None = Field(None, description="Where it was computed: pool:pid or "
                               "dask:address.")
    seconds: float | None = Field(None, description="Wall time of the hole's job, s.")


class BatchOut(BaseModel):
    id: str
    state: BatchState
    total: int
    done: int = Field(description="Holes finished (planned or per-row error).")
    failed: int = Field(description="Holes with a per-row error.")
    eta: float | None = Field(description="Estimated seconds to finish (None when done or "
                              "before the first hole finished).")
    created: float = Field(description="Unix time.")
    executor: str = Field(description="pool or dask:scheduler-address.")
    results: list[BatchRow] | None = Field(None, description="Per hole (omitted with "
                                           "?results=false).")


def finite_or_none(value: object) -> float | None:
    """A JSON number for a summary cell, None where there is none (or it is not finite)."""
    if isinstance(value, (int, float)) and math.isfinite(value):
        return float(value)
    return None
