"""Golden vectors for every codec (REFERENCE_DATA.md section 5)."""

from __future__ import annotations

import math
import struct
import zlib

import numpy as np
import pytest

from hal.codecs import CodecError, cia402, slcan, sri, yost
from hal.codecs import insole_udp as insl
from hal.codecs.cia402 import DriveState

# --- Yost 3-Space -------------------------------------------------------------------


@pytest.mark.parametrize(("packet", "expected"), [
    (yost.stop_streaming(), "F7 56 56"),
    (yost.start_streaming(response_header=True), "F9 55 55"),
    (yost.set_header_bits(0x47), "F7 DD 00 00 00 47 24"),
    (yost.set_stream_timing(1333, 0xFFFFFFFF, 0), "F7 52 00 00 05 35 FF FF FF FF 00 00 00 00 88"),
    (yost.set_stream_slots([0x00, 0x26, 0x27]), "F7 50 00 26 27 FF FF FF FF FF 98"),
])
def test_yost_command_golden_vectors(packet: bytes, expected: str) -> None:
    assert packet == bytes.fromhex(expected)


def test_yost_response_header_0x4f_golden() -> None:
    # success 0, timestamp 0x01020304, echo 0xFF, checksum of data, length 2
    raw = yost.response_packet(0x4F, b"\x10\x20", yost.STREAM_ECHO, 0x01020304)
    assert raw == bytes.fromhex("00 01020304 FF 30 02 1020")
    assert yost.header_length(0x4F) == 8
    header = yost.decode_header(0x4F, raw[:8])
    assert (header.success, header.timestamp_us, header.command_echo, header.data_length) == (
        True, 0x01020304, 0xFF, 2)


def test_yost_stream_packet_is_48_bytes_and_round_trips() -> None:
    slots = [0x00, 0x26, 0x27]
    data = yost.encode_stream_data(slots, (0.9, 0.1, 0.2, 0.3), (0.5, -0.25, 1.0), (0.0, 0.0, 9.80665))
    assert len(data) == 40
    # the device sends the quaternion as x, y, z, w, big-endian
    assert data[:16] == struct.pack(">4f", 0.1, 0.2, 0.3, 0.9)
    assert data[-4:] == struct.pack(">f", 1.0)  # accel z in g
    packet = yost.response_packet(0x4F, data, yost.STREAM_ECHO, 1234)
    assert len(packet) == 48
    (sample,) = yost.StreamParser(slots).feed(packet)
    assert sample.timestamp_us == 1234
    assert sample.quat_wxyz == pytest.approx((0.9, 0.1, 0.2, 0.3), abs=1e-7)
    assert sample.gyro_rad_s == pytest.approx((0.5, -0.25, 1.0))
    assert sample.accel_m_s2[2] == pytest.approx(9.80665, rel=1e-6)


def test_yost_parser_resyncs_after_corruption_and_garbage() -> None:
    slots = [0x00, 0x26, 0x27]
    parser = yost.StreamParser(slots)

    def packet(stamp: int) -> bytes:
        data = yost.encode_stream_data(slots, (1, 0, 0, 0), (0, stamp * 1e-3, 0), (0, 0, 9.8))
        return yost.response_packet(0x4F, data, yost.STREAM_ECHO, stamp)

    bad = bytearray(packet(2))
    bad[20] ^= 0x04
    stream = b"\x13\x37garbage" + packet(1) + bytes(bad) + packet(3)[:30]
    got = parser.feed(stream)
    got += parser.feed(packet(3)[30:] + packet(4))
    assert [s.timestamp_us for s in got] == [1, 3, 4]
    assert parser.resyncs == 2  # the leading garbage and the corrupted packet


def test_yost_device_side_parser_ignores_bad_checksum() -> None:
    buffer = bytearray(bytes.fromhex("F7 56 57") + yost.set_header_bits(0x4F) + bytes.fromhex("F9 55"))
    packets = yost.parse_commands(buffer)
    assert [(p.command, p.params) for p in packets] == [(0xDD, b"\x00\x00\x00\x4f")]
    assert bytes(buffer) == bytes.fromhex("F9 55")  # incomplete: kept for the next read
    buffer += b"\x55"
    assert [(p.command, p.response_header) for p in yost.parse_commands(buffer)] == [(0x55, True)]


def test_yost_rejects_unstreamable_slots_and_unsyncable_header() -> None:
    with pytest.raises(CodecError, match="cannot be streamed"):
        yost.set_stream_slots([0x99])
    with pytest.raises(CodecError, match="resynchronised"):
        yost.StreamParser([0x00], header_bits=0x01)


# --- Insole UDP ---------------------------------------------------------------------


def test_crc_is_standard_crc32() -> None:
    assert zlib.crc32(b"123456789") == 0xCBF43926


