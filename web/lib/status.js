// The status strip's figures and the stop banner's cause, as pure functions of what the
// panel knows (newest telemetry, status, config): app.js renders them, tests call them.
// Every figure has a level ("ok", "warn", "bad", "none") and a WORD, so colour is never
// the only sign. Thresholds come from the config the server serves.

const DEG = 180 / Math.PI;

/** u-blox fix type and carrier solution (core.messages.GnssFix) in words. */
export function fixWord(fix) {
  if (!fix) return "no GNSS";
  if (fix.carr_soln === 2) return "RTK fixed";
  if (fix.carr_soln === 1) return "RTK float";
  if (fix.fix_type >= 3) return "3D fix";
  if (fix.fix_type === 2) return "2D fix";
  return "no fix";
}

/**
 * A limit from the drive motor's config by the name it is given there (the drive-health
 * limits: battery cut-off start/end, FET and motor temperature start), or null.
 */
export function driveLimit(config, pattern) {
  const drive = config?.motors?.drive;
  if (!drive || typeof drive !== "object") return null;
  for (const [k, v] of Object.entries(drive)) {
    if (pattern.test(k) && typeof v === "number" && Number.isFinite(v)) return v;
  }
  return null;
}

export const LIMIT_NAMES = {
  cutoffStart: /battery.*cut.?off.*start|cut.?off.*start.*_v$/i,
  cutoffEnd: /battery.*cut.?off.*end|cut.?off.*end.*_v$/i,
  fetTemp: /fet.*temp.*start/i,
  motorTemp: /motor.*temp.*start/i,
};

function fig(id, label, value, level, word, title = "") {
  return { id, label, value, level, word, title };
}

/** Level of |x| against a stop limit: ok below 60 %, warn below 100 %, bad beyond. */
function against(x, limit) {
  if (x == null || !Number.isFinite(x)) return ["none", "no data"];
  if (limit == null) return ["ok", "no limit"];
  const r = Math.abs(x) / limit;
  return r < 0.6 ? ["ok", "OK"] : r < 1 ? ["warn", "NEAR LIMIT"] : ["bad", "OVER LIMIT"];
}

/**
 * The strip's figures. `k` holds: estimate, internals, drive (DriveReading), health
 * (DriveHealth, when the topic exists), gnss (GnssFix), status (SupervisorStatus or
 * /api/status), link {ageMs, rttMs, dropped, holding, timeoutMs}, setpoint (m/s).
 */
