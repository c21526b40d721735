// impactometer page: the trace in, the identification, the map, the valve strategy, a live
// replay over the WebSocket and the loaded maps. Uses only the public API of the same origin.

import { readTrace, detectFormat, CONTENT_TYPES } from "./traces.js";
import { TracePlot, StrategyPlot, COLORS, drawMap } from "./charts.js";
import { LiveReplay, decimalsForSigma } from "./live.js";
import { ImpactList } from "./record.js";

const $ = (id) => document.getElementById(id);

// ---- API access and problems ------------------------------------------------------------------

/** An RFC 9457 problem (or something shaped like one when the server gave no document). */
export class Problem extends Error {
  constructor(p) {
    super(p.title || "Error");
    this.problem = p;
  }
}

/** fetch() that returns parsed JSON, or throws a Problem with the server's title and detail. */
export async function api(url, init) {
  let resp;
  try {
    resp = await fetch(url, init);
  } catch (e) {
    throw new Problem({
      title: "Cannot reach the server",
      detail: `${init && init.method ? init.method : "GET"} ${url} failed: ${e.message}`,
    });
  }
  const ctype = resp.headers.get("content-type") || "";
  const text = await resp.text();
  let doc = null;
  if (ctype.includes("json")) {
    try { doc = JSON.parse(text); } catch (e) { doc = null; }
  }
  if (!resp.ok) {
    if (doc && typeof doc === "object" && (doc.title || doc.detail)) {
      throw new Problem({ status: resp.status, ...doc });
    }
    throw new Problem({
      status: resp.status,
      title: `HTTP ${resp.status} ${resp.statusText || ""}`.trim(),
      detail: text.slice(0, 300) || `${url} answered ${resp.status} with no body`,
    });
  }
  if (doc === null) {
    throw new Problem({ status: resp.status, title: "Unexpected answer", detail: `${url} did not answer JSON` });
  }
  return doc;
}

/** Renders a problem into a container (title, detail, field, status and type). */
export function showProblem(container, err, context) {
  const p = err instanceof Problem ? err.problem
    : { title: context || "Something went wrong", detail: String(err && err.message ? err.message : err) };
  container.textContent = "";
  const box = document.createElement("div");
  box.className = "problem";
  const t = document.createElement("span");
  t.className = "problem-title";
  t.textContent = p.title || "Error";
  const d = document.createElement("span");
  d.className = "problem-detail";
  d.textContent = p.detail || "";
  box.append(t, d);
  const meta = [];
  if (p.field) meta.push(`field: ${p.field}`);
  if (p.status) meta.push(`status ${p.status}`);
  if (p.type) meta.push(p.type);
  if (meta.length) {
    const m = document.createElement("span");
    m.className = "problem-meta";
    m.textContent = meta.join(" · ");
    box.append(m);
  }
  box.dataset.title = p.title || "";
  box.dataset.detail = p.detail || "";
  container.appendChild(box);
}

const clear = (el) => { el.textContent = ""; };

// ---- number formatting ------------------------------------------------------------------------

function setValue(id, value, sigma, fallback) {
  const d = decimalsForSigma(sigma, fallback);
  const v = $(`${id}-value`), s = $(`${id}-sigma`);
  v.textContent = Number.isFinite(value) ? value.toFixed(d) : String(value);
  v.dataset.value = String(value);
  v.dataset.decimals = String(d);
  s.textContent = Number.isFinite(sigma) ? `± ${sigma.toFixed(d)}` : "± (not available)";
  s.dataset.value = String(sigma);
}

const kPa = (pa) => (pa == null ? "–" : `${(pa / 1000).toLocaleString("en", { maximumFractionDigits: 3 })} kPa`);
const ms = (s, d = 2) => `${(s * 1000).toFixed(d)} ms`;

// ---- state ------------------------------------------------------------------------------------

const state = {
  file: null,      // {name, buffer, format, source}
  trace: null,     // parsed trace or null
  maps: new Map(), // id -> MapInfo (from GET /v1/maps)
  mapDetail: new Map(),
  ident: null,     // last IdentifyResponse
  generation: 0,   // bumps on every identify, to drop stale answers
};

let tracePlot, strategyPlot, live, impacts;

// ---- server status and maps -------------------------------------------------------------------

async function loadStatus() {
  const pill = $("server-status");
  try {
    const r = await api("/readyz");
    pill.textContent = `server ${r.status || "ready"}: ${r.maps} map${r.maps === 1 ? "" : "s"}`;
    pill.className = "status-pill ok";
  } catch (e) {
    pill.textContent = `server: ${e.problem ? e.problem.title : "unreachable"}`;
    pill.className = "status-pill bad";
    pill.title = e.problem ? e.problem.detail || "" : "";
  }
}

