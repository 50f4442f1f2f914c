"""A serial port (pyserial) with bounded reads and writes, shared by the VESC and ZED-F9P drivers.

Every call returns within its stated bound: ``read_some()`` waits at most ``poll_s`` for
the first byte, ``read_available()`` never waits, ``write()`` gives up after
``write_timeout_s``. A port that goes away (USB unplugged, pty closed) raises ``LinkLost``.
"""

from __future__ import annotations

import contextlib
import termios
from collections.abc import Callable
from typing import Any

import serial

SerialFactory = Callable[..., Any]

# What pyserial lets through from a port that went away: OSError (and its SerialException),
# termios.error from tcdrain/tcflush (not an OSError), TypeError once its fd is gone.
_PORT_ERRORS = (OSError, serial.SerialException, termios.error, TypeError)


class LinkLost(OSError):
    """The serial port failed: it could not be opened, went away, or a write timed out."""


class SerialLink:
    """One serial port; opened exclusively so that two programs never drive one device."""

    def __init__(
        self,
        port: str,
        baudrate: int,
        *,
        poll_s: float = 0.002,
        write_timeout_s: float = 0.1,
        serial_factory: SerialFactory | None = None,
    ) -> None:
        self.port = port
        self.baudrate = baudrate
        self.poll_s = poll_s
        self.write_timeout_s = write_timeout_s
        self._factory: SerialFactory = serial_factory or serial.Serial
        self._ser: Any = None

    @property
    def is_open(self) -> bool:
        return self._ser is not None

    def open(self) -> None:
        try:
            self._ser = self._factory(
                port=self.port,
                baudrate=self.baudrate,
                timeout=self.poll_s,
                write_timeout=self.write_timeout_s,
                exclusive=True,
            )
        except (*_PORT_ERRORS, ValueError) as exc:
            raise LinkLost(f"cannot open {self.port}: {exc}") from exc

    def close(self) -> None:
        ser, self._ser = self._ser, None
        if ser is not None:
            with contextlib.suppress(*_PORT_ERRORS):  # the port is already gone
                ser.close()

    def _port(self) -> Any:
        if self._ser is None:
            raise LinkLost(f"{self.port} is not open")
        return self._ser

    def write(self, data: bytes) -> None:
        ser = self._port()
        try:
            n = ser.write(data)
            ser.flush()
        except serial.SerialTimeoutException as exc:
            raise LinkLost(f"write to {self.port} timed out after {self.write_timeout_s} s") from exc
        except _PORT_ERRORS as exc:
            raise LinkLost(f"write to {self.port} failed: {exc}") from exc
        if n is not None and n != len(data):
            raise LinkLost(f"write to {self.port} sent {n} of {len(data)} bytes")

    def read_available(self, max_bytes: int = 65536) -> bytes:
        """Whatever has arrived, without waiting (at most ``max_bytes``)."""
        ser = self._port()
        try:
            n = ser.in_waiting
            if not n:
                return b""
            data: bytes = ser.read(min(n, max_bytes))
        except _PORT_ERRORS as exc:
            raise LinkLost(f"read from {self.port} failed: {exc}") from exc
        return data

    def read_some(self, max_bytes: int = 4096) -> bytes:
        """At least one byte, or b"" after ``poll_s``; then whatever else is waiting."""
        ser = self._port()
        try:
            first: bytes = ser.read(1)
            if not first:
                return b""
            n = ser.in_waiting
            rest: bytes = ser.read(min(n, max_bytes)) if n else b""
        except _PORT_ERRORS as exc:
            raise LinkLost(f"read from {self.port} failed: {exc}") from exc
        return first + rest
