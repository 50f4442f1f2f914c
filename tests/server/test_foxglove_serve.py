"""``scooterdeck serve --foxglove-port``: its arguments, and the refusal of a non-loopback bind."""

from __future__ import annotations

import io
from pathlib import Path

from server_testkit import REPO

from scooterdeck.cli import build_parser
from server.app import serve


def test_foxglove_is_off_by_default_and_takes_a_port() -> None:
    args = build_parser().parse_args(["serve"])
    assert args.foxglove_port is None and args.foxglove_allow_remote is False
    args = build_parser().parse_args(["serve", "--foxglove-port", "8765", "--foxglove-allow-remote"])
    assert args.foxglove_port == 8765 and args.foxglove_allow_remote is True


def test_a_non_loopback_foxglove_bind_is_refused_before_anything_starts(tmp_path: Path) -> None:
    out = io.StringIO()
    data = tmp_path / "data"

    def no_runtime(*_: object) -> object:
        raise AssertionError("the runtime must not start")

    code = serve(REPO / "configs" / "escooter.yaml", "0.0.0.0", 8000, data, foxglove_port=8765,
                 runtime_factory=no_runtime, out=out)  # type: ignore[arg-type]
    assert code == 2
    text = out.getvalue()
    assert "no authentication" in text and "--foxglove-allow-remote" in text
    assert not data.exists()  # nothing created