function rigSummary(r) {
  if (!r) return "–";
  const parts = [];
  if (r.piston_mass_kg != null) parts.push(`piston ${r.piston_mass_kg} kg`);
  if (r.bore_diameter_m != null) parts.push(`bore ${(r.bore_diameter_m * 1000).toFixed(0)} mm`);
  if (r.rod_diameter_m != null) parts.push(`rod ${(r.rod_diameter_m * 1000).toFixed(0)} mm`);
  if (r.stroke_m != null) parts.push(`stroke ${(r.stroke_m * 1000).toFixed(0)} mm`);
  if (r.contact && r.contact.model) parts.push(`bumper ${r.contact.model.replace(/_/g, " ")}`);
  if (r.initial_gauge_pressure_pa != null) parts.push(`default charge ${kPa(r.initial_gauge_pressure_pa)}`);
  return parts.join(", ");
}

function axisText(a, scale = 1, digits = 3) {
  if (!a) return "–";
  const f = (v) => (v / scale).toLocaleString("en", { maximumFractionDigits: digits });
  return `${f(a.min)} – ${f(a.max)} (${a.nodes} nodes)`;
}

function provenance(m) {
  const g = m.generation || {};
  let s;
  if (g.source === "simulation") {
    const st = g.settings || {};
    s = `simulated by impactometer ${g.built_by || "?"}`;
    if (st.sample_rate_hz) s += `, ${st.sample_rate_hz / 1000} kHz`;
    if (st.duration_s) s += `, ${st.duration_s * 1000} ms per scenario`;
  } else if (g.source === "measurements") {
    s = `${(g.traces || []).length} labelled lab traces`;
  } else {
    s = g.source || "–";
  }
  const features = Array.isArray(m.features) ? `${m.features.length} features` : "";
  return [s, features, m.checksum ? `checksum ${m.checksum.slice(0, 19)}…` : ""].filter(Boolean).join("; ");
}

async function loadMaps() {
  const tbody = $("maps-table").querySelector("tbody");
  const select = $("map-select");
  try {
    const maps = await api("/v1/maps");
    state.maps.clear();
    tbody.textContent = "";
    for (const m of maps) {
      state.maps.set(m.id, m);
      const tr = document.createElement("tr");
      tr.dataset.mapId = m.id;
      const cells = [
        m.id, m.description, rigSummary(m.rig), axisText(m.mass_kg, 1, 2),
        axisText(m.velocity_m_s, 1, 3), axisText(m.pressure_pa, 1000, 1), provenance(m),
      ];
      cells.forEach((c, i) => {
        const td = document.createElement(i === 0 ? "th" : "td");
        if (i === 0) { td.scope = "row"; td.className = "mono"; }
        td.textContent = c;
        if (i === 6 && m.checksum) td.title = m.checksum;
        tr.appendChild(td);
      });
      tbody.appendChild(tr);
      if (![...select.options].some((o) => o.value === m.id)) {
        const o = document.createElement("option");
        o.value = m.id;
        o.textContent = m.id;
        o.title = m.description || m.id;
        select.appendChild(o);
      }
    }
    if (maps.length === 0) {
      tbody.textContent = "";
      const tr = document.createElement("tr");
      const td = document.createElement("td");
      td.colSpan = 7;
      td.className = "placeholder";
      td.textContent = "No maps loaded.";
      tr.appendChild(td);
      tbody.appendChild(tr);
    }
  } catch (e) {
    tbody.textContent = "";
    showProblem($("maps-problem"), e, "Could not list the maps");
  }
}

async function mapDetail(id) {
  if (state.mapDetail.has(id)) return state.mapDetail.get(id);
  const m = await api(`/v1/maps/${encodeURIComponent(id)}`);
  state.mapDetail.set(id, m);
  return m;
}

// ---- input ------------------------------------------------------------------------------------

function markFromFile(which, on) {
  $(`${which}-from-file`).hidden = !on;
}

/** Fills the option controls from what the file (or the example's description) says. */
function applyFileOptions(trace, examplePressure) {
  const p = $("pressure-input");
  const pressure = trace && trace.pressure != null ? trace.pressure : examplePressure;
  if (pressure != null) {
    p.value = String(pressure / 1000);
    p.dataset.pa = String(pressure);
    p.dataset.text = p.value;
    markFromFile("pressure", true);
    $("pressure-from-file").textContent = trace && trace.pressure != null ? "from the file" : "from the example's name";
  } else {
    delete p.dataset.pa;
    delete p.dataset.text;
    markFromFile("pressure", false);
  }
  const f = (trace && trace.fields) || {};
  const sel = $("map-select");
  if (f.map_id) {
    if (![...sel.options].some((o) => o.value === f.map_id)) {
      const o = document.createElement("option");
      o.value = f.map_id;
      o.textContent = `${f.map_id} (named by the file)`;
      sel.appendChild(o);
    }
    sel.value = f.map_id;
  }
  markFromFile("map", !!f.map_id);
  if (f.method && [...$("method-select").options].some((o) => o.value === f.method)) {
    $("method-select").value = f.method;
  }
  markFromFile("method", !!f.method);
  if (f.feature_set && [...$("feature-select").options].some((o) => o.value === f.feature_set)) {
    $("feature-select").value = f.feature_set;
  }
  markFromFile("feature", !!f.feature_set);
  const rate = $("rate-input");
  rate.placeholder = trace && trace.format !== "csv" ? "from the file"
    : trace && trace.rateFromFile ? `from the time stamps (${trace.sampleRate} Hz)` : "needed without time stamps";
}

