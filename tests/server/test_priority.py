"""``serve`` asks for real-time priority for the loop and says when it could not."""

from __future__ import annotations

import argparse
import os
import subprocess
import sys

from scooterdeck.commands.serve import register
from server.app import SERVER_NICE, priority_message, raise_server_priority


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
    # in a child process: the level of every thread, or the refusal said plainly
    code = (
        "import os, threading\n"
        "from server.app import raise_server_priority\n"
        "e = threading.Event(); t = threading.Thread(target=e.wait); t.start()\n"
        "print(raise_server_priority('SCHED_FIFO 10'))\n"
        "print(os.getpriority(os.PRIO_PROCESS, 0), os.getpriority(os.PRIO_PROCESS, t.native_id))\n"
        "e.set(); t.join()\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                         env={**os.environ}, check=True).stdout.splitlines()
    if out[0].startswith("WARNING"):
        assert f"nice {SERVER_NICE} refused" in out[0]
    else:
        assert out[0].startswith(f"server priority: nice {SERVER_NICE}")
        assert out[1].split() == [str(SERVER_NICE), str(SERVER_NICE)], out
