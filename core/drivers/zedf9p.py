"""u-blox ZED-F9P GNSS receiver over a serial port: 10 Hz NAV-PVT through pyubx2.

``open()`` sets the measurement rate with CFG-VALSET (``CFG_RATE_MEAS`` = 1000 / rate_hz ms,
RAM layer) and enables NAV-PVT on UART1 and USB, and waits (bounded) for the ACK.
``read()`` never blocks: it takes the bytes that have arrived, splits them into UBX frames
and NMEA sentences (resynchronising over garbage, rejecting bad checksums), and returns the
newest NAV-PVT as a GnssFix, or None when none arrived. A solution without a valid fix
(``gnssFixOK`` clear, ``invalidLlh`` set, or fix type 0/1/5) is returned with fix_type 0;
no NAV-PVT at all for ``silence_timeout_s`` raises DriverError.

NAV-PVT units (u-blox interface description): lat/lon deg (pyubx2 scales 1e-7), hAcc mm,
gSpeed mm/s, headMot deg (pyubx2 scales 1e-5).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

from pyubx2 import SET_LAYER_RAM, TXN_NONE, UBXMessage, UBXReader
from pyubx2.exceptions import UBXMessageError, UBXParseError, UBXTypeError

from core.config import ZedF9pDriver
from core.drivers.base import BaseDriver, DeviceCheck, Role
from core.drivers.common import run_check
from core.drivers.serial_link import LinkLost, SerialFactory, SerialLink
from core.messages import GnssFix

UBX_SYNC = b"\xb5\x62"
NAV_PVT = (0x01, 0x07)
ACK_ACK = (0x05, 0x01)
ACK_NAK = (0x05, 0x00)
CFG_VALSET = (0x06, 0x8A)
MAX_UBX_PAYLOAD = 4096  # bytes; NAV-PVT is 92, the largest messages used here are far below
MAX_NMEA_LEN = 120  # bytes; NMEA 0183 allows 82, u-blox extensions stay below this
VALID_FIX_TYPES = (2, 3, 4)  # 2D, 3D, GNSS + dead reckoning


def ubx_checksum(body: bytes | bytearray) -> tuple[int, int]:
    """The 8-bit Fletcher checksum of UBX over class, id, length and payload."""
    a = b = 0
    for byte in body:
        a = (a + byte) & 0xFF
        b = (b + a) & 0xFF
    return a, b


def nmea_checksum_ok(sentence: bytes) -> bool:
    line = sentence.strip()
    if not line.startswith(b"$") or b"*" not in line:
        return False
    body, _, given = line[1:].rpartition(b"*")
    x = 0
    for byte in body:
        x ^= byte
    try:
        return int(given[:2], 16) == x
    except ValueError:
        return False


@dataclass(frozen=True)
class UbxFrame:
    msg_class: int
    msg_id: int
    raw: bytes  # the whole frame, sync to checksum


@dataclass
class UbxNmeaSplitter:
    """UBX frames and NMEA sentences out of one byte stream, in order of arrival."""

    skipped_bytes: int = 0
    bad_frames: int = 0
    nmea_sentences: int = 0
    _buf: bytearray = field(default_factory=bytearray, repr=False)

    def feed(self, data: bytes) -> list[UbxFrame | bytes]:
        self._buf.extend(data)
        buf = self._buf
        out: list[UbxFrame | bytes] = []
        while buf:
            head = buf[0]
            if head == 0xB5:
                if len(buf) < 2:
                    break
                if buf[1] != 0x62:
                    self._skip(1)
                    continue
                if len(buf) < 6:
                    break
                length = buf[4] | (buf[5] << 8)
                if length > MAX_UBX_PAYLOAD:
                    self.bad_frames += 1
                    self._skip(1)
                    continue
                total = 8 + length
                if len(buf) < total:
                    break
                if ubx_checksum(buf[2 : 6 + length]) != (buf[6 + length], buf[7 + length]):
                    self.bad_frames += 1
                    self._skip(1)
                    continue
                out.append(UbxFrame(buf[2], buf[3], bytes(buf[:total])))
                del buf[:total]
            elif head == 0x24:  # "$"
                end = buf.find(b"\n", 1, MAX_NMEA_LEN + 1)
                if end < 0:
                    if len(buf) > MAX_NMEA_LEN:
                        self.bad_frames += 1
                        self._skip(1)
                        continue
                    break
                sentence = bytes(buf[: end + 1])
                if nmea_checksum_ok(sentence):
                    self.nmea_sentences += 1
                    out.append(sentence)
                    del buf[: end + 1]
                else:
                    self.bad_frames += 1
                    self._skip(1)
            else:
                nxt = [i for i in (buf.find(0xB5, 1), buf.find(0x24, 1)) if i >= 0]
                self._skip(min(nxt) if nxt else len(buf))
        return out

    def _skip(self, n: int) -> None:
        self.skipped_bytes += n
        del self._buf[:n]


def rate_config(rate_hz: float) -> UBXMessage:
    """CFG-VALSET (RAM) setting the measurement period and NAV-PVT output every epoch."""
    period_ms = round(1000.0 / rate_hz)
    return UBXMessage.config_set(
        SET_LAYER_RAM,
        TXN_NONE,
        [
            ("CFG_RATE_MEAS", period_ms),
            ("CFG_RATE_NAV", 1),
            ("CFG_MSGOUT_UBX_NAV_PVT_UART1", 1),
            ("CFG_MSGOUT_UBX_NAV_PVT_USB", 1),
        ],
    )


def fix_from_pvt(pvt: Any, t_s: float) -> GnssFix:
    """A GnssFix from a parsed NAV-PVT; fix_type 0 unless the receiver vouches for the fix."""
    fix_type = int(pvt.fixType)
    valid = bool(getattr(pvt, "gnssFixOk", 0)) and not bool(getattr(pvt, "invalidLlh", 0))
    if not valid or fix_type not in VALID_FIX_TYPES:
        fix_type = 0
    return GnssFix(
        t_s=t_s,
        fix_type=fix_type,
        carr_soln=int(pvt.carrSoln) if fix_type else 0,
        num_sv=int(pvt.numSV),
        lat_deg=float(pvt.lat),
        lon_deg=float(pvt.lon),
        h_acc_m=float(pvt.hAcc) / 1000.0,
        speed_m_s=float(pvt.gSpeed) / 1000.0,
        heading_deg=float(pvt.headMot),
    )


FIX_NAMES = {0: "no fix", 2: "2D fix", 3: "3D fix", 4: "GNSS+DR fix"}
CARRIER_NAMES = {0: "no RTK", 1: "RTK float", 2: "RTK fixed"}


class ZedF9pGnss(BaseDriver):
    """The ZED-F9P receiver (S1: u-blox ZED-F9P at 10 Hz)."""

    def __init__(
        self,
        settings: ZedF9pDriver,
        *,
        role: Role = "gnss",
        serial_factory: SerialFactory | None = None,
        ack_timeout_s: float = 1.0,
        silence_timeout_s: float | None = None,
    ) -> None:
        super().__init__(role, settings.kind)
        self.settings = settings
        self.ack_timeout_s = ack_timeout_s
        # no NAV-PVT for ten epochs (at least 1 s) means the receiver has stopped answering
        self.silence_timeout_s = silence_timeout_s or max(1.0, 10.0 / settings.rate_hz)
        self._link = SerialLink(settings.port, settings.baudrate, serial_factory=serial_factory)
        self._splitter = UbxNmeaSplitter()
        self._pending_pvt: Any = None
        self._last_pvt_s = 0.0
        self.last_fix: GnssFix | None = None
        self.parse_errors = 0

    # -- lifecycle -------------------------------------------------------------------
    def _open(self) -> None:
        self._splitter = UbxNmeaSplitter()
        self._pending_pvt = None
        try:
            self._link.open()
            self._link.write(rate_config(self.settings.rate_hz).serialize())
            verdict = self._await_ack(self.ack_timeout_s)
        except LinkLost as exc:
            self._link.close()
            self._fail(str(exc))
            return
        if verdict != "ack":
            self._link.close()
            self._fail(
                "receiver refused CFG-VALSET (ACK-NAK)"
                if verdict == "nak"
                else f"no ACK to CFG-VALSET within {self.ack_timeout_s} s: not a u-blox F9 receiver, "
                "wrong baud rate, or not powered"
            )
        self._last_pvt_s = time.monotonic()

    def _close(self) -> None:
        self._link.close()

    def _await_ack(self, timeout_s: float) -> str:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for item in self._splitter.feed(self._link.read_some()):
                if not isinstance(item, UbxFrame):
                    continue
                key = (item.msg_class, item.msg_id)
                if key in (ACK_ACK, ACK_NAK) and item.raw[6:8] == bytes(CFG_VALSET):
                    return "ack" if key == ACK_ACK else "nak"
                if key == NAV_PVT:
                    self._keep_pvt(item)
        return "none"

    def _keep_pvt(self, frame: UbxFrame) -> None:
        try:
            parsed = UBXReader.parse(frame.raw)
        except (UBXParseError, UBXMessageError, UBXTypeError, ValueError, KeyError):
            self.parse_errors += 1
            return
        self._pending_pvt = parsed
        self._last_pvt_s = time.monotonic()

    # -- loop ------------------------------------------------------------------------
    def read(self, t_s: float) -> GnssFix | None:
        self._require_readable()
        try:
            data = self._link.read_available()
        except LinkLost as exc:
            self._fail(f"serial link lost (unplugged?): {exc}")
            return None
        for item in self._splitter.feed(data):
            if isinstance(item, UbxFrame) and (item.msg_class, item.msg_id) == NAV_PVT:
                self._keep_pvt(item)
        pvt, self._pending_pvt = self._pending_pvt, None
        if pvt is None:
            silent = time.monotonic() - self._last_pvt_s
            if silent > self.silence_timeout_s:
                self._fail(
                    f"device stopped answering: no NAV-PVT for {silent:.2f} s "
                    f"(limit {self.silence_timeout_s} s; {self._splitter.bad_frames} bad frames)"
                )
            return None
        fix = fix_from_pvt(pvt, t_s)
        self.last_fix = fix
        return fix

    def check(self) -> DeviceCheck:
        return run_check(self, self._probe)

    def _probe(self) -> str:
        deadline = time.monotonic() + max(1.0, 3.0 / self.settings.rate_hz)
        while time.monotonic() < deadline:
            fix = self.read(0.0)
            if fix is not None:
                what = FIX_NAMES.get(fix.fix_type, f"fix type {fix.fix_type}")
                text = f"CFG-VALSET acknowledged ({self.settings.rate_hz:g} Hz); NAV-PVT: {what}, {fix.num_sv} SV"
                if fix.has_fix:
                    text += (
                        f", {CARRIER_NAMES.get(fix.carr_soln, '?')}, hAcc {fix.h_acc_m:.3f} m, "
                        f"{fix.lat_deg:.7f} {fix.lon_deg:.7f}"
                    )
                return text
            time.sleep(0.01)
        self._fail(f"CFG-VALSET acknowledged but no NAV-PVT within {max(1.0, 3.0 / self.settings.rate_hz)} s")
        return ""
