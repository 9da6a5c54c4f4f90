"""The baselines' search (solver.baselines.largest_passing) on analytic scores: a known answer."""

from __future__ import annotations

from collections.abc import Callable
from types import SimpleNamespace

import numpy as np
import pytest

from solver.baselines import BelowRange, largest_passing
from solver.constants import BASELINE_REFINE_NEAR, BASELINE_SPEED_RTOL


def _verifier(crossing: float, curvature: float = 0.0
              ) -> tuple[list[float], Callable[[float], SimpleNamespace]]:
    """A fake verifier: peak/limit = x/crossing (1 + curvature·(x − crossing)); passes below 1."""
    calls: list[float] = []

    def check(x: float) -> SimpleNamespace:
        calls.append(x)
        score = x / crossing * (1 + curvature * (x - crossing))
        return SimpleNamespace(peak=score, bore_bound=0.0, limit=1.0, passed=score <= 1.0,
                               final=True)

    return calls, check


@pytest.mark.parametrize("crossing, curvature",
                         [(0.37, 0.0), (0.37, 2.0), (0.05, -0.5), (0.9, 0.0)])
def test_search_brackets_the_crossing(crossing: float, curvature: float) -> None:
    calls, check = _verifier(crossing, curvature)
    found = largest_passing(check, 1.0)  # type: ignore[arg-type]
    assert found.passed is not None and found.passed.passed
    assert found.value <= crossing < found.rejected  # type: ignore[operator]
    assert found.rejected - found.value <= BASELINE_SPEED_RTOL * found.value  # type: ignore[operator]
    assert found.evaluations == len(calls)
    assert len(calls) <= 8  # bisection from 1.0 to 1 % of 0.37 would take ~9 (and 13 for 0.05)


def test_known_top_is_not_checked_again() -> None:
    calls, check = _verifier(0.37)
    top = check(1.0)
    calls.clear()
    found = largest_passing(check, 1.0, at_top=top)  # type: ignore[arg-type]
    assert 1.0 not in calls
    assert found.evaluations == len(calls)
    assert found.value <= 0.37 < found.rejected  # type: ignore[operator]


def test_a_passing_top_is_the_answer() -> None:
    calls, check = _verifier(2.0)
    found = largest_passing(check, 1.0)  # type: ignore[arg-type]
    assert (found.value, found.rejected, calls) == (1.0, None, [1.0])


@pytest.mark.parametrize("power", [0.5, 0.85, 1.0, 1.5, 3.0])
@pytest.mark.parametrize("crossing", [0.016, 0.37])
def test_a_power_law_is_bracketed_in_four_trials(power: float, crossing: float) -> None:
    """score = (x / crossing)^power: the log-log secant is exact for it (bisection from 1 to
    1 % of 0.016 would take 13 trials)."""
    calls: list[float] = []

    def check(x: float) -> SimpleNamespace:
        calls.append(x)
        score = (x / crossing) ** power
        return SimpleNamespace(peak=score, bore_bound=0.0, limit=1.0, passed=score <= 1.0,
                               final=True)

    found = largest_passing(check, 1.0)  # type: ignore[arg-type]
    assert found.value <= crossing < found.rejected  # type: ignore[operator]
    assert found.rejected - found.value <= BASELINE_SPEED_RTOL * found.value  # type: ignore[operator]
    assert len(calls) <= 4


def _floored(crossing: float, floor: float
             ) -> tuple[list[float], Callable[[float], SimpleNamespace]]:
    """A fake verifier with nothing to verify below ``floor`` (an incomplete synthesis)."""
    calls, check = _verifier(crossing)

    def floored(x: float) -> SimpleNamespace:
        if x < floor:
            calls.append(x)
            raise BelowRange
        return check(x)

    return calls, floored


def test_nothing_to_verify_below_a_floor_ends_the_search_without_a_pass() -> None:
    """Crossing 0.05 below floor 0.3: every x that can be verified fails. The search used to
    halve x for all 24 trials (the synthesis's horizon doubling each time)."""
    calls, check = _floored(0.05, 0.3)
    found = largest_passing(check, 1.0)  # type: ignore[arg-type]
    assert found.passed is None and found.value == 0.0
    assert found.rejected is not None and 0.3 <= found.rejected <= 0.3 * (1 + BASELINE_SPEED_RTOL)
    assert found.evaluations == len(calls) <= 12
    assert max(x for x in calls if x < 0.3) >= 0.3 / (1 + BASELINE_SPEED_RTOL)


