"""Where the hole is: inverse kinematics of the planar 3R SCARA for a hole in the base frame.

A hole at (x, y) m in the robot's base frame, with the hand's absolute orientation
φ = θ1 + θ2 + θ3 (``tool_angle``), puts the roll axis (the wrist) at w = (x, y) − l3·(cos φ,
sin φ); the two-link arm reaches w with

    cos θ2 = (|w|² − l1² − l2²) / (2 l1 l2),   θ2 = ±acos(cos θ2),
    θ1 = atan2(w_y, w_x) − atan2(l2 sin θ2, l1 + l2 cos θ2),   θ3 = φ − θ1 − θ2.

``elbow`` picks the sign: ``"left"`` bends the arm counter-clockwise at the elbow seen from
above (θ2 > 0, the default robot's θ0 = (0°, 90°, −41.09°)), ``"right"`` clockwise (θ2 < 0).
Near the annulus' inner and outer circles sin θ2 → 0: the arm is stretched or folded, its
lateral compliance unbounded along one axis, and the plan meaningless. A hole whose
|sin θ2| would be below HOLE_SIN_MARGIN is refused (:class:`UnreachableHole`) with the
annulus that is reachable. The forward kinematics is the model's own
(:attr:`solver.model.RobotModel.peg_position`); the hand's orientation is θ1 + θ2 + θ3.
"""

from __future__ import annotations

import math

import numpy as np

from solver.constants import HOLE_SIN_MARGIN
from solver.errors import UnreachableHole

ELBOWS = ("left", "right")


def reachable_annulus(link_lengths: tuple[float, float, float]) -> tuple[float, float]:
    """Inner and outer radius (m) of the wrist positions with |sin θ2| >= HOLE_SIN_MARGIN."""
    l1, l2, _ = link_lengths
    c = math.sqrt(1.0 - HOLE_SIN_MARGIN**2)
    return (math.sqrt(max(l1 * l1 + l2 * l2 - 2 * l1 * l2 * c, 0.0)),
            math.sqrt(l1 * l1 + l2 * l2 + 2 * l1 * l2 * c))


def elbow_of(joint_angles: tuple[float, float, float]) -> str:
    """``"left"`` where sin θ2 > 0, else ``"right"``."""
    return "left" if math.sin(joint_angles[1]) > 0 else "right"


def inverse_kinematics(link_lengths: tuple[float, float, float], x: float, y: float, *,
                       elbow: str, tool_angle: float) -> tuple[float, float, float]:
    """Joint angles θ0 (rad) that put the peg point at (x, y) m with orientation ``tool_angle``.

    θ1 and θ3 are wrapped to (−π, π]; θ2 lies in (0, π) for ``"left"``, (−π, 0) for ``"right"``.

    Raises
    ------
    UnreachableHole
        The wrist point lies outside the annulus where |sin θ2| >= HOLE_SIN_MARGIN (field
        ``hole``); the message gives the annulus.
    ValueError
        ``elbow`` is not one of ELBOWS, or a number is not finite.
    """
    if elbow not in ELBOWS:
        raise ValueError(f"elbow must be one of {ELBOWS}, got {elbow!r}")
    if not all(math.isfinite(v) for v in (x, y, tool_angle, *link_lengths)):
        raise ValueError("hole and link lengths must be finite")
    l1, l2, l3 = link_lengths
    wx, wy = x - l3 * math.cos(tool_angle), y - l3 * math.sin(tool_angle)
    r = math.hypot(wx, wy)
    c2 = (r * r - l1 * l1 - l2 * l2) / (2 * l1 * l2) if l1 > 0 and l2 > 0 else math.inf
    if not abs(c2) <= math.sqrt(1.0 - HOLE_SIN_MARGIN**2):
        inner, outer = reachable_annulus(link_lengths)
        where = "wrist (roll axis)" if l3 else "hole"
        raise UnreachableHole(
            f"the {where} at {r * 1e3:.1f} mm from the base axis is outside the reachable "
            f"annulus {inner * 1e3:.1f}-{outer * 1e3:.1f} mm (|sin θ2| >= {HOLE_SIN_MARGIN:g}: "
            "nearer its circles the arm is stretched or folded and has no usable lateral "
            "stiffness)", field="hole")
    sign = 1.0 if elbow == "left" else -1.0
    a2 = sign * math.acos(c2)
    a1 = math.atan2(wy, wx) - math.atan2(l2 * math.sin(a2), l1 + l2 * math.cos(a2))
    a3 = tool_angle - a1 - a2

    def wrap(a: float) -> float:
        return float(math.pi - np.mod(math.pi - a, 2 * math.pi))

    return wrap(a1), a2, wrap(a3)
