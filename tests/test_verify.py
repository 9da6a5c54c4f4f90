"""The independent verifier over the whole motion: contact laws, corner, bore, all of ψ."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import replace

import numpy as np
import pytest

import solver.certificate as certificate
import solver.verify as verify_module
from app.figures import plan_before_edge_law
from solver.baselines import _closest, constant_speed_profile
from solver.certificate import (
    _arm_on_curve,
    _ArmCurves,
    _min_on_curve,
    bore_energy,
    force_after,
    spring_energy_floor,
)
from solver.constants import (
    VERIFY_BATCH,
    VERIFY_DAMPED_SAMPLED_SHARE,
    VERIFY_PSI_MAX_FACTOR,
    VERIFY_PSI_RATE,
    VERIFY_REFINE_FLOOR,
    VERIFY_REFINE_RESOLUTION,
    VERIFY_REFINE_VALUE_RTOL,
    VERIFY_SETTLE_PERIODS,
)
from solver.errors import InvalidParameter, NotConverged
from solver.model import linearize
from solver.params import Chamfer, Limits, RobotParams, ibm7545, ibm7545_damped
from solver.profile import Profile
from solver.verify import force_histories, grid_count, peak_forces, refine, verify


def test_the_plan_verified_under_the_paper_law_fails_under_the_edge_law(
        robot: RobotParams) -> None:
    """Regression test of MODEL.md §2a's finding: 81.8 N (2.3x) under the exact law."""
    profile, part = plan_before_edge_law()  # recorded from the code before the edge law
    lim = Limits()
    edge = verify(robot, part, lim, profile)
    assert not edge.passed
    assert edge.peak > 2.0 * lim.max_contact_force
    # its chamfer stage alone already breaks the bound under the exact law
    t_end = edge.chamfer_time
    hist = force_histories(robot, part, lim, profile, np.radians([350.0]))
    assert np.max(hist.normal[0][hist.t <= t_end]) > 2.0 * lim.max_contact_force


def test_a_slow_constant_speed_passes_under_both_laws(robot: RobotParams) -> None:
    lim = Limits()
    for geometry in ("edge", "paper"):
        part = Chamfer(geometry=geometry)
        v = verify(robot, part, lim, constant_speed_profile(0.4e-3, part, lim))
        assert v.passed, v.reason
        assert 0 < v.peak <= lim.max_contact_force
        assert v.reached_end and v.reached_depth
        # the arm keeps pressing on the wall (its rest is misaligned)
        assert v.peak_contact_force.min() > 0
        assert math.isfinite(v.bore_bound) and v.bore_bound <= lim.max_contact_force


@pytest.mark.parametrize(("speed", "bore_passes"), [(0.4e-3, True), (1.0e-3, False)])
def test_the_bore_entrys_certificate_bounds_the_simulated_bore(robot: RobotParams,
                                                               speed: float,
                                                               bore_passes: bool) -> None:
    """Undamped, the bore's energy is conserved: the certificate at its entry bounds the
    simulated rebounds, so the bore window is simulated only where that bound fails."""
    lim, part = Limits(), Chamfer()
    profile = constant_speed_profile(speed, part, lim)
    v = verify(robot, part, lim, profile, psi_count=24)
    worst = np.array([v.psi[int(np.argmax(v.grid_bore_bound))]])
    hist = force_histories(robot, part, lim, profile, worst)  # always through the window
    inside = hist.t > v.bore_entry
    assert hist.t[-1] > v.bore_entry and np.max(hist.normal[0][inside]) > 0
    assert np.max(hist.normal[0][inside]) <= v.grid_bore_bound.max()
    assert np.max(hist.normal[0][~inside]) <= v.peak * (1 + 1e-9)
    assert (v.bore_bound <= lim.max_contact_force) == bore_passes
    if bore_passes:
        assert v.horizon == v.bore_entry  # nothing simulated past the entry
    else:
        assert v.horizon > v.bore_entry and not v.passed


def _window_length(arm: RobotParams) -> float:
    """One bore window, s: VERIFY_SETTLE_PERIODS of the arm's slowest lateral mode."""
    return VERIFY_SETTLE_PERIODS / float(linearize(arm).natural_frequencies()[0])


@pytest.mark.parametrize(("joint_damping", "contact_damping"), [(2.0, 0.0), (0.0, 500.0)])
def test_a_damped_bores_bound_from_its_windows_holds_past_them(
        robot: RobotParams, monkeypatch: pytest.MonkeyPatch, joint_damping: float,
        contact_damping: float) -> None:
    """With damping the entry's certificate can fail where the bore windows, and the lower
    certificate at their end (damping took energy out), pass: at 1.0 mm/s and c_c = 500 N·s/m
    the plan passes only that way. The bound so found must hold for all later time: a bore
    simulated 8x as long as the verified windows, every window run, stays under it at the
    worst directions, and it is below the undamped arm's (the entry certificate's)."""
    arm = replace(robot, joint_damping=(joint_damping,) * 3)
    lim, part = Limits(), Chamfer(contact_damping=contact_damping)
    profile = constant_speed_profile(1.0e-3, part, lim)
    v = verify(arm, part, lim, profile, psi_count=24)
    assert v.horizon > v.bore_entry  # some entry bound failed: the windows were simulated
    if contact_damping > 0:
        assert v.passed
    undamped = verify(robot, Chamfer(), lim, profile, psi_count=24)
    assert not undamped.passed and v.bore_bound < undamped.bore_bound
    settle = _window_length(arm)
    windows = round((v.horizon - v.bore_entry) / settle)
    monkeypatch.setattr(verify_module, "VERIFY_BORE_MAX_WINDOWS", 8 * windows)
    monkeypatch.setattr(verify_module, "VERIFY_BORE_CLOSE", -1.0)  # no stopping rule
    monkeypatch.setattr(verify_module, "VERIFY_BORE_SHARE", 0.0)
    monkeypatch.setattr(verify_module, "VERIFY_BORE_MIN_DECAY", -math.inf)
    worst = v.psi[np.argsort(v.grid_bore_bound)[-3:]]
    hist = force_histories(arm, part, lim, profile, worst)
    assert hist.t[-1] - v.bore_entry > 7.9 * (v.horizon - v.bore_entry)
    assert math.isfinite(v.bore_bound)
    assert np.max(hist.normal[:, hist.t > v.bore_entry]) <= v.bore_bound


def test_an_undamped_bore_stops_after_one_window(robot: RobotParams) -> None:
    """Undamped, the bore's energy is conserved: a window cannot bring the certificate
    down, and the verifier simulates one and stops (today's verdicts and costs stay)."""
    lim, part = Limits(), Chamfer()
    v = verify(robot, part, lim, constant_speed_profile(1.0e-3, part, lim), psi_count=24)
    settle = _window_length(robot)
    assert v.horizon == pytest.approx(v.bore_entry + settle, rel=1e-9)
    assert not v.passed


def test_a_damped_arms_bore_windows_bring_the_bound_down_to_the_simulated_force(
        robot: RobotParams, monkeypatch: pytest.MonkeyPatch) -> None:
    """The damped default (2 % in each free mode) at 1.00 mm/s: the entry's certificate fails
    (the undamped arm's verdict), the windows go on until the certificate at their end is
    within VERIFY_BORE_CLOSE of the simulated force or under VERIFY_BORE_SHARE of the limit,
    and the speed passes (a 0.05° scan of all of ψ: 34.89 N at most, under 35.36). The
    windows' energy never grows."""
    arm = ibm7545_damped()
    lim, part = Limits(), Chamfer()
    profile = constant_speed_profile(1.00e-3, part, lim)
    assert not verify(robot, part, lim, profile).passed
    v = verify(arm, part, lim, profile)
    assert v.passed and v.bore_bound <= lim.max_contact_force
    settle = _window_length(arm)
    assert v.horizon > v.bore_entry + 1.5 * settle  # more than one window
    energy: list[float] = []  # at the entry, then at each window's end

    def recorded(*args: object) -> np.ndarray:
        energy.append(float(np.asarray(args[3])[0]))
        return force_after(*args)  # type: ignore[arg-type]

    monkeypatch.setattr(verify_module, "force_after", recorded)
    hist = force_histories(arm, part, lim, profile, np.array([v.bore_worst_psi]))
    assert hist.t[-1] > v.bore_entry + 1.5 * settle
    assert len(energy) > 2 and np.all(np.diff(energy) <= 1e-9 * energy[0])
    assert energy[-1] < 0.95 * energy[0]  # damping took energy out


