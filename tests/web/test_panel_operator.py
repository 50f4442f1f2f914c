"""The panel for a day on the proving ground: a real browser on the real ``scooterdeck serve``.

In file order, on one simulated e-scooter: the map draws the served reference path (the
ascending sine, point for point); the checklist blocks Start until the gyro is calibrated,
then Start works at once; the status strip shows what the simulator drives; the first
screen at 1440x900 holds strip, map and main plots; a phone at 390 px never scrolls
sideways; a heartbeat held back past half its timeout is warned of before the watchdog
trips, and the banner names that first cause. (The panel's CPU use is measured in
test_panel_cpu.py.) Screenshots go to tests/web/artifacts/ (``operator-*.png``).
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from tests.web.conftest import DESK, calibrate, expect, panel, strip_figure, take_control, wait_ready
from tests.web.conftest import vehicle_state as state

pytestmark = pytest.mark.browser

PHONE = {"width": 390, "height": 844}


@pytest.fixture(scope="module")
def desk(browser: Any, console: Any) -> Iterator[Any]:
    with panel(browser, console, DESK) as page:
        yield page


def check_state(page: Any, cid: str) -> str:
    value: str = page.locator(f'#checklist li[data-check="{cid}"]').get_attribute("data-state") or ""
    return value


# --------------------------------------------------------------------------- reference path


def test_map_draws_the_served_reference_path(desk: Any, console: Any, artifacts: Path) -> None:
    """Issue 11: the map draws the controller's own points for the ascending sine."""
    with console.api() as c:
        doc = c.get("/api/config").json()
        doc["trajectory"]["shape"] = {"kind": "ascending_sine", "amplitude_m": 2.0, "wavelength_m": 20.0,
                                      "length_m": 60.0}
        r = c.put("/api/config", json=doc)
        assert r.status_code == 200, r.text
        served = c.get("/api/trajectory/reference").json()
    assert served["kind"] == "ascending_sine"
    desk.reload()
    wait_ready(desk)
    desk.wait_for_function("(window.__scooterdeck.map?.reference?.[0]?.length ?? 0) > 100", timeout=10000)
    drawn = desk.evaluate("(() => { const d = window.__scooterdeck.map.plot.data[1]; return [d[0], d[1]]; })()")
    xs = [p[0] for p in served["points"]]
    ys = [p[1] for p in served["points"]]
    assert drawn[0] == pytest.approx(xs) and drawn[1] == pytest.approx(ys)
    # the ascending sine grows: its last crest is far higher than its first
    first = max(abs(y) for x, y in served["points"] if x < 20)
    last = max(abs(y) for x, y in served["points"] if x > 40)
    assert last > 2.5 * first
    desk.screenshot(path=str(artifacts / "operator-map-sine.png"))


# --------------------------------------------------------------------------- checklist


def test_checklist_blocks_start_until_calibrated_then_start_works_at_once(desk: Any, console: Any) -> None:
    take_control(desk)
    # every check is listed with its state; the gyro is not calibrated yet
    expect(desk.locator('#checklist li[data-check="calibration"]')).to_have_attribute("data-state", "fail",
                                                                                      timeout=5000)
    assert desk.locator("#checklist li").count() >= 10
    expect(desk.locator('#checklist li[data-check="control"]')).to_have_attribute("data-state", "pass", timeout=5000)
    assert "calibration" in desk.locator('#checklist li[data-check="calibration"]').inner_text()
    expect(desk.locator("#start-run")).to_be_disabled()
    calibrate(console)
    # Start is enabled once every check passes, and then the first press runs
    expect(desk.locator("#start-run")).to_be_enabled(timeout=15000)
    assert desk.get_by_test_id("checks-summary").inner_text().startswith("all checks pass")
    desk.click("#start-run")
    expect(desk.get_by_test_id("vehicle-state")).to_have_text("RUNNING", timeout=5000)
    assert desk.get_by_test_id("refusal").inner_text() == "", desk.get_by_test_id("refusal").inner_text()


# --------------------------------------------------------------------------- strip and layout


