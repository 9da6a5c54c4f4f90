"""Service settings from environment variables (prefix ``SCARA_INSERT_``)."""

from __future__ import annotations

import functools
import os
from typing import Literal

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict


class Settings(BaseSettings):
    """Every knob of the service; see the README's table of environment variables."""

    model_config = SettingsConfigDict(env_prefix="SCARA_INSERT_", extra="ignore")

    workers: int = Field(default_factory=lambda: min(os.cpu_count() or 1, 64), ge=1, le=64,
                         description="Solver worker processes (each holds its built solvers).")
    worker_mode: Literal["process", "inline"] = Field(
        "process", description="process: a pool of worker processes; inline: one solver "
        "thread in the server process (tests, tiny deployments).")
    queue_size: int = Field(16, ge=0, le=10_000,
                            description="Requests allowed to wait for a worker; more get 503.")
    max_wait: float = Field(
        5.0, ge=0, le=3600,
        description="Longest expected wait for a busy worker, s (estimated from recent job "
        "times): a request that would wait longer gets 503 with Retry-After at once instead "
        "of queueing. 0: no limit, only queue_size bounds the queue.")
    solve_timeout: float = Field(300.0, gt=0, le=3600,
                                 description="Per-request time limit in a worker, s (504).")
    cache_size: int = Field(256, ge=0, le=100_000,
                            description="Responses kept for identical requests.")
    cache_bytes: int = Field(64_000_000, ge=0, le=64_000_000_000,
                             description="Total bytes of cached response bodies; an answer "
                             "larger than this is not cached.")
    cache_entry_bytes: int = Field(
        2_000_000, ge=0, le=64_000_000_000,
        description="Largest response body cached, bytes: a larger answer (a 401-sample step "
        "response is ~4 MB) is computed again when asked, so a few of them cannot take the "
        "cache. The default plan is kept whatever its size.")
    token: str | None = Field(None, description="Bearer token required on /v1 routes if set.")
    protect_metrics: bool = Field(False, description="Require the bearer token on /metrics "
                                  "too (if a token is set).")
    host: str = Field("127.0.0.1", description="Bind address of `scara-insert serve`.")
    port: int = Field(8000, ge=1, le=65535, description="Port of `scara-insert serve`.")
    log_level: Literal["debug", "info", "warning", "error"] = "info"
    max_body_bytes: int = Field(1_000_000, ge=1_000, description="Largest request body.")
    body_timeout: float = Field(10.0, gt=0, le=600, description="Time allowed to receive a "
                                "request body, s (408 after it).")
    shutdown_grace: int = Field(10, ge=0, le=3600, description="On SIGTERM/SIGINT: stop "
                                  "accepting, let in-flight requests finish for this long, s, "
                                  "then cancel them (their workers are killed) and exit.")
    retry_after: int = Field(5, ge=1, description="Retry-After (s) sent with 503.")
    fast_clock: bool = Field(True, description="Start worker processes with a coarse "
                             "clock() preloaded (app.fastclock): CasADi's per-call timing "
                             "was a third of a verification's time.")
    warm_up: bool = Field(True, description="Inline mode: build the default shape's solvers "
                          "and plan the default robot before /readyz turns 200 (worker "
                          "processes always do).")
    data_dir: str = Field("scara-insert-data", description="Directory of the batch database "
                          "(SQLite, batches.sqlite3): batches survive restarts in it.")
    dask_scheduler: str | None = Field(
        None, description="tcp://host:port of a Dask scheduler: batch holes run as tasks on "
        "its workers. Unset: on this service's own workers.")
    batch_concurrency: int | None = Field(
        None, ge=1, le=10_000, description="Batch holes in flight at once. Default: on the "
        "pool, one worker fewer than it has (at least 1), so that interactive requests keep a "
        "worker; on Dask, 16 (tasks wait on the scheduler for a free worker).")
    batch_retention: float = Field(7.0, gt=0, le=3650, description="Days a finished or "
                                   "cancelled batch is kept in the database, then deleted "
                                   "(~6.4 kB per planned hole).")
    batch_max_pending: int = Field(20_000, ge=1, le=1_000_000,
                                   description="Holes allowed pending over all batches; a "
                                   "batch that would exceed it gets 503.")
    keep_shapes: bool = Field(
        False, description="Keep the solvers of NLP shapes other than the default built in an "
        "idle worker (up to 4, LRU): faster repeats of such requests, at their memory (up to "
        "~1.5 GB each for 16 x 160). Default: a worker idle for 30 s drops them and holds the "
        "default shape only.")
    announce: bool = Field(False, description="Once ready, plan the default robot and print "
                           "its summary (set by `scara-insert serve`).")


@functools.cache
def get_settings() -> Settings:
    """The process's settings (a FastAPI dependency; tests override it)."""
    return Settings()


def open_address(host: str, port: int) -> str:
    """A URL a person can open for a server bound to ``host``: a wildcard bind (0.0.0.0, ::)
    is not an address to browse to, so it becomes the loopback one."""
    if host in ("", "0.0.0.0"):
        host = "127.0.0.1"
    elif host == "::":
        host = "::1"
    if ":" in host and not host.startswith("["):
        host = f"[{host}]"
    return f"http://{host}:{port}/"
