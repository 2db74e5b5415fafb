"""XCDR1 little-endian packing for the hardware node's fixed-shape messages, by hand.

cyclonedds' Python serialiser walks a generic type machine: ~40 us for a 28-joint JointState and
~20 us for an ImuData, which at the node's 1 kHz (two topics) is most of a millisecond of Python.
These layouts are plain (32-bit header, sequences of doubles or octets, fixed double arrays, a
string), so they pack with ``struct`` in a few microseconds. The messages' ``serialize`` uses this
for the default encoding (XCDR1, little endian) and cyclonedds' own serialiser otherwise; the test
suite checks that both give the same bytes.

XCDR1 rules used: every primitive aligned to its size (8 at most) from the start of the body, a
sequence is a uint32 count then its elements, a string a uint32 length (with the NUL) then bytes.
"""
from __future__ import annotations

import struct

ENCAPSULATION_CDR_LE = b"\x00\x01\x00\x00"


class CdrWriter:
    """Appends XCDR1 little-endian fields to one buffer, aligned from the body's start."""

    __slots__ = ("buf",)

    def __init__(self) -> None:
        self.buf = bytearray(ENCAPSULATION_CDR_LE)

    def _align(self, n: int) -> None:
        pad = (-(len(self.buf) - 4)) % n
        if pad:
            self.buf += b"\x00" * pad

    def header(self, sec: int, nanosec: int) -> "CdrWriter":
        self.buf += struct.pack("<iI", sec, nanosec)  # the body starts aligned: no padding before it
        return self

    def u32(self, value: int) -> "CdrWriter":
        self._align(4)
        self.buf += struct.pack("<I", value)
        return self

    def doubles(self, values, count: bool = True) -> "CdrWriter":
        """A ``sequence<double>`` (``count``) or a ``double[N]``."""
        n = len(values)
        if count:
            self.u32(n)
        if n:
            self._align(8)
            self.buf += struct.pack(f"<{n}d", *values)
        return self

    def octets(self, values) -> "CdrWriter":
        self.u32(len(values))
        self.buf += bytes(values)
        return self

    def string(self, text: str) -> "CdrWriter":
        data = text.encode("utf-8") + b"\x00"
        self.u32(len(data))
        self.buf += data
        return self

    def boolean(self, value: bool) -> "CdrWriter":
        self.buf += b"\x01" if value else b"\x00"
        return self

    def done(self) -> bytes:
        return bytes(self.buf)
