"""Cheap physical checks in the server process, before a request is queued for a worker.

The schema checks each field; these check what needs the solver's value objects (a part whose
seated depth is inside its chamfer, a self-locking chamfer, a singular arm, a misalignment the
bound cannot absorb, a profile that does not start at first contact). Each takes well under a
millisecond (the static check ~0.3 ms), so a request that can only be refused is refused at
once, also while every worker is busy, instead of after the queue.

Each function raises the same :class:`solver.errors.SolverError` the worker would, and
returns the job's estimated wall time in a worker (s on the reference machine, this repository's
2-core sandbox): the pool's wait estimate counts it (app.pool.Workload). Plans and step
responses are estimated from their size with the constants below (measured, default robot);
verifications by the verifier's own cost model (solver.verify.estimated_cost).
"""

from __future__ import annotations

import numpy as np

from app.convert import to_domain
from schemas.plan import OptionsIn, PlanRequest
from schemas.tools import ResponseRequest, VerificationRequest
from solver.bounds import check_static_feasibility
from solver.model import linearize
from solver.profile import Profile
from solver.verify import check_cost

# A fresh plan of the default shape (8 x 40), cold, verified on 72 directions: p50 4.8 s,
# p95 22 s (README, bench_speed); its baselines ~3.8 s more. Other shapes scale with their
# KKT system, psi_count x intervals, to a power (the sparse factorisations grow faster than
# the size); the verification with its direction count.
PLAN_COST_DEFAULT = 4.8
PLAN_COST_COLD = 10.7  # a cold plan, as every batch hole is (bench_batches, p50)
PLAN_COST_BASELINES = 3.8
PLAN_COST_SIZE_POWER = 1.3
PLAN_DEFAULT_SIZE = 8 * 40
VERIFY_DEFAULT_DIRECTIONS = 72
# A step response: ~0.75 s for 72 directions x 401 samples (measured), about linear in both.
RESPONSE_COST_OVERHEAD = 0.05
RESPONSE_COST_PER_SAMPLE = 2.5e-5


def plan_cost(options: OptionsIn, *, cold: bool = False) -> float:
    """Estimated wall time of a fresh plan with these options, s (``cold``: without a warm
    start from a neighbour, as batch holes are planned)."""
    size = options.psi_count * options.intervals / PLAN_DEFAULT_SIZE
    verify = options.verify_psi_count / VERIFY_DEFAULT_DIRECTIONS
    base = PLAN_COST_COLD if cold else PLAN_COST_DEFAULT
    cost = base * size**PLAN_COST_SIZE_POWER * max(verify, 1.0) ** 0.5
    return cost + (PLAN_COST_BASELINES * verify if options.baselines else 0.0)


def plan(req: PlanRequest) -> float:
    """What :meth:`solver.plan.Planner.plan` checks before it builds or solves anything; the
    plan's estimated wall time, s."""
    robot, chamfer, limits = to_domain(req)
    linearize(robot)  # singular configuration, mass matrix not positive definite
    check_static_feasibility(robot, chamfer, limits)  # self-locking, misalignment too large
    return plan_cost(req.options)


def verification(req: VerificationRequest) -> float:
    """The robot and part, and the profile as the verifier reads it; the estimated cost, s
    (TooExpensive over the budget)."""
    robot, chamfer, limits = to_domain(req.as_plan_request())
    linearize(robot)
    p = req.profile
    profile = Profile(np.array(p.t), np.array(p.z),
                      None if p.z_velocity is None else np.array(p.z_velocity),
                      None if p.z_acceleration is None else np.array(p.z_acceleration))
    return check_cost(robot, chamfer, limits, profile, req.verify_psi_count,  # before queuing
                      req.force_tolerance)


def responses(req: ResponseRequest) -> float:
    """The robot and part of a step response; its estimated wall time, s."""
    robot, _, _ = to_domain(req.as_plan_request())
    linearize(robot)
    directions = len(req.psi) if req.psi is not None else req.psi_count
    return RESPONSE_COST_OVERHEAD + RESPONSE_COST_PER_SAMPLE * directions * req.samples
