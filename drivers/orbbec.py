"""Orbbec Gemini 335Lg depth on the robot, through the v2 Python SDK (optional extra ``orbbec``).

Only the v2 SDK has Python bindings for the 335Lg (GMSL2): PyPI package ``pyorbbecsdk2``, import
name ``pyorbbecsdk`` (the 1.x ``pyorbbecsdk`` package does not support it). It is imported when an
``OrbbecDepthSource`` is made, never at module import, so the rest of the runtime never needs it.

Frames: uint16 ``get_data()`` times ``get_depth_scale()`` is millimetres; we convert to metres,
0 stays "no return". The s49 unit is mounted rolled by pi; ``rotate_180`` turns the image upright
so it matches the emulator's camera model (row 0 = top, X right, Y down, Z forward). The
device's recommended post-processing filters that are enabled by default are applied in order.

Stamps are host ``time.monotonic_ns()`` when the frame set arrives (the SDK's own timestamps are
on the device clock); they lag exposure by the transport latency, which is not compensated.
"""
from __future__ import annotations

import logging
import threading
import time
from typing import Any

import numpy as np

from drivers.depth_source import DepthHealth, DepthSourceUnavailable, DepthTransform, LatestDepth

log = logging.getLogger(__name__)

PIP_PACKAGE = "pyorbbecsdk2"


def _sdk() -> Any:
    try:
        import pyorbbecsdk
    except ImportError as e:
        raise DepthSourceUnavailable(
            f"Orbbec depth needs the Orbbec v2 Python SDK: pip install {PIP_PACKAGE} "
            f"(or the extra: pip install 'guidewalk-kuavo[orbbec]'); import pyorbbecsdk failed: {e}") from None
    return pyorbbecsdk


def depth_to_metres(raw: np.ndarray, scale_mm: float, rotate_180: bool) -> np.ndarray:
    """(H, W) uint16 sensor units -> float32 metres (0 = no return), turned upright if mounted rolled by pi."""
    depth = raw.astype(np.float32) * np.float32(scale_mm * 1e-3)
    return np.ascontiguousarray(depth[::-1, ::-1]) if rotate_180 else depth


class OrbbecDepthSource:
    """A ``DepthSource`` on the real camera: frames are read, converted and transformed on its own thread."""

    def __init__(self, transform: DepthTransform, width: int = 1280, height: int = 800, fps: int = 30,
                 rotate_180: bool = True, filters: bool = True,
                 stale_ms: float = 300.0, timeout_ms: int = 100):
        self._sdk = _sdk()  # fail at construction: without the SDK this source cannot exist
        self.width, self.height, self.fps = width, height, fps
        self.rotate_180, self.use_filters, self.timeout_ms = rotate_180, filters, timeout_ms
        self._core = LatestDepth(transform, stale_ms)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._pipeline: Any = None
        self._filters: list[Any] = []
        self.counters = {"timeouts": 0, "errors": 0}

    def start(self) -> None:
        """Open the first camera and start streaming; raises DepthSourceUnavailable saying what is missing."""
        sdk = self._sdk
        if sdk.Context().query_devices().get_count() < 1:
            raise DepthSourceUnavailable("no Orbbec camera found: check the GMSL2 cable, the deserialiser "
                                         "(MAX9296A) driver and the camera's power")
        pipeline = sdk.Pipeline()
        try:
            profile = pipeline.get_stream_profile_list(sdk.OBSensorType.DEPTH_SENSOR).get_video_stream_profile(
                self.width, self.height, sdk.OBFormat.Y16, self.fps)
        except sdk.OBError as e:
            raise DepthSourceUnavailable(f"the camera offers no {self.width}x{self.height} Y16 depth at "
                                         f"{self.fps} fps ({e})") from None
        if self.use_filters:
            sensor = pipeline.get_device().get_sensor(sdk.OBSensorType.DEPTH_SENSOR)
            self._filters = [f for f in sensor.get_recommended_filters() if f.is_enabled()]
        config = sdk.Config()
        config.enable_stream(profile)
        pipeline.start(config)
        self._pipeline = pipeline
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="orbbec-depth", daemon=True)
        self._thread.start()
        log.info("Orbbec depth streaming %dx%d @ %d fps, filters: %s", self.width, self.height, self.fps,
                 ", ".join(f.get_name() for f in self._filters) or "none")

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        if self._pipeline is not None:
            self._pipeline.stop()
            self._pipeline = None

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                frames = self._pipeline.wait_for_frames(self.timeout_ms)
                frame = frames.get_depth_frame() if frames is not None else None
                if frame is None:
                    self.counters["timeouts"] += 1
                    continue
                stamp = time.monotonic_ns()
                for f in self._filters:
                    frame = f.process(frame)
                    if frame is None:
                        break
                    frame = frame.as_depth_frame()
                if frame is None:
                    continue
                raw = np.frombuffer(frame.get_data(), dtype=np.uint16).reshape(frame.get_height(), frame.get_width())
                self._core.offer(stamp, depth_to_metres(raw, frame.get_depth_scale(), self.rotate_180))
            except Exception:  # SDK errors (e.g. a link drop) are counted; health() goes stale
                self.counters["errors"] += 1
                if self.counters["errors"] == 1:
                    log.exception("Orbbec depth frame failed; further failures are only counted")
                self._stop.wait(0.05)

    def latest(self) -> tuple[int, np.ndarray] | None:
        return self._core.latest()

    def health(self) -> DepthHealth:
        return self._core.health(dict(self.counters))
