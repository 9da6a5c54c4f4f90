"""The planning model (solver.planning_model): analytic cases, its sensitivities, the verifier."""

from __future__ import annotations

import math

import numpy as np
import pytest

from solver.axis import at_rest, run_to_rest
from solver.bounds import hand_space
from solver.errors import InvalidParameter
from solver.model import linearize
from solver.params import Chamfer, Limits, RobotParams, ibm7545
from solver.planning_model import PlanningModel, Prediction, discretise, expm, sample_maps
from solver.verify import force_histories

PERIOD = 1e-3


def _steps(n: int, acceleration_periods: int, speed: float) -> np.ndarray:
    """Jerk per period (m/s³): up to ``speed`` in 2·``acceleration_periods`` periods, held."""
    jerk = np.zeros(n)
    k = acceleration_periods
    j = speed / (k * PERIOD) ** 2
    jerk[:k], jerk[k:2 * k] = j, -j
    return jerk


def test_expm_matches_a_rotation_and_an_eigendecomposition() -> None:
    w = 7.3
    rot = expm(np.array([[0.0, w], [-w, 0.0]]))  # scaled and squared: norm 7.3
    np.testing.assert_allclose(rot, [[math.cos(w), math.sin(w)], [-math.sin(w), math.cos(w)]],
                               rtol=0, atol=1e-13)
    rng = np.random.default_rng(3)
    a = rng.normal(size=(6, 6))
    lam, v = np.linalg.eig(a)
    ref = np.real(v @ np.diag(np.exp(lam)) @ np.linalg.inv(v))
    np.testing.assert_allclose(expm(a), ref, rtol=1e-11, atol=1e-11)
    with pytest.raises(InvalidParameter):
        expm(np.ones((2, 3)))


def test_constant_force_response_is_the_modal_spring_mass_answer() -> None:
    """From rest under a constant force F, undamped: y(t) = Σ φᵢ φᵢᵀ F (1 − cos ωᵢt) / ωᵢ²
    (mass-normalised modes of M_H, K_H), each a 1-DOF spring-mass step response. The exact
    discretisation must reproduce it to round-off at every step, whatever the step."""
    lin = linearize(ibm7545())
    M, _, K = hand_space(lin)
    L = np.linalg.cholesky(M)
    Li = np.linalg.inv(L)
    w2, u = np.linalg.eigh(Li @ K @ Li.T)
    phi = Li.T @ u  # φᵀ M φ = I
    F = np.array([20.0, -12.0])
    h = 3.7e-4
    arm = discretise(lin, h)
    x = np.zeros(6)
    for n in range(1, 400):
        x = arm.phi @ x + (arm.gamma0 + arm.gamma1) @ F
        t = n * h
        modal = phi.T @ np.r_[F, 0.0]
        y = phi @ (modal * (1 - np.cos(np.sqrt(w2) * t)) / w2)
        yd = phi @ (modal * np.sin(np.sqrt(w2) * t) / np.sqrt(w2))
        np.testing.assert_allclose(x[:3], y, rtol=1e-9, atol=1e-12 * np.abs(y).max())
        np.testing.assert_allclose(x[3:], yd, rtol=1e-9, atol=1e-12 * np.abs(yd).max())


def test_static_deflection_is_the_compliance_and_free_motion_keeps_its_energy() -> None:
    lin = linearize(ibm7545())
    arm = discretise(lin, 2.5e-4)
    F = np.array([10.0, 25.0])
    # fixed point of x = Φx + (Γ₀ + Γ₁)F: the static deflection, C·F on the lateral axes
    static = np.linalg.solve(np.eye(6) - arm.phi, (arm.gamma0 + arm.gamma1) @ F)
    np.testing.assert_allclose(static[:2], lin.compliance @ F, rtol=1e-9)
    np.testing.assert_allclose(static[3:], 0.0, atol=1e-12)
    # no damping, no force: ½ẏᵀM_Hẏ + ½yᵀK_Hy is conserved step by step
    x = np.r_[1e-4, -5e-5, 1e-3, 0.02, 0.01, -0.3]

    def energy(s: np.ndarray) -> float:
        return 0.5 * s[3:] @ arm.mass @ s[3:] + 0.5 * s[:3] @ arm.stiffness @ s[:3]

    e0 = energy(x)
    for _ in range(2000):
        x = arm.phi @ x
    assert energy(x) == pytest.approx(e0, rel=1e-10)