/** The pressure to send (Pa), or null for the map default. */
function pressurePa() {
  const p = $("pressure-input");
  const text = p.value.trim();
  if (text === "") return null;
  if (p.dataset.text === text && p.dataset.pa) return Number(p.dataset.pa);
  const v = Number(text);
  return Number.isFinite(v) ? v * 1000 : NaN;
}

function options() {
  return {
    pressure: pressurePa(),
    mapId: $("map-select").value || null,
    method: $("method-select").value || null,
    featureSet: $("feature-select").value || null,
    rate: $("rate-input").value.trim() === "" ? null : Number($("rate-input").value),
  };
}

function fileInfo() {
  const box = $("file-info");
  box.textContent = "";
  const f = state.file;
  if (!f) return;
  const dl = document.createElement("dl");
  const add = (k, v) => {
    const dt = document.createElement("dt"); dt.textContent = k;
    const dd = document.createElement("dd"); dd.textContent = v;
    dl.append(dt, dd);
  };
  add("File", `${f.name} (${(f.buffer.byteLength / 1024).toFixed(1)} KiB, ${f.source})`);
  const t = state.trace;
  if (t) {
    add("Format", t.formatLabel);
    add("Samples", `${t.force.length.toLocaleString("en")} at ${t.sampleRate.toLocaleString("en")} Hz (${(t.force.length / t.sampleRate * 1000).toFixed(1)} ms)`);
    add("Channels", t.accel ? "contact force, piston acceleration" : "contact force");
    if (t.channels.length) add("Channels read", t.channels.join("; "));
    if (t.warnings.length) add("Reading", t.warnings.join(" "));
  } else {
    add("Format", `${f.format.toUpperCase()} (the server could not read it: see the problem)`);
  }
  box.appendChild(dl);
}

/** Reads the file's samples on the server (POST /v1/read: the identification's own reader). */
async function readOnServer() {
  const f = state.file;
  clear($("trace-note"));
  f.readRate = options().rate;
  try {
    state.trace = await readTrace(api, f.name, f.buffer, f.readRate);
  } catch (e) {
    state.trace = null;
    const note = document.createElement("p");
    note.className = "note";
    const p = e.problem || { title: e.message };
    note.textContent = `The server could not read the samples of this file (${p.title}${p.detail ? `: ${p.detail}` : ""}).`;
    $("trace-note").appendChild(note);
  }
}

async function loadFile(name, buffer, source, examplePressure) {
  live.reset();
  state.file = { name, buffer, format: detectFormat(name), source };
  // The last file's problems go now: the read below waits for the server.
  clear($("input-problem"));
  clear($("result-problem"));
  await readOnServer();
  applyFileOptions(state.trace, examplePressure);
  fileInfo();
  if (state.trace) {
    tracePlot.show(state.trace);
    $("trace-plot").setAttribute("aria-label",
      `Plot of ${name}: contact force${state.trace.accel ? " and piston acceleration" : ""} against time; the events found are listed below it`);
  } else {
    tracePlot.destroy();
    $("trace-plot").textContent = "";
  }
  clear($("trace-markers"));
  $("identify-button").disabled = false;
  live.setTrace(state.trace, name);
  await identify();
}

async function readFile(file) {
  const buf = await file.arrayBuffer();
  await loadFile(file.name, buf, "your file");
}

async function loadExample() {
  const sel = $("example-select");
  const name = sel.value;
  const status = $("identify-status");
  status.textContent = `Loading ${name}…`;
  try {
    const resp = await fetch(`/examples/${encodeURIComponent(name)}`);
    if (!resp.ok) {
      throw new Problem({ status: resp.status, title: `Example not available (HTTP ${resp.status})`, detail: `GET /examples/${name}` });
    }
    const buf = await resp.arrayBuffer();
    const opt = sel.selectedOptions[0];
    const p = opt && opt.dataset.pressurePa ? Number(opt.dataset.pressurePa) : null;
    await loadFile(name, buf, "shipped example", p);
  } catch (e) {
    status.textContent = "";
    showProblem($("input-problem"), e, "Could not load the example");
  }
}

