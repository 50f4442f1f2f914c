"""A day on the proving ground, end to end: a real browser on the real ``scooterdeck serve``.

Three checks of issues 12, 14 and 15 on the simulated e-scooter:

1. Stop ends upright through the catch: take control, calibrate, start, press Stop; the
   banner prompts "catch the scooter" and the "catch" alarm sounds; the operator confirms
   in the panel, the state ends READY and the simulator's truth is not fallen.
2. A low battery (``simulation.battery_v`` / ``battery_drain_v_s``) reads LOW in the status
   strip; once it drains below the cut-off end the run stops with "battery", which the
   banner shows as the first cause and the run's MCAP holds.
3. The browser heartbeat under a CPU load (a busy process on each core, bounded): the
   operator-link trips per hour are printed (a figure, not a timing pass/fail); the test
   fails only on a trip in a stretch where the loop itself was not starved.

Screenshots go to tests/web/artifacts/ (``day-*.png``).
"""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import yaml

from tests.web.conftest import Console, _test_config, calibrate, expect, free_port, open_panel, take_control_and_start
from tests.web.conftest import strip_figure as figure
from tests.web.conftest import vehicle_state as state

pytestmark = pytest.mark.browser

def custom_console(tmp_path_factory: pytest.TempPathFactory, edit: Any) -> Iterator[Console]:
    """A console on the e-scooter's test config as ``edit(data)`` changes it."""
    path = _test_config(tmp_path_factory.mktemp("day-config"))
    data = yaml.safe_load(path.read_text(encoding="utf-8"))
    edit(data)
    path.write_text(yaml.safe_dump(data, sort_keys=False), encoding="utf-8")
    con = Console(port=free_port(), data_dir=tmp_path_factory.mktemp("day-data"), config=path)
    try:
        con.start()
        yield con
    finally:
        con.stop()


# --------------------------------------------------------------------------- 1. stop with catch


def test_stop_on_the_escooter_ends_upright_through_the_catch(browser: Any, console: Console, artifacts: Path) -> None:
    context, page = open_panel(browser, console)
    try:
        take_control_and_start(page, console)
        # run up past the release speed (the simulated person lets go at 2 m/s)
        deadline = time.monotonic() + 20
        while True:
            truth = page.evaluate("window.__scooterdeck.samples.truth")
            if truth and truth.get("speed_m_s", 0) > 2.2:
                break
            reason = page.get_by_test_id("stop-reason").inner_text()
            assert state(page) == "RUNNING", f"the run ended before the stop: {reason}"
            assert time.monotonic() < deadline, f"the scooter did not get going: {truth}"
            time.sleep(0.3)
        page.click("#stop-run")
        prompt = page.get_by_test_id("catch-prompt")
        expect(prompt).to_be_visible(timeout=20000)
        assert "CATCH THE SCOOTER" in prompt.inner_text()
        assert state(page) == "STOPPING"
        played = page.evaluate("window.__scooterdeck.alarms.played.map(([k]) => k)")
        assert "catch" in played, played
        assert page.evaluate("window.__scooterdeck.samples.supervisor.awaiting_catch") is True
        page.screenshot(path=str(artifacts / "day-catch-prompt.png"))
        truth = page.evaluate("window.__scooterdeck.samples.truth")
        assert not truth["fallen"], truth
        page.click("#catch-confirm")
        expect(page.get_by_test_id("vehicle-state")).to_have_text("READY", timeout=15000)
        expect(prompt).to_be_hidden()
        time.sleep(1.0)  # held upright: still standing a second later
        truth = page.evaluate("window.__scooterdeck.samples.truth")
        assert not truth["fallen"], truth
        assert abs(truth["roll_rad"]) < 0.2, truth
        with console.api() as c:
            st = c.get("/api/status").json()
            events = c.get("/api/events").json()
        assert st["state"] == "READY", st
        reasons = [e["reason"] for e in (events["events"] if isinstance(events, dict) else events)]
        assert any("caught by the operator" in r for r in reasons), reasons
        page.screenshot(path=str(artifacts / "day-caught-ready.png"))
        assert not page.errors, page.errors
    finally:
        context.close()


# --------------------------------------------------------------------------- 2. low battery

