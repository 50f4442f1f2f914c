"""How the loop talks to the rest of the runtime: in the same process, or from its own process.

Thread isolation (``LocalLink`` + ``BusOutbox``): requests go through a ``queue``, the
e-stop latch is a ``LocalEstopLatch``, and the loop publishes straight onto the bus.

Process isolation (``ChildLink`` + ``PipeOutbox`` in the loop's process, ``HostChannels``
in the host): the loop process has one thread, so nothing shares its interpreter lock.

- e-stop: the host writes the reason as one short line to a non-blocking pipe (a write
  of at most ``PIPE_BUF`` bytes is atomic and never blocks) and then sets a flag in
  shared memory (a hint for observers). The pipe itself is the latch: the loop polls it
  at the start of every control cycle, and its wait between cycles wakes as soon as the
  pipe turns readable (``wake_fd``), so the stop goes out at once instead of at the next
  period. A write can only fail when the pipe is full (then it is readable anyway) or
  when the loop is gone. End of file on it means the host closed or lost its end: that
  latches an e-stop once, and the pipe is no longer waited on. No lock anywhere.
- heartbeat: the host writes the loop-clock time of the newest heartbeat into shared
  memory; the loop reads it every cycle.
- requests: pickled over a duplex pipe; the loop polls it without blocking once per
  cycle and answers with the supervisor status or the reason of a refusal.
- messages: the loop batches a cycle's messages as (topic, model name, the model's field
  values) into one length-prefixed pickle frame and writes it to a non-blocking pipe; the
  host rebuilds each model from its fields without validating them again
  (``core.messages.trusted``: the loop built or validated them) and encodes it as JSON
  when a consumer first needs the bytes (``Envelope.json``): the same model, the same
  bytes as if the loop had encoded it, and the loop's cycle does not pay the encoding
  (pickling the field dicts costs about half of encoding the models). If the host is not
  reading, frames queue up to ``MAX_PENDING_BYTES`` and then new ones are dropped and
  counted: a slow host never slows the loop.
"""

from __future__ import annotations

import contextlib
import ctypes
import io
import json
import math
import mmap
import os
import pickle
import queue
import select
import struct
import time
from collections.abc import Callable, Sequence
from multiprocessing.connection import Connection
from typing import Any, cast

from pydantic import BaseModel

from core.messages import Message, trusted
from core.runtime.bus import TopicBus
from core.runtime.loop import Request
from core.runtime.supervisor import LocalEstopLatch
from core.runtime.topics import DERIVED_FROM, DERIVED_VIEWS, MODEL_BY_NAME, derive

FRAME_HEADER = struct.Struct("<I")
MAX_PENDING_BYTES = 8 * 1024 * 1024
PIPE_BUF = 4096
SHM_ESTOP = 0
SHM_HEARTBEAT = 1
SHM_SIZE = 4
F_SETPIPE_SZ = 1031  # fcntl constant on Linux


def grow_pipe(fd: int, size: int = 1 << 20) -> None:
    """Ask Linux for a larger pipe buffer (best effort)."""
    with contextlib.suppress(OSError, ImportError):
        import fcntl

        fcntl.fcntl(fd, F_SETPIPE_SZ, size)


def shared_doubles(n: int) -> tuple[int, Any]:
    """``n`` doubles in an anonymous shared memory file: (its fd, a ctypes array over it)."""
    fd = os.memfd_create("scooterdeck-runtime", 0)
    os.ftruncate(fd, 8 * n)
    return fd, attach_doubles(fd, n)


def attach_doubles(fd: int, n: int) -> Any:
    """The ctypes array of ``shared_doubles`` in another process (from the inherited fd)."""
    buf = mmap.mmap(fd, 8 * n)
    return (ctypes.c_double * n).from_buffer(buf)


# --------------------------------------------------------------------------- in one process


class BusOutbox:
    """Publishes the loop's messages straight onto the bus, with their Foxglove views.

    ``emit`` is the bus's own ``put`` while no derived view (``/tf``, ``/gnss/fix``,
    ``/log``) is taken by anyone: one call per message, nothing asked per message; it
    becomes the view-making emit when a subscription or tap takes a view
    (``TopicBus.watch_routes`` says when), and back when none does.
    """

    emit: Callable[[str, BaseModel], None]

    def __init__(self, bus: TopicBus, epoch_ns: int, view_min_interval_s: dict[str, float] | None = None) -> None:
        self.bus = bus
        self.epoch_ns = epoch_ns
        self.view_min_interval_s = view_min_interval_s or {}
        self._last_view: dict[str, float] = {}
        self.emit = bus.put
        bus.watch_routes(self._rewire)

    def _rewire(self) -> None:
        """``emit`` as who takes what now requires (the bus calls this under its subscription lock)."""
        bus = self.bus
        self.emit = self._emit_with_views if any(map(bus.listened, _VIEW_TOPICS)) else bus.put

    def _emit_with_views(self, topic: str, message: BaseModel) -> None:
        bus = self.bus
        if topic not in DERIVED_FROM or not bus.listened(DERIVED_VIEWS[topic]):  # a view nobody takes is not made
            bus.put(topic, message)  # and a message nobody takes costs next to nothing (TopicBus.put)
            return
        env = bus.publish(topic, message)
        min_interval = self.view_min_interval_s.get(topic, 0.0)
        if env.t_s - self._last_view.get(topic, -math.inf) < min_interval:
            return
        self._last_view[topic] = env.t_s
        for name, derived in derive(topic, message, self.epoch_ns):
            bus.put(name, derived, t_s=env.t_s)

    def end_cycle(self) -> None:
        pass