/** The identify request for the loaded file and the chosen options. */
function identifyRequest() {
  const f = state.file;
  const o = options();
  const q = new URLSearchParams();
  // The record keeps who asked: the page says it is the page.
  const hdr = { Accept: "application/json, application/problem+json", "X-Client": "impactometer-page" };
  let body;
  if (f.format === "json") {
    hdr["Content-Type"] = CONTENT_TYPES.json;
    const doc = state.trace && state.trace.json ? { ...state.trace.json } : null;
    if (doc) {
      if (o.pressure === null) delete doc.initial_gauge_pressure_pa;
      else doc.initial_gauge_pressure_pa = o.pressure;
      if (o.mapId) doc.map_id = o.mapId; else delete doc.map_id;
      if (o.method && (o.method !== "auto" || doc.method)) doc.method = o.method;
      if (o.featureSet) doc.feature_set = o.featureSet; else delete doc.feature_set;
      body = JSON.stringify(doc);
    } else {
      body = f.buffer; // not readable here: let the server say what is wrong
    }
  } else {
    hdr["Content-Type"] = CONTENT_TYPES[f.format];
    if (f.format === "csv" && o.rate != null) q.set("sample_rate_hz", String(o.rate));
    if (o.pressure !== null) q.set("initial_gauge_pressure_pa", String(o.pressure));
    if (o.method && o.method !== "auto") q.set("method", o.method);
    if (o.featureSet) q.set("feature_set", o.featureSet);
    if (o.mapId) q.set("map_id", o.mapId);
    body = f.buffer;
  }
  const qs = q.toString();
  return { url: `/v1/identify${qs ? `?${qs}` : ""}`, init: { method: "POST", headers: hdr, body } };
}

// ---- identification ---------------------------------------------------------------------------

function resetResults() {
  $("result-body").hidden = true;
  $("result-empty").hidden = false;
  $("strategy-body").hidden = true;
  $("strategy-empty").hidden = false;
  clear($("strategy-problem"));
  clear($("map-problem"));
  clear($("map-caption"));
  $("map-plot").textContent = "";
  if (tracePlot) tracePlot.mark(null);
  clear($("trace-markers"));
}

async function identify() {
  if (!state.file) return;
  if (state.file.format === "csv" && !(state.trace && state.trace.rateFromFile)
      && options().rate !== state.file.readRate) {
    await readOnServer(); // the sample rate was given since
    if (state.trace) { tracePlot.show(state.trace); live.setTrace(state.trace, state.file.name); fileInfo(); }
  }
  const gen = ++state.generation;
  const status = $("identify-status");
  const btn = $("identify-button");
  clear($("input-problem"));
  clear($("result-problem"));
  const o = options();
  if (Number.isNaN(o.pressure)) {
    showProblem($("input-problem"), new Problem({ title: "Invalid pressure", detail: "The initial gauge pressure must be a number of kPa, or blank for the map default." }));
    return;
  }
  status.textContent = "Identifying…";
  btn.disabled = true;
  try {
    const { url, init } = identifyRequest();
    const r = await api(url, init);
    if (gen !== state.generation) return;
    state.ident = r;
    status.textContent = `Identified in ${r.compute_time_us.toFixed(0)} µs of server time.`;
    renderIdentification(r);
    renderMarkers(r);
    renderMap(r, gen);
    runStrategy(r, gen);
    if (state.file.source !== "the impact record") {
      // The record is written behind the answer: read the list now and once more a moment
      // later, so the new impact shows even when its row lands after the first read.
      impacts.load();
      setTimeout(() => impacts.load(), 1500);
    }
  } catch (e) {
    if (gen !== state.generation) return;
    state.ident = null;
    status.textContent = "";
    resetResults();
    showProblem($("input-problem"), e, "Identification failed");
    showProblem($("result-problem"), e, "Identification failed");
  } finally {
    if (gen === state.generation) btn.disabled = false;
  }
}

const METHOD_NAMES = { response_map: "response map", peak_to_peak: "peak-to-peak", auto: "auto" };

function boundaryWords(r, map) {
  const b = r.boundary || {};
  const ptp = r.method === "peak_to_peak";
  const m = map ? map.mass_kg : null, v = map ? map.velocity_m_s : null;
  const out = [];
  const lim = (a, k, unit, d) => (a ? ` (${a[k].toFixed(d)} ${unit})` : "");
  if (b.mass_low) out.push(ptp ? `The mass is below the map's mass range${lim(m, "min", "kg", 1)}.` : `The mass sits at the map's smallest mass${lim(m, "min", "kg", 1)}: the striking mass may be lighter.`);
  if (b.mass_high) out.push(ptp ? `The mass is above the map's mass range${lim(m, "max", "kg", 1)}.` : `The mass sits at the map's largest mass${lim(m, "max", "kg", 1)}: the striking mass may be heavier.`);
  if (b.velocity_low) out.push(ptp ? `The velocity is below the map's velocity range${lim(v, "min", "m/s", 3)}.` : `The velocity sits at the map's lowest velocity${lim(v, "min", "m/s", 3)}: the impact may be slower.`);
  if (b.velocity_high) out.push(ptp ? `The velocity is above the map's velocity range${lim(v, "max", "m/s", 3)}.` : `The velocity sits at the map's highest velocity${lim(v, "max", "m/s", 3)}: the impact may be faster.`);
  return out;
}

