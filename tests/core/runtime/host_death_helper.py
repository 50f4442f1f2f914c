"""A host for the loop process that a test can SIGKILL, with drivers that log what they were told.

Run as ``python host_death_helper.py DATA_DIR LOG``: starts a process-isolated runtime on
the simulated e-scooter whose pipeline never reports standstill (a stop that would not
end by itself), starts a run, prints ``RUNNING <loop pid>`` and waits to be killed. Every
drive command and deactivation in the loop process is appended to LOG with the parent
pid and the (system-wide) monotonic time at that moment, so the test can tell what the
loop did after its host died.
"""

from __future__ import annotations

import dataclasses
import os
import sys
import time
from pathlib import Path
from typing import Any

from runtime_testkit import escooter_config

from core.config import ScooterdeckConfig
from core.control.pipeline import PipelineMode, PipelineOutput, SensorFrame
from core.control.pipelines import make_pipeline
from core.drivers.base import DriverSet
from core.messages import OperatorCommand
from core.sim.drivers import build_sim_drivers

LOG_ENV = "CORESAFE_DRIVE_LOG"


def _log(text: str) -> None:
    with open(os.environ[LOG_ENV], "a", encoding="utf-8") as f:
        f.write(f"{os.getppid()} {time.monotonic():.6f} {text}\n")


def logging_drivers(config: ScooterdeckConfig) -> DriverSet:
    drivers = build_sim_drivers(config)
    drive: Any = drivers.drive
    write, deactivate = drive.write, drive.deactivate

    def logged_write(command: Any) -> None:
        _log(f"write {command.mode} {command.value:.3f}")
        write(command)

    def logged_deactivate() -> None:
        _log("deactivate")
        deactivate()

    drive.write, drive.deactivate = logged_write, logged_deactivate
    return drivers


class NeverStill:
    """The real pipeline, but it never reports standstill: a stop that does not end by itself."""

    def __init__(self, config: ScooterdeckConfig) -> None:
        self.inner = make_pipeline(config)

    def reset(self) -> None:
        self.inner.reset()

    def step(self, frame: SensorFrame, command: OperatorCommand, mode: PipelineMode, dt_s: float) -> PipelineOutput:
        out = self.inner.step(frame, command, mode, dt_s)
        return dataclasses.replace(out, standstill=False)


def never_still(config: ScooterdeckConfig) -> NeverStill:
    return NeverStill(config)


def main(data_dir: str, log: str) -> None:
    from core.runtime.runtime import Runtime

    os.environ[LOG_ENV] = log
    rt = Runtime(escooter_config(), data_dir=Path(data_dir), drivers=logging_drivers, pipeline=never_still,
                 record=False)
    rt.start()
    time.sleep(0.5)
    rt.start_run(2.5)
    print(f"RUNNING {rt._proc.pid if rt._proc else 0}", flush=True)
    time.sleep(600)


if __name__ == "__main__":
    import host_death_helper  # the factories must pickle by their module's name, not __main__

    host_death_helper.main(sys.argv[1], sys.argv[2])