def test_status_strip_shows_what_the_simulator_drives(desk: Any, console: Any, artifacts: Path) -> None:
    desk.wait_for_function("window.__scooterdeck.samples.drive && window.__scooterdeck.samples.gnss", timeout=10000)
    time.sleep(0.6)  # the strip repaints at 5 Hz
    sim = desk.evaluate("({drive: window.__scooterdeck.samples.drive, gnss: window.__scooterdeck.samples.gnss})")
    battery = strip_figure(desk, "battery")
    volts = float(battery["value"].split(" V")[0])
    assert volts == pytest.approx(sim["drive"]["input_voltage_v"], abs=0.3), battery
    assert battery["word"] and battery["level"] in ("ok", "warn", "bad")
    gnss = strip_figure(desk, "gnss")
    assert gnss["word"] == "RTK fixed" and f"{sim['gnss']['num_sv']} sat" in gnss["value"], gnss
    speed = strip_figure(desk, "speed")
    assert "m/s" in speed["value"] and speed["word"], speed
    link = strip_figure(desk, "link")
    assert link["word"] == "GOOD" and "rtt" in link["value"], link
    for fid in ("roll", "steer", "mode", "fault"):
        f = strip_figure(desk, fid)
        assert f["word"], (fid, f)  # colour always comes with a word
    # The thresholds colour the figures: a battery below its configured cut-off reads LOW.
    low = desk.evaluate(
        """async () => {
          const { stripFigures } = await import('/lib/status.js');
          const config = structuredClone(window.__scooterdeck.config);
          config.motors.drive.battery_cut_start_v = 42.0;
          config.motors.drive.battery_cut_end_v = 38.0;
          const s = window.__scooterdeck.samples;
          const at = (v) => stripFigures({ ...s, drive: { ...s.drive, input_voltage_v: v },
                                           health: s.health && { ...s.health, input_voltage_v: v } }, config, false)
            .find((f) => f.id === 'battery');
          return [at(40.0), at(37.0), at(44.0)];
        }"""
    )
    assert [(f["level"], f["word"]) for f in low] == [("warn", "LOW"), ("bad", "EMPTY"), ("ok", "OK")]
    desk.screenshot(path=str(artifacts / "operator-desk-running.png"))


def test_first_screen_at_1440x900_shows_strip_map_and_main_plots(desk: Any) -> None:
    desk.goto(desk.url.split("#")[0] + "#drive")
    time.sleep(0.5)
    boxes = desk.evaluate(
        """(() => {
          const r = (sel) => { const b = document.querySelector(sel).getBoundingClientRect();
                               return [b.left, b.top, b.right, b.bottom]; };
          return { strip: r('#strip'), map: r('#map canvas'), roll: r('[data-testid=plot-roll] canvas'),
                   steer: r('[data-testid=plot-steer] canvas'), speed: r('[data-testid=plot-speed] canvas'),
                   scrollY: window.scrollY, h: innerHeight, w: innerWidth };
        })()"""
    )
    assert boxes["scrollY"] == 0
    for name in ("strip", "map", "roll", "steer", "speed"):
        _left, top, right, bottom = boxes[name]
        assert top >= 0 and bottom <= boxes["h"] and right <= boxes["w"], (name, boxes[name])
    assert boxes["map"][3] - boxes["map"][1] > 350, "the map is too small to steer by"


def test_phone_has_no_sideways_scroll_and_a_big_estop(browser: Any, console: Any, artifacts: Path) -> None:
    context = browser.new_context(viewport=PHONE, is_mobile=True, has_touch=True)
    page = context.new_page()
    try:
        page.goto(f"{console.base_url}/?token={console.viewer_token}")
        wait_ready(page)
        time.sleep(1.0)
        for view in ("drive", "config", "calibration", "logs", "events"):
            page.goto(f"{console.base_url}/#{view}")
            wait_ready(page)
            time.sleep(0.5)
            width = page.evaluate("document.documentElement.scrollWidth")
            assert width <= PHONE["width"], f"{view}: the page is {width} px wide on a {PHONE['width']} px screen"
            page.screenshot(path=str(artifacts / f"operator-phone-{view}.png"))
        page.goto(f"{console.base_url}/#drive")
        wait_ready(page)
        time.sleep(0.5)
        m = page.evaluate(
            """(() => {
              const s = document.getElementById('vehicle-state');
              const e = document.getElementById('estop').getBoundingClientRect();
              return { header: document.getElementById('topbar').getBoundingClientRect().height,
                       stateFits: s.scrollWidth <= s.clientWidth + 1, state: s.textContent,
                       estop: [e.width, e.height] };
            })()"""
        )
        assert m["header"] <= PHONE["height"] / 4, m
        assert m["stateFits"], m
        assert m["estop"][0] >= 120 and m["estop"][1] >= 80, m
    finally:
        context.close()


