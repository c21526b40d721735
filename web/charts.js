// Plots: uPlot (vendored, global `uPlot`) for time histories, a small SVG renderer for the map.

export const COLORS = {
  force: "#1f6fb4",
  accel: "#e07b00",
  onset: "#1e7b34",
  window: "rgba(224, 176, 0, 0.16)",
  windowEdge: "#c99a00",
  peak: "#7b3fa0",
  reference: "#607d8b",
  decision: "#c62828",
  closed: "#4f5b69",
  constant: "#1f6fb4",
  realTime: "#1e7b34",
};

const px = (n) => Math.round(n * (window.devicePixelRatio || 1));

/** Nice tick values covering [lo, hi], about `n` of them. */
export function niceTicks(lo, hi, n = 6) {
  if (!(hi > lo)) return [lo];
  const raw = (hi - lo) / n;
  const mag = Math.pow(10, Math.floor(Math.log10(raw)));
  const step = [1, 2, 2.5, 5, 10].map((m) => m * mag).find((s) => s >= raw) || 10 * mag;
  const out = [];
  for (let v = Math.ceil(lo / step) * step; v <= hi + step * 1e-9; v += step) {
    out.push(Math.abs(v) < step * 1e-9 ? 0 : v);
  }
  return out;
}

function decimalsFor(step) {
  return Math.max(0, Math.min(6, -Math.floor(Math.log10(step) + 1e-9)));
}

// ---- uPlot helpers -----------------------------------------------------------------------------

/**
 * Vertical markers, an optional band and optional points, drawn on the uPlot canvas.
 * `get()` returns {band: {from, to, label}|null, lines: [{x, label, color, dash}],
 *                  points: [{x, y, scale, color}]} in data units.
 */
function markersPlugin(get) {
  function band(u) {
    const m = get();
    if (!m || !m.band) return;
    const ctx = u.ctx;
    const x0 = u.valToPos(m.band.from, "x", true);
    const x1 = u.valToPos(m.band.to, "x", true);
    const { left, top, width, height } = u.bbox;
    const a = Math.max(left, Math.min(x0, x1));
    const b = Math.min(left + width, Math.max(x0, x1));
    if (b <= a) return;
    ctx.save();
    ctx.fillStyle = COLORS.window;
    ctx.fillRect(a, top, b - a, height);
    ctx.restore();
  }
  function lines(u) {
    const m = get();
    if (!m) return;
    const ctx = u.ctx;
    const { left, top, width, height } = u.bbox;
    ctx.save();
    ctx.beginPath();
    ctx.rect(left, top, width, height);
    ctx.clip();
    ctx.font = `${px(11)}px system-ui, sans-serif`;
    ctx.textBaseline = "top";
    (m.lines || []).forEach((ln, i) => {
      const x = u.valToPos(ln.x, "x", true);
      if (!(x >= left - 1 && x <= left + width + 1)) return;
      ctx.strokeStyle = ln.color;
      ctx.lineWidth = px(ln.width || 1.5);
      ctx.setLineDash((ln.dash || []).map(px));
      ctx.beginPath();
      ctx.moveTo(x, top);
      ctx.lineTo(x, top + height);
      ctx.stroke();
      if (ln.label) {
        ctx.setLineDash([]);
        const y = top + px(3) + (i % 3) * px(14);
        const w = ctx.measureText(ln.label).width;
        const right = x + px(3) + w > left + width;
        const tx = right ? x - px(3) - w : x + px(3);
        ctx.fillStyle = "rgba(255,255,255,0.85)";
        ctx.fillRect(tx - px(1), y - px(1), w + px(2), px(13));
        ctx.fillStyle = ln.color;
        ctx.fillText(ln.label, tx, y);
      }
    });
    ctx.setLineDash([]);
    (m.points || []).forEach((p) => {
      const x = u.valToPos(p.x, "x", true);
      const y = u.valToPos(p.y, p.scale, true);
      if (!Number.isFinite(x) || !Number.isFinite(y)) return;
      ctx.fillStyle = "#fff";
      ctx.strokeStyle = p.color;
      ctx.lineWidth = px(2);
      ctx.beginPath();
      ctx.arc(x, y, px(5), 0, 2 * Math.PI);
      ctx.fill();
      ctx.stroke();
    });
    ctx.restore();
  }
  return { hooks: { drawClear: [band], draw: [lines] } };
}

