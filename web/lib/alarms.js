// Audible alarms (Web Audio): one clear tone pattern per class, muted per session.
//
// e-stop: a fast high-low siren; link loss: three low beeps; fault: a long falling tone;
// catch: a rising double chirp repeated while the prompt stands. Browsers let a page make
// sound only after a user gesture: the first click or key on the page unlocks it.
//
// Between alarms the audio context is suspended: a running context renders silence on an
// audio thread (and in the browser's audio service) all the time, which cost the panel
// about 1 % of a core. A page once unlocked may resume it without a new gesture.

const MUTE_KEY = "scooterdeck.muted";

/** [frequency Hz, duration s, gap s] steps of each class. */
export const PATTERNS = {
  estop: [[1200, 0.18, 0.02], [700, 0.18, 0.02], [1200, 0.18, 0.02], [700, 0.18, 0]],
  link: [[440, 0.15, 0.1], [440, 0.15, 0.1], [440, 0.15, 0]],
  fault: [[900, 0.7, 0]],
  catch: [[600, 0.12, 0.05], [1000, 0.2, 0.25], [600, 0.12, 0.05], [1000, 0.2, 0]],
};

export class Alarms {
  constructor() {
    this.ctx = null;
    this.quietTimer = null;
    this.played = []; // [class, time] for tests and the events view
    try { this.muted = sessionStorage.getItem(MUTE_KEY) === "1"; } catch { this.muted = false; }
    const unlock = () => { this.audio(); };
    window.addEventListener("pointerdown", unlock, { once: true, capture: true });
    window.addEventListener("keydown", unlock, { once: true, capture: true });
  }

  audio() {
    if (this.ctx) return this.ctx;
    const AC = window.AudioContext || window.webkitAudioContext;
    if (!AC) return null;
    try { this.ctx = new AC(); } catch { this.ctx = null; }
    this.quietAfter(0.5);
    return this.ctx;
  }

  /** Suspend the context `s` seconds from now unless another alarm plays meanwhile. */
  quietAfter(s) {
    clearTimeout(this.quietTimer);
    this.quietTimer = setTimeout(() => { this.ctx?.suspend().catch(() => {}); }, s * 1000);
  }

  setMuted(m) {
    this.muted = !!m;
    try { sessionStorage.setItem(MUTE_KEY, this.muted ? "1" : "0"); } catch { /* storage disabled */ }
  }

  /** Sound one class's pattern (unless muted); returns the seconds it lasts. */
  play(kind) {
    const steps = PATTERNS[kind];
    if (!steps) return 0;
    // The same alarm from two sources (the button and the state it latched) sounds once.
    const last = this.played.filter(([k]) => k === kind).pop();
    if (last && performance.now() - last[1] < 1500) return 0;
    this.played.push([kind, performance.now()]);
    if (this.played.length > 50) this.played.shift();
    if (this.muted) return 0;
    const ctx = this.audio();
    if (!ctx) return 0;
    if (ctx.state === "suspended") ctx.resume().catch(() => {});
    let t = ctx.currentTime + 0.02;
    for (const [f, d, gap] of steps) {
      const osc = ctx.createOscillator();
      const gain = ctx.createGain();
      osc.type = kind === "fault" ? "sawtooth" : "square";
      osc.frequency.setValueAtTime(f, t);
      if (kind === "fault") osc.frequency.linearRampToValueAtTime(f / 2, t + d);
      gain.gain.setValueAtTime(0.0001, t);
      gain.gain.exponentialRampToValueAtTime(0.25, t + 0.01);
      gain.gain.exponentialRampToValueAtTime(0.0001, t + d);
      osc.connect(gain).connect(ctx.destination);
      osc.start(t);
      osc.stop(t + d + 0.02);
      t += d + gap;
    }
    const lasts = t - ctx.currentTime;
    this.quietAfter(lasts + 0.5);
    return lasts;
  }
}
