"""The topic bus: the loop publishes, every consumer subscribes, nobody slows the loop.

``publish`` takes no lock and never waits: it stores the message in each subscription's
slot for that topic (the newest replaces an undelivered older one) or appends it to the
subscription's bounded queue for event topics (``keep="all"``; the oldest goes when it is
full). Both operations are single atomic steps of a CPython dict or ``deque``. A
subscriber that falls behind therefore loses old messages and its ``dropped`` count grows;
the publisher's cost is the same whatever the subscribers do.

Consumers read in one of three ways: ``poll()`` (returns what arrived, never blocks),
``wait(timeout)`` (a thread blocks until something arrived) or ``await next(timeout)``
(an asyncio task waits; the publisher wakes it through ``call_soon_threadsafe`` at most
once per wake-up, so a fast topic costs an idle event loop one callback per batch).
A *tap* (``bus.tap()``) is for the recorder: every message of the chosen topics in
order, in a bounded queue that counts what it had to drop. A *collector* (``bus.collect()``)
is for a consumer in the publishing thread that takes everything after each step (an
offline run's subscribers): a plain list the bus appends to, unbounded.

Messages travel as ``Envelope`` objects that hold the model, its JSON bytes or both;
the missing form is made on first use (the process-isolated loop ships JSON, the server
streams JSON, the Python consumers read models).
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import threading
from collections import deque
from collections.abc import Callable, Iterable
from typing import Any

from pydantic import BaseModel

from core.runtime.topics import TOPIC_BY_NAME, Topic, decode, encode


class Envelope:
    """One published message: topic, loop time ``t_s``, bus sequence number, model and/or JSON."""

    __slots__ = ("_json", "_message", "model_name", "seq", "t_s", "topic")

    def __init__(
        self,
        topic: str,
        t_s: float,
        seq: int,
        *,
        message: BaseModel | None = None,
        json: bytes | None = None,
        model_name: str | None = None,
    ) -> None:
        if message is None and (json is None or model_name is None):
            raise ValueError("an envelope needs a message, or JSON and its model name")
        self.topic = topic
        self.t_s = t_s
        self.seq = seq
        self._message = message
        self._json = json
        self.model_name = model_name if model_name is not None else type(message).__name__

    @property
    def message(self) -> BaseModel:
        """The message model (decoded from JSON on first use)."""
        if self._message is None:
            assert self._json is not None
            self._message = decode(self.model_name, self._json)
        return self._message

    @property
    def json(self) -> bytes:
        """The message as JSON bytes (encoded on first use)."""
        if self._json is None:
            assert self._message is not None
            self._json = encode(self._message)
        return self._json

    def __repr__(self) -> str:
        return f"Envelope({self.topic!r}, t_s={self.t_s:.6f}, seq={self.seq}, {self.model_name})"


_new = object.__new__


def _envelope(topic: str, t_s: float, seq: int, message: BaseModel) -> Envelope:
    """``Envelope(topic, t_s, seq, message=message)`` without the keyword call and its check (the bus's own)."""
    env: Envelope = _new(Envelope)
    env.topic = topic
    env.t_s = t_s
    env.seq = seq
    env._message = message
    env._json = None
    env.model_name = type(message).__name__
    return env


_Take = Callable[["Envelope"], None]
"""How the bus hands one envelope to a subscription or tap that takes its topic."""
_Held = tuple[BaseModel, float | None, int]
"""A topic's newest message nobody took: (model, t_s or None for its own, seq); an ``Envelope`` when asked."""


class Subscription:
    """What one consumer receives: the newest message per topic and queued events."""

    def __init__(
        self,
        bus: TopicBus,
        topics: frozenset[str] | None,
        *,
        rate_hz: float | None,
        thin: bool,
        event_depth: int,
    ) -> None:
        self._bus = bus
        self.topics = topics
        self._latest: dict[str, Envelope] = {}
        self._events: deque[Envelope] = deque(maxlen=event_depth)
        self._event_depth = event_depth
        self._interval: dict[str, float] = {}
        for spec in TOPIC_BY_NAME.values():
            hz = [h for h in (rate_hz, spec.thinning_hz if thin else None) if h]
            if hz and spec.keep == "latest":
                self._interval[spec.name] = 1.0 / min(hz)
        self._last_t: dict[str, float] = {}
        self.dropped = 0
        self.delivered = 0
        self.closed = False
        self._thread_event = threading.Event()
        self._thread_waiters = 0
        self._aloop: asyncio.AbstractEventLoop | None = None
        self._afuture: asyncio.Future[None] | None = None
        self._wake_scheduled = False

    # -- publisher side (any thread, never blocks) -------------------------------
    # The bus routes each topic to the subscriptions that take it (``TopicBus._routes``):
    # these are called only with their own topics, a topic of the registry's ``keep``.
    def _take_latest(self, env: Envelope) -> None:
        latest = self._latest
        if env.topic in latest:
            self.dropped += 1
        latest[env.topic] = env
        if self._thread_waiters or self._aloop is not None:
            self._wake()

    def _take_event(self, env: Envelope) -> None:
        if len(self._events) >= self._event_depth:
            self.dropped += 1
        self._events.append(env)
        if self._thread_waiters or self._aloop is not None:
            self._wake()

    def _wake(self) -> None:
        if self._thread_waiters:
            self._thread_event.set()
        aloop = self._aloop
        if aloop is not None and self._afuture is not None and not self._wake_scheduled:
            self._wake_scheduled = True
            try:
                aloop.call_soon_threadsafe(self._wake_async)
            except RuntimeError:  # that event loop is closed
                self._aloop = None

    def _wake_async(self) -> None:
        self._wake_scheduled = False
        fut = self._afuture
        if fut is not None and not fut.done():
            fut.set_result(None)

    # -- consumer side ---------------------------------------------------------------
    def poll(self) -> list[Envelope]:
        """Everything deliverable now, oldest first; never blocks."""
        out: list[Envelope] = []
        while self._events:
            try:
                out.append(self._events.popleft())
            except IndexError:
                break
        for name in list(self._latest):
            env = self._latest.get(name)
            if env is None:
                continue
            interval = self._interval.get(name)
            if interval is not None:
                last = self._last_t.get(name)
                if last is not None and env.t_s - last < interval - 1e-9:
                    continue  # thinned: keep it pending, a newer one may replace it
            env = self._latest.pop(name, env)  # the newest at this moment
            self._last_t[name] = env.t_s
            out.append(env)
        out.sort(key=lambda e: e.seq)
        self.delivered += len(out)
        return out

    def pending(self) -> bool:
        return bool(self._events) or bool(self._latest)

    def wait(self, timeout: float | None = None) -> list[Envelope]:
        """Block this thread until something is deliverable (or the timeout, in s); then poll."""
        got = self.poll()
        if got or self.closed:
            return got
        self._thread_waiters += 1
        try:
            self._thread_event.clear()
            if not self.pending():
                self._thread_event.wait(timeout)
        finally:
            self._thread_waiters -= 1
        return self.poll()

    async def next(self, timeout: float | None = None) -> list[Envelope]:
        """Await something deliverable (or the timeout, in s) on the running event loop."""
        got = self.poll()
        if got or self.closed:
            return got
        loop = asyncio.get_running_loop()
        deadline = None if timeout is None else loop.time() + timeout
        while True:
            fut: asyncio.Future[None] = loop.create_future()
            self._aloop = loop
            self._afuture = fut
            try:
                # Polled after the future is in place, so a publish from here on wakes it. What
                # is pending but thinned waits for a newer publish: always await, never poll in
                # a loop (that held the event loop, and every e-stop read on it, until the
                # next publish; docs/runtime.md "The e-stop path").
                got = self.poll()
                if got or self.closed:
                    return got
                remaining = None if deadline is None else deadline - loop.time()
                if remaining is not None and remaining <= 0:
                    return got
                try:
                    await asyncio.wait_for(fut, remaining)
                except TimeoutError:
                    return self.poll()
            finally:
                self._afuture = None

    def close(self) -> None:
        self.closed = True
        self._bus.unsubscribe(self)
        self._thread_event.set()
        aloop, fut = self._aloop, self._afuture
        if aloop is not None and fut is not None:
            with contextlib.suppress(RuntimeError):
                aloop.call_soon_threadsafe(self._wake_async)

    def __enter__(self) -> Subscription:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class Tap:
    """Every message of the chosen topics, in order, in a bounded queue (for the recorder)."""

    def __init__(self, bus: TopicBus, topics: frozenset[str] | None, maxlen: int) -> None:
        self._bus = bus
        self.topics = topics
        self.maxlen = maxlen
        self._queue: deque[Envelope] = deque(maxlen=maxlen)
        self.dropped = 0

    def _take(self, env: Envelope) -> None:  # called by the bus with this tap's topics only
        q = self._queue
        if len(q) >= self.maxlen:
            self.dropped += 1
        q.append(env)

    def drain(self, limit: int | None = None) -> list[Envelope]:
        out: list[Envelope] = []
        q = self._queue
        n = len(q) if limit is None else min(limit, len(q))
        for _ in range(n):
            try:
                out.append(q.popleft())
            except IndexError:
                break
        return out

    def each(self, callback: Callable[[Envelope], None]) -> int:
        """Give every queued message to ``callback``, oldest first, until the queue is empty; how many.

        ``drain()`` without the lists, for a consumer that takes each message in the
        thread that publishes (an offline run's subscribers, after each step).
        """
        q = self._queue
        pop = q.popleft
        n = 0
        while q:
            try:
                env = pop()
            except IndexError:
                break
            callback(env)
            n += 1
        return n

    def __len__(self) -> int:
        return len(self._queue)

    def close(self) -> None:
        self._bus.unsubscribe(self)


class Collector:
    """Every message of the chosen topics, in order, in a plain list the publishing thread empties.

    For a consumer in the thread that publishes, which takes everything after each step (an
    offline run's subscribers): the bus appends each message with the list's own ``append``
    (no call of ours per message) and nothing is bounded or dropped, so ``each`` must be
    called between steps. A tap (``Tap``) is for a consumer in another thread.
    """

    def __init__(self, bus: TopicBus, topics: frozenset[str] | None) -> None:
        self._bus = bus
        self.topics = topics
        self.items: list[Envelope] = []  # the bus appends to this very list (its route holds ``append``)

    def each(self, callback: Callable[[Envelope], None]) -> int:
        """Give every collected message to ``callback``, oldest first, and forget it; how many.

        As ``Tap.each``: a message published by the callback is given too, and one the
        callback raised on is not given again.
        """
        items = self.items
        if not items:
            return 0
        n = 0
        try:
            for env in items:
                n += 1
                callback(env)
        finally:
            del items[:n]
        return n

    def __len__(self) -> int:
        return len(self.items)

    def close(self) -> None:
        self._bus.unsubscribe(self)


class TopicBus:
    """In-process publish/subscribe over the topic registry; thread-safe, publish never blocks.

    Publishing costs what its subscribers need: the bus keeps, per topic, the subscriptions
    and taps that take it (``_routes``, remade when one comes or goes), so a message goes
    straight to those, and a message nobody takes is only counted and kept as the topic's
    newest (its ``Envelope`` is made if ``latest`` asks for it). Every publish takes the
    next sequence number either way: what a subscriber receives does not depend on who
    else listens.
    """

    def __init__(self, *, strict: bool = True) -> None:
        self._subscribers: tuple[Subscription | Tap | Collector, ...] = ()
        self._listened: frozenset[str] | None = frozenset()  # topics someone takes; None: all
        self._routes: dict[str, tuple[_Take, ...]] = {name: () for name in TOPIC_BY_NAME}
        self._route_any: tuple[_Take, ...] = ()  # a topic outside the registry (strict=False)
        self._latest: dict[str, Envelope | _Held] = {}
        self._counts: dict[str, int] = dict.fromkeys(TOPIC_BY_NAME, 0)  # 0: not published yet
        self._seq = itertools.count(1)
        self._strict = strict
        self._sub_lock = threading.Lock()  # only subscribe/unsubscribe take it, never publish
        self._route_watchers: tuple[Callable[[], None], ...] = ()

    # -- publishing -----------------------------------------------------------------
    def publish(self, topic: str, message: BaseModel, t_s: float | None = None) -> Envelope:
        """Publish a model; ``t_s`` defaults to the message's own ``t_s``."""
        env = self._publish(topic, message, t_s, True)
        assert env is not None
        return env

    def put(self, topic: str, message: BaseModel, t_s: float | None = None) -> None:
        """``publish`` without handing back the envelope (the loop's outbox): what nobody takes costs
        a sequence number, a count and the topic's newest slot.

        ``_publish``'s steps in one call (the loop puts about ten messages a cycle): the same
        sequence number, count, newest slot and delivery, in the same order.
        """
        try:
            route = self._routes[topic]
        except KeyError:  # outside the registry: refused by a strict bus, else to every catch-all
            self._publish(topic, message, t_s, False)
            return
        if route:
            if t_s is None:
                t_s = float(getattr(message, "t_s", 0.0))
            env = _new(Envelope)  # ``_envelope``, written out: a call less for each message taken
            env.topic = topic
            env.t_s = t_s
            env.seq = next(self._seq)
            env._message = message
            env._json = None
            env.model_name = type(message).__name__
            self._counts[topic] += 1  # (every routed topic has its count: ``_update_listened``)
            self._latest[topic] = env
            for take in route:
                take(env)
            return
        self._counts[topic] += 1
        self._latest[topic] = (message, t_s, next(self._seq))

    def _publish(self, topic: str, message: BaseModel, t_s: float | None, want: bool) -> Envelope | None:
        if t_s is None:
            t_s = float(getattr(message, "t_s", 0.0))
        seq = next(self._seq)
        route = self._routes.get(topic)
        if route is None:
            route = self._unknown(topic)
        counts = self._counts
        counts[topic] = counts.get(topic, 0) + 1
        if not (route or want):
            self._latest[topic] = (message, t_s, seq)  # a lax bus's unknown topic nobody takes
            return None
        env = _envelope(topic, t_s, seq, message)
        self._latest[topic] = env
        for take in route:
            take(env)
        return env

    def publish_json(self, topic: str, model_name: str, data: bytes, t_s: float) -> Envelope:
        """Publish a message already encoded as JSON (from the process-isolated loop)."""
        env = Envelope(topic, t_s, next(self._seq), json=data, model_name=model_name)
        route = self._routes.get(topic)
        if route is None:
            route = self._unknown(topic)
        self._latest[topic] = env
        self._counts[topic] = self._counts.get(topic, 0) + 1
        for take in route:
            take(env)
        return env

    def _unknown(self, topic: str) -> tuple[_Take, ...]:
        """The route of a topic outside the registry: refused by a strict bus, else to every catch-all."""
        if self._strict:
            raise KeyError(f"unknown topic {topic!r}")
        return self._route_any

    # -- reading -----------------------------------------------------------------------
    def latest(self, topic: str) -> Envelope | None:
        """The newest message published on a topic, if any."""
        held = self._latest.get(topic)
        if held is None or isinstance(held, Envelope):
            return held
        message, t_s, seq = held  # published while nobody took the topic: its envelope now
        if t_s is None:
            t_s = float(getattr(message, "t_s", 0.0))
        return Envelope(topic, t_s, seq, message=message)

    def latest_message(self, topic: str) -> Any:
        held = self._latest.get(topic)
        if held is None:
            return None
        return held.message if isinstance(held, Envelope) else held[0]

    def counts(self) -> dict[str, int]:
        """Messages published per topic since the bus was made (topics published at least once)."""
        return {topic: n for topic, n in self._counts.items() if n}

    def subscribe(
        self,
        topics: Iterable[str] | None = None,
        *,
        rate_hz: float | None = None,
        thin: bool = False,
        event_depth: int = 1024,
    ) -> Subscription:
        """A new subscription to ``topics`` (all when None).

        ``rate_hz`` caps how often each ``latest`` topic is delivered; ``thin=True`` also
        applies each topic's browser thinning from the registry. Event topics are never
        thinned; at most ``event_depth`` undelivered events are kept.
        """
        names = None if topics is None else frozenset(topics)
        if names is not None and self._strict:
            unknown = sorted(n for n in names if n not in TOPIC_BY_NAME)
            if unknown:
                raise KeyError(f"unknown topics: {', '.join(unknown)}")
        sub = Subscription(self, names, rate_hz=rate_hz, thin=thin, event_depth=event_depth)
        self._add(sub)
        return sub

    def tap(self, topics: Iterable[str] | None = None, *, maxlen: int = 200_000) -> Tap:
        """Every message of ``topics`` in publish order, at most ``maxlen`` undrained."""
        tap = Tap(self, None if topics is None else frozenset(topics), maxlen)
        self._add(tap)
        return tap

    def collect(self, topics: Iterable[str] | None = None) -> Collector:
        """Every message of ``topics`` in publish order, for the publishing thread to take after each step."""
        collector = Collector(self, None if topics is None else frozenset(topics))
        self._add(collector)
        return collector

    def _add(self, sub: Subscription | Tap | Collector) -> None:
        with self._sub_lock:
            self._subscribers = (*self._subscribers, sub)
            self._update_listened()

    def unsubscribe(self, sub: Subscription | Tap | Collector) -> None:
        with self._sub_lock:
            self._subscribers = tuple(s for s in self._subscribers if s is not sub)
            self._update_listened()

    def _update_listened(self) -> None:
        """Remake who takes what (under ``_sub_lock``): the topics listened to and each topic's route."""
        subs = self._subscribers
        names = set(TOPIC_BY_NAME)
        for sub in subs:
            if sub.topics is not None:
                names |= sub.topics  # a non-strict bus may be asked for topics outside the registry
        routes: dict[str, tuple[_Take, ...]] = {}
        for name in names:
            self._counts.setdefault(name, 0)  # a routed topic always has its count (``put``)
            spec = TOPIC_BY_NAME.get(name)
            routes[name] = tuple(_take_of(sub, spec) for sub in subs if sub.topics is None or name in sub.topics)
        self._route_any = tuple(_take_of(sub, None) for sub in subs if sub.topics is None)
        self._routes = routes
        if any(sub.topics is None for sub in subs):
            self._listened = None
        else:
            self._listened = frozenset(name for sub in subs if sub.topics is not None for name in sub.topics)
        for callback in self._route_watchers:
            callback()

    def watch_routes(self, callback: Callable[[], None]) -> None:
        """Call ``callback()`` now and after every change of who takes what (a subscription or tap
        came or went), in the thread that made the change, under the subscription lock.

        For a publisher that decides once what its messages need (``BusOutbox``: whether any
        derived view is taken) instead of asking on every publish.
        """
        with self._sub_lock:
            self._route_watchers = (*self._route_watchers, callback)
            callback()

    def listened(self, topic: str) -> bool:
        """Does any subscription or tap take ``topic`` (one taking every topic counts)?

        For work done only to be published (the derived Foxglove views): skipped when it
        would reach nobody. ``latest(topic)`` then stays at what was last published.
        """
        listened = self._listened
        return listened is None or topic in listened

    @property
    def subscriber_count(self) -> int:
        return len(self._subscribers)


def _take_of(sub: Subscription | Tap | Collector, spec: Topic | None) -> _Take:
    """What the bus calls to give ``sub`` one message of a topic with registry entry ``spec``."""
    if isinstance(sub, Tap):
        return sub._take
    if isinstance(sub, Collector):
        return sub.items.append
    return sub._take_event if spec is not None and spec.keep == "all" else sub._take_latest
