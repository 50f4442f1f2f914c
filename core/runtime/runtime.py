"""``Runtime``: the vehicle's core, implementing ``core.runtime.api.RuntimeApi``.

It owns the drivers, the pipeline, the supervisor and the control loop, the topic bus
and the MCAP recorder. The loop runs either in its own process (``isolation="process"``,
the default: measured in ``docs/runtime.md``, a Python loop sharing its interpreter
with a busy server thread misses its deadlines) or on a dedicated thread
(``isolation="thread"``: tests, benchmarks, fakes that cannot be pickled).

Typical use::

    rt = Runtime(config, data_dir=Path("data"))
    rt.start()                       # drivers open, loop running, recording started
    sub = rt.bus.subscribe(["/estimate", "/supervisor/state"], rate_hz=20, thin=True)
    rt.start_run(2.5)                # Refused(reason) if a start check fails
    ...
    rt.estop("operator pressed e-stop", "estop:panel")   # lock-free, any thread
    rt.stop()

Every method may be called from any thread. Requests the supervisor may refuse wait
for the loop's answer (at most ``request_timeout_s``) and raise ``Refused`` with the
reason; ``estop``, ``heartbeat`` and ``drive`` never wait. Times are loop-clock seconds
(``runtime.now()``) unless the name says otherwise.
"""

from __future__ import annotations

import contextlib
import ctypes
import itertools
import math
import os
import platform
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from concurrent.futures import Future
from concurrent.futures import TimeoutError as FutureTimeout
from dataclasses import dataclass
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any, Literal

from core.config import ScooterdeckConfig
from core.control.pipeline import Pipeline
from core.drivers.base import DriverSet
from core.messages import (
    DriveHealth,
    LoopStats,
    OperatorCommand,
    SupervisorEvent,
    SupervisorState,
    SupervisorStatus,
)
from core.runtime import foxglove
from core.runtime.api import (
    CalibrationProgress,
    Refused,
    RunInfo,
    RuntimeStatus,
)
from core.runtime.bus import TopicBus
from core.runtime.csv_export import export_csv as _export_csv
from core.runtime.link import (
    SHM_ESTOP,
    SHM_HEARTBEAT,
    SHM_SIZE,
    BusOutbox,
    ChildLink,
    FrameReader,
    LocalLink,
    PipeOutbox,
    SharedEstopLatch,
    attach_doubles,
    grow_pipe,
    rebuild,
    shared_doubles,
)
from core.runtime.loop import (
    Clock,
    ControlLoop,
    LoopSummary,
    MonotonicClock,
    Request,
    ScaledClock,
    SteppedClock,
)
from core.runtime.recorder import (
    DEFAULT_MIN_FREE_BYTES,
    DEFAULT_QUOTA_BYTES,
    Recorder,
    delete_run_files,
    export_path,
    list_runs,
    run_path,
)
from core.runtime.supervisor import Trip
from core.runtime.topics import DERIVED_FROM, TOPIC_BY_NAME, DriverStates, derive

Isolation = Literal["thread", "process"]
# The host makes /tf from /estimate and /sim/truth at most this often (s): Foxglove needs no more
VIEW_MIN_INTERVAL_S = {"/estimate": 0.0099, "/sim/truth": 0.0099}
DriverFactory = Callable[[ScooterdeckConfig], DriverSet]
PipelineFactory = Callable[[ScooterdeckConfig], Pipeline]
S = SupervisorState


# --------------------------------------------------------------------------- default factories


def default_drivers(config: ScooterdeckConfig) -> DriverSet:
    """The configured drivers: real by kind, simulated for ``kind: sim`` (``core.drivers.factory``)."""
    from core.drivers.factory import build_drivers

    return build_drivers(config)


def default_pipeline(config: ScooterdeckConfig) -> Pipeline:
    """The configured estimator + controller (``core.control.pipelines.make_pipeline``)."""
    from core.control.pipelines import make_pipeline  # imported when used: the runtime loads without a controller

    return make_pipeline(config)


# --------------------------------------------------------------------------- the loop's process


@dataclass(frozen=True)
class _ChildSpec:
    config: ScooterdeckConfig
    driver_factory: DriverFactory
    pipeline_factory: PipelineFactory
    clock: Clock
    require_operator: bool
    realtime_priority: bool
    loop_slice_s: float | None


REALTIME_PRIORITY = 10  # SCHED_FIFO priority of the loop: above ordinary threads, below the kernel's own


def _set_realtime_priority() -> str:
    """Best effort: SCHED_FIFO, else nice -10; returns what was obtained and, if less, why.

    Real-time scheduling needs CAP_SYS_NICE or an ``rtprio`` limit (``ulimit -r``,
    /etc/security/limits.conf); a raised nice value needs CAP_SYS_NICE or ``ulimit -e``.
    """
    why: list[str] = []
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(REALTIME_PRIORITY))
        return f"SCHED_FIFO {REALTIME_PRIORITY}"
    except AttributeError:
        why.append("no SCHED_FIFO on this OS")
    except OSError as exc:
        why.append(f"SCHED_FIFO refused ({exc.strerror}: needs CAP_SYS_NICE or an rtprio limit)")
    try:
        os.nice(-10)
        return "nice -10 (" + "; ".join(why) + ")"
    except OSError as exc:
        why.append(f"nice -10 refused ({exc.strerror})")
    return "normal (" + "; ".join(why) + ")"


