// Live plots (uPlot): rolling windows of telemetry, and the 2D map of path vs reference.

import uPlot from "/vendor/uplot/uPlot.esm.js";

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
          id: "pitch", title: "Pitch [deg]", on: true,
          series: [
            { label: "pitch", get: (s) => deg(s.estimate?.pitch_rad) },
            { label: "pitch ref", get: (s) => deg(s.internals?.pitch_ref_rad), dash: [6, 4] },
            { label: "truth", get: (s) => deg(s.truth?.pitch_rad), faint: true },
          ],
        }
      : {
          id: "roll", title: "Roll [deg]", on: true,
          series: [
            { label: "roll", get: (s) => deg(s.estimate?.roll_rad) },
            { label: "roll ref", get: (s) => deg(s.internals?.roll_ref_rad), dash: [6, 4] },
            { label: "truth", get: (s) => deg(s.truth?.roll_rad), faint: true },
          ],
        },
    isSegway
      ? {
          id: "turn", title: "Turn torque [N m]", on: true,
          series: [{ label: "turn torque", get: (s) => s.internals?.turn_torque_nm ?? null }],
        }
      : {
          id: "steer", title: "Steering angle [deg] and steer-rate command [rad/s]", on: true,
          series: [
            { label: "steer [deg]", get: (s) => deg(s.estimate?.steer_rad) },
            { label: "steer rate cmd [rad/s]", get: (s) => s.internals?.steer_rate_cmd_rad_s ?? null, scale: "rate" },
          ],
        },
    {
      id: "speed", title: "Speed [m/s]", on: true,
      series: [
        { label: "speed", get: (s) => s.estimate?.speed_m_s ?? null },
        { label: "speed ref", get: (s) => s.internals?.speed_ref_m_s ?? null, dash: [6, 4] },
      ],
    },
    {
      id: "lateral", title: "Lateral error [m]", on: !isSegway,
      series: [{ label: "lateral error", get: (s) => s.internals?.lateral_error_m ?? null }],
    },
    {
      id: "lateness", title: "Loop lateness [ms]", on: true,
      series: [
        { label: "p99", get: (s) => (s.loop?.lateness_p99_s == null ? null : s.loop.lateness_p99_s * 1000) },
        { label: "max", get: (s) => (s.loop?.lateness_max_s == null ? null : s.loop.lateness_max_s * 1000), dash: [4, 4] },
      ],
    },
  ];
}

/** One rolling time plot. */
class TimePlot {
  constructor(def, container) {
    this.def = def;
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
    const hasRate = def.series.some((s) => s.scale === "rate");
    this.plot = new uPlot(
      {
        width: this.width(),
        height: 190,
        scales: { x: { time: false }, y: {}, ...(hasRate ? { rate: {} } : {}) },
        axes: [
          { label: "t [s]", stroke: "#000", grid: { stroke: "#ccc" } },
          { stroke: "#000", grid: { stroke: "#ccc" } },
          ...(hasRate ? [{ scale: "rate", side: 1, stroke: COLOURS[1], grid: { show: false } }] : []),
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
          })),
        ],
        legend: { live: false },
        cursor: { drag: { x: false, y: false } },
      },
      this.data,
      this.el,
    );
  }

  width() {
    return Math.max(300, Math.floor(this.el.clientWidth || 480) - 8);
  }

  push(t, sample) {
    this.data[0].push(t);
    this.def.series.forEach((s, i) => {
      const v = s.get(sample);
      this.data[i + 1].push(v == null || !Number.isFinite(v) ? null : v);
    });
    const cut = this.data[0].findIndex((x) => x >= t - WINDOW_S);
    const drop = Math.max(cut > 0 ? cut : 0, this.data[0].length - MAX_POINTS);
    if (drop > 0) this.data.forEach((col) => col.splice(0, drop));
    this.points += 1;
  }

  draw() {
    if (this.el.hidden) return;
    this.plot.setData(this.data);
    this.el.dataset.points = String(this.points);
  }

  resize() {
    this.plot.setSize({ width: this.width(), height: 190 });
  }
}

/** All time plots with a selector; `push` stores a sample, `draw` repaints (call at <= 30 Hz). */
export class Plots {
  constructor(container, selector, isSegway) {
    this.container = container;
    this.selector = selector;
    this.plots = [];
    this.firstDrawAt = null;
    this.build(isSegway);
    window.addEventListener("resize", () => this.plots.forEach((p) => p.resize()));
  }

