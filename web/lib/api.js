// The server's REST and websocket API as the panel uses it: one place for the routes,
// the auth and the message shapes, so aligning to the server is a change here only.

const TOKEN_KEY = "scooterdeck.token";

/** Error thrown for a non-2xx answer; `detail` is the server's `{"detail": ...}`. */
export class ApiError extends Error {
  constructor(status, detail) {
    super(typeof detail === "string" ? detail : `HTTP ${status}`);
    this.status = status;
    this.detail = detail;
  }
}

/** A readable line from any `detail` shape (string, list of problems, object). */
export function detailText(detail) {
  if (detail == null) return "";
  if (typeof detail === "string") return detail;
  if (Array.isArray(detail)) return detail.map(detailText).join("; ");
  if (typeof detail === "object") {
    const where = detail.path ?? (Array.isArray(detail.loc) ? detail.loc.join(".") : detail.field);
    const what = detail.message ?? detail.msg ?? detail.reason ?? detail.detail;
    if (where && what) return `${where}: ${what}`;
    if (what) return detailText(what);
    return JSON.stringify(detail);
  }
  return String(detail);
}

/**
 * Log in from a start-up URL `/?token=...`: the token moves out of the address bar at once.
 * The server turns it into an HttpOnly cookie when it can; the copy kept in sessionStorage
 * (this tab only) is the fallback for REST and the websockets' first message.
 */
export function takeTokenFromUrl() {
  const url = new URL(window.location.href);
  const token = url.searchParams.get("token");
  if (token) {
    try { sessionStorage.setItem(TOKEN_KEY, token); } catch { /* storage disabled */ }
    url.searchParams.delete("token");
    window.history.replaceState(null, "", url.pathname + url.search + url.hash);
  }
  return storedToken();
}

export function storedToken() {
  try { return sessionStorage.getItem(TOKEN_KEY); } catch { return null; }
}

export function forgetToken() {
  try { sessionStorage.removeItem(TOKEN_KEY); } catch { /* nothing */ }
}

function headers(extra = {}) {
  const h = { ...extra };
  const token = storedToken();
  if (token) h.Authorization = `Bearer ${token}`;
  return h;
}

/**
 * A request; resolves to the parsed body (or null), rejects with ApiError. The body goes as
 * JSON, or as it is (a File's bytes) when `contentType` is given.
 */
export async function request(method, path, body, { timeoutMs = 8000, contentType = null } = {}) {
  const ctrl = new AbortController();
  const timer = setTimeout(() => ctrl.abort(), timeoutMs);
  const raw = contentType != null;
  let res;
  try {
    res = await fetch(path, {
      method,
      headers: headers(body === undefined ? {} : { "Content-Type": raw ? contentType : "application/json" }),
      body: body === undefined || raw ? body : JSON.stringify(body),
      credentials: "same-origin",
      cache: "no-store",
      signal: ctrl.signal,
    });
  } catch (err) {
    throw new ApiError(0, `network: ${err.name === "AbortError" ? "timed out" : err.message}`);
  } finally {
    clearTimeout(timer);
  }
  const text = await res.text();
  let data = null;
  if (text) {
    try { data = JSON.parse(text); } catch { data = text; }
  }
  if (!res.ok) throw new ApiError(res.status, data && typeof data === "object" && "detail" in data ? data.detail : data);
  return data;
}

