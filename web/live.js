// Live view: replays the loaded trace over the WebSocket /v1/stream at its real sampling rate
// (or slowed down), plots the samples as they are sent and lists the server's messages.

import { LivePlot, COLORS } from "./charts.js";

const MAX_FRAME_BYTES = 1 << 20;

const CLOSE_NAMES = {
  1000: "normal closure",
  1001: "going away",
  1002: "protocol error",
  1003: "unsupported data",
  1005: "no status",
  1006: "abnormal closure (connection lost)",
  1007: "invalid frame payload data",
  1008: "policy violation",
  1009: "message too big",
  1011: "internal server error",
};

export function streamUrl() {
  const scheme = location.protocol === "https:" ? "wss:" : "ws:";
  return `${scheme}//${location.host}/v1/stream`;
}

export class LiveReplay {
  constructor(ui) {
    this.ui = ui;
    this.plot = new LivePlot(ui.plotEl);
    this.trace = null;
    this.ws = null;
    this.timer = null;
    this.t0 = 0;
    ui.startBtn.addEventListener("click", () => this.start());
    ui.stopBtn.addEventListener("click", () => this.stop("stopped by the user"));
  }

  setTrace(trace, name) {
    this.trace = trace;
    this.name = name;
    this.ui.startBtn.disabled = !trace;
    this.status(trace
      ? `Ready to replay ${name}: ${trace.force.length.toLocaleString("en")} samples at ${trace.sampleRate.toLocaleString("en")} Hz (${(trace.force.length / trace.sampleRate * 1000).toFixed(1)} ms).`
      : "This file's samples could not be read here, so it cannot be replayed.");
  }

  /** Forgets the last replay (a new file was loaded). */
  reset() {
    this.stop(null);
    this.ui.logEl.textContent = "";
    this.ui.problemEl.textContent = "";
    this.plot.destroy();
    this.ui.plotEl.textContent = "";
  }

  status(text) {
    this.ui.statusEl.textContent = text;
  }

  now() {
    return performance.now() - this.t0;
  }

  log(type, text, cls, raw) {
    const li = document.createElement("li");
    li.className = cls || type;
    li.dataset.type = type;
    const time = document.createElement("span");
    time.className = "msg-time";
    time.textContent = this.t0 ? `+${this.now().toFixed(1)} ms` : "";
    const t = document.createElement("span");
    t.className = "msg-type";
    t.textContent = type;
    const body = document.createElement("span");
    body.textContent = ` ${text}`;
    li.append(time, t, body);
    if (raw !== undefined) {
      const pre = document.createElement("pre");
      pre.textContent = JSON.stringify(raw, null, 1);
      li.appendChild(pre);
    }
    this.ui.logEl.appendChild(li);
    li.scrollIntoView({ block: "nearest" });
    return li;
  }

  start() {
    const tr = this.trace;
    if (!tr) return;
    this.stop(null);
    this.ui.logEl.textContent = "";
    this.ui.problemEl.textContent = "";
    const o = this.ui.options();
    const channels = tr.accel ? ["contact_force_n", "piston_acceleration_m_s2"] : ["contact_force_n"];
    const startMsg = { sample_rate_hz: tr.sampleRate, channels };
    if (o.pressure != null && Number.isFinite(o.pressure)) startMsg.initial_gauge_pressure_pa = o.pressure;
    if (o.mapId) startMsg.map_id = o.mapId;
    if (o.method) startMsg.method = o.method;
    if (o.featureSet) startMsg.feature_set = o.featureSet;

    const ch = channels.length;
    const binary = this.ui.formatSel.value === "binary";
    const blockMs = Number(this.ui.blockSel.value) || 10;
    const speed = Number(this.ui.speedSel.value) || 1;
    const perValue = binary ? 4 : 26;
    const maxSamples = Math.floor((MAX_FRAME_BYTES - 64) / (perValue * ch));
    const block = Math.max(1, Math.min(maxSamples, Math.round((tr.sampleRate * blockMs) / 1000)));
    this.run = { startMsg, ch, binary, block, speed, sent: 0, k: 0, identified: 0, messages: 0, done: false };

    this.t0 = performance.now();
    this.tSend = this.t0;
    this.closing = false;
    this.plot.start(tr.force.length, tr.sampleRate, !!tr.accel);
    this.ui.startBtn.disabled = true;
    this.ui.stopBtn.disabled = false;
    const url = streamUrl();
    this.status(`Connecting to ${url}…`);
    let ws;
    try {
      ws = new WebSocket(url);
    } catch (e) {
      this.ui.showProblem(this.ui.problemEl, new this.ui.Problem({ title: "Cannot open the stream", detail: e.message }));
      this.finish();
      return;
    }
    ws.binaryType = "arraybuffer";
    this.ws = ws;
    ws.addEventListener("open", () => {
      ws.send(JSON.stringify(startMsg));
      this.log("start", `sent ${JSON.stringify(startMsg)}`, "sent");
    });
    ws.addEventListener("message", (ev) => this.onMessage(ws, ev));
    ws.addEventListener("close", (ev) => this.onClose(ws, ev));
  }

