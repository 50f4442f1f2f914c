// scooterdeck panel: wires the views to the server (REST for actions, websockets for
// telemetry and control). The e-stop does not live here: index.html wires it inline so it
// works when this module fails to load.

import { api, ApiError, detailText, Socket, storedToken, takeTokenFromUrl, wsUrl } from "./lib/api.js";
import { ConfigEditor, diffTable, el, livePaths } from "./lib/config_editor.js";
import { SUPERVISOR_STATES, TOPIC_OF_MODEL, TOPICS } from "./lib/generated/messages.js";
import { Alarms } from "./lib/alarms.js";
import { setData, setFlag, setProp, setText } from "./lib/dom.js";
import { stopCause, stripFigures } from "./lib/status.js";

const $ = (id) => document.getElementById(id);

// One render tick every TICK_MS checks the link warning; the plots, the strip and the link
// line repaint every PAINT_EVERY-th tick (5 Hz), the map every MAP_EVERY-th (2.5 Hz). Each
// repaint is a frame, and on this machine a frame costs about 1 % of a core per Hz in all
// (README, "The panel's cost"): at 5 Hz the panel measured 12-15 %, at 10 Hz 17-19 %.
const TICK_MS = 100;
const PAINT_EVERY = 2;
const MAP_EVERY = 4;
const CHECKS_PERIOD_MS = 500;
const TELEMETRY_RATE_HZ = 20;
/** Messages that clear themselves (a refusal, "E-stop sent") once this old. */
const TRANSIENT_MS = 8000;
const DRIVE_PERIOD_MS = 50;
/** The drive tick tells the link worker the page is alive every this many ticks (250 ms). */
const ALIVE_EVERY = 5;
const HEARTBEAT_PERIOD_MS = 100;

const S = {
  status: null,
  state: "UNKNOWN",
  lastStop: null,
  role: null,
  haveControl: false,
  lease: null,
  heartbeatIntervalMs: HEARTBEAT_PERIOD_MS,
  controlAttached: false,
  config: null,
  schema: null,
  isSegway: false,
  samples: { estimate: null, internals: null, loop: null, truth: null, drive: null, health: null, gnss: null, supervisor: null },
  checks: null,
  runT0: null,
  reference: null,
  alarms: null,
  awaitingCatch: false,
  dirty: false,
  telemetryAt: null,
  telemetryFrames: 0,
  ackAt: null,
  rtt: null,
  held: { left: false, right: false, forward: false, backward: false },
  gamepad: null,
  events: [],
  eventKeys: new Set(),
  plots: null,
  map: null,
  telemetry: null,
  worker: null,
  sceneLoaded: false,
};

// Exposed for end-to-end tests and for a person at the console.
window.__scooterdeck = S;

// ------------------------------------------------------------------ helpers

function showError(text) {
  const box = $("load-error");
  setText(box, text);
  setFlag(box, "hidden", !text);
}

const sayTimers = new Map();

/** Show a message; refusals and notes expire after TRANSIENT_MS (they stop being true). */
function say(id, text, ok = false, sticky = false) {
  const e = $(id);
  e.textContent = text ?? "";
  e.classList.toggle("ok", !!ok && !!text);
  e.classList.toggle("bad", !ok && !!text);
  clearTimeout(sayTimers.get(id));
  if (text && !sticky) sayTimers.set(id, setTimeout(() => { if (e.textContent === text) say(id, ""); }, TRANSIENT_MS));
}

function errText(err) {
  if (err instanceof ApiError) {
    const d = detailText(err.detail);
    if (err.status === 401) return `not logged in (HTTP 401): open the start-up URL with ?token=…${d ? ` — ${d}` : ""}`;
    if (err.status === 403) return `not allowed for your role (HTTP 403)${d ? `: ${d}` : ""}`;
    return d || `HTTP ${err.status}`;
  }
  return String(err?.message ?? err);
}

async function act(button, fn, messageId = "refusal") {
  say(messageId, "");
  if (button) button.disabled = true;
  try {
    const out = await fn();
    return out;
  } catch (err) {
    say(messageId, errText(err));
    return undefined;
  } finally {
    if (button) button.disabled = false;
  }
}

// ------------------------------------------------------------------ views

function showView(name) {
  const views = [...document.querySelectorAll("section.view")];
  const known = views.some((v) => v.dataset.view === name);
  const view = known ? name : "drive";
  for (const v of views) v.hidden = v.dataset.view !== view;
  for (const a of document.querySelectorAll("#tabs a")) {
    if (a.dataset.view === view) a.setAttribute("aria-current", "page");
    else a.removeAttribute("aria-current");
  }
  if (view === "scene") loadScene();
  if (view === "logs") { refreshLogs(); requestAnimationFrame(() => S.player?.resize()); }
  if (view === "trajectory") S.trajectoryFiles?.refresh();
  if (view === "config") refreshVersions();
  // uPlot sizes itself from its container, which has no size while its view is hidden.
  if (view === "drive") requestAnimationFrame(() => { S.plots?.plots.forEach((p) => p.resize()); S.map?.resize(); });
}

window.addEventListener("hashchange", () => showView(location.hash.slice(1)));

// ------------------------------------------------------------------ status banner

function setState(state, reason, source) {
  if (!state) return;
  const name = String(state).toUpperCase();
  const previous = S.state;
  S.state = name;
  setData($("banner"), "state", SUPERVISOR_STATES.includes(name) ? name : "UNKNOWN");
  setText($("vehicle-state"), name);
  if (previous !== name) onStateChange(previous, name, reason ?? "");
  if (!S.events.length && reason && ["ESTOP", "FAULT", "STOPPING"].includes(name)) S.lastStop = reason;
  showCause();
  updateButtons();
}

/** The banner's first cause of the stop and the chain after it (seam: supervisor first_cause). */
function showCause() {
  const c = stopCause(S.samples.supervisor, S.events);
  if (c) S.lastStop = c.cause;
  setText($("stop-reason"), S.lastStop ?? "–");
  const chain = $("stop-chain");
  const steps = c?.chain ?? [];
  setFlag(chain, "hidden", !steps.length);
  setText(chain, steps.length ? `then: ${steps.slice(0, 4).join(" → ")}${steps.length > 4 ? " …" : ""}` : "");
}

