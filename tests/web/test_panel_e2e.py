"""The panel end to end: a real browser on the real ``scooterdeck serve`` with simulated drivers.

One operator page lives through the whole module, as an operator's laptop would: log in
by the start-up URL, calibrate, take control, start, drive, e-stop with Space, reset
(refused for a viewer), edit the config (an invalid value stays in the browser; a valid one
shows its diff and becomes a version), download a run and read it back as MCAP, and see
the vehicle in the 3D view. Screenshots of the main views go to tests/web/artifacts/.
The tests run in file order and build on each other.
"""

from __future__ import annotations

import re
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from tests.web.conftest import expect, scene_pixels

pytestmark = pytest.mark.browser

VIEWPORT = {"width": 1400, "height": 1000}


@pytest.fixture(scope="module")
def operator(browser: Any, console: Any) -> Iterator[Any]:
    context = browser.new_context(viewport=VIEWPORT, accept_downloads=True)
    page = context.new_page()
    page.errors = []
    page.on("pageerror", lambda e: page.errors.append(str(e)))
    try:
        yield page
    finally:
        context.close()


@pytest.fixture(scope="module")
def viewer(browser: Any, console: Any) -> Iterator[Any]:
    context = browser.new_context(viewport=VIEWPORT)
    page = context.new_page()
    try:
        yield page
    finally:
        context.close()


def ensure_running(operator: Any, console: Any) -> None:
    """Start again if the simulated run stopped by itself (a loaded machine's loop overruns)."""
    with console.api() as c:
        st = c.get("/api/status").json()
    if st["state"] == "RUNNING":
        return
    print(f"\n[e2e] note: the run had stopped by itself ({st['state']}: {st['reason']}); starting again")
    operator.goto(console.base_url + "/#drive")
    if st["state"] in ("ESTOP", "FAULT"):
        reset_until_ready(operator)
    expect(banner(operator)).to_have_text("READY", timeout=15000)
    operator.click("#stand-up")  # a simulated scooter that fell is stood up before the restart
    time.sleep(0.3)
    operator.click("#start-run")
    try:
        expect(banner(operator)).to_have_text("RUNNING", timeout=10000)
    except AssertionError:
        pytest.fail(f"cannot start again: {operator.get_by_test_id('refusal').inner_text()!r}")


def reset_until_ready(operator: Any, timeout_s: float = 20.0) -> None:
    """Press reset until the supervisor takes it: a category 1 stop brakes first, and until
    standstill the refusal ("the stop is still in progress") is what the panel shows."""
    deadline = time.monotonic() + timeout_s
    refusals: list[str] = []
    while True:
        operator.click("#reset-estop")
        time.sleep(0.5)
        if banner(operator).inner_text() in ("READY", "IDLE"):
            return
        refusals.append(operator.get_by_test_id("refusal").inner_text())
        if time.monotonic() > deadline:
            pytest.fail(f"reset not taken within {timeout_s} s; the panel said: {sorted(set(refusals))}")
        time.sleep(0.5)


def banner(page: Any) -> Any:
    return page.get_by_test_id("vehicle-state")


def server_state(console: Any) -> str:
    with console.api() as c:
        state: str = c.get("/api/status").json()["state"]
        return state


# --------------------------------------------------------------------------- log in


def test_login_by_the_startup_url(operator: Any, console: Any) -> None:
    assert console.login_url in console.printed(), "the start-up URL is not printed"
    operator.goto(console.login_url)
    assert "token=" not in operator.url, "the token stayed in the address bar"
    cookie = next(c for c in operator.context.cookies() if c["name"] == "scooterdeck_token")
    assert cookie["httpOnly"] and cookie["sameSite"] == "Strict"
    expect(operator.get_by_test_id("role")).to_have_text("role: operator")
    state = banner(operator)
    expect(state).not_to_have_text("UNKNOWN", timeout=10000)
    assert state.inner_text() in {"IDLE", "READY", "CALIBRATING", "ESTOP", "FAULT"}
    assert operator.errors == []


# --------------------------------------------------------------------------- calibration


