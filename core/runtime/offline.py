"""Offline runs of the one control cycle: ``ControlLoop.step`` on a virtual clock, as fast as the CPU allows.

``run_offline`` builds the same ``ControlLoop`` the runtime runs (supervisor, start checks,
monitors, pipeline, actuator writes, publishing) and drives it on a ``SteppedClock``: the
clock jumps to the next deadline and ``ControlLoop.step`` runs every task due there, the
very step that ``ControlLoop.run`` paces in real time. Nothing of the cycle is written here
again; what is here is what the real-time runtime gets from elsewhere:

- **the link** (``ScriptedLink``): the operator's requests as a script on the virtual clock
  (``Scripted(t_s, kind, args)`` with the kinds ``ControlLoop`` handles: ``operator``,
  ``start``, ``drive``, ``stop``, ``reset``, ``config``, ``calibrate``, ``stand_up``,
  ``shutdown``; and ``estop``, which goes into the lock-free latch the control cycle
  checks first). A request due at t reaches the first control cycle at or after t. When an
  operator is named, it takes control at the start and heartbeats on the virtual clock.
- **the outbox**: ``BusOutbox`` on a ``TopicBus``, wired as ``core.runtime.runtime.Runtime``
  wires it with thread isolation (the same derived Foxglove views ``/tf``, ``/gnss/fix`` and
  ``/log``, thinned the same way), tapped by (a) the MCAP ``Recorder`` of the runtime, in
  one file for the whole offline run (``record_to``), and (b) any ``Subscriber``: a callback
  given every message of its topics in publish order, after each step, in this thread.

The run ends at ``duration_s``, when ``until(loop)`` says so, on a ``shutdown`` request,
or (``stop_on_refusal``) when a scripted request is refused; then any active actuator is
released (``ControlLoop.finish``) and the drivers closed. Deterministic: the same config,
drivers (seed), pipeline and script give the same messages, bit for bit, as
``ControlLoop.run`` on a ``SteppedClock`` fed the same script (tests/core/runtime/test_offline.py).
"""

from __future__ import annotations

import math
import shutil
import tempfile
import time
from collections import deque
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from core.config import ScooterdeckConfig
from core.control.pipeline import Pipeline
from core.drivers.base import DriverSet
from core.messages import SupervisorEvent, SupervisorState
from core.runtime.bus import Envelope, Tap, TopicBus
from core.runtime.link import BusOutbox
from core.runtime.loop import DUE_EPS_S, Clock, ControlLoop, LoopSummary, Request, SteppedClock
from core.runtime.recorder import Recorder
from core.runtime.runtime import VIEW_MIN_INTERVAL_S  # the runtime's thinning of the derived views
from core.runtime.supervisor import LocalEstopLatch, Trip
from core.runtime.topics import recorded_topics

S = SupervisorState
DEFAULT_HEARTBEAT_PERIOD_S = 0.1
"""How often the scripted operator's heartbeat is stamped (virtual s): well inside any timeout."""
RECORDER_BACKLOG = 50_000
"""Messages the recorder may lag behind before the offline run waits for it (its tap holds 200k)."""
RECORDER_STALL_S = 30.0
"""An offline run waiting for its recorder gives up when it took nothing for this long (wall s)."""


@dataclass(frozen=True)
class Scripted:
    """One operator request at loop time ``t_s`` (s): a ``ControlLoop`` request kind, or ``estop``."""

    t_s: float
    kind: str
    args: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class ScriptReply:
    """What the loop answered to a scripted request (``value``: the status, or the refusal's reason)."""

    t_s: float
    kind: str
    ok: bool
    value: Any


@dataclass
class Subscriber:
    """A callback given every message of ``topics`` (None: all) in publish order, after each step."""

    topics: Iterable[str] | None
    on_message: Callable[[Envelope], None]


class _ScriptedLatch(LocalEstopLatch):
    """The in-process latch; scripted e-stops enter it when they are due, before the cycle reads it."""

    def __init__(self, clock: Clock, estops: Sequence[Scripted]) -> None:
        super().__init__()
        self._clock = clock
        self._estops = deque(sorted(estops, key=lambda s: s.t_s))

    def pending(self) -> bool:
        estops = self._estops
        if estops:
            now = self._clock.now()
            while estops and estops[0].t_s <= now + DUE_EPS_S:
                e = estops.popleft()
                self.request(str(e.args.get("reason", "scripted e-stop")), str(e.args.get("source", "estop:script")))
        return self._flag  # ``LocalEstopLatch.pending``


