"""A coarse ``clock()`` preloaded into the solver worker processes.

CasADi times every call an integrator makes of its right-hand side with ``std::clock()``
(``FStats``, unconditionally: no option turns it off). On Linux that is
``clock_gettime(CLOCK_PROCESS_CPUTIME_ID)``, a real system call (no vDSO), twice per call: the
verifier makes ~2,400 of them per direction, and on this machine they were a third of a
verification's time (the same 200 directions: 1.16-1.32 s, with this clock 0.77-0.87 s).

The pool therefore starts its workers with ``LD_PRELOAD`` naming a ``clock()`` that re-reads
the process's CPU time only every :data:`READ_EVERY` calls per thread and otherwise returns the
value it read last: still the process's CPU time and monotonic per thread, only coarser. Only
``clock()`` changes: IPOPT times itself with ``getrusage``, Python with ``clock_gettime``,
and neither is touched. The worker drops the variable at once, so the compilers CasADi's JIT
starts run with the system's ``clock()``.

The library is compiled from :data:`SOURCE` with the C compiler the JIT uses, once per pool,
and copied into each worker's scratch folder (gone with it). Without a compiler, or where it
fails, workers start as they are; ``SCARA_INSERT_FAST_CLOCK=false`` turns it off.

The console script's commands that solve in their own process (``plan``, ``reproduce``, and
``batch`` and ``map`` planning here) run themselves again with it preloaded (:func:`cached`:
one copy in the JIT's cache folder, built by the first): the default ``scara-insert`` took
10.7 s with the system clock and 6.8-7.2 s with this one.
"""

from __future__ import annotations

import hashlib
import logging
import os
import platform
import re
import shutil
import subprocess
import sys
import tempfile

from solver.constants import JIT_COMPILER_ENV
from solver.model import cache_folder

log = logging.getLogger("scara_insert")

READ_EVERY = 1024  # clock() calls per thread between two reads of the process's CPU time
LIBRARY = "fastclock.so"
COMPILE_TIMEOUT = 60.0  # s, to build it and to load it once
_LOAD_CHECK = "import ctypes; ctypes.CDLL(None).clock()"
SOURCE = f"""\
#include <time.h>

/* clock(), re-reading the process's CPU time once every {READ_EVERY} calls per thread */
clock_t clock(void) {{
    static __thread unsigned long calls = 0;
    static __thread clock_t last = (clock_t)-1;
    if (calls++ % {READ_EVERY}UL == 0 || last == (clock_t)-1) {{
        struct timespec ts;
        if (clock_gettime(CLOCK_PROCESS_CPUTIME_ID, &ts) != 0)
            return (clock_t)-1;
        last = (clock_t)(ts.tv_sec * (long)CLOCKS_PER_SEC
                         + ts.tv_nsec / (1000000000L / (long)CLOCKS_PER_SEC));
    }}
    return last;
}}
"""


def compiled() -> bytes | None:
    """The library, compiled and checked to load (once per pool: workers get a copy in their
    scratch folders); None without a compiler, or where building or loading it fails (logged:
    workers then use the system clock)."""
    compiler = os.environ.get(JIT_COMPILER_ENV, "gcc")
    if compiler == "none" or shutil.which(compiler) is None:
        return None
    try:
        with tempfile.TemporaryDirectory(prefix="scara_insert_clock_") as folder:
            source = os.path.join(folder, "fastclock.c")
            target = os.path.join(folder, LIBRARY)
            with open(source, "w", encoding="ascii") as f:
                f.write(SOURCE)
            subprocess.run([compiler, "-O2", "-shared", "-fPIC", "-o", target, source],
                           check=True, capture_output=True, timeout=COMPILE_TIMEOUT)
            # loads where it will be used (a temporary folder mounted noexec would not)
            probe = subprocess.run([sys.executable, "-c", _LOAD_CHECK],
                                   env={**os.environ, "LD_PRELOAD": target},
                                   capture_output=True, text=True, timeout=COMPILE_TIMEOUT,
                                   check=True)
            if probe.stderr.strip():
                raise OSError(probe.stderr.strip())
            with open(target, "rb") as f:
                return f.read()
    except (OSError, subprocess.SubprocessError) as exc:
        log.warning("fast clock not built; workers use the system clock()",
                    extra={"fields": {"reason": str(exc)[-300:]}})
        return None


