"""The e-stop does not wait for the next period: the loop's wait wakes on it (issue 11 item 5).

Also: a reset queued in the same cycle as an e-stop request never undoes it, and a
control take-over is recorded by the supervisor. These check where on the deadline grid
the stop latched and what was recorded, never how fast (timings are in the bench).
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import pytest
from runtime_testkit import escooter_config

from core.messages import SupervisorEvent, SupervisorState
from core.runtime.api import Refused
from core.runtime.link import LocalLink, SharedEstopLatch, shared_doubles
from core.runtime.loop import Request
from core.runtime.runtime import Runtime
from core.runtime.supervisor import Supervisor
from core.runtime.topics import LoopCycle

S = SupervisorState
PERIOD_S = 0.1


def slow_config():  # type: ignore[no-untyped-def]
    cfg = escooter_config()
    tasks = cfg.tasks.model_copy(update={"control_period_s": PERIOD_S, "imu_period_s": 0.01})
    return cfg.model_copy(update={"tasks": tasks})


@pytest.mark.parametrize("isolation", ["process"])  # thread isolation does not wake its wait (docs/runtime.md)
def test_an_estop_latches_between_deadlines_not_at_the_next_one(tmp_path: Path, isolation: str) -> None:
    rt = Runtime(slow_config(), data_dir=tmp_path, isolation=isolation, fsync=False)  # type: ignore[arg-type]
    cycles = rt.bus.subscribe(["/loop/cycle"])
    events = rt.bus.subscribe(["/supervisor/events"])
    rt.start()
    try:
        rt.wait_for_state((S.IDLE, S.READY), 30)
        grid: float | None = None
        deadline = time.monotonic() + 10
        while grid is None and time.monotonic() < deadline:
            for env in cycles.poll():
                if isinstance(env.message, LoopCycle):
                    grid = env.message.t_s - env.message.lateness_s  # a deadline: t0 + k * period
            time.sleep(0.01)
        assert grid is not None
        # ask for the stop in the middle of a period
        now = rt.now()
        phase = ((now - grid) / PERIOD_S) % 1.0
        time.sleep(((0.5 - phase) % 1.0) * PERIOD_S)
        rt.estop("mid-period stop", "estop:test")
        rt.wait_for_state(S.ESTOP, 10)
        time.sleep(0.05)
        latched = [e.message for e in events.poll()
                   if isinstance(e.message, SupervisorEvent) and e.message.state == S.ESTOP]
        assert latched and latched[0].reason == "mid-period stop"
        offset = ((latched[0].t_s - grid) / PERIOD_S) % 1.0
        # on the grid (offset ~0 or ~1) is where the next control cycle would have latched it
        assert 0.05 < offset < 0.95, f"latched at {offset:.3f} of a period after a deadline"
    finally:
        rt.stop()


def test_a_reset_in_the_same_cycle_as_an_estop_request_is_refused() -> None:
    cfg = escooter_config()
    sup = Supervisor(cfg, latch=LocalLink().latch)
    sup.boot(0.0)
    sup.estop("first", "estop:a")
    assert sup.service_estop(0.01) and sup.state == S.ESTOP
    # the e-stop is pressed again and a reset was queued in the same cycle: the reset loses
    sup.estop("again", "estop:b")
    sup.service_estop(0.02)
    with pytest.raises(Refused, match="in this very cycle"):
        sup.reset(0.02, "op")
    assert sup.state == S.ESTOP
    sup.reset(0.03, "op")  # the next cycle it may
    assert sup.state == S.READY


def test_a_reset_queued_with_a_new_estop_never_reports_ready(tmp_path: Path) -> None:
    """The loop handles the e-stop first and the queued reset after it, in one cycle."""
    rt = Runtime(escooter_config(), data_dir=tmp_path, isolation="thread", fsync=False)
    rt.start()
    try:
        rt.wait_for_state(S.READY, 30)
        rt.estop("pressed", "estop:test")
        rt.wait_for_state(S.ESTOP, 10)
        loop = rt._loop
        assert loop is not None
        answers: list[tuple[bool, object]] = []
        # both arrive before one cycle: the reset request and a new e-stop press
        link = rt._local
        assert link is not None
        link.put(Request("reset", {"source": "op"}, lambda ok, v: answers.append((ok, v))))
        link.latch.request("pressed again", "estop:test")
        deadline = time.monotonic() + 5
        while not answers and time.monotonic() < deadline:
            time.sleep(0.005)
        assert answers and answers[0][0] is False and "this very cycle" in str(answers[0][1])
        assert rt.status().state == S.ESTOP
    finally:
        rt.stop()


def test_a_take_over_is_recorded() -> None:
    cfg = escooter_config()
    seen: list[SupervisorEvent] = []
    sup = Supervisor(cfg, latch=LocalLink().latch, emit=seen.append)
    sup.boot(0.0)
    sup.set_operator(0.1, "alice")
    sup.set_operator(0.2, "bob")
    notes = [e for e in seen if "taken over" in e.reason]
    assert notes and "bob" in notes[0].reason and "alice" in notes[0].reason


def test_the_shared_latch_is_the_pipe_and_eof_latches_once() -> None:
    shm_fd, shm = shared_doubles(4)
    r, w = os.pipe()
    try:
        host = SharedEstopLatch(shm, w, reader=False)
        loop = SharedEstopLatch(shm, r, reader=True)
        assert not loop.pending()
        host.request("one", "a")
        assert loop.pending() and loop.wake_fd == r
        assert loop.drain() == [("one", "a")]
        shm[0] = 1.0  # a late flag without a line is not a second request
        assert not loop.pending()
        os.close(w)
        w = -1
        assert loop.pending()
        assert loop.drain() == [("the runtime host closed the e-stop pipe", "runtime")]
        assert not loop.pending() and loop.wake_fd is None  # never again: no busy wake-ups
    finally:
        os.close(r)
        if w >= 0:
            os.close(w)
        os.close(shm_fd)