  onMessage(ws, ev) {
    if (ws !== this.ws) return;
    let m;
    if (typeof ev.data !== "string") {
      this.log("binary", `${ev.data.byteLength} bytes (not expected from the server)`, "unknown");
      return;
    }
    try {
      m = JSON.parse(ev.data);
    } catch (e) {
      this.log("text", `not JSON: ${ev.data.slice(0, 200)}`, "unknown");
      return;
    }
    this.run.messages += 1;
    const fs = this.trace.sampleRate;
    const at = (i) => (Number.isFinite(i) ? `sample ${i} (${(i / fs * 1000).toFixed(2)} ms into the stream)` : "");
    switch (m.type) {
      case "ready": {
        this.log("ready", `map ${m.map_id}, ${m.sample_rate_hz} Hz, channels ${(m.channels || []).join(", ")}; decides ${m.samples_to_decide_after_trigger} samples after the trigger`);
        this.status(`Streaming ${this.name} in ${this.run.block}-sample ${this.run.binary ? "binary" : "JSON"} blocks at ${this.run.speed === 1 ? "real time" : `${this.run.speed}× real time`}…`);
        this.tSend = performance.now();
        this.sendDue();
        break;
      }
      case "estimate": {
        const e = m.estimate || {};
        this.log("estimate", `after ${e.bins} bins, ${fmt(e.time_s * 1000, 2)} ms after contact: mass ${fmt(e.mass_kg, 1)} ± ${fmt(e.mass_sigma_kg, 1)} kg, velocity ${fmt(e.velocity_m_s, 3)} ± ${fmt(e.velocity_sigma_m_s, 3)} m/s`);
        break;
      }
      case "identification": {
        this.run.identified += 1;
        const id = m.identification || {};
        const u = id.uncertainty || {};
        const vs = m.valve_strategy;
        const dm = decimalsForSigma(u.mass_kg, 2), dv = decimalsForSigma(u.velocity_m_s, 3);
        const text = `mass ${fmt(id.mass_kg, dm)} ± ${fmt(u.mass_kg, dm)} kg, velocity ${fmt(id.velocity_m_s, dv)} ± ${fmt(u.velocity_m_s, dv)} m/s `
          + `(${id.method ? id.method.replace(/_/g, " ") : "?"}), decided at ${at(m.sample_index)}, ${fmt(m.time_into_impact_s * 1000, 2)} ms into the impact`
          + (id.decision ? ` (rule: ${id.decision.rule.replace(/_/g, " ")}, ${id.decision.bins} bins)` : "")
          + (vs ? `; valve: ${vs.strategy.replace(/_/g, " ")}${vs.strategy !== "closed" ? ` (opening ${fmt(vs.opening, 3)})` : ""}` : "; no valve recommendation");
        const li = this.log("identification", text);
        li.dataset.mass = String(id.mass_kg);
        li.dataset.velocity = String(id.velocity_m_s);
        li.dataset.sampleIndex = String(m.sample_index);
        this.plot.mark(m.sample_index, `decision: ${fmt(id.mass_kg, 1)} kg, ${fmt(id.velocity_m_s, 2)} m/s`, COLORS.decision);
        break;
      }
      case "not_identified": {
        const p = m.problem || {};
        this.log("not_identified", `at ${at(m.sample_index)}: ${p.title || "not identified"}: ${p.detail || ""}`);
        this.plot.mark(m.sample_index, "not identified", COLORS.closed);
        break;
      }
      case "contact_lost":
        this.log("contact_lost", `at ${at(m.sample_index)}`);
        this.plot.mark(m.sample_index, "contact lost", COLORS.reference);
        break;
      case "contact_regained":
        this.log("contact_regained", `at ${at(m.sample_index)}`);
        this.plot.mark(m.sample_index, "contact regained", COLORS.onset);
        break;
      case "impact_ended":
        this.log("impact_ended", `at ${at(m.sample_index)}; peak force ${fmt(m.peak_force_n, 1)} N at ${fmt(m.peak_time_s * 1000, 2)} ms`);
        this.plot.mark(m.sample_index, "impact ended", COLORS.peak);
        break;
      default:
        this.log(String(m.type || "(no type)"), "a message type this page does not know yet:", "unknown", m);
    }
  }

