"""Single-producer shared-memory ring of fixed-size records.

Layout of the segment: a 64-byte header, a metadata block (JSON, written once
by the producer), a stamp per slot, then the records. The producer writes
record ``seq`` into slot ``seq % capacity``: it first sets the slot's stamp to
BUSY, copies the record, sets the stamp to ``seq`` and finally advances the
header's ``write_seq``. A reader copies a block of slots and accepts a record
only if its stamp equals the wanted sequence number before *and* after the
copy, so an overwritten or half-written record is reported lost, never
returned torn. The producer never waits for a reader.

Memory order relies on x86-64 TSO (stores are seen in program order); on
weakly ordered CPUs (aarch64) the stamp protocol needs fences: see
docs/decisions.md.
"""

from __future__ import annotations

import _posixshmem  # type: ignore[import-not-found]
import contextlib
import errno
import json
import os
from dataclasses import dataclass, field
from multiprocessing import resource_tracker, shared_memory
from typing import Any

import numpy as np

MAGIC = b"PCRING01"
HEADER_BYTES = 64
META_BYTES = 8192
BUSY = np.uint64(0xFFFF_FFFF_FFFF_FFFF)


class RingError(Exception):
    pass


PAGE_BYTES = 4096


def _reserve(shm: shared_memory.SharedMemory, total: int) -> None:
    """Allocate the segment's memory up front, so a full /dev/shm is a clear error here
    rather than a SIGBUS on some later tick's write."""
    fd = getattr(shm, "_fd", -1)
    if fd < 0:
        return
    try:
        os.posix_fallocate(fd, 0, total)
    except OSError as exc:
        if exc.errno in (errno.ENOSPC, errno.ENOMEM):
            raise RingError(f"telemetry ring needs {total / 2**20:.0f} MiB of shared memory (/dev/shm): "
                            f"{exc.strerror}; lower telemetry.capacity") from exc
        # a file system without fallocate: the pages are allocated on first touch instead


def pid_alive(pid: int) -> bool:
    """Whether a process (e.g. a ring's producer) still exists."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by someone else
        return True
    return True


def _untrack(shm: shared_memory.SharedMemory) -> None:
    """Python < 3.13 registers every attached segment with the resource tracker,
    which unlinks it when that process exits, destroying the producer's ring."""
    with contextlib.suppress(Exception):
        resource_tracker.unregister(shm._name, "shared_memory")  # type: ignore[attr-defined]


def _layout(capacity: int, dtype: np.dtype) -> tuple[int, int, int]:
    stamps_off = HEADER_BYTES + META_BYTES
    data_off = stamps_off + 8 * capacity
    data_off += (-data_off) % 64
    return stamps_off, data_off, data_off + capacity * dtype.itemsize


@dataclass
class ReadResult:
    """Records read in order, and the sequence numbers that could not be read."""

    records: np.ndarray
    lost: list[int] = field(default_factory=list)
    next_seq: int = 0


class _RingBase:
    def __init__(self, shm: shared_memory.SharedMemory, capacity: int, dtype: np.dtype) -> None:
        self._shm = shm
        self.capacity = capacity
        self.dtype = dtype
        buf = shm.buf
        assert buf is not None
        self._buf: memoryview = buf
        stamps_off, data_off, _ = _layout(capacity, dtype)
        self._header = np.ndarray((8,), dtype="<u8", buffer=buf, offset=0)
        self._stamps = np.ndarray((capacity,), dtype="<u8", buffer=buf, offset=stamps_off)
        self._data = np.ndarray((capacity,), dtype=dtype, buffer=buf, offset=data_off)

    @property
    def name(self) -> str:
        return self._shm.name

    @property
    def write_seq(self) -> int:
        """Number of records written so far (the next sequence number)."""
        return int(self._header[3])

    def metadata(self) -> dict[str, Any]:
        length = min(int(self._header[4]), META_BYTES)
        raw = bytes(self._buf[HEADER_BYTES:HEADER_BYTES + length])
        try:
            result = json.loads(raw.decode()) if raw else {}
        except ValueError as exc:  # UnicodeDecodeError and JSONDecodeError are ValueErrors
            raise RingError(f"ring '{self.name}' has corrupt metadata: {exc}") from None
        if not isinstance(result, dict):
            raise RingError(f"ring '{self.name}' has corrupt metadata: not a JSON object")
        return result


