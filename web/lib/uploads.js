// Files from the browser: a trajectory CSV (checked, previewed on the map, selected for the
// next run), an Autobike log (zipped run folder or data CSV, imported as a run) and a
// LabVIEW configuration.xml (laid over the config, the diff shown, saved as a version).
// The server checks every file (422 naming the row or field); the browser only refuses a
// file over the server's body limit before sending it. A refused file changes nothing.

import { ApiError, detailText } from "./api.js";
import { diffTable, el } from "./config_editor.js";
import { filesApi } from "./files_api.js";
import { PathMap } from "./plots.js";
import { fmt } from "./status.js";

let limitPromise = null;

/** The server's upload limit in bytes (asked once). */
export function uploadLimit() {
  limitPromise ??= filesApi.uploadLimit().then((r) => r.max_bytes).catch(() => null);
  return limitPromise;
}

export function fmtSize(n) {
  if (n < 1024) return `${n} B`;
  if (n < 1024 ** 2) return `${(n / 1024).toFixed(1)} kB`;
  return `${(n / 1024 ** 2).toFixed(1)} MB`;
}

/** Why `file` cannot be sent, or null. */
export async function sizeProblem(file) {
  if (!file) return "choose a file first";
  if (file.size === 0) return `${file.name} is empty`;
  const limit = await uploadLimit();
  if (limit != null && file.size > limit) {
    return `${file.name} is ${fmtSize(file.size)}, over the console's upload limit of ${fmtSize(limit)}; nothing was sent`;
  }
  return null;
}

/** Whether the server answered (a refusal changes nothing; a lost request may have). */
export function answered(err) {
  return !(err instanceof ApiError) || err.status !== 0;
}

/** The server's refusal as lines: each problem (row or field named) on its own line. */
export function problemLines(err) {
  if (err instanceof ApiError) {
    const d = err.detail;
    const head = err.status === 413 ? "Too large (HTTP 413)" : err.status === 409 ? "Refused (HTTP 409)"
      : err.status === 422 ? "The file was refused (HTTP 422)" : err.status === 401 ? "Not logged in (HTTP 401)"
        : err.status === 403 ? "Not allowed for your role (HTTP 403)" : err.status === 0 ? "No answer"
          : `HTTP ${err.status}`;
    const items = Array.isArray(d) ? d.map((p) => (p && typeof p === "object" ? (p.path ? `${p.path}: ${p.msg}` : p.msg ?? detailText(p)) : String(p)))
      : [detailText(d)].filter(Boolean);
    return [head, ...items];
  }
  return [String(err?.message ?? err)];
}

/** The box while a file is checked or sent (set before any await: a click sees it at once). */
function showBusy(box, text) {
  box.replaceChildren(el("span", { text }));
  box.className = "upload-result";
  box.dataset.busy = "true";
  box.hidden = false;
}

function showProblems(box, lines, answered = true) {
  box.dataset.busy = "false";
  box.replaceChildren(el("strong", { text: lines[0] }),
    ...(lines.length > 1 ? [el("ul", {}, ...lines.slice(1).map((l) => el("li", { text: l })))] : []),
    el("p", { class: "hint", text: answered ? "Nothing was stored or changed."
      : "The server did not answer: it may still have done it. Check the list (or the config's version history) before trying again." }));
  box.className = "upload-result bad";
  box.hidden = false;
}

function showOk(box, ...children) {
  box.dataset.busy = "false";
  box.replaceChildren(...children);
  box.className = "upload-result ok";
  box.hidden = false;
}

function fileInput(accept, testid) {
  return el("input", { type: "file", accept, "data-testid": testid });
}

// --------------------------------------------------------------------------- trajectories

