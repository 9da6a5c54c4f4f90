/* scara-insert planner page. Plain browser JavaScript, no build step; plots by plotly.js
 * (vendored, MIT). The form is built from the service's own OpenAPI document, so its fields,
 * descriptions (with units) and bounds are the API's. Nothing is fetched from elsewhere. */
"use strict";

const SECTIONS = ["robot", "part", "limits", "options"];
const TOKEN_KEY = "scara-insert-token";
const COLORS = { plan: "#1f5fbf", constant: "#d9730d", paper: "#8e44ad", safe: "#2e9e5b",
  bound: "#b42318", planning: "#98a2b3", worst: "#1f5fbf" };
const PLOT_CONFIG = { displaylogo: false, responsive: true,
  modeBarButtonsToRemove: ["lasso2d", "select2d"] };

const state = {
  doc: null, // /openapi.json
  presets: {}, // GET /v1/presets
  defaults: {}, // GET /planner/defaults.json: part and limits defaults
  fields: [], // {section, name, spec, inputs: [...], container}
  extra: {}, // fields of a loaded request the form does not know (sent as they are)
  lastRequest: null, lastText: null, lastResponse: null,
  controller: null, // AbortController of the running plan
};

const $ = (id) => document.getElementById(id);

function el(tag, attrs = {}, ...children) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) {
    if (k === "class") e.className = v;
    else if (k === "text") e.textContent = v;
    else if (k.startsWith("data-")) e.setAttribute(k, v);
    else e[k] = v;
  }
  for (const c of children) e.append(c);
  return e;
}

// ---------------------------------------------------------------------------------------------
// HTTP

function authHeaders() {
  const token = $("token").value.trim();
  return token ? { Authorization: `Bearer ${token}` } : {};
}

async function api(method, path, body, accept = "application/json", signal = undefined) {
  const headers = { Accept: accept, ...authHeaders() };
  const init = { method, headers, signal };
  if (body !== undefined) {
    headers["Content-Type"] = "application/json";
    init.body = JSON.stringify(body);
  }
  const res = await fetch(path, init);
  const text = await res.text();
  let json = null;
  try { json = JSON.parse(text); } catch (_) { /* CSV, or not JSON */ }
  return { res, text, json };
}

// ---------------------------------------------------------------------------------------------
// The OpenAPI document -> field specs

function deref(s) {
  while (s && (s.$ref || (s.allOf && s.allOf.length === 1))) {
    s = s.$ref ? state.doc.components.schemas[s.$ref.split("/").pop()] : s.allOf[0];
  }
  return s;
}

function schemaNamed(name) {
  const all = state.doc.components.schemas;
  return all[name] || all[`${name}-Input`];
}

/** {kind, nullable, items, options, default, description, examples} of one property. */
function fieldSpec(prop) {
  let p = deref(prop);
  let nullable = false;
  if (p.anyOf) {
    const alts = p.anyOf.map(deref).filter((a) => a.type !== "null");
    nullable = alts.length < p.anyOf.length;
    p = { ...alts[0], description: prop.description, default: prop.default,
      examples: prop.examples, title: prop.title };
  }
  // JSON Schema's keywords, or pydantic's ge/le/gt/lt where it leaves those in (annotated
  // number types inside an anyOf)
  const bounds = (q) => ({ minimum: q.minimum ?? q.ge, maximum: q.maximum ?? q.le,
    exclusiveMinimum: q.exclusiveMinimum ?? q.gt, exclusiveMaximum: q.exclusiveMaximum ?? q.lt,
    integer: q.type === "integer" });
  const spec = { nullable, description: prop.description || p.description || "",
    default: prop.default !== undefined ? prop.default : p.default,
    examples: prop.examples || p.examples };
  if (p.type === "array") {
    const items = p.prefixItems || Array(p.minItems || 1).fill(p.items || {});
    return { ...spec, kind: "tuple", items: items.map((i) => bounds(deref(i))) };
  }
  if (p.enum || p.const !== undefined) {
    return { ...spec, kind: "enum", options: p.enum || [p.const] };
  }
  if (p.type === "boolean") return { ...spec, kind: "bool" };
  return { ...spec, kind: "number", items: [bounds(p)] };
}

function boundsText(b) {
  const lo = b.exclusiveMinimum !== undefined ? `(${b.exclusiveMinimum}` :
    b.minimum !== undefined ? `[${b.minimum}` : "(−∞";
  const hi = b.exclusiveMaximum !== undefined ? `${b.exclusiveMaximum})` :
    b.maximum !== undefined ? `${b.maximum}]` : "∞)";
  return `${b.integer ? "integer " : ""}${lo}, ${hi}`;
}

/** The value a field takes when left empty, for its placeholder; undefined if unknown. */
function fallback(section, name) {
  if (section === "robot") {
    const preset = state.presets[$("preset").value];
    return preset ? preset[name] : undefined;
  }
  const d = (state.defaults[section] || {})[name];
  if (d !== undefined) return d;
  const f = state.fields.find((x) => x.section === section && x.name === name);
  return f && f.spec.default !== undefined ? f.spec.default : undefined;
}

function fmt(x) {
  if (x === null) return "null";
  if (typeof x !== "number") return String(x);
  return Number.isInteger(x) ? String(x) : String(+x.toPrecision(8));
}

