"""Chamfer compatibility: projection form vs the paper's polar form, smoothness at the start."""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
import pytest

from solver.errors import SelfLockingChamfer
from solver.geometry import (
    compat_depth,
    compat_depth_law,
    compat_depth_polar,
    offset,
    penetration,
    tangential_rise,
)
from solver.params import Chamfer


def test_projection_form_equals_polar_form() -> None:
    rng = np.random.default_rng(7)
    dx, dy = rng.uniform(-5e-4, 5e-4, (2, 500))
    psi = rng.uniform(0, 2 * np.pi, 500)
    alpha, radius = math.radians(37.0), 4e-3
    for k in range(500):
        proj = compat_depth(dx[k], dy[k], psi[k], alpha, radius)
        polar = compat_depth_polar(dx[k], dy[k], psi[k], alpha, radius)
        assert proj == pytest.approx(float(polar), rel=1e-9, abs=1e-18)


def test_projection_form_is_smooth_at_rest() -> None:
    d = ca.SX.sym("d", 2)
    z = compat_depth(d[0], d[1], 0.7, math.radians(45.0), 5e-3)
    f = ca.Function("f", [d], [ca.jacobian(z, d), ca.hessian(z, d)[0]])
    jac, hess = (np.array(v) for v in f(np.zeros(2)))
    assert np.all(np.isfinite(jac)) and np.all(np.isfinite(hess))
    np.testing.assert_allclose(jac.ravel(), [math.cos(0.7), math.sin(0.7)], rtol=1e-12)
    # whereas the polar form's angle is undefined there
    with np.errstate(invalid="ignore"):
        phi_grad = ca.Function("g", [d], [ca.jacobian(ca.atan2(d[1], d[0]), d)])(np.zeros(2))
    assert not np.all(np.isfinite(np.array(phi_grad)))


def test_tangential_rise_does_not_cancel() -> None:
    r_t, radius = 1e-9, 5e-3
    assert tangential_rise(r_t, radius) == pytest.approx(r_t**2 / (2 * radius), rel=1e-12)


def test_lateral_factor_and_self_locking() -> None:
    ch = Chamfer(chamfer_angle=math.radians(45.0), friction=0.1)
    assert ch.lateral_factor == pytest.approx(math.sqrt(0.5) * 0.9)
    assert ch.end_depth == pytest.approx(4e-5)  # (e − c)·tan α with the 10 µm clearance
    assert ch.replace(clearance=0.0).end_depth == pytest.approx(5e-5)
    assert ch.replace(clearance=6e-5).end_depth == 0.0 and not ch.replace(clearance=6e-5).touches
    with pytest.raises(SelfLockingChamfer) as info:
        _ = Chamfer(chamfer_angle=math.radians(30.0), friction=0.6).lateral_factor
    assert info.value.field == "friction"
    assert "self-locking" in str(info.value)


def test_edge_law_against_brute_force_over_the_edge_circle() -> None:
    """The contact of a sharp-edged cylinder on a cone is its edge point farthest from the axis.

    Hole axis at the origin, peg axis at −o (o = e·u − d points from the peg axis to the hole
    axis). Over 10⁵ points of the peg's edge circle the largest distance from the hole axis is
    R + |o|; the inward cone normal there (horizontally) is o/|o|, the law's push direction; and
    the deepest z at which no edge point is inside the cone, r <= R + e − z/tan α, is the law's
    (e − |o|)·tan α.
    """
    rng = np.random.default_rng(11)
    theta = np.linspace(0.0, 2 * np.pi, 100_000, endpoint=False)
    alpha, radius, e = math.radians(40.0), 5e-3, 5e-5
    grid_error = radius * (1 - math.cos(math.pi / theta.size)) + 1e-16  # m, a priori
    for _ in range(50):
        dx, dy = rng.uniform(-8e-5, 8e-5, 2)
        psi = rng.uniform(0, 2 * np.pi)
        rho, nx, ny = offset(dx, dy, psi, e, radius, "edge")
        o = np.array([e * math.cos(psi) - dx, e * math.sin(psi) - dy])
        peg_axis = -o
        edge = peg_axis[:, None] + radius * np.stack([np.cos(theta), np.sin(theta)])
        r = np.hypot(edge[0], edge[1])
        k = int(np.argmax(r))
        assert 0 <= radius + np.linalg.norm(o) - r[k] <= grid_error
        assert rho == pytest.approx(np.linalg.norm(o), rel=1e-12)
        inward = -edge[:, k] / r[k]
        assert math.acos(min(1.0, float(inward @ [nx, ny]))) < 1e-4  # rad, the grid's spacing
        deepest = (radius + e - r.max()) * math.tan(alpha)
        law = compat_depth_law(dx, dy, psi, alpha, radius, e, "edge")
        assert 0 <= deepest - law <= grid_error * math.tan(alpha)


def test_the_two_laws_agree_while_the_transversal_deflection_is_small() -> None:
    """Within 1 % in depth while |Δr_t| < 0.05 (e − Δr_l) (the peg has moved: Δr_l >= 0.2 e)."""
    rng = np.random.default_rng(5)
    alpha, radius, e = math.radians(45.0), 5e-3, 5e-5
    for _ in range(2000):
        psi = rng.uniform(0, 2 * np.pi)
        r_l = rng.uniform(0.2, 0.999) * e
        r_t = rng.uniform(-0.05, 0.05) * (e - r_l)
        dx = r_l * math.cos(psi) - r_t * math.sin(psi)
        dy = r_l * math.sin(psi) + r_t * math.cos(psi)
        edge = compat_depth_law(dx, dy, psi, alpha, radius, e, "edge")
        paper = compat_depth_law(dx, dy, psi, alpha, radius, e, "paper")
        assert paper == pytest.approx(compat_depth(dx, dy, psi, alpha, radius), rel=1e-12)
        assert edge == pytest.approx(paper, rel=0.01)
    # and they part where the transversal deflection is comparable with the remaining error
    psi, r_l = 0.0, 0.8 * e
    dx, dy = r_l, e - r_l  # |Δr_t| = e − Δr_l
    gap = compat_depth_law(dx, dy, psi, alpha, radius, e, "paper") - \
        compat_depth_law(dx, dy, psi, alpha, radius, e, "edge")
    assert gap > 0.05 * compat_depth_law(dx, dy, psi, alpha, radius, e, "paper")


def test_wedge_penetration_is_continuous_through_the_corner() -> None:
    """Cone above Δz_end, wall below; at the corner both faces give the same force's limit."""
    alpha, e, c = math.radians(45.0), 5e-5, 1e-5
    rho = c + 3e-6  # 3 µm of radial overlap with the bore
    z_end = (e - c) * math.tan(alpha)
    zs = z_end + np.linspace(-5e-6, 2e-5, 2001)
    p_cone, p_wall = penetration(rho, zs, alpha, e, c)
    p = np.minimum(p_cone, p_wall)
    assert np.all(np.abs(np.diff(p)) < 1e-8)  # no jump
    assert np.all(np.diff(p) >= -1e-18)  # deeper never presses less with the overlap held
    assert p[0] == pytest.approx(p_cone[0]) and p[-1] == pytest.approx(3e-6)
    assert penetration(rho, z_end, alpha, e, c)[0] == pytest.approx(3e-6 * math.sin(alpha))
