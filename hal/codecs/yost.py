"""Yost Labs 3-Space sensor, firmware 2.x binary protocol (big-endian).

Command packet: start byte (``0xF7`` no response header, ``0xF9`` with header),
command byte, parameter bytes, checksum = (command + parameters) mod 256 (the
start byte is excluded). The device ignores packets with a bad checksum.

Responses and stream packets carry an optional header whose fields are chosen
by the header bits (0xDD). With ``HEADER_BITS_DEFAULT = 0x4F`` every packet has
success, timestamp, command echo, data checksum and data length, which is what
lets :class:`StreamParser` resynchronise on a byte stream after corruption.
"""

from __future__ import annotations

import struct
from collections.abc import Sequence
from dataclasses import dataclass

from framework.signals import FloatArray
from hal.codecs import CodecError

START_NO_HEADER = 0xF7
START_WITH_HEADER = 0xF9

CMD_TARED_QUATERNION = 0x00
CMD_UNTARED_QUATERNION = 0x06
CMD_ALL_CORRECTED = 0x25
CMD_CORRECTED_GYRO = 0x26
CMD_CORRECTED_ACCEL = 0x27
CMD_SET_STREAM_SLOTS = 0x50
CMD_SET_STREAM_TIMING = 0x52
CMD_START_STREAMING = 0x55
CMD_STOP_STREAMING = 0x56
CMD_SET_HEADER_BITS = 0xDD
EMPTY_SLOT = 0xFF
#: Command echo carried by stream packets (they answer no single command).
STREAM_ECHO = 0xFF

HDR_SUCCESS = 0x01
HDR_TIMESTAMP = 0x02
HDR_COMMAND_ECHO = 0x04
HDR_CHECKSUM = 0x08
HDR_LOGICAL_ID = 0x10
HDR_SERIAL = 0x20
HDR_LENGTH = 0x40
HEADER_BITS_DEFAULT = 0x4F
#: (bit, struct code) in wire order.
_HEADER_FIELDS: tuple[tuple[int, str], ...] = (
    (HDR_SUCCESS, "B"), (HDR_TIMESTAMP, "I"), (HDR_COMMAND_ECHO, "B"), (HDR_CHECKSUM, "B"),
    (HDR_LOGICAL_ID, "B"), (HDR_SERIAL, "I"), (HDR_LENGTH, "B"),
)
#: Data bytes of each streamable read command.
DATA_LENGTH: dict[int, int] = {
    CMD_TARED_QUATERNION: 16, CMD_UNTARED_QUATERNION: 16, CMD_ALL_CORRECTED: 36,
    CMD_CORRECTED_GYRO: 12, CMD_CORRECTED_ACCEL: 12,
}
STANDARD_GRAVITY = 9.80665


def checksum(payload: bytes) -> int:
    """(command + parameter bytes) mod 256."""
    return sum(payload) & 0xFF


def command_packet(command: int, params: bytes = b"", response_header: bool = False) -> bytes:
    """One command packet, e.g. ``command_packet(0x56) == bytes.fromhex('F75656')``."""
    if not 0 <= command <= 0xFF:
        raise CodecError(f"yost: command byte {command} out of range 0..255")
    body = bytes([command]) + params
    start = START_WITH_HEADER if response_header else START_NO_HEADER
    return bytes([start]) + body + bytes([checksum(body)])


def set_stream_slots(slots: Sequence[int]) -> bytes:
    """0x50 with 8 command bytes, unused slots 0xFF."""
    if len(slots) > 8:
        raise CodecError(f"yost: at most 8 stream slots, got {len(slots)}")
    unknown = [s for s in slots if s not in DATA_LENGTH]
    if unknown:
        raise CodecError(f"yost: commands {unknown} cannot be streamed (known: {sorted(DATA_LENGTH)})")
    padded = list(slots) + [EMPTY_SLOT] * (8 - len(slots))
    return command_packet(CMD_SET_STREAM_SLOTS, bytes(padded))


def set_stream_timing(interval_us: int, duration_us: int = 0xFFFFFFFF, delay_us: int = 0) -> bytes:
    """0x52: interval, duration (0xFFFFFFFF = forever) and start delay, u32 each."""
    return command_packet(CMD_SET_STREAM_TIMING, struct.pack(">III", interval_us, duration_us, delay_us))


def set_header_bits(bits: int) -> bytes:
    return command_packet(CMD_SET_HEADER_BITS, struct.pack(">I", bits))


def start_streaming(response_header: bool = True) -> bytes:
    return command_packet(CMD_START_STREAMING, response_header=response_header)


def stop_streaming() -> bytes:
    return command_packet(CMD_STOP_STREAMING)


