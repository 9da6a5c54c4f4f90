"""Planning on a damped arm's bore (issue 31, item 2): the energy caps' decay credit."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from solver.baselines import constant_speed_profile
from solver.certificate import bore_energy
from solver.constants import PLAN_ENERGY_MARGIN, PLAN_RELAX_ENERGY
from solver.model import linearize
from solver.params import Chamfer, Limits, RobotParams, ibm7545_damped
from solver.plan import Planner, decay_credit, energy_cap
from solver.verify import Verification, verify

PSI = np.arange(8) * (np.pi / 8)  # the default planning directions


@pytest.fixture(scope="module")
def verification(robot: RobotParams) -> Verification:
    """A real verification to vary the bore bound of (a slow constant speed, few directions)."""
    part, limits = Chamfer(), Limits()
    return verify(robot, part, limits, constant_speed_profile(0.4e-3, part, limits),
                  psi_count=8)


def test_an_undamped_bore_earns_no_credit(robot: RobotParams,
                                          verification: Verification) -> None:
    """Undamped, the bore's energy cannot fall: whatever the bound, the credit is unchanged."""
    force = Limits().max_contact_force
    for bound in (0.5 * force, 0.9 * force, 1.2 * force):
        got = decay_credit(robot, Chamfer(), PSI, force, replace(verification, bore_bound=bound),
                           PLAN_ENERGY_MARGIN, 1.0)
        assert got == 1.0


def test_a_damped_credit_plans_the_decayed_energy_up_to_the_safe_level(
        verification: Verification) -> None:
    """Damped: a plan entering the bore with its cap (margin m, credit c) whose bound came out
    at B < N_max took out the share ρ(ψ) = (safe(B) − rest)/((1 − m)·c·(safe − rest)) of its
    above-rest entry energy. With the new credit c', a cap at any margin m' decayed by ρ stays
    within (1 − m')·(safe − rest) at every direction, with equality at the tightest: the whole
    credit is used and none beyond it. A lower bound earns more; a bound the margin alone
    explains (0.95 N_max: the margin's 12 % of energy is ~5 % of force) earns none, nor one at or
    over the limit, nor one that is not finite."""
    robot, part = ibm7545_damped(), Chamfer()
    force = Limits().max_contact_force
    lin = linearize(robot)
    rest, safe = bore_energy(lin, part, PSI, force, model_rest=True)
    margin, credit = PLAN_ENERGY_MARGIN, 1.0
    credits = []
    for bound in (0.9 * force, 0.8 * force, 0.7 * force):
        new = decay_credit(robot, part, PSI, force, replace(verification, bore_bound=bound),
                           margin, credit)
        _, reached = bore_energy(lin, part, PSI, bound, model_rest=True)
        share = (reached - rest) / ((1 - margin) * credit * (safe - rest))
        relaxed = margin * PLAN_RELAX_ENERGY
        cap = energy_cap(robot, part, force, PSI, relaxed, 1.0, new) * part.misalignment
        decayed = share * (cap - rest)
        assert np.all(decayed <= (1 - relaxed) * (safe - rest) * (1 + 1e-12))
        assert np.max(decayed / ((1 - relaxed) * (safe - rest))) == pytest.approx(1.0, rel=1e-9)
        credits.append(new)
    assert 1.0 < credits[0] < credits[1] < credits[2]
    for bound in (0.95 * force, force, 1.1 * force, np.inf, np.nan):
        assert decay_credit(robot, part, PSI, force, replace(verification, bore_bound=bound),
                            margin, 1.3) == 1.3
    # a credit already earned is never taken back by a bound that used less of it
    assert decay_credit(robot, part, PSI, force, replace(verification, bore_bound=0.99 * force),
                        margin, 2.0) == 2.0


