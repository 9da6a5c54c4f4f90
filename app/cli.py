"""Console script ``scara-insert``.

Sub-commands:

* ``reproduce [--out DIR]``: the paper's Sect. IV-V for the default robot: PNG figures that
  correspond to Figs. 5-10 and a facts table.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from solver.errors import SolverError
from solver.params import Chamfer, ibm7545


def _reproduce(args: argparse.Namespace) -> int:
    from app.figures import reproduce  # matplotlib only for this sub-command

    paths, table = reproduce(ibm7545(), Chamfer(), Path(args.out))
    print(table)
    print()
    for p in paths:
        print(f"wrote {p}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="scara-insert",
        description="Fastest verified peg-in-hole insertion for compliant SCARA robots.",
    )
    sub = parser.add_subparsers(dest="command")
    rep = sub.add_parser("reproduce", help="reproduce the paper's Figs. 5-10 and facts")
    rep.add_argument("--out", default="out/reproduce", help="output folder (default: %(default)s)")
    rep.set_defaults(func=_reproduce)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not hasattr(args, "func"):
        args = parser.parse_args(["reproduce", *(argv or [])])
    try:
        return int(args.func(args))
    except SolverError as exc:
        print(f"error [{exc.code}]: {exc.message}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