function renderIdentification(r) {
  $("result-empty").hidden = true;
  $("result-body").hidden = false;
  $("result-body").dataset.generation = String(state.generation);
  setValue("mass", r.mass_kg, r.uncertainty.mass_kg, 2);
  setValue("velocity", r.velocity_m_s, r.uncertainty.velocity_m_s, 3);
  setValue("height", r.drop_height_m, r.uncertainty.drop_height_m, 3);
  setValue("energy", r.energy_j, r.uncertainty.energy_j, 1);
  $("result-sigma-note").textContent = r.method === "peak_to_peak"
    ? "± one standard deviation (1σ): the map's peak-to-peak error model for this noise level, measured on held-out impacts when the map was built."
    : "± one standard deviation (1σ), from the features' sensitivity and the measured noise, scaled by the map's calibration on held-out impacts (the 2σ interval holds the truth in about 95% of impacts).";

  renderAnalysis(r.analysis);
  renderBudget(r);

  const facts = $("fit-facts");
  facts.textContent = "";
  const add = (k, v, id) => {
    const dt = document.createElement("dt"); dt.textContent = k;
    const dd = document.createElement("dd"); dd.textContent = v;
    if (id) dd.id = id;
    facts.append(dt, dd);
  };
  const ft = r.features || {};
  add("Method", `${METHOD_NAMES[r.method] || r.method}${r.feature_set ? `, features: ${r.feature_set.replace(/_/g, " ")}` : ""}`);
  add("Map", r.map_id);
  add("Initial pressure", `${kPa(r.initial_gauge_pressure_pa)} (${r.pressure_source === "request" ? "as given" : "the map rig's default"})`);
  const VERDICTS = {
    good: "good: the map's rig explains this trace",
    poor: "poor: worse than the map's own drops fit; use with care",
    mismatch: "mismatch: the map's rig does not explain this trace (calibrate, or use a map of this rig)",
  };
  if (r.fit) {
    add("Fit verdict", `${VERDICTS[r.fit.verdict] || r.fit.verdict} (reduced χ² ${r.fit.reduced_chi_square.toPrecision(3)})`, "fit-verdict");
    $("fit-verdict").dataset.verdict = r.fit.verdict;
  } else {
    add("Fit verdict", "not assessed: the pressure is outside the map", "fit-verdict");
  }
  if (r.method === "peak_to_peak") {
    add("Residual L (Eq. 21)", "peak-to-peak is a direct computation from the impulse and the acceleration (the fit above is judged on the map's features)", "fit-residual");
  } else {
    add("Residual L (Eq. 21)", r.residual.toExponential(3), "fit-residual");
  }
  add("Noise RMS (baseline)", `${ft.noise_rms_n != null ? ft.noise_rms_n.toFixed(2) : "–"} N over ${ft.baseline_samples} samples, offset ${ft.offset_n != null ? ft.offset_n.toFixed(2) : "–"} N removed`);
  add("Onset", `${ms(r.onset_s, 3)} into the trace`);
  add("Decision", `${ms(r.decision_time_s)} after contact`);
  add("Server compute time", `${r.compute_time_us.toFixed(1)} µs`);

  const w = $("warnings");
  w.textContent = "";
  w.classList.toggle("none", r.warnings.length === 0);
  if (r.warnings.length === 0) {
    const li = document.createElement("li");
    li.textContent = "None.";
    w.appendChild(li);
  }
  for (const text of r.warnings) {
    const li = document.createElement("li");
    li.textContent = text;
    w.appendChild(li);
  }

  const map = state.maps.get(r.map_id);
  const words = boundaryWords(r, map);
  const bp = $("boundary");
  bp.textContent = words.length ? words.join(" ") : "Inside the map's range in both mass and velocity.";
  bp.className = words.length ? "boundary-flag" : "boundary-ok";
  bp.dataset.flags = Object.entries(r.boundary).filter(([, v]) => v).map(([k]) => k).join(" ");
}

// The uncertainty budget of the answer (GUM-style: uncorrelated components added in
// quadrature, the total the stated 1σ), beside the estimate.
const BUDGET_SOURCES = {
  noise: "Noise (the features' measured noise through the fit)",
  map: "Map (interpolation, from its calibration on held-out impacts)",
  force_sensitivity: "Chain: force sensitivity (declared tolerance)",
  acceleration_sensitivity: "Chain: acceleration sensitivity (declared tolerance)",
  chain: "Chain (the calibration's fitted chain fields)",
  rig: "Rig (the calibration's fitted rig fields)",
  total: "Total (the stated 1σ)",
};

function renderBudget(r) {
  const body = $("budget-table").querySelector("tbody");
  body.textContent = "";
  const b = r.budget;
  const rows = b ? [...b.terms, b.total] : [{ source: "total", mass_kg: r.uncertainty.mass_kg, velocity_m_s: r.uncertainty.velocity_m_s }];
  const dm = decimalsForSigma(r.uncertainty.mass_kg, 2) + 1, dv = decimalsForSigma(r.uncertainty.velocity_m_s, 3) + 1;
  for (const t of rows) {
    const tr = document.createElement("tr");
    tr.dataset.source = t.source;
    if (t.source === "total") tr.className = "total";
    const th = document.createElement("th");
    th.scope = "row";
    th.textContent = BUDGET_SOURCES[t.source] || t.source;
    tr.appendChild(th);
    for (const [v, d] of [[t.mass_kg, dm], [t.velocity_m_s, dv]]) {
      const td = document.createElement("td");
      td.className = "num";
      td.textContent = Number.isFinite(v) ? v.toFixed(d) : "–";
      td.dataset.value = String(v);
      tr.appendChild(td);
    }
    body.appendChild(tr);
  }
  $("budget-note").textContent = b
    ? "Each row one source of error, as a 1σ on the estimate; the total is their quadrature sum (correlated terms between mass and velocity are kept in the drop height and energy)."
    : "This answer lists no budget: its 1σ is the total.";
}