def test_a_floor_below_the_crossing_still_brackets_it() -> None:
    calls, check = _floored(0.37, 0.3)
    found = largest_passing(check, 1.0)  # type: ignore[arg-type]
    assert found.passed is not None
    assert 0.3 <= found.value <= 0.37 < found.rejected  # type: ignore[operator]
    assert found.rejected - found.value <= BASELINE_SPEED_RTOL * found.value  # type: ignore[operator]
    assert found.evaluations == len(calls) <= 8


def test_a_top_with_nothing_to_verify_is_no_pass() -> None:
    calls, check = _floored(0.37, 2.0)
    found = largest_passing(check, 1.0)  # type: ignore[arg-type]
    assert (found.value, found.passed, found.rejected, calls) == (0.0, None, None, [1.0])


@pytest.mark.parametrize("start", [0.2, 0.36, 0.5, 0.9])
def test_a_start_moves_the_first_trial_not_the_answer(start: float) -> None:
    """A start below the crossing (a pass) or above it (a failure): the same bracket."""
    calls, check = _verifier(0.37, 2.0)
    found = largest_passing(check, 1.0, start=start)  # type: ignore[arg-type]
    assert calls[0] == start
    assert found.passed is not None and found.passed.passed
    assert found.value <= 0.37 < found.rejected  # type: ignore[operator]
    assert found.rejected - found.value <= BASELINE_SPEED_RTOL * found.value  # type: ignore[operator]
    assert found.evaluations == len(calls)
    # a failing start bounds the bracket: the top is never run
    assert (1.0 in calls) == (start < 0.37)


def test_a_passing_start_still_finds_a_passing_top() -> None:
    calls, check = _verifier(2.0)
    found = largest_passing(check, 1.0, start=0.3)  # type: ignore[arg-type]
    assert (found.value, found.rejected, calls) == (1.0, None, [0.3, 1.0])


def test_a_start_with_nothing_to_verify_becomes_the_floor() -> None:
    calls, check = _floored(0.37, 0.3)
    found = largest_passing(check, 1.0, start=0.1)  # type: ignore[arg-type]
    assert calls[:2] == [0.1, 1.0]
    assert found.passed is not None
    assert 0.3 <= found.value <= 0.37 < found.rejected  # type: ignore[operator]
    assert found.rejected - found.value <= BASELINE_SPEED_RTOL * found.value  # type: ignore[operator]


def test_a_pass_island_above_the_bracket_is_found() -> None:
    """A score that hovers near the limit and dips below it on [0.40, 0.5] (a constant speed
    whose chamfer stage ends in step with the arm's ringing): the widest gap between
    near-limit failures is tried first (and fails here), the next one holds the island, whose
    top is then the answer, and the failure just above it is the rejected x."""
    calls: list[float] = []

    def check(x: float) -> SimpleNamespace:
        calls.append(x)
        score = (x / 0.37) ** 0.1 * (0.97 if 0.40 <= x <= 0.5 else 1.0)
        return SimpleNamespace(peak=score, bore_bound=0.0, limit=1.0, passed=score <= 1.0,
                               final=True)

    found = largest_passing(check, 1.0)  # type: ignore[arg-type]
    assert found.passed is not None
    assert 0.5 / (1 + BASELINE_SPEED_RTOL) <= found.value <= 0.5 < found.rejected  # type: ignore[operator]
    assert found.rejected - found.value <= BASELINE_SPEED_RTOL * found.value  # type: ignore[operator]
    assert found.evaluations == len(calls) <= 24


def _provisional(crossing: float, refined: float,
                 score: Callable[[float], float] | None = None
                 ) -> tuple[list[float], list[float], Callable[..., SimpleNamespace],
                            Callable[..., SimpleNamespace]]:
    """A fake grid verifier (score x / crossing, or ``score(x)``; provisional where it
    passes) and its refinement, which raises the score by ``refined`` (relative), as more
    directions can."""
    checks: list[float] = []
    confirms: list[float] = []
    grid_score = score or (lambda x: x / crossing)

    def check(x: float) -> SimpleNamespace:
        checks.append(x)
        s = grid_score(x)
        return SimpleNamespace(peak=s, bore_bound=0.0, limit=1.0, passed=False, final=s > 1.0)

    def confirm(x: float, grid: SimpleNamespace) -> SimpleNamespace:
        assert not grid.final and grid.peak == grid_score(x)  # the trial's own grid
        confirms.append(x)
        s = grid_score(x) * (1 + refined)
        return SimpleNamespace(peak=s, bore_bound=0.0, limit=1.0, passed=s <= 1.0, final=True)

    return checks, confirms, check, confirm


