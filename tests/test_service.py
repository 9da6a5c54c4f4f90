"""The HTTP service: every route, every documented error, the contract, the OpenAPI document."""

from __future__ import annotations

import json
import math
from collections.abc import Iterator
from typing import Any

import pytest
from fastapi.testclient import TestClient
from openapi_spec_validator import validate

from app.main import _with_request_id, create_app
from app.pool import JobTimeout, PoolBusy, PoolNotReady, WorkerCrashed
from app.settings import Settings
from schemas.plan import PlanResponse
from tests.helpers import FakePool

FAST = {"options": {"baselines": False}}


@pytest.fixture(scope="module")
def client() -> Iterator[TestClient]:
    app = create_app(Settings(worker_mode="inline", log_level="warning", cache_size=64))
    with TestClient(app) as c:
        yield c


@pytest.fixture(scope="module")
def full_plan(client: TestClient) -> dict[str, Any]:
    r = client.post("/v1/plans", json={})
    assert r.status_code == 200, r.text
    return r.json()


def test_health_and_ready(client: TestClient) -> None:
    assert client.get("/healthz").json() == {"status": "alive"}
    r = client.get("/readyz")
    assert r.status_code == 200 and r.json() == {"ready": True}


def test_default_plan_contract(full_plan: dict[str, Any]) -> None:
    """Field names exactly as the contract; values consistent; validates against the schema."""
    PlanResponse.model_validate(full_plan)
    assert full_plan["status"] == "optimal"
    assert set(full_plan["trajectory"]) == {"sample_period", "t", "z", "z_velocity",
                                            "z_acceleration"}
    assert {"psi", "peak_contact_force"} <= set(full_plan["predicted"])
    assert {"psi_count", "peak_contact_force", "worst_psi", "force_bound", "passed"} <= set(
        full_plan["verification"])
    cs = full_plan["baselines"]["constant_speed"]
    assert {"velocity", "duration", "peak_contact_force", "reason"} <= set(cs)
    assert "within" in cs["reason"] and "proven below" in cs["reason"]  # its verdict, in words
    syn = full_plan["baselines"]["paper_step_synthesis"]
    assert {"duration", "peak_contact_force", "reason"} <= set(syn)
    # the default's synthesis ends short of Δz_end (its worst-case depth turns back): the
    # response says so instead of leaving every number null without a word
    assert syn["duration"] is None and "turns back" in syn["reason"]
    assert {"name", "iterations", "solve_time", "build_time"} <= set(full_plan["solver"])
    v = full_plan["verification"]
    assert v["passed"] and v["psi_count"] == 72 and v["geometry"] == "edge"
    assert v["integration"] == "adams"  # the default contact is not stiff
    assert v["peak_contact_force"] <= v["force_bound"] == v["force_limit"]
    assert v["bore_force_bound"] <= v["force_bound"]
    tr = full_plan["trajectory"]
    assert tr["sample_period"] == 0.001 and tr["t"][0] == 0 and tr["z"][0] == 0
    assert len(tr["t"]) == math.ceil(full_plan["total_duration"] / 0.001 - 1e-9) + 1
    assert tr["z"][-1] == pytest.approx(0.01) and tr["z_velocity"][-1] == pytest.approx(0.0)
    assert [s["name"] for s in full_plan["stages"]] == ["chamfer", "bore"]
    assert full_plan["stages"][0]["end"] == pytest.approx(full_plan["duration"])
    assert full_plan["stages"][1]["end"] == pytest.approx(full_plan["total_duration"])
    assert full_plan["duration"] < cs["duration"]
    assert full_plan["request_id"]