def test_a_damped_bores_wall_force_over_the_limit_at_one_direction(robot: RobotParams) -> None:
    """The damped default at 1.0199 mm/s (the best constant speed the search found): at ψ =
    31.2° its simulated wall force in the bore windows reaches 35.37 N, over the 35.36 N bound
    (found by a 0.05° scan of all of ψ; the tooth is ~0.3° wide)."""
    arm, lim, part = ibm7545_damped(), Limits(), Chamfer()
    profile = constant_speed_profile(1.0199e-3, part, lim)
    lin, win = verify_module._setup(arm, part, lim, profile, 0.0)
    _, _, tooth, _ = verify_module._simulate(arm, part, lin, profile, win, np.radians([31.2]))
    assert lim.max_contact_force < tooth[0] < 1.001 * lim.max_contact_force
    hist = force_histories(arm, part, lim, profile, np.radians([31.2]))
    assert np.max(hist.normal[0][hist.t > profile.crossing_time(part.end_depth)]) == \
        pytest.approx(tooth[0], rel=1e-3)  # the simulated force, not the certificate


def test_a_damped_bound_near_the_limit_says_it_is_sampled_over_psi(robot: RobotParams) -> None:
    """A damped bore's bound from its windows within 2 % of the limit (1.0199 mm/s: 35.15 of
    35.36 N) passes with a reason that says the wall force is sampled over ψ and may exceed
    the limit between directions (it does, test above); farther from the limit (0.90 mm/s:
    31.54 N) and on the undamped arm (the entry's certificate) the reason says nothing of it."""
    arm, lim, part = ibm7545_damped(), Limits(), Chamfer()
    near = verify(arm, part, lim, constant_speed_profile(1.0199e-3, part, lim))
    assert near.passed and near.bore_bound > VERIFY_DAMPED_SAMPLED_SHARE * lim.max_contact_force
    assert "teeth over ψ" in near.reason and "Between the sampled directions" in near.reason
    far = verify(arm, part, lim, constant_speed_profile(0.90e-3, part, lim))
    assert far.passed and "teeth" not in far.reason
    undamped = verify(robot, part, lim, constant_speed_profile(0.80e-3, part, lim))
    assert undamped.passed
    assert undamped.bore_bound > VERIFY_DAMPED_SAMPLED_SHARE * lim.max_contact_force
    assert "teeth" not in undamped.reason


@pytest.mark.xfail(strict=True, raises=AssertionError, reason=(
    "a known limitation: the refinement misses a tooth of the damped bore's simulated wall "
    "force over ψ (docs/contact.md, 'Between the sampled directions')"))
def test_a_damped_bores_narrow_tooth_over_psi_fails_the_profile(robot: RobotParams) -> None:
    """The profile of the test above must fail: its bore bound is over the limit at ψ = 31.2°.
    The refinement does not come across that tooth and reports 35.15 N, a pass. Expected to
    fail until a damped bore's maxima over ψ are bounded between samples, not sampled."""
    arm, lim, part = ibm7545_damped(), Limits(), Chamfer()
    assert not verify(arm, part, lim, constant_speed_profile(1.0199e-3, part, lim)).passed


def test_damped_histories_share_one_time_grid(robot: RobotParams) -> None:
    """On a damped arm each batch of directions stops its bore windows when its own
    certificates have come down: the histories of several batches are simulated to the
    longest, on one time grid (the page's contact plot failed on the damped preset)."""
    arm = ibm7545_damped()
    lim, part = Limits(), Chamfer()
    profile = constant_speed_profile(1.0e-3, part, lim)
    grid = np.linspace(0.0, 2 * math.pi, 12, endpoint=False)  # 30° needs 3 windows (measured)
    psi = np.concatenate([grid, grid[[2, 3, 4, 5, 6, 8]]])  # batches of 12 and 6 (_batches)
    alone = [force_histories(arm, part, lim, profile, psi[12:]).t.size,
             force_histories(arm, part, lim, profile, psi[:12]).t.size]
    assert alone[0] < alone[1]  # fewer windows in the second batch (measured: 1 against 3)
    together = force_histories(arm, part, lim, profile, psi)
    assert together.normal.shape == (18, alone[1])
    assert together.deflection.shape == (18, alone[1], 2)


@pytest.mark.parametrize(("speed", "passes"), [(2e-3, False), (0.4e-3, True)])
def test_a_failing_grid_unrefined_is_the_same_verdict(robot: RobotParams, speed: float,
                                                       passes: bool) -> None:
    """refine_failures=False (the service's verification job): a grid that fails is the
    verdict, unrefined, its peak a lower bound of the refined one and the reason saying so;
    a grid that passes is refined as always, to the same verification."""
    lim, part = Limits(), Chamfer()
    profile = constant_speed_profile(speed, part, lim)
    whole = verify(robot, part, lim, profile, psi_count=24)
    quick = verify(robot, part, lim, profile, psi_count=24, refine_failures=False)
    assert whole.passed == quick.passed == passes
    if passes:
        assert quick.peak == whole.peak and quick.bore_bound == whole.bore_bound
        assert np.array_equal(quick.refined_psi, whole.refined_psi)
    else:
        assert quick.refined_psi.size == 0 < whole.refined_psi.size
        assert lim.max_contact_force < quick.peak <= whole.peak
        assert "not refined" in quick.reason


def test_the_bore_bounds_maximum_over_psi_is_refined(robot: RobotParams) -> None:
    """The bore bound and the peak of a verification on its 5° grid, refined, are at least
    those of a 1° grid (the same verifier on 360 directions, not refined). The bore bound over
    ψ has a cusp here: its maximum (27.90 N at 27°) sits 6° from a dip to 17 N. A 10° grid
    misses it by 1.7 % (and the peak by 2.6 %); the 5° grid does not."""
    lim, part = Limits(), Chamfer()
    profile = constant_speed_profile(0.6e-3, part, lim)
    v = verify(robot, part, lim, profile)
    scan = verify(robot, part, lim, profile, psi_count=360, grid_only=True)
    assert v.bore_bound >= scan.grid_bore_bound.max() * (1 - 1e-9)
    assert v.peak >= scan.peak_contact_force.max() * (1 - 1e-9)
    assert v.bore_bound > v.grid_bore_bound.max()  # the grid alone under-reports it
    # and the reported place of the bound is the 1° scan's: within half its step and the
    # refinement's resolution (the peak's maximum, 27.9°, is not: 0.9° from the scan's 27°)
    scan_worst = scan.psi[int(np.argmax(scan.grid_bore_bound))]
    gap = abs((v.bore_worst_psi - scan_worst + math.pi) % (2 * math.pi) - math.pi)
    assert gap <= math.radians(0.5 + 0.1)


def test_a_profile_that_stops_in_the_chamfer_never_passes(robot: RobotParams,
                                                         chamfer: Chamfer) -> None:
    lim = Limits()
    t = np.linspace(0.0, 0.2, 41)
    z = np.minimum(0.5 * chamfer.end_depth, 0.2e-3 * t)  # very slow, stops half-way down
    v = verify(robot, chamfer, lim, Profile(t, z))
    assert not v.passed and not v.reached_depth and not v.reached_end
    assert "stops in the chamfer" in v.reason
    assert v.peak <= lim.max_contact_force  # slow enough: the reason is the depth, not force


@pytest.mark.parametrize(("t", "z", "v", "field"), [
    ([0.0, 1e-300, 2e-300], [0.0, 1e-5, 1e-4], None, "t"),
    ([0.0, 0.001, 0.002], [0.0, 1e308, 1e308], [0.0, 1e308, -1e308], "z"),
    ([0.0, 0.001, 0.002], [0.0, 1e-5, 2e-5], [0.0, 50.0, 0.0], "z_velocity"),
])
def test_absurd_profiles_are_refused_not_passed(t: list[float], z: list[float],
                                                v: list[float] | None, field: str) -> None:
    """Samples that once read as 0 N (NaN forces counted as none) are named errors now."""
    with pytest.raises(InvalidParameter) as info:
        Profile(np.array(t), np.array(z), None if v is None else np.array(v))
    assert info.value.field == field


