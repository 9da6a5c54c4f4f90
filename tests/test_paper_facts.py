"""The paper's Sect. IV-V observations, reproduced on the default robot (MODEL.md §4)."""

from __future__ import annotations

import math

import numpy as np

from solver.facts import paper_facts
from solver.params import Chamfer, RobotParams
from solver.response import LateralResponse, paper_synthesis


def test_static_discrepancy_at_45_degrees(robot: RobotParams, paper_part: Chamfer) -> None:
    facts = paper_facts(robot, paper_part)
    assert abs(math.degrees(facts.phi_45) - 30.0) <= 2.0


def test_slowest_response_near_0_or_180(robot: RobotParams, paper_part: Chamfer,
                                        study: list[LateralResponse]) -> None:
    facts = paper_facts(robot, paper_part, study=study)
    assert min(abs(math.degrees(facts.slowest_psi) % 180.0 - a) for a in (0.0, 180.0)) <= 10.0


def test_largest_discrepancy_near_22_5_or_157_5(robot: RobotParams, paper_part: Chamfer) -> None:
    facts = paper_facts(robot, paper_part)
    assert math.degrees(facts.largest_phi_psi_grid) in (22.5, 157.5)
    assert abs(math.degrees(facts.largest_phi_psi) % 180.0 - 22.5) <= 7.5 or \
        abs(math.degrees(facts.largest_phi_psi) % 180.0 - 157.5) <= 7.5


def test_depth_limiting_worst_case_near_0_or_180(robot: RobotParams, paper_part: Chamfer,
                                                 study: list[LateralResponse]) -> None:
    facts = paper_facts(robot, paper_part, study=study)
    assert min(abs(math.degrees(facts.depth_worst_psi) % 180.0 - a) for a in (0.0, 180.0)) <= 10.0


def test_synthesis_is_a_monotone_envelope_from_rest(paper_part: Chamfer,
                                                    study: list[LateralResponse]) -> None:
    syn = paper_synthesis(study, paper_part.end_depth)
    assert syn.complete
    assert syn.z[0] == 0.0 and syn.z[-1] == paper_part.end_depth
    assert np.all(np.diff(syn.z) >= 0)
    # it is the envelope: below every ψ's own compatible depth
    for r in study:
        assert r.dz_compat is not None
        assert np.all(syn.z[:-1] <= np.interp(syn.t[:-1], r.t, r.dz_compat) + 1e-15)
    # the ψ ↔ ψ + π mirror responds the same to first order, so the envelope is not one-sided
    assert syn.duration > 0
