// Reading trace files in the browser, for plotting and for the live replay.
//
// The server is the authority on what a file means (POST /v1/identify parses it again); this
// module mirrors its rules (src/ingest) closely enough to plot what was sent: JSON as the API
// takes it, CSV with a header row of the rig doc's channel names, and UFF dataset 58 (ASCII)
// and 58b (binary) function records, one per channel.

export const STANDARD_GRAVITY = 9.80665;

export class TraceParseError extends Error {}

/** Which format a file is, from its name, then its first bytes. */
export function detectFormat(name, bytes) {
  const lower = (name || "").toLowerCase();
  if (lower.endsWith(".json")) return "json";
  if (lower.endsWith(".csv")) return "csv";
  if (lower.endsWith(".uff") || lower.endsWith(".unv")) return "uff";
  const head = new TextDecoder("latin1").decode(bytes.subarray(0, 256)).trimStart();
  if (head.startsWith("{")) return "json";
  if (head.startsWith("-1")) return "uff";
  return "csv";
}

export const CONTENT_TYPES = {
  json: "application/json",
  csv: "text/csv",
  uff: "application/x-uff",
};

/**
 * Parse a trace file.
 * Returns {format, formatLabel, sampleRate, force: Float64Array, accel: Float64Array|null,
 *          pressure: number|null, fields: {method, feature_set, map_id}, json: object|null}.
 * `sampleRateHint` is used for a CSV without a time_s column.
 */
export function parseTrace(name, buffer, sampleRateHint) {
  const bytes = new Uint8Array(buffer);
  const format = detectFormat(name, bytes);
  if (format === "json") return parseJson(bytes);
  if (format === "csv") return parseCsv(bytes, sampleRateHint);
  return parseUff(bytes);
}

function finiteArray(v, what) {
  if (!Array.isArray(v)) throw new TraceParseError(`${what} is not an array of numbers`);
  const out = new Float64Array(v.length);
  for (let i = 0; i < v.length; i++) {
    const x = v[i];
    if (typeof x !== "number" || !Number.isFinite(x)) {
      throw new TraceParseError(`${what}[${i}] is not a finite number`);
    }
    out[i] = x;
  }
  return out;
}

function parseJson(bytes) {
  let doc;
  try {
    doc = JSON.parse(new TextDecoder("utf-8").decode(bytes));
  } catch (e) {
    throw new TraceParseError(`not valid JSON (${e.message})`);
  }
  if (doc === null || typeof doc !== "object" || Array.isArray(doc)) {
    throw new TraceParseError("the JSON document is not an object");
  }
  const force = finiteArray(doc.force_n, "force_n");
  const accel = doc.piston_acceleration_m_s2 == null
    ? null : finiteArray(doc.piston_acceleration_m_s2, "piston_acceleration_m_s2");
  const rate = doc.sample_rate_hz;
  if (typeof rate !== "number" || !(rate > 0)) {
    throw new TraceParseError("sample_rate_hz is missing or not a positive number");
  }
  if (accel && accel.length !== force.length) {
    throw new TraceParseError("piston_acceleration_m_s2 and force_n differ in length");
  }
  return {
    format: "json",
    formatLabel: "JSON",
    sampleRate: rate,
    force,
    accel,
    pressure: typeof doc.initial_gauge_pressure_pa === "number" ? doc.initial_gauge_pressure_pa : null,
    fields: {
      method: typeof doc.method === "string" ? doc.method : null,
      feature_set: typeof doc.feature_set === "string" ? doc.feature_set : null,
      map_id: typeof doc.map_id === "string" ? doc.map_id : null,
    },
    json: doc,
  };
}

/** 1 / increment, rounded to 7 significant digits as the server does. */
export function rateFromIncrement(dt) {
  const r = 1 / dt;
  const rounded = Number(r.toExponential(6));
  return Number.isFinite(rounded) ? rounded : r;
}

