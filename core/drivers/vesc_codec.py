"""The VESC serial protocol of the bldc firmware: framing, CRC-16/XMODEM, commands and replies.

Layouts follow the bldc firmware (``comm/packet.c`` for framing, ``comm/commands.c`` and
``datatypes.h`` for the payloads; see ``../shared/REFERENCE.md`` section 4):

- frame: ``02 len payload crcHi crcLo 03`` for payloads of 1..255 bytes, ``03 lenHi lenLo
  payload crcHi crcLo 03`` for 255..65535 bytes; the CRC is CRC-16/XMODEM (poly 0x1021,
  init 0) over the payload; every multi-byte field is big-endian.
- a payload starts with its command id (``CommId``). Set-points are int32: SET_CURRENT and
  SET_CURRENT_BRAKE in mA, SET_RPM in electrical rpm, SET_DUTY in duty x 1e5.
- FORWARD_CAN wraps a payload for the VESC with that CAN id behind the one on the port;
  its reply comes back unwrapped on the same port.

The firmware refuses payloads longer than ``PACKET_MAX_PL_LEN`` (512 by default); so does
``StreamParser``, which decides on every candidate frame as the firmware's
``packet_process_byte`` does (wait for the whole announced frame; on a bad frame drop one
byte and look for the next start byte), so its output does not depend on how the bytes
were chunked, and reports every rejected frame with its reason. Replies are encoded as
the firmware encodes them: scaled floats truncated toward zero (``firmware_scaled``), the
FW_VERSION reply with every trailing field up to the hardware CRC.
"""

from __future__ import annotations

import math
import struct
from collections import deque
from dataclasses import dataclass, field
from enum import IntEnum

MAX_PAYLOAD_LEN = 512  # bytes; the firmware's PACKET_MAX_PL_LEN default
_SHORT_START = 0x02
_LONG_START = 0x03
_STOP = 0x03
_INT32_MIN = -(2**31)
_INT32_MAX = 2**31 - 1


class CommId(IntEnum):
    """Command ids of ``COMM_PACKET_ID`` used here (bldc ``datatypes.h``)."""

    FW_VERSION = 0
    GET_VALUES = 4
    SET_DUTY = 5
    SET_CURRENT = 6
    SET_CURRENT_BRAKE = 7
    SET_RPM = 8
    SET_POS = 9
    ALIVE = 30
    FORWARD_CAN = 34
    GET_VALUES_SELECTIVE = 50


# ``mc_fault_code`` of bldc ``datatypes.h`` (FAULT_CODE_<name>), codes 0..33 in enum order.
FAULT_NAMES: dict[int, str] = {
    0: "NONE",
    1: "OVER_VOLTAGE",
    2: "UNDER_VOLTAGE",
    3: "DRV",
    4: "ABS_OVER_CURRENT",
    5: "OVER_TEMP_FET",
    6: "OVER_TEMP_MOTOR",
    7: "GATE_DRIVER_OVER_VOLTAGE",
    8: "GATE_DRIVER_UNDER_VOLTAGE",
    9: "MCU_UNDER_VOLTAGE",
    10: "BOOTING_FROM_WATCHDOG_RESET",
    11: "ENCODER_SPI",
    12: "ENCODER_SINCOS_BELOW_MIN_AMPLITUDE",
    13: "ENCODER_SINCOS_ABOVE_MAX_AMPLITUDE",
    14: "FLASH_CORRUPTION",
    15: "HIGH_OFFSET_CURRENT_SENSOR_1",
    16: "HIGH_OFFSET_CURRENT_SENSOR_2",
    17: "HIGH_OFFSET_CURRENT_SENSOR_3",
    18: "UNBALANCED_CURRENTS",
    19: "BRK",
    20: "RESOLVER_LOT",
    21: "RESOLVER_DOS",
    22: "RESOLVER_LOS",
    23: "FLASH_CORRUPTION_APP_CFG",
    24: "FLASH_CORRUPTION_MC_CFG",
    25: "ENCODER_NO_MAGNET",
    26: "ENCODER_MAGNET_TOO_STRONG",
    27: "PHASE_FILTER",
    28: "ENCODER_FAULT",
    29: "LV_OUTPUT_FAULT",
    30: "ENCODER_SLIP",
    31: "OVERSPEED",
    32: "UNDERSPEED",
    33: "ABS_OVERSPEED",
}


