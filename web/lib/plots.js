// Live plots (uPlot): rolling windows of telemetry against time into the run, and the 2D
// map of the driven path, the truth and the served reference path in the run's frame.

import uPlot from "/vendor/uplot/uPlot.esm.js";
import { setData, setText } from "./dom.js";
import { fixWord, fmt } from "./status.js";

const WINDOW_S = 20;
const MAX_POINTS = 2400;

const COLOURS = ["#003fa3", "#c00000", "#006b1f", "#7a3b00", "#5b1a8f"];

/**
 * What each plot shows. `series` entries pick a value from the latest samples
 * (estimate, internals, loop, truth) in display units; null when not known.
 */
export function plotDefinitions(isSegway) {
  const deg = (r) => (r == null ? null : (r * 180) / Math.PI);
  return [
    isSegway
      ? {
          id: "pitch", title: "Pitch [deg]", on: true, minSpan: 2,
          series: [
            { label: "pitch", get: (s) => deg(s.estimate?.pitch_rad) },
            { label: "pitch ref", get: (s) => deg(s.internals?.pitch_ref_rad), dash: [6, 4] },
            { label: "truth", get: (s) => deg(s.truth?.pitch_rad), faint: true },
          ],
        }
      : {
          id: "roll", title: "Roll [deg]", on: true, minSpan: 2,
          series: [
            { label: "roll", get: (s) => deg(s.estimate?.roll_rad) },
            { label: "roll ref", get: (s) => deg(s.internals?.roll_ref_rad), dash: [6, 4] },
            { label: "truth", get: (s) => deg(s.truth?.roll_rad), faint: true },
          ],
        },
    isSegway
      ? {
          id: "turn", title: "Turn torque [N m]", on: true, minSpan: 0.5,
          series: [{ label: "turn torque", get: (s) => s.internals?.turn_torque_nm ?? null }],
        }
      : {
          id: "steer", title: "Steering angle [deg] and steer-rate command [rad/s]", on: true, minSpan: 2,
          series: [
            { label: "steer [deg]", get: (s) => deg(s.estimate?.steer_rad) },
            { label: "steer rate cmd [rad/s]", get: (s) => s.internals?.steer_rate_cmd_rad_s ?? null, scale: "rate" },
          ],
        },
    {
      id: "speed", title: "Speed [m/s]", on: true, minSpan: 0.5,
      series: [
        { label: "speed", get: (s) => s.estimate?.speed_m_s ?? null },
        { label: "speed ref", get: (s) => s.internals?.speed_ref_m_s ?? null, dash: [6, 4] },
      ],
    },
    {
      id: "lateral", title: "Lateral error [m]", on: false, minSpan: 0.2,
      series: [{ label: "lateral error", get: (s) => s.internals?.lateral_error_m ?? null }],
    },
    {
      id: "lateness", title: "Loop lateness [ms]", on: false, minSpan: 0.5,
      series: [
        { label: "p99", get: (s) => (s.loop?.lateness_p99_s == null ? null : s.loop.lateness_p99_s * 1000) },
        { label: "max", get: (s) => (s.loop?.lateness_max_s == null ? null : s.loop.lateness_max_s * 1000), dash: [4, 4] },
      ],
    },
  ];
}

/** Axis labels with a real minus sign, and room for them (uPlot clips wider labels). */
const tickValues = (u, vals) => vals.map((v) => (v == null ? "" : fmt(v, decimals(vals))));
function decimals(vals) {
  const finite = vals.filter((v) => v != null && Number.isFinite(v));
  if (finite.length < 2) return 2;
  const step = Math.abs(finite[1] - finite[0]) || 1;
  return Math.max(0, Math.min(4, -Math.floor(Math.log10(step))));
}
const AXIS_SIZE = 64;

/**
 * y range: the data with a 10 % margin, but never narrower than the plot's `minSpan`
 * (flat data reads as a flat line about its value, not as 0..100 of noise).
 */
export function yRange(min, max, minSpan) {
  if (min == null || max == null || !Number.isFinite(min) || !Number.isFinite(max)) return [-minSpan / 2, minSpan / 2];
  const span = Math.max(max - min, minSpan);
  const mid = (min + max) / 2;
  const half = (span * 1.1) / 2;
  return [mid - half, mid + half];
}