/** Wheel zooms the x scale around the pointer; Shift+wheel (or a sideways wheel) pans. */
function wheelPlugin(view) {
  return {
    hooks: {
      ready: [
        (u) => {
          u.over.addEventListener("wheel", (e) => {
            e.preventDefault();
            const rect = u.over.getBoundingClientRect();
            const at = u.posToVal(e.clientX - rect.left, "x");
            if (e.shiftKey || Math.abs(e.deltaX) > Math.abs(e.deltaY)) {
              const d = e.shiftKey && e.deltaX === 0 ? e.deltaY : e.deltaX;
              view.pan(Math.sign(d) * 0.1);
            } else {
              view.zoom(e.deltaY < 0 ? 0.8 : 1.25, at);
            }
          }, { passive: false });
        },
      ],
    },
  };
}

/** A uPlot chart that follows its container's width, with zoom and pan on x. */
class Chart {
  constructor(container, height) {
    this.container = container;
    this.height = height;
    this.u = null;
    this.full = null; // [min, max] of the x data
    this.ro = new ResizeObserver(() => this.resize());
    this.ro.observe(container);
  }

  width() {
    return Math.max(280, Math.floor(this.container.clientWidth));
  }

  resize() {
    if (this.u) {
      const w = this.width();
      if (w !== this.u.width) this.u.setSize({ width: w, height: this.height });
    }
  }

  destroy() {
    if (this.u) this.u.destroy();
    this.u = null;
  }

  make(opts, data) {
    this.destroy();
    this.container.textContent = "";
    this.full = [data[0][0], data[0][data[0].length - 1]];
    const view = this;
    opts.width = this.width();
    opts.height = this.height;
    opts.plugins = [...(opts.plugins || []), wheelPlugin(view)];
    // eslint-disable-next-line no-undef
    this.u = new uPlot(opts, data, this.container);
    const canvas = this.container.querySelector("canvas");
    if (canvas) canvas.setAttribute("aria-hidden", "true");
    return this.u;
  }

  setX(min, max) {
    if (!this.u || !this.full) return;
    const [fmin, fmax] = this.full;
    let span = Math.min(max - min, fmax - fmin);
    const minSpan = (fmax - fmin) * 1e-4;
    span = Math.max(span, minSpan);
    let a = Math.max(fmin, Math.min(min, fmax - span));
    this.u.setScale("x", { min: a, max: a + span });
  }

  zoom(factor, at) {
    if (!this.u) return;
    const { min, max } = this.u.scales.x;
    const c = Number.isFinite(at) ? at : (min + max) / 2;
    this.setX(c - (c - min) * factor, c + (max - c) * factor);
  }

  pan(fraction) {
    if (!this.u) return;
    const { min, max } = this.u.scales.x;
    const d = (max - min) * fraction;
    this.setX(min + d, max + d);
  }

  reset() {
    if (this.u && this.full) this.u.setScale("x", { min: this.full[0], max: this.full[1] });
  }

  /** Arrow keys pan, + and - zoom, 0 resets, while the container has the focus. */
  bindKeys(el) {
    el.addEventListener("keydown", (e) => {
      if (!this.u) return;
      const k = e.key;
      if (k === "ArrowLeft") this.pan(-0.1);
      else if (k === "ArrowRight") this.pan(0.1);
      else if (k === "+" || k === "=" || k === "ArrowUp") this.zoom(0.8);
      else if (k === "-" || k === "_" || k === "ArrowDown") this.zoom(1.25);
      else if (k === "0" || k === "Home") this.reset();
      else return;
      e.preventDefault();
    });
  }
}

const fmtMs = (v) => (v == null ? "–" : `${v.toFixed(3)} ms`);
const fmtN = (v) => (v == null ? "–" : `${v.toFixed(1)} N`);

// ---- the measured trace ------------------------------------------------------------------------

export class TracePlot extends Chart {
  constructor(container) {
    super(container, 370);
    this.markers = null;
    this.bindKeys(container);
  }

