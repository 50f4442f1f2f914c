"""``scooterdeck serve``: its arguments and defaults, seeding the store, what it prints at start-up."""

from __future__ import annotations

import io
import subprocess
import sys
from pathlib import Path

import pytest
from server_testkit import OPERATOR, REPO, FakeRuntime, make_served

from core.config import ScooterdeckConfig
from core.config_store import ConfigStore
from scooterdeck.cli import build_parser
from server.app import login_url, seed_store, startup_messages
from server.settings import is_loopback


def test_serve_is_a_command_with_the_issue_defaults() -> None:
    args = build_parser().parse_args(["serve"])
    assert (args.config, args.host, args.port, args.data_dir) == (
        Path("configs/escooter.yaml"), "127.0.0.1", 8000, Path("data"))
    args = build_parser().parse_args(["serve", "--config", "x.yaml", "--host", "0.0.0.0", "--port", "9001",
                                      "--data-dir", "/tmp/d"])
    assert (args.config, args.host, args.port, args.data_dir) == (Path("x.yaml"), "0.0.0.0", 9001, Path("/tmp/d"))


@pytest.mark.parametrize("port", ["0", "65536", "http"])
def test_bad_port_is_refused(port: str) -> None:
    with pytest.raises(SystemExit):
        build_parser().parse_args(["serve", "--port", port])


def test_help_does_not_import_the_server() -> None:
    code = ("import sys; from scooterdeck.cli import build_parser; build_parser(); "
            "print('fastapi' in sys.modules, 'uvicorn' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False", "False"]


def test_store_is_seeded_once_from_the_config(tmp_path: Path) -> None:
    store = ConfigStore(tmp_path / "config")
    out = io.StringIO()
    assert seed_store(store, REPO / "configs" / "escooter.yaml", out) == (1, True)
    assert "seeded" in out.getvalue()
    # later starts keep the store, whatever --config says
    assert seed_store(store, REPO / "configs" / "segway.yaml", io.StringIO()) == (1, False)
    assert store.get(1).vehicle.kind == "escooter"


@pytest.mark.parametrize(("host", "loopback"), [("127.0.0.1", True), ("127.0.0.2", True), ("::1", True),
                                                ("localhost", True), ("0.0.0.0", False), ("192.168.1.20", False),
                                                ("::", False), ("scooter.local", False)])
def test_loopback_detection(host: str, loopback: bool) -> None:
    assert is_loopback(host) is loopback


def test_startup_prints_the_login_url_and_warns_off_loopback(tmp_path: Path, escooter: ScooterdeckConfig) -> None:
    client, _, _, _ = make_served(tmp_path, escooter)
    quiet = startup_messages(client.app, "127.0.0.1", 8000)  # type: ignore[arg-type]
    assert quiet[-1] == f"open the panel as operator: http://127.0.0.1:8000/?token={OPERATOR}"
    assert not any("WARNING" in line for line in quiet)
    loud = startup_messages(client.app, "0.0.0.0", 8000)  # type: ignore[arg-type]
    assert any(line.startswith("WARNING: listening on 0.0.0.0, NOT loopback") for line in loud)
    assert loud[-1].endswith(f"http://127.0.0.1:8000/?token={OPERATOR}")
    assert not any(OPERATOR in line for line in loud[:-1])  # the token only in the URL


def test_login_url_brackets_ipv6() -> None:
    assert login_url("::1", 8000, "t") == "http://[::1]:8000/?token=t"


def test_fake_runtime_is_a_served_runtime(tmp_path: Path, escooter: ScooterdeckConfig) -> None:
    rt = FakeRuntime(escooter, tmp_path)
    assert rt.now() >= 0 and rt.bus is not None
