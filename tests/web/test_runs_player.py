"""Past runs and files in the browser (issue 13), on the real ``scooterdeck serve``.

In file order, on one simulated e-scooter console: bad trajectory files (truncated,
wrong columns, binary, over the upload limit) are refused with the row named and change
nothing; a real trajectorymat file (the AstaZero rosette) is previewed on the map with its
length and speed range and selected for the next run; bad logs (a zip with ``../`` names,
truncated or wrong-column CSVs, binary, over the limit) are refused and leave nothing
behind; a zipped red-bike run folder and a bare e-scooter CSV are imported; the Logs view
lists them with their outcome; the player opens one and its timeline scrubs the plots,
the map and the 3D view; a replayed run opens with its recorded trace beside; a LabVIEW
configuration.xml is laid over the config in the editor, its diff shown, saved as a
version. Screenshots go to tests/web/artifacts/ (``runs-*.png``).
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from core.autobike.trajectory_file import read_trajectory_csv
from tests.server.server_testkit import zip_of
from tests.web.conftest import DESK, expect, panel, scene_pixels, wait_ready

pytestmark = pytest.mark.browser

ROSETTE = "autobike-sessions/astazero-2024-08-29-rosette-r10/Reference_trajectory.csv"
RED_BIKE = "autobike-sessions/red-bike-2023-06-02-105059"
SCOOTER_CSV = "autobike-logs/escooter-test-session-01-06-data5.csv"


@pytest.fixture(scope="module")
def desk(browser: Any, console: Any) -> Iterator[Any]:
    with panel(browser, console, DESK) as page:
        yield page


def go(page: Any, view: str) -> None:
    page.click(f'#tabs a[data-view="{view}"]')
    expect(page.locator(f"#view-{view}")).to_be_visible()


def upload(page: Any, testid: str, name: str, data: bytes, mime: str = "application/octet-stream") -> None:
    page.get_by_test_id(testid).set_input_files({"name": name, "mimeType": mime, "buffer": data})


def result_text(page: Any, testid: str) -> str:
    """The upload's result once the browser has its answer (uploads answer asynchronously)."""
    box = page.get_by_test_id(testid)
    expect(box).to_have_attribute("data-busy", "false", timeout=60000)
    text: str = box.inner_text()
    return text


def snapshot(console: Any) -> dict[str, Any]:
    """What a refused upload must leave as it was: config version, trajectories, runs, files."""
    with console.api() as c:
        version = c.get("/api/status").json()["config_version"]
        trajectories = [t["id"] for t in c.get("/api/trajectories").json()["trajectories"]]
        runs = sorted(r["name"] for r in c.get("/api/runs").json()["runs"])
    # every file but the console's own recordings (which grow while it runs)
    files = sorted(
        str(p.relative_to(console.data_dir)) for p in console.data_dir.rglob("*")
        if p.is_file() and (p.suffix != ".mcap" or "autobike" in p.name or "replay" in p.name)
    )
    return {"version": version, "trajectories": trajectories, "runs": runs, "files": files}


def limit(console: Any) -> int:
    with console.api() as c:
        value: int = c.get("/api/uploads/limit").json()["max_bytes"]
    return value


# --------------------------------------------------------------------------- trajectory files

ROWS = "".join(f"{i * 1.0:.1f},{0.1 * i:.2f},0.0997,2.5\n" for i in range(20))