def fault_name(code: int) -> str:
    """The firmware's name of a fault code (``mc_fault_code``), or ``FAULT_<n>``."""
    return FAULT_NAMES.get(code, f"FAULT_{code}")


class VescCodecError(ValueError):
    """Bytes that are not a valid VESC frame or payload, or a value that cannot be encoded."""


class FrameError(VescCodecError):
    """A frame the parser rejected; ``reason`` is one of the short codes below.

    ``bad-length`` (zero, or a long header for a short payload), ``oversized``,
    ``bad-stop``, ``bad-crc``, ``truncated``, ``bad-start``, ``trailing``.
    """

    def __init__(self, reason: str, message: str) -> None:
        self.reason = reason
        super().__init__(message)


class PayloadError(VescCodecError):
    """A payload with a wrong id or too few bytes for its layout, or an unencodable value."""


# --------------------------------------------------------------------------- CRC and framing


def _make_crc_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else (crc << 1)
        table.append(crc & 0xFFFF)
    return tuple(table)


_CRC_TABLE = _make_crc_table()


def crc16_xmodem(data: bytes | bytearray | memoryview) -> int:
    """CRC-16/XMODEM (poly 0x1021, init 0x0000, no reflection, no final xor)."""
    crc = 0
    for byte in bytes(data):
        crc = ((crc << 8) & 0xFFFF) ^ _CRC_TABLE[((crc >> 8) ^ byte) & 0xFF]
    return crc


def encode_frame(payload: bytes, max_payload_len: int = MAX_PAYLOAD_LEN) -> bytes:
    """Frame one payload: short header up to 255 bytes, long header above."""
    n = len(payload)
    if n == 0:
        raise FrameError("bad-length", "cannot frame an empty payload")
    if n > max_payload_len:
        raise FrameError("oversized", f"payload of {n} bytes exceeds the limit of {max_payload_len}")
    header = bytes((_SHORT_START, n)) if n <= 255 else bytes((_LONG_START, n >> 8, n & 0xFF))
    crc = crc16_xmodem(payload)
    return header + payload + bytes((crc >> 8, crc & 0xFF, _STOP))


@dataclass(frozen=True)
class _Header:
    start_len: int  # bytes before the payload
    payload_len: int


def _parse_header(buf: bytes | bytearray, max_payload_len: int) -> _Header | FrameError | None:
    """The header at buf[0]; None when more bytes are needed; FrameError when invalid."""
    if not buf:
        return None
    start = buf[0]
    if start == _SHORT_START:
        if len(buf) < 2:
            return None
        n = buf[1]
        if n == 0:
            return FrameError("bad-length", "frame with a zero payload length")
        header = _Header(2, n)
    elif start == _LONG_START:
        if len(buf) < 3:
            return None
        n = (buf[1] << 8) | buf[2]
        if n < 255:
            return FrameError("bad-length", f"long frame header for a {n}-byte payload")
        header = _Header(3, n)
    else:
        return FrameError("bad-start", f"start byte 0x{start:02x} is neither 0x02 nor 0x03")
    if header.payload_len > max_payload_len:
        return FrameError(
            "oversized",
            f"frame announces a {header.payload_len}-byte payload, above the limit of {max_payload_len}",
        )
    return header


def _check_body(buf: bytes | bytearray, header: _Header) -> bytes | FrameError:
    """The payload of a complete frame at buf[0], or why it is invalid."""
    s, n = header.start_len, header.payload_len
    payload = bytes(buf[s : s + n])
    if buf[s + n + 2] != _STOP:
        return FrameError("bad-stop", f"stop byte 0x{buf[s + n + 2]:02x} instead of 0x03")
    got = (buf[s + n] << 8) | buf[s + n + 1]
    want = crc16_xmodem(payload)
    if got != want:
        return FrameError("bad-crc", f"CRC 0x{got:04x} received, 0x{want:04x} computed over {n} bytes")
    return payload


