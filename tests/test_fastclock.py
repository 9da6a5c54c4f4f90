"""app.fastclock: the coarse clock() the solver workers run with."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from app import fastclock

ROOT = Path(__file__).resolve().parents[1]

# In a process with the library preloaded: clock() as C code sees it, around a CPU burn.
_PROBE = f"""
import ctypes, json, time
clock = ctypes.CDLL(None).clock
clock.restype = ctypes.c_long
def burn(seconds):
    end = time.process_time() + seconds
    while time.process_time() < end:
        pass
first = clock()  # this thread's first call reads the CPU time
cpu = time.process_time()
burn(0.05)
cached = clock()  # the same block of {fastclock.READ_EVERY} calls: the value read last
for _ in range({fastclock.READ_EVERY} - 2):
    clock()
fresh = clock()  # the next block's first call reads again
print(json.dumps({{"first": first, "cpu": cpu, "cached": cached, "fresh": fresh,
                  "per_sec": 1e6}}))
"""


@pytest.fixture(scope="module")
def library(tmp_path_factory: pytest.TempPathFactory) -> str:
    compiled = fastclock.compiled()
    if compiled is None:
        pytest.skip("no C compiler for app.fastclock")
    return fastclock.install(compiled, str(tmp_path_factory.mktemp("clock")))


def _probe(env: dict[str, str]) -> dict[str, float]:
    import json

    res = subprocess.run([sys.executable, "-c", _PROBE], capture_output=True, text=True,
                         timeout=60, check=False, env={**os.environ, **env})
    assert res.returncode == 0, res.stderr
    out: dict[str, float] = json.loads(res.stdout)
    return out


def test_the_coarse_clock_is_the_process_cpu_time_read_once_per_block(library: str) -> None:
    out = _probe({"LD_PRELOAD": library})
    assert out["first"] / out["per_sec"] == pytest.approx(out["cpu"], abs=0.01)
    assert out["cached"] == out["first"]  # 50 ms of CPU later, the same block: not re-read
    assert out["fresh"] - out["first"] >= 0.045 * out["per_sec"]  # the next block reads it
    plain = _probe({})  # the system's clock(): read at every call
    assert plain["cached"] - plain["first"] >= 0.045 * plain["per_sec"]


def test_only_this_library_is_dropped_from_the_preload_list(monkeypatch: pytest.MonkeyPatch,
                                                              tmp_path: Path) -> None:
    ours = str(tmp_path / fastclock.LIBRARY)
    other = str(tmp_path / "jemalloc.so")  # another library in the same folder stays
    monkeypatch.delenv("LD_PRELOAD", raising=False)
    assert fastclock.preload(ours) == ours
    monkeypatch.setenv("LD_PRELOAD", f"{other} /opt/x.so")
    monkeypatch.setenv("LD_PRELOAD", fastclock.preload(ours))
    assert os.environ["LD_PRELOAD"] == f"{ours}:{other} /opt/x.so"
    fastclock.drop(ours)
    assert os.environ["LD_PRELOAD"] == f"{other}:/opt/x.so"
    monkeypatch.setenv("LD_PRELOAD", ours)
    fastclock.drop(ours)
    assert "LD_PRELOAD" not in os.environ


def test_a_folder_ld_preload_cannot_name_gets_no_library(tmp_path: Path) -> None:
    """LD_PRELOAD splits at colons and white space: such a path would load nothing and make
    every process the worker starts complain."""
    for name in ("with space", "with:colon"):
        folder = tmp_path / name
        folder.mkdir()
        assert fastclock.install(b"\x7fELF", str(folder)) is None
        assert not (folder / fastclock.LIBRARY).exists()
    assert fastclock.install(b"\x7fELF", str(tmp_path)) == str(tmp_path / fastclock.LIBRARY)


def test_no_compiler_no_library(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("SCARA_INSERT_JIT_COMPILER", "none")
    assert fastclock.compiled() is None
    monkeypatch.setenv("SCARA_INSERT_JIT_COMPILER", "false")  # on the PATH, always fails
    assert fastclock.compiled() is None


def test_a_test_worker_has_the_library_loaded_but_not_in_its_environment() -> None:
    """tests/conftest.py: the xdist workers run the solver as the service's workers do, and
    the processes a test starts get the system's clock()."""
    from tests.conftest import PRELOADED_CLOCK

    if not os.environ.get("PYTEST_XDIST_WORKER"):
        pytest.skip("not an xdist worker (-n 0): the tests run with the system clock()")
    if fastclock.cached() is None:
        pytest.skip("no C compiler or cache folder for app.fastclock")
    maps = Path("/proc/self/maps")
    if not maps.exists():
        pytest.skip("no /proc/self/maps here")
    assert PRELOADED_CLOCK is not None and fastclock.cached() == PRELOADED_CLOCK
    assert PRELOADED_CLOCK in maps.read_text()
    assert "fastclock" not in os.environ.get("LD_PRELOAD", "")


