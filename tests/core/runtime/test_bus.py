"""The topic bus: newest-only and bounded-queue delivery, thinning, waiting, taps, threads."""

from __future__ import annotations

import asyncio
import itertools
import threading

import pytest

from core.messages import ImuSample, SupervisorEvent, SupervisorState
from core.runtime.bus import TopicBus


def imu(t: float) -> ImuSample:
    return ImuSample(t_s=t, gyro_rad_s=(t, 0.0, 0.0), accel_m_s2=(0.0, 0.0, 9.81))


def event(t: float, reason: str = "x") -> SupervisorEvent:
    s = SupervisorState.READY
    return SupervisorEvent(t_s=t, previous=s, state=s, reason=reason, source="test")


def test_slow_subscriber_keeps_only_the_newest_and_counts_the_rest() -> None:
    bus = TopicBus()
    sub = bus.subscribe(["/imu"])
    for i in range(100):
        bus.publish("/imu", imu(i * 0.01))
    got = sub.poll()
    assert [e.topic for e in got] == ["/imu"]
    assert got[0].message.gyro_rad_s[0] == pytest.approx(0.99)
    assert sub.dropped == 99
    assert sub.poll() == []


def test_event_topics_queue_every_message_up_to_the_depth() -> None:
    bus = TopicBus()
    sub = bus.subscribe(["/supervisor/events"], event_depth=10)
    for i in range(25):
        bus.publish("/supervisor/events", event(float(i), f"e{i}"))
    got = [e.message.reason for e in sub.poll()]
    assert got == [f"e{i}" for i in range(15, 25)]  # the oldest went
    assert sub.dropped == 15


def test_topic_filter_and_unknown_topics() -> None:
    bus = TopicBus()
    sub = bus.subscribe(["/gnss"])
    bus.publish("/imu", imu(0.0))
    assert sub.poll() == []
    with pytest.raises(KeyError):
        bus.subscribe(["/nope"])
    with pytest.raises(KeyError):
        bus.publish("/nope", imu(0.0))


def test_rate_limit_thins_by_message_time() -> None:
    bus = TopicBus()
    sub = bus.subscribe(["/imu"], rate_hz=10.0)
    delivered = []
    for i in range(101):  # 1 s at 100 Hz, polled after every message
        bus.publish("/imu", imu(i * 0.01))
        delivered += [e.t_s for e in sub.poll()]
    assert len(delivered) == 11
    assert all(b - a >= 0.1 - 1e-9 for a, b in itertools.pairwise(delivered))


def test_registry_thinning_applies_with_thin_true() -> None:
    bus = TopicBus()
    thin = bus.subscribe(["/imu"], thin=True)  # /imu thins to 30 Hz for browsers
    full = bus.subscribe(["/imu"])
    n_thin = n_full = 0
    for i in range(100):
        bus.publish("/imu", imu(i * 0.01))
        n_thin += len(thin.poll())
        n_full += len(full.poll())
    assert n_full == 100
    assert 25 <= n_thin <= 34


def test_envelope_converts_between_json_and_model() -> None:
    bus = TopicBus()
    sub = bus.subscribe()
    msg = imu(1.5)
    bus.publish_json("/imu", "ImuSample", msg.model_dump_json().encode(), 1.5)
    bus.publish("/imu", imu(2.0))
    got = bus.latest("/imu")
    assert got is not None and got.json.startswith(b"{") and b"2.0" in got.json
    first = sub.poll()
    assert first[0].message == imu(2.0)


def test_thread_wait_wakes_on_publish() -> None:
    bus = TopicBus()
    sub = bus.subscribe(["/imu"])
    result: list[int] = []
    t = threading.Thread(target=lambda: result.append(len(sub.wait(5.0))))
    t.start()
    bus.publish("/imu", imu(0.0))
    t.join(5.0)
    assert result == [1]


def test_async_next_wakes_on_publish_from_another_thread() -> None:
    bus = TopicBus()
    sub = bus.subscribe(["/imu", "/supervisor/events"])

    async def main() -> tuple[int, int]:
        timer = threading.Timer(0.05, lambda: bus.publish("/supervisor/events", event(0.1)))
        timer.start()
        first = await sub.next(timeout=5.0)
        empty = await sub.next(timeout=0.05)  # nothing more: times out empty
        return len(first), len(empty)

    assert asyncio.run(main()) == (1, 0)


