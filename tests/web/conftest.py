"""Browser tests of the panel: Debian's chromium driven by Playwright, and the servers it talks to.

Chromium is never downloaded here: the tests use /usr/bin/chromium (installed by
``make browser`` / ``.ci/run``) and skip, with the reason printed, where it is absent.
Two servers:

- ``console``: the real ``scooterdeck serve`` process on a free loopback port, with a
  temporary data directory and known tokens (the end-to-end tests);
- ``static_console``: a minimal FastAPI app that mounts only ``server.web`` plus the
  config schema and a recording ``/api/estop`` (the panel's own behaviour: the e-stop with
  everything else failing, the schema-driven editor).

Screenshots go to ``tests/web/artifacts/`` (ignored by git).
"""

from __future__ import annotations

import contextlib
import os
import shlex
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import pytest
from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse

REPO = Path(__file__).resolve().parents[2]
ARTIFACTS = Path(__file__).resolve().parent / "artifacts"
CHROMIUM = Path("/usr/bin/chromium")
#: REFERENCE.md section 5, plus software WebGL for the 3D view.
CHROMIUM_FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--disable-quic",
    "--no-first-run",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
]
OPERATOR_TOKEN = "web-test-operator-token-0123456789"
VIEWER_TOKEN = "web-test-viewer-token-0123456789"
#: Generous: with other work on this 2-core machine `serve` has taken 55 s to answer.
START_TIMEOUT_S = 120.0


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


@pytest.fixture(scope="session")
def artifacts() -> Path:
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    return ARTIFACTS


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    """Debian's chromium, headless, through Playwright (never a downloaded browser).

    One per test module: a browser that has rendered the end-to-end tests' 3D views (in
    software) can still be busy when the next module starts, which made the static
    panel's timings flaky in the full suite.
    """
    if not CHROMIUM.exists():
        pytest.skip(f"{CHROMIUM} is absent: install Debian's chromium (make browser) to run the browser tests")
    try:
        from playwright.sync_api import sync_playwright
    except ImportError as exc:  # pragma: no cover - playwright is a test dependency
        pytest.skip(f"playwright is not installed: {exc}")
    with sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_FLAGS)
        try:
            yield b
        finally:
            b.close()


# --------------------------------------------------------------------------- the real server


@dataclass
class Console:
    """A running ``scooterdeck serve``: its URL, tokens, data directory and output."""

    port: int
    data_dir: Path
    config: Path
    process: subprocess.Popen[str] | None = None
    output: list[str] = field(default_factory=list)
    operator_token: str = OPERATOR_TOKEN
    viewer_token: str = VIEWER_TOKEN

    @property
    def base_url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    @property
    def login_url(self) -> str:
        return f"{self.base_url}/?token={self.operator_token}"

    def api(self, token: str | None = None) -> httpx.Client:
        bearer = token or self.operator_token
        return httpx.Client(base_url=self.base_url, headers={"Authorization": f"Bearer {bearer}"}, timeout=10)

    def printed(self) -> str:
        return "".join(self.output)

    def start(self) -> None:
        """Start the server and wait until it answers (fail, or skip without a runtime)."""
        env = {
            **os.environ,
            "SCOOTERDECK_OPERATOR_TOKEN": self.operator_token,
            "SCOOTERDECK_VIEWER_TOKEN": self.viewer_token,
            "PYTHONUNBUFFERED": "1",
        }
        first_line = len(self.output)
        proc = subprocess.Popen(
            _serve_command(self.port, self.data_dir, self.config),
            cwd=REPO,
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        self.process = proc

        def read() -> None:
            assert proc.stdout is not None
            for line in proc.stdout:
                self.output.append(line)

        threading.Thread(target=read, daemon=True).start()
        deadline = time.monotonic() + START_TIMEOUT_S
        while True:
            if proc.poll() is not None:
                time.sleep(0.2)
                text = "".join(self.output[first_line:])
                if "NotImplementedError" in text and "core.runtime" in text:
                    pytest.skip("the runtime is not implemented yet (server.app.default_runtime):\n" + text[-600:])
                pytest.fail(f"scooterdeck serve exited with {proc.returncode}:\n{text[-3000:]}")
            with contextlib.suppress(httpx.HTTPError):
                if httpx.get(f"{self.base_url}/api/health", timeout=1).status_code == 200:
                    return
            if time.monotonic() > deadline:
                pytest.fail(f"scooterdeck serve did not answer within {START_TIMEOUT_S} s:\n{self.printed()[-3000:]}")
            time.sleep(0.1)

    def stop(self) -> None:
        """Stop the server as Ctrl-C would (the runtime closes its recording)."""
        proc, self.process = self.process, None
        if proc is None:
            return
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=5)

    def restart(self) -> None:
        self.stop()
        self.start()


