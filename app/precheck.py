"""Cheap physical checks in the server process, before a request is queued for a worker.

The schema checks each field; these check what needs the solver's value objects (a part whose
seated depth is inside its chamfer, a self-locking chamfer, a singular arm, a misalignment the
bound cannot absorb, a profile that does not start at first contact). Each takes well under a
millisecond (the static check ~0.3 ms), so a request that can only be refused is refused at
once, also while every worker is busy, instead of after the queue.

Each function raises the same :class:`solver.errors.SolverError` the worker would, and
returns the job's estimate (s on the reference machine, this repository's 2-core sandbox):
plans and step responses their wall time in a worker, estimated from their size with the
constants below (measured, default robot); verifications their CPU time, by the verifier's
own cost model (solver.verify.estimated_cost), whose wall time is :func:`verification_wall`.
The estimates set each job's limit (:func:`job_limit`); what the pool's wait estimate
(app.pool.Workload) counts is the time expected, :func:`expected_wall`.
"""

from __future__ import annotations

import os

import numpy as np

from app.convert import to_domain
from schemas.plan import OptionsIn, PlanRequest
from schemas.tools import ResponseRequest, VerificationRequest
from solver.bounds import check_static_feasibility
from solver.constants import VERIFY_COST_OVERHEAD, VERIFY_THREADS
from solver.model import linearize
from solver.profile import Profile
from solver.verify import check_cost, damped, grid_count

# A fresh plan of the default shape (8 x 40), cold, verified on 72 directions: p50 4.8 s,
# p95 22 s (README, bench_speed); its baselines 6.0 s (the default plan's, in the start-up's
# plan below, at 8cea20f: the constant speed 5.1-6.7 s, its four near-limit trials each a grid
# and a refinement, and the synthesis 0.8-1.1 s; twice in one process). Other shapes scale
# with their KKT system, psi_count x intervals, to a power (the sparse factorisations grow
# faster than the size); the verification with the directions asked for. A damped arm's
# checks simulate bore windows until the energy has provably decayed: measured on the damped
# preset against the default in one run, its loop took PLAN_COST_DAMPED times as long and its
# baselines PLAN_COST_DAMPED_BASELINES.
PLAN_COST_DEFAULT = 4.8
PLAN_COST_COLD = 10.7  # a cold plan, as every batch hole is (bench_batches, p50)
PLAN_COST_BASELINES = 6.0
PLAN_COST_SIZE_POWER = 1.3
PLAN_COST_DAMPED = 3.6
PLAN_COST_DAMPED_BASELINES = 1.9
# A stiff contact: the verifier's directions grow with it (solver.verify.grid_count) and so do
# its integration steps in each. Measured at k_c 3e7 N/m (twice the default's directions)
# against the default, in one run: a whole verification 5.4x, the baselines 4.8x, the loop
# 12.8x (746 IPOPT iterations, three calms; the planning loop's time budget stops what the
# estimate does not see). Cost grows as the direction factor to this power.
PLAN_COST_STIFF_POWER = 2.0
# Room after a planning loop stopped at its time budget (app.jobs.plan_job): the answer's
# whole verification (default: grid 0.4 s and refinement 1.0 s), in the loop's estimate
# otherwise
PLAN_COST_ANSWER = 1.4
# The default plan at start-up (app.main's prime, which measures the machine): the workers'
# warm-up has planned it already, so it is one warm IPOPT iteration from its own remembered
# solution and the whole verification (1.65 and 2.2 s, in the same process as the baselines
# above), and its baselines. At 1.2 + 4.8 s the prime read this machine, the reference, as
# 1.12-1.51x slower than itself (three starts), and every estimate by that much longer.
PLAN_COST_PRIME_SOLVE = 2.0
PLAN_DEFAULT_SIZE = 8 * 40
VERIFY_DEFAULT_DIRECTIONS = 72
# A step response: ~0.75 s for 72 directions x 401 samples (measured), about linear in both.
RESPONSE_COST_OVERHEAD = 0.05
RESPONSE_COST_PER_SAMPLE = 2.5e-5


JOB_LIMIT_FACTOR, JOB_LIMIT_MARGIN = 2.0, 5.0  # a job's limit: factor x its estimate + margin, s
# What a job is expected to take, as a share of its estimate: the wait a refused request is
# told (Retry-After) and the wait of the jobs queued after it. The estimates above are
# upper-side on purpose, because they set the limits (a job is held to twice its estimate
# and 5 s, and a plan's loop gets its estimate's share of that); counted whole, they made
# Retry-After 1.9-2.9x the time really left (bench_service H at 8cea20f). Each share is wall
# time over this machine's estimate (the reference's times the speed factor), median per
# kind, from benchmarks/bench_service.py E (12 fresh jobs one after the other on one worker:
# 7 plans, 3 verifications, 2 step responses), the geometric mean of two runs 20 minutes
# apart whose medians differed by up to 1.34x (this machine's own drift): plans 0.80 and 1.00,
# verifications 0.54 and 0.72, step responses 0.69 and 0.60. (The first run's server read its
# speed factor as 1.12 from the start-up plan's stale estimate; its ratios are taken at the
# factor 1.0 that estimate now gives.) Within a run plans spread 0.3-2.0: a warm neighbour
# without baselines the least, a stiff contact the most. Batch holes are not measured: their
# estimate counts whole.
EXPECTED_SHARE = {"plan": 0.89, "verifications": 0.62, "responses": 0.64}