/** The Trajectory view: upload, list, preview on a map, select for the next run. */
export class TrajectoryFiles {
  constructor(root, { onSelected = async () => {} } = {}) {
    this.root = root;
    this.onSelected = onSelected;
    this.input = fileInput(".csv,text/csv,text/plain", "trajectory-file");
    this.send = el("button", { type: "button", class: "big", text: "Upload and check", "data-testid": "trajectory-upload" });
    this.result = el("div", { class: "upload-result", "data-testid": "trajectory-result", role: "alert", hidden: true });
    this.summary = el("div", { class: "trajectory-summary", "data-testid": "trajectory-summary" });
    this.selectBtn = el("button", { type: "button", class: "big go", text: "Use for the next run", disabled: true, "data-testid": "trajectory-select" });
    this.mapBox = el("div", { class: "map trajectory-map", "data-testid": "trajectory-map" });
    this.list = el("div", { "data-testid": "trajectory-list" });
    this.current = null;
    root.replaceChildren(
      el("div", { class: "panel" },
        el("h2", { text: "Trajectory file" }),
        el("p", { class: "hint", text: "LabVIEW's trajectorymat CSV: one row per point, X (m), Y (m), Psi (rad), Vref (m/s), no header. Checked on the server: a bad row is named." }),
        el("div", { class: "row" }, this.input, this.send),
        this.result,
        el("h2", { text: "Stored trajectories" }),
        this.list),
      el("div", { class: "panel" },
        el("h2", { text: "Preview" }),
        this.summary,
        this.mapBox,
        el("div", { class: "row" }, this.selectBtn)),
    );
    this.send.addEventListener("click", () => this.upload());
    this.selectBtn.addEventListener("click", () => this.select());
    this.map = null;
  }

  ensureMap() {
    if (!this.map) this.map = new PathMap(this.mapBox);
    this.map.resize();
  }

  async upload() {
    const file = this.input.files?.[0];
    showBusy(this.result, `Checking ${file?.name ?? ""}…`);
    const problem = await sizeProblem(file);
    if (problem) { showProblems(this.result, [problem]); return; }
    this.send.disabled = true;
    try {
      const t = await filesApi.uploadTrajectory(file);
      showOk(this.result, el("strong", { text: `${t.name}: ${t.rows} points checked and stored.` }),
        ...(t.warnings?.length ? [el("ul", {}, ...t.warnings.map((w) => el("li", { text: `warning: ${w}` })))] : []));
      this.preview(t);
      await this.refresh();
    } catch (err) {
      showProblems(this.result, problemLines(err), answered(err));
    } finally {
      this.send.disabled = false;
    }
  }

  preview(t) {
    this.current = t;
    this.root.dataset.previewed = t.id;
    this.summary.replaceChildren(
      el("div", { class: "big-figures" },
        el("div", {}, el("span", { class: "label", text: "length" }), el("span", { "data-testid": "trajectory-length", text: `${fmt(t.length_m, 1)} m` })),
        el("div", {}, el("span", { class: "label", text: "speed" }), el("span", { "data-testid": "trajectory-speed", text: t.speed_min_m_s === t.speed_max_m_s ? `${fmt(t.speed_min_m_s, 2)} m/s` : `${fmt(t.speed_min_m_s, 2)} … ${fmt(t.speed_max_m_s, 2)} m/s` })),
        el("div", {}, el("span", { class: "label", text: "points" }), el("span", { text: String(t.rows) })),
        el("div", {}, el("span", { class: "label", text: "extent" }), el("span", { text: `${fmt(t.x_range_m[1] - t.x_range_m[0], 0)} × ${fmt(t.y_range_m[1] - t.y_range_m[0], 0)} m` }))),
      el("p", { class: "hint", text: `${t.name}${t.selected ? " · selected for the next run" : ""}` }));
    this.selectBtn.disabled = !!t.selected;
    this.selectBtn.textContent = t.selected ? "Selected for the next run" : "Use for the next run";
    this.ensureMap();
    this.map.setReference({ points: t.points ?? [] });
    this.map.path = [[], []];
    this.map.vehicle = [[], []];
    this.map.rebound();
    this.map.draw();
    this.mapBox.dataset.points = String(t.points?.length ?? 0);
  }

