"""Bad input raises a named error that says which field and why."""

from __future__ import annotations

import math

import numpy as np
import pytest

from solver.errors import InvalidParameter, SingularConfiguration
from solver.model import linearize
from solver.params import Chamfer, Limits, RobotParams
from solver.response import force_response, step_response


@pytest.mark.parametrize(
    ("change", "field"),
    [
        ({"link_masses": (10.0, -1.0, 2.5)}, "link_masses[1]"),
        ({"joint_stiffness": (2e4, 0.0, 150.0)}, "joint_stiffness[1]"),
        ({"joint_stiffness": (2e4, 1e4, -5.0)}, "joint_stiffness[2]"),
        ({"link_inertias": (0.1, math.nan, 0.0)}, "link_inertias[1]"),
        ({"link_lengths": (0.4, 0.25)}, "link_lengths"),
        ({"joint_angles": (0.0, 90.0, 0.0)}, "joint_angles[1]"),
        ({"payload_mass": -0.1}, "payload_mass"),
        ({"joint_damping": (0.0, math.inf, 0.0)}, "joint_damping[1]"),
    ],
)
def test_robot_rejects_bad_numbers(robot: RobotParams, change: dict, field: str) -> None:
    with pytest.raises(InvalidParameter) as info:
        robot.replace(**change)
    assert info.value.field == field
    assert field in str(info.value)


@pytest.mark.parametrize("theta2", [0.0, math.pi, 1e-5])
def test_singular_configuration(robot: RobotParams, theta2: float) -> None:
    bad = robot.replace(joint_angles=(0.0, theta2, 0.0))
    with pytest.raises(SingularConfiguration) as info:
        linearize(bad)
    assert info.value.field == "joint_angles[1]"
    with pytest.raises(SingularConfiguration):
        step_response(bad, 10.0, 0.0)


@pytest.mark.parametrize("stiffness", [(1.0, 1.0, 1.0), (2e4, 1e4, 1e-6)])
def test_an_arm_slower_than_1_hz_is_a_unit_slip(robot: RobotParams,
                                                stiffness: tuple[float, float, float]) -> None:
    soft = robot.replace(joint_stiffness=stiffness)
    with pytest.raises(InvalidParameter, match="Hz") as info:
        linearize(soft)
    assert info.value.field == "joint_stiffness"
    assert linearize(robot).natural_frequencies()[0] > 10.0  # the default rings at 13 Hz


def test_massless_arm_is_rejected(robot: RobotParams) -> None:
    bad = robot.replace(link_masses=(0.0, 0.0, 0.0), link_inertias=(0.0, 0.0, 0.0))
    with pytest.raises(InvalidParameter, match="positive definite"):
        linearize(bad)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"chamfer_angle": 0.0}, "chamfer_angle"),
        ({"chamfer_angle": math.pi / 2}, "chamfer_angle"),
        ({"friction": -0.1}, "friction"),
        ({"radius": 0.0}, "radius"),
        ({"misalignment": -1e-5}, "misalignment"),
        ({"misalignment": 5e-324}, "misalignment"),  # denormal: once an IPOPT bound error
        ({"contact_stiffness": math.nan}, "contact_stiffness"),
        ({"contact_stiffness": 1e10}, "contact_stiffness"),  # once the 300 s limit
        ({"clearance": -1e-6}, "clearance"),
        ({"clearance": 1.0}, "clearance"),
        ({"insertion_depth": 3e-5}, "insertion_depth"),  # inside the chamfer (Δz_end 40 µm)
        ({"geometry": "sphere"}, "geometry"),
    ],
)
def test_chamfer_rejects_bad_numbers(kwargs: dict, field: str) -> None:
    with pytest.raises(InvalidParameter) as info:
        Chamfer(**kwargs)
    assert info.value.field == field


def test_limits_reject_bad_numbers() -> None:
    with pytest.raises(InvalidParameter) as info:
        Limits(max_z_jerk=0.0)
    assert info.value.field == "max_z_jerk"
    with pytest.raises(InvalidParameter):
        Limits(max_contact_force=-1.0)


def test_response_rejects_bad_arguments(robot: RobotParams) -> None:
    with pytest.raises(InvalidParameter) as info:
        step_response(robot, -5.0, 0.0)
    assert info.value.field == "magnitude"
    with pytest.raises(InvalidParameter) as info:
        force_response(robot, np.array([0.0, 0.001]), np.zeros((3, 2)))
    assert info.value.field == "force"
    with pytest.raises(InvalidParameter) as info:
        force_response(robot, np.array([0.0, 0.001, 0.0005]), np.zeros((3, 2)))
    assert info.value.field == "t"
