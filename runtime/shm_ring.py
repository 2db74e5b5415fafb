"""A one-writer, one-reader ring of byte records in shared memory, for handing records to another process.

The control thread writes each tick's record here and the flight recorder's own process reads it
(``runtime.recorder_process``), so no encoding, compression or disk I/O of the recording runs in the
runtime's process, and no thread there wakes to do it.

Hand-written because the writer must never block, never wait for the reader and never take a lock the
reader's process can hold (a preempted reader holding a process-shared mutex would stall the control
thread: ``faster-fifo`` and ``multiprocessing.Queue`` lock, the latter through a feeder thread that
takes the GIL), and iceoryx2's Python binding carries only fixed ``ctypes`` layouts. A full ring
refuses the record (the caller counts it): the reader is never overtaken, so a slot is rewritten only
after the reader released it.

Layout: a 64-byte header (``write_seq``, ``read_seq``, slot count, slot size; each u64), then
``slots`` slots of ``slot_bytes``: [payload length u32][crc32 u32][payload]. The writer fills a slot,
then advances ``write_seq``; the reader copies the slots below it, then advances ``read_seq``. The
crc32 makes this safe without memory barriers (Python has none): a slot whose payload the reader does
not see whole yet fails its check and is read again on the next poll.
"""
from __future__ import annotations

import mmap
import os
import struct
import time
import zlib
from pathlib import Path

_HEADER = struct.Struct("<QQQQ")  # write_seq, read_seq, slots, slot_bytes
_HEADER_BYTES = 64
_SLOT_HEAD = struct.Struct("<II")  # length, crc32
_SEQ = struct.Struct("<Q")
_TORN_GRACE_S = 1.0  # a slot still torn after this long is corrupt: skipped and counted


class RingError(RuntimeError):
    """The ring's file is missing, too small or not a ring."""


class ShmRing:
    """Open with :meth:`create` (the writer's side) or :meth:`attach` (the reader's)."""

    def __init__(self, path: Path, mm: mmap.mmap, slots: int, slot_bytes: int):
        self.path, self._mm, self.slots, self.slot_bytes = path, mm, slots, slot_bytes
        self.capacity = slot_bytes - _SLOT_HEAD.size  # the largest record
        self._torn_since: float | None = None
        self.corrupt = 0  # slots the reader skipped (torn for longer than the grace)

    @classmethod
    def create(cls, path: str | Path, slots: int = 512, slot_bytes: int = 16384) -> "ShmRing":
        if not (2 <= slots <= 1 << 16 and 64 <= slot_bytes <= 1 << 22):
            raise ValueError(f"ring of {slots} slots of {slot_bytes} bytes is out of range")
        path = Path(path)
        size = _HEADER_BYTES + slots * slot_bytes
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_TRUNC, 0o600)
        try:
            os.ftruncate(fd, size)
            mm = mmap.mmap(fd, size)
        finally:
            os.close(fd)
        _HEADER.pack_into(mm, 0, 0, 0, slots, slot_bytes)
        return cls(path, mm, slots, slot_bytes)

    @classmethod
    def attach(cls, path: str | Path) -> "ShmRing":
        path = Path(path)
        try:
            fd = os.open(path, os.O_RDWR)
        except OSError as e:
            raise RingError(f"{path}: {e.strerror}") from None
        try:
            size = os.fstat(fd).st_size
            if size < _HEADER_BYTES:
                raise RingError(f"{path}: {size} bytes is not a ring")
            mm = mmap.mmap(fd, size)
        finally:
            os.close(fd)
        _, _, slots, slot_bytes = _HEADER.unpack_from(mm, 0)
        if not (2 <= slots <= 1 << 16 and 64 <= slot_bytes <= 1 << 22) or size != _HEADER_BYTES + slots * slot_bytes:
            mm.close()
            raise RingError(f"{path}: header says {slots} slots of {slot_bytes} bytes in a {size}-byte file")
        return cls(path, mm, slots, slot_bytes)

    def _seqs(self) -> tuple[int, int]:
        w, r, _, _ = _HEADER.unpack_from(self._mm, 0)
        return w, r

    def write(self, payload: bytes) -> bool:
        """Append one record; False (nothing written) when it is larger than a slot or the ring is full.
        Never blocks. One writer at a time: the caller serialises its threads."""
        n = len(payload)
        if n > self.capacity:
            return False
        w, r = self._seqs()
        if w - r >= self.slots:
            return False
        off = _HEADER_BYTES + (w % self.slots) * self.slot_bytes
        self._mm[off + _SLOT_HEAD.size:off + _SLOT_HEAD.size + n] = payload
        _SLOT_HEAD.pack_into(self._mm, off, n, zlib.crc32(payload))
        _SEQ.pack_into(self._mm, 0, w + 1)
        return True

    def read(self, limit: int | None = None) -> list[bytes]:
        """Every whole record written since the last read (at most ``limit``), oldest first; releases
        their slots to the writer."""
        w, r = self._seqs()
        out: list[bytes] = []
        while r < w and (limit is None or len(out) < limit):
            off = _HEADER_BYTES + (r % self.slots) * self.slot_bytes
            n, crc = _SLOT_HEAD.unpack_from(self._mm, off)
            payload = bytes(self._mm[off + _SLOT_HEAD.size:off + _SLOT_HEAD.size + min(n, self.capacity)])
            if n > self.capacity or zlib.crc32(payload) != crc:  # not visible whole yet, or corrupt
                now = time.monotonic()
                self._torn_since = self._torn_since or now
                if now - self._torn_since < _TORN_GRACE_S:
                    break
                self.corrupt += 1
            else:
                out.append(payload)
            self._torn_since = None
            r += 1
        _SEQ.pack_into(self._mm, 8, r)
        return out

    @property
    def pending(self) -> int:
        """Records written and not yet read."""
        w, r = self._seqs()
        return w - r

    def close(self) -> None:
        try:
            self._mm.close()
        except (BufferError, ValueError):
            pass

    def unlink(self) -> None:
        self.path.unlink(missing_ok=True)


def ring_dir() -> Path:
    """Memory-backed when the system has it (/dev/shm), so the ring never touches a disk."""
    shm = Path("/dev/shm")
    return shm if shm.is_dir() and os.access(shm, os.W_OK) else Path(os.environ.get("TMPDIR", "/tmp"))