_VIEW_TOPICS = tuple(sorted(set(DERIVED_VIEWS.values())))
"""The derived views' topics: while nobody takes any of them, ``BusOutbox.emit`` is ``TopicBus.put``."""


def _read_all(fd: int) -> bytes:
    """Everything readable on a non-blocking ``fd`` now (b"" at end of file or when empty)."""
    data = b""
    while True:
        try:
            chunk = os.read(fd, 65536)
        except (BlockingIOError, OSError):
            return data
        if not chunk:
            return data
        data += chunk


class LocalLink:
    """Requests through a queue, the lock-free latch, and a heartbeat slot, all in-process."""

    def __init__(self) -> None:
        self._latch = LocalEstopLatch()
        self._queue: queue.SimpleQueue[Request] = queue.SimpleQueue()
        self.heartbeat: float | None = None

    @property
    def latch(self) -> LocalEstopLatch:
        return self._latch

    @property
    def wake_fd(self) -> int | None:
        """None: with thread isolation the loop's wait is not cut short by an e-stop.

        (A wake pipe here made the stepped-clock tests flaky on a quiet machine, cause not
        found; the served console runs the loop in its own process, whose e-stop pipe does
        wake the wait.)
        """
        return None

    def put(self, request: Request) -> None:
        self._queue.put(request)

    def requests(self) -> Sequence[Request]:
        out: list[Request] = []
        while True:
            try:
                out.append(self._queue.get_nowait())
            except queue.Empty:
                return out

    def heartbeat_t_s(self) -> float | None:
        return self.heartbeat

    def host_alive(self) -> bool:
        return True


# --------------------------------------------------------------------------- across processes


class SharedEstopLatch:
    """The e-stop latch across processes: a line on a non-blocking pipe (then a shared flag).

    The reader's ``pending()`` polls the pipe, not the flag: the line is written before
    the flag, so a reader woken by the line never misses it, and never takes a late flag
    for a second request.
    """

    def __init__(self, shm: Any, fd: int, *, reader: bool) -> None:
        self._shm = shm
        self._fd = fd
        self._reader = reader
        os.set_blocking(fd, False)
        self.last_request_mono = 0.0
        self.closed = False  # the reader saw end of file: the host's end is gone
        self._poll: select.poll | None = None
        if reader:
            self._poll = select.poll()
            self._poll.register(fd, select.POLLIN)

    def request(self, reason: str, source: str) -> None:
        self.last_request_mono = time.perf_counter()
        line = json.dumps([reason[:1000], source[:200]]).encode()[: PIPE_BUF - 1] + b"\n"
        with contextlib.suppress(OSError):  # full (readable anyway) or closed (loop gone)
            os.write(self._fd, line)
        self._shm[SHM_ESTOP] = 1.0

    @property
    def wake_fd(self) -> int | None:
        """The pipe to wait on between cycles; None once it reached end of file."""
        return None if self.closed else self._fd

    def pending(self) -> bool:
        if self.closed:
            return False
        if self._poll is None:
            return bool(self._shm[SHM_ESTOP])
        return bool(self._poll.poll(0))

    def drain(self) -> list[tuple[str, str]]:
        self._shm[SHM_ESTOP] = 0.0
        data = b""
        eof = False
        while True:
            try:
                chunk = os.read(self._fd, 65536)
            except BlockingIOError:
                break
            except OSError:
                eof = True
                break
            if not chunk:
                eof = True
                break
            data += chunk
        out: list[tuple[str, str]] = []
        for line in data.splitlines():
            try:
                reason, source = json.loads(line)
                out.append((str(reason), str(source)))
            except (ValueError, TypeError, RecursionError):
                out.append(("e-stop", "estop"))
        if eof and not self.closed:
            self.closed = True
            if self._poll is not None:
                with contextlib.suppress(KeyError, ValueError):
                    self._poll.unregister(self._fd)
            out.append(("the runtime host closed the e-stop pipe", "runtime"))
        return out