function buildForm() {
  const root = $("fields");
  root.replaceChildren();
  state.fields = [];
  const plan = schemaNamed("PlanRequest");
  for (const section of SECTIONS) {
    const schema = deref(plan.properties[section]);
    const fs = el("fieldset", { "data-loc": section }, el("legend", { text: section }));
    if (schema.description) fs.append(el("p", { class: "legend-doc", text: schema.description }));
    for (const [name, prop] of Object.entries(schema.properties)) {
      if (section === "robot" && name === "preset") continue; // the preset select above
      const spec = fieldSpec(prop);
      const loc = `${section}.${name}`;
      const container = el("div", { class: "field", "data-loc": loc });
      const label = el("label", { text: name });
      container.append(label, el("div", { class: "doc", text: spec.description }));
      const inputs = [];
      const box = el("div", { class: "inputs" });
      if (spec.kind === "enum") {
        const sel = el("select", { id: `f-${section}-${name}`, "data-loc": loc });
        sel.append(el("option", { value: "", text: "(default)" }));
        for (const o of spec.options) sel.append(el("option", { value: o, text: o }));
        inputs.push(sel);
        box.append(sel);
      } else if (spec.kind === "bool") {
        const cb = el("input", { type: "checkbox", id: `f-${section}-${name}`,
          checked: spec.default !== false, "data-loc": loc });
        inputs.push(cb);
        box.append(cb);
      } else {
        spec.items.forEach((b, i) => {
          const id = spec.kind === "tuple" ? `f-${section}-${name}-${i}` : `f-${section}-${name}`;
          const input = el("input", { type: "text", id, inputMode: "decimal", autocomplete: "off",
            "data-loc": spec.kind === "tuple" ? `${loc}.${i}` : loc,
            title: boundsText(b) });
          inputs.push(input);
          box.append(input);
        });
      }
      label.htmlFor = inputs[0].id;
      container.append(box);
      if (spec.items) {
        const text = spec.items.map(boundsText);
        const same = text.every((t) => t === text[0]);
        container.append(el("div", { class: "bounds",
          text: `bounds ${same ? text[0] : text.join(" · ")}${spec.nullable ? " or empty" : ""}` }));
      }
      container.append(el("div", { class: "field-error", hidden: true }));
      fs.append(container);
      state.fields.push({ section, name, spec, inputs, container });
    }
    root.append(fs);
  }
  root.addEventListener("input", onFormChange);
  root.addEventListener("change", onFormChange);
  updatePlaceholders();
}

function updatePlaceholders() {
  for (const f of state.fields) {
    const value = fallback(f.section, f.name);
    if (f.spec.kind === "tuple") {
      f.inputs.forEach((inp, i) => {
        inp.placeholder = Array.isArray(value) ? fmt(value[i]) : "";
      });
    } else if (f.spec.kind === "number") {
      f.inputs[0].placeholder = value === undefined ? "" : fmt(value);
    } else if (f.spec.kind === "enum") {
      f.inputs[0].options[0].text = value === undefined || value === null ? "(default)" :
        `(default: ${value})`;
    }
  }
}

// ---------------------------------------------------------------------------------------------
// Form <-> request

/** A typed number from an input's text; the raw text if it is not one (the API says why). */
function parseNumber(text) {
  const t = text.trim();
  if (t === "") return undefined;
  if (t === "null") return null;
  const x = Number(t);
  return Number.isFinite(x) ? x : t;
}

function readField(f) {
  const { spec, inputs } = f;
  if (spec.kind === "enum") {  // a select's value is text: give numbers back as numbers
    if (inputs[0].value === "") return undefined;
    const option = spec.options.find((o) => String(o) === inputs[0].value);
    return option === undefined ? inputs[0].value : option;
  }
  if (spec.kind === "bool") {
    return inputs[0].checked === (spec.default !== false) ? undefined : inputs[0].checked;
  }
  const values = inputs.map((i) => parseNumber(i.value));
  if (spec.kind === "number") return values[0];
  if (values.every((v) => v === undefined)) return undefined;
  // a tuple with some entries given: the others keep their default (the placeholder)
  const base = fallback(f.section, f.name);
  return values.map((v, i) => (v !== undefined ? v : Array.isArray(base) ? base[i] : null));
}

function buildRequest() {
  const req = JSON.parse(JSON.stringify(state.extra));
  const preset = $("preset").value;
  if (preset && preset !== schemaDefaultPreset()) (req.robot ??= {}).preset = preset;
  for (const f of state.fields) {
    const v = readField(f);
    if (v !== undefined) (req[f.section] ??= {})[f.name] = v;
  }
  return req;
}

function schemaDefaultPreset() {
  const robot = deref(schemaNamed("PlanRequest").properties.robot);
  return fieldSpec(robot.properties.preset).default;
}

function fillForm(req) {
  const extra = JSON.parse(JSON.stringify(req || {}));
  if (extra.robot && extra.robot.preset !== undefined) {
    const known = [...$("preset").options].some((o) => o.value === extra.robot.preset);
    if (known) {
      $("preset").value = extra.robot.preset;
      delete extra.robot.preset;
    } else {
      // not one of the select's: kept in the request as given, so the API's 422 names it
      // (setting it on the select would have left no option chosen, and the default sent)
      $("preset").value = schemaDefaultPreset();
    }
  }
  for (const f of state.fields) {
    const sec = extra[f.section];
    const v = sec && typeof sec === "object" ? sec[f.name] : undefined;
    if (sec && typeof sec === "object") delete sec[f.name];
    if (f.spec.kind === "enum") f.inputs[0].value = v === undefined || v === null ? "" : v;
    else if (f.spec.kind === "bool") f.inputs[0].checked = v === undefined ? f.spec.default !== false : !!v;
    else if (f.spec.kind === "tuple") {
      f.inputs.forEach((inp, i) => { inp.value = Array.isArray(v) && v[i] !== undefined ? fmt(v[i]) : ""; });
    } else f.inputs[0].value = v === undefined ? "" : fmt(v);
  }
  for (const s of Object.keys(extra)) {
    if (extra[s] && typeof extra[s] === "object" && !Array.isArray(extra[s]) &&
        Object.keys(extra[s]).length === 0) delete extra[s];
  }
  state.extra = extra; // unknown to the form: sent as they are, so the API can say what is wrong
  updatePlaceholders();
  onFormChange();
}

