// The run player: any recorded, imported or replayed run on a timeline that scrubs the
// plots, the map and the 3D view together.
//
// The server reads the MCAP and serves thinned JSON (GET /api/runs/{name}/player, /series,
// /track, /frame): a run's file can be hundreds of MB of zstd chunks, and reading it in
// the browser would cost the operator's laptop the download, the decompression and the
// parsing of every message for a plot of 2000 points. The plots are the live panel's own
// (lib/plots.js `plotDefinitions`), fed with samples rebuilt from the series; the map is the
// live `PathMap`. The 3D view is one scene for every browser (viser, server-side): the
// player puts a second vehicle there through PUT /api/scene/playback (server/playback.py).

import uPlot from "/vendor/uplot/uPlot.esm.js";
import { AXIS_SIZE, COLOURS, PathMap, plotDefinitions, tickValues, yRange } from "./plots.js";
import { fmt } from "./status.js";
import { el } from "./config_editor.js";
import { filesApi } from "./files_api.js";
import { detailText } from "./api.js";

const SERIES_POINTS = 2000;
const SCENE_PERIOD_MS = 100;
const FRAME_PERIOD_MS = 300;
const SPEEDS = [0.5, 1, 2, 5, 10];
/** The first of these a run has is its comparison trace (the recorded or on-board estimate). */
const COMPARE_TOPICS = ["/recorded/estimate", "/onboard/estimate"];
const CONTROLLER_TOPICS = ["/controller", "/onboard/controller", "/recorded/controller"];

/** Index of the last element of sorted `xs` at or before `x` (0 when before the first). */
export function indexAt(xs, x) {
  let lo = 0;
  let hi = xs.length - 1;
  if (hi < 0 || x <= xs[0]) return 0;
  if (x >= xs[hi]) return hi;
  while (hi - lo > 1) {
    const mid = (lo + hi) >> 1;
    if (xs[mid] <= x) lo = mid; else hi = mid;
  }
  return lo;
}

function numericFields(message) {
  return Object.entries(message ?? {})
    .filter(([k, v]) => typeof v === "number" && k !== "t_s")
    .map(([k]) => k);
}

const deg = (r) => (r == null || !Number.isFinite(r) ? null : (r * 180) / Math.PI);

export class Player {
  /** `root`: an empty element the player fills; `say(text, ok)`: where its messages go. */
  constructor(root, { say = () => {}, canShow3d = () => true } = {}) {
    this.root = root;
    this.say = say;
    this.canShow3d = canShow3d;
    this.name = null;
    this.index = null;
    this.t = 0; // time into the run (s)
    this.duration = 0;
    this.samples = [];
    this.times = [];
    this.plots = [];
    this.map = null;
    this.playing = false;
    this.speed = 1;
    this.sceneAt = 0;
    this.scenePending = null;
    this.pathSent = false;
    this.frameTimer = null;
    this.seeks = 0;
    this.build();
  }