/** One rolling time plot: x is seconds into the run. Pause freezes it; drag zooms. */
class TimePlot {
  constructor(def, container, owner) {
    this.def = def;
    this.owner = owner;
    this.el = document.createElement("div");
    this.el.className = "plot";
    this.el.dataset.testid = `plot-${def.id}`;
    this.el.dataset.points = "0";
    const h = document.createElement("h3");
    h.textContent = def.title;
    this.el.append(h);
    container.append(this.el);
    this.data = [[], ...def.series.map(() => [])];
    this.points = 0;
    this.zoomed = false;
    const hasRate = def.series.some((s) => s.scale === "rate");
    const range = (scale) => (u, min, max) => yRange(min, max, scale === "rate" ? 0.2 : def.minSpan ?? 1);
    this.plot = new uPlot(
      {
        width: this.width(),
        height: this.height(),
        scales: {
          x: { time: false },
          y: { range: range("y") },
          ...(hasRate ? { rate: { range: range("rate") } } : {}),
        },
        axes: [
          { stroke: "#000", grid: { stroke: "#ccc" }, values: tickValues, size: 30 },
          { stroke: "#000", grid: { stroke: "#ccc" }, size: AXIS_SIZE, values: tickValues, space: 18 },
          ...(hasRate ? [{ scale: "rate", side: 1, stroke: COLOURS[1], grid: { show: false }, size: AXIS_SIZE, values: tickValues, space: 18 }] : []),
        ],
        series: [
          { label: "t" },
          ...def.series.map((s, i) => ({
            label: s.label,
            stroke: s.faint ? "rgba(0,0,0,0.35)" : COLOURS[i % COLOURS.length],
            width: s.faint ? 1.5 : 2.5,
            dash: s.dash,
            scale: s.scale ?? "y",
            spanGaps: true,
            points: { show: false },
          })),
        ],
        legend: { live: false, show: def.series.length > 1 },
        // Drag across to zoom into time (the plot pauses); double-click returns to live.
        cursor: { drag: { x: true, y: false, setScale: true }, points: { show: false } },
        hooks: {
          setSelect: [() => { this.zoomed = true; this.owner.pause(true); }],
        },
      },
      this.data,
      this.el,
    );
    this.plot.over.addEventListener("dblclick", () => { this.zoomed = false; this.owner.pause(false); });
  }

  width() {
    return Math.max(260, Math.floor(this.el.clientWidth || 480) - 8);
  }

  height() {
    return this.owner.plotHeight;
  }

  push(t, sample) {
    this.data[0].push(t);
    this.def.series.forEach((s, i) => {
      const v = s.get(sample);
      this.data[i + 1].push(v == null || !Number.isFinite(v) ? null : v);
    });
    this.points += 1;
  }

  /** Keep the last WINDOW_S seconds (and at most MAX_POINTS), unless paused. */
  trim() {
    const t = this.data[0][this.data[0].length - 1];
    const cut = this.data[0].findIndex((x) => x >= t - WINDOW_S);
    const drop = Math.max(cut > 0 ? cut : 0, this.data[0].length - MAX_POINTS);
    if (drop > 0) this.data.forEach((col) => col.splice(0, drop));
  }

  clear() {
    this.data.forEach((col) => { col.length = 0; });
  }

  draw() {
    if (this.el.hidden) return;
    this.plot.setData(this.data, !this.zoomed);
    setData(this.el, "points", this.points);
  }

  resize() {
    this.plot.setSize({ width: this.width(), height: this.height() });
  }
}

/** All time plots with a selector; `push` stores a sample, `draw` repaints (call at <= 10 Hz). */
export class Plots {
  constructor(container, selector, isSegway, pauseButton = null) {
    this.container = container;
    this.selector = selector;
    this.pauseButton = pauseButton;
    this.plots = [];
    this.firstDrawAt = null;
    this.paused = false;
    this.t0 = null; // loop time the current run started (s); x = t - t0
    this.plotHeight = 120;
    this.build(isSegway);
    pauseButton?.addEventListener("click", () => this.pause(!this.paused));
    window.addEventListener("resize", () => this.plots.forEach((p) => p.resize()));
  }

  build(isSegway) {
    this.container.replaceChildren();
    this.selector.querySelectorAll("label").forEach((l) => l.remove());
    this.plots = plotDefinitions(isSegway).map((def) => {
      const plot = new TimePlot(def, this.container, this);
      const label = document.createElement("label");
      label.className = "check";
      const box = document.createElement("input");
      box.type = "checkbox";
      box.checked = def.on;
      box.dataset.plot = def.id;
      box.addEventListener("change", () => {
        plot.el.hidden = !box.checked;
        if (box.checked) { plot.resize(); plot.draw(); }
      });
      label.append(box, ` ${def.title.replace(/ \[.*$/, "")}`);
      this.selector.append(label);
      plot.el.hidden = !def.on;
      return plot;
    });
  }