def verification_wall(cost: float, parallel: int) -> float:
    """A verification's expected wall time (s) from its estimated CPU time ``cost`` (s,
    :func:`solver.verify.estimated_cost`): its directions run on VERIFY_THREADS threads,
    ``parallel`` of them at once (the cores each worker has to itself). What the wait for a
    worker counts; its limit stays on the CPU time (a worker that shares its cores takes
    that long).

    Measured (benchmarks/bench_service.py ``H``, one worker on 2 cores): a 0.5 s dwell at 72
    directions, estimated at 24.4 CPU-s, answered in 8.0 s; the plans refused meanwhile were
    told Retry-After 26-28 s where the CPU time counted as wall time."""
    return VERIFY_COST_OVERHEAD + max(cost - VERIFY_COST_OVERHEAD, 0.0) / max(1, parallel)


def expected_wall(kind: str, estimate: float, parallel: int) -> float:
    """The wall time (s, the estimate's machine) a job of ``kind`` estimated at ``estimate``
    (s; a verification's in CPU-seconds, run ``parallel`` threads at once) is expected to
    take: what the wait for a worker counts (EXPECTED_SHARE of the estimate's wall time)."""
    wall = verification_wall(estimate, parallel) if kind == "verifications" else estimate
    return EXPECTED_SHARE.get(kind, 1.0) * wall


def verification_parallelism(workers: int) -> int:
    """Threads of one verification that run at once with ``workers`` workers on this
    machine's cores (at least 1, at most VERIFY_THREADS)."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else \
        (os.cpu_count() or 1)  # the cores this process may use, not the machine's
    return max(1, min(VERIFY_THREADS, cores // max(1, workers)))


def job_limit(estimate: float) -> float:
    """The time limit (s) a job estimated at ``estimate`` (s, this machine) is held to."""
    return JOB_LIMIT_FACTOR * estimate + JOB_LIMIT_MARGIN


def hole_cost(payload: dict[str, object]) -> float:
    """Estimated wall time of one batch hole (a plan request, planned cold), s on the
    reference machine: its own arm, part and options, as :func:`plan` counts a plan's."""
    loop, _, base = plan_parts(PlanRequest.model_validate(payload), cold=True)
    return loop + base


def plan_cost(options: OptionsIn, *, cold: bool = False) -> float:
    """Estimated wall time of a fresh plan of the default arm with these options, s
    (``cold``: without a warm start from a neighbour, as batch holes are planned)."""
    loop, _, base = plan_parts(PlanRequest(options=options), cold=cold)
    return loop + base


def plan_parts(req: PlanRequest, *, cold: bool = False) -> tuple[float, float, float]:
    """Estimated wall times (s, reference machine) of a fresh plan's parts: its planning loop
    (solves and checks; ``cold``: without a warm start from a neighbour), a whole
    verification of its answer, and its baselines (0 when not asked for). The arm and part
    count through the verifier's direction count and damping."""
    robot, chamfer, _ = to_domain(req)
    o = req.options
    size = o.psi_count * o.intervals / PLAN_DEFAULT_SIZE
    asked = o.verify_psi_count / VERIFY_DEFAULT_DIRECTIONS
    # the contact's own factor: more directions, and finer integration steps in each
    stiff = (grid_count(robot, chamfer, VERIFY_DEFAULT_DIRECTIONS) /
             VERIFY_DEFAULT_DIRECTIONS) ** PLAN_COST_STIFF_POWER
    dissipates = damped(robot, chamfer)
    loop = ((PLAN_COST_COLD if cold else PLAN_COST_DEFAULT) * size**PLAN_COST_SIZE_POWER *
            max(asked, 1.0) ** 0.5 * stiff * (PLAN_COST_DAMPED if dissipates else 1.0))
    answer = PLAN_COST_ANSWER * asked * stiff * (PLAN_COST_DAMPED if dissipates else 1.0)
    base = (PLAN_COST_BASELINES * asked * stiff *
            (PLAN_COST_DAMPED_BASELINES if dissipates else 1.0)) if o.baselines else 0.0
    return loop, answer, base


def prime_cost() -> float:
    """Estimated wall time of the default plan at start-up, after the workers' warm-up, s."""
    return PLAN_COST_PRIME_SOLVE + PLAN_COST_BASELINES


def plan(req: PlanRequest) -> float:
    """What :meth:`solver.plan.Planner.plan` checks before it builds or solves anything; the
    plan's estimated wall time, s (its loop and baselines, :func:`plan_parts`)."""
    robot, chamfer, limits = to_domain(req)
    linearize(robot)  # singular configuration, mass matrix not positive definite
    check_static_feasibility(robot, chamfer, limits)  # self-locking, misalignment too large
    loop, _, base = plan_parts(req)
    return loop + base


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
