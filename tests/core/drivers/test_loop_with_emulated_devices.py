"""The runtime loop on the e-scooter config with the VESC and the GNSS emulated on ptys, the rest simulated."""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from core.config import VescDriver, ZedF9pDriver, load_config
from core.emulators import UbxEmulator, VescEmulator
from core.messages import SupervisorState
from core.runtime.runtime import Runtime

pytestmark = pytest.mark.timeout(60)

REPO = Path(__file__).resolve().parents[3]


def test_loop_polls_the_emulated_devices_and_stops_on_an_unplugged_vesc(tmp_path: Path) -> None:
    with VescEmulator() as vesc, UbxEmulator() as gnss:
        assert isinstance(vesc, VescEmulator) and isinstance(gnss, UbxEmulator)
        base = load_config(REPO / "configs/escooter.yaml")
        drivers = base.drivers.model_copy(
            update={
                "drive": VescDriver(kind="vesc", port=vesc.port, timeout_s=0.05),
                "gnss": ZedF9pDriver(kind="zed-f9p", port=gnss.port),
            }
        )
        config = base.model_copy(update={"drivers": drivers})
        rt = Runtime(config, data_dir=tmp_path, isolation="thread", record=False)
        rt.start()
        try:
            state = rt.wait_for_state(
                [SupervisorState.IDLE, SupervisorState.READY, SupervisorState.FAULT], timeout_s=20
            )
            assert state != SupervisorState.FAULT, rt.status().reason
            status = rt.status()
            assert status.drivers["drive"].startswith("vesc") and status.drivers["gnss"].startswith("zed-f9p")
            assert status.drivers["imu"].startswith("sim")
            assert gnss.valsets and gnss.valsets[-1]["CFG_RATE_MEAS"] == 100
            before = vesc.requests
            time.sleep(0.5)
            assert vesc.requests - before >= 10  # the loop polls GET_VALUES every cycle
            vesc.unplug()
            state = rt.wait_for_state([SupervisorState.FAULT, SupervisorState.ESTOP], timeout_s=5)
            reason = rt.status().reason
            assert "drive" in reason and "serial link lost" in reason
        finally:
            rt.stop()