def _loads(path: str) -> bool:
    """Whether a Python process preloading ``path`` starts cleanly (where it lies: a cache
    folder on a noexec mount, or a file built for another machine, would not load)."""
    try:
        probe = subprocess.run([sys.executable, "-c", _LOAD_CHECK],
                               env={**os.environ, "LD_PRELOAD": path}, capture_output=True,
                               text=True, timeout=COMPILE_TIMEOUT, check=False)
    except (OSError, subprocess.SubprocessError):
        return False
    return probe.returncode == 0 and not probe.stderr.strip()


def cached() -> str | None:
    """The library's path in the JIT's cache folder (:func:`solver.model.cache_folder`),
    compiled there by the first process that asks and checked to load from there (named by a
    hash of :data:`SOURCE`, the compiler and the machine; written whole or not at all). None
    without a compiler, a writable cache folder, or a folder LD_PRELOAD can name, or where
    building or writing it fails: the caller then runs with the system's clock()."""
    folder = cache_folder()
    if folder is None:
        return None
    compiler = os.environ.get(JIT_COMPILER_ENV, "gcc")
    key = "\0".join([SOURCE, compiler, platform.machine()])
    digest = hashlib.sha256(key.encode()).hexdigest()[:20]
    path = os.path.abspath(os.path.join(folder, f"{LIBRARY[:-3]}_{digest}.so"))
    if re.search(r"[:\s]", path):
        return None  # LD_PRELOAD could not name it: nothing to build
    if os.path.exists(path):
        return path
    library = compiled()
    if library is None:
        return None
    try:
        with tempfile.TemporaryDirectory(prefix=".fastclock_", dir=folder) as scratch:
            built = install(library, scratch)
            if built is None or not _loads(built):
                return None
            os.replace(built, path)  # atomic: another process sees the whole file or none
    except OSError as exc:  # a full disk, another user's folder: the system clock, then
        log.warning("fast clock not kept in the cache folder",
                    extra={"fields": {"folder": folder, "reason": str(exc)[-300:]}})
        return None
    return path


def install(library: bytes, folder: str) -> str | None:
    """Write the compiled ``library`` into ``folder``: its path, or None where LD_PRELOAD
    could not name it (it splits at colons and white space: nothing is preloaded then)."""
    path = os.path.join(folder, LIBRARY)
    if re.search(r"[:\s]", path):
        log.warning("fast clock not used: LD_PRELOAD cannot name its folder",
                    extra={"fields": {"folder": folder}})
        return None
    with open(path, "wb") as f:
        f.write(library)
    return path


def drop_ours() -> None:
    """Remove every library of this module's making from ``LD_PRELOAD`` (a process started
    with ``LD_PRELOAD=$(scara-insert fast-clock)``, e.g. a Dask worker, has it loaded
    already), so that the processes it starts get the system's clock()."""
    current = os.environ.get("LD_PRELOAD")
    if current is None:
        return
    ours = re.compile(rf"{re.escape(LIBRARY[:-3])}(_[0-9a-f]{{20}})?\.so")
    for entry in re.split(r"[:\s]+", current):
        if entry and ours.fullmatch(os.path.basename(entry)):
            drop(entry)


def preload(library: str) -> str:
    """The ``LD_PRELOAD`` value that adds ``library`` to the current one."""
    current = os.environ.get("LD_PRELOAD", "")
    return f"{library}:{current}" if current else library


def drop(library: str) -> None:
    """In a worker: remove ``library`` from ``LD_PRELOAD``, so that the processes it starts
    do not preload it. (This process has it loaded already.)"""
    current = os.environ.get("LD_PRELOAD")
    if current is None:
        return
    kept = [p for p in re.split(r"[:\s]+", current) if p and p != library]
    if kept:
        os.environ["LD_PRELOAD"] = ":".join(kept)
    else:
        del os.environ["LD_PRELOAD"]
