// The Logs view's runs with their outcome (kind, duration, last stop reason, max roll,
// distance from GET /api/runs), each with "Open" (the player) and "Replay" (through the
// control cycle with the current config: a new run). The panel lists the recordings and
// splits runs from idle recordings (app.js `refreshLogs`); this adds the outcome to the
// runs' table by name.

import { el } from "./config_editor.js";
import { filesApi } from "./files_api.js";
import { fmt } from "./status.js";
import { problemLines } from "./uploads.js";

const OUTCOME_HEAD = ["kind", "last stop", "max roll", "distance", "player"];

const num = (v, d, unit) => (v == null || !Number.isFinite(v) ? "–" : `${fmt(v, d)}${unit}`);

export class RunsView {
  /** `player`: a Player; `say(text, ok)`: the view's message line; `refresh()`: relist. */
  constructor({ player, say, refresh }) {
    this.player = player;
    this.say = say;
    this.refresh = refresh;
    this.outcomes = new Map();
  }

  /** Fetch every run's outcome (GET /api/runs); false when the server cannot say. */
  async load() {
    try {
      this.answer = await filesApi.runs();
    } catch (err) {
      this.answer = null;
      this.say(`Run outcomes unavailable: ${problemLines(err).join(": ")}`);
      return false;
    }
    this.outcomes = new Map((this.answer.runs ?? []).map((r) => [r.name, r]));
    return true;
  }

  /**
   * An imported or replayed run is a run, whatever the recorder's listing says: its file
   * was not written by a Start, so the listing's "run"/"idle" mark does not apply to it.
   */
  isRun(name) {
    const kind = this.outcomes.get(name)?.kind;
    return kind === "imported" || kind === "replayed";
  }

  /** Add the outcome columns and the player's buttons to the runs' table (rows by data-name). */
  async decorate(table) {
    const answer = this.answer;
    if (!answer) return;
    const head = table.tHead?.rows?.[0];
    if (head && !head.querySelector("[data-outcome]")) {
      const last = head.lastElementChild;
      for (const h of OUTCOME_HEAD) head.insertBefore(el("th", { "data-outcome": h, text: h }), last);
    }
    for (const row of table.tBodies[0]?.rows ?? []) {
      const name = row.dataset.name;
      if (!name) { for (const c of row.cells) if (c.colSpan > 1) c.colSpan = 6 + OUTCOME_HEAD.length; continue; }
      if (row.querySelector("[data-outcome]")) continue;
      const o = this.outcomes.get(name);
      const problem = answer.problems?.[name];
      const open = el("button", { type: "button", text: "Open", "data-testid": "open-run", disabled: !o });
      open.addEventListener("click", () => this.open(name));
      const replay = el("button", { type: "button", text: "Replay", class: "quiet", disabled: !o,
        title: "Feed the recorded sensors through the control cycle with the current config (a new run)" });
      replay.addEventListener("click", () => this.replay(name, replay));
      const cells = o ? [
        el("td", { "data-outcome": "kind", text: o.kind }),
        el("td", { "data-outcome": "stop", class: "reason", text: o.last_stop_reason ?? "–" }),
        el("td", { "data-outcome": "roll", class: "num", text: num(o.max_roll_deg, 1, "°") }),
        el("td", { "data-outcome": "distance", class: "num", text: num(o.distance_m, 1, " m") }),
        el("td", { "data-outcome": "player" }, open, " ", replay),
      ] : [
        el("td", { "data-outcome": "kind", colspan: String(OUTCOME_HEAD.length - 1), class: "hint", text: problem ?? "no outcome (still recording?)" }),
        el("td", { "data-outcome": "player" }, open),
      ];
      const last = row.lastElementChild;
      for (const c of cells) row.insertBefore(c, last);
      // The panel's duration is the recorder's; an imported run's comes from its data.
      if (o && row.cells[2] && !row.cells[2].textContent) row.cells[2].textContent = `${fmt(o.duration_s, 1)} s`;
    }
  }

  async open(name) {
    this.say("");
    try {
      await this.player.open(name);
      this.player.root.scrollIntoView({ block: "start", behavior: "smooth" });
    } catch (err) {
      this.player.root.dataset.state = "error";
      this.say(`Cannot open ${name}: ${problemLines(err).join(": ")}`);
    }
  }

  async replay(name, button) {
    button.disabled = true;
    this.say(`Replaying ${name}…`, true);
    try {
      const r = await filesApi.replay(name);
      const figures = [
        r.roll_rms_deg == null ? null : `roll RMS ${fmt(r.roll_rms_deg, 2)}°`,
        r.steer_angle_correlation == null ? null : `steer correlation ${fmt(r.steer_angle_correlation, 3)}`,
        `${fmt(r.duration_s, 1)} s`,
      ].filter(Boolean).join(", ");
      this.say(`Replayed as ${r.run}: ${figures}.`, true);
      await this.refresh();
    } catch (err) {
      this.say(`Replay refused: ${problemLines(err).join(": ")}`);
    } finally {
      button.disabled = false;
    }
  }
}