  async select() {
    if (!this.current) return;
    showBusy(this.result, `Selecting ${this.current.name}…`);
    this.selectBtn.disabled = true;
    try {
      const out = await filesApi.selectTrajectory(this.current.id);
      showOk(this.result, el("strong", { text: `${this.current.name} is the trajectory of the next run (config version ${out?.version?.version ?? "?"}).` }));
      await this.onSelected(out);
      this.preview(await filesApi.trajectory(this.current.id));
      await this.refresh();
    } catch (err) {
      showProblems(this.result, problemLines(err), answered(err));
      this.selectBtn.disabled = false;
    }
  }

  async refresh() {
    let list;
    try { list = (await filesApi.trajectories()).trajectories ?? []; } catch (err) {
      this.list.replaceChildren(el("p", { class: "message bad", text: problemLines(err).join(": ") }));
      return;
    }
    if (!list.length) { this.list.replaceChildren(el("p", { class: "hint", text: "None stored yet." })); return; }
    const body = el("tbody");
    for (const t of list) {
      const show = el("button", { type: "button", text: "Preview" });
      show.addEventListener("click", async () => {
        try { this.preview(await filesApi.trajectory(t.id)); } catch (err) { showProblems(this.result, problemLines(err)); }
      });
      body.append(el("tr", { "data-id": t.id },
        el("td", { text: t.name + (t.selected ? " (selected)" : "") }),
        el("td", { class: "num", text: String(t.rows) }),
        el("td", { class: "num", text: `${fmt(t.length_m, 1)} m` }),
        el("td", { class: "num", text: `${fmt(t.speed_min_m_s, 2)} … ${fmt(t.speed_max_m_s, 2)}` }),
        el("td", {}, show)));
    }
    this.list.replaceChildren(el("div", { class: "table-wrap" }, el("table", { class: "table", "data-testid": "trajectory-table" },
      el("thead", {}, el("tr", {}, ...["file", "points", "length", "speed [m/s]", ""].map((h) => el("th", { text: h })))), body)));
    if (!this.current && list.length) {
      const pick = list.find((t) => t.selected) ?? list[list.length - 1];
      try { this.preview(await filesApi.trajectory(pick.id)); } catch { /* listed but gone */ }
    }
  }
}

// --------------------------------------------------------------------------- Autobike logs

/** Upload an Autobike log (zipped run folder or data CSV); it becomes a run in the list. */
export class LogImport {
  constructor(root, { onImported = async () => {} } = {}) {
    this.root = root;
    this.onImported = onImported;
    this.input = fileInput(".zip,.csv,application/zip,text/csv", "log-file");
    this.send = el("button", { type: "button", class: "big", text: "Import", "data-testid": "log-upload" });
    this.result = el("div", { class: "upload-result", "data-testid": "log-result", role: "alert", hidden: true });
    root.replaceChildren(
      el("h2", { text: "Import an Autobike log" }),
      el("p", { class: "hint", text: "A LabVIEW run folder zipped (data CSV, configuration.xml, event.log) or a bare data CSV. Imported with the current config's sensor mapping as a new run." }),
      el("div", { class: "row" }, this.input, this.send),
      this.result);
    this.send.addEventListener("click", () => this.upload());
  }

  async upload() {
    const file = this.input.files?.[0];
    showBusy(this.result, `Importing ${file?.name ?? ""}…`);
    const problem = await sizeProblem(file);
    if (problem) { showProblems(this.result, [problem]); return; }
    this.send.disabled = true;
    try {
      const r = await filesApi.importLog(file);
      showOk(this.result,
        el("strong", { text: `Imported as ${r.run}: ${r.rows} rows, ${fmt(r.duration_s, 1)} s, ${r.messages} messages, ${r.events} events.` }),
        ...(r.warnings?.length ? [el("ul", {}, ...r.warnings.map((w) => el("li", { text: `warning: ${w}` })))] : []));
      this.root.dataset.imported = r.run;
      await this.onImported(r);
    } catch (err) {
      showProblems(this.result, problemLines(err), answered(err));
    } finally {
      this.send.disabled = false;
    }
  }
}