def test_bad_trajectory_files_are_refused_naming_the_row(desk: Any, console: Any, artifacts: Path) -> None:
    go(desk, "trajectory")
    before = snapshot(console)
    cases = [
        ("truncated.csv", (ROWS + "20.0,2.0").encode(), ["row 21", "2 columns, expected 4"]),
        ("three-columns.csv", "".join(f"{i},{i},0\n" for i in range(5)).encode(), ["row 1", "3 columns, expected 4"]),
        ("header.csv", ("X,Y,Psi,Vref\n" + ROWS).encode(), ["row 1", "not numbers", "no header"]),
        ("binary.csv", bytes(range(256)) * 64, ["not a text file"]),
        ("huge.csv", b"1.0,2.0,0.0,2.5\n" * (limit(console) // 16 + 1),
         ["over the console's upload limit", "nothing was sent"]),
    ]
    for name, data, expected in cases:
        upload(desk, "trajectory-file", name, data, "text/csv")
        desk.get_by_test_id("trajectory-upload").click()
        text = result_text(desk, "trajectory-result")
        for words in expected:
            assert words in text, (name, text)
        assert "Nothing was stored or changed" in text, text
        if name == "truncated.csv":
            desk.screenshot(path=str(artifacts / "runs-trajectory-refused.png"))
    assert snapshot(console) == before


def test_trajectory_is_previewed_on_the_map_and_selected_for_the_next_run(
    desk: Any, console: Any, shared_reference: Path, artifacts: Path
) -> None:
    path = shared_reference / ROSETTE
    table = read_trajectory_csv(path)
    version = snapshot(console)["version"]
    go(desk, "trajectory")
    upload(desk, "trajectory-file", path.name, path.read_bytes(), "text/csv")
    desk.get_by_test_id("trajectory-upload").click()
    text = result_text(desk, "trajectory-result")
    assert f"{len(table.x_m)} points checked and stored" in text, text
    # length and speed range as the file gives them; every point on the map
    assert desk.get_by_test_id("trajectory-length").inner_text() == f"{table.length_m:.1f} m"
    speeds = desk.get_by_test_id("trajectory-speed").inner_text()
    assert f"{min(table.vref_m_s):.2f}" in speeds and f"{max(table.vref_m_s):.2f}" in speeds
    drawn = desk.evaluate("window.__scooterdeck.trajectoryFiles.map.reference")
    assert drawn[0] == pytest.approx(list(table.x_m)) and drawn[1] == pytest.approx(list(table.y_m))
    desk.screenshot(path=str(artifacts / "runs-trajectory-preview.png"))
    # selected: a new config version whose trajectory is the file, served as the reference path
    desk.get_by_test_id("trajectory-select").click()
    expect(desk.get_by_test_id("trajectory-result")).to_contain_text("is the trajectory of the next run", timeout=15000)
    with console.api() as c:
        assert c.get("/api/status").json()["config_version"] == version + 1
        shape = c.get("/api/config").json()["trajectory"]["shape"]
        served = c.get("/api/trajectory/reference").json()
    assert shape["kind"] == "table" and shape["file"].endswith(".csv"), shape
    xs = [p[0] for p in served["points"]]
    assert max(xs) - min(xs) == pytest.approx(max(table.x_m) - min(table.x_m), rel=0.02)
    expect(desk.get_by_test_id("trajectory-select")).to_have_text("Selected for the next run")
    expect(desk.get_by_test_id("trajectory-table")).to_contain_text("(selected)", timeout=10000)


# --------------------------------------------------------------------------- log import


def test_bad_logs_are_refused_and_leave_nothing_behind(
    desk: Any, console: Any, shared_reference: Path, artifacts: Path
) -> None:
    go(desk, "logs")
    csv = (shared_reference / SCOOTER_CSV).read_bytes()
    header = csv.split(b"\n", 1)[0]
    before = snapshot(console)
    escape = console.data_dir.parent / "evil.csv"
    cases = [
        ("escape.zip", zip_of({"run/data1.csv": csv[:20000], "../evil.csv": b"pwned"}), ("'..'",)),
        ("truncated.csv", header + b"\n" + csv.split(b"\n")[1][:7], ("no data rows", "row 2")),
        ("wrong-columns.csv", b"a,b,c\n1,2,3\n4,5,6\n", ("missing column", "no Autobike data CSV")),
        ("binary.csv", bytes(range(256)) * 64, ("not a text file", "no Autobike data CSV")),
        ("huge.zip", b"PK\x03\x04" + b"\x00" * limit(console), ("over the console's upload limit",)),
    ]
    for name, data, expected in cases:
        upload(desk, "log-file", name, data)
        desk.get_by_test_id("log-upload").click()
        text = result_text(desk, "log-result")
        assert any(words in text for words in expected), (name, text)
        assert "Nothing was stored or changed" in text, text
        if name == "escape.zip":
            desk.screenshot(path=str(artifacts / "runs-log-refused.png"))
    # a client that sends it anyway is refused by the server, before any route reads it
    with console.api() as c:
        huge = b"PK\x03\x04" + b"\x00" * limit(console)
        r = c.post("/api/runs/import", params={"filename": "huge.zip"}, content=huge)
    assert r.status_code == 413, r.text
    assert not escape.exists()
    assert snapshot(console) == before
    leftovers = [p for p in console.data_dir.rglob("*") if ".import-" in str(p) or p.suffix == ".partial"]
    assert not leftovers, leftovers


def test_logs_are_imported_and_listed_with_their_outcome(
    desk: Any, console: Any, shared_reference: Path, artifacts: Path
) -> None:
    go(desk, "logs")
    folder = shared_reference / RED_BIKE
    packed = zip_of({f"{folder.name}/{p.name}": p.read_bytes() for p in sorted(folder.iterdir())})
    names = []
    bare = (shared_reference / SCOOTER_CSV).read_bytes()
    for name, data in ((f"{folder.name}.zip", packed), (Path(SCOOTER_CSV).name, bare)):
        upload(desk, "log-file", name, data)
        desk.get_by_test_id("log-upload").click()
        text = result_text(desk, "log-result")
        assert text.startswith("Imported as "), text
        names.append(desk.get_by_test_id("log-import").get_attribute("data-imported"))
    with console.api() as c:
        runs = {r["name"]: r for r in c.get("/api/runs").json()["runs"]}
    for name in names:
        assert runs[name]["kind"] == "imported"
        row = desk.locator(f'#logs-table tr[data-name="{name}"]')
        expect(row.locator('[data-outcome="kind"]')).to_have_text("imported", timeout=15000)
        o = runs[name]
        assert row.locator('[data-outcome="stop"]').inner_text() == (o["last_stop_reason"] or "–")
        if o["max_roll_deg"] is not None:
            assert row.locator('[data-outcome="roll"]').inner_text() == f"{o['max_roll_deg']:.1f}°"
        if o["distance_m"] is not None:
            assert row.locator('[data-outcome="distance"]').inner_text() == f"{o['distance_m']:.1f} m"
    # runs apart from idle recordings: no imported run is listed among them
    idle = desk.locator("#idle-table").inner_text()
    assert all(n not in idle for n in names)
    desk.locator("#logs-table").scroll_into_view_if_needed()
    desk.screenshot(path=str(artifacts / "runs-logs-view.png"))


# --------------------------------------------------------------------------- the player


def player(page: Any, key: str) -> Any:
    return page.evaluate(f"window.__scooterdeck.player.{key}")


def open_run(page: Any, name: str) -> None:
    page.locator(f'#logs-table tr[data-name="{name}"] [data-testid="open-run"]').click()
    expect(page.get_by_test_id("player")).to_have_attribute("data-state", "ready", timeout=30000)


def scene_pose(console: Any) -> dict[str, Any] | None:
    with console.api() as c:
        pose: dict[str, Any] | None = c.get("/api/scene/playback").json()["pose"]
    return pose


def orange(r: int, g: int, b: int) -> bool:
    """The played vehicle's orange (server.viser_scene.PLAYBACK_COLOUR, shaded)."""
    # the vehicle's r/g stays about 2.2 under shading; its path's orange (230, 140, 40) is 1.6
    return r > 90 and r > 1.9 * g and g > 1.5 * b + 10


def look_at_the_3d_view(desk: Any, console: Any, artifacts: Path) -> None:
    """A second tab opens the 3D view: the played vehicle is in frame (its camera follows it)."""
    page = desk.context.new_page()
    try:
        page.goto(console.base_url + "/#scene")
        expect(page.get_by_test_id("scene-status")).to_contain_text("connected", timeout=30000)
        frame = page.frame_locator("#scene-frame")
        canvas = frame.locator("canvas").first
        expect(canvas).to_be_visible(timeout=30000)
        time.sleep(4.0)  # the camera is placed on the vehicle a second or so after connecting
        page.screenshot(path=str(artifacts / "runs-player-3d.png"))
        shot = artifacts / "runs-player-3d-canvas.png"
        assert scene_pixels(frame, shot, orange) >= 8, f"no played vehicle in the 3D view (see {shot.name})"
    finally:
        page.close()


def test_the_player_scrubs_plots_map_and_3d_view(desk: Any, console: Any, artifacts: Path) -> None:
    go(desk, "logs")
    name = Path(SCOOTER_CSV).stem
    row = desk.locator("#logs-table tr[data-name]").filter(has_text=name).first
    run = row.get_attribute("data-name")
    open_run(desk, run)
    with console.api() as c:
        index = c.get(f"/api/runs/{run}/player").json()
        track = c.get(f"/api/runs/{run}/track", params={"max_points": 2000}).json()
    duration = index["t_end_s"] - index["t_start_s"]
    assert player(desk, "duration") == pytest.approx(duration)
    assert desk.get_by_test_id("player-outcome").inner_text().startswith("imported")
    plots = desk.locator('[data-testid^="player-plot-"]')
    assert plots.count() >= 3, "roll, steer and speed at least"
    assert desk.locator('[data-testid="player-plot-roll"] .u-legend').inner_text().count("on-board") == 0
    # the map holds the run's whole path
    path = desk.evaluate("window.__scooterdeck.player.map.path")
    assert path[0] == pytest.approx(track["x_m"]) and path[1] == pytest.approx(track["y_m"])
    start = (player(desk, "map.vehicle[0][0]"), player(desk, "map.vehicle[1][0]"))

    # The timeline: keyboard on the slider scrubs to the end, the map's vehicle goes with it.
    slider = desk.get_by_test_id("player-timeline")
    slider.focus()
    desk.keyboard.press("End")
    assert player(desk, "t") == pytest.approx(duration, abs=0.01)
    end = (player(desk, "map.vehicle[0][0]"), player(desk, "map.vehicle[1][0]"))
    assert math.hypot(end[0] - start[0], end[1] - start[1]) > 1.0, (start, end)
    assert desk.get_by_test_id("player-clock").inner_text().startswith(f"{duration:.1f}")
    # halfway: the vehicle is where the recorded estimate was at that time (server's frame)
    half = duration / 2
    desk.evaluate(f"window.__scooterdeck.player.seek({half})")
    est_topic = index["estimate_topic"]
    with console.api() as c:
        frame = c.get(f"/api/runs/{run}/frame", params={"t_s": index["t_start_s"] + half, "topics": est_topic}).json()
    est = frame["messages"][est_topic]
    x, y = player(desk, "map.vehicle[0][0]"), player(desk, "map.vehicle[1][0]")
    speed = max(abs(est["speed_m_s"]), 0.5)
    stride_s = duration / 2000 * 2  # the series is thinned to 2000 points: at most a step or two apart
    assert math.hypot(x - est["x_m"], y - est["y_m"]) <= speed * stride_s + 0.05, ((x, y), est)
    # a click on a plot moves the timeline to that time, and every plot's marker with it
    roll = desk.locator('[data-testid="player-plot-roll"] .u-over')
    box = roll.bounding_box()
    roll.click(position={"x": box["width"] * 0.25, "y": box["height"] / 2})
    t_click = player(desk, "t")
    assert t_click == pytest.approx(0.25 * duration, abs=0.02 * duration)
    assert float(slider.input_value()) == pytest.approx(t_click, abs=duration / 1000)

    # The 3D view: the played vehicle stands where the player is, and follows a scrub.
    desk.get_by_test_id("player-3d").check()
    desk.wait_for_function(f"Math.abs(Number(document.querySelector('#player').dataset.scene) - {t_click}) < 1e-6",
                           timeout=10000)
    pose = scene_pose(console)
    assert pose is not None and pose["run"] == run and pose["t_s"] == pytest.approx(t_click)
    dot = (player(desk, "map.vehicle[0][0]"), player(desk, "map.vehicle[1][0]"))
    assert (pose["x_m"], pose["y_m"]) == pytest.approx(dot)
    desk.evaluate(f"window.__scooterdeck.player.seek({0.75 * duration})")
    scene_at = "Number(document.querySelector('#player').dataset.scene)"
    desk.wait_for_function(f"Math.abs({scene_at} - {0.75 * duration}) < 1e-6", timeout=10000)
    assert scene_pose(console)["t_s"] == pytest.approx(0.75 * duration)  # type: ignore[index]
    desk.get_by_test_id("player").screenshot(path=str(artifacts / "runs-player.png"))
    look_at_the_3d_view(desk, console, artifacts)

    # Play runs the clock forward.
    desk.evaluate("window.__scooterdeck.player.seek(0)")
    desk.get_by_test_id("player-play").click()
    time.sleep(1.5)
    desk.get_by_test_id("player-play").click()
    assert 0.5 < player(desk, "t") < 5.0
    # Closing the player takes its vehicle out of the 3D view.
    desk.get_by_test_id("player-close").click()
    expect(desk.get_by_test_id("player")).to_be_hidden()
    deadline = time.monotonic() + 5
    while scene_pose(console) is not None:
        assert time.monotonic() < deadline, "the played vehicle stayed in the 3D view"
        time.sleep(0.1)
    assert desk.errors == []


def test_a_replayed_run_opens_with_the_recorded_trace_beside(desk: Any, console: Any, artifacts: Path) -> None:
    go(desk, "logs")
    name = Path(SCOOTER_CSV).stem
    row = desk.locator("#logs-table tr[data-name]").filter(has_text=name).first
    source = row.get_attribute("data-name")
    with console.api() as c:
        before = {r["name"] for r in c.get("/api/runs").json()["runs"]}
    row.get_by_role("button", name="Replay").click()
    expect(desk.get_by_test_id("logs-message")).to_contain_text("Replayed as", timeout=120000)
    with console.api() as c:
        runs = {r["name"]: r for r in c.get("/api/runs").json()["runs"]}
    new = [n for n in runs if n not in before]
    assert len(new) == 1 and runs[new[0]]["kind"] == "replayed" and source in new[0]
    expect(desk.locator(f'#logs-table tr[data-name="{new[0]}"] [data-outcome="kind"]')).to_have_text("replayed",
                                                                                                     timeout=15000)
    open_run(desk, new[0])
    legend = desk.locator('[data-testid="player-plot-roll"] .u-legend').inner_text()
    # our estimate beside the recorded one (a replayed import's recording is the on-board estimate)
    assert "recorded" in legend or "on-board" in legend, legend
    desk.get_by_test_id("player-timeline").focus()
    for _ in range(40):
        desk.keyboard.press("ArrowRight")
    assert player(desk, "t") > 0
    desk.get_by_test_id("player").screenshot(path=str(artifacts / "runs-player-replay.png"))
    desk.get_by_test_id("player-close").click()


# --------------------------------------------------------------------------- LabVIEW configuration.xml


def test_labview_configuration_is_imported_in_the_config_editor(
    desk: Any, console: Any, shared_reference: Path, artifacts: Path
) -> None:
    go(desk, "config")
    before = snapshot(console)["version"]
    # bad files first: refused, nothing saved
    for name, data, expected in (
        ("configuration.xml", b"<Cluster><Name>Configuration</Name><DBL><Name>Kp", "not valid XML"),
        ("binary.xml", bytes(range(256)) * 16, "not a text file"),
    ):
        upload(desk, "labview-file", name, data, "application/xml")
        desk.get_by_test_id("labview-upload").click()
        text = result_text(desk, "labview-result")
        assert "refused" in text and "Nothing was stored or changed" in text, text
        assert expected.lower() in text.lower(), text
        expect(desk.get_by_test_id("labview-save")).to_be_disabled()
    assert snapshot(console)["version"] == before
    xml = (shared_reference / RED_BIKE / "configuration.xml").read_bytes()
    upload(desk, "labview-file", "configuration.xml", xml, "application/xml")
    desk.get_by_test_id("labview-upload").click()
    text = result_text(desk, "labview-result")
    assert "change(s)" in text, text
    changes = desk.locator('[data-testid="labview-report"] [data-testid="diff-table"] tbody tr')
    assert changes.count() > 3
    paths = [changes.nth(i).get_attribute("data-path") for i in range(changes.count())]
    desk.get_by_test_id("labview-import").scroll_into_view_if_needed()
    desk.screenshot(path=str(artifacts / "runs-labview-diff.png"))
    desk.get_by_test_id("labview-save").click()
    expect(desk.get_by_test_id("labview-result")).to_contain_text("Saved as config version", timeout=15000)
    with console.api() as c:
        assert c.get("/api/status").json()["config_version"] == before + 1
        saved = c.get("/api/config").json()
        diff = c.get("/api/config/diff", params={"a": before, "b": before + 1}).json()["changes"]
    assert sorted(ch["path"] for ch in diff) == sorted(paths)
    assert saved["name"]  # still a whole, valid document
    assert desk.errors == []


def test_phone_shows_files_and_runs_without_sideways_scroll(browser: Any, console: Any, artifacts: Path) -> None:
    context = browser.new_context(viewport={"width": 390, "height": 844}, is_mobile=True, has_touch=True)
    page = context.new_page()
    try:
        page.goto(f"{console.base_url}/?token={console.viewer_token}")
        wait_ready(page)
        for view in ("logs", "trajectory", "config"):
            page.goto(f"{console.base_url}/#{view}")
            wait_ready(page)
            time.sleep(1.0)
            width = page.evaluate("document.documentElement.scrollWidth")
            page.screenshot(path=str(artifacts / f"runs-phone-{view}.png"))
            assert width <= 390, f"{view}: the page is {width} px wide on a 390 px screen"
    finally:
        context.close()
