"""SRI six-axis load cells: frame layouts as codecs.

No public specification of the M8131's CAN protocol exists (REFERENCE_DATA.md
section 5), so the layout is configuration and each known sibling format is a
codec here:

- ``m8128``: the M8128 packet ``AA 55 | length u16 BE | packet no u16 BE |
  Fx Fy Fz Mx My Mz f32 LE | SUM`` where length counts the bytes after the
  length field (27) and SUM = data bytes mod 256. Over CAN the packet is a byte
  stream split into 8-byte frames on one identifier; :class:`M8128Parser`
  reassembles and resynchronises on ``AA 55``.
- ``m8123b2``: three CAN frames per sample on ids ``base``, ``base+1``,
  ``base+2`` (default 0x291..0x293) carrying (Fx, Fy), (Fz, Mx), (My, Mz) as two
  f32 LE each; :class:`M8123Assembler` pairs them into one sample.

[verify] both layouts against the M8131 actually fitted.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

from hal.codecs import CodecError

M8128_SYNC = b"\xaa\x55"
M8128_LENGTH = 27  # packet no (2) + 6 floats (24) + checksum (1)
M8128_PACKET_SIZE = 4 + M8128_LENGTH
_M8128_HEAD = struct.Struct(">2sHH")
_SIX_FLOATS = struct.Struct("<6f")
_TWO_FLOATS = struct.Struct("<2f")
M8123_BASE_ID = 0x291


def m8128_checksum(data: bytes) -> int:
    return sum(data) & 0xFF


def encode_m8128(packet_no: int, values: tuple[float, ...]) -> bytes:
    """Six values (N, N m) -> one 31-byte packet."""
    if len(values) != 6:
        raise CodecError(f"m8128: need 6 values, got {len(values)}")
    data = _SIX_FLOATS.pack(*values)
    return _M8128_HEAD.pack(M8128_SYNC, M8128_LENGTH, packet_no & 0xFFFF) + data + bytes(
        [m8128_checksum(data)])


@dataclass(frozen=True, slots=True)
class RawSample:
    """One load-cell sample as sent (before the calibration matrix)."""

    packet_no: int
    values: tuple[float, float, float, float, float, float]


def decode_m8128(packet: bytes) -> RawSample:
    if len(packet) != M8128_PACKET_SIZE:
        raise CodecError(f"m8128: packet of {len(packet)} B, expected {M8128_PACKET_SIZE}")
    sync, length, packet_no = _M8128_HEAD.unpack_from(packet)
    if sync != M8128_SYNC or length != M8128_LENGTH:
        raise CodecError(f"m8128: bad sync {sync.hex()} or length {length}")
    data = packet[6:30]
    if m8128_checksum(data) != packet[30]:
        raise CodecError(f"m8128: checksum 0x{packet[30]:02X}, data sums to 0x{m8128_checksum(data):02X}")
    return RawSample(packet_no, _SIX_FLOATS.unpack(data))


def split_frames(packet: bytes, size: int = 8) -> list[bytes]:
    """A byte stream as CAN payloads of at most ``size`` bytes."""
    return [packet[i:i + size] for i in range(0, len(packet), size)]


class M8128Parser:
    """Reassembles M8128 packets from a byte stream, resynchronising on ``AA 55``."""

    def __init__(self) -> None:
        self._buffer = bytearray()
        self.errors = 0

    def feed(self, chunk: bytes) -> list[RawSample]:
        buf = self._buffer
        buf += chunk
        out: list[RawSample] = []
        while True:
            start = buf.find(M8128_SYNC)
            if start < 0:
                del buf[:max(0, len(buf) - 1)]  # keep a trailing 0xAA
                return out
            del buf[:start]
            if len(buf) < M8128_PACKET_SIZE:
                return out
            try:
                out.append(decode_m8128(bytes(buf[:M8128_PACKET_SIZE])))
                del buf[:M8128_PACKET_SIZE]
            except CodecError:
                self.errors += 1
                del buf[:1]


def encode_m8123b2(values: tuple[float, ...]) -> list[tuple[int, bytes]]:
    """Six values -> [(offset from base id, payload)] for the three frames."""
    if len(values) != 6:
        raise CodecError(f"m8123b2: need 6 values, got {len(values)}")
    return [(i, _TWO_FLOATS.pack(values[2 * i], values[2 * i + 1])) for i in range(3)]


class M8123Assembler:
    """Pairs the three frames of one M8123B2 sample.

    Frames carry no counter, so a sample is the three frames received in id
    order; a frame out of order (loss, reordering) discards the partial sample
    and counts an error.
    """

    def __init__(self, base_id: int = M8123_BASE_ID) -> None:
        self.base_id = base_id
        self._parts: list[tuple[float, float]] = []
        self.count = 0
        self.errors = 0

    def feed(self, can_id: int, payload: bytes) -> RawSample | None:
        offset = can_id - self.base_id
        if not 0 <= offset <= 2:
            return None
        if len(payload) != 8:
            self.errors += 1
            self._parts = []
            return None
        if offset != len(self._parts):
            self.errors += 1
            self._parts = []
            if offset != 0:
                return None
        self._parts.append(_TWO_FLOATS.unpack(payload))
        if len(self._parts) < 3:
            return None
        (fx, fy), (fz, mx), (my, mz) = self._parts
        self._parts = []
        self.count += 1
        return RawSample(self.count & 0xFFFF, (fx, fy, fz, mx, my, mz))
