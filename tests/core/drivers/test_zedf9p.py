"""ZED-F9P driver against the emulated receiver on a pseudo-terminal (UBX and NMEA bytes)."""

from __future__ import annotations

import time

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from core.config import ZedF9pDriver
from core.drivers.base import DriverError, Lifecycle
from core.drivers.zedf9p import UbxFrame, UbxNmeaSplitter, ZedF9pGnss
from core.emulators import UbxEmulator
from core.emulators.ubx import FixState, nmea_sentence
from core.messages import GnssFix

pytestmark = pytest.mark.timeout(30)


def make_gnss(port: str, **kw: float) -> ZedF9pGnss:
    return ZedF9pGnss(ZedF9pDriver(kind="zed-f9p", port=port, rate_hz=10.0), ack_timeout_s=0.5, **kw)


def next_fix(gnss: ZedF9pGnss, timeout_s: float = 1.0) -> GnssFix:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        fix = gnss.read(time.monotonic())
        if fix is not None:
            return fix
        time.sleep(0.005)
    raise AssertionError("no fix within the timeout")


def test_open_sets_10_hz_and_reads_nav_pvt(ubx_emu: UbxEmulator) -> None:
    ubx_emu.set_fix(lat_deg=57.6890123, lon_deg=11.9741234, h_acc_m=0.021, speed_m_s=3.25, heading_deg=271.5)
    gnss = make_gnss(ubx_emu.port)
    gnss.open()
    try:
        assert ubx_emu.valsets[-1]["CFG_RATE_MEAS"] == 100
        assert ubx_emu.valsets[-1]["CFG_MSGOUT_UBX_NAV_PVT_USB"] == 1
        assert ubx_emu.rate_hz == pytest.approx(10.0)
        fix = next_fix(gnss)
        assert fix.has_fix and fix.fix_type == 3 and fix.carr_soln == 2 and fix.num_sv == 17
        assert fix.lat_deg == pytest.approx(57.6890123, abs=1e-7)
        assert fix.lon_deg == pytest.approx(11.9741234, abs=1e-7)
        assert fix.h_acc_m == pytest.approx(0.021)
        assert fix.speed_m_s == pytest.approx(3.25)
        assert fix.heading_deg == pytest.approx(271.5, abs=1e-4)
        # every epoch the receiver sends arrives, one fix per epoch, at 10 Hz (not 1 Hz)
        gnss.read(0.0)
        epochs0 = ubx_emu.epochs
        t0 = time.monotonic()
        n = 0
        while time.monotonic() - t0 < 0.5:
            n += gnss.read(0.0) is not None
            time.sleep(0.01)
        time.sleep(0.02)
        n += gnss.read(0.0) is not None
        sent = ubx_emu.epochs - epochs0
        assert sent >= 3  # 1 Hz would give at most one
        assert sent - 2 <= n <= sent  # (two epochs may land in one read on a busy machine)
        assert gnss._splitter.nmea_sentences > 0  # NMEA was there and was skipped
    finally:
        gnss.close()


def test_read_never_blocks(ubx_emu: UbxEmulator) -> None:
    gnss = make_gnss(ubx_emu.port)
    gnss.open()
    try:
        next_fix(gnss)
        t0 = time.perf_counter()
        for _ in range(50):
            gnss.read(0.0)
        assert (time.perf_counter() - t0) / 50 < 0.005
    finally:
        gnss.close()


@pytest.mark.parametrize(
    "changes",
    [
        {"fix_type": 0, "gnss_fix_ok": False, "carr_soln": 0, "num_sv": 2},
        {"fix_type": 3, "gnss_fix_ok": False},  # the receiver does not vouch for it
        {"fix_type": 5, "gnss_fix_ok": True},  # time only
        {"fix_type": 1, "gnss_fix_ok": True},  # dead reckoning only
    ],
)
def test_no_fix_is_reported_as_fix_type_0(ubx_emu: UbxEmulator, changes: dict[str, object]) -> None:
    ubx_emu.set_fix(**changes)  # type: ignore[arg-type]
    gnss = make_gnss(ubx_emu.port)
    gnss.open()
    try:
        # A solution the emulator had already queued before set_fix may still arrive first;
        # the next ones must all be reported as no fix.
        next_fix(gnss)
        for _ in range(3):
            fix = next_fix(gnss)
            assert fix.fix_type == 0 and not fix.has_fix and fix.carr_soln == 0
    finally:
        gnss.close()