/** Sounds and the run clock on every supervisor transition. */
function onStateChange(previous, name, reason) {
  if (name === "RUNNING" && previous !== "UNKNOWN") {
    // The estimator's origin moves to the first fix of the run: the path and truth follow.
    S.map?.clearPath();
    loadReference();
    setTimeout(loadReference, 1000);
  }
  if (previous === "UNKNOWN") return; // the page just opened: no news
  if (name === "ESTOP") S.alarms?.play(/link|heartbeat/i.test(reason) ? "link" : "estop");
  else if (name === "FAULT") S.alarms?.play("fault");
}

function applyStatus(st) {
  S.status = st;
  // "Stand up" exists only for a simulated vehicle (the server refuses it on hardware).
  const drivers = Object.values(st.drivers ?? {});
  setFlag($("stand-up"), "hidden", !(drivers.length && drivers.every((d) => String(d).startsWith("sim"))));
  const reason = st.reason ?? "";
  setState(st.state, reason, "status");
  setText($("vehicle-name"), st.vehicle ?? "–");
  // (The holder line, with its heartbeat age, is written by the render tick.)
  // The server is the judge of who holds control: a lease it no longer shows is gone.
  if (S.haveControl && st.control && st.control.holder !== clientName()) {
    dropControl(st.control.holder ? `control was taken by ${st.control.holder}` : "control was released");
  }
}

function controlHolder(st) {
  const c = st.control;
  if (!c || !c.holder) return null;
  const mine = S.haveControl && c.holder === clientName();
  const age = c.heartbeat_age_s == null ? "" : `, heartbeat ${Math.round(c.heartbeat_age_s * 1000)} ms`;
  return `${c.holder}${mine ? " (you)" : ""}${c.link ? ` via ${c.link}` : ""}${age}`;
}

/** This browser's name for control ownership, kept across reloads. */
function clientName() {
  let name = null;
  try { name = localStorage.getItem("scooterdeck.client"); } catch { /* storage disabled */ }
  if (!name) {
    name = `browser-${Math.random().toString(36).slice(2, 7)}`;
    try { localStorage.setItem("scooterdeck.client", name); } catch { /* storage disabled */ }
  }
  return name;
}

function setRole(role) {
  S.role = role;
  $("role-badge").textContent = role ? `role: ${role}` : "not logged in";
  updateButtons();
}

function updateButtons() {
  // Start, stop and reset stay pressable for every role: the server decides and its
  // refusal is shown, so a viewer sees why instead of a dead button.
  setFlag($("take-control"), "disabled", S.haveControl);
  setFlag($("release-control"), "disabled", !S.haveControl);
  // Start only when every start check passes (the supervisor still decides on the press).
  const ready = !!S.checks?.ready && S.state === "READY";
  setFlag($("start-run"), "disabled", !ready);
  setFlag($("seg-stand"), "disabled", !ready);
  setProp($("start-run"), "title", ready ? "Start the run" : `Blocked: ${(S.checks?.problems ?? ["start checks not known yet"]).join("; ")}`);
}

/**
 * The link line and the warning. The warning (heartbeat older than half its timeout) is
 * checked on every render tick; the line's changing figures (ages in ms) only when
 * `withText`, on the strip's ticks: text that changes costs a layout.
 */
function updateLink(withText) {
  const now = performance.now();
  const node = $("link-quality");
  let text;
  let quality;
  if (S.haveControl) {
    const age = S.ackAt == null ? Infinity : now - S.ackAt;
    const limitMs = heartbeatTimeoutMs();
    quality = age < limitMs / 3 ? "good" : age < limitMs ? "poor" : "lost";
    text = Number.isFinite(age) ? `heartbeat ${Math.round(age)} ms ago${S.rtt != null ? `, rtt ${S.rtt.toFixed(0)} ms` : ""}` : "heartbeat: no answer";
  } else {
    const age = S.telemetryAt == null ? Infinity : now - S.telemetryAt;
    quality = age < 500 ? "good" : age < 2000 ? "poor" : "lost";
    text = Number.isFinite(age) ? `telemetry ${Math.round(age)} ms ago` : "no telemetry";
  }
  if (withText || node.dataset.quality !== quality) {
    setText(node, text);
    if (S.status) setText($("control-holder"), controlHolder(S.status) ?? "nobody");
  }
  setData(node, "quality", quality);
  $("banner").classList.toggle("stale", quality === "lost"); // (a no-op when it agrees)
  // Before the watchdog trips: a warning once the heartbeat is older than half its timeout.
  const warn = $("link-warning");
  if (S.haveControl) {
    const age = S.ackAt == null ? Infinity : now - S.ackAt;
    const limitMs = heartbeatTimeoutMs();
    const late = age > limitMs / 2;
    if (late && warn.hidden) S.linkWarnedAt = now;
    setFlag(warn, "hidden", !late);
    if (withText || late !== !!warn.textContent) {
      setText(warn, late ? `LINK WEAK: heartbeat ${Number.isFinite(age) ? Math.round(age) : "–"} ms old, the vehicle stops at ${Math.round(limitMs)} ms` : "");
    }
  } else {
    setFlag(warn, "hidden", true);
  }
}

function heartbeatTimeoutMs() {
  return (S.status?.control?.heartbeat_timeout_s ?? S.config?.safety?.heartbeat_timeout_s ?? 0.5) * 1000;
}

async function pollStatus() {
  try {
    applyStatus(await api.status());
    showError("");
  } catch (err) {
    if (err instanceof ApiError && err.status === 401) {
      setRole(null);
      showError("Not logged in: open the URL printed by `scooterdeck serve` (with ?token=…). The e-stop still works.");
    } else {
      showError(`Status unavailable: ${errText(err)}. The e-stop still works.`);
    }
  }
}

// ------------------------------------------------------------------ events

