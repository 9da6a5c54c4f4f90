"""The planner page at GET /, in a real browser against a live server.

Headless Chromium (Debian's ``chromium``) driven by Playwright for Python; ``.ci/run`` installs
both. Without them the browser tests are skipped on a developer's machine and fail under CI
(CI=true), so that a missing install step cannot pass unseen.

The server is the real one (uvicorn, one worker process) with a bearer token, so that the page's
token field is exercised too. The default plan is solved once by the fixture (tens of seconds to
minutes on two busy cores); the page's own request for it is then answered from the cache.
Screenshots go to ``out/screenshots`` (or ``$SCARA_INSERT_SCREENSHOT_DIR``).
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
import urllib.parse
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from tests.helpers import free_port, wait_ready

ROOT = Path(__file__).resolve().parents[1]
STATIC = ROOT / "app" / "static" / "planner"
CHROMIUM = os.environ.get("SCARA_INSERT_CHROMIUM", "/usr/bin/chromium")
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
                 "--no-first-run", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync"]
TOKEN = "page-test-token"
PORTS = range(8620, 8630)
SOLVE_SECONDS = 900  # a cold default plan with its baselines on two shared cores


def _port() -> int:
    port = free_port(PORTS)
    if port is None:
        pytest.fail(f"no free port in {PORTS.start}-{PORTS.stop - 1}")
    return port


def _shots() -> Path:
    out = Path(os.environ.get("SCARA_INSERT_SCREENSHOT_DIR", ROOT / "out" / "screenshots"))
    out.mkdir(parents=True, exist_ok=True)
    return out


@pytest.fixture(scope="module")
def live() -> Iterator[dict[str, Any]]:
    """A live server with a token, ready, with the default plan solved (and so cached)."""
    port = _port()
    env = {**os.environ, "SCARA_INSERT_WORKERS": "1", "SCARA_INSERT_WORKER_MODE": "process",
           "SCARA_INSERT_LOG_LEVEL": "warning", "SCARA_INSERT_TOKEN": TOKEN,
           "SCARA_INSERT_SOLVE_TIMEOUT": str(SOLVE_SECONDS)}
    proc = subprocess.Popen(
        [sys.executable, "-m", "uvicorn", "--factory", "app.main:app_factory",
         "--host", "127.0.0.1", "--port", str(port), "--log-level", "warning"],
        cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    url = f"http://127.0.0.1:{port}"
    try:
        wait_ready(url, proc, SOLVE_SECONDS)
        t0 = time.monotonic()
        r = httpx.post(f"{url}/v1/plans", json={}, timeout=SOLVE_SECONDS,
                       headers={"Authorization": f"Bearer {TOKEN}"})
        assert r.status_code == 200, r.text
        yield {"url": url, "plan": r.json(), "solve_seconds": time.monotonic() - t0}
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()


def test_page_and_its_files_need_nothing_from_elsewhere() -> None:
    """No CDN, no web fonts: every URL the page's own files name is on the service."""
    for path in STATIC.glob("*.*"):
        text = path.read_text(encoding="utf-8")
        assert not re.search(r"(https?:)?//[a-z0-9.-]+\.[a-z]{2,}/", text, re.I), path.name
        assert "@import" not in text and "@font-face" not in text, path.name
    html = (STATIC / "index.html").read_text(encoding="utf-8")
    for ref in re.findall(r'(?:src|href)="([^"]+)"', html):
        assert ref.startswith("/"), ref
        if ref.startswith("/planner/"):
            assert (STATIC / ref.removeprefix("/planner/")).is_file(), ref
    assert (STATIC / "vendor" / "LICENSE-plotly.js.txt").read_text().startswith("MIT License")
    # the Plan button is live only once the script has wired the form (a click in the first
    # moments after load sent nothing, seen in a real browser); the browser test sees it enabled
    assert re.search(r'<button[^>]*id="plan-button"[^>]*\bdisabled\b', html)