  build(isSegway) {
    this.container.replaceChildren();
    this.selector.querySelectorAll("label").forEach((l) => l.remove());
    this.plots = plotDefinitions(isSegway).map((def) => {
      const plot = new TimePlot(def, this.container);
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

  push(t, sample) {
    for (const p of this.plots) p.push(t, sample);
  }

  draw() {
    for (const p of this.plots) p.draw();
    if (this.firstDrawAt == null && this.plots.some((p) => p.points > 0)) {
      this.firstDrawAt = performance.now();
    }
  }
}

/**
 * The 2D map: driven path (estimate), ground truth when simulated, and the reference
 * trajectory, on equal east and north scales. uPlot in its x-y ("facets") mode.
 */
export class PathMap {
  constructor(container) {
    this.container = container;
    this.path = [[], []];
    this.truth = [[], []];
    this.reference = [[], []];
    this.vehicle = [[], []];
    this.points = 0;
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
    this.plot = new uPlot(
      {
        mode: 2,
        width: this.size().w,
        height: this.size().h,
        scales: {
          x: { time: false, range: () => this.range().x },
          y: { range: () => this.range().y },
        },
        axes: [
          { label: "east [m]", stroke: "#000", grid: { stroke: "#ccc" } },
          { label: "north [m]", stroke: "#000", grid: { stroke: "#ccc" } },
        ],
        series: [
          null,
          { label: "reference", stroke: "#7a7a7a", width: 3, dash: [10, 6], facets, paths: line },
          { label: "truth", stroke: "rgba(0,0,0,0.3)", width: 1.5, facets, paths: line },
          { label: "driven path", stroke: "#003fa3", width: 3, facets, paths: line },
          { label: "vehicle", stroke: "#000", fill: "#c00000", width: 2, facets, paths: dot },
        ],
        legend: { live: false },
        cursor: { show: false },
      },
      [null, this.reference, this.truth, this.path, this.vehicle],
      container,
    );
    window.addEventListener("resize", () => this.resize());
  }

  resize() {
    const { w, h } = this.size();
    this.plot.setSize({ width: w, height: h });
  }

  size() {
    const w = Math.max(300, Math.floor(this.container.clientWidth || 480) - 8);
    // (clientWidth is 0 while hidden: 480 until the view is shown and resize() runs.)
    return { w, h: Math.min(520, Math.max(300, Math.round(w * 0.75))) };
  }

  /** Equal-aspect ranges covering everything drawn, with a margin. */
  range() {
    const xs = [...this.path[0], ...this.reference[0], ...this.truth[0]];
    const ys = [...this.path[1], ...this.reference[1], ...this.truth[1]];
    if (!xs.length) return { x: [-10, 10], y: [-10, 10] };
    let [x0, x1] = [Math.min(...xs), Math.max(...xs)];
    let [y0, y1] = [Math.min(...ys), Math.max(...ys)];
    const { w, h } = this.size();
    const span = Math.max(x1 - x0, ((y1 - y0) * w) / h, 4) * 1.1;
    const cx = (x0 + x1) / 2;
    const cy = (y0 + y1) / 2;
    const spanY = (span * h) / w;
    return { x: [cx - span / 2, cx + span / 2], y: [cy - spanY / 2, cy + spanY / 2] };
  }

  setReference(points) {
    this.reference = [points.map((p) => p[0]), points.map((p) => p[1])];
  }

  push(x, y, truth) {
    const add = (series, px, py) => {
      const n = series[0].length;
      if (n && Math.hypot(series[0][n - 1] - px, series[1][n - 1] - py) < 0.05) return;
      series[0].push(px);
      series[1].push(py);
      if (series[0].length > 5000) { series[0].shift(); series[1].shift(); }
    };
    if (Number.isFinite(x) && Number.isFinite(y)) {
      add(this.path, x, y);
      this.vehicle = [[x], [y]];
      this.points += 1;
    }
    if (truth && Number.isFinite(truth.x_m) && Number.isFinite(truth.y_m)) add(this.truth, truth.x_m, truth.y_m);
  }

  clearPath() {
    this.path = [[], []];
    this.truth = [[], []];
  }

  draw() {
    this.plot.setData([null, this.reference, this.truth, this.path, this.vehicle]);
    this.container.dataset.points = String(this.points);
  }
}

/** Reference trajectory points (east, north) from the config's trajectory shape. */
export function referencePoints(trajectory) {
  const shape = trajectory?.shape;
  if (!shape) return [];
  const pts = [];
  switch (shape.kind) {
    case "line": {
      const h = ((shape.heading_deg ?? 0) * Math.PI) / 180;
      const L = shape.length_m ?? 100;
      pts.push([0, 0], [L * Math.cos(h), L * Math.sin(h)]);
      break;
    }
    case "circle": {
      // Starting at the origin heading east, turning left: centre at (0, R).
      const R = shape.radius_m;
      for (let i = 0; i <= 180; i++) {
        const a = -Math.PI / 2 + (2 * Math.PI * i) / 180;
        pts.push([R * Math.cos(a), R + R * Math.sin(a)]);
      }
      break;
    }
    case "ascending_sine": {
      const L = shape.length_m ?? 100;
      const n = 400;
      for (let i = 0; i <= n; i++) {
        const x = (L * i) / n;
        pts.push([x, shape.amplitude_m * Math.sin((2 * Math.PI * x) / shape.wavelength_m)]);
      }
      break;
    }
    case "table":
      for (const p of shape.points ?? []) pts.push([p[0], p[1]]);
      break;
    default:
      break;
  }
  return pts;
}
