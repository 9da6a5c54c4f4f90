"""No request makes the solver compile: a fixed set of integrator shapes serves every input.

Regression for the compile-time denial of service (a 1,000-sample profile took 116 s to build
and compile; every verify_psi_count and every piece-count bucket built its own integrator).
"""

from __future__ import annotations

import numpy as np

from solver import response, verify
from solver.baselines import constant_speed_profile
from solver.params import Chamfer, Limits, RobotParams
from solver.profile import Profile


def test_verifier_integrators_do_not_depend_on_the_profile_or_the_direction_count(
        robot: RobotParams, chamfer: Chamfer) -> None:
    lim = Limits()
    short = constant_speed_profile(0.8e-3, chamfer, lim)
    # the same motion resampled finely: 600 pieces before the corner instead of a handful
    t = np.linspace(0.0, short.duration, 3001)
    z, v, a = short.evaluate(t)
    fine = Profile(t, z, v, a)
    verify.prepare()  # as the service does at start-up: both windows, both methods
    built = verify._integrator.cache_info().currsize
    assert built == 2 * len(verify.INTEGRATION_METHODS)
    first = verify.verify(robot, chamfer, lim, short, psi_count=36)
    second = verify.verify(robot, chamfer, lim, fine, psi_count=41)
    stiff = Chamfer(contact_damping=1e6)  # BDF where the default contact is Adams
    third = verify.verify(robot, stiff, lim, short, psi_count=24, grid_only=True)
    assert (first.integration, third.integration) == ("adams", "bdf")
    assert verify._integrator.cache_info().currsize == built
    # and the fine resampling of the same motion is verified alike
    assert abs(second.peak - first.peak) < 0.05


def test_step_responses_compile_one_shape_for_any_sample_or_direction_count(
        robot: RobotParams) -> None:
    out = []
    sizes = []
    for count, samples in [(3, 201), (30, 1201), (1, 2)]:
        psis = np.linspace(0.0, np.pi, count, endpoint=False)
        out.append(response.step_responses(robot, 20.0, psis, duration=0.02, samples=samples))
        sizes.append(response._integrator.cache_info().currsize)
    assert sizes[0] == sizes[1] == sizes[2] <= 2
    # the chunked integration agrees with itself across grids: the same instant, two grids
    np.testing.assert_allclose(out[0][0].dx[-1], out[1][0].dx[-1], rtol=1e-6, atol=1e-12)


def test_a_profiles_one_point_z_and_crossing_time_are_its_interpolants_to_the_bit() -> None:
    """Profile.z_at (z at one time, no array overhead) is evaluate()'s z to the bit, at and
    between the samples and past the end, and crossing_time by it is the same time, to the
    bit, as bisecting evaluate()'s z, for quintic, cubic and linear profiles, depths between
    and at samples, past the end (None) and at the start (0)."""
    from solver.profile import first_crossing

    rng = np.random.default_rng(3)
    t = np.concatenate([[0.0], np.cumsum(rng.uniform(0.2e-3, 2e-3, 30))])
    z = np.concatenate([[0.0], np.cumsum(rng.uniform(0.0, 2e-5, 30))])
    v = np.gradient(z, t)
    a = np.gradient(v, t)
    for profile in (Profile(t, z, v, a), Profile(t, z, v), Profile(t, z)):
        def z_at(time: float, profile: Profile = profile) -> float:
            return float(profile.evaluate(np.array([time]))[0][0])

        times = np.concatenate([rng.uniform(0.0, t[-1] * 1.1, 200), t])
        assert [profile.z_at(time) for time in times] == list(profile.evaluate(times)[0])
        depths = [*rng.uniform(0.0, z[-1], 40), *z[[3, 10, 29]], z[-1], 0.0]
        for depth in depths:
            assert profile.crossing_time(depth) == first_crossing(t, z, z_at, depth)
        assert profile.crossing_time(z[-1] * 1.01) is None
        assert profile.crossing_time(0.0) == 0.0


def test_a_motions_one_point_z_is_its_evaluate_to_the_bit() -> None:
    """solver.axis.Motion.z_at (what its crossing time bisects) gives evaluate()'s z to the
    bit on a constant-speed motion, on a servo-sample (quintic Hermite) prefix followed by
    jerk phases, and on a constant acceleration from rest: inside the prefix, on the cubic
    pieces, at the knots and past the end."""
    from solver.axis import Motion
    from solver.baselines import constant_speed_motion

    rng = np.random.default_rng(5)
    period, n = 1e-3, 12
    t = np.arange(n + 1) * period
    states = np.stack([0.4 * t + 30 * t**2, 0.4 + 60 * t, 60 + 0 * t], axis=1) * 1e-3
    prefix = Motion(t, states, np.diff(states[:, 2]) / period, n)
    # from rest at z = 0 under a constant acceleration, z is all square: a number's tau**2
    # (pow) differed from an array's (numpy's square) at 15 of these 20,000 times
    accelerating = Motion(np.zeros(1), np.array([[0.0, 0.0, 0.2]]), np.zeros(0)).then(
        [(0.02, 0.0)])
    motions = [constant_speed_motion(0.8e-3, Chamfer(), Limits()),
               prefix.then([(3e-3, 50.0), (4e-3, -40.0), (2e-3, 0.0)]), accelerating]
    for motion in motions:
        times = np.concatenate([rng.uniform(0.0, motion.duration * 1.2, 20_000), motion.knots])
        assert [motion.z_at(time) for time in times] == list(motion.evaluate(times)[0])
    assert motions[1].hermite == n and motions[1].knots.size > n + 1
