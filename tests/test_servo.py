"""The servo-sample planner (solver.servo, ``method="servo"``): known answers and invariants."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from solver.axis import effective_jerk
from solver.bounds import kinematic_time
from solver.constants import (
    PLAN_EXCHANGE_MIN_GAP,
    PLAN_MAX_EXCHANGES,
    SERVO_ENERGY_TOLERANCE,
    SERVO_ROW_TOLERANCE,
)
from solver.errors import InvalidParameter
from solver.params import Chamfer, Limits, RobotParams
from solver.plan import Planner, _angle_distances, energy_cap
from solver.planning_model import PlanningModel
from solver.servo import (
    ZLimits,
    deepest,
    dilated_start,
    fewest_periods,
    rest_to_speed,
)

PERIOD = 1e-3
PSI = np.arange(16) * math.pi / 16


def _axis(limits: Limits) -> ZLimits:
    a = limits.max_z_acceleration
    return ZLimits(limits.max_z_velocity, a, effective_jerk(limits.max_z_jerk, a, PERIOD))


def test_starts_end_at_the_depth_they_are_given_and_bad_input_is_named() -> None:
    depth = 4e-5
    cold = rest_to_speed(20, PERIOD, depth)
    assert cold.shape == (21, 3)
    assert cold[-1, 0] == pytest.approx(depth, rel=1e-12)
    np.testing.assert_array_equal(cold[0], 0.0)
    for n in (14, 20, 31):
        start = dilated_start(cold, n, PERIOD, depth)
        assert start.shape == (n + 1, 3)
        assert start[-1, 0] == pytest.approx(depth, rel=1e-12)
        # the same path in n periods: speed at the end scaled by the time ratio
        assert start[-1, 1] == pytest.approx(cold[-1, 1] * 20 / n, rel=1e-9)
    with pytest.raises(InvalidParameter) as err:
        rest_to_speed(2, PERIOD, depth)
    assert err.value.field == "periods"
    with pytest.raises(InvalidParameter) as err:
        dilated_start(np.zeros((2, 2)), 5, PERIOD, depth)
    assert err.value.field == "samples"


def test_with_bound_and_caps_out_of_reach_the_fewest_periods_are_the_z_axis_own_minimum(
        robot: RobotParams, chamfer: Chamfer) -> None:
    """Force bound and caps out of reach: only the z axis limits the motion, and the fewest
    whole periods to the corner bracket the axis's own minimum time (solver.bounds), which
    ends at rest (z̈ = 0 at the end costs at most the periods it takes to ramp it down)."""
    a = 0.5  # m/s²: a slow axis, so that the minimum spans many periods
    limits = Limits(max_z_acceleration=a, max_z_jerk=a / PERIOD)
    model = PlanningModel(robot, chamfer, PERIOD)
    corner = chamfer.checked_corner(limits.max_contact_force)
    sol, iterations, _ = fewest_periods(model, PSI, corner, 1e9, np.full(PSI.size, 1e9),
                                        _axis(limits), 30)
    t_min = kinematic_time(corner, limits)
    assert sol.reached and sol.violation == 0
    assert t_min <= sol.periods * PERIOD <= t_min + 2 * PERIOD
    states = sol.samples
    assert np.all(np.abs(states[:, 2]) <= a * (1 + 1e-4))
    assert abs(states[-1, 2]) <= a * 1e-4  # the horizon ends without acceleration
    assert np.all(states[:, 1] >= -limits.max_z_velocity * 1e-4)
    # the quintic the cell runs between the samples keeps the limits too, not only the samples
    from solver.profile import Profile

    knots = np.arange(sol.periods + 1) * PERIOD
    t = np.linspace(0.0, knots[-1], 200 * sol.periods + 1)
    _, zd, zdd = Profile(knots, states[:, 0], states[:, 1], states[:, 2]).evaluate(t)
    assert np.max(np.abs(zdd)) <= a * (1 + 1e-4)
    assert np.max(zd) <= limits.max_z_velocity * (1 + 1e-4)
    # the jerk as the execution contract states it: z̈ changes by at most j·P per period
    assert np.max(np.abs(np.diff(states[:, 2]))) <= a * (1 + 1e-4)
    assert iterations > 0


def test_the_polish_crosses_the_target_sooner_and_no_sooner_than_the_axis_allows(
        robot: RobotParams, chamfer: Chamfer) -> None:
    """Bound and caps out of reach on a slow axis: polishing the fewest periods' motion
    toward half the corner still ends at the corner, crosses the half sooner than before,
    and no sooner than |z̈| <= a_max from rest allows (√(2d/a)); a target outside (0, corner)
    is refused, naming it."""
    from solver.profile import Profile
    from solver.servo import polish

    a = 0.5
    limits = Limits(max_z_acceleration=a, max_z_jerk=a / PERIOD)
    model = PlanningModel(robot, chamfer, PERIOD)
    corner = chamfer.checked_corner(limits.max_contact_force)
    caps = np.full(PSI.size, 1e9)
    sol, _, _ = fewest_periods(model, PSI, corner, 1e9, caps, _axis(limits), 30)
    target = 0.5 * corner

    def crossing(samples: np.ndarray) -> float:
        knots = np.arange(samples.shape[0]) * PERIOD
        t = Profile(knots, samples[:, 0], samples[:, 1], samples[:, 2]).crossing_time(target)
        assert t is not None
        return t

    out, iterations, _ = polish(model, PSI, sol, corner, 1e9, caps, _axis(limits), target)
    assert out.reached and out.samples[-1, 0] == pytest.approx(corner, rel=1e-4)
    # the fewest periods' motion was not shaped for the half: the polish crosses it sooner
    # (measured 9.386 -> 9.355 ms), never sooner than the acceleration limit allows (9.107)
    assert crossing(out.samples) < crossing(sol.samples)
    assert crossing(out.samples) >= math.sqrt(2 * target / a) * (1 - 1e-6)
    assert iterations > 0
    with pytest.raises(InvalidParameter) as err:
        polish(model, PSI, sol, corner, 1e9, caps, _axis(limits), corner)
    assert err.value.field == "target"


def test_the_deepest_motion_keeps_every_row_in_an_independent_simulation(
        robot: RobotParams, chamfer: Chamfer) -> None:
    limits = Limits()
    model = PlanningModel(robot, chamfer, PERIOD)
    corner = chamfer.checked_corner(limits.max_contact_force)
    bound = limits.max_contact_force
    caps = energy_cap(robot, chamfer, bound, PSI, 0.12, 1.0) * chamfer.misalignment
    sol = deepest(model, PSI, rest_to_speed(26, PERIOD, corner), corner, bound, caps,
                  _axis(limits))
    assert sol.reached
    again = model.simulate_samples(sol.samples, PSI)  # without sensitivities: another call
    # the model's rows hold to the solver's stated tolerances (the lateral force jumps at the
    # cone/wall switch: solver.constants.SERVO_ROW_TOLERANCE, SERVO_ENERGY_TOLERANCE), the
    # axis rows strictly
    assert float(again.normal.max()) <= bound * (1 + SERVO_ROW_TOLERANCE)
    assert np.all(again.energy <= caps * (1 + SERVO_ENERGY_TOLERANCE))
    states = sol.samples
    assert np.all(states[:, 1] >= -limits.max_z_velocity * 1e-4)
    assert states[-1, 0] == pytest.approx(corner, rel=1e-4)
    assert abs(states[-1, 2]) <= limits.max_z_acceleration * 1e-4
    # 8 periods are too few under this bound (the lower bound on T is 6.9 ms, the fewest
    # periods 26): the solve says so, and its prediction shows why
    short = deepest(model, PSI, rest_to_speed(8, PERIOD, corner), corner, bound, caps,
                    _axis(limits))
    assert not short.reached
    over = max(float(short.prediction.normal.max()) / bound - SERVO_ROW_TOLERANCE,
               float(np.max(short.prediction.energy / caps)) - SERVO_ENERGY_TOLERANCE)
    assert short.depth < corner * (1 - 1e-4) or over > 1
    with pytest.raises(InvalidParameter) as err:
        deepest(model, PSI, rest_to_speed(8, PERIOD, corner), corner, -1.0, caps,
                _axis(limits))
    assert err.value.field == "force_bound"


def test_a_servo_plan_is_verified_on_its_servo_grid_and_agrees_with_the_nlp(
        robot: RobotParams, chamfer: Chamfer, planner: Planner) -> None:
    limits = Limits()
    fresh = Planner()
    plan = fresh.plan(robot, chamfer, limits, method="servo")
    assert plan.status == "optimal", plan.message
    assert plan.solver.name.startswith("servo")
    v = plan.verification
    assert v.passed and v.peak <= v.limit and v.bore_bound <= v.limit
    # the horizon's knots are the servo samples, and the samples are the motion itself
    knots = plan.motion.knots
    horizon = knots[knots <= plan.duration + PERIOD]
    assert np.allclose(horizon / PERIOD, np.round(horizon / PERIOD), atol=1e-9)
    z, zd, zdd = plan.motion.evaluate(plan.t)
    assert np.allclose(z, plan.z) and np.allclose(zd, plan.z_velocity)
    assert np.allclose(zdd, plan.z_acceleration)
    assert np.all(np.abs(plan.z_velocity) <= limits.max_z_velocity * (1 + 1e-9))
    assert np.all(np.abs(plan.z_acceleration) <= limits.max_z_acceleration * (1 + 1e-4))
    # the 16 planning directions and any the loop exchanged in where the verifier found worse
    assert 16 <= plan.predicted_psi.size <= 16 + PLAN_MAX_EXCHANGES
    assert plan.predicted_force.shape == (plan.predicted_psi.size, plan.t.size)
    # two planners on two models (the NLP on its smoothed law, the servo samples on the
    # exactly discretised arm): the servo plan, which searches the very motions the cell
    # runs, is no slower than the NLP's by more than a period, and above the lower bound
    nlp = planner.plan(robot, chamfer, limits)
    assert nlp.status == "optimal"
    assert plan.lower_bound.time <= plan.duration <= nlp.duration + PERIOD
    # a neighbour starts from the remembered jerks (and says so), and is verified the same way
    assert ", cold" in plan.solver.message
    near = fresh.plan(robot.replace(joint_stiffness=(2.1e4, 1e4, 150.0)), chamfer, limits,
                      method="servo")
    assert near.status == "optimal", near.message
    assert "from a remembered neighbour" in near.solver.message
    # the directions it inherits and adds stay bounded: exchanges count against the grid
    assert 16 <= near.predicted_psi.size <= 16 + PLAN_MAX_EXCHANGES
    assert abs(near.duration - plan.duration) <= 1.5 * PERIOD


def test_a_worst_direction_beside_a_planning_one_moves_it_there(
        robot: RobotParams, chamfer: Chamfer) -> None:
    """The servo loop's repair of a verdict's worst direction (solver.plan._direction_repair),
    on a real verification with its peak set over the limit: 0.3° beside a planning
    direction (the edge law's cusp at the corner, where the default arm x1.05 once came back
    the same three times from a tightening) moves that direction onto it; 3° away adds a
    direction; within the verifier's resolution, or after PLAN_MAX_EXCHANGES moves, neither
    (a tighter bound). A bore failure is never moved. (The end-to-end plan of that neighbour,
    below, rides one path of a method whose path changes with rounding: joint stiffnesses
    1e-12 apart gave T 22.650-22.686 ms by different repairs.)"""
    from dataclasses import replace

    from solver.baselines import constant_speed_profile
    from solver.plan import Attempt, _direction_repair, _redirected
    from solver.verify import verify

    limits = Limits()
    ver = verify(robot, chamfer, limits, constant_speed_profile(1e-3, chamfer, limits),
                 grid_only=True)
    psi = np.linspace(0.0, math.pi, 16, endpoint=False)
    over = replace(ver, peak=1.02 * ver.limit)

    def beside(degrees: float, verdict: object = over) -> object:
        return replace(verdict, worst_psi=psi[3] + math.pi + math.radians(degrees),
                       bore_worst_psi=psi[3] + math.radians(degrees))

    action, worst, nearest = _direction_repair(beside(0.3), psi, 16, [])
    assert (action, nearest) == ("move", 3)
    assert worst == pytest.approx(psi[3] + math.radians(0.3), abs=1e-12)  # modulo π
    assert _direction_repair(beside(-0.3), psi, 16, [])[0] == "move"
    assert _direction_repair(beside(3.0), psi, 16, [])[0] == "exchange"
    assert _direction_repair(beside(3.0), psi, 16 - PLAN_MAX_EXCHANGES, [])[0] is None
    assert _direction_repair(beside(0.05), psi, 16, [])[0] is None  # on it already
    moved = [Attempt((), 1.0, 0.02, 36.0, 0.0, "move")] * PLAN_MAX_EXCHANGES
    assert _direction_repair(beside(0.3), psi, 16, moved)[0] is None
    assert _direction_repair(beside(0.3), psi, 16, moved[1:])[0] == "move"
    # the peak within the limit: the bore's worst direction is exchanged, never moved
    bore = replace(ver, peak=0.9 * ver.limit)
    assert _direction_repair(beside(3.0, bore), psi, 16, [])[0] == "exchange"
    assert _direction_repair(beside(0.3, bore), psi, 16, [])[0] is None
    aliased = replace(beside(3.0, bore), bore_worst_psi=psi[3] + math.pi + math.radians(3.0))
    action, worst_bore, _ = _direction_repair(aliased, psi, 16, [])
    assert action == "exchange"  # ψ + π is ψ, for the bore too
    assert worst_bore == pytest.approx(psi[3] + math.radians(3.0), abs=1e-12)
    assert ver.peak <= ver.limit  # the verdict replaced above is a real, passing one
    # and what the loop does with them: a move keeps the count and lands on the worst one
    moved_psi = _redirected(psi, "move", worst, nearest)
    assert moved_psi.size == psi.size and np.any(np.abs(moved_psi - worst) < 1e-15)
    assert not np.any(np.abs(moved_psi - psi[3]) < 1e-15)
    np.testing.assert_array_equal(np.delete(moved_psi, 3), np.delete(psi, 3))
    added = _redirected(psi, "exchange", psi[3] + 0.05, 3)
    assert added.size == psi.size + 1 and np.all(np.diff(added) > 0)
    assert set(psi) <= set(added)


def test_the_default_arms_stiffer_neighbour_moves_a_planning_direction(
        robot: RobotParams, chamfer: Chamfer) -> None:
    """The default arm with every joint 1.05x stiffer, from the default's servo plan: its
    verified peak is over the bound on a steep maximum over ψ (the edge law's cusp at the
    corner) 0.3° beside a planning direction that the exchange put there. Tightened from that
    direction's flank, the plan came back the same three times (T 22.633, 22.634, 22.634 ms,
    the peak 36.2 N each time); the planning direction moves onto the worst one instead, and
    the next plan is verified. (This path depends on rounding: the repair rule itself is
    tested above on a real verification.)"""
    limits = Limits()
    planner = Planner()
    assert planner.plan(robot, chamfer, limits, method="servo").status == "optimal"
    stiffer = robot.replace(joint_stiffness=tuple(1.05 * k for k in robot.joint_stiffness))
    plan = planner.plan(stiffer, chamfer, limits, method="servo")
    assert plan.status == "optimal", plan.message
    actions = [a.action for a in plan.attempts]
    assert "move" in actions and "tighten" not in actions
    assert "exchange" in actions[:actions.index("move")]  # the exchange put it there
    for before, after in itertools.pairwise(plan.attempts):
        if before.action == "move":
            worst = before.worst_psi % math.pi
            assert min(abs(worst - x) for x in after.psi) < 1e-12
            assert len(after.psi) == len(before.psi)  # moved, not added
            assert _angle_distances(worst, np.array(before.psi)).min() <= PLAN_EXCHANGE_MIN_GAP


def test_a_motions_crossing_time_is_exact_and_takes_pieces_shorter_than_a_servo_runs() -> None:
    """Motion.crossing_time bisects the exact cubics: it equals Profile's where a Profile
    exists, and answers where the run to rest leaves a piece a Profile refuses (a ramp of
    1 µs: what made a servo plan's assembly fail)."""
    from solver.axis import at_rest, run_to_rest

    smooth = run_to_rest(at_rest().then([(0.002, 20.0), (0.002, -20.0)]), 0.01, 0.05, 50,
                         5e4)
    assert smooth.crossing_time(4e-5) == pytest.approx(
        smooth.profile().crossing_time(4e-5), abs=1e-12)
    tiny = run_to_rest(at_rest().then([(0.01, 5.0)]), 0.01, 0.05, 50, 5e4)
    with pytest.raises(InvalidParameter):
        tiny.profile()
    t = tiny.crossing_time(4e-5)
    assert t is not None
    assert tiny.evaluate(np.array([t]))[0][0] == pytest.approx(4e-5, rel=1e-9)
    assert tiny.crossing_time(1.0) is None


def test_bernstein_rows_hold_the_quintic_between_the_samples() -> None:
    """hermite_bernstein: on a constant-jerk cubic the jerk's coefficients are that jerk and
    z̈'s are its values at thirds of the period (a linear function's Bernstein coefficients);
    on random quintics every derivative lies in the hull of its coefficients, whose first and
    last are the samples' own values."""
    from solver.profile import Profile
    from solver.servo import hermite_bernstein

    bv, ba, bj = hermite_bernstein(PERIOD)
    z0, v0, a0, j = 1e-6, 2e-3, 3.0, -4e3
    p = PERIOD
    s = np.array([z0, v0, a0, z0 + v0 * p + a0 * p**2 / 2 + j * p**3 / 6,
                  v0 + a0 * p + j * p**2 / 2, a0 + j * p])
    np.testing.assert_allclose(bj @ s, j, rtol=1e-9)
    np.testing.assert_allclose(ba @ s, a0 + j * p * np.arange(4) / 3, rtol=1e-9)
    rng = np.random.default_rng(5)
    t = np.linspace(0.0, PERIOD, 2001)
    for _ in range(20):
        s = rng.normal(size=6) * np.array([1e-5, 1e-2, 10.0, 1e-5, 1e-2, 10.0])
        _, v, a = Profile(np.array([0.0, PERIOD]), np.array([0.0, s[3] - s[0]]),
                          s[[1, 4]], s[[2, 5]]).evaluate(t)
        for rows, values, ends in ((bv, v, s[[1, 4]]), (ba, a, s[[2, 5]])):
            coef = rows @ s
            np.testing.assert_allclose(coef[[0, -1]], ends, rtol=1e-9, atol=1e-12)
            span = coef.max() - coef.min()
            assert coef.min() - 1e-9 * span <= values.min()
            assert values.max() <= coef.max() + 1e-9 * span


def test_a_motion_of_hermite_pieces_is_the_profile_through_its_knots() -> None:
    """A servo horizon's Motion: its Hermite pieces evaluate as the Profile through the same
    samples, its exact peak speed is what dense sampling finds (to the sampling's
    resolution, never below), dilation runs the same path slower, and the run to rest
    appends cubic pieces that keep it."""
    from solver.axis import Motion, run_to_rest
    from solver.profile import Profile

    rng = np.random.default_rng(11)
    n = 12
    states = np.zeros((n + 1, 3))
    states[1:, 0] = np.cumsum(rng.uniform(0.5e-6, 4e-6, n))
    states[1:, 1] = rng.uniform(0.5e-3, 3e-3, n)
    states[1:, 2] = rng.uniform(-2.0, 2.0, n)
    states[-1, 2] = 0.0
    knots = np.arange(n + 1) * PERIOD
    m = Motion(knots, states, np.diff(states[:, 2]) / PERIOD, n)
    t = np.linspace(0, n * PERIOD, 4001)
    ref = Profile(knots, states[:, 0], states[:, 1], states[:, 2]).evaluate(t)
    for got, want in zip(m.evaluate(t), ref, strict=True):
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-12 + 1e-12 * np.abs(want).max())
    dense = float(np.max(np.abs(ref[1])))
    assert dense <= m.peak_speed() <= dense * (1 + 1e-5)
    slow = m.dilated(1.3)
    np.testing.assert_allclose(slow.evaluate(t * 1.3)[0], ref[0], rtol=0, atol=1e-15)
    seated = run_to_rest(m, 1e-3, 0.05, 50.0, 5e4)
    assert seated.hermite == n
    np.testing.assert_allclose(seated.evaluate(t)[0], ref[0], rtol=0, atol=1e-15)
    assert seated.states[-1, 0] == 1e-3 and seated.peak_speed() <= 0.05 * (1 + 1e-9)