@dataclass(frozen=True, slots=True)
class CommandPacket:
    """A command as the device parses it."""

    command: int
    params: bytes
    response_header: bool


_ACK_COMMANDS = frozenset({CMD_SET_STREAM_SLOTS, CMD_SET_STREAM_TIMING, CMD_START_STREAMING,
                           CMD_STOP_STREAMING, CMD_SET_HEADER_BITS})

CMD_TARED_EULER = 0x01
CMD_CORRECTED_COMPASS = 0x28
CMD_TEMPERATURE_C = 0x2B
CMD_CONFIDENCE = 0x2D
CMD_GET_STREAM_SLOTS = 0x51
CMD_GET_STREAM_TIMING = 0x53
CMD_GET_STREAM_BATCH = 0x54
CMD_UPDATE_TIMESTAMP = 0x5F
CMD_TARE_CURRENT = 0x60
CMD_TARE_QUATERNION = 0x61
CMD_GET_TARE_QUATERNION = 0x80
CMD_GET_HEADER_BITS = 0xDE
CMD_FIRMWARE_VERSION = 0xDF
CMD_COMMIT_SETTINGS = 0xE1
CMD_SOFTWARE_RESET = 0xE2
CMD_HARDWARE_VERSION = 0xE6
CMD_SET_BAUD = 0xE7
CMD_GET_BAUD = 0xE8
CMD_SERIAL_NUMBER = 0xED
STREAM_FOREVER = 0xFFFFFFFF

#: Parameter bytes of every command of the 2.x wired protocol (the sensor family's
#: command table, as the vendor's ``threespace`` library lists it): the device frames
#: a command by its byte, so a parser that does not know a command's length misframes
#: every packet after it. Commands not listed take no parameters.
PARAM_LENGTH: dict[int, int] = {
    0x10: 1, 0x11: 16, 0x12: 8, 0x15: 16, 0x50: 8, 0x52: 12, 0x5F: 4, 0x61: 16, 0x62: 36,
    0x63: 4, 0x64: 8, 0x65: 4, 0x66: 8, 0x67: 4, 0x69: 1, 0x6A: 1, 0x6B: 1, 0x6C: 1, 0x6D: 1,
    0x74: 1, 0x75: 4, 0x76: 12, 0x77: 12, 0x79: 1, 0x7B: 1, 0x7C: 1, 0x7D: 1, 0x7E: 1,
    0xA0: 48, 0xA1: 48, 0xA6: 48, 0xA9: 1, 0xAC: 14, 0xAD: 2, 0xC4: 1, 0xDD: 4, 0xE3: 1,
    0xE7: 4, 0xEE: 12, 0xF0: 1, 0xF1: 1, 0xF4: 3, 0xF5: 7, 0xF6: 2, 0xF7: 3, 0xFB: 1, 0xFD: 2,
}
#: Response data bytes of the read commands (same table). 0x54 answers with the
#: current stream slots' data.
RESPONSE_LENGTH: dict[int, int] = {
    0x00: 16, 0x01: 12, 0x02: 36, 0x03: 16, 0x04: 24, 0x05: 16, 0x06: 16, 0x07: 12, 0x08: 36,
    0x09: 16, 0x0A: 24, 0x0B: 24, 0x0C: 24, 0x19: 1, 0x20: 36, 0x21: 12, 0x22: 12, 0x23: 12,
    0x25: 36, 0x26: 12, 0x27: 12, 0x28: 12, 0x29: 12, 0x2B: 4, 0x2C: 4, 0x2D: 4, 0x40: 36,
    0x41: 12, 0x42: 12, 0x43: 12, 0x51: 8, 0x53: 12, 0x80: 16, 0x81: 36, 0x82: 8, 0x83: 8,
    0x84: 4, 0x85: 12, 0x86: 12, 0x8C: 1, 0x8D: 1, 0x8E: 1, 0x8F: 1, 0x90: 1, 0x91: 4, 0x92: 4,
    0x94: 1, 0x98: 1, 0x99: 1, 0x9A: 1, 0x9B: 1, 0x9C: 1, 0x9D: 16, 0x9E: 8, 0x9F: 16,
    0xA2: 48, 0xA3: 48, 0xA4: 48, 0xAA: 1, 0xAD: 12, 0xC8: 1, 0xDE: 4, 0xDF: 12, 0xE4: 1,
    0xE6: 32, 0xE8: 4, 0xED: 4, 0xEF: 12, 0xF2: 1, 0xF3: 1, 0xF6: 1, 0xF7: 4, 0xFA: 1, 0xFC: 1,
    0xFE: 2,
}
_PARAM_LENGTH = PARAM_LENGTH


def query(command: int, params: bytes = b"", response_header: bool = False) -> bytes:
    """A command packet whose answer the caller reads (e.g. ``query(0xDF)``)."""
    return command_packet(command, params, response_header)