/** One supervisor transition (from /supervisor/events or GET /api/events), once. */
function addEvent(ev) {
  const key = `${ev.t_s}|${ev.previous}|${ev.state}|${ev.reason}`;
  if (S.eventKeys.has(key)) return;
  S.eventKeys.add(key);
  S.events.push(ev);
  S.events.sort((x, y) => (x.t_s ?? 0) - (y.t_s ?? 0));
  while (S.events.length > 500) S.events.shift();
  if (ev.state === "RUNNING" && ev.previous !== "RUNNING" && ev === S.events[S.events.length - 1]) {
    S.runT0 = ev.t_s;
    S.plots?.startRun(ev.t_s);
  }
  showCause();
  // Newest first.
  $("events-table").tBodies[0].replaceChildren(...[...S.events].reverse().map((e) => el("tr", { class: `event-${e.state}` },
    el("td", { class: "num", text: e.t_s == null ? "–" : Number(e.t_s).toFixed(2) }),
    el("td", { text: e.previous ?? "" }),
    el("td", { text: e.state ?? "" }),
    el("td", { text: e.reason ?? "" }),
    el("td", { text: e.source ?? "" }))));
}

async function loadEvents() {
  try {
    const evs = await api.events(200);
    (evs?.events ?? []).forEach((e) => addEvent(e));
  } catch { /* the event stream fills the log */ }
}

// ------------------------------------------------------------------ telemetry

/** What the panel shows, by the message model (topic names from the generated registry). */
const KIND_OF_MODEL = {
  LeanSteerEstimate: "estimate", SegwayEstimate: "estimate", ControllerInternals: "internals",
  LoopStats: "loop", SimTruth: "truth", SupervisorEvent: "event", SupervisorStatus: "status",
  DriveReading: "drive", DriveHealth: "health", GnssFix: "gnss",
};
const TOPIC_KINDS = Object.fromEntries(Object.entries(KIND_OF_MODEL)
  .filter(([model]) => TOPIC_OF_MODEL[model] && TOPICS[TOPIC_OF_MODEL[model]])
  .map(([model, kind]) => [TOPIC_OF_MODEL[model], kind]));

function classify(topic) {
  return TOPIC_KINDS[topic] ?? null;
}

function onTelemetry(frame) {
  if (Array.isArray(frame)) { frame.forEach(onTelemetry); return; }
  if (!frame || typeof frame !== "object") return;
  if (Array.isArray(frame.frames)) { frame.frames.forEach(onTelemetry); return; }
  if (Array.isArray(frame.messages)) { frame.messages.forEach(onTelemetry); return; }
  const topic = frame.topic ?? frame.channel ?? "";
  const msg = frame.data ?? frame.msg ?? frame.message ?? frame.payload ?? frame;
  const kind = classify(topic);
  if (!kind || !msg || typeof msg !== "object") return;
  S.telemetryAt = performance.now();
  S.telemetryFrames += 1;
  switch (kind) {
    case "estimate":
      S.samples.estimate = msg;
      S.plots?.push(msg.t_s, S.samples);
      S.map?.push(msg.x_m, msg.y_m, S.samples.truth);
      S.dirty = true;
      break;
    case "internals": S.samples.internals = msg; break;
    case "loop": S.samples.loop = msg; break;
    case "truth": S.samples.truth = msg; break;
    case "drive": S.samples.drive = msg; break;
    case "health": S.samples.health = msg; break;
    case "gnss": S.samples.gnss = msg; S.map?.setFix(msg); break;
    case "event":
      addEvent(msg);
      setState(msg.state, msg.reason, msg.source);
      break;
    case "status":
      S.samples.supervisor = msg;
      setCatch(!!msg.awaiting_catch);
      setState(msg.state, msg.reason, "telemetry");
      break;
    default: break;
  }
}

function openTelemetry() {
  // Only the topics the panel draws: every topic at full thinning cost the laptop a core.
  const topics = Object.keys(TOPIC_KINDS).join(",");
  S.telemetry = new Socket(`/ws/telemetry?topics=${encodeURIComponent(topics)}&rate_hz=${TELEMETRY_RATE_HZ}`, {
    name: "telemetry",
    onMessage: onTelemetry,
    onOpen: loadEvents, // transitions missed while the socket was down
  });
}

/**
 * The one render loop. Everything the panel repaints periodically is written here, in the
 * same tick, so that it all goes into one frame: plots (when new data came and the drive
 * view is shown), map (when it changed), strip and link line, at 5 Hz. A
 * requestAnimationFrame loop would run the browser's frame pipeline at 60 Hz for nothing,
 * and writes spread over separate timers each cost a frame. The link warning is checked
 * on every 100 ms tick (it must show between half the heartbeat timeout and the trip) and
 * written only when it changes. Event-driven writes elsewhere (a state change, a refusal)
 * change the DOM only when the shown value changes (lib/dom.js).
 */
function renderLoop() {
  let tick = 0;
  setInterval(() => {
    if (document.hidden) return; // nothing is seen; the heartbeat lives in its worker
    tick += 1;
    const paint = tick % PAINT_EVERY === 0;
    const driveShown = !$("view-drive").hidden;
    if (paint && S.dirty && driveShown) {
      S.dirty = false;
      S.plots?.draw();
      if (S.plots?.firstDrawAt != null && S.firstPlotAt == null) S.firstPlotAt = S.plots.firstDrawAt;
    }
    // The map moves slowly on its scale (a metre is a few pixels) and is the largest canvas.
    if (driveShown && tick % MAP_EVERY === 0) S.map?.drawChanged();
    updateLink(paint);
    if (paint) renderStrip();
  }, TICK_MS);
}

// ------------------------------------------------------------------ status strip

function renderStrip() {
  const now = performance.now();
  const stats = S.linkStats ?? {};
  const figures = stripFigures({
    ...S.samples,
    status: S.samples.supervisor ?? S.status,
    setpoint: S.state === "RUNNING" ? Number($("speed-setpoint").value) : null,
    link: {
      holding: S.haveControl,
      ageMs: S.ackAt == null ? Infinity : now - S.ackAt,
      rttMs: S.rtt,
      dropped: S.status?.control?.dropped_drive_commands ?? stats.dropped ?? 0,
      timeoutMs: heartbeatTimeoutMs(),
      telemetryAgeMs: S.telemetryAt == null ? null : now - S.telemetryAt,
    },
  }, S.config, S.isSegway);
  const strip = $("strip");
  if (strip.children.length !== figures.length || strip.querySelector(".strip-empty")) {
    strip.replaceChildren(...figures.map((f) => el("div", { class: "fig", "data-fig": f.id },
      el("span", { class: "fig-label" }), el("span", { class: "fig-value" }), el("span", { class: "fig-word" }))));
  }
  figures.forEach((f, i) => {
    const cell = strip.children[i];
    setData(cell, "fig", f.id);
    setData(cell, "level", f.level);
    setProp(cell, "title", f.title);
    const [label, value, word] = cell.children;
    setText(label, f.label);
    setText(value, f.value);
    setText(word, f.word);
  });
}

