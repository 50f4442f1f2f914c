"""The VESC codec: REFERENCE.md vectors byte-exact, the GET_VALUES layout, framing faults, round trips."""

from __future__ import annotations

import struct

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from core.drivers.vesc_codec import (
    MAX_PAYLOAD_LEN,
    Alive,
    Command,
    CommId,
    ForwardCan,
    FrameError,
    FwVersion,
    GetFwVersion,
    GetValues,
    PayloadError,
    SetCurrent,
    SetCurrentBrake,
    SetDuty,
    SetRpm,
    StreamParser,
    Values,
    crc16_xmodem,
    decode_command,
    decode_frame,
    decode_fw_version,
    decode_values,
    encode_command,
    encode_frame,
    encode_fw_version,
    encode_values,
    fault_name,
    firmware_scaled,
)

# ../shared/REFERENCE.md section 4
VECTORS = [
    (SetRpm(3000), "02 05 08 00 00 0b b8 f8 04 03"),
    (SetCurrent(5.0), "02 05 06 00 00 13 88 8b 25 03"),
    (GetValues(), "02 01 04 40 84 03"),
    (Alive(), "02 01 1e f3 ff 03"),
]


@pytest.mark.parametrize(("command", "hex_bytes"), VECTORS, ids=lambda v: type(v).__name__)
def test_reference_vectors_byte_exact(command: Command, hex_bytes: str) -> None:
    assert encode_command(command) == bytes.fromhex(hex_bytes)
    assert decode_command(decode_frame(bytes.fromhex(hex_bytes))) == command


def test_crc_is_xmodem() -> None:
    assert crc16_xmodem(b"123456789") == 0x31C3  # the catalogued check value of CRC-16/XMODEM
    assert crc16_xmodem(b"") == 0


def test_command_payload_layouts() -> None:
    assert SetCurrentBrake(2.5).payload() == bytes((7,)) + struct.pack(">i", 2500)
    assert SetCurrent(-1.234).payload() == bytes((6,)) + struct.pack(">i", -1234)
    assert SetDuty(0.5).payload() == bytes((5,)) + struct.pack(">i", 50000)
    assert GetFwVersion().payload() == b"\x00"
    assert ForwardCan(7, SetRpm(-100)).payload() == bytes((34, 7, 8)) + struct.pack(">i", -100)


def test_long_frame_header_above_255_bytes() -> None:
    payload = bytes(range(256)) + b"xyz"
    frame = encode_frame(payload)
    assert frame[:3] == bytes((0x03, 0x01, 0x03))
    assert frame[-1] == 0x03
    assert decode_frame(frame) == payload
    assert StreamParser().feed(frame) == [payload]
    assert encode_frame(b"a" * 255)[:2] == bytes((0x02, 0xFF))


def test_encode_frame_refuses_empty_and_oversized() -> None:
    with pytest.raises(FrameError, match="empty"):
        encode_frame(b"")
    with pytest.raises(FrameError) as err:
        encode_frame(bytes(MAX_PAYLOAD_LEN + 1))
    assert err.value.reason == "oversized"


@pytest.mark.parametrize(
    ("frame", "reason"),
    [
        (bytes.fromhex("02 05 08 00 00 0b b8 f8 05 03"), "bad-crc"),
        (bytes.fromhex("02 05 08 00 00 0b b8 f8 04 04"), "bad-stop"),
        (bytes.fromhex("02 05 08 00 00 0b"), "truncated"),
        (bytes.fromhex("02"), "truncated"),
        (bytes.fromhex("02 05 08 00 00 0b b8 f8 04 03 00"), "trailing"),
        (bytes.fromhex("02 00 40 84 03"), "bad-length"),
        (bytes.fromhex("03 00 05 08 00 00 0b b8 f8 04 03"), "bad-length"),
        (bytes.fromhex("03 02 58") + bytes(600) + bytes.fromhex("00 00 03"), "oversized"),
        (bytes.fromhex("7e 05 08"), "bad-start"),
    ],
)
def test_decode_frame_names_what_is_wrong(frame: bytes, reason: str) -> None:
    with pytest.raises(FrameError) as err:
        decode_frame(frame)
    assert err.value.reason == reason
    assert str(err.value)