  /** trace: {sampleRate, force, accel}. */
  show(trace) {
    const n = trace.force.length;
    const dtMs = 1000 / trace.sampleRate;
    const x = new Array(n);
    for (let i = 0; i < n; i++) x[i] = i * dtMs;
    const data = [x, Array.from(trace.force)];
    const series = [
      { label: "time", value: (u, v) => fmtMs(v) },
      { label: "Contact force", scale: "N", stroke: COLORS.force, width: 1.25, value: (u, v) => fmtN(v) },
    ];
    const axes = [
      { label: "time from the trace's first sample (ms)", grid: { stroke: "#e6eaee" } },
      { scale: "N", label: "contact force (N)", grid: { stroke: "#e6eaee" }, size: 64 },
    ];
    if (trace.accel) {
      data.push(Array.from(trace.accel));
      series.push({
        label: "Piston acceleration", scale: "a", stroke: COLORS.accel, width: 1,
        value: (u, v) => (v == null ? "–" : `${v.toFixed(1)} m/s²`),
      });
      axes.push({ scale: "a", side: 1, label: "piston acceleration (m/s²)", grid: { show: false }, size: 64 });
    }
    this.trace = trace;
    this.markers = null;
    this.make({
      scales: { x: { time: false } },
      series,
      axes,
      cursor: { drag: { x: true, y: false, setScale: true } },
      legend: { live: true },
      plugins: [markersPlugin(() => this.markers)],
    }, data);
  }

  forceAt(tMs) {
    const tr = this.trace;
    if (!tr) return NaN;
    const i = tMs / (1000 / tr.sampleRate);
    const i0 = Math.max(0, Math.min(tr.force.length - 1, Math.floor(i)));
    const i1 = Math.min(tr.force.length - 1, i0 + 1);
    const w = i - i0;
    return tr.force[i0] * (1 - w) + tr.force[i1] * w;
  }

  /** Marks the identification's events; times in seconds from the trace's first sample. */
  mark(m) {
    this.markers = m;
    if (this.u) this.u.redraw(false);
  }

  zoomTo(fromMs, toMs) {
    this.setX(fromMs, toMs);
  }
}

// ---- strategy histories ------------------------------------------------------------------------

export class StrategyPlot extends Chart {
  constructor(container) {
    super(container, 300);
    this.bindKeys(container);
  }

  /** histories: the API's Histories; recommended: strategy name; actAtS: valve action time. */
  show(h, recommended, actAtS) {
    const n = Math.max(h.closed_contact_force_n.length, h.constant_opening_contact_force_n.length,
      h.real_time_contact_force_n.length);
    const dt = 1000 / h.sample_rate_hz;
    const x = Array.from({ length: n }, (_, i) => i * dt);
    const pad = (a) => Array.from({ length: n }, (_, i) => (i < a.length ? a[i] / 1000 : null));
    const wid = (name) => (name === recommended ? 2.4 : 1.4);
    const kN = (u, v) => (v == null ? "–" : `${v.toFixed(2)} kN`);
    const data = [x, pad(h.closed_contact_force_n), pad(h.constant_opening_contact_force_n),
      pad(h.real_time_contact_force_n)];
    const marks = Number.isFinite(actAtS)
      ? { lines: [{ x: actAtS * 1000, label: "valve acts", color: COLORS.decision, dash: [5, 4] }] }
      : null;
    this.make({
      scales: { x: { time: false } },
      series: [
        { label: "time", value: (u, v) => fmtMs(v) },
        { label: "closed", stroke: COLORS.closed, width: wid("closed"), dash: [6, 4], value: kN },
        { label: "constant opening", stroke: COLORS.constant, width: wid("constant_opening"), value: kN },
        { label: "real-time control", stroke: COLORS.realTime, width: wid("real_time"), value: kN },
      ],
      axes: [
        { label: "time from first contact (ms)", grid: { stroke: "#e6eaee" } },
        { label: "contact force (kN)", grid: { stroke: "#e6eaee" }, size: 56 },
      ],
      cursor: { drag: { x: true, y: false, setScale: true } },
      plugins: [markersPlugin(() => marks)],
    }, data);
    this.container.dataset.series = "3";
    this.container.dataset.points = String(n);
  }
}

