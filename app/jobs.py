"""The work a solver worker does: JSON-able dict in, JSON-able dict out, never an exception.

Errors come back as ``{"error": code, "message": ..., "field": ...}`` so that a worker never
dies of a bad request; only a crash or a kill ends it.
"""

from __future__ import annotations

import contextlib
import functools
import gc
import logging
import math
import os
import socket
import time
import traceback
import uuid
from collections.abc import Callable
from typing import Any

import numpy as np

from app import precheck
from app.convert import (
    baseline_settings,
    error_location,
    hole_out,
    to_domain,
    to_response,
    verification_fields,
)
from app.settings import get_settings
from schemas.plan import PlanRequest
from schemas.tools import (
    ResponseRequest,
    ResponseSeries,
    ResponsesOut,
    VerificationRequest,
    VerificationResult,
)
from solver.baselines import (
    Baselines,
    ConstantSpeedBaseline,
    SpeedMemory,
    constant_speed_beside,
    step_synthesis_baseline,
    synthesis_not_computed,
)
from solver.budget import Background, answer_by, remaining, time_limit
from solver.errors import SolverError, Stopped
from solver.nlp import Shape, drop_shapes, release_freed_memory
from solver.plan import Planner, plan_shape
from solver.planning_model import prepare as prepare_planning_model
from solver.profile import Profile
from solver.response import step_responses
from solver.verify import check_cost, verify
from solver.verify import prepare as prepare_verifier

log = logging.getLogger("scara_insert")

_PLANNER = Planner()
# the worker's constant-speed searches, for the next similar request's (not a batch hole's)
_SPEEDS = SpeedMemory()
PLAN_MIN_STEP_BUDGET = 0.5  # s: a step that starts at the job's limit still gets a short go
SYNTHESIS_ROOM = 2.0  # see plan_job


@functools.cache
def default_shape() -> Shape:
    """The NLP shape of the default request (the schema's psi_count, intervals and method, and
    for shooting the default arm's sub-steps), built at start-up and kept when idle."""
    req = PlanRequest()
    o = req.options
    return plan_shape(*to_domain(req), psi_count=o.psi_count, intervals=o.intervals,
                      method=o.method, sample_period=o.sample_period,
                      force_tolerance=o.force_tolerance)


def prepare() -> None:
    """Build the default shape's solvers and the verifier's integrators (what a batch worker
    needs before its first hole; a Dask worker's plugin, app.batches.SolverPlugin)."""
    _PLANNER.prepare(default_shape())
    prepare_verifier()


def warm_up() -> None:
    """Build the default shape's solvers, every verifier integrator (both windows, both
    methods) and the servo method's planning model for the default request, seed the
    warm-start memory and compile the step response's, at start-up."""
    _PLANNER.prepare(default_shape())
    prepare_verifier()
    req = PlanRequest()
    robot, chamfer, _ = to_domain(req)
    prepare_planning_model(robot, chamfer, req.options.sample_period)  # the servo method's
    plan_job(req.model_dump(mode="json") | {"options": {"baselines": False}})
    responses_job({})


def tidy() -> None:
    """After a job (worker processes): hand the memory the allocator kept back to the system
    (:func:`solver.nlp.release_freed_memory`)."""
    release_freed_memory()


def idle() -> None:
    """A worker with nothing to do for a while (app.pool.WORKER_IDLE_RELEASE): forget the
    solvers of every NLP shape but the default one, unless ``keep_shapes`` is set, and trim.
    So an idle worker holds the default shape's memory, whatever its last requests built
    (16 x 160: ~1.5 GB), while a run of requests of one shape (a batch) builds it once."""
    if not get_settings().keep_shapes:
        dropped = drop_shapes({default_shape()})
        if dropped:
            _PLANNER.forget(set(dropped))
            gc.collect()  # the solvers' CasADi objects, before the allocator is trimmed
    release_freed_memory()


def _error(exc: SolverError | Stopped) -> dict[str, Any]:
    return {"error": exc.code, "message": exc.message, "loc": error_location(exc.field)}