def get_header_bits() -> bytes:
    return command_packet(CMD_GET_HEADER_BITS)


def get_stream_slots() -> bytes:
    return command_packet(CMD_GET_STREAM_SLOTS)


def get_stream_timing() -> bytes:
    return command_packet(CMD_GET_STREAM_TIMING)


def parse_commands(buffer: bytearray) -> list[CommandPacket]:
    """Device side: consume complete command packets from ``buffer`` (in place).

    Bytes that do not start a packet and packets with a bad checksum are
    dropped, as the device does.
    """
    out: list[CommandPacket] = []
    while buffer:
        start = buffer[0]
        if start not in (START_NO_HEADER, START_WITH_HEADER):
            del buffer[0]
            continue
        if len(buffer) < 2:
            break
        n_params = _PARAM_LENGTH.get(buffer[1], 0)
        total = 3 + n_params
        if len(buffer) < total:
            break
        body = bytes(buffer[1:total - 1])
        if checksum(body) == buffer[total - 1]:
            out.append(CommandPacket(body[0], body[1:], start == START_WITH_HEADER))
            del buffer[:total]
        else:
            del buffer[0]
    return out


@dataclass(frozen=True, slots=True)
class ResponseHeader:
    success: bool
    timestamp_us: int
    command_echo: int
    data_checksum: int
    logical_id: int
    serial: int
    data_length: int


def header_length(bits: int) -> int:
    return sum(struct.calcsize(">" + code) for bit, code in _HEADER_FIELDS if bits & bit)


def _header_format(bits: int) -> str:
    return ">" + "".join(code for bit, code in _HEADER_FIELDS if bits & bit)


def encode_header(bits: int, header: ResponseHeader) -> bytes:
    values = {HDR_SUCCESS: 0 if header.success else 1, HDR_TIMESTAMP: header.timestamp_us & 0xFFFFFFFF,
              HDR_COMMAND_ECHO: header.command_echo, HDR_CHECKSUM: header.data_checksum,
              HDR_LOGICAL_ID: header.logical_id, HDR_SERIAL: header.serial,
              HDR_LENGTH: header.data_length}
    return struct.pack(_header_format(bits), *(values[b] for b, _ in _HEADER_FIELDS if bits & b))


def decode_header(bits: int, raw: bytes) -> ResponseHeader:
    if len(raw) != header_length(bits):
        raise CodecError(f"yost: header of {len(raw)} B, bits 0x{bits:02X} need {header_length(bits)} B")
    fields = dict(zip((b for b, _ in _HEADER_FIELDS if bits & b),
                      struct.unpack(_header_format(bits), raw), strict=True))
    # The device reports 0 on success, non-zero on failure.
    return ResponseHeader(success=fields.get(HDR_SUCCESS, 0) == 0,
                          timestamp_us=fields.get(HDR_TIMESTAMP, 0),
                          command_echo=fields.get(HDR_COMMAND_ECHO, -1),
                          data_checksum=fields.get(HDR_CHECKSUM, -1),
                          logical_id=fields.get(HDR_LOGICAL_ID, 0),
                          serial=fields.get(HDR_SERIAL, 0),
                          data_length=fields.get(HDR_LENGTH, -1))


def response_packet(bits: int, data: bytes, command_echo: int, timestamp_us: int,
                    success: bool = True) -> bytes:
    """Device side: header + data for a response or a stream packet."""
    header = ResponseHeader(success, timestamp_us, command_echo, checksum(data), 0, 0, len(data))
    return encode_header(bits, header) + data


def stream_data_length(slots: Sequence[int]) -> int:
    return sum(DATA_LENGTH[s] for s in slots if s != EMPTY_SLOT)


@dataclass(frozen=True, slots=True)
class StreamSample:
    """One decoded stream packet (quaternion w, x, y, z; gyro rad/s; accel m/s^2)."""

    timestamp_us: int
    success: bool
    quat_wxyz: tuple[float, float, float, float]
    gyro_rad_s: tuple[float, float, float]
    accel_m_s2: tuple[float, float, float]


def encode_stream_data(slots: Sequence[int], quat_wxyz: Sequence[float] | FloatArray,
                       gyro_rad_s: Sequence[float] | FloatArray,
                       accel_m_s2: Sequence[float] | FloatArray) -> bytes:
    """Device side: data bytes of one stream packet for ``slots``."""
    w, x, y, z = quat_wxyz
    accel_g = [a / STANDARD_GRAVITY for a in accel_m_s2]
    parts = []
    for slot in slots:
        if slot in (CMD_TARED_QUATERNION, CMD_UNTARED_QUATERNION):
            parts.append(struct.pack(">4f", x, y, z, w))  # the device sends x, y, z, w
        elif slot == CMD_CORRECTED_GYRO:
            parts.append(struct.pack(">3f", *gyro_rad_s))
        elif slot == CMD_CORRECTED_ACCEL:
            parts.append(struct.pack(">3f", *accel_g))
        elif slot == CMD_ALL_CORRECTED:
            parts.append(struct.pack(">9f", *gyro_rad_s, *accel_g, 0.0, 0.0, 0.0))
    return b"".join(parts)