// ------------------------------------------------------------------ start checks

async function pollChecks() {
  try {
    S.checks = await api.checks();
  } catch (err) {
    S.checks = { ready: false, checks: [], problems: [`start checks unavailable: ${errText(err)}`] };
  }
  const key = JSON.stringify(S.checks);
  if (key === S.checksKey) { updateButtons(); return; } // unchanged: no DOM work
  S.checksKey = key;
  const list = $("checklist");
  const items = S.checks.checks ?? [];
  list.replaceChildren(...items.map((c) => el("li", { class: `check-${c.state}`, "data-check": c.id, "data-state": c.state },
    el("span", { class: "check-word", text: c.state === "pass" ? "PASS" : c.state === "fail" ? "FAIL" : "NOT CHECKED" }),
    el("span", { class: "check-label", text: c.label }),
    c.state === "pass" ? null : el("span", { class: "check-why", text: c.why }))));
  if (!items.length) list.replaceChildren(el("li", { class: "check-fail", text: S.checks.problems.join("; ") }));
  const failed = items.filter((c) => c.state === "fail").length;
  $("checks-summary").textContent = S.checks.ready ? "all checks pass: ready to start" : `${failed || "?"} blocking`;
  $("checks-summary").dataset.ready = String(!!S.checks.ready);
  updateButtons();
}

function checksLoop() {
  const tick = async () => {
    // While running there is nothing to start: poll slowly.
    await pollChecks();
    setTimeout(tick, S.state === "RUNNING" ? 2000 : CHECKS_PERIOD_MS);
  };
  tick();
}

// ------------------------------------------------------------------ catch the scooter

let catchTimer = null;

function setCatch(on) {
  if (on === S.awaitingCatch) return;
  S.awaitingCatch = on;
  $("catch-prompt").hidden = !on;
  clearInterval(catchTimer);
  if (on) {
    S.alarms?.play("catch");
    catchTimer = setInterval(() => S.alarms?.play("catch"), 2500);
  }
}

// ------------------------------------------------------------------ reference path

async function loadReference() {
  try {
    S.reference = await api.reference();
    S.map?.setReference(S.reference);
  } catch { /* the map keeps the previous path */ }
}

// ------------------------------------------------------------------ control ownership
// The lease comes from REST; the link itself (control websocket, heartbeats, drive
// commands) runs in lib/control_worker.js so that a busy main thread cannot starve it.

function onWorker(m) {
  switch (m.kind) {
    case "ping": // the control worker asks whether this page still runs (timers may be throttled)
      S.worker?.postMessage({ cmd: "alive" });
      break;
    case "link":
      S.controlAttached = !!m.attached;
      break;
    case "heartbeat":
      if (!m.ok) break;
      S.ackAt = performance.now();
      S.rtt = m.rttMs;
      S.linkStats = m.stats;
      if (m.state) setState(m.state, m.reason, "heartbeat");
      break;
    case "lost":
      S.linkStats = m.stats;
      dropControl(m.reason);
      break;
    case "refused":
      // A drive command in flight when the run ended is refused: that is no news.
      if (m.of !== "drive" || S.state === "RUNNING") say("refusal", `${m.of} refused: ${detailText(m.detail)}`);
      break;
    case "message":
      if (m.msg?.type === "error") say("refusal", `Control channel: ${detailText(m.msg.detail)}`);
      break;
    default:
      break;
  }
}

function startLink() {
  if (!S.worker) {
    S.worker = new Worker("/lib/control_worker.js");
    S.worker.onmessage = (e) => onWorker(e.data);
  }
  S.worker.postMessage({
    cmd: "start", lease: S.lease, intervalMs: S.heartbeatIntervalMs, wsUrl: wsUrl("/ws/control"), token: storedToken(),
  });
}

function stopLink() {
  S.worker?.postMessage({ cmd: "stop" });
  S.controlAttached = false;
}

function dropControl(reason) {
  if (!S.haveControl) return;
  neutral();
  S.haveControl = false;
  S.lease = null;
  stopLink();
  say("refusal", `Control lost: ${detailText(reason)}`);
  updateButtons();
}

async function takeControl() {
  const takeOver = $("take-over").checked;
  const out = await act($("take-control"), () =>
    api.acquire(clientName(), takeOver).catch((err) => {
      // held by someone else: the server's words are for REST scripts ("send take_over");
      // here the way to take it is the checkbox beside the button
      if (err instanceof ApiError && err.status === 409 && !takeOver) {
        const held = detailText(err.detail).split(";")[0];
        throw new Error(`${held}. Tick “take over from another operator” and press Take control to take it.`);
      }
      throw err;
    }),
  );
  if (out === undefined) return;
  S.lease = out.lease;
  S.heartbeatIntervalMs = Math.max(50, Math.min(200, (out.heartbeat_interval_s ?? 0.125) * 1000 * 0.8));
  S.haveControl = true;
  S.ackAt = performance.now();
  startLink();
  updateButtons();
  pollStatus();
}

async function releaseControl() {
  neutral();
  const lease = S.lease;
  S.haveControl = false;
  S.lease = null;
  stopLink();
  updateButtons();
  if (lease) await act($("release-control"), () => api.release(lease));
  pollStatus();
}

// ------------------------------------------------------------------ driving

function neutral() {
  for (const k of Object.keys(S.held)) S.held[k] = false;
  document.querySelectorAll("button.hold.held").forEach((b) => b.classList.remove("held"));
}