def decode_frame(frame: bytes, max_payload_len: int = MAX_PAYLOAD_LEN) -> bytes:
    """The payload of exactly one frame; raises FrameError naming what is wrong."""
    header = _parse_header(frame, max_payload_len)
    if header is None:
        raise FrameError("truncated", f"frame truncated: {len(frame)} bytes, header incomplete")
    if isinstance(header, FrameError):
        raise header
    total = header.start_len + header.payload_len + 3
    if len(frame) < total:
        raise FrameError("truncated", f"frame truncated: {len(frame)} of {total} bytes")
    if len(frame) > total:
        raise FrameError("trailing", f"{len(frame) - total} bytes after the end of the frame")
    result = _check_body(frame, header)
    if isinstance(result, FrameError):
        raise result
    return result


@dataclass
class StreamParser:
    """Frames out of a byte stream that may be chunked arbitrarily and carry garbage.

    It decides exactly as the firmware's ``packet_process_byte``/``try_decode_packet`` do:
    at the first buffered byte, a candidate frame is either still incomplete (wait for more
    bytes, however long the announced payload), invalid (drop that one byte and try again
    at the next) or valid (deliver its payload, consume the whole frame). Because every
    decision depends only on the candidate's own bytes, the payloads delivered do not
    depend on how the stream was chunked: fed byte by byte or all at once, an outer frame
    whose payload happens to contain a complete frame is delivered whole, and the inner
    one is not. ``feed()`` returns the payloads completed by the new bytes, in order.
    Bytes that cannot start a frame are counted in ``skipped_bytes``; a candidate that
    fails its length, stop byte or CRC is recorded in ``errors``. ``flush()`` is the end
    of the stream: the incomplete candidate can never complete, so it is dropped and what
    follows its start byte is decoded. The buffer never holds more than one maximal
    frame, so memory stays bounded.
    """

    max_payload_len: int = MAX_PAYLOAD_LEN
    max_errors_kept: int = 32
    skipped_bytes: int = 0
    frames: int = 0
    rejected: int = 0
    _buf: bytearray = field(default_factory=bytearray, repr=False)
    errors: deque[FrameError] = field(default_factory=deque, repr=False)

    def feed(self, data: bytes | bytearray) -> list[bytes]:
        self._buf.extend(data)
        return self._decode()

    def flush(self) -> list[bytes]:
        """End of stream: give up on the incomplete candidate and decode what follows it.

        For a request/response user whose reply is overdue: a stray start byte (noise on
        the line) that announced a long frame holds back a complete reply behind it until
        enough further bytes arrive; the firmware waits for them, a caller at its deadline
        cannot. Nothing already delivered changes.
        """
        out: list[bytes] = []
        while self._buf:
            err = self.pending_error()
            if err is not None:
                self._reject(err)
            del self._buf[:1]
            out += self._decode()
        return out

    def _decode(self) -> list[bytes]:
        out: list[bytes] = []
        buf = self._buf
        while buf:
            start = buf[0]
            if start not in (_SHORT_START, _LONG_START):
                # not a start byte: the firmware drops it and tries the next; skip them all
                nxt = _next_start(buf, 1)
                cut = len(buf) if nxt < 0 else nxt
                self.skipped_bytes += cut
                del buf[:cut]
                continue
            header = _parse_header(buf, self.max_payload_len)
            if header is None:
                break
            if isinstance(header, FrameError):
                self._reject(header)
                del buf[:1]
                continue
            total = header.start_len + header.payload_len + 3
            if len(buf) < total:
                break  # the firmware waits for the whole announced frame
            result = _check_body(buf, header)
            if isinstance(result, FrameError):
                self._reject(result)
                del buf[:1]
                continue
            out.append(result)
            self.frames += 1
            del buf[:total]
        return out

    def _reject(self, error: FrameError) -> None:
        self.rejected += 1
        self.errors.append(error)
        while len(self.errors) > self.max_errors_kept:
            self.errors.popleft()

    def take_errors(self) -> list[FrameError]:
        """The rejected frames since the last call, oldest first."""
        errs = list(self.errors)
        self.errors.clear()
        return errs

    @property
    def pending(self) -> int:
        """Bytes held for a frame that has started but not yet completed."""
        return len(self._buf)

    def pending_error(self) -> FrameError | None:
        """A ``truncated`` error describing the incomplete frame held, if any."""
        if not self._buf:
            return None
        header = _parse_header(self._buf, self.max_payload_len)
        if isinstance(header, _Header):
            total = header.start_len + header.payload_len + 3
            return FrameError("truncated", f"frame truncated: {len(self._buf)} of {total} bytes arrived")
        return FrameError("truncated", f"frame truncated: {len(self._buf)} header bytes arrived")

    def reset(self) -> None:
        self._buf.clear()
        self.errors.clear()