def test_a_nan_force_is_the_worst_force() -> None:
    force = np.array([[0.0, 1.0, np.nan, 0.5], [0.0, 2.0, 1.0, 0.0]])
    t = np.arange(4.0)

    def rates(rows: np.ndarray, cols: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return np.zeros(rows.size), np.ones((rows.size, 2))

    peak, _ = verify_module._continuous_peak(force, t, rates)
    assert peak[1] >= 2.0  # the search between samples never lowers the peak
    assert not peak[0] <= 35.0  # NaN never passes a bound


def _sampled(fn, rate, switch, t, touch=None):  # type: ignore[no-untyped-def]
    """Samples of a test function and its callback for verify_module._continuous_peak: the
    face indicator ``switch`` and the penetration ``touch`` (in contact by default)."""
    force = fn(t)[None, :]

    def rates(rows: np.ndarray, cols: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        x = t[cols]
        p = np.ones_like(x) if touch is None else touch(x)
        return rate(x), np.stack([switch(x), p], axis=1)

    return force, rates


@pytest.mark.parametrize("corner", [0.43, 0.5, 0.9, 1.37])
def test_a_corner_between_samples_is_found_exactly(corner: float) -> None:
    """N rises on the cone at 48 N/ms and falls on the wall at 10 N/ms (the slopes measured at
    a robustness case's corner): the samples miss the corner by up to 0.5 N, and the sampled
    parabola either misses it or overshoots; the face change and the one-sided tangents find
    it."""
    t = np.arange(0.0, 3.0, 0.0625) * 1e-3  # 62.5 µs apart
    ts, top, up, down = corner * 1e-3, 41.9, 48e3, 10e3
    force, rates = _sampled(lambda x: np.where(x < ts, top + up * (x - ts), top - down * (x - ts)),
                            lambda x: np.where(x < ts, up, -down), lambda x: x - ts, t)
    peak, when = verify_module._continuous_peak(force, t, rates)
    assert peak[0] == pytest.approx(top, rel=1e-12) and when[0] == pytest.approx(ts, rel=1e-9)
    if corner != 0.5:  # off the samples, the samples alone are short of it
        assert force.max() < top - 0.04


def test_a_jump_at_the_corner_keeps_the_larger_side() -> None:
    """Contact damping makes N jump where the face changes: the sup is the side that is
    higher there, whichever it is."""
    t = np.arange(0.0, 2.0, 0.0625) * 1e-3
    ts = 0.93e-3
    for before, after in ((40.0, 38.0), (38.0, 40.0)):
        force, rates = _sampled(
            lambda x, b=before, a=after: np.where(x < ts, b + 48e3 * (x - ts), a - 10e3 * (x - ts)),
            lambda x: np.where(x < ts, 48e3, -10e3), lambda x: x - ts, t)
        peak, _ = verify_module._continuous_peak(force, t, rates)
        assert peak[0] == pytest.approx(max(before, after), rel=1e-12)


def test_a_jump_where_contact_starts_is_found() -> None:
    """With contact damping N jumps from 0 to c_c ṗ where the penetration turns positive, then
    falls: the sup is the jump, found from the contact side's tangent (a review found the
    samples' 33.8 N reported for a 40 N jump)."""
    t = np.arange(0.0, 2.0, 0.0625) * 1e-3
    to = 0.91e-3
    force, rates = _sampled(lambda x: np.where(x < to, 0.0, 40.0 - 200e3 * (x - to)),
                            lambda x: np.where(x < to, 0.0, -200e3), lambda x: np.ones_like(x),
                            t, touch=lambda x: x - to)
    peak, when = verify_module._continuous_peak(force, t, rates)
    assert peak[0] == pytest.approx(40.0, rel=1e-12) and when[0] == pytest.approx(to, rel=1e-9)


def test_a_kink_in_the_slope_is_bounded_by_the_tangents() -> None:
    """At a profile knot with contact damping, N'' jumps: N rises at 31 N/ms and falls at
    5.6 N/ms right after (as a review measured). Between two samples the cubic Hermite is
    short of the corner; the ends' tangents meet at it."""
    t = np.arange(0.0, 2.0, 0.0625) * 1e-3
    tk = 1.03e-3
    force, rates = _sampled(
        lambda x: np.where(x < tk, 8.0 + 31.3e3 * (x - tk), 8.0 - 5.6e3 * (x - tk)),
        lambda x: np.where(x < tk, 31.3e3, -5.6e3), lambda x: np.ones_like(x), t)
    peak, _ = verify_module._continuous_peak(force, t, rates, kinked=True)
    assert peak[0] == pytest.approx(8.0, rel=1e-12)
    assert verify_module._continuous_peak(force, t, rates)[0][0] < 8.0 - 0.01  # Hermite only


def test_a_convex_side_of_a_corner_is_extrapolated_to_second_order() -> None:
    """The cone side curves up into the corner: its tangent alone is short by ½ N'' Δ²; the
    curvature from the sample before it recovers the corner's value."""
    t = np.arange(0.0, 3.0, 0.0625) * 1e-3
    ts, top = 1.29e-3, 41.9

    def cone(x: np.ndarray) -> np.ndarray:
        return top + 48e3 * (x - ts) + 0.5 * 2e7 * (x - ts) ** 2

    force, rates = _sampled(lambda x: np.where(x < ts, cone(x), top - 10e3 * (x - ts)),
                            lambda x: np.where(x < ts, 48e3 + 2e7 * (x - ts), -10e3),
                            lambda x: x - ts, t)
    peak, _ = verify_module._continuous_peak(force, t, rates)
    assert peak[0] == pytest.approx(top, rel=1e-9)


def test_a_smooth_maximum_between_samples_is_the_hermite_maximum() -> None:
    """A cubic is its own Hermite interpolant: its maximum is found exactly."""
    t = np.arange(0.0, 2.0, 0.0625) * 1e-3
    t0 = 0.97e-3

    def fn(x: np.ndarray) -> np.ndarray:
        u = (x - t0) * 1e3
        return 30.0 - 40.0 * u**2 + 5.0 * u**3

    def slope(x: np.ndarray) -> np.ndarray:
        u = (x - t0) * 1e3
        return 1e3 * (-80.0 * u + 15.0 * u**2)

    force, rates = _sampled(fn, slope, lambda x: np.ones_like(x), t)
    peak, when = verify_module._continuous_peak(force, t, rates)
    assert peak[0] == pytest.approx(30.0, rel=1e-12) and when[0] == pytest.approx(t0, abs=1e-12)
    assert peak[0] >= force.max()


def test_a_corner_beside_a_sample_repeated_a_rounding_later_is_not_overstated() -> None:
    """The samples around a servo plan's corner, as the verifier had them (its window ended a
    rounding, 7e-18 s, past a sample, which was then sampled twice): the curvature from a
    neighbour that close is rounding over its spacing squared, and a 35 N corner came out as
    6.3e10 N. The corner is within each side's tangent to it."""
    t = np.array([0.022890625, 0.0229453125, 0.023, 0.023 + 6.9e-18])
    force = np.array([33.156170153735495, 34.12878265139629, 34.74154496431935,
                      34.74154496431935])
    rate = np.array([20005.851226782743, 15819.01853371217, -4428.164906464545,
                     -4428.164906464831])
    events = np.array([[-1.9067703184333558e-07, 3.3156170153735496e-06],
                       [-8.1017158569054873e-08, 3.4128782651396294e-06],
                       [1.7977612816062643e-08, 3.4741544964319349e-06],
                       [1.7977612816071960e-08, 3.4741544964319349e-06]])
    value, when = verify_module._corner_peak(t[None], force[None], rate[None], events[None])
    tangent = force[1] + rate[1] * (when[0] - t[1])  # the cone side's, to the face change
    assert t[1] < when[0] < t[2]
    assert value[0] == pytest.approx(max(tangent, force[2] + rate[2] * (when[0] - t[2])))


def test_an_entry_a_rounding_past_a_sample_adds_no_piece(robot: RobotParams) -> None:
    """A constant speed whose sample is one rounding short of the corner: the window's end is
    bisected a rounding past that sample, and the piece between them (~1e-17 s) is not kept:
    no two samples of the window are closer than the profile's own spacing allows."""
    part, lim = Chamfer(), Limits()
    corner = part.corner_depth(lim.max_contact_force)
    t = np.arange(0.0, 0.031, 1e-3)
    z = corner * t / t[23]
    z[23] = np.nextafter(corner, 0.0)
    z[24:] = np.maximum(z[24:], corner)
    z = np.append(z, part.insertion_depth)
    t = np.append(t, t[-1] + 0.2)
    profile = Profile(t, z)
    _, win = verify_module._setup(robot, part, lim, profile, 0.0)
    assert win.bore_start == pytest.approx(t[23], abs=1e-15) and win.bore_start > t[23]
    assert np.min(np.diff(win.times())) > 1e-7
    assert win.times()[-1] == t[23]
    ver = verify(robot, part, lim, profile, psi_count=24, grid_only=True)
    history = force_histories(robot, part, lim, profile, ver.psi)
    sampled = np.max(history.normal, axis=1)
    assert np.all(ver.peak_contact_force <= 1.02 * sampled)


def test_split_pieces_are_the_same_polynomial() -> None:
    """A 5 ms piece in 1 ms pieces, each re-expanded about its own start: the same z(t)."""
    rng = np.random.default_rng(1)
    coef = rng.normal(size=6)
    s, e, c = verify_module._split_pieces([0.002], [0.007], [coef])
    assert len(s) == 5 and np.allclose(np.diff(s), 1e-3) and e[-1] == 0.007
    for a, b, ck in zip(s, e, c, strict=True):
        tt = np.linspace(a, b, 7)
        want = np.polyval(coef[::-1], (tt - 0.002) / 1e-3)
        np.testing.assert_allclose(np.polyval(ck[::-1], (tt - a) / 1e-3), want, rtol=1e-12,
                                   atol=1e-12)


def test_splitting_a_long_window_is_bounded() -> None:
    """A caller's 10 s, two-sample profile would be 10,000 pieces of 1 ms (5x the work of the
    longest profile the API takes); it is cut into at most VERIFY_MAX_PIECES + 1."""
    s, e, _ = verify_module._split_pieces([0.0], [10.0], [np.zeros(6)])
    assert len(s) <= verify_module.VERIFY_MAX_PIECES + 1 and e[-1] == 10.0
    assert np.allclose(np.array(e[:-1]), np.array(s[1:]))


# slow: the default run must fit 10 minutes on a clean 2-core machine (CI); runs with -m slow
@pytest.mark.slow
def test_the_peak_does_not_depend_on_the_sampling(robot: RobotParams,
                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    """A constant speed has a few long pieces: sampled per chunk of pieces, its force was
    sampled every 0.8 ms and its peak at 1e8 N/m was 11 % off a 16x denser sampling. With
    pieces of at most 1 ms and the peak searched between samples, the two agree."""
    lim, part = Limits(), Chamfer(contact_stiffness=1e8)
    profile = constant_speed_profile(0.4e-3, part, lim)
    usual = verify(robot, part, lim, profile, psi_count=24, grid_only=True)
    try:
        monkeypatch.setattr(verify_module, "VERIFY_CHUNK_POINTS",
                            16 * (verify_module.VERIFY_CHUNK_POINTS - 1) + 1)
        verify_module._integrator.cache_clear()
        dense = verify(robot, part, lim, profile, psi_count=24, grid_only=True)
    finally:
        monkeypatch.undo()
        verify_module._integrator.cache_clear()
    assert usual.peak == pytest.approx(dense.peak, rel=1e-4)


@pytest.mark.parametrize(("stiffness", "damping", "method"), [
    (1e7, 0.0, "adams"),
    # slow: the default run must fit 10 minutes on a clean 2-core machine (CI); 14 s each
    pytest.param(1e8, 1e3, "adams", marks=pytest.mark.slow),
    pytest.param(1e6, 1e5, "bdf", marks=pytest.mark.slow)])
def test_both_integration_methods_agree_with_a_tight_reference(
        robot: RobotParams, monkeypatch: pytest.MonkeyPatch, stiffness: float, damping: float,
        method: str) -> None:
    """cvodes' Adams (chosen where the arm in contact is not stiff) and BDF each give the
    peaks and bore bounds of a BDF reference at rtol 1e-11 (BDF runs at 1e-8, Adams at 1e-9),
    and the choice is the one the fastest mode calls for. (To 5e-5 relative, within what the
    peak search between samples claims, 6e-5; measured up to 3.5e-5 on 1e6-1e8 N/m.) On the
    24 directions this was measured on: the denser grid of a stiff contact adds directions on
    the bore bound's steep flanks over ψ, where at 1e8 N/m Adams' bore bounds were up to
    1.05e-4 off (4 of 96 over 5e-5; docs/contact.md)."""
    monkeypatch.setattr(verify_module, "_grid_count", lambda lin, chamfer, count: count)
    lim, part = Limits(), Chamfer(contact_stiffness=stiffness, contact_damping=damping)
    profile = constant_speed_profile(0.8e-3, part, lim)
    chosen = verify(robot, part, lim, profile, psi_count=24, grid_only=True)
    assert chosen.integration == method
    other = "bdf" if method == "adams" else "adams"
    monkeypatch.setattr(verify_module, "_method", lambda lin, chamfer: other)
    forced = verify(robot, part, lim, profile, psi_count=24, grid_only=True)
    assert forced.integration == other
    try:
        monkeypatch.setattr(verify_module, "_method", lambda lin, chamfer: "bdf")
        monkeypatch.setattr(verify_module, "VERIFY_RTOL", verify_module.VERIFY_RTOL / 1000)
        monkeypatch.setattr(verify_module, "VERIFY_ATOL", verify_module.VERIFY_ATOL / 1000)
        verify_module._integrator.cache_clear()
        ref = verify(robot, part, lim, profile, psi_count=24, grid_only=True)
    finally:
        monkeypatch.undo()
        verify_module._integrator.cache_clear()
    for ver in (chosen, forced):
        np.testing.assert_allclose(ver.peak_contact_force, ref.peak_contact_force, rtol=5e-5)
        np.testing.assert_allclose(ver.grid_bore_bound, ref.grid_bore_bound, rtol=5e-5)


# slow: the default run must fit 10 minutes on a clean 2-core machine (CI); runs with -m slow
@pytest.mark.slow
def test_an_adams_integration_that_fails_is_redone_with_bdf(
        robot: RobotParams, monkeypatch: pytest.MonkeyPatch) -> None:
    """A failed Adams integration (here: too few steps allowed) never becomes an error or a
    lost verdict: the whole verification is redone with BDF, and says so; so is a refinement
    of its grid, and the plots' histories."""
    lim, part = Limits(), Chamfer()
    profile = constant_speed_profile(0.4e-3, part, lim)
    usual = verify(robot, part, lim, profile, psi_count=24)
    assert usual.integration == "adams"
    try:
        monkeypatch.setattr(verify_module, "VERIFY_NONSTIFF_OPTIONS", {
            **verify_module.VERIFY_NONSTIFF_OPTIONS, "max_num_steps": 3})
        verify_module._integrator.cache_clear()
        with pytest.raises(NotConverged):  # Adams alone cannot do it now
            verify_module._simulate(robot, part, linearize(robot), profile,
                                    verify_module._setup(robot, part, lim, profile, 0.0)[1],
                                    np.zeros(1))
        redone = verify(robot, part, lim, profile, psi_count=24)
        grid = verify(robot, part, lim, profile, psi_count=24, grid_only=True)
        history = force_histories(robot, part, lim, profile, np.zeros(1))
    finally:
        monkeypatch.undo()
        verify_module._integrator.cache_clear()
    assert redone.integration == grid.integration == "bdf"
    assert redone.passed == usual.passed
    assert redone.peak == pytest.approx(usual.peak, rel=5e-5)
    assert refine(robot, part, lim, profile, grid).peak == pytest.approx(redone.peak, rel=1e-9)
    assert np.all(np.isfinite(history.normal))


def test_worst_direction_between_grid_points_is_refined(robot: RobotParams) -> None:
    """The reported worst ψ is within 0.1° of a 0.01° scan around it; the grid is 10° apart."""
    lim = Limits()
    part = Chamfer()
    profile = constant_speed_profile(0.8e-3, part, lim)
    v = verify(robot, part, lim, profile, psi_count=36)
    coarse = np.radians(np.arange(0.0, 360.0, 1.0))
    peaks = peak_forces(robot, part, lim, profile, coarse)
    assert v.peak >= peaks.max() - 1e-6 * peaks.max()  # nothing on a 1° scan above it
    fine = v.worst_psi + np.radians(np.arange(-1.0, 1.0 + 1e-9, 0.01))
    scan = peak_forces(robot, part, lim, profile, fine)
    best = float(fine[int(np.argmax(scan))])
    gap = abs((v.worst_psi - best + math.pi) % (2 * math.pi) - math.pi)
    assert math.degrees(gap) <= 0.1
    assert v.peak >= scan.max() * (1 - 1e-4)
    assert v.peak > v.peak_contact_force.max()  # the grid alone under-reports it


@pytest.mark.parametrize("speed", [0.4e-3, 1.2e-3])
def test_a_grid_only_verification_is_final_when_it_fails_and_refined_to_the_full_one(
        robot: RobotParams, speed: float) -> None:
    """A grid that already fails is the verdict (the refinement only adds directions); a grid
    that passes is provisional, and refining it gives exactly the full verification."""
    lim = Limits()
    part = Chamfer()
    profile = constant_speed_profile(speed, part, lim)
    full = verify(robot, part, lim, profile)
    quick = verify(robot, part, lim, profile, grid_only=True)
    np.testing.assert_array_equal(quick.peak_contact_force, full.peak_contact_force)
    assert quick.refined_psi.size == 0 < full.refined_psi.size
    assert quick.peak == full.peak_contact_force.max() <= full.peak
    if full.passed:  # 0.4 mm/s: not a verdict until refined, then the same verification
        assert not quick.passed and not quick.final and "not refined" in quick.reason
        done = refine(robot, part, lim, profile, quick)
        assert done.final and done.passed
        for name in ("peak", "worst_psi", "bore_bound", "reason", "horizon", "chamfer_time"):
            assert getattr(done, name) == getattr(full, name), name
        np.testing.assert_array_equal(done.refined_psi, full.refined_psi)
        np.testing.assert_array_equal(done.refined_peak, full.refined_peak)
    else:  # 1.2 mm/s: the grid's peak, a lower bound of the refined one, already too high
        assert quick.final and not quick.passed
        assert refine(robot, part, lim, profile, quick) is quick
        assert max(quick.peak, quick.bore_bound) > lim.max_contact_force
        # asked to, it refines the failed grid into the full verification, grid not re-run
        located = refine(robot, part, lim, profile, quick, failed_grid=True)
        for name in ("peak", "worst_psi", "bore_bound", "reason", "horizon"):
            assert getattr(located, name) == getattr(full, name), name
        np.testing.assert_array_equal(located.refined_psi, full.refined_psi)
        np.testing.assert_array_equal(located.refined_peak, full.refined_peak)
        assert f"{lim.max_contact_force:.2f} N" in quick.reason


@pytest.mark.parametrize("speed", [0.4e-3, 1.2e-3])
def test_a_screened_grid_stops_at_a_failure_and_otherwise_is_the_grid(robot: RobotParams,
                                                                      speed: float) -> None:
    """With a priority per grid direction (here the profile's own grid, as a search's last
    trial would give it), the directions around its maxima are simulated first: a failure
    there is the verdict, on VERIFY_BATCH directions only, and genuine (their simulated force
    is over the bound); a pass there continues to the same grid as without it."""
    lim, part = Limits(), Chamfer()
    profile = constant_speed_profile(speed, part, lim)
    grid = verify(robot, part, lim, profile, grid_only=True)
    score = np.maximum(grid.peak_contact_force, grid.grid_bore_bound)
    screened = verify(robot, part, lim, profile, grid_only=True, priority=score)
    assert grid.final == (speed > 1e-3)
    if grid.final:  # 1.2 mm/s fails
        assert screened.final and not screened.passed
        assert screened.psi_count == VERIFY_BATCH
        assert set(np.round(screened.psi, 12)) < set(np.round(grid.psi, 12))
        # the grid's worst direction is among the screened ones, with the same verdict
        assert max(screened.peak, screened.bore_bound) == max(grid.peak, grid.bore_bound)
        assert max(screened.peak, screened.bore_bound) > lim.max_contact_force
    else:  # 0.4 mm/s passes: the whole grid, the same numbers
        assert not screened.final
        np.testing.assert_array_equal(screened.psi, grid.psi)
        np.testing.assert_array_equal(screened.peak_contact_force, grid.peak_contact_force)
        np.testing.assert_array_equal(screened.grid_bore_bound, grid.grid_bore_bound)
    with pytest.raises(InvalidParameter) as info:
        verify(robot, part, lim, profile, grid_only=True, priority=score[:-1])
    assert info.value.field == "priority"
    # a trial whose simulation failed somewhere (a non-finite peak) ranks that direction first
    # for the next trial, and the next trial still runs
    broken = grid.peak_contact_force.copy()
    broken[5] = np.inf
    ranked = _closest(None, replace(grid, peak_contact_force=broken), grid.psi_count)
    assert np.all(np.isfinite(ranked)) and int(np.argmax(ranked)) == 5
    verify(robot, part, lim, profile, grid_only=True, priority=ranked)


def test_a_refinement_that_stops_at_a_failure_has_the_same_verdict(robot: RobotParams) -> None:
    """At 0.6 mm/s the 5° grid alone under-reports the bore bound's maximum over ψ by 1.7 %
    (27.45 against the refined 27.91 N): with the bound 0.5 % above the grid's worst, the grid
    passes and its refinement fails. Stopped at the first failing round it fails too, on fewer
    directions, at a force over the limit and no higher than the full refinement's; a
    refinement that passes is never cut short."""
    part = Chamfer()
    profile = constant_speed_profile(0.6e-3, part, Limits())
    coarse = verify(robot, part, Limits(), profile, grid_only=True)
    lim = Limits(max_contact_force=1.005 * max(coarse.peak, coarse.bore_bound))
    grid = verify(robot, part, lim, profile, grid_only=True)
    assert not grid.final
    full = refine(robot, part, lim, profile, grid)
    short = refine(robot, part, lim, profile, grid, stop_at_failure=True)
    assert not full.passed and not short.passed
    assert short.refined_psi.size < full.refined_psi.size
    worst = max(short.peak, short.bore_bound)
    assert lim.max_contact_force < worst <= max(full.peak, full.bore_bound)
    relaxed = Limits(max_contact_force=1.1 * max(full.peak, full.bore_bound))
    grid = verify(robot, part, relaxed, profile, grid_only=True)
    passed = refine(robot, part, relaxed, profile, grid, stop_at_failure=True)
    assert passed.passed
    np.testing.assert_array_equal(passed.refined_psi,
                                  refine(robot, part, relaxed, profile, grid).refined_psi)


def test_energy_certificate_round_trip_and_rest(robot: RobotParams, chamfer: Chamfer) -> None:
    """force_after(safe level at F) = F; at the rest level it is the static resting force."""
    lin = linearize(robot)
    psi = np.radians(np.arange(0.0, 180.0, 15.0))
    rest, safe = bore_energy(lin, chamfer, psi, 30.0)
    np.testing.assert_allclose(force_after(lin, chamfer, psi, safe), 30.0, rtol=1e-6)
    resting = force_after(lin, chamfer, psi, rest)
    # the arm's springs hold the peg on the wall: about k·(e − c), between the principal
    # stiffnesses' values
    k = np.linalg.eigvalsh(np.linalg.inv(lin.compliance))
    travel = chamfer.misalignment - chamfer.clearance
    assert np.all(resting > 0.9 * k[0] * travel * (1 - 0.02))
    assert np.all(resting < k[1] * travel)
    assert np.all(force_after(lin, chamfer, psi, np.full(psi.size, np.nan)) == np.inf)
    # the linear model's own rest level: above the certificate's (whose arm energy is its
    # proven floor, a few 1e-4 lower at these deflections), below the safe level
    model, _ = bore_energy(lin, chamfer, psi, 30.0, model_rest=True)
    assert np.all(model > rest) and np.all(model - rest < 2e-3 * model)
    assert np.all(model < safe)


@pytest.mark.parametrize("geometry", ["edge", "paper"])
def test_the_certificates_bound_is_the_crossing_from_above(robot: RobotParams,
                                                          geometry: str) -> None:
    """force_after is k_c times the upper end of a bracket of the crossing V_min(s) = E (false
    position, the Illinois rule): V_min there is above E, and 10 µN less is not, for energies
    from just above rest to far above the safe level."""
    lin = linearize(robot)
    part = Chamfer(geometry=geometry)  # type: ignore[arg-type]
    psi = np.radians(np.arange(0.0, 360.0, 17.0))
    stiffness = np.linalg.inv(lin.compliance)
    rest, safe = bore_energy(lin, part, psi, 30.0)
    for share in (0.01, 0.5, 1.0, 3.0):
        energy = rest + share * (safe - rest)
        force = force_after(lin, part, psi, energy)
        s = force / part.contact_stiffness
        h = lin.kinematic_curvature
        curves = _ArmCurves(stiffness, part, psi)
        assert np.all(_min_on_curve(curves, s, h) > energy)
        assert np.all(_min_on_curve(curves, s - 1e-5 / part.contact_stiffness, h) <= energy)


def test_the_certificates_floor_leaves_a_stiff_walls_window(robot: RobotParams) -> None:
    """The window between resting on the wall and pressing it at N_max shrinks like 1/k_c;
    the share of it that the proven kinematic floor gives away grows with k_c but stays
    small (the flat 1 % allowance it replaced took 7 %, 36 % and 73 % of it: at 1e8 N/m no
    plan could pass)."""
    lin = linearize(robot)
    psi = np.radians(np.arange(0.0, 180.0, 22.5))
    shares = []
    for k_c in (1e7, 3e7, 1e8):
        part = Chamfer(contact_stiffness=k_c)
        rest, safe = bore_energy(lin, part, psi, 35.36)
        model, _ = bore_energy(lin, part, psi, 35.36, model_rest=True)
        shares.append(float(np.max((model - rest) / (safe - rest))))
    assert 0 < shares[0] < shares[1] < shares[2] < 0.1
    with pytest.raises(ValueError):
        Chamfer(geometry="round")


def test_the_spring_energy_floor_holds_on_the_exact_arm(robot: RobotParams) -> None:
    """spring_energy_floor is below ½ Δθᵀ K Δθ for random joint deflections up to 50x the
    bore's, with the exact deflection of the nonlinear model (CasADi's forward kinematics,
    not the proof's own expansion); and close to it where Δθ is the least-energy solution of
    the linear model, so the floor gives away only the second-order kinematics."""
    from solver.model import get_model
    lin = linearize(robot)
    stiffness = np.linalg.inv(lin.compliance)
    K = lin.K
    deflection = get_model().deflection
    p = robot.vector()
    rng = np.random.default_rng(11)
    J = lin.lateral_jacobian
    for scale in (1e-5, 1e-4, 1e-3, 5e-3):  # rad; the bore's deflections are ~1e-4
        for _ in range(40):
            dq = rng.normal(size=3) * scale / np.sqrt(np.diag(K) / K[0, 0])
            d = np.array(deflection(dq, p)).ravel()
            linear = 0.5 * d @ stiffness @ d
            spring = 0.5 * dq @ K @ dq
            floor = float(spring_energy_floor(np.array(linear), stiffness,
                                              lin.kinematic_curvature))
            assert floor <= spring * (1 + 1e-12), (scale, floor, spring)
        # the least-energy joint deflection for a first-order deflection d: K⁻¹Jᵀ C⁻¹ d
        d = rng.normal(size=2) * scale * 0.3
        dq = np.linalg.solve(K, J.T @ stiffness @ d)
        exact = np.array(deflection(dq, p)).ravel()
        linear = 0.5 * exact @ stiffness @ exact
        spring = 0.5 * dq @ K @ dq
        floor = float(spring_energy_floor(np.array(linear), stiffness, lin.kinematic_curvature))
        delta = np.sqrt(2 * linear)
        b = 0.5 * np.sqrt(np.linalg.eigvalsh(stiffness).max()) * lin.kinematic_curvature
        assert floor <= spring and spring - floor <= 6 * b * delta * spring, (scale, floor)


@pytest.mark.parametrize("geometry", ["edge", "paper"])
def test_the_curve_minimum_is_below_a_fine_grids(robot: RobotParams, geometry: str,
                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    """The certificate's least energy on a curve s = const (512 points, a parabola, the
    grid allowance) is below the floor of 16384 points' least linear energy, and within
    1e-5 of it, at stiff and soft walls, resting and pressing."""
    import solver.certificate as certificate
    lin = linearize(robot)
    stiffness = np.linalg.inv(lin.compliance)
    h = lin.kinematic_curvature
    psi = np.radians(np.arange(0.0, 360.0, 7.0))
    for k_c in (1e7, 1e8):
        part = Chamfer(geometry=geometry, contact_stiffness=k_c)  # type: ignore[arg-type]
        for force in (5.0, 35.36):
            s = np.full(psi.size, force / k_c)
            wall = 0.5 * k_c * s**2
            got = _min_on_curve(_ArmCurves(stiffness, part, psi), s, h) - wall
            with monkeypatch.context() as m:
                m.setattr(certificate, "CERTIFICATE_CURVE_POINTS", 16384)
                fine = certificate._arm_on_curve(stiffness, part, psi, s).min(axis=1)
            want = spring_energy_floor(fine, stiffness, h)
            assert np.all(got <= want)
            assert np.all(got >= want * (1 - 1e-5 - 1e-6))


@pytest.mark.parametrize("geometry", ["edge", "paper"])
def test_the_searches_curve_energy_is_the_direct_forms_to_the_bit(robot: RobotParams,
                                                                  geometry: str) -> None:
    """_ArmCurves (what does not depend on s computed once per direction set) gives the
    direct form's energies, written out here as it was, to the bit: at soft and stiff walls,
    from inside the clearance to far past the limit, and where the curve passes through d = 0
    (clearance 1e-10 m under the misalignment). (The servo method's plans change with any
    rounding of these, docs/methods.md.)"""
    lin = linearize(robot)
    stiffness = np.linalg.inv(lin.compliance)
    psi = np.radians(np.arange(0.0, 360.0, 3.7))
    rng = np.random.default_rng(8)

    def direct(part: Chamfer, s: np.ndarray) -> np.ndarray:
        e, c = part.misalignment, part.clearance
        u = np.stack([np.cos(psi), np.sin(psi)])
        w = np.stack([-u[1], u[0]])
        q_uu = np.einsum("im,ij,jm->m", u, stiffness, u)[:, None]
        q_uw = np.einsum("im,ij,jm->m", u, stiffness, w)[:, None]
        q_ww = np.einsum("im,ij,jm->m", w, stiffness, w)[:, None]
        n = certificate.CERTIFICATE_CURVE_POINTS
        r = (c + s)[:, None]
        if geometry == "edge":
            beta = np.linspace(-np.pi, np.pi, n, endpoint=False)[None, :]
            a, b = e - r * np.cos(beta), -r * np.sin(beta)
        else:
            b = np.linspace(-4.0 * e, 4.0 * e, n)[None, :]
            a = e - r + certificate.tangential_rise(b, part.radius)
        return 0.5 * (a * a * q_uu + 2 * a * b * q_uw + b * b * q_ww)

    for k_c, e, c in ((1e6, 5e-4, 1e-4), (1e7, 5e-4, 1e-4), (1e8, 5e-4, 1e-4),
                      (1e7, 5e-3, 5e-3 - 1e-10)):
        part = Chamfer(geometry=geometry, contact_stiffness=k_c,  # type: ignore[arg-type]
                       misalignment=e, clearance=c)
        curves = _ArmCurves(stiffness, part, psi)
        for force in (-20.0, 0.0, 1e-4, 1.0, 35.36, 500.0):
            s = force / k_c * rng.uniform(0.5, 1.5, psi.size)
            want = direct(part, s)
            assert np.all(want >= 0) and np.any(want > 0)
            np.testing.assert_array_equal(curves.at(s), want)
            np.testing.assert_array_equal(_arm_on_curve(stiffness, part, psi, s), want)


@pytest.mark.parametrize("speed", [1e-3, 0.2e-3])
def test_the_stated_sample_spacing_is_what_the_verifier_sampled(robot: RobotParams,
                                                                speed: float) -> None:
    """Every plan's method states the force samples' largest spacing up to the bore: the
    verifier's own histories hold no wider gap."""
    from app.convert import verification_method

    lim, part = Limits(), Chamfer()
    profile = constant_speed_profile(speed, part, lim)
    v = verify(robot, part, lim, profile, psi_count=24, grid_only=True)
    h = force_histories(robot, part, lim, profile, np.array([0.0]))
    t = np.concatenate([[0.0], h.t[h.t <= v.bore_entry]])
    assert np.max(np.diff(t)) <= v.sample_spacing * (1 + 1e-9)
    assert f"{v.sample_spacing * 1e6:.3g} µs" in verification_method(v)


def test_an_interpolant_that_leaves_the_caps_is_refused() -> None:
    """Samples each within the caps whose derivatives do not fit their positions: a last z̈
    of 1e4 m/s² made the quintic plunge 29.8 km between the last two samples, and the
    service verified it (an attack found it). Refused, naming the field and the interval."""
    t = np.array([0.0, 0.01, 10.0])
    z = np.array([0.0, 1e-4, 0.01])
    v = np.array([0.0, 0.01, 0.0])
    Profile(t, z, v, np.zeros(3))  # the same samples with z̈ = 0 are fine
    with pytest.raises(InvalidParameter, match=r"between t\[1\] and t\[2\]") as info:
        Profile(t, z, v, np.array([0.0, 0.0, 1e4]))
    assert info.value.field == "z_acceleration"


def test_a_profile_past_the_seated_depth_never_passes(robot: RobotParams) -> None:
    """The bore has no bottom in the verifier's model: a profile that goes deeper than the
    seated depth is not verified there, so it does not pass; 1 µm short of the allowance it
    still does (the default plan's own samples overshoot by 17 nm)."""
    lim, part = Limits(), Chamfer()
    base = constant_speed_profile(0.6e-3, part, lim)  # passes
    for extra, passes in ((0.99 * verify_module.VERIFY_SEATED_OVERSHOOT, True),
                          (10e-6, False)):
        z = base.z.copy()
        z[-1] += extra
        v = verify(robot, part, lim, Profile(base.t, z, base.v, base.a), psi_count=24)
        assert v.passed is passes
        if not passes:
            assert "past the seated depth" in v.reason


def test_a_short_jab_between_long_pieces_is_sampled(robot: RobotParams) -> None:
    """A 10 µm jab at 1 m/s in two 10 µs pieces, then 0.15 s and 0.2 s pieces: sampled per
    chunk of pieces, its samples were 47 µs apart, the jab's 70.8 N fell between them and the
    profile passed at 20.2 N (an attack on the service found it). The same motion with the
    jab cut into ten pieces gives the same peak."""
    lim, part = Limits(), Chamfer()
    t = np.array([0.0, 1e-5, 2e-5, 0.15002, 0.34882])
    z = np.array([0.0, 1e-5, 0.0, 6e-5, 0.01])
    tt = np.concatenate([np.linspace(0.0, 2e-5, 11), t[3:]])
    coarse = verify(robot, part, lim, Profile(t, z), psi_count=24, grid_only=True)
    dense = verify(robot, part, lim, Profile(tt, np.interp(tt, t, z)), psi_count=24,
                   grid_only=True)
    assert not coarse.passed and coarse.peak > 1.5 * lim.max_contact_force
    assert coarse.peak == pytest.approx(dense.peak, rel=1e-3)


def test_every_chunk_samples_each_of_its_pieces_16_times() -> None:
    lengths = np.array([1e-3] * 10 + [1e-5, 1e-5] + [0.15, 0.2] + [3e-4] * 9)
    groups = verify_module._chunks(lengths)
    assert [j for g in groups for j in g] == list(range(lengths.size))
    for g in groups:
        spacing = lengths[g].sum() / (verify_module.VERIFY_CHUNK_POINTS - 1)
        assert len(g) <= verify_module.VERIFY_CHUNK_PIECES
        assert spacing <= lengths[g].min() / 16 * (1 + 1e-9)


def _refined_max(monkeypatch: pytest.MonkeyPatch, score: Callable[[np.ndarray], np.ndarray]
                 ) -> float:
    """The verifier's refinement of a score over ψ (degrees in, both kinds the same) from the
    72-direction grid, with the simulation replaced by ``score``: the largest value it finds."""

    def simulate(*args: object) -> tuple[np.ndarray, np.ndarray, np.ndarray, bool]:
        psis = np.asarray(args[5])
        value = score(np.degrees(psis) % 360.0)
        return value, np.zeros(psis.size), value, False

    monkeypatch.setattr(verify_module, "_simulate", simulate)
    grid = np.linspace(0.0, 2 * math.pi, 72, endpoint=False)
    value = score(np.degrees(grid))
    _, peaks, bores, _ = verify_module._refine(None, None, None, None, None,  # type: ignore
                                               grid, value, value)
    return float(np.concatenate([value, peaks, bores]).max())


def test_a_smooth_maximum_is_located_by_the_vertex_round(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """A smooth hump between grid points: after the first round's 1° scan, three directions
    about its parabola's vertex locate it (neighbours within the resolution and the value
    tolerance), where the ordinary rounds take two more of six. Both find its top to the
    tolerance; the vertex round at least as close."""

    def score(deg: np.ndarray) -> np.ndarray:
        return np.maximum(1.0 - 1e-3 * (deg - 21.37) ** 2, 0.5)

    rounds: dict[str, list[int]] = {}
    found: dict[str, float] = {}
    for kind in ("vertex", "ordinary"):
        sampled: list[np.ndarray] = []

        def recorded(deg: np.ndarray, into: list[np.ndarray] = sampled) -> np.ndarray:
            into.append(deg)
            return score(deg)

        with monkeypatch.context() as m:
            if kind == "ordinary":
                m.setattr(verify_module, "_vertex_round", lambda *args: None)
            found[kind] = _refined_max(m, recorded)
        rounds[kind] = [d.size for d in sampled[1:]]  # after the grid's own scoring
    assert rounds["vertex"] == [10, 3]
    assert rounds["ordinary"] == [10, 6, 6]
    assert found["vertex"] >= 1.0 - VERIFY_REFINE_VALUE_RTOL
    assert found["vertex"] >= found["ordinary"]


def test_a_cusp_is_not_located_by_the_vertex_round(monkeypatch: pytest.MonkeyPatch) -> None:
    """A tooth whose sides fall by more than the value tolerance within the resolution is no
    parabola: the vertex round does not locate it, and the ordinary rounds go on to its top."""
    sampled: list[np.ndarray] = []

    def score(deg: np.ndarray) -> np.ndarray:
        sampled.append(deg)
        return np.maximum(1.0 - 0.05 * np.abs(deg - 21.37), 0.5)

    top = _refined_max(monkeypatch, score)
    sizes = [d.size for d in sampled[1:]]
    assert sizes[:2] == [10, 3] and len(sizes) > 2  # the vertex round, then ordinary rounds
    assert top >= 1.0 - VERIFY_REFINE_VALUE_RTOL


def test_the_vertex_round_is_not_used_where_bore_windows_were_simulated(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """On a damped arm the wall force its bore windows simulate has teeth over ψ narrower than
    the first round's spacing (~0.3° at 1.02 mm/s): only the ordinary rounds' scans come
    across them, so its refinement never takes the vertex round (and it is not needed for
    its verdict or its refinement)."""

    def refused(*args: object) -> None:
        raise AssertionError("the vertex round ran where bore windows were simulated")

    arm, lim, part = ibm7545_damped(), Limits(), Chamfer()
    monkeypatch.setattr(verify_module, "_vertex_round", refused)
    v = verify(arm, part, lim, constant_speed_profile(1.03e-3, part, lim))
    assert v.refined_psi.size > 0 and not v.passed  # refined, and its tooth at 31.1° found


def test_a_narrow_tooth_beside_a_broad_hump_is_found(monkeypatch: pytest.MonkeyPatch) -> None:
    """A stiff contact's maximum over ψ can be a tooth narrower than the grid beside a broader,
    lower hump that the grid sees (at 1e8 N/m the bore bound's teeth are 0.5° wide at 90 %).
    Following only the best sample of each bracket settles on the hump (0.99 here, 1 % under);
    every local maximum among the samples is followed, so the tooth's top is found."""

    def score(deg: np.ndarray) -> np.ndarray:
        hump = 0.99 - 0.02 * (deg - 20.0) ** 2
        tooth = 1.0 - 0.1 * np.abs(deg - 22.3)
        return np.maximum(np.maximum(hump, tooth), 0.5)

    grid = score(np.arange(0.0, 360.0, 5.0))
    assert grid.max() == 0.99 and int(np.argmax(grid)) == 4  # the grid sees the hump (20°)
    assert _refined_max(monkeypatch, score) >= 1.0 - VERIFY_REFINE_VALUE_RTOL


@pytest.mark.parametrize("apex", [12.34, 12.5, 57.05])
def test_a_steep_maximum_is_located_in_value_not_only_in_psi(
        monkeypatch: pytest.MonkeyPatch, apex: float) -> None:
    """A cusp falling 0.3 % per 0.1° (a tooth's top at 1e8 N/m): located to 0.1° in ψ alone it
    can be 0.15 % under; the refinement goes on until the samples either side are within
    VERIFY_REFINE_VALUE_RTOL, which bounds what a cusp can hide between them by half that."""

    def score(deg: np.ndarray) -> np.ndarray:
        return np.maximum(1.0 - 0.03 * np.abs(deg - apex), 0.2)

    assert _refined_max(monkeypatch, score) >= 1.0 - VERIFY_REFINE_VALUE_RTOL / 2


def test_the_grid_grows_with_the_contacts_fastest_mode(robot: RobotParams) -> None:
    """72 directions resolve ψ up to VERIFY_PSI_RATE (the default 1e7 N/m contact); a stiffer
    one gets proportionally more, in whole batches, and so does a smaller request."""
    lin = linearize(robot)
    stiff = (2e7, 5e7, 1e8)
    assert [grid_count(robot, Chamfer(contact_stiffness=k)) for k in (1e6, 1e7)] == [72, 72]
    # damping makes fast modes that decay, not ringing over ψ: the undamped rate counts
    assert grid_count(robot, Chamfer(contact_stiffness=1e7, contact_damping=1e6)) == 72
    counts = [grid_count(robot, Chamfer(contact_stiffness=k)) for k in stiff]
    assert counts == sorted(counts) and counts[0] > 72
    for k, n in zip(stiff, counts, strict=True):
        wanted = 72 * lin.fastest_rate(k, 0.0) / VERIFY_PSI_RATE
        assert n % VERIFY_BATCH == 0 and wanted <= n < wanted + VERIFY_BATCH
    assert counts[-1] > grid_count(robot, Chamfer(contact_stiffness=1e8), 36) > 36 * 3
    # never more than VERIFY_PSI_MAX_FACTOR times the request (an arm 10x lighter, at 1e8 N/m)
    light = robot.replace(link_masses=tuple(0.1 * m for m in robot.link_masses),
                          link_inertias=tuple(0.1 * i for i in robot.link_inertias))
    assert 72 * linearize(light).fastest_rate(1e8, 0.0) / VERIFY_PSI_RATE > 300
    assert grid_count(light, Chamfer(contact_stiffness=1e8)) == VERIFY_PSI_MAX_FACTOR * 72


def test_a_stiff_contacts_maxima_over_psi_are_found(robot: RobotParams) -> None:
    """At 3e7 N/m the maxima over ψ have structure finer than the 5° grid (the bore bound is a
    sawtooth): on 72 directions, refined, the verifier reported a peak of 38.394 N and a bore
    bound of 46.644 N, both 0.41 % under a 0.25° scan's (38.551 N at 34°, 46.835 N at 33.25°).
    Now it simulates more directions and locates every maximum in value: the reported peak and
    bound are at least a 0.05° scan's about those maxima."""
    lim, part = Limits(), Chamfer(contact_stiffness=3e7)
    profile = constant_speed_profile(0.6e-3, part, lim)
    v = verify(robot, part, lim, profile)
    assert v.psi_count == grid_count(robot, part) > 72
    lin, win = verify_module._setup(robot, part, lim, profile, 0.0)
    psis = np.radians(np.arange(32.5, 34.5, 0.05))  # 40 directions about both maxima
    peaks, _, bores, _ = verify_module._simulate(robot, part, lin, profile,
                                                 replace(win, method=v.integration), psis)
    assert v.peak >= peaks.max() * (1 - VERIFY_REFINE_VALUE_RTOL)
    assert v.bore_bound >= bores.max() * (1 - VERIFY_REFINE_VALUE_RTOL)


def test_a_jump_over_psi_ends_the_refinement(monkeypatch: pytest.MonkeyPatch) -> None:
    """A step over ψ keeps its samples either side apart at any spacing: the refinement goes
    on past the resolution, approaching the jump, and stops at VERIFY_REFINE_FLOOR with the
    best sample, just below the upper side's supremum (1)."""
    sampled: list[np.ndarray] = []

    def score(deg: np.ndarray) -> np.ndarray:
        sampled.append(deg)
        return np.where((deg > 7.0) & (deg <= 12.345), 1.0 - 0.1 * (12.345 - deg), 0.2)

    top = _refined_max(monkeypatch, score)
    assert 1.0 - 0.1 * math.degrees(VERIFY_REFINE_FLOOR) <= top < 1.0
    assert len(sampled) < 20  # rounds
    last = np.sort(sampled[-1])
    assert np.min(np.diff(last)) < math.degrees(VERIFY_REFINE_RESOLUTION) / 10


def _lane_peak(conn: object) -> None:  # in a forked child: the parent's lanes, its own threads
    lim, part = Limits(), Chamfer()
    profile = constant_speed_profile(0.6e-3, part, lim)
    psis = np.radians([10.0, 100.0, 190.0, 280.0])
    conn.send(peak_forces(ibm7545(), part, lim, profile, psis).tolist())  # type: ignore[attr-defined]


def test_the_integrator_lanes_give_every_direction_as_one_copy_does(
        robot: RobotParams) -> None:
    """Each lane is a copy of the one integrator with memory of its own: splitting a call's
    directions over the lanes changes no number, and a process forked after the lanes ran
    (its parent's pool threads gone) still integrates on them."""
    import multiprocessing as mp

    lim, part = Limits(), Chamfer()
    profile = constant_speed_profile(0.6e-3, part, lim)
    _, win = verify_module._setup(robot, part, lim, profile, 0.0)
    lanes = verify_module._integrator("chunk", win.method)
    assert len(lanes.copies) == verify_module.VERIFY_THREADS >= 2
    assert len({id(c) for c in lanes.copies}) == len(lanes.copies)
    one = verify_module._Lanes(lanes.copies[:1], lanes.expand)
    m = 5  # split 3 + 2
    psis = np.linspace(0.2, 5.0, m)
    common = [np.repeat(robot.vector()[:, None], m, axis=1),
              np.repeat(verify_module.chamfer_vector(part)[:, None], m, axis=1), psis[None, :]]
    par = np.vstack([*common, np.full((1, m), win.lengths[0] / verify_module.TIME_SCALE),
                     np.repeat(win.knots[0][:, None], m, axis=1),
                     np.repeat(win.coef[0].reshape(-1, order="F")[:, None], m, axis=1)])
    x0 = np.zeros((6, m))
    split, alone = lanes.run(x0, par), one.run(x0, par)
    assert split.shape == alone.shape == (6, m * (verify_module.VERIFY_CHUNK_POINTS - 1))
    assert np.array_equal(split, alone) and np.any(split != 0.0)
    # forked after the pool's threads started: the child makes its own
    psis4 = np.radians([10.0, 100.0, 190.0, 280.0])
    here = peak_forces(robot, part, lim, profile, psis4)
    parent, child = mp.get_context("fork").Pipe()
    proc = mp.get_context("fork").Process(target=_lane_peak, args=(child,), daemon=True)
    proc.start()
    try:
        assert parent.poll(60), "the forked child did not answer (an inherited, dead pool)"
        assert np.array_equal(np.array(parent.recv()), here)
    finally:
        proc.kill()
        proc.join(10)


def test_directions_are_simulated_alike_in_batches_of_any_size(
        robot: RobotParams, monkeypatch: pytest.MonkeyPatch) -> None:
    """Calls of at most VERIFY_CALL_MAX directions, fewer where the window is long (no call
    holds more direction-samples than one of VERIFY_BATCH over the longest window), sizes
    within one of each other, nothing padded; a direction's peak and its history do not
    depend on which call simulated it."""
    cap = verify_module.VERIFY_CALL_MAX
    longest = (verify_module.VERIFY_MAX_PIECES // verify_module.VERIFY_CHUNK_PIECES) * (
        verify_module.VERIFY_CHUNK_POINTS - 1)
    for samples, most in ((0, cap), (512, cap), (longest, VERIFY_BATCH),
                          (4 * longest, VERIFY_BATCH // 4)):
        for n in range(1, 2 * cap + 2):
            calls = verify_module._batches(n, samples)
            assert sum(calls) == n and max(calls) - min(calls) <= 1
            assert max(calls) <= most and len(calls) == -(-n // most)
    assert verify_module._batches(0) == []
    # every direction comes back where it was asked for (a batch that echoes its directions)
    seen: list[int] = []

    def echo(*args: object) -> tuple[np.ndarray, np.ndarray, np.ndarray, bool]:
        chunk = np.asarray(args[6])
        seen.append(chunk.size)
        return chunk.copy(), chunk + 1.0, chunk + 2.0, False

    lim, part = Limits(), Chamfer()
    profile = constant_speed_profile(0.6e-3, part, lim)
    lin, win = verify_module._setup(robot, part, lim, profile, 0.0)
    samples = win.times().size
    with monkeypatch.context() as m:
        m.setattr(verify_module, "_simulate_batch", echo)
        for n in range(1, 2 * cap + 2):
            psis = np.linspace(0.1, 6.0, n)
            seen.clear()
            peak, when, bound, _ = verify_module._simulate(robot, part, lin, profile, win, psis)
            assert np.array_equal(peak, psis) and np.array_equal(when, psis + 1.0)
            assert np.array_equal(bound, psis + 2.0)
            assert seen == verify_module._batches(n, samples)
    psis = np.radians(np.arange(0.0, 360.0, 15.0))  # 24: one call
    whole = peak_forces(robot, part, lim, profile, psis)
    with monkeypatch.context() as m:
        m.setattr(verify_module, "VERIFY_CALL_MAX", 5)  # 5 + 5 + 5 + 5 + 4
        assert np.array_equal(peak_forces(robot, part, lim, profile, psis), whole)
    split = peak_forces(robot, part, lim, profile, psis[:9])
    assert np.array_equal(split, whole[:9])
    one = force_histories(robot, part, lim, profile, psis[3:4])
    assert np.array_equal(one.normal[0], force_histories(robot, part, lim, profile,
                                                          psis[:9]).normal[3])


def test_an_integrator_that_fails_is_reported_with_cvodes_reason() -> None:
    """The lanes' buffer calls: a run that fails raises NotConverged with the integrator's
    own message (CVODES's flag), and one that succeeds gives the ordinary call's values to
    the bit."""
    import casadi as ca

    from solver.errors import NotConverged
    from solver.verify import _Lanes

    x, k = ca.SX.sym("x", 6), ca.SX.sym("k")
    dae = {"x": x, "p": k, "ode": -k * x}
    grid = np.linspace(0.0, 1.0, 5)[1:]
    good = ca.integrator("good", "cvodes", dae, 0.0, grid, {"reltol": 1e-10})
    bad = ca.integrator("bad", "cvodes", dae, 0.0, grid, {"max_num_steps": 2})
    x0 = np.arange(12.0).reshape(6, 2)
    par = np.array([[1.0, 3.0]])
    got = _Lanes((good, good)).run(x0, par)
    want = np.array(good.map(2)(x0=x0, p=par)["xf"])
    np.testing.assert_array_equal(got, want)
    np.testing.assert_allclose(got[:, 3], x0[:, 0] * np.exp(-1.0), rtol=1e-8)
    reason = r"verification integrator failed: (?s:.*)CV_TOO_MUCH_WORK"
    with pytest.raises(NotConverged, match=reason):
        _Lanes((bad,)).run(x0, par * 1e4)


def test_a_thread_allowance_of_one_integrates_on_one_lane_to_the_same_numbers(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """A job's part allowed one thread (solver.budget.Background: the constant-speed search
    beside the plan) integrates every direction on the caller's lane, never on the lanes'
    pool, and gets the same numbers to the bit: each direction is the same computation."""
    from solver import budget

    lim, part = Limits(), Chamfer()
    profile = constant_speed_profile(0.7e-3, part, lim)
    both = verify(ibm7545(), part, lim, profile)

    def refused() -> None:
        raise AssertionError("a one-thread verification used the lanes' pool")

    monkeypatch.setattr(verify_module, "_pool", refused)
    one = budget.Background(lambda: verify(ibm7545(), part, lim, profile), threads=1).result()
    for name in ("peak_contact_force", "grid_bore_bound", "refined_psi", "refined_peak"):
        assert np.array_equal(getattr(one, name), getattr(both, name)), name
    assert (one.peak, one.bore_bound, one.passed) == (both.peak, both.bore_bound, both.passed)
    with pytest.raises(AssertionError, match="lanes' pool"):
        verify(ibm7545(), part, lim, profile)  # without the allowance: both lanes
