"""How long a fresh answer takes: an older revision and this tree, side by side in one run.

Run: ``.venv/bin/python benchmarks/bench_speed.py [--rev REV ...] [--cases N] [--method M]``
(``--method``: the plans' ``options.method`` in every tree, default ``auto``). Each older
revision (default: the commit before the speed work; ``--rev`` may be given several times) is
checked out into a temporary git worktree; each tree gets its own worker process (so none
inherits another's compiled functions), built one after the other, and then every case is
measured in every tree in turn, the order rotating from case to case: on this machine trees
measured one after the other, minutes apart, differed by up to 1.7x on identical code, which
interleaving spreads over all of them. The cases are the default robot and N cases of the
robustness suite (benchmarks/bench_plan.py, misalignment below each arm's static capacity).
Per case:

* fresh plan: a new Planner (no warm-start memory), the solver already built and the
  verifier's integrators compiled (as the service does before it is ready);
* warm plan: the same Planner again with the joint stiffness changed by 5 % (a neighbour);
* verification: the plan's profile through the verifier alone (continuous ψ, whole motion);
* baselines: best constant speed and the paper's synthesis made safe, together;
* the chamfer stage T of the fresh plan and its status (quality: T within 0.5 % or better).

Each worker runs with the environment its tree's service gives its solver workers (the coarse
clock() of app.fastclock, where the tree has it).

Times are wall-clock seconds on this machine, compare the columns, not absolutes. The ratio
column is the first revision's p50 over this tree's.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from trees import BEFORE, ROOT, worktrees


def _worker(cases: int, method: str) -> None:
    """Measure in this process's tree: the build first, then one case per index read from
    stdin; one JSON object per line on stdout."""
    # the default method is asked for by not naming one: trees from before options.method
    # (issue 29's start, b8ea255) take no such argument
    chosen = {} if method == "auto" else {"method": method}
    sys.path.insert(0, str(Path.cwd()))
    sys.path.insert(0, str(Path.cwd() / "benchmarks"))
    library = os.environ.pop(_PRELOADED, None)
    if library:  # loaded into this process; not into the JIT's compilers it starts
        from app import fastclock  # this tree's: _worker_env set it only where there is one

        fastclock.drop(library)
    import numpy as np
    from bench_plan import random_case

    import solver.verify as verify_module
    from solver.baselines import baselines, constant_speed_profile
    from solver.errors import InfeasibleProblem
    from solver.nlp import Shape, get_nlp
    from solver.params import Chamfer, Limits, ibm7545
    from solver.plan import Planner
    from solver.verify import verify

    t0 = time.perf_counter()
    get_nlp(Shape(8, 40))  # collocation's (every tree's; auto's for stiff contacts)
    try:  # a tree with more than one method: also the default request's own shape
        from solver.plan import plan_shape
    except ImportError:
        pass
    else:
        get_nlp(plan_shape(ibm7545(), Chamfer(), Limits()))
    build = time.perf_counter() - t0
    # the verifier's integrators compiled, as the service does at start-up (not timed; a
    # revision with verify.prepare has more than the default request's)
    getattr(verify_module, "prepare", lambda: None)()
    verify(ibm7545(), Chamfer(), Limits(), constant_speed_profile(1e-3, Chamfer(), Limits()))
    print(json.dumps({"build": build}), flush=True)
    rng = np.random.default_rng(4)
    todo = [("default", ibm7545(), Chamfer(), Limits())]
    for i in range(cases):
        todo.append((f"case {i}", *random_case(rng, feasible=True)))
    for line in sys.stdin:
        name, robot, part, limits = todo[int(line)]
        row: dict[str, object] = {"case": name}
        planner = Planner()
        t0 = time.perf_counter()
        try:
            plan = planner.plan(robot, part, limits, **chosen)
        except InfeasibleProblem as exc:
            row["status"] = f"diagnosed: {exc.code}"
            print(json.dumps(row), flush=True)
            continue
        row.update(fresh=time.perf_counter() - t0, status=plan.status, T=plan.duration,
                   iterations=plan.solver.iterations, peak=plan.verification.peak)
        t0 = time.perf_counter()
        verify(robot, part, limits, plan.profile)
        row["verify"] = time.perf_counter() - t0
        neighbour = robot.replace(joint_stiffness=tuple(
            1.05 * k for k in robot.joint_stiffness))
        t0 = time.perf_counter()
        warm = planner.plan(neighbour, part, limits, **chosen)
        row.update(warm=time.perf_counter() - t0, warm_status=warm.status)
        t0 = time.perf_counter()
        base = baselines(robot, part, limits, plan_duration=plan.duration)
        row["baselines"] = time.perf_counter() - t0
        row["constant_speed_T"] = base.constant_speed.duration
        print(json.dumps(row), flush=True)


_PRELOADED = "BENCH_SPEED_PRELOADED"  # the library _worker_env added to LD_PRELOAD


def _worker_env(tree: Path, folder: str) -> dict[str, str]:
    """The environment ``tree``'s service starts its solver workers with: app.fastclock's
    clock() preloaded where the tree has it (compiled by the tree's own module into
    ``folder``), the inherited one otherwise."""
    env = dict(os.environ)
    if not (tree / "app" / "fastclock.py").exists():
        return env
    code = ("import sys; from app import fastclock; lib = fastclock.compiled(); "
            "path = lib and fastclock.install(lib, sys.argv[1]); "
            "print(path, fastclock.preload(path), sep='\\n') if path else None")
    out = subprocess.run([sys.executable, "-c", code, folder], cwd=tree, text=True,
                         capture_output=True, check=True).stdout.splitlines()
    if out:  # the library, and LD_PRELOAD with it added
        env[_PRELOADED], env["LD_PRELOAD"] = out
    return env


def _start(tree: Path, cases: int, folder: str, method: str
           ) -> tuple[subprocess.Popen[str], float]:
    """A worker in ``tree``, once it has built its solver, and its build time (s)."""
    proc = subprocess.Popen([sys.executable, str(ROOT / "benchmarks" / "bench_speed.py"),
                             "--worker", "--cases", str(cases), "--method", method],
                            cwd=tree, text=True,
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                            env=_worker_env(tree, folder))
    return proc, float(_reply(proc)["build"])  # type: ignore[arg-type]


def _reply(proc: subprocess.Popen[str]) -> dict[str, object]:
    assert proc.stdout is not None
    for line in proc.stdout:
        if line.startswith("{"):
            return dict(json.loads(line))
    raise RuntimeError(f"a worker ended (exit {proc.wait()}) without its answer")


def _measure(trees: list[tuple[str, Path]], cases: int, method: str
             ) -> dict[str, tuple[float, list[dict[str, object]]]]:
    """Every case in every tree, interleaved: case k starts with tree k mod (number of trees)."""
    workers: dict[str, tuple[subprocess.Popen[str], float]] = {}
    rows: dict[str, list[dict[str, object]]] = {label: [] for label, _ in trees}
    scratch = tempfile.TemporaryDirectory(prefix="bench_speed_")
    try:
        for i, (label, tree) in enumerate(trees):  # one after the other: builds do not overlap
            folder = os.path.join(scratch.name, str(i))
            os.mkdir(folder)
            workers[label] = _start(tree, cases, folder, method)
        labels = [label for label, _ in trees]
        for k in range(cases + 1):
            for label in labels[k % len(labels):] + labels[:k % len(labels)]:
                proc = workers[label][0]
                assert proc.stdin is not None
                proc.stdin.write(f"{k}\n")
                proc.stdin.flush()
                t0 = time.perf_counter()
                rows[label].append(_reply(proc))
                print(f"{label}: case {k} in {time.perf_counter() - t0:.0f} s", flush=True)
    finally:
        for proc, _ in workers.values():
            if proc.stdin is not None:
                proc.stdin.close()
            proc.wait()
        scratch.cleanup()
    return {label: (workers[label][1], rows[label]) for label, _ in trees}


def _rank(values: list[float], q: float) -> float:
    """The nearest-rank q-th percentile (NaN for no values)."""
    if not values:
        return math.nan
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, max(0, math.ceil(q / 100 * len(ordered)) - 1))]


def _p(values: list[float], q: float) -> str:
    return "n/a" if not values else f"{_rank(values, q):.2f}"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rev", action="append", help="an older revision to compare with "
                    f"(repeatable; default {BEFORE})")
    ap.add_argument("--cases", type=int, default=5, help="robustness cases besides the default")
    ap.add_argument("--method", default="auto", help="options.method of every plan")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        _worker(args.cases, args.method)
        return
    with worktrees(args.rev or [BEFORE], "bench_speed_") as trees:
        results = _measure(trees, args.cases, args.method)
    labels = list(results)
    first, last = labels[0], labels[-1]
    print(f"\n{len(results[first][1])} problems: the default and {args.cases} robustness "
          "cases. p50 / p95 in seconds.\n")
    print(f"| figure | {' | '.join(labels)} | ratio (p50) |\n|{'---|' * (len(labels) + 2)}")
    builds = " | ".join(f"{results[label][0]:.2f}" for label in labels)
    print(f"| solver build at start-up | {builds} | "
          f"{results[first][0] / results[last][0]:.2f}x |")
    for key, name in (("fresh", "fresh plan (NLP + planning loop + its verifications)"),
                      ("warm", "warm plan (a neighbour in memory)"),
                      ("verify", "verification alone"), ("baselines", "both baselines"),
                      ("iterations", "IPOPT iterations per fresh plan")):
        cells = []
        medians = []
        for label in labels:
            vals = [float(r[key]) for r in results[label][1] if key in r]  # type: ignore[arg-type]
            cells.append(f"{_p(vals, 50)} / {_p(vals, 95)}")
            medians.append(_rank(vals, 50))  # the p50 printed
        print(f"| {name} | {' | '.join(cells)} | {medians[0] / medians[-1]:.2f}x |")
    print(f"\n| case | status ({first} / {last}) | T [ms] | T [ms] | ΔT | "
          "best constant speed T [ms] |\n|---|---|---|---|---|---|")
    for old, new in zip(results[first][1], results[last][1], strict=True):
        if "T" not in old or "T" not in new:
            print(f"| {old['case']} | {old['status']} / {new['status']} | | | | |")
            continue
        t_old, t_new = float(old["T"]), float(new["T"])  # type: ignore[arg-type]
        print(f"| {old['case']} | {old['status']} / {new['status']} | {t_old * 1e3:.3f} | "
              f"{t_new * 1e3:.3f} | {(t_new / t_old - 1) * 100:+.2f} % | "
              f"{float(new['constant_speed_T']) * 1e3:.2f} |")  # type: ignore[arg-type]


if __name__ == "__main__":
    main()