# At each start and exit of an interpreter running app.cli (not of the library's load probes):
# whether the library is mapped, and whether LD_PRELOAD lists it.
_SITECUSTOMIZE = """
import atexit, os, sys
def _note(tag):
    mapped = "fastclock_" in open("/proc/self/maps").read()
    listed = "fastclock_" in os.environ.get("LD_PRELOAD", "")
    with open(os.environ["CLOCK_PROBE_LOG"], "a") as f:
        f.write(f"{tag} {os.getpid()} {mapped} {listed}\\n")
if os.environ.get("CLOCK_PROBE_LOG") and "app.cli" in " ".join(sys.orig_argv):
    _note("start")
    atexit.register(_note, "exit")
"""


def test_the_console_script_reruns_itself_with_the_cached_library(tmp_path: Path) -> None:
    """app.cli: a command that solves in its own process execs itself once with the library
    built in the JIT's cache folder, and the processes that run starts do not inherit it;
    the answer and the exit code are the run's own."""
    if fastclock.compiled() is None:
        pytest.skip("no C compiler for app.fastclock")
    if not Path("/proc/self/maps").exists():
        pytest.skip("no /proc/self/maps here")
    site = tmp_path / "site"
    site.mkdir()
    (site / "sitecustomize.py").write_text(_SITECUSTOMIZE, encoding="utf-8")
    cache = tmp_path / "jit"
    request = tmp_path / "bad.json"
    request.write_text('{"robot": {"preset": "nope"}}', encoding="utf-8")
    code = ("import sys; sys.argv = ['scara-insert', 'plan', '--request', sys.argv[1]]; "
            "from app.cli import main; sys.exit(main())")
    env = {k: v for k, v in os.environ.items() if k != "LD_PRELOAD"}
    env.update(SCARA_INSERT_JIT_CACHE=str(cache), PYTHONPATH=str(site))

    def run(log: Path, **more: str) -> subprocess.CompletedProcess[str]:
        res = subprocess.run([sys.executable, "-c", code, str(request)], capture_output=True,
                             text=True, timeout=120, check=False, cwd=ROOT,
                             env={**env, "CLOCK_PROBE_LOG": str(log), **more})
        assert res.returncode == 2, res.stderr
        assert "robot.preset" in res.stderr and res.stderr.count("error [") == 1
        return res

    for k in range(2):  # built by the first run, found by the second
        log = tmp_path / f"run{k}.log"
        run(log)
        notes = [line.split() for line in log.read_text().splitlines()]
        pids = {pid for _, pid, _, _ in notes}
        # one process: started without it, started again with it, exited without it listed
        assert len(pids) == 1
        assert [(tag, mapped, listed) for tag, _, mapped, listed in notes] == [
            ("start", "False", "False"), ("start", "True", "True"), ("exit", "True", "False")]
        built = sorted(p.name for p in cache.iterdir())
        assert len(built) == 1 and built[0].startswith("fastclock_") and built[0].endswith(".so")
    printed = subprocess.run([sys.executable, "-m", "app.cli", "fast-clock"], capture_output=True,
                             text=True, timeout=60, check=False, env=env, cwd=ROOT)
    assert printed.returncode == 0 and printed.stdout.strip() == str(cache / built[0])
    off = tmp_path / "off.log"
    run(off, SCARA_INSERT_FAST_CLOCK="false", SCARA_INSERT_JIT_CACHE=str(tmp_path / "none"))
    assert [line.split()[0] for line in off.read_text().splitlines()] == ["start", "exit"]
    assert not (tmp_path / "none").exists()


def test_drop_ours_removes_only_this_modules_libraries(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("LD_PRELOAD", "/c/fastclock_0123456789abcdef0123.so:/x/libjemalloc.so "
                       "/t/fastclock.so:/y/fastclock_extra.so")
    fastclock.drop_ours()
    assert os.environ["LD_PRELOAD"] == "/x/libjemalloc.so:/y/fastclock_extra.so"
