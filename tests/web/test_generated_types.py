"""The browser's types and constants come from the Python models: the generated file is current,
and nothing in web/ copies a state list, a topic table or a trajectory formula by hand."""

from __future__ import annotations

import re
from pathlib import Path

from core.messages import SupervisorState
from core.runtime.topics import TOPICS
from server import gen_web_types

WEB = Path(__file__).resolve().parents[2] / "web"


def test_generated_file_is_current() -> None:
    assert gen_web_types.main(["--check"]) == 0, "run `python -m server.gen_web_types` and commit the result"


def test_generated_file_carries_the_models() -> None:
    text = gen_web_types.OUT.read_text(encoding="utf-8")
    for state in SupervisorState:
        assert f'"{state.value}"' in text
    for t in TOPICS:
        assert f'"{t.name}"' in text
    assert "@typedef {Object} StatusResponse" in text and "@typedef {Object} ReferencePath" in text


def test_a_stale_file_is_detected(tmp_path: Path) -> None:
    stale = tmp_path / "messages.js"
    stale.write_text(gen_web_types.render().replace('"RUNNING"', '"DRIVING"'), encoding="utf-8")
    assert gen_web_types.main(["--check", "--out", str(stale)]) == 1


def hand_written_js() -> list[Path]:
    return [p for p in WEB.rglob("*.js") if "node_modules" not in p.parts and "generated" not in p.parts]


def test_nothing_is_hand_copied_into_web() -> None:
    states = {s.value for s in SupervisorState}
    for path in hand_written_js():
        text = path.read_text(encoding="utf-8")
        # a copy of the list of supervisor states (a few named in a condition are no copy)
        for literal in re.findall(r"\[([^\[\]]*)\]", text):
            named = set(re.findall(r'"([A-Z]+)"', literal)) & states
            assert len(named) < len(states) - 1, f"{path.name} lists the supervisor states: [{literal}]"
        # a topic table: two topic names as object keys
        assert not re.search(r'"/[a-z/_]+"\s*:\s*"[a-z]+",\s*\n?\s*"/[a-z/_]+"\s*:', text), f"{path.name} maps topics"
        # a trajectory formula (the served reference path is drawn instead)
        assert "wavelength_m" not in text and "amplitude_m" not in text, f"{path.name} computes a trajectory"
