"""The optimal insertion: analytic minimum time, bounds, verification, baselines, limits."""

from __future__ import annotations

import contextlib
import math
import os
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

import solver.nlp as nlp_module
import solver.plan as plan_module
from app.cli import plan_table
from app.convert import to_response
from solver import budget
from solver.axis import Motion, run_to_rest
from solver.baselines import (
    ConstantSpeedBaseline,
    best_constant_speed,
    constant_speed_motion,
    constant_speed_profile,
    paper_step_synthesis,
    paper_step_synthesis_made_safe,
)
from solver.bounds import impulse_response, lower_bound
from solver.budget import answer_by, time_limit
from solver.constants import (
    MIN_SAMPLE_SPACING,
    NLP_COLLOCATION_DEGREE,
    NLP_CONTACT_SLACK,
    NLP_ENERGY_PENALTY,
    NLP_GUESS_CHUNK,
    PLAN_CALM_GAIN,
    PLAN_CALM_MIN_STEP,
    PLAN_CAP_EXCESS,
    PLAN_ENERGY_MARGIN,
    PLAN_ENERGY_SHRINK,
    PLAN_WARM_DISTANCE,
    VERIFY_BATCH,
    VERIFY_PSI_COUNT,
)
from solver.errors import (
    Cancelled,
    InvalidParameter,
    MisalignmentTooLarge,
    SelfLockingChamfer,
    TimeLimitExceeded,
)
from solver.model import linearize
from solver.nlp import (
    BuiltNLP,
    ProblemData,
    Shape,
    SolverRecord,
    duration,
    energy_excess,
    get_nlp,
    graded_mesh,
    solve,
)
from solver.params import Chamfer, Limits, RobotParams, relative_distance
from solver.plan import (
    Plan,
    Planner,
    _key_distance,
    _Options,
    calmed,
    energy_cap,
    problem_data,
)
from solver.response import force_response
from solver.verify import Verification, verify

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def default_plan(planner: Planner, robot: RobotParams, chamfer: Chamfer) -> Plan:
    return planner.plan(robot, chamfer, Limits())


def test_one_dof_minimum_time_matches_analytic() -> None:
    """A mass-spring pushed by a held force reaches e fastest at acos(1 − e k/F)/ω (MODEL.md §3).

    The NLP core is given a decoupled 1-DOF arm along x (ψ = 0), a very stiff contact and
    generous z-axis limits: its T must match the analytic time within 1 %.
    """
    m, k, e, n_max, k_c = 10.0, 1e5, 5e-5, 35.36, 1e9
    alpha, mu = math.radians(45.0), 0.1
    f_lat = math.sin(alpha) - mu * math.cos(alpha)
    e_eff = e - n_max / (k_c * math.sin(alpha))  # the contact may end compressed
    t_exact = math.acos(1 - e_eff * k / (n_max * f_lat)) / math.sqrt(k / m)
    ts = t_exact
    depth = e * math.tan(alpha)
    scale = e / n_max
    data = ProblemData(
        A=np.diag([m * scale / ts**2, m * scale / ts**2, 1.0]),
        B=np.zeros((3, 3)), C=np.diag([k * scale, k * scale, 1.0]),
        M_E=np.zeros((3, 3)), K_E=np.zeros((3, 3)),  # no energy cap: the chamfer stage alone
        lateral_factor=f_lat, kappa=e * k_c / n_max, sin_alpha=math.sin(alpha), damping=0.0,
        rho=e / 5e-3, clearance=0.0, edge=False, z_final=1.0,  # to Δz_end, paper's law
        v_max=1.0 * ts / depth, a_max=1e4 * ts**2 / depth,
        j_max=1e9 * ts**3 / depth, time_scale=ts, jerk_weight=0.0,
    )
    nlp = get_nlp(Shape(1, 40))
    sol, rec = solve(nlp, data, np.array([0.0]))
    assert rec.success, rec.status
    assert duration(nlp, sol, data) == pytest.approx(t_exact, rel=0.01)
    # from its own solution, each way of starting there ends at the same T, named in the record
    for warm, kind in (("duals", "(warm start)"), ("far", "(warm start, adaptive μ)"),
                       ("primal", "(cold start from the last point)")):
        again, rec = solve(nlp, data, np.array([0.0]), sol, warm=warm)  # type: ignore[arg-type]
        assert rec.success and rec.message.endswith(kind), rec.message
        assert duration(nlp, again, data) == pytest.approx(duration(nlp, sol, data), rel=1e-6)
    with pytest.raises(InvalidParameter, match="warm must be") as bad:
        solve(nlp, data, np.array([0.0]), sol, warm="hot")  # type: ignore[arg-type]
    assert bad.value.field == "warm"


