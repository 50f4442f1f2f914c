"""``serve`` asks for real-time priority for the loop and says when it could not; it freezes its start-up objects."""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
from pathlib import Path

import pytest
from server_testkit import REPO

from core.runtime.runtime import REALTIME_PRIORITY
from scooterdeck.commands.serve import register
from server.app import SERVER_NICE, SERVER_RT_PRIORITY, priority_message, raise_server_priority


def test_serve_warns_when_real_time_priority_was_not_obtained() -> None:
    class Got:
        loop_priority = "SCHED_FIFO 10"

    class Refused:
        loop_priority = "normal (SCHED_FIFO refused (Operation not permitted: needs CAP_SYS_NICE or an rtprio limit))"

    assert priority_message(Got(), True) == "loop priority: SCHED_FIFO 10"
    warning = priority_message(Refused(), True)
    assert warning.startswith("WARNING: loop priority: normal") and "CAP_SYS_NICE" in warning
    assert priority_message(Refused(), False) == "loop priority: normal (--no-realtime)"


def test_serve_has_the_realtime_switch() -> None:
    parser = argparse.ArgumentParser()
    register(parser.add_subparsers())
    assert parser.parse_args(["serve"]).realtime is True
    assert parser.parse_args(["serve", "--no-realtime"]).realtime is False


def test_the_server_rises_only_above_a_real_time_loop() -> None:
    assert raise_server_priority("nice -10 (SCHED_FIFO refused)").startswith("server priority: normal")
    assert raise_server_priority(None).startswith("server priority: normal")
    assert 0 < SERVER_RT_PRIORITY < REALTIME_PRIORITY  # real-time, and below the loop
    # in a child process: the scheduling of every thread (one started before, one after), or
    # the refusal and the fallback said plainly
    code = (
        "import os, threading\n"
        "from server.app import raise_server_priority\n"
        "e = threading.Event(); t = threading.Thread(target=e.wait); t.start()\n"
        "print(raise_server_priority('SCHED_FIFO 10'))\n"
        "t2 = threading.Thread(target=e.wait); t2.start()\n"
        "for tid in (0, t.native_id, t2.native_id):\n"
        "    print(os.sched_getscheduler(tid), os.sched_getparam(tid).sched_priority,"
        " os.getpriority(os.PRIO_PROCESS, tid))\n"
        "e.set(); t.join(); t2.join()\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                         env={**os.environ}, check=True).stdout.splitlines()
    threads = [line.split() for line in out[1:]]
    assert len(threads) == 3, out
    if out[0].startswith(f"server priority: SCHED_RR {SERVER_RT_PRIORITY}"):
        assert all(t[:2] == [str(os.SCHED_RR), str(SERVER_RT_PRIORITY)] for t in threads), out
    elif out[0].startswith(f"WARNING: server priority: nice {SERVER_NICE}"):
        assert f"SCHED_RR {SERVER_RT_PRIORITY} refused" in out[0]
        assert all(t == [str(os.SCHED_OTHER), "0", str(SERVER_NICE)] for t in threads), out
    else:
        assert out[0].startswith("WARNING: server priority: normal"), out
        assert "refused" in out[0], out


def test_the_fallback_when_real_time_is_refused(monkeypatch: pytest.MonkeyPatch) -> None:
    """Without the right to real-time scheduling: nice -10 where allowed, else normal; each a warning."""
    asked: list[tuple[str, int]] = []

    def refuse(*_: object) -> None:
        raise PermissionError(1, "Operation not permitted")

    def nice(_which: int, tid: int, level: int) -> None:
        asked.append(("nice", level))

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    monkeypatch.setattr(os, "setpriority", nice)
    said = raise_server_priority("SCHED_FIFO 10")
    assert said.startswith(f"WARNING: server priority: nice {SERVER_NICE}"), said
    assert f"SCHED_RR {SERVER_RT_PRIORITY} refused: Operation not permitted" in said
    assert asked and all(a == ("nice", SERVER_NICE) for a in asked), asked
    monkeypatch.setattr(os, "setpriority", refuse)
    said = raise_server_priority("SCHED_FIFO 10")
    assert said.startswith("WARNING: server priority: normal"), said
    assert f"nice {SERVER_NICE} refused" in said and f"SCHED_RR {SERVER_RT_PRIORITY} refused" in said


def test_serve_freezes_its_start_up_objects_before_serving(tmp_path: Path) -> None:
    """A full collection must not walk the imports, app and scene while the server answers e-stops
    (it stopped every thread for 78 ms under the bench's load; docs/runtime.md, the e-stop path)."""
    code = (
        "import gc, io, sys\n"
        "from pathlib import Path\n"
        "import uvicorn\n"
        f"sys.path.insert(0, {str(REPO / 'tests' / 'server')!r})\n"
        "from server_testkit import FakeRuntime\n"
        "from server.app import serve\n"
        "seen = []\n"
        "uvicorn.Server.run = lambda self, sockets=None: seen.append(gc.get_freeze_count())\n"
        "before = gc.get_freeze_count()\n"
        f"data = Path({str(tmp_path)!r})\n"
        "code = serve(Path('configs/escooter.yaml'), '127.0.0.1', 0, data, out=io.StringIO(),\n"
        "             runtime_factory=lambda store, s: FakeRuntime(store.latest()[1], s.runs_dir),\n"
        "             realtime_priority=False)\n"
        "print('frozen:', code, before, *seen, flush=True)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=REPO,
                         env={**os.environ}, check=True).stdout.splitlines()
    line = next(x for x in out if x.startswith("frozen:"))  # viser prints its own lines too
    code_, before, frozen = (int(x) for x in line.split()[1:])
    assert code_ == 0 and before == 0
    assert frozen > 10_000  # the start-up objects, out of the collector's sight when serving begins