def test_calibration_wizard_accepts_a_result(operator: Any, console: Any, artifacts: Path) -> None:
    with console.api() as c:
        before = len(c.get("/api/config/versions").json())
    operator.goto(console.base_url + "/#calibration")
    expect(operator.locator("#calib-step-1")).to_contain_text("Keep the vehicle still")
    operator.fill("#calib-duration", "1")
    operator.click("#calib-start")
    table = operator.locator("#calib-result")
    expect(table).to_be_visible(timeout=15000)
    rows = table.locator("tbody tr")
    expect(rows).to_have_count(3)
    assert [rows.nth(i).locator("td").first.inner_text() for i in range(3)] == ["x", "y", "z"]
    noise = [float(rows.nth(i).locator("td").nth(2).inner_text()) for i in range(3)]
    assert all(n >= 0 for n in noise)
    operator.screenshot(path=str(artifacts / "calibration-result.png"))
    operator.click("#calib-accept")
    expect(operator.get_by_test_id("calib-state")).to_contain_text("Accepted", timeout=5000)
    with console.api() as c:
        assert len(c.get("/api/config/versions").json()) == before + 1
        gyro = c.get("/api/config").json()["calibration"]["gyro"]
    assert gyro["method"] == "gyro-calibration" and gyro["obtained_at"]


# --------------------------------------------------------------------------- control and run


def test_steering_keys_command_only_while_held(operator: Any, console: Any) -> None:
    """Keys give a full turn while held and zero once released (or the window loses focus).

    Checked on the panel's command before the run starts: full-turn jabs are no test of
    the simulated rider's balance.
    """
    operator.goto(console.base_url + "/#drive")
    operator.click("#take-control")
    expect(operator.get_by_test_id("control-holder")).to_contain_text("(you)", timeout=5000)
    turn = operator.get_by_test_id("cmd-turn")
    operator.locator("body").click(position={"x": 5, "y": 990})
    operator.keyboard.down("ArrowLeft")
    expect(turn).to_have_text("-1.00", timeout=2000)
    operator.keyboard.up("ArrowLeft")
    expect(turn).to_have_text("0.00", timeout=2000)
    operator.keyboard.down("KeyD")
    expect(turn).to_have_text("1.00", timeout=2000)
    operator.evaluate("window.dispatchEvent(new Event('blur'))")  # a key released elsewhere
    expect(turn).to_have_text("0.00", timeout=2000)
    operator.keyboard.up("KeyD")


def test_take_control_start_a_run_and_see_running(operator: Any, console: Any) -> None:
    expect(operator.get_by_test_id("control-holder")).to_contain_text("(you)", timeout=5000)
    expect(operator.get_by_test_id("link-quality")).to_have_attribute("data-quality", "good", timeout=5000)
    expect(banner(operator)).to_have_text("READY", timeout=15000)
    operator.click("#start-run")
    refusal = operator.get_by_test_id("refusal")
    try:
        expect(banner(operator)).to_have_text("RUNNING", timeout=10000)
    except AssertionError:
        pytest.fail(f"no RUNNING; the panel shows: {refusal.inner_text()!r}")
    with console.api() as c:
        st = c.get("/api/status").json()
    assert st["state"] == "RUNNING"
    print(f"\n[e2e] heartbeat timeout {st['control']['heartbeat_timeout_s']} s, link {st['control']['link']}")
    expect(operator.locator("#banner")).to_have_css("background-color", "rgb(0, 107, 31)")