def run(kind: str, payload: dict[str, Any], seconds: float | None = None,
        stop: Callable[[], bool] | None = None, stated: float | None = None) -> dict[str, Any]:
    """Dispatch one job; every failure is returned as data.

    The job stops by itself (``{"error": "timeout"}`` or ``"cancelled"``) within one solver
    step once it has run ``seconds`` or ``stop()`` is true (:mod:`solver.budget`); its
    message names ``stated`` (the request's limit) where that is given.
    """
    try:
        with time_limit(seconds, stop, stated=stated):
            if kind == "plan":
                return plan_job(payload)
            if kind == "responses":
                return responses_job(payload)
            if kind == "verifications":
                return verification_job(payload)
            if kind == "batch_plan":
                return batch_plan_job(payload)
        return {"error": "unknown_job", "message": f"unknown job {kind!r}", "loc": []}
    except (SolverError, Stopped) as exc:
        return _error(exc)
    except Exception as exc:  # a bug, not a bad request: report it, keep the worker alive
        return {"error": "internal_error", "message": f"{type(exc).__name__}: {exc}",
                "loc": [], "trace": traceback.format_exc(limit=5)}


def _share(own: float, after: float) -> float | None:
    """Seconds a step may take (None: the job has no time limit): the share ``own`` is of
    ``own + after`` (estimates, s) of what is left of the job's limit. A ratio of estimates,
    so it holds on a machine of any speed."""
    left = remaining()
    if left is None:
        return None
    return max(left * own / (own + after), PLAN_MIN_STEP_BUDGET)


def plan_job(payload: dict[str, Any], *, warm_start: bool = True, held: bool = True
             ) -> dict[str, Any]:
    """A plan, its baselines and the floor, within the job's time limit (``held``; a batch
    hole is not: its result must not depend on the machine or its load).

    In order of what the answer needs: the plan (its loop given its estimate's share of the
    time left, app.precheck.plan_parts), the best constant speed (half the baselines' share:
    it is the floor), the floor, then the paper's synthesis, which is not computed where the
    time left is less than SYNTHESIS_ROOM times what the constant speed and the floor took
    (its search costs about as much; the reason says so). Each stops optimising or searching
    at its share (solver.budget.answer_by), so that a plan is answered, verified, within its
    limit rather than cut off at it.

    The best constant speed's search needs nothing of the plan and runs beside it
    (solver.budget.Background): IPOPT keeps one core busy, the search's verifier takes the
    other (one lane while the plan runs, both after). Its answer-by time is the later of the
    share it would have after the plan's whole share and the share it would have had after
    the plan as it went, so it stops no sooner than in order. Its answer is the request's
    alone where no answer-by time stops it (always in a batch, and with a time limit
    wherever the search ends before its share) and, in a batch, nothing it remembers: outside
    one (``warm_start``) it starts from the worker's memory of similar searches
    (solver.baselines.SpeedMemory), which moves its first trial and so can move its answer
    (measured within 0.50 %; more where the verified score is not monotone in the speed).
    """
    req = PlanRequest.model_validate(payload)
    robot, chamfer, limits = to_domain(req)
    o = req.options
    loop, answer, base_cost = precheck.plan_parts(req)

    def share(own: float, after: float) -> float | None:
        return _share(own, after) if held else None

    extra = baseline_settings(o)
    beside: Background[ConstantSpeedBaseline] | None = None
    if o.baselines:
        # the best constant speed does not depend on the plan: searched beside it, with the
        # share it would have after the plan's whole one (and more once the plan is done)
        beside = constant_speed_beside(
            robot, chamfer, limits,
            answer_seconds=share(base_cost / 2, loop + answer + base_cost / 2),
            memory=_SPEEDS if warm_start else None, **extra)
    with beside or contextlib.nullcontext():  # a plan that raises abandons the search
        p = _PLANNER.plan(robot, chamfer, limits, psi_count=o.psi_count, intervals=o.intervals,
                          sample_period=o.sample_period, verify_psi_count=o.verify_psi_count,
                          force_tolerance=o.force_tolerance, warm_start=warm_start,
                          method=o.method, time_budget=share(loop, answer + base_cost))
    base = None
    if beside is not None:
        planned = p.duration
        # every lane now, and at least the share it would have had after the plan
        beside.widen(share(base_cost / 2, answer + base_cost / 2))
        constant = beside.result()
        t0 = time.monotonic()
        # never slower than a verified constant speed we have computed
        p = _PLANNER.floor(p, constant, robot, chamfer, limits,
                           sample_period=o.sample_period, verify_psi_count=o.verify_psi_count,
                           force_tolerance=o.force_tolerance)
        spent, left = beside.seconds + time.monotonic() - t0, remaining()
        if held and left is not None and left < SYNTHESIS_ROOM * spent:
            synthesis = synthesis_not_computed(chamfer, limits, (
                f"{left:.3g} s were left of the plan's time limit, less than {SYNTHESIS_ROOM:g}"
                f" x the {spent:.3g} s the constant speed and the floor took"))
        else:
            with answer_by(share(1.0, 1.0)):  # half: its trial in flight runs past it
                synthesis = step_synthesis_baseline(robot, chamfer, limits,
                                                    plan_duration=planned, **extra)
        base = Baselines(constant, synthesis)
    return to_response(p, base, payload.get("request_id", str(uuid.uuid4())),
                       domain=(robot, chamfer, limits), tolerance=o.force_tolerance,
                       hole=hole_out(req)).model_dump(
        mode="json")