// --------------------------------------------------------------------------- LabVIEW configuration.xml

/** In the config editor: upload configuration.xml, see the diff and the report, save as a version. */
export class LabviewImport {
  constructor(root, { live = () => null, onSaved = async () => {} } = {}) {
    this.root = root;
    this.live = live;
    this.onSaved = onSaved;
    this.preview = null;
    this.input = fileInput(".xml,application/xml,text/xml", "labview-file");
    this.send = el("button", { type: "button", class: "big", text: "Preview import", "data-testid": "labview-upload" });
    this.save = el("button", { type: "button", class: "big go", text: "Save as new version", disabled: true, "data-testid": "labview-save" });
    this.result = el("div", { class: "upload-result", "data-testid": "labview-result", role: "alert", hidden: true });
    this.report = el("div", { "data-testid": "labview-report" });
    root.replaceChildren(
      el("h2", { text: "Import a LabVIEW configuration.xml" }),
      el("p", { class: "hint", text: "Laid over the current config: see what changes and where each LabVIEW field went; nothing is saved until you save." }),
      el("div", { class: "row" }, this.input, this.send),
      this.result, this.report,
      el("div", { class: "row" }, this.save));
    this.send.addEventListener("click", () => this.upload());
    this.save.addEventListener("click", () => this.commit());
  }

  async upload() {
    const file = this.input.files?.[0];
    showBusy(this.result, `Checking ${file?.name ?? ""}…`);
    const problem = await sizeProblem(file);
    this.save.disabled = true;
    this.preview = null;
    this.report.replaceChildren();
    if (problem) { showProblems(this.result, [problem]); return; }
    this.send.disabled = true;
    try {
      const p = await filesApi.previewLabview(file);
      this.preview = p;
      showOk(this.result, el("strong", { text: `${file.name}: ${p.changes.length} change(s) over config version ${p.base_version ?? "–"}; ${p.placed.length} field(s) placed, ${p.not_placed.length} not placed.` }));
      const placed = el("table", { class: "table" },
        el("thead", {}, el("tr", {}, ...["LabVIEW field", "value", "→ config", "value", ""].map((h) => el("th", { text: h })))),
        el("tbody", {}, ...p.placed.map((x) => el("tr", {},
          el("td", { text: x.labview }), el("td", { class: "num", text: String(x.labview_value) }),
          el("td", { text: x.path }), el("td", { class: "num", text: `${x.value} ${x.unit}` }), el("td", { text: x.note ?? "" })))));
      const notPlaced = el("ul", {}, ...p.not_placed.map((n) => el("li", { text: `${n.labview} = ${n.labview_value}: ${n.reason}` })));
      this.report.replaceChildren(
        el("h3", { text: "Changes" }), el("div", { class: "table-wrap" }, diffTable(p.changes, this.live())),
        ...(p.contradictions?.length ? [el("h3", { text: "Contradictions" }), el("ul", { "data-testid": "labview-contradictions" }, ...p.contradictions.map((c) => el("li", { text: c })))] : []),
        el("details", {}, el("summary", { text: `Where each field went (${p.placed.length})` }), el("div", { class: "table-wrap" }, placed)),
        el("details", {}, el("summary", { text: `Not placed (${p.not_placed.length})` }), notPlaced));
      this.save.disabled = false;
    } catch (err) {
      showProblems(this.result, problemLines(err), answered(err));
    } finally {
      this.send.disabled = false;
    }
  }

  async commit() {
    if (!this.preview) return;
    showBusy(this.result, "Saving…");
    this.save.disabled = true;
    try {
      const out = await filesApi.saveLabview(this.preview.import_id);
      showOk(this.result, el("strong", { text: `Saved as config version ${out?.version?.version ?? "?"}.` }));
      this.preview = null;
      this.report.replaceChildren();
      await this.onSaved(out);
    } catch (err) {
      showProblems(this.result, problemLines(err), answered(err));
      this.save.disabled = false;
    }
  }
}