def test_parser_resyncs_over_garbage_and_bad_frames() -> None:
    good = encode_command(SetRpm(3000))
    bad_crc = bytearray(encode_command(SetCurrent(1.0)))
    bad_crc[-2] ^= 0x55
    oversized = bytes((0x03, 0x02, 0x58))  # announces 600 bytes
    stream = b"\xff\x00garbage" + bytes(bad_crc) + b"\x02" + oversized + good + b"\x13\x37" + good
    parser = StreamParser()
    # "02 58" inside the oversized header announces 88 bytes: like the firmware, the parser
    # waits for them (padding) before it rejects that candidate and finds the frames in it
    assert parser.feed(stream) == []
    assert parser.feed(bytes(100)) == [good[2:-3], good[2:-3]]
    again = StreamParser()
    assert again.feed(stream) + again.flush() == [good[2:-3], good[2:-3]]
    reasons = {e.reason for e in parser.take_errors()}
    assert {"bad-crc", "oversized"} <= reasons
    assert parser.skipped_bytes > 0
    assert parser.take_errors() == []


def test_parser_finds_a_frame_hidden_behind_a_false_start() -> None:
    # 0x02 0x04 looks like a header that swallows the first bytes of the real frame
    good = encode_command(SetCurrent(5.0))
    parser = StreamParser()
    assert parser.feed(b"\x02\x04" + good) == [good[2:-3]]


def test_parser_reports_truncation_and_keeps_memory_bounded() -> None:
    parser = StreamParser()
    frame = encode_command(SetRpm(1))
    assert parser.feed(frame[:5]) == []
    err = parser.pending_error()
    assert err is not None and err.reason == "truncated" and "5 of 10" in str(err)
    assert parser.feed(frame[5:]) == [frame[2:-3]]
    assert parser.pending_error() is None
    # a flood of would-be headers never makes the buffer grow beyond one maximal frame
    parser.feed(b"\x03\x01\xf4" * 5000)
    assert parser.pending <= MAX_PAYLOAD_LEN + 6
    assert len(parser.errors) <= parser.max_errors_kept


def test_payload_errors_for_unencodable_values() -> None:
    for bad in (float("nan"), float("inf"), -float("inf")):
        with pytest.raises(PayloadError, match="finite"):
            SetCurrent(bad).payload()
    with pytest.raises(PayloadError, match="int32"):
        SetRpm(3e9).payload()
    with pytest.raises(PayloadError, match="CAN id"):
        ForwardCan(300, GetValues()).payload()
    with pytest.raises(PayloadError, match="FORWARD_CAN"):
        ForwardCan(1, ForwardCan(2, GetValues())).payload()
    with pytest.raises(PayloadError, match="too short"):
        decode_command(bytes((CommId.SET_CURRENT, 0, 0)))
    with pytest.raises(PayloadError, match="knows"):
        decode_command(bytes((99,)))


def _firmware_values_payload() -> bytes:
    """A GET_VALUES reply written field by field in the order of bldc ``commands.c``."""
    return bytes((4,)) + struct.pack(
        ">hhiiiihihiiiiiiBiBhhhiiB",
        315,  # temp_fet x10
        287,  # temp_motor x10
        1234,  # avg motor current x100
        -56,  # avg input current x100
        11,  # avg id x100
        1200,  # avg iq x100
        -250,  # duty x1000
        -4321,  # erpm
        362,  # input voltage x10
        12345,  # amp hours x1e4
        678,  # amp hours charged x1e4
        44444,  # watt hours x1e4
        5555,  # watt hours charged x1e4
        -987654,  # tachometer
        987654,  # tachometer abs
        4,  # fault code
        90_000_000,  # pid pos x1e6
        9,  # controller id
        301,
        302,
        303,  # mos temps x10
        1500,  # vd x1000
        -2500,  # vq x1000
        1,  # status: timeout
    )


