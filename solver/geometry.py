"""Chamfer compatibility (paper Eq. 1-7) in the projection form of MODEL.md §2.

The insertion depth a lateral deflection d = (Δx, Δy) allows, for a lateral force along
u = (cos ψ, sin ψ) in {H0}, is

    Δz_compat = (Δr_l − (√(R² + Δr_t²) − R)) tan α,  Δr_l = d·u,  Δr_t = d·u⊥.

The paper's polar form (Δr, φ = atan2(Δy, Δx) − ψ) is singular at Δr = 0, exactly where every
motion starts; this form is smooth everywhere. √(R² + t²) − R is evaluated as t²/(√(R² + t²) + R),
which does not cancel for |t| ≪ R.

Functions here accept floats, numpy arrays (elementwise) or CasADi symbols.
"""

from __future__ import annotations

from typing import Any

import casadi as ca
import numpy as np


def _is_symbolic(*xs: Any) -> bool:
    return any(isinstance(x, ca.SX | ca.MX | ca.DM) for x in xs)


def _sqrt(x: Any) -> Any:
    return ca.sqrt(x) if _is_symbolic(x) else np.sqrt(x)


def _cos(x: Any) -> Any:
    return ca.cos(x) if _is_symbolic(x) else np.cos(x)


def _sin(x: Any) -> Any:
    return ca.sin(x) if _is_symbolic(x) else np.sin(x)


def tangential_rise(r_t: Any, radius: Any) -> Any:
    """√(R² + Δr_t²) − R (m), cancellation-free; Eq. 3 without the tan α."""
    return r_t * r_t / (_sqrt(radius * radius + r_t * r_t) + radius)


def compat_depth(dx: Any, dy: Any, psi: Any, alpha: Any, radius: Any) -> Any:
    """Insertion depth allowed by a lateral deflection (Eq. 4, projection form), m.

    Parameters
    ----------
    dx, dy : m
        Hand-frame deflection in {H0}; any broadcastable shape.
    psi : rad
        Direction of the lateral contact force in {H0}.
    alpha : rad
        Chamfer angle from the horizontal.
    radius : m
        Nominal radius R of the mating parts.
    """
    c, s = _cos(psi), _sin(psi)
    r_l = dx * c + dy * s
    r_t = -dx * s + dy * c
    tan_a = _sin(alpha) / _cos(alpha)
    return (r_l - tangential_rise(r_t, radius)) * tan_a


def compat_depth_polar(dx: np.ndarray, dy: np.ndarray, psi: float, alpha: float,
                       radius: float) -> np.ndarray:
    """The paper's own route (Eq. 5-7 then Eq. 4), numpy only; undefined at Δr = 0.

    Kept as an independent reference for tests: it must equal :func:`compat_depth` wherever
    Δr > 0.
    """
    dx, dy = np.asarray(dx, dtype=float), np.asarray(dy, dtype=float)
    dr = np.sqrt(dx**2 + dy**2)  # Eq. 5
    phi = np.arctan2(dy, dx) - psi  # Eq. 6
    r_l, r_t = dr * np.cos(phi), dr * np.sin(phi)  # Eq. 7
    return (r_l - (np.sqrt(radius**2 + r_t**2) - radius)) * np.tan(alpha)  # Eq. 4


def wrap_angle(x: np.ndarray) -> np.ndarray:
    """Wrap angles to (−π, π], rad."""
    return np.pi - np.mod(np.pi - np.asarray(x, dtype=float), 2 * np.pi)


# --- The contact of a peg with a chamfered hole and its bore (MODEL.md §2a) -------------------
#
# Both laws are written through one quantity, the remaining offset ρ of the peg from the hole
# axis along a unit direction n (the direction the hole pushes the peg), in {H0}:
#
#   "edge"  (exact, sharp-edged cylinder on a cone):  o = e·u − d,  ρ = |o|,  n = o/|o|
#   "paper" (Eq. 4 with R(t) = R, force along ψ):     ρ = e − (Δr_l − (√(R² + Δr_t²) − R)),  n = u
#
# so that Δz_compat = (e − ρ)·tan α for both, and the hole below is the same for both: a cone
# down to Δz_end = (e − c)·tan α, then a bore of radius R + c. The material near the corner is
# the convex wedge {r ≥ R + c} ∩ {r ≥ the cone extended}; the normal penetration of the peg's
# edge is the smaller of the wall's s = ρ − c and the cone's (ρ − e + z/tan α)·sin α.