// The instrumented-impact analysis of the answer (absent when the request opted out).
const ANALYSIS_ROWS = [
  ["Peak force", "peak_force_n", 1e-3, "kN", 3],
  ["Time of peak", "time_of_peak_s", 1e3, "ms", 2],
  ["Deflection at peak", "deflection_at_peak_m", 1e3, "mm", 2],
  ["Energy at peak", "energy_at_peak_j", 1, "J", 1],
  ["Maximum deflection", "max_deflection_m", 1e3, "mm", 2],
  ["Absorbed energy", "absorbed_energy_j", 1, "J", 1],
  ["Rebound velocity", "rebound_velocity_m_s", 1, "m/s", 3],
  ["Coefficient of restitution", "coefficient_of_restitution", 1, "", 3],
  ["Impulse", "impulse_n_s", 1, "N·s", 2],
  ["Contact duration", "contact_duration_s", 1e3, "ms", 2],
];

function renderAnalysis(a) {
  const table = $("analysis-table");
  const empty = $("analysis-empty");
  const tb = table.querySelector("tbody");
  tb.textContent = "";
  table.hidden = !a;
  $("analysis-note").hidden = !a;
  empty.hidden = !!a;
  if (!a) {
    empty.textContent = "No analysis in this answer.";
    return;
  }
  for (const [label, key, scale, unit, digits] of ANALYSIS_ROWS) {
    const q = a[key];
    if (!q) continue;
    const tr = document.createElement("tr");
    tr.dataset.quantity = key;
    const th = document.createElement("th");
    th.scope = "row";
    th.textContent = label;
    const td = document.createElement("td");
    const v = document.createElement("span");
    v.className = "num";
    v.textContent = (q.value * scale).toFixed(digits);
    v.dataset.value = String(q.value);
    const pm = document.createElement("span");
    pm.className = "pm";
    const sig = q.sigma * scale;
    // A sigma below the value's last digit is shown to one significant digit, never as 0.
    const sigText = Number(sig.toFixed(digits)) === 0 ? sig.toPrecision(1) : sig.toFixed(digits);
    pm.textContent = q.sigma > 0 ? `± ${sigText}` : "";
    const u = document.createElement("span");
    u.className = "unit";
    u.textContent = `${unit}${q.basis === "measured" ? " (measured)" : ""}`;
    td.append(v, " ", pm, " ", u);
    tr.append(th, td);
    tb.appendChild(tr);
  }
  if (!a.contact_ended) {
    empty.hidden = false;
    empty.textContent = "The contact had not ended within the trace: the quantities at its end are at the last sample.";
  }
}

function renderMarkers(r) {
  const f = r.features;
  const decision = r.onset_s + r.decision_time_s;
  const lines = [
    { x: f.onset_s * 1000, label: "onset", color: COLORS.onset },
    { x: f.reference_s * 1000, label: "", color: COLORS.reference, dash: [3, 3], width: 1 },
    { x: f.first_peak_s * 1000, label: "peak 1", color: COLORS.peak, dash: [2, 3], width: 1 },
  ];
  const points = [];
  const canPoint = !!state.trace;
  if (canPoint) points.push({ x: f.first_peak_s * 1000, y: tracePlot.forceAt(f.first_peak_s * 1000), scale: "N", color: COLORS.peak });
  if (f.second_peak_s != null) {
    lines.push({ x: f.second_peak_s * 1000, label: "peak 2", color: COLORS.peak, dash: [2, 3], width: 1 });
    if (canPoint) points.push({ x: f.second_peak_s * 1000, y: tracePlot.forceAt(f.second_peak_s * 1000), scale: "N", color: COLORS.peak });
  }
  lines.push({ x: decision * 1000, label: "decision", color: COLORS.decision, width: 2 });
  tracePlot.mark({
    band: { from: f.window_start_s * 1000, to: f.window_end_s * 1000 },
    lines,
    points,
  });
  const ul = $("trace-markers");
  ul.textContent = "";
  const item = (cls, text, key, value) => {
    const li = document.createElement("li");
    li.className = cls;
    li.textContent = text;
    li.dataset.marker = key;
    li.dataset.ms = String(value);
    ul.appendChild(li);
  };
  item("swatch-onset", `onset ${ms(f.onset_s, 3)}`, "onset", f.onset_s * 1000);
  item("swatch-window", `feature window ${ms(f.window_start_s)} – ${ms(f.window_end_s)}`, "window", f.window_start_s * 1000);
  item("swatch-reference", `t_ref (50% of the first peak) ${ms(f.reference_s, 3)}`, "reference", f.reference_s * 1000);
  item("swatch-peak", `first peak ${ms(f.first_peak_s, 3)}`, "peak1", f.first_peak_s * 1000);
  if (f.second_peak_s != null) {
    item("swatch-peak", `second peak ${ms(f.second_peak_s, 3)}${f.second_peak_confirmed_s != null ? ` (confirmed at ${ms(f.second_peak_confirmed_s)})` : ""}`, "peak2", f.second_peak_s * 1000);
  }
  item("swatch-decision", `decision ${ms(decision)} (${ms(r.decision_time_s)} after contact)`, "decision", decision * 1000);
  if (!state.trace) {
    const li = document.createElement("li");
    li.textContent = "(times from the identification; the samples could not be plotted)";
    ul.appendChild(li);
  }
}

