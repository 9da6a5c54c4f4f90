"""Cheap physical checks in the server process, before a request is queued for a worker.

The schema checks each field; these check what needs the solver's value objects (a part whose
seated depth is inside its chamfer, a self-locking chamfer, a singular arm, a misalignment the
bound cannot absorb, a profile that does not start at first contact). Each takes well under a
millisecond (the static check ~0.3 ms), so a request that can only be refused is refused at
once, also while every worker is busy, instead of after the queue.

Each function raises the same :class:`solver.errors.SolverError` the worker would.
"""

from __future__ import annotations

import numpy as np

from app.convert import to_domain
from schemas.plan import PlanRequest
from schemas.tools import ResponseRequest, VerificationRequest
from solver.bounds import check_static_feasibility
from solver.model import linearize
from solver.profile import Profile
from solver.verify import check_cost


def plan(req: PlanRequest) -> None:
    """What :meth:`solver.plan.Planner.plan` checks before it builds or solves anything."""
    robot, chamfer, limits = to_domain(req)
    linearize(robot)  # singular configuration, mass matrix not positive definite
    check_static_feasibility(robot, chamfer, limits)  # self-locking, misalignment too large


def verification(req: VerificationRequest) -> None:
    """The robot and part, and the profile as the verifier reads it."""
    robot, chamfer, limits = to_domain(req.as_plan_request())
    linearize(robot)
    p = req.profile
    profile = Profile(np.array(p.t), np.array(p.z),
                      None if p.z_velocity is None else np.array(p.z_velocity),
                      None if p.z_acceleration is None else np.array(p.z_acceleration))
    check_cost(robot, chamfer, limits, profile, req.verify_psi_count,  # before it is queued
               req.force_tolerance)


def responses(req: ResponseRequest) -> None:
    """The robot and part of a step response."""
    robot, _, _ = to_domain(req.as_plan_request())
    linearize(robot)