def test_async_next_on_a_thinned_message_yields_the_event_loop() -> None:
    """A thinned message waiting for a newer one must not make ``next`` spin on the event loop.

    It used to: ``pending()`` was true, so ``next`` polled again at once without awaiting,
    holding the event loop (and every e-stop read on it) until a newer message came.
    """
    bus = TopicBus()
    sub = bus.subscribe(["/imu"], rate_hz=10.0)

    async def main() -> tuple[list[str], int, int]:
        order: list[str] = []
        bus.publish("/imu", imu(0.0))
        assert len(await sub.next(timeout=1.0)) == 1
        bus.publish("/imu", imu(0.01))  # within 0.1 s of the last delivered: thinned, pending
        assert sub.pending()

        async def waiter() -> int:
            got = await sub.next(timeout=2.0)
            order.append("next")
            return len(got)

        async def other() -> None:
            await asyncio.sleep(0.01)
            order.append("other")
            bus.publish("/imu", imu(0.2))  # newer than the interval: deliverable, wakes the waiter

        got, _ = await asyncio.gather(waiter(), other())
        empty = await sub.next(timeout=0.05)  # nothing newer comes: times out empty, without spinning
        return order, got, len(empty)

    order, got, empty = asyncio.run(main())
    assert order == ["other", "next"]
    assert got == 1 and empty == 0


def test_tap_keeps_order_and_counts_overflow() -> None:
    bus = TopicBus()
    tap = bus.tap(["/imu"], maxlen=50)
    for i in range(80):
        bus.publish("/imu", imu(float(i)))
    got = tap.drain()
    assert [e.t_s for e in got] == [float(i) for i in range(30, 80)]
    assert tap.dropped == 30
    tap.close()
    bus.publish("/imu", imu(99.0))
    assert tap.drain() == []


def test_publish_from_threads_while_subscribers_come_and_go() -> None:
    bus = TopicBus()
    stop = threading.Event()
    errors: list[BaseException] = []

    def churn() -> None:
        try:
            while not stop.is_set():
                s = bus.subscribe(["/imu"])
                s.poll()
                s.close()
        except BaseException as exc:  # pragma: no cover - would fail the test
            errors.append(exc)

    threads = [threading.Thread(target=churn) for _ in range(2)]
    for t in threads:
        t.start()
    keeper = bus.subscribe(["/imu"])
    for i in range(20000):
        bus.publish("/imu", imu(i * 1e-3))
    stop.set()
    for t in threads:
        t.join()
    assert errors == []
    assert bus.counts()["/imu"] == 20000
    assert keeper.poll()[0].t_s == pytest.approx(19.999)


def test_collector_takes_every_message_of_its_topics_in_order_and_forgets_what_it_gave() -> None:
    bus = TopicBus()
    col = bus.collect(["/imu", "/supervisor/events"])
    bus.put("/imu", imu(1.0))
    bus.put("/loop", imu(1.5))  # a topic it does not take
    bus.publish("/imu", imu(2.0))
    got: list[tuple[str, float, int]] = []
    assert col.each(lambda e: got.append((e.topic, e.t_s, e.seq))) == 2
    assert got == [("/imu", 1.0, 1), ("/imu", 2.0, 3)]  # the untaken /loop still took seq 2
    assert col.each(lambda e: got.append((e.topic, e.t_s, e.seq))) == 0 and len(col) == 0
    # a callback that raises: what it was given is gone, the rest stays for the next each
    for t in (3.0, 4.0, 5.0):
        bus.put("/imu", imu(t))

    def fail_on_4(env: object) -> None:
        if getattr(env, "t_s", None) == 4.0:
            raise RuntimeError("boom")

    with pytest.raises(RuntimeError):
        col.each(fail_on_4)
    assert [e.t_s for e in col.items] == [5.0]
    col.close()
    bus.put("/imu", imu(6.0))
    assert [e.t_s for e in col.items] == [5.0] and bus.counts()["/imu"] == 6  # closed: takes nothing more


def test_outbox_emit_is_the_bus_put_until_a_derived_view_is_taken() -> None:
    from core.messages import GnssFix
    from core.runtime.link import BusOutbox

    bus = TopicBus()
    outbox = BusOutbox(bus, epoch_ns=0)
    assert outbox.emit == bus.put  # no view taken: one call per message
    fix = GnssFix(t_s=1.0, fix_type=3, carr_soln=0, num_sv=12, lat_deg=57.7, lon_deg=12.0, h_acc_m=0.5,
                  speed_m_s=0.0, heading_deg=0.0)
    outbox.emit("/gnss", fix)
    assert bus.counts().get("/gnss/fix") is None
    tap = bus.tap(["/gnss/fix"])
    assert outbox.emit != bus.put
    outbox.emit("/gnss", fix)
    assert [e.topic for e in tap.drain()] == ["/gnss/fix"]
    tap.close()
    assert outbox.emit == bus.put
    outbox.emit("/gnss", fix)
    assert bus.counts()["/gnss/fix"] == 1 and bus.counts()["/gnss"] == 3