def test_telemetry_updates_the_plots_and_map(operator: Any, viewer: Any, console: Any, artifacts: Path) -> None:
    viewer.goto(f"{console.base_url}/?token={console.viewer_token}")
    viewer.wait_for_function("window.__scooterdeck && window.__scooterdeck.firstPlotAt != null", timeout=15000)
    load_ms = viewer.evaluate("window.__scooterdeck.firstPlotAt")
    print(f"\n[e2e] page load (navigation start) -> first live plot update: {load_ms:.0f} ms")
    expect(viewer.get_by_test_id("role")).to_have_text("role: viewer")
    plot_id = "plot-pitch" if console_is_segway(console) else "plot-roll"
    plot = viewer.get_by_test_id(plot_id)
    first = int(plot.get_attribute("data-points") or 0)
    time.sleep(1.0)
    second = int(plot.get_attribute("data-points") or 0)
    assert second > first > 0, (first, second)
    assert viewer.locator(f'[data-testid="{plot_id}"] canvas').count() >= 1
    map_points = int(viewer.get_by_test_id("map").get_attribute("data-points") or 0)
    assert map_points > 0
    # Selectable: unticking a plot hides it.
    viewer.locator('#plot-select input[data-plot="lateness"]').uncheck()
    expect(viewer.get_by_test_id("plot-lateness")).to_be_hidden()
    # The operator's page built its plots while another view was open: they must have
    # sized themselves when the drive view came back.
    sizes = operator.evaluate(
        "[...document.querySelectorAll('#map canvas, [data-testid=plot-speed] canvas')].map(c => c.width)"
    )
    assert sizes and min(sizes) > 100, sizes
    operator.screenshot(path=str(artifacts / "drive-running.png"), full_page=True)


def yellow(r: int, g: int, b: int) -> bool:
    """Clearly yellow (the e-scooter's spokes in the 3D view)."""
    return r > 150 and g > 130 and b < 100 and abs(r - g) < 80


def console_is_segway(console: Any) -> bool:
    with console.api() as c:
        return bool(c.get("/api/status").json()["vehicle_kind"] == "segway")


# --------------------------------------------------------------------------- e-stop and reset


def test_space_latches_estop(operator: Any, console: Any, artifacts: Path) -> None:
    ensure_running(operator, console)
    operator.goto(console.base_url + "/#drive")
    expect(banner(operator)).to_have_text("RUNNING", timeout=5000)
    operator.keyboard.press("Space")
    expect(banner(operator)).to_have_text("ESTOP", timeout=5000)
    shown = operator.evaluate("performance.now() - window.__estop.pressedAt")
    # (Checked at once: braking below its stable speed the e-scooter may then fall over,
    # and the newest stop reason becomes the roll limit.)
    # The REST e-stop latches from its head ("remote e-stop") before it reads the body; the
    # browser's words follow into the reason or, after the latch, into a note (docs/runtime.md).
    expect(operator.get_by_test_id("stop-reason")).to_have_text(
        re.compile(r"^(browser e-stop \(space\)|remote e-stop)"), timeout=2000
    )
    operator.wait_for_function("window.__estop.ackAt != null", timeout=5000)
    ack = operator.evaluate("window.__estop.ackAt - window.__estop.pressedAt")
    print(f"\n[e2e] e-stop: Space in the browser -> server latched it and answered: {ack:.1f} ms; "
          f"-> ESTOP shown in the banner: <= {shown:.0f} ms")
    assert server_state(console) == "ESTOP"
    with console.api() as c:
        events = c.get("/api/events").json()["events"]
    latched = [e for e in events if e["state"] == "ESTOP" and e["previous"] != "ESTOP"]
    assert latched, events
    words = [e["reason"] for e in events if e["state"] == "ESTOP" and e["t_s"] >= latched[-1]["t_s"]]
    assert any("browser e-stop (space)" in w for w in words), words  # the operator's words are kept
    expect(operator.locator("#banner")).to_have_css("background-color", "rgb(192, 0, 0)")
    operator.screenshot(path=str(artifacts / "drive-estop.png"))


def test_reset_needs_an_operator(operator: Any, viewer: Any, console: Any, artifacts: Path) -> None:
    viewer.goto(console.base_url + "/#drive")
    expect(banner(viewer)).to_have_text("ESTOP", timeout=5000)
    viewer.click("#reset-estop")
    expect(viewer.get_by_test_id("refusal")).to_contain_text("403", timeout=5000)
    assert "operator" in viewer.get_by_test_id("refusal").inner_text()
    time.sleep(0.3)
    assert server_state(console) == "ESTOP"
    reset_until_ready(operator)
    expect(banner(viewer)).to_have_text("READY", timeout=5000)
    operator.goto(console.base_url + "/#events")
    rows = operator.get_by_test_id("events-table").locator("tbody tr")
    expect(rows.first).to_be_visible()
    text = operator.get_by_test_id("events-table").inner_text()
    assert "browser e-stop (space)" in text and "RUNNING" in text
    operator.screenshot(path=str(artifacts / "events.png"))