  build() {
    this.title = el("h2", { text: "Player" });
    this.closeBtn = el("button", { type: "button", class: "small", text: "Close", "data-testid": "player-close" });
    this.closeBtn.addEventListener("click", () => this.close());
    this.title.append(" ", this.closeBtn);
    this.outcome = el("p", { class: "player-outcome", "data-testid": "player-outcome" });
    this.playBtn = el("button", { type: "button", class: "big", text: "▶ Play", "data-testid": "player-play" });
    this.playBtn.addEventListener("click", () => (this.playing ? this.pause() : this.play()));
    this.slider = el("input", {
      type: "range", min: "0", max: "1", step: "0.01", value: "0", class: "player-timeline",
      "data-testid": "player-timeline", "aria-label": "Time into the run (s)",
    });
    this.slider.addEventListener("input", () => { this.pause(); this.seek(Number(this.slider.value)); });
    this.clock = el("span", { class: "player-clock num", "data-testid": "player-clock", text: "0.0 / 0.0 s" });
    this.speedSel = el("select", { "aria-label": "Playback speed" },
      ...SPEEDS.map((s) => el("option", { value: String(s), text: `${s}×`, selected: s === 1 })));
    this.speedSel.addEventListener("change", () => { this.speed = Number(this.speedSel.value); });
    this.show3d = el("input", { type: "checkbox", "data-testid": "player-3d" });
    this.show3d.addEventListener("change", () => this.on3dToggle());
    const label3d = el("label", { class: "check", title: "Put the played vehicle in the 3D view (its camera follows it); not while a run is in progress" },
      this.show3d, " show in the 3D view");
    this.readout = el("div", { class: "player-readout", "data-testid": "player-readout" });
    this.stateLine = el("div", { class: "player-state", "data-testid": "player-state" });
    this.mapBox = el("div", { class: "map player-map", "data-testid": "player-map" });
    this.plotBox = el("div", { class: "plots player-plots", "data-testid": "player-plots" });
    this.root.replaceChildren(
      this.title, this.outcome,
      el("div", { class: "row player-controls" }, this.playBtn, this.slider, this.clock, this.speedSel, label3d),
      this.readout, this.stateLine,
      el("div", { class: "player-grid" }, this.mapBox, this.plotBox),
    );
  }

  /** Load run `name` and show it at its start. */
  async open(name) {
    this.pause();
    await this.hide3d();
    this.name = name;
    this.root.hidden = false;
    this.root.dataset.state = "loading";
    this.title.firstChild.textContent = `Player: ${name}`;
    this.outcome.textContent = "Loading…";
    const idx = await filesApi.player(name);
    if (this.name !== name) return;
    this.index = idx;
    this.duration = Math.max(0, idx.t_end_s - idx.t_start_s);
    const o = idx.outcome;
    this.outcome.textContent = [
      o.kind, `${fmt(o.duration_s, 1)} s`,
      o.distance_m == null ? null : `${fmt(o.distance_m, 1)} m`,
      o.max_roll_deg == null ? null : `max roll ${fmt(o.max_roll_deg, 1)}°`,
      `last stop: ${o.last_stop_reason ?? "none"}`,
      o.vehicle,
    ].filter(Boolean).join(" · ");
    await this.loadData(idx);
    if (this.name !== name) return;
    this.slider.max = String(this.duration || 1);
    this.slider.step = String(Math.max(0.01, this.duration / 2000));
    this.pathSent = false;
    this.root.dataset.state = "ready";
    this.seek(0);
  }

  /** The series of the topics the plots and the map use, aligned on the estimate's times. */
  async loadData(idx) {
    const topics = idx.topics ?? {};
    const have = (t) => (topics[t] ?? 0) > 0;
    const estimate = idx.estimate_topic;
    const roles = {
      estimate,
      internals: CONTROLLER_TOPICS.find((t) => have(t) && (estimate !== "/onboard/estimate" || t !== "/controller")) ?? null,
      truth: have("/sim/truth") ? "/sim/truth" : null,
      loop: have("/loop") ? "/loop" : null,
      compare: COMPARE_TOPICS.find((t) => have(t) && t !== estimate) ?? null,
    };
    const wanted = [...new Set(Object.values(roles).filter(Boolean))];
    // One message of each topic gives its numeric fields (the series route wants names).
    const last = wanted.length ? await filesApi.frame(this.name, idx.t_end_s, wanted) : { messages: {} };
    const series = {};
    await Promise.all(Object.entries(roles).map(async ([role, topic]) => {
      if (!topic) return;
      const fields = numericFields(last.messages?.[topic]);
      if (!fields.length) return;
      series[role] = await filesApi.series(this.name, topic, fields, SERIES_POINTS);
    }));
    this.roles = roles;
    const base = series.estimate ?? Object.values(series)[0] ?? { t_s: [], fields: {} };
    const t0 = idx.t_start_s;
    this.times = base.t_s.map((t) => t - t0);
    // Each sample is what the live plots get: {estimate, internals, truth, loop} (+ compare).
    this.samples = base.t_s.map((t, i) => {
      const s = {};
      for (const [role, data] of Object.entries(series)) {
        const j = data === base ? i : indexAt(data.t_s, t);
        const m = {};
        for (const [f, col] of Object.entries(data.fields)) m[f] = col[j];
        s[role] = m;
      }
      return s;
    });
    this.isSegway = !!(series.estimate && "pitch_rad" in series.estimate.fields);
    this.buildPlots(!!series.compare, roles.compare);
    const track = await filesApi.track(this.name, SERIES_POINTS);
    this.track = track;
    this.buildMap(track);
  }