function parseCsv(bytes, sampleRateHint) {
  let text;
  try {
    text = new TextDecoder("utf-8", { fatal: true }).decode(bytes);
  } catch (e) {
    throw new TraceParseError("the CSV is not UTF-8 text");
  }
  const lines = text.split(/\r?\n/).filter((l) => l.trim() !== "");
  if (lines.length === 0) throw new TraceParseError("empty CSV: expected a header row");
  const header = lines[0].split(",").map((h) => h.trim().replace(/^"+|"+$/g, ""));
  const col = (names) => header.findIndex((h) => names.includes(h));
  const fcol = col(["contact_force_n", "force_n"]);
  if (fcol < 0) {
    throw new TraceParseError(`no contact_force_n (or force_n) column among ${JSON.stringify(header)}`);
  }
  const acol = col(["piston_acceleration_m_s2"]);
  const tcol = col(["time_s"]);
  const n = lines.length - 1;
  const f = new Float64Array(n);
  const a = acol >= 0 ? new Float64Array(n) : null;
  const t = tcol >= 0 ? new Float64Array(n) : null;
  for (let i = 0; i < n; i++) {
    const cells = lines[i + 1].split(",").map((c) => c.trim());
    if (cells.length !== header.length) {
      throw new TraceParseError(`row ${i + 2}: ${cells.length} columns, the header has ${header.length}`);
    }
    const num = (c) => {
      const v = Number(cells[c]);
      if (cells[c] === "" || !Number.isFinite(v)) {
        throw new TraceParseError(`row ${i + 2}, column ${header[c]}: ${JSON.stringify(cells[c])} is not a number`);
      }
      return v;
    };
    f[i] = num(fcol);
    if (a) a[i] = num(acol);
    if (t) t[i] = num(tcol);
  }
  let rate;
  if (t) {
    if (n < 2) throw new TraceParseError("time_s: need at least two rows");
    const dt = (t[n - 1] - t[0]) / (n - 1);
    if (!(dt > 0)) throw new TraceParseError("time_s: times must increase");
    rate = rateFromIncrement(dt);
  } else if (sampleRateHint > 0) {
    rate = sampleRateHint;
  } else {
    throw new TraceParseError("the CSV has no time_s column: give the sample rate");
  }
  return {
    format: "csv",
    formatLabel: t ? "CSV (time column)" : "CSV",
    sampleRate: rate,
    rateFromFile: !!t,
    force: f,
    accel: a,
    pressure: null,
    fields: { method: null, feature_set: null, map_id: null },
    json: null,
  };
}

// ---- UFF 58 / 58b ---------------------------------------------------------------------------

class Cursor {
  constructor(bytes) { this.b = bytes; this.pos = 0; }
  line() {
    const b = this.b;
    if (this.pos >= b.length) return null;
    const start = this.pos;
    let end = b.indexOf(10, start);
    if (end < 0) end = b.length;
    this.pos = end + 1;
    let stop = end;
    if (stop > start && b[stop - 1] === 13) stop -= 1;
    return LATIN1.decode(b.subarray(start, stop));
  }
}
const LATIN1 = new TextDecoder("latin1");