def test_get_values_layout_of_current_firmware() -> None:
    v = decode_values(_firmware_values_payload())
    assert v.temp_fet_c == pytest.approx(31.5)
    assert v.temp_motor_c == pytest.approx(28.7)
    assert v.motor_current_a == pytest.approx(12.34)
    assert v.input_current_a == pytest.approx(-0.56)
    assert v.iq_a == pytest.approx(12.0)
    assert v.duty == pytest.approx(-0.25)
    assert v.erpm == -4321
    assert v.input_voltage_v == pytest.approx(36.2)
    assert v.amp_hours == pytest.approx(1.2345)
    assert v.watt_hours == pytest.approx(4.4444)
    assert v.tachometer == -987654 and v.tachometer_abs == 987654
    assert v.fault_code == 4
    assert v.pid_pos_deg == pytest.approx(90.0)
    assert v.controller_id == 9
    assert v.temp_mos_c == pytest.approx((30.1, 30.2, 30.3))
    assert v.vd_v == pytest.approx(1.5) and v.vq_v == pytest.approx(-2.5)
    assert v.timed_out is True
    # re-encoding truncates like the firmware: each field comes back equal or one LSB
    # toward zero (0.5555 Wh is 0.55549997f, x 1e4f = 5554.9995f, sent as 5554)
    fmt = ">hhiiiihihiiiiiiBiBhhhiiB"
    again = struct.unpack(fmt, encode_values(v)[1:])
    first = struct.unpack(fmt, _firmware_values_payload()[1:])
    assert all(a == f or (abs(a) == abs(f) - 1 and a * f > 0) for a, f in zip(again, first, strict=True))
    assert sum(a != f for a, f in zip(again, first, strict=True)) <= 3


def test_get_values_of_older_firmware_and_short_replies() -> None:
    full = _firmware_values_payload()
    old = full[: 1 + 53]  # up to and including the fault code
    v = decode_values(old)
    assert v.fault_code == 4 and v.controller_id is None and v.status is None and v.timed_out is None
    with pytest.raises(PayloadError, match="too short"):
        decode_values(full[:30])
    with pytest.raises(PayloadError, match="not a GET_VALUES"):
        decode_values(b"\x00" + full[1:])
    assert decode_values(full + b"\x01\x02").status == 1  # newer firmware may append fields


def test_fw_version_full_and_old_replies() -> None:
    fw = FwVersion(6, 5, "60", bytes(range(12)), "release", 0, 0, 0, 0, 0, 0, 0, 0, 0xDEADBEEF)
    assert decode_fw_version(encode_fw_version(fw)) == fw
    assert decode_fw_version(bytes((0, 3, 40))) == FwVersion(3, 40)
    assert "firmware 6.05" in fw.text() and "hw crc deadbeef" in fw.text()
    with pytest.raises(PayloadError):
        decode_fw_version(bytes((0, 3)))


# --------------------------------------------------------------------------- round trip

_amps = st.integers(-200_000, 200_000).map(lambda ma: ma / 1000)
_simple_commands = st.one_of(
    _amps.map(SetCurrent),
    _amps.map(SetCurrentBrake),
    st.integers(-100_000, 100_000).map(lambda e: SetRpm(float(e))),
    st.integers(-100_000, 100_000).map(lambda d: SetDuty(d / 1e5)),
    st.just(GetValues()),
    st.just(GetFwVersion()),
    st.just(Alive()),
)
_commands = st.one_of(_simple_commands, st.builds(ForwardCan, st.integers(0, 255), _simple_commands))


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    commands=st.lists(_commands, min_size=1, max_size=12),
    garbage=st.lists(st.binary(max_size=24), min_size=13, max_size=13),
    cuts=st.lists(st.integers(1, 40), max_size=60),
)
def test_every_command_round_trips_through_the_stream_parser(
    commands: list[Command], garbage: list[bytes], cuts: list[int]
) -> None:
    stream = bytearray(garbage[0])
    for cmd, junk in zip(commands, garbage[1:], strict=False):
        stream += encode_command(cmd) + junk
    parser = StreamParser()
    got: list[bytes] = []
    pos = 0
    for cut in cuts:  # random chunking
        got += parser.feed(bytes(stream[pos : pos + cut]))
        pos += cut
    got += parser.feed(bytes(stream[pos:]))
    got += parser.flush()  # end of stream: a candidate started by garbage near the end gives up
    decoded = [decode_command(p) for p in got]
    # garbage could in principle contain a valid frame (odds about 2^-24 per candidate);
    # every command must be found, in order, as a subsequence of what was decoded
    it = iter(decoded)
    assert all(any(d == c for d in it) for c in commands), (commands, decoded)