class RingWriter(_RingBase):
    """The single producer. Creates (and on close unlinks) the segment."""

    def __init__(self, name: str, dtype: np.dtype, capacity: int, metadata: dict[str, Any] | None = None) -> None:
        if capacity < 2:
            raise RingError("capacity must be at least 2")
        _, _, total = _layout(capacity, dtype)
        try:
            shm = shared_memory.SharedMemory(name=name, create=True, size=total)
        except FileExistsError:
            # left by a crashed run; its readers keep their mapping of the old segment
            with contextlib.suppress(FileNotFoundError):
                _posixshmem.shm_unlink("/" + name)
            shm = shared_memory.SharedMemory(name=name, create=True, size=total)
        # The producer owns the segment's lifetime and unlinks it itself; keeping it out
        # of the resource tracker stops trackers shared with reader children from
        # double-booking it. A segment left by a kill -9 is reclaimed by the next run.
        _untrack(shm)
        try:
            _reserve(shm, total)
        except BaseException:
            shm.close()
            with contextlib.suppress(FileNotFoundError):
                _posixshmem.shm_unlink("/" + name)
            raise
        super().__init__(shm, capacity, dtype)
        self._stamps[:] = BUSY
        # Touch every page of the records now: otherwise each new 4 KiB page faults (the
        # kernel allocates and zeroes it) inside a tick's publish, every 2-3 ticks for the
        # first pass over the ring (65 s at 1 kHz); measured: publish mean 2.3-6.2 -> 1.4 us,
        # p99.9 12-62 -> 4 us, for ~0.1 s at start-up for the default 100 MB ring.
        self._data.reshape(-1).view(np.uint8)[::PAGE_BYTES] = 0
        self._header[1] = capacity
        self._header[2] = dtype.itemsize
        self._header[3] = 0
        # the producer's own count: it never reads the shared header back, so another process
        # that writes the header (a reader's bug, a stray write) cannot make publish fail
        self._seq = 0
        self._header[5] = os.getpid()
        self.set_metadata(metadata or {})
        self._buf[0:8] = MAGIC
        self._closed = False

    def set_metadata(self, metadata: dict[str, Any]) -> None:
        raw = json.dumps(metadata).encode()
        if len(raw) > META_BYTES:
            raise RingError(f"ring metadata is {len(raw)} bytes, more than {META_BYTES}")
        self._buf[HEADER_BYTES:HEADER_BYTES + len(raw)] = raw
        self._header[4] = len(raw)

    @property
    def write_seq(self) -> int:
        return self._seq

    def publish(self, record: np.ndarray) -> int:
        """Append one record; returns its sequence number. Never blocks."""
        seq = self._seq
        slot = seq % self.capacity
        self._stamps[slot] = BUSY
        self._data[slot] = record
        self._stamps[slot] = seq
        self._seq = seq + 1
        self._header[3] = seq + 1
        return seq

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._header[6] = 1  # "producer closed" flag for readers
        del self._header, self._stamps, self._data, self._buf
        self._shm.close()
        name = self._shm._name  # type: ignore[attr-defined]
        with contextlib.suppress(FileNotFoundError):
            _posixshmem.shm_unlink(name)


def unlink_segment(name: str) -> None:
    """Remove a segment a dead producer left (no error if it is gone)."""
    with contextlib.suppress(FileNotFoundError):
        _posixshmem.shm_unlink("/" + name)


def segment_owner(name: str) -> int | None:
    """uid owning the POSIX shared-memory segment ``name`` (Linux: /dev/shm), if visible."""
    try:
        return os.stat(f"/dev/shm/{name}").st_uid
    except OSError:
        return None


