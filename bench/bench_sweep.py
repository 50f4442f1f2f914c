"""A 36-speed sweep's wall time on this machine's cores (full cycle), against one run alone, and --ideal.

The baseline, measured in the same run: one full-cycle 20 s scenario run alone in this
process. A full-cycle sweep is 2 x 36 such runs (pushed and twin), so with P processes the
ideal wall time is 72 / P baselines; the ratio printed is the sweep's wall time over that
(1.0: perfect spreading; above it: process start-up, imports, an uneven last batch, and
whatever else the machine runs). The goal of the sweep: under a minute on 2 cores.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

from core.closedloop import run_closed_loop
from core.config import load_config
from core.sweep import default_workers, min_stable_speed, sweep

CONFIGS = Path(__file__).parents[1] / "configs"
SPEEDS = [round(1.0 + 0.2 * k, 3) for k in range(36)]  # 1 to 8 m/s
DURATION_S = 20.0


def main() -> None:
    workers = default_workers()
    print(f"machine: {os.cpu_count()} cores, {workers} usable, load average {os.getloadavg()[0]:.1f} when started")
    for name in ("escooter", "bicycle-red"):
        cfg = load_config(CONFIGS / f"{name}.yaml")
        run_closed_loop(cfg, duration_s=0.5, speed_m_s=3.0)  # imports, the path LQR schedule
        t0 = time.perf_counter()
        run_closed_loop(cfg, duration_s=DURATION_S, speed_m_s=3.0, initial_roll_deg=2.0)
        one = time.perf_counter() - t0
        t0 = time.perf_counter()
        out = sweep(cfg, SPEEDS, duration_s=DURATION_S)
        wall = time.perf_counter() - t0
        ideal_wall = 2 * len(SPEEDS) * one / workers
        verdict = "meets" if wall < 60 else "MISSES"
        print(f"{name}: one {DURATION_S:g} s run alone {one:.2f} s")
        print(
            f"   sweep speed 1-8 m/s, 36 speeds x 2 runs, full cycle, {workers} processes: {wall:.1f} s wall "
            f"(ratio {wall / ideal_wall:.2f} to 72 runs / {workers}; goal < 60 s: {verdict}; "
            f"minimum stable speed {min_stable_speed(out)} m/s)"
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