  definitions(withCompare, compareTopic) {
    const label = compareTopic === "/onboard/estimate" ? "on-board" : "recorded";
    const extra = {
      roll: (s) => deg(s.compare?.roll_rad),
      pitch: (s) => deg(s.compare?.pitch_rad),
      steer: (s) => deg(s.compare?.steer_rad),
      speed: (s) => s.compare?.speed_m_s ?? null,
    };
    return plotDefinitions(this.isSegway).map((d) => ({
      ...d,
      series: withCompare && extra[d.id] ? [...d.series, { label, get: extra[d.id], faint: true, dash: [3, 3] }] : d.series,
    }));
  }

  buildPlots(withCompare, compareTopic) {
    this.plots.forEach((p) => p.u.destroy());
    this.plotBox.replaceChildren();
    const width = Math.max(280, (this.plotBox.clientWidth || 560) - 8);
    this.plots = this.definitions(withCompare, compareTopic).map((def) => {
      const data = [this.times, ...def.series.map((s) => this.samples.map((x) => {
        const v = s.get(x);
        return v == null || !Number.isFinite(v) ? null : v;
      }))];
      const present = data.slice(1).some((col) => col.some((v) => v != null));
      if (!present) return null;
      const box = el("div", { class: "plot", "data-testid": `player-plot-${def.id}` }, el("h3", { text: def.title }));
      this.plotBox.append(box);
      const hasRate = def.series.some((s) => s.scale === "rate");
      const range = (scale) => (u, min, max) => yRange(min, max, scale === "rate" ? 0.2 : def.minSpan ?? 1);
      const u = new uPlot({
        width,
        height: 130,
        scales: { x: { time: false }, y: { range: range("y") }, ...(hasRate ? { rate: { range: range("rate") } } : {}) },
        axes: [
          { stroke: "#000", grid: { stroke: "#ccc" }, values: tickValues, size: 30 },
          { stroke: "#000", grid: { stroke: "#ccc" }, size: AXIS_SIZE, values: tickValues, space: 18 },
          ...(hasRate ? [{ scale: "rate", side: 1, stroke: COLOURS[1], grid: { show: false }, size: AXIS_SIZE, values: tickValues, space: 18 }] : []),
        ],
        series: [
          { label: "t [s]" },
          ...def.series.map((s, i) => ({
            label: s.label,
            stroke: s.faint ? "rgba(0,0,0,0.4)" : COLOURS[i % COLOURS.length],
            width: s.faint ? 1.5 : 2,
            dash: s.dash,
            scale: s.scale ?? "y",
            spanGaps: true,
            points: { show: false },
          })),
        ],
        legend: { live: false },
        // Drag to zoom in time, double-click to zoom out; a click moves the timeline there.
        cursor: { drag: { x: true, y: false, setScale: true }, points: { show: false } },
        hooks: { draw: [(plot) => this.drawMarker(plot)] },
      }, data, box);
      let downX = null;
      u.over.addEventListener("mousedown", (e) => { downX = e.clientX; });
      u.over.addEventListener("click", (e) => {
        if (downX != null && Math.abs(e.clientX - downX) > 3) return; // that was a zoom drag
        const t = u.posToVal(e.offsetX, "x");
        if (Number.isFinite(t)) { this.pause(); this.seek(t); }
      });
      return { def, u, box };
    }).filter(Boolean);
  }