#: The browser, its software-rendered 3D view, the server and the simulated vehicle share two
#: cores here; a 3D page stalls the server for longer than the shipped 0.5 s heartbeat
#: timeout allows, which (rightly) latches "operator link lost". The watchdog itself is
#: tested in tests/server; here the panel is, so its link gets a roomier timeout.
TEST_HEARTBEAT_TIMEOUT_S = 2.0


def _test_config(directory: Path, source: str = "escooter.yaml") -> Path:
    """A shipped config (the e-scooter's by default) with the roomier heartbeat timeout."""
    import yaml

    data = yaml.safe_load((REPO / "configs" / source).read_text(encoding="utf-8"))
    data.setdefault("safety", {})["heartbeat_timeout_s"] = TEST_HEARTBEAT_TIMEOUT_S
    # likewise the loop, starved by the browser, misses deadlines (the monitor is tested in tests/core)
    data["safety"]["max_missed_deadlines"] = 1000
    path = directory / f"{Path(source).stem}-web-test.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False), encoding="utf-8")
    return path


def _serve_command(port: int, data_dir: Path, config: Path) -> list[str]:
    # SCOOTERDECK_SERVE_CMD runs the tests against another entry point with the same options.
    base = os.environ.get("SCOOTERDECK_SERVE_CMD")
    cmd = shlex.split(base) if base else [sys.executable, "-m", "scooterdeck.cli", "serve"]
    return [
        *cmd,
        "--config", str(config),
        "--host", "127.0.0.1",
        "--port", str(port),
        "--data-dir", str(data_dir),
    ]


@pytest.fixture(scope="module")
def console(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Console]:
    """The real server process, simulated drivers, fresh data directory, known tokens."""
    yield from _console(tmp_path_factory, "escooter.yaml")


@pytest.fixture(scope="module")
def segway_console(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Console]:
    """As ``console``, with the simulated segway."""
    yield from _console(tmp_path_factory, "segway.yaml")


def _console(tmp_path_factory: pytest.TempPathFactory, source: str) -> Iterator[Console]:
    con = Console(
        port=free_port(),
        data_dir=tmp_path_factory.mktemp("console-data"),
        config=_test_config(tmp_path_factory.mktemp("console-config"), source),
    )
    try:
        con.start()
        assert OPERATOR_TOKEN not in "".join(
            line for line in con.output if "open the panel" not in line
        ), "the operator token appeared in the server's output beyond the login URL"
        yield con
    finally:
        con.stop()


# --------------------------------------------------------------------------- the static panel


@dataclass
class StaticConsole:
    """The panel on a minimal app: what it received on /api/estop and PUT /api/config."""

    base_url: str
    estops: list[tuple[float, bytes]] = field(default_factory=list)
    config_puts: list[bytes] = field(default_factory=list)
    #: The config file (in configs/) that GET /api/config serves.
    config_file: str = "escooter.yaml"


@pytest.fixture(scope="session")
def static_console() -> Iterator[StaticConsole]:
    """server.web mounted on a bare FastAPI app: no status, no websockets, no runtime."""
    import uvicorn

    from core.config import config_schema, config_to_data, load_config
    from server.web import mount

    port = free_port()
    state = StaticConsole(f"http://127.0.0.1:{port}")
    app = FastAPI()

    @app.get("/api/config/schema")
    def schema() -> dict[str, Any]:
        return config_schema()

    @app.get("/api/config")
    def config() -> dict[str, Any]:
        return config_to_data(load_config(REPO / "configs" / state.config_file))

    @app.put("/api/config")
    async def put_config(request: Request) -> JSONResponse:
        state.config_puts.append(await request.body())
        return JSONResponse({"detail": "this test app saves nothing"}, status_code=500)

    @app.post("/api/estop")
    async def estop(request: Request) -> dict[str, str]:
        state.estops.append((time.monotonic(), await request.body()))
        return {"state": "ESTOP", "reason": "test"}

    mount(app, None, require_auth=False)
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning", lifespan="off"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 10
    while not server.started:
        if time.monotonic() > deadline:
            pytest.fail("the static test app did not start")
        time.sleep(0.05)
    try:
        yield state
    finally:
        server.should_exit = True
        thread.join(timeout=5)


# --------------------------------------------------------------------------- panel steps
# The steps the browser tests share: open the panel logged in, calibrate the gyro, take
# control and start. One copy here; the modules import them.

#: The operator's laptop screen the desk tests use.
DESK = {"width": 1440, "height": 900}


