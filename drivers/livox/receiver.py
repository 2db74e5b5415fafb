"""Threaded UDP receiver for a Livox MID-360 (or its emulator): packets -> time-windowed frames.

Frames are assembled by point TIME into fixed windows ``[k * window_s, (k + 1) * window_s)``,
because frame_cnt carries nothing in the MID-360's non-repetitive scan mode. A window is complete
when a point of a later window arrives (or the stream goes quiet for ``idle_flush_s``); points of
an already delivered window are dropped and counted as ``late_points``. The very first frame
usually starts mid-window and is delivered as it is.

Points at exactly (0, 0, 0) are the sensor's "no return" records and are dropped by default.

Every datagram is counted: valid ones as ``packets`` (points) or ``imu_packets``; malformed ones
as ``bad_crc``, ``short`` or ``bad_other`` (each reason is logged once). Nothing a datagram
contains can raise out of the receive threads. One thread per socket, plain blocking sockets.
"""
from __future__ import annotations

import logging
import math
import socket
import struct
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Callable, Generic, TypeVar

import numpy as np

from drivers.livox.codec import G, ImuPacket, LivoxDecodeError, PointPacket, decode

log = logging.getLogger(__name__)

DEFAULT_RCVBUF = 4 * 1024 * 1024  # ~1.4 s of full-rate points; Linux caps it at net.core.rmem_max
_POLL_S = 0.05  # socket timeout: how quickly stop() and idle flushes are noticed
_MAX_DATAGRAM = 65535
COUNTER_KEYS = ("datagrams", "packets", "imu_packets", "points", "bad_crc", "short", "bad_other", "gaps",
                "reordered", "late_points", "resets", "frames", "dropped_frames", "dropped_imu", "callback_errors")


@dataclass(frozen=True)
class LidarFrame:
    """One time window of points in the sensor frame."""

    points: np.ndarray  # (N, 3) float64, metres
    times: np.ndarray  # (N,) float64, seconds on the sensor clock, ascending
    reflectivity: np.ndarray  # (N,) uint8
    tag: np.ndarray  # (N,) uint8
    t_start: float  # window start, s (inclusive)
    t_end: float  # window end, s (exclusive)


@dataclass(frozen=True)
class LidarImuSample:
    t: float  # seconds on the sensor clock
    gyro: np.ndarray  # (3,) rad/s, sensor frame
    acc: np.ndarray  # (3,) m/s^2 (specific force), sensor frame


class FrameAssembler:
    """Cuts a stream of timed points into fixed time windows; pure, no I/O."""

    def __init__(self, window_s: float = 0.1, reset_s: float = 1.0) -> None:
        self.window_s = window_s
        self._reset_windows = max(1, math.ceil(reset_s / window_s))  # a jump back this far is a clock reset
        self._k: int | None = None
        self._chunks: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []
        self.late_points = 0
        self.resets = 0

    @property
    def pending(self) -> bool:
        return bool(self._chunks)

    def add(self, xyz: np.ndarray, times: np.ndarray, refl: np.ndarray, tag: np.ndarray) -> list[LidarFrame]:
        """Add points; returns the frames this completes (oldest first)."""
        if len(times) == 0:
            return []
        k = np.floor(times / self.window_s).astype(np.int64)
        lo, hi = int(k.min()), int(k.max())
        if lo == hi == self._k:  # the common case: the whole packet falls in the open window
            self._chunks.append((xyz, times, refl, tag))
            return []
        done: list[LidarFrame] = []
        if self._k is None:
            self._k = lo
        elif lo < self._k - self._reset_windows:
            self.resets += 1
            done += self._close_window()
            self._k = lo
        late = k < self._k
        if late.any():
            self.late_points += int(late.sum())
            keep = ~late
            xyz, times, refl, tag, k = xyz[keep], times[keep], refl[keep], tag[keep], k[keep]
        for kk in np.unique(k):  # ascending; a packet rarely spans more than two windows
            if kk > self._k:
                done += self._close_window()
                self._k = int(kk)
            sel = k == kk
            self._chunks.append((xyz[sel], times[sel], refl[sel], tag[sel]))
        return done

    def flush(self) -> LidarFrame | None:
        """Close the current window now (the stream went quiet)."""
        frames = self._close_window()
        if self._k is not None:
            self._k += 1
        return frames[0] if frames else None

    def _close_window(self) -> list[LidarFrame]:
        if not self._chunks:
            return []
        xyz, times, refl, tag = (np.concatenate(parts) for parts in zip(*self._chunks))
        self._chunks = []
        if len(times) > 1 and (np.diff(times) < 0).any():  # reordered packets
            order = np.argsort(times, kind="stable")
            xyz, times, refl, tag = xyz[order], times[order], refl[order], tag[order]
        t0 = self._k * self.window_s
        return [LidarFrame(xyz, times, refl, tag, t0, t0 + self.window_s)]


