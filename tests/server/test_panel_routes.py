"""The panel's routes: the served reference path (the controller's own points, the run's frame)
and the pre-start checklist (the supervisor's start problems, sorted into named checks)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from server_testkit import Served

from core.config import AscendingSineTrajectory, ScooterdeckConfig
from core.control.trajectory import make_trajectory
from core.messages import GnssFix, SegwayEstimate, SimTruth, SupervisorEvent, SupervisorState
from core.runtime.start_checks import START_CHECKS, check_of, start_checks
from server.reference import RunFrameTracker, thinned
from server.viser_scene import in_run_frame

S = SupervisorState


def test_reference_route_serves_the_controllers_own_points(served: Served, escooter: ScooterdeckConfig) -> None:
    r = served.client.get("/api/trajectory/reference", headers=served.viewer())
    assert r.status_code == 200, r.text
    body = r.json()
    expected = make_trajectory(escooter.trajectory.shape, body["spacing_m"]).points
    assert body["kind"] == escooter.trajectory.shape.kind
    assert np.asarray(body["points"]) == pytest.approx(np.asarray(thinned([tuple(p) for p in expected.tolist()])))
    assert body["origin"] is None  # nothing on the bus yet


def test_ascending_sine_grows_as_the_controller_tracks_it(served: Served, escooter: ScooterdeckConfig) -> None:
    shape = AscendingSineTrajectory(kind="ascending_sine", amplitude_m=2.0, wavelength_m=30.0, length_m=90.0)
    served.runtime._config = escooter.model_copy(
        update={"trajectory": escooter.trajectory.model_copy(update={"shape": shape})}
    )
    pts = np.asarray(served.client.get("/api/trajectory/reference", headers=served.viewer()).json()["points"])
    # y = A (s / L) sin(2 pi s / wavelength): the first crest is lower than the last
    first = np.abs(pts[pts[:, 0] < 30.0, 1]).max()
    last = np.abs(pts[pts[:, 0] > 60.0, 1]).max()
    assert first < 0.4 * 2.0 < last
    assert np.abs(pts[:, 1]).max() == pytest.approx(2.0 * 82.5 / 90.0, rel=0.02)


def fix(t: float) -> GnssFix:
    return GnssFix(t_s=t, fix_type=3, carr_soln=2, num_sv=20, lat_deg=57.7, lon_deg=11.97, h_acc_m=0.02,
                   speed_m_s=0.0, heading_deg=0.0)


def event(t: float, previous: SupervisorState, state: SupervisorState) -> SupervisorEvent:
    return SupervisorEvent(t_s=t, previous=previous, state=state, reason="r", source="operator")


def test_run_frame_follows_the_estimators_origin_at_each_start() -> None:
    tracker = RunFrameTracker()
    tracker.feed("/gnss", fix(0.1))  # at boot the first fix may come before any truth
    assert tracker.truth_frame is None
    tracker.feed("/sim/truth", SimTruth(t_s=0.1, x_m=0.0, y_m=0.0, yaw_rad=0.0))
    assert tracker.truth_frame is not None and (tracker.truth_frame.x_m, tracker.truth_frame.y_m) == (0.0, 0.0)
    # the vehicle drove 15 m; a new run starts there: its frame moves with it
    tracker.feed("/sim/truth", SimTruth(t_s=30.0, x_m=12.0, y_m=9.0, yaw_rad=1.0))
    tracker.feed("/gnss", fix(30.0))  # before the start: still the old frame
    assert tracker.truth_frame.x_m == 0.0
    tracker.feed("/supervisor/events", event(30.05, S.READY, S.RUNNING))
    tracker.feed("/gnss", fix(30.1))
    tracker.feed("/sim/truth", SimTruth(t_s=30.1, x_m=12.0, y_m=9.0, yaw_rad=1.0))
    origin, frame = tracker.snapshot()
    assert origin is not None and origin.t_s == 30.1
    assert frame is not None and (frame.x_m, frame.y_m) == (12.0, 9.0)
    # so the truth where the run began is drawn at the path's start, (0, 0)
    moved = in_run_frame(SimTruth(t_s=30.2, x_m=12.0, y_m=9.0, yaw_rad=1.0), frame)
    assert (moved.x_m, moved.y_m) == pytest.approx((0.0, 0.0))


def test_segway_frame_anchors_at_its_first_estimate() -> None:
    tracker = RunFrameTracker()
    tracker.feed("/sim/truth", SimTruth(t_s=0.0, x_m=5.0, y_m=1.0, yaw_rad=math.pi / 2))
    tracker.feed("/estimate", SegwayEstimate(t_s=0.0, pitch_rad=0.0, pitch_rate_rad_s=0.0, gyro_bias_rad_s=0.0,
                                             position_m=0.0, speed_m_s=0.0, yaw_rad=0.0, x_m=0.0, y_m=0.0,
                                             covariance_diag=(0.0,)))
    _, frame = tracker.snapshot()
    assert frame is not None
    # 1 m along the truth's heading (north) is 1 m along the estimate's x (east)
    ahead = in_run_frame(SimTruth(t_s=1.0, x_m=5.0, y_m=2.0, yaw_rad=math.pi / 2), frame)
    assert (ahead.x_m, ahead.y_m, ahead.yaw_rad) == pytest.approx((1.0, 0.0, 0.0), abs=1e-12)


def test_checks_route_lists_every_check_and_blocks_without_control(served: Served) -> None:
    body = served.client.get("/api/run/checks", headers=served.viewer()).json()
    assert [c["id"] for c in body["checks"]] == [cid for cid, _ in START_CHECKS]
    assert body["ready"] is False
    control = next(c for c in body["checks"] if c["id"] == "control")
    assert control["state"] == "fail" and "no operator" in control["why"]
    served.acquire()
    body = served.client.get("/api/run/checks", headers=served.viewer()).json()
    assert body["ready"] is True and body["problems"] == []
    assert all(c["state"] in ("pass", "unchecked") for c in body["checks"])


@pytest.mark.parametrize(("problem", "check"), [
    ("not ready: no gyro calibration in the config", "calibration"),
    ("gyro calibration missing", "calibration"),
    ("e-stop latched: reset it first", "estop"),
    ("hardware e-stop pressed", "estop"),
    ("steering driver in fault", "drivers"),
    ("imu stale: no reading for 0.300 s (limit 0.05 s)", "sensors"),
    ("no state estimate yet", "sensors"),
    ("no GNSS fix (the path controller needs one)", "gnss"),
    ("|roll| 12.0 deg exceeds the start limit 5 deg", "tilt"),
    ("|pitch| 12.0 deg exceeds the start limit 5 deg", "tilt"),
    ("|steer| 30.0 deg exceeds the start limit 10 deg", "steer"),
    ("no operator holds control", "control"),
    ("operator heartbeat missing", "heartbeat"),
    ("speed 20 m/s outside 0..6 m/s", "speed"),
    ("already running", "state"),
])
def test_supervisor_wording_lands_in_its_check(problem: str, check: str) -> None:
    assert check_of(problem) == check
    states = {c.id: c.state for c in start_checks([problem])}
    assert states[check] == "fail"
    assert sum(s == "fail" for s in states.values()) == 1


def test_tracker_on_a_bus_decodes_the_anchor_it_needs() -> None:
    from core.runtime.bus import TopicBus

    bus = TopicBus()
    tracker = RunFrameTracker().attach(bus, period_s=3600.0)  # drained by snapshot() here
    try:
        for i in range(50):  # steady state before any start: truths pass by undecoded
            bus.publish("/sim/truth", SimTruth(t_s=0.01 * i, x_m=0.1 * i, y_m=0.0, yaw_rad=0.0))
        bus.publish("/gnss", fix(0.5))
        bus.publish("/sim/truth", SimTruth(t_s=0.5, x_m=4.0, y_m=2.0, yaw_rad=0.0))
        origin, frame = tracker.snapshot()
        assert origin is not None and origin.t_s == 0.5
        assert frame is not None and (frame.x_m, frame.y_m) == (4.0, 2.0)
        bus.publish("/sim/truth", SimTruth(t_s=9.0, x_m=7.0, y_m=3.0, yaw_rad=0.0))
        bus.publish("/supervisor/events", event(9.0, S.READY, S.RUNNING))
        bus.publish("/sim/truth", SimTruth(t_s=9.05, x_m=7.0, y_m=3.0, yaw_rad=0.0))
        bus.publish("/gnss", fix(9.1))
        bus.publish("/sim/truth", SimTruth(t_s=9.1, x_m=7.1, y_m=3.0, yaw_rad=0.0))
        _, frame = tracker.snapshot()
        assert frame is not None and (frame.x_m, frame.y_m) == (7.1, 3.0)
    finally:
        tracker.close()
