"""The loop process asks for real-time priority where the OS allows it, and says what it got."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from runtime_testkit import escooter_config

from core.runtime.runtime import Runtime, priority_obtained
from core.sim.drivers import build_sim_drivers


@pytest.mark.skipif(not hasattr(os, "sched_getscheduler"), reason="needs POSIX scheduling calls")
def test_the_loop_process_reports_the_scheduling_it_really_has(tmp_path: Path) -> None:
    rt = Runtime(escooter_config(), data_dir=tmp_path, drivers=build_sim_drivers, record=False,
                 realtime_priority=True)
    rt.start()
    try:
        assert rt._proc is not None
        pid = rt._proc.pid
        said = rt.loop_priority
        policy = os.sched_getscheduler(pid)
        if said.startswith("SCHED_FIFO"):
            assert policy == os.SCHED_FIFO and os.sched_getparam(pid).sched_priority == 10
        else:
            # not obtained: the message says why, and the process is indeed not real-time
            assert policy != os.SCHED_FIFO and "(" in said
            assert priority_obtained(said) == said.startswith("nice")
    finally:
        rt.stop()
