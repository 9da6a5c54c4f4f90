"""Older revisions of this repository checked out beside it, for side-by-side benchmarks."""

from __future__ import annotations

import contextlib
import subprocess
import tempfile
from collections.abc import Iterator
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BEFORE = "ca20947"  # the tree the speed work (issue 9) started from


@contextlib.contextmanager
def worktrees(revs: list[str], prefix: str) -> Iterator[list[tuple[str, Path]]]:
    """``(rev, path)`` for each revision, checked out (detached) into a temporary git worktree
    that is removed afterwards, followed by ``("this tree", ROOT)``. The trees share this
    checkout's virtual environment: a tree is run with it as its working directory, so that
    its own packages are imported first."""
    with tempfile.TemporaryDirectory(prefix=prefix) as tmp:
        trees = [(rev, Path(tmp) / f"rev{i}") for i, rev in enumerate(revs)]
        try:
            for rev, tree in trees:
                subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach",
                                str(tree), rev], check=True, capture_output=True)
            yield [*trees, ("this tree", ROOT)]
        finally:
            for _, tree in trees:
                subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force",
                                str(tree)], check=False, capture_output=True)