class RingReader(_RingBase):
    """A reader in any process. Knows exactly which records it lost. Refuses a
    segment another user owns (it could feed a dashboard false data)."""

    def __init__(self, name: str, dtype: np.dtype) -> None:
        owner = segment_owner(name)
        if owner is not None and owner != os.getuid():
            raise RingError(f"telemetry ring '{name}' is owned by uid {owner}, not this user: refusing it")
        try:
            shm = shared_memory.SharedMemory(name=name, create=False)
        except FileNotFoundError as exc:
            raise RingError(f"no telemetry ring named '{name}' (is the control loop running?)") from exc
        except ValueError as exc:  # the producer has created the segment but not sized it yet
            raise RingError(f"telemetry ring '{name}' is still being created: {exc}") from exc
        # Python < 3.13 registers attached segments with the resource tracker,
        # which would unlink the producer's segment when this reader exits.
        _untrack(shm)  # the producer is untracked too, so this holds in its own process as well
        if bytes(shm.buf[0:8]) != MAGIC:  # type: ignore[index]
            shm.close()
            raise RingError(f"shared memory '{name}' is not a telemetry ring")
        header = np.ndarray((8,), dtype="<u8", buffer=shm.buf, offset=0)
        capacity, itemsize, meta_len = int(header[1]), int(header[2]), int(header[4])
        del header
        if itemsize != dtype.itemsize:
            shm.close()
            raise RingError(f"ring '{name}' holds {itemsize}-byte records, expected {dtype.itemsize}")
        # a header another process wrote must be a clear refusal, not a numpy error (or a
        # reader that maps past the segment)
        if not 2 <= capacity <= shm.size or _layout(capacity, dtype)[2] > shm.size or meta_len > META_BYTES:
            size = shm.size
            shm.close()
            raise RingError(f"ring '{name}' has a corrupt header (capacity {capacity}, metadata "
                            f"{meta_len} bytes, segment {size} bytes): refusing it")
        super().__init__(shm, capacity, dtype)

    @property
    def producer_closed(self) -> bool:
        return bool(self._header[6])

    @property
    def producer_pid(self) -> int:
        return int(self._header[5])

    @property
    def producer_alive(self) -> bool:
        return not self.producer_closed and pid_alive(self.producer_pid)

    def latest(self) -> np.ndarray | None:
        """The newest complete record, or None."""
        head = self.write_seq
        for seq in range(head - 1, max(head - 4, -1), -1):
            slot = seq % self.capacity
            if int(self._stamps[slot]) != seq:
                continue
            rec = self._data[slot].copy()
            if int(self._stamps[slot]) == seq:
                return rec
        return None

    def _head_plausible(self, head: int) -> bool:
        """The producer stamps a record before it moves the head: the slot of ``head - 1``
        holds that sequence number or a later one of the same slot. A head some other process
        wrote is not believed (it would report up to 2**64 records lost); the producer writes
        its own count again on its next publish."""
        stamp = int(self._stamps[(head - 1) % self.capacity])
        return stamp != int(BUSY) and stamp >= head - 1 and (stamp - (head - 1)) % self.capacity == 0

    def read(self, next_seq: int, max_records: int = 4096) -> ReadResult:
        """Records ``next_seq ...`` up to the head (at most ``max_records``)."""
        head = self.write_seq
        lost: list[int] = []
        if head > next_seq and not self._head_plausible(head):
            return ReadResult(np.empty(0, dtype=self.dtype), lost, next_seq)
        if head - next_seq > self.capacity:
            oldest = head - self.capacity
            lost.extend(range(next_seq, oldest))
            next_seq = oldest
        end = min(head, next_seq + max_records)
        if end <= next_seq:
            return ReadResult(np.empty(0, dtype=self.dtype), lost, next_seq)
        seqs = np.arange(next_seq, end, dtype=np.uint64)
        slots = (seqs % np.uint64(self.capacity)).astype(np.intp)
        before = self._stamps[slots].copy()
        data = self._data[slots].copy()
        after = self._stamps[slots]
        good = (before == seqs) & (after == seqs)
        if not good.all():
            lost.extend(int(s) for s in seqs[~good])
        return ReadResult(data[good], lost, end)

    def close(self) -> None:
        del self._header, self._stamps, self._data, self._buf
        self._shm.close()
