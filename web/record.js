// The impact record on the page: the recent impacts the server kept (GET /v1/impacts), each
// opened as if its file had been dropped (its trace from GET /v1/impacts/{id}?trace=true,
// identified again without being recorded a second time).

const fmt = (x, d) => (x == null || !Number.isFinite(x) ? "–" : x.toFixed(d));

export class ImpactList {
  /**
   * @param {object} o
   * @param {HTMLElement} o.tableBody  tbody of the list
   * @param {HTMLElement} o.statusEl   status line
   * @param {HTMLElement} o.problemEl  problem container
   * @param {HTMLButtonElement} o.refreshBtn
   * @param {HTMLSelectElement} o.limitSel
   * @param {Function} o.api           fetch wrapper that throws Problem
   * @param {Function} o.showProblem
   * @param {Function} o.open          (name, ArrayBuffer, source) => Promise: load as a dropped file
   */
  constructor(o) {
    this.o = o;
    this.generation = 0;
    o.refreshBtn.addEventListener("click", () => this.load());
    o.limitSel.addEventListener("change", () => this.load());
  }

  async load() {
    const o = this.o;
    const gen = ++this.generation;
    o.problemEl.textContent = "";
    o.statusEl.textContent = "Loading the record…";
    let page;
    try {
      page = await o.api(`/v1/impacts?limit=${encodeURIComponent(o.limitSel.value)}`, {
        headers: { Accept: "application/json, application/problem+json" },
      });
    } catch (e) {
      if (gen !== this.generation) return;
      o.tableBody.textContent = "";
      if (e.problem && e.problem.type === "/problems/no-record") {
        o.statusEl.textContent = "This server keeps no impact record (it was started with --record off).";
        o.statusEl.dataset.record = "off";
        return;
      }
      o.statusEl.textContent = "";
      o.showProblem(o.problemEl, e, "Could not read the impact record");
      return;
    }
    if (gen !== this.generation) return;
    o.statusEl.dataset.record = "on";
    this.render(page.impacts);
    const more = page.next_cursor ? " (older ones: GET /v1/impacts with cursor, or impactometer impacts list)" : "";
    o.statusEl.textContent = page.impacts.length
      ? `${page.impacts.length} most recent impact${page.impacts.length === 1 ? "" : "s"}${more}.`
      : "No impact recorded yet: identify a trace and it appears here.";
  }

  render(rows) {
    const tb = this.o.tableBody;
    tb.textContent = "";
    for (const r of rows) {
      const tr = document.createElement("tr");
      tr.dataset.impactId = String(r.id);
      const cells = [
        String(r.id),
        r.recorded_at.replace("T", " ").replace(/\.\d+Z$/, " UTC"),
        r.door,
        r.test_id || "–",
        r.map_id,
        fmt(r.mass_kg, 2),
        fmt(r.velocity_m_s, 3),
        r.fit_verdict || "–",
        fmt(r.decision_time_s * 1000, 2),
        r.strategy ? r.strategy.replace(/_/g, " ") : "–",
      ];
      cells.forEach((c, i) => {
        const td = document.createElement("td");
        td.textContent = c;
        if (i === 0 || (i >= 5 && i <= 6) || i === 8) td.className = "num";
        if (i === 7 && r.fit_verdict) td.dataset.verdict = r.fit_verdict;
        tr.appendChild(td);
      });
      const td = document.createElement("td");
      const b = document.createElement("button");
      b.type = "button";
      b.className = "small secondary";
      b.textContent = "Open";
      b.disabled = !r.trace_stored;
      b.title = r.trace_stored ? "Load this impact's trace as if its file had been dropped" : "Recorded without its trace (over the size cap)";
      b.setAttribute("aria-label", `Open impact ${r.id}`);
      b.addEventListener("click", () => this.open(r));
      td.appendChild(b);
      if (r.trace_stored) {
        const a = document.createElement("a");
        a.href = `/v1/impacts/${r.id}/report`;
        a.target = "_blank";
        a.rel = "noopener";
        a.className = "report-link";
        a.textContent = "Report";
        a.title = "The printable report (HTML; print it to PDF from the browser)";
        td.append(" ", a);
      }
      tr.appendChild(td);
      tb.appendChild(tr);
    }
  }

  async open(r) {
    const o = this.o;
    o.problemEl.textContent = "";
    o.statusEl.textContent = `Opening impact ${r.id}…`;
    let d;
    try {
      d = await o.api(`/v1/impacts/${r.id}?trace=true`, {
        headers: { Accept: "application/json, application/problem+json" },
      });
    } catch (e) {
      o.statusEl.textContent = "";
      o.showProblem(o.problemEl, e, `Could not open impact ${r.id}`);
      return;
    }
    const t = d.trace;
    const doc = {
      sample_rate_hz: t.sample_rate_hz,
      force_n: t.force_n,
      // The re-run is not recorded again.
      record: false,
    };
    if (t.piston_acceleration_m_s2) doc.piston_acceleration_m_s2 = t.piston_acceleration_m_s2;
    if (t.initial_gauge_pressure_pa != null) doc.initial_gauge_pressure_pa = t.initial_gauge_pressure_pa;
    doc.map_id = r.map_id;
    const opts = d.options || {};
    if (opts.method && opts.method !== "auto") doc.method = opts.method;
    if (opts.feature_set) doc.feature_set = opts.feature_set;
    // Decided early then (a stream keeps the samples up to its decision): decide the same way.
    if (opts.decide === "anytime" && opts.anytime) {
      doc.decide = "anytime";
      doc.mass_tolerance = opts.anytime.mass_tolerance;
      doc.velocity_tolerance = opts.anytime.velocity_tolerance;
      if (opts.anytime.deadline_s != null) doc.deadline_s = opts.anytime.deadline_s;
    }
    const name = `impact-${r.id}${r.test_id ? `-${r.test_id}` : ""}.json`;
    const buf = new TextEncoder().encode(JSON.stringify(doc)).buffer;
    o.statusEl.textContent = `Impact ${r.id}, recorded ${r.recorded_at}, opened above.`;
    await o.open(name, buf, "the impact record");
  }
}
