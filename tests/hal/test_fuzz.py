"""Fuzz: random and mutated bytes never crash a codec or receiver, and never
yield a frame that fails its checks."""

from __future__ import annotations

import contextlib
import time
import zlib

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hal.codecs import CodecError, cia402, slcan, sri, yost
from hal.codecs import insole_udp as insl
from hal.drivers.base import DeviceContext
from hal.drivers.insole_udp import InsoleUdpDriver
from hal.drivers.yost_imu import YostImuDriver

FUZZ = settings(max_examples=300, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow])
SLOTS = [0x00, 0x26, 0x27]
GOOD_INSOLE = insl.encode(insl.InsolePacket(5, 1, 2, insl.FLAG_CLOCK_SYNCED, np.full(101, 50.0),
                                            100.0, 1.0, 0.01, 0.0))


def _yost_packet(stamp: int) -> bytes:
    data = yost.encode_stream_data(SLOTS, (1, 0, 0, 0), (0.1, 0.2, 0.3), (0, 0, 9.8))
    return yost.response_packet(0x4F, data, yost.STREAM_ECHO, stamp)


def _mutate(data: bytes, flips: list[tuple[int, int]]) -> bytes:
    raw = bytearray(data)
    for index, bit in flips:
        raw[index % len(raw)] ^= 1 << bit
    return bytes(raw)


flips = st.lists(st.tuples(st.integers(0, 10_000), st.integers(0, 7)), min_size=1, max_size=4)


@FUZZ
@given(st.binary(max_size=400))
def test_insole_decode_random_bytes(data: bytes) -> None:
    try:
        packet = insl.decode(data)
    except CodecError:
        return
    body = data[:-4]
    assert data[:4] == b"INSL" and zlib.crc32(body) == int.from_bytes(data[-4:], "little")
    assert packet.cells_kpa is None or packet.cells_kpa.shape[0] <= (len(data) - 36) // 2


@FUZZ
@given(flips)
def test_insole_mutations_are_rejected_or_identical(f: list[tuple[int, int]]) -> None:
    mutated = _mutate(GOOD_INSOLE, f)
    driver = InsoleUdpDriver.from_config("insole", {"port": 0}, DeviceContext())
    frame = driver.handle_datagram(mutated, time.time_ns(), 1.0)
    if mutated != GOOD_INSOLE:  # CRC-32 catches every 1-4 bit error in 254 bytes
        assert frame is None and driver.stats.errors == 1


@FUZZ
@given(st.binary(max_size=600), st.integers(0, 3))
def test_yost_parser_random_and_spliced_bytes(noise: bytes, where: int) -> None:
    parser = yost.StreamParser(SLOTS)
    good = _yost_packet(1000) + _yost_packet(2000)
    stream = noise[: where * 50] + good + noise[where * 50:]
    samples = parser.feed(stream)
    assert [s.timestamp_us for s in samples if s.timestamp_us in (1000, 2000)][-2:] == [1000, 2000]


@FUZZ
@given(flips)
def test_yost_driver_never_publishes_a_corrupted_sample(f: list[tuple[int, int]]) -> None:
    driver = YostImuDriver.from_config("imu", {"port": "loop://"}, DeviceContext())
    clean = _yost_packet(1000)
    mutated = _mutate(clean, [(i % 48, b) for i, b in f])
    samples = driver.handle_bytes(mutated + _yost_packet(3000), 1.0)
    assert len(samples) <= 2
    gyro = [tuple(np.round(s.gyro_rad_s, 5)) for s in samples]
    if mutated != clean and len(samples) == 2:
        # a mutation that still passed every check must be one the checksum cannot see
        assert yost.checksum(mutated[8:]) == mutated[6] or gyro[0] == gyro[1]


@FUZZ
@given(st.binary(max_size=300))
def test_m8128_parser_and_cia402_decoders_random_bytes(data: bytes) -> None:
    parser = sri.M8128Parser()
    for chunk in sri.split_frames(data):
        for sample in parser.feed(chunk):
            assert len(sample.values) == 6
    for fn in (cia402.decode_tpdo1, cia402.decode_tpdo2, cia402.decode_rpdo1, cia402.decode_emcy):
        with contextlib.suppress(CodecError):
            fn(data[:8])
    asm = sri.M8123Assembler()
    for i, chunk in enumerate(sri.split_frames(data)):
        asm.feed(0x291 + i % 4, chunk)
    for frame in slcan.SlcanStreamParser().feed(data):
        # every frame it yields is a well-formed line that really was in the input
        line = slcan.encode_frame(frame.can_id, frame.data, frame.extended, frame.remote, frame.dlc)
        assert line[:-1].upper() in data.upper()


@FUZZ
@given(flips)
def test_m8128_mutations_never_pass(f: list[tuple[int, int]]) -> None:
    clean = sri.encode_m8128(9, (1.0, 2.0, 3.0, 4.0, 5.0, 6.0))
    mutated = _mutate(clean, [(i % len(clean), b) for i, b in f])
    got = sri.M8128Parser().feed(mutated)
    if got and mutated != clean:
        # accepted: the flips cancelled in the 8-bit sum or hit only the packet number
        data = mutated[6:30]
        assert sri.m8128_checksum(data) == mutated[30]
