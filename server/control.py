"""Control ownership: one operator at a time drives, and its link is watched by a dead man's switch.

An operator acquires control and gets a *lease* (a secret id). Only the lease holder may
start a run, drive, and send heartbeats that count. A second operator gets a conflict
unless it asks to take over; then the previous holder's lease is revoked and, if it has a
control websocket attached, it is told at once; the new holder's answer names whom it
took over from and whether a run was going on, and the supervisor records the take-over
as an event that every panel sees.

The heartbeat watchdog runs on its own thread, not on the asyncio event loop, so a busy
or stuck server cannot starve it: while the supervisor is RUNNING, if the holder's newest
heartbeat is older than ``safety.heartbeat_timeout_s`` (or nobody holds control), it
latches an e-stop with the reason ``"operator link lost"``. Heartbeats are also passed on
to the runtime (``RuntimeApi.heartbeat``) so its supervisor can watch them too.

Drive commands carry the client's sequence number and its monotonic time ``t_s``.
Sequence numbers are bounded per lease: at most ``MAX_SEQ``, and at most
``MAX_SEQ_STEP`` above the last one (a new lease counts from 0; ``MAX_T_STEP_S`` for
the time); a command beyond
either bound is refused with a clear error and changes nothing, so no single command
can lock a lease out of driving. A command whose sequence number is not above the last
one, whose time went backwards, or
that arrives later than ``drive_max_age_s`` beyond the least delay seen on this lease
(clock offsets cancel out) is dropped. A command arriving on a connection that has been
superseded by a reconnect is dropped too, so nothing queued before a reconnect runs after it.
"""

from __future__ import annotations

import logging
import secrets
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import Any, Literal

from pydantic.dataclasses import dataclass as pydantic_dataclass

from core.messages import OperatorCommand, SupervisorState
from core.runtime.api import Refused, RuntimeApi

log = logging.getLogger(__name__)

LINK_LOST_REASON = "operator link lost"
WATCHDOG_SOURCE = "server:heartbeat-watchdog"
#: States in which a lost operator link latches the e-stop (as the supervisor's own monitor).
WATCHED_STATES = frozenset({SupervisorState.RUNNING, SupervisorState.STOPPING})
#: Highest sequence number a drive command may carry, and the largest step between two.
MAX_SEQ = 2**32 - 1
MAX_SEQ_STEP = 2**20
#: Largest step of a drive command's client time ``t_s`` over the previous one (s).
MAX_T_STEP_S = 3600.0

Notify = Callable[[dict[str, Any]], None]


class ControlError(Exception):
    """A control request that cannot be granted; ``status`` is the HTTP status to answer with."""

    def __init__(self, status: int, reason: str) -> None:
        self.status = status
        self.reason = reason
        super().__init__(reason)


@dataclass
class Lease:
    lease_id: str
    holder: str
    acquired_mono: float
    acquired_at: str
    last_heartbeat_mono: float
    last_seq: int | None = None
    last_t_s: float | None = None
    min_offset_s: float | None = None
    connection: int | None = None  # the control websocket attached to this lease
    dropped: int = 0
    took_over_from: str | None = None  # the holder this lease took control from
    took_over_running: bool = False  # whether a run was going on at the take-over


@dataclass(frozen=True)
class DriveVerdict:
    accepted: bool
    reason: str | None = None
    late_s: float = 0.0


@pydantic_dataclass(frozen=True)
class ControlSnapshot:
    """Who holds control and how fresh its link is (also the GET /api/control response)."""

    holder: str | None
    since: str | None
    held_for_s: float | None
    heartbeat_age_s: float | None
    heartbeat_timeout_s: float
    link: Literal["websocket", "rest"] | None
    dropped_drive_commands: int


@dataclass
class _Connection:
    notify: Notify
    lease_id: str | None = None
    lost: str | None = None  # why this connection no longer holds control


