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
    monkeypatch.setenv("LD_PRELOAD", fastclock.preload(ours))
    assert os.environ["LD_PRELOAD"] == ours
    monkeypatch.setenv("LD_PRELOAD", "/opt/jemalloc.so")
    monkeypatch.setenv("LD_PRELOAD", fastclock.preload(ours))
    assert os.environ["LD_PRELOAD"] == f"{ours}:/opt/jemalloc.so"
    fastclock.drop(str(tmp_path))
    assert os.environ["LD_PRELOAD"] == "/opt/jemalloc.so"
    monkeypatch.setenv("LD_PRELOAD", ours)
    fastclock.drop(str(tmp_path))
    assert "LD_PRELOAD" not in os.environ
