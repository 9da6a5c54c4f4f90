"""Property tests: for random robots and parts inside the documented bounds, the planner ends
in a verified plan or a typed diagnosis, the trajectory respects every limit, the duration is
never below the physical lower bound, and "optimal" always means "verified"."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from solver.bounds import static_travel
from solver.errors import InfeasibleProblem
from solver.params import Chamfer, Limits, ibm7545
from solver.plan import Planner

# shared with the other modules through conftest's session planner
_SHARED: list[Planner] = []



@st.composite
def cases(draw: st.DrawFn) -> tuple:
    base = ibm7545()
    f = draw(st.tuples(*[st.floats(0.5, 2.0)] * 3))
    g = draw(st.tuples(*[st.floats(0.5, 2.0)] * 3))
    robot = base.replace(
        joint_stiffness=tuple(np.array(base.joint_stiffness) * f),
        link_masses=tuple(np.array(base.link_masses) * g),
        joint_angles=(0.0, math.radians(draw(st.floats(30.0, 150.0))), base.joint_angles[2]))
    chamfer = Chamfer(contact_stiffness=10 ** draw(st.floats(6.0, 8.0)))
    limits = Limits(max_contact_force=draw(st.floats(10.0, 100.0)),
                    max_z_jerk=draw(st.one_of(st.none(), st.floats(1e4, 1e6))))
    # misalignment as a fraction of what the arm absorbs at the bound: mostly feasible, some
    # not (those must be diagnosed)
    travel = static_travel(robot, chamfer, limits,
                           np.linspace(0.0, 2 * math.pi, 360, endpoint=False))
    e = float(np.clip(draw(st.floats(0.1, 1.2)) * travel.min(), 0.02e-3, 0.2e-3))
    return robot, chamfer.replace(misalignment=e), limits


@pytest.fixture(autouse=True)
def _session_planner(planner: Planner) -> None:
    _SHARED[:] = [planner]


def _check(robot, chamfer, limits) -> None:  # type: ignore[no-untyped-def]
    try:
        p = _SHARED[0].plan(robot, chamfer, limits)
    except InfeasibleProblem as exc:
        assert exc.code in ("misalignment_too_large", "self_locking_chamfer",
                            "insertion_too_slow")
        return
    v = p.verification
    assert (p.status == "optimal") == (v.passed and p.solver.success)  # never a false pass
    if v.passed:
        assert v.peak <= v.force_bound * (1 + v.tolerance)
    assert p.duration >= p.lower_bound.time
    assert p.z[0] == 0 and p.z_velocity[0] == 0
    assert np.all(np.abs(p.z_velocity) <= limits.max_z_velocity * (1 + 1e-6))
    assert np.all(np.abs(p.z_acceleration) <= limits.max_z_acceleration * (1 + 1e-6))
    if limits.max_z_jerk is not None:
        assert np.all(np.abs(p.motion.jerk) <= limits.max_z_jerk * (1 + 1e-6))
    assert p.z[-1] == pytest.approx(chamfer.insertion_depth) and abs(p.z_velocity[-1]) < 1e-12


# slow since the default run passed 10 minutes on a clean 2-core clone (85 s here); the
# derandomised cases stay, beside the long run's random ones
@pytest.mark.slow
@given(cases())
@settings(max_examples=3, deadline=None, derandomize=True,
          suppress_health_check=list(HealthCheck))
def test_planner_properties_bounded(case: tuple) -> None:
    _check(*case)


@pytest.mark.slow
@given(cases())
@settings(max_examples=60, deadline=None, suppress_health_check=list(HealthCheck))
def test_planner_properties_long(case: tuple) -> None:
    _check(*case)