def expect(locator: Any) -> Any:
    """Playwright's ``expect`` (imported late: the module loads without Playwright)."""
    from playwright.sync_api import expect as pw_expect

    return pw_expect(locator)


def wait_ready(page: Any, timeout_ms: float = 20000) -> None:
    """Wait until the panel has loaded (app.js sets ``body[data-ready]`` last in its start-up)."""
    page.wait_for_function("document.body.dataset.ready === 'true'", timeout=timeout_ms)


def open_panel(browser: Any, console: Console, viewport: dict[str, int] | None = None,
               **context_options: Any) -> tuple[Any, Any]:
    """A new browser context with the panel logged in as the operator, once it is ready.

    Returns (context, page); the page's uncaught errors collect in ``page.errors``.
    """
    context = browser.new_context(viewport=viewport or DESK, **context_options)
    page = context.new_page()
    page.errors = []
    page.on("pageerror", lambda e: page.errors.append(str(e)))
    page.goto(console.login_url)
    wait_ready(page)
    return context, page


@contextlib.contextmanager
def panel(browser: Any, console: Console, viewport: dict[str, int] | None = None) -> Iterator[Any]:
    """``open_panel`` for a ``with`` block (or a module fixture): the context closes after."""
    context, page = open_panel(browser, console, viewport)
    try:
        yield page
    finally:
        context.close()


def vehicle_state(page: Any) -> str:
    """The supervisor state the panel's banner shows."""
    text: str = page.get_by_test_id("vehicle-state").inner_text()
    return text


def calibrate(console: Console, *, unless_present: bool = False) -> None:
    """Run a 1 s gyro calibration through REST and accept it (skipped when one is present
    and ``unless_present``)."""
    with console.api() as c:
        if unless_present and c.get("/api/status").json()["calibration_present"]:
            return
        assert c.post("/api/calibration/gyro", json={"duration_s": 1.0}).status_code == 200
        deadline = time.monotonic() + 20
        while c.get("/api/calibration/gyro").json()["state"] != "done":
            assert time.monotonic() < deadline, "calibration did not finish"
            time.sleep(0.2)
        assert c.post("/api/calibration/gyro/accept").status_code == 200, "accept refused"


def take_control(page: Any) -> None:
    """Press "Take control" and wait until the heartbeat link is good."""
    page.click("#take-control")
    expect(page.get_by_test_id("link-quality")).to_have_attribute("data-quality", "good", timeout=5000)


def take_control_and_start(page: Any, console: Console, *, calibrated: bool = False) -> None:
    """Take control, calibrate (unless ``calibrated``), press Start once it is enabled."""
    take_control(page)
    if not calibrated:
        calibrate(console)
    expect(page.locator("#start-run")).to_be_enabled(timeout=15000)
    page.click("#start-run")
    expect(page.get_by_test_id("vehicle-state")).to_have_text("RUNNING", timeout=5000)


def strip_figure(page: Any, fid: str) -> dict[str, str]:
    """One figure of the status strip: its value, word and level."""
    cell = page.locator(f'#strip .fig[data-fig="{fid}"]')
    return {
        "value": cell.locator(".fig-value").inner_text(),
        "word": cell.locator(".fig-word").inner_text(),
        "level": cell.get_attribute("data-level") or "",
    }


def count_pixels(png: Path, colour: Any, mask: tuple[float, float, float, float] | None = None) -> int:
    """Pixels of a screenshot for which ``colour(r, g, b)`` holds, outside ``mask`` (x, y, width, height in px)."""
    from PIL import Image

    with Image.open(png) as im:
        rgb = im.convert("RGB")
        width = rgb.width
        count = 0
        for i, (r, g, b) in enumerate(rgb.get_flattened_data()):
            if not colour(r, g, b):
                continue
            x, y = i % width, i // width
            if mask and mask[0] <= x <= mask[0] + mask[2] and mask[1] <= y <= mask[1] + mask[3]:
                continue
            count += 1
        return count


def scene_pixels(frame: Any, shot: Path, colour: Any) -> int:
    """Screenshot the 3D view's canvas (in ``frame``, the scene iframe) to ``shot`` and count
    the pixels for which ``colour(r, g, b)`` holds; viser's "software WebGL" notice (orange)
    is masked."""
    canvas = frame.locator("canvas").first
    canvas.screenshot(path=str(shot))
    box, notice = canvas.bounding_box(), None
    with contextlib.suppress(Exception):
        notice = frame.get_by_role("alert").first.bounding_box(timeout=1000)
    mask = None
    if box and notice:
        mask = (notice["x"] - box["x"], notice["y"] - box["y"], notice["width"], notice["height"])
    return count_pixels(shot, colour, mask)
