"""The depth-source interface the runtime reads, and its zenoh backend (the emulator or a robot bridge).

Every source ends the same way: the latest (18, 32) float32 depth observation after the shared
``perception.depth.DepthTransform`` and the frame's capture stamp. Decoding and the transform run
on the source's own thread, so ``latest()`` is one locked read in the control tick. Sources keep
only the newest frame: a frame that arrives while the previous one is still being transformed
replaces it (counted as ``dropped``), since a late depth image is worth nothing to the policy.

Freshness in ``health()`` is judged by local receipt time, so it also works when stamps are on
another clock (a lockstep emulator stamps simulated time).
"""
from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from typing import Callable, Protocol

import numpy as np
import zenoh

from drivers import wire
from drivers.zenoh_link import Keys

DepthTransform = Callable[[np.ndarray], np.ndarray]  # metres (H, W) -> the policy's depth (18, 32); perception's


class DepthSourceUnavailable(RuntimeError):
    """The source cannot run here (SDK missing, no camera); the message says what to do."""


@dataclass
class DepthHealth:
    ok: bool
    reason: str = ""
    counters: dict[str, int] = field(default_factory=dict)
    last_stamp_ns: int = 0  # capture stamp of the latest observation (0 before the first)


class DepthSource(Protocol):
    def start(self) -> None: ...

    def stop(self) -> None: ...

    def latest(self) -> tuple[int, np.ndarray] | None:
        """(capture stamp ns, (18, 32) float32 observation) of the newest frame, or None before any."""

    def health(self) -> DepthHealth: ...


class LatestDepth:
    """Transform-and-keep-latest core shared by the sources (thread-safe)."""

    def __init__(self, transform: DepthTransform, stale_ms: float):
        self.transform, self.stale_ms = transform, stale_ms
        self._lock = threading.Lock()
        self._latest: tuple[int, np.ndarray] | None = None
        self._received_ns = 0
        self.frames = 0
        self.bad_frames = 0  # decoded fine but unusable (e.g. smaller than the observation)

    def offer(self, stamp_ns: int, depth_m: np.ndarray) -> None:
        try:
            obs = np.asarray(self.transform(depth_m), dtype=np.float32)
        except ValueError:
            with self._lock:
                self.bad_frames += 1
            return
        with self._lock:
            self._latest = (stamp_ns, obs)
            self._received_ns = time.monotonic_ns()
            self.frames += 1

    def latest(self) -> tuple[int, np.ndarray] | None:
        with self._lock:
            return self._latest

    def health(self, counters: dict[str, int]) -> DepthHealth:
        with self._lock:
            latest, received, frames, bad = self._latest, self._received_ns, self.frames, self.bad_frames
        counters = {"frames": frames, "bad_frames": bad, **counters}
        if latest is None:
            return DepthHealth(False, "no depth frame yet", counters)
        age_ms = (time.monotonic_ns() - received) / 1e6
        if age_ms > self.stale_ms:
            return DepthHealth(False, f"depth stale: last frame {age_ms:.0f} ms ago", counters, latest[0])
        return DepthHealth(True, "", counters, latest[0])


class ZenohDepthSource:
    """Subscribes to the DEPTH topic into a one-slot ring; this source's thread waits in the ring's ``recv()``
    (which releases the GIL) and runs the strict decode and the transform.

    Why not a subscriber callback: it would run Python on zenoh's I/O thread, which then holds the GIL
    off the control thread's CPU, where other work can preempt it (docs/realtime.md). The ring keeps the
    newest frame only; the frames it skipped show as gaps in the wire sequence numbers (``dropped``).
    """

    def __init__(self, session: zenoh.Session, keys: Keys, transform: DepthTransform,
                 stale_ms: float = 300.0):
        self.session, self.keys = session, keys
        self._core = LatestDepth(transform, stale_ms)
        self._decoder = wire.Decoder("depth", wire.MsgType.DEPTH)
        self._last_seq: int | None = None
        self._dropped = 0
        self._sub: zenoh.Subscriber | None = None
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        self._sub = self.session.declare_subscriber(self.keys.depth, zenoh.handlers.RingChannel(1))
        self._thread = threading.Thread(target=self._run, args=(self._sub,), name="depth-source", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        if self._sub is not None:
            self._sub.undeclare()  # closes the ring: the thread's recv() raises and it returns
            self._sub = None
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None

    def _run(self, sub: zenoh.Subscriber) -> None:
        while True:
            try:
                sample = sub.handler.recv()
            except zenoh.ZError:  # undeclared: the source is stopping
                return
            out = self._decoder(sample.payload.to_bytes())
            if out is None:
                continue
            header, msg = out
            self._count_gap(header.seq)
            self._core.offer(header.stamp_ns, msg.depth_m)

    def _count_gap(self, seq: int) -> None:
        """Frames the ring replaced (or the network lost) between two decoded ones; a restarted sender's
        smaller sequence number counts as none."""
        if self._last_seq is not None:
            gap = (seq - self._last_seq - 1) & 0xFFFFFFFF
            if gap < 1 << 31:
                self._dropped += gap
        self._last_seq = seq

    def latest(self) -> tuple[int, np.ndarray] | None:
        return self._core.latest()

    def health(self) -> DepthHealth:
        return self._core.health({"decoded": self._decoder.accepted,
                                  "rejected": sum(self._decoder.rejected.values()), "dropped": self._dropped})

    @property
    def rejected(self) -> dict[str, int]:
        """Malformed messages per reason (wire.WireError reasons)."""
        return dict(self._decoder.rejected)