function readGamepad() {
  const pads = navigator.getGamepads ? [...navigator.getGamepads()].filter(Boolean) : [];
  const pad = pads[0];
  if (!pad) { S.gamepad = null; return null; }
  const dz = (v) => (Math.abs(v) < 0.15 ? 0 : v);
  const g = { turn: dz(pad.axes[0] ?? 0), forward: -dz(pad.axes[1] ?? 0), estop: !!pad.buttons[1]?.pressed };
  if (g.estop && !S.gamepad?.estop) window.__pressEstop?.("gamepad");
  S.gamepad = g;
  return g;
}

function driveCommand() {
  const setpoint = Number($("speed-setpoint").value) || 0;
  const pad = readGamepad();
  const keyTurn = (S.held.right ? 1 : 0) - (S.held.left ? 1 : 0);
  const keyFwd = (S.held.forward ? 1 : 0) - (S.held.backward ? 1 : 0);
  const turn = keyTurn !== 0 ? keyTurn : pad?.turn ?? 0;
  let speed;
  if (S.isSegway) {
    const fwd = keyFwd !== 0 ? keyFwd : pad?.forward ?? 0;
    speed = Math.abs(setpoint) * fwd;
  } else {
    speed = setpoint;
  }
  setText($("input-source"), pad ? "gamepad + keyboard" : "keyboard (arrows / WASD)");
  return { speed_m_s: speed, turn: Math.max(-1, Math.min(1, turn)), follow_trajectory: $("run-follow").checked };
}

let driveTicks = 0;

function driveTick() {
  const cmd = driveCommand();
  setText($("cmd-speed"), cmd.speed_m_s.toFixed(1));
  setText($("cmd-turn"), cmd.turn.toFixed(2));
  // The page is alive: the worker keeps the heartbeat going only while it hears this (or
  // the page's answers to its pings). Every ALIVE_EVERY-th tick is plenty against its
  // 1.5 s stall limit; each message costs both threads a wake-up.
  driveTicks += 1;
  if (driveTicks % ALIVE_EVERY === 0) S.worker?.postMessage({ cmd: "alive" });
  if (!S.haveControl || !S.lease || S.state !== "RUNNING") return;
  S.worker?.postMessage({ cmd: "drive", ...cmd });
}

const KEYS = {
  ArrowLeft: "left", KeyA: "left", ArrowRight: "right", KeyD: "right",
  ArrowUp: "forward", KeyW: "forward", ArrowDown: "backward", KeyS: "backward",
};

function typing(target) {
  const t = target?.tagName;
  return t === "INPUT" || t === "TEXTAREA" || t === "SELECT" || target?.isContentEditable;
}

function stepSetpoint(delta) {
  const input = $("speed-setpoint");
  const max = S.config?.safety?.max_speed_m_s ?? 15;
  const v = Math.max(S.isSegway ? 0 : 0, Math.min(max, (Number(input.value) || 0) + delta));
  input.value = v.toFixed(1);
}

function bindDriving() {
  window.addEventListener("keydown", (e) => {
    const k = KEYS[e.code];
    if (!k || typing(e.target)) return;
    e.preventDefault();
    if (!S.isSegway && (k === "forward" || k === "backward")) {
      if (!e.repeat) stepSetpoint(k === "forward" ? 0.5 : -0.5);
      return;
    }
    S.held[k] = true;
  });
  window.addEventListener("keyup", (e) => {
    const k = KEYS[e.code];
    if (k) S.held[k] = false;
  });
  // A key released while the window was not focused never sends keyup: stop instead.
  window.addEventListener("blur", neutral);
  document.addEventListener("visibilitychange", () => { if (document.hidden) neutral(); });

  for (const b of document.querySelectorAll("button.hold")) {
    const k = b.dataset.hold;
    const down = (e) => { e.preventDefault(); S.held[k] = true; b.classList.add("held"); b.setPointerCapture?.(e.pointerId); };
    const up = () => { S.held[k] = false; b.classList.remove("held"); };
    b.addEventListener("pointerdown", down);
    b.addEventListener("pointerup", up);
    b.addEventListener("pointercancel", up);
    b.addEventListener("lostpointercapture", up);
  }
  for (const b of document.querySelectorAll("button[data-step]")) {
    b.addEventListener("click", () => stepSetpoint(Number(b.dataset.step)));
  }
  $("seg-stand").addEventListener("click", () => startRun());
  // Balance: stand still on the spot (nothing held means zero speed and zero turn).
  $("seg-balance").addEventListener("click", () => neutral());
}

// ------------------------------------------------------------------ run

async function startRun() {
  const raw = $("run-speed").value.trim();
  const speed = raw === "" ? null : Number(raw);
  if (speed != null && !Number.isFinite(speed)) { say("refusal", "speed: not a number"); return; }
  // The segway's set-point is the speed of Forward/Backward: a run at standstill keeps it.
  if (speed != null && !S.isSegway) $("speed-setpoint").value = String(speed);
  S.map?.clearPath();
  await act($("start-run"), () => {
    if (!S.lease) throw new ApiError(409, "take control first: only the control holder may start");
    return api.start(S.lease, speed);
  });
  pollStatus();
}

function bindRun() {
  $("take-control").addEventListener("click", takeControl);
  $("release-control").addEventListener("click", releaseControl);
  $("start-run").addEventListener("click", startRun);
  $("stop-run").addEventListener("click", async () => { neutral(); await act($("stop-run"), () => api.stop()); pollStatus(); });
  $("reset-estop").addEventListener("click", async () => {
    const out = await act($("reset-estop"), () => api.reset());
    if (out !== undefined) say("refusal", "");
    pollStatus();
  });
  $("catch-confirm").addEventListener("click", async () => {
    await act($("catch-confirm"), () => api.confirmCatch());
    pollStatus();
  });
  $("mute").addEventListener("click", () => {
    S.alarms.setMuted(!S.alarms.muted);
    showMute();
  });
  $("stand-up").addEventListener("click", async () => {
    const out = await act($("stand-up"), () => api.standUp());
    if (out !== undefined) say("refusal", "");
    pollStatus();
  });
  // The e-stop's inline script posts to /api/estop; this adds the control channel and a
  // fresh status, and drops every held drive input.
  document.addEventListener("scooterdeck:estop", (e) => {
    neutral();
    S.alarms?.play("estop");
    // "E-stop sent" is true for a while; the banner says the rest.
    setTimeout(() => { const r = $("estop-result"); if (r.textContent === "E-stop sent") r.textContent = ""; }, TRANSIENT_MS);
    S.worker?.postMessage({ cmd: "estop", reason: `browser e-stop (${e.detail?.source ?? "panel"})` });
    setTimeout(pollStatus, 50);
  });
}

