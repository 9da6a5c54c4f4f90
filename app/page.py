"""The planner page: ``GET /`` and its static files under ``/planner/``.

The page (``app/static/planner``) is plain HTML, CSS and JavaScript with plotly.js vendored
beside it (MIT, see ``vendor/README.md``): nothing to build, nothing fetched from elsewhere.
It builds its form from the service's ``/openapi.json``, reads the robot presets from
``/v1/presets`` and posts to ``/v1/plans`` like any client (with the bearer token the user
pastes, when the service requires one). Nothing here is under ``/v1``, so the page itself
needs no token; what it shows comes from the API.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

from fastapi import APIRouter, FastAPI
from fastapi.responses import FileResponse
from fastapi.staticfiles import StaticFiles

from solver.params import Chamfer, Limits

STATIC = Path(__file__).resolve().parent / "static" / "planner"

router = APIRouter(include_in_schema=False)


@router.get("/")
async def planner_page() -> FileResponse:
    """The planner page."""
    return FileResponse(STATIC / "index.html", media_type="text/html; charset=utf-8",
                        headers={"Cache-Control": "no-cache"})


@router.get("/planner/defaults.json")
async def planner_defaults() -> dict[str, dict[str, Any]]:
    """The values a plan request's empty ``part`` and ``limits`` fields take (the form's grey
    placeholders); the robot's come from ``GET /v1/presets``."""
    return {"part": dataclasses.asdict(Chamfer()), "limits": dataclasses.asdict(Limits())}


def install(app: FastAPI) -> None:
    """Serve the page at ``/`` and its files at ``/planner/`` (one call in app.main)."""
    app.include_router(router)
    app.mount("/planner", StaticFiles(directory=STATIC), name="planner")
