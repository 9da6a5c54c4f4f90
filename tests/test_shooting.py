"""The NLP's multiple-shooting method (solver.nlp, Shape.method == "shooting"): its sub-step
against the exact free arm, the sub-step rule, shape validation, and a verified default plan."""

from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path
from typing import get_args

import numpy as np
import pytest

from schemas.plan import Method
from solver.constants import (
    NLP_GUESS_HORIZON,
    PLAN_METHODS,
    SHOOTING_AMPLITUDE_LOSS,
    SHOOTING_MAX_SUBSTEPS,
    SHOOTING_PHASE,
    SHOOTING_SUBSTEPS,
)
from solver.errors import InvalidParameter
from solver.nlp import (
    _P_MATRICES,
    ProblemData,
    Shape,
    _substep_function,
    fastest_mode,
    shooting_substeps,
)
from solver.params import Chamfer, Limits, RobotParams, ibm7545
from solver.plan import Plan, Planner, plan_shape, problem_data
from solver.planning_model import expm

ROBOT = ibm7545()
ROOT = Path(__file__).resolve().parents[1]


def _data(robot: RobotParams = ROBOT, chamfer: Chamfer | None = None) -> ProblemData:
    chamfer = chamfer or Chamfer()
    limits = Limits()
    return problem_data(robot, chamfer, limits, sample_period=1e-3, time_scale=7e-3,
                        horizon_depth=chamfer.checked_corner(limits.max_contact_force))


def test_shapes_name_the_method_and_substeps_they_refuse() -> None:
    with pytest.raises(InvalidParameter) as exc:
        Shape(8, 40, "euler")
    assert exc.value.field == "method"
    with pytest.raises(InvalidParameter) as exc:
        Shape(8, 40, "shooting", 0)
    assert exc.value.field == "substeps"
    with pytest.raises(InvalidParameter) as exc:
        Shape(8, 40, "shooting", SHOOTING_MAX_SUBSTEPS + 1)
    assert exc.value.field == "substeps"
    with pytest.raises(InvalidParameter) as exc:
        Shape(8, 40, "collocation", 2)  # collocation has its degree, not sub-steps
    assert exc.value.field == "substeps"
    assert Shape(8, 40, "shooting", 3).points == 3


@pytest.mark.parametrize("damped", [False, True])
def test_one_substep_is_the_exact_free_arm_to_fifth_order(damped: bool) -> None:
    """Out of contact, a sub-step is one classical Runge-Kutta step of the free arm: it agrees
    with the exact solution (the matrix exponential of the state matrix) to within its local
    error bound κ(V) |λ dt|^5 e^|λ dt| / 120 (V the state matrix's eigenvectors), and halving
    the step cuts the error by about 2^5."""
    robot = ROBOT.replace(joint_damping=(10.153, 1.549, 0.0419)) if damped else ROBOT
    data = _data(robot)
    p = data.vector()
    a, b, c = (p[9 * i:9 * i + 9].reshape(3, 3, order="F") for i in range(3))
    state = np.block([[np.zeros((3, 3)), np.eye(3)],
                      [-np.linalg.solve(a, c), -np.linalg.solve(a, b)]])
    lam, vec = np.linalg.eig(state)
    omega = float(np.max(np.abs(lam)))
    kappa = float(np.linalg.cond(vec))
    fn = _substep_function()
    x0 = np.array([0.3, -0.2, 0.1, 0.5, 0.4, -0.3])
    zs = np.array([-1e3, 0.0, 0.0])  # far above the chamfer: no contact force at all
    errors = []
    for phase in (0.5, 0.25):
        h = phase / omega
        x_exact = expm(state * h) @ x0
        # x1 = exact end: the residual is exact minus the Runge-Kutta step (σ = 0, φ = 1)
        res, _ = fn(h, zs, 0.0, x0, x_exact, np.array([0.0, 0.0, 1.0]), p)
        res = np.array(res).ravel()
        assert abs(res[6]) < 1e-6  # the normal force out of contact: smax of a deep gap
        err = float(np.linalg.norm(res[:6]) / np.linalg.norm(x0))
        assert err <= kappa * phase**5 * math.exp(phase) / 120, (phase, err, kappa)
        errors.append(err)
    assert 16.0 < errors[0] / errors[1] < 64.0  # fifth order locally


def _loss(turn: float, steps: int) -> float:
    """RK4's loss of amplitude of a mode turning ``turn`` rad over ``steps`` equal steps: one
    minus the product of |R(iφ)| = √(1 − φ⁶/72 + φ⁸/576) (exact for the classical step)."""
    phi = turn / steps
    return 1.0 - math.sqrt(1 - phi**6 / 72 + phi**8 / 576) ** steps