/** The keyboard and gamepad bindings of this vehicle, shown beside the driving buttons. */
function showBindings() {
  const rows = S.isSegway
    ? [["Space", "E-STOP (everywhere but text fields)"], ["↑ / W (hold)", "forward at the set-point"],
       ["↓ / S (hold)", "backward at the set-point"], ["← → / A D (hold)", "turn"],
       ["Gamepad left stick", "forward/backward and turn"], ["Gamepad B", "E-STOP"]]
    : [["Space", "E-STOP (everywhere but text fields)"], ["← → / A D (hold)", "lean left / right"],
       ["↑ / W", "set-point +0.5 m/s"], ["↓ / S", "set-point −0.5 m/s"],
       ["Gamepad left stick", "lean left / right"], ["Gamepad B", "E-STOP"]];
  $("bindings").tBodies[0].replaceChildren(...rows.map(([k, what]) => el("tr", {},
    el("th", { scope: "row", text: k }), el("td", { text: what }))));
}

function showMute() {
  const m = S.alarms?.muted;
  $("mute").textContent = m ? "Sound off" : "Sound on";
  $("mute").setAttribute("aria-pressed", String(!!m));
}

// ------------------------------------------------------------------ config editor

let editor = null;
let live = new Set();
let reviewed = null;

async function loadConfig() {
  const [schema, document_] = await Promise.all([api.schema(), api.config()]);
  S.schema = schema;
  S.config = document_;
  S.isSegway = document_?.vehicle?.kind === "segway";
  live = livePaths(schema);
  editor.load(schema, document_);
  const version = S.status?.config_version;
  $("config-version").textContent = version != null ? `version ${version}` : "";
  $("segway-ops").hidden = !S.isSegway;
  $("lean-ops").hidden = S.isSegway;
  showBindings();
  if ($("run-speed").value === "" && document_?.trajectory) {
    const ref = Number(document_.trajectory.reference_speed_m_s ?? 0);
    $("run-speed").value = String(ref);
    // The segway stands still unless a key or button is held: its set-point is the speed of
    // "Forward" and "Backward" (S0 drives at walking pace).
    $("speed-setpoint").value = String(S.isSegway && ref === 0 ? 0.5 : ref);
  }
  if (S.map) loadReference(); // a new trajectory is a new reference path
  const accel = document_?.calibration?.accel ?? {};
  for (const k of ["offset_x_m_s2", "offset_y_m_s2", "offset_z_m_s2"]) {
    const input = $("accel-form").elements[k];
    if (input && accel[k] != null) input.value = String(accel[k]);
  }
}

function review() {
  say("config-message", "");
  const bad = editor.validate();
  if (bad.length) {
    say("config-message", `${bad.length} field(s) invalid: ${bad.slice(0, 4).join(", ")}${bad.length > 4 ? " …" : ""}. Nothing was sent.`);
    $("config-save").disabled = true;
    editor.fields.get(bad[0])?.input.focus();
    return;
  }
  const changes = editor.changes();
  $("config-diff").replaceChildren(diffTable(changes, live));
  reviewed = changes.length ? editor.document() : null;
  $("config-save").disabled = !reviewed;
  if (S.state === "RUNNING") {
    const fixed = changes.filter((c) => !live.has(c.path.replace(/\[\d+\]$/, "")));
    if (fixed.length) say("config-message", `While RUNNING only live fields may change; not live: ${fixed.map((c) => c.path).join(", ")}`);
  }
}

async function save() {
  if (!reviewed) return;
  if (editor.validate().length) { review(); return; }
  say("config-message", "Saving…", true);
  $("config-save").disabled = true;
  try {
    const out = await api.putConfig(reviewed);
    const v = out?.version?.version;
    say("config-message", `Saved${v != null ? ` as version ${v}` : ""}.`, true);
    reviewed = null;
    $("config-save").disabled = true;
    $("config-diff").replaceChildren(el("p", { class: "hint", text: "Saved." }));
    await loadConfig();
    await refreshVersions();
  } catch (err) {
    if (err instanceof ApiError && err.status === 422) {
      const rest = editor.showServerErrors(err.detail);
      say("config-message", `The server refused the config (422); nothing changed.${rest.length ? ` ${rest.join("; ")}` : " See the marked fields."}`);
    } else {
      say("config-message", `Not saved: ${errText(err)}`);
    }
  }
}

function versionRows(list) {
  const items = Array.isArray(list) ? list : list?.versions ?? [];
  return items.map((v) => (typeof v === "number" ? { version: v } : v));
}

async function refreshVersions() {
  let list;
  try { list = versionRows(await api.versions()); } catch (err) {
    $("config-versions").replaceChildren(el("p", { class: "message bad", text: errText(err) }));
    return;
  }
  // Every save and rollback becomes the newest version, and the newest is the one in use.
  const current = Math.max(...list.map((v) => v.version ?? -Infinity));
  const table = el("table", { class: "table" },
    el("thead", {}, el("tr", {}, ...["version", "saved", "author", "source", ""].map((h) => el("th", { text: h })))));
  const body = el("tbody");
  for (const v of [...list].sort((a, b) => (b.version ?? 0) - (a.version ?? 0))) {
    const diffBtn = el("button", { type: "button", text: "Diff vs current" });
    diffBtn.addEventListener("click", async () => {
      try {
        const d = await api.diff(v.version, current);
        const changes = d?.changes ?? [];
        $("version-diff").replaceChildren(el("h3", { text: `version ${v.version} → ${current}` }), diffTable(changes, live));
      } catch (err) { $("version-diff").replaceChildren(el("p", { class: "message bad", text: errText(err) })); }
    });
    const back = el("button", { type: "button", text: "Roll back to this" });
    back.disabled = v.version === current;
    back.addEventListener("click", async () => {
      if (!window.confirm(`Roll back to version ${v.version}? This creates a new version.`)) return;
      try {
        await api.rollback(v.version);
        say("config-message", `Rolled back to version ${v.version}.`, true);
        await loadConfig();
        await refreshVersions();
      } catch (err) { say("config-message", `Rollback refused: ${errText(err)}`); }
    });
    body.append(el("tr", { "data-version": String(v.version) },
      el("td", { class: "num", text: String(v.version) + (v.version === current ? " (current)" : "") }),
      el("td", { text: (v.saved_at ?? "").replace("T", " ").replace(/\.\d+/, "").replace("+00:00", " UTC") }),
      el("td", { text: v.author ?? "" }),
      el("td", { text: v.source ?? "" }),
      el("td", {}, diffBtn, back)));
  }
  table.append(body);
  $("config-versions").replaceChildren(table);
}

