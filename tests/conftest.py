"""Shared fixtures: the default robot and chamfer, and the model's 72-direction step study.

The test workers (pytest-xdist) run with app.fastclock's coarse ``clock()`` preloaded, as the
service's solver workers do: without it a third of every in-process verification is CasADi
reading the CPU time through a system call (tests/test_verify.py, one process: 83 s without,
53 s with). The controller builds the library before it starts the workers; each worker drops it
from its environment at once, so that the processes a test starts (servers, probes, the JIT's
compilers) get the system's clock as they would anywhere. ``-n 0`` runs without it.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from app import fastclock
from solver.constants import DEFAULT_FORCE_BOUND
from solver.params import Chamfer, RobotParams, ibm7545, paper_chamfer
from solver.plan import Planner
from solver.response import LateralResponse, step_responses

# The service opens its batch database at start-up (app.store), by default in the working
# directory: every app and server a test starts gets a directory of its own instead (servers of
# module fixtures share this session one), so no test resumes another's batches.
os.environ["SCARA_INSERT_DATA_DIR"] = tempfile.mkdtemp(prefix="scara_insert_test_data_")

_TEST_CLOCK = "SCARA_INSERT_TEST_CLOCK"  # the preloaded library's path, for the workers to drop
PRELOADED_CLOCK: str | None = None  # in a worker: the library it runs with (tests/test_fastclock)
if os.environ.get("PYTEST_XDIST_WORKER") and os.environ.get(_TEST_CLOCK):
    PRELOADED_CLOCK = os.environ.pop(_TEST_CLOCK)
    fastclock.drop(PRELOADED_CLOCK)


@pytest.hookimpl(optionalhook=True)  # xdist's hook: unknown under -p no:xdist
def pytest_xdist_setupnodes(config: pytest.Config, specs: object) -> None:
    """In the controller, before the workers start: preload the coarse clock into them (the
    console script's copy in the JIT's cache folder, built there once)."""
    path = None if os.environ.get(_TEST_CLOCK) else fastclock.cached()
    if path is None:
        return  # no compiler or cache folder (the system clock), or already preloaded
    os.environ["LD_PRELOAD"] = fastclock.preload(path)
    os.environ[_TEST_CLOCK] = path

    def restore() -> None:  # the controller's environment as it was (pytest.main twice)
        os.environ.pop(_TEST_CLOCK, None)
        fastclock.drop(path)

    config.add_cleanup(restore)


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
