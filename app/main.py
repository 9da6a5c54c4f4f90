"""The HTTP service: FastAPI routes over the solver worker pool.

Thin by design: validate at the edge (schemas), hand a JSON-able job to a worker, map failures
to documented HTTP responses in one place, cache identical requests, count everything.
"""

from __future__ import annotations

import asyncio
import contextlib
import hashlib
import json
import logging
import secrets
import time
import uuid
from collections import OrderedDict
from collections.abc import AsyncIterator, Awaitable, Callable
from typing import Annotated, Any

from fastapi import APIRouter, Depends, FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, PlainTextResponse, Response
from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest
from pydantic import BaseModel, Field
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from app.convert import trajectory_csv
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
from app.settings import Settings, get_settings
from schemas.plan import PlanRequest, PlanResponse
from schemas.tools import ResponseRequest, ResponsesOut, VerificationRequest, VerificationResult
from solver.params import PRESETS

log = logging.getLogger("scara_insert")

# solver error codes -> HTTP status (everything a request can cause is a 422)
_STATUS = {
    "invalid_parameter": 422, "singular_configuration": 422, "infeasible_problem": 422,
    "self_locking_chamfer": 422, "misalignment_too_large": 422, "not_converged": 422,
    "insertion_too_slow": 422,
    "unknown_job": 500, "internal_error": 500,
}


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


_ERRORS: dict[int | str, dict[str, Any]] = {
    400: {"model": ErrorOut, "description": "Malformed JSON."},
    401: {"model": ErrorOut, "description": "Missing or wrong bearer token."},
    413: {"model": ErrorOut, "description": "Request body too large."},
    422: {"model": ErrorOut, "description": "Invalid request (field path and reason), or a "
          "physically impossible one (error: self_locking_chamfer, misalignment_too_large, "
          "singular_configuration, ...)."},
    503: {"model": ErrorOut, "description": "Solvers still being built, all workers busy "
          "with the queue full, or a worker crashed: retry after Retry-After seconds."},
    504: {"model": ErrorOut, "description": "The solve exceeded the time limit."},
}


class _Metrics:
    def __init__(self, pool_depth: Callable[[], int], ready: Callable[[], bool]) -> None:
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
        depth = Gauge("scara_queue_depth", "Requests waiting or being solved", registry=r)
        depth.set_function(lambda: float(pool_depth()))
        up = Gauge("scara_ready", "1 when the solvers are built", registry=r)
        up.set_function(lambda: float(ready()))


class _BodyLimit:
    """Pure ASGI middleware: refuse bodies larger than the limit, chunked ones included."""

    def __init__(self, app: ASGIApp, limit: int) -> None:
        self.app, self.limit = app, limit

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        declared = dict(scope.get("headers", [])).get(b"content-length")
        if declared is not None and declared.isdigit() and int(declared) > self.limit:
            await self._reject(send)
            return
        seen = 0

        async def limited() -> Message:
            nonlocal seen
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > self.limit:
                    raise ServiceError(413, "body_too_large",
                                       f"request body exceeds {self.limit} bytes")
            return message

        try:
            await self.app(scope, limited, send)
        except ServiceError:
            await self._reject(send)

    async def _reject(self, send: Send) -> None:
        body = json.dumps({"error": "body_too_large", "message": f"request body exceeds "
                           f"{self.limit} bytes", "loc": []}).encode()
        await send({"type": "http.response.start", "status": 413,
                    "headers": [(b"content-type", b"application/json"),
                                (b"content-length", str(len(body)).encode())]})
        await send({"type": "http.response.body", "body": body})


class _JsonFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        entry = {"time": self.formatTime(record), "level": record.levelname,
                 "message": record.getMessage()}
        entry.update(getattr(record, "fields", {}))
        return json.dumps(entry)


def configure_logging(level: str) -> None:
    handler = logging.StreamHandler()
    handler.setFormatter(_JsonFormatter())
    log.handlers[:] = [handler]
    log.setLevel(level.upper())
    log.propagate = False