#: The loop process's time slice under Linux's EEVDF scheduler where it runs SCHED_OTHER
#: (no SCHED_FIFO): shorter than the kernel's default (0.7 ms x (1 + log2 CPUs), 1.4 ms on
#: 2 CPUs), so the loop's wake-up preempts a CPU-bound neighbour at once instead of
#: waiting behind it until the next scheduler tick (up to 4 ms at HZ=250); longer than a
#: cycle's CPU time (~0.2 ms for the 1 kHz segway here), so a tick during the cycle does
#: not preempt it. Measured in docs/runtime.md ("Where the loop runs").
LOOP_SLICE_S = 0.5e-3

# struct sched_attr (SCHED_ATTR_SIZE_VER1, 56 bytes): size, policy, flags, nice, priority,
# runtime, deadline, period (ns), util_min, util_max
_SCHED_ATTR = struct.Struct("=IIQiIQQQII")
_SCHED_SETATTR_GETATTR = {  # syscall numbers (Python has no os.sched_setattr)
    "x86_64": (314, 315), "aarch64": (274, 275), "armv7l": (380, 381), "armv6l": (380, 381),
    "i686": (351, 352),
}
_SCHED_NORMAL = 0


def _sched_attr_calls() -> tuple[Any, int, int] | str:
    """(libc, sched_setattr's number, sched_getattr's number), or why there are none here."""
    nums = _SCHED_SETATTR_GETATTR.get(platform.machine()) if sys.platform.startswith("linux") else None
    if nums is None:
        return f"no sched_setattr here: {sys.platform} {platform.machine()}"
    try:
        return ctypes.CDLL(None, use_errno=True), nums[0], nums[1]
    except OSError as exc:  # pragma: no cover - no C library to call through
        return f"no libc: {exc}"


def _get_sched_attr(pid: int) -> list[int] | str:
    """``sched_getattr(pid)`` as the fields of ``_SCHED_ATTR``, or why not."""
    calls = _sched_attr_calls()
    if isinstance(calls, str):
        return calls
    libc, _, get_nr = calls
    buf = ctypes.create_string_buffer(_SCHED_ATTR.size)
    if libc.syscall(get_nr, pid, buf, _SCHED_ATTR.size, 0) != 0:
        return f"sched_getattr failed: {os.strerror(ctypes.get_errno())}"
    return list(_SCHED_ATTR.unpack(buf.raw))


def sched_slice_s(pid: int = 0) -> float | None:
    """The time slice Linux reports for SCHED_OTHER thread ``pid`` (s; 0: the caller), None if it does not.

    Linux 6.12+ reports every fair task's slice (the default one too); older kernels and
    other policies report none.
    """
    attr = _get_sched_attr(pid)
    if isinstance(attr, str) or attr[1] != _SCHED_NORMAL or attr[5] <= 0:
        return None
    return attr[5] * 1e-9


def request_loop_slice(slice_s: float, pid: int = 0) -> str:
    """Ask Linux's EEVDF scheduler for a time slice of ``slice_s`` for thread ``pid`` (0: the caller).

    ``sched_setattr(2)`` with ``sched_runtime`` on a SCHED_OTHER task (Linux 6.12+; no
    privilege needed; the kernel clamps it to 0.1-100 ms). A waking task whose slice is
    shorter than the running task's preempts it (the kernel's PREEMPT_SHORT) where it would
    otherwise wait for the running task's slice to end, noticed at the next tick. The
    policy and nice value stay as they are; a real-time or other policy is left alone.
    Best effort: returns what was obtained ("EEVDF slice 0.50 ms") or the kernel's default
    and why; nothing else changes where the kernel lacks it (older kernels take the call
    and ignore the field: the slice read back says so).
    """
    calls = _sched_attr_calls()
    if isinstance(calls, str):
        return f"kernel default slice ({calls})"
    libc, set_nr, _ = calls
    attr = _get_sched_attr(pid)
    if isinstance(attr, str):
        return f"kernel default slice ({attr})"
    if attr[1] != _SCHED_NORMAL:
        return f"kernel default slice (policy {attr[1]}, not SCHED_OTHER)"
    want_ns = max(1, round(slice_s * 1e9))
    attr[0], attr[2], attr[5] = _SCHED_ATTR.size, 0, want_ns  # the same policy and nice, a slice
    buf = ctypes.create_string_buffer(_SCHED_ATTR.pack(*attr))
    if libc.syscall(set_nr, pid, buf, 0) != 0:
        return f"kernel default slice (sched_setattr refused: {os.strerror(ctypes.get_errno())})"
    got = sched_slice_s(pid)
    clamped = min(max(want_ns, 100_000), 100_000_000)  # the kernel's bounds
    if got is None or round(got * 1e9) != clamped:
        return f"kernel default slice (this kernel ignores custom slices, Linux 6.12+ has them: {platform.release()})"
    return f"EEVDF slice {got * 1e3:.2f} ms"


