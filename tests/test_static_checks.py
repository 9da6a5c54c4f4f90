"""ruff and mypy, as configured in pyproject.toml, are part of the test run."""

from __future__ import annotations

import ast
import os
import shutil
import subprocess
import sys
import time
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


# slow: the default run must fit 10 minutes on a clean 2-core machine (CI); runs with -m slow
@pytest.mark.slow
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


def _dead_pid() -> int:
    gone = subprocess.Popen(["true"])
    gone.wait()
    return gone.pid


def test_jit_files_of_processes_that_are_gone_are_swept(tmp_path: Path) -> None:
    """A process killed before its exit handlers leaves its generated sources in its cwd, and
    every process leaves its (emptied) object folder in the temporary directory: the next
    process that compiles removes those of processes that no longer run, if this user's and
    older than JIT_SWEEP_AGE, and only those."""
    from solver.constants import JIT_SWEEP_AGE
    from solver.model import _sweep

    dead, me = _dead_pid(), os.getpid()
    cwd, tmp = tmp_path / "cwd", tmp_path / "tmp"
    cwd.mkdir()
    tmp.mkdir()
    for name in (f"scara_jit_{dead}_aB3x.c", f"scara_jit_{dead}_new1.c",
                 f"scara_jit_{me}_Qw9z.c", "scara_jit_notes.c", "mine.c",
                 "scara_jit_99999999999999999999_x.c"):
        (cwd / name).write_text("int f;")
    # mkdtemp's names: the prefix, then 8 random characters
    for name in (f"scara_insert_jit_{dead}_k2m8qz0a", f"scara_insert_jit_{dead}_fresh_ab",
                 f"scara_insert_jit_{me}_j7w1x_pe", "scara_insert_jit_2_4_8i3g",
                 "scara_insert_jit_def_old1", "scara_insert_jit_99999999999999999999_abcdefgh"):
        (tmp / name).mkdir()
        (tmp / name / "lib.so").write_text("")
    (tmp / "scara_insert_jit_2_4_8i3g" / "lib.so").unlink()  # an older name, empty
    old = time.time() - 2 * JIT_SWEEP_AGE
    for path in [*cwd.iterdir(), *tmp.iterdir()]:
        if "new1" not in path.name and "fresh" not in path.name:  # those are recent
            os.utime(path, (old, old))
    _sweep(str(cwd), str(tmp))
    assert sorted(p.name for p in cwd.iterdir()) == sorted(
        [f"scara_jit_{dead}_new1.c", f"scara_jit_{me}_Qw9z.c", "scara_jit_notes.c", "mine.c",
         "scara_jit_99999999999999999999_x.c"])
    assert sorted(p.name for p in tmp.iterdir()) == sorted(
        [f"scara_insert_jit_{dead}_fresh_ab", f"scara_insert_jit_{me}_j7w1x_pe",
         "scara_insert_jit_def_old1", "scara_insert_jit_99999999999999999999_abcdefgh"])


def test_a_process_that_compiles_sweeps_and_names_its_folder(tmp_path: Path) -> None:
    """The sweep runs where the JIT is set up, and a process's folder carries its pid (what
    the next one's sweep goes by)."""
    from solver.constants import JIT_SWEEP_AGE

    tmp, cwd = tmp_path / "tmp", tmp_path / "cwd"
    tmp.mkdir()
    cwd.mkdir()
    left = tmp / f"scara_insert_jit_{_dead_pid()}_k2m8qz0a"
    left.mkdir()
    old = time.time() - 2 * JIT_SWEEP_AGE
    os.utime(left, (old, old))
    code = ("import os; from solver.model import jit_options; o = jit_options(); "
            "print(os.path.basename(o['jit_options']['directory']) if o else '-', os.getpid())")
    res = subprocess.run([sys.executable, "-c", code], cwd=cwd, capture_output=True,
                         text=True, timeout=120, check=False,
                         env={**os.environ, "PYTHONPATH": str(ROOT), "TMPDIR": str(tmp)})
    assert res.returncode == 0, res.stderr
    folder, pid = res.stdout.split()
    if folder == "-":
        pytest.skip("no C compiler: nothing is compiled, nothing swept")
    assert folder.startswith(f"scara_insert_jit_{pid}_")
    assert not left.exists()