def test_insole_golden_vector() -> None:
    packet = insl.InsolePacket(seq=7, t_sample_ns=1_000, t_send_ns=2_000, flags=insl.FLAG_CLOCK_SYNCED,
                               cells_kpa=np.array([1.0, 206.8]), fz_n=1.0, my_nm=-2.0,
                               cop_x_m=0.5, cop_y_m=0.0)
    body = bytes.fromhex(
        "494E534C" "01" "03" "2000" "07000000" "E803000000000000" "D007000000000000" "0200" "0800"
        "0000803F" "000000C0" "0000003F" "00000000" "0A00" "1408")
    expected = body + struct.pack("<I", zlib.crc32(body))
    assert insl.encode(packet) == expected
    assert len(expected) == 32 + 16 + 4 + 4
    decoded = insl.decode(expected)
    assert (decoded.seq, decoded.t_sample_ns, decoded.t_send_ns, decoded.clock_synced) == (7, 1000, 2000, True)
    assert decoded.cells_kpa is not None
    assert decoded.cells_kpa.tolist() == pytest.approx([1.0, 206.8])
    assert (decoded.fz_n, decoded.my_nm, decoded.cop_x_m) == (1.0, -2.0, 0.5)


@pytest.mark.parametrize(("mutate", "reason"), [
    (lambda b: b"XNSL" + b[4:], "magic"),
    (lambda b: b[:-1], "announces"),
    (lambda b: b[:40] + bytes([b[40] ^ 1]) + b[41:], "CRC"),
    (lambda b: b[:10], "shorter"),
])
def test_insole_rejects_bad_datagrams(mutate, reason: str) -> None:  # type: ignore[no-untyped-def]
    good = insl.encode(insl.InsolePacket(1, 0, 0, 0, np.ones(101), 1.0, 0.0, 0.0, 0.0))
    with pytest.raises(CodecError, match=reason):
        insl.decode(mutate(good))


# --- SRI load cell ------------------------------------------------------------------


def test_m8128_golden_vector() -> None:
    expected = bytes.fromhex(
        "AA55" "001B" "0007" "0000803F" "000000C0" "0000C842" "0000003F" "00000000" "0000C0BF" "47")
    assert sri.encode_m8128(7, (1.0, -2.0, 100.0, 0.5, 0.0, -1.5)) == expected
    sample = sri.decode_m8128(expected)
    assert sample.packet_no == 7
    assert sample.values == (1.0, -2.0, 100.0, 0.5, 0.0, -1.5)


def test_m8128_parser_over_can_frames_resyncs() -> None:
    a = sri.encode_m8128(1, (1, 2, 3, 4, 5, 6))
    b = bytearray(sri.encode_m8128(2, (1, 2, 3, 4, 5, 6)))
    b[10] ^= 0x80  # checksum must catch a flipped bit
    c = sri.encode_m8128(3, (6, 5, 4, 3, 2, 1))
    parser = sri.M8128Parser()
    got = []
    for frame in sri.split_frames(b"\x00\xaa" + a + bytes(b) + c):
        assert len(frame) <= 8
        got += parser.feed(frame)
    assert [s.packet_no for s in got] == [1, 3]
    assert got[1].values == (6, 5, 4, 3, 2, 1)
    assert parser.errors == 1


def test_m8123b2_three_frame_golden_and_assembly() -> None:
    frames = sri.encode_m8123b2((1.0, -2.0, 100.0, 0.5, 0.0, -1.5))
    assert frames == [(0, bytes.fromhex("0000803F000000C0")), (1, bytes.fromhex("0000C8420000003F")),
                      (2, bytes.fromhex("000000000000C0BF"))]
    asm = sri.M8123Assembler(0x291)
    assert asm.feed(0x291, frames[0][1]) is None
    assert asm.feed(0x292, frames[1][1]) is None
    sample = asm.feed(0x293, frames[2][1])
    assert sample is not None and sample.values == (1.0, -2.0, 100.0, 0.5, 0.0, -1.5)
    # a lost middle frame discards the partial sample
    asm.feed(0x291, frames[0][1])
    assert asm.feed(0x293, frames[2][1]) is None
    assert asm.errors == 1


# --- CiA 402 ------------------------------------------------------------------------


def test_cia402_pdo_golden_vectors() -> None:
    assert cia402.encode_rpdo1(0x0F, -100, 10) == bytes.fromhex("0F00 9CFF 0A")
    assert cia402.decode_tpdo1(bytes.fromhex("2706 40E20100")) == (0x0627, 123456)
    assert cia402.decode_tpdo2(bytes.fromhex("18FCFFFF FA00")) == (-1000, 250)
    assert cia402.encode_emcy(0x8130, 0x11) == bytes.fromhex("3081 11 0000000000")
    assert cia402.decode_emcy(bytes.fromhex("3081 11 0000000000")).code == 0x8130
    with pytest.raises(CodecError, match="TPDO1"):
        cia402.decode_tpdo1(b"\x00" * 5)