def test_plot_fields_of_the_default_plan(live: dict[str, Any]) -> None:
    """The response's plots are the verifier's own numbers, consistent with its summary."""
    plan = live["plan"]
    v, p = plan["verification"], plan["plots"]
    peaks = p["verified_peaks"]
    assert len(peaks["psi"]) == len(peaks["peak_contact_force"]) == v["psi_count"]
    every = peaks["peak_contact_force"] + peaks["refined_peak_contact_force"]
    assert max(every) == pytest.approx(v["peak_contact_force"], rel=1e-12)
    h = p["contact_history"]
    worst = h["worst"]
    assert worst["psi"] == v["worst_psi"]
    assert len(worst["normal_force"]) == len(h["t"]) == len(worst["deflection_x"])
    # up to the bore's entry the sampled force reaches the reported peak (which a parabola
    # refines between samples); the bore window after it stays under the bore's bound
    t, force = np.array(h["t"]), np.array(worst["normal_force"])
    entry = t <= v["bore_entry_time"]
    assert 0.99 * v["peak_contact_force"] <= force[entry].max() \
        <= v["peak_contact_force"] * (1 + 1e-5)
    assert 0.0 < force[~entry].max() <= v["bore_force_bound"]
    assert [c["psi"] for c in h["planning"]] == pytest.approx(plan["predicted"]["psi"])
    assert all(max(c["normal_force"]) <= v["force_limit"] * (1 + 1e-5) for c in h["planning"])
    # edge law: the chamfer's top edge is the circle of radius e about the hole axis e·u,
    # and the path starts at d = 0, on it
    o = p["hole_outline"]
    ax, ay = o["hole_axis"]
    e = (ax**2 + ay**2) ** 0.5
    radii = [((x - ax) ** 2 + (y - ay) ** 2) ** 0.5
             for x, y in zip(o["chamfer_top"]["x"], o["chamfer_top"]["y"], strict=True)]
    assert e == pytest.approx(5e-5, rel=1e-5) and radii == pytest.approx([e] * len(radii),
                                                                         rel=1e-4)
    bt = p["baseline_trajectories"]
    cs = bt["constant_speed"]
    assert cs is not None and cs["z"][0] == 0.0
    assert cs["z"][-1] == pytest.approx(plan["trajectory"]["z"][-1], rel=1e-6)  # both seated
    assert max(cs["z_velocity"]) == pytest.approx(0.05, rel=1e-6)  # the bore run at v_max


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        if os.environ.get("CI"):
            pytest.fail("playwright is not installed (.ci/run installs it)")
        pytest.skip("playwright not installed (pip install -e '.[test]')")
    if not Path(CHROMIUM).exists():
        if os.environ.get("CI"):
            pytest.fail(f"{CHROMIUM} is missing (.ci/run installs Debian's chromium)")
        pytest.skip(f"no {CHROMIUM} (apt-get install chromium)")
    with sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        yield b
        b.close()


