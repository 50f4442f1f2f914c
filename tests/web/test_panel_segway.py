"""The segway from the panel: one "Stand up" button, and Forward drives after standing up.

Issue 14 item 5: Start used to overwrite the Forward/Backward set-point with the run's
speed (0 for the segway), so Forward did nothing after "Stand up".
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from tests.web.conftest import DESK, calibrate, expect, panel

pytestmark = pytest.mark.browser


@pytest.fixture(scope="module")
def page(browser: Any, segway_console: Any) -> Iterator[Any]:
    with panel(browser, segway_console, DESK) as pg:
        yield pg


def test_one_stand_up_button_and_the_bindings_shown(page: Any) -> None:
    stand = page.get_by_role("button", name="Stand up", exact=True)
    expect(stand).to_have_count(1)
    assert page.locator("button", has_text="Stand up").count() == 1  # the sim one is "Set upright (sim)"
    bindings = page.get_by_test_id("bindings").inner_text()
    assert "forward at the set-point" in bindings and "Space" in bindings and "Gamepad" in bindings


def test_segway_moves_forward_after_stand_up(page: Any, segway_console: Any, artifacts: Path) -> None:
    page.click("#take-control")
    calibrate(segway_console, unless_present=True)
    stand = page.get_by_role("button", name="Stand up", exact=True)
    expect(stand).to_be_enabled(timeout=15000)
    setpoint = float(page.locator("#speed-setpoint").input_value())
    assert setpoint > 0
    stand.click()
    expect(page.get_by_test_id("vehicle-state")).to_have_text("RUNNING", timeout=5000)
    time.sleep(1.0)
    # Start kept the Forward speed (it used to become the run's 0 m/s)
    assert float(page.locator("#speed-setpoint").input_value()) == setpoint
    x0 = page.evaluate("window.__scooterdeck.samples.estimate.position_m")
    page.keyboard.down("ArrowUp")
    try:
        page.wait_for_function("document.querySelector('[data-testid=cmd-speed]').textContent !== '0.0'",
                               timeout=3000)
        time.sleep(3.0)
        est = page.evaluate("window.__scooterdeck.samples.estimate")
        page.screenshot(path=str(artifacts / "operator-segway-forward.png"))
    finally:
        page.keyboard.up("ArrowUp")
    assert page.get_by_test_id("vehicle-state").inner_text() == "RUNNING"
    assert est["speed_m_s"] > 0.1, est
    assert est["position_m"] - x0 > 0.3, (x0, est)
