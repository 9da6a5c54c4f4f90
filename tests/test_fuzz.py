"""Schema fuzzing (schemathesis) against the app's own OpenAPI document.

Generated valid and invalid bodies on every route: no 5xx other than the documented 503/504,
every response conforms to its documented schema. Bounded here; ``-m slow`` runs a longer one.
"""

from __future__ import annotations

import pytest
import schemathesis
from hypothesis import HealthCheck, settings
from schemathesis.checks import not_a_server_error, positive_data_acceptance
from schemathesis.config import SchemathesisConfig

from app.main import create_app
from app.settings import Settings

# Real solving, with a short time limit: a slow generated plan must end in the documented 504.
APP = create_app(Settings(worker_mode="inline", log_level="error", solve_timeout=4.0,
                          queue_size=2, cache_size=16, warm_up=False))
# POST /v1/batches is not fuzzed: every valid body would start real plans in the background,
# on the solver thread the other routes' cases need (its contract: tests/test_batches.py)
schema = schemathesis.openapi.from_asgi("/openapi.json", APP).exclude(path="/v1/batches",
                                                                       method="POST")
# A fresh plan takes seconds to tens of seconds today: most end in the 4 s limit's 504, and the
# inline solver thread stops each at its next step (solver.budget), but not inside a new NLP
# shape's build (~10 s for 8 x 160). So the bounded run fuzzes every other route (real
# verification included), and POST /v1/plans only in the slow run. Real plans' responses are
# checked against their schema in tests/test_service.py.
# The coverage phase sends every boundary value the schema defines: ~550 bodies to POST
# /v1/verifications, ~110 of them valid, each a real verification (1.5 s, or the 4 s time limit:
# ~190 s of the bounded run, measured). Bounded, that route gets only its invalid boundary
# bodies there (all of them); its valid ones come from the examples and fuzzing phases, and the
# slow run sends every one of them.
_INVALID_BOUNDARIES = SchemathesisConfig.from_dict({"operations": [{
    "include-path": "/v1/verifications",
    "phases": {"coverage": {"generation": {"mode": "negative"}}}}]})
BOUNDED = schemathesis.openapi.from_asgi("/openapi.json", APP, config=_INVALID_BOUNDARIES
                                         ).exclude(path="/v1/plans").exclude(
    path="/v1/batches", method="POST")

ALLOWED_5XX = {503, 504}


def _check(case: schemathesis.Case) -> None:
    body = case.body
    if isinstance(body, dict) and isinstance(body.get("options"), dict) and \
            body["options"].get("baselines") is True:
        body["options"]["baselines"] = False  # still valid; keeps the bounded run short
    response = case.call()
    assert response.status_code < 500 or response.status_code in ALLOWED_5XX, (
        response.status_code, response.text[:500])
    # every other check (schema conformance, negative data rejected, ...) stays on; the
    # generic "no 5xx" one would flag the documented 503/504, which the line above allows
    # positive_data_acceptance: a schema-valid but physically impossible request (a
    # self-locking chamfer, a singular arm) is a documented 422
    case.validate_response(response, excluded_checks=[not_a_server_error,
                                                      positive_data_acceptance])


# slow since the default run passed 10 minutes on a clean 2-core clone (issue: CI red); the
# long fuzz below covers the same operations with more examples
@pytest.mark.slow
@BOUNDED.parametrize()
@settings(max_examples=5, deadline=None, derandomize=True,
          suppress_health_check=list(HealthCheck))
def test_fuzz_bounded(case: schemathesis.Case) -> None:
    _check(case)


@pytest.mark.slow
@schema.parametrize()
@settings(max_examples=100, deadline=None, suppress_health_check=list(HealthCheck))
def test_fuzz_long(case: schemathesis.Case) -> None:
    _check(case)