# --------------------------------------------------------------------------- link warning


def ensure_running(page: Any, console: Any) -> None:
    """Start again if the simulated run ended by itself (a loaded machine's loop overruns)."""
    with console.api() as c:
        st = c.get("/api/status").json()
        if st["state"] == "RUNNING":
            return
        print(f"\n[operator] note: the run had ended by itself ({st['state']}: {st['reason']}); starting again")
        deadline = time.monotonic() + 20
        while st["state"] not in ("READY", "IDLE"):
            c.post("/api/estop/reset")
            time.sleep(0.5)
            st = c.get("/api/status").json()
            assert time.monotonic() < deadline, st
        c.post("/api/sim/stand-up")
    expect(page.locator("#start-run")).to_be_enabled(timeout=15000)
    page.click("#start-run")
    expect(page.get_by_test_id("vehicle-state")).to_have_text("RUNNING", timeout=5000)


HOLD_BACK = """(() => {
  const S = window.__scooterdeck;
  S.warnAt = null; S.tripAt = null;
  S.realPost = S.realPost ?? S.worker.postMessage.bind(S.worker);
  S.worker.postMessage = () => {};
  const seen = () => {
    if (!document.getElementById('link-warning').hidden && S.warnAt == null) S.warnAt = performance.now();
    const reason = document.getElementById('stop-reason').textContent;
    if (document.getElementById('vehicle-state').textContent === 'ESTOP' && /link/.test(reason)) {
      S.tripAt = performance.now();
      return;
    }
    requestAnimationFrame(seen);
  };
  requestAnimationFrame(seen);
})()"""


def test_heartbeat_held_back_warns_before_the_trip(desk: Any, console: Any, artifacts: Path) -> None:
    warning = desk.get_by_test_id("link-warning")
    for attempt in range(3):
        ensure_running(desk, console)
        expect(warning).to_be_hidden()
        # A frozen page: its "alive" pings stop, so the link worker stops the heartbeats.
        desk.evaluate(HOLD_BACK)
        deadline = time.monotonic() + 15
        shot = False
        t = [None, None]
        while time.monotonic() < deadline:
            t = desk.evaluate("[window.__scooterdeck.warnAt, window.__scooterdeck.tripAt]")
            if t[1] is not None:
                break
            if t[0] is not None and not shot:
                shot = True
                assert "LINK WEAK" in warning.inner_text()
                desk.screenshot(path=str(artifacts / "operator-link-warning.png"))
            st = state(desk)
            if st != "RUNNING" and t[0] is None:
                break  # the run ended by itself first (a loaded machine's loop): try again
            time.sleep(0.1)
        if t[1] is not None:
            break
        print(f"\n[link] attempt {attempt + 1}: the run ended by itself "
              f"({desk.get_by_test_id('stop-reason').inner_text()}); again")
        desk.evaluate("window.__scooterdeck.worker.postMessage = window.__scooterdeck.realPost")
        time.sleep(3.0)
        if desk.locator("#take-control").is_enabled():
            desk.check("#take-over")
            desk.click("#take-control")
            expect(desk.get_by_test_id("link-quality")).to_have_attribute("data-quality", "good", timeout=5000)
    else:
        pytest.fail("the simulated run never stayed up long enough to hold its heartbeat back")
    assert t[0] is not None and t[0] < t[1], t
    print(f"\n[link] warning shown {t[1] - t[0]:.0f} ms before the watchdog's e-stop")
    # the banner names the first cause of the stop (not its consequence)
    assert "link" in desk.get_by_test_id("stop-reason").inner_text()
    kinds = desk.evaluate("window.__scooterdeck.alarms.played.map((p) => p[0])")
    assert "link" in kinds, kinds
    desk.screenshot(path=str(artifacts / "operator-link-lost.png"))