def test_stand_up_puts_the_simulated_vehicle_back_and_is_logged(operator: Any, console: Any) -> None:
    operator.goto(console.base_url + "/#drive")
    expect(banner(operator)).to_have_text("READY", timeout=10000)
    button = operator.locator("#stand-up")
    expect(button).to_be_visible()  # every driver of this console is simulated
    button.click()
    time.sleep(0.5)
    assert operator.get_by_test_id("refusal").inner_text() == ""
    with console.api() as c:
        reasons = [e["reason"] for e in c.get("/api/events", params={"limit": 50}).json()["events"]]
    assert any("stood up" in r for r in reasons), reasons
    assert server_state(console) == "READY"


def test_3d_view_connects_and_shows_the_vehicle(operator: Any, viewer: Any, console: Any, artifacts: Path) -> None:
    # A second laptop (the viewer) watches in 3D: software WebGL and screenshots stall a
    # page for seconds here, which on a driving operator's page would (rightly) stop the run
    # for a lost link. (After the e-stop: the simulated rider may not stay up for long on a
    # loaded machine, and the vehicle is shown standing or fallen alike.)
    viewer.goto(console.base_url + "/#scene")
    status = viewer.get_by_test_id("scene-status")
    expect(status).to_contain_text("connected", timeout=20000)
    with console.api() as c:
        scene = c.get("/viser/status").json()
    assert scene["available"] and scene["clients"] >= 1 and scene["relays_open"] >= 1, scene
    frame = viewer.frame_locator("#scene-frame")
    expect(frame.locator("canvas").first).to_be_visible(timeout=20000)
    time.sleep(3.0)  # the camera is placed on the vehicle a second after connecting
    with console.api() as c:
        assert c.get("/viser/status").json()["updates"] > scene["updates"], "the scene does not follow the estimate"
    viewer.screenshot(path=str(artifacts / "scene-3d.png"))
    # The vehicle is on screen: its yellow spokes are the only yellow in the scene (grid and
    # ghost grey, path blue, tyres black).
    shot = artifacts / "scene-3d-canvas.png"
    assert scene_pixels(frame, shot, yellow) >= 8, "no vehicle in the 3D view (see scene-3d-canvas.png)"
    # Neither the status nor the relay answers a browser that is not logged in.
    import httpx

    assert httpx.get(console.base_url + "/viser/status").status_code == 401
    viewer.goto(console.base_url + "/#drive")


# --------------------------------------------------------------------------- configuration


def test_invalid_config_value_is_flagged_and_nothing_changes(operator: Any, console: Any) -> None:
    with console.api() as c:
        config_before = c.get("/api/config").json()
        versions_before = c.get("/api/config/versions").json()
    puts: list[str] = []
    operator.on("request", lambda r: puts.append(r.url) if r.method == "PUT" else None)
    operator.goto(console.base_url + "/#config")
    kp = operator.get_by_test_id("cfg-control.balance.kp")
    kp.fill("-1")
    row = operator.locator('[data-field="control.balance.kp"]')
    expect(row.locator(".field-error")).to_have_text("must be ≥ 0")
    operator.click("#config-review")
    expect(operator.get_by_test_id("config-message")).to_contain_text("Nothing was sent")
    assert operator.locator("#config-save").is_disabled()
    time.sleep(0.3)
    assert puts == []
    with console.api() as c:
        assert c.get("/api/config").json() == config_before
        assert c.get("/api/config/versions").json() == versions_before
    operator.click("#config-revert")


def test_server_refusal_is_shown_and_nothing_changes(operator: Any, console: Any) -> None:
    """A value the browser cannot judge (a rule across fields) is refused by the server."""
    with console.api() as c:
        versions_before = c.get("/api/config/versions").json()
    operator.goto(console.base_url + "/#config")
    # imu_period_s <= control_period_s is a rule of the whole tasks block.
    imu = operator.get_by_test_id("cfg-tasks.imu_period_s")
    imu.fill("0.5")
    operator.click("#config-review")
    operator.click("#config-save")
    message = operator.get_by_test_id("config-message")
    expect(message).to_contain_text("422", timeout=5000)
    expect(message).to_contain_text("imu_period_s")
    with console.api() as c:
        assert c.get("/api/config/versions").json() == versions_before
    operator.click("#config-revert")