def decode_stream_data(slots: Sequence[int], data: bytes, timestamp_us: int,
                       success: bool) -> StreamSample:
    if len(data) != stream_data_length(slots):
        raise CodecError(f"yost: stream data of {len(data)} B, slots need {stream_data_length(slots)} B")
    quat = (1.0, 0.0, 0.0, 0.0)
    gyro = accel = (0.0, 0.0, 0.0)
    offset = 0
    for slot in slots:
        n = DATA_LENGTH.get(slot, 0)
        chunk = data[offset:offset + n]
        offset += n
        if slot in (CMD_TARED_QUATERNION, CMD_UNTARED_QUATERNION):
            x, y, z, w = struct.unpack(">4f", chunk)
            quat = (w, x, y, z)
        elif slot == CMD_CORRECTED_GYRO:
            gyro = struct.unpack(">3f", chunk)
        elif slot == CMD_CORRECTED_ACCEL:
            accel = tuple(a * STANDARD_GRAVITY for a in struct.unpack(">3f", chunk))
        elif slot == CMD_ALL_CORRECTED:
            values = struct.unpack(">9f", chunk)
            gyro = values[0:3]
            accel = tuple(a * STANDARD_GRAVITY for a in values[3:6])
    return StreamSample(timestamp_us, success, quat, gyro, accel)


class StreamParser:
    """Byte stream -> stream packets, resynchronising after corruption.

    A candidate packet is accepted only when the command echo is the stream
    echo, the data length field matches the configured slots and the data
    checksum matches; otherwise the parser slides one byte and tries again.
    Requires the header bits to include echo, checksum and length (0x4F does).
    """

    def __init__(self, slots: Sequence[int], header_bits: int = HEADER_BITS_DEFAULT) -> None:
        needed = HDR_COMMAND_ECHO | HDR_CHECKSUM | HDR_LENGTH
        if header_bits & needed != needed:
            raise CodecError(f"yost: header bits 0x{header_bits:02X} lack echo/checksum/length; "
                             "the stream cannot be resynchronised (use 0x4F)")
        self.slots = tuple(s for s in slots if s != EMPTY_SLOT)
        self.bits = header_bits
        self.header_len = header_length(header_bits)
        self.data_len = stream_data_length(self.slots)
        self.packet_len = self.header_len + self.data_len
        self._buffer = bytearray()
        #: Command acknowledgements seen (header, no data, echo of a command).
        self.acks: list[int] = []
        self._acks_expected = 0
        self.skipped_bytes = 0
        #: Times the parser lost sync (one per run of skipped bytes).
        self.resyncs = 0
        self._synced = True

    def feed(self, chunk: bytes) -> list[StreamSample]:
        self._buffer += chunk
        out: list[StreamSample] = []
        buf = self._buffer
        while len(buf) >= self.packet_len:
            if self._take_ack():
                continue
            sample = self._try_decode(bytes(buf[:self.packet_len]))
            if sample is None:
                del buf[0]
                self.skipped_bytes += 1
                if self._synced:
                    self.resyncs += 1
                    self._synced = False
                continue
            self._synced = True
            out.append(sample)
            del buf[:self.packet_len]
        return out

    def expect_ack(self, count: int = 1) -> None:
        """Acknowledgements to look for (one per 0xF9 command sent); only then is
        an 8-byte header without data taken as an ack, never mid-stream."""
        self._acks_expected += count

    def _take_ack(self) -> bool:
        if self._acks_expected <= 0 or len(self._buffer) < self.header_len:
            return False
        header = decode_header(self.bits, bytes(self._buffer[:self.header_len]))
        if (header.command_echo in _ACK_COMMANDS and header.data_length == 0
                and header.data_checksum == 0):
            self.acks.append(header.command_echo)
            self._acks_expected -= 1
            del self._buffer[:self.header_len]
            return True
        return False

    def _try_decode(self, raw: bytes) -> StreamSample | None:
        header = decode_header(self.bits, raw[:self.header_len])
        data = raw[self.header_len:]
        if (header.command_echo != STREAM_ECHO or header.data_length != self.data_len
                or header.data_checksum != checksum(data)):
            return None
        return decode_stream_data(self.slots, data, header.timestamp_us, header.success)