def _next_start(buf: bytearray, pos: int) -> int:
    a = buf.find(_SHORT_START, pos)
    b = buf.find(_LONG_START, pos)
    if a < 0:
        return b
    if b < 0:
        return a
    return min(a, b)


# --------------------------------------------------------------------------- commands


def _int32(value: float, scale: float, what: str) -> bytes:
    if not math.isfinite(value):
        raise PayloadError(f"{what}: {value!r} is not a finite number")
    raw = round(value * scale)
    if not _INT32_MIN <= raw <= _INT32_MAX:
        raise PayloadError(f"{what}: {value!r} is out of the int32 range after scaling by {scale:g}")
    return struct.pack(">i", raw)


@dataclass(frozen=True)
class SetCurrent:
    """Motor current set-point (A; sent in mA). Zero releases the motor."""

    current_a: float

    def payload(self) -> bytes:
        return bytes((CommId.SET_CURRENT,)) + _int32(self.current_a, 1e3, "SET_CURRENT")


@dataclass(frozen=True)
class SetCurrentBrake:
    """Brake current set-point (A; sent in mA)."""

    current_a: float

    def payload(self) -> bytes:
        return bytes((CommId.SET_CURRENT_BRAKE,)) + _int32(self.current_a, 1e3, "SET_CURRENT_BRAKE")


@dataclass(frozen=True)
class SetRpm:
    """Speed set-point in electrical rpm (erpm = mechanical rpm x poles / 2)."""

    erpm: float

    def payload(self) -> bytes:
        return bytes((CommId.SET_RPM,)) + _int32(self.erpm, 1.0, "SET_RPM")


@dataclass(frozen=True)
class SetDuty:
    """Duty cycle set-point (-1..1; sent x 1e5)."""

    duty: float

    def payload(self) -> bytes:
        return bytes((CommId.SET_DUTY,)) + _int32(self.duty, 1e5, "SET_DUTY")


@dataclass(frozen=True)
class GetValues:
    """Request of the telemetry block (reply: ``Values``)."""

    def payload(self) -> bytes:
        return bytes((CommId.GET_VALUES,))


@dataclass(frozen=True)
class GetFwVersion:
    """Request of the firmware version (reply: ``FwVersion``)."""

    def payload(self) -> bytes:
        return bytes((CommId.FW_VERSION,))


@dataclass(frozen=True)
class Alive:
    """Resets the firmware's command timeout without changing the set-point."""

    def payload(self) -> bytes:
        return bytes((CommId.ALIVE,))


@dataclass(frozen=True)
class ForwardCan:
    """A command for the VESC with ``can_id`` behind the one on the serial port."""

    can_id: int
    inner: Command

    def payload(self) -> bytes:
        if not 0 <= self.can_id <= 255:
            raise PayloadError(f"FORWARD_CAN: CAN id {self.can_id} is not in 0..255")
        if isinstance(self.inner, ForwardCan):
            raise PayloadError("FORWARD_CAN: cannot forward a FORWARD_CAN")
        return bytes((CommId.FORWARD_CAN, self.can_id)) + self.inner.payload()


Command = SetCurrent | SetCurrentBrake | SetRpm | SetDuty | GetValues | GetFwVersion | Alive | ForwardCan


def encode_command(command: Command) -> bytes:
    """The framed bytes of one command, ready for the serial port."""
    return encode_frame(command.payload())


def forward(command: Command, can_id: int | None) -> Command:
    """The command itself, or wrapped in FORWARD_CAN for a CAN id."""
    return command if can_id is None else ForwardCan(can_id, command)


def _get_i32(payload: bytes, offset: int, what: str) -> int:
    if len(payload) < offset + 4:
        raise PayloadError(f"{what}: payload of {len(payload)} bytes is too short")
    value: int = struct.unpack_from(">i", payload, offset)[0]
    return value