// ---- live replay -------------------------------------------------------------------------------

export class LivePlot extends Chart {
  constructor(container) {
    super(container, 260);
    this.marks = { lines: [] };
  }

  start(totalSamples, sampleRate, withAccel) {
    this.dtMs = 1000 / sampleRate;
    this.totalMs = totalSamples * this.dtMs;
    this.x = [];
    this.f = [];
    this.marks = { lines: [] };
    this.make({
      scales: { x: { time: false, range: () => [0, this.totalMs] } },
      series: [
        { label: "time", value: (u, v) => fmtMs(v) },
        { label: withAccel ? "Contact force sent (acceleration sent too)" : "Contact force sent", stroke: COLORS.force, width: 1.25, value: (u, v) => fmtN(v) },
      ],
      axes: [
        { label: "time since the stream started (ms)", grid: { stroke: "#e6eaee" } },
        { label: "contact force (N)", grid: { stroke: "#e6eaee" }, size: 64 },
      ],
      cursor: { drag: { x: false, y: false } },
      plugins: [markersPlugin(() => this.marks)],
    }, [[0], [null]]);
    this.full = [0, this.totalMs];
    this.pending = false;
  }

  push(force, from, to) {
    for (let i = from; i < to; i++) {
      this.x.push(i * this.dtMs);
      this.f.push(force[i]);
    }
    this.schedule();
  }

  mark(sampleIndex, label, color) {
    this.marks.lines.push({ x: sampleIndex * this.dtMs, label, color });
    this.schedule();
  }

  schedule() {
    if (this.pending) return;
    this.pending = true;
    requestAnimationFrame(() => {
      this.pending = false;
      if (this.u && this.x.length) this.u.setData([this.x, this.f]);
    });
  }
}

// ---- the map plane (SVG) -----------------------------------------------------------------------

const SVG = "http://www.w3.org/2000/svg";

function el(name, attrs, parent, text) {
  const e = document.createElementNS(SVG, name);
  for (const [k, v] of Object.entries(attrs || {})) e.setAttribute(k, String(v));
  if (text != null) e.textContent = text;
  if (parent) parent.appendChild(e);
  return e;
}

/**
 * Draws the mass x velocity plane of a map with its range and nodes, iso-energy lines, the
 * estimate and its 1-sigma and 2-sigma ellipses. Returns a one-line description.
 * map: MapInfo (mass_kg, velocity_m_s axes: min, max, nodes); id: Identification.
 */