def test_logs_keep_runs_apart_and_delete_asks_first(desk: Any, console: Any, artifacts: Path) -> None:
    desk.reload()
    desk.goto(desk.url.split("#")[0] + "#logs")
    runs = desk.get_by_test_id("logs-table").locator("tbody tr[data-name]")
    idle = desk.get_by_test_id("idle-table").locator("tbody tr[data-name]")
    expect(runs.first).to_be_visible(timeout=10000)
    expect(idle.first).to_be_visible(timeout=10000)
    with console.api() as c:
        kinds = {r["name"]: r["kind"] for r in c.get("/api/logs").json()["logs"]}
    for row in [runs.nth(i) for i in range(runs.count())]:
        assert kinds[row.get_attribute("data-name")] in ("run", None)
    for row in [idle.nth(i) for i in range(idle.count())]:
        assert kinds[row.get_attribute("data-name")] == "idle"
    button = idle.first.get_by_role("button", name="Delete")
    colour = button.evaluate("b => getComputedStyle(b).backgroundColor")
    assert colour in ("rgb(255, 255, 255)", "rgba(0, 0, 0, 0)"), colour  # not the e-stop's red
    name = idle.first.get_attribute("data-name")
    asked: list[str] = []
    desk.once("dialog", lambda d: (asked.append(d.message), d.dismiss()))
    button.click()
    time.sleep(0.5)
    assert asked and name in asked[0]
    with console.api() as c:
        assert name in {r["name"] for r in c.get("/api/logs").json()["logs"]}  # dismissed: kept
    desk.screenshot(path=str(artifacts / "operator-logs.png"), full_page=True)


def test_viser_opens_on_its_own_with_the_same_login(browser: Any, console: Any) -> None:
    """Issue 14 item 7: /viser/ alone used to loop "Connecting…" (403 on its websocket)."""
    with console.api() as c:
        before = c.get("/viser/status").json()["relays_total"]
    context = browser.new_context(viewport={"width": 800, "height": 600})
    page = context.new_page()
    refused: list[str] = []
    page.on("websocket", lambda ws: ws.on("close", lambda _: refused.append(ws.url)))
    try:
        page.goto(f"{console.base_url}/viser/?token={console.viewer_token}")
        deadline = time.monotonic() + 30
        while True:
            with console.api() as c:
                st = c.get("/viser/status").json()
            if st["relays_total"] > before and st["clients"] >= 1:
                break
            assert time.monotonic() < deadline, (st, refused)
            time.sleep(0.5)
    finally:
        context.close()


def test_a_second_laptop_is_told_how_to_take_control_over(desk: Any, console: Any, browser: Any) -> None:
    """Control held elsewhere (another laptop, or a tab that crashed holding it): Take control
    is refused, in the panel's words (the checkbox to tick, not the REST field), and taking
    over with the checkbox works and tells the first holder."""
    desk.goto(desk.url.split("#")[0] + "#drive")
    wait_ready(desk)
    if desk.locator("#take-control").is_enabled():
        desk.check("#take-over")
        desk.click("#take-control")
    expect(desk.get_by_test_id("link-quality")).to_have_attribute("data-quality", "good", timeout=5000)
    with panel(browser, console, DESK) as second:
        second.uncheck("#take-over")
        second.click("#take-control")
        refusal = second.get_by_test_id("refusal")
        expect(refusal).to_contain_text("control is held by", timeout=5000)
        text = refusal.inner_text()
        assert "take over from another operator" in text and "take_over" not in text, text
        expect(second.locator("#release-control")).to_be_disabled()  # it holds nothing
        second.check("#take-over")
        take_control(second)
        expect(second.locator("#release-control")).to_be_enabled()
        expect(desk.get_by_test_id("refusal")).to_contain_text("Control lost", timeout=5000)
        second.click("#release-control")
        expect(second.locator("#take-control")).to_be_enabled(timeout=5000)