def test_csv_and_cache(client: TestClient) -> None:
    body = {"options": {"baselines": False, "sample_period": 0.0005}}
    first = client.post("/v1/plans", json=body)
    second = client.post("/v1/plans", json=body)
    assert first.headers["x-cache"] == "miss" and second.headers["x-cache"] == "hit"
    assert first.json()["trajectory"] == second.json()["trajectory"]
    assert first.json()["request_id"] != second.json()["request_id"]
    # the hit is the cached bytes with this request's id spliced in: one id, valid JSON, and
    # otherwise the miss's answer
    members: list[list[str]] = []

    def pairs(kv: list[tuple[str, object]]) -> dict[str, object]:
        members.append([k for k, _ in kv])
        return dict(kv)

    tagged = client.post("/v1/plans", json=body, headers={"X-Request-ID": "cell-7.run:42"})
    answer = json.loads(tagged.content, object_pairs_hook=pairs)
    assert all(len(keys) == len(set(keys)) for keys in members)
    assert answer["request_id"] == tagged.headers["x-request-id"] == "cell-7.run:42"
    assert {k: v for k, v in answer.items() if k != "request_id"} == \
        {k: v for k, v in first.json().items() if k != "request_id"}
    assert _with_request_id(b"{}", "a") == b'{"request_id": "a"}'
    with pytest.raises(ValueError, match="one JSON object"):
        _with_request_id(b"[1]", "a")
    csv = client.post("/v1/plans", json=body, headers={"Accept": "text/csv"})
    assert csv.status_code == 200 and csv.headers["content-type"].startswith("text/csv")
    lines = csv.text.strip().splitlines()
    assert lines[0] == "t,z,z_velocity,z_acceleration"
    assert len(lines) - 1 == len(first.json()["trajectory"]["t"])
    assert float(lines[2].split(",")[0]) == pytest.approx(0.0005)


@pytest.mark.parametrize(
    ("raw", "loc", "error"),
    [
        ('{"part": {"friction": NaN}}', ["part", "friction"], "invalid_request"),
        ('{"limits": {"max_contact_force": Infinity}}', ["limits", "max_contact_force"],
         "invalid_request"),
        ('{"robot": {"link_masses": [1, 2]}}', ["robot", "link_masses"], "invalid_request"),
        ('{"robot": {"joint_stiffness": [1, 2, -3]}}', ["robot", "joint_stiffness", 2],
         "invalid_request"),
        ('{"part": {"chamfer_angle": 45}}', ["part", "chamfer_angle"], "invalid_request"),
        ('{"bogus": 1}', ["bogus"], "invalid_request"),
        ('{"options": {"psi_count": 1000}}', ["options", "psi_count"], "invalid_request"),
        # equal to 8 but not an integer: refused, not read as 8
        ('{"options": {"psi_count": 8.0}}', ["options", "psi_count"], "invalid_request"),
        ('{"options": {"intervals": 4e1}}', ["options", "intervals"], "invalid_request"),
        ('{"options": {"verify_psi_count": true}}', ["options", "verify_psi_count"],
         "invalid_request"),
        ('{"part": {"chamfer_angle": 0.3, "friction": 0.5}}', ["part", "friction"],
         "self_locking_chamfer"),
        ('{"part": {"misalignment": 0.0003}}', ["part", "misalignment"],
         "misalignment_too_large"),
        ('{"robot": {"joint_angles": [0, 0, 0]}}', ["robot", "joint_angles", 1],
         "singular_configuration"),
        ('{"robot": {"link_masses": [0, 0, 0], "link_inertias": [0, 0, 0]}}',
         ["robot", "link_inertias"], "invalid_parameter"),
        ('{"part": {"geometry": "round"}}', ["part", "geometry"], "invalid_request"),
        ('{"part": {"clearance": -1e-6}}', ["part", "clearance"], "invalid_request"),
        ('{"part": {"insertion_depth": 2e-5}}', ["part", "insertion_depth"],
         "invalid_parameter"),
        ('{"options": {"force_tolerance": 0.2}}', ["options", "force_tolerance"],
         "invalid_request"),
    ],
)
def test_documented_422s(client: TestClient, raw: str, loc: list[Any], error: str) -> None:
    r = client.post("/v1/plans", content=raw, headers={"content-type": "application/json"})
    assert r.status_code == 422, r.text
    body = r.json()
    assert body["error"] == error
    assert body["loc"][: len(loc)] == loc
    assert body["message"]