def test_damping_takes_out_what_it_dissipates() -> None:
    """With joint damping the free arm's energy falls by ∫ ẏᵀ D_H ẏ dt over each step
    (trapezoidal rule, O(h³)), and never rises."""
    robot = ibm7545().replace(joint_damping=(10.0, 1.5, 0.04))
    lin = linearize(robot)
    _, D, _ = hand_space(lin)
    h = 2.5e-5
    arm = discretise(lin, h)
    x = np.r_[1e-4, -5e-5, 1e-3, 0.02, 0.01, -0.3]

    def energy(s: np.ndarray) -> float:
        return 0.5 * s[3:] @ arm.mass @ s[3:] + 0.5 * s[:3] @ arm.stiffness @ s[:3]

    for _ in range(400):
        nxt = arm.phi @ x
        loss = energy(x) - energy(nxt)
        dissipated = 0.5 * h * (x[3:] @ D @ x[3:] + nxt[3:] @ D @ nxt[3:])
        assert loss >= 0
        assert loss == pytest.approx(dissipated, rel=1e-3)
        x = nxt


def _matches_differences(pred: Prediction, up: Prediction, down: Prediction, step: float,
                         k: int) -> None:
    """pred's sensitivities to variable k against central differences over ±step."""
    assert pred.d_normal is not None and pred.d_energy is not None
    fd = (up.normal - down.normal) / (2 * step)
    scale = np.abs(pred.d_normal[:, :, k]).max()
    assert scale > 0
    # a node at a kink of the law (contact starts, the corner) has one-sided slopes
    close = np.abs(fd - pred.d_normal[:, :, k]) <= 1e-4 * scale
    assert close.mean() > 0.99, (k, close.mean())
    fd_e = (up.energy - down.energy) / (2 * step)
    np.testing.assert_allclose(pred.d_energy[:, k], fd_e, rtol=1e-4,
                               atol=1e-6 * np.abs(fd_e).max())


def test_sensitivities_equal_finite_differences() -> None:
    model = PlanningModel(ibm7545(), Chamfer(), PERIOD)
    jerk = _steps(30, 2, 1.2e-3)
    psi = np.array([0.0, 0.7, 2.1])
    pred = model.simulate(jerk, psi, sensitivities=True)
    assert pred.d_normal is not None and pred.d_energy is not None
    assert pred.normal.max() > 20.0  # in contact: the derivatives are not trivially zero
    for k in (0, 3, 11):
        step = 1e-6 * max(1.0, abs(jerk[k]))
        up, down = jerk.copy(), jerk.copy()
        up[k] += step
        down[k] -= step
        _matches_differences(pred, model.simulate(up, psi), model.simulate(down, psi), step,
                             k)


def test_sensitivities_to_the_samples_equal_finite_differences() -> None:
    """The quintic Hermite through samples that no cubic per period passes through (each
    sample's rate and acceleration moved off the cubic's): the chained sensitivities to
    every sample value against central differences."""
    model = PlanningModel(ibm7545(), Chamfer(), PERIOD)
    samples = sample_maps(30, PERIOD) @ _steps(30, 2, 1.2e-3)
    rng = np.random.default_rng(7)
    samples[1:, 1] *= 1 + 0.1 * rng.standard_normal(30)
    samples[1:, 2] += 0.2 * rng.standard_normal(30)
    psi = np.array([0.0, 0.7, 2.1])
    basis = np.zeros((31, 3, 90))
    for k in range(30):
        basis[k + 1, :, 3 * k:3 * k + 3] = np.eye(3)
    pred = model.simulate_samples(samples, psi, basis=basis)
    assert pred.d_normal is not None and pred.d_energy is not None
    assert pred.normal.max() > 20.0
    for var in (0, 4, 17, 35, 89):
        p, c = divmod(var, 3)
        step = 1e-6 * max(1.0, abs(samples[p + 1, c])) * (1e-4, 1e-2, 1.0)[c]
        up, down = samples.copy(), samples.copy()
        up[p + 1, c] += step
        down[p + 1, c] -= step
        _matches_differences(pred, model.simulate_samples(up, psi),
                             model.simulate_samples(down, psi), step, var)


