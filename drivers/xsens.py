"""Xsens MTi IMU over a serial port (the Kuavo's default IMU: MTData2 at up to 2 Mbaud).

Xbus framing: 0xFA (preamble), 0xFF (bus id), MID, LEN (0xFF = a 2-byte extended length follows),
payload, checksum such that BID + MID + LEN bytes + payload + checksum = 0 (mod 256). The MTData2
message (MID 0x36) carries data items: 2-byte data id, 1-byte size, big-endian values. Read here:
quaternion (0x2010, w x y z), rate of turn (0x8020, rad/s), acceleration (0x4020, m/s^2), sample time
fine (0x1060, 10 kHz ticks) and packet counter (0x1020). Only the float32 ENU encodings (id low nibble
0) are accepted; other encodings are counted as ``unsupported_format``, so a device configured
differently is reported, not misread.

Why hand-written: no Xsens reader is among our dependencies (the vendor SDK is C++; ROS drivers need
ROS), and the framing is small. The port is opened with termios (raw, 8N1, no flow control). The
reader thread resynchronises on the next preamble after any bad byte, so line noise costs one sample.
"""
from __future__ import annotations

import os
import struct
import termios
import threading
import time
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from drivers.wire import ImuMsg

PREAMBLE, BUS_ID, MID_MTDATA2 = 0xFA, 0xFF, 0x36
XDI_PACKET_COUNTER, XDI_SAMPLE_TIME_FINE = 0x1020, 0x1060
XDI_QUATERNION, XDI_ACCELERATION, XDI_RATE_OF_TURN = 0x2010, 0x4020, 0x8020
_FLOAT_ITEMS = {XDI_QUATERNION: 4, XDI_ACCELERATION: 3, XDI_RATE_OF_TURN: 3}
MAX_PAYLOAD = 2048


def checksum(body: bytes) -> int:
    """The byte that makes BID..payload..checksum sum to 0 mod 256 (``body`` = BID, MID, LEN.., payload)."""
    return (-sum(body)) & 0xFF


def frame(mid: int, payload: bytes) -> bytes:
    """An Xbus message (used by tests and emulators; the driver only reads)."""
    n = len(payload)
    length = bytes([n]) if n < 0xFF else bytes([0xFF]) + struct.pack(">H", n)
    body = bytes([BUS_ID, mid]) + length + payload
    return bytes([PREAMBLE]) + body + bytes([checksum(body)])


def mtdata2(quat=None, gyro=None, acc=None, sample_time_fine: int | None = None, counter: int | None = None) -> bytes:
    """An MTData2 payload with the given items (float32, ENU)."""
    out = b""
    if counter is not None:
        out += struct.pack(">HBH", XDI_PACKET_COUNTER, 2, counter & 0xFFFF)
    if sample_time_fine is not None:
        out += struct.pack(">HBI", XDI_SAMPLE_TIME_FINE, 4, sample_time_fine & 0xFFFFFFFF)
    for xdi, value in ((XDI_QUATERNION, quat), (XDI_ACCELERATION, acc), (XDI_RATE_OF_TURN, gyro)):
        if value is not None:
            out += struct.pack(">HB", xdi, 4 * len(value)) + struct.pack(f">{len(value)}f", *value)
    return out


@dataclass
class ImuSample:
    quat: np.ndarray | None = None
    gyro: np.ndarray | None = None
    acc: np.ndarray | None = None
    sample_time_fine: int | None = None
    counter: int | None = None


@dataclass
class XbusParser:
    """Byte stream -> Xbus messages, resynchronising on errors; counts every reject by reason."""

    counters: Counter = field(default_factory=Counter)
    _buf: bytearray = field(default_factory=bytearray)

    def feed(self, data: bytes) -> list[tuple[int, bytes]]:
        self._buf += data
        out = []
        buf = self._buf
        while True:
            start = buf.find(bytes([PREAMBLE, BUS_ID]))
            if start < 0:
                keep = 1 if buf[-1:] == bytes([PREAMBLE]) else 0
                if len(buf) - keep:
                    self.counters["skipped_bytes"] += len(buf) - keep
                del buf[:len(buf) - keep]
                break
            if start:
                self.counters["skipped_bytes"] += start
                del buf[:start]
            if len(buf) < 5:
                break
            n, head = buf[3], 4
            if n == 0xFF:
                if len(buf) < 7:
                    break
                n, head = struct.unpack_from(">H", buf, 4)[0], 6
            if n > MAX_PAYLOAD:
                self.counters["bad_length"] += 1
                del buf[:1]
                continue
            end = head + n + 1
            if len(buf) < end:
                break
            if sum(buf[1:end]) & 0xFF:
                self.counters["bad_checksum"] += 1
                del buf[:1]  # the real preamble may be inside: rescan from the next byte
                continue
            out.append((buf[2], bytes(buf[head:head + n])))
            self.counters["messages"] += 1
            del buf[:end]
        return out


