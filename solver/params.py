"""Validated, immutable parameter objects (SI units) and the named robot preset.

The objects check every number on construction and name the offending field in the error, so
nothing invalid reaches a CasADi function (where it would surface as a NaN, not a reason).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from typing import Any

import numpy as np

from solver.constants import (
    DEFAULT_FORCE_BOUND,
    MAX_COM_OFFSET,
    MAX_CONTACT_STIFFNESS,
    MAX_JOINT_ANGLE,
    MIN_CONTACT_FORCE,
    MIN_MISALIGNMENT,
    MIN_Z_ACCELERATION,
    MIN_Z_JERK,
    MIN_Z_VELOCITY,
)
from solver.errors import InvalidParameter, SelfLockingChamfer
from solver.geometry import GEOMETRIES

Triple = tuple[float, float, float]


def _finite(name: str, value: Any) -> float:
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise InvalidParameter(f"{name} must be a number, got {value!r}", field=name) from None
    if not math.isfinite(x):
        raise InvalidParameter(f"{name} must be finite, got {x}", field=name)
    return x


def _triple(name: str, value: Any) -> Triple:
    arr = np.asarray(value, dtype=object).reshape(-1) if not np.isscalar(value) else None
    if arr is None or arr.shape != (3,):
        raise InvalidParameter(f"{name} must have exactly 3 entries (one per joint)", field=name)
    a, b, c = (_finite(f"{name}[{i}]", v) for i, v in enumerate(arr))
    return (a, b, c)


def _check(cond: bool, name: str, reason: str) -> None:
    if not cond:
        raise InvalidParameter(f"{name} {reason}", field=name)


@dataclass(frozen=True)
class RobotParams:
    """A planar 3R SCARA arm with torsional-spring joints (paper Fig. 2, Eq. 8-11), SI units.

    Link *i* runs from joint *i* to joint *i+1*; link 3 runs from the roll axis to the peg axis
    (``l3 = 0`` puts the peg on the roll axis). Joint *i* is a torsional spring between its held
    motor (angle ``joint_angles[i]``, i.e. θ0) and its link.

    Parameters
    ----------
    link_lengths : (3,) m
        l1, l2 > 0; l3 >= 0.
    link_masses : (3,) kg
        m_i >= 0.
    link_com : (3,) m
        Centre of mass of link *i* along the link, measured from joint *i*.
    link_inertias : (3,) kg·m²
        I_i >= 0 about the link's centre of mass (vertical axis).
    payload_mass : kg
        Point mass at the peg point (>= 0).
    payload_inertia : kg·m²
        Inertia of the payload about the peg axis (>= 0).
    joint_stiffness : (3,) N·m/rad
        k_i > 0.
    joint_damping : (3,) N·m·s/rad
        d_i >= 0 (not in the paper; default 0).
    joint_angles : (3,) rad
        θ0, the held motor angles at first contact. Must not be singular (sin θ2 ≠ 0).
    """

    link_lengths: Triple
    link_masses: Triple
    link_com: Triple
    link_inertias: Triple
    joint_stiffness: Triple
    joint_angles: Triple
    payload_mass: float = 0.0
    payload_inertia: float = 0.0
    joint_damping: Triple = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        for f in fields(self):
            raw = getattr(self, f.name)
            conv: Any = _finite(f.name, raw) if f.type == "float" else _triple(f.name, raw)
            object.__setattr__(self, f.name, conv)
        l1, l2, l3 = self.link_lengths
        _check(l1 > 0, "link_lengths[0]", "must be > 0 m")
        _check(l2 > 0, "link_lengths[1]", "must be > 0 m")
        _check(l3 >= 0, "link_lengths[2]", "must be >= 0 m")
        for i in range(3):
            _check(self.link_masses[i] >= 0, f"link_masses[{i}]", "must be >= 0 kg")
            _check(self.link_inertias[i] >= 0, f"link_inertias[{i}]", "must be >= 0 kg·m²")
            _check(self.joint_stiffness[i] > 0, f"joint_stiffness[{i}]", "must be > 0 N·m/rad")
            _check(self.joint_damping[i] >= 0, f"joint_damping[{i}]", "must be >= 0 N·m·s/rad")
            _check(
                abs(self.link_com[i]) <= MAX_COM_OFFSET,
                f"link_com[{i}]",
                f"must be within ±{MAX_COM_OFFSET} m (is it in mm?)",
            )
            _check(
                abs(self.joint_angles[i]) <= MAX_JOINT_ANGLE,
                f"joint_angles[{i}]",
                "must be within ±2π rad (is it in degrees?)",
            )
        _check(self.payload_mass >= 0, "payload_mass", "must be >= 0 kg")
        _check(self.payload_inertia >= 0, "payload_inertia", "must be >= 0 kg·m²")

    def replace(self, **changes: Any) -> RobotParams:
        """Return a copy with some fields changed (validated again)."""
        return replace(self, **changes)

    def vector(self) -> np.ndarray:
        """Pack into the parameter vector of :class:`solver.model.RobotModel`, shape (23,)."""
        return np.array(
            [
                *self.link_lengths,
                *self.link_masses,
                *self.link_com,
                *self.link_inertias,
                self.payload_mass,
                self.payload_inertia,
                *self.joint_stiffness,
                *self.joint_damping,
                *self.joint_angles,
            ],
            dtype=float,
        )


ROBOT_PARAM_COUNT = 23


@dataclass(frozen=True)
class Chamfer:
    """Chamfered hole and the contact with the peg (paper Sect. II, MODEL.md §2-3), SI units.

    Parameters
    ----------
    chamfer_angle : rad
        α, measured from the horizontal plane, in (0, π/2).
    friction : 1
        μ >= 0, Coulomb friction between peg and chamfer.
    radius : m
        R > 0, nominal radius of the mating parts.
    misalignment : m
        e > 0, lateral offset the chamfer must absorb; the chamfer stage ends at Δz = e·tan α.
    contact_stiffness : N/m
        k_c > 0: normal force N = k_c·cos α·max(0, δ) for a vertical penetration δ.
    contact_damping : N·s/m
        c_c >= 0, damping of the contact (acts only while in contact, never pulls).
    clearance : m
        c >= 0, radial clearance between the peg (radius R) and the bore (radius R + c) below
        the chamfer. The default, 10 µm, is a Ø10 mm H7/g6 sliding fit (ISO 286: 5-29 µm
        diametral, 2.5-14.5 µm radial) near its mean; give your fit's *smallest* clearance for a
        worst case. With c >= e the peg enters without touching the chamfer.
    insertion_depth : m
        Seated depth below first contact, > Δz_end: the plan ends there at rest. Default 10 mm,
        one diameter of the default peg (dowel-pin engagement of 1-1.5 D).
    geometry : {"edge", "paper"}
        Contact law (MODEL.md §2a). ``"edge"`` (default): the exact contact of the peg's sharp
        bottom edge with the cone, depth (e − |o|)·tan α and force along o/|o|, o = e·u − d.
        ``"paper"``: Eq. 4 with R(t) = R and the force along ψ, kept to reproduce the paper;
        it under-predicts the force of real parts (2-3x at the defaults).
    """

    chamfer_angle: float = math.radians(45.0)
    friction: float = 0.1
    radius: float = 5e-3
    misalignment: float = 5e-5
    contact_stiffness: float = 1e7
    contact_damping: float = 0.0
    clearance: float = 1e-5
    insertion_depth: float = 1e-2
    geometry: str = "edge"

    def __post_init__(self) -> None:
        for f in fields(self):
            if f.name != "geometry":
                object.__setattr__(self, f.name, _finite(f.name, getattr(self, f.name)))
        _check(self.geometry in GEOMETRIES, "geometry", f"must be one of {list(GEOMETRIES)}")
        _check(
            0 < self.chamfer_angle < math.pi / 2,
            "chamfer_angle",
            "must be in (0, π/2) rad, measured from the horizontal",
        )
        _check(self.friction >= 0, "friction", "must be >= 0")
        _check(self.radius > 0, "radius", "must be > 0 m")
        _check(self.misalignment >= MIN_MISALIGNMENT, "misalignment",
               f"must be >= {MIN_MISALIGNMENT:g} m (a micrometre; it is in m, not mm)")
        _check(0 < self.contact_stiffness <= MAX_CONTACT_STIFFNESS, "contact_stiffness",
               f"must be > 0 and <= {MAX_CONTACT_STIFFNESS:g} N/m (a stiffer contact's own "
               "mode is not resolved by the planner)")
        _check(self.contact_damping >= 0, "contact_damping", "must be >= 0 N·s/m")
        _check(0 <= self.clearance <= self.radius, "clearance",
               "must be >= 0 m and at most the radius (it is radial, in m)")
        _check(self.insertion_depth > self.end_depth, "insertion_depth",
               f"must be deeper than the end of the chamfer, Δz_end = (e − c)·tan α = "
               f"{self.end_depth:.4g} m")

    @property
    def end_depth(self) -> float:
        """Δz_end = (e − c)·tan α (m, 0 if c >= e): depth at which the chamfer face ends."""
        return max(0.0, self.misalignment - self.clearance) * math.tan(self.chamfer_angle)

    @property
    def touches(self) -> bool:
        """Whether the peg meets the chamfer at all (c < e)."""
        return self.clearance < self.misalignment

    def corner_depth(self, max_contact_force: float) -> float:
        """Depth (m) below which the cone can no longer carry a contact within the bound.

        Past the chamfer's end the peg's edge is inside the wedge of cone and bore; a wall
        penetration s <= N_max/k_c is the cone's smaller share only above
        Δz_end + tan α·(N_max/k_c)(1/sin α − 1). Below that, while the bound holds, only the
        bore wall touches, whatever z does.
        """
        s_max = max_contact_force / self.contact_stiffness
        a = self.chamfer_angle
        return self.end_depth + math.tan(a) * s_max * (1 / math.sin(a) - 1)

    @property
    def lateral_factor(self) -> float:
        """sin α − μ cos α (Eq. 1): net lateral force per unit normal force.

        Raises
        ------
        SelfLockingChamfer
            If tan α <= μ: the chamfer produces no lateral push and the peg jams.
        """
        a, mu = self.chamfer_angle, self.friction
        factor = math.sin(a) - mu * math.cos(a)
        if factor <= 0:
            raise SelfLockingChamfer(
                f"self-locking chamfer: tan(chamfer_angle) = {math.tan(a):.4g} <= friction = "
                f"{mu:.4g}, so friction cancels the chamfer's lateral push (Eq. 1) and no "
                "insertion speed avoids jamming",
                field="friction",
            )
        return factor

    def checked_corner(self, max_contact_force: float) -> float:
        """:meth:`corner_depth`, after checking that the seated depth lies below it (m).

        Raises
        ------
        InvalidParameter
            ``insertion_depth`` is not deeper than the corner.
        """
        corner = self.corner_depth(max_contact_force)
        _check(self.insertion_depth > corner, "insertion_depth",
               f"must be deeper than the chamfer's corner, {corner:.4g} m")
        return corner

    def replace(self, **changes: Any) -> Chamfer:
        """Return a copy with some fields changed (validated again)."""
        return replace(self, **changes)


@dataclass(frozen=True)
class Limits:
    """Force bound and z-axis limits (SI units).

    Parameters
    ----------
    max_contact_force : N
        Bound on the normal contact force N(t), > 0.
    max_z_velocity : m/s
        > 0.
    max_z_acceleration : m/s²
        > 0.
    max_z_jerk : m/s³ or None
        > 0, or None for no jerk limit.
    """

    max_contact_force: float = DEFAULT_FORCE_BOUND
    max_z_velocity: float = 0.05
    max_z_acceleration: float = 50.0
    max_z_jerk: float | None = None

    def __post_init__(self) -> None:
        floors = {"max_contact_force": (MIN_CONTACT_FORCE, "N"),
                  "max_z_velocity": (MIN_Z_VELOCITY, "m/s"),
                  "max_z_acceleration": (MIN_Z_ACCELERATION, "m/s²")}
        for name, (floor, unit) in floors.items():
            value = _finite(name, getattr(self, name))
            _check(value >= floor, name, f"must be >= {floor:g} {unit}")
            object.__setattr__(self, name, value)
        if self.max_z_jerk is not None:
            jerk = _finite("max_z_jerk", self.max_z_jerk)
            _check(jerk >= MIN_Z_JERK, "max_z_jerk", f"must be >= {MIN_Z_JERK:g} m/s³ or null")
            object.__setattr__(self, "max_z_jerk", jerk)

    def replace(self, **changes: Any) -> Limits:
        """Return a copy with some fields changed (validated again)."""
        return replace(self, **changes)


def ibm7545() -> RobotParams:
    """The built-in default robot: an IBM 7545-like SCARA (MODEL.md §4).

    No public data sheet gives the 7545's inertias, so these numbers are engineering estimates:

    * l = (0.40, 0.25, 0.0) m: 0.65 m reach class, same split as current 0.65 m SCARAs.
    * m = (10, 8, 2.5) kg, c = (0.24, 0.15, 0) m, I = (0.152, 0.051, 0.005) kg·m²: slender-link
      inertia estimates; link 3 is quill, flange, gripper and peg.
    * k = (2.0e4, 1.0e4, 150) N·m/rad: within stiffnesses fitted to compliance measured on an
      IBM 7540 (a sibling) and below harmonic-drive catalogue stiffness.
    * θ0 = (0°, 90°, −41.09°): θ3 chosen so that the hand frame's x axis is the stiff axis.

    With these the principal lateral stiffnesses are ≈ 275 and 73 N/mm and the static
    discrepancy angle φ(ψ = 45°) ≈ 30°, as in the paper.
    """
    return RobotParams(
        link_lengths=(0.40, 0.25, 0.0),
        link_masses=(10.0, 8.0, 2.5),
        link_com=(0.24, 0.15, 0.0),
        link_inertias=(0.152, 0.051, 0.005),
        joint_stiffness=(2.0e4, 1.0e4, 150.0),
        joint_angles=(0.0, math.radians(90.0), math.radians(-41.09)),
    )


def ibm7545_damped() -> RobotParams:
    """:func:`ibm7545` with joint damping, an estimate: 2 % of critical in each of its three
    free-arm modes (13.1, 26.6 and 29.4 Hz about θ0), d = (10.153, 1.549, 0.0419) N·m·s/rad.

    No data sheet gives a SCARA's joint damping; 2 % modal is a common estimate for geared,
    position-held joints. It shows what damping changes in a plan (the bore window, the
    constant speed) against the undamped default; measure your arm's before relying on it.
    """
    return ibm7545().replace(joint_damping=(10.153, 1.549, 0.0419))


def paper_chamfer() -> Chamfer:
    """The paper's own part: Eq. 4 with R(t) = R (``geometry="paper"``) and no clearance.

    The paper's synthesis stops at Δz_end = e·tan α; ``scara-insert reproduce`` and the tests of
    the paper's facts use this part. It under-predicts the force of real parts: use the default
    :class:`Chamfer` (``"edge"``) to plan.
    """
    return Chamfer(geometry="paper", clearance=0.0)


PRESETS = {"ibm7545": ibm7545, "ibm7545-damped": ibm7545_damped}


def relative_distance(a: np.ndarray, b: np.ndarray) -> float:
    """How far two requests' keys (vectors of their numbers) are apart: each number's change
    relative to its size, the 2-norm over them."""
    return float(np.linalg.norm((a - b) / (np.abs(a) + np.abs(b) + 1e-9)))


def nearest_key(keys: list[np.ndarray], key: np.ndarray, limit: float) -> int | None:
    """Index in ``keys`` of the one nearest ``key`` (:func:`relative_distance`) among those of
    its shape, if it is within ``limit``; None otherwise (or for a key that is not finite)."""
    if not np.all(np.isfinite(key)):
        return None
    same = [i for i, k in enumerate(keys) if k.shape == key.shape]
    if not same:
        return None
    dist = [relative_distance(keys[i], key) for i in same]
    best = int(np.argmin(dist))
    return same[best] if dist[best] <= limit else None

__all__ = ["PRESETS", "ROBOT_PARAM_COUNT", "Chamfer", "Limits", "RobotParams", "ibm7545",
           "ibm7545_damped", "nearest_key", "paper_chamfer", "relative_distance"]
