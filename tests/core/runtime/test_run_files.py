"""Every run gets an MCAP file of its own: it starts with RUNNING, ends with the stop, is complete."""

from __future__ import annotations

import json
import time
from pathlib import Path

from mcap.reader import make_reader

from core.config import load_config
from core.messages import SupervisorState
from core.runtime.api import Refused
from core.runtime.recorder import list_runs
from core.runtime.runtime import Runtime
from core.sim.drivers import build_sim_drivers

CONFIGS = Path(__file__).resolve().parents[3] / "configs"


def _events(path: Path) -> list[dict[str, str]]:
    with path.open("rb") as f:
        reader = make_reader(f)  # refuses a file without its footer
        return [
            json.loads(message.data)
            for _, channel, message in reader.iter_messages()
            if channel.topic == "/supervisor/events"
        ]


def _start(rt: Runtime) -> None:
    deadline = time.monotonic() + 10.0
    while True:
        try:
            rt.start_run(speed_m_s=0.0)
            return
        except Refused as exc:
            assert time.monotonic() < deadline, f"the segway never became startable: {exc}"
            time.sleep(0.05)


def test_each_run_has_its_own_complete_file(tmp_path: Path) -> None:
    base = load_config(CONFIGS / "segway.yaml")
    gyro = base.calibration.gyro.model_copy(update={"obtained_at": "2026-01-01T00:00:00Z", "method": "manual"})
    # Generous timing limits: this test is about files, not about a loaded machine's timing.
    staleness = base.safety.staleness.model_copy(update={"imu_s": 2.0, "wheels_s": 2.0})
    safety = base.safety.model_copy(update={"max_loop_overruns": 1000, "max_missed_deadlines": 1000,
                                            "staleness": staleness})
    config = base.model_copy(
        update={"calibration": base.calibration.model_copy(update={"gyro": gyro}), "safety": safety}
    )
    with Runtime(config, data_dir=tmp_path, drivers=build_sim_drivers, isolation="thread", fsync=False) as rt:
        rt.wait_for_state([SupervisorState.READY], timeout_s=20.0)
        for _ in range(2):
            _start(rt)
            time.sleep(0.3)
            assert rt.status().state == SupervisorState.RUNNING, [e.reason for e in rt.events()]
            rt.stop_run("test stop")
            rt.wait_for_state([SupervisorState.READY], timeout_s=20.0)
            time.sleep(0.3)  # let the recorder thread take the transition
            # the run just ended is finished and listed for download while the runtime goes on
            finished = {r.name for r in rt.runs() if not r.active}
            assert rt.run_recording_paths[-1].stem in finished
        runs = rt.run_recording_paths
        every = rt.recording_paths
    assert len(runs) == 2
    assert every == sorted(tmp_path.glob("*.mcap"))  # names sort in recording order
    assert len(every) == 5  # before, run 1, between, run 2, after
    for path in runs:
        events = _events(path)
        assert (events[0]["previous"], events[0]["state"]) == ("READY", "RUNNING")
        assert (events[-1]["previous"], events[-1]["state"]) == ("STOPPING", "READY")
    for path in every:
        _events(path)  # every file of the session is complete
    # the listing tells each run's file from the idle stretches around them
    kinds = {r.name: r.kind for r in list_runs(tmp_path)}
    assert {kinds[p.stem] for p in runs} == {"run"}
    assert {kinds[p.stem] for p in every if p not in runs} == {"idle"}