T = TypeVar("T")


class _LatestQueue(Generic[T]):
    """Bounded queue keeping the newest items; the oldest is dropped when full."""

    def __init__(self, maxlen: int) -> None:
        self._items: deque[T] = deque()
        self._maxlen = maxlen
        self._cond = threading.Condition()

    def put(self, item: T) -> bool:
        """Returns True when an old item had to be dropped."""
        with self._cond:
            dropped = len(self._items) >= self._maxlen
            if dropped:
                self._items.popleft()
            self._items.append(item)
            self._cond.notify()
            return dropped

    def get(self, timeout: float | None) -> T | None:
        with self._cond:
            if not self._cond.wait_for(lambda: self._items, timeout):
                return None
            return self._items.popleft()


def _open_socket(host: str, port: int, rcvbuf: int, multicast_group: str | None) -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
    got = sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF) // 2  # Linux reports double
    if got < rcvbuf:
        log.warning("SO_RCVBUF %d < requested %d; raise net.core.rmem_max", got, rcvbuf)
    if multicast_group is None:
        sock.bind((host, port))
    else:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind((multicast_group, port))
        mreq = struct.pack("4s4s", socket.inet_aton(multicast_group), socket.inet_aton(host))
        sock.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, mreq)
    sock.settimeout(_POLL_S)
    return sock


