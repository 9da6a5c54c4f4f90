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