def own_autogroup() -> str:
    """What a session of its own gives this process's scheduling: its autogroup, or why nothing.

    With ``kernel.sched_autogroup_enabled`` each session is a group that shares the CPU
    with other sessions as a whole; without autogroups (or inside a cgroup with its own
    CPU control, as under systemd with the cpu controller) a session changes nothing.
    """
    try:
        enabled = Path("/proc/sys/kernel/sched_autogroup_enabled").read_text().strip() == "1"
        group = Path("/proc/self/autogroup").read_text().split()[0]
    except (OSError, IndexError):
        return "own session (no autogroups here)"
    return f"own session, autogroup {group}" if enabled else "own session (autogroups off)"


def priority_obtained(priority: str) -> bool:
    """Whether the loop process got real-time (or at least raised) priority."""
    return not priority.startswith("normal")


PR_SET_PDEATHSIG = 1  # prctl(2) on Linux
HOST_PID_ENV = "SCOOTERDECK_HOST_PID"


def _die_with_host(link: ChildLink, host_pid: int | None) -> bool:
    """Ask Linux to signal this process when its parent dies (``PR_SET_PDEATHSIG``).

    The signal (SIGUSR1) only marks the host gone, for the loop to cut and exit in its
    next cycle; the loop checks the same on its own too (command pipe EOF, re-parenting).
    Linux also sends it when the parent *thread* that spawned the process ends, so the
    handler believes it only when the parent process changed. True if the request took.
    """
    def on_signal(signum: int, frame: object) -> None:
        if host_pid is None or os.getppid() != host_pid:
            link.host_gone = True

    try:
        signal.signal(signal.SIGUSR1, on_signal)
        libc = ctypes.CDLL(None, use_errno=True)
        ok = int(libc.prctl(PR_SET_PDEATHSIG, int(signal.SIGUSR1), 0, 0, 0)) == 0
    except (OSError, AttributeError, ValueError):
        ok = False
    if host_pid is not None and os.getppid() != host_pid:
        link.host_gone = True  # the host died before the request took
    return ok


def child_main(argv: Sequence[str]) -> int:
    """Entry point of the loop's process (``python -m core.runtime.runtime --child FDS...``).

    The host passes four inherited file descriptors: the command socket, the data pipe's
    write end, the e-stop pipe's read end and the shared-memory file; the first message on
    the command socket is the pickled ``_ChildSpec``.
    """
    cmd_fd, data_fd, estop_fd, shm_fd = (int(a) for a in argv)
    cmd = Connection(cmd_fd)
    shm = attach_doubles(shm_fd, SHM_SIZE)
    link = ChildLink(cmd, shm, estop_fd)
    outbox = PipeOutbox(data_fd, link)
    host_pid = os.environ.get(HOST_PID_ENV)
    _die_with_host(link, int(host_pid) if host_pid and host_pid.isdigit() else None)
    try:
        spec: _ChildSpec = cmd.recv()  # unpickling imports the factories' modules
    except Exception as exc:
        link.send(("failed", f"cannot load the loop's specification: {type(exc).__name__}: {exc}"))
        return 1
    priority = _set_realtime_priority() if spec.realtime_priority else "normal"
    if spec.loop_slice_s is not None and not priority.startswith("SCHED_FIFO"):
        priority += "; " + request_loop_slice(spec.loop_slice_s)
    if os.getsid(0) == os.getpid() and not priority.startswith("SCHED_FIFO"):
        priority += "; " + own_autogroup()
    try:
        drivers = spec.driver_factory(spec.config)
        pipeline = spec.pipeline_factory(spec.config)
        loop = ControlLoop(
            spec.config, drivers, pipeline, link=link, outbox=outbox, clock=spec.clock,
            require_operator=spec.require_operator, driver_factory=spec.driver_factory,
            pipeline_factory=spec.pipeline_factory,
        )
    except Exception as exc:
        link.send(("failed", f"{type(exc).__name__}: {exc}"))
        return 1
    open_error = _open_or_fault(loop)
    link.send(("ready", {"pid": os.getpid(), "priority": priority, "open_error": open_error}))
    loop.boot()
    if open_error:
        loop.supervisor.trip(loop.clock.now(), _open_fault(open_error))
    try:
        summary = loop.run()
    finally:
        loop.close_drivers()
    outbox.end_cycle()
    link.send(("exit", summary.as_dict(), loop.warnings[-20:]))
    return 0


def _open_or_fault(loop: ControlLoop) -> str | None:
    try:
        loop.open_drivers()
    except Exception as exc:
        return f"{type(exc).__name__}: {exc}"
    return None


def _open_fault(reason: str) -> Trip:
    return Trip(S.FAULT, 0, f"drivers failed to open: {reason}", "runtime")


# --------------------------------------------------------------------------- the runtime


