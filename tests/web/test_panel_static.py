"""The panel's own behaviour, on an app that serves nothing but the panel and the config schema.

The e-stop must work when every other request fails and even when app.js never loads;
Space must never click a focused button; the config editor is generated from
``config_schema()`` with units and ranges and flags invalid values before sending.
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from tests.web.conftest import wait_ready

pytestmark = pytest.mark.browser


@pytest.fixture
def page(browser: Any, static_console: Any) -> Iterator[Any]:
    context = browser.new_context(viewport={"width": 1280, "height": 900})
    pg = context.new_page()
    errors: list[str] = []
    pg.on("pageerror", lambda e: errors.append(str(e)))
    pg.errors = errors
    static_console.estops.clear()
    static_console.config_puts.clear()
    static_console.config_file = "escooter.yaml"
    try:
        yield pg
    finally:
        context.close()


def wait_for(predicate: Any, timeout_s: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.02)
    return bool(predicate())


def test_estop_is_visible_big_and_named_on_every_view(page: Any, static_console: Any, artifacts: Path) -> None:
    page.route("**/viser/**", lambda route: route.abort())  # the 3D client is not what is tested here
    page.goto(static_console.base_url + "/")
    button = page.get_by_role("button", name="Emergency stop", exact=True)
    for view in ("drive", "scene", "config", "calibration", "logs", "events"):
        page.goto(f"{static_console.base_url}/#{view}")
        page.evaluate("window.scrollTo(0, document.body.scrollHeight)")
        assert button.is_visible(), f"the e-stop is not visible on #{view}"
        box = button.bounding_box()
        assert box is not None and box["width"] >= 150 and box["height"] >= 90, box
        assert box["y"] >= 0 and box["y"] + box["height"] <= 900, f"e-stop scrolled away on #{view}: {box}"
    page.goto(static_console.base_url + "/#drive")
    page.screenshot(path=str(artifacts / "static-drive-no-server.png"))


def test_space_posts_estop_while_the_rest_fails(page: Any, static_console: Any) -> None:
    page.goto(static_console.base_url + "/")
    # /api/status and the websockets do not exist on this app: the panel says so, the e-stop works.
    page.wait_for_selector("#load-error:not([hidden])", timeout=5000)
    page.keyboard.press("Space")
    assert wait_for(lambda: len(static_console.estops) == 1), page.evaluate("JSON.stringify(window.__estop)")
    body = json.loads(static_console.estops[0][1])
    assert body == {"reason": "browser e-stop (space)"}
    page.wait_for_function("window.__estop.status === 200", timeout=5000)
    took = page.evaluate("window.__estop.ackAt - window.__estop.pressedAt")
    print(f"\n[static] e-stop, Space pressed -> server answered: {took:.1f} ms")
    assert page.locator("#estop-result").inner_text() == "E-stop sent"


def test_estop_works_without_app_js(page: Any, static_console: Any) -> None:
    page.route("**/app.js", lambda route: route.abort())
    page.route("**/lib/**", lambda route: route.abort())
    page.route("**/vendor/**", lambda route: route.abort())
    page.goto(static_console.base_url + "/")
    assert page.evaluate("window.__scooterdeck === undefined"), "app.js should not have run"
    page.get_by_role("button", name="Emergency stop", exact=True).click()
    assert wait_for(lambda: len(static_console.estops) == 1)
    assert json.loads(static_console.estops[0][1])["reason"] == "browser e-stop (button)"
    page.keyboard.press("Space")
    assert wait_for(lambda: len(static_console.estops) == 2)


def test_space_on_a_focused_button_stops_and_never_clicks_it(page: Any, static_console: Any) -> None:
    page.goto(static_console.base_url + "/")
    wait_ready(page, 10000)
    page.evaluate(
        "window.__clicked = 0; document.getElementById('start-run')"
        ".addEventListener('click', () => window.__clicked++, true)"
    )
    page.focus("#start-run")
    page.keyboard.press("Space")
    assert wait_for(lambda: len(static_console.estops) == 1)
    time.sleep(0.2)
    assert page.evaluate("window.__clicked") == 0, "Space clicked the focused Start button"


def test_space_types_in_a_text_field(page: Any, static_console: Any) -> None:
    page.goto(static_console.base_url + "/#config")
    field = page.get_by_test_id("cfg-name")
    field.wait_for(timeout=10000)
    field.fill("")
    field.type("red scooter")
    assert field.input_value() == "red scooter"
    assert static_console.estops == []


def test_config_editor_from_schema_flags_invalid_values_before_sending(
    page: Any, static_console: Any, artifacts: Path
) -> None:
    from core.config import config_schema

    page.goto(static_console.base_url + "/#config")
    kp = page.get_by_test_id("cfg-control.balance.kp")
    kp.wait_for(timeout=10000)
    # Units, ranges and the live flag come from the schema.
    row = page.locator('[data-field="control.balance.kp"]')
    schema_kp = config_schema()["$defs"]["BalancePD"]["properties"]["kp"]
    assert schema_kp["unit"] in row.inner_text()
    assert f"≤ {schema_kp['maximum']}" in row.inner_text()
    assert row.locator(".live-badge").count() == 1
    h_row = page.locator('[data-field="vehicle.h_m"]')
    assert "m · > 0.01, ≤ 3" in h_row.inner_text()
    assert page.locator('[data-field="vehicle.h_m"] .live-badge').count() == 0
    # Every numeric leaf of the document has a field.
    assert page.locator(".field").count() > 60

    kp.fill("1000")
    error = row.locator(".field-error")
    assert "≤ 100" in error.inner_text()
    assert kp.get_attribute("aria-invalid") == "true"
    h = page.get_by_test_id("cfg-vehicle.h_m")
    h.fill("abc")
    assert "not a number" in h_row.locator(".field-error").inner_text()
    page.click("#config-review")
    message = page.get_by_test_id("config-message").inner_text()
    assert "2 field(s) invalid" in message and "Nothing was sent" in message
    assert page.locator("#config-save").is_disabled()
    kp.scroll_into_view_if_needed()
    page.screenshot(path=str(artifacts / "static-config-invalid.png"), full_page=False)
    kp.fill("2.5")
    assert kp.get_attribute("aria-invalid") is None
    assert static_console.config_puts == [], "an invalid document was sent"


def test_gamepad_steers_and_its_b_button_stops(page: Any, static_console: Any) -> None:
    """The Gamepad API, with a pad the test holds: stick left is a left turn, centred is
    none, and button 1 (B / circle) is the e-stop."""
    page.add_init_script(
        "window.__pad = {axes: [0, 0], buttons: [{pressed: false}, {pressed: false}]};"
        "navigator.getGamepads = () => [window.__pad];"
    )
    page.goto(static_console.base_url + "/")
    wait_ready(page, 10000)
    turn = page.get_by_test_id("cmd-turn")
    page.evaluate("window.__pad.axes = [-0.8, 0]")
    page.wait_for_function("document.querySelector('[data-testid=cmd-turn]').textContent === '-0.80'", timeout=3000)
    assert "gamepad" in page.locator("#input-source").inner_text()
    page.evaluate("window.__pad.axes = [0.05, 0]")  # inside the dead zone
    page.wait_for_function("document.querySelector('[data-testid=cmd-turn]').textContent === '0.00'", timeout=3000)
    assert turn.inner_text() == "0.00"
    page.evaluate("window.__pad.buttons[1].pressed = true")
    assert wait_for(lambda: len(static_console.estops) == 1)
    assert json.loads(static_console.estops[0][1])["reason"] == "browser e-stop (gamepad)"


def test_segway_gets_the_papers_operations(page: Any, static_console: Any, artifacts: Path) -> None:
    static_console.config_file = "segway.yaml"
    page.goto(static_console.base_url + "/")
    ops = page.locator("#segway-ops")
    ops.wait_for(state="visible", timeout=10000)
    for name in ("Stand up", "Balance", "Forward", "Backward", "Turn left", "Turn right"):
        assert page.get_by_role("button", name=name, exact=True).is_visible(), name
    from playwright.sync_api import expect

    expect(page.locator("#lean-ops")).to_be_hidden()
    # The lean-steer plots give way to pitch; forward drives only while held.
    assert page.get_by_test_id("plot-pitch").count() == 1 and page.get_by_test_id("plot-roll").count() == 0
    speed = page.get_by_test_id("cmd-speed")
    forward = page.get_by_role("button", name="Forward", exact=True)
    forward.scroll_into_view_if_needed()  # the driving buttons sit below the map and plots
    box = forward.bounding_box()
    assert box is not None
    page.mouse.move(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
    page.mouse.down()
    page.wait_for_function("document.querySelector('[data-testid=cmd-speed]').textContent === '0.5'", timeout=3000)
    page.screenshot(path=str(artifacts / "static-segway-drive.png"))
    page.mouse.up()
    page.wait_for_function("document.querySelector('[data-testid=cmd-speed]').textContent === '0.0'", timeout=3000)
    assert speed.inner_text() == "0.0"
    assert static_console.estops == []


def test_space_stops_while_the_3d_view_has_focus(page: Any, static_console: Any) -> None:
    page.goto(static_console.base_url + "/#scene")
    frame = page.frame_locator("#scene-frame")
    frame.locator("body").click(timeout=20000)  # focus inside the 3D view's own document
    assert page.evaluate("document.activeElement.id") == "scene-frame"
    page.keyboard.press("Space")
    assert wait_for(lambda: len(static_console.estops) == 1), "Space inside the 3D view did not stop"


def test_the_panel_waits_for_a_job_as_long_as_the_server_lets_it_run(page: Any, static_console: Any) -> None:
    """The panel's wait for an import, a replay or a check is the server's own time limit plus the
    transfer: a browser that gave up earlier would end a job the server was still running."""
    from server.autobike_api import JOB_TIME_LIMITS_S

    page.route("**/viser/**", lambda route: route.abort())
    page.goto(static_console.base_url + "/")
    waits = page.evaluate(
        """async () => {
          const m = await import('/lib/files_api.js');
          return Object.fromEntries(['import', 'replay', 'check'].map((k) => [k, m.jobTimeoutMs(k)]));
        }"""
    )
    assert set(waits) == set(JOB_TIME_LIMITS_S)
    for kind, limit_s in JOB_TIME_LIMITS_S.items():
        assert limit_s * 1000 < waits[kind] <= (limit_s + 120) * 1000, (kind, waits[kind], limit_s)
    source = (Path(__file__).resolve().parents[2] / "web" / "lib" / "files_api.js").read_text(encoding="utf-8")
    for call in ("importLog", "replay"):
        line = next(ln for ln in source.splitlines() if ln.strip().startswith(f"{call}:"))
        block = source[source.index(line):source.index("),", source.index(line)) + 2]
        assert "jobTimeoutMs(" in block, f"{call} does not wait for the server's job limit: {block}"