async function renderMap(r, gen) {
  clear($("map-problem"));
  try {
    const map = await mapDetail(r.map_id);
    if (gen !== state.generation) return;
    const withEllipse = drawMap($("map-plot"), map, r);
    const pIn = r.initial_gauge_pressure_pa >= map.pressure_pa.min && r.initial_gauge_pressure_pa <= map.pressure_pa.max;
    $("map-plot").setAttribute("aria-label",
      `Map ${map.id} at ${kPa(r.initial_gauge_pressure_pa)}: the estimate ${r.mass_kg.toFixed(2)} kg, ${r.velocity_m_s.toFixed(3)} m/s against the map's range`);
    $("map-caption").textContent =
      `Map "${map.id}" at ${kPa(r.initial_gauge_pressure_pa)}: mass ${axisText(map.mass_kg, 1, 2)} kg × velocity ${axisText(map.velocity_m_s, 1, 3)} m/s; `
      + (pIn ? `the map is interpolated along pressure between its ${map.pressure_pa.nodes} pressure nodes (${kPa(map.pressure_pa.min)} – ${kPa(map.pressure_pa.max)}). `
        : `this pressure is outside the map's ${kPa(map.pressure_pa.min)} – ${kPa(map.pressure_pa.max)}. `)
      + (withEllipse
        ? "Ellipses: 1σ (filled) and 2σ (dashed), tilted by the correlation of the mass and velocity errors the API reports."
        : "No uncertainty ellipse: the uncertainty is not finite.");
  } catch (e) {
    if (gen !== state.generation) return;
    showProblem($("map-problem"), e, "Could not read the map");
  }
}

// ---- valve strategy ---------------------------------------------------------------------------

const STRATEGY_NAMES = { closed: "closed", constant_opening: "constant opening", real_time: "real-time control" };

async function runStrategy(r, gen) {
  clear($("strategy-problem"));
  const empty = $("strategy-empty");
  empty.hidden = false;
  empty.textContent = "Simulating the three valve strategies (POST /v1/strategy)…";
  $("strategy-body").hidden = true;
  try {
    const s = await api("/v1/strategy", {
      method: "POST",
      headers: { "Content-Type": "application/json", Accept: "application/json, application/problem+json" },
      body: JSON.stringify({
        mass_kg: r.mass_kg,
        velocity_m_s: r.velocity_m_s,
        initial_gauge_pressure_pa: r.initial_gauge_pressure_pa,
        simulate: true,
      }),
    });
    if (gen !== state.generation) return;
    renderStrategy(s, r);
  } catch (e) {
    if (gen !== state.generation) return;
    empty.hidden = true;
    showProblem($("strategy-problem"), e, "Could not compute the valve strategy");
  }
}