def test_page_plans_the_default_and_shows_field_errors(live: dict[str, Any], browser: Any
                                                       ) -> None:
    url, plan = live["url"], live["plan"]
    page = browser.new_page(viewport={"width": 1400, "height": 1000})
    outside: list[str] = []
    errors: list[str] = []

    def route(r: Any) -> None:
        if r.request.url.startswith(url):
            r.continue_()
        else:  # offline: anything elsewhere is refused, and recorded
            outside.append(r.request.url)
            r.abort()

    page.route("**/*", route)
    page.on("pageerror", lambda exc: errors.append(str(exc)))
    t0 = time.monotonic()
    page.goto(f"{url}/")
    page.wait_for_selector("body[data-ready='1']", timeout=30_000)
    # the form is built from the served OpenAPI document: its bounds and descriptions
    doc = httpx.get(f"{url}/openapi.json").json()
    part = doc["components"]["schemas"]["PartIn"]["properties"]
    assert page.text_content("[data-loc='part.friction'] .doc") == part["friction"]["description"]
    options = doc["components"]["schemas"]["OptionsIn"]["properties"]
    shown = page.eval_on_selector_all("select[data-loc='options.psi_count'] option",
                                      "els => els.map(e => e.value)")
    assert shown == ["", *map(str, options["psi_count"]["enum"])]  # (default), then the set
    # a number chosen from a select is sent as a number (the API refuses "16")
    page.select_option("select[data-loc='options.psi_count']", "16")
    assert '"psi_count":16}' in page.text_content("#request-preview")
    page.select_option("select[data-loc='options.psi_count']", "")
    assert page.text_content("#request-preview") == "POST /v1/plans {}"
    assert page.text_content("[data-loc='part.chamfer_angle'] .bounds") == \
        "bounds (0, 1.5707963267948966) or empty"
    # /v1 wants the token: the page says so, then works with it
    page.wait_for_selector("#error:not([hidden])")
    assert "401" in page.text_content("#error") and "token" in page.text_content("#error")
    page.fill("#token", TOKEN)
    page.dispatch_event("#token", "change")
    page.wait_for_function("document.getElementById('f-robot-link_lengths-0').placeholder "
                           "=== '0.4'")
    assert page.is_hidden("#error")

    assert page.is_enabled("#plan-button")  # wired by now (it starts disabled)
    page.click("#plan-button")
    page.wait_for_selector("body[data-planned]", timeout=SOLVE_SECONDS * 1000)
    for plot in ("plot-z", "plot-force", "plot-polar", "plot-path"):
        page.wait_for_selector(f"#{plot} .main-svg", timeout=30_000)
    shown = json.loads(page.evaluate("() => state.lastText"))
    assert {k: v for k, v in shown.items() if k != "request_id"} == \
        {k: v for k, v in plan.items() if k != "request_id"}
    assert page.text_content("#cache") == "hit"  # the page sent exactly {}: the same request
    duration = plan["duration"]
    assert page.text_content("#duration") == f"{duration * 1e3:.3f} ms"
    assert float(page.get_attribute("#duration", "data-value")) == duration
    assert page.text_content("#peak") == f"{plan['verification']['peak_contact_force']:.2f} N"
    assert page.text_content("#status") == plan["status"] == "optimal"
    # the plots carry the plan's numbers
    traces = page.evaluate("""() => Object.fromEntries(['plot-z', 'plot-force', 'plot-polar',
        'plot-path'].map(id => [id, document.getElementById(id).data.map(
        t => ({name: t.name, n: (t.y || t.r || []).length,
               max: Math.max(...(t.y || t.r || []))}))]))""")
    z = [t for t in traces["plot-z"] if t["name"].startswith("this plan")]
    assert len(z) == 3 and all(t["n"] == len(plan["trajectory"]["t"]) for t in z)
    assert any(t["name"] == "best constant speed" for t in traces["plot-z"])
    worst = [t for t in traces["plot-force"] if t["name"].startswith("worst")]
    assert worst and worst[0]["max"] == max(plan["plots"]["contact_history"]["worst"]
                                            ["normal_force"])
    star = [t for t in traces["plot-polar"] if t["name"].startswith("worst")]
    assert star and star[0]["max"] == plan["verification"]["peak_contact_force"]
    assert any(t["name"].startswith("peg axis") for t in traces["plot-path"])
    shots = _shots()
    page.screenshot(path=str(shots / "planner-default.png"), full_page=True)

    with page.expect_download() as dl:
        page.click("#download-csv")
    csv = Path(dl.value.path()).read_text().splitlines()
    assert csv[0] == "t,z,z_velocity,z_acceleration"
    assert len(csv) == 1 + len(plan["trajectory"]["t"])

    # a bad value: the API's own field error, at the field
    page.fill("#f-part-chamfer_angle", "2")
    page.click("#plan-button")
    page.wait_for_selector("#error:not([hidden])", timeout=60_000)
    api = httpx.post(f"{url}/v1/plans", json={"part": {"chamfer_angle": 2}},
                     headers={"Authorization": f"Bearer {TOKEN}"}, timeout=60).json()
    msg = api["detail"][0]["msg"]
    assert api["detail"][0]["loc"] == ["part", "chamfer_angle"]
    assert f"part.chamfer_angle: {msg}" in page.text_content("#error")
    field = "[data-loc='part.chamfer_angle'] .field-error"
    assert page.is_visible(field) and page.text_content(field) == msg
    assert "invalid" in page.get_attribute("#f-part-chamfer_angle", "class")
    assert page.is_visible("#stale")  # the plan still shown is marked as the last good one
    # the banner (top right) and the field (left, in part) in one picture
    bottom = page.evaluate("() => document.querySelector(\"[data-loc='part.chamfer_angle']\")"
                           ".getBoundingClientRect().bottom + window.scrollY")
    page.screenshot(path=str(shots / "planner-error.png"), full_page=True,
                    clip={"x": 0, "y": 0, "width": 1400, "height": bottom + 40})

    # the request is shareable: the address holds it, and opening it fills the form
    link = page.url
    assert json.loads(urllib.parse.unquote(link.split("#request=", 1)[1])) == \
        {"part": {"chamfer_angle": 2}}
    other = browser.new_page()
    other.route("**/*", route)
    other.goto(link)
    other.wait_for_selector("body[data-ready='1']", timeout=30_000)
    assert other.input_value("#f-part-chamfer_angle") == "2"
    other.close()

    # a preset the select does not list (a shared link): sent as given, the API's 422 shown
    # at the select; it was dropped, the address rewritten to {} and the default plan shown
    page.goto(f"{url}/#request=" + urllib.parse.quote('{"robot":{"preset":"nosuch"}}'))
    page.reload()
    page.wait_for_selector("body[data-ready='1']", timeout=30_000)
    assert json.loads(page.text_content("#request-preview").split(" ", 2)[2]) == \
        {"robot": {"preset": "nosuch"}}
    page.click("#plan-button")
    page.wait_for_selector("#preset-error:not([hidden])", timeout=60_000)
    api = httpx.post(f"{url}/v1/plans", json={"robot": {"preset": "nosuch"}},
                     headers={"Authorization": f"Bearer {TOKEN}"}, timeout=60)
    assert api.status_code == 422
    detail = api.json()["detail"][0]
    assert detail["loc"] == ["robot", "preset"]
    assert page.text_content("#preset-error") == detail["msg"]
    assert "invalid" in page.get_attribute("#preset", "class")
    assert "robot.preset" in page.text_content("#error")
    assert "nosuch" in urllib.parse.unquote(page.url)
    # choosing a preset replaces it
    page.select_option("#preset", "ibm7545")
    assert page.text_content("#request-preview") == "POST /v1/plans {}"

    assert not outside, outside
    assert not errors, errors
    page.close()
    print(f"\nbrowser part {time.monotonic() - t0:.1f} s; the fixture's cold default plan "
          f"{live['solve_seconds']:.1f} s")



