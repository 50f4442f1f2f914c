// The server's routes for files and past runs (server/autobike_api.py, server/playback.py)
// as the panel uses them: uploads of trajectory CSVs, Autobike logs and LabVIEW
// configuration.xml, the runs with their outcome, and the player's data. JSON calls go
// through lib/api.js; uploads send the file's bytes as the request body.

import { request } from "./api.js";
import { JOB_TIME_LIMITS_S } from "./generated/messages.js";

/** What the panel adds to a job's time limit for sending the file's bytes over WiFi (s). */
const TRANSFER_S = 60;
/** How long the panel waits for a job of that kind: the server's own limit, then the transfer. */
export const jobTimeoutMs = (kind) => (JOB_TIME_LIMITS_S[kind] + TRANSFER_S) * 1000;

const q = (params) => Object.entries(params)
  .filter(([, v]) => v != null && v !== "")
  .map(([k, v]) => `${encodeURIComponent(k)}=${encodeURIComponent(v)}`)
  .join("&");

const enc = encodeURIComponent;

/**
 * POST a file's bytes as the body (the server reads raw bodies, no multipart); resolves to
 * the parsed JSON answer, rejects with ApiError (the server's `detail` kept).
 */
export function upload(path, file, { contentType = "application/octet-stream", timeoutMs = jobTimeoutMs("check") } = {}) {
  return request("POST", path, file, { contentType, timeoutMs });
}

export const filesApi = {
  uploadLimit: () => request("GET", "/api/uploads/limit"),

  // trajectory files (LabVIEW's trajectorymat CSV)
  uploadTrajectory: (file) => upload(`/api/trajectories?${q({ name: file.name })}`, file, { contentType: "text/csv" }),
  trajectories: () => request("GET", "/api/trajectories"),
  trajectory: (id) => request("GET", `/api/trajectories/${enc(id)}`),
  // Saving a config version applies it to the runtime (a new vehicle reopens the drivers): slow.
  selectTrajectory: (id) => request("POST", `/api/trajectories/${enc(id)}/select`, undefined, { timeoutMs: 60000 }),

  // LabVIEW configuration.xml over the current config
  previewLabview: (file) => upload("/api/config/import-labview", file, { contentType: "application/xml" }),
  saveLabview: (importId) => request("POST", `/api/config/import-labview/${enc(importId)}/save`, undefined, { timeoutMs: 60000 }),

  // past runs
  runs: () => request("GET", "/api/runs", undefined, { timeoutMs: 30000 }),
  importLog: (file) => upload(`/api/runs/import?${q({ filename: file.name })}`, file, {
    contentType: /\.zip$/i.test(file.name) ? "application/zip" : "text/csv", timeoutMs: jobTimeoutMs("import"),
  }),
  replay: (name) => request("POST", `/api/runs/${enc(name)}/replay`, undefined, { timeoutMs: jobTimeoutMs("replay") }),
  player: (name) => request("GET", `/api/runs/${enc(name)}/player`, undefined, { timeoutMs: 30000 }),
  series: (name, topic, fields, maxPoints = 2000) =>
    request("GET", `/api/runs/${enc(name)}/series?${q({ topic, fields: fields.join(","), max_points: maxPoints })}`, undefined, { timeoutMs: 30000 }),
  frame: (name, t_s, topics = null) =>
    request("GET", `/api/runs/${enc(name)}/frame?${q({ t_s, topics: topics?.join(",") })}`),
  track: (name, maxPoints = 2000) => request("GET", `/api/runs/${enc(name)}/track?${q({ max_points: maxPoints })}`),

  // the player's vehicle in the 3D view
  scenePlayback: () => request("GET", "/api/scene/playback"),
  showPlayback: (pose, path = null) => request("PUT", "/api/scene/playback", path ? { pose, path } : { pose }),
  hidePlayback: () => request("DELETE", "/api/scene/playback"),
};
