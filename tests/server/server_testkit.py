"""Test kit for the server tests: a fake runtime, a served app around it, clients with each role.

``FakeRuntime`` implements ``RuntimeApi`` with a tiny state machine, for the tests that
check the server's own rules (auth, validation, control ownership) quickly and exactly;
the tests that need the vehicle's behaviour use the real runtime with simulated drivers.
"""

from __future__ import annotations

import io
import threading
import time
import zipfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from fastapi.testclient import TestClient

from core.config import ScooterdeckConfig, non_live_changes
from core.config_store import ConfigStore
from core.messages import LoopStats, OperatorCommand, SupervisorEvent, SupervisorState, SupervisorStatus
from core.runtime.api import CalibrationProgress, CalibrationResult, Refused, RunInfo, RuntimeStatus
from core.runtime.bus import TopicBus
from server.app import create_app
from server.settings import COOKIE_NAME, ServerSettings

REPO = Path(__file__).resolve().parents[2]
OPERATOR = "operator-token-for-tests-0123456789"
VIEWER = "viewer-token-for-tests-0123456789"


class FakeRuntime:
    """RuntimeApi with the supervisor's rules in miniature; records every call."""

    def __init__(self, config: ScooterdeckConfig, runs_dir: Path, version: int | None = 1) -> None:
        self._config = config
        self.version = version
        self.bus = TopicBus()
        self.runs_dir = runs_dir
        runs_dir.mkdir(parents=True, exist_ok=True)
        self.state = SupervisorState.READY
        self.reason = "ready"
        self.operator: str | None = None
        self.heartbeats = 0
        self.drives: list[OperatorCommand] = []
        self.stood_up = 0
        self.estops: list[tuple[str, str]] = []
        self.applied: list[int | None] = []
        self.active_run: str | None = None
        self.calibration = CalibrationProgress(state="idle", progress=0.0)
        self._events: list[SupervisorEvent] = []
        self._lock = threading.Lock()
        self.t0 = time.monotonic()

    # -- helpers
    def _t(self) -> float:
        return time.monotonic() - self.t0

    def now(self) -> float:
        return self._t()

    def _go(self, state: SupervisorState, reason: str, source: str) -> None:
        event = SupervisorEvent(t_s=self._t(), previous=self.state, state=state, reason=reason, source=source)
        self.state, self.reason = state, reason
        self._events.append(event)
        self.bus.publish("/supervisor/events", event)
        self.bus.publish("/supervisor/state", SupervisorStatus(t_s=self._t(), state=state, reason=reason))

    # -- RuntimeApi
    @property
    def config(self) -> ScooterdeckConfig:
        return self._config

    def status(self) -> RuntimeStatus:
        return RuntimeStatus(
            state=self.state,
            reason=self.reason,
            vehicle=self._config.name,
            vehicle_kind=self._config.vehicle.kind,
            drivers={"imu": "sim (active)"},
            run_id=self.active_run,
            loop=LoopStats(
                t_s=self._t(), cycles=1, period_s=0.01, lateness_p50_s=0.0, lateness_p99_s=0.0,
                lateness_max_s=0.0, compute_p99_s=0.0, overruns=0, consecutive_overruns=0,
            ),
            calibration_present=True,
            config_version=self.version,
        )

    def events(self, limit: int = 100) -> Sequence[SupervisorEvent]:
        return self._events[-limit:]

    def start_problems(self) -> list[str]:
        """What start_run below would refuse now (the real runtime asks its supervisor)."""
        with self._lock:
            problems = [] if self.state == SupervisorState.READY else [f"cannot start from {self.state}"]
            if self.operator is None:
                problems.append("no operator holds control")
            return problems

    def start_run(self, speed_m_s: float | None = None, trajectory: str | None = None) -> None:
        with self._lock:
            if self.state != SupervisorState.READY:
                raise Refused(f"cannot start from {self.state}")
            if self.operator is None:
                raise Refused("no operator holds control")
            name = f"run-{len(list(self.runs_dir.glob('*.mcap'))) + 1:03d}"
            (self.runs_dir / f"{name}.mcap").write_bytes(b"\x89MCAP0\r\n" + b"x" * 100)
            self.active_run = name
            self._go(SupervisorState.RUNNING, "operator start", "operator")

    def stop_run(self, reason: str = "operator stop") -> None:
        with self._lock:
            if self.state != SupervisorState.RUNNING:
                raise Refused(f"not running ({self.state})")
            self.active_run = None
            self._go(SupervisorState.READY, reason, "operator")

    def estop(self, reason: str, source: str) -> None:
        self.estops.append((reason, source))
        self.active_run = None
        if self.state != SupervisorState.ESTOP:
            self._go(SupervisorState.ESTOP, reason, source)

    def reset_estop(self, source: str) -> None:
        if self.state != SupervisorState.ESTOP:
            raise Refused("no latched e-stop to reset")
        self._go(SupervisorState.READY, "e-stop reset", source)

    def stand_up(self, source: str) -> None:
        if self.state in (SupervisorState.RUNNING, SupervisorState.STOPPING, SupervisorState.CALIBRATING):
            raise Refused(f"the vehicle is {self.state}: stand it up only when it is not moving")
        self.stood_up += 1

    def catch_vehicle(self, source: str) -> None:
        raise Refused(f"no stop is waiting for a catch: state is {self.state}")

    def drive(self, command: OperatorCommand) -> None:
        if self.state != SupervisorState.RUNNING:
            raise Refused(f"not running ({self.state})")
        self.drives.append(command)

    def set_operator(self, holder: str | None) -> None:
        self.operator = holder

    def heartbeat(self) -> None:
        self.heartbeats += 1

    def apply_config(self, config: ScooterdeckConfig, version: int | None) -> None:
        if self.state == SupervisorState.RUNNING and non_live_changes(self._config, config):
            raise Refused("not live-tunable")
        self._config, self.version = config, version
        self.applied.append(version)

    def start_gyro_calibration(self, duration_s: float) -> None:
        if self.state not in (SupervisorState.READY, SupervisorState.IDLE):
            raise Refused(f"calibration needs READY or IDLE, not {self.state}")
        self.calibration = CalibrationProgress(state="running", progress=0.0)
        prev = self.state
        self._go(SupervisorState.CALIBRATING, "gyro calibration", "operator")

        def finish() -> None:
            time.sleep(duration_s)
            if self.state == SupervisorState.CALIBRATING:
                self.calibration = CalibrationProgress(
                    state="done", progress=1.0,
                    result=CalibrationResult(
                        bias_rad_s=(0.001, -0.002, 0.0005), noise_rad_s=(0.0001, 0.0001, 0.0002),
                        samples=int(duration_s * 100), duration_s=duration_s,
                    ),
                )
                self._go(prev, "calibration done", "calibration")
            else:
                self.calibration = CalibrationProgress(state="rejected", progress=0.0, reason="interrupted")

        threading.Thread(target=finish, daemon=True).start()

    def gyro_calibration(self) -> CalibrationProgress:
        return self.calibration

    def runs(self) -> list[RunInfo]:
        return [
            RunInfo(name=p.stem, start_time=None, duration_s=None, size_bytes=p.stat().st_size,
                    vehicle=self._config.name, recovered=False, active=p.stem == self.active_run)
            for p in sorted(self.runs_dir.glob("*.mcap"))
        ]

    def run_path(self, name: str) -> Path:
        path = self.runs_dir / f"{name}.mcap"
        if not path.is_file():
            raise FileNotFoundError(name)
        return path

    def export_csv(self, name: str) -> Path:
        if name == self.active_run:
            raise Refused("the run is still being recorded")
        out = self.runs_dir / "exports" / f"{name}.csv"
        out.parent.mkdir(exist_ok=True)
        out.write_text("t_s,roll_rad\n0.0,0.0\n")
        return out

    def delete_run(self, name: str) -> None:
        if name == self.active_run:
            raise Refused("the active recording cannot be deleted")
        self.run_path(name).unlink()


