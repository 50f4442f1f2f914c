"""The cycle's cheaper parts give what the plain ones gave: routed publishing, held latest, the frame."""

from __future__ import annotations

import pytest

from core.messages import ImuSample, SteeringReading, SupervisorEvent, SupervisorState
from core.runtime.bus import Envelope, TopicBus


def imu(t: float) -> ImuSample:
    return ImuSample(t_s=t, gyro_rad_s=(t, 0.0, 0.0), accel_m_s2=(0.0, 0.0, 9.81))


def event(t: float) -> SupervisorEvent:
    s = SupervisorState.READY
    return SupervisorEvent(t_s=t, previous=s, state=s, reason="x", source="test")


def test_sequence_numbers_do_not_depend_on_who_listens() -> None:
    """Every publish takes the next number, taken or not: a tap sees the same envelopes either way."""
    seen: dict[str, list[tuple[str, int, float]]] = {}
    for label, extra in (("alone", None), ("with a tap of everything", [None])):
        bus = TopicBus()
        tap = bus.tap(["/steering"])
        others = [bus.tap(t) for t in extra or []]
        for i in range(5):
            bus.put("/imu", imu(i * 0.01))
            bus.put("/steering", SteeringReading(t_s=i * 0.01, counts=i, angle_rad=0.0))
            bus.publish("/supervisor/events", event(i * 0.01))
        seen[label] = [(e.topic, e.seq, e.t_s) for e in tap.drain()]
        assert all(len(o) == 15 for o in others)
    assert seen["alone"] == seen["with a tap of everything"]
    assert [seq for _, seq, _ in seen["alone"]] == [2, 5, 8, 11, 14]


def test_latest_of_a_topic_nobody_takes_is_made_when_asked() -> None:
    bus = TopicBus()
    assert bus.latest("/imu") is None and bus.latest_message("/imu") is None
    bus.put("/imu", imu(0.5))
    bus.put("/imu", imu(0.75))
    env = bus.latest("/imu")
    assert isinstance(env, Envelope) and env.seq == 2 and env.t_s == 0.75 and env.model_name == "ImuSample"
    assert env.message == imu(0.75) and bus.latest_message("/imu") == imu(0.75)
    assert env.json == imu(0.75).model_dump_json().encode()
    bus.put("/imu", imu(1.0), t_s=2.0)  # an explicit time is kept
    held = bus.latest("/imu")
    assert held is not None and held.t_s == 2.0
    assert bus.counts() == {"/imu": 3}
    env2 = bus.publish("/imu", imu(3.0))  # publish hands back an envelope even when nobody takes it
    assert env2.seq == 4 and bus.latest("/imu") is env2


def test_routes_follow_subscriptions_and_taps_coming_and_going() -> None:
    bus = TopicBus()
    sub = bus.subscribe(["/imu"])
    events = bus.subscribe(["/supervisor/events"], event_depth=2)
    bus.put("/imu", imu(0.0))
    bus.put("/imu", imu(0.01))
    for i in range(3):
        bus.put("/supervisor/events", event(float(i)))
    assert [e.t_s for e in sub.poll()] == [0.01] and sub.dropped == 1  # newest only
    assert [e.t_s for e in events.poll()] == [1.0, 2.0] and events.dropped == 1  # a bounded queue
    sub.close()
    bus.put("/imu", imu(0.02))
    assert sub.poll() == [] and not bus.listened("/imu")
    every = bus.tap()
    bus.put("/imu", imu(0.03))
    assert [e.topic for e in every.drain()] == ["/imu"]
    every.close()
    assert bus.subscriber_count == 1 and not bus.listened("/imu")


def test_unknown_topics_refused_by_a_strict_bus_and_given_to_catch_alls_by_a_lax_one() -> None:
    strict = TopicBus()
    with pytest.raises(KeyError, match="unknown topic '/nope'"):
        strict.put("/nope", imu(0.0))
    with pytest.raises(KeyError):
        strict.publish("/nope", imu(0.0))
    lax = TopicBus(strict=False)
    everything = lax.tap()
    named = lax.tap(["/mine"])
    lax.put("/nope", imu(0.0))
    lax.put("/mine", imu(0.1))
    assert [e.topic for e in everything.drain()] == ["/nope", "/mine"]
    assert [e.topic for e in named.drain()] == ["/mine"]


def test_tap_each_gives_every_message_in_order_and_empties_the_queue() -> None:
    bus = TopicBus()
    tap = bus.tap(["/imu"])
    for i in range(4):
        bus.put("/imu", imu(i * 0.01))
    got: list[float] = []
    assert tap.each(lambda env: got.append(env.t_s)) == 4
    assert got == [0.0, 0.01, 0.02, 0.03] and len(tap) == 0 and tap.each(got.append) == 0  # type: ignore[arg-type]