#: Resting voltage and drain: between the e-scooter's cut-off start (34 V) and end (30 V)
#: for the first ~40 s of simulation, then below the end.
LOW_BATTERY_V = 32.0
DRAIN_V_S = 0.05


@pytest.fixture(scope="module")
def low_battery_console(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Console]:
    def edit(data: dict[str, Any]) -> None:
        data.setdefault("simulation", {}).update({"battery_v": LOW_BATTERY_V, "battery_drain_v_s": DRAIN_V_S})

    yield from custom_console(tmp_path_factory, edit)


def test_low_battery_reads_low_then_stops_the_run_with_battery(
    browser: Any, low_battery_console: Console, artifacts: Path
) -> None:
    from mcap.reader import make_reader

    con = low_battery_console
    context, page = open_panel(browser, con)
    try:
        expect(page.locator('#strip .fig[data-fig="battery"]')).to_have_attribute("data-level", "warn", timeout=10000)
        fig = figure(page, "battery")
        assert fig["word"] == "LOW", fig
        volts = float(fig["value"].split(" V")[0].replace("−", "-"))
        assert 30.0 < volts < 34.0, fig
        page.screenshot(path=str(artifacts / "day-battery-low.png"))
        take_control_and_start(page, con)
        # the pack drains below the cut-off end: the supervisor stops the run with "battery"
        expect(page.get_by_test_id("stop-reason")).to_contain_text("battery", timeout=90000)
        cause = page.get_by_test_id("stop-reason").inner_text()
        assert cause.startswith("battery"), cause
        fig = figure(page, "battery")
        assert fig["word"] == "EMPTY" and fig["level"] == "bad", fig
        page.screenshot(path=str(artifacts / "day-battery-stop.png"))
        with con.api() as c:
            st = c.get("/api/status").json()
        assert (st["first_cause"] or "").startswith("battery"), st
        # the battery stop is a controlled stop: it ends through the catch like any other
        expect(page.get_by_test_id("catch-prompt")).to_be_visible(timeout=20000)
        page.click("#catch-confirm")
        expect(page.get_by_test_id("vehicle-state")).to_have_text("READY", timeout=15000)
        assert page.get_by_test_id("stop-reason").inner_text().startswith("battery")
    finally:
        context.close()
    # the recording closes with the console (as Ctrl-C does); read the runs back
    con.stop()
    found: list[str] = []
    files = sorted(con.data_dir.rglob("*.mcap"))
    assert files, f"no recording in {con.data_dir}"
    for path in files:
        with path.open("rb") as f:
            for _schema, _channel, message in make_reader(f).iter_messages(topics=["/supervisor/events"]):
                event = json.loads(message.data)
                if event["source"] == "monitor:battery" and event["state"] == "STOPPING":
                    found.append(f"{path.name}: {event['reason']}")
    assert found, f"no battery stop in {[p.name for p in files]}"
    print(f"\n[day] battery stop recorded: {found[0]}")


# --------------------------------------------------------------------------- 3. heartbeat under load

LOAD_S = float(os.environ.get("DAY_HEARTBEAT_LOAD_S", "180"))
#: The loop counts as starved in a telemetry period whose worst lateness passes this share
#: of the heartbeat timeout: a trip then is the loop's, not the browser's.
STARVED_SHARE = 0.5


def _burner(seconds: float) -> subprocess.Popen[bytes]:
    """A busy process for ``seconds`` (its own interpreter: nothing of this module to import)."""
    code = f"import time\nend = time.monotonic() + {seconds!r}\nwhile time.monotonic() < end:\n    pass\n"
    return subprocess.Popen([sys.executable, "-c", code])


#: The browser's share of the CPU in this test: "raised" (the default) gives the test's
#: chromium session (Playwright starts it in a session of its own, so an autogroup of its
#: own) the autogroup nice level BROWSER_GROUP_NICE, so that the busy processes do not take
#: its CPU: on the field the browser runs on another machine, not among the vehicle
#: computer's neighbours. "normal" leaves it among them (it then misses its own send times;
#: the test prints its send gaps beside the server's receive gaps). Not real-time: a browser
#: drawing the 3D view in software at a real-time level used up the kernel's real-time
#: budget (95 % of each CPU), and the throttling stalled the loop and the server with it.
BROWSER_PRIORITY = os.environ.get("DAY_BROWSER_PRIORITY", "raised")
BROWSER_GROUP_NICE = -10


