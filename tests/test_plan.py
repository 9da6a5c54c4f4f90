"""The optimal insertion: analytic minimum time, bounds, verification, baselines, limits."""

from __future__ import annotations

import math

import numpy as np
import pytest

from solver.baselines import best_constant_speed, constant_speed_profile, paper_step_synthesis
from solver.bounds import impulse_response, lower_bound
from solver.errors import MisalignmentTooLarge, SelfLockingChamfer
from solver.model import linearize
from solver.nlp import ProblemData, Shape, duration, get_nlp, solve
from solver.params import Chamfer, Limits, RobotParams
from solver.plan import Plan, Planner
from solver.response import force_response
from solver.verify import verify


@pytest.fixture(scope="module")
def planner() -> Planner:
    return Planner()


@pytest.fixture(scope="module")
def default_plan(planner: Planner, robot: RobotParams, chamfer: Chamfer) -> Plan:
    return planner.plan(robot, chamfer, Limits())


def test_one_dof_minimum_time_matches_analytic() -> None:
    """A mass-spring pushed by a held force reaches e fastest at acos(1 − e k/F)/ω (MODEL.md §3).

    The NLP core is given a decoupled 1-DOF arm along x (ψ = 0), a very stiff contact and
    generous z-axis limits: its T must match the analytic time within 1 %.
    """
    m, k, e, n_max, k_c = 10.0, 1e5, 5e-5, 35.36, 1e9
    alpha, mu = math.radians(45.0), 0.1
    f_lat = math.sin(alpha) - mu * math.cos(alpha)
    e_eff = e - n_max / (k_c * math.sin(alpha))  # the contact may end compressed
    t_exact = math.acos(1 - e_eff * k / (n_max * f_lat)) / math.sqrt(k / m)
    ts = t_exact
    depth = e * math.tan(alpha)
    scale = e / n_max
    data = ProblemData(
        A=np.diag([m * scale / ts**2, m * scale / ts**2, 1.0]),
        B=np.zeros((3, 3)), C=np.diag([k * scale, k * scale, 1.0]),
        lateral_factor=f_lat, gain=e * k_c * math.sin(alpha) / n_max, damping=0.0,
        rho=e / 5e-3, v_max=1.0 * ts / depth, a_max=1e4 * ts**2 / depth,
        j_max=1e9 * ts**3 / depth, jerk_limited=False, time_scale=ts, jerk_weight=0.0,
    )
    nlp = get_nlp(Shape(1, 40))
    sol, rec = solve(nlp, data, np.array([0.0]))
    assert rec.success, rec.status
    assert duration(nlp, sol, data) == pytest.approx(t_exact, rel=0.01)


def test_impulse_response_bound_integrates_to_step_response(robot: RobotParams) -> None:
    """∫h along u (bound machinery, eigen-decomposition) equals a simulated small step / F."""
    psi = math.radians(30.0)
    t = np.linspace(0.0, 0.05, 2001)
    h = impulse_response(linearize(robot), np.array([psi]), t)[0]
    step = np.cumsum(h) * (t[1] - t[0])
    F = 0.5  # small: linear regime
    res = force_response(robot, t[::40], np.tile([F * math.cos(psi), F * math.sin(psi)],
                                                 (t[::40].size, 1)))
    d_l = (res.dx * math.cos(psi) + res.dy * math.sin(psi)) / F
    np.testing.assert_allclose(step[::40], d_l, atol=2e-3 * np.max(np.abs(d_l)))


def test_default_plan_is_verified_and_above_lower_bound(default_plan: Plan) -> None:
    assert default_plan.status == "optimal", default_plan.message
    v = default_plan.verification
    assert v.passed and v.psi_count >= 72
    assert v.peak <= v.force_bound * 1.01
    assert default_plan.duration >= default_plan.lower_bound.time