export const api = {
  health: () => request("GET", "/api/health"),
  status: () => request("GET", "/api/status"),
  session: () => request("GET", "/api/auth/whoami"),
  events: (limit = 200) => request("GET", `/api/events?limit=${limit}`),

  acquire: (clientName, takeOver) => request("POST", "/api/control/acquire", { client_name: clientName, take_over: !!takeOver }),
  release: (lease) => request("POST", "/api/control/release", { lease }),
  heartbeat: (lease) => request("POST", "/api/control/heartbeat", { lease }, { timeoutMs: 1000 }),

  start: (lease, speed, trajectory) => {
    const body = { lease };
    if (speed != null && Number.isFinite(speed)) body.speed_m_s = speed;
    if (trajectory) body.trajectory = trajectory;
    return request("POST", "/api/run/start", body);
  },
  stop: (reason = "operator stop (panel)") => request("POST", "/api/run/stop", { reason }),
  reset: () => request("POST", "/api/estop/reset"),
  standUp: () => request("POST", "/api/sim/stand-up"),
  checks: () => request("GET", "/api/run/checks", undefined, { timeoutMs: 3000 }),
  confirmCatch: () => request("POST", "/api/run/catch"),
  reference: () => request("GET", "/api/trajectory/reference"),
  drive: (cmd) => request("POST", "/api/drive", cmd, { timeoutMs: 1000 }),

  config: () => request("GET", "/api/config"),
  schema: () => request("GET", "/api/config/schema"),
  putConfig: (doc) => request("PUT", "/api/config", doc),
  versions: () => request("GET", "/api/config/versions"),
  version: (n) => request("GET", `/api/config/versions/${encodeURIComponent(n)}`),
  diff: (a, b) => request("GET", `/api/config/diff?a=${encodeURIComponent(a)}&b=${encodeURIComponent(b)}`),
  rollback: (version) => request("POST", "/api/config/rollback", { version }),

  startGyro: (duration_s) => request("POST", "/api/calibration/gyro", { duration_s }),
  gyro: () => request("GET", "/api/calibration/gyro"),
  acceptGyro: () => request("POST", "/api/calibration/gyro/accept"),
  putAccel: (offsets) => request("PUT", "/api/calibration/accel", offsets),

  logs: () => request("GET", "/api/logs"),
  deleteLog: (name) => request("DELETE", `/api/logs/${encodeURIComponent(name)}`),
  logUrl: (name) => `/api/logs/${encodeURIComponent(name)}`,
  csvUrl: (name) => `/api/logs/${encodeURIComponent(name)}/csv`,
};

/** ws(s):// URL on this page's origin. */
export function wsUrl(path) {
  const proto = window.location.protocol === "https:" ? "wss:" : "ws:";
  return `${proto}//${window.location.host}${path}`;
}

/**
 * A websocket that reconnects with back-off. The first message authenticates when the tab
 * holds a token (the cookie does otherwise). `onMessage` gets each parsed JSON frame.
 */
export class Socket {
  constructor(path, { onMessage, onOpen, onClose, name }) {
    this.path = path;
    this.name = name ?? path;
    this.onMessage = onMessage;
    this.onOpen = onOpen;
    this.onClose = onClose;
    this.ws = null;
    this.delay = 250;
    this.closed = false;
    this.connect();
  }

  connect() {
    if (this.closed) return;
    let ws;
    try {
      ws = new WebSocket(wsUrl(this.path));
    } catch {
      this.retry();
      return;
    }
    this.ws = ws;
    ws.addEventListener("open", () => {
      this.delay = 250;
      const token = storedToken();
      if (token) ws.send(JSON.stringify({ type: "auth", token }));
      this.onOpen?.(this);
    });
    ws.addEventListener("message", (ev) => {
      if (typeof ev.data !== "string") return;
      let msg;
      try { msg = JSON.parse(ev.data); } catch { return; }
      this.onMessage?.(msg, this);
    });
    ws.addEventListener("close", (ev) => {
      if (this.ws === ws) this.ws = null;
      this.onClose?.(ev, this);
      this.retry();
    });
    ws.addEventListener("error", () => { /* close follows */ });
  }

  retry() {
    if (this.closed) return;
    setTimeout(() => this.connect(), this.delay);
    this.delay = Math.min(this.delay * 2, 4000);
  }

  get open() { return this.ws != null && this.ws.readyState === WebSocket.OPEN; }

  send(obj) {
    if (!this.open) return false;
    this.ws.send(JSON.stringify(obj));
    return true;
  }

  close() {
    this.closed = true;
    this.ws?.close();
  }
}
