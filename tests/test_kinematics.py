"""Holes by position (solver.kinematics): inverse kinematics against the model's own FK."""

from __future__ import annotations

import math

import numpy as np
import pytest
from fastapi.testclient import TestClient

from app.convert import hole_out, to_domain
from app.main import create_app
from app.settings import Settings
from schemas.plan import PlanRequest
from solver.errors import UnreachableHole
from solver.kinematics import inverse_kinematics, reachable_annulus
from solver.model import get_model
from solver.params import ibm7545
from tests.helpers import FakePool


def _peg(robot_lengths: tuple[float, float, float], angles: tuple[float, float, float]
         ) -> np.ndarray:
    """The peg point from the CasADi model (solver.model), independent of solver.kinematics."""
    robot = ibm7545().replace(link_lengths=robot_lengths, joint_angles=angles)
    return np.array(get_model().peg_position(np.zeros(3), robot.vector())).ravel()


@pytest.mark.parametrize("lengths", [(0.40, 0.25, 0.0), (0.35, 0.30, 0.05)])
@pytest.mark.parametrize("elbow", ["left", "right"])
def test_forward_kinematics_of_the_answer_returns_the_hole(
        lengths: tuple[float, float, float], elbow: str) -> None:
    inner, outer = reachable_annulus(lengths)
    rng = np.random.default_rng(7)
    for _ in range(200):
        r = rng.uniform(inner * 1.001, outer * 0.999)
        a = rng.uniform(-math.pi, math.pi)
        tool = rng.uniform(-math.pi, math.pi)
        # the hole whose wrist point is at (r, a)
        x = r * math.cos(a) + lengths[2] * math.cos(tool)
        y = r * math.sin(a) + lengths[2] * math.sin(tool)
        angles = inverse_kinematics(lengths, x, y, elbow=elbow, tool_angle=tool)
        np.testing.assert_allclose(_peg(lengths, angles), [x, y], rtol=0, atol=1e-9)
        assert math.remainder(sum(angles) - tool, 2 * math.pi) == pytest.approx(0.0, abs=1e-12)
        assert (angles[1] > 0) == (elbow == "left")


def test_the_default_robots_own_hole_gives_its_own_angles() -> None:
    robot = ibm7545()
    x, y = _peg(robot.link_lengths, robot.joint_angles)
    phi = sum(robot.joint_angles)
    req = PlanRequest.model_validate({"hole": {"x": x, "y": y}})
    planned, _, _ = to_domain(req)
    np.testing.assert_allclose(planned.joint_angles, robot.joint_angles, atol=1e-12)
    echo = hole_out(req)
    assert echo is not None and echo.elbow == "left" and echo.tool_angle == pytest.approx(phi)


def test_a_plan_by_hole_is_the_plan_by_the_same_joint_angles() -> None:
    """The solver sees the same robot either way: every parameter equal to round-off."""
    by_hole = PlanRequest.model_validate({"hole": {"x": 0.3, "y": -0.35, "elbow": "right",
                                                   "tool_angle": 0.4}})
    robot, chamfer, limits = to_domain(by_hole)
    by_angles = PlanRequest.model_validate({"robot": {"joint_angles": list(robot.joint_angles)}})
    again, chamfer2, limits2 = to_domain(by_angles)
    np.testing.assert_array_equal(robot.vector(), again.vector())
    assert (chamfer, limits) == (chamfer2, limits2)


def test_unreachable_and_singular_holes_are_refused_with_the_annulus() -> None:
    lengths = ibm7545().link_lengths
    inner, outer = reachable_annulus(lengths)
    l1, l2, _ = lengths
    # inside the workspace but within the margin of its circles (singular), and outside it
    for r in (0.0, 0.5 * (inner + (l1 - l2)), 0.5 * (outer + (l1 + l2)), 1.2 * outer):
        with pytest.raises(UnreachableHole) as err:
            inverse_kinematics(lengths, r, 0.0, elbow="left", tool_angle=0.0)
        assert f"{inner * 1e3:.1f}-{outer * 1e3:.1f} mm" in err.value.message
        assert err.value.field == "hole"
    for r in (1.001 * inner, 0.999 * outer):  # just inside the margin: planned
        inverse_kinematics(lengths, r, 0.0, elbow="left", tool_angle=0.0)


def test_the_service_answers_hole_errors_at_the_edge() -> None:
    pool = FakePool()
    app = create_app(Settings(worker_mode="inline", log_level="warning", warm_up=False),
                     pool=pool)
    with TestClient(app) as c:
        both = c.post("/v1/plans", json={"hole": {"x": 0.4, "y": 0.2},
                                         "robot": {"joint_angles": [0, 1.5, 0]}})
        assert both.status_code == 422
        text = both.text
        assert "hole" in text and "robot.joint_angles" in text
        far = c.post("/v1/plans", json={"hole": {"x": 0.9, "y": 0.0}})
        assert far.status_code == 422, far.text
        body = far.json()
        assert body["error"] == "unreachable_hole" and body["loc"] == ["hole"]
        assert "annulus" in body["message"]
        bad = c.post("/v1/plans", json={"hole": {"x": 0.4, "y": 0.2, "elbow": "up"}})
        assert bad.status_code == 422 and bad.json()["detail"][0]["loc"] == \
            ["hole", "elbow"]
    assert not pool.jobs  # refused before any worker


@pytest.mark.slow
def test_a_planned_hole_equals_the_plan_of_its_joint_angles(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """End to end through the worker's job: the same plan, bit for bit, from a fresh planner
    each (a shared one would start the second from the first's memory)."""
    from app import jobs
    from solver.plan import Planner

    hole = {"x": 0.45, "y": 0.2, "elbow": "left"}
    answers = []
    for body in ({"hole": hole}, None):
        monkeypatch.setattr(jobs, "_PLANNER", Planner())
        if body is None:
            angles = answers[0]["hole"]["joint_angles"]
            body = {"robot": {"joint_angles": angles}}
        answers.append(jobs.plan_job(body | {"options": {"baselines": False}}))
    by_hole, by_angles = answers
    assert by_hole["hole"]["x"] == 0.45 and by_angles["hole"] is None
    for key in ("status", "duration", "trajectory", "verification"):
        assert by_hole[key] == by_angles[key], key
