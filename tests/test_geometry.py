"""Chamfer compatibility: projection form vs the paper's polar form, smoothness at the start."""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
import pytest

from solver.errors import SelfLockingChamfer
from solver.geometry import compat_depth, compat_depth_polar, tangential_rise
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
    assert ch.end_depth == pytest.approx(5e-5)
    with pytest.raises(SelfLockingChamfer) as info:
        _ = Chamfer(chamfer_angle=math.radians(30.0), friction=0.6).lateral_factor
    assert info.value.field == "friction"
    assert "self-locking" in str(info.value)