def decode_command(payload: bytes) -> Command:
    """The command in a payload sent to a VESC (the emulator's side of ``encode_command``)."""
    if not payload:
        raise PayloadError("empty payload")
    cid = payload[0]
    if cid == CommId.SET_CURRENT:
        return SetCurrent(_get_i32(payload, 1, "SET_CURRENT") / 1e3)
    if cid == CommId.SET_CURRENT_BRAKE:
        return SetCurrentBrake(_get_i32(payload, 1, "SET_CURRENT_BRAKE") / 1e3)
    if cid == CommId.SET_RPM:
        return SetRpm(float(_get_i32(payload, 1, "SET_RPM")))
    if cid == CommId.SET_DUTY:
        return SetDuty(_get_i32(payload, 1, "SET_DUTY") / 1e5)
    if cid == CommId.GET_VALUES:
        return GetValues()
    if cid == CommId.FW_VERSION:
        return GetFwVersion()
    if cid == CommId.ALIVE:
        return Alive()
    if cid == CommId.FORWARD_CAN:
        if len(payload) < 3:
            raise PayloadError("FORWARD_CAN: needs a CAN id and a command")
        inner = decode_command(payload[2:])
        if isinstance(inner, ForwardCan):
            raise PayloadError("FORWARD_CAN: nested FORWARD_CAN")
        return ForwardCan(payload[1], inner)
    raise PayloadError(f"command id {cid} is not one this codec knows")


# --------------------------------------------------------------------------- replies


@dataclass(frozen=True)
class Values:
    """The GET_VALUES reply of current firmware (``commands.c``, mask bits 0..21 in order).

    Units: temperatures degC, currents A, voltages V, duty -1..1, erpm electrical rpm,
    charge A h, energy W h, tachometer counts (6 per electrical revolution), pid_pos deg.
    Fields after ``fault_code`` are None when an older firmware did not send them.
    """

    temp_fet_c: float = 0.0
    temp_motor_c: float = 0.0
    motor_current_a: float = 0.0
    input_current_a: float = 0.0
    id_a: float = 0.0
    iq_a: float = 0.0
    duty: float = 0.0
    erpm: float = 0.0
    input_voltage_v: float = 0.0
    amp_hours: float = 0.0
    amp_hours_charged: float = 0.0
    watt_hours: float = 0.0
    watt_hours_charged: float = 0.0
    tachometer: int = 0
    tachometer_abs: int = 0
    fault_code: int = 0
    pid_pos_deg: float | None = None
    controller_id: int | None = None
    temp_mos_c: tuple[float, float, float] | None = None
    vd_v: float | None = None
    vq_v: float | None = None
    status: int | None = None  # bit 0: command timeout active, bit 1: kill switch active

    @property
    def timed_out(self) -> bool | None:
        """The firmware's own command timeout has released the motor (None: not reported)."""
        return None if self.status is None else bool(self.status & 0x01)


# (name, struct code, scale) in firmware order; "B" fields are raw bytes.
_VALUES_REQUIRED: tuple[tuple[str, str, float], ...] = (
    ("temp_fet_c", "h", 1e1),
    ("temp_motor_c", "h", 1e1),
    ("motor_current_a", "i", 1e2),
    ("input_current_a", "i", 1e2),
    ("id_a", "i", 1e2),
    ("iq_a", "i", 1e2),
    ("duty", "h", 1e3),
    ("erpm", "i", 1e0),
    ("input_voltage_v", "h", 1e1),
    ("amp_hours", "i", 1e4),
    ("amp_hours_charged", "i", 1e4),
    ("watt_hours", "i", 1e4),
    ("watt_hours_charged", "i", 1e4),
    ("tachometer", "i", 0.0),
    ("tachometer_abs", "i", 0.0),
    ("fault_code", "B", 0.0),
)
_REQUIRED_FMT = ">" + "".join(code for _, code, _ in _VALUES_REQUIRED)
_REQUIRED_LEN = struct.calcsize(_REQUIRED_FMT)