  /** A run started at loop time `t0_s`: time restarts at 0 and the old run's trace goes. */
  startRun(t0_s) {
    this.t0 = t0_s;
    for (const p of this.plots) { p.clear(); p.zoomed = false; }
    this.pause(false);
  }

  /** Pause keeps the window still (data keeps arriving and is kept); resume goes live. */
  pause(on) {
    this.paused = !!on;
    if (!on) for (const p of this.plots) p.zoomed = false;
    if (this.pauseButton) {
      this.pauseButton.textContent = on ? "Resume" : "Pause";
      this.pauseButton.setAttribute("aria-pressed", String(!!on));
    }
    this.container.dataset.paused = String(!!on);
    if (!on) this.draw();
  }

  push(t, sample) {
    if (this.t0 == null) this.t0 = t; // before any run: time since the panel opened
    for (const p of this.plots) p.push(t - this.t0, sample);
  }

  draw() {
    if (this.paused) return;
    for (const p of this.plots) { p.trim(); p.draw(); }
    if (this.firstDrawAt == null && this.plots.some((p) => p.points > 0)) {
      this.firstDrawAt = performance.now();
    }
  }
}

/**
 * The 2D map: driven path (estimate), ground truth when simulated, and the reference path
 * the server serves (the controller's own points), on equal east and north scales in the
 * run's frame. uPlot in its x-y ("facets") mode. The truth arrives in the simulator's
 * world frame and is moved into the run's frame with the served `truth_frame`.
 */
export class PathMap {
  constructor(container) {
    this.container = container;
    this.path = [[], []];
    this.truth = [[], []];
    this.reference = [[], []];
    this.vehicle = [[], []];
    this.frame = null;
    this.fix = null;
    this.points = 0;
    this.changed = true; // something to draw since the last draw()
    this.bounds = null; // [x0, x1, y0, y1] of everything drawn, kept incrementally
    this.fixLabel = document.createElement("div");
    this.fixLabel.className = "map-fix";
    this.fixLabel.dataset.testid = "map-fix";
    this.fixLabel.textContent = "GNSS: no fix";
    const line = (u, sidx) => {
      const [xs, ys] = u.data[sidx];
      const s = u.series[sidx];
      const p = new Path2D();
      for (let i = 0; i < xs.length; i++) {
        const x = u.valToPos(xs[i], s.facets[0].scale, true);
        const y = u.valToPos(ys[i], s.facets[1].scale, true);
        if (i === 0) p.moveTo(x, y); else p.lineTo(x, y);
      }
      return { stroke: p, fill: null, clip: null, band: null, gaps: null, flags: 0 };
    };
    const dot = (u, sidx) => {
      const [xs, ys] = u.data[sidx];
      const s = u.series[sidx];
      const p = new Path2D();
      if (xs.length) {
        const x = u.valToPos(xs[xs.length - 1], s.facets[0].scale, true);
        const y = u.valToPos(ys[ys.length - 1], s.facets[1].scale, true);
        p.moveTo(x + 9, y);
        p.arc(x, y, 9, 0, 2 * Math.PI);
      }
      return { stroke: p, fill: p, clip: null, band: null, gaps: null, flags: 0 };
    };
    const facets = [{ scale: "x", auto: false }, { scale: "y", auto: false }];
    const { w, h } = this.size();
    this.plot = new uPlot(
      {
        mode: 2,
        width: w,
        height: h,
        scales: {
          x: { time: false, range: () => this.range().x },
          y: { range: () => this.range().y },
        },
        axes: [
          { label: "east [m]", stroke: "#000", grid: { stroke: "#ccc" }, values: tickValues },
          { label: "north [m]", stroke: "#000", grid: { stroke: "#ccc" }, size: AXIS_SIZE, values: tickValues },
        ],
        series: [
          null,
          { label: "reference", stroke: "#7a7a7a", width: 3, dash: [10, 6], facets, paths: line },
          { label: "truth", stroke: "rgba(0,0,0,0.45)", width: 1.5, facets, paths: line },
          { label: "driven path", stroke: "#003fa3", width: 3, facets, paths: line },
          { label: "vehicle", stroke: "#000", fill: "#c00000", width: 2, facets, paths: dot },
        ],
        legend: { live: false },
        cursor: { show: false },
      },
      [null, this.reference, this.truth, this.path, this.vehicle],
      container,
    );
    container.append(this.fixLabel);
    window.addEventListener("resize", () => this.resize());
  }

  resize() {
    const { w, h } = this.size();
    this.plot.setSize({ width: w, height: h });
  }

