"""Publishing without the costs nobody needs: the serializer called directly, views made only when taken."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
from pydantic import BaseModel

from core.config import load_config
from core.control.pipelines import make_pipeline
from core.messages import GnssFix, LeanSteerEstimate, trusted
from core.runtime import foxglove
from core.runtime.bus import TopicBus
from core.runtime.link import BusOutbox, LocalLink
from core.runtime.loop import ControlLoop, SteppedClock
from core.runtime.topics import DERIVED_VIEWS, encode
from core.sim import Scenario, build_sim_drivers

CONFIGS = Path(__file__).resolve().parents[3] / "configs"


def model_dump_json_encode(message: BaseModel) -> bytes:
    """``encode`` as it was written before: pydantic's ``model_dump_json``, then UTF-8."""
    if type(message) in foxglove.SCHEMA_NAME_OF:
        return message.model_dump_json(exclude_none=True).encode()
    return message.model_dump_json().encode()


def run(
    name: str, taps: list[list[str] | None], duration_s: float = 1.0
) -> tuple[TopicBus, list[list[tuple[str, BaseModel]]]]:
    config = load_config(CONFIGS / f"{name}.yaml")
    clock = SteppedClock()
    bus = TopicBus()
    made = [bus.tap(t, maxlen=1_000_000) for t in taps]
    drivers = build_sim_drivers(config, seed=4, scenario=Scenario(initial_roll_deg=1.0, initial_pitch_deg=1.0))
    loop = ControlLoop(config, drivers, make_pipeline(config), link=LocalLink(), outbox=BusOutbox(bus, 10**18),
                       clock=clock)
    loop.open_drivers()
    loop.boot()
    loop.run(duration_s=duration_s)
    loop.close_drivers()
    return bus, [[(env.topic, env.message) for env in tap.drain()] for tap in made]


@pytest.mark.parametrize("name", ["escooter", "segway"])
def test_every_message_of_a_run_encodes_as_model_dump_json(name: str) -> None:
    _, (messages,) = run(name, [None])
    topics = {topic for topic, _ in messages}
    assert {"/imu", "/estimate", "/controller", "/loop/cycle", "/sim/truth", "/tf", "/supervisor/state"} <= topics
    for topic, message in messages:
        assert encode(message) == model_dump_json_encode(message), topic


def test_not_finite_and_unset_optional_fields_encode_as_before() -> None:
    est = trusted(LeanSteerEstimate, t_s=0.0, x_m=math.nan, y_m=math.inf, yaw_rad=-math.inf, roll_rad=0.0,
                  roll_rate_rad_s=0.0, steer_rad=0.0, speed_m_s=1.0, covariance_diag=(math.nan, 1.0))
    fix = GnssFix(t_s=0.0, fix_type=3, carr_soln=2, num_sv=18, lat_deg=57.0, lon_deg=11.0, h_acc_m=0.02,
                  speed_m_s=1.0, heading_deg=0.0)
    view = foxglove.location_fix(fix, 123)
    assert view is not None
    for message in (est, fix, view):
        assert encode(message) == model_dump_json_encode(message)
    assert b"null" in encode(est)


def test_derived_views_are_made_only_when_some_tap_takes_them() -> None:
    everything = ["/estimate", "/gnss", "/sim/truth", "/tf", "/gnss/fix"]
    quiet_bus, (quiet,) = run("escooter", [["/estimate", "/gnss", "/sim/truth"]])
    full_bus, (full,) = run("escooter", [everything])
    assert not any(topic in DERIVED_VIEWS.values() for topic in quiet_bus.counts())
    assert quiet_bus.latest("/tf") is None
    assert full_bus.counts()["/tf"] > 0 and full_bus.counts()["/gnss/fix"] > 0
    # the messages themselves are the same, views or not
    assert [(t, encode(m)) for t, m in quiet] == [(t, encode(m)) for t, m in full if t not in ("/tf", "/gnss/fix")]


def test_a_subscription_to_every_topic_takes_the_views_and_unsubscribing_stops_them() -> None:
    bus = TopicBus()
    assert not bus.listened("/tf")
    sub = bus.subscribe()
    assert bus.listened("/tf") and bus.listened("/log")
    sub.close()
    assert not bus.listened("/tf")
    tap = bus.tap(["/gnss/fix"])
    assert bus.listened("/gnss/fix") and not bus.listened("/tf")
    outbox = BusOutbox(bus, 0)
    fix = GnssFix(t_s=1.0, fix_type=3, carr_soln=2, num_sv=18, lat_deg=57.0, lon_deg=11.0, h_acc_m=0.02,
                  speed_m_s=1.0, heading_deg=0.0)
    outbox.emit("/gnss", fix)
    assert [env.topic for env in tap.drain()] == ["/gnss/fix"]
    tap.close()
    outbox.emit("/gnss", fix.model_copy(update={"t_s": 2.0}))
    assert bus.counts().get("/gnss/fix") == 1