class ChildLink:
    """The loop process's side: requests from the command pipe, latch and heartbeat from shm."""

    def __init__(self, cmd: Connection, shm: Any, estop_fd: int) -> None:
        self._cmd = cmd
        self._shm = shm
        self._latch = SharedEstopLatch(shm, estop_fd, reader=True)
        self._ppid = os.getppid()
        self.host_gone = False

    @property
    def latch(self) -> SharedEstopLatch:
        return self._latch

    @property
    def wake_fd(self) -> int | None:
        """The e-stop pipe: the loop's wait between cycles wakes when it turns readable."""
        return self._latch.wake_fd

    def send(self, message: Any) -> None:
        try:
            self._cmd.send(message)
        except (OSError, EOFError, BrokenPipeError):
            self.host_gone = True

    def requests(self) -> Sequence[Request]:
        out: list[Request] = []
        try:
            while self._cmd.poll(0):
                req_id, kind, args = self._cmd.recv()
                reply = None
                if req_id:
                    def reply(ok: bool, value: Any, _id: int = req_id) -> None:
                        self.send(("reply", _id, ok, value))
                out.append(Request(kind, args, reply))
        except (EOFError, OSError):
            self.host_gone = True
        return out

    def heartbeat_t_s(self) -> float | None:
        value = float(self._shm[SHM_HEARTBEAT])
        return None if math.isnan(value) else value

    def host_alive(self) -> bool:
        return not self.host_gone and os.getppid() == self._ppid


Fields = dict[str, Any]
"""A model's field values by name, in declaration order (its ``__dict__``)."""


class PipeOutbox:
    """Batches a cycle's messages (their field values) and writes them to the host without ever blocking."""

    def __init__(self, fd: int, link: ChildLink | None = None) -> None:
        self._fd = fd
        os.set_blocking(fd, False)
        grow_pipe(fd)
        self._batch: list[tuple[str, str, Fields]] = []
        # one pickler for every frame, in fast mode: no memo (a batch of plain field values
        # has no shared or self references), a fifth cheaper than pickle.dumps. (``fast`` is
        # documented as deprecated; should it go, the memo cleared before each frame keeps
        # every frame standalone, as pickle.dumps made them.)
        self._frame = io.BytesIO()
        self._pickler = pickle.Pickler(self._frame, protocol=pickle.HIGHEST_PROTOCOL)
        with contextlib.suppress(AttributeError):
            self._pickler.fast = True
        self._pending = bytearray()
        self._link = link
        self.frames = 0
        self.dropped_frames = 0

    def emit(self, topic: str, message: BaseModel) -> None:
        # the model's own field dict: a frozen model's, pickled at the end of this cycle
        self._batch.append((topic, type(message).__name__, message.__dict__))

    def end_cycle(self) -> None:
        if self._batch:
            frame = self._frame
            frame.seek(0)
            frame.truncate()
            self._pickler.clear_memo()
            self._pickler.dump(self._batch)
            payload = frame.getvalue()
            self._batch = []
            if len(self._pending) + len(payload) > MAX_PENDING_BYTES:
                self.dropped_frames += 1
            else:
                self._pending += FRAME_HEADER.pack(len(payload)) + payload
                self.frames += 1
        self._write_pending()

    def _write_pending(self) -> None:
        while self._pending:
            try:
                n = os.write(self._fd, self._pending)
            except BlockingIOError:
                return
            except OSError:  # the host closed its end
                self._pending.clear()
                if self._link is not None:
                    self._link.host_gone = True
                return
            del self._pending[:n]


class FrameReader:
    """The host's side of ``PipeOutbox``: reassembles frames from a blocking pipe."""

    def __init__(self, fd: int) -> None:
        self._fd = fd
        self._buf = bytearray()

    def read(self) -> list[list[tuple[str, str, Fields]]] | None:
        """The next complete frames (blocks for data); None at end of file. ``rebuild`` makes the models."""
        chunk = os.read(self._fd, 1 << 20)
        if not chunk:
            return None
        self._buf += chunk
        frames = []
        while len(self._buf) >= FRAME_HEADER.size:
            (n,) = FRAME_HEADER.unpack_from(self._buf)
            if len(self._buf) < FRAME_HEADER.size + n:
                break
            payload = bytes(self._buf[FRAME_HEADER.size : FRAME_HEADER.size + n])
            del self._buf[: FRAME_HEADER.size + n]
            frames.append(pickle.loads(payload))
        return frames


def rebuild(model_name: str, fields: Fields) -> tuple[BaseModel, float]:
    """(the model, its ``t_s``) of one message of a ``PipeOutbox`` frame, built without validation.

    The loop validated (drivers) or built (``trusted``) every value; the model is equal to
    the loop's and serializes to the same bytes (tests/core/runtime/test_link.py).
    """
    message = trusted(cast(type[Message], MODEL_BY_NAME[model_name]), **fields)
    return message, float(fields.get("t_s", 0.0))
