"""A 36-speed sweep's wall time on this machine's cores (full cycle), against one run alone, and --ideal.

The sweep is timed as a user runs it: the whole ``scooterdeck sweep speed --from 1 --to 8
--step 0.2`` command in a fresh process (start-up, imports, the pool, the tqdm-less JSON
output). Baselines measured in the same run: (a) one full-cycle 20 s scenario run alone
in this process, warm; a sweep is 2 x 36 such runs (pushed and twin), so with P processes
the ideal wall time is 72 / P baselines (less where runs fall early); (b) the start-up
alone: a fresh process that imports the full cycle and warms it (``core.sweep.warm_up``),
what the command spends before its first run. The ratio printed is the command's time
less (b) over 72 / P x (a): 1.0 is perfect spreading; below it, runs that fell ended
early; above it, pool overhead, an uneven last batch and whatever else the machine runs.
The goal: the whole command under a minute on 2 cores.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

from core.closedloop import run_closed_loop
from core.config import load_config
from core.sweep import default_workers, min_stable_speed, sweep

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "configs"
SPEEDS = [round(1.0 + 0.2 * k, 3) for k in range(36)]  # 1 to 8 m/s
DURATION_S = 20.0
STARTUP = (
    "from pathlib import Path; from core.config import load_config; from core.sweep import FullRun, "
    "sweep_scenarios, warm_up; c = load_config(Path({path!r})); "
    "warm_up(FullRun(c, sweep_scenarios(c, [8.0], None, None)[0], True, 2.0, 20.0, None))"
)


def _command(*args: str) -> tuple[float, str]:
    """(wall s, stdout) of a fresh Python process running this tree's code."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    t0 = time.perf_counter()
    out = subprocess.run([sys.executable, *args], cwd=ROOT, env=env, check=True, capture_output=True, text=True)
    return time.perf_counter() - t0, out.stdout


def main() -> None:
    workers = default_workers()
    print(f"machine: {os.cpu_count()} cores, {workers} usable, load average {os.getloadavg()[0]:.1f} when started")
    for name in ("escooter", "bicycle-red"):
        path = CONFIGS / f"{name}.yaml"
        cfg = load_config(path)
        run_closed_loop(cfg, duration_s=0.5, speed_m_s=3.0)  # imports, the path LQR schedule
        t0 = time.perf_counter()
        run_closed_loop(cfg, duration_s=DURATION_S, speed_m_s=3.0, initial_roll_deg=2.0)
        one = time.perf_counter() - t0
        startup, _ = _command("-c", STARTUP.format(path=str(path)))
        wall, stdout = _command(
            "-m", "scooterdeck.cli", "sweep", "speed", "--config", str(path), "--from", "1", "--to", "8",
            "--step", "0.2", "--duration", f"{DURATION_S:g}", "--json",
        )
        vmin = json.loads(stdout)["min_stable_speed_m_s"]
        ideal_wall = 2 * len(SPEEDS) * one / workers
        verdict = "meets" if wall < 60 else "MISSES"
        print(f"{name}: one {DURATION_S:g} s run alone {one:.2f} s; a fresh process's start-up and warm-up "
              f"{startup:.2f} s")
        print(
            f"   scooterdeck sweep speed 1-8 m/s, 36 speeds x 2 runs, full cycle, {workers} processes, the whole "
            f"command: {wall:.1f} s wall (goal < 60 s: {verdict}; less start-up, ratio "
            f"{(wall - startup) / ideal_wall:.2f} to 72 runs / {workers}; minimum stable speed {vmin} m/s)"
        )
        t0 = time.perf_counter()
        out = sweep(cfg, SPEEDS, duration_s=DURATION_S, ideal=True)
        wall = time.perf_counter() - t0
        print(
            f"   the same --ideal (true-state batch, one process): {wall:.1f} s wall "
            f"(ratio {wall / one:.2f} to one full-cycle run; minimum stable speed {min_stable_speed(out)} m/s)",
            flush=True,
        )


if __name__ == "__main__":
    main()
