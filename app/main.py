"""The HTTP service: FastAPI routes over the solver worker pool.

Thin by design: read and check the request at the edge (body size, body-read time, JSON syntax,
duplicate keys, schema, cheap physical checks), hand a JSON-able job to a worker, map failures to
documented HTTP responses in one place, cache identical requests (bounded by bytes), share one
solve between identical requests in flight, cancel a job nobody waits for, count everything.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import hashlib
import json
import logging
import math
import re
import secrets
import time
import uuid
from collections import OrderedDict
from collections.abc import AsyncIterator, Callable, Coroutine
from importlib import resources
from pathlib import Path
from typing import Annotated, Any

from fastapi import APIRouter, Body, Depends, FastAPI, Request
from fastapi import Path as FastApiPath
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html
from fastapi.responses import HTMLResponse, JSONResponse, PlainTextResponse, Response
from fastapi.security import HTTPBearer
from fastapi.staticfiles import StaticFiles
from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest
from pydantic import BaseModel, Field
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from app import precheck
from app.batches import BatchRunner, DaskExecutor, Executor, PoolExecutor, QueueFull
from app.convert import batch_csv, error_location, json_safe, trajectory_csv
from app.page import install as install_page
from app.pool import (
    InlinePool,
    JobTimeout,
    Pool,
    PoolBusy,
    PoolNotReady,
    ProcessPool,
    WorkerCrashed,
)
from app.settings import Settings, get_settings, open_address
from app.store import BatchStore
from schemas.batch import MAX_BATCH_HOLES, BatchOut, BatchRequest, BatchRow
from schemas.plan import PlanRequest, PlanResponse
from schemas.tools import ResponseRequest, ResponsesOut, VerificationRequest, VerificationResult
from solver.errors import SolverError
from solver.params import PRESETS

log = logging.getLogger("scara_insert")

# solver error codes -> HTTP status (everything a request can cause is a 422)
_STATUS = {
    "invalid_parameter": 422, "singular_configuration": 422, "infeasible_problem": 422,
    "self_locking_chamfer": 422, "misalignment_too_large": 422, "not_converged": 422,
    "insertion_too_slow": 422, "too_expensive": 422, "unreachable_hole": 422,
    # a job that stopped itself (solver.budget); the pools raise JobTimeout for "timeout", and
    # nobody awaits a "cancelled" answer, but neither is ever a 500
    "timeout": 504, "cancelled": 503,
    "unknown_job": 500, "internal_error": 500,
}

MAX_REQUEST_ID = 128  # characters of an X-Request-ID echoed; a longer or odd one is replaced
_REQUEST_ID = re.compile(rf"[A-Za-z0-9._:/+=@-]{{1,{MAX_REQUEST_ID}}}")
_BODY_METHODS = {"POST", "PUT", "PATCH"}
MAX_DRAIN_BYTES = 16_000_000  # of a too-large body read (and dropped) before its 413
CLIENT_CLOSED = 499  # logged (never sent) when the client left before its answer
PRIME_RETRY = 1.0  # s between attempts to plan the default request at start-up
HELD_TO_ESTIMATE = frozenset({"plan", "responses", "verifications"})
# The estimates are seconds on the reference machine (app.precheck); this one's wall time is
# theirs times its speed factor, measured by the default plan at start-up against its own
# estimate, never below 1 (estimates only grow) nor above this (a start-up that shared the
# machine with something heavy must not make every limit lax)
MACHINE_SPEED_MAX = 4.0
BATCH_DASK_CONCURRENCY = 16  # batch holes in flight on a Dask cluster (default)
BatchId = Annotated[str, FastApiPath(pattern="^[0-9a-f]{32}$", description="The batch's id.")]
HoleIndex = Annotated[int, FastApiPath(ge=0, lt=MAX_BATCH_HOLES, description="The hole's "
                                       "index k in the batch.")]
DOCS_STATIC = "/docs-static"  # Swagger UI and ReDoc assets, served by this app
_DATA = Path(__file__).parent / "data"
ACCESS_LOGGER = "uvicorn.access"  # silenced: the app logs every request itself
LOGGERS = ("scara_insert", "uvicorn", "uvicorn.error", ACCESS_LOGGER)


class ErrorOut(BaseModel):
    """Every error response."""

    error: str = Field(description="Machine-readable code, e.g. self_locking_chamfer.")
    message: str = Field(description="A sentence saying what is wrong.")
    loc: list[str | int] = Field(default_factory=list, description="Path of the offending "
                                 "field in the request, if one is to blame.")
    detail: list[dict[str, Any]] | None = Field(None, description="All validation errors.")
    request_id: str | None = Field(None, description="The request's id (X-Request-ID).")


class ServiceError(Exception):
    def __init__(self, status: int, error: str, message: str, loc: list[str | int] | None = None,
                 headers: dict[str, str] | None = None) -> None:
        super().__init__(message)
        self.status, self.error, self.message = status, error, message
        self.loc = loc or []
        self.headers = headers


def _example(error: str, message: str, loc: list[str | int] | None = None,
             summary: str | None = None) -> dict[str, Any]:
    body = ErrorOut(error=error, message=message, loc=loc or [],
                    request_id="3f2b6c1e-8a54-4f0e-9d1c-2b7a6e5f4c3d")
    return {"summary": summary or error, "value": body.model_dump(mode="json")}


def _error_doc(description: str, *examples: dict[str, Any]) -> dict[str, Any]:
    return {"model": ErrorOut, "description": description, "content": {"application/json": {
        "examples": {e["value"]["error"]: e for e in examples}}}}


# One real example per error code (messages as the service writes them).
_ERRORS: dict[int | str, dict[str, Any]] = {
    400: _error_doc("Malformed JSON, or a key given twice in one object.",
                    _example("malformed_json", "the body is not valid JSON: Expecting value: "
                             "line 1 column 12 (char 11)"),
                    _example("duplicate_key", "the key 'friction' appears twice in one object",
                             ["part", "friction"])),
    401: _error_doc("Missing or malformed Authorization header, or wrong bearer token.",
                    _example("unauthorized", "a valid bearer token is required")),
    408: _error_doc("The request body did not arrive within the body-read timeout.",
                    _example("body_timeout", "the request body did not arrive within 10 s")),
    413: _error_doc("Request body too large (declared or streamed, chunked included).",
                    _example("body_too_large", "request body exceeds 1000000 bytes")),
    422: _error_doc(
        "Invalid request (field path and reason), or a physically impossible one.",
        _example("invalid_request", "part.chamfer_angle: Input should be less than "
                 "1.5707963267948966", ["part", "chamfer_angle"]),
        _example("invalid_parameter", "insertion_depth must be deeper than the chamfer's end "
                 "(e − c)·tan α = 4e-05 m", ["part", "insertion_depth"]),
        _example("self_locking_chamfer", "self-locking chamfer: tan α = 0.3093 <= μ = 0.5",
                 ["part", "friction"]),
        _example("misalignment_too_large", "misalignment too large: at ψ = 90.0° the arm "
                 "deflects only 0.1210 mm under the force bound (35.36 N), 0.1690 mm short of "
                 "the misalignment less the clearance, 0.29 mm", ["part", "misalignment"]),
        _example("singular_configuration", "singular configuration: |sin(joint_angles[1])| = "
                 "0.00e+00 < 0.001", ["robot", "joint_angles", 1])),
    500: _error_doc("A bug: reported, never a traceback.",
                    _example("internal_error", "ZeroDivisionError: float division by zero")),
    503: _error_doc("Solvers still being built, all workers busy with the queue full, a "
                    "worker crashed, or the server shut down before the answer was ready: "
                    "retry after Retry-After seconds.",
                    _example("busy", "all workers are busy and the queue is full"),
                    _example("not_ready", "the solvers are still being built"),
                    _example("worker_crashed", "the solver worker died while solving this "
                             "request"),
                    _example("shutting_down", "the server shut down before this answer was "
                             "ready")),
    504: _error_doc("The solve exceeded the time limit and was stopped (its worker stays, "
                    "or is replaced if it did not stop).",
                    _example("timeout", "the solve exceeded the time limit of 300 s")),
}


class _Metrics:
    def __init__(self, pool_depth: Callable[[], int], ready: Callable[[], bool],
                 cache: _ResponseCache, speed: Callable[[], float],
                 pace: Callable[[], float]) -> None:
        self.registry = CollectorRegistry()
        r = self.registry
        self.requests = Counter("scara_requests_total", "HTTP requests", ["route", "status"],
                                registry=r)
        self.latency = Histogram("scara_request_seconds", "HTTP request latency", ["route"],
                                 buckets=(.005, .01, .025, .05, .1, .25, .5, 1, 2.5, 5, 10, 30,
                                          60, 120), registry=r)
        self.solve = Histogram("scara_solve_seconds", "NLP solve time of plans",
                               buckets=(.05, .1, .25, .5, 1, 2, 5, 10, 30), registry=r)
        self.cache_hits = Counter("scara_cache_hits_total", "Responses served from the cache",
                                  registry=r)
        self.cache_misses = Counter("scara_cache_misses_total", "Cacheable requests solved",
                                    registry=r)
        self.cancelled = Counter("scara_cancelled_total", "Jobs cancelled because no client "
                                 "waited for them any more", registry=r)
        self.cost_ratio = Histogram(
            "scara_job_cost_ratio", "A job's wall time in its worker over the time it "
            "was expected to take (what the wait counted)",
            ["kind"], buckets=(.25, .5, .75, 1, 1.5, 2, 3, 5, 10), registry=r)
        depth = Gauge("scara_queue_depth", "Requests waiting or being solved", registry=r)
        depth.set_function(lambda: float(pool_depth()))
        up = Gauge("scara_ready", "1 when the default plan is cached", registry=r)
        up.set_function(lambda: float(ready()))
        held = Gauge("scara_cache_bytes", "Bytes of cached response bodies", registry=r)
        held.set_function(lambda: float(cache.bytes))
        entries = Gauge("scara_cache_entries", "Cached responses", registry=r)
        entries.set_function(lambda: float(len(cache)))
        factor = Gauge("scara_machine_speed_factor", "This machine's wall time over the "
                       "reference machine's, measured by the default plan at start-up (jobs' "
                       "estimates and limits are scaled by it)", registry=r)
        factor.set_function(speed)
        paced = Gauge("scara_wait_pace", "Recent jobs' wall time over their expected time "
                      "(app.pool.Workload.pace, 0.5-2): the wait for a worker counts expected "
                      "times scaled by it", registry=r)
        paced.set_function(pace)


class _ResponseCache:
    """LRU of response bodies (JSON bytes), bounded by entry count, total bytes and bytes per
    entry. Pinned entries (the default plan, while the service says ready) are never evicted:
    a run of large valid answers evicted ``{}``, and the next default request was a fresh
    10 s plan behind a 200 /readyz. They count against the budget; the rest is LRU."""

    def __init__(self, max_entries: int, max_bytes: int, max_entry_bytes: int) -> None:
        self.max_entries, self.max_bytes = max_entries, max_bytes
        self.max_entry_bytes = max_entry_bytes
        self._items: OrderedDict[str, bytes] = OrderedDict()
        self._pinned: set[str] = set()
        self.bytes = 0

    def __len__(self) -> int:
        return len(self._items)

    def get(self, key: str) -> bytes | None:
        body = self._items.get(key)
        if body is not None:
            self._items.move_to_end(key)
        return body

    def put(self, key: str, body: bytes) -> None:
        if key in self._items or len(body) > min(self.max_bytes, self.max_entry_bytes) or \
                self.max_entries == 0:
            return  # an answer larger than an entry may be is computed again when asked
        self._items[key] = body
        self.bytes += len(body)
        self._evict()

    def pin(self, key: str, body: bytes) -> None:
        """Keep ``key`` (with ``body`` if it was not cached or was evicted) for good; nothing
        with the cache turned off (``max_entries`` 0)."""
        if self.max_entries == 0:
            return
        if key not in self._items:
            self._items[key] = body
            self.bytes += len(body)
        self._pinned.add(key)
        self._evict()

    def _evict(self) -> None:
        """Drop least recently used unpinned entries until the bounds hold (or only pinned
        entries are left)."""
        unpinned = (k for k in list(self._items) if k not in self._pinned)  # oldest first
        while len(self._items) > self.max_entries or self.bytes > self.max_bytes:
            key = next(unpinned, None)
            if key is None:
                return
            self.bytes -= len(self._items.pop(key))


class SharedJobs:
    """One job per key, shared by every request that waits for it; the last waiter to leave
    cancels it. A request that joins a job its last waiter has just cancelled (the cancel
    requested, or done, as it joins) gets a new job, not the CancelledError, which uvicorn
    would have answered with a plain-text 500 (2 in ~2,030 in-process trials)."""

    def __init__(self, on_cancel: Callable[[], object] = lambda: None) -> None:
        self._jobs: dict[str, asyncio.Task[bytes]] = {}
        self._waiters: dict[asyncio.Task[bytes], int] = {}
        self._on_cancel = on_cancel

    def __len__(self) -> int:
        return len(self._jobs)

    async def join(self, key: str, start: Callable[[], Coroutine[Any, Any, bytes]]) -> bytes:
        """The answer of the job for ``key``, started with ``start()`` if there is none."""
        while True:
            task = self._jobs.get(key)
            if task is None or task.cancelled() or (
                    self._waiters.get(task, 0) == 0 and task.cancelling()):
                task = asyncio.create_task(start())
                self._jobs[key] = task
                task.add_done_callback(functools.partial(self._forget, key))
            self._waiters[task] = self._waiters.get(task, 0) + 1
            try:
                return await asyncio.shield(task)
            except asyncio.CancelledError:
                me = asyncio.current_task()
                if task.cancelled() and not (me is not None and me.cancelling()):
                    continue  # its last waiter cancelled it as this request joined
                raise
            finally:
                left = self._waiters.get(task, 1) - 1
                if task in self._waiters:
                    self._waiters[task] = left
                if left == 0 and not task.done():
                    task.cancel()
                    self._on_cancel()

    def _forget(self, key: str, task: asyncio.Task[bytes]) -> None:
        if self._jobs.get(key) is task:
            del self._jobs[key]
        self._waiters.pop(task, None)

    def cancel_all(self) -> None:
        for task in list(self._jobs.values()):
            task.cancel()


def _with_request_id(raw: bytes, request_id: str) -> bytes:
    """A cached plan's JSON object (stored without a request id) with this request's id as
    its last member: spliced into the bytes, since parsing and re-encoding the ~200 kB body
    made a cache hit cost ~20 ms instead of ~5."""
    if not (raw.startswith(b"{") and raw.endswith(b"}")):
        raise ValueError("a plan's cached body must be one JSON object")
    member = b'"request_id": ' + json.dumps(request_id).encode()
    return raw[:-1] + (b", " if raw != b"{}" else b"") + member + b"}"


def _error_body(exc: ServiceError, request_id: str | None,
                detail: list[dict[str, Any]] | None = None) -> bytes:
    body = ErrorOut(error=exc.error, message=exc.message, loc=exc.loc, detail=detail,
                    request_id=request_id)
    return json.dumps(body.model_dump(mode="json")).encode()


class _DuplicateKey(ValueError):
    def __init__(self, key: str) -> None:
        super().__init__(key)
        self.key = key


def _no_duplicates(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in pairs:
        if key in out:
            raise _DuplicateKey(key)
        out[key] = value
    return out


def _check_json(body: bytes) -> None:
    """Raise ServiceError 400 unless ``body`` is one JSON document without duplicate keys."""
    try:
        json.loads(body, object_pairs_hook=_no_duplicates)
    except _DuplicateKey as exc:
        raise ServiceError(400, "duplicate_key", f"the key {exc.key!r} appears twice in one "
                           "object", [exc.key]) from None
    except ValueError as exc:  # JSONDecodeError and UnicodeDecodeError
        raise ServiceError(400, "malformed_json", f"the body is not valid JSON: {exc}") from None
    except RecursionError:  # [[[[... thousands deep: no request of ours nests beyond a few
        raise ServiceError(400, "malformed_json", "the body is nested too deeply") from None


class _Edge:
    """Pure ASGI middleware in front of every route.

    * request id: X-Request-ID if it is short and plain (else a new UUID), echoed on every
      response, also the ones this middleware writes itself;
    * the body is read here, before routing: larger than ``limit`` bytes (declared or as it
      streams, chunked included) is 413, not complete within ``timeout`` s is 408, not JSON or
      with a key twice in one object is 400; the route then reads it from memory, and later
      receives (the client's disconnect) go through;
    * one JSON log line and the request metrics per request.
    """

    def __init__(self, app: ASGIApp, settings: Settings, metrics: Callable[[], _Metrics]) -> None:
        self.app, self.cfg, self.metrics = app, settings, metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        given = dict(scope.get("headers", [])).get(b"x-request-id", b"").decode("latin-1")
        request_id = given if _REQUEST_ID.fullmatch(given) else str(uuid.uuid4())
        scope.setdefault("state", {})["request_id"] = request_id
        t0 = time.perf_counter()
        status = CLIENT_CLOSED

        async def send_with_id(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
                headers = [(k, v) for k, v in message.get("headers", [])
                           if k.lower() != b"x-request-id"]
                headers.append((b"x-request-id", request_id.encode()))
                message = {**message, "headers": headers}
            await send(message)

        try:
            replay = await self._read_body(scope, receive) \
                if scope["method"] in _BODY_METHODS else receive
            if replay is not None:
                await self.app(scope, replay, send_with_id)
        except ServiceError as exc:
            body = _error_body(exc, request_id)
            await send_with_id({"type": "http.response.start", "status": exc.status,
                                "headers": [(b"content-type", b"application/json"),
                                            (b"content-length", str(len(body)).encode()),
                                            (b"connection", b"close")]})
            await send_with_id({"type": "http.response.body", "body": body})
        finally:
            elapsed = time.perf_counter() - t0
            route = getattr(scope.get("route"), "path", "unmatched")
            metrics = self.metrics()
            metrics.requests.labels(route, str(status)).inc()
            metrics.latency.labels(route).observe(elapsed)
            log.info("request", extra={"fields": {
                "request_id": request_id, "method": scope["method"], "path": scope["path"],
                "status": status, "duration_ms": round(elapsed * 1e3, 2)}})

    @staticmethod
    async def _drain(receive: Receive, budget: int, deadline: float) -> None:
        """Read and drop the rest of a body that is too large, up to MAX_DRAIN_BYTES in all
        and the body's deadline, so the 413 can be read: closing a connection with unread
        data makes the kernel reset it, and the client lost the answer (8 of 39 chunked 5 MB
        bodies in a soak). A body larger than that is answered and cut off all the same.
        ``budget``: bytes still to be read at most."""
        while budget > 0:
            try:
                message = await asyncio.wait_for(receive(), max(0.0, deadline - time.monotonic()))
            except TimeoutError:
                return
            if message["type"] == "http.disconnect":
                return
            budget -= len(message.get("body", b""))
            if not message.get("more_body", False):
                return

    async def _read_body(self, scope: Scope, receive: Receive) -> Receive | None:
        """The whole body, checked; a receive that replays it (None: the client left)."""
        limit = self.cfg.max_body_bytes
        headers = dict(scope.get("headers", []))
        declared = headers.get(b"content-length")
        # a client that waits for 100 Continue has sent nothing yet: asking for the body (and
        # so making the server send 100 Continue) only to drop it would invite the upload
        waiting = headers.get(b"expect", b"").lower() == b"100-continue"
        chunks: list[bytes] = []
        size = 0
        deadline = time.monotonic() + self.cfg.body_timeout
        if declared is not None and declared.isdigit() and int(declared) > limit:
            # a declared body within the bound is read whole; a larger one not at all
            size = int(declared)
            if not waiting:
                await self._drain(receive, size if size <= MAX_DRAIN_BYTES else 0, deadline)
            raise ServiceError(413, "body_too_large", f"request body exceeds {limit} bytes")
        while True:
            try:
                message = await asyncio.wait_for(receive(), max(0.0, deadline - time.monotonic()))
            except TimeoutError:
                raise ServiceError(408, "body_timeout", "the request body did not arrive "
                                   f"within {self.cfg.body_timeout:g} s") from None
            if message["type"] == "http.disconnect":
                return None
            chunk = message.get("body", b"")
            size += len(chunk)
            if size > limit:
                if message.get("more_body", False):
                    await self._drain(receive, MAX_DRAIN_BYTES - size, deadline)
                raise ServiceError(413, "body_too_large", f"request body exceeds {limit} bytes")
            chunks.append(chunk)
            if not message.get("more_body", False):
                break
        body = b"".join(chunks)
        if body.strip():
            _check_json(body)
        delivered = False

        async def replay() -> Message:
            nonlocal delivered
            if not delivered:
                delivered = True
                return {"type": "http.request", "body": body, "more_body": False}
            return await receive()

        return replay


class _JsonFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        entry = {"time": self.formatTime(record), "level": record.levelname,
                 "logger": record.name, "message": record.getMessage()}
        entry.update(getattr(record, "fields", {}))
        if record.exc_info:
            entry["exception"] = self.formatException(record.exc_info)
        return json.dumps(entry, default=str)


def configure_logging(level: str) -> None:
    """JSON lines on stderr for our logger and uvicorn's server and errors.

    uvicorn's access logger gets no handler: each request is logged once, by the app, as one
    JSON line without the query string (which may carry a token) or the client's address.
    uvicorn writes access lines whenever that logger has a handler, whatever ``access_log``
    says (it decides per connection by ``hasHandlers()``), and this runs after uvicorn has
    applied ``access_log=False``.
    """
    handler = logging.StreamHandler()
    handler.setFormatter(_JsonFormatter())
    for name in LOGGERS:
        logger = logging.getLogger(name)
        logger.handlers[:] = [] if name == ACCESS_LOGGER else [handler]
        logger.setLevel(level.upper())
        logger.propagate = False


def _canonical(kind: str, model: BaseModel) -> str:
    text = json.dumps([kind, model.model_dump(mode="json")], sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()


def _parse_bearer(header: bytes) -> bytes | None:
    """The token of ``Bearer <token>`` (scheme case-insensitive), or None if malformed."""
    scheme, sep, token = header.partition(b" ")
    if not sep or scheme.lower() != b"bearer" or not token or b" " in token:
        return None
    return token


async def _until_disconnect(receive: Receive) -> None:
    while (await receive())["type"] != "http.disconnect":
        pass


def _example_plan() -> dict[str, Any]:
    """A real response to ``{}`` (the default robot), recorded with ``scara-insert --json``."""
    data: dict[str, Any] = json.loads((_DATA / "example_plan.json").read_text(encoding="utf-8"))
    return data


def create_app(settings: Settings | None = None, pool: Pool | None = None) -> FastAPI:
    """The ASGI app. ``pool`` defaults to one made from the settings at start-up."""
    cfg = settings or get_settings()
    configure_logging(cfg.log_level)
    # "speed": this machine's factor, None until the default plan has measured it
    state: dict[str, Any] = {"pool": pool, "primed": False, "speed": None}
    cache = _ResponseCache(cfg.cache_size, cfg.cache_bytes, cfg.cache_entry_bytes)
    jobs = SharedJobs(lambda: metrics.cancelled.inc())
    prime_default = cfg.worker_mode == "process" or cfg.warm_up

    def the_pool() -> Pool:
        p = state["pool"]
        if p is None:
            raise ServiceError(503, "not_ready", "the service is starting",
                               headers={"Retry-After": str(cfg.retry_after)})
        return p

    def ready() -> bool:
        return bool(state["pool"] and state["pool"].ready
                    and (state["primed"] or not prime_default))

    metrics = _Metrics(lambda: the_pool().depth() if state["pool"] else 0, ready, cache,
                       lambda: float(state["speed"] or 1.0),
                       lambda: the_pool().pace() if state["pool"] else 1.0)

    def observe_cost(kind: str, expected: float, seconds: float) -> None:
        """A job's expected wall time (what the wait counted, app.precheck.expected_wall)
        against what it took."""
        if expected > 0:
            metrics.cost_ratio.labels(kind).observe(seconds / expected)
        log.info("job cost", extra={"fields": {
            "kind": kind, "expected_s": round(expected, 3), "seconds": round(seconds, 3),
            "pace": round(the_pool().pace(), 3) if state["pool"] else 1.0}})

    @contextlib.asynccontextmanager
    async def lifespan(_: FastAPI) -> AsyncIterator[None]:
        if state["pool"] is None:
            state["pool"] = (ProcessPool(cfg.workers, cfg.queue_size, cfg.solve_timeout,
                                         max_wait=cfg.max_wait or None,
                                         fast_clock=cfg.fast_clock, on_cost=observe_cost)
                             if cfg.worker_mode == "process"
                             else InlinePool(cfg.queue_size, cfg.solve_timeout, cfg.warm_up,
                                             max_wait=cfg.max_wait or None,
                                             on_cost=observe_cost))
        await state["pool"].start()
        state["runner"] = batch_runner()
        await state["runner"].start()
        log.info("started", extra={"fields": {"workers": cfg.workers, "mode": cfg.worker_mode}})
        inline = cfg.worker_mode == "inline"
        task = asyncio.create_task(prime(retry=not inline)) if prime_default else None
        if task is not None and inline and state["pool"].ready:
            await task  # inline: this process's own solver, built: plan it before serving
        yield
        if task is not None:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
        jobs.cancel_all()
        await state["runner"].stop()
        state["runner"].store.close()
        await state["pool"].stop()

    # threads of one verification that run at once (its wall time for the wait estimate)
    parallel = precheck.verification_parallelism(
        cfg.workers if cfg.worker_mode == "process" else 1)

    def speed() -> float | None:
        """This machine's speed factor, once the default plan has measured it (None before)."""
        value: float | None = state["speed"]
        return value

    def batch_runner() -> BatchRunner:
        """The batch runner on the pool or the Dask cluster, over the data directory's
        database; it resumes the batches a previous run left unfinished."""
        executor: Executor
        if cfg.dask_scheduler:
            executor = DaskExecutor(cfg.dask_scheduler, cfg.solve_timeout, speed)
            concurrency = cfg.batch_concurrency or BATCH_DASK_CONCURRENCY
        else:
            executor = PoolExecutor(the_pool, speed)
            workers = cfg.workers if cfg.worker_mode == "process" else 1
            concurrency = cfg.batch_concurrency or max(1, workers - 1)
        return BatchRunner(BatchStore(cfg.data_dir), executor, concurrency,
                           cfg.batch_max_pending, retention=cfg.batch_retention * 86400)

    def the_runner() -> BatchRunner:
        runner = state.get("runner")
        if runner is None:
            raise ServiceError(503, "not_ready", "the service is starting",
                               headers={"Retry-After": str(cfg.retry_after)})
        return runner

    async def prime(retry: bool) -> None:
        """Plan the default request (``{}``) into the cache; /readyz turns 200 after it.

        With ``retry``, an attempt whose worker crashed or was not ready (503) is tried
        again, and a timeout (504) once (the first may have shared the machine with other
        workers' builds). A second timeout is not: the default plan then takes longer than
        ``solve_timeout``, so the service turns ready without it cached (requests as long
        get 504, as the limit says), and logs why."""
        while not (state["pool"] and state["pool"].ready):
            await asyncio.sleep(PRIME_RETRY / 4)
        req = PlanRequest()
        timeouts = 0
        estimate = precheck.prime_cost()  # warm: the workers' warm-up planned it already
        while True:
            try:
                t0 = time.monotonic()
                # not held to its estimate: it is what measures this machine against it
                body = await shared("plan", _canonical("plan", req), req, estimate,
                                    held=False)
                measured = (time.monotonic() - t0) / estimate
                state["speed"] = min(max(measured, 1.0), MACHINE_SPEED_MAX)
                # what the factor does not scale (a machine faster than the reference, or
                # slower than its maximum) starts the wait's pace
                the_pool().set_pace_prior(measured / state["speed"])
                break
            except ServiceError as exc:
                fields = {"error": exc.error, "reason": exc.message}
                timeouts += exc.status == 504
                if retry and (exc.status == 503 or (exc.status == 504 and timeouts == 1)):
                    log.warning("default plan failed, retrying", extra={"fields": fields})
                    await asyncio.sleep(PRIME_RETRY)
                    continue
                if exc.status == 504:
                    log.warning("default plan exceeds solve_timeout: ready without it cached",
                                extra={"fields": fields | {"solve_timeout": cfg.solve_timeout}})
                else:
                    log.error("default plan failed", extra={"fields": fields})
                state["primed"] = True
                return
        cache.pin(_canonical("plan", req), body)  # never evicted while we say ready
        state["primed"] = True
        log.info("ready: default plan cached", extra={"fields": {
            "machine_speed_factor": round(state["speed"] or 1.0, 3)}})
        if cfg.announce:
            announce(json.loads(body))

    def announce(result: dict[str, Any]) -> None:
        """Print the default plan's summary (``scara-insert serve``)."""
        v, b = result["verification"], result["baselines"] or {}
        cs = b.get("constant_speed", {})
        url = open_address(cfg.host, cfg.port)
        print(f"default plan (ibm7545, {v['geometry']} contact law): {result['status']}, "
              f"chamfer stage {result['duration'] * 1e3:.3f} ms, seated at rest after "
              f"{result['total_duration'] * 1e3:.1f} ms, verified peak "
              f"{v['peak_contact_force']:.2f} N over all ψ and the whole motion (bound "
              f"{v['force_bound']:.2f} N); best constant speed "
              f"{(cs.get('duration') or float('nan')) * 1e3:.2f} ms\n"
              f"serving: POST {url}v1/plans (the default plan is cached), planner page {url}, "
              f"docs at {url}docs", flush=True)

    app = FastAPI(
        title="scara-insert",
        version="0.1.0",
        summary="Fastest verified peg-in-hole insertion profiles for compliant SCARA robots.",
        description=(
            "Post robot, part and limits (SI units; every field optional, defaults are the "
            "`ibm7545` preset) and get the minimum-time insertion depth profile z(t) from "
            "first contact to rest at the seated depth, sampled at your servo period, with "
            "the peak contact force it predicts and how it was verified: an independent "
            "simulation of the full nonlinear arm with the non-smooth contact of a sharp-edged "
            "peg on the chamfer, its corner and the bore wall (part.geometry = edge; the "
            "paper's simpler law is selectable), over all contact directions (72, more for a "
            "stiff contact, and every maximum refined to 0.1°), with the ringing in the bore "
            "bounded by the arm's energy. A plan that fails that check is never reported as "
            "passed."),
        lifespan=lifespan,
        docs_url=None,
        redoc_url=None,
    )
    if settings is not None:
        app.dependency_overrides[get_settings] = lambda: settings
    app.add_middleware(_Edge, settings=cfg, metrics=lambda: metrics)

    def error_response(request: Request, exc: ServiceError,
                       detail: list[dict[str, Any]] | None = None) -> Response:
        return Response(_error_body(exc, getattr(request.state, "request_id", None), detail),
                        status_code=exc.status, headers=exc.headers,
                        media_type="application/json")

    @app.exception_handler(ServiceError)
    async def on_service_error(request: Request, exc: ServiceError) -> Response:
        return error_response(request, exc)

    @app.exception_handler(StarletteHTTPException)
    async def on_http_error(request: Request, exc: StarletteHTTPException) -> Response:
        """Framework errors (unknown route, wrong method) in our format."""
        code = {400: "bad_request", 404: "not_found", 405: "method_not_allowed"}.get(
            exc.status_code, "http_error")
        return error_response(request, ServiceError(exc.status_code, code, str(exc.detail),
                                                    headers=getattr(exc, "headers", None)))

    @app.exception_handler(RequestValidationError)
    async def on_invalid(request: Request, exc: RequestValidationError) -> Response:
        errors = [{"loc": list(e["loc"])[1:] if e["loc"] and e["loc"][0] == "body"
                   else list(e["loc"]), "msg": e["msg"], "type": e["type"]}
                  for e in exc.errors()]
        first = errors[0] if errors else {"loc": [], "msg": "invalid request"}
        loc: list[str | int] = list(first["loc"])
        where = ".".join(str(x) for x in loc) or "body"
        if first.get("type") == "json_invalid":  # the edge checks JSON first; kept for safety
            return error_response(request, ServiceError(400, "malformed_json",
                                                        f"the body is not valid JSON: "
                                                        f"{first['msg']}"))
        return error_response(request, ServiceError(
            422, "invalid_request", f"{where}: {first['msg']}", loc), detail=errors)

    def check_token(request: Request, s: Settings) -> None:
        token = s.token
        if token is None:
            return
        given = [v for k, v in request.scope["headers"] if k == b"authorization"]
        parsed = _parse_bearer(given[0]) if len(given) == 1 else None
        if parsed is None or not secrets.compare_digest(parsed, token.encode()):
            raise ServiceError(401, "unauthorized", "a valid bearer token is required",
                               headers={"WWW-Authenticate": "Bearer"})

    def require_token(request: Request,
                      s: Annotated[Settings, Depends(get_settings)]) -> None:
        check_token(request, s)

    def require_metrics_token(request: Request,
                              s: Annotated[Settings, Depends(get_settings)]) -> None:
        if s.protect_metrics:
            check_token(request, s)

    def edge_check(check: Callable[[Any], float | None], model: BaseModel) -> float | None:
        """The worker's cheap physical checks, here: refused at once, never queued; the job's
        estimated wall time, s (app.precheck)."""
        try:
            return check(model)
        except SolverError as exc:
            raise ServiceError(_STATUS.get(exc.code, 422), exc.code, exc.message,
                               error_location(exc.field)) from exc

    async def solve(kind: str, key: str, payload: dict[str, Any],
                    estimate: float | None, held: bool = True) -> bytes:
        """One job on the pool; its answer as JSON bytes (cached if it is a result).
        ``estimate`` (s on the reference machine) is scaled to this one's; ``held``: the job
        is limited to twice that and 5 s (the pool's solve_timeout otherwise). Plans are held
        only once this machine's speed is measured: an estimate in the reference machine's
        seconds would cut them short on a slower one (a server that plans nothing at start-up
        measures nothing)."""
        speed = state["speed"]
        wait = None  # what the wait for a worker counts, s on this machine
        if estimate is not None:
            # the wait counts what the job is expected to take; its limit, the estimate (a
            # verification's on its CPU time, though its threads run at once)
            wait = (speed or 1.0) * precheck.expected_wall(kind, estimate, parallel)
            estimate *= speed or 1.0
        held = held and (speed is not None or kind != "plan")
        # A job whose cost model is sound is held to it: twice its estimate and 5 s at most.
        # Verifications: a failing grid is their verdict unrefined (a profile dwelling 0.5 s
        # in the chamfer at 72 directions, estimated at 24.4 CPU-s, took 178 refined, 11 as
        # the job runs it; benchmarks/bench_verify_cost.py). Plans, whose cost varies tenfold
        # with the arm and part: the job stops optimising in time to answer within it, with
        # what it has, verified (app.jobs.plan_job, solver.budget.answer_by).
        limit = (precheck.job_limit(estimate)
                 if held and estimate is not None and kind in HELD_TO_ESTIMATE else None)
        try:
            result = await the_pool().submit(kind, payload, wait, limit)
        except (PoolNotReady, PoolBusy, WorkerCrashed) as exc:
            code = {PoolNotReady: "not_ready", PoolBusy: "busy",
                    WorkerCrashed: "worker_crashed"}[type(exc)]
            raise ServiceError(503, code, str(exc),
                               headers={"Retry-After": retry_after(exc)}) from exc
        except JobTimeout as exc:
            raise ServiceError(504, "timeout", str(exc)) from exc
        if "error" in result:
            raise ServiceError(_STATUS.get(result["error"], 500), result["error"],
                               result["message"], result.get("loc", []))
        if kind == "plan":
            if "solver" in result:
                metrics.solve.observe(result["solver"]["solve_time"])
            # each answer carries its own request's id (spliced in by the route): not cached
            result = {k: v for k, v in result.items() if k != "request_id"}
        body = json.dumps(json_safe(result), allow_nan=False).encode()
        metrics.cache_misses.inc()
        cache.put(key, body)
        return body

    def retry_after(exc: Exception) -> str:
        """Retry-After (whole s): when a worker is expected to be free, if the pool knows."""
        wait = getattr(exc, "retry_after", None)
        return str(max(cfg.retry_after, math.ceil(wait) if wait is not None else 0))

    async def shared(kind: str, key: str, model: BaseModel,
                     estimate: float | None = None, held: bool = True) -> bytes:
        """The answer of the one job for ``key``, shared by all requests waiting for it; the
        job is cancelled (its worker freed) when the last of them stops waiting."""
        return await jobs.join(key, lambda: solve(kind, key, model.model_dump(mode="json"),
                                                  estimate, held))

    async def run(request: Request, kind: str, model: BaseModel,
                  estimate: float | None = None) -> tuple[bytes, bool]:
        """The cached answer, or the shared job's, unless the client leaves first."""
        key = _canonical(kind, model)
        body = cache.get(key)
        if body is not None:
            metrics.cache_hits.inc()
            return body, True
        job = asyncio.ensure_future(shared(kind, key, model, estimate))
        gone = asyncio.ensure_future(_until_disconnect(request.receive))
        try:
            done, _ = await asyncio.wait({job, gone}, return_when=asyncio.FIRST_COMPLETED)
        except asyncio.CancelledError:  # this request was cancelled (shutdown grace over)
            job.cancel()
            # uvicorn then sends a plain-text 500 for an exception, a cancel included; the
            # documented 503 instead (uvicorn does not await the task, it only lets it answer)
            task = asyncio.current_task()
            if task is not None:
                task.uncancel()
            raise ServiceError(503, "shutting_down", "the server shut down before this "
                               "answer was ready", headers={"Retry-After": str(cfg.retry_after)}
                               ) from None
        finally:
            gone.cancel()
        if job not in done:  # the client left: stop waiting (the last waiter cancels the job)
            job.cancel()
            with contextlib.suppress(asyncio.CancelledError, ServiceError):
                await job
            raise ServiceError(CLIENT_CLOSED, "client_closed", "the client closed the "
                               "connection before its answer")
        return job.result(), False

    security = [Depends(HTTPBearer(auto_error=False, scheme_name="bearer",
                                   description="SCARA_INSERT_TOKEN"))] if cfg.token else []
    v1 = APIRouter(prefix="/v1", dependencies=[*security, Depends(require_token)],
                   responses=_ERRORS)
    example_plan = _example_plan()

    @v1.post("/plans", response_model=PlanResponse, summary="Plan the fastest verified "
             "insertion", responses={200: {"content": {
                 "text/csv": {"example": "t,z,z_velocity,z_acceleration\n0,0,0,0\n"}},
                 "description": "The plan (JSON) or, with Accept: text/csv, the trajectory "
                                "table."}})
    async def create_plan(request: Request, body: Annotated[PlanRequest, Body(
            openapi_examples={
                "default": {"summary": "The default robot (ibm7545), cached", "value": {}},
                "part": {"summary": "Another part and limits", "value": {
                    "part": {"misalignment": 4e-5, "friction": 0.15},
                    "limits": {"max_contact_force": 30.0}, "options": {"baselines": False}}},
            })]) -> Response:
        """Minimum-time insertion profile for a robot, part and limits, verified on
        ``options.verify_psi_count`` contact directions (more for a stiff contact). The status
        is ``optimal`` only if it passed; ``unverified`` plans carry the reason. Identical
        requests are answered from a cache (header ``X-Cache: hit``); ``{}`` is the default
        robot, planned at start-up."""
        estimate = edge_check(precheck.plan, body)
        raw, hit = await run(request, "plan", body, estimate)
        headers = {"X-Cache": "hit" if hit else "miss"}
        if "text/csv" in request.headers.get("accept", ""):
            tr = json.loads(raw)["trajectory"]
            csv = trajectory_csv(tr["t"], tr["z"], tr["z_velocity"], tr["z_acceleration"])
            return PlainTextResponse(csv, media_type="text/csv", headers=headers)
        return Response(_with_request_id(raw, request.state.request_id),
                        media_type="application/json", headers=headers)

    @v1.post("/responses", response_model=ResponsesOut,
             summary="Lateral step response (paper Sect. IV-V)")
    async def create_responses(request: Request, body: Annotated[ResponseRequest, Body(
            openapi_examples={"default": {"summary": "8 directions, default force",
                                          "value": {}},
                              "two": {"summary": "Two directions, 51 samples",
                                      "value": {"psi": [0.0, 0.7853982], "samples": 51}}})]
                               ) -> Response:
        """The arm's response to a held lateral force along each ψ: Δx, Δy, Δr, φ, Δz_compat
        and joint torques over time."""
        estimate = edge_check(precheck.responses, body)
        raw, hit = await run(request, "responses", body, estimate)
        return Response(raw, media_type="application/json",
                        headers={"X-Cache": "hit" if hit else "miss"})

    @v1.post("/verifications", response_model=VerificationResult,
             summary="Verify any insertion profile")
    async def create_verification(request: Request, body: Annotated[VerificationRequest, Body(
            openapi_examples={"constant_speed": {
                "summary": "5 mm/s through the chamfer, seated 0.1 mm deep",
                "value": {"part": {"insertion_depth": 1e-4},
                          "profile": {"t": [0.0, 0.01, 0.02], "z": [0.0, 5e-5, 1e-4],
                                      "z_velocity": [0.005, 0.005, 0.0]}}}})]) -> Response:
        """Simulate a caller's profile (e.g. the motion the cell runs today) with the same
        verifier as every plan and report its peak contact force per direction."""
        estimate = edge_check(precheck.verification, body)
        raw, hit = await run(request, "verifications", body, estimate)
        return Response(raw, media_type="application/json",
                        headers={"X-Cache": "hit" if hit else "miss"})

    @v1.post("/batches", status_code=202, summary="Plan a batch of holes",
             responses={202: {"content": {"application/json": {"example": {
                 "id": "3f2c…", "state": "running", "total": 2}}},
                 "description": "Accepted: poll GET /v1/batches/{id}."}})
    async def create_batch(body: Annotated[BatchRequest, Body(openapi_examples={
            "holes": {"summary": "Two holes of the default robot", "value": {
                "holes": [{"x": 0.4, "y": 0.25}, {"x": 0.5, "y": 0.1}]}},
            "grid": {"summary": "A 5 x 5 grid over the workspace", "value": {
                "grid": {"x": [0.1, 0.7, 5], "y": [-0.3, 0.7, 5]},
                "options": {"baselines": False}}}})]) -> JSONResponse:
        """Store a batch (a plan request and its holes, as a list or a grid) and plan its
        holes in the background, each as ``POST /v1/plans`` with that ``hole`` would (cold,
        so that its result does not depend on where or in which order it was planned). A
        hole that cannot be planned (unreachable, infeasible) gets an error in its row; the
        batch goes on. Batches and results are kept in the data directory and survive a
        restart."""
        runner = the_runner()
        try:
            # expanding and storing up to 10,000 holes takes a second: not on the event loop
            # (the pending cap is checked first, from the count alone)
            batch = await runner.submit(body)
        except QueueFull as exc:
            raise ServiceError(503, "busy", str(exc),
                               headers={"Retry-After": retry_after(exc)}) from exc
        return JSONResponse({"id": batch, "state": "running", "total": body.hole_count()},
                            status_code=202, headers={"Location": f"/v1/batches/{batch}"})

    def batch_out(batch: str, results: bool, flying: set[int]) -> BatchOut:
        """A batch's summary and rows, ``flying`` those being planned (runs on a thread:
        10,000 rows take a fraction of a second to read and check)."""
        runner = the_runner()
        info = runner.store.info(batch)
        if info is None:
            raise ServiceError(404, "not_found", f"no batch {batch!r}", ["path", "batch_id"])
        rows = None
        if results:
            rows = [BatchRow(**row) if row else BatchRow(
                k=k, x=x, y=y, state="running" if k in flying else state)
                for k, x, y, state, row in runner.store.rows(batch)]
        return BatchOut(id=info.id, state=info.state, total=info.total, done=info.done,
                        failed=info.failed, eta=runner.eta(batch, info.pending, info.created)
                        if info.state == "running" else None, created=info.created,
                        executor=info.executor, results=rows)

    @v1.get("/batches/{batch_id}", response_model=BatchOut, summary="A batch's progress and "
            "results", responses={200: {"content": {"text/csv": {
                "example": "k,x,y,state,theta1,theta2,theta3,status,duration\n"}},
                "description": "The batch (JSON) or, with Accept: text/csv, its summary "
                               "table."}})
    async def get_batch(request: Request, batch_id: BatchId, results: bool = True) -> Response:
        """State, holes done of total, an ETA, and a summary row per hole (``running`` while
        it is being planned)."""
        csv = "text/csv" in request.headers.get("accept", "")

        flying = the_runner().in_flight(batch_id)  # the runner's state, read on its loop

        def answer() -> tuple[str, str]:
            out = batch_out(batch_id, results or csv, flying)
            return (batch_csv(out.results or []), "text/csv") if csv else \
                (out.model_dump_json(), "application/json")

        text, media = await asyncio.to_thread(answer)
        return Response(text, media_type=media)

    @v1.get("/batches/{batch_id}/plans/{k}", response_model=PlanResponse,
            summary="One hole's full plan")
    async def get_batch_plan(batch_id: BatchId, k: HoleIndex) -> Response:
        """The plan of hole ``k`` as ``POST /v1/plans`` answers it (404 before it is done,
        or for a hole with an error: its row says why)."""
        found = the_runner().store.plan(batch_id, k)
        if found is None:
            raise ServiceError(404, "not_found", f"no hole {k} in batch {batch_id!r}",
                               ["path", "k"])
        state, plan = found
        if plan is None:
            raise ServiceError(404, "not_found", f"hole {k} has no plan: it is {state}",
                               ["path", "k"])
        return Response(plan, media_type="application/json")

    @v1.delete("/batches/{batch_id}", response_model=BatchOut, summary="Cancel a batch")
    async def cancel_batch(batch_id: BatchId) -> Response:
        """Cancel the holes not yet planned (those in flight are stopped); finished ones stay
        and can be read as before."""
        if not the_runner().cancel(batch_id):
            raise ServiceError(404, "not_found", f"no batch {batch_id!r}", ["path", "batch_id"])
        return Response(batch_out(batch_id, False, set()).model_dump_json(),
                        media_type="application/json")

    @v1.get("/presets", summary="Built-in robots")
    async def presets() -> dict[str, dict[str, Any]]:
        """Names and full values (SI units) of the built-in robot presets."""
        out = {}
        for name, make in PRESETS.items():
            r = make()
            out[name] = {f: getattr(r, f) for f in r.__dataclass_fields__}
            out[name]["description"] = (make.__doc__ or "").strip().split("\n")[0]
        return out

    app.include_router(v1)
    install_page(app)  # GET / and /planner/ (app.page)

    @app.get("/healthz", summary="Alive")
    async def healthz() -> dict[str, str]:
        return {"status": "alive"}

    @app.get("/readyz", summary="Default plan cached", responses={503: _ERRORS[503]})
    async def readyz() -> JSONResponse:
        """200 once a worker has built its solvers and the default plan (``{}``) is cached,
        so that ``POST /v1/plans {}`` is answered at once; 503 with Retry-After before. (A
        default plan that takes longer than the solve timeout twice is not cached: the
        service turns ready without it and logs why.)"""
        ok = ready()
        return JSONResponse({"ready": ok}, status_code=200 if ok else 503,
                            headers=None if ok else {"Retry-After": str(cfg.retry_after)})

    metrics_security = security if cfg.protect_metrics else []

    @app.get("/metrics", summary="Prometheus metrics", response_class=PlainTextResponse,
             dependencies=[*metrics_security, Depends(require_metrics_token)],
             responses={200: {"content": {"text/plain": {}},
                              "description": "Prometheus text exposition format."},
                        401: _ERRORS[401]})
    async def prometheus() -> PlainTextResponse:
        return PlainTextResponse(generate_latest(metrics.registry).decode(),
                                 media_type="text/plain; version=0.0.4")

    # Swagger UI and ReDoc from this server (a cell controller's network has no internet):
    # the assets ship in the fastapi-offline package.
    assets = resources.files("fastapi_offline") / "static"
    app.mount(DOCS_STATIC, StaticFiles(directory=str(assets)), name="docs-static")

    @app.get("/docs", include_in_schema=False)
    async def swagger() -> HTMLResponse:
        return get_swagger_ui_html(
            openapi_url=app.openapi_url or "/openapi.json", title="scara-insert - Swagger UI",
            swagger_js_url=f"{DOCS_STATIC}/swagger-ui-bundle.js",
            swagger_css_url=f"{DOCS_STATIC}/swagger-ui.css",
            swagger_favicon_url=f"{DOCS_STATIC}/favicon.png",
            # the token stays in the page's memory: persistAuthorization kept it in plain text
            # in localStorage, across browser restarts (the planner page uses sessionStorage)
            swagger_ui_parameters={"validatorUrl": None, "persistAuthorization": False})

    @app.get("/redoc", include_in_schema=False)
    async def redoc() -> HTMLResponse:
        return get_redoc_html(
            openapi_url=app.openapi_url or "/openapi.json", title="scara-insert - ReDoc",
            redoc_js_url=f"{DOCS_STATIC}/redoc.standalone.js",
            redoc_favicon_url=f"{DOCS_STATIC}/favicon.png", with_google_fonts=False)

    def openapi() -> dict[str, Any]:
        """FastAPI's document, with the real plan example put in after it is built (FastAPI
        drops an example's null values, and a plan has required fields that may be null)."""
        if app.openapi_schema is None:
            doc = FastAPI.openapi(app)
            ok = doc["paths"]["/v1/plans"]["post"]["responses"]["200"]["content"]
            ok["application/json"]["example"] = example_plan
        return app.openapi_schema or {}

    app.openapi = openapi  # type: ignore[method-assign]
    return app


def app_factory() -> FastAPI:
    """For ``uvicorn --factory app.main:app_factory``."""
    return create_app()