@pytest.mark.slow
def test_the_damped_default_plans_on_its_bores_decay(robot: RobotParams) -> None:
    """ibm7545-damped (2 % in each free mode): its caps bind at the certificate's safe level,
    while the windows leave its bore bound ~9 % under the limit. The relaxed re-solve plans on
    the measured decay: the plan is verified, and its chamfer stage is at least 5 % shorter
    than the undamped arm's (issue 31's target; 4.6 % without the credit)."""
    part, limits = Chamfer(), Limits()
    undamped = Planner().plan(robot, part, limits)
    damped = Planner().plan(ibm7545_damped(), part, limits)  # cold: no neighbour's credit
    assert undamped.status == "optimal" and damped.status == "optimal"
    assert damped.verification.passed
    assert damped.verification.bore_bound <= damped.verification.limit
    assert [a.action for a in damped.attempts][-2:] == ["relax", "accept"]
    assert damped.duration <= 0.95 * undamped.duration


def test_a_bound_at_the_rest_level_earns_no_credit_and_none_is_unbounded(
        verification: Verification) -> None:
    """A bore bound at or under the resting contact's force (0.3 N_max: its safe level is not
    above the rest level in every direction) measures no decay: the credit stays. One just
    above it (0.5 N_max, whose uncapped credit would be ~4) earns PLAN_CREDIT_MAX."""
    from solver.constants import PLAN_CREDIT_MAX

    robot, part = ibm7545_damped(), Chamfer()
    force = Limits().max_contact_force
    lin = linearize(robot)
    rest, safe = bore_energy(lin, part, PSI, force, model_rest=True)
    for share, uncapped in ((0.3, False), (0.5, True)):
        bound = share * force
        _, reached = bore_energy(lin, part, PSI, bound, model_rest=True)
        assert bool(np.all(reached > rest)) == uncapped
        got = decay_credit(robot, part, PSI, force, replace(verification, bore_bound=bound),
                           PLAN_ENERGY_MARGIN, 1.1)
        if uncapped:
            ratio = (1 - PLAN_ENERGY_MARGIN) * 1.1 * (safe - rest) / (reached - rest)
            assert np.min(ratio) > PLAN_CREDIT_MAX and got == PLAN_CREDIT_MAX
        else:
            assert got == 1.1


def test_the_relaxed_re_solve_on_a_raised_credit_runs_the_adaptive_mu(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """The damped preset's loop relaxes once with its decay credit raised: that re-solve runs
    the far warm instance (NLP_IPOPT_FAR_WARM_OPTIONS, μ adaptive). Solved again from the same
    start by the ordinary warm instance (monotone μ from 1e-6), it reaches the same solution
    in more iterations (measured 74 against 31)."""
    import solver.plan as plan_module
    from solver.nlp import duration, solve

    calls: list[tuple[tuple, dict, object, object]] = []

    def recorded(*args: object, **kwargs: object) -> object:
        sol, rec = solve(*args, **kwargs)  # type: ignore[arg-type]
        calls.append((args, kwargs, sol, rec))
        return sol, rec

    monkeypatch.setattr(plan_module, "solve", recorded)
    damped = Planner().plan(ibm7545_damped(), Chamfer(), Limits())
    assert damped.status == "optimal"
    assert [a.action for a in damped.attempts] == ["relax", "accept"]
    assert [kw["warm"] for _, kw, _, _ in calls] == ["duals", "far"]
    args, kwargs, far_sol, far_rec = calls[1]
    assert "adaptive μ" in far_rec.message  # type: ignore[attr-defined]
    near_sol, near_rec = solve(*args, **{**kwargs, "warm": "duals"})  # type: ignore[arg-type]
    assert near_rec.success and far_rec.success  # type: ignore[attr-defined]
    assert far_rec.iterations < near_rec.iterations  # type: ignore[attr-defined]
    nlp, data = args[0], args[1]
    assert duration(nlp, far_sol, data) == pytest.approx(  # type: ignore[arg-type]
        duration(nlp, near_sol, data), rel=1e-6)  # type: ignore[arg-type]
