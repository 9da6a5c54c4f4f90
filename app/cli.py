"""Console script ``scara-insert``.

Sub-commands:

* ``plan`` (the default): the fastest verified insertion for the default robot, or for the
  request in ``--request FILE.json`` (the body of ``POST /v1/plans``); prints a short table,
  or the JSON response with ``--json``; ``--csv FILE`` writes the trajectory table.
* ``reproduce [--out DIR]``: the paper's Sect. IV-V for the default robot: PNG figures that
  correspond to Figs. 5-10 and a facts table.
* ``serve [--host H] [--port P]``: the HTTP service (uvicorn; settings from SCARA_INSERT_*).
* ``batch FILE.json [--scheduler ADDR] [--out FILE.csv]``: the body of ``POST /v1/batches``
  planned without the service, hole by hole in this process or as tasks on a Dask cluster,
  with a progress bar; writes the summary table (CSV).
* ``map FILE.json [--out PNG] [--scheduler ADDR] [--csv F | --from-csv F]``: a grid batch
  drawn as heat maps of chamfer T, speed-up and force margin (app.maps).
* ``fast-clock``: the path of app.fastclock's library (for ``LD_PRELOAD`` of Dask workers).

The commands that solve in this process run themselves again, once, with app.fastclock's coarse
``clock()`` preloaded, as the service's workers run (``SCARA_INSERT_FAST_CLOCK=false``, no C
compiler, no writable cache folder, or one LD_PRELOAD cannot name: they run as they are).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import sys
import uuid
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pydantic

from app.convert import baseline_settings, hole_out, to_domain, to_response, trajectory_csv
from schemas.plan import PlanRequest
from solver.baselines import Baselines, baselines, constant_speed_beside
from solver.errors import SolverError
from solver.params import ibm7545, paper_chamfer
from solver.plan import Plan, floor, plan

if TYPE_CHECKING:
    from schemas.batch import BatchRequest, BatchRow


def _speedup(duration: float, other: float | None) -> str:
    if other is None or not math.isfinite(other):
        return "n/a"
    return f"{other / duration:.2f}x"


def plan_table(p: Plan, base: Baselines | None) -> str:
    """Human-readable summary of a plan and its baselines."""
    ms = 1e3
    v = p.verification
    n = p.t.size
    where = (f"up to the bore's entry at {v.bore_entry * ms:.2f} ms"
             if math.isfinite(v.bore_entry) else "(never in the bore)")
    lines = [
        f"status            {p.status}: {p.message}",
        f"contact law       {v.geometry}",
        f"chamfer stage     {p.duration * ms:.3f} ms to Δz_end (lower bound "
        f"{p.lower_bound.time * ms:.3f} ms)",
        f"total             {p.total_duration * ms:.3f} ms to rest at the seated depth; "
        f"{n} samples at {p.sample_period * ms:g} ms",
        f"verified peak     {v.peak:.2f} N at ψ = {math.degrees(v.worst_psi):.1f}° {where} "
        f"({v.psi_count} directions, maxima refined; bound {v.force_bound:.2f} N, pass <= "
        f"{v.limit:.2f} N): {'PASS' if v.passed else 'FAIL'}",
        f"in the bore       wall force proven <= {v.bore_bound:.2f} N for all time" + (
            f" (largest at ψ = {math.degrees(v.bore_worst_psi):.1f}°)"
            if math.isfinite(v.bore_bound) else ""),
    ]
    if base is not None:
        cs = base.constant_speed
        peak = f"{cs.verification.peak:.2f} N" if cs.verification else "none safe"
        lines.append(f"constant speed    {cs.velocity * ms:.3f} mm/s, {cs.duration * ms:.2f} ms, "
                     f"peak {peak}; speed-up {_speedup(p.duration, cs.duration)}")
        pub, safe = base.step_synthesis.published, base.step_synthesis.safe
        if pub.verification is None:
            lines.append(f"paper synthesis   none: {pub.reason}")
        else:
            ratio = pub.verification.peak / v.force_bound
            lines.append(f"paper synthesis   as published {pub.duration * ms:.2f} ms, peak "
                         f"{pub.verification.peak:.2f} N ({ratio:.2f}x the bound"
                         f"{': unsafe' if not pub.verification.passed else ''})")
        if safe is not None and safe.verification is not None:
            lines.append(f"                  made safe (step {safe.step_force:.1f} N) "
                         f"{safe.duration * ms:.2f} ms, peak {safe.verification.peak:.2f} N; "
                         f"speed-up {_speedup(p.duration, safe.duration)}")
    s = p.solver
    lines.append(f"solver            {s.name}: {s.status}, {s.iterations} iterations in "
                 f"{s.attempts} solve(s), solve {s.solve_time:.2f} s, build {s.build_time:.1f} s")
    return "\n".join(lines)


def _plan(args: argparse.Namespace) -> int:
    raw = "{}" if args.request is None else Path(args.request).read_text(encoding="utf-8")
    try:
        req = PlanRequest.model_validate_json(raw)
    except pydantic.ValidationError as exc:
        for err in exc.errors():
            loc = ".".join(str(x) for x in err["loc"])
            print(f"error [invalid_request] {loc}: {err['msg']}", file=sys.stderr)
        return 2
    robot, chamfer, limits = to_domain(req)
    o = req.options
    extra = baseline_settings(o)
    # the best constant speed, searched beside the plan (app.jobs.plan_job)
    beside = constant_speed_beside(robot, chamfer, limits, **extra) \
        if o.baselines and not args.no_baselines else None
    with beside or contextlib.nullcontext():  # a plan that raises abandons the search
        p = plan(robot, chamfer, limits, psi_count=o.psi_count, intervals=o.intervals,
                 sample_period=o.sample_period, verify_psi_count=o.verify_psi_count,
                 force_tolerance=o.force_tolerance)
    base = None
    if beside is not None:
        beside.widen()  # every lane, now that the plan is done
        base = baselines(robot, chamfer, limits, plan_duration=p.duration,
                         constant_speed=beside.result(), **extra)
        p = floor(p, base.constant_speed, robot, chamfer, limits, sample_period=o.sample_period,
                  verify_psi_count=o.verify_psi_count, force_tolerance=o.force_tolerance)
    if args.csv:
        Path(args.csv).write_text(
            trajectory_csv(p.t, p.z, p.z_velocity, p.z_acceleration), encoding="utf-8")
    if args.json:
        print(json.dumps(to_response(p, base, str(uuid.uuid4()), domain=(robot, chamfer, limits),
                                     tolerance=o.force_tolerance, hole=hole_out(req)
                                     ).model_dump(), indent=2))
    else:
        print(plan_table(p, base))
        if args.csv:
            print(f"wrote {args.csv}")
    return 0 if p.status in ("optimal", "constant_speed") else 1  # verified


def _reproduce(args: argparse.Namespace) -> int:
    from app.figures import reproduce  # matplotlib only for this sub-command

    paths, table = reproduce(ibm7545(), paper_chamfer(), Path(args.out))
    print(table)
    print()
    for p in paths:
        print(f"wrote {p}")
    return 0


def _batch_request(path: str) -> BatchRequest | None:
    """The batch request in ``path``, or None after printing why it is invalid."""
    from schemas.batch import BatchRequest

    try:
        return BatchRequest.model_validate_json(Path(path).read_text(encoding="utf-8"))
    except pydantic.ValidationError as exc:
        for err in exc.errors():
            loc = ".".join(str(x) for x in err["loc"])
            print(f"error [invalid_request] {loc}: {err['msg']}", file=sys.stderr)
        return None


def _run_batch(req: BatchRequest, scheduler: str | None, timeout: float) -> list[BatchRow]:
    """Every hole of ``req`` planned here (one after another) or on the Dask cluster at
    ``scheduler``, with a progress bar on stderr; the summary rows in order."""
    from tqdm import tqdm

    from app import jobs
    from app.batches import SolverPlugin, dask_task, expand, summary_row
    from schemas.batch import BatchRow

    holes = expand(req)
    rows: dict[int, BatchRow] = {}
    bar = tqdm(total=len(holes), unit="hole", file=sys.stderr)

    def record(k: int, result: dict[str, Any]) -> None:
        x, y, _ = holes[k]
        rows[k] = BatchRow(**summary_row(k, x, y, result)[1])
        bar.update()

    if scheduler:
        from distributed import Client, as_completed

        with Client(scheduler) as client:
            client.register_plugin(SolverPlugin())
            futures = {client.submit(dask_task, payload, timeout, pure=False): k
                       for k, (_, _, payload) in enumerate(holes)}
            for future in as_completed(futures):
                record(futures[future], future.result())
    else:
        for k, (_, _, payload) in enumerate(holes):
            result = jobs.run("batch_plan", payload, timeout)
            if "pid" in result:
                result["worker"] = f"local:{result['host']}:{result['pid']}"
            record(k, result)
    bar.close()
    return [rows[k] for k in sorted(rows)]


def _batch(args: argparse.Namespace) -> int:
    from app.convert import batch_csv

    req = _batch_request(args.file)
    if req is None:
        return 2
    rows = _run_batch(req, args.scheduler, args.timeout)
    table = batch_csv(rows)
    if args.out:
        Path(args.out).write_text(table, encoding="utf-8")
        print(f"wrote {args.out}: {len(rows)} holes, "
              f"{sum(r.state == 'error' for r in rows)} with an error")
    else:
        print(table, end="")
    return 0 if all(r.state == "done" for r in rows) else 1


def _map(args: argparse.Namespace) -> int:
    from app.convert import batch_csv, batch_rows, requested_robot
    from app.maps import workspace_map
    from solver.kinematics import reachable_annulus

    req = _batch_request(args.file)
    if req is None:
        return 2
    if req.grid is None:
        print("error [invalid_request] grid: a map needs a grid batch", file=sys.stderr)
        return 2
    if args.from_csv:
        rows = batch_rows(Path(args.from_csv).read_text(encoding="utf-8"))
    else:
        rows = _run_batch(req, args.scheduler, args.timeout)
        if args.csv:
            Path(args.csv).write_text(batch_csv(rows), encoding="utf-8")
    robot = requested_robot(PlanRequest(robot=req.robot))  # its links: the annulus
    annulus = reachable_annulus(robot.link_lengths)
    path = workspace_map(rows, req.grid, annulus, Path(args.out),
                         f"{req.robot.preset}: {req.grid.x[2]} x {req.grid.y[2]} holes, "
                         f"{sum(r.state == 'done' for r in rows)} planned")
    print(f"wrote {path}")
    return 0


def _fast_clock(args: argparse.Namespace) -> int:
    from app import fastclock

    library = fastclock.cached()
    if library is None:
        print("error: no coarse clock() here (no C compiler, no writable cache folder, or one "
              "whose path LD_PRELOAD cannot name: a space or a colon)", file=sys.stderr)
        return 1
    print(library)
    return 0


def _serve(args: argparse.Namespace) -> int:
    import logging

    import uvicorn

    from app.main import configure_logging
    from app.settings import get_settings, open_address

    os.environ.setdefault("SCARA_INSERT_ANNOUNCE", "1")
    if args.host:
        os.environ["SCARA_INSERT_HOST"] = args.host
    if args.port:
        os.environ["SCARA_INSERT_PORT"] = str(args.port)
    get_settings.cache_clear()
    cfg = get_settings()
    configure_logging(cfg.log_level)  # JSON lines from the start, uvicorn's own included
    log = logging.getLogger("scara_insert")
    log.info(f"building solvers ({cfg.workers} worker(s)); /readyz turns 200 when the default "
             "plan is cached")
    url = open_address(cfg.host, cfg.port)
    wildcard = cfg.host in ("", "0.0.0.0", "::")
    log.info(f"planner page: {url} (API docs: {url}docs)"
             + (f"; bound to all interfaces ({cfg.host}): from another machine use this one's "
                f"name or address, or the port a container publishes" if wildcard else ""))
    # log_config=None: keep the JSON handlers instead of uvicorn's plain-text ones. After
    # SIGTERM/SIGINT, requests still running after the grace period are cancelled (their
    # workers killed), then the pool stops.
    uvicorn.run("app.main:app_factory", factory=True, host=cfg.host, port=cfg.port,
                log_level=cfg.log_level, access_log=False, log_config=None,
                timeout_graceful_shutdown=cfg.shutdown_grace)
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="scara-insert",
        description="Fastest verified peg-in-hole insertion for compliant SCARA robots.",
    )
    sub = parser.add_subparsers(dest="command")
    pl = sub.add_parser("plan", help="plan the fastest verified insertion (default)")
    pl.add_argument("--request", metavar="FILE.json", help="request body (POST /v1/plans)")
    pl.add_argument("--json", action="store_true", help="print the JSON response")
    pl.add_argument("--csv", metavar="FILE", help="write the trajectory table as CSV")
    pl.add_argument("--no-baselines", action="store_true", help="skip the baselines")
    pl.set_defaults(func=_plan)
    rep = sub.add_parser("reproduce", help="reproduce the paper's Figs. 5-10 and facts")
    rep.add_argument("--out", default="out/reproduce", help="output folder (default: %(default)s)")
    rep.set_defaults(func=_reproduce)
    srv = sub.add_parser("serve", help="run the HTTP service (settings: SCARA_INSERT_* env)")
    srv.add_argument("--host", help="bind address (default: SCARA_INSERT_HOST or 127.0.0.1)")
    srv.add_argument("--port", type=int, help="port (default: SCARA_INSERT_PORT or 8000)")
    srv.set_defaults(func=_serve)
    bat = sub.add_parser("batch", help="plan a batch of holes (POST /v1/batches body) "
                         "without the service")
    bat.add_argument("file", metavar="FILE.json", help="the batch request")
    bat.add_argument("--scheduler", metavar="ADDR", help="tcp://host:port of a Dask scheduler "
                     "(default: plan here, one hole after another)")
    bat.add_argument("--out", metavar="FILE.csv", help="write the summary table here "
                     "(default: print it)")
    bat.add_argument("--timeout", type=float, default=300.0, help="time limit per hole, s "
                     "(default: %(default)s)")
    bat.set_defaults(func=_batch)
    mp = sub.add_parser("map", help="plan a grid batch and draw the workspace map (PNG)")
    mp.add_argument("file", metavar="FILE.json", help="a batch request with a grid")
    mp.add_argument("--out", default="workspace-map.png", help="the PNG (default: %(default)s)")
    mp.add_argument("--scheduler", metavar="ADDR", help="as for batch")
    mp.add_argument("--csv", metavar="FILE.csv", help="also write the summary table")
    mp.add_argument("--from-csv", metavar="FILE.csv", help="draw this summary table (of the "
                    "same request, from batch or GET /v1/batches/{id}) instead of planning")
    mp.add_argument("--timeout", type=float, default=300.0, help="time limit per hole, s")
    mp.set_defaults(func=_map)
    fc = sub.add_parser("fast-clock", help="print the path of the coarse clock() library (for "
                        "LD_PRELOAD of Dask workers), built once in the JIT's cache folder")
    fc.set_defaults(func=_fast_clock)
    return parser


_CLOCK_MARK = "SCARA_INSERT_CLI_CLOCK"  # the library this command re-ran itself with
_CLOCK_SETTING = "SCARA_INSERT_FAST_CLOCK"  # app.settings.Settings.fast_clock's variable


def _fast_clock_wanted() -> bool:
    """The service's ``fast_clock`` setting, read alone (another setting the service would
    refuse is no concern of a command that plans here); a value it would refuse: no."""
    value = next((v for k, v in os.environ.items() if k.upper() == _CLOCK_SETTING), "true")
    try:
        return bool(pydantic.TypeAdapter(bool).validate_python(value))
    except pydantic.ValidationError:
        return False


def _with_fast_clock() -> None:
    """Run this command again in this process with app.fastclock's library preloaded (exec,
    with the interpreter's own command line: the same pid, streams, code and exit code),
    unless it has been, or the setting or the machine says no. In the run with it, drop it
    from the environment: the processes it starts (the JIT's compilers, a pool's workers) get
    the system's clock(), as the service's workers' do."""
    from app import fastclock

    done = os.environ.pop(_CLOCK_MARK, None)
    if done is not None:
        fastclock.drop(done)
        return
    library = fastclock.cached() if _fast_clock_wanted() and sys.executable else None
    if library is None:
        return
    env = {**os.environ, "LD_PRELOAD": fastclock.preload(library), _CLOCK_MARK: library}
    for stream in (sys.stdout, sys.stderr):
        if stream is not None:
            stream.flush()
    try:
        os.execve(sys.executable, [sys.executable, *sys.orig_argv[1:]], env)
    except OSError:
        return  # this run goes on with the system's clock()


def _plans_here(args: argparse.Namespace) -> bool:
    """Whether the command solves in this process (not on a Dask cluster, not from a CSV;
    ``serve``'s workers preload the library themselves)."""
    if args.command in ("serve", "fast-clock"):
        return False
    return not (getattr(args, "scheduler", None) or getattr(args, "from_csv", None))


def main(argv: Sequence[str] | None = None) -> int:
    """The console script. Called without ``argv`` (the command line: the script itself), a
    command that plans here may exec this process again with the fast clock (above)."""
    parser = build_parser()
    command_line = argv is None  # the console script's own process, not a caller's
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or (argv[0].startswith("-") and argv[0] not in ("-h", "--help")):
        argv = ["plan", *argv]  # plan is the default sub-command
    args = parser.parse_args(argv)
    if command_line and _plans_here(args):
        _with_fast_clock()
    try:
        return int(args.func(args))
    except SolverError as exc:
        where = f" ({exc.field})" if exc.field else ""
        print(f"error [{exc.code}]{where}: {exc.message}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
