"""The panel's CPU cost (issue 14 item 8): every Chromium process the page causes, against a blank page.

The figure: CPU seconds (user + system, from /proc) of every Chromium process of this
test's browser (the browser process, GPU/compositor, network service, the renderers with
their worker threads), per second of wall time, over ``PANEL_CPU_S`` (30 s) with the
operator's panel open on the drive view (plots and map running, the 3D tab closed),
holding control (heartbeats and drive commands through its link worker) while the
simulated e-scooter runs. The baseline: the same browser with only a blank page open,
measured for ``PANEL_CPU_BASELINE_S`` (10 s) before the panel opens and again after it
closes. The panel's cost is the difference, printed with its parts (by process and by
renderer thread) and the renderer main thread alone (CDP ``Performance.getMetrics``
``TaskDuration`` in thread time). Printed, not asserted (a timing on a shared machine);
the asserts are that the panel did its work meanwhile.

``PANEL_CPU_PROFILE=out.cpuprofile`` also writes a CPU profile of the panel's main thread
over the measurement (CDP ``Profiler``; open it in Chromium's DevTools, Performance tab).
"""

from __future__ import annotations

import json
import os
import re
import time
from collections import defaultdict
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from tests.web.conftest import Console, open_panel, take_control_and_start, vehicle_state

pytestmark = pytest.mark.browser

MEASURE_S = float(os.environ.get("PANEL_CPU_S", "30"))
BASELINE_S = float(os.environ.get("PANEL_CPU_BASELINE_S", "10"))
#: The issue's goal for the panel's own cost, in % of one core.
GOAL_PERCENT = 15.0
TICK_S = 1.0 / os.sysconf("SC_CLK_TCK")


# --------------------------------------------------------------------------- /proc


def _cpu_s(stat: str) -> float:
    """utime + stime (s) from a /proc stat line (fields after the command name)."""
    fields = stat[stat.rindex(")") + 2:].split()
    return (int(fields[11]) + int(fields[12])) * TICK_S


def _role(cmdline: str) -> str:
    """browser, renderer, gpu, network, storage, audio, utility, zygote: what a Chromium process does.

    (A child rewrites its command line as one string with spaces, hence the search.)
    """
    kind = re.search(r"--type=(\S+)", cmdline)
    if kind is None:
        return "browser"
    if kind[1] == "gpu-process":
        return "gpu"
    if kind[1] == "utility":
        sub = re.search(r"--utility-sub-type=(\w+)", cmdline)
        return sub[1] if sub else "utility"
    return kind[1]


def _thread_kind(comm: str, main: bool) -> str:
    """A renderer thread by its name: main, compositor, worker, io, pool, other."""
    if main:
        return "main"
    if comm.startswith("Compositor"):
        return "compositor"
    if "Worker" in comm:
        return "worker"
    if "IOThread" in comm or comm.startswith("Chrome_ChildIOT"):
        return "io"
    if comm.startswith("ThreadPool"):
        return "pool"
    return "other"


@dataclass(frozen=True)
class Snapshot:
    """CPU seconds of every Chromium process under this test process at one instant."""

    t: float
    process_s: Mapping[int, float]
    role: Mapping[int, str]
    renderer_threads_s: Mapping[tuple[int, str], float]  # (pid, thread kind) -> s

    def since(self, before: Snapshot, only: set[int] | None = None) -> dict[str, float]:
        """CPU use between ``before`` and this, in % of one core, by role (and ``total``),
        and by renderer thread kind (``renderer:main``...); ``only`` limits it to some pids."""
        wall = self.t - before.t
        out: dict[str, float] = defaultdict(float)
        for pid, s in self.process_s.items():
            if only is not None and pid not in only:
                continue
            used = 100 * (s - before.process_s.get(pid, 0.0)) / wall
            out[self.role[pid]] += used
            out["total"] += used
        for (pid, kind), s in self.renderer_threads_s.items():
            if only is None or pid in only:
                out[f"renderer:{kind}"] += 100 * (s - before.renderer_threads_s.get((pid, kind), 0.0)) / wall
        return dict(out)


def snapshot() -> Snapshot:
    parent: dict[int, int] = {}
    chromium: dict[int, str] = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
        except OSError:
            continue
        pid = int(entry.name)
        parent[pid] = int(stat[stat.rindex(")") + 2:].split()[1])
        if "chrom" in stat[stat.index("(") + 1:stat.rindex(")")]:
            chromium[pid] = stat
    me = os.getpid()

    def ours(pid: int) -> bool:
        while pid > 1:
            if pid == me:
                return True
            pid = parent.get(pid, 1)
        return False

    process_s: dict[int, float] = {}
    role: dict[int, str] = {}
    threads: dict[tuple[int, str], float] = defaultdict(float)
    for pid, stat in chromium.items():
        if not ours(pid):
            continue
        try:
            cmdline = Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace").replace("\0", " ")
        except OSError:
            continue
        process_s[pid] = _cpu_s(stat)
        role[pid] = _role(cmdline)
        if role[pid] != "renderer":
            continue
        for task in Path(f"/proc/{pid}/task").iterdir():
            try:
                tstat = (task / "stat").read_text()
                comm = (task / "comm").read_text().strip()
            except OSError:
                continue
            threads[(pid, _thread_kind(comm, int(task.name) == pid))] += _cpu_s(tstat)
    return Snapshot(time.monotonic(), process_s, role, dict(threads))