export function drawMap(container, map, id) {
  const W = 660, H = 450;
  const M = { l: 62, r: 66, t: 16, b: 72 };
  const g = 9.80665;
  const mAx = map.mass_kg, vAx = map.velocity_m_s;
  const sm = id ? id.uncertainty.mass_kg : NaN;
  const sv = id ? id.uncertainty.velocity_m_s : NaN;
  const okSigma = Number.isFinite(sm) && Number.isFinite(sv);
  let [x0, x1] = [mAx.min, mAx.max];
  let [y0, y1] = [vAx.min, vAx.max];
  if (id) {
    const ex = okSigma ? 2.3 * sm : 0, ey = okSigma ? 2.3 * sv : 0;
    x0 = Math.min(x0, id.mass_kg - ex); x1 = Math.max(x1, id.mass_kg + ex);
    y0 = Math.min(y0, id.velocity_m_s - ey); y1 = Math.max(y1, id.velocity_m_s + ey);
  }
  const padX = 0.06 * (x1 - x0 || 1), padY = 0.06 * (y1 - y0 || 1);
  x0 -= padX; x1 += padX; y0 = Math.max(0, y0 - padY); y1 += padY;
  const pw = W - M.l - M.r, ph = H - M.t - M.b;
  const sx = (m) => M.l + ((m - x0) / (x1 - x0)) * pw;
  const sy = (v) => M.t + ph - ((v - y0) / (y1 - y0)) * ph;

  const svg = el("svg", {
    class: "map-plot", viewBox: `0 0 ${W} ${H}`, role: "img",
    "aria-labelledby": "map-svg-title", "data-nodes": mAx.nodes * vAx.nodes,
  });
  el("title", { id: "map-svg-title" }, svg,
    `Map ${map.id}: mass ${mAx.min}–${mAx.max} kg by velocity ${vAx.min.toFixed(3)}–${vAx.max.toFixed(3)} m/s`
    + (id ? `, estimate ${id.mass_kg.toFixed(2)} kg at ${id.velocity_m_s.toFixed(3)} m/s` : ""));
  const defs = el("defs", {}, svg);
  const clip = el("clipPath", { id: "map-clip" }, defs);
  el("rect", { x: M.l, y: M.t, width: pw, height: ph }, clip);

  // grid and ticks
  const gx = el("g", { class: "tick" }, svg);
  const xt = niceTicks(x0, x1, 8);
  const xd = decimalsFor(xt.length > 1 ? xt[1] - xt[0] : 1);
  for (const t of xt) {
    el("line", { class: "grid", x1: sx(t), x2: sx(t), y1: M.t, y2: M.t + ph }, gx);
    el("line", { x1: sx(t), x2: sx(t), y1: M.t + ph, y2: M.t + ph + 5 }, gx);
    el("text", { x: sx(t), y: M.t + ph + 18, "text-anchor": "middle" }, gx, t.toFixed(xd));
  }
  const yt = niceTicks(y0, y1, 7);
  const yd = decimalsFor(yt.length > 1 ? yt[1] - yt[0] : 1);
  for (const t of yt) {
    el("line", { class: "grid", x1: M.l, x2: M.l + pw, y1: sy(t), y2: sy(t) }, gx);
    el("line", { x1: M.l - 5, x2: M.l, y1: sy(t), y2: sy(t) }, gx);
    el("text", { x: M.l - 8, y: sy(t) + 4, "text-anchor": "end" }, gx, t.toFixed(yd));
  }
  // right axis: drop height h = v^2 / (2 g)
  const h0 = (y0 * y0) / (2 * g), h1 = (y1 * y1) / (2 * g);
  const ht = niceTicks(h0, h1, 7);
  const hd = decimalsFor(ht.length > 1 ? ht[1] - ht[0] : 1);
  for (const h of ht) {
    const v = Math.sqrt(2 * g * h);
    if (v < y0 || v > y1) continue;
    el("line", { x1: M.l + pw, x2: M.l + pw + 5, y1: sy(v), y2: sy(v) }, gx);
    el("text", { x: M.l + pw + 8, y: sy(v) + 4, "text-anchor": "start" }, gx, h.toFixed(hd));
  }
  el("text", { class: "axis-label", x: M.l + pw / 2, y: M.t + ph + 36, "text-anchor": "middle" }, svg, "striking mass M1 (kg)");
  el("text", { class: "axis-label", transform: `translate(16 ${M.t + ph / 2}) rotate(-90)`, "text-anchor": "middle" }, svg, "impact velocity V0 (m/s)");
  el("text", { class: "axis-label", transform: `translate(${W - 10} ${M.t + ph / 2}) rotate(90)`, "text-anchor": "middle" }, svg, "drop height (m)");

  const body = el("g", { "clip-path": "url(#map-clip)" }, svg);
  // iso-energy lines E = M V^2 / 2
  const eMin = 0.5 * mAx.min * vAx.min * vAx.min, eMax = 0.5 * mAx.max * vAx.max * vAx.max;
  const eTicks = niceTicks(eMin, eMax, 5).filter((e) => e > 0);
  const iso = el("g", {}, body);
  for (const e of eTicks) {
    const pts = [];
    for (let k = 0; k <= 60; k++) {
      const m = x0 + ((x1 - x0) * k) / 60;
      if (m <= 0) continue;
      pts.push(`${sx(m).toFixed(1)},${sy(Math.sqrt((2 * e) / m)).toFixed(1)}`);
    }
    el("polyline", { class: "iso", points: pts.join(" ") }, iso);
    // label near where the line leaves the plot at the top, or else at the right
    let vLab = y0 + 0.955 * (y1 - y0);
    let mLab = (2 * e) / (vLab * vLab);
    let anchor = "start";
    if (mLab > x1 - 0.08 * (x1 - x0)) {
      mLab = x1 - 0.01 * (x1 - x0);
      vLab = Math.sqrt((2 * e) / mLab);
      anchor = "end";
    }
    if (vLab > y0 && vLab < y1 && mLab > x0 && mLab < x1) {
      el("text", { class: "iso-label", x: sx(mLab) + (anchor === "end" ? -2 : 4), y: sy(vLab) - 4, "text-anchor": anchor }, iso, `${e} J`);
    }
  }
  // the map's range and nodes
  el("rect", {
    class: "range", x: sx(mAx.min), y: sy(vAx.max),
    width: sx(mAx.max) - sx(mAx.min), height: sy(vAx.min) - sy(vAx.max),
  }, body);
  const nodes = el("g", { class: "nodes" }, body);
  // The nodes as the map has them (not always evenly spaced); older servers give counts only.
  const axisNodes = (ax) => Array.isArray(ax.values) && ax.values.length
    ? ax.values
    : Array.from({ length: Math.max(1, ax.nodes) }, (_, i, a) =>
      a.length === 1 ? ax.min : ax.min + ((ax.max - ax.min) * i) / (a.length - 1));
  for (const m of axisNodes(mAx)) {
    for (const v of axisNodes(vAx)) {
      el("circle", { class: "node", cx: sx(m).toFixed(1), cy: sy(v).toFixed(1), r: 1.8 }, nodes);
    }
  }
  // A k-sigma ellipse of the (mass, velocity) covariance in pixels: a, b are the 1-sigma
  // half-axes along x and y, rho the correlation (screen y points down).
  const rho = id && id.uncertainty && Number.isFinite(id.uncertainty.mass_velocity_correlation)
    ? id.uncertainty.mass_velocity_correlation : 0;
  const covEllipse = (parent, cls, cx, cy, a, b, k) => {
    const c = -rho * a * b;
    const p = (a * a + b * b) / 2, q = Math.sqrt(((a * a - b * b) / 2) ** 2 + c * c);
    const th = (0.5 * Math.atan2(2 * c, a * a - b * b) * 180) / Math.PI;
    return el("ellipse", {
      class: cls, cx, cy,
      rx: (k * Math.sqrt(p + q)).toFixed(2), ry: Math.max(0.5, k * Math.sqrt(Math.max(p - q, 0))).toFixed(2),
      transform: `rotate(${th.toFixed(2)} ${cx} ${cy})`,
    }, parent);
  };
  // the estimate
  let inset = null;
  if (id) {
    const cx = sx(id.mass_kg), cy = sy(id.velocity_m_s);
    let rx = 0, ry = 0;
    if (okSigma) {
      rx = Math.abs(sx(id.mass_kg + sm) - cx);
      ry = Math.abs(sy(id.velocity_m_s + sv) - cy);
      covEllipse(body, "ellipse-2", cx, cy, rx, ry, 2);
      covEllipse(body, "ellipse-1", cx, cy, rx, ry, 1);
    }
    el("line", { class: "estimate", x1: cx - 8, x2: cx + 8, y1: cy, y2: cy }, body);
    el("line", { class: "estimate", x1: cx, x2: cx, y1: cy - 8, y2: cy + 8 }, body);
    el("circle", { class: "estimate-dot", cx, cy, r: 2.5, "data-mass": id.mass_kg, "data-velocity": id.velocity_m_s }, body);
    // An ellipse too small to see at the map's scale gets an enlarged inset.
    if (okSigma && sm > 0 && sv > 0 && (rx < 6 || ry < 6)) {
      const iw = 176, ih = 124;
      const corners = [
        [M.l + pw - iw - 8, M.t + 8], [M.l + 8, M.t + ph - ih - 8],
        [M.l + pw - iw - 8, M.t + ph - ih - 8], [M.l + 8, M.t + 8],
      ];
      const far = corners.map(([x, y]) => [x, y, Math.hypot(x + iw / 2 - cx, y + ih / 2 - cy)])
        .sort((a, b) => b[2] - a[2])[0];
      inset = { x: far[0], y: far[1], w: iw, h: ih, cx, cy };
    }
  }
  el("rect", { class: "frame", x: M.l, y: M.t, width: pw, height: ph }, svg);

  if (inset) {
    const { x, y, w, h } = inset;
    const k = 3; // the inset spans +-3 sigma on both axes
    const isx = (m) => x + w / 2 + ((m - id.mass_kg) / (k * sm)) * (w / 2 - 6);
    const isy = (v) => y + 14 + (h - 14) / 2 - ((v - id.velocity_m_s) / (k * sv)) * ((h - 14) / 2 - 6);
    el("rect", { class: "inset-marker", x: inset.cx - 6, y: inset.cy - 6, width: 12, height: 12 }, svg);
    el("line", { class: "inset-link", x1: inset.cx, y1: inset.cy, x2: x + w / 2, y2: y + h / 2 }, svg);
    const g = el("g", { class: "inset" }, svg);
    el("rect", { class: "inset-box", x, y, width: w, height: h, rx: 4 }, g);
    el("text", { class: "inset-title", x: x + 6, y: y + 11 }, g, `estimate enlarged (±3σ)`);
    const ecx = isx(id.mass_kg), ecy = isy(id.velocity_m_s);
    const erx = isx(id.mass_kg + sm) - ecx, ery = ecy - isy(id.velocity_m_s + sv);
    el("line", { class: "grid", x1: x + 6, x2: x + w - 6, y1: ecy, y2: ecy }, g);
    el("line", { class: "grid", x1: ecx, x2: ecx, y1: y + 18, y2: y + h - 6 }, g);
    covEllipse(g, "ellipse-2", ecx, ecy, erx, ery, 2);
    covEllipse(g, "ellipse-1", ecx, ecy, erx, ery, 1);
    el("line", { class: "estimate", x1: ecx - 6, x2: ecx + 6, y1: ecy, y2: ecy }, g);
    el("line", { class: "estimate", x1: ecx, x2: ecx, y1: ecy - 6, y2: ecy + 6 }, g);
    const dm = Math.max(0, 1 - Math.floor(Math.log10(sm)));
    const dv = Math.max(0, 1 - Math.floor(Math.log10(sv)));
    el("text", { class: "inset-scale", x: x + w - 6, y: ecy - 4, "text-anchor": "end" }, g, `σ ${sm.toFixed(dm)} kg`);
    el("text", { class: "inset-scale", x: ecx + 4, y: y + h - 8 }, g, `σ ${sv.toFixed(dv)} m/s`);
  }

  // legend, in a row under the axis label
  const lg = el("g", { class: "legend", transform: `translate(${M.l} ${H - 14})` }, svg);
  const rows = [["range", "map range and nodes"], ["iso", "equal impact energy"]];
  if (id) {
    rows.push(["est", "estimate"]);
    if (okSigma) rows.push(["e1", "1σ"], ["e2", "2σ"]);
  }
  let lx = 0;
  for (const [key, label] of rows) {
    if (key === "range") {
      el("rect", { class: "range", x: lx, y: -9, width: 16, height: 10 }, lg);
      el("circle", { class: "node", cx: lx + 8, cy: -4, r: 1.8 }, lg);
    } else if (key === "iso") el("line", { class: "iso", x1: lx, x2: lx + 16, y1: -4, y2: -4 }, lg);
    else if (key === "est") {
      el("line", { class: "estimate", x1: lx + 2, x2: lx + 14, y1: -4, y2: -4 }, lg);
      el("line", { class: "estimate", x1: lx + 8, x2: lx + 8, y1: -10, y2: 2 }, lg);
    } else if (key === "e1") el("ellipse", { class: "ellipse-1", cx: lx + 8, cy: -4, rx: 8, ry: 5 }, lg);
    else el("ellipse", { class: "ellipse-2", cx: lx + 8, cy: -4, rx: 8, ry: 5 }, lg);
    const t = el("text", { x: lx + 22, y: 0 }, lg, label);
    lx += 22 + label.length * 6.4 + 16;
    void t;
  }

  container.textContent = "";
  container.appendChild(svg);
  return okSigma || !id;
}
