"""Shared fixtures: the default robot and chamfer, and the model's 72-direction step study."""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from solver.constants import DEFAULT_FORCE_BOUND
from solver.params import Chamfer, RobotParams, ibm7545, paper_chamfer
from solver.plan import Planner
from solver.response import LateralResponse, step_responses

# The service opens its batch database at start-up (app.store), by default in the working
# directory: every app and server a test starts gets a directory of its own instead (servers of
# module fixtures share this session one), so no test resumes another's batches.
os.environ["SCARA_INSERT_DATA_DIR"] = tempfile.mkdtemp(prefix="scara_insert_test_data_")


@pytest.fixture(autouse=True)
def _batch_data_dir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    monkeypatch.setenv("SCARA_INSERT_DATA_DIR", str(tmp_path / "data"))
    yield


@pytest.fixture(scope="session")
def robot() -> RobotParams:
    return ibm7545()


@pytest.fixture(scope="session")
def chamfer() -> Chamfer:
    return Chamfer()


@pytest.fixture(scope="session")
def planner() -> Planner:
    """One planner for the session: later plans warm-start from earlier ones, as in a worker."""
    return Planner()


@pytest.fixture(scope="session")
def paper_part() -> Chamfer:
    """The paper's own contact law and no clearance (its synthesis stops at Δz_end)."""
    return paper_chamfer()


@pytest.fixture(scope="session")
def study(robot: RobotParams, paper_part: Chamfer) -> list[LateralResponse]:
    psis = np.radians(np.arange(0.0, 360.0, 2.5))
    return step_responses(robot, DEFAULT_FORCE_BOUND, psis, chamfer=paper_part, samples=1501)