def test_cia402_statusword_and_enable_sequence() -> None:
    assert cia402.state_from_statusword(0x0621) is DriveState.READY_TO_SWITCH_ON
    assert cia402.state_from_statusword(0x0623) is DriveState.SWITCHED_ON
    assert cia402.state_from_statusword(0x1627) is DriveState.OPERATION_ENABLED
    assert cia402.state_from_statusword(0x0218) is DriveState.FAULT
    state, prev = DriveState.SWITCH_ON_DISABLED, 0
    seen = []
    for cw in (0x06, 0x07, 0x0F):
        state = cia402.next_state(state, cw, prev)
        prev = cw
        seen.append(cia402.STATUSWORD[state])
    assert seen == [0x21, 0x23, 0x27]
    assert cia402.next_state(DriveState.OPERATION_ENABLED, 0x02, 0x0F) is DriveState.QUICK_STOP_ACTIVE
    # fault reset needs a rising edge of bit 7
    assert cia402.next_state(DriveState.FAULT, 0x80, 0x80) is DriveState.FAULT
    assert cia402.next_state(DriveState.FAULT, 0x80, 0x00) is DriveState.SWITCH_ON_DISABLED


def test_cia402_torque_scale_through_gear_and_efficiency() -> None:
    scale = cia402.TorqueScale(rated_torque_mnm=330.0, gear_ratio=120.0, efficiency=0.8, counts_per_rev=8000)
    assert scale.permille_to_nm(1000) == pytest.approx(0.33 * 120 * 0.8)
    assert scale.nm_to_permille(31.68) == 1000
    assert scale.nm_to_permille(-1e9) == -32768
    assert scale.nm_to_permille(math.nan) == 0
    assert scale.counts_to_rad(8000 * 120) == pytest.approx(2 * math.pi)


# --- SLCAN (Lawicel ASCII) ----------------------------------------------------------------


@pytest.mark.parametrize(("args", "line"), [
    ((0x080, b""), b"t0800\r"),  # SYNC
    ((0x201, bytes.fromhex("0F00E8030A")), b"t20150F00E8030A\r"),  # RPDO1: cw 0x000F, 1000, mode 10
    ((0x77F, bytes.fromhex("05")), b"t77F105\r"),  # heartbeat of node 127, operational
    ((0x12345678, bytes.fromhex("DEADBEEF"), True), b"T123456784DEADBEEF\r"),
    ((0x7FF, bytes(range(8))), b"t7FF80001020304050607\r"),
])
def test_slcan_encode_golden_vectors(args: tuple, line: bytes) -> None:
    assert slcan.encode_frame(*args) == line
    frame = slcan.decode_line(line[:-1])
    assert frame is not None
    assert (frame.can_id, frame.data, frame.extended) == (args[0], args[1], len(args) > 2)


def test_slcan_remote_frames_and_commands() -> None:
    assert slcan.encode_frame(0x123, remote=True, dlc=4) == b"r1234\r"
    assert slcan.encode_frame(0x1ABCDEF0, extended=True, remote=True, dlc=0) == b"R1ABCDEF00\r"
    frame = slcan.decode_line(b"r1234")
    assert frame is not None and frame.remote and frame.dlc == 4 and frame.length == 4
    assert slcan.command("S8") == b"S8\r"
    assert slcan.BITRATE_CODES[1_000_000] == 8 and slcan.BITRATE_CODES[500_000] == 6


@pytest.mark.parametrize("line", [b"t0801", b"t08012", b"t080900112233445566778899", b"t8000",
                                  b"tXYZ0", b"T1234567", b"T2000000000", b"r1234AB", b"x1230",
                                  b"t080G", b"t2011GG"])
def test_slcan_malformed_lines_are_rejected(line: bytes) -> None:
    assert slcan.decode_line(line) is None


def test_slcan_encode_rejects_bad_frames() -> None:
    with pytest.raises(CodecError, match="at most 8"):
        slcan.encode_frame(0x100, bytes(9))
    with pytest.raises(CodecError, match="11-bit"):
        slcan.encode_frame(0x800, b"")
    with pytest.raises(CodecError, match="29-bit"):
        slcan.encode_frame(0x20000000, b"", extended=True)


def test_slcan_stream_parser_chunks_acks_bells_and_garbage() -> None:
    stream = (b"\r\r" + b"t0800\r" + b"z\r" + b"t20150F00E8030A\r" + b"\x07" + b"garbage\r"
              + b"X" * 40 + b"\r" + b"t77F105\r")
    whole = slcan.SlcanStreamParser()
    frames = whole.feed(stream)
    assert [(f.can_id, f.data) for f in frames] == [
        (0x080, b""), (0x201, bytes.fromhex("0F00E8030A")), (0x77F, b"\x05")]
    assert (whole.acks, whole.errors, whole.frames) == (3, 1, 3)
    assert whole.rejected == 2  # "garbage" and the over-long line
    # byte by byte gives the same frames: lines may be split anywhere
    split = slcan.SlcanStreamParser()
    one_by_one = [f for i in range(len(stream)) for f in split.feed(stream[i:i + 1])]
    assert one_by_one == frames
