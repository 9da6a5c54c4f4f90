"""constraints.txt makes a test run a function of the commit (README, "Pinned versions")."""

from __future__ import annotations

import os
import re
import tomllib
from importlib import metadata
from pathlib import Path

import pytest
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name
from packaging.version import Version

ROOT = Path(__file__).resolve().parents[1]
INSTALL = "pip install -q -c constraints.txt -e '.[test]'"


def _pins() -> dict[str, Version]:
    """The exact pins of constraints.txt, by canonical name; each line one ``name==version``."""
    pins: dict[str, Version] = {}
    for number, raw in enumerate((ROOT / "constraints.txt").read_text().splitlines(), 1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        match = re.fullmatch(r"([A-Za-z0-9][A-Za-z0-9._-]*)==([^\s;]+)", line)
        assert match, f"constraints.txt:{number}: not an exact pin: {raw!r}"
        name = canonicalize_name(match[1])
        assert name not in pins, f"constraints.txt:{number}: {name} pinned twice"
        pins[name] = Version(match[2])
    return pins


def _direct() -> list[Requirement]:
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    reqs = list(project["dependencies"])
    for extra in project.get("optional-dependencies", {}).values():
        reqs += extra
    return [Requirement(r) for r in reqs]


def test_every_direct_dependency_is_pinned_within_its_range() -> None:
    pins = _pins()
    missing, outside = [], []
    for req in _direct():
        name = canonicalize_name(req.name)
        if name not in pins:
            missing.append(req.name)
        elif not req.specifier.contains(pins[name], prereleases=True):
            outside.append(f"{req.name}: {pins[name]} not in {req.specifier}")
    assert not missing, f"not in constraints.txt: {missing}"
    assert not outside, outside


def test_the_checkers_are_pinned_exactly_in_pyproject() -> None:
    """ruff and mypy decide test_static_checks: a range would let a release turn main red."""
    by_name = {canonicalize_name(r.name): r for r in _direct()}
    for checker in ("ruff", "mypy"):
        spec = list(by_name[checker].specifier)
        assert len(spec) == 1 and spec[0].operator == "==", (checker, str(by_name[checker]))


def test_the_readme_and_ci_install_with_the_constraints() -> None:
    readme = (ROOT / "README.md").read_text().split("\n")
    commands = [line for line in readme[:8] if line.startswith("python3 -m venv")]
    assert len(commands) == 2, commands
    assert INSTALL in commands[1] and commands[1].endswith("python -m pytest")
    ci = (ROOT / ".ci" / "run").read_text()
    assert commands[1] in ci, "'.ci/run' must run the README's test command verbatim"
    assert "-c constraints.txt" in (ROOT / "Dockerfile").read_text()


def test_ci_installed_what_the_constraints_pin() -> None:
    """Under CI (the README's test command) every pinned package is installed at its pin."""
    if os.environ.get("CI", "").lower() not in ("1", "true"):
        pytest.skip("outside CI: a developer's venv may be ahead of the pins; CI's is fresh")
    off = []
    for name, version in _pins().items():
        try:
            installed = Version(metadata.version(name))
        except metadata.PackageNotFoundError:
            off.append(f"{name}: not installed")
            continue
        if installed != version:
            off.append(f"{name}: {installed} installed, {version} pinned")
    assert not off, off
