"""Trim the image's virtual environment (run in the Dockerfile's build stage).

The CasADi wheel stores each shared library's symlinks (libX.so, libX.so.3, libX.so.3.7) as
full copies: keep one file of each set of identical files in the casadi package and make the
others symlinks to it (same bytes, so the dynamic loader sees no difference). Drop its static
libraries (``*.a``: for linking programs against CasADi, never loaded by Python).
"""

from __future__ import annotations

import hashlib
import sys
from pathlib import Path


def trim(venv: Path) -> int:
    """Bytes saved."""
    saved = 0
    for folder in venv.glob("lib/python3*/site-packages/casadi"):
        for lib in folder.glob("*.a"):
            saved += lib.stat().st_size
            lib.unlink()
        groups: dict[tuple[int, str], list[Path]] = {}
        for f in folder.iterdir():
            if f.is_file() and not f.is_symlink() and ".so" in f.name:
                key = (f.stat().st_size, hashlib.sha256(f.read_bytes()).hexdigest())
                groups.setdefault(key, []).append(f)
        for same in groups.values():
            keep = max(same, key=lambda f: (len(f.name), f.name))
            for f in same:
                if f != keep:
                    saved += f.stat().st_size
                    f.unlink()
                    f.symlink_to(keep.name)
    return saved


if __name__ == "__main__":
    print(f"trimmed {trim(Path(sys.argv[1])) / 1e6:.0f} MB")