def test_a_servo_plan_past_its_budget_is_still_verified_and_a_too_long_stage_is_refused(
        robot: RobotParams, chamfer: Chamfer) -> None:
    """A budget far too short stops the QPs where they are: the answer is verified all the
    same and says what stopped. A chamfer stage longer than the servo method's periods is
    refused at once, naming the field that decides it."""
    limits = Limits()
    plan = Planner().plan(robot, chamfer, limits, method="servo", time_budget=0.3)
    assert plan.verification.psi_count >= 72  # verified whole, as every plan
    if plan.status == "optimal":  # only if the search still reached the corner in time
        assert "stopped at its time budget" in plan.solver.message
    else:
        assert plan.status in ("not_converged", "unverified")
        assert plan.solver.status in ("Stopped_At_Time_Budget", "Corner_Not_Reached")
    slow = limits.replace(max_z_velocity=2e-4)  # 0.2 mm/s: 0.2 s to the chamfer's end
    shallow = chamfer.replace(insertion_depth=1e-4)  # seated 0.1 mm down, within 10 s
    with pytest.raises(InvalidParameter) as err:
        Planner().plan(robot, shallow, slow, method="servo", sample_period=1e-4)
    assert err.value.field == "sample_period" and "at most 400 servo periods" in str(err.value)


def test_the_qp_solver_prints_nothing_to_stdout() -> None:
    """qpOASES prints a copyright banner when an instance is built; the service's stdout is
    one JSON line per event, so building the servo planner's QPs writes nothing there (the
    banner went to the service's log before the build was redirected)."""
    import subprocess
    import sys
    from pathlib import Path

    code = ("import numpy as np; from solver.servo import _qp; q = _qp(3, 128); "
            "q(h=np.eye(3), g=np.ones(3), a=np.zeros((128, 3)), lba=-1, uba=1, lbx=-1, "
            "ubx=1); _qp(4, 128); print('end')")
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=Path(__file__).resolve().parents[1], timeout=120, check=False)
    assert run.returncode == 0, run.stderr
    assert run.stdout == "end\n"