def parse_mtdata2(payload: bytes, counters: Counter | None = None) -> ImuSample:
    """The items we read from one MTData2 payload; raises ValueError on a malformed item list."""
    s, i = ImuSample(), 0
    while i < len(payload):
        if i + 3 > len(payload):
            raise ValueError("truncated MTData2 item header")
        xdi, size = struct.unpack_from(">HB", payload, i)
        i += 3
        if i + size > len(payload):
            raise ValueError(f"MTData2 item 0x{xdi:04x} runs past the payload")
        base = xdi & 0xFFF0
        if base in _FLOAT_ITEMS:
            if xdi & 0x000F:
                if counters is not None:
                    counters["unsupported_format"] += 1
            elif size != 4 * _FLOAT_ITEMS[base]:
                raise ValueError(f"MTData2 item 0x{xdi:04x} has size {size}")
            else:
                v = np.array(struct.unpack_from(f">{size // 4}f", payload, i), dtype=np.float64)
                if base == XDI_QUATERNION:
                    s.quat = v
                elif base == XDI_ACCELERATION:
                    s.acc = v
                else:
                    s.gyro = v
        elif xdi == XDI_SAMPLE_TIME_FINE and size == 4:
            s.sample_time_fine = struct.unpack_from(">I", payload, i)[0]
        elif xdi == XDI_PACKET_COUNTER and size == 2:
            s.counter = struct.unpack_from(">H", payload, i)[0]
        i += size
    return s


_BAUD = {b: getattr(termios, f"B{b}") for b in (115200, 230400, 460800, 921600, 1000000, 2000000, 4000000)
         if hasattr(termios, f"B{b}")}


def open_serial(device: str, baud: int) -> int:
    """A raw 8N1 file descriptor on ``device`` at ``baud``; clear errors for a missing device or rate."""
    if baud not in _BAUD:
        raise ValueError(f"baud {baud} not supported here; choose from {sorted(_BAUD)}")
    try:
        fd = os.open(device, os.O_RDWR | os.O_NOCTTY)
    except OSError as e:
        raise OSError(f"cannot open the IMU serial port {device}: {e.strerror}") from None
    attrs = termios.tcgetattr(fd)
    iflag, oflag, cflag, lflag, _, _, cc = attrs
    iflag &= ~(termios.IGNBRK | termios.BRKINT | termios.PARMRK | termios.ISTRIP | termios.INLCR | termios.IGNCR
               | termios.ICRNL | termios.IXON | termios.IXOFF)
    oflag &= ~termios.OPOST
    lflag &= ~(termios.ECHO | termios.ECHONL | termios.ICANON | termios.ISIG | termios.IEXTEN)
    cflag = (cflag & ~(termios.CSIZE | termios.PARENB | termios.CSTOPB)) | termios.CS8 | termios.CREAD | termios.CLOCAL
    cc[termios.VMIN], cc[termios.VTIME] = 0, 1  # read returns after 0.1 s without data: the thread can stop
    termios.tcsetattr(fd, termios.TCSANOW, [iflag, oflag, cflag, lflag, _BAUD[baud], _BAUD[baud], cc])
    return fd


class XsensImu:
    """The runtime's IMU source: ``latest()`` -> (stamp_ns, received_ns, ImuMsg) like ``ZenohImu``.

    A sample needs all three of quaternion, rate of turn and acceleration; packets with fewer (the
    MTi sends items at their own rates) update the newest values and publish once all are known.
    The stamp is the host receive time (the device clock is reported in ``health()`` only)."""

    label = "xsens"

    def __init__(self, device: str, baud: int = 2000000):
        self.device, self.baud = device, baud
        self.parser = XbusParser()
        self.counters = self.parser.counters
        self._lock = threading.Lock()
        self._latest: tuple[int, int, ImuMsg] | None = None
        self._parts: dict[str, np.ndarray] = {}
        self._stop = threading.Event()
        self._fd: int | None = None
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        self._fd = open_serial(self.device, self.baud)
        self._thread = threading.Thread(target=self._run, name="xsens", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                data = os.read(self._fd, 4096)
            except OSError:
                self.counters["read_errors"] += 1
                time.sleep(0.01)
                continue
            if data:
                self.feed(data)

    def feed(self, data: bytes) -> None:
        """Bytes from the port (the reader thread calls this; tests may too)."""
        for mid, payload in self.parser.feed(data):
            if mid != MID_MTDATA2:
                self.counters["other_messages"] += 1
                continue
            try:
                s = parse_mtdata2(payload, self.counters)
            except ValueError:
                self.counters["bad_mtdata2"] += 1
                continue
            for name in ("quat", "gyro", "acc"):
                v = getattr(s, name)
                if v is not None:
                    self._parts[name] = v
            if len(self._parts) < 3:
                continue
            q, gyro, acc = self._parts["quat"], self._parts["gyro"], self._parts["acc"]
            if not (np.isfinite(q).all() and np.isfinite(gyro).all() and np.isfinite(acc).all()) \
                    or abs(np.linalg.norm(q) - 1.0) > 1e-2:
                self.counters["implausible"] += 1
                continue
            now = time.monotonic_ns()
            with self._lock:
                self._latest = (now, now, ImuMsg(gyro.copy(), acc.copy(), q.copy()))
            self.counters["samples"] += 1

    def latest(self) -> tuple[int, int, ImuMsg] | None:
        with self._lock:
            return self._latest

    def health(self) -> dict:
        return {"device": self.device, **dict(self.counters)}