def batch_plan_job(payload: dict[str, Any]) -> dict[str, Any]:
    """One hole of a batch: ``{"plan": the plan response, "host", "pid", "seconds",
    "cpu_seconds"}`` (its wall and CPU time, s).

    A solver error (an unreachable hole, an infeasible part) is the row's ``error``.
    Planned cold (no warm start from this worker's earlier plans), so that a hole's plan does
    not depend on which worker, pool or cluster, planned it or in which order: the same batch
    gives the same results everywhere (tests/test_batches.py).
    """
    t0, cpu = time.perf_counter(), time.process_time()
    try:
        out = {"plan": plan_job(payload, warm_start=False, held=False)}
    except SolverError as exc:  # a per-row error (unreachable, infeasible), from this worker
        out = _error(exc)
    return out | {"host": socket.gethostname(), "pid": os.getpid(),
                  "seconds": time.perf_counter() - t0, "cpu_seconds": time.process_time() - cpu}


def responses_job(payload: dict[str, Any]) -> dict[str, Any]:
    req = ResponseRequest.model_validate(payload)
    robot, chamfer, limits = to_domain(req.as_plan_request())
    magnitude = req.force if req.force is not None else \
        limits.max_contact_force * chamfer.lateral_factor
    psi = list(req.psi) if req.psi is not None else \
        np.linspace(0.0, 2 * math.pi, req.psi_count, endpoint=False).tolist()
    # any direction count runs on the solver's one compiled shape (solver.response)
    rs = step_responses(robot, magnitude, np.array(psi), duration=req.duration,
                        samples=req.samples, chamfer=chamfer)
    series = [ResponseSeries(
        psi=float(r.psi[0]), dx=r.dx.tolist(), dy=r.dy.tolist(), dr=r.dr.tolist(),
        phi=r.phi.tolist(), dz_compat=r.dz_compat.tolist() if r.dz_compat is not None else [],
        tau=r.tau.T.tolist()) for r in rs]
    return ResponsesOut(force=magnitude, t=rs[0].t.tolist(), responses=series).model_dump(
        mode="json")


def verification_job(payload: dict[str, Any]) -> dict[str, Any]:
    req = VerificationRequest.model_validate(payload)
    robot, chamfer, limits = to_domain(req.as_plan_request())
    prof = req.profile
    profile = Profile(np.array(prof.t), np.array(prof.z),
                      None if prof.z_velocity is None else np.array(prof.z_velocity),
                      None if prof.z_acceleration is None else np.array(prof.z_acceleration))
    estimate = check_cost(robot, chamfer, limits, profile, req.verify_psi_count,
                          req.force_tolerance)
    cpu = time.process_time()
    # a failing grid is the verdict: its refinement would only locate how far it fails, at
    # many times the grid's cost (so the job stays within its estimate, which it is held to)
    v = verify(robot, chamfer, limits, profile, psi_count=req.verify_psi_count,
               tolerance=req.force_tolerance, refine_failures=False)
    # the cost model against what the job took (solver.verify.estimated_cost)
    log.info("verification cost", extra={"fields": {
        "estimated_cpu_s": round(estimate, 3), "cpu_s": round(time.process_time() - cpu, 3)}})
    return VerificationResult(
        **verification_fields(v), reached_end=v.reached_end, reached_depth=v.reached_depth,
        horizon=v.horizon, psi=v.psi.tolist(),
        peak_contact_force_per_psi=v.peak_contact_force.tolist(),
    ).model_dump(mode="json")