function uffRecords(bytes) {
  const c = new Cursor(bytes);
  const out = [];
  for (;;) {
    let found = false;
    let l;
    while ((l = c.line()) !== null) {
      if (l.trim() === "-1") { found = true; break; }
      if (l.trim() !== "") {
        throw new TraceParseError(`record ${out.length + 1}: expected the delimiter '    -1', found ${JSON.stringify(l.slice(0, 40))}`);
      }
    }
    if (!found) break;
    const n = out.length + 1;
    const kindLine = c.line();
    if (kindLine === null) break;
    const header = kindLine.trim().split(/\s+/);
    const kind = header[0] || "";
    if (kind === "") {
      if (c.pos >= bytes.length) break;
      throw new TraceParseError(`record ${n}: missing dataset type after the delimiter`);
    }
    if (kind !== "58" && kind !== "58b") {
      throw new TraceParseError(`record ${n}: dataset type ${kind} is not supported (only 58 and 58b hold time histories)`);
    }
    const binary = kind === "58b";
    let nAscii = 11;
    if (binary && header[3] !== undefined) {
      nAscii = Number(header[3]);
      if (!(Number.isInteger(nAscii) && nAscii >= 11 && nAscii <= 64)) {
        throw new TraceParseError(`record ${n}: the 58b header announces ${header[3]} ASCII lines`);
      }
    }
    const lines = [];
    for (let k = 0; k < nAscii; k++) {
      const hl = c.line();
      if (hl === null) throw new TraceParseError(`record ${n}: truncated, the header ends at line ${k + 1} of ${nAscii}`);
      lines.push(hl);
    }
    const name = lines[0].trim();
    const r7 = lines[6].trim().split(/\s+/);
    if (r7.length < 5) throw new TraceParseError(`record ${n}: record 7 (data form) has ${r7.length} fields`);
    const dtype = Math.trunc(Number(r7[0]));
    const count = Number(r7[1]);
    const spacing = Math.trunc(Number(r7[2]));
    const inc = Number(r7[4]);
    if (!(count >= 1 && count <= 1000000)) throw new TraceParseError(`record ${n}: ${r7[1]} points`);
    if (spacing !== 1 || !(inc > 0)) throw new TraceParseError(`record ${n}: the abscissa must be evenly spaced`);
    if (dtype !== 2 && dtype !== 4) throw new TraceParseError(`record ${n}: ordinate data type ${dtype} is not supported`);
    const units = [...lines[8]].slice(47, 67).join("").trim();
    let values;
    if (binary) {
      const little = header[1] !== "2";
      const width = dtype === 4 ? 8 : 4;
      const need = count * width;
      if (bytes.length < c.pos + need) {
        throw new TraceParseError(`record ${n}: truncated, ${bytes.length - c.pos} of ${need} data bytes`);
      }
      const view = new DataView(bytes.buffer, bytes.byteOffset + c.pos, need);
      values = new Float64Array(count);
      for (let i = 0; i < count; i++) {
        values[i] = width === 8 ? view.getFloat64(i * 8, little) : view.getFloat32(i * 4, little);
      }
      c.pos += need;
    } else {
      const v = [];
      for (;;) {
        const save = c.pos;
        const dl = c.line();
        if (dl === null) break;
        if (dl.trim() === "-1") { c.pos = save; break; }
        for (const tok of dl.trim().split(/\s+/)) {
          if (tok === "") continue;
          const x = Number(tok);
          if (Number.isNaN(x) && tok.toLowerCase() !== "nan") {
            throw new TraceParseError(`record ${n}: ${JSON.stringify(tok.slice(0, 40))} is not a number`);
          }
          v.push(x);
        }
        if (v.length > count) throw new TraceParseError(`record ${n}: more values than the ${count} announced`);
      }
      values = Float64Array.from(v);
    }
    if (values.length !== count) {
      throw new TraceParseError(`record ${n}: truncated, ${values.length} of the ${count} values announced`);
    }
    for (let i = 0; i < values.length; i++) {
      if (!Number.isFinite(values[i])) throw new TraceParseError(`record ${n}: value ${i} is not finite`);
    }
    out.push({ name, units, inc, values });
    let closed = false;
    while ((l = c.line()) !== null) {
      const tt = l.trim();
      if (tt === "-1") { closed = true; break; }
      if (tt !== "") throw new TraceParseError(`record ${n}: expected the closing delimiter`);
    }
    if (!closed) throw new TraceParseError(`record ${n}: truncated, no closing delimiter '    -1'`);
  }
  if (out.length === 0) {
    throw new TraceParseError("no UFF dataset found (expected records delimited by '    -1')");
  }
  return out;
}

function parseUff(bytes) {
  const records = uffRecords(bytes);
  const isForce = (r) => r.name === "contact_force_n" || r.name === "force_n"
    || (r.name !== "piston_acceleration_m_s2" && (r.units === "N" || r.units === "kN"));
  const isAccel = (r) => r.name === "piston_acceleration_m_s2"
    || (!isForce(r) && ["m/s^2", "m/s2", "m/s**2", "g", "G"].includes(r.units));
  const f = records.find(isForce);
  if (!f) throw new TraceParseError("no force record (ID line 1 contact_force_n, or units N)");
  const fscale = f.units === "N" ? 1 : f.units === "kN" ? 1000 : NaN;
  if (Number.isNaN(fscale)) throw new TraceParseError(`force units ${JSON.stringify(f.units)}: accepted N or kN`);
  const force = f.values.map((v) => v * fscale);
  let accel = null;
  const a = records.find(isAccel);
  if (a) {
    const ascale = ["m/s^2", "m/s2", "m/s**2"].includes(a.units) ? 1
      : (a.units === "g" || a.units === "G") ? STANDARD_GRAVITY : NaN;
    if (Number.isNaN(ascale)) throw new TraceParseError(`acceleration units ${JSON.stringify(a.units)}`);
    if (a.values.length !== f.values.length) throw new TraceParseError("acceleration and force records differ in length");
    accel = a.values.map((v) => v * ascale);
  }
  const binary = new TextDecoder("latin1").decode(bytes.subarray(0, 200)).includes("58b");
  return {
    format: "uff",
    formatLabel: binary ? "UFF 58b (binary)" : "UFF 58 (ASCII)",
    sampleRate: rateFromIncrement(f.inc),
    force,
    accel,
    pressure: null,
    fields: { method: null, feature_set: null, map_id: null },
    json: null,
    records: records.map((r) => `${r.name || "(unnamed)"} [${r.units || "no units"}]`),
  };
}
