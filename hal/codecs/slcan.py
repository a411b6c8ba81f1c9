"""SLCAN (Lawicel ASCII) lines <-> CAN frames, and a chunked stream parser.

Frames: ``tIIIL<data>`` (standard), ``TIIIIIIIIL<data>`` (extended), ``rIIIL`` /
``RIIIIIIIIL`` (remote), each ended by ``\\r``; ``L`` is the DLC (0..8), data is
two upper-case hex digits per byte. Adapters answer commands with ``\\r`` (ok)
or ``\\a`` (error) and some acknowledge transmits with ``z\\r`` / ``Z\\r``; the
parser counts those and yields frames only.
"""

from __future__ import annotations

from dataclasses import dataclass

from hal.codecs import CodecError

TERMINATOR = b"\r"
BELL = 0x07
#: The longest valid line (an extended frame with 8 bytes) is 27 characters.
MAX_LINE = 32
_HEX = frozenset(b"0123456789ABCDEFabcdef")

#: ``S<n>`` bitrate codes of the Lawicel protocol.
BITRATE_CODES = {10_000: 0, 20_000: 1, 50_000: 2, 100_000: 3, 125_000: 4, 250_000: 5,
                 500_000: 6, 750_000: 7, 1_000_000: 8}


@dataclass(frozen=True, slots=True)
class SlcanFrame:
    can_id: int
    data: bytes
    extended: bool = False
    remote: bool = False
    dlc: int | None = None  # remote frames carry a DLC but no data

    @property
    def length(self) -> int:
        return len(self.data) if self.dlc is None else self.dlc


def encode_frame(can_id: int, data: bytes = b"", extended: bool = False, remote: bool = False,
                 dlc: int | None = None) -> bytes:
    """One frame as an SLCAN line (with its ``\\r``); raises :class:`CodecError`."""
    if len(data) > 8:
        raise CodecError(f"slcan: {len(data)} data bytes (CAN carries at most 8)")
    limit = 0x1FFFFFFF if extended else 0x7FF
    if not 0 <= can_id <= limit:
        raise CodecError(f"slcan: id 0x{can_id:X} out of range for a "
                         f"{'29' if extended else '11'}-bit identifier")
    if remote:
        length = len(data) if dlc is None else dlc
        if not 0 <= length <= 8:
            raise CodecError(f"slcan: remote DLC {length} outside 0..8")
        head = b"R%08X%d" if extended else b"r%03X%d"
        return head % (can_id, length) + TERMINATOR
    head = b"T%08X%d" if extended else b"t%03X%d"
    return head % (can_id, len(data)) + data.hex().upper().encode() + TERMINATOR


def command(text: str) -> bytes:
    """An adapter command line (``O``, ``C``, ``S8`` ...)."""
    return text.encode("ascii") + TERMINATOR


def decode_line(line: bytes) -> SlcanFrame | None:
    """A line without its terminator -> frame; None for anything that is not a
    well-formed frame line (acks, status replies, garbage)."""
    if len(line) < 5 or line[0] not in b"tTrR":
        return None
    extended = line[0] in b"TR"
    id_len = 8 if extended else 3
    if len(line) < id_len + 2:
        return None
    id_text, dlc_char = line[1:1 + id_len], line[1 + id_len]
    if not all(c in _HEX for c in id_text) or not 0x30 <= dlc_char <= 0x38:
        return None
    can_id, dlc = int(id_text, 16), dlc_char - 0x30
    if can_id > (0x1FFFFFFF if extended else 0x7FF):
        return None
    body = line[2 + id_len:]
    if line[0] in b"rR":
        return SlcanFrame(can_id, b"", extended, True, dlc) if not body else None
    if len(body) != 2 * dlc or not all(c in _HEX for c in body):
        return None
    return SlcanFrame(can_id, bytes.fromhex(body.decode("ascii")), extended)


class SlcanStreamParser:
    """Bytes in arbitrary chunks -> frames. A line longer than any frame is
    dropped up to the next terminator (resynchronisation after garbage)."""

    def __init__(self) -> None:
        self._buffer = bytearray()
        self.frames = 0
        self.acks = 0
        self.errors = 0  # bell (adapter error) answers
        self.rejected = 0  # lines that are neither frames nor acknowledgements

    def feed(self, chunk: bytes) -> list[SlcanFrame]:
        buffer = self._buffer
        buffer += chunk
        out: list[SlcanFrame] = []
        start = 0
        while True:
            end = _line_end(buffer, start)
            if end < 0:
                break
            if buffer[end] == BELL:
                self.errors += 1
                if end > start:
                    self.rejected += 1  # a bell ends whatever came before it
            else:
                self._line(bytes(buffer[start:end]), out)
            start = end + 1
        del buffer[:start]
        if len(buffer) > MAX_LINE:
            self.rejected += 1
            buffer.clear()
        return out

    def _line(self, line: bytes, out: list[SlcanFrame]) -> None:
        if not line or line in (b"z", b"Z"):
            self.acks += 1
            return
        frame = decode_line(line)
        if frame is None:
            self.rejected += 1
            return
        self.frames += 1
        out.append(frame)


def _line_end(buffer: bytearray, start: int) -> int:
    """Index of the next ``\\r`` or bell at or after ``start``; -1 if none."""
    cr = buffer.find(TERMINATOR, start)
    bell = buffer.find(BELL, start)
    if bell < 0:
        return cr
    return bell if cr < 0 else min(cr, bell)