export function stripFigures(k, config, isSegway) {
  const s = config?.safety ?? {};
  const out = [];
  const est = k.estimate;
  const meas = est?.speed_m_s;
  const setp = k.internals?.speed_ref_m_s ?? k.setpoint;
  const [spLevel, spWord] = against(meas, s.max_speed_m_s);
  out.push(fig("speed", "Speed · set", meas == null ? "–" : `${fmt(meas, 1)} · ${setp == null ? "–" : fmt(setp, 1)} m/s`,
    spLevel, spWord, `measured · set-point; stops above ${s.max_speed_m_s ?? "?"} m/s`));
  if (isSegway) {
    const p = est?.pitch_rad == null ? null : est.pitch_rad * DEG;
    const [l, w] = against(p, s.max_pitch_deg);
    out.push(fig("pitch", "Pitch", p == null ? "–" : `${fmt(p, 1)}°`, l, w, `stops beyond ${s.max_pitch_deg ?? "?"}°`));
  } else {
    const r = est?.roll_rad == null ? null : est.roll_rad * DEG;
    const [l, w] = against(r, s.max_roll_deg);
    out.push(fig("roll", "Roll", r == null ? "–" : `${fmt(r, 1)}°`, l, w, `stops beyond ${s.max_roll_deg ?? "?"}°`));
    const st = est?.steer_rad == null ? null : est.steer_rad * DEG;
    const [l2, w2] = against(st, s.steer_stop_limit_deg);
    out.push(fig("steer", "Steer", st == null ? "–" : `${fmt(st, 1)}°`, l2, w2, `stops beyond ${s.steer_stop_limit_deg ?? "?"}°`));
  }
  const state = k.status?.state ?? "UNKNOWN";
  const mode = k.internals?.controller ?? config?.control?.active ?? "–";
  const modeLevel = state === "FAULT" || state === "ESTOP" ? "bad" : state === "UNKNOWN" ? "none" : "ok";
  out.push(fig("mode", "Mode", mode, modeLevel, state));

  // Battery: /drive/health when the topic exists, else the drive reading.
  const h = k.health ?? null;
  const volts = h?.input_voltage_v ?? k.drive?.input_voltage_v;
  const amps = h?.input_current_a ?? k.drive?.motor_current_a;
  const cutStart = driveLimit(config, LIMIT_NAMES.cutoffStart);
  const cutEnd = driveLimit(config, LIMIT_NAMES.cutoffEnd);
  let bl = "none";
  let bw = "no data";
  if (volts != null && Number.isFinite(volts)) {
    if (cutEnd != null && volts <= cutEnd) { bl = "bad"; bw = "EMPTY"; }
    else if (cutStart != null && volts <= cutStart) { bl = "warn"; bw = "LOW"; }
    else if (cutStart == null && cutEnd == null) { bl = "ok"; bw = "NO LIMIT"; }
    else { bl = "ok"; bw = "OK"; }
  }
  out.push(fig("battery", "Battery",
    volts == null ? "–" : `${fmt(volts, 1)} V${amps == null ? "" : ` · ${fmt(amps, 1)} A`}`, bl, bw,
    `cut-off starts ${cutStart ?? "?"} V, ends ${cutEnd ?? "?"} V (${h ? "/drive/health" : "/drive"})`));
  const temps = [h?.fet_temp_c, h?.motor_temp_c];
  if (h && temps.some((t) => t != null)) {
    const fetL = driveLimit(config, LIMIT_NAMES.fetTemp);
    const motL = driveLimit(config, LIMIT_NAMES.motorTemp);
    const hot = (t, l) => t != null && l != null && t >= l;
    const level = hot(h.fet_temp_c, fetL) || hot(h.motor_temp_c, motL) ? "warn" : "ok";
    out.push(fig("temp", "Temp", `FET ${h.fet_temp_c == null ? "–" : fmt(h.fet_temp_c, 0)} · motor ${h.motor_temp_c == null ? "–" : fmt(h.motor_temp_c, 0)} °C`,
      level, level === "warn" ? "HOT" : "OK"));
  }
  const code = h?.fault_code ?? k.drive?.fault_code;
  if (code != null) {
    out.push(fig("fault", "Drive fault", code === 0 ? "none" : `${h?.fault_name ?? "code"} ${code}`,
      code === 0 ? "ok" : "bad", code === 0 ? "OK" : "FAULT"));
  }
  if (!isSegway) {
    const g = k.gnss;
    const gw = fixWord(g);
    const gl = !g ? "none" : g.carr_soln === 2 ? "ok" : g.fix_type >= 2 ? "warn" : "bad";
    out.push(fig("gnss", "GNSS", g ? `${g.num_sv} sat ±${fmt(g.h_acc_m, 2)} m` : "–", gl, gw,
      "fix type · satellites · horizontal accuracy"));
  }
  const L = k.link ?? {};
  let ll = "none";
  let lw = "no data";
  let lv = "–";
  if (L.holding) {
    const half = (L.timeoutMs ?? 500) / 2;
    ll = L.ageMs == null || !Number.isFinite(L.ageMs) ? "bad" : L.ageMs < half ? "ok" : L.ageMs < (L.timeoutMs ?? 500) ? "warn" : "bad";
    lw = ll === "ok" ? "GOOD" : ll === "warn" ? "LATE" : "LOST";
    lv = `${Number.isFinite(L.ageMs) ? Math.round(L.ageMs) : "–"} ms · rtt ${L.rttMs != null ? Math.round(L.rttMs) : "–"} · ${L.dropped ?? 0} drop`;
  } else if (L.telemetryAgeMs != null) {
    ll = L.telemetryAgeMs < 500 ? "ok" : L.telemetryAgeMs < 2000 ? "warn" : "bad";
    lw = ll === "ok" ? "VIEWING" : ll === "warn" ? "SLOW" : "NO DATA";
    lv = `data ${Math.round(L.telemetryAgeMs)} ms`;
  }
  out.push(fig("link", L.holding ? "Link: age · rtt · dropped" : "Link", lv, ll, lw,
    "heartbeat age · round trip · dropped drive commands"));
  return out;
}

/**
 * The first cause of the latest stop and the chain after it. Prefers the supervisor's own
 * fields (SupervisorStatus.first_cause / chain, when the server has them); otherwise the
 * events since the last run started: the first transition into STOPPING, ESTOP or FAULT
 * is the cause, every later reason the chain.
 */
export function stopCause(status, events) {
  if (status && typeof status.first_cause === "string" && status.first_cause) {
    return { cause: status.first_cause, chain: Array.isArray(status.chain) ? status.chain : [] };
  }
  let start = -1;
  for (let i = events.length - 1; i >= 0; i--) {
    if (events[i].state === "RUNNING" && events[i].previous !== "RUNNING") { start = i; break; }
  }
  const after = events.slice(start + 1);
  const first = after.findIndex((e) => ["STOPPING", "ESTOP", "FAULT"].includes(e.state));
  if (first < 0) {
    const last = [...events].reverse().find((e) => ["ESTOP", "FAULT", "STOPPING"].includes(e.state));
    return last ? { cause: last.reason, chain: [] } : null;
  }
  const chain = after.slice(first + 1)
    .filter((e) => e.reason && e.reason !== after[first].reason)
    .map((e) => `${e.state}: ${e.reason}`);
  return { cause: after[first].reason, chain };
}

export function fmt(x, digits) {
  // A real minus sign: "−0.5" reads as negative at a glance.
  const t = Number(x).toFixed(digits);
  if (/^-0(\.0*)?$/.test(t)) return t.slice(1); // no "−0.0"
  return t.startsWith("-") ? `−${t.slice(1)}` : t;
}