  /** The scrub position: a vertical line across the plot. */
  drawMarker(u) {
    const x = u.valToPos(this.t, "x", true);
    if (!Number.isFinite(x)) return;
    const { top, height } = u.bbox;
    const ctx = u.ctx;
    ctx.save();
    ctx.setLineDash([]);
    ctx.strokeStyle = "#c00000";
    ctx.lineWidth = 2 * (window.devicePixelRatio || 1);
    ctx.beginPath();
    ctx.moveTo(x, top);
    ctx.lineTo(x, top + height);
    ctx.stroke();
    ctx.restore();
  }

  buildMap(track) {
    if (!this.map) this.map = new PathMap(this.mapBox);
    const xs = track?.x_m ?? [];
    const ys = track?.y_m ?? [];
    this.map.reference = [[], []];
    this.map.truth = [[], []];
    this.map.path = [xs.slice(), ys.slice()];
    this.map.vehicle = [[], []];
    this.map.rebound();
    this.map.fixLabel.textContent = track?.gnss?.length ? `GNSS: ${track.gnss.length} fixes in the run` : "GNSS: none recorded";
    requestAnimationFrame(() => { this.map.resize(); this.map.draw(); });
  }

  /** Move everything to `t` seconds into the run. */
  seek(t) {
    if (!this.index) return;
    this.t = Math.max(0, Math.min(this.duration, Number(t) || 0));
    this.seeks += 1;
    this.slider.value = String(this.t);
    this.clock.textContent = `${fmt(this.t, 1)} / ${fmt(this.duration, 1)} s`;
    this.root.dataset.t = String(this.t);
    for (const p of this.plots) p.u.redraw(false, false);
    const i = indexAt(this.times, this.t);
    const s = this.samples[i] ?? {};
    const est = s.estimate ?? {};
    if (this.map) {
      const tr = this.track;
      const trackT = (tr?.t_s ?? []).map((x) => x - this.index.t_start_s);
      const k = indexAt(trackT, this.t);
      const x = Number.isFinite(est.x_m) ? est.x_m : tr?.x_m?.[k];
      const y = Number.isFinite(est.y_m) ? est.y_m : tr?.y_m?.[k];
      this.map.vehicle = Number.isFinite(x) && Number.isFinite(y) ? [[x], [y]] : [[], []];
      this.map.draw();
      this.mapBox.dataset.vx = String(x);
      this.mapBox.dataset.vy = String(y);
    }
    const v = (x, d) => (x == null || !Number.isFinite(x) ? "–" : fmt(x, d));
    const where = `x ${v(est.x_m, 1)} m, y ${v(est.y_m, 1)} m`;
    this.readout.textContent = this.isSegway
      ? `pitch ${v(deg(est.pitch_rad), 1)}° · speed ${v(est.speed_m_s, 2)} m/s · ${where}`
      : `roll ${v(deg(est.roll_rad), 1)}° · steer ${v(deg(est.steer_rad), 1)}° · speed ${v(est.speed_m_s, 2)} m/s · ${where}`;
    this.scheduleFrame();
    if (this.show3d.checked) this.send3d(est);
  }

  /** The supervisor's state at the scrub time, from the server's frame (throttled). */
  scheduleFrame() {
    if (this.frameTimer) return;
    this.frameTimer = setTimeout(async () => {
      this.frameTimer = null;
      const name = this.name;
      const t = this.t;
      const ask = (this.frameAsked = (this.frameAsked ?? 0) + 1);
      try {
        const f = await filesApi.frame(name, this.index.t_start_s + t, ["/supervisor/state", "/supervisor/events", "/log"]);
        if (name !== this.name || ask !== this.frameAsked) return; // a newer scrub asked since
        const st = f.messages?.["/supervisor/state"] ?? f.messages?.["/supervisor/events"];
        const log = f.messages?.["/log"];
        this.stateLine.textContent = st
          ? `at ${fmt(t, 1)} s: ${st.state}${st.reason ? ` · ${st.reason}` : ""}`
          : log ? `at ${fmt(t, 1)} s: log “${log.message}”` : `at ${fmt(t, 1)} s: no supervisor state recorded`;
        if (t !== this.t) this.scheduleFrame(); // the timeline moved while this was asked
      } catch (err) {
        this.stateLine.textContent = `state unavailable: ${detailText(err.detail ?? err.message)}`;
      }
    }, FRAME_PERIOD_MS);
  }

