"""The loop process asks for real-time priority where the OS allows it, and says what it got."""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest
from runtime_testkit import escooter_config

from core.runtime.runtime import LOOP_SLICE_S, Runtime, priority_obtained, sched_slice_s
from core.sim.drivers import build_sim_drivers


@contextmanager
def _loop_process(tmp_path: Path, **runtime: Any) -> Iterator[tuple[Runtime, int]]:
    """A started e-scooter runtime whose loop runs in its own process (stopped after), and that process's pid."""
    with Runtime(escooter_config(), data_dir=tmp_path, drivers=build_sim_drivers, record=False, **runtime) as rt:
        assert rt._proc is not None
        yield rt, rt._proc.pid


@pytest.mark.skipif(not hasattr(os, "sched_getscheduler"), reason="needs POSIX scheduling calls")
def test_the_loop_process_reports_the_scheduling_it_really_has(tmp_path: Path) -> None:
    with _loop_process(tmp_path, realtime_priority=True) as (rt, pid):
        said = rt.loop_priority
        policy = os.sched_getscheduler(pid)
        if said.startswith("SCHED_FIFO"):
            assert policy == os.SCHED_FIFO and os.sched_getparam(pid).sched_priority == 10
        else:
            # not obtained: the message says why, and the process is indeed not real-time
            assert policy != os.SCHED_FIFO and "(" in said
            assert priority_obtained(said) == said.startswith("nice")


def _run_child(code: str) -> list[str]:
    """Run ``code`` in a fresh interpreter (its scheduling changes stay there); its printed lines."""
    import subprocess
    import sys

    env = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in sys.path if p))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=60)
    assert out.returncode == 0, out.stderr
    return out.stdout.splitlines()


@pytest.mark.skipif(not hasattr(os, "sched_getscheduler"), reason="needs POSIX scheduling calls")
def test_the_slice_request_keeps_policy_and_nice_and_says_what_it_got() -> None:
    lines = _run_child(
        "import os\n"
        "from core.runtime.runtime import request_loop_slice, sched_slice_s\n"
        "os.nice(5)\n"
        "print(sched_slice_s())\n"
        "print(request_loop_slice(0.3e-3))\n"
        "print(sched_slice_s())\n"
        "print(os.sched_getscheduler(0), os.getpriority(os.PRIO_PROCESS, 0))\n"
    )
    before, said, after, policy_nice = lines
    assert policy_nice == f"{os.SCHED_OTHER} 5"  # neither the policy nor the nice value changed
    if said.startswith("EEVDF slice"):
        assert said == "EEVDF slice 0.30 ms" and abs(float(after) - 0.3e-3) < 1e-12
        assert before != after  # the kernel's default slice was another
    else:
        # where the kernel lacks custom slices: the reason, and the slice as it was
        assert said.startswith("kernel default slice (") and after == before


@pytest.mark.skipif(not hasattr(os, "sched_getscheduler"), reason="needs POSIX scheduling calls")
def test_the_slice_request_leaves_a_real_time_loop_alone() -> None:
    lines = _run_child(
        "import os\n"
        "from core.runtime.runtime import request_loop_slice\n"
        "try:\n"
        "    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(3))\n"
        "except OSError:\n"
        "    print('refused')\n"
        "print(request_loop_slice(0.3e-3))\n"
        "print(os.sched_getscheduler(0), os.sched_getparam(0).sched_priority)\n"
    )
    if lines[0] == "refused":  # without privilege: a SCHED_OTHER process gets its slice as above
        assert lines[2] == f"{os.SCHED_OTHER} 0"
    else:
        said, policy_prio = lines
        assert said.startswith("kernel default slice (policy ")
        assert policy_prio == f"{os.SCHED_FIFO} 3"


@pytest.mark.skipif(not hasattr(os, "sched_getscheduler"), reason="needs POSIX scheduling calls")
@pytest.mark.parametrize("slice_s", [LOOP_SLICE_S, None])
def test_the_loop_process_without_real_time_priority_runs_with_the_slice_it_reports(
    tmp_path: Path, slice_s: float | None
) -> None:
    with _loop_process(tmp_path, loop_slice_s=slice_s) as (rt, pid):
        said = rt.loop_priority
        assert os.sched_getscheduler(pid) == os.SCHED_OTHER and said.startswith("normal")
        assert not priority_obtained(said)  # a slice is not real-time priority: serve still warns
        got = sched_slice_s(pid)
        if slice_s is None:
            assert "slice" not in said and (got is None or abs(got - LOOP_SLICE_S) > 1e-9)
        elif "EEVDF slice" in said:
            assert said.startswith(f"normal; EEVDF slice {LOOP_SLICE_S * 1e3:.2f} ms")
            assert got is not None and abs(got - LOOP_SLICE_S) < 1e-12
        else:
            assert said.startswith("normal; kernel default slice (")
            assert got is None or abs(got - LOOP_SLICE_S) > 1e-9


@pytest.mark.skipif(not hasattr(os, "getsid"), reason="needs POSIX sessions")
@pytest.mark.parametrize("own_session", [True, False])
def test_the_loop_process_runs_in_a_session_of_its_own(tmp_path: Path, own_session: bool) -> None:
    with _loop_process(tmp_path, own_session=own_session) as (rt, pid):
        if own_session:
            assert os.getsid(pid) == pid != os.getsid(0)
            assert "own session" in rt.loop_priority
            if Path("/proc/self/autogroup").exists() and "autogroup" in rt.loop_priority:
                # its own scheduling group, not the host's
                assert Path(f"/proc/{pid}/autogroup").read_text() != Path("/proc/self/autogroup").read_text()
        else:
            assert os.getsid(pid) == os.getsid(0) and "own session" not in rt.loop_priority
        assert rt.status().state is not None  # the loop answers across the sessions