@dataclass
class Served:
    client: TestClient
    runtime: FakeRuntime
    store: ConfigStore
    settings: ServerSettings

    def op(self) -> dict[str, str]:
        return {"Authorization": f"Bearer {OPERATOR}"}

    def viewer(self) -> dict[str, str]:
        return {"Authorization": f"Bearer {VIEWER}"}

    def login(self, token: str = OPERATOR) -> str:
        """Open the start-up URL: the client's cookie jar then holds the session id, returned."""
        r = self.client.get(f"/?token={token}", follow_redirects=False)
        assert r.status_code == 303, r.text
        sid = r.headers["set-cookie"].split(";", 1)[0].split("=", 1)[1]
        assert sid and sid != token
        # for every host the test client uses (its websockets go to "testserver")
        self.client.cookies.clear()
        self.client.cookies.set(COOKIE_NAME, sid)
        return sid

    def acquire(self, name: str = "tester", take_over: bool = False) -> str:
        r = self.client.post("/api/control/acquire", json={"client_name": name, "take_over": take_over},
                             headers=self.op())
        assert r.status_code == 200, r.text
        lease: str = r.json()["lease"]
        return lease


def make_served(tmp_path: Path, config: ScooterdeckConfig, **settings: object) -> tuple[
    TestClient, FakeRuntime, ConfigStore, ServerSettings
]:
    data = tmp_path / "data"
    store = ConfigStore(data / "config")
    info = store.save(config, author="test", source="fixture")
    runtime = FakeRuntime(config, data / "runs", info.version)
    settings = {"start_scene": False, **settings}
    s = ServerSettings(data_dir=data, operator_token=OPERATOR, viewer_token=VIEWER, **settings)  # type: ignore[arg-type]
    app = create_app(runtime, store, s)
    return TestClient(app, base_url="http://127.0.0.1:8000"), runtime, store, s


def zip_of(entries: dict[str, bytes]) -> bytes:
    """A zip archive of ``entries`` (name -> bytes), as a browser or script would upload it."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as z:
        for name, data in entries.items():
            z.writestr(name, data)
    return buf.getvalue()
