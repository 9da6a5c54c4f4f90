"""ruff and mypy, as configured in pyproject.toml, are part of the test run."""

from __future__ import annotations

import ast
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _run(*cmd: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300, check=False)


@pytest.mark.skipif(shutil.which("ruff") is None and not (Path(sys.prefix) / "bin/ruff").exists(),
                    reason="ruff not installed (pip install -e '.[test]')")
def test_ruff_clean() -> None:
    ruff = shutil.which("ruff") or str(Path(sys.prefix) / "bin/ruff")
    res = _run(ruff, "check", ".")
    assert res.returncode == 0, res.stdout + res.stderr


def test_mypy_clean() -> None:
    pytest.importorskip("mypy")
    res = _run(sys.executable, "-m", "mypy")
    assert res.returncode == 0, res.stdout + res.stderr


def test_solver_imports_point_inward() -> None:
    """solver/ imports only numpy, casadi and the standard library (architecture habit 1)."""
    third_party_allowed = {"numpy", "casadi"}
    offenders = []
    for path in (ROOT / "solver").rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            else:
                continue
            for name in names:
                top = name.split(".")[0]
                if top not in third_party_allowed | {"solver"} and \
                        top not in sys.stdlib_module_names:
                    offenders.append(f"{path.name}: import {name}")
    assert not offenders, offenders


def test_jit_leaves_the_working_directory_clean(tmp_path: Path) -> None:
    """CasADi's JIT writes C files (the verifier's integrators, the NLP's interval
    derivatives); they must go to a private folder, not the cwd."""
    code = ("import numpy as np; from solver.params import *; from solver.profile import Profile;"
            "from solver.verify import verify; t = np.linspace(0, 0.05, 5);"
            "verify(ibm7545(), Chamfer(), Limits(), Profile(t, 1e-3 * t));"
            "from solver.nlp import Shape, get_nlp; get_nlp(Shape(1, 4))")
    res = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True,
                         text=True, timeout=300, check=False,
                         env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert res.returncode == 0, res.stderr
    assert list(tmp_path.iterdir()) == []


def test_jit_and_interpreted_verifier_agree(tmp_path: Path) -> None:
    """The compiled right-hand side is the interpreted one: same peak force. A compiler that
    is there but fails leaves the verifier interpreted, with a warning, not broken."""
    code = ("import numpy as np; from solver.params import *; from solver.profile import Profile;"
            "from solver.verify import verify; t = np.linspace(0, 0.03, 7);"
            "print(repr(verify(ibm7545(), Chamfer(), Limits(), Profile(t, 2e-3 * t),"
            " psi_count=36).peak)); from solver.nlp import Shape, get_nlp; get_nlp(Shape(1, 4))")
    peaks = []
    for compiler in ("gcc", "none", "false"):  # false: a compiler that fails (a warning)
        env = {**os.environ, "PYTHONPATH": str(ROOT),
               "SCARA_INSERT_JIT_COMPILER": compiler}
        res = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True,
                             text=True, timeout=300, check=False, env=env)
        assert res.returncode == 0, res.stderr
        assert ("JIT compilation failed" in res.stderr) == (compiler == "false"), res.stderr
        peaks.append(float(res.stdout.strip().splitlines()[-1]))
    assert peaks[0] == pytest.approx(peaks[1], rel=1e-6)
    assert peaks[2] == peaks[1]  # both interpreted


def test_jit_files_of_processes_that_are_gone_are_swept(tmp_path: Path) -> None:
    """A process killed before its exit handlers leaves its generated sources in its cwd, and
    every process leaves its (emptied) object folder in the temporary directory: the next
    process that compiles removes those of processes that no longer run, and only those."""
    from solver.model import _sweep

    gone = subprocess.Popen(["true"])
    gone.wait()
    cwd, tmp = tmp_path / "cwd", tmp_path / "tmp"
    cwd.mkdir()
    tmp.mkdir()
    me = os.getpid()
    for name in (f"scara_jit_{gone.pid}_aB3x.c", f"scara_jit_{me}_Qw9z.c", "scara_jit_notes.c",
                 "mine.c"):
        (cwd / name).write_text("int f;")
    for name in (f"scara_insert_jit_{gone.pid}_k2m8qz0a", f"scara_insert_jit_{me}_j7w1x_pe",
                 "scara_insert_jit_2_4_8i3g", "scara_insert_jit_def_old1"):
        (tmp / name).mkdir()  # mkdtemp's names: the prefix, then 8 random characters
    (tmp / f"scara_insert_jit_{gone.pid}_k2m8qz0a" / "lib.so").write_text("")
    (tmp / f"scara_insert_jit_{me}_j7w1x_pe" / "lib.so").write_text("")
    (tmp / "scara_insert_jit_def_old1" / "lib.so").write_text("")  # older name, not empty
    _sweep(str(cwd), str(tmp))
    assert sorted(p.name for p in cwd.iterdir()) == sorted(
        [f"scara_jit_{me}_Qw9z.c", "scara_jit_notes.c", "mine.c"])
    assert sorted(p.name for p in tmp.iterdir()) == sorted(
        [f"scara_insert_jit_{me}_j7w1x_pe", "scara_insert_jit_def_old1"])