@settings(max_examples=100, deadline=None)
@given(
    erpm=st.integers(-(2**31), 2**31 - 1),
    current=st.integers(-(2**31), 2**31 - 1),
    volts=st.integers(0, 2**15 - 1),
    tach=st.integers(-(2**31), 2**31 - 1),
    fault=st.integers(0, 255),
    cid=st.integers(0, 255),
)
def test_values_round_trip(erpm: int, current: int, volts: int, tach: int, fault: int, cid: int) -> None:
    v = Values(
        erpm=float(erpm),
        motor_current_a=current / 100,
        input_voltage_v=volts / 10,
        tachometer=tach,
        fault_code=fault,
        controller_id=cid,
        pid_pos_deg=0.0,
        temp_mos_c=(0.0, 0.0, 0.0),
        vd_v=0.0,
        vq_v=0.0,
        status=0,
    )
    back = decode_values(decode_frame(encode_frame(encode_values(v))))
    # erpm is a C float in the firmware: exact up to 2^24, float32 resolution beyond
    assert back.erpm == erpm if abs(erpm) <= 2**24 else abs(back.erpm - erpm) <= abs(erpm) * 2**-23
    assert back.tachometer == tach and back.fault_code == fault
    assert back.controller_id == cid
    # the firmware truncates toward zero after a float multiply: never away from zero, and
    # less than one LSB (plus float32 resolution at large magnitudes) toward it
    for sent, got, lsb in ((current / 100, back.motor_current_a, 0.01), (volts / 10, back.input_voltage_v, 0.1)):
        slack = abs(sent) * 2**-23 + 1e-9
        assert abs(got) <= abs(sent) + slack
        assert abs(sent) - abs(got) < lsb + slack


# --------------------------------------------------------------------------- the firmware's behaviour
# Vectors written here from what bldc's packet.c, buffer.c and commands.c do (not copied).


def test_byte_wise_parsing_keeps_an_outer_frame_whose_payload_holds_a_frame() -> None:
    # payload 99 + a whole ALIVE frame (02 01 1e f3 ff 03), framed again; CRC-16/XMODEM a63c
    outer = bytes.fromhex("02 07 99 02 01 1e f3 ff 03 a6 3c 03")
    payload = bytes.fromhex("99 02 01 1e f3 ff 03")
    assert crc16_xmodem(payload) == 0xA63C and encode_frame(payload) == outer
    bytewise = StreamParser()
    got = [p for b in outer for p in bytewise.feed(bytes((b,)))]
    assert got == [payload]  # the firmware delivers the outer payload, not the inner ALIVE
    assert bytewise.rejected == 0 and bytewise.pending == 0
    assert StreamParser().feed(outer) == [payload]


