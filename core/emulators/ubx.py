"""An emulated u-blox ZED-F9P on a pseudo-terminal: NAV-PVT and NMEA at the configured rate.

Like the receiver, it starts at 1 Hz, answers CFG-VALSET with ACK-ACK (or ACK-NAK, or
nothing: ``ack_mode``) and then outputs at 1000 / CFG_RATE_MEAS Hz. Every epoch sends a
NAV-PVT built with pyubx2 and, unless ``nmea = False``, GGA and RMC sentences, so a driver
must skip what it does not use. ``silent = True`` stops the output, ``inject()`` writes
raw bytes, ``unplug()`` closes the pty.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from typing import Literal

from pyubx2 import GET, SET, UBXMessage, UBXReader

from core.drivers.zedf9p import CFG_VALSET, UbxFrame, UbxNmeaSplitter
from core.emulators.pty import PtyDevice


@dataclass
class FixState:
    """What the emulated receiver reports (units as GnssFix: deg, m, m/s)."""

    fix_type: int = 3
    gnss_fix_ok: bool = True
    carr_soln: int = 2
    num_sv: int = 17
    lat_deg: float = 57.6896
    lon_deg: float = 11.9745
    h_acc_m: float = 0.014
    speed_m_s: float = 2.5
    heading_deg: float = 90.0


def nmea_sentence(body: str) -> bytes:
    x = 0
    for ch in body.encode("ascii"):
        x ^= ch
    return f"${body}*{x:02X}\r\n".encode("ascii")


def _nmea_angle(value: float, lat: bool) -> tuple[str, str]:
    hemi = ("N" if value >= 0 else "S") if lat else ("E" if value >= 0 else "W")
    v = abs(value)
    deg = int(v)
    minutes = (v - deg) * 60
    return (f"{deg:02d}{minutes:08.5f}" if lat else f"{deg:03d}{minutes:08.5f}"), hemi


class UbxEmulator(PtyDevice):
    """The ZED-F9P's UART/USB output and its configuration handshake."""

    def __init__(self, *, rate_hz: float = 1.0, name: str = "zed-f9p") -> None:
        super().__init__(name)
        self.fix = FixState()
        self.rate_hz = rate_hz
        self.nmea = True
        self.silent = False
        self.ack_mode: Literal["ack", "nak", "none"] = "ack"
        self.valsets: list[dict[str, int]] = []
        self.epochs = 0
        self._itow_ms = 300_000_000
        self._next_epoch_s = 0.0
        self._splitter = UbxNmeaSplitter()
        self._fix_lock = threading.Lock()

    def set_fix(self, **changes: float | int | bool) -> None:
        with self._fix_lock:
            for key, value in changes.items():
                if not hasattr(self.fix, key):
                    raise AttributeError(f"FixState has no field {key!r}")
                setattr(self.fix, key, value)

    def inject(self, data: bytes) -> None:
        self.write(data)

    # -- host -> receiver --------------------------------------------------------------
    def on_bytes(self, data: bytes) -> None:
        for item in self._splitter.feed(data):
            if not isinstance(item, UbxFrame) or (item.msg_class, item.msg_id) != CFG_VALSET:
                continue
            try:
                msg = UBXReader.parse(item.raw, msgmode=SET)
            except Exception:  # a malformed VALSET is NAK'd, as the receiver does
                self._ack(False)
                continue
            keys = {k: int(v) for k, v in vars(msg).items() if k.startswith("CFG_")}
            self.valsets.append(keys)
            ok = self.ack_mode == "ack"
            if ok and "CFG_RATE_MEAS" in keys and keys["CFG_RATE_MEAS"] >= 25:
                self.rate_hz = 1000.0 / keys["CFG_RATE_MEAS"]
                # the new period starts with the next epoch of the new rate
                self._next_epoch_s = min(self._next_epoch_s, time.monotonic() + 1.0 / self.rate_hz)
            if self.ack_mode != "none":
                self._ack(ok)

    def _ack(self, ok: bool) -> None:
        ident = "ACK-ACK" if ok else "ACK-NAK"
        self.write(UBXMessage("ACK", ident, GET, clsID=CFG_VALSET[0], msgID=CFG_VALSET[1]).serialize())

    # -- receiver -> host --------------------------------------------------------------
    def on_tick(self, now_s: float) -> None:
        if now_s < self._next_epoch_s:
            return
        period = 1.0 / self.rate_hz
        self._next_epoch_s = max(self._next_epoch_s + period, now_s)
        self._itow_ms += round(period * 1000)
        if self.silent:
            return
        self.epochs += 1
        with self._fix_lock:
            f = FixState(**vars(self.fix))
        self.write(self.nav_pvt(f) + (self.nmea_epoch(f) if self.nmea else b""))

    def nav_pvt(self, f: FixState) -> bytes:
        msg = UBXMessage(
            "NAV",
            "NAV-PVT",
            GET,
            iTOW=self._itow_ms,
            year=2024,
            month=6,
            day=1,
            validDate=1,
            validTime=1,
            fixType=f.fix_type,
            gnssFixOk=1 if f.gnss_fix_ok else 0,
            carrSoln=f.carr_soln,
            numSV=f.num_sv,
            lat=f.lat_deg,
            lon=f.lon_deg,
            hAcc=round(f.h_acc_m * 1000),
            vAcc=round(f.h_acc_m * 1500),
            gSpeed=round(f.speed_m_s * 1000),
            headMot=f.heading_deg,
        )
        data: bytes = msg.serialize()
        return data

    def nmea_epoch(self, f: FixState) -> bytes:
        lat, ns = _nmea_angle(f.lat_deg, True)
        lon, ew = _nmea_angle(f.lon_deg, False)
        quality = {0: 0, 1: 1, 2: 5}.get(f.carr_soln, 1) if f.fix_type >= 2 else 0
        if quality == 5 and f.carr_soln == 2:
            quality = 4
        gga = nmea_sentence(
            f"GNGGA,120000.00,{lat},{ns},{lon},{ew},{quality},{f.num_sv:02d},0.8,10.0,M,40.0,M,,"
        )
        status = "A" if f.fix_type >= 2 else "V"
        knots = f.speed_m_s / 0.514444
        rmc = nmea_sentence(
            f"GNRMC,120000.00,{status},{lat},{ns},{lon},{ew},{knots:.3f},{f.heading_deg:.2f},010624,,,A,V"
        )
        return gga + rmc