def _descendants(root: int) -> list[int]:
    children: dict[int, list[int]] = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                ppid = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            children.setdefault(ppid, []).append(int(entry.name))
    out, todo = [], [root]
    while todo:
        pid = todo.pop()
        for child in children.get(pid, []):
            out.append(child)
            todo.append(child)
    return out


def raise_browser(level: str) -> str:
    """This test's chromium session at ``level`` ("raised" or "normal"); says what it did."""
    if level == "normal":
        return "browser priority: normal (among the busy processes)"
    groups = set()
    for pid in _descendants(os.getpid()):
        with contextlib.suppress(OSError):
            if "chromium" in os.readlink(f"/proc/{pid}/exe"):
                groups.add((pid, Path(f"/proc/{pid}/autogroup").read_text().split()[0]))
    own = Path("/proc/self/autogroup").read_text().split()[0] if Path("/proc/self/autogroup").exists() else None
    if not groups:
        return "browser priority: normal (no chromium process found)"
    if any(group == own for _, group in groups):
        return "browser priority: normal (chromium shares this test's autogroup, and so the burners')"
    try:
        for pid, _ in {group: (pid, group) for pid, group in groups}.values():
            Path(f"/proc/{pid}/autogroup").write_text(str(BROWSER_GROUP_NICE))
    except OSError as exc:
        return f"browser priority: normal (autogroup nice {BROWSER_GROUP_NICE} refused: {exc.strerror})"
    return (f"browser priority: autogroup nice {BROWSER_GROUP_NICE} ({len(groups)} chromium processes; "
            "the field's browser is on another machine)")


@pytest.fixture(scope="module")
def shipped_timeout_console(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Console]:
    """The e-scooter with the heartbeat timeout as shipped (0.5 s), not the tests' roomier one."""
    shipped = yaml.safe_load((Path(__file__).resolve().parents[2] / "configs" / "escooter.yaml").read_text())

    def edit(data: dict[str, Any]) -> None:
        data["safety"]["heartbeat_timeout_s"] = shipped["safety"]["heartbeat_timeout_s"]

    for con in custom_console(tmp_path_factory, edit):
        nice = os.environ.get("DAY_SERVER_NICE")
        if nice is not None and con.process is not None:
            # the experiment behind server.app.SERVER_RT_PRIORITY: DAY_SERVER_NICE=-10 puts the
            # server's threads (not its loop process) at that nice level instead of SCHED_RR
            for task in Path(f"/proc/{con.process.pid}/task").iterdir():
                os.sched_setscheduler(int(task.name), os.SCHED_OTHER, os.sched_param(0))
                os.setpriority(os.PRIO_PROCESS, int(task.name), int(nice))
            print(f"\n[day] server threads of {con.process.pid} at SCHED_OTHER, nice {nice}")
        yield con


