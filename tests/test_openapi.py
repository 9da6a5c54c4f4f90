"""Issue 10 item 5: the published contract (OpenAPI) is standard, complete and true."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import pytest
from fastapi.testclient import TestClient
from openapi_spec_validator import validate

from app.main import ErrorOut, create_app
from app.settings import Settings
from schemas.plan import PlanResponse
from tests.test_hardening import FakePool

NON_STANDARD = {"ge", "le", "gt", "lt"}
REQUEST_MODELS = ("RobotIn", "PartIn", "LimitsIn", "OptionsIn", "PlanRequest",
                  "ResponseRequest", "ProfileIn", "VerificationRequest")


def _doc(**settings: Any) -> dict[str, Any]:
    base: dict[str, Any] = {"worker_mode": "inline", "log_level": "warning", "warm_up": False}
    app = create_app(Settings(**(base | settings)), pool=FakePool())
    with TestClient(app) as c:
        return dict(c.get("/openapi.json").json())


def _walk(node: Any, path: str = "") -> Iterator[tuple[str, dict[str, Any]]]:
    if isinstance(node, dict):
        yield path, node
        for k, v in node.items():
            yield from _walk(v, f"{path}/{k}")
    elif isinstance(node, list):
        for i, v in enumerate(node):
            yield from _walk(v, f"{path}/{i}")


def test_bounds_use_standard_keywords_only() -> None:
    doc = _doc()
    validate(doc)
    bad = [f"{p}.{k}" for p, node in _walk(doc["components"]["schemas"])
           for k in NON_STANDARD & set(node) if "/properties/" in p or "/items" in p
           or "prefixItems" in p]
    assert not bad, bad


def test_every_request_number_publishes_its_bounds() -> None:
    schemas = _doc()["components"]["schemas"]
    unbounded = []
    for name in REQUEST_MODELS:
        for path, node in _walk(schemas[name], name):
            if node.get("type") in ("number", "integer") and "enum" not in node and \
                    "const" not in node:
                low = {"minimum", "exclusiveMinimum"} & set(node)
                high = {"maximum", "exclusiveMaximum"} & set(node)
                if not (low and high):
                    unbounded.append(path)
    assert not unbounded, unbounded
    chamfer = schemas["PartIn"]["properties"]["chamfer_angle"]["anyOf"][0]
    assert chamfer["exclusiveMaximum"] < 2.0  # {"chamfer_angle": 2.0} is invalid as published


def test_bearer_security_scheme_on_v1() -> None:
    doc = _doc(token="s3cret")
    scheme = doc["components"]["securitySchemes"]["bearer"]
    assert scheme["type"] == "http" and scheme["scheme"] == "bearer"
    for path, ops in doc["paths"].items():
        for op in ops.values():
            assert (op.get("security") == [{"bearer": []}]) == path.startswith("/v1"), path
    open_doc = _doc()
    assert "securitySchemes" not in open_doc.get("components", {})


def test_plan_body_is_a_required_object_with_example_empty() -> None:
    doc = _doc()
    body = doc["paths"]["/v1/plans"]["post"]["requestBody"]
    assert body["required"] is True
    media = body["content"]["application/json"]
    assert media["schema"] == {"$ref": "#/components/schemas/PlanRequest"}
    examples = media["examples"]
    assert next(iter(examples.values()))["value"] == {}


def test_examples_are_real() -> None:
    doc = _doc()
    post = doc["paths"]["/v1/plans"]["post"]["responses"]
    plan = post["200"]["content"]["application/json"]["example"]
    p = PlanResponse.model_validate(plan)
    assert p.status == "optimal" and p.verification.passed
    assert p.verification.peak_contact_force <= p.verification.force_limit
    codes = {"400": "malformed_json", "401": "unauthorized", "408": "body_timeout",
             "413": "body_too_large", "422": "invalid_request", "503": "busy", "504": "timeout"}
    for status, error in codes.items():
        media = post[status]["content"]["application/json"]
        found = [e["value"] for e in media.get("examples", {}).values()]
        assert found, status
        for example in found:
            ErrorOut.model_validate(example)
        assert error in {e["error"] for e in found}, (status, found)


@pytest.mark.parametrize("route", ["/v1/responses", "/v1/verifications"])
def test_other_bodies_have_examples(route: str) -> None:
    media = _doc()["paths"][route]["post"]["requestBody"]["content"]["application/json"]
    assert media.get("examples") or media["schema"].get("examples")