  size() {
    const w = Math.max(280, Math.floor(this.container.clientWidth || 480) - 8);
    // (clientWidth is 0 while hidden: 480 until the view is shown and resize() runs.)
    // The legend and the fix line sit below the canvas, inside the same box.
    const room = this.container.clientHeight ? this.container.clientHeight - 84 : Math.round(w * 0.8);
    return { w, h: Math.min(720, Math.max(260, room)) };
  }

  grow(x, y) {
    const b = this.bounds;
    if (!b) this.bounds = [x, x, y, y];
    else {
      if (x < b[0]) b[0] = x; else if (x > b[1]) b[1] = x;
      if (y < b[2]) b[2] = y; else if (y > b[3]) b[3] = y;
    }
  }

  rebound() {
    this.bounds = null;
    for (const [xs, ys] of [this.reference, this.path, this.truth]) {
      for (let i = 0; i < xs.length; i++) this.grow(xs[i], ys[i]);
    }
  }

  /** Equal-aspect ranges covering everything drawn, with a margin. */
  range() {
    const b = this.bounds;
    if (!b) return { x: [-10, 10], y: [-10, 10] };
    const [x0, x1, y0, y1] = b;
    // Equal metres per pixel over the plotting area (the canvas less its axes).
    const box = this.plot?.bbox;
    const { w, h } = box && box.width > 0 ? { w: box.width, h: box.height } : this.size();
    const span = Math.max(x1 - x0, ((y1 - y0) * w) / h, 4) * 1.1;
    const cx = (x0 + x1) / 2;
    const cy = (y0 + y1) / 2;
    const spanY = (span * h) / w;
    return { x: [cx - span / 2, cx + span / 2], y: [cy - spanY / 2, cy + spanY / 2] };
  }

  /** The served reference path (GET /api/trajectory/reference): its points and the run's frame. */
  setReference(ref) {
    const pts = ref?.points ?? [];
    this.reference = [pts.map((p) => p[0]), pts.map((p) => p[1])];
    const frame = ref?.truth_frame ?? null;
    const changed = JSON.stringify(frame) !== JSON.stringify(this.frame);
    this.frame = frame;
    if (changed) this.truth = [[], []];
    this.rebound();
    this.changed = true;
  }

  /** The truth (simulator world frame) in the run's frame. */
  toRun(x, y) {
    const f = this.frame;
    if (!f) return [x, y];
    const dx = x - f.x_m;
    const dy = y - f.y_m;
    const c = Math.cos(f.yaw_rad);
    const s = Math.sin(f.yaw_rad);
    return [c * dx + s * dy, -s * dx + c * dy];
  }

  setFix(fix) {
    this.fix = fix;
    const text = fix ? `GNSS: ${fixWord(fix)} · ${fix.num_sv} sats · ±${fmt(fix.h_acc_m, 2)} m` : "GNSS: no fix";
    setText(this.fixLabel, text);
    setData(this.fixLabel, "fix", fixWord(fix));
    setText(document.getElementById("gnss-fix"), fixWord(fix));
  }

  push(x, y, truth) {
    const add = (series, px, py) => {
      const n = series[0].length;
      if (n && Math.hypot(series[0][n - 1] - px, series[1][n - 1] - py) < 0.05) return;
      series[0].push(px);
      series[1].push(py);
      this.grow(px, py);
      this.changed = true;
      if (series[0].length > 5000) { series[0].shift(); series[1].shift(); }
    };
    if (Number.isFinite(x) && Number.isFinite(y)) {
      add(this.path, x, y);
      const [[vx], [vy]] = this.vehicle;
      if (vx !== x || vy !== y) { this.vehicle = [[x], [y]]; this.changed = true; }
      this.points += 1;
    }
    if (truth && Number.isFinite(truth.x_m) && Number.isFinite(truth.y_m)) {
      const [tx, ty] = this.toRun(truth.x_m, truth.y_m);
      add(this.truth, tx, ty);
    }
  }

  clearPath() {
    this.path = [[], []];
    this.truth = [[], []];
    this.rebound();
    this.changed = true;
  }

  draw() {
    this.changed = false;
    this.plot.setData([null, this.reference, this.truth, this.path, this.vehicle]);
    setData(this.container, "points", this.points);
  }

  /** The live panel's redraw: only when something changed since the last draw (a vehicle standing still costs nothing). */
  drawChanged() {
    if (this.changed) this.draw();
  }
}

// For the run player (lib/player.js): the same tick labels, axis room and colours.
export { tickValues, AXIS_SIZE, COLOURS };
