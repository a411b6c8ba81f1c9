"""Compiled SLCAN line scanner for the loop's receive path (numba, ``cache=True``, eager).

Why: the loop decodes every tick's SLCAN chunk (4 TPDO lines on the drives' bus, 3 frames
on the load cell's) in its own thread; a regular-expression match, ``int(.., 16)`` and
``a2b_hex`` per line cost ~14 us per chunk in place (docs/decisions/performance.md,
"Emulated HAL, compiled decode"). One compiled call scans the whole chunk instead.

Same rules as :meth:`hal.transports.slcan.SlcanParser.feed_standard` (the reference, kept
as the path without numba): a line ends at ``\\r`` or at a bell, whichever comes first; a
bell counts an error, and a rejected line if anything came before it; a line that is
exactly ``t`` + 3 hex digits (the first 0-7) + a DLC digit 0-8 + 2 x DLC hex digits is a
standard data frame; any other line (acks, remote / extended frames, garbage) is handed
back as a span for the general path, which counts it.
"""

from __future__ import annotations

import numpy as np
from numba import int64, njit, types, uint8

#: Bytes per decoded frame in ``out``: id high, id low, DLC, 8 data bytes.
RECORD = 11
_T, _CR, _BELL = 0x74, 0x0D, 0x07

_RESULT = types.UniTuple(int64, 5)
#: The chunk: a read-only view of the bytes read (np.frombuffer of ``bytes``).
_CHUNK = types.Array(uint8, 1, "C", readonly=True)


@njit(cache=True, nogil=True)
def _hex(c: int) -> int:
    if 0x30 <= c <= 0x39:
        return c - 0x30
    if 0x41 <= c <= 0x46:
        return c - 0x37
    if 0x61 <= c <= 0x66:
        return c - 0x57
    return -1


@njit(_RESULT(_CHUNK, uint8[::1], int64[::1]), cache=True, nogil=True)
def scan(buf: np.ndarray, out: np.ndarray, spans: np.ndarray) -> tuple[int, int, int, int, int]:
    """Scan ``buf``: standard data frames into ``out`` (``RECORD`` bytes each), the
    (start, end) of every other complete line into ``spans``. Returns (frames, consumed
    bytes, bells, bells that ended a non-empty line, other lines). ``out`` must hold
    ``len(buf) // 6 + 1`` records and ``spans`` ``2 * len(buf)`` entries (the caller's
    buffers are sized for the largest chunk)."""
    n = buf.shape[0]
    frames = 0
    others = 0
    bells = 0
    bell_rejects = 0
    start = 0
    i = 0
    while i < n:
        c = buf[i]
        if c != _CR and c != _BELL:
            i += 1
            continue
        end = i
        if c == _BELL:
            bells += 1
            if end > start:
                bell_rejects += 1
        else:
            length = end - start
            ok = False
            if length >= 5 and buf[start] == _T:
                first = buf[start + 1]
                dlc = buf[start + 4] - 0x30
                if 0x30 <= first <= 0x37 and 0 <= dlc <= 8 and length == 5 + 2 * dlc:
                    h1 = _hex(buf[start + 2])
                    h2 = _hex(buf[start + 3])
                    ok = h1 >= 0 and h2 >= 0
                    if ok:
                        base = frames * RECORD
                        out[base] = first - 0x30
                        out[base + 1] = h1 * 16 + h2
                        out[base + 2] = dlc
                        for k in range(dlc):
                            hi = _hex(buf[start + 5 + 2 * k])
                            lo = _hex(buf[start + 6 + 2 * k])
                            if hi < 0 or lo < 0:
                                ok = False
                                break
                            out[base + 3 + k] = hi * 16 + lo
                        if ok:
                            frames += 1
            if not ok:
                spans[2 * others] = start
                spans[2 * others + 1] = end
                others += 1
        start = end + 1
        i = end + 1
    return frames, start, bells, bell_rejects, others