def test_pipe_frames_rebuild_the_same_models_and_bytes() -> None:
    """The process-isolated loop ships each message's field values; the host's rebuilt model
    is equal to the loop's and encodes to the same JSON bytes (NaN, None, enums, dicts, tuples)."""
    import math
    import os

    from core.messages import (
        DriveReading,
        GnssFix,
        ImuSample,
        LeanSteerEstimate,
        SupervisorState,
        SupervisorStatus,
        trusted,
    )
    from core.runtime.link import FrameReader, PipeOutbox, rebuild
    from core.runtime.topics import DriverStates, LoopCycle, encode

    messages = [
        ("/imu", ImuSample(t_s=0.25, gyro_rad_s=(0.1, -0.2, 1e-7), accel_m_s2=(0.0, 9.81, 1e16))),
        ("/gnss", GnssFix(t_s=0.3, fix_type=3, carr_soln=2, num_sv=18, lat_deg=57.6896, lon_deg=11.9745,
                          h_acc_m=0.02, speed_m_s=2.5, heading_deg=90.0)),
        ("/drive", DriveReading(t_s=0.3, erpm=1.0, wheel_speed_rad_s=math.nan, motor_current_a=1.0,
                                input_voltage_v=40.0, fet_temp_c=31.5)),
        ("/estimate", trusted(LeanSteerEstimate, t_s=0.3, x_m=1.0, y_m=-2.0, yaw_rad=0.1, roll_rad=math.inf,
                              roll_rate_rad_s=0.0, steer_rad=0.0, speed_m_s=2.0, covariance_diag=(1.0,) * 7)),
        ("/supervisor/state", SupervisorStatus(t_s=0.3, state=SupervisorState.RUNNING, reason="é \"run\"",
                                               chain=("a", "b"))),
        ("/runtime/drivers", DriverStates(t_s=0.3, drivers={"imu": "sim (active)"})),
        ("/loop/cycle", trusted(LoopCycle, t_s=0.3, cycle=7, lateness_s=1e-5, compute_s=2e-4, overrun=False,
                                missed=0)),
    ]
    r, w = os.pipe()
    try:
        out = PipeOutbox(w)
        for topic, message in messages:
            out.emit(topic, message)
        out.end_cycle()
        frames = FrameReader(r).read()
    finally:
        os.close(r)
        os.close(w)
    assert frames is not None and len(frames) == 1
    got = frames[0]
    assert [topic for topic, _, _ in got] == [topic for topic, _ in messages]
    for (_, name, fields), (_, sent) in zip(got, messages, strict=True):
        model, t_s = rebuild(name, fields)
        assert type(model) is type(sent) and t_s == sent.t_s
        assert encode(model) == encode(sent)
        assert model.model_dump_json() == sent.model_dump_json()


def test_pipe_frames_one_after_another_carry_only_their_own_cycle() -> None:
    """The outbox reuses one pickler and buffer: a short cycle after a long one holds only its own messages."""
    import os

    from core.messages import ImuSample, SteeringCommand
    from core.runtime.link import FrameReader, PipeOutbox, rebuild

    r, w = os.pipe()
    try:
        out = PipeOutbox(w)
        for k in range(20):
            out.emit("/imu", ImuSample(t_s=k * 0.01, gyro_rad_s=(0.1, 0.2, 0.3), accel_m_s2=(0.0, 0.0, 9.81)))
        out.end_cycle()
        out.emit("/cmd/steering", SteeringCommand(t_s=1.0, steer_rate_rad_s=0.5, enabled=True))
        out.end_cycle()
        out.end_cycle()  # nothing emitted: no frame
        frames = FrameReader(r).read()
    finally:
        os.close(r)
        os.close(w)
    assert frames is not None and [len(f) for f in frames] == [20, 1]
    assert out.frames == 2
    assert [rebuild(name, fields)[1] for _, name, fields in frames[0]] == [k * 0.01 for k in range(20)]
    model, _ = rebuild(frames[1][0][1], frames[1][0][2])
    assert model == SteeringCommand(t_s=1.0, steer_rate_rad_s=0.5, enabled=True)