class LivoxReceiver:
    """Receives MID-360 point and IMU streams on their own threads.

    Frames go to ``on_frame`` and/or a bounded queue (``get_frame``); IMU samples to ``on_imu``
    and/or ``get_imu``. A stream with a callback gets no queue unless one is sized explicitly, so
    ``dropped_frames``/``dropped_imu`` count only what a queue reader really missed. Callbacks run
    on the receive threads: keep them short. Use port 0 to let
    the OS choose (see ``point_address``). ``multicast_group`` (off by default) joins that group on
    the interface ``host``; a real MID-360 unicasting to this host needs ``host`` = the host's IP.
    """

    def __init__(self, host: str = "127.0.0.1", point_port: int = 56301, imu_port: int | None = 56401,
                 window_s: float = 0.1, *, on_frame: Callable[[LidarFrame], None] | None = None,
                 on_imu: Callable[[LidarImuSample], None] | None = None, frame_queue: int | None = None,
                 imu_queue: int | None = None, multicast_group: str | None = None, rcvbuf: int = DEFAULT_RCVBUF,
                 drop_empty: bool = True, idle_flush_s: float = 0.25) -> None:
        self._on_frame, self._on_imu = on_frame, on_imu
        frame_queue = (0 if on_frame else 4) if frame_queue is None else frame_queue
        imu_queue = (0 if on_imu else 400) if imu_queue is None else imu_queue
        self._frames: _LatestQueue[LidarFrame] | None = _LatestQueue(frame_queue) if frame_queue > 0 else None
        self._imu: _LatestQueue[LidarImuSample] | None = _LatestQueue(imu_queue) if imu_queue > 0 else None
        self._drop_empty, self._idle_flush_s = drop_empty, idle_flush_s
        self._assembler = FrameAssembler(window_s)
        self._point_counts = dict.fromkeys(COUNTER_KEYS, 0)  # written by the point thread only
        self._imu_counts = dict.fromkeys(COUNTER_KEYS, 0)  # written by the IMU thread only
        self._logged: set[str] = set()
        self._stop = threading.Event()
        self._last_udp_cnt: int | None = None
        self._last_timestamp_ns: int | None = None
        self._sockets = [_open_socket(host, point_port, rcvbuf, multicast_group)]
        if imu_port is not None:
            try:
                self._sockets.append(_open_socket(host, imu_port, rcvbuf, multicast_group))
            except OSError:
                self._sockets[0].close()
                raise
        self._threads = [threading.Thread(target=self._run, args=(self._sockets[0], self._on_point_datagram,
                                                                  self._point_counts, self._idle_points),
                                          name="livox-points", daemon=True)]
        if imu_port is not None:
            self._threads.append(threading.Thread(target=self._run, args=(self._sockets[1], self._on_imu_datagram,
                                                                          self._imu_counts, None),
                                                  name="livox-imu", daemon=True))

    # --- lifecycle ---------------------------------------------------------------------------
    def start(self) -> "LivoxReceiver":
        for t in self._threads:
            t.start()
        return self

    def stop(self) -> None:
        """Stop the threads (within ~50 ms) and close the sockets; a partial frame is discarded."""
        self._stop.set()
        for t in self._threads:
            if t.is_alive():
                t.join()
        for s in self._sockets:
            s.close()

    def __enter__(self) -> "LivoxReceiver":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def running(self) -> bool:
        """True while every receive thread is alive."""
        return all(t.is_alive() for t in self._threads)

    # --- outputs -----------------------------------------------------------------------------
    @property
    def point_address(self) -> tuple[str, int]:
        return self._sockets[0].getsockname()

    @property
    def imu_address(self) -> tuple[str, int] | None:
        return self._sockets[1].getsockname() if len(self._sockets) > 1 else None

    @property
    def counters(self) -> dict[str, int]:
        """A snapshot of all counters (see ``COUNTER_KEYS``)."""
        a, b = dict(self._point_counts), dict(self._imu_counts)
        return {k: a[k] + b[k] for k in COUNTER_KEYS}

    def get_frame(self, timeout: float | None = None) -> LidarFrame | None:
        return self._frames.get(timeout) if self._frames is not None else None

    def get_imu(self, timeout: float | None = None) -> LidarImuSample | None:
        return self._imu.get(timeout) if self._imu is not None else None

    # --- receive threads ---------------------------------------------------------------------
    def _run(self, sock: socket.socket, handle: Callable[[bytes, dict[str, int]], None], counts: dict[str, int],
             on_idle: Callable[[float], None] | None) -> None:
        last_rx = time.monotonic()
        while not self._stop.is_set():
            try:
                data = sock.recv(_MAX_DATAGRAM)
            except socket.timeout:
                if on_idle is not None:
                    on_idle(time.monotonic() - last_rx)
                continue
            except OSError as e:
                self._log_once("socket", f"recv failed: {e}")
                time.sleep(_POLL_S)
                continue
            last_rx = time.monotonic()
            counts["datagrams"] += 1
            try:
                handle(data, counts)
            except LivoxDecodeError as e:
                key = e.reason if e.reason in ("bad_crc", "short") else "bad_other"
                counts[key] += 1
                self._log_once(e.reason, f"dropped datagram: {e}")
            except Exception:  # noqa: BLE001 - a datagram must never kill the thread
                counts["bad_other"] += 1
                if "internal" not in self._logged:
                    self._logged.add("internal")
                    log.exception("unexpected error handling a Livox datagram")

    def _on_point_datagram(self, data: bytes, counts: dict[str, int]) -> None:
        pkt = decode(data)
        if not isinstance(pkt, PointPacket):
            raise LivoxDecodeError("wrong_stream", "IMU packet on the point port")
        h = pkt.header
        counts["packets"] += 1
        counts["points"] += h.dot_num
        if self._last_udp_cnt is not None and h.udp_cnt not in ((self._last_udp_cnt + 1) & 0xFFFF, 0):
            counts["gaps"] += 1
        if self._last_timestamp_ns is not None and h.timestamp_ns < self._last_timestamp_ns:
            counts["reordered"] += 1
        self._last_udp_cnt, self._last_timestamp_ns = h.udp_cnt, h.timestamp_ns
        xyz, times, refl, tag = pkt.xyz, pkt.point_times(), pkt.reflectivity, pkt.tag
        if self._drop_empty:
            keep = xyz.any(axis=1)
            if not keep.all():
                xyz, times, refl, tag = xyz[keep], times[keep], refl[keep], tag[keep]
        frames = self._assembler.add(xyz, times, refl, tag)
        counts["late_points"], counts["resets"] = self._assembler.late_points, self._assembler.resets
        for frame in frames:
            self._deliver_frame(frame, counts)

    def _idle_points(self, idle_s: float) -> None:
        if idle_s >= self._idle_flush_s and self._assembler.pending:
            frame = self._assembler.flush()
            if frame is not None:
                self._deliver_frame(frame, self._point_counts)

    def _deliver_frame(self, frame: LidarFrame, counts: dict[str, int]) -> None:
        counts["frames"] += 1
        self._call(self._on_frame, frame, counts)
        if self._frames is not None and self._frames.put(frame):
            counts["dropped_frames"] += 1

    def _on_imu_datagram(self, data: bytes, counts: dict[str, int]) -> None:
        pkt = decode(data)
        if not isinstance(pkt, ImuPacket):
            raise LivoxDecodeError("wrong_stream", "point packet on the IMU port")
        counts["imu_packets"] += 1
        sample = LidarImuSample(pkt.header.timestamp_ns * 1e-9, pkt.gyro, pkt.acc_g * G)
        self._call(self._on_imu, sample, counts)
        if self._imu is not None and self._imu.put(sample):
            counts["dropped_imu"] += 1

    def _call(self, callback: Callable[[T], None] | None, item: T, counts: dict[str, int]) -> None:
        if callback is None:
            return
        try:
            callback(item)
        except Exception:  # noqa: BLE001 - a user callback must not kill the receive thread
            counts["callback_errors"] += 1
            if "callback" not in self._logged:
                self._logged.add("callback")
                log.exception("Livox receiver callback raised")

    def _log_once(self, reason: str, message: str) -> None:
        if reason not in self._logged:
            self._logged.add(reason)
            log.warning("livox: %s (further '%s' events are only counted)", message, reason)