def parts(use: Mapping[str, float], prefix: str = "") -> str:
    keys = sorted((k for k in use if k != "total" and k.startswith(prefix) and (prefix or ":" not in k)),
                  key=lambda k: -use[k])
    return ", ".join(f"{k.removeprefix(prefix)} {use[k]:.1f}" for k in keys if abs(use[k]) >= 0.05)


# --------------------------------------------------------------------------- the measurement


def measure_blank(seconds: float) -> dict[str, float]:
    """The browser with its blank page only (the caller keeps one open)."""
    a = snapshot()
    time.sleep(seconds)
    return snapshot().since(a)


def test_panel_cpu_with_plots_running_and_the_3d_tab_closed(browser: Any, console: Console) -> None:
    blank_context = browser.new_context()
    blank = blank_context.new_page()
    blank.goto("about:blank")
    time.sleep(2.0)  # the browser's start-up work is done
    before = measure_blank(BASELINE_S)
    known = set(snapshot().process_s)

    context, page = open_panel(browser, console)
    try:
        take_control_and_start(page, console)
        assert page.evaluate("location.hash || '#drive'") == "#drive"
        assert page.locator("#view-scene").is_hidden() and page.locator("#view-drive").is_visible()
        cdp = page.context.new_cdp_session(page)
        cdp.send("Performance.enable", {"timeDomain": "threadTicks"})
        profile_to = os.environ.get("PANEL_CPU_PROFILE")
        if profile_to:
            cdp.send("Profiler.enable")
            cdp.send("Profiler.start")

        def metrics() -> dict[str, float]:
            return {m["name"]: m["value"] for m in cdp.send("Performance.getMetrics")["metrics"]}

        def counters() -> dict[str, int]:
            counts: dict[str, int] = page.evaluate(
                """({ frames: window.__scooterdeck.telemetryFrames,
                      roll: Number(document.querySelector('[data-testid=plot-roll]').dataset.points),
                      map: Number(document.getElementById('map').dataset.points) })"""
            )
            return counts

        time.sleep(2.0)  # past the run's first second (reference reloads, first fixes)
        state0 = vehicle_state(page)
        c0, m0, s0 = counters(), metrics(), snapshot()
        time.sleep(MEASURE_S)
        s1, m1, c1 = snapshot(), metrics(), counters()
        state1 = vehicle_state(page)
        if profile_to:
            Path(profile_to).write_text(json.dumps(cdp.send("Profiler.stop")["profile"]))
        errors = list(page.errors)
    finally:
        context.close()
    after = measure_blank(BASELINE_S)
    blank_context.close()

    wall = s1.t - s0.t
    panel = s1.since(s0)
    own = s1.since(s0, only=set(s1.process_s) - known)  # the panel's renderer(s): new since the baseline
    base = {k: (before.get(k, 0.0) + after.get(k, 0.0)) / 2 for k in set(before) | set(after)}
    cost = {k: panel.get(k, 0.0) - base.get(k, 0.0) for k in set(panel) | set(base)}

    def per_s(name: str) -> float:
        return 100 * (m1[name] - m0[name]) / wall

    load = os.getloadavg()[0]
    print(f"\n[cpu] baseline, a blank page in the same browser: {base.get('total', 0):.1f} % of one core "
          f"(before {before.get('total', 0):.1f}, after {after.get('total', 0):.1f}; {parts(base)})")
    print(f"[cpu] panel on the drive view, plots and map running, 3D tab closed, holding control, "
          f"e-scooter {state0} -> {state1}, over {wall:.0f} s (load average {load:.1f} on {os.cpu_count()} cores):")
    print(f"[cpu]   every chromium process: {panel.get('total', 0):.1f} % of one core ({parts(panel)})")
    print(f"[cpu]   the panel's cost (minus the baseline): {cost.get('total', 0):.1f} % of one core "
          f"({parts(cost)}); goal < {GOAL_PERCENT:g} %")
    print(f"[cpu]   the panel's renderer by thread: {parts(own, 'renderer:')}")
    print(f"[cpu]   renderer main thread (CDP TaskDuration): {per_s('TaskDuration'):.1f} % of one core "
          f"(script {per_s('ScriptDuration'):.1f}, layout {per_s('LayoutDuration'):.1f}, "
          f"style {per_s('RecalcStyleDuration'):.1f}); {c1['frames'] - c0['frames']} telemetry messages, "
          f"{(c1['frames'] - c0['frames']) / wall:.0f}/s")

    # The panel did its work over the measurement: telemetry came, the plots and the map grew.
    assert state0 == "RUNNING", f"the run was not running when the measurement began ({state0})"
    assert c1["frames"] - c0["frames"] > 5 * wall, (c0, c1)
    assert c1["roll"] > c0["roll"] and c1["map"] > c0["map"], (c0, c1)
    assert m1["TaskDuration"] > m0["TaskDuration"]
    assert own.get("renderer", 0.0) > 0, "the panel's renderer was not found among the new processes"
    assert not errors, errors