def test_body_too_large(client: TestClient) -> None:
    r = client.post("/v1/plans", content=b"{" + b" " * 2_000_000 + b"}",
                    headers={"content-type": "application/json"})
    assert r.status_code == 413 and r.json()["error"] == "body_too_large"


def test_responses_route(client: TestClient) -> None:
    r = client.post("/v1/responses", json={"psi": [0.0, 0.7853981633974483], "samples": 51})
    assert r.status_code == 200, r.text
    body = r.json()
    assert len(body["t"]) == 51 and len(body["responses"]) == 2
    s45 = body["responses"][1]
    assert {"dx", "dy", "dr", "phi", "dz_compat", "tau"} <= set(s45)
    assert len(s45["tau"]) == 3 and len(s45["tau"][0]) == 51
    assert body["force"] == pytest.approx(35.3553 * (math.sqrt(0.5) * 0.9), rel=1e-4)
    bad = client.post("/v1/responses", json={"psi": [1e9]})
    assert bad.status_code == 422


def test_verifications_route(client: TestClient, full_plan: dict[str, Any]) -> None:
    tr = full_plan["trajectory"]
    ok = client.post("/v1/verifications", json={"profile": {
        "t": tr["t"], "z": tr["z"], "z_velocity": tr["z_velocity"],
        "z_acceleration": tr["z_acceleration"]}})
    assert ok.status_code == 200, ok.text
    assert ok.json()["passed"]
    assert ok.json()["peak_contact_force"] == pytest.approx(
        full_plan["verification"]["peak_contact_force"], rel=1e-6)
    # today's motion: 5 mm/s constant speed through the chamfer, seated 0.1 mm deep
    fast = client.post("/v1/verifications", json={
        "part": {"insertion_depth": 1e-4},
        "profile": {"t": [0.0, 0.01, 0.02], "z": [0.0, 5e-5, 1e-4],
                    "z_velocity": [0.005, 0.005, 0.0]}})
    assert fast.status_code == 200 and not fast.json()["passed"]
    assert fast.json()["peak_contact_force"] > 35.36 and fast.json()["reached_depth"]
    assert "exceeds" in fast.json()["reason"]
    short = client.post("/v1/verifications", json={"profile": {"t": [0, 1], "z": [0]}})
    assert short.status_code == 422 and short.json()["error"] == "invalid_request"
    late = client.post("/v1/verifications", json={"profile": {"t": [0.1, 1], "z": [0, 1e-4]}})
    assert late.status_code == 422
    assert late.json()["error"] == "invalid_parameter"
    assert late.json()["loc"] == ["profile", "t"]


def test_presets_and_metrics(client: TestClient) -> None:
    presets = client.get("/v1/presets").json()
    assert presets["ibm7545"]["joint_stiffness"] == [2.0e4, 1.0e4, 150.0]
    client.post("/v1/plans", json=FAST)
    text = client.get("/metrics").text
    for name in ("scara_requests_total", "scara_request_seconds_bucket", "scara_solve_seconds",
                 "scara_cache_hits_total", "scara_queue_depth", "scara_ready"):
        assert name in text
    assert 'route="/v1/plans",status="200"' in text


def test_openapi_document_validates_and_describes_every_field(client: TestClient) -> None:
    doc = client.get("/openapi.json").json()
    validate(doc)
    ours = {"PlanRequest", "RobotIn", "PartIn", "LimitsIn", "OptionsIn", "PlanResponse",
            "Trajectory", "Predicted", "VerificationOut", "BaselinesOut", "ConstantSpeedOut",
            "StepSynthesisOut", "SolverOut", "ErrorOut", "ResponseRequest", "ResponsesOut",
            "ResponseSeries", "VerificationRequest", "VerificationResult", "ProfileIn"}
    schemas = doc["components"]["schemas"]
    missing = [f"{name}.{field}" for name in ours & set(schemas)
               for field, spec in schemas[name].get("properties", {}).items()
               if "description" not in spec and "$ref" not in spec]
    assert not missing, missing
    assert ours - {"ResponseSeries"} <= set(schemas)
    plans = doc["paths"]["/v1/plans"]["post"]
    assert {"422", "503", "504"} <= set(plans["responses"])
    assert client.get("/docs").status_code == 200 and client.get("/redoc").status_code == 200


