"""Process isolation, as ``scooterdeck serve`` and ``scooterdeck run`` use it, in real time.

The loop runs in its own process with the configured (simulated) drivers and the real
pipeline; requests, e-stop and heartbeats cross the process boundary; the recording is
written by the host. These run the real paced loop, so they take seconds; they check
order and content, never timing.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import jsonschema
import pytest
from runtime_testkit import REPO, escooter_config, read_messages, wait_until

from core.messages import SupervisorState
from core.runtime.api import Refused
from core.runtime.recorder import has_footer, recover_directory
from core.runtime.runtime import Runtime
from tests.proctools import proc_stats

S = SupervisorState
pytestmark = pytest.mark.slow


def start_when_ready(rt: Runtime, speed: float, timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            rt.start_run(speed)
            return
        except Refused as exc:
            if time.monotonic() > deadline:
                raise AssertionError(exc.reason) from None
            time.sleep(0.05)


def test_process_isolated_run_estop_reset_and_recording(tmp_path: Path, shared_reference: Path) -> None:
    rt = Runtime(escooter_config(), data_dir=tmp_path, isolation="process", require_operator=True, fsync=False)
    rt.estop("pressed before the loop existed", "estop:early")  # latches even before start()
    rt.start()
    try:
        assert rt.child_info["pid"] != os.getpid()
        rt.wait_for_state(S.ESTOP, 30)
        assert rt.status().reason == "pressed before the loop existed"
        rt.reset_estop("operator:test")
        with pytest.raises(Refused, match="no operator holds control"):
            rt.start_run(2.5)
        rt.set_operator("alice")
        beating = threading.Event()

        def beat() -> None:
            while not beating.wait(0.05):
                rt.heartbeat()

        t = threading.Thread(target=beat, daemon=True)
        t.start()
        start_when_ready(rt, 2.5)
        time.sleep(1.5)
        status = rt.status()
        assert status.state == S.RUNNING, f"{status.state}: {status.reason}"
        assert rt.status().drivers["steering"] == "sim (active)"
        threading.Thread(target=rt.estop, args=("remote e-stop", "estop:test-client")).start()
        rt.wait_for_state(S.ESTOP, 10)
        wait_until(lambda: "standstill reached" in rt.status().reason, timeout_s=30, what="standstill")
        rt.reset_estop("operator:test")
        assert rt.status().state == S.READY
        time.sleep(0.3)
        assert rt.status().state == S.READY  # a reset never restarts motion
        beating.set()
    finally:
        summary = rt.stop()
    assert summary is not None and summary.cycles > 100
    paths = rt.recording_paths
    assert paths and all(has_footer(p) for p in paths)
    events = [m for _, m in read_messages(paths, ["/supervisor/events"])]
    estops = [e for e in events if e["state"] == "ESTOP"]
    assert [e["source"] for e in estops] == ["estop:early", "estop:test-client"]
    assert estops[1]["previous"] == "RUNNING" and estops[1]["stop_category"] == 1
    assert events[-1]["state"] == "READY" and events[-1]["source"] == "operator:test"
    schemas = {n: json.loads((shared_reference / "foxglove-schemas" / f"{n}.json").read_text())
               for n in ("FrameTransform", "LocationFix", "Log")}
    topic_schema = {"/tf": "FrameTransform", "/gnss/fix": "LocationFix", "/log": "Log"}
    seen = set()
    validators = {k: jsonschema.Draft202012Validator(v) for k, v in schemas.items()}
    for topic, msg in read_messages(paths, list(topic_schema)):
        validators[topic_schema[topic]].validate(msg)
        seen.add(topic)
    assert seen == set(topic_schema)


def _children(pid: int) -> list[int]:
    return [child for child, stat in proc_stats().items() if int(stat.rsplit(")", 1)[1].split()[1]) == pid]


def _alive(pid: int) -> bool:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


def test_host_killed_the_loop_process_stops_and_the_recording_recovers(tmp_path: Path) -> None:
    """SIGKILL the host of ``scooterdeck run``: the loop process e-stops and exits; the file recovers."""
    cfg = REPO / "configs" / "escooter.yaml"
    proc = subprocess.Popen(
        [sys.executable, "-m", "scooterdeck.cli", "run", "--config", str(cfg), "--duration", "60",
         "--out", str(tmp_path), "--calibrate", "0.5", "--speed", "2.5"],
        cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )
    try:
        wait_until(lambda: _children(proc.pid), timeout_s=60, what="the loop process")
        (child,) = _children(proc.pid)
        def recorded_bytes() -> int:
            # only the file being written (a finished file, e.g. the one before the run, has
            # its footer and does not count)
            return sum(p.stat().st_size for p in tmp_path.glob("*.mcap") if not has_footer(p))

        # the loop running and a few flushed seconds in the file (about 14 kB/s at 100 Hz)
        wait_until(lambda: recorded_bytes() > 40_000, timeout_s=90, what="a few seconds of recording")
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    wait_until(lambda: not _alive(child), timeout_s=30, what="the orphaned loop process to stop")
    # The run has a file of its own (the recorder rotates at its start): the one being
    # written when the host died is the one without a footer.
    (path,) = [p for p in tmp_path.glob("*.mcap") if not has_footer(p)]
    (report,) = recover_directory(tmp_path)
    assert not report.deleted and report.messages > 100
    assert has_footer(path)
    cycles = [m for _, m in read_messages(path, ["/loop/cycle"])]
    assert cycles and [c["cycle"] for c in cycles] == list(range(cycles[0]["cycle"], cycles[-1]["cycle"] + 1))


def _broken_drivers(config: object) -> object:
    raise OSError("no such device: /dev/ttyACM9")


def test_a_loop_process_that_cannot_start_says_why(tmp_path: Path) -> None:
    rt = Runtime(escooter_config(), data_dir=tmp_path, isolation="process", drivers=_broken_drivers,
                 pipeline=_broken_drivers, fsync=False)
    with pytest.raises(RuntimeError, match="no such device"):
        rt.start()
    assert rt.recorder is not None and rt.recorder.path is not None and has_footer(rt.recorder.path)
    with pytest.raises(Refused):
        rt.start_run(1.0)