@pytest.mark.parametrize("raised", [1e-4, 0.03, 0.08])
@pytest.mark.parametrize("start", [None, 0.1])
def test_a_provisional_search_refines_near_the_limit_and_its_answer(raised: float,
                                                                    start: float | None
                                                                    ) -> None:
    """Grid passes near the limit are refined at once, those further below only if they end
    as the answer; the answer always holds refined, and the bracket is the refined score's.
    A refinement that raises the score by 8 % (over BASELINE_REFINE_NEAR) fails answers the
    grid passed: the search resumes below them."""
    checks, confirms, check, confirm = _provisional(0.37, raised)
    found = largest_passing(check, 1.0, confirm=confirm, start=start)  # type: ignore[arg-type]
    assert found.passed is not None and found.passed.passed and found.passed.final
    assert found.value in confirms
    for x in confirms:
        if x != found.value and x / 0.37 * (1 + BASELINE_REFINE_NEAR) <= 1.0:
            # refined further below the limit only as the search's answer, which failed
            assert raised > BASELINE_REFINE_NEAR and x / 0.37 * (1 + raised) > 1.0
    if start is not None:
        assert checks[0] == start and start not in confirms  # far below: left provisional
    crossing = 0.37 / (1 + raised)  # where the refined score is 1
    assert found.value <= crossing < found.rejected  # type: ignore[operator]
    assert found.rejected - found.value <= BASELINE_SPEED_RTOL * found.value  # type: ignore[operator]
    assert found.evaluations == len(checks) + len(confirms) <= 24


def test_passes_beside_a_far_failure_do_not_creep_up() -> None:
    """A passing start well below the crossing, v_max far above it (as a remembered search
    starts), and a score steeper far above than near the limit (power 1.5 up to 1.5x the
    crossing, 3 beyond; refined 0.4 % higher). The line from the last pass to v_max put every
    guess just above the last pass: 14 verifier runs, 6 of them refinements of passes. The line
    through the last two refined passes closes the bracket in 6, 2 of them refinements."""
    crossing = 0.1

    def score(x: float) -> float:
        knee = 1.5 * crossing
        return (min(x, knee) / crossing) ** 1.5 * (max(x, knee) / knee) ** 3.0

    checks, confirms, check, confirm = _provisional(crossing, 0.004, score)
    answer = crossing / 1.004 ** (1 / 1.5)  # where the refined score is 1
    found = largest_passing(check, 1.0, start=0.985 * answer,  # type: ignore[arg-type]
                            confirm=confirm)  # type: ignore[arg-type]
    assert found.passed is not None and found.passed.passed
    assert found.value <= answer < found.rejected  # type: ignore[operator]
    assert found.rejected - found.value <= BASELINE_SPEED_RTOL * found.value  # type: ignore[operator]
    assert found.evaluations == len(checks) + len(confirms) <= 7
    assert len(confirms) <= 2


def test_a_provisional_pass_needs_a_confirm() -> None:
    _, _, check, _ = _provisional(0.37, 0.0)
    with pytest.raises(ValueError, match="confirm"):
        largest_passing(check, 1.0)  # type: ignore[arg-type]


def test_the_planning_models_constant_speed_is_bracketed_by_the_verifier() -> None:
    """The planning model's crossing speed (the linearised arm, the exact law, the entry's
    certificate) is just below where the verifier's verdict switches: on the default arm the
    verifier passes it and fails the speed twice BASELINE_MODEL_SPREAD above it (the search
    starts one spread above it). A damped arm gets no prediction (the model has no bore
    windows), nor a contact that never happens."""
    from solver.baselines import constant_speed_profile, predicted_constant_speed
    from solver.constants import BASELINE_MODEL_SPREAD
    from solver.params import Chamfer, Limits, ibm7545, ibm7545_damped
    from solver.verify import verify

    robot, part, limits = ibm7545(), Chamfer(), Limits()
    v = predicted_constant_speed(robot, part, limits)
    assert v is not None and 0 < v < limits.max_z_velocity
    below = verify(robot, part, limits,
                   constant_speed_profile(v, part, limits))
    above = verify(robot, part, limits,
                   constant_speed_profile(v * (1 + 2 * BASELINE_MODEL_SPREAD), part, limits),
                   refine_failures=False)
    assert below.passed and not above.passed
    assert predicted_constant_speed(ibm7545_damped(), part, limits) is None
    assert predicted_constant_speed(robot, part.replace(clearance=2 * part.misalignment),
                                    limits) is None