def test_the_quintic_between_samples_follows_the_nonlinear_verifier() -> None:
    """Samples no cubic per period passes through (the rates and accelerations of a cubic
    motion's samples moved off it): the model's forces along their quintic Hermite against
    the verifier's nonlinear arm driven by the same Profile, within a few per cent of the
    bound, as for a cubic (test_the_linear_model_follows_the_nonlinear_verifier)."""
    from solver.axis import Motion

    robot, chamfer, limits = ibm7545(), Chamfer(), Limits()
    model = PlanningModel(robot, chamfer, PERIOD)
    n = 60
    samples = sample_maps(n, PERIOD) @ _steps(n, 2, 0.8e-3)
    k = np.arange(1, n + 1)
    samples[1:, 1] *= 1 + 0.08 * np.sin(k / 3.0)
    samples[1:, 2] += 0.3 * np.cos(k / 2.0)
    samples[-1, 2] = 0.0
    psi = np.array([0.0, math.radians(32.0), math.radians(100.0)])
    pred = model.simulate_samples(samples, psi)
    knots = np.arange(n + 1) * PERIOD
    motion = Motion(knots, samples, np.diff(samples[:, 2]) / PERIOD, n)
    seated = run_to_rest(motion, chamfer.insertion_depth, limits.max_z_velocity,
                         limits.max_z_acceleration, limits.max_z_acceleration / PERIOD)
    hist = force_histories(robot, chamfer, limits, seated.profile(), psi)
    inside = (hist.t > 0) & (hist.t <= knots[-1])
    bound = limits.max_contact_force
    for i in range(psi.size):
        ref = hist.normal[i, inside]
        ours = np.interp(hist.t[inside], pred.t, pred.normal[i])
        assert ref.max() > 0.3 * bound  # in contact: a comparison of something
        assert np.max(np.abs(ours - ref)) < 0.06 * bound, (i, np.max(np.abs(ours - ref)))
        assert pred.peak()[i] == pytest.approx(ref.max(), rel=0.05)


@pytest.mark.slow  # compiles a second period function (Q = 12), ~18 s
def test_halving_the_substep_moves_the_peak_by_little() -> None:
    robot, chamfer = ibm7545(), Chamfer()
    psi = np.linspace(0, math.pi, 8, endpoint=False)
    coarse = PlanningModel(robot, chamfer, PERIOD)
    fine = PlanningModel(robot, chamfer, PERIOD, substep_count=2 * coarse.q)
    jerk = _steps(40, 2, 1.0e-3)
    a, b = coarse.simulate(jerk, psi), fine.simulate(jerk, psi)
    np.testing.assert_allclose(a.peak(), b.peak(), rtol=2e-3)
    np.testing.assert_allclose(a.energy, b.energy, rtol=5e-3)


def test_the_linear_model_follows_the_nonlinear_verifier() -> None:
    """The same z(t) through the verifier's nonlinear arm (cvodes): forces within a few per
    cent of the bound along the chamfer, where the two share the law and differ by the arm's
    second-order kinematics only."""
    robot, chamfer, limits = ibm7545(), Chamfer(), Limits()
    model = PlanningModel(robot, chamfer, PERIOD)
    jerk = _steps(60, 2, 0.8e-3)
    psi = np.array([0.0, math.radians(32.0), math.radians(100.0)])
    pred = model.simulate(jerk, psi)
    motion = at_rest().then([(PERIOD, float(j)) for j in jerk])
    seated = run_to_rest(motion, chamfer.insertion_depth, limits.max_z_velocity,
                         limits.max_z_acceleration, limits.max_z_acceleration / PERIOD)
    hist = force_histories(robot, chamfer, limits, seated.profile(), psi)
    end = motion.duration
    inside = (hist.t > 0) & (hist.t <= end)
    for i in range(psi.size):
        ref = hist.normal[i, inside]
        ours = np.interp(hist.t[inside], pred.t, pred.normal[i])
        bound = limits.max_contact_force
        assert np.max(np.abs(ours - ref)) < 0.06 * bound, (i, np.max(np.abs(ours - ref)))
        assert pred.peak()[i] == pytest.approx(ref.max(), rel=0.05)


def test_bad_arguments_are_named() -> None:
    model = PlanningModel(ibm7545(), Chamfer(), PERIOD)
    with pytest.raises(InvalidParameter) as err:
        model.simulate(np.zeros(5), np.zeros((2, 2)))
    assert err.value.field == "psi"
    with pytest.raises(InvalidParameter) as err:
        model.simulate(np.array([1.0, math.nan]), np.zeros(2))
    assert err.value.field == "jerk"
    with pytest.raises(InvalidParameter) as err:
        PlanningModel(ibm7545(), Chamfer(), PERIOD, substep_count=0)
    assert err.value.field == "substep_count"
    robot: RobotParams = ibm7545()
    with pytest.raises(InvalidParameter) as err:
        PlanningModel(robot, Chamfer(), 0.1)  # 0.1 s periods would need hundreds of sub-steps
    assert err.value.field == "sample_period"