  /** Sends every block whose last sample has been "acquired" by now, then waits for the next. */
  sendDue() {
    const r = this.run;
    const tr = this.trace;
    const ws = this.ws;
    if (!r || !ws || ws.readyState !== WebSocket.OPEN) return;
    const n = tr.force.length;
    const fs = tr.sampleRate;
    const elapsed = performance.now() - this.tSend;
    while (r.sent < n) {
      const end = Math.min(n, r.sent + r.block);
      const due = ((end / fs) * 1000) / r.speed;
      if (due > elapsed) break;
      this.sendBlock(r.sent, end);
      this.plot.push(tr.force, r.sent, end);
      r.sent = end;
    }
    if (r.sent < n) {
      const end = Math.min(n, r.sent + r.block);
      const due = ((end / fs) * 1000) / r.speed;
      this.timer = setTimeout(() => this.sendDue(), Math.max(0, due - (performance.now() - this.tSend)));
    } else {
      r.done = true;
      const took = performance.now() - this.tSend;
      this.status(`All ${n.toLocaleString("en")} samples sent in ${took.toFixed(1)} ms (the trace lasts ${(n / fs * 1000).toFixed(1)} ms${r.speed !== 1 ? `, replayed at ${r.speed}×` : ""}); waiting for the last messages…`);
      this.timer = setTimeout(() => this.closeWhenDrained(), 1500);
    }
  }

  closeWhenDrained() {
    const ws = this.ws;
    if (!ws) return;
    if (ws.bufferedAmount > 0) {
      this.timer = setTimeout(() => this.closeWhenDrained(), 200);
      return;
    }
    this.closing = true;
    ws.close(1000, "replay finished");
  }

  sendBlock(from, to) {
    const tr = this.trace;
    const ch = this.run.ch;
    const count = (to - from) * ch;
    if (this.run.binary) {
      const buf = new ArrayBuffer(count * 4);
      const view = new DataView(buf);
      for (let i = from, k = 0; i < to; i++) {
        view.setFloat32(4 * k++, tr.force[i], true);
        if (ch === 2) view.setFloat32(4 * k++, tr.accel[i], true);
      }
      this.ws.send(buf);
    } else {
      const vals = new Array(count);
      for (let i = from, k = 0; i < to; i++) {
        vals[k++] = tr.force[i];
        if (ch === 2) vals[k++] = tr.accel[i];
      }
      this.ws.send(JSON.stringify(vals));
    }
  }

  onClose(ws, ev) {
    if (ws !== this.ws) return;
    const name = CLOSE_NAMES[ev.code] || "";
    const r = this.run || {};
    // We close with 1000 once everything is sent; a server that drops the connection instead
    // of answering the close frame shows as 1006 in the browser: not an error then.
    const byUs = this.closing || this.stopping;
    const clean = ev.code === 1000 || (byUs && (ev.code === 1005 || ev.code === 1006));
    let text = `code ${ev.code}${name ? ` (${name})` : ""}${ev.reason ? `: ${ev.reason}` : ""}`;
    if (byUs && ev.code !== 1000) text += "; the page had closed the stream (the server dropped the connection without a close frame)";
    else if (byUs) text += "; closed by the page";
    const li = this.log("closed", text, clean ? "closed" : "closed-bad");
    li.dataset.code = String(ev.code);
    li.dataset.reason = ev.reason || "";
    li.dataset.clean = String(clean);
    li.dataset.initiator = byUs ? "client" : "server";
    if (!clean && !this.stopping) {
      this.ui.showProblem(this.ui.problemEl, new this.ui.Problem({
        title: `The stream closed: ${ev.code}${name ? ` ${name}` : ""}`,
        detail: ev.reason || "the server gave no reason",
      }));
    }
    const sent = r.sent || 0;
    this.status(`Stream closed after ${sent.toLocaleString("en")} samples sent and ${r.messages || 0} messages received; `
      + `${r.identified || 0} identification${r.identified === 1 ? "" : "s"}.`);
    this.ws = null;
    this.finish();
  }

  finish() {
    clearTimeout(this.timer);
    this.timer = null;
    this.stopping = false;
    this.ui.startBtn.disabled = !this.trace;
    this.ui.stopBtn.disabled = true;
  }

  /** Stops a replay in progress (why: logged, or null for silent). */
  stop(why) {
    clearTimeout(this.timer);
    this.timer = null;
    const ws = this.ws;
    if (ws && (ws.readyState === WebSocket.OPEN || ws.readyState === WebSocket.CONNECTING)) {
      this.stopping = true;
      if (why) this.log("stop", why, "sent");
      try { ws.close(1000, why ? why.slice(0, 100) : "stopped"); } catch (e) { /* already closing */ }
      if (!why) { this.ws = null; this.finish(); }
    }
  }
}

/** Decimals that show `sigma` with two significant digits (0 to 6). */
export function decimalsForSigma(sigma, fallback) {
  if (!(sigma > 0) || !Number.isFinite(sigma)) return fallback;
  return Math.max(0, Math.min(6, 1 - Math.floor(Math.log10(sigma))));
}

function fmt(v, d) {
  return typeof v === "number" && Number.isFinite(v) ? v.toFixed(d) : "–";
}