@contextlib.contextmanager
def _interpreted_local_functions(monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    """Within: the NLP's per-call rows, Jacobians and Hessians are built interpreted (not from
    the on-disk cache); their caches are emptied on the way in and out, so that nothing built
    inside is used after."""
    cached = (nlp_module._local_derivatives, nlp_module._substep_derivatives)
    with monkeypatch.context() as m:
        m.setattr(nlp_module, "cached_compiled", lambda make, with_jacobian=False: make({}))
        for fn in cached:
            fn.cache_clear()
        try:
            yield
        finally:
            for fn in cached:
                fn.cache_clear()


@pytest.mark.parametrize("edge", [True, False])
@pytest.mark.parametrize("shape", [Shape(2, 5), Shape(2, 5, "shooting", 2)],
                         ids=["collocation", "shooting"])
def test_structured_derivatives_are_casadis_own(monkeypatch: pytest.MonkeyPatch,
                                                edge: bool, shape: Shape) -> None:
    """The Jacobian and Lagrangian Hessian IPOPT is given, assembled from one interval's (or
    sub-step's) mapped derivatives, equal CasADi's AD of the whole NLP (values and pattern)
    at random points, under both contact laws and both methods."""
    given: dict[str, object] = {}
    real = ca.nlpsol

    def capture(name: str, plugin: str, problem: dict, opts: dict) -> ca.Function:
        given.setdefault("nlp", problem)
        given.setdefault("opts", opts)
        return real(name, plugin, problem, opts)

    monkeypatch.setattr(nlp_module.ca, "nlpsol", capture)
    # the per-call functions interpreted, so that the whole NLP expands to one SX graph (a
    # compiled library cannot be expanded; test_compiled_local_functions_are_the_interpreted)
    with _interpreted_local_functions(monkeypatch):
        nlp_module.build(shape)
    problem, opts = given["nlp"], given["opts"]
    assert isinstance(problem, dict) and isinstance(opts, dict)
    # the whole NLP expanded to one SX graph (its calls inlined), differentiated by CasADi
    whole = ca.Function("whole", [problem["x"], problem["p"]], [problem["f"], problem["g"]])
    x = ca.SX.sym("x", problem["x"].numel())
    p = ca.SX.sym("p", problem["p"].numel())
    f, g = whole.expand()(x, p)
    lam_f, lam_g = ca.SX.sym("lam_f"), ca.SX.sym("lam_g", g.numel())
    hess, _ = ca.hessian(lam_f * f + ca.dot(lam_g, g), x)
    jac_ref = ca.Function("jac_ref", [x, p], [ca.jacobian(g, x)])
    hess_ref = ca.Function("hess_ref", [x, p, lam_f, lam_g], [ca.triu(hess)])
    rng = np.random.default_rng(7)
    for _ in range(3):
        xv, pv = rng.normal(size=x.numel()), rng.normal(size=p.numel())
        pv[nlp_module._P_MATRICES + 8] = float(edge)  # the law's switch
        lv, fv = rng.normal(size=g.numel()), float(rng.normal())
        values, jac = opts["jac_g"](xv, pv)
        assert np.array_equal(values.full(), ca.Function("g", [x, p], [g])(xv, pv).full())
        expected = jac_ref(xv, pv)
        assert jac.sparsity() == expected.sparsity()
        np.testing.assert_allclose(jac.full(), expected.full(), rtol=0, atol=1e-13)
        got, want = opts["hess_lag"](xv, pv, fv, lv), hess_ref(xv, pv, fv, lv)
        assert got.sparsity() == want.sparsity()
        scale = float(np.abs(want.full()).max())
        np.testing.assert_allclose(got.full(), want.full(), rtol=0, atol=1e-13 * scale)


@pytest.mark.parametrize("method", ["collocation", "shooting"])
def test_compiled_local_functions_are_the_interpreted(monkeypatch: pytest.MonkeyPatch,
                                                      method: str) -> None:
    """The per-call rows, Jacobian and Hessian the NLP maps (compiled, from the on-disk cache)
    give what the same functions give interpreted, at random points."""
    def local() -> tuple[ca.Function, ...]:
        if method == "shooting":
            return nlp_module._substep_derivatives()
        return nlp_module._local_derivatives(NLP_COLLOCATION_DEGREE)

    built = local()
    with _interpreted_local_functions(monkeypatch):
        plain = local()
    rng = np.random.default_rng(3)
    for fast, slow in zip(built, plain, strict=True):
        for _ in range(3):
            args = [rng.normal(size=fast.sparsity_in(i).shape) for i in range(fast.n_in())]
            args[2][nlp_module._P_MATRICES + 8] = 1.0  # the edge law
            got, want = fast(*args).full(), slow(*args).full()
            np.testing.assert_allclose(got, want, rtol=1e-12,
                                       atol=1e-12 * max(1.0, float(np.abs(want).max())))


def test_impulse_response_bound_integrates_to_step_response(robot: RobotParams) -> None:
    """∫h along u (bound machinery, eigen-decomposition) equals a simulated small step / F."""
    psi = math.radians(30.0)
    t = np.linspace(0.0, 0.05, 2001)
    h = impulse_response(linearize(robot), np.array([psi]), t)[0]
    step = np.cumsum(h) * (t[1] - t[0])
    F = 0.5  # small: linear regime
    res = force_response(robot, t[::40], np.tile([F * math.cos(psi), F * math.sin(psi)],
                                                 (t[::40].size, 1)))
    d_l = (res.dx * math.cos(psi) + res.dy * math.sin(psi)) / F
    np.testing.assert_allclose(step[::40], d_l, atol=2e-3 * np.max(np.abs(d_l)))


def test_default_plan_is_verified_and_above_lower_bound(default_plan: Plan) -> None:
    """Under the exact edge law, through the corner and the bore, the bound as a bound."""
    assert default_plan.status == "optimal", default_plan.message
    v = default_plan.verification
    assert v.geometry == "edge"
    assert v.passed and v.psi_count >= 72 and v.tolerance == 0.0
    assert v.peak <= v.force_bound
    assert v.bore_bound <= v.force_bound
    assert v.reached_end and v.reached_depth
    assert v.refined_psi.size > 0  # the maxima over ψ were refined
    assert default_plan.duration >= default_plan.lower_bound.time
    names = [s[0] for s in default_plan.stages]
    assert names == ["chamfer", "bore"]
    assert default_plan.stages[0][2] == pytest.approx(default_plan.duration)
    assert default_plan.stages[1][2] == pytest.approx(default_plan.total_duration)
    assert v.chamfer_time == pytest.approx(default_plan.duration, abs=default_plan.sample_period)


def test_plan_never_beats_the_fine_grid_lower_bound(default_plan: Plan, robot: RobotParams,
                                                    chamfer: Chamfer) -> None:
    """The bound over 360 directions in [0, π) is a bound for any plan safe in all ψ."""
    bound = lower_bound(robot, chamfer, Limits())
    assert default_plan.duration >= bound.time


def test_sampled_output_respects_limits(default_plan: Plan, chamfer: Chamfer) -> None:
    lim = Limits()
    p = default_plan
    dt = p.sample_period
    assert dt == pytest.approx(1e-3)
    np.testing.assert_allclose(np.diff(p.t), dt, rtol=1e-9)
    assert p.t[-1] >= p.total_duration and p.t[-1] - dt < p.total_duration  # whole periods
    assert p.z[0] == 0 and p.z_velocity[0] == 0 and p.z_acceleration[0] == 0
    # ends at rest at the seated depth
    assert p.z[-1] == pytest.approx(chamfer.insertion_depth, rel=1e-12)
    assert p.z_velocity[-1] == pytest.approx(0.0, abs=1e-12)
    assert p.z_acceleration[-1] == pytest.approx(0.0, abs=1e-9)
    bore = p.t >= p.duration
    assert np.all(np.diff(p.z[bore]) >= -1e-12)  # the peg never backs out of the bore
    assert np.all(np.abs(p.z_velocity) <= lim.max_z_velocity * (1 + 1e-6))
    assert np.all(np.abs(p.z_acceleration) <= lim.max_z_acceleration * (1 + 1e-6))
    # predicted forces within the bound on the planning grid
    assert np.all(p.predicted_force <= lim.max_contact_force * (1 + 1e-6))
    assert np.all(p.predicted_force >= 0)


def test_jerk_limit_holds_on_knots(planner: Planner, robot: RobotParams,
                                   chamfer: Chamfer) -> None:
    lim = Limits(max_z_jerk=2e5)
    p = planner.plan(robot, chamfer, lim)
    assert p.status == "optimal", p.message
    assert np.all(np.abs(p.motion.jerk) <= lim.max_z_jerk * (1 + 1e-6))
    assert p.motion.states[-1, 0] == pytest.approx(chamfer.insertion_depth)
    assert abs(p.motion.states[-1, 2]) <= 1e-9 and abs(p.motion.states[-1, 1]) <= 1e-12
    assert np.all(np.abs(p.z_acceleration) <= lim.max_z_acceleration * (1 + 1e-6))


def test_verifier_catches_paper_synthesis_and_passes_slow_profile(
        robot: RobotParams, paper_part: Chamfer) -> None:
    """MODEL.md §3's trap, under the paper's own law: the step synthesis reaches ~2x."""
    lim = Limits()
    syn = paper_step_synthesis(robot, paper_part, lim, horizon=0.03)
    assert syn.verification is not None
    assert not syn.verification.passed
    assert syn.verification.peak > 1.5 * lim.max_contact_force  # MODEL.md: close to 2x
    slow = verify(robot, paper_part, lim, constant_speed_profile(0.4e-3, paper_part, lim))
    assert slow.passed and slow.peak < lim.max_contact_force


def test_a_synthesis_that_never_reaches_the_chamfer_end_says_why(robot: RobotParams,
                                                                 chamfer: Chamfer) -> None:
    """Under the edge law the default arm's worst-case compatible depth under the allowed
    step turns back at ~30 µm, short of Δz_end = 40 µm; a short horizon is named as such."""
    lim = Limits()
    syn = paper_step_synthesis(robot, chamfer, lim, horizon=0.075)
    assert syn.profile is None and syn.verification is None and syn.duration == math.inf
    assert "turns back" in syn.reason and "Δz_end = 40 µm" in syn.reason
    short = paper_step_synthesis(robot, chamfer, lim, horizon=0.002)
    assert short.profile is None and "in the simulated 0.002 s" in short.reason
    complete = paper_step_synthesis(robot, chamfer.replace(geometry="paper", clearance=0.0),
                                    lim, horizon=0.075)
    assert complete.profile is not None and complete.reason == ""


def test_a_synthesis_that_no_safe_step_completes_ends_the_search(
        robot: RobotParams, paper_part: Chamfer, monkeypatch: pytest.MonkeyPatch) -> None:
    """Under the paper's law the default's synthesis peaks at ~1.9x the bound before the bore
    (whose certificate allows ~5x), and a step small enough to be safe never moves the arm by
    e. The search used to halve the step (doubling the simulated horizon) for all 24 trials:
    minutes, then the service's time limit. Each trial is screened by the scores of those
    before it (the published synthesis first): its failure is one batch of directions."""
    import solver.baselines as baselines_module

    real = baselines_module.verify
    trials: list[tuple[bool, int, bool]] = []  # (screened, directions, failed for good)

    def recorded(*args: object, **kwargs: object) -> object:
        out = real(*args, **kwargs)  # type: ignore[arg-type]
        if kwargs.get("grid_only"):
            trials.append((kwargs.get("priority") is not None, out.psi.size,
                           out.final and not out.passed))
        return out

    monkeypatch.setattr(baselines_module, "verify", recorded)
    lim = Limits()
    comp = paper_step_synthesis_made_safe(robot, paper_part, lim, horizon=0.03)
    assert comp.published.verification is not None
    assert comp.published.verification.peak > 1.5 * lim.max_contact_force
    assert comp.published.verification.bore_bound > 3.0 * lim.max_contact_force
    assert comp.safe is None
    assert comp.evaluations <= 12
    assert trials and all(screened for screened, _, _ in trials)
    assert all(n == VERIFY_BATCH for _, n, failed in trials if failed)


@pytest.fixture(scope="module")
def constant_speed(robot: RobotParams, chamfer: Chamfer,
                   default_plan: Plan) -> ConstantSpeedBaseline:
    return best_constant_speed(robot, chamfer, Limits())


def test_constant_speed_bisection_neighbour_above_fails(
        robot: RobotParams, chamfer: Chamfer, constant_speed: ConstantSpeedBaseline) -> None:
    lim = Limits()
    base = constant_speed
    assert base.verification is not None and base.verification.passed
    assert base.rejected_velocity is not None
    assert base.rejected_velocity / base.velocity <= 1.01 + 1e-9
    above = verify(robot, chamfer, lim,
                   constant_speed_profile(base.rejected_velocity, chamfer, lim))
    assert not above.passed


def test_plan_beats_the_best_constant_speed(default_plan: Plan,
                                            constant_speed: ConstantSpeedBaseline) -> None:
    assert default_plan.duration < constant_speed.duration
    assert constant_speed.verification is not None and constant_speed.verification.passed


def test_no_contact_when_the_clearance_absorbs_the_misalignment(planner: Planner,
                                                               robot: RobotParams) -> None:
    """c >= e: the rigid z axis's time-optimal run to the seated depth, and zero force.

    Rest to rest over D with v, a and the jerk a/dt (no jerk limit: a_max per servo period):
    T = D/v + v/a + a/j when the cruise speed is reached.
    """
    part = Chamfer(clearance=6e-5)
    lim = Limits()
    p = planner.plan(robot, part, lim)
    assert p.status == "optimal", p.message
    v, a = lim.max_z_velocity, lim.max_z_acceleration
    j = a / p.sample_period
    assert p.total_duration == pytest.approx(part.insertion_depth / v + v / a + a / j,
                                             rel=1e-9)
    assert p.duration == 0.0 and p.predicted_psi.size == 0
    assert p.verification.peak == 0.0 and p.verification.passed
    assert p.verification.bore_bound < 1e-3  # N: nothing presses (bisection's floor)


def test_paper_law_plan_is_verified_under_its_own_law(planner: Planner,
                                                      robot: RobotParams) -> None:
    """The paper's law stays selectable: planned and verified under it, through the bore."""
    p = planner.plan(robot, Chamfer(geometry="paper"), Limits())
    assert p.status == "optimal", p.message
    assert p.verification.geometry == "paper" and p.verification.peak <= 35.36 + 1e-9


def test_self_locking_chamfer_is_diagnosed(planner: Planner, robot: RobotParams) -> None:
    with pytest.raises(SelfLockingChamfer):
        planner.plan(robot, Chamfer(chamfer_angle=math.radians(20.0), friction=0.5), Limits())


def test_misalignment_too_large_names_direction(planner: Planner, robot: RobotParams) -> None:
    with pytest.raises(MisalignmentTooLarge) as info:
        planner.plan(robot, Chamfer(misalignment=3e-4), Limits())
    assert "ψ = " in info.value.message and "short" in info.value.message
    assert info.value.field == "misalignment"


def test_the_energy_penalty_is_what_makes_the_cap_hold(robot: RobotParams,
                                                       chamfer: Chamfer) -> None:
    """The caps are soft (an ℓ1 penalty). The default's first solve meets them at the default
    weight; at a weight far below the caps' multipliers the NLP pays instead, and is faster.
    (A contact 3-5x stiffer made the default weight too small: solves that kept an excess
    through ever lower caps, so the planner now raises the weight when a solve paid it.)"""
    lim = Limits()
    shape = Shape(8, 40)
    nlp = get_nlp(shape)
    bound = lower_bound(robot, chamfer, lim, shape.psi)
    scale = max(bound.time, 1e-4)
    data = problem_data(robot, chamfer, lim, sample_period=1e-3, time_scale=scale,
                        horizon_depth=chamfer.checked_corner(lim.max_contact_force))
    cap = energy_cap(robot, chamfer, lim.max_contact_force, shape.psi, PLAN_ENERGY_MARGIN,
                     lim.max_contact_force)
    mesh = graded_mesh(shape.intervals, floor=1e-3 * shape.intervals / (1.3 * scale))
    held, rec = solve(nlp, data, shape.psi, None, mesh, cap)
    assert rec.success, rec.status
    paid, rec = solve(nlp, data, shape.psi, None, mesh, cap, energy_penalty=1e-2)
    assert rec.success, rec.status
    assert energy_excess(nlp, held, cap) <= PLAN_CAP_EXCESS
    assert energy_excess(nlp, paid, cap) > 10 * PLAN_CAP_EXCESS
    assert duration(nlp, paid, data) < duration(nlp, held, data)


def _default_problem(robot: RobotParams, chamfer: Chamfer) -> tuple[Shape, BuiltNLP,
                                                                   ProblemData]:
    """The default shape's NLP and the default request's data, as the planner's first solve
    sees them (the lower bound's time scale)."""
    lim = Limits()
    shape = Shape(8, 40)
    bound = lower_bound(robot, chamfer, lim, shape.psi)
    data = problem_data(robot, chamfer, lim, sample_period=1e-3,
                        time_scale=max(bound.time, 1e-4),
                        horizon_depth=chamfer.checked_corner(lim.max_contact_force))
    return shape, get_nlp(shape), data


def test_a_stop_request_ends_a_solve_at_its_next_iteration_and_leaves_no_trace(
        robot: RobotParams, chamfer: Chamfer) -> None:
    """solver.budget: IPOPT asks at every iteration (its callback), the simulated guess at
    every step. Stopped at IPOPT's fifth iteration, the solve raises Cancelled after exactly
    one more check (the solve's own, naming the reason), and the same solve afterwards is the
    one before: same iterations, same point. A verification past its limit raises at once."""
    shape, nlp, data = _default_problem(robot, chamfer)
    lim = Limits()
    calls = 0

    def asked(limit: float) -> bool:
        nonlocal calls
        calls += 1
        return calls >= limit

    with time_limit(stop=lambda: asked(math.inf)):
        nlp_module._simulated_guess(nlp, data, shape.psi, graded_mesh(shape.intervals))
    guess = calls
    with time_limit(stop=lambda: asked(math.inf)):
        calls = 0
        before, rec = solve(nlp, data, shape.psi)
    assert rec.success and calls == guess + rec.iterations + 1  # iterations 0..n
    calls = 0
    with pytest.raises(Cancelled), time_limit(stop=lambda: asked(guess + 5)):
        solve(nlp, data, shape.psi)
    assert calls == guess + 6
    after, again = solve(nlp, data, shape.psi)
    assert again.iterations == rec.iterations and np.array_equal(after.x, before.x)
    with pytest.raises(TimeLimitExceeded, match="time limit of 1e-09 s"), time_limit(1e-9):
        verify(robot, chamfer, lim, constant_speed_profile(1e-3, chamfer, lim))


def test_a_stop_is_never_taken_for_a_solver_failure(default_plan: Plan, robot: RobotParams,
                                                   chamfer: Chamfer,
                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    """Code that copes with a failed simulation (the response's plots) lets a stop through,
    or a timed-out job would answer (and the cache keep) a plan without its plots. An IPOPT
    stop that the budget did not ask for (a failing callback, which CasADi only logs) is an
    error, never the problem's own not_converged answer."""
    with pytest.raises(TimeLimitExceeded), time_limit(1e-9):
        to_response(default_plan, None, "id", domain=(robot, chamfer, Limits()))
    shape = Shape(8, 40)

    def broken() -> bool:
        raise ValueError("a bug in the callback")

    monkeypatch.setattr(nlp_module.budget, "exhausted", broken)
    data = problem_data(robot, chamfer, Limits(), sample_period=1e-3, time_scale=1e-2,
                        horizon_depth=chamfer.checked_corner(Limits().max_contact_force))
    with pytest.raises(RuntimeError, match="without a reason"):
        solve(get_nlp(shape), data, shape.psi)


def test_the_answer_by_time_is_a_soft_deadline_of_its_own() -> None:
    """solver.budget.answer_by: overdue only inside it and once its time has passed, nothing
    raised; remaining is the hard limit's time left (None without one)."""
    assert not budget.overdue() and budget.answer_seconds() is None
    assert budget.remaining() is None
    with answer_by(None):
        assert not budget.overdue()
    with answer_by(60.0):
        assert not budget.overdue() and budget.answer_seconds() == 60.0
    with answer_by(1e-6):
        time.sleep(1e-3)
        assert budget.overdue()
        budget.check()  # a soft deadline never raises
    assert not budget.overdue()
    with time_limit(30.0):
        left = budget.remaining()
        assert left is not None and 0 < left <= 30.0
    for bad in (0.0, -1.0, math.inf, math.nan):
        with pytest.raises(InvalidParameter) as err, answer_by(bad):
            pass
        assert err.value.field == "seconds"


def test_background_work_runs_under_the_jobs_limits_and_stops_when_abandoned() -> None:
    """solver.budget.Background: its work sees the caller's time limit and stop request (a
    copy of the caller's context), its own answer-by time and thread allowance, which widen()
    extends and lifts; it returns its value or raises its exception through result(), and
    abandon() or the job's stop request stop it at its next check (Cancelled)."""
    seen: list[tuple[float | None, float | None, int | None]] = []

    def look() -> float:
        seen.append((budget.remaining(), budget.answer_seconds(), budget.threads()))
        return 4.0

    with time_limit(30.0):
        work = budget.Background(look, answer_seconds=12.0, threads=1)
    assert work.result() == 4.0 and work.seconds >= 0.0
    left, by, lanes = seen[0]
    assert left is not None and 0 < left <= 30.0 and by == 12.0 and lanes == 1
    assert budget.remaining() is None and budget.threads() is None  # the caller's own again

    def fails() -> float:
        raise InvalidParameter("no", field="x")

    with pytest.raises(InvalidParameter, match="no"):
        budget.Background(fails).result()
    with time_limit(1e-3):
        late = budget.Background(lambda: (time.sleep(5e-3), budget.check()))
        with pytest.raises(TimeLimitExceeded):
            late.result()

    def spins() -> str:  # a search that checks its budget between steps, as the solver does
        for _ in range(5000):  # bounded: a stop that never arrives fails the test, not hangs
            budget.check()
            seen.append((None, budget.answer_seconds(), budget.threads()))
            time.sleep(1e-3)
        return "never stopped"

    seen.clear()
    spinning = budget.Background(spins, answer_seconds=0.01, threads=1)
    time.sleep(0.02)
    assert seen and seen[-1][2] == 1
    spinning.widen(60.0)  # later and wider
    time.sleep(0.02)
    assert seen[-1][1] is not None and seen[-1][1] > 59.0 and seen[-1][2] is None
    spinning.abandon()
    assert not spinning._thread.is_alive()
    with pytest.raises(Cancelled, match="no longer wanted"):
        spinning.result()  # what it raised when it stopped
    budget.check()  # the caller is not stopped
    with pytest.raises(ValueError), budget.Background(spins) as failed:
        raise ValueError("the caller's part failed")  # leaving the block abandons the work
    assert not failed._thread.is_alive()
    with pytest.raises(Cancelled):
        failed.result()
    wanted = threading.Event()
    with time_limit(None, stop=wanted.is_set):
        asked = budget.Background(spins)
    wanted.set()  # the client went away
    with pytest.raises(Cancelled):
        asked.result()


def test_a_plan_past_its_time_budget_answers_with_its_last_iterate_verified_whole(
        robot: RobotParams, chamfer: Chamfer) -> None:
    """A cold default plan given 0.3 s (it takes ~60 iterations, seconds): IPOPT stops at
    the first iteration past it, no cold retry and no second attempt follow, and the answer
    is that iterate, not_converged, with a message that says so and the verifier's own
    verdict on its profile: whole where it passes; where it fails, the grid's, unrefined (out
    of time, nothing is left to decide), its peak a lower bound of the refined one."""
    p = Planner().plan(robot, chamfer, Limits(), warm_start=False, time_budget=0.3)
    assert p.solver.status == nlp_module.BUDGET_STOP and not p.solver.success
    assert p.status == "not_converged" and len(p.attempts) == 1
    assert "stopped at the plan's time budget of 0.3 s" in p.message
    assert p.solver.iterations < 50  # stopped, not converged by chance
    whole = verify(robot, chamfer, Limits(), p.profile)
    assert p.verification.passed == whole.passed
    assert ("passed" if whole.passed else "failed") in p.message
    if whole.passed:
        assert p.verification.peak == whole.peak
    else:
        unrefined = verify(robot, chamfer, Limits(), p.profile, refine_failures=False)
        assert p.verification.peak == unrefined.peak <= whole.peak
        assert "lower bounds of the refined ones" in p.verification.reason


def test_a_loop_out_of_time_makes_no_repair_and_says_which_it_needed(
        robot: RobotParams, chamfer: Chamfer, monkeypatch: pytest.MonkeyPatch) -> None:
    """The energy cap 4x of the way to the safe level (margin -3) makes the first solve ring
    in the bore, so the loop would calm it. With the budget over once that solve is checked,
    the loop stops there: one attempt, "out of time", the plan unverified, and the message
    names the budget and the repair it did not make. The check made before the budget ran
    out stopped at the bore's verdict; the answer's is the grid's (failing), unrefined."""
    monkeypatch.setattr(plan_module, "PLAN_ENERGY_MARGIN", -3.0)
    checked = False
    real = plan_module._check

    def check_then_overdue(*args: object) -> Verification:
        nonlocal checked
        ver = real(*args)  # type: ignore[arg-type]
        checked = True
        return ver

    monkeypatch.setattr(plan_module, "_check", check_then_overdue)
    monkeypatch.setattr(plan_module.budget, "overdue", lambda: checked)
    p = Planner().plan(robot, chamfer, Limits(), warm_start=False, time_budget=42.0)
    assert [a.action for a in p.attempts] == ["out of time"] and p.status == "unverified"
    assert p.solver.success and p.solver.attempts == 1
    assert "time budget of 42 s after 1 solve(s), before the next (calm)" in p.message
    unrefined = verify(robot, chamfer, Limits(), p.profile, refine_failures=False)
    assert p.verification.bore_bound == unrefined.bore_bound > Limits().max_contact_force
    assert "lower bounds of the refined ones" in p.verification.reason


def test_the_cold_start_rides_the_contact_from_rest_to_the_horizons_end(
        robot: RobotParams, chamfer: Chamfer) -> None:
    """The simulated guess, stepped in C++ (NLP_GUESS_CHUNK steps a call), is the same
    semi-implicit Euler as a plain Python loop over the NLP's own contact law (one chunk, two
    directions: states and the forces stored with them); on the NLP's mesh it ends at the
    horizon's depth, never backs out, and keeps the peg on the chamfer as the touch rows ask,
    except around the corner where z is the cubic through the knots rather than the simulated
    z (measured on the default: 940 of 960 rows hold, all but one failure in the last two
    intervals)."""
    shape, nlp, data = _default_problem(robot, chamfer)
    p = data.vector()
    # the reference loop
    zs, zrs, ps = ca.SX.sym("z"), ca.SX.sym("zr"), ca.SX.sym("psi")
    ys, yrs, par = ca.SX.sym("y", 3), ca.SX.sym("yr", 3), ca.SX.sym("p", p.size)
    law = nlp_module._Law.of(par)
    f, factor, nx, ny, _ = law.contact(zs, zrs, ys, yrs, ca.cos(ps), ca.sin(ps))
    rho = law.offset(ys, yrs, ca.cos(ps), ca.sin(ps))[0]
    contact = ca.Function("c", [zs, zrs, ys, yrs, ps, par],
                          [f, ca.vertcat(f * factor * nx, f * factor * ny, 0), rho])
    A, B, C = (p[9 * i:9 * i + 9].reshape(3, 3, order="F") for i in range(3))
    psi = np.array([0.3, 2.0])
    dt, speed, rise, margin = 2e-3, 0.15, 0.3, 1e-3
    y, yr = np.zeros((3, 2)), np.zeros((3, 2))
    t = z = zr = 0.0
    states, forces = [], []
    for _ in range(NLP_GUESS_CHUNK):
        out = [contact(z, zr, y[:, j], yr[:, j], psi[j], p) for j in range(2)]
        forces.append([float(o[0]) for o in out])
        for j in range(2):
            load = np.array(out[j][1]).ravel()
            yr[:, j] += dt * np.linalg.solve(A, load - B @ yr[:, j] - C @ y[:, j])
            y[:, j] += dt * yr[:, j]
        ramp = min(t / rise, 1.0)
        z_new = z + dt * speed * ramp * ramp * (3 - 2 * ramp)
        reach = max(1 - float(contact(z, zr, y[:, j], yr[:, j], psi[j], p)[2])
                    for j in range(2))
        z_new = min(max(z_new, reach - margin), data.z_final)
        t, z, zr = t + dt, z_new, (z_new - z) / dt
        states.append(np.concatenate([[t, z, zr], y.T.ravel(), yr.T.ravel()]))
    s_out, f_out = nlp_module._guess_steps(2)(np.zeros(15), psi, p, dt, speed, rise, margin,
                                              data.z_final)
    np.testing.assert_allclose(np.array(s_out).T, np.array(states), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(np.array(f_out).T, np.array(forces), rtol=1e-9, atol=1e-12)
    assert np.max(np.array(forces)) > 0 and z > 0  # the chunk reached the contact
    # the guess on the NLP's mesh
    mesh = graded_mesh(shape.intervals)
    w = nlp_module._simulated_guess(nlp, data, shape.psi, mesh)
    lay = nlp.layout
    assert w[lay.z[-1, 0]] == pytest.approx(data.z_final)
    assert np.all(np.diff(w[lay.z[:, 0]]) >= -1e-12)  # the peg never backs out
    g = np.array(nlp.solver.oracle()(x=w, p=np.concatenate(
        [p, shape.psi, mesh, [NLP_ENERGY_PENALTY]]))["g"]).ravel()
    touch = nlp.lbg == -NLP_CONTACT_SLACK
    assert touch.sum() == shape.psi_count * shape.intervals * len(nlp.tau)
    held = (g[touch] >= -NLP_CONTACT_SLACK).reshape(shape.intervals, -1)
    assert held[:-2].mean() > 0.99 and held.mean() > 0.95


def test_the_bore_run_from_a_hair_below_the_speed_limit_is_a_valid_profile() -> None:
    """Found by the long property test: a horizon ending 2e-9 m/s below v_max made the bore
    run speed up in two 0.2 µs jerk pieces, a profile no servo runs (InvalidParameter from
    inside the planner). It cruises at the speed it has instead."""
    v_max, a_max, j_max = 0.05, 50.0, 5e4
    start = Motion(np.array([0.0, 1e-3]), np.array([[0.0, 0.0, 0.0], [5e-5, v_max - 2e-9, 0.0]]),
                   np.array([0.0]))
    run = run_to_rest(start, 2e-3, v_max, a_max, j_max)
    assert np.min(np.diff(run.knots)) >= MIN_SAMPLE_SPACING
    run.profile()  # accepted
    assert np.all(run.states[:, 1] <= v_max) and np.all(run.states[-1] == (2e-3, 0.0, 0.0))
    _, v, a = run.evaluate(np.linspace(0.0, run.duration, 20001))
    assert np.max(v) <= v_max and np.max(np.abs(a)) <= a_max * (1 + 1e-12)


@pytest.fixture(scope="module")
def kinematic_bound_plan(robot: RobotParams) -> Plan:
    """Found by the long property test: joint 1 twice as stiff, link 3 twice as heavy,
    θ2 = 49°, e = 47.6 µm, k_c = 1e6 N/m, N_max 74 N (v_max 0.05 m/s), no jerk limit: a
    ~1.75 ms plan that reaches v_max. Planned once, cold (a fresh Planner)."""
    arm = robot.replace(joint_stiffness=(4e4, 1e4, 150.0), link_masses=(10.0, 8.0, 5.0),
                        joint_angles=(0.0, 0.8552113334772214, -0.71715578964447))
    part = Chamfer(misalignment=4.762205784832277e-05, contact_stiffness=1e6)
    return Planner().plan(arm, part, Limits(max_contact_force=74.0))


def test_a_kinematic_bound_plan_is_planned_not_crashed(kinematic_bound_plan: Plan) -> None:
    """Its horizon ended 2e-9 m/s below v_max and the bore run's speed-up (two 0.2 µs pieces)
    raised InvalidParameter about a field `t` from inside the planner."""
    assert kinematic_bound_plan.status == "optimal" and kinematic_bound_plan.verification.passed


def test_a_kinematic_bound_plan_keeps_the_speed_limit_between_knots(
        kinematic_bound_plan: Plan) -> None:
    """The NLP bounds ż at its knots only; inside an interval it peaked 5.4e-5 over v_max here.
    The executed motion keeps v_max everywhere, not just at the servo samples, and says it was
    stretched."""
    p, v_max = kinematic_bound_plan, Limits().max_z_velocity
    assert p.motion.peak_speed() <= v_max * (1 + 1e-12)
    assert np.max(np.abs(p.z_velocity)) <= v_max * (1 + 1e-12)
    assert "stretched in time" in p.message


def test_peak_speed_is_the_exact_maximum_of_a_motion() -> None:
    """Against a dense sampling: a piece whose z̈ changes sign peaks between its knots."""
    m = Motion(np.zeros(1), np.zeros((1, 3)), np.zeros(0)).then(
        [(1e-3, 4e4), (2e-3, -4e4), (1e-3, 4e4), (0.5e-3, 0.0)])
    _, v, _ = m.evaluate(np.linspace(0.0, m.duration, 400001))
    assert np.max(np.abs(m.states[:, 1])) < 0.95 * np.max(np.abs(v))  # the knots miss it
    assert m.peak_speed() == pytest.approx(np.max(np.abs(v)), rel=1e-9)
    assert m.peak_speed() >= np.max(np.abs(v))


def test_a_dilated_motion_is_the_same_path_slower() -> None:
    """z(t / λ): the same depths, speeds / λ, accelerations / λ², jerks / λ³."""
    m = Motion(np.zeros(1), np.zeros((1, 3)), np.zeros(0)).then(
        [(1e-3, 4e4), (2e-3, -4e4), (1e-3, 4e4)])
    lam = 1.25
    d = m.dilated(lam)
    t = np.linspace(0.0, m.duration, 101)
    z0, v0, a0 = m.evaluate(t)
    z1, v1, a1 = d.evaluate(lam * t)
    np.testing.assert_allclose(z1, z0, rtol=1e-12, atol=1e-18)
    np.testing.assert_allclose(v1, v0 / lam, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(a1, a0 / lam**2, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(d.jerk, m.jerk / lam**3)
    assert d.peak_speed() == pytest.approx(m.peak_speed() / lam, rel=1e-12)
    with pytest.raises(ValueError, match="factor"):
        m.dilated(0.9)


def test_a_close_neighbour_starts_from_what_the_loop_learned(robot: RobotParams,
                                                            chamfer: Chamfer,
                                                            monkeypatch: pytest.MonkeyPatch
                                                            ) -> None:
    """A warm start from a remembered plan within PLAN_WARM_DISTANCE also takes what its
    loop learned: working bound, energy margin, penalty, on the far instance (adaptive μ).
    (Without it robustness case 0 at joint stiffness x1.05 calmed and tightened again, 3
    solves; case 4 took 4.) So does one
    that differs in one joint by 2 %. A request farther away starts cold, as a new planner
    would (from a far solution IPOPT took up to 12x more iterations with a monotone μ, and
    with the adaptive one it ends in another local optimum more often: PLAN_WARM_DISTANCE)."""
    planner = Planner()
    limits = Limits()
    n_max = limits.max_contact_force
    assert planner.plan(robot, chamfer, limits).status == "optimal"
    ((shape, memory),) = planner._memory.items()
    # as if this plan's loop had tightened the bound by 2 % and calmed the bore a little
    memory[-1] = replace(memory[-1], force_ratio=0.98, margin=0.2, penalty=1e3)
    # (start, caps, penalty, how it starts from ``start``: solver.nlp.solve's warm) per solve
    solves: list[tuple[object, np.ndarray, float, object]] = []

    def recorded(*args: object, **kwargs: object) -> object:
        solves.append((args[3], np.array(args[5]), float(kwargs["energy_penalty"]),  # type: ignore
                       kwargs.get("warm")))  # a cold retry names none
        if stop:
            raise _Stop
        return solve(*args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(plan_module, "solve", recorded)
    stop = False
    near = robot.replace(joint_stiffness=tuple(1.05 * k for k in robot.joint_stiffness))
    warm = planner.plan(near, chamfer, limits)
    assert warm.status == "optimal", warm.message
    assert warm.attempts[0].force_bound == pytest.approx(0.98 * n_max)
    psi = np.array(warm.attempts[0].psi)
    assert solves[0][0] is not None and solves[0][2] == 1e3
    assert solves[0][3] == "far"  # another problem's solution: the adaptive μ
    # the loop's repairs of its own solutions: the monotone one
    assert "far" not in [warm for *_, warm in solves[1:]]
    assert solves[0][1] == pytest.approx(
        energy_cap(near, chamfer, n_max, psi, 0.2, 0.98 * n_max), rel=1e-12)

    def key(arm: RobotParams) -> np.ndarray:
        return problem_data(arm, chamfer, limits, sample_period=1e-3, time_scale=max(
            lower_bound(arm, chamfer, limits, shape.psi).time, 1e-4),
            horizon_depth=chamfer.checked_corner(n_max)).vector()

    # one joint 2 % stiffer is near: its x-y coupling in hand coordinates crosses zero, which
    # entry by entry (the distance _key_distance replaced) put it 2.0 away, planned cold
    k1, k2, k3 = robot.joint_stiffness
    one_joint = robot.replace(joint_stiffness=(1.02 * k1, k2, k3))
    assert _key_distance(key(robot), key(one_joint)) < PLAN_WARM_DISTANCE
    assert relative_distance(key(robot), key(one_joint)) > 1.0
    solves.clear()
    warm_one = planner.plan(one_joint, chamfer, limits)
    assert warm_one.status == "optimal", warm_one.message
    assert solves[0][0] is not None  # started from the default's solution (the nearest)
    assert warm_one.attempts[0].force_bound == pytest.approx(0.98 * n_max)  # and its lessons

    far = robot.replace(joint_stiffness=tuple(2.0 * k for k in robot.joint_stiffness))
    found = planner._nearest(shape, key(far))
    assert found is not None and found[1] > PLAN_WARM_DISTANCE
    solves.clear()
    stop = True  # only the first solve's inputs matter here
    with pytest.raises(_Stop):
        planner.plan(far, chamfer, limits)
    assert solves[0][0] is None and solves[0][2] == NLP_ENERGY_PENALTY
    assert solves[0][1] == pytest.approx(
        energy_cap(far, chamfer, n_max, shape.psi, PLAN_ENERGY_MARGIN, n_max), rel=1e-12)


class _Stop(Exception):
    pass


def test_a_check_that_fails_in_force_and_in_the_bore_repairs_both_at_once(
        robot: RobotParams) -> None:
    """Robustness case 4 (benchmarks/bench_plan.py, seed 4): its first plan breaks the bound
    (89.4 N against 88.9 N) and its bore's certificate (94.5 N). Repairing one at a time took
    five solves (exchange, tighten, calm, calm); with the energy caps lowered in the same
    re-solve as each force repair, three. The second check's bore bound was over by 0.04 %:
    the caps' full step took it to 83.4 N and T to 33.50 ms (in either number of solves); a
    step in proportion (solver.plan.calmed) leaves it at 88.4 N and T at 32.91 ms (issue 29's
    starting tree planned 32.94 ms)."""
    arm = robot.replace(link_masses=(11.441898243841006, 9.99631288638396, 4.834920987570223),
                        link_inertias=(0.28192859414396826, 0.05571830403490032,
                                       0.004805184397967767),
                        joint_stiffness=(21283.71439537203, 10220.655783677457,
                                         293.7989252350326),
                        joint_angles=(0.0, 2.213876020436059, -0.71715578964447))
    part = Chamfer(misalignment=0.0001851756346698776, contact_stiffness=6086642.966036365)
    limits = Limits(max_contact_force=88.87904354649476)
    planner = Planner()
    p = planner.plan(arm, part, limits)
    assert p.status == "optimal", p.message
    actions = [a.action for a in p.attempts]
    first = p.attempts[0]
    assert first.verified_peak > limits.max_contact_force and actions[0] == "exchange"
    assert "calm" not in actions and len(actions) <= 3, actions
    # the caps came down with the force repairs (a larger margin under the certificate):
    # what the planner remembers for a neighbour
    (entry,) = [m for memory in planner._memory.values() for m in memory]
    assert entry.margin > PLAN_ENERGY_MARGIN
    assert p.verification.bore_bound >= 0.99 * limits.max_contact_force
    assert p.duration == pytest.approx(32.91e-3, rel=2e-3)


def test_a_calm_is_in_proportion_to_the_bores_excess() -> None:
    """The caps' share of the way to the safe level, 1 − margin, shrinks by PLAN_CALM_GAIN
    times the bore bound's excess over the limit, at least PLAN_CALM_MIN_STEP and at most
    the full step; any other failure takes the full step."""
    share = 1 - PLAN_ENERGY_MARGIN
    full = 1 - PLAN_ENERGY_SHRINK
    for ratio, step in ((1.0004, PLAN_CALM_MIN_STEP), (1.002, PLAN_CALM_GAIN * 0.002),
                        (1.05, full), (1.0, full), (0.9, full), (math.inf, full),
                        (math.nan, full)):
        assert 1 - calmed(PLAN_ENERGY_MARGIN, ratio) == pytest.approx(share * (1 - step),
                                                                     rel=1e-12), ratio
    assert PLAN_CALM_MIN_STEP < PLAN_CALM_GAIN * 0.002 < full  # the middle case is in between


@pytest.mark.slow
def test_a_larger_misalignment_gets_a_verified_plan(robot: RobotParams,
                                                    chamfer: Chamfer) -> None:
    """At e = 65 µm (x1.3) the loop needs 7 solves (two calms, three exchanges, a tightening):
    with 6 allowed the plan ended unverified."""
    p = Planner().plan(robot, chamfer.replace(misalignment=1.3 * chamfer.misalignment),
                       Limits())
    assert p.status == "optimal", p.message
    assert p.verification.passed


@pytest.mark.slow
def test_a_contact_three_times_stiffer_gets_a_verified_plan(planner: Planner,
                                                            robot: RobotParams,
                                                            chamfer: Chamfer) -> None:
    """At 3e7 N/m the plan used to end unverified after 6 solves (the NLP paid the energy
    penalty rather than meet its cap, and each lower cap was ignored the same way)."""
    p = planner.plan(robot, chamfer.replace(contact_stiffness=3e7), Limits())
    assert p.status == "optimal", p.message
    assert p.verification.passed and p.verification.bore_bound <= p.verification.force_bound


def test_the_console_summary_states_the_verdict_and_what_the_peak_covers(
        default_plan: Plan) -> None:
    line = next(x for x in plan_table(default_plan, None).splitlines()
                if x.startswith("verified peak"))
    assert "up to the bore's entry at" in line and line.endswith(": PASS"), line


@pytest.mark.parametrize("bound, kind", [(35.36, "pass"), (23.0, "peak"), (24.0, "hidden")])
def test_the_loops_quick_check_is_whole_unless_it_fails_in_the_bore(
        robot: RobotParams, bound: float, kind: str) -> None:
    """The planning loop's check, at 0.6 mm/s: its grid's peak is 23.39 N, refined 24.46 N, and
    its bore bound 27.91 N. Where the check passes, and where the grid's peak already breaks
    the bound, it is the whole verification (the loop's next step needs where and by how
    much). Where only the bore breaks it on the grid, it stops at that verdict: the same
    verdict on fewer directions, with a lower bound of the whole peak, even where the refined
    peak breaks the bound too (24 N: the loop calms the bore first, and its next check finds
    the peak)."""
    part = Chamfer()
    lim = Limits(max_contact_force=bound)
    profile = constant_speed_profile(0.6e-3, part, Limits())
    options = plan_module._Options(1e-3, VERIFY_PSI_COUNT, 0.0)
    whole = verify(robot, part, lim, profile)
    quick = plan_module._check(robot, part, lim, profile, options, True)
    assert quick.passed == whole.passed == (kind == "pass")
    if kind == "hidden":
        assert lim.max_contact_force < whole.bore_bound and lim.max_contact_force < whole.peak
        assert "ring against the wall" in quick.reason
        assert quick.refined_psi.size < whole.refined_psi.size
        assert quick.peak < lim.max_contact_force < quick.bore_bound
        assert quick.peak < whole.peak and quick.bore_bound <= whole.bore_bound
        return
    for name in ("peak", "worst_psi", "bore_bound", "reason"):
        assert getattr(quick, name) == getattr(whole, name), name
    np.testing.assert_array_equal(quick.refined_psi, whole.refined_psi)
    np.testing.assert_array_equal(quick.refined_peak, whole.refined_peak)


def test_a_plan_the_loop_gives_up_on_is_verified_whole(
        robot: RobotParams, chamfer: Chamfer, monkeypatch: pytest.MonkeyPatch) -> None:
    """An energy cap 4x of the way to the certificate's safe level (margin -3) lets the first
    solve ring in the bore (bound ~66 N against 35.36 N). With one attempt allowed the loop
    gives up on it: its check stopped at the grid's verdict, and the plan reports the whole
    verification of its profile instead, refinement included."""
    checks: list[tuple[bool, Verification]] = []
    real = plan_module._check

    def spy(*args: object) -> Verification:
        ver = real(*args)  # type: ignore[arg-type]
        checks.append((bool(args[5]), ver))
        return ver

    monkeypatch.setattr(plan_module, "_check", spy)
    monkeypatch.setattr(plan_module, "PLAN_MAX_ATTEMPTS", 1)
    monkeypatch.setattr(plan_module, "PLAN_ENERGY_MARGIN", -3.0)
    p = Planner().plan(robot, chamfer, Limits(), warm_start=False)
    assert [a.action for a in p.attempts] == ["give up"] and p.status == "unverified"
    assert [quick for quick, _ in checks] == [True, False]
    assert checks[0][1].refined_psi.size == 0 and checks[1][1] is p.verification
    whole = verify(robot, chamfer, Limits(), p.profile)
    assert p.verification.bore_bound == whole.bore_bound > Limits().max_contact_force
    assert p.verification.peak == whole.peak
    assert p.verification.refined_psi.size > 0
    np.testing.assert_array_equal(p.verification.refined_psi, whole.refined_psi)


def test_a_peak_the_stopped_refinement_finds_is_refined_whole(
        robot: RobotParams, chamfer: Chamfer, monkeypatch: pytest.MonkeyPatch) -> None:
    """Where the grid passes and a refinement round finds the peak over the bound (an arm whose
    bore is calmer than its chamfer), the check refines the grid whole instead of reporting
    that round's peak. Stubbed: on these parts the bore bound is always the higher, so the
    stopped refinement is made to report a peak over the bound."""
    stops: list[bool] = []
    real = plan_module.refine

    def spy(*args: object, stop_at_failure: bool = False, **kw: bool) -> Verification:
        out = real(*args, stop_at_failure=stop_at_failure, **kw)  # type: ignore[arg-type]
        stops.append(stop_at_failure)
        return replace(out, passed=False, peak=2 * out.limit) if stop_at_failure else out

    monkeypatch.setattr(plan_module, "refine", spy)
    profile = constant_speed_profile(0.4e-3, chamfer, Limits())
    options = plan_module._Options(1e-3, VERIFY_PSI_COUNT, 0.0)
    ver = plan_module._check(robot, chamfer, Limits(), profile, options, True)
    assert stops == [True, False]
    whole = verify(robot, chamfer, Limits(), profile)
    assert ver.passed and ver.peak == whole.peak and ver.bore_bound == whole.bore_bound
    np.testing.assert_array_equal(ver.refined_psi, whole.refined_psi)


def test_freed_solver_memory_is_reused_not_faulted_in_again() -> None:
    """MUMPS allocates its working space for every factorisation: with glibc's defaults a
    block that large is mapped afresh each time and every page faults in again (a third of
    the default cold solve's CPU was system time). After ``keep_freed_memory`` a freed block
    is reused: allocating the same size again faults in almost nothing; after
    ``release_freed_memory`` (a worker, between jobs) it is the system's again."""
    code = (
        "import ctypes, resource, sys\n"
        "from solver.nlp import keep_freed_memory, release_freed_memory\n"
        "libc = ctypes.CDLL(None)\n"
        "libc.malloc.restype = ctypes.c_void_p\n"
        "libc.free.argtypes = [ctypes.c_void_p]\n"
        "size = 48 << 20\n"
        "def faults():\n"
        "    block = libc.malloc(size)\n"
        "    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt\n"
        "    ctypes.memset(block, 1, size)\n"
        "    after = resource.getrusage(resource.RUSAGE_SELF).ru_minflt\n"
        "    libc.free(block)\n"
        "    return after - before\n"
        "faults(); plain = faults()\n"
        "kept = keep_freed_memory() >= size\n"
        "faults(); reused = faults()\n"
        "release_freed_memory(); released = faults()\n"
        "print(kept, plain, reused, released)\n")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120, check=False, cwd=ROOT)
    assert res.returncode == 0, res.stderr
    kept, plain, reused, released = res.stdout.split()
    pages = (48 << 20) // os.sysconf("SC_PAGE_SIZE")
    if kept != "True":
        pytest.skip("this C library keeps no block this large (glibc < 2.35: 32 MiB at most)")
    assert int(plain) >= pages // 2  # the default: mapped afresh, every page faults
    assert int(reused) < pages // 100
    assert int(released) >= pages // 2  # handed back after a job: faults in once more


def test_the_plan_is_never_slower_than_a_verified_constant_speed(
        robot: RobotParams, chamfer: Chamfer, planner: Planner) -> None:
    """Floor (performance issue, item 4): a plan slower than the best verified constant speed,
    or one that did not verify, gives way to that speed's servo samples, verified as the cell
    runs them; a faster verified plan is kept as it is."""
    limits = Limits()
    # a verified constant speed (the search's answer is 0.812 mm/s; 0.7 passes with room, so
    # its servo samples pass at once), as best_constant_speed reports one
    ver = verify(robot, chamfer, limits, constant_speed_profile(0.7e-3, chamfer, limits))
    assert ver.passed
    base = ConstantSpeedBaseline(0.7e-3, ver.chamfer_time, ver, None, 1)
    # a verified but slow "plan": half that speed, through the planner's own assembly
    slow_motion = constant_speed_motion(0.5 * base.velocity, chamfer, limits)
    rec = SolverRecord("test", "slow", True, 0, 0.0, 0.0, "a deliberately slow plan")
    slow = planner._assemble(slow_motion, None, rec, robot, chamfer, limits,
                             _Options(1e-3, 72, 0.0), lower_bound(robot, chamfer, limits,
                                                                  np.zeros(1)))
    assert slow.status == "optimal" and slow.duration > base.duration
    out = planner.floor(slow, base, robot, chamfer, limits)
    assert out.status == "constant_speed" and "faster than the optimised plan" in out.message
    assert out.duration < slow.duration
    assert out.duration == pytest.approx(base.duration, rel=0.01)  # the first speed passed
    assert f"{0.7:.4g} mm/s as servo samples" in out.message
    assert np.allclose(np.diff(out.t), 1e-3)  # servo samples
    again = verify(robot, chamfer, limits, out.profile)
    assert again.passed and again.peak == pytest.approx(out.verification.peak, rel=1e-9)
    assert out.solver == slow.solver
    # an unverified plan gives way too, whatever its duration
    bad = replace(slow, status="unverified", message="verification failed: test",
                  duration=0.001)
    out = planner.floor(bad, base, robot, chamfer, limits)
    assert out.status == "constant_speed" and "unverified" in out.message
    # a faster verified plan is kept
    fast = replace(slow, duration=0.5 * base.duration)
    assert planner.floor(fast, base, robot, chamfer, limits) is fast
    # but not a faster iterate that did not converge (stopped at its time budget), although
    # its contact verification passed: it need not keep the z axis's limits
    stopped = replace(fast, status="not_converged")
    out = planner.floor(stopped, base, robot, chamfer, limits)
    assert out.status == "constant_speed" and "not_converged" in out.message