@pytest.mark.parametrize("stiffness", [1e7, 3e7, 1e8])
def test_the_substeps_keep_rk4s_damping_of_the_fastest_mode_small(stiffness: float) -> None:
    """The fewest allowed sub-steps (SHOOTING_SUBSTEPS) that keep the phase per step at most
    SHOOTING_PHASE and RK4's numerical damping of the fastest mode over the nominal horizon at
    most SHOOTING_AMPLITUDE_LOSS (checked here with the exact amplification factor, where the
    rule uses its leading term)."""
    data = _data(chamfer=Chamfer(contact_stiffness=stiffness))
    q = shooting_substeps(data, 40)
    assert q in SHOOTING_SUBSTEPS
    turn = fastest_mode(data) * NLP_GUESS_HORIZON
    assert turn / (40 * q) <= SHOOTING_PHASE
    assert _loss(turn, 40 * q) <= SHOOTING_AMPLITUDE_LOSS * 1.01
    fewer = [c for c in SHOOTING_SUBSTEPS if c < q]
    if fewer:  # the next allowed count down would break one of the two
        assert (turn / (40 * fewer[-1]) > SHOOTING_PHASE or
                _loss(turn, 40 * fewer[-1]) > SHOOTING_AMPLITUDE_LOSS * 0.99)
    assert shooting_substeps(_data(), 40) == 2  # the default arm: two RK4 steps per interval
    with pytest.raises(InvalidParameter) as exc:
        shooting_substeps(_data(chamfer=Chamfer(contact_stiffness=1e8)), 4)  # too few intervals
    assert exc.value.field == "intervals"


def test_the_substep_reads_the_nlps_parameter_layout() -> None:
    """The parameter vector's matrices are where the sub-step takes them (A, B, C first)."""
    data = _data()
    p = data.vector()
    np.testing.assert_array_equal(p[0:9].reshape(3, 3, order="F"), data.A)
    np.testing.assert_array_equal(p[18:27].reshape(3, 3, order="F"), data.C)
    assert _P_MATRICES == 45


@pytest.fixture(scope="module")
def shooting_plan(planner: Planner, robot: RobotParams, chamfer: Chamfer) -> Plan:
    return planner.plan(robot, chamfer, Limits(), method="shooting")


def test_the_shooting_plan_of_the_default_is_verified(shooting_plan: Plan) -> None:
    """Judged by the same independent verifier as collocation's, the bound as a bound."""
    assert shooting_plan.status == "optimal", shooting_plan.message
    v = shooting_plan.verification
    assert v.passed and v.psi_count >= 72 and v.tolerance == 0.0
    assert v.peak <= v.force_bound and v.bore_bound <= v.force_bound
    assert v.reached_end and v.reached_depth
    assert shooting_plan.duration >= shooting_plan.lower_bound.time
    assert "multiple shooting, 2 RK4 sub-step(s)" in shooting_plan.solver.name
    # the NLP's own forces (rows of g, not variables) are within its bound
    assert shooting_plan.predicted_force.shape == (8, shooting_plan.t.size)
    assert float(shooting_plan.predicted_force.max()) <= v.force_bound * (1 + 1e-6)
    assert float(shooting_plan.predicted_force.max()) > 0.5 * v.force_bound


def test_both_methods_plan_the_default_within_a_percent(shooting_plan: Plan,
                                                        planner: Planner, robot: RobotParams,
                                                        chamfer: Chamfer) -> None:
    """Two discretisations of the same planning model: the same optimum to within their
    discretisation errors (measured 24.811 against 24.831 ms, under the certificate's former
    flat allowance)."""
    colloc = planner.plan(robot, chamfer, Limits(), method="collocation")
    assert colloc.status == "optimal"
    assert math.isclose(shooting_plan.duration, colloc.duration, rel_tol=0.01)


def test_auto_plans_with_shooting_where_two_substeps_do_and_compiled() -> None:
    """auto: shooting at 2 sub-steps for the default arm; collocation for a contact that needs
    4, and for any contact where nothing is compiled (a subprocess: JIT is decided once per
    process)."""
    robot, limits = ibm7545(), Limits()
    assert plan_shape(robot, Chamfer(), limits) == Shape(8, 40, "shooting", 2)
    stiff = Chamfer(contact_stiffness=3e7)
    assert plan_shape(robot, stiff, limits) == Shape(8, 40, "collocation")
    assert plan_shape(robot, stiff, limits, method="shooting") == Shape(8, 40, "shooting", 4)
    with pytest.raises(InvalidParameter) as exc:
        plan_shape(robot, Chamfer(), limits, method="euler")
    assert exc.value.field == "method"
    assert get_args(Method) == PLAN_METHODS  # the schema offers what the planner takes
    code = ("from solver.params import *; from solver.plan import plan_shape;"
            "print(plan_shape(ibm7545(), Chamfer(), Limits()).method)")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120, check=False, cwd=ROOT,
                         env={**os.environ, "PYTHONPATH": str(ROOT),
                              "SCARA_INSERT_JIT_COMPILER": "none"})
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "collocation"