def decode_values(payload: bytes) -> Values:
    """Decode a GET_VALUES reply; the fields up to ``fault_code`` are required."""
    if not payload or payload[0] != CommId.GET_VALUES:
        got = payload[0] if payload else None
        raise PayloadError(f"not a GET_VALUES reply (id {got}, expected {int(CommId.GET_VALUES)})")
    body = payload[1:]
    if len(body) < _REQUIRED_LEN:
        raise PayloadError(
            f"GET_VALUES reply too short: {len(body)} bytes, at least {_REQUIRED_LEN} expected"
        )
    raw = struct.unpack_from(_REQUIRED_FMT, body, 0)
    fields: dict[str, float | int | tuple[float, float, float] | None] = {}
    for (name, _, scale), value in zip(_VALUES_REQUIRED, raw, strict=True):
        fields[name] = value / scale if scale else int(value)
    pos = _REQUIRED_LEN

    def take(fmt: str) -> tuple[int, ...] | None:
        nonlocal pos
        size = struct.calcsize(fmt)
        if len(body) < pos + size:
            return None
        vals: tuple[int, ...] = struct.unpack_from(fmt, body, pos)
        pos += size
        return vals

    if (v := take(">i")) is not None:
        fields["pid_pos_deg"] = v[0] / 1e6
    if (v := take(">B")) is not None:
        fields["controller_id"] = v[0]
    if (v := take(">hhh")) is not None:
        fields["temp_mos_c"] = (v[0] / 1e1, v[1] / 1e1, v[2] / 1e1)
    if (v := take(">i")) is not None:
        fields["vd_v"] = v[0] / 1e3
    if (v := take(">i")) is not None:
        fields["vq_v"] = v[0] / 1e3
    if (v := take(">B")) is not None:
        fields["status"] = v[0]
    return Values(**fields)  # type: ignore[arg-type]


_FLT_MAX = 3.4028234663852886e38
_INT_LIMITS = {"h": (-(2**15), 2**15 - 1), "i": (_INT32_MIN, _INT32_MAX), "B": (0, 255)}


def _f32(x: float) -> float:
    """``x`` rounded to the nearest IEEE single (what a C ``float`` holds)."""
    if math.isnan(x):
        return x
    if abs(x) > _FLT_MAX:
        return math.copysign(math.inf, x)
    value: float = struct.unpack(">f", struct.pack(">f", x))[0]
    return value


def firmware_scaled(value: float, scale: float, code: str) -> int:
    """The integer the firmware sends for a float: ``(int16_t)(x * scale)`` / ``(int32_t)(x * scale)``.

    As bldc ``buffer_append_float16/32``: ``x`` and ``scale`` are C floats, their product
    is rounded to a float, and the cast truncates toward zero (36.26 V x 10 -> 362, not
    the 363 that rounding gives). Out of the type's range the C cast is undefined; here it
    saturates, and NaN sends 0.
    """
    product = _f32(_f32(value) * _f32(scale))
    lo, hi = _INT_LIMITS[code]
    if math.isnan(product):
        return 0
    if math.isinf(product):
        return hi if product > 0 else lo
    return max(lo, min(hi, math.trunc(product)))


def _pack_scaled(code: str, value: float, scale: float) -> bytes:
    """One GET_VALUES field: scaled floats as the firmware casts them, raw integers as they are."""
    if scale:
        raw = firmware_scaled(value, scale, code)
    else:
        lo, hi = _INT_LIMITS[code]
        raw = max(lo, min(hi, int(value)))
    return struct.pack(">" + code, raw)


def encode_values(values: Values) -> bytes:
    """A GET_VALUES reply payload in the current firmware's full layout (for emulators).

    Every scaled field is encoded as the firmware encodes it (``firmware_scaled``), so the
    bytes are those a VESC with the same float values would send.
    """
    out = bytearray((CommId.GET_VALUES,))
    for name, code, scale in _VALUES_REQUIRED:
        out += _pack_scaled(code, float(getattr(values, name)), scale)
    out += _pack_scaled("i", values.pid_pos_deg or 0.0, 1e6)
    out += _pack_scaled("B", float(values.controller_id or 0), 0.0)
    mos = values.temp_mos_c or (values.temp_fet_c,) * 3
    for t in mos:
        out += _pack_scaled("h", t, 1e1)
    out += _pack_scaled("i", values.vd_v or 0.0, 1e3)
    out += _pack_scaled("i", values.vq_v or 0.0, 1e3)
    out += _pack_scaled("B", float(values.status or 0), 0.0)
    return bytes(out)