@pytest.mark.parametrize(("host", "url"), [
    ("0.0.0.0", "http://127.0.0.1:8000/"), ("::", "http://[::1]:8000/"),
    ("127.0.0.1", "http://127.0.0.1:8000/"), ("cell-pc", "http://cell-pc:8000/"),
    ("fe80::1", "http://[fe80::1]:8000/")])
def test_serve_prints_an_address_one_can_open(host: str, url: str) -> None:
    from app.settings import open_address

    assert open_address(host, 8000) == url


@pytest.mark.parametrize("geometry", ["edge", "paper"])
def test_hole_outline_is_where_the_law_puts_the_chamfer_and_the_bore(geometry: str) -> None:
    """The outline's curves are ρ = e and ρ = c of the solver's own law (solver.geometry)."""
    import numpy as np

    from app.convert import _outline
    from solver.geometry import offset
    from solver.params import Chamfer

    part = Chamfer(geometry=geometry)
    psi = 1.1
    o = _outline(part, psi, reach=4 * part.misalignment)
    for curve, rho in ((o.chamfer_top, part.misalignment), (o.bore, part.clearance)):
        got, _, _ = offset(np.array(curve.x), np.array(curve.y), psi, part.misalignment,
                           part.radius, geometry)
        assert got == pytest.approx(np.full(len(curve.x), rho), rel=1e-4, abs=1e-10)
    axis, _, _ = offset(o.hole_axis[0], o.hole_axis[1], psi, part.misalignment, part.radius,
                        geometry)
    assert abs(float(axis)) < 1e-10


def test_page_maps_the_workspace_and_opens_a_cell(live: dict[str, Any], browser: Any) -> None:
    """The batch view: a 3 x 3 grid of a part that does not touch (each hole in ~0.1 s), drawn
    as heat maps with the unreachable cells marked; a real click on a cell opens its plan."""
    page = browser.new_page(viewport={"width": 1500, "height": 1100})
    page.goto(f"{live['url']}/")
    page.fill("#token", TOKEN)
    page.dispatch_event("#token", "change")
    page.wait_for_function("(document.getElementById('f-robot-link_lengths-0') || {})"
                           ".placeholder === '0.4'")
    assert page.is_enabled("#map-button")
    page.fill("#f-part-misalignment", "0.0001")
    page.fill("#f-part-clearance", "0.0002")
    page.uncheck("#f-options-baselines")
    for axis in "xy":
        page.fill(f"#map-{axis}0", "-0.6")
        page.fill(f"#map-{axis}1", "0.6")
        page.fill(f"#map-n{axis}", "3")
    page.click("#map-button")
    page.wait_for_selector("body[data-mapped]", timeout=180_000)
    assert page.text_content("#map-progress-text") == "done: 9/9 holes, 5 with an error"
    # corners (r = 0.85 m) and the base axis are outside the annulus (150.8-649.8 mm)
    z = page.evaluate("() => document.getElementById('map-T').data[0].z")
    planned = [(j, i) for j, line in enumerate(z) for i, v in enumerate(line) if v is not None]
    assert planned == [(0, 1), (1, 0), (1, 2), (2, 1)]
    assert page.evaluate("() => document.getElementById('map-T').data[1].x.length") == 5
    page.screenshot(path=str(_shots() / "workspace-map.png"), full_page=True)
    # a real mouse click on the cell at (0.6, 0) m, hole k = 1 * 3 + 2
    x, y = page.evaluate("""() => { const L = document.getElementById('map-T')._fullLayout;
        return [L.xaxis.l2p(0.6) + L.xaxis._offset, L.yaxis.l2p(0.0) + L.yaxis._offset]; }""")
    page.locator("#map-T").scroll_into_view_if_needed()
    box = page.locator("#map-T").bounding_box()  # in the viewport, as the mouse is
    page.mouse.click(box["x"] + x, box["y"] + y)
    page.wait_for_function("(document.body.dataset.planned || '').endsWith('/5')",
                           timeout=30_000)
    assert page.text_content("#status") == "optimal"
    assert page.text_content("#hole") == "(0.6, 0) m"
    page.close()