def test_valid_change_shows_its_diff_and_creates_a_version(operator: Any, console: Any, artifacts: Path) -> None:
    with console.api() as c:
        old = c.get("/api/config").json()["control"]["balance"]["kp"]
        n_before = len(c.get("/api/config/versions").json())
    new = round(old + 0.5, 3)
    operator.goto(console.base_url + "/#config")
    kp = operator.get_by_test_id("cfg-control.balance.kp")
    kp.fill(str(new))
    operator.click("#config-review")
    diff = operator.get_by_test_id("diff-table")
    expect(diff).to_be_visible()
    rows = diff.locator("tbody tr")
    expect(rows).to_have_count(1)
    cells = rows.first.locator("td")
    assert cells.nth(0).inner_text().startswith("control.balance.kp")
    assert float(cells.nth(1).inner_text()) == old and float(cells.nth(2).inner_text()) == new
    operator.screenshot(path=str(artifacts / "config-diff.png"))
    operator.click("#config-save")
    expect(operator.get_by_test_id("config-message")).to_contain_text("Saved as version", timeout=15000)
    with console.api() as c:
        versions = c.get("/api/config/versions").json()
        assert len(versions) == n_before + 1
        assert c.get("/api/config").json()["control"]["balance"]["kp"] == new
    newest = max(v["version"] for v in versions)
    history = operator.get_by_test_id("config-versions")
    expect(history.locator(f'tr[data-version="{newest}"]')).to_contain_text("(current)")
    # Roll back to the version before: a new version with the old value.
    operator.once("dialog", lambda d: d.accept())
    history.locator(f'tr[data-version="{newest - 1}"]').get_by_role("button", name="Roll back to this").click()
    expect(operator.get_by_test_id("config-message")).to_contain_text("Rolled back", timeout=5000)
    with console.api() as c:
        assert len(c.get("/api/config/versions").json()) == n_before + 2
        assert c.get("/api/config").json()["control"]["balance"]["kp"] == old


# --------------------------------------------------------------------------- logs


def test_a_log_downloads_and_reads_back_as_mcap(operator: Any, console: Any, artifacts: Path, tmp_path: Path) -> None:
    """A finished recording downloads in the browser and reads back with the mcap reader.

    The runtime records from its start to its stop, and the recording in progress cannot be
    downloaded (409, and the panel offers no link): the server is restarted on the same data
    directory first, which closes this session's recording.
    """
    from mcap.reader import make_reader

    operator.goto(console.base_url + "/#logs")
    rows = operator.get_by_test_id("logs-table").locator("tbody tr[data-name]")
    expect(rows.first).to_be_visible(timeout=10000)
    active = rows.filter(has_text="(recording)")
    if active.count():
        expect(active.first.get_by_role("link", name="MCAP")).to_have_count(0)
    if rows.filter(has_not_text="(recording)").count() == 0:
        console.restart()
        operator.reload()
        expect(rows.filter(has_not_text="(recording)").first).to_be_visible(timeout=15000)
    row = rows.filter(has_not_text="(recording)").first
    name = row.get_attribute("data-name")
    expect(row.get_by_role("link", name="CSV")).to_be_visible()
    operator.screenshot(path=str(artifacts / "logs.png"))
    with operator.expect_download() as info:
        row.get_by_role("link", name="MCAP").click()
    path = tmp_path / "run.mcap"
    info.value.save_as(path)
    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics is not None
    messages = summary.statistics.message_count
    topics = {ch.topic for ch in summary.channels.values()}
    assert messages > 0 and "/estimate" in topics, (messages, topics)
    print(f"\n[e2e] downloaded {name}: {path.stat().st_size} bytes, {messages} messages on {len(topics)} topics")
    assert console.operator_token not in console.printed().replace(console.login_url, "")