def test_a_stray_start_byte_holds_frames_until_its_announced_length_arrives() -> None:
    # the firmware waits for the 0x30 + 5 bytes 02 30 announces before it rejects it
    good = encode_command(SetCurrent(5.0))
    parser = StreamParser()
    assert parser.feed(b"\x02\x30" + good) == []
    assert parser.pending == 12
    assert parser.feed(bytes(0x30 + 5 - 12)) == [good[2:-3]]
    # a caller whose reply is overdue gives up on the stray candidate instead
    late = StreamParser()
    assert late.feed(b"\x02\x30" + good) == []
    assert late.flush() == [good[2:-3]] and late.pending == 0
    assert any(e.reason == "truncated" for e in late.take_errors())


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    pieces=st.lists(
        st.one_of(
            st.binary(min_size=1, max_size=20).map(encode_frame),
            st.binary(max_size=8),
            st.sampled_from([b"\x02", b"\x03", b"\x02\x05", b"\x03\x01\x00"]),
        ),
        max_size=12,
    ),
    cuts=st.lists(st.integers(1, 30), max_size=40),
)
def test_what_is_delivered_does_not_depend_on_the_chunking(pieces: list[bytes], cuts: list[int]) -> None:
    stream = b"".join(pieces)
    whole = StreamParser().feed(stream)
    bytewise = StreamParser()
    one_by_one = [p for b in stream for p in bytewise.feed(bytes((b,)))]
    chunked_parser = StreamParser()
    chunked: list[bytes] = []
    pos = 0
    for cut in cuts:
        chunked += chunked_parser.feed(stream[pos : pos + cut])
        pos += cut
    chunked += chunked_parser.feed(stream[pos:])
    assert one_by_one == whole == chunked


def test_get_values_fields_are_truncated_as_the_firmware_casts() -> None:
    v = Values(temp_fet_c=31.58, motor_current_a=-1.239, duty=0.2999, input_voltage_v=36.26)
    body = encode_values(v)[1:]
    temp_fet, _, motor_current = struct.unpack_from(">hhi", body, 0)
    duty = struct.unpack_from(">h", body, 2 + 2 + 4 * 4)[0]
    volts = struct.unpack_from(">h", body, 2 + 2 + 4 * 4 + 2 + 4)[0]
    # (int16_t)(31.58f * 10.0f) = 315; rounding would give 316, 363, -124, 300
    assert (temp_fet, volts, motor_current, duty) == (315, 362, -123, 299)
    assert body[:2] == bytes.fromhex("01 3b") and body[4:8] == bytes.fromhex("ff ff ff 85")
    # the multiply is in float: 36.3 V is 36.29999924f, and x 10.0f rounds to 363.0f
    assert firmware_scaled(36.3, 10.0, "h") == 363
    assert firmware_scaled(-0.0099, 100.0, "i") == 0  # toward zero, never away
    assert firmware_scaled(1e6, 10.0, "h") == 2**15 - 1


def test_fault_names_are_the_firmwares_codes_0_to_33() -> None:
    expected = {
        0: "NONE", 10: "BOOTING_FROM_WATCHDOG_RESET", 11: "ENCODER_SPI", 14: "FLASH_CORRUPTION",
        18: "UNBALANCED_CURRENTS", 19: "BRK", 22: "RESOLVER_LOS", 27: "PHASE_FILTER", 29: "LV_OUTPUT_FAULT",
        31: "OVERSPEED", 32: "UNDERSPEED", 33: "ABS_OVERSPEED",
    }
    assert all(fault_name(code) == name for code, name in expected.items())
    assert all(not fault_name(code).startswith("FAULT_") for code in range(34))
    assert len({fault_name(code) for code in range(34)}) == 34
    assert fault_name(34) == "FAULT_34"


def test_fw_version_reply_carries_the_trailing_hardware_fields() -> None:
    fw = FwVersion(
        6, 5, "60", bytes(range(12)), "emu", pairing_done=1, test_version=2, hw_type=0, custom_configs=1,
        phase_filters=1, qml_hw=0, qml_app=2, nrf_flags=0, hw_crc=0x12345678,
    )
    vector = bytes.fromhex(
        "00 06 05 36 30 00"  # id, 6.05, "60\0"
        "00 01 02 03 04 05 06 07 08 09 0a 0b"  # uuid
        "01 02 00 01 01 00 02 00"  # pairing, test, hw type, custom cfgs, phase filters, qml hw, qml app, nrf
        "65 6d 75 00"  # "emu\0"
        "12 34 56 78"  # hardware CRC, big-endian uint32
    )
    assert encode_fw_version(fw) == vector
    assert decode_fw_version(vector) == fw
    # firmware before the hardware CRC: the name ends the reply
    old = decode_fw_version(vector[:-4])
    assert old.fw_name == "emu" and old.hw_crc is None and old.hw_type == 0