def test_garbage_and_corrupted_frames_are_skipped(ubx_emu: UbxEmulator) -> None:
    gnss = make_gnss(ubx_emu.port)
    gnss.open()
    try:
        next_fix(gnss)
        good = ubx_emu.nav_pvt(FixState())
        bad = bytearray(good)
        bad[-1] ^= 0xFF
        ubx_emu.inject(b"\x00\xb5\x00$GARBAGE\r\n" + bytes(bad) + b"\xb5\x62\x01")
        ubx_emu.set_fix(num_sv=23)
        deadline = time.monotonic() + 1.0
        while time.monotonic() < deadline:
            fix = gnss.read(0.0)
            if fix is not None and fix.num_sv == 23:
                break
            time.sleep(0.005)
        else:
            raise AssertionError("no valid NAV-PVT after the garbage")
        assert gnss._splitter.bad_frames >= 1
    finally:
        gnss.close()


def test_receiver_that_stops_answering(ubx_emu: UbxEmulator) -> None:
    gnss = make_gnss(ubx_emu.port, silence_timeout_s=0.3)
    gnss.open()
    next_fix(gnss)
    ubx_emu.silent = True
    t0 = time.monotonic()
    with pytest.raises(DriverError, match="stopped answering: no NAV-PVT"):
        while time.monotonic() - t0 < 2.0:
            gnss.read(0.0)
            time.sleep(0.01)
    assert 0.25 < time.monotonic() - t0 < 0.8
    assert gnss.lifecycle == Lifecycle.FAULT
    gnss.close()


def test_unplugged_receiver(ubx_emu: UbxEmulator) -> None:
    gnss = make_gnss(ubx_emu.port)
    gnss.open()
    next_fix(gnss)
    ubx_emu.unplug()
    with pytest.raises(DriverError, match="link lost"):
        for _ in range(100):
            gnss.read(0.0)
            time.sleep(0.005)
    gnss.close()
    assert gnss.lifecycle == Lifecycle.CLOSED


def test_nak_and_missing_ack(ubx_emu: UbxEmulator) -> None:
    ubx_emu.ack_mode = "nak"
    with pytest.raises(DriverError, match="ACK-NAK"):
        make_gnss(ubx_emu.port).open()
    ubx_emu.ack_mode = "none"
    t0 = time.monotonic()
    with pytest.raises(DriverError, match="no ACK to CFG-VALSET"):
        make_gnss(ubx_emu.port).open()
    assert time.monotonic() - t0 < 1.0


def test_check_reports_fix_or_no_fix(ubx_emu: UbxEmulator) -> None:
    ok = make_gnss(ubx_emu.port).check()
    assert ok.ok and "3D fix" in ok.detail and "RTK fixed" in ok.detail
    ubx_emu.set_fix(fix_type=0, gnss_fix_ok=False, num_sv=0)
    none = make_gnss(ubx_emu.port).check()
    assert none.ok and "no fix" in none.detail  # a receiver without a fix still works
    ubx_emu.silent = True
    silent = make_gnss(ubx_emu.port).check()
    assert not silent.ok and "no NAV-PVT" in silent.detail


_frames = st.lists(
    st.one_of(
        st.binary(min_size=0, max_size=40).map(
            lambda p: bytes((0xB5, 0x62, 0x01, 0x07, len(p), 0)) + p + _ck(bytes((0x01, 0x07, len(p), 0)) + p)
        ),
        st.sampled_from([nmea_sentence("GNGGA,1,2,3"), nmea_sentence("GNRMC,A,B")]),
    ),
    min_size=1,
    max_size=8,
)


def _ck(body: bytes) -> bytes:
    a = b = 0
    for x in body:
        a = (a + x) & 0xFF
        b = (b + a) & 0xFF
    return bytes((a, b))


@settings(max_examples=150, deadline=None)
@given(frames=_frames, junk=st.lists(st.binary(max_size=12), min_size=9, max_size=9), cut=st.integers(1, 30))
def test_splitter_finds_every_frame_in_chunked_noisy_stream(
    frames: list[bytes], junk: list[bytes], cut: int
) -> None:
    # junk without sync/start bytes, so no junk can pass for (the start of) a frame
    junk = [j.replace(b"\xb5", b"").replace(b"$", b"") for j in junk]
    stream = junk[0] + b"".join(f + j for f, j in zip(frames, junk[1:], strict=False))
    splitter = UbxNmeaSplitter()
    got: list[bytes] = []
    for i in range(0, len(stream), cut):
        for item in splitter.feed(stream[i : i + cut]):
            got.append(item.raw if isinstance(item, UbxFrame) else item)
    assert got == frames
