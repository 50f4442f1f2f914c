"""The panel's CPU cost (issue 14 item 8): every Chromium process the page causes, against a blank page.

The figure: CPU seconds (user + system, from /proc) of every process of a Chromium of its
own (the browser process, GPU/compositor, network service, the renderer with the link
worker's thread), per second of wall time, over ``PANEL_CPU_S`` (30 s) with the operator's
panel on the drive view (plots and map running, the 3D tab closed), holding control
(heartbeats and drive commands through its link worker) while the simulated e-scooter
runs. The baseline: the same browser showing a blank page, for ``PANEL_CPU_BASELINE_S``
(10 s) before the panel opens and again after it closes, each once the browser has
settled; the quieter of the two counts. The panel's cost is the difference, printed with
its parts (by process and by renderer thread), and the renderer main thread alone (/proc,
and CDP ``Performance.getMetrics`` ``TaskDuration`` in thread time).

This Chromium is not Playwright's: Playwright's instrumentation (every websocket frame and
request reported over the DevTools protocol) costs the renderer and the browser process
more than some of what is measured. Here one bare DevTools connection clicks like the
operator (mouse events at the buttons) and reads the page's counters; it enables no domain
but ``Performance``, so nothing streams over it meanwhile.

Printed, not asserted (a timing on a shared machine); the asserts are that the panel did
its work meanwhile: telemetry came, the plots and the map grew, the run kept running.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import os
import re
import subprocess
import time
from collections import defaultdict
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from tests.proctools import proc_stats
from tests.web.conftest import CHROMIUM, CHROMIUM_FLAGS, DESK, Console, calibrate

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
    for pid, stat in proc_stats().items():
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


# --------------------------------------------------------------------------- a bare Chromium


class Cdp:
    """One DevTools protocol connection to a page: commands and their answers, events ignored."""

    def __init__(self, ws_url: str) -> None:
        from websockets.sync.client import connect

        self.ws = connect(ws_url, max_size=None, open_timeout=20)
        self.ids = itertools.count(1)

    def send(self, method: str, params: dict[str, Any] | None = None, timeout_s: float = 30.0) -> dict[str, Any]:
        n = next(self.ids)
        self.ws.send(json.dumps({"id": n, "method": method, "params": params or {}}))
        deadline = time.monotonic() + timeout_s
        while True:
            reply = json.loads(self.ws.recv(timeout=max(0.1, deadline - time.monotonic())))
            if reply.get("id") != n:
                continue  # an event
            if "error" in reply:
                raise AssertionError(f"{method}: {reply['error']}")
            result: dict[str, Any] = reply["result"]
            return result

    def evaluate(self, expression: str) -> Any:
        out = self.send("Runtime.evaluate", {"expression": expression, "returnByValue": True, "awaitPromise": True})
        if "exceptionDetails" in out:
            raise AssertionError(f"{expression[:80]}: {out['exceptionDetails']}")
        return out["result"].get("value")

    def wait_for(self, expression: str, timeout_s: float = 20.0, what: str = "") -> Any:
        deadline = time.monotonic() + timeout_s
        while True:
            value = self.evaluate(expression)
            if value:
                return value
            if time.monotonic() > deadline:
                raise AssertionError(f"not within {timeout_s} s: {what or expression}")
            time.sleep(0.2)

    def click(self, selector: str) -> None:
        """Press and release the mouse on an element, as the operator does (the mouse stays there)."""
        box = self.evaluate(f"(() => {{ const b = document.querySelector({json.dumps(selector)})"
                            ".getBoundingClientRect(); return [b.left + b.width / 2, b.top + b.height / 2]; })()")
        for kind in ("mouseMoved", "mousePressed", "mouseReleased"):
            self.send("Input.dispatchMouseEvent", {"type": kind, "x": box[0], "y": box[1], "button": "left",
                                                   "clickCount": 0 if kind == "mouseMoved" else 1})

    def navigate(self, url: str) -> None:
        self.send("Page.navigate", {"url": url})

    def close(self) -> None:
        self.ws.close()


@contextlib.contextmanager
def bare_chromium(profile: Path) -> Iterator[Cdp]:
    """Debian's chromium with the tests' flags at the desk's size, showing about:blank; its page's connection."""
    import httpx

    profile.mkdir(parents=True, exist_ok=True)
    proc = subprocess.Popen(
        [str(CHROMIUM), *CHROMIUM_FLAGS, f"--user-data-dir={profile}", "--remote-debugging-port=0",
         f"--window-size={DESK['width']},{DESK['height']}", "about:blank"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )
    cdp: Cdp | None = None
    try:
        port_file = profile / "DevToolsActivePort"
        deadline = time.monotonic() + 30
        while not (port_file.exists() and port_file.read_text().strip()):
            assert proc.poll() is None, f"chromium exited with {proc.returncode}"
            assert time.monotonic() < deadline, "chromium did not open its DevTools port"
            time.sleep(0.1)
        port = int(port_file.read_text().split()[0])
        pages = [t for t in httpx.get(f"http://127.0.0.1:{port}/json/list", timeout=10).json() if t["type"] == "page"]
        cdp = Cdp(pages[0]["webSocketDebuggerUrl"])
        yield cdp
    finally:
        if cdp is not None:
            cdp.close()
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=5)


# --------------------------------------------------------------------------- the measurement


def take_control(cdp: Cdp) -> None:
    """Click "Take control" until the panel holds it (the page may still move its layout
    just after it is ready, and a click on where the button was is lost)."""
    held = "window.__scooterdeck.haveControl && window.__scooterdeck.controlAttached"
    for _ in range(3):
        cdp.wait_for("!document.getElementById('take-control').disabled", what="Take control stayed disabled")
        cdp.click("#take-control")
        with contextlib.suppress(AssertionError):
            cdp.wait_for(held, timeout_s=8.0)
            return
    refusal = cdp.evaluate("document.getElementById('refusal').textContent")
    raise AssertionError(f"the panel did not take control: {refusal!r}")


def measure_blank(seconds: float) -> dict[str, float]:
    """The browser on its blank page, once it has settled (its start-up, or the panel's
    teardown, done: a second under 2 % of a core, or 15 s)."""
    deadline = time.monotonic() + 15
    while time.monotonic() < deadline:
        a = snapshot()
        time.sleep(1.0)
        if snapshot().since(a).get("total", 0.0) < 2.0:
            break
    a = snapshot()
    time.sleep(seconds)
    return snapshot().since(a)


COUNTERS = """({ frames: window.__scooterdeck.telemetryFrames,
  roll: Number(document.querySelector('[data-testid=plot-roll]').dataset.points),
  map: Number(document.getElementById('map').dataset.points),
  state: document.getElementById('vehicle-state').textContent,
  view: location.hash || '#drive', sceneHidden: document.getElementById('view-scene').hidden,
  errors: window.__errors ?? [], loadError: document.getElementById('load-error').textContent })"""


def test_panel_cpu_with_plots_running_and_the_3d_tab_closed(tmp_path: Path, console: Console) -> None:
    if not CHROMIUM.exists():
        pytest.skip(f"{CHROMIUM} is absent: install Debian's chromium (make browser) to run the browser tests")
    with bare_chromium(tmp_path / "profile") as cdp:
        before = measure_blank(BASELINE_S)

        # the desk's viewport, as the other tests' (a headless window's size includes its frame)
        cdp.send("Emulation.setDeviceMetricsOverride",
                 {"width": DESK["width"], "height": DESK["height"], "deviceScaleFactor": 1, "mobile": False})
        cdp.navigate(console.login_url)
        cdp.wait_for("document.body?.dataset.ready === 'true'", what="the panel did not load")
        cdp.evaluate("window.__errors = []; addEventListener('error', (e) => window.__errors.push(String(e.message)))")
        take_control(cdp)
        calibrate(console)
        cdp.wait_for("!document.getElementById('start-run').disabled", what="Start stayed blocked")
        cdp.click("#start-run")
        cdp.wait_for("document.getElementById('vehicle-state').textContent === 'RUNNING'", what="not RUNNING")
        cdp.send("Performance.enable", {"timeDomain": "threadTicks"})
        profile_to = os.environ.get("PANEL_CPU_PROFILE")
        if profile_to:
            cdp.send("Profiler.enable")
            cdp.send("Profiler.start")

        def metrics() -> dict[str, float]:
            return {m["name"]: m["value"] for m in cdp.send("Performance.getMetrics")["metrics"]}

        time.sleep(2.0)  # past the run's first second (reference reloads, first fixes)
        c0, m0, s0 = cdp.evaluate(COUNTERS), metrics(), snapshot()
        time.sleep(MEASURE_S)
        s1, m1, c1 = snapshot(), metrics(), cdp.evaluate(COUNTERS)
        if profile_to:
            Path(profile_to).write_text(json.dumps(cdp.send("Profiler.stop")["profile"]))
        with console.api() as c:
            holder = c.get("/api/status").json()["control"]

        cdp.navigate("about:blank")
        after = measure_blank(BASELINE_S)

    wall = s1.t - s0.t
    panel = s1.since(s0)
    # the quieter of the two blank stretches: what is left is the panel's (never flattered by a busy baseline)
    base = min(before, after, key=lambda b: b.get("total", 0.0))
    cost = {k: panel.get(k, 0.0) - base.get(k, 0.0) for k in set(panel) | set(base)}

    def per_s(name: str) -> float:
        return 100 * (m1[name] - m0[name]) / wall

    load = os.getloadavg()[0]
    print(f"\n[cpu] baseline, the same browser on a blank page: {base.get('total', 0):.1f} % of one core "
          f"(the quieter of before {before.get('total', 0):.1f} and after {after.get('total', 0):.1f}; {parts(base)})")
    print(f"[cpu] the panel on the drive view, plots and map running, 3D tab closed, holding control, "
          f"e-scooter {c0['state']} -> {c1['state']}, {wall:.0f} s "
          f"(load average {load:.1f} on {os.cpu_count()} cores):")
    print(f"[cpu]   every chromium process: {panel.get('total', 0):.1f} % of one core ({parts(panel)})")
    print(f"[cpu]   THE PANEL'S COST, minus the baseline: {cost.get('total', 0):.1f} % of one core "
          f"({parts(cost)}); goal < {GOAL_PERCENT:g} %")
    print(f"[cpu]   its renderer by thread: {parts(cost, 'renderer:')}")
    print(f"[cpu]   renderer main thread (CDP TaskDuration): {per_s('TaskDuration'):.1f} % of one core "
          f"(script {per_s('ScriptDuration'):.1f}, layout {per_s('LayoutDuration'):.1f}, "
          f"style {per_s('RecalcStyleDuration'):.1f}); {(c1['frames'] - c0['frames']) / wall:.0f} telemetry messages/s")

    # The panel did its work over the measurement: telemetry came, the plots and the map grew.
    assert c0["view"] == "#drive" and c0["sceneHidden"], c0
    assert c0["state"] == "RUNNING", f"the run was not running when the measurement began: {c0}"
    assert c1["frames"] - c0["frames"] > 5 * wall, (c0, c1)
    assert c1["roll"] > c0["roll"] and c1["map"] > c0["map"], (c0, c1)
    assert m1["TaskDuration"] > m0["TaskDuration"]
    assert holder["holder"] and holder["link"], f"the panel did not hold control to the end: {holder}"
    assert not c1["errors"] and not c1["loadError"], c1