function renderStrategy(s, r) {
  const rec = s.recommendation;
  $("strategy-empty").hidden = true;
  $("strategy-body").hidden = false;
  const parts = [`Recommended: ${STRATEGY_NAMES[rec.strategy] || rec.strategy}`];
  if (rec.strategy !== "closed") parts.push(`base opening ${rec.opening.toFixed(3)} from ${ms(rec.act_at_s, 1)} after contact`);
  if (rec.set_point_pa != null) parts.push(`regulator set point ${kPa(rec.set_point_pa)}`);
  parts.push(`best constant opening ${rec.best_constant_opening.toFixed(3)}`);
  parts.push(`valve lag ${ms(rec.valve_lag_s, 1)}`);
  parts.push(rec.source === "optimized" ? "optimised by direct simulation" : `source: ${rec.source}`);
  $("strategy-summary").textContent = `${parts.join("; ")}.`;
  $("strategy-summary").dataset.strategy = rec.strategy;

  const tbody = $("strategy-table").querySelector("tbody");
  tbody.textContent = "";
  for (const key of ["closed", "constant_opening", "real_time"]) {
    const p = rec[key];
    const tr = document.createElement("tr");
    tr.dataset.strategy = key;
    if (key === rec.strategy) tr.className = "recommended";
    const th = document.createElement("th");
    th.scope = "row";
    th.textContent = STRATEGY_NAMES[key];
    if (key === rec.strategy) {
      const b = document.createElement("span");
      b.className = "badge";
      b.textContent = "recommended";
      th.appendChild(b);
    }
    tr.appendChild(th);
    const cells = [
      [(p.peak_force_n / 1000).toFixed(3), p.peak_force_n],
      [key === "closed" ? "–" : `${(p.reduction * 100).toFixed(1)} %`, p.reduction],
      [p.peak_deceleration_m_s2.toFixed(1), p.peak_deceleration_m_s2],
      [(p.stroke_used_m * 1000).toFixed(1), p.stroke_used_m],
    ];
    for (const [text, value] of cells) {
      const td = document.createElement("td");
      td.className = "num";
      td.textContent = text;
      td.dataset.value = String(value);
      tr.appendChild(td);
    }
    const td = document.createElement("td");
    td.textContent = p.bottomed_out ? "yes" : "no";
    if (p.bottomed_out) td.className = "boundary-flag";
    tr.appendChild(td);
    tbody.appendChild(tr);
  }
  const note = $("strategy-note");
  note.hidden = !rec.note;
  note.textContent = rec.note || "";

  const mr = r.valve_strategy;
  $("strategy-map-rec").textContent = mr
    ? `The strategy map, interpolated in the identification's answer, recommends ${STRATEGY_NAMES[mr.strategy] || mr.strategy} (best constant opening ${mr.best_constant_opening.toFixed(3)}, closed-valve peak ${(mr.closed.peak_force_n / 1000).toFixed(3)} kN); the table and plot are the direct simulation.`
    : "No strategy map fits this map's rig: the identification carried no valve recommendation.";

  if (s.histories) {
    strategyPlot.show(s.histories, rec.strategy, rec.act_at_s);
  } else {
    $("strategy-plot").textContent = "The server returned no force histories.";
  }
}

// ---- wiring -----------------------------------------------------------------------------------

function wire() {
  const input = $("file-input");
  input.addEventListener("change", () => {
    if (input.files && input.files[0]) readFile(input.files[0]).catch((e) => showProblem($("input-problem"), e, "Could not read the file"));
  });
  const zone = $("input-panel");
  const dz = $("drop-zone");
  ["dragenter", "dragover"].forEach((t) => zone.addEventListener(t, (e) => {
    e.preventDefault();
    dz.classList.add("dragover");
  }));
  ["dragleave", "drop"].forEach((t) => zone.addEventListener(t, (e) => {
    e.preventDefault();
    if (t === "dragleave" && zone.contains(e.relatedTarget)) return;
    dz.classList.remove("dragover");
  }));
  zone.addEventListener("drop", (e) => {
    const f = e.dataTransfer && e.dataTransfer.files && e.dataTransfer.files[0];
    if (f) readFile(f).catch((err) => showProblem($("input-problem"), err, "Could not read the file"));
  });
  $("example-load").addEventListener("click", loadExample);
  $("identify-button").addEventListener("click", identify);
  $("trace-zoom-in").addEventListener("click", () => tracePlot.zoom(0.6));
  $("trace-zoom-out").addEventListener("click", () => tracePlot.zoom(1 / 0.6));
  $("trace-pan-left").addEventListener("click", () => tracePlot.pan(-0.2));
  $("trace-pan-right").addEventListener("click", () => tracePlot.pan(0.2));
  $("trace-reset").addEventListener("click", () => tracePlot.reset());
  $("trace-zoom-window").addEventListener("click", () => {
    const r = state.ident;
    if (!r) return;
    const f = r.features;
    const end = Math.max(f.window_end_s, r.onset_s + r.decision_time_s);
    tracePlot.zoomTo(f.window_start_s * 1000 - 2, end * 1000 + 3);
  });
}

function main() {
  // Shipped examples: their names say the pressure the CSV and UFF files do not carry.
  for (const o of $("example-select").options) {
    const m = /-(\d+(?:\.\d+)?)kPa\./.exec(o.value);
    if (m) o.dataset.pressurePa = String(Number(m[1]) * 1000);
  }
  tracePlot = new TracePlot($("trace-plot"));
  strategyPlot = new StrategyPlot($("strategy-plot"));
  live = new LiveReplay({
    plotEl: $("live-plot"),
    logEl: $("live-log"),
    statusEl: $("live-status"),
    problemEl: $("live-problem"),
    startBtn: $("live-start"),
    stopBtn: $("live-stop"),
    blockSel: $("live-block"),
    speedSel: $("live-speed"),
    formatSel: $("live-format"),
    options,
    showProblem,
    Problem,
  });
  impacts = new ImpactList({
    tableBody: $("impacts-table").querySelector("tbody"),
    statusEl: $("impacts-status"),
    problemEl: $("impacts-problem"),
    refreshBtn: $("impacts-refresh"),
    limitSel: $("impacts-limit"),
    api,
    showProblem,
    open: (name, buf, source) => loadFile(name, buf, source),
  });
  wire();
  loadStatus();
  loadMaps();
  impacts.load();
  document.body.dataset.ready = "true";
}

if (typeof window.uPlot === "undefined") {
  window.addEventListener("load", main);
} else {
  main();
}
