// The operator link on its own thread: the control websocket, heartbeats and drive commands.
//
// A dedicated worker keeps the heartbeat steady while the page's main thread is busy (the
// 3D view drawing in software, a long plot redraw): its timer, socket and sends never wait
// for the page. It is still a dead man's switch for the page: the worker stops sending
// heartbeats when the page has been silent for UI_STALL_MS, so a hung or closed page lets
// the server's watchdog stop the vehicle ("operator link lost").
//
// How the page shows it is alive does not depend on the page's timers: browsers throttle
// the timers of a hidden or occluded page (to once a second, and later to once a minute),
// which made a healthy page look hung. So the worker asks: every PING_MS it posts
// {kind: "ping"} and the page answers {cmd: "alive"} from its message handler, which runs
// as soon as the main thread is free (message tasks are not throttled). The page's own
// periodic "alive" (its drive tick) counts too.
//
// Page -> worker: {cmd: "start", lease, intervalMs, wsUrl, token}, {cmd: "alive"},
//   {cmd: "drive", speed_m_s, turn, follow_trajectory}, {cmd: "estop", reason}, {cmd: "stop"}.
// Worker -> page: {kind: "ping"} (answer {cmd: "alive"}), {kind: "link", open, attached},
//   {kind: "heartbeat", ok, rttMs, state, reason},
//   {kind: "lost", reason}, {kind: "refused", of, detail}, {kind: "message", msg}.

const UI_STALL_MS = 1500;
const PING_MS = 250;

let lease = null;
let intervalMs = 100;
let url = null;
let token = null;
let ws = null;
let attached = false;
let timer = null;
let pinger = null;
let retryMs = 250;
let stopped = true;
let lastAlive = 0;
let hbSeq = 0;
// Link health for the page: the longest silence of the page, skipped heartbeats.
const stats = { maxAliveGapMs: 0, stallSkips: 0, maxBeatGapMs: 0, lastBeat: 0, reconnects: 0, lostReason: null };
let driveSeq = 0;
const sentAt = new Map();

function post(kind, data = {}) {
  self.postMessage({ kind, ...data });
}

function link() {
  post("link", { open: ws != null && ws.readyState === WebSocket.OPEN, attached });
}

function connect() {
  if (stopped) return;
  attached = false;
  const sock = new WebSocket(url);
  ws = sock;
  sock.onopen = () => {
    retryMs = 250;
    if (token) sock.send(JSON.stringify({ type: "auth", token }));
    sock.send(JSON.stringify({ type: "attach", lease, id: "attach" }));
    link();
  };
  sock.onmessage = (ev) => {
    // A socket replaced by a reconnect may still say "superseded": that is about itself.
    if (ws !== sock || typeof ev.data !== "string") return;
    let msg;
    try { msg = JSON.parse(ev.data); } catch { return; }
    onServer(msg);
  };
  sock.onclose = () => {
    if (ws !== sock) return;
    ws = null;
    attached = false;
    stats.reconnects += 1;
    link();
    if (!stopped) setTimeout(connect, retryMs);
    retryMs = Math.min(retryMs * 2, 2000);
  };
}

function onServer(msg) {
  if (msg.type === "ack") {
    if (msg.of === "attach") {
      attached = !!msg.ok;
      link();
      if (!msg.ok) lost(msg.detail ?? "attach refused");
      return;
    }
    if (msg.of === "heartbeat") {
      const t0 = sentAt.get(msg.seq);
      sentAt.delete(msg.seq);
      if (!msg.ok && msg.status === 409) { lost(msg.detail); return; }
      post("heartbeat", { ok: !!msg.ok, rttMs: t0 == null ? null : performance.now() - t0, state: msg.state, reason: msg.reason, stats });
      return;
    }
    if (!msg.ok) post("refused", { of: msg.of, detail: msg.detail, status: msg.status });
    return;
  }
  if (msg.type === "control_lost" || msg.type === "superseded") { lost(msg.reason ?? msg.type); return; }
  post("message", { msg });
}

function lost(reason) {
  stats.lostReason = reason ?? "control lost";
  post("lost", { reason: stats.lostReason, stats });
  stop();
}

function send(obj) {
  if (ws && ws.readyState === WebSocket.OPEN && attached) {
    ws.send(JSON.stringify(obj));
    return true;
  }
  return false;
}

async function rest(path, body) {
  const headers = { "Content-Type": "application/json" };
  if (token) headers.Authorization = `Bearer ${token}`;
  const r = await fetch(path, { method: "POST", headers, body: JSON.stringify(body), credentials: "same-origin", cache: "no-store" });
  let data = null;
  try { data = await r.json(); } catch { /* empty */ }
  return { status: r.status, data };
}

async function heartbeat() {
  if (stopped) return;
  const t0 = performance.now();
  const silent = t0 - lastAlive;
  stats.maxAliveGapMs = Math.max(stats.maxAliveGapMs, silent);
  if (silent > UI_STALL_MS) { stats.stallSkips += 1; return; } // the page hung: let the watchdog act
  if (stats.lastBeat) stats.maxBeatGapMs = Math.max(stats.maxBeatGapMs, t0 - stats.lastBeat);
  stats.lastBeat = t0;
  const seq = ++hbSeq;
  if (send({ type: "heartbeat", seq })) {
    sentAt.set(seq, t0);
    if (sentAt.size > 64) sentAt.delete(sentAt.keys().next().value);
    return;
  }
  try {
    const { status, data } = await rest("/api/control/heartbeat", { lease });
    if (status === 409) { lost(data?.detail); return; }
    post("heartbeat", { ok: status === 200, rttMs: performance.now() - t0, stats });
  } catch { /* the link is down: the server's watchdog decides */ }
}

function drive(cmd) {
  if (stopped) return;
  const msg = {
    seq: ++driveSeq,
    t_s: performance.now() / 1000, // this worker's monotonic clock; the server compares it with itself
    speed_m_s: cmd.speed_m_s,
    turn: cmd.turn,
    follow_trajectory: !!cmd.follow_trajectory,
  };
  if (send({ type: "drive", ...msg })) return;
  rest("/api/drive", { lease, ...msg }).then(({ status, data }) => {
    if (status !== 200) post("refused", { of: "drive", detail: data?.detail, status });
  }, () => {});
}

function stop() {
  stopped = true;
  clearInterval(timer);
  clearInterval(pinger);
  timer = null;
  pinger = null;
  const sock = ws;
  ws = null;
  attached = false;
  sock?.close();
  link();
}

self.onmessage = (ev) => {
  const m = ev.data ?? {};
  switch (m.cmd) {
    case "start":
      stop();
      lease = m.lease;
      intervalMs = m.intervalMs ?? 100;
      url = m.wsUrl;
      token = m.token ?? null;
      stopped = false;
      lastAlive = performance.now();
      hbSeq = 0;
      driveSeq = 0;
      timer = setInterval(heartbeat, intervalMs);
      pinger = setInterval(() => post("ping"), PING_MS);
      heartbeat();
      connect();
      break;
    case "alive":
      lastAlive = performance.now();
      break;
    case "drive":
      drive(m);
      break;
    case "estop":
      // Never refused, attached or not (the page's REST e-stop has gone out as well).
      if (ws && ws.readyState === WebSocket.OPEN) ws.send(JSON.stringify({ type: "estop", reason: m.reason }));
      break;
    case "stop":
      stop();
      break;
    default:
      break;
  }
};