class Runtime:
    """The RuntimeApi over one vehicle: loop, supervisor, drivers, pipeline, bus, recorder.

    ``drivers`` and ``pipeline`` are factories ``f(config)`` (picklable, module-level, for
    process isolation) or, with thread isolation only, ready instances. Defaults: the
    configured drivers (``core.drivers.factory.build_drivers``) and
    ``core.control.pipelines.make_pipeline``. ``clock`` defaults to real time; a
    ``ScaledClock`` runs faster than real time, a ``SteppedClock`` (thread only) as fast as
    the CPU allows. ``require_operator`` (the server sets it) makes an operator holding
    control with a live heartbeat a start condition and a monitor.
    ``realtime_priority`` asks SCHED_FIFO for the loop's process; where it runs
    SCHED_OTHER (not asked, or refused) it asks the scheduler for a time slice of
    ``loop_slice_s`` (``request_loop_slice``; None: the kernel's default), and
    ``loop_priority`` says what it got. ``own_session`` starts the loop's process in a
    session of its own (``setsid``; False: the host's session, as before).
    """

    def __init__(
        self,
        config: ScooterdeckConfig,
        *,
        data_dir: Path | str,
        drivers: DriverSet | DriverFactory | None = None,
        pipeline: Pipeline | PipelineFactory | None = None,
        isolation: Isolation = "process",
        clock: Clock | None = None,
        config_version: int | None = None,
        require_operator: bool = False,
        record: bool = True,
        quota_bytes: int = DEFAULT_QUOTA_BYTES,
        min_free_bytes: int = DEFAULT_MIN_FREE_BYTES,
        fsync: bool = True,
        realtime_priority: bool = False,
        loop_slice_s: float | None = LOOP_SLICE_S,
        own_session: bool = True,
        request_timeout_s: float = 5.0,
        start_timeout_s: float = 60.0,
    ) -> None:
        if isolation not in ("thread", "process"):
            raise ValueError(f"isolation must be 'thread' or 'process', not {isolation!r}")
        if isolation == "process":
            if isinstance(drivers, DriverSet) or (pipeline is not None and not callable(pipeline)):
                raise ValueError("process isolation needs driver and pipeline factories, not instances")
            if isinstance(clock, SteppedClock):
                raise ValueError("a SteppedClock cannot be shared with another process")
        self._config = config
        self._config_version = config_version
        self.data_dir = Path(data_dir)
        self._drivers_arg = drivers if drivers is not None else default_drivers
        self._pipeline_arg = pipeline if pipeline is not None else default_pipeline
        self.isolation: Isolation = isolation
        self.clock: Clock = clock if clock is not None else MonotonicClock()
        self.require_operator = require_operator
        self.record = record
        self.quota_bytes = quota_bytes
        self.min_free_bytes = min_free_bytes
        self.fsync = fsync
        self.realtime_priority = realtime_priority
        self.loop_slice_s = loop_slice_s
        self.own_session = own_session
        self.request_timeout_s = request_timeout_s
        self.start_timeout_s = start_timeout_s
        self._bus = TopicBus()
        self._events_sub = self._bus.subscribe(["/supervisor/events"], event_depth=10_000)
        self._events: deque[SupervisorEvent] = deque(maxlen=1000)
        self._events_lock = threading.Lock()
        self.epoch_ns = 0
        self.recorder: Recorder | None = None
        self.summary: LoopSummary | None = None
        self.warnings: list[str] = []
        self._started = False
        self._stopped = False
        self._reply_status: SupervisorStatus | None = None
        self._operator: str | None = None
        self._dead: str | None = None
        # thread isolation (the latch exists from the start: an e-stop before start() still latches)
        self._local: LocalLink | None = LocalLink() if isolation == "thread" else None
        self._loop: ControlLoop | None = None
        self._thread: threading.Thread | None = None
        self._stop_flag = threading.Event()
        # process isolation
        self._proc: subprocess.Popen[bytes] | None = None
        self._cmd: Any = None
        self._shm: Any = None
        self._shm_fd: int | None = None
        self._data_r: int | None = None
        self._estop_r: int | None = None
        self._estop_w: int | None = None
        self._latch: SharedEstopLatch | None = None
        if isolation == "process":
            self._shm_fd, self._shm = shared_doubles(SHM_SIZE)
            self._shm[SHM_ESTOP] = 0.0
            self._shm[SHM_HEARTBEAT] = math.nan
            self._estop_r, self._estop_w = os.pipe()
            self._latch = SharedEstopLatch(self._shm, self._estop_w, reader=False)
        self._send_lock = threading.Lock()
        self._futures: dict[int, Future[tuple[bool, Any]]] = {}
        self._ids = itertools.count(1)
        self._ready: Future[dict[str, Any]] = Future()
        self._exited = threading.Event()
        self._threads: list[threading.Thread] = []
        self.child_info: dict[str, Any] = {}

    # ------------------------------------------------------------------ properties
    @property
    def config(self) -> ScooterdeckConfig:
        return self._config

    @property
    def bus(self) -> TopicBus:
        """The topic bus the loop publishes to (subscribe here for telemetry)."""
        return self._bus

    @property
    def config_version(self) -> int | None:
        return self._config_version

    @property
    def recording_path(self) -> Path | None:
        return None if self.recorder is None else self.recorder.path

    @property
    def recording_paths(self) -> list[Path]:
        """Every file this runtime recorded to (one per run, one per stretch between runs)."""
        return [] if self.recorder is None else list(self.recorder.paths)

    @property
    def run_recording_paths(self) -> list[Path]:
        """The files that hold a run, oldest first."""
        return [] if self.recorder is None else list(self.recorder.run_paths)

    def now(self) -> float:
        """The loop clock (s since the runtime was made)."""
        return self.clock.now()

    @property
    def loop_priority(self) -> str:
        """The scheduling the loop process obtained ("SCHED_FIFO 10", "nice -10 (...)", "normal (why)")."""
        if self.isolation == "thread":
            return "normal (thread isolation: the loop shares the host's priority)"
        return str(self.child_info.get("priority", "unknown (not started)"))

    @property
    def loop(self) -> ControlLoop | None:
        """The loop object (thread isolation only; None with process isolation)."""
        return self._loop

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> Runtime:
        """Recover crashed recordings, start recording, open the drivers and start the loop."""
        if self._started:
            return self
        self._started = True
        self.epoch_ns = time.time_ns() - round(self.clock.now() * 1e9)
        if self.record:
            self.recorder = Recorder(
                self.data_dir, self._config, config_version=self._config_version, epoch_ns=self.epoch_ns,
                quota_bytes=self.quota_bytes, min_free_bytes=self.min_free_bytes, fsync=self.fsync,
                on_event=self._recorder_event, extra_metadata={"isolation": self.isolation},
            )
            tap = self._bus.tap([t.name for t in TOPIC_BY_NAME.values() if t.recorded])
            self.recorder.start(tap)
        try:
            if self.isolation == "thread":
                self._start_thread()
            else:
                self._start_process()
        except BaseException:
            self._stopped = True
            if self.recorder is not None:
                self.recorder.stop()
            raise
        return self

    def _start_thread(self) -> None:
        drivers = self._drivers_arg(self._config) if callable(self._drivers_arg) else self._drivers_arg
        pipeline = self._pipeline_arg(self._config) if callable(self._pipeline_arg) else self._pipeline_arg
        assert isinstance(drivers, DriverSet) and self._local is not None
        outbox = BusOutbox(self._bus, self.epoch_ns, VIEW_MIN_INTERVAL_S)
        self._loop = ControlLoop(
            self._config, drivers, pipeline, link=self._local, outbox=outbox,
            clock=self.clock, require_operator=self.require_operator,
            driver_factory=self._drivers_arg if callable(self._drivers_arg) else None,
            pipeline_factory=self._pipeline_arg if callable(self._pipeline_arg) else None,
        )
        open_error = _open_or_fault(self._loop)
        self._loop.boot()
        if open_error:
            self._loop.supervisor.trip(self._loop.clock.now(), _open_fault(open_error))

        def run() -> None:
            assert self._loop is not None
            try:
                self.summary = self._loop.run(should_stop=self._stop_flag.is_set)
            except BaseException as exc:  # pragma: no cover - the loop catches its own errors
                self._dead = f"loop thread died: {exc}"
                raise
            finally:
                self._loop.close_drivers()
                self._exited.set()

        self._thread = threading.Thread(target=run, name="control-loop", daemon=True)
        self._thread.start()

    def _start_process(self) -> None:
        cmd_parent, cmd_child = socket.socketpair()
        data_r, data_w = os.pipe()
        grow_pipe(data_w)
        estop_r, shm_fd = self._estop_r, self._shm_fd
        assert estop_r is not None and shm_fd is not None
        spec = _ChildSpec(
            config=self._config,
            driver_factory=self._drivers_arg,  # type: ignore[arg-type]
            pipeline_factory=self._pipeline_arg,  # type: ignore[arg-type]
            clock=self.clock,
            require_operator=self.require_operator,
            realtime_priority=self.realtime_priority,
            loop_slice_s=self.loop_slice_s,
        )
        fds = [cmd_child.fileno(), data_w, estop_r, shm_fd]
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join(p for p in sys.path if p)  # factories from any importable module
        env[HOST_PID_ENV] = str(os.getpid())
        self._proc = subprocess.Popen(
            [sys.executable, "-m", "core.runtime.runtime", "--child", *(str(fd) for fd in fds)],
            pass_fds=fds, env=env, close_fds=True,
            # a session of its own: with autogroups (Linux's default) the kernel shares the CPU
            # between sessions first, so the host's busy threads and whatever else runs in the
            # host's session no longer count against the loop's share (docs/runtime.md); it
            # also keeps a terminal's Ctrl-C from the loop (the host stops it, with its stop)
            start_new_session=self.own_session,
        )
        for fd in (data_w, estop_r, shm_fd):
            os.close(fd)
        self._estop_r = self._shm_fd = None
        cmd_child.close()
        self._cmd = Connection(cmd_parent.detach())
        self._cmd.send(spec)
        self._data_r = data_r
        for target, name in ((self._replies, "runtime-replies"), (self._reader, "runtime-reader")):
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)
        try:
            self.child_info = self._ready.result(self.start_timeout_s)
        except FutureTimeout:
            self._dead = "the loop process did not start in time"
            self._proc.kill()
            raise RuntimeError(self._dead) from None

    def _replies(self) -> None:
        while True:
            try:
                msg = self._cmd.recv()
            except (EOFError, OSError):
                break
            kind = msg[0]
            if kind == "reply":
                _, req_id, ok, value = msg
                fut = self._futures.pop(req_id, None)
                if fut is not None and not fut.done():
                    fut.set_result((ok, value))
            elif kind == "ready":
                self._ready.set_result(msg[1])
            elif kind == "failed":
                self._dead = f"the loop process failed to start: {msg[1]}"
                if not self._ready.done():
                    self._ready.set_exception(RuntimeError(self._dead))
            elif kind == "exit":
                self.summary = LoopSummary(**msg[1])
                self.warnings.extend(msg[2])
        self._exited.set()
        if self._dead is None and not self._stopped:
            self._dead = "the loop process exited"
        if not self._ready.done():
            self._ready.set_exception(RuntimeError(self._dead or "the loop process exited"))
        for fut in list(self._futures.values()):
            if not fut.done():
                fut.set_result((False, self._dead or "the loop process exited"))
        if not self._stopped:
            self._note_host("FAULT", self._dead or "the loop process exited")

    def _reader(self) -> None:
        assert self._data_r is not None
        reader = FrameReader(self._data_r)
        bus, epoch = self._bus, self.epoch_ns
        last_view: dict[str, float] = {}
        while True:
            try:
                frames = reader.read()
            except OSError:
                break
            if frames is None:
                break
            for frame in frames:
                for topic, model_name, fields in frame:
                    message, t_s = rebuild(model_name, fields)
                    env = bus.publish(topic, message, t_s)
                    if topic in DERIVED_FROM:
                        if t_s - last_view.get(topic, -math.inf) < VIEW_MIN_INTERVAL_S.get(topic, 0.0):
                            continue  # the Foxglove pose needs no more than 100 Hz
                        last_view[topic] = t_s
                        try:
                            for name, view in derive(topic, env.message, epoch):
                                bus.publish(name, view, t_s=t_s)
                        except ValueError:
                            pass

    def stop(self, timeout_s: float = 30.0) -> LoopSummary | None:
        """Bring a moving vehicle to standstill, stop the loop, close the drivers, finish the file."""
        if not self._started or self._stopped:
            return self.summary
        self._stopped = True
        if self.isolation == "thread":
            self._stop_flag.set()
            if self._thread is not None:
                self._thread.join(timeout_s)
        else:
            with contextlib.suppress(Exception):
                self._send((0, "shutdown", {}))
            self._exited.wait(timeout_s)
            if self._proc is not None:
                try:
                    self._proc.wait(5.0)
                except subprocess.TimeoutExpired:
                    self._proc.kill()
                    self._proc.wait(5.0)
            for t in self._threads:
                t.join(2.0)
            with contextlib.suppress(OSError):
                self._cmd.close()
            if self._data_r is not None:
                with contextlib.suppress(OSError):
                    os.close(self._data_r)
            # the e-stop pipe's write end stays open: an estop() racing with stop() must never
            # write into a descriptor number the process has reused (its reader is gone: EPIPE)
        if self.recorder is not None:
            time.sleep(0.05)  # let the last published messages reach the tap
            self.recorder.stop()
        return self.summary

    close = stop

    def __enter__(self) -> Runtime:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ------------------------------------------------------------------ requests
    def _send(self, message: tuple[int, str, dict[str, Any]]) -> None:
        with self._send_lock:
            self._cmd.send(message)

    def _request(self, kind: str, args: dict[str, Any] | None = None, *, timeout_s: float | None = None) -> Any:
        """Send a request to the loop and wait for its answer; Refused on refusal."""
        if not self._started or self._stopped:
            raise Refused("the runtime is not running")
        if self._dead is not None:
            raise Refused(self._dead)
        timeout = self.request_timeout_s if timeout_s is None else timeout_s
        fut: Future[tuple[bool, Any]] = Future()
        if self.isolation == "thread":
            assert self._local is not None
            self._local.put(Request(kind, args or {}, lambda ok, v: fut.set_result((ok, v))))
        else:
            req_id = next(self._ids)
            self._futures[req_id] = fut
            try:
                self._send((req_id, kind, args or {}))
            except (OSError, EOFError) as exc:
                self._futures.pop(req_id, None)
                raise Refused(f"the loop process is not reachable: {exc}") from None
        try:
            ok, value = fut.result(timeout)
        except FutureTimeout:
            raise Refused(f"the loop did not answer within {timeout:g} s") from None
        if not ok:
            raise Refused(str(value))
        if isinstance(value, SupervisorStatus):
            self._reply_status = value
        return value

    def _post(self, kind: str, args: dict[str, Any]) -> None:
        """A request without an answer (drive commands): never waits for the loop."""
        if not self._started or self._stopped or self._dead is not None:
            return
        if self.isolation == "thread":
            assert self._local is not None
            self._local.put(Request(kind, args))
        else:
            with contextlib.suppress(OSError, EOFError):
                self._send((0, kind, args))

    # ------------------------------------------------------------------ RuntimeApi: status
    def _supervisor_status(self) -> SupervisorStatus:
        latest = self._bus.latest_message("/supervisor/state")
        reply = self._reply_status
        candidates = [s for s in (latest, reply) if isinstance(s, SupervisorStatus)]
        if not candidates:
            return SupervisorStatus(t_s=self.now(), state=S.IDLE, reason="starting")
        return max(candidates, key=lambda s: s.t_s)

    def status(self) -> RuntimeStatus:
        sup = self._supervisor_status()
        drivers_msg = self._bus.latest_message("/runtime/drivers")
        loop_msg = self._bus.latest_message("/loop")
        state, reason = sup.state, sup.reason
        if self._dead is not None and not self._stopped:
            state, reason = S.FAULT, self._dead
        return RuntimeStatus(
            state=state,
            reason=reason,
            vehicle=self._config.name,
            vehicle_kind=self._config.vehicle.kind,
            drivers=dict(drivers_msg.drivers) if isinstance(drivers_msg, DriverStates) else {},
            run_id=None if self.recorder is None or not self.recorder.active else self.recorder.run_name,
            loop=loop_msg if isinstance(loop_msg, LoopStats) else None,
            calibration_present=self._config.calibration.gyro_present,
            config_version=self._config_version,
            recording=self.recorder is not None and self.recorder.active,
            recording_problem=self.recording_problem(),
            first_cause=sup.first_cause,
            chain=sup.chain,
            awaiting_catch=sup.awaiting_catch,
            drive_health=health if isinstance(health := self._bus.latest_message("/drive/health"), DriveHealth)
            else None,
        )

    def recording_problem(self) -> str | None:
        """Why the present stretch is not being recorded (None: it is)."""
        if not self.record:
            return "recording is off for this runtime"
        if self.recorder is None:
            return "the recorder has not started"
        if self.recorder.active:
            return None
        return self.recorder.failed or "the recorder is not writing"

    def events(self, limit: int = 100) -> Sequence[SupervisorEvent]:
        """The newest supervisor events (oldest first), at most ``limit``."""
        with self._events_lock:
            for env in self._events_sub.poll():
                msg = env.message
                if isinstance(msg, SupervisorEvent):
                    self._events.append(msg)
            items = list(self._events)
        return items[-limit:] if limit > 0 else []

    def wait_for_state(
        self, states: SupervisorState | Sequence[SupervisorState], timeout_s: float = 10.0
    ) -> SupervisorState:
        """Block until the supervisor is in one of ``states`` (wall-time timeout); returns it."""
        wanted = {states} if isinstance(states, SupervisorState) else set(states)
        deadline = time.monotonic() + timeout_s
        while True:
            st = self._supervisor_status().state
            if st in wanted:
                return st
            if time.monotonic() > deadline:
                raise TimeoutError(f"state {st} ({self._supervisor_status().reason}), waited for {sorted(wanted)}")
            time.sleep(0.002)

    # ------------------------------------------------------------------ RuntimeApi: motion
    def start_run(self, speed_m_s: float | None = None, trajectory: str | None = None) -> None:
        """Start a run; warns (an event) when it would not be recorded, or refuses with
        ``safety.start_requires_recording``."""
        if speed_m_s is not None and not math.isfinite(speed_m_s):
            raise Refused("speed_m_s must be finite")
        unrecorded = self._unrecorded_run()
        if unrecorded is not None and self._config.safety.start_requires_recording:
            raise Refused(f"the run would not be recorded: {unrecorded} (safety.start_requires_recording)")
        self._request("start", {"speed_m_s": speed_m_s, "trajectory": trajectory})
        if unrecorded is not None and self.record:  # (recording switched off on purpose: no warning)
            self._note_host("warning", f"this run is not being recorded: {unrecorded}")

    def _unrecorded_run(self) -> str | None:
        """Why a run started now would not be recorded, or None (it will be, or resume at its start)."""
        if not self.record or self.recorder is None:
            return self.recording_problem()
        return self.recorder.problem()

    def stop_run(self, reason: str = "operator stop") -> None:
        self._request("stop", {"reason": reason, "source": "operator"})

    def estop(self, reason: str, source: str) -> None:
        """Latch an e-stop: a lock-free flag the loop acts on at its next cycle. Never refused."""
        if self.isolation == "thread":
            if self._local is not None:
                self._local.latch.request(reason, source)
        elif self._latch is not None:
            self._latch.request(reason, source)

    def reset_estop(self, source: str) -> None:
        self._request("reset", {"source": source})

    def start_problems(self) -> list[str]:
        """Every reason a Start at the configured speed would be refused now (empty: it would not)."""
        return [str(p) for p in self._request("start_problems")]

    def stand_up(self, source: str) -> None:
        """Simulation only: put the vehicle back upright at rest (Refused on hardware or in motion)."""
        self._request("stand_up", {"source": source})

    def catch_vehicle(self, source: str) -> None:
        """Confirm the catch of a stop holding the catch speed: drive cut, steering centred (Refused otherwise)."""
        self._request("catch", {"source": source})

    def drive(self, command: OperatorCommand) -> None:
        """Take an operator command (used while RUNNING); Refused if it is not plausible."""
        if not all(math.isfinite(v) for v in (command.speed_m_s, command.turn)):
            raise Refused("drive command not finite")
        if abs(command.speed_m_s) > self._config.safety.max_speed_m_s:
            raise Refused(f"speed {command.speed_m_s:g} m/s beyond safety.max_speed_m_s")
        if not -1.0 <= command.turn <= 1.0:
            raise Refused("turn must be within -1..1")
        self._post("drive", {"command": command})

    def set_operator(self, holder: str | None) -> None:
        self._operator = holder
        if holder is not None:
            self.heartbeat()
        self._post("operator", {"holder": holder})

    def heartbeat(self) -> None:
        """The control holder is alive (stamped with the loop clock now; never waits)."""
        t = self.now()
        if self.isolation == "thread":
            if self._local is not None:
                self._local.heartbeat = t
        elif self._shm is not None:
            self._shm[SHM_HEARTBEAT] = t

    # ------------------------------------------------------------------ RuntimeApi: config
    def apply_config(self, config: ScooterdeckConfig, version: int | None) -> None:
        """Use a new config; while moving only live-tunable fields may differ (else Refused)."""
        self._request("config", {"config": config}, timeout_s=max(self.request_timeout_s, 30.0))
        self._config = config
        self._config_version = version
        if self.recorder is not None:
            self.recorder.note_config(config, version)

    def start_gyro_calibration(self, duration_s: float) -> None:
        if not math.isfinite(duration_s):
            raise Refused("duration_s must be finite")
        self._request("calibrate", {"duration_s": float(duration_s)})

    def gyro_calibration(self) -> CalibrationProgress:
        msg = self._bus.latest_message("/calibration")
        if msg is None:
            return CalibrationProgress(state="idle", progress=0.0)
        return CalibrationProgress(state=msg.state, progress=msg.progress, reason=msg.reason, result=msg.result)

    # ------------------------------------------------------------------ RuntimeApi: recordings
    def _active_path(self) -> Path | None:
        if self.recorder is not None and self.recorder.active:
            return self.recorder.path
        return None

    def runs(self) -> list[RunInfo]:
        return list_runs(self.data_dir, active=self._active_path())

    def run_path(self, name: str) -> Path:
        """The MCAP of a run; ValueError for a bad name, FileNotFoundError if there is none."""
        path = run_path(self.data_dir, name)
        if not path.is_file():
            raise FileNotFoundError(name)
        return path

    def export_csv(self, name: str) -> Path:
        path = self.run_path(name)
        active = self._active_path()
        if active is not None and path.resolve() == active.resolve():
            raise Refused("the run is still being recorded")
        out = export_path(self.data_dir, name)
        if not out.is_file() or out.stat().st_mtime < path.stat().st_mtime:
            _export_csv(path, out)
        return out

    def delete_run(self, name: str) -> None:
        path = self.run_path(name)
        active = self._active_path()
        if active is not None and path.resolve() == active.resolve():
            raise Refused("the active recording cannot be deleted")
        delete_run_files(self.data_dir, name)

    # ------------------------------------------------------------------ host-side events
    def _note_host(self, level: str, text: str) -> None:
        """An event of the host (recorder, loop process): on /log and /supervisor/events."""
        t = self.now()
        sup = self._supervisor_status()
        state = S.FAULT if level == "FAULT" else sup.state
        event = SupervisorEvent(
            t_s=t, previous=sup.state, state=state, reason=text,
            source="runtime" if level == "FAULT" else "recorder", stop_category=0 if level == "FAULT" else None,
        )
        self._bus.publish("/supervisor/events", event)
        lvl = {
            "info": foxglove.LogLevel.INFO, "warning": foxglove.LogLevel.WARNING,
            "error": foxglove.LogLevel.ERROR, "FAULT": foxglove.LogLevel.FATAL,
        }.get(level, foxglove.LogLevel.INFO)
        self._bus.publish("/log", foxglove.log_line(lvl, text, self.epoch_ns + round(t * 1e9),
                                                    name="runtime"), t_s=t)
        if level == "FAULT":
            self._bus.publish("/supervisor/state", SupervisorStatus(t_s=t, state=S.FAULT, reason=text, stop_category=0))

    def _recorder_event(self, level: str, text: str) -> None:
        self._note_host(level, text)


if __name__ == "__main__":
    if len(sys.argv) >= 2 and sys.argv[1] == "--child":
        # run the properly imported module's entry point (this file also runs as __main__)
        from core.runtime import runtime as _runtime

        sys.exit(_runtime.child_main(sys.argv[2:]))
    sys.exit("usage: python -m core.runtime.runtime --child CMD_FD DATA_FD ESTOP_FD SHM_FD")

__all__ = ["MonotonicClock", "Runtime", "ScaledClock", "SteppedClock", "default_drivers", "default_pipeline"]
