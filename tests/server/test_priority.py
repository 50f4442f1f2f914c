"""``serve`` asks for real-time priority for the loop and says when it could not."""

from __future__ import annotations

import argparse

from scooterdeck.commands.serve import register
from server.app import priority_message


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