class ScriptedLink:
    """The ``Link`` of an offline run: requests from a script on the loop's (virtual) clock.

    ``heartbeat_period_s``: the operator's heartbeat, stamped at every multiple of it on the
    clock (None: no heartbeat). Every answer is kept in ``replies`` in order.
    """

    def __init__(
        self, clock: Clock, script: Sequence[Scripted] = (), *, heartbeat_period_s: float | None = None
    ) -> None:
        if heartbeat_period_s is not None and not heartbeat_period_s > 0:
            raise ValueError("heartbeat_period_s must be positive")
        self._clock = clock
        for item in script:
            if not math.isfinite(item.t_s) or item.t_s < 0:
                raise ValueError(f"scripted {item.kind!r} at t = {item.t_s!r}: the time must be finite and >= 0")
        self._latch = _ScriptedLatch(clock, [s for s in script if s.kind == "estop"])
        self._queue = deque(sorted((s for s in script if s.kind != "estop"), key=lambda s: s.t_s))
        self.heartbeat_period_s = heartbeat_period_s
        self.replies: list[ScriptReply] = []

    @property
    def latch(self) -> LocalEstopLatch:
        return self._latch

    @property
    def refused(self) -> list[ScriptReply]:
        return [r for r in self.replies if not r.ok]

    def requests(self) -> Sequence[Request]:
        queue = self._queue
        now = self._clock.now()
        if not queue or queue[0].t_s > now + DUE_EPS_S:
            return ()  # nothing due (most cycles): no list made
        out: list[Request] = []
        while self._queue and self._queue[0].t_s <= now + DUE_EPS_S:
            item = self._queue.popleft()

            def reply(ok: bool, value: Any, _t: float = now, _kind: str = item.kind) -> None:
                self.replies.append(ScriptReply(_t, _kind, ok, value))

            out.append(Request(item.kind, dict(item.args), reply))
        return out

    def heartbeat_t_s(self) -> float | None:
        p = self.heartbeat_period_s
        if p is None:
            return None
        return math.floor(self._clock.now() / p + 1e-9) * p

    def host_alive(self) -> bool:
        return True


@dataclass(frozen=True)
class OfflineResult:
    """How an offline run went: loop summary, supervisor events, answers, recording."""

    summary: LoopSummary
    t_end_s: float
    wall_time_s: float
    events: tuple[SupervisorEvent, ...]
    replies: tuple[ScriptReply, ...]
    recorded_to: Path | None
    warnings: tuple[str, ...] = ()

    @property
    def refused(self) -> list[ScriptReply]:
        return [r for r in self.replies if not r.ok]

    @property
    def first_stop(self) -> SupervisorEvent | None:
        """The supervisor's first transition out of RUNNING (the stop that ended the run), if any."""
        return first_stop(self.events)


def first_stop(events: Iterable[SupervisorEvent]) -> SupervisorEvent | None:
    """The first event leaving RUNNING for anything but RUNNING (STOPPING, ESTOP, FAULT, READY)."""
    for e in events:
        if e.previous == S.RUNNING and e.state != S.RUNNING:
            return e
    return None


def _open(loop: ControlLoop) -> None:
    """Open the drivers as the runtime does: a failure is a FAULT with its reason, not an exception."""
    try:
        loop.open_drivers()
    except Exception as exc:
        loop.boot()
        loop.supervisor.trip(loop.clock.now(), Trip(S.FAULT, 0, f"drivers failed to open: {exc}", "runtime"))
        return
    loop.boot()


