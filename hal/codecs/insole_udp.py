"""Insole frame over UDP (our own format, little-endian).

Layout: magic ``INSL``, version u8, type bits u8 (1 cells, 2 summary), header
length u16, seq u32, t_sample ns u64, t_send ns u64, n_cells u16, flags u16;
then the summary (Fz N, My N m, CoPx m, CoPy m as f32) if type bit 2, the cells
(u16, 0.1 kPa units) if type bit 1, and a CRC-32 over everything before it.

Authenticated streams append an HMAC-SHA256 tag (32 B) over the whole frame,
CRC included (:func:`sign`, :func:`verify`): the CRC catches corruption, the
tag catches anyone who is not the insole computer.
"""

from __future__ import annotations

import hashlib
import hmac
import struct
import zlib
from dataclasses import dataclass

import numpy as np

from framework.signals import FloatArray
from hal.codecs import CodecError

MAGIC = b"INSL"
VERSION = 1
TYPE_CELLS = 0x01
TYPE_SUMMARY = 0x02
FLAG_SATURATED = 0x01
FLAG_CALIBRATING = 0x02
FLAG_FAULT = 0x04
FLAG_CLOCK_SYNCED = 0x08
_HEADER = struct.Struct("<4sBBHIQQHH")
HEADER_LENGTH = _HEADER.size  # 32
_SUMMARY = struct.Struct("<4f")
_CRC = struct.Struct("<I")
CELL_UNIT_KPA = 0.1
MAX_CELL_KPA = 0xFFFF * CELL_UNIT_KPA
TAG_SIZE = 32  # HMAC-SHA256
#: Shortest key accepted: 128 bits (RFC 2104 recommends at least the hash output's half).
MIN_KEY_BYTES = 16


@dataclass(frozen=True, slots=True)
class InsolePacket:
    seq: int
    t_sample_ns: int
    t_send_ns: int
    flags: int
    cells_kpa: FloatArray | None
    fz_n: float
    my_nm: float
    cop_x_m: float
    cop_y_m: float

    @property
    def fault(self) -> bool:
        return bool(self.flags & FLAG_FAULT)

    @property
    def saturated(self) -> bool:
        return bool(self.flags & FLAG_SATURATED)

    @property
    def clock_synced(self) -> bool:
        return bool(self.flags & FLAG_CLOCK_SYNCED)


def encode(packet: InsolePacket) -> bytes:
    """Packet -> datagram. Cells are rounded to 0.1 kPa and clipped to the u16 range."""
    type_bits = TYPE_SUMMARY | (TYPE_CELLS if packet.cells_kpa is not None else 0)
    cells = packet.cells_kpa if packet.cells_kpa is not None else np.zeros(0)
    raw = np.clip(np.rint(np.asarray(cells, dtype=np.float64) / CELL_UNIT_KPA), 0, 0xFFFF)
    head = _HEADER.pack(MAGIC, VERSION, type_bits, HEADER_LENGTH, packet.seq & 0xFFFFFFFF,
                        packet.t_sample_ns, packet.t_send_ns, len(cells), packet.flags)
    body = head + _SUMMARY.pack(packet.fz_n, packet.my_nm, packet.cop_x_m, packet.cop_y_m)
    body += raw.astype("<u2").tobytes()
    return body + _CRC.pack(zlib.crc32(body))


def decode(datagram: bytes) -> InsolePacket:
    """Datagram -> packet; raises :class:`CodecError` on magic, length, version or CRC."""
    if len(datagram) < HEADER_LENGTH + _CRC.size:
        raise CodecError(f"insole: datagram of {len(datagram)} B is shorter than a header")
    magic, version, type_bits, hdr_len, seq, t_sample, t_send, n_cells, flags = _HEADER.unpack_from(datagram)
    if magic != MAGIC:
        raise CodecError(f"insole: bad magic {magic!r}")
    if version != VERSION or hdr_len != HEADER_LENGTH:
        raise CodecError(f"insole: unsupported version {version} / header length {hdr_len}")
    expected = hdr_len + (_SUMMARY.size if type_bits & TYPE_SUMMARY else 0)
    expected += 2 * n_cells if type_bits & TYPE_CELLS else 0
    if len(datagram) != expected + _CRC.size:
        raise CodecError(f"insole: datagram of {len(datagram)} B, header announces {expected + 4} B")
    (crc,) = _CRC.unpack_from(datagram, expected)
    if crc != zlib.crc32(datagram[:expected]):
        raise CodecError("insole: CRC-32 mismatch")
    offset = hdr_len
    summary = (float("nan"),) * 4
    if type_bits & TYPE_SUMMARY:
        summary = _SUMMARY.unpack_from(datagram, offset)
        offset += _SUMMARY.size
    cells = None
    if type_bits & TYPE_CELLS:
        cells = np.frombuffer(datagram, dtype="<u2", count=n_cells, offset=offset) * CELL_UNIT_KPA
    return InsolePacket(seq, t_sample, t_send, flags, cells, *summary)


def sign(datagram: bytes, key: bytes) -> bytes:
    """Frame -> frame + HMAC-SHA256 tag over the frame."""
    return datagram + hmac.new(key, datagram, hashlib.sha256).digest()


def verify(datagram: bytes, key: bytes) -> bytes:
    """Frame + tag -> frame; raises :class:`CodecError` when the tag is missing or wrong
    (compared in constant time)."""
    if len(datagram) < TAG_SIZE + HEADER_LENGTH + _CRC.size:
        raise CodecError(f"insole: datagram of {len(datagram)} B is too short to carry a tag")
    body, tag = datagram[:-TAG_SIZE], datagram[-TAG_SIZE:]
    if not hmac.compare_digest(tag, hmac.new(key, body, hashlib.sha256).digest()):
        raise CodecError("insole: HMAC-SHA256 tag mismatch")
    return body


class KeyLoadError(ValueError):
    """The HMAC key cannot be loaded (names the file or variable and why)."""


def load_key(key_file: str | None = None, key_env: str | None = None,
             environ: dict[str, str] | None = None) -> bytes | None:
    """The HMAC key as bytes from a file or an environment variable (hex text, at least
    ``MIN_KEY_BYTES`` bytes), or None when neither is given. Never from a config value:
    configs are committed and copied into trial records."""
    import os
    from pathlib import Path

    if key_file and key_env:
        raise KeyLoadError("give the HMAC key as a file or as an environment variable, not both")
    if key_file:
        path = Path(key_file).expanduser()
        try:
            text = path.read_text(encoding="ascii")
        except (OSError, UnicodeDecodeError) as exc:
            raise KeyLoadError(f"HMAC key file {path}: cannot read it ({exc})") from exc
        where = f"HMAC key file {path}"
    elif key_env:
        env = os.environ if environ is None else environ
        if key_env not in env:
            raise KeyLoadError(f"HMAC key variable ${key_env} is not set")
        text, where = env[key_env], f"HMAC key variable ${key_env}"
    else:
        return None
    try:
        key = bytes.fromhex(text.strip())
    except ValueError as exc:
        raise KeyLoadError(f"{where}: not hex text (generate one with "
                        "`python -c 'import secrets; print(secrets.token_hex(32))'`)") from exc
    if len(key) < MIN_KEY_BYTES:
        raise KeyLoadError(f"{where}: {len(key)} bytes, at least {MIN_KEY_BYTES} needed")
    return key