  // -- the 3D view ------------------------------------------------------------------
  async on3dToggle() {
    if (!this.show3d.checked) { await this.hide3d(); return; }
    if (!this.canShow3d()) {
      this.show3d.checked = false;
      this.say("A run is in progress: the 3D view shows the live vehicle.");
      return;
    }
    this.pathSent = false;
    const s = this.samples[indexAt(this.times, this.t)] ?? {};
    this.send3d(s.estimate ?? {}, true);
  }

  send3d(est, now = false) {
    if (!Number.isFinite(est.x_m) || !Number.isFinite(est.y_m)) return;
    const pose = {
      run: this.name, t_s: this.t, x_m: est.x_m, y_m: est.y_m, yaw_rad: Number.isFinite(est.yaw_rad) ? est.yaw_rad : 0,
      roll_rad: Number.isFinite(est.roll_rad) ? est.roll_rad : 0,
      pitch_rad: Number.isFinite(est.pitch_rad) ? est.pitch_rad : 0,
      steer_rad: Number.isFinite(est.steer_rad) ? est.steer_rad : 0,
    };
    this.scenePending = pose;
    const wait = now ? 0 : Math.max(0, this.sceneAt + SCENE_PERIOD_MS - performance.now());
    if (this.sceneTimer) return;
    this.sceneTimer = setTimeout(async () => {
      this.sceneTimer = null;
      const p = this.scenePending;
      this.scenePending = null;
      if (!p || !this.show3d.checked) return;
      this.sceneAt = performance.now();
      const path = this.pathSent ? null : (this.track?.x_m ?? []).map((x, i) => [x, this.track.y_m[i]])
        .filter(([x, y]) => Number.isFinite(x) && Number.isFinite(y));
      try {
        await filesApi.showPlayback(p, path);
        this.pathSent = true;
        this.root.dataset.scene = String(p.t_s);
      } catch (err) {
        this.show3d.checked = false;
        this.say(`3D view: ${detailText(err.detail ?? err.message)}`);
      }
    }, wait);
  }

  async hide3d() {
    if (!this.pathSent && !this.show3d.checked) return;
    this.show3d.checked = false;
    this.pathSent = false;
    try { await filesApi.hidePlayback(); } catch { /* the scene may be gone */ }
  }

  // -- playing ----------------------------------------------------------------------
  play() {
    if (!this.index || this.playing) return;
    if (this.t >= this.duration) this.seek(0);
    this.playing = true;
    this.playBtn.textContent = "❚❚ Pause";
    let last = performance.now();
    const step = (now) => {
      if (!this.playing) return;
      const dt = (now - last) / 1000;
      last = now;
      this.seek(this.t + dt * this.speed);
      if (this.t >= this.duration) { this.pause(); return; }
      requestAnimationFrame(step);
    };
    requestAnimationFrame(step);
  }

  pause() {
    this.playing = false;
    if (this.playBtn) this.playBtn.textContent = "▶ Play";
  }

  resize() {
    const width = Math.max(280, (this.plotBox.clientWidth || 560) - 8);
    for (const p of this.plots) p.u.setSize({ width, height: 130 });
    this.map?.resize();
    this.map?.draw();
  }

  async close() {
    this.pause();
    await this.hide3d();
    this.name = null;
    this.index = null;
    this.root.hidden = true;
    this.root.dataset.state = "closed";
  }
}