@pytest.mark.load  # a measurement under load (minutes): `make bench` runs it, the suite does not
def test_heartbeat_trips_per_hour_under_load(browser: Any, shipped_timeout_console: Console, artifacts: Path) -> None:
    con = shipped_timeout_console
    timeout_s = yaml.safe_load(con.config.read_text())["safety"]["heartbeat_timeout_s"]
    context, page = open_panel(browser, con)
    browser_line = raise_browser(BROWSER_PRIORITY)
    burners: list[subprocess.Popen[bytes]] = []
    try:
        page.click("#take-control")
        expect(page.get_by_test_id("link-quality")).to_have_attribute("data-quality", "good", timeout=5000)
        calibrate(con)
        page.evaluate(BEAT_TAP)
        until = time.monotonic() + LOAD_S
        burners = [_burner(LOAD_S) for _ in range(os.cpu_count() or 2)]
        assert all(p.poll() is None for p in burners), "a busy process did not start"
        trips: list[str] = []
        other_stops: list[str] = []
        starts = 0
        worst_late = 0.0
        late_periods = 0
        with con.api() as c:
            seen_t = max((e["t_s"] for e in _events(c)), default=-1.0)
            t0 = time.monotonic()
            while time.monotonic() < until:
                st = c.get("/api/status").json()
                loop = st.get("loop") or {}
                late = float(loop.get("lateness_max_s") or 0.0)
                worst_late = max(worst_late, late)
                if late > STARVED_SHARE * timeout_s:
                    late_periods += 1
                if st["state"] in ("READY", "IDLE") and time.monotonic() < until - 5:
                    if page.locator("#start-run").is_enabled():
                        page.click("#start-run")
                        starts += 1
                elif st["state"] in ("ESTOP", "FAULT"):
                    c.post("/api/estop/reset")
                    c.post("/api/sim/stand-up")
                elif st["state"] == "STOPPING" and page.get_by_test_id("catch-prompt").is_visible():
                    page.click("#catch-confirm")
                for e in [e for e in _events(c) if e["t_s"] > seen_t]:
                    seen_t = e["t_s"]
                    if e["state"] in ("ESTOP", "FAULT", "STOPPING") and e["previous"] not in ("ESTOP", "FAULT"):
                        entry = (f"{e['t_s']:.1f} s {e['state']}: {e['reason']} "
                                 f"(worst lateness so far {worst_late * 1e3:.0f} ms)")
                        if "link" in e["reason"] or "heartbeat" in e["reason"]:
                            trips.append(entry)
                        else:
                            other_stops.append(entry)
                time.sleep(0.5)
            elapsed = time.monotonic() - t0
        page.screenshot(path=str(artifacts / "day-heartbeat-load.png"))
        beats = page.evaluate("window.__dayBeats")
    finally:
        for p in burners:
            p.terminate()
            p.wait(timeout=5)
        context.close()
    per_hour = len(trips) * 3600.0 / elapsed
    server_line = next((ln.strip() for ln in con.output if "server priority" in ln), "server priority: not said")
    print(f"\n[day] {server_line}; {browser_line}")
    print(f"\n[day] heartbeat under load ({len(burners)} busy processes, {elapsed:.0f} s, timeout {timeout_s:g} s): "
          f"{len(trips)} operator-link trips = {per_hour:.0f} per hour; {starts} starts; "
          f"other stops {len(other_stops)}; worst loop lateness {worst_late * 1e3:.0f} ms, "
          f"{late_periods} status samples with the loop late past {STARVED_SHARE:g} x timeout")
    for t in trips + other_stops:
        print(f"[day]   {t}")
    # where the time went: the browser's gaps between sending heartbeats, against the server's
    # gaps between receiving them (previous_age_s of each ack) and the round trips
    half = timeout_s * 1e3 / 2
    sent_late = sum(1 for b in beats if (b["sendGap"] or 0) > half)
    recv_late = sum(1 for b in beats if (b["recvGap"] or 0) > half)
    worst = sorted(beats, key=lambda b: -(b["recvGap"] or 0))[:5]
    print(f"[day] {len(beats)} heartbeat acks: browser send gap > {half:.0f} ms {sent_late} times "
          f"(max {max((b['sendGap'] or 0) for b in beats):.0f} ms), server receive gap > {half:.0f} ms "
          f"{recv_late} times (max {max((b['recvGap'] or 0) for b in beats):.0f} ms), "
          f"round trip max {max((b['rtt'] or 0) for b in beats):.0f} ms")
    for b in worst:
        print(f"[day]   ack at {b['t'] / 1e3:.1f} s: server gap {b['recvGap'] or 0:.0f} ms, browser send gap "
              f"{b['sendGap'] or 0:.0f} ms, round trip {b['rtt'] or 0:.0f} ms")
    assert starts > 0, "no run was started under load"
    if late_periods == 0:
        assert not trips, f"operator link lost while the loop was not starved: {trips}"


#: Records every heartbeat ack the link worker passes to the page.
BEAT_TAP = """(() => {
  window.__dayBeats = [];
  window.__scooterdeck.worker.addEventListener('message', (ev) => {
    const m = ev.data;
    if (m && m.kind === 'heartbeat') {
      window.__dayBeats.push({ t: performance.now(), rtt: m.rttMs, recvGap: m.previousAgeMs,
                               sendGap: m.stats ? m.stats.lastBeatGapMs : null });
    }
  });
})()"""


def _events(c: Any) -> list[dict[str, Any]]:
    data = c.get("/api/events", params={"limit": 1000}).json()
    events: list[dict[str, Any]] = data["events"] if isinstance(data, dict) else data
    return events