function bindConfig() {
  editor = new ConfigEditor($("config-form"), {
    onChange: () => { $("config-save").disabled = true; reviewed = null; },
  });
  $("config-review").addEventListener("click", review);
  $("config-save").addEventListener("click", save);
  $("config-revert").addEventListener("click", () => {
    editor.revert();
    $("config-diff").replaceChildren(el("p", { class: "hint", text: "Edits discarded." }));
    $("config-save").disabled = true;
    say("config-message", "");
  });
}

// ------------------------------------------------------------------ calibration

let calibTimer = null;
let calibResult = null;

function calibStep(n) {
  [1, 2, 3].forEach((i) => $(`calib-step-${i}`).classList.toggle("current", i === n));
}

async function calibPoll() {
  let p;
  try { p = await api.gyro(); } catch (err) { say("calib-state", errText(err)); return; }
  $("calib-progress").value = p.progress ?? 0;
  if (p.state === "running") {
    calibStep(2);
    say("calib-state", `Measuring… ${Math.round((p.progress ?? 0) * 100)} %: keep the vehicle still`, true);
    calibTimer = setTimeout(calibPoll, 250);
    return;
  }
  $("calib-start").disabled = false;
  $("calib-retry").disabled = false;
  if (p.state === "done" && p.result) {
    calibStep(3);
    calibResult = p.result;
    const tbody = $("calib-result").tBodies[0];
    tbody.replaceChildren(...["x", "y", "z"].map((axis, i) => el("tr", {},
      el("td", { text: axis }),
      el("td", { class: "num", text: Number(p.result.bias_rad_s[i]).toExponential(3) }),
      el("td", { class: "num", text: Number(p.result.noise_rad_s[i]).toExponential(3) }))));
    $("calib-result").hidden = false;
    $("calib-accept").disabled = false;
    say("calib-state", `Done: ${p.result.samples} samples over ${Number(p.result.duration_s).toFixed(1)} s. Accept or retry.`, true);
  } else if (p.state === "rejected") {
    calibStep(1);
    say("calib-state", `Rejected: ${p.reason ?? "unknown reason"}. Keep the vehicle still and retry.`);
  } else {
    say("calib-state", p.reason ?? "");
  }
}

function bindCalibration() {
  const start = async () => {
    clearTimeout(calibTimer);
    const d = Number($("calib-duration").value);
    if (!Number.isFinite(d) || d <= 0) { say("calib-state", "duration: a positive number of seconds"); return; }
    $("calib-result").hidden = true;
    $("calib-accept").disabled = true;
    calibResult = null;
    const out = await act($("calib-start"), () => api.startGyro(d), "calib-state");
    if (out === undefined) return;
    $("calib-start").disabled = true;
    calibStep(2);
    calibPoll();
  };
  $("calib-start").addEventListener("click", start);
  $("calib-retry").addEventListener("click", start);
  $("calib-accept").addEventListener("click", async () => {
    if (!calibResult) return;
    try {
      const out = await api.acceptGyro();
      const v = out?.version?.version;
      say("calib-state", `Accepted: stored as config version ${v ?? "?"}.`, true);
    } catch (err) {
      say("calib-state", `Not accepted: ${errText(err)}`);
      return;
    }
    $("calib-accept").disabled = true;
    await loadConfig();
  });
  $("accel-save").addEventListener("click", async () => {
    const form = $("accel-form");
    const body = {};
    let bad = false;
    for (const k of ["offset_x_m_s2", "offset_y_m_s2", "offset_z_m_s2"]) {
      const input = form.elements[k];
      const v = Number(input.value);
      const err = input.value.trim() === "" || !Number.isFinite(v) ? "a number is required" : v < -5 || v > 5 ? "must be between −5 and 5" : null;
      input.closest(".field").querySelector(".field-error").textContent = err ?? "";
      if (err) { input.setAttribute("aria-invalid", "true"); bad = true; } else { input.removeAttribute("aria-invalid"); body[k] = v; }
    }
    if (bad) { say("accel-message", "Fix the marked offsets; nothing was sent."); return; }
    try {
      await api.putAccel(body);
      say("accel-message", "Offsets saved as a new config version.", true);
      await loadConfig();
    } catch (err) { say("accel-message", `Not saved: ${errText(err)}`); }
  });
}

// ------------------------------------------------------------------ logs

function fmtBytes(n) {
  if (n == null) return "";
  if (n < 1024) return `${n} B`;
  if (n < 1024 ** 2) return `${(n / 1024).toFixed(1)} kB`;
  return `${(n / 1024 ** 2).toFixed(1)} MB`;
}

async function refreshLogs() {
  let list;
  try { list = await api.logs(); } catch (err) { say("logs-message", errText(err)); return; }
  const all = list?.logs ?? [];
  // Runs (a file from a Start) apart from what the console recorded while standing.
  await S.runsView?.load(); // outcomes; imported and replayed runs are runs (lib/runs.js)
  const isIdle = (r) => r.kind === "idle" && !S.runsView?.isRun(r.name);
  const runs = all.filter((r) => !isIdle(r));
  const idle = all.filter(isIdle);
  fillLogs($("logs-table").tBodies[0], runs, "No runs yet.");
  fillLogs($("idle-table").tBodies[0], idle, "No idle recordings.");
  await S.runsView?.decorate($("logs-table"));
}