def test_the_first_constant_speed_trial_screens_the_directions_the_model_scores_highest(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """The first trial, one BASELINE_MODEL_SPREAD above the model's crossing, fails on the
    default arm: screened by the planning model's per-direction scores it is one batch of
    VERIFY_BATCH directions, not the grid, and the search finds the same speed as without the
    model's scores (they only order the directions simulated)."""
    import solver.baselines as baselines_module
    from solver.constants import VERIFY_BATCH
    from solver.params import Chamfer, Limits, ibm7545
    from solver.verify import grid_count

    robot, part, limits = ibm7545(), Chamfer(), Limits()
    real = baselines_module.verify
    first: list[tuple[object, int, bool]] = []

    def recorded(*args: object, **kwargs: object) -> object:
        out = real(*args, **kwargs)  # type: ignore[arg-type]
        first.append((kwargs.get("priority"), out.psi.size, out.final and not out.passed))
        return out

    monkeypatch.setattr(baselines_module, "verify", recorded)
    screened = baselines_module.best_constant_speed(robot, part, limits)
    priority, simulated, failed = first[0]
    assert isinstance(priority, np.ndarray) and priority.shape == (grid_count(robot, part, 72),)
    assert np.all(np.isfinite(priority)) and failed and simulated == VERIFY_BATCH
    first.clear()
    monkeypatch.setattr(baselines_module, "_model_priority", lambda *a, **k: None)
    unscreened = baselines_module.best_constant_speed(robot, part, limits)
    assert first[0][0] is None and first[0][1] == grid_count(robot, part, 72)
    assert screened.velocity == unscreened.velocity


def test_a_model_crossing_near_the_speed_limit_starts_the_search_at_it() -> None:
    """Review finding: where the model's crossing is within BASELINE_MODEL_SPREAD of v_max,
    the first trial lies above v_max; ordering its directions ran a constant speed the axis
    cannot reach, and InfeasibleProblem escaped the baseline (a plan's whole answer became 422
    after the plan had run). The search starts at v_max, as it did before the ordering."""
    from solver.baselines import best_constant_speed
    from solver.params import Chamfer, Limits, ibm7545

    limits = Limits(max_contact_force=1000.0)
    found = best_constant_speed(ibm7545(), Chamfer(), limits)
    assert found.velocity == limits.max_z_velocity and found.verification is not None
    assert found.verification.passed


def test_a_speed_memory_matches_the_nearest_search_of_the_same_law_within_its_distance(
        ) -> None:
    from solver.baselines import SpeedMemory, speed_key
    from solver.constants import BASELINE_MEMORY_DISTANCE
    from solver.errors import InvalidParameter
    from solver.params import Chamfer, Limits, ibm7545

    robot, part, limits = ibm7545(), Chamfer(), Limits()

    def key(r: object, c: Chamfer = part) -> tuple[str, np.ndarray]:
        return speed_key(r, c, limits, psi_count=72, tolerance=0.0,  # type: ignore[arg-type]
                         sample_period=1e-3)

    memory = SpeedMemory(size=2)
    assert memory.nearest(*key(robot)) is None
    memory.remember(*key(robot), 1.01e-3)
    k = list(robot.joint_stiffness)
    for factor, near in ((1.05, True), (1.5, False)):  # 0.024 and 0.2 away
        k[0] = robot.joint_stiffness[0] * factor
        found = memory.nearest(*key(robot.replace(joint_stiffness=tuple(k))))
        assert (found is not None) == near
    assert 0.2 > BASELINE_MEMORY_DISTANCE > 0.024
    assert memory.nearest(*key(robot, part.replace(geometry="paper"))) is None  # another law
    # the nearest of two, and only the last `size` kept
    def heavier(f: float) -> object:
        return robot.replace(link_masses=tuple(f * m for m in robot.link_masses))

    memory.remember(*key(heavier(1.02)), 2e-3, np.ones(3))
    assert memory.nearest(*key(robot)).answer == 1.01e-3  # type: ignore[union-attr]
    memory.remember(*key(heavier(1.01)), 3e-3)
    assert len(memory) == 2
    assert memory.nearest(*key(robot)).answer == 3e-3  # type: ignore[union-attr]
    with pytest.raises(InvalidParameter, match="positive"):
        memory.remember(*key(robot), float("nan"))
    law, bad = key(robot)
    bad[0] = float("nan")
    with pytest.raises(InvalidParameter, match="finite key"):
        memory.remember(law, bad, 1e-3)
    assert memory.nearest(law, bad) is None and len(memory) == 2
    with pytest.raises(InvalidParameter):
        SpeedMemory(size=0)


def test_a_remembered_search_places_the_first_trial_and_the_answer_stays_verified(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """A neighbour of the default arm (joint 1 x1.05) searched from the default's memory: the
    first trial is one BASELINE_MEMORY_SPREAD above the default's answer, screened by the
    default search's last scores, and the model's prediction is not made; the answer is
    verified whole and bracketed to 1 % by a verified failure, and lies within that bracket
    of the search without memory."""
    import solver.baselines as baselines_module
    from solver.baselines import SpeedMemory, best_constant_speed, speed_key
    from solver.constants import BASELINE_MEMORY_SPREAD, VERIFY_BATCH
    from solver.params import Chamfer, Limits, ibm7545

    robot, part, limits = ibm7545(), Chamfer(), Limits()
    memory = SpeedMemory()
    default = best_constant_speed(robot, part, limits, memory=memory)
    assert len(memory) == 1
    k = list(robot.joint_stiffness)
    k[0] *= 1.05
    neighbour = robot.replace(joint_stiffness=tuple(k))
    real, real_verify = baselines_module.largest_passing, baselines_module.verify
    predict = baselines_module.predicted_constant_speed
    starts: list[float | None] = []
    screens: list[object] = []
    predicted: list[object] = []

    def recorded(*args: object, **kwargs: object) -> object:
        starts.append(kwargs.get("start"))  # type: ignore[arg-type]
        return real(*args, **kwargs)  # type: ignore[arg-type]

    def verified(*args: object, **kwargs: object) -> object:
        screens.append(kwargs.get("priority"))
        return real_verify(*args, **kwargs)  # type: ignore[arg-type]

    def predicts(*args: object, **kwargs: object) -> object:
        predicted.append(args[0])
        return predict(*args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(baselines_module, "largest_passing", recorded)
    monkeypatch.setattr(baselines_module, "verify", verified)
    monkeypatch.setattr(baselines_module, "predicted_constant_speed", predicts)
    cold = best_constant_speed(neighbour, part, limits)
    assert predicted == [neighbour]
    first = len(screens)
    warm = best_constant_speed(neighbour, part, limits, memory=memory)
    assert predicted == [neighbour]  # none with memory
    assert starts[1] == default.velocity * (1 + BASELINE_MEMORY_SPREAD)
    remembered = memory.nearest(*speed_key(robot, part, limits, psi_count=72, tolerance=0.0,
                                            sample_period=1e-3))
    assert remembered is not None and remembered.closest is not None
    assert remembered.closest.size > VERIFY_BATCH  # so a screen: the default's last scores
    assert np.array_equal(screens[first], remembered.closest)  # type: ignore[arg-type]
    for found in (cold, warm):
        assert found.verification is not None and found.verification.passed
        assert found.verification.final and found.rejected_velocity is not None
        assert found.rejected_velocity <= found.velocity * (1 + BASELINE_SPEED_RTOL)
    assert abs(warm.velocity / cold.velocity - 1) <= BASELINE_SPEED_RTOL
    assert len(memory) == 2


def test_a_search_stopped_before_its_bracket_closed_is_not_remembered(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """Stopped at its trial cap (two trials here) the search answers its largest pass so far,
    verified, with the bracket left open; such an answer is not a start for similar requests."""
    import solver.baselines as baselines_module
    from solver.baselines import SpeedMemory, best_constant_speed
    from solver.params import Chamfer, Limits, ibm7545

    monkeypatch.setattr(baselines_module, "BASELINE_MAX_EVALUATIONS", 2)
    memory = SpeedMemory()
    found = best_constant_speed(ibm7545(), Chamfer(), Limits(), memory=memory)
    assert found.evaluations == 2 and len(memory) == 0
    if found.verification is not None:  # its answer is still a verified pass
        assert found.verification.passed and found.verification.final