@dataclass(frozen=True)
class FwVersion:
    """The FW_VERSION reply (bldc ``commands.c``), field by field in the firmware's order.

    Firmware major.minor, hardware name, the MCU's 12-byte UUID, then one byte each:
    pairing done, test version number, hardware type (0 VESC, 1 VESC BMS, 2 custom
    module), number of custom configs, phase filters (1 present), QML UI on the hardware
    (0 none, 1, 2 full screen), QML UI in the app slot, NRF flags; then the firmware name
    and the uint32 hardware CRC (of the hardware's QML and custom config XML). Older
    firmware ends earlier: the fields it did not send are None.
    """

    major: int
    minor: int
    hw_name: str = ""
    uuid: bytes | None = None
    fw_name: str | None = None
    pairing_done: int | None = None
    test_version: int | None = None
    hw_type: int | None = None
    custom_configs: int | None = None
    phase_filters: int | None = None
    qml_hw: int | None = None
    qml_app: int | None = None
    nrf_flags: int | None = None
    hw_crc: int | None = None

    def text(self) -> str:
        parts = [f"firmware {self.major}.{self.minor:02d}"]
        if self.test_version:
            parts[0] += f" (test {self.test_version})"
        if self.hw_name:
            parts.append(f"hardware {self.hw_name!r}")
        if self.uuid:
            parts.append(f"uuid {self.uuid.hex()}")
        if self.hw_crc is not None:
            parts.append(f"hw crc {self.hw_crc:08x}")
        return ", ".join(parts)


_FW_FLAG_FIELDS = (
    "pairing_done", "test_version", "hw_type", "custom_configs", "phase_filters", "qml_hw", "qml_app", "nrf_flags",
)


def decode_fw_version(payload: bytes) -> FwVersion:
    """Decode a FW_VERSION reply; tolerates the shorter replies of older firmware."""
    if not payload or payload[0] != CommId.FW_VERSION:
        got = payload[0] if payload else None
        raise PayloadError(f"not a FW_VERSION reply (id {got}, expected {int(CommId.FW_VERSION)})")
    if len(payload) < 3:
        raise PayloadError(f"FW_VERSION reply too short: {len(payload)} bytes")
    fields: dict[str, object] = {"major": payload[1], "minor": payload[2]}
    rest = payload[3:]
    if rest:
        end = rest.find(b"\x00")
        hw = rest if end < 0 else rest[:end]
        fields["hw_name"] = hw.decode("ascii", errors="replace")
        rest = b"" if end < 0 else rest[end + 1 :]
        if len(rest) >= 12:
            fields["uuid"] = rest[:12]
            flags = rest[12 : 12 + len(_FW_FLAG_FIELDS)]
            for name, value in zip(_FW_FLAG_FIELDS, flags, strict=False):
                fields[name] = value
            tail = rest[12 + len(_FW_FLAG_FIELDS) :] if len(flags) == len(_FW_FLAG_FIELDS) else b""
            if tail:
                name_end = tail.find(b"\x00")
                fields["fw_name"] = (tail if name_end < 0 else tail[:name_end]).decode("ascii", errors="replace")
                after = b"" if name_end < 0 else tail[name_end + 1 :]
                if len(after) >= 4:
                    fields["hw_crc"] = struct.unpack_from(">I", after, 0)[0]
    return FwVersion(**fields)  # type: ignore[arg-type]


def encode_fw_version(fw: FwVersion) -> bytes:
    """A FW_VERSION reply payload in the current firmware's full layout (for emulators).

    Fields left None are sent as the firmware's defaults (0; an empty firmware name).
    """
    out = bytearray((CommId.FW_VERSION, fw.major, fw.minor))
    out += fw.hw_name.encode("ascii") + b"\x00"
    out += (fw.uuid or bytes(12))[:12].ljust(12, b"\x00")
    out += bytes((getattr(fw, name) or 0) & 0xFF for name in _FW_FLAG_FIELDS)
    out += (fw.fw_name or "").encode("ascii") + b"\x00"
    out += struct.pack(">I", (fw.hw_crc or 0) & 0xFFFFFFFF)
    return bytes(out)