def _canonical(kind: str, model: BaseModel) -> str:
    text = json.dumps([kind, model.model_dump(mode="json")], sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()


def create_app(settings: Settings | None = None, pool: Pool | None = None) -> FastAPI:
    """The ASGI app. ``pool`` defaults to one made from the settings at start-up."""
    cfg = settings or get_settings()
    configure_logging(cfg.log_level)
    state: dict[str, Any] = {"pool": pool}
    cache: OrderedDict[str, dict[str, Any]] = OrderedDict()

    def the_pool() -> Pool:
        p = state["pool"]
        if p is None:
            raise ServiceError(503, "not_ready", "the service is starting",
                               headers={"Retry-After": str(cfg.retry_after)})
        return p

    metrics = _Metrics(lambda: the_pool().depth() if state["pool"] else 0,
                       lambda: bool(state["pool"] and state["pool"].ready))

    @contextlib.asynccontextmanager
    async def lifespan(_: FastAPI) -> AsyncIterator[None]:
        if state["pool"] is None:
            state["pool"] = (ProcessPool(cfg.workers, cfg.queue_size, cfg.solve_timeout)
                             if cfg.worker_mode == "process"
                             else InlinePool(cfg.queue_size, cfg.solve_timeout, cfg.warm_up))
        await state["pool"].start()
        log.info("started", extra={"fields": {"workers": cfg.workers, "mode": cfg.worker_mode}})
        task = asyncio.create_task(announce()) if cfg.announce else None
        yield
        if task is not None:
            task.cancel()
        await state["pool"].stop()

    async def announce() -> None:
        """Plan the default robot once the solvers are built and print the summary."""
        while not (state["pool"] and state["pool"].ready):
            await asyncio.sleep(0.5)
        req = PlanRequest()
        try:
            result, _ = await run("plan", req)
        except ServiceError as exc:
            print(f"default plan failed: {exc.error}: {exc.message}", flush=True)
            return
        v, b = result["verification"], result["baselines"] or {}
        cs = b.get("constant_speed", {})
        print(f"default plan (ibm7545, {v['geometry']} contact law): {result['status']}, "
              f"chamfer stage {result['duration'] * 1e3:.3f} ms, seated at rest after "
              f"{result['total_duration'] * 1e3:.1f} ms, verified peak "
              f"{v['peak_contact_force']:.2f} N over all ψ and the whole motion (bound "
              f"{v['force_bound']:.2f} N); best constant speed "
              f"{(cs.get('duration') or float('nan')) * 1e3:.2f} ms\n"
              f"serving: POST http://{cfg.host}:{cfg.port}/v1/plans (the default plan is "
              f"cached), docs at http://{cfg.host}:{cfg.port}/docs", flush=True)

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
            "paper's simpler law is selectable), over all contact directions (72 and every "
            "maximum refined to 0.1°), with the ringing after the motion bounded by the arm's "
            "energy. A plan that fails that check is never reported as passed."),
        lifespan=lifespan,
    )
    if settings is not None:
        app.dependency_overrides[get_settings] = lambda: settings
    app.add_middleware(_BodyLimit, limit=cfg.max_body_bytes)

    @app.middleware("http")
    async def request_context(request: Request,
                              call_next: Callable[[Request], Awaitable[Response]]) -> Response:
        request_id = request.headers.get("x-request-id") or str(uuid.uuid4())
        request.state.request_id = request_id
        t0 = time.perf_counter()
        response = await call_next(request)
        elapsed = time.perf_counter() - t0
        route = request.scope.get("route")
        name = getattr(route, "path", "unmatched")
        metrics.requests.labels(name, str(response.status_code)).inc()
        metrics.latency.labels(name).observe(elapsed)
        response.headers["X-Request-ID"] = request_id
        log.info("request", extra={"fields": {
            "request_id": request_id, "method": request.method, "path": request.url.path,
            "status": response.status_code, "duration_ms": round(elapsed * 1e3, 2)}})
        return response

    def error_response(request: Request, exc: ServiceError,
                       detail: list[dict[str, Any]] | None = None) -> JSONResponse:
        body = ErrorOut(error=exc.error, message=exc.message, loc=exc.loc, detail=detail,
                        request_id=getattr(request.state, "request_id", None))
        return JSONResponse(body.model_dump(mode="json"), status_code=exc.status,
                            headers=exc.headers)

    @app.exception_handler(ServiceError)
    async def on_service_error(request: Request, exc: ServiceError) -> JSONResponse:
        return error_response(request, exc)

    @app.exception_handler(StarletteHTTPException)
    async def on_http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        """Framework errors (malformed JSON, unknown route, wrong method) in our format."""
        code = {400: "bad_request", 404: "not_found", 405: "method_not_allowed"}.get(
            exc.status_code, "http_error")
        return error_response(request, ServiceError(exc.status_code, code, str(exc.detail),
                                                    headers=getattr(exc, "headers", None)))

    @app.exception_handler(RequestValidationError)
    async def on_invalid(request: Request, exc: RequestValidationError) -> JSONResponse:
        errors = [{"loc": list(e["loc"])[1:] if e["loc"] and e["loc"][0] == "body"
                   else list(e["loc"]), "msg": e["msg"], "type": e["type"]}
                  for e in exc.errors()]
        first = errors[0] if errors else {"loc": [], "msg": "invalid request"}
        loc: list[str | int] = list(first["loc"])
        where = ".".join(str(x) for x in loc) or "body"
        return error_response(request, ServiceError(
            422, "invalid_request", f"{where}: {first['msg']}", loc), detail=errors)

    def require_token(request: Request,
                      s: Annotated[Settings, Depends(get_settings)]) -> None:
        token = s.token
        if token is None:
            return
        given = request.headers.get("authorization", "")
        if not (given.startswith("Bearer ") and secrets.compare_digest(given[7:], token)):
            raise ServiceError(401, "unauthorized", "a valid bearer token is required",
                               headers={"WWW-Authenticate": "Bearer"})

    async def run(kind: str, model: BaseModel) -> tuple[dict[str, Any], bool]:
        key = _canonical(kind, model) if cfg.cache_size else None
        if key is not None and key in cache:
            cache.move_to_end(key)
            metrics.cache_hits.inc()
            return cache[key], True
        payload = model.model_dump(mode="json")
        try:
            result = await the_pool().submit(kind, payload)
        except (PoolNotReady, PoolBusy, WorkerCrashed) as exc:
            code = {PoolNotReady: "not_ready", PoolBusy: "busy",
                    WorkerCrashed: "worker_crashed"}[type(exc)]
            raise ServiceError(503, code, str(exc),
                               headers={"Retry-After": str(cfg.retry_after)}) from exc
        except JobTimeout as exc:
            raise ServiceError(504, "timeout", str(exc)) from exc
        if "error" in result:
            raise ServiceError(_STATUS.get(result["error"], 500), result["error"],
                               result["message"], result.get("loc", []))
        if key is not None:
            metrics.cache_misses.inc()
            cache[key] = result
            while len(cache) > cfg.cache_size:
                cache.popitem(last=False)
        return result, False

    v1 = APIRouter(prefix="/v1", dependencies=[Depends(require_token)], responses=_ERRORS)

    @v1.post("/plans", response_model=PlanResponse, summary="Plan the fastest verified "
             "insertion", responses={200: {"content": {"text/csv": {}}, "description":
                                           "The plan (JSON) or, with Accept: text/csv, the "
                                           "trajectory table."}})
    async def create_plan(request: Request, body: PlanRequest | None = None) -> Response:
        """Minimum-time insertion profile for a robot, part and limits, verified on
        ``options.verify_psi_count`` contact directions. The status is ``optimal`` only if it
        passed; ``unverified`` plans carry the reason. Identical requests are answered from
        a cache (header ``X-Cache: hit``)."""
        body = body or PlanRequest()
        result, hit = await run("plan", body)
        result = {**result, "request_id": request.state.request_id}
        if not hit:
            metrics.solve.observe(result["solver"]["solve_time"])
        headers = {"X-Cache": "hit" if hit else "miss"}
        if "text/csv" in request.headers.get("accept", ""):
            tr = result["trajectory"]
            csv = trajectory_csv(tr["t"], tr["z"], tr["z_velocity"], tr["z_acceleration"])
            return PlainTextResponse(csv, media_type="text/csv", headers=headers)
        return JSONResponse(result, headers=headers)

    @v1.post("/responses", response_model=ResponsesOut,
             summary="Lateral step response (paper Sect. IV-V)")
    async def create_responses(request: Request, body: ResponseRequest) -> JSONResponse:
        """The arm's response to a held lateral force along each ψ: Δx, Δy, Δr, φ, Δz_compat
        and joint torques over time."""
        result, hit = await run("responses", body)
        return JSONResponse(result, headers={"X-Cache": "hit" if hit else "miss"})

    @v1.post("/verifications", response_model=VerificationResult,
             summary="Verify any insertion profile")
    async def create_verification(request: Request, body: VerificationRequest) -> JSONResponse:
        """Simulate a caller's profile (e.g. the motion the cell runs today) with the same
        verifier as every plan and report its peak contact force per direction."""
        result, hit = await run("verifications", body)
        return JSONResponse(result, headers={"X-Cache": "hit" if hit else "miss"})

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

    @app.get("/readyz", summary="Solvers built", responses={503: {"model": ErrorOut}})
    async def readyz() -> JSONResponse:
        ready = bool(state["pool"] and state["pool"].ready)
        return JSONResponse({"ready": ready}, status_code=200 if ready else 503,
                            headers=None if ready else {"Retry-After": str(cfg.retry_after)})

    @app.get("/metrics", summary="Prometheus metrics", response_class=PlainTextResponse,
             responses={200: {"content": {"text/plain": {}},
                              "description": "Prometheus text exposition format."}})
    async def prometheus() -> PlainTextResponse:
        return PlainTextResponse(generate_latest(metrics.registry).decode(),
                                 media_type="text/plain; version=0.0.4")

    return app


def app_factory() -> FastAPI:
    """For ``uvicorn --factory app.main:app_factory``."""
    return create_app()