function onFormChange() {
  const req = buildRequest();
  const text = JSON.stringify(req);
  $("request-preview").textContent = `POST /v1/plans ${text}`;
  const hash = text === "{}" ? "" : `#request=${encodeURIComponent(text)}`;
  history.replaceState(null, "", `${location.pathname}${location.search}${hash}`);
}

function requestFromHash() {
  const m = location.hash.match(/^#request=(.*)$/);
  if (!m) return null;
  try { return JSON.parse(decodeURIComponent(m[1])); } catch (_) {
    showError(null, { error: "bad_link", message: "the request in this link is not valid JSON" });
    return null;
  }
}

function download(name, text, type) {
  const url = URL.createObjectURL(new Blob([text], { type }));
  const a = el("a", { href: url, download: name });
  document.body.append(a);
  a.click();
  a.remove();
  setTimeout(() => URL.revokeObjectURL(url), 1000);
}

// ---------------------------------------------------------------------------------------------
// Errors, as the API states them

function clearErrors() {
  $("error").hidden = true;
  $("error").replaceChildren();
  $("preset").classList.remove("invalid");
  $("preset-error").hidden = true;
  $("preset-error").textContent = "";
  for (const f of state.fields) {
    f.inputs.forEach((i) => i.classList.remove("invalid"));
    const e = f.container.querySelector(".field-error");
    e.hidden = true;
    e.textContent = "";
  }
}

function markField(loc, msg) {
  const path = loc.join(".");
  if (path === "robot.preset") { // the select above the fields
    $("preset").classList.add("invalid");
    const e = $("preset-error");
    e.textContent = e.textContent ? `${e.textContent}; ${msg}` : msg;
    e.hidden = false;
    return true;
  }
  const input = document.querySelector(`#fields [data-loc="${CSS.escape(path)}"]:is(input,select)`);
  const field = state.fields.find((f) => path === `${f.section}.${f.name}` ||
    path.startsWith(`${f.section}.${f.name}.`));
  if (!field) return false;
  (input ? [input] : field.inputs).forEach((i) => i.classList.add("invalid"));
  const e = field.container.querySelector(".field-error");
  e.textContent = e.textContent ? `${e.textContent}; ${msg}` : msg;
  e.hidden = false;
  return true;
}

function showError(status, body, text = "") {
  const box = $("error");
  box.replaceChildren();
  const head = el("div");
  if (status) head.append(el("b", { text: `HTTP ${status} ` }));
  if (body && body.error) head.append(el("code", { text: body.error }), ": ");
  head.append(body && body.message ? body.message : text.slice(0, 500) || "no answer");
  box.append(head);
  const items = body && body.detail && body.detail.length ? body.detail :
    body && body.loc && body.loc.length ? [{ loc: body.loc, msg: body.message }] : [];
  if (items.length) {
    const ul = el("ul");
    for (const d of items) {
      ul.append(el("li", {}, el("code", { text: d.loc.join(".") || "body" }), `: ${d.msg}`));
      markField(d.loc, d.msg);
    }
    box.append(ul);
  }
  if (status === 401) box.append(el("p", { text: "Paste the service's token in the field at the top." }));
  if (body && body.request_id) box.append(el("div", { class: "hint", text: `request id ${body.request_id}` }));
  box.hidden = false;
}

// ---------------------------------------------------------------------------------------------
// Planning

function setBusy(busy, text = "") {
  $("progress").hidden = !busy;
  $("progress-text").textContent = text;
  $("plan-button").textContent = busy ? "Cancel" : "Plan";
  $("plan-button").classList.toggle("primary", !busy);
  document.body.dataset.busy = busy ? "1" : "";
}

async function submitPlan(ev) {
  ev.preventDefault();
  if (state.controller) { state.controller.abort(); return; }
  clearErrors();
  const req = buildRequest();
  const controller = new AbortController();
  state.controller = controller;
  const t0 = performance.now();
  let note = "solving (a fresh plan takes tens of seconds)";
  const tick = () => setBusy(true, `${note}… ${((performance.now() - t0) / 1000).toFixed(1)} s`);
  tick();
  const timer = setInterval(tick, 200);
  try {
    for (let tries = 0; ; tries++) {
      const { res, text, json } = await api("POST", "/v1/plans", req, "application/json",
        controller.signal);
      const retry = Number(res.headers.get("Retry-After"));
      if (res.status === 503 && json && ["not_ready", "busy"].includes(json.error) && retry &&
          tries < 120) {
        note = `${json.message}; retrying every ${retry} s`;
        await new Promise((r) => setTimeout(r, retry * 1000));
        if (controller.signal.aborted) throw new DOMException("cancelled", "AbortError");
        continue;
      }
      if (!res.ok || !json) { showError(res.status, json, text); markStale(); break; }
      state.lastRequest = req;
      state.lastText = text;
      state.lastResponse = json;
      render(json, res.headers.get("X-Cache"), (performance.now() - t0) / 1000);
      break;
    }
  } catch (err) {
    if (err.name === "AbortError") showError(null, { error: "cancelled", message: "the request was cancelled (the service may still finish it and cache it)" });
    else showError(null, { error: "network", message: String(err) });
  } finally {
    clearInterval(timer);
    state.controller = null;
    setBusy(false);
  }
}

// ---------------------------------------------------------------------------------------------
// Results

const ms = (s) => s * 1e3;
const deg = (r) => (r * 180) / Math.PI;
const num = (x, d = 2) => (x === null || x === undefined ? "n/a" : x.toFixed(d));

/** After a failed request, the plan still shown is the last one that succeeded: say so. */
function markStale() {
  if ($("result").hidden || !state.lastRequest) return;
  $("result").classList.add("stale");
  $("stale").textContent = `Below: the last plan that succeeded, for ${JSON.stringify(state.lastRequest)}.`;
  $("stale").hidden = false;
}

function render(r, cache, elapsed) {
  $("empty").hidden = true;
  $("result").hidden = false;
  $("result").classList.remove("stale");
  $("stale").hidden = true;
  renderSummary(r, cache, elapsed);
  plotDepth(r);
  plotForce(r);
  plotPolar(r);
  plotPath(r);
  document.body.dataset.planned = r.request_id;
}

function renderSummary(r, cache, elapsed) {
  const v = r.verification;
  const rows = [];
  const row = (k, ...cells) => rows.push(el("tr", {}, el("th", { text: k }), el("td", {}, ...cells)));
  row("status", el("span", { class: `status ${r.status}`, id: "status", text: r.status }),
    ` ${r.message}`);
  row("chamfer stage", el("span", { id: "duration", "data-value": String(r.duration),
    text: `${ms(r.duration).toFixed(3)} ms` }),
  ` to Δz_end (physical lower bound ${ms(r.lower_bound).toFixed(3)} ms)`);
  row("total", el("span", { id: "total-duration", "data-value": String(r.total_duration),
    text: `${ms(r.total_duration).toFixed(3)} ms` }),
  ` to rest at the seated depth; ${r.trajectory.t.length} samples at ${ms(r.trajectory.sample_period)} ms`);
  row("verified peak", el("span", { id: "peak", "data-value": String(v.peak_contact_force),
    text: `${v.peak_contact_force.toFixed(2)} N` }),
  ` at ψ = ${deg(v.worst_psi).toFixed(1)}°${v.bore_entry_time === null ? "" : ` up to the bore's entry at ${ms(v.bore_entry_time).toFixed(2)} ms`} (${v.geometry} law, ${v.psi_count} directions, maxima refined); bound ${v.force_bound.toFixed(2)} N, passes ≤ ${v.force_limit.toFixed(2)} N: `,
  el("b", { text: v.passed ? "PASS" : "FAIL" }));
  row("in the bore", v.bore_force_bound === null ? "the peg never gets into the bore" :
    `wall force proven ≤ ${v.bore_force_bound.toFixed(2)} N for all time from its entry (largest at ψ = ${deg(v.bore_worst_psi).toFixed(1)}°)`);
  const b = r.baselines;
  if (b) {
    const cs = b.constant_speed;
    const ps = b.paper_step_synthesis;
    const up = (d) => (d ? ` (this plan is ${(d / r.duration).toFixed(2)}× faster)` : "");
    row("constant speed", cs.duration === null ? "none found safe" :
      `${(cs.velocity * 1e3).toFixed(3)} mm/s: ${ms(cs.duration).toFixed(2)} ms, peak ${num(cs.peak_contact_force)} N${up(cs.duration)}`);
    row("paper synthesis", ps.duration === null ?
      "none: its step-response envelope does not reach Δz_end within its horizon (three plan durations)" :
      `as published ${ms(ps.duration).toFixed(2)} ms, peak ${num(ps.peak_contact_force)} N` +
      (ps.peak_contact_force ? ` (${(ps.peak_contact_force / v.force_bound).toFixed(2)}× the bound)` : "") +
      (ps.safe_duration !== null ? `; made safe ${ms(ps.safe_duration).toFixed(2)} ms, peak ${num(ps.safe_peak_contact_force)} N${up(ps.safe_duration)}` : ""));
  }
  if (r.hole) {
    const h = r.hole;
    const m = (x) => String(+x.toPrecision(6)); // a grid's float noise, not a digit of it
    row("hole", el("span", { id: "hole", text: `(${m(h.x)}, ${m(h.y)}) m` }),
      `, elbow ${h.elbow}, tool angle ${h.tool_angle.toFixed(4)} rad: θ0 = (${h.joint_angles.map((a) => a.toFixed(4)).join(", ")}) rad`);
  }
  const s = r.solver;
  row("solver", `${s.name}: ${s.status}, ${s.iterations} iterations in ${s.attempts} solve(s), ${s.solve_time.toFixed(2)} s`);
  row("answer", el("span", { id: "cache", text: cache || "?" }),
    ` (X-Cache) in ${elapsed.toFixed(1)} s, request id ${r.request_id}`);
  row("verification", el("span", { class: "hint", text: v.method }));
  $("summary").replaceChildren(el("table", {}, ...rows));
}

function vline(x, text, color = "#475467") {
  return {
    shape: { type: "line", xref: "x", yref: "paper", x0: x, x1: x, y0: 0, y1: 1,
      line: { color, width: 1, dash: "dot" } },
    note: { x, y: 1, xref: "x", yref: "paper", text, showarrow: false, yanchor: "bottom",
      font: { size: 11, color } },
  };
}

let depthRanges = null; // {chamfer: [lo, hi], all: [lo, hi], series: [...]} for the zoom buttons

function plotDepth(r) {
  const tr = r.trajectory;
  const bt = r.plots && r.plots.baseline_trajectories;
  const series = [{ name: "this plan (servo samples)", d: { t: tr.t, z: tr.z, z_velocity: tr.z_velocity,
    z_acceleration: tr.z_acceleration }, color: COLORS.plan, markers: true }];
  if (bt) {
    if (bt.constant_speed) series.push({ name: "best constant speed", d: bt.constant_speed, color: COLORS.constant });
    if (bt.paper_step_synthesis) series.push({ name: "paper synthesis, as published (unsafe)", d: bt.paper_step_synthesis, color: COLORS.paper, dash: "dash" });
    if (bt.paper_step_synthesis_safe) series.push({ name: "paper synthesis, made safe", d: bt.paper_step_synthesis_safe, color: COLORS.safe });
  }
  const rows = [["z", 1e3, "z (mm)"], ["z_velocity", 1e3, "ż (mm/s)"], ["z_acceleration", 1, "z̈ (m/s²)"]];
  const traces = [];
  rows.forEach(([key, scale], i) => {
    for (const s of series) {
      traces.push({ x: s.d.t.map(ms), y: s.d[key].map((y) => y * scale), name: s.name,
        legendgroup: s.name, showlegend: i === 0, xaxis: "x", yaxis: i ? `y${i + 1}` : "y",
        mode: s.markers ? "lines+markers" : "lines", marker: { size: 3 },
        line: { color: s.color, width: s.markers ? 2 : 1.5, dash: s.dash || "solid" } });
    }
  });
  const marks = [vline(ms(r.duration), "chamfer ends"), vline(ms(r.total_duration), "at rest, seated")];
  const layout = {
    margin: { l: 60, r: 10, t: 30, b: 40 }, grid: { rows: 3, columns: 1, pattern: "coupled" },
    legend: { orientation: "h", y: -0.12 }, hovermode: "x unified",
    xaxis: { title: { text: "t (ms) from first contact" } },
    shapes: marks.map((m) => m.shape), annotations: marks.map((m) => m.note),
  };
  rows.forEach(([, , title], i) => { layout[i ? `yaxis${i + 1}` : "yaxis"] = { title: { text: title } }; });
  const chamferEnd = Math.max(r.duration, ...(r.baselines ? [r.baselines.constant_speed.duration || 0,
    r.baselines.paper_step_synthesis.safe_duration || 0] : [0]));
  depthRanges = { series, rows, chamfer: [0, ms(chamferEnd) * 1.15], all: [0, Math.max(...series.map((s) => ms(s.d.t[s.d.t.length - 1])))] };
  Plotly.newPlot("plot-z", traces, layout, PLOT_CONFIG).then(() => zoomDepth("chamfer"));
}

/** Zoom the depth plot's time axis and fit each row's y axis to what is visible. */
function zoomDepth(which) {
  if (!depthRanges) return;
  const [lo, hi] = depthRanges[which];
  const update = { "xaxis.range": [lo, hi] };
  depthRanges.rows.forEach(([key, scale], i) => {
    let min = Infinity; let max = -Infinity;
    for (const s of depthRanges.series) {
      s.d.t.forEach((t, k) => {
        if (ms(t) >= lo && ms(t) <= hi) { const y = s.d[key][k] * scale; min = Math.min(min, y); max = Math.max(max, y); }
      });
    }
    const pad = (max - min) * 0.06 || 1e-9;
    update[i ? `yaxis${i + 1}.range` : "yaxis.range"] = [min - pad, max + pad];
  });
  Plotly.relayout("plot-z", update);
}

function plotForce(r) {
  const v = r.verification;
  const h = r.plots && r.plots.contact_history;
  const traces = [];
  if (h) {
    const t = h.t.map(ms);
    h.planning.forEach((p, i) => traces.push({ x: t, y: p.normal_force, mode: "lines",
      name: "planning directions", legendgroup: "planning", showlegend: i === 0,
      line: { color: COLORS.planning, width: 1 },
      hovertemplate: `ψ = ${deg(p.psi).toFixed(1)}°: %{y:.2f} N<extra></extra>` }));
    traces.push({ x: t, y: h.worst.normal_force, mode: "lines", name: `worst ψ = ${deg(h.worst.psi).toFixed(1)}°`,
      line: { color: COLORS.worst, width: 2.5 } });
  }
  const end = h ? ms(h.t[h.t.length - 1]) : ms(r.duration);
  const bound = (y, text, dash) => ({ shape: { type: "line", xref: "paper", x0: 0, x1: 1, y0: y, y1: y,
    line: { color: COLORS.bound, width: 1.5, dash } },
  note: { xref: "paper", x: 1, y, text, showarrow: false, xanchor: "right", yanchor: "bottom", font: { color: COLORS.bound, size: 11 } } });
  const marks = [bound(v.force_bound, `bound N_max = ${v.force_bound.toFixed(2)} N`, "dash"), vline(ms(r.duration), "chamfer ends")];
  if (v.force_limit > v.force_bound) marks.push(bound(v.force_limit, `passes ≤ ${v.force_limit.toFixed(2)} N`, "dot"));
  Plotly.newPlot("plot-force", traces, {
    margin: { l: 60, r: 10, t: 20, b: 40 }, legend: { orientation: "h", y: -0.25 },
    xaxis: { title: { text: "t (ms)" }, range: [0, end] },
    yaxis: { title: { text: "normal contact force (N)" }, rangemode: "tozero",
      range: [0, 1.1 * Math.max(v.force_limit, v.peak_contact_force)] },
    shapes: marks.map((m) => m.shape), annotations: marks.map((m) => m.note),
  }, PLOT_CONFIG);
}

function plotPolar(r) {
  const v = r.verification;
  const p = r.plots && r.plots.verified_peaks;
  const traces = [];
  const circle = Array.from({ length: 361 }, (_, i) => i);
  traces.push({ type: "scatterpolar", r: circle.map(() => v.force_bound), theta: circle, mode: "lines",
    name: `bound ${v.force_bound.toFixed(2)} N`, line: { color: COLORS.bound, dash: "dash", width: 1.5 }, hoverinfo: "skip" });
  if (p) {
    const th = p.psi.map(deg);
    traces.push({ type: "scatterpolar", r: [...p.peak_contact_force, p.peak_contact_force[0]],
      theta: [...th, th[0]], mode: "lines+markers", name: `peak per ψ (${p.psi.length} directions)`,
      marker: { size: 4 }, line: { color: COLORS.plan },
      hovertemplate: "ψ = %{theta:.1f}°: %{r:.2f} N<extra></extra>" });
    if (p.refined_psi.length) {
      traces.push({ type: "scatterpolar", r: p.refined_peak_contact_force, theta: p.refined_psi.map(deg),
        mode: "markers", name: "refinement", marker: { size: 4, color: COLORS.safe },
        hovertemplate: "ψ = %{theta:.2f}°: %{r:.2f} N<extra></extra>" });
    }
  }
  traces.push({ type: "scatterpolar", r: [v.peak_contact_force], theta: [deg(v.worst_psi)], mode: "markers+text",
    name: `worst ψ = ${deg(v.worst_psi).toFixed(1)}°: ${v.peak_contact_force.toFixed(2)} N`,
    text: [`${v.peak_contact_force.toFixed(2)} N`], textposition: "top center",
    marker: { symbol: "star", size: 14, color: COLORS.bound } });
  Plotly.newPlot("plot-polar", traces, {
    margin: { l: 30, r: 30, t: 30, b: 30 }, legend: { orientation: "h", y: -0.08 },
    polar: { angularaxis: { direction: "counterclockwise", rotation: 0, ticksuffix: "°" },
      radialaxis: { range: [0, 1.1 * Math.max(v.force_limit, v.peak_contact_force)], ticksuffix: " N", angle: 90, tickangle: 90 } },
  }, PLOT_CONFIG);
}

function plotPath(r) {
  const p = r.plots;
  if (!p) return;
  const o = p.hole_outline;
  const um = (x) => x * 1e6;
  const traces = [
    { x: o.chamfer_top.x.map(um), y: o.chamfer_top.y.map(um), mode: "lines", name: "chamfer edge (first touch, ρ = e)",
      line: { color: "#667085", width: 1.5 }, hoverinfo: "skip" },
    { x: o.bore.x.map(um), y: o.bore.y.map(um), mode: "lines", name: "bore (chamfer ends, ρ = c)",
      line: { color: "#1d2330", width: 2 }, hoverinfo: "skip" },
    { x: [um(o.hole_axis[0])], y: [um(o.hole_axis[1])], mode: "markers", name: "hole axis",
      marker: { symbol: "cross-thin", size: 12, line: { width: 2, color: "#1d2330" } } },
  ];
  const h = p.contact_history;
  if (h && h.worst.deflection_x) {
    traces.push({ x: h.worst.deflection_x.map(um), y: h.worst.deflection_y.map(um), mode: "lines+markers",
      name: `peg axis d(t), ψ = ${deg(h.worst.psi).toFixed(1)}°`, line: { color: COLORS.worst, width: 1 },
      marker: { size: 3, color: h.t.map(ms), colorscale: "Viridis", showscale: true,
        colorbar: { title: { text: "t (ms)" }, thickness: 10 } },
      customdata: h.t.map(ms), hovertemplate: "t = %{customdata:.2f} ms<br>Δx = %{x:.2f} µm, Δy = %{y:.2f} µm<extra></extra>" });
    traces.push({ x: [0], y: [0], mode: "markers", name: "first contact (d = 0)", marker: { size: 8, color: COLORS.bound } });
  }
  Plotly.newPlot("plot-path", traces, {
    margin: { l: 60, r: 10, t: 20, b: 40 }, legend: { orientation: "h", y: -0.22 },
    xaxis: { title: { text: "Δx in {H0} (µm)" }, zeroline: false },
    yaxis: { title: { text: "Δy in {H0} (µm)" }, scaleanchor: "x", scaleratio: 1, zeroline: false },
  }, PLOT_CONFIG);
}

// ---------------------------------------------------------------------------------------------
// Start-up

// ---------------------------------------------------------------------------------------------
// Workspace map: the form's request at every hole of a grid (POST /v1/batches), as heat maps

const UNREACHABLE = ["unreachable_hole", "singular_configuration"];
const INFEASIBLE = ["misalignment_too_large", "self_locking_chamfer", "infeasible_problem",
  "insertion_too_slow"];
const mapState = { id: null, grid: null, request: null, rows: [], timer: null, wired: false };

/** The grid of the map form, or null (the invalid inputs marked). */
function readGrid() {
  const v = {};
  let ok = true;
  for (const k of ["x0", "x1", "nx", "y0", "y1", "ny"]) {
    const inp = $(`map-${k}`);
    const text = inp.value.trim();
    const x = Number(text);
    const bad = text === "" || !Number.isFinite(x) ||
      (k.startsWith("n") && (!Number.isInteger(x) || x < 1 || x > 100));
    inp.classList.toggle("invalid", bad);
    ok = ok && !bad;
    v[k] = x;
  }
  return ok ? { x: [v.x0, v.x1, v.nx], y: [v.y0, v.y1, v.ny] } : null;
}

function gridAxis([lo, hi, n]) {
  return n === 1 ? [(lo + hi) / 2] : Array.from({ length: n }, (_, i) => lo + ((hi - lo) * i) / (n - 1));
}

function mapDone(text) {
  clearTimeout(mapState.timer);
  mapState.timer = null;
  $("map-button").textContent = "Map workspace";
  $("map-progress-text").textContent = text;
}

async function submitMap(ev) {
  ev.preventDefault();
  if (mapState.timer) { // running: cancel it (what is done stays)
    await api("DELETE", `/v1/batches/${mapState.id}`);
    mapDone("cancelled");
    return;
  }
  clearErrors();
  const grid = readGrid();
  if (!grid) {
    showError(null, { error: "invalid_request", message: "the map's grid needs numbers, and 1 to 100 whole points per axis" });
    return;
  }
  const req = buildRequest();
  delete req.hole;
  const { res, json, text } = await api("POST", "/v1/batches", { ...req, grid });
  if (res.status !== 202 || !json) { showError(res.status, json, text); return; }
  Object.assign(mapState, { id: json.id, grid, request: req, rows: [] });
  delete document.body.dataset.mapped;
  $("map-button").textContent = "Cancel map";
  $("map-progress").hidden = false;
  $("map-progress").querySelector(".bar div").style.width = "0";
  $("map-progress-text").textContent = `0/${json.total} holes`;
  mapState.timer = setTimeout(pollMap, 300);
}

async function pollMap() {
  const { res, json, text } = await api("GET", `/v1/batches/${mapState.id}`);
  if (!res.ok || !json) { showError(res.status, json, text); mapDone("stopped: see the error"); return; }
  mapState.rows = json.results;
  drawMap(json);
  $("map-progress").querySelector(".bar div").style.width = `${json.total ? (100 * json.done) / json.total : 100}%`;
  if (json.state === "running") {
    const eta = json.eta === null ? "" : `, about ${Math.ceil(json.eta)} s left`;
    $("map-progress-text").textContent = `${json.done}/${json.total} holes${eta}`;
    mapState.timer = setTimeout(pollMap, 1000);
    return;
  }
  mapDone(`${json.state}: ${json.done}/${json.total} holes, ${json.failed} with an error`);
  document.body.dataset.mapped = mapState.id;
}

function drawMap(batch) {
  const xs = gridAxis(mapState.grid.x);
  const ys = gridAxis(mapState.grid.y);
  const nx = xs.length;
  const empty = () => ys.map(() => xs.map(() => null));
  const layers = { T: empty(), speedup: empty(), margin: empty() };
  const marks = { unreachable: [[], []], infeasible: [[], []], other: [[], []] };
  for (const r of mapState.rows) {
    const i = r.k % nx;
    const j = Math.floor(r.k / nx);
    if (["pending", "running", "cancelled"].includes(r.state)) continue;
    const kind = r.error ? (UNREACHABLE.includes(r.error.error) ? "unreachable" :
      INFEASIBLE.includes(r.error.error) ? "infeasible" : "other") :
      ["optimal", "constant_speed"].includes(r.status) ? null : "other";
    if (kind) { marks[kind][0].push(xs[i]); marks[kind][1].push(ys[j]); continue; }
    layers.T[j][i] = r.duration * 1e3;
    layers.speedup[j][i] = r.speedup;
    const peak = Math.max(r.peak_contact_force || 0, r.bore_force_bound || 0);
    layers.margin[j][i] = r.force_bound ? (1 - peak / r.force_bound) * 100 : null;
  }
  const markers = [
    ["unreachable", { symbol: "square", color: "rgba(120,120,120,.45)", size: 14 }],
    ["infeasible", { symbol: "x", color: "#b42318", size: 10 }],
    ["other", { symbol: "circle-open", color: "#d9730d", size: 10 }]].map(([name, marker]) => ({
    type: "scatter", mode: "markers", x: marks[name][0], y: marks[name][1], name, marker,
    hoverinfo: "x+y+name", showlegend: false }));
  const panels = [["map-T", "T", "chamfer T [ms]", "Viridis", true],
    ["map-speedup", "speedup", "speed-up vs constant speed", "Reds", false],
    ["map-margin", "margin", "force margin [%]", "Cividis", false]];
  for (const [div, key, title, colorscale, reverse] of panels) {
    const heat = { type: "heatmap", x: xs, y: ys, z: layers[key], colorscale, reversescale: reverse,
      hoverongaps: false, colorbar: { thickness: 10 }, name: title };
    const layout = { title: { text: title, font: { size: 13 } }, margin: { l: 45, r: 10, t: 30, b: 35 },
      xaxis: { title: { text: "x [m]" } }, yaxis: { title: { text: "y [m]" }, scaleanchor: "x" } };
    Plotly.react($(div), [heat, ...markers], layout, PLOT_CONFIG);
    if (!mapState.wired) $(div).on("plotly_click", (ev) => openCell(ev.points[0]));
  }
  mapState.wired = true;
  $("map").hidden = false;
  $("map-caption").textContent = `${batch.done}/${batch.total} holes, batch ${batch.id.slice(0, 8)}`;
}

/** A clicked map cell: its hole's plan, shown as a plan of the form is. */
async function openCell(point) {
  const xs = gridAxis(mapState.grid.x);
  const ys = gridAxis(mapState.grid.y);
  const near = (axis, v) => axis.reduce((b, a, i) => (Math.abs(a - v) < Math.abs(axis[b] - v) ? i : b), 0);
  const k = near(ys, point.y) * xs.length + near(xs, point.x);
  const row = mapState.rows.find((r) => r.k === k);
  if (!row || row.state !== "done") {
    showError(null, { error: row && row.error ? row.error.error : "not_planned",
      message: row && row.error ? `hole (${row.x}, ${row.y}) m: ${row.error.message}` :
        `hole ${k} has no plan yet` });
    return;
  }
  const { res, json, text } = await api("GET", `/v1/batches/${mapState.id}/plans/${k}`);
  if (!res.ok || !json) { showError(res.status, json, text); return; }
  clearErrors();
  state.lastRequest = { ...mapState.request, hole: { x: row.x, y: row.y } };
  state.lastText = text;
  state.lastResponse = json;
  render({ ...json, request_id: `${mapState.id}/${k}` }, "batch", 0);
}

async function checkReady() {
  const badge = $("ready");
  try {
    const res = await fetch("/readyz");
    badge.textContent = res.ok ? "solvers ready" : "building solvers…";
    badge.className = `badge ${res.ok ? "ok" : "wait"}`;
    setTimeout(checkReady, res.ok ? 30000 : 3000);
  } catch (_) {
    badge.textContent = "service unreachable";
    badge.className = "badge wait";
    setTimeout(checkReady, 5000);
  }
}

async function loadPresets() {
  const { res, json, text } = await api("GET", "/v1/presets");
  if (!res.ok) { showError(res.status, json, text); return; }
  state.presets = json;
  const sel = $("preset");
  const current = sel.value;
  sel.replaceChildren(...Object.entries(json).map(([name, p]) =>
    el("option", { value: name, text: `${name}: ${p.description || ""}` })));
  if (current && json[current]) sel.value = current;
  updatePlaceholders();
}

/** The OpenAPI document (with the token, should the service ever protect it); null if refused. */
async function loadSchema() {
  const { res, json, text } = await api("GET", "/openapi.json");
  if (!res.ok || !json) { showError(res.status, json, text); return null; }
  return json;
}

async function main() {
  $("token").value = sessionStorage.getItem(TOKEN_KEY) || "";
  $("token").addEventListener("change", () => {
    sessionStorage.setItem(TOKEN_KEY, $("token").value.trim());
    clearErrors();
    if (state.doc) loadPresets();
    else start().catch((err) => showError(null, { error: "page", message: String(err) }));
  });
  checkReady();
  await start();
}

/** Everything that needs the schema: the form, the presets, the buttons (once). */
async function start() {
  state.doc = await loadSchema();
  if (!state.doc) return;
  const defaults = await fetch("/planner/defaults.json");
  if (defaults.ok) state.defaults = await defaults.json();
  const presetSpec = fieldSpec(deref(schemaNamed("PlanRequest").properties.robot).properties.preset);
  $("preset").replaceChildren(...presetSpec.options.map((o) => el("option", { value: o, text: o })));
  $("preset").value = presetSpec.default;
  $("preset").addEventListener("change", () => {
    if (state.extra.robot) { // the select's choice replaces a preset the link gave
      delete state.extra.robot.preset;
      if (!Object.keys(state.extra.robot).length) delete state.extra.robot;
    }
    updatePlaceholders();
    onFormChange();
  });
  buildForm();
  await loadPresets();
  fillForm(requestFromHash() || {});
  $("plan-form").addEventListener("submit", submitPlan);
  $("map-form").addEventListener("submit", submitMap);
  // disabled in the HTML: a click before these lines would submit the forms to nobody
  for (const b of ["plan-button", "map-button"]) { $(b).disabled = false; $(b).removeAttribute("title"); }
  $("reset").addEventListener("click", () => { clearErrors(); fillForm({}); });
  $("fill-preset").addEventListener("click", () => {
    const p = state.presets[$("preset").value];
    if (!p) return;
    for (const f of state.fields.filter((x) => x.section === "robot")) {
      const v = p[f.name];
      if (f.spec.kind === "tuple" && Array.isArray(v)) f.inputs.forEach((inp, i) => { inp.value = fmt(v[i]); });
      else if (f.spec.kind === "number" && v !== undefined) f.inputs[0].value = fmt(v);
    }
    onFormChange();
  });
  $("copy-link").addEventListener("click", async () => {
    onFormChange();
    try { await navigator.clipboard.writeText(location.href); $("copy-link").textContent = "Link copied"; }
    catch (_) { $("copy-link").textContent = "Link is in the address bar"; }
    setTimeout(() => { $("copy-link").textContent = "Copy link"; }, 2000);
  });
  $("download-request").addEventListener("click", () =>
    download("scara-insert-request.json", `${JSON.stringify(buildRequest(), null, 2)}\n`, "application/json"));
  $("load-request").addEventListener("change", async (ev) => {
    const file = ev.target.files[0];
    if (!file) return;
    try { clearErrors(); fillForm(JSON.parse(await file.text())); } catch (err) {
      showError(null, { error: "bad_file", message: `${file.name} is not a JSON request: ${err}` });
    }
    ev.target.value = "";
  });
  $("download-json").addEventListener("click", () => {
    if (state.lastText) download("scara-insert-plan.json", state.lastText, "application/json");
  });
  $("download-csv").addEventListener("click", async () => {
    if (!state.lastRequest) return;
    const { res, text, json } = await api("POST", "/v1/plans", state.lastRequest, "text/csv");
    if (!res.ok) { showError(res.status, json, text); return; }
    download("scara-insert-plan.csv", text, "text/csv");
  });
  document.querySelectorAll("[data-zoom]").forEach((b) =>
    b.addEventListener("click", () => zoomDepth(b.dataset.zoom)));
  document.body.dataset.ready = "1";
}

main().catch((err) => showError(null, { error: "page", message: String(err) }));
