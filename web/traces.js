// Trace files for the page: the server reads them. The page sends the file's bytes as they
// are, with the content type its extension names (as scripts/daq_client.py does), to
// POST /v1/read, which reads them with the reader and the rules of POST /v1/identify (CSV
// names and units in the header, preamble, delimiter and decimal comma, time stamps; UFF
// 58/58b; TDMS; MAT; MDF4; JSON), and draws the samples the server read. So every format the
// server takes works in the page, and the page cannot read a file differently.

const EXTENSIONS = {
  json: "json",
  csv: "csv", txt: "csv", tsv: "csv",
  uff: "uff", unv: "uff",
  tdms: "tdms",
  mat: "mat",
  mf4: "mdf4", mdf: "mdf4",
};

/** Which format a file is, from its name's extension; else `file` (the server tells it
 *  from its first bytes). */
export function detectFormat(name) {
  const lower = (name || "").toLowerCase();
  const dot = lower.lastIndexOf(".");
  return (dot >= 0 && EXTENSIONS[lower.slice(dot + 1)]) || "file";
}

export const CONTENT_TYPES = {
  json: "application/json",
  csv: "text/csv",
  uff: "application/x-uff",
  tdms: "application/x-tdms",
  mat: "application/x-matlab-data",
  mdf4: "application/x-mdf",
  file: "application/octet-stream",
};

const LABELS = {
  json: "JSON", csv: "CSV", uff: "UFF 58/58b", tdms: "NI TDMS", mat: "MATLAB MAT", mdf4: "ASAM MDF4",
};

/** The options a JSON trace carries for the identification (the API's own format). */
function jsonDoc(bytes) {
  try {
    const doc = JSON.parse(new TextDecoder("utf-8").decode(bytes));
    return doc && typeof doc === "object" && !Array.isArray(doc) ? doc : null;
  } catch (e) {
    return null;
  }
}

/**
 * Reads a trace file on the server (`api` is the page's fetch of JSON or Problem).
 * `rate` (Hz) is sent for a CSV without time stamps. Returns {format, formatLabel,
 * sampleRate, rateFromFile, force: Float64Array, accel: Float64Array|null, pressure,
 * channels: [string], warnings: [string], fields: {method, feature_set, map_id}, json}.
 */
export async function readTrace(api, name, buffer, rate) {
  const format = detectFormat(name);
  const q = new URLSearchParams();
  if (rate != null && format !== "json") q.set("sample_rate_hz", String(rate));
  const qs = q.toString();
  const r = await api(`/v1/read${qs ? `?${qs}` : ""}`, {
    method: "POST",
    headers: { "Content-Type": CONTENT_TYPES[format], Accept: "application/json, application/problem+json" },
    body: buffer,
  });
  const doc = r.format === "json" ? jsonDoc(new Uint8Array(buffer)) : null;
  const str = (v) => (typeof v === "string" ? v : null);
  const channels = (r.channels || []).map((c) => `${c.role}: ${c.name} [${c.unit}]`);
  return {
    format: r.format,
    formatLabel: `${LABELS[r.format] || r.format} (read by the server)`,
    sampleRate: r.sample_rate_hz,
    rateFromFile: r.format !== "csv" || rate == null,
    force: Float64Array.from(r.force_n),
    accel: r.piston_acceleration_m_s2 ? Float64Array.from(r.piston_acceleration_m_s2) : null,
    pressure: typeof r.initial_gauge_pressure_pa === "number" ? r.initial_gauge_pressure_pa : null,
    channels,
    warnings: r.warnings || [],
    fields: {
      method: doc ? str(doc.method) : null,
      feature_set: doc ? str(doc.feature_set) : null,
      map_id: doc ? str(doc.map_id) : null,
    },
    json: doc,
  };
}