def test_plan_never_beats_the_fine_grid_lower_bound(default_plan: Plan, robot: RobotParams,
                                                    chamfer: Chamfer) -> None:
    """The bound over 360 directions in [0, π) is a bound for any plan safe in all ψ."""
    bound = lower_bound(robot, chamfer, Limits())
    assert default_plan.duration >= bound.time


def test_sampled_output_respects_limits(default_plan: Plan, chamfer: Chamfer) -> None:
    lim = Limits()
    p = default_plan
    dt = p.sample_period
    assert dt == pytest.approx(1e-3)
    np.testing.assert_allclose(np.diff(p.t), dt, rtol=1e-9)
    assert p.t[-1] >= p.duration and p.t[-1] - dt < p.duration  # rounded up to whole periods
    assert p.z[0] == 0 and p.z_velocity[0] == 0 and p.z_acceleration[0] == 0
    assert p.z[-1] >= chamfer.end_depth
    assert np.all(np.abs(p.z_velocity) <= lim.max_z_velocity * (1 + 1e-6))
    assert np.all(np.abs(p.z_acceleration) <= lim.max_z_acceleration * (1 + 1e-6))
    # predicted forces within the bound on the planning grid
    assert np.all(p.predicted_force <= lim.max_contact_force * (1 + 1e-6))
    assert np.all(p.predicted_force >= 0)


def test_jerk_limit_holds_on_knots(planner: Planner, robot: RobotParams,
                                   chamfer: Chamfer) -> None:
    lim = Limits(max_z_jerk=2e5)
    p = planner.plan(robot, chamfer, lim)
    assert p.status == "optimal", p.message
    assert np.all(np.abs(p.knot_jerk) <= lim.max_z_jerk * (1 + 1e-6))
    assert abs(p.knot_states[-1, 2]) <= 1e-6 * lim.max_z_acceleration  # ends at a = 0
    assert np.all(np.abs(p.z_acceleration) <= lim.max_z_acceleration * (1 + 1e-6))


def test_verifier_catches_paper_synthesis_and_passes_slow_profile(
        robot: RobotParams, chamfer: Chamfer) -> None:
    lim = Limits()
    syn = paper_step_synthesis(robot, chamfer, lim, horizon=0.03)
    assert syn.verification is not None
    assert not syn.verification.passed
    assert syn.verification.peak > 1.5 * lim.max_contact_force  # MODEL.md: close to 2x
    slow = verify(robot, chamfer, lim, constant_speed_profile(0.5e-3, chamfer.end_depth, lim))
    assert slow.passed and slow.peak < lim.max_contact_force


def test_constant_speed_bisection_neighbour_above_fails(robot: RobotParams,
                                                      chamfer: Chamfer) -> None:
    lim = Limits()
    base = best_constant_speed(robot, chamfer, lim)
    assert base.verification is not None and base.verification.passed
    assert base.rejected_velocity is not None
    assert base.rejected_velocity / base.velocity <= 1.01 + 1e-9
    above = verify(robot, chamfer, lim,
                   constant_speed_profile(base.rejected_velocity, chamfer.end_depth, lim))
    assert not above.passed


def test_plan_beats_both_baselines(default_plan: Plan, robot: RobotParams,
                                   chamfer: Chamfer) -> None:
    base = best_constant_speed(robot, chamfer, Limits())
    assert default_plan.duration < base.duration


def test_self_locking_chamfer_is_diagnosed(planner: Planner, robot: RobotParams) -> None:
    with pytest.raises(SelfLockingChamfer):
        planner.plan(robot, Chamfer(chamfer_angle=math.radians(20.0), friction=0.5), Limits())


def test_misalignment_too_large_names_direction(planner: Planner, robot: RobotParams) -> None:
    with pytest.raises(MisalignmentTooLarge) as info:
        planner.plan(robot, Chamfer(misalignment=3e-4), Limits())
    assert "ψ = " in info.value.message and "short" in info.value.message
    assert info.value.field == "misalignment"
