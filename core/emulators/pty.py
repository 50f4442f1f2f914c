"""A device emulated on a pseudo-terminal: the driver opens ``port`` like a USB serial device.

The emulator owns the master side and runs one thread that reads the driver's bytes and
calls ``on_bytes``, and calls ``on_tick`` every ``tick_s`` (for streams and timeouts).
``unplug()`` closes the pty under the driver's feet, as pulling the USB cable would.
Output to a driver that does not read is dropped once the pty buffer is full, as a real
UART overruns, so the emulator thread never blocks.
"""

from __future__ import annotations

import contextlib
import os
import select
import threading
import time
import tty
from types import TracebackType


class PtyDevice:
    """Base of the emulated serial devices; subclasses implement on_bytes/on_tick."""

    def __init__(self, name: str, tick_s: float = 0.002) -> None:
        self.name = name
        self.tick_s = tick_s
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)  # no echo, no line editing: a byte pipe like a USB CDC device
        os.set_blocking(self._master, False)
        self.port = os.ttyname(self._slave)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"emulator-{name}", daemon=True)
        self.unplugged = False
        self._unplug_requested = threading.Event()
        self._unplugged_event = threading.Event()
        self.dropped_bytes = 0
        self.bytes_in = 0
        self.error: BaseException | None = None

    # -- lifecycle -------------------------------------------------------------------
    def start(self) -> PtyDevice:
        self._thread.start()
        return self

    def __enter__(self) -> PtyDevice:
        return self.start()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive() and threading.current_thread() is not self._thread:
            self._thread.join(timeout=2.0)
        self._close_fds()

    def unplug(self) -> None:
        """Close the pty: once this returns, the driver's reads and writes on ``port`` fail.

        The emulator thread closes the fds itself, between its system calls: a close while
        it sits in select() would leave the pty open until that call returns.
        """
        if self._thread.is_alive() and threading.current_thread() is not self._thread:
            self._unplug_requested.set()
            if self._unplugged_event.wait(timeout=2.0):
                return
        with self._lock:
            self.unplugged = True
            self._close_fds()

    def _close_fds(self) -> None:
        for attr in ("_master", "_slave"):
            fd = getattr(self, attr)
            if fd >= 0:
                with contextlib.suppress(OSError):  # already closed
                    os.close(fd)
                setattr(self, attr, -1)

    # -- I/O -------------------------------------------------------------------------
    def write(self, data: bytes) -> None:
        """Send bytes to the driver (dropped when the driver does not read them)."""
        with self._lock:
            if self._master < 0:
                return
            try:
                n = os.write(self._master, data)
            except BlockingIOError:
                n = 0
            except OSError:
                return
            self.dropped_bytes += len(data) - n

    def _run(self) -> None:
        next_tick = time.monotonic()
        try:
            while not self._stop.is_set():
                if self._unplug_requested.is_set() and not self.unplugged:
                    with self._lock:
                        self.unplugged = True
                        self._close_fds()
                    self._unplugged_event.set()
                with self._lock:
                    fd = self._master
                if fd < 0:
                    time.sleep(self.tick_s)
                    continue
                timeout = max(0.0, next_tick - time.monotonic())
                try:
                    ready, _, _ = select.select([fd], [], [], timeout)
                except (OSError, ValueError):
                    continue  # closed by unplug() meanwhile
                if ready:
                    try:
                        data = os.read(fd, 4096)
                    except BlockingIOError:
                        data = b""
                    except OSError:
                        data = b""
                    if data:
                        self.bytes_in += len(data)
                        self.on_bytes(data)
                now = time.monotonic()
                if now >= next_tick:
                    self.on_tick(now)
                    next_tick = now + self.tick_s
        except BaseException as exc:  # keep the failure for the test to see
            self.error = exc
            raise

    # -- for subclasses --------------------------------------------------------------
    def on_bytes(self, data: bytes) -> None:
        """Bytes the driver sent."""

    def on_tick(self, now_s: float) -> None:
        """Called every ``tick_s`` with the monotonic time."""