def run_offline(
    config: ScooterdeckConfig,
    drivers: DriverSet,
    pipeline: Pipeline,
    *,
    duration_s: float,
    script: Sequence[Scripted] = (),
    subscribers: Sequence[Subscriber] = (),
    record_to: Path | None = None,
    until: Callable[[ControlLoop], bool] | None = None,
    stop_on_refusal: bool | Iterable[str] = True,
    require_operator: bool = False,
    operator: str | None = None,
    heartbeat_period_s: float = DEFAULT_HEARTBEAT_PERIOD_S,
    notes: Sequence[str] = (),
    epoch_ns: int | None = None,
    progress: Callable[[float], None] | None = None,
    driver_factory: Callable[[ScooterdeckConfig], DriverSet] | None = None,
    pipeline_factory: Callable[[ScooterdeckConfig], Pipeline] | None = None,
) -> OfflineResult:
    """Run ``ControlLoop.step`` on a ``SteppedClock`` from 0 to ``duration_s`` (s); see the module docstring.

    ``operator``: a client that takes control at t = 0 and heartbeats every
    ``heartbeat_period_s`` virtual seconds (needed when ``require_operator``, as the server
    requires it). ``stop_on_refusal``: end the run when a scripted request is refused
    (True: any; a collection of kinds: those; False: never). ``notes``: lines recorded as
    supervisor notes (source ``offline``) at boot, e.g. what the caller assumed.
    ``record_to``: an MCAP file written by the runtime's recorder (one file, runs
    included). ``epoch_ns``: Unix time of loop time 0 (default: now). ``progress(t)`` is
    called after every step with the loop time. ValueError for a bad duration or script;
    RuntimeError when the recording fails.
    """
    if not (duration_s > 0 and math.isfinite(duration_s)):
        raise ValueError("duration_s must be positive and finite")
    if require_operator and operator is None:
        raise ValueError("require_operator needs an operator (its heartbeat is scripted)")
    clock = SteppedClock()
    stop_kinds: frozenset[str] | None = (
        None if stop_on_refusal is True else frozenset() if stop_on_refusal is False else frozenset(stop_on_refusal)
    )
    full_script = list(script)
    if operator is not None:
        full_script.insert(0, Scripted(0.0, "operator", {"holder": operator}))
    link = ScriptedLink(clock, full_script, heartbeat_period_s=heartbeat_period_s if operator is not None else None)
    epoch = time.time_ns() if epoch_ns is None else epoch_ns
    bus = TopicBus()
    outbox = BusOutbox(bus, epoch, VIEW_MIN_INTERVAL_S)
    events: list[SupervisorEvent] = []
    # collected in this thread and taken after each step (no queue of ours per message)
    events_tap = bus.collect(["/supervisor/events"])
    taps = [(bus.collect(s.topics), s.on_message) for s in subscribers]
    recorder: Recorder | None = None
    rec_tap: Tap | None = None
    tmp: Path | None = None
    if record_to is not None:
        tmp = Path(tempfile.mkdtemp(prefix="scooterdeck-offline-"))
        recorder = Recorder(tmp, config, config_version=None, epoch_ns=epoch, fsync=False, per_run_files=False,
                            extra_metadata={"isolation": "offline"})
        rec_tap = bus.tap([t.name for t in recorded_topics()])
        if not recorder.start(rec_tap):
            shutil.rmtree(tmp, ignore_errors=True)
            raise RuntimeError(f"recording could not start: {recorder.failed}")
    loop = ControlLoop(
        config, drivers, pipeline, link=link, outbox=outbox, clock=clock, require_operator=require_operator,
        driver_factory=driver_factory, pipeline_factory=pipeline_factory,
    )

    def collect_event(env: Envelope) -> None:
        msg = env.message
        if isinstance(msg, SupervisorEvent):
            events.append(msg)

    def dispatch() -> None:
        events_tap.each(collect_event)
        for tap, callback in taps:
            tap.each(callback)
        if rec_tap is not None and recorder is not None and len(rec_tap) > RECORDER_BACKLOG:
            # let the recorder's thread catch up: nothing is dropped offline
            waited_since, backlog = time.monotonic(), len(rec_tap)
            while len(rec_tap) > RECORDER_BACKLOG // 2 and recorder.failed is None:
                time.sleep(0.001)
                if len(rec_tap) < backlog:
                    waited_since, backlog = time.monotonic(), len(rec_tap)
                elif time.monotonic() - waited_since > RECORDER_STALL_S:
                    raise RuntimeError(f"the recorder took no message for {RECORDER_STALL_S:g} s")

    wall0 = time.perf_counter()
    try:
        _open(loop)
        for text in notes:
            loop.supervisor.note(clock.now(), text, "offline")
        loop.outbox.end_cycle()
        dispatch()
        t0 = clock.now()
        end = t0 + duration_s
        loop.schedule(t0)
        replies = link.replies
        answered = 0  # replies already looked at for a refusal that ends the run
        last_due = end + DUE_EPS_S
        while True:
            t_next = loop.next_due_s()
            if t_next > last_due:
                break
            clock.sleep_until(t_next)
            loop.step(clock.now())
            dispatch()
            if progress is not None:
                progress(clock.now())
            if loop.stop_requested:
                break
            if len(replies) > answered:
                new_replies, answered = replies[answered:], len(replies)
                if any(not r.ok and (stop_kinds is None or r.kind in stop_kinds) for r in new_replies):
                    break
            if until is not None and until(loop):
                break
        loop.finish(clock.now())
        dispatch()
    finally:
        loop.close_drivers()
        wall = time.perf_counter() - wall0
        recorded: Path | None = None
        if recorder is not None and tmp is not None:
            recorder.stop()
            try:
                if recorder.failed:
                    raise RuntimeError(f"recording failed: {recorder.failed}")
                assert recorder.path is not None and record_to is not None
                record_to.parent.mkdir(parents=True, exist_ok=True)
                shutil.move(str(recorder.path), record_to)
                recorded = record_to
            finally:
                shutil.rmtree(tmp, ignore_errors=True)
    t_end = clock.now()
    return OfflineResult(
        summary=loop.summary(t_end),
        t_end_s=t_end,
        wall_time_s=wall,
        events=tuple(events),
        replies=tuple(link.replies),
        recorded_to=recorded,
        warnings=tuple(loop.warnings),
    )


__all__ = [
    "DEFAULT_HEARTBEAT_PERIOD_S",
    "OfflineResult",
    "ScriptReply",
    "Scripted",
    "ScriptedLink",
    "Subscriber",
    "first_stop",
    "run_offline",
]