@dataclass
class WatchdogTrip:
    """One e-stop latched by the watchdog: when, and how old the newest heartbeat was."""

    mono: float
    heartbeat_age_s: float
    timeout_s: float


def seq_problem(lease: Lease, seq: int, t_s: float) -> str | None:
    """Why a drive command's ``seq``/``t_s`` is beyond this lease's bounds, or None."""
    if not 0 <= seq <= MAX_SEQ:
        return f"seq {seq} outside 0..{MAX_SEQ}"
    last = -1 if lease.last_seq is None else lease.last_seq  # a new lease counts from 0
    if seq > last + MAX_SEQ_STEP:
        shown = "a new lease starts at 0" if lease.last_seq is None else f"the last one was {last}"
        return f"seq {seq} jumps more than {MAX_SEQ_STEP} ahead ({shown}); count up by one"
    if lease.last_t_s is not None and t_s > lease.last_t_s + MAX_T_STEP_S:
        return f"t_s {t_s:g} jumps more than {MAX_T_STEP_S:g} s ahead of the last one ({lease.last_t_s:g})"
    return None


@dataclass
class ControlManager:
    """The single source of truth for who holds control; safe to call from any thread."""

    runtime: RuntimeApi
    drive_max_age_s: float = 0.25
    clock: Callable[[], float] = time.monotonic
    _lock: threading.RLock = field(default_factory=threading.RLock, init=False)
    _lease: Lease | None = field(default=None, init=False)
    _revoked: OrderedDict[str, str] = field(default_factory=OrderedDict, init=False)
    _connections: dict[int, _Connection] = field(default_factory=dict, init=False)
    _next_connection: int = field(default=1, init=False)
    _stop: threading.Event = field(default_factory=threading.Event, init=False)
    _thread: threading.Thread | None = field(default=None, init=False)
    trips: list[WatchdogTrip] = field(default_factory=list, init=False)
    _last_trip_key: tuple[str | None, float] | None = field(default=None, init=False)

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        if self._thread is not None:
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self._watch, name="heartbeat-watchdog", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None

    @property
    def timeout_s(self) -> float:
        return float(self.runtime.config.safety.heartbeat_timeout_s)

    # ------------------------------------------------------------------ ownership
    def acquire(self, holder: str, take_over: bool = False) -> Lease:
        """Give control to ``holder``; 409 if someone else holds it and ``take_over`` is False."""
        with self._lock:
            current = self._lease
            if current is not None and not take_over:
                raise ControlError(
                    409,
                    f"control is held by {current.holder!r} since {current.acquired_at}; "
                    "send take_over to take it",
                )
            now = self.clock()
            running = current is not None and self.runtime.status().state in WATCHED_STATES
            lease = Lease(
                lease_id=secrets.token_urlsafe(24),
                holder=holder,
                acquired_mono=now,
                acquired_at=datetime.now(UTC).isoformat(timespec="seconds"),
                last_heartbeat_mono=now,
                took_over_from=None if current is None else current.holder,
                took_over_running=running,
            )
            if current is not None:
                during = " during a run" if running else ""
                self._revoke(current, f"control was taken over by {holder!r}{during}", new_holder=holder)
            self._lease = lease
            self.runtime.set_operator(holder)
            self.runtime.heartbeat()
            log.info("control acquired by %r%s", holder, " (take-over)" if current else "")
            return lease

    def release(self, lease_id: str) -> None:
        """Give control back. While RUNNING the run is first stopped (controlled stop)."""
        with self._lock:
            lease = self._check(lease_id)
            if self.runtime.status().state == SupervisorState.RUNNING:
                try:
                    self.runtime.stop_run("operator released control")
                except Refused as exc:
                    log.warning("stop on release refused: %s", exc.reason)
            self._revoke(lease, "control was released", new_holder=None)
            self._lease = None
            self.runtime.set_operator(None)
            log.info("control released by %r", lease.holder)

    def _revoke(self, lease: Lease, reason: str, new_holder: str | None) -> None:
        self._revoked[lease.lease_id] = reason
        while len(self._revoked) > 32:
            self._revoked.popitem(last=False)
        if lease.connection is not None:
            conn = self._connections.get(lease.connection)
            if conn is not None:
                conn.lease_id = None
                conn.lost = reason
                conn.notify({"type": "control_lost", "holder": new_holder, "reason": reason})

    def _check(self, lease_id: str) -> Lease:
        lease = self._lease
        if lease is not None and secrets.compare_digest(lease.lease_id.encode(), lease_id.encode()):
            return lease
        if lease_id in self._revoked:
            raise ControlError(409, self._revoked[lease_id])
        if lease is None:
            raise ControlError(409, "nobody holds control: acquire it first")
        raise ControlError(409, f"control is held by {lease.holder!r}, not by this lease")

    def holds(self, lease_id: str) -> bool:
        with self._lock:
            try:
                self._check(lease_id)
            except ControlError:
                return False
            return True

    def require_fresh(self, lease_id: str) -> Lease:
        """The lease, if it holds control and its newest heartbeat is within the timeout."""
        with self._lock:
            lease = self._check(lease_id)
            age = self.clock() - lease.last_heartbeat_mono
            if age > self.timeout_s:
                raise ControlError(
                    409,
                    f"no heartbeat from the control holder for {age:.2f} s "
                    f"(timeout {self.timeout_s:.2f} s): send heartbeats before starting",
                )
            return lease

    # ------------------------------------------------------------------ websocket links
    def connect(self, notify: Notify) -> int:
        """Register a control websocket; ``notify`` must be thread-safe. Returns its id."""
        with self._lock:
            cid = self._next_connection
            self._next_connection += 1
            self._connections[cid] = _Connection(notify)
            return cid

    def disconnect(self, connection: int) -> None:
        """Forget a websocket. Control stays with the lease: a lost link is what the watchdog is for."""
        with self._lock:
            self._connections.pop(connection, None)
            lease = self._lease
            if lease is not None and lease.connection == connection:
                lease.connection = None

    def attach(self, lease_id: str, connection: int) -> Lease:
        """Bind a (re)connected websocket to the lease; the previous connection is superseded."""
        with self._lock:
            lease = self._check(lease_id)
            old = lease.connection
            if old is not None and old != connection and old in self._connections:
                self._connections[old].lease_id = None
                self._connections[old].lost = "this connection was superseded by a reconnect"
                self._connections[old].notify(
                    {"type": "superseded", "reason": "another connection attached to this lease"}
                )
            lease.connection = connection
            conn = self._connections.get(connection)
            if conn is not None:
                conn.lease_id, conn.lost = lease.lease_id, None
            return lease

    def lease_of(self, connection: int) -> str | None:
        with self._lock:
            conn = self._connections.get(connection)
            return None if conn is None else conn.lease_id

    def why_not_holding(self, connection: int) -> str:
        """Why a connection without a lease may not drive (for its refusal)."""
        with self._lock:
            conn = self._connections.get(connection)
            if conn is not None and conn.lost:
                return conn.lost
            return "this connection holds no control: acquire or attach first"

    # ------------------------------------------------------------------ heartbeats and driving
    def heartbeat(self, lease_id: str, connection: int | None = None) -> float:
        """Record a heartbeat from the holder; returns the age of the previous one (s)."""
        with self._lock:
            lease = self._check(lease_id)
            self._same_link(lease, connection)
            now = self.clock()
            age = now - lease.last_heartbeat_mono
            lease.last_heartbeat_mono = now
            self.runtime.heartbeat()
            return age

    def _same_link(self, lease: Lease, connection: int | None) -> None:
        if connection is not None and lease.connection is not None and lease.connection != connection:
            raise ControlError(409, "this connection was superseded by a reconnect")

    def drive(
        self,
        lease_id: str,
        seq: int,
        t_s: float,
        command: Callable[[], OperatorCommand],
        connection: int | None = None,
    ) -> DriveVerdict:
        """Pass one drive command to the runtime unless it is stale or out of order.

        ``command`` builds the runtime's command (stamped on the loop clock) only once the
        command is accepted. Raises ControlError if ``lease_id`` does not hold control and
        Refused if the runtime refuses it.
        """
        with self._lock:
            lease = self._check(lease_id)
            self._same_link(lease, connection)
            problem = seq_problem(lease, seq, t_s)
            if problem is not None:
                raise ControlError(422, problem)
            if lease.last_seq is not None and seq <= lease.last_seq:
                lease.dropped += 1
                return DriveVerdict(False, f"out of order: seq {seq} is not above {lease.last_seq}")
            if lease.last_t_s is not None and t_s < lease.last_t_s:
                lease.dropped += 1
                lease.last_seq = seq
                return DriveVerdict(False, f"out of order: t_s {t_s} is before {lease.last_t_s}")
            now = self.clock()
            offset = now - t_s
            if lease.min_offset_s is None or offset < lease.min_offset_s:
                lease.min_offset_s = offset
            late = offset - lease.min_offset_s
            lease.last_seq, lease.last_t_s = seq, t_s
            if late > self.drive_max_age_s:
                lease.dropped += 1
                return DriveVerdict(False, f"stale: {late * 1000:.0f} ms late", late)
            self.runtime.drive(command())
            lease.last_heartbeat_mono = now
            self.runtime.heartbeat()
            return DriveVerdict(True, None, late)

    def last_seq(self, lease_id: str) -> int | None:
        with self._lock:
            return self._check(lease_id).last_seq

    # ------------------------------------------------------------------ status
    def snapshot(self) -> ControlSnapshot:
        with self._lock:
            lease = self._lease
            timeout = self.timeout_s
            if lease is None:
                return ControlSnapshot(None, None, None, None, timeout, None, 0)
            now = self.clock()
            return ControlSnapshot(
                holder=lease.holder,
                since=lease.acquired_at,
                held_for_s=now - lease.acquired_mono,
                heartbeat_age_s=now - lease.last_heartbeat_mono,
                heartbeat_timeout_s=timeout,
                link="websocket" if lease.connection is not None else "rest",
                dropped_drive_commands=lease.dropped,
            )

    # ------------------------------------------------------------------ watchdog
    def watchdog_interval_s(self) -> float:
        return min(0.01, max(0.001, self.timeout_s / 50.0))

    def check_link(self) -> WatchdogTrip | None:
        """One watchdog step: latch the e-stop if RUNNING or STOPPING with a lost operator link."""
        lease = self._lease
        now = self.clock()
        timeout = self.timeout_s
        age = float("inf") if lease is None else now - lease.last_heartbeat_mono
        if age <= timeout:
            return None
        key = (None, 0.0) if lease is None else (lease.lease_id, lease.last_heartbeat_mono)
        if key == self._last_trip_key:
            return None  # already tripped for this very silence
        # Only now ask the runtime for its state: the common (fresh) path costs nothing.
        if self.runtime.status().state not in WATCHED_STATES:
            return None
        self._last_trip_key = key
        self.runtime.estop(LINK_LOST_REASON, WATCHDOG_SOURCE)
        trip = WatchdogTrip(now, age, timeout)
        self.trips.append(trip)
        del self.trips[:-100]
        log.warning("e-stop: %s (newest heartbeat %.3f s old, timeout %.3f s)", LINK_LOST_REASON, age, timeout)
        return trip

    def _watch(self) -> None:
        while not self._stop.wait(self.watchdog_interval_s()):
            try:
                self.check_link()
            except Exception:  # the watchdog must survive anything the runtime raises
                log.exception("heartbeat watchdog step failed")