def test_token_is_required_when_set() -> None:
    app = create_app(Settings(worker_mode="inline", token="s3cret", log_level="warning"),
                     pool=FakePool(result={"ok": 1}))
    with TestClient(app) as c:
        assert c.get("/v1/presets").status_code == 401
        assert c.get("/v1/presets", headers={"Authorization": "Bearer nope"}).status_code == 401
        assert c.get("/v1/presets", headers={"Authorization": "Bearer s3cret"}).status_code == 200
        assert c.get("/healthz").status_code == 200  # probes stay open


@pytest.mark.parametrize(
    ("exc", "status", "error"),
    [(PoolNotReady("building"), 503, "not_ready"), (PoolBusy("full"), 503, "busy"),
     (WorkerCrashed("died"), 503, "worker_crashed"), (JobTimeout("slow"), 504, "timeout")],
)
def test_pool_failures_are_documented_responses(exc: Exception, status: int,
                                                 error: str) -> None:
    app = create_app(Settings(worker_mode="inline", log_level="warning"), pool=FakePool(exc=exc))
    with TestClient(app) as c:
        r = c.post("/v1/plans", json=FAST)
        assert r.status_code == status and r.json()["error"] == error
        if status == 503:
            assert int(r.headers["retry-after"]) > 0


def test_not_ready_service_answers_503_at_once() -> None:
    app = create_app(Settings(worker_mode="inline", log_level="warning"),
                     pool=FakePool(ready=False))
    with TestClient(app) as c:
        assert c.get("/readyz").status_code == 503
        assert c.get("/healthz").status_code == 200


def test_solver_failures_never_leak_tracebacks() -> None:
    boom = {"error": "internal_error", "message": "ZeroDivisionError: x", "loc": []}
    app = create_app(Settings(worker_mode="inline", log_level="warning"), pool=FakePool(
        result=boom))
    with TestClient(app) as c:
        r = c.post("/v1/plans", json=FAST)
        assert r.status_code == 500 and r.json()["error"] == "internal_error"
        assert "Traceback" not in json.dumps(r.json())


def test_the_servo_method_is_served_and_validates(client: TestClient) -> None:
    """options.method "servo" plans on the servo samples (solver.servo) and says so."""
    r = client.post("/v1/plans", json={"options": {"method": "servo", "baselines": False}})
    assert r.status_code == 200, r.text
    body = r.json()
    PlanResponse.model_validate(body)
    assert body["status"] == "optimal"
    assert body["solver"]["name"].startswith("servo")
    # its 16 planning directions and any the loop exchanged in where the verifier found worse
    assert len(body["predicted"]["psi"]) >= 16
    assert len(body["predicted"]["peak_contact_force"]) == len(body["predicted"]["psi"])
    assert body["verification"]["passed"]
    bad = client.post("/v1/plans", json={"options": {"method": "servos"}})
    assert bad.status_code == 422 and "method" in bad.text


def test_the_default_worker_count_is_within_its_own_bound(monkeypatch: pytest.MonkeyPatch
                                                          ) -> None:
    """One worker per core, at most 64 (the field's bound): on a 128-core machine the service
    used to refuse its own default at start-up."""
    import os

    monkeypatch.delenv("SCARA_INSERT_WORKERS", raising=False)
    monkeypatch.setattr(os, "cpu_count", lambda: 128)
    assert Settings().workers == 64
    monkeypatch.setattr(os, "cpu_count", lambda: None)
    assert Settings().workers == 1