function fillLogs(tbody, runs, empty) {
  tbody.replaceChildren();
  for (const r of runs) {
    // The recording in progress downloads once it has ended (the server answers 409 before).
    const base = r.name.replace(/\.mcap$/, "");
    const mcap = r.active
      ? el("span", { class: "hint", text: "downloads when the recording ends" })
      : el("a", { href: api.logUrl(r.name), download: `${base}.mcap`, text: "MCAP" });
    const csv = r.active ? null : el("a", { href: api.csvUrl(r.name), download: `${base}.csv`, text: "CSV" });
    const del = el("button", { type: "button", text: "Delete", class: "quiet" });
    del.disabled = !!r.active;
    del.title = r.active ? "the active recording cannot be deleted" : "";
    del.addEventListener("click", async () => {
      if (!window.confirm(`Delete ${r.name}?`)) return;
      try { await api.deleteLog(r.name); say("logs-message", `Deleted ${r.name}.`, true); refreshLogs(); } catch (err) { say("logs-message", errText(err)); }
    });
    tbody.append(el("tr", { "data-name": r.name },
      el("td", { text: r.name + (r.active ? " (recording)" : "") + (r.recovered ? " (recovered)" : "") }),
      el("td", { text: r.start_time ?? "" }),
      el("td", { class: "num", text: r.duration_s == null ? "" : `${Number(r.duration_s).toFixed(1)} s` }),
      el("td", { class: "num", text: fmtBytes(r.size_bytes) }),
      el("td", { text: r.vehicle ?? "" }),
      el("td", {}, mcap, " ", csv, csv ? " " : null, del)));
  }
  if (!runs.length) tbody.append(el("tr", {}, el("td", { colspan: "6", text: empty })));
}

// ------------------------------------------------------------------ files and past runs
// The run player, the runs' outcomes and the uploads (trajectory CSV, Autobike log, LabVIEW
// configuration.xml) live in lib/player.js, lib/runs.js and lib/uploads.js; loaded like the
// plots, so that a failure there leaves the rest of the panel (and the e-stop) working.

async function loadFiles() {
  const [{ Player }, { RunsView }, { TrajectoryFiles, LogImport, LabviewImport }] = await Promise.all([
    import("./lib/player.js"), import("./lib/runs.js"), import("./lib/uploads.js"),
  ]);
  const sayLogs = (text, ok) => say("logs-message", text, ok);
  S.player = new Player($("player"), { say: sayLogs, canShow3d: () => S.state !== "RUNNING" });
  S.runsView = new RunsView({ player: S.player, say: sayLogs, refresh: refreshLogs });
  S.logImport = new LogImport($("log-import"), { onImported: refreshLogs });
  S.trajectoryFiles = new TrajectoryFiles($("trajectory-files"), { onSelected: () => loadConfig() });
  S.labview = new LabviewImport($("labview-import"), {
    live: () => live,
    onSaved: async () => { await loadConfig(); await refreshVersions(); },
  });
}

// ------------------------------------------------------------------ 3D view

function loadScene() {
  if (S.sceneLoaded) return;
  S.sceneLoaded = true;
  const frame = $("scene-frame");
  // Keys pressed while the 3D view has focus go to its own document: Space must stop there
  // too, from as soon as that document exists (its load event comes much later).
  const bindSpace = () => {
    try {
      const win = frame.contentWindow;
      if (!win || win.__spaceBound || !String(win.location.pathname).startsWith("/viser/")) return;
      win.__spaceBound = true;
      win.addEventListener("keydown", (e) => {
        if (e.code !== "Space" && e.key !== " ") return;
        e.preventDefault();
        e.stopPropagation();
        if (!e.repeat) window.__pressEstop?.("space");
      }, true);
    } catch { /* not same-origin: cannot happen with the relay */ }
  };
  frame.addEventListener("load", bindSpace);
  const binder = setInterval(() => { bindSpace(); if (frame.contentWindow?.__spaceBound) clearInterval(binder); }, 50);
  frame.src = `/viser/?websocket=${encodeURIComponent(wsUrl("/viser/ws"))}`;
  const poll = async () => {
    try {
      const r = await fetch("/viser/status", { cache: "no-store", credentials: "same-origin" });
      const st = await r.json();
      $("scene-status").textContent = st.clients > 0 ? `connected (${st.clients} client${st.clients > 1 ? "s" : ""})` : "connecting…";
      $("scene-status").dataset.clients = String(st.clients ?? 0);
    } catch {
      $("scene-status").textContent = "3D server unavailable";
    }
    setTimeout(poll, 1000);
  };
  poll();
}

// ------------------------------------------------------------------ start-up

async function main() {
  takeTokenFromUrl();
  S.alarms = new Alarms();
  bindRun();
  showMute();
  bindDriving();
  bindConfig();
  bindCalibration();
  $("logs-refresh").addEventListener("click", refreshLogs);
  showView(location.hash.slice(1) || "drive");

  await pollStatus();
  try {
    const who = await api.session();
    setRole(who?.role ?? null);
  } catch { setRole(null); }
  try { await loadConfig(); } catch (err) { showError(`Config unavailable: ${errText(err)}. The e-stop still works.`); }

  try {
    const { Plots, PathMap } = await import("./lib/plots.js");
    S.plots = new Plots($("plots"), $("plot-select"), S.isSegway, $("plots-pause"));
    S.map = new PathMap($("map"));
    await loadReference();
    S.map.draw();
  } catch (err) {
    showError(`Plots unavailable (uPlot did not load: ${err.message}). The e-stop still works.`);
  }

  try {
    await loadFiles();
    if (location.hash === "#logs") refreshLogs();
    if (location.hash === "#trajectory") S.trajectoryFiles.refresh();
  } catch (err) {
    showError(`Player and uploads unavailable (${err.message}). The e-stop still works.`);
  }

  openTelemetry();
  checksLoop();
  renderLoop();
  setInterval(driveTick, DRIVE_PERIOD_MS);
  setInterval(pollStatus, 1000);
  document.body.dataset.ready = "true";
  if (!storedToken() && S.role == null) setRole(null);
}

main().catch((err) => showError(`Panel failed to start: ${err.message}. The e-stop still works.`));