GEOMETRIES = ("edge", "paper")


def offset(dx: Any, dy: Any, psi: Any, misalignment: Any, radius: Any, geometry: str
           ) -> tuple[Any, Any, Any]:
    """Remaining offset ρ (m) of the peg from the hole axis and the push direction n in {H0}.

    Parameters
    ----------
    dx, dy : m
        Hand deflection in {H0}; any broadcastable shape (numpy) or scalars (numpy or CasADi).
    psi : rad
        Direction u of the initial misalignment in {H0}.
    misalignment : m
        e.
    radius : m
        R (used by ``"paper"`` only).
    geometry : {"edge", "paper"}

    Returns
    -------
    rho, nx, ny
        ρ (m; under ``"paper"`` it can be negative: the peg is past the hole axis) and the unit
        direction (n_x, n_y). Under ``"edge"`` at o = 0 exactly, n is taken along u; the force
        there is zero whatever n is (the peg is inside the bore).
    """
    c, s = _cos(psi), _sin(psi)
    if geometry == "edge":
        ox, oy = misalignment * c - dx, misalignment * s - dy
        rho = _sqrt(ox * ox + oy * oy)
        if _is_symbolic(rho):
            safe = ca.fmax(rho, 1e-300)
            return rho, ca.if_else(rho > 0, ox / safe, c), ca.if_else(rho > 0, oy / safe, s)
        with np.errstate(invalid="ignore", divide="ignore"):
            nx = np.where(rho > 0, ox / np.where(rho > 0, rho, 1.0), c)
            ny = np.where(rho > 0, oy / np.where(rho > 0, rho, 1.0), s)
        return rho, nx, ny
    if geometry == "paper":
        r_l = dx * c + dy * s
        r_t = -dx * s + dy * c
        return misalignment - (r_l - tangential_rise(r_t, radius)), c + 0 * r_l, s + 0 * r_l
    raise ValueError(f"geometry must be one of {GEOMETRIES}, got {geometry!r}")


def compat_depth_law(dx: Any, dy: Any, psi: Any, alpha: Any, radius: Any, misalignment: Any,
                     geometry: str) -> Any:
    """Insertion depth a lateral deflection allows on the chamfer face, (e − ρ)·tan α, m.

    Under ``"paper"`` this is :func:`compat_depth` (Eq. 4 with R(t) = R); under ``"edge"`` it
    is Eq. 4 with the instantaneous radius R(t) = e − Δr_l, i.e. (e − |e·u − d|)·tan α.
    """
    rho, _, _ = offset(dx, dy, psi, misalignment, radius, geometry)
    return (misalignment - rho) * _sin(alpha) / _cos(alpha)


def penetration(rho: Any, z: Any, alpha: Any, misalignment: Any, clearance: Any
                ) -> tuple[Any, Any]:
    """Normal penetration of the peg's edge into the chamfer-and-bore wedge, and the cone's share.

    Parameters
    ----------
    rho : m
        Remaining offset (see :func:`offset`).
    z : m
        Insertion depth below first contact.
    alpha, misalignment, clearance : rad, m, m
        α, e, and the radial clearance c between peg and bore.

    Returns
    -------
    p_cone, p_wall
        The cone's normal penetration (ρ − e + z/tan α)·sin α and the bore wall's ρ − c (m).
        The penetration is min(p_cone, p_wall); the face with the smaller value carries the
        contact. Negative values mean no contact.
    """
    p_cone = (rho - misalignment + z * _cos(alpha) / _sin(alpha)) * _sin(alpha)
    return p_cone, rho - clearance
