"""Emulated Orbbec Gemini 335Lg: metric depth of the head camera from MuJoCo, published at 30 Hz.

Geometry: the MJCF camera ``depth_camera`` (``sim_hw.mjcf``) sits on the head pitch link, upright
(the s49 unit's roll by pi is undone by the real driver), looking along the mount's x axis. Images
are row 0 = top, column 0 = left, i.e. the Orbbec convention X right, Y down, Z forward. Depth is
metres along the optical axis (Z), not along the ray, like the real sensor's; 0 = no return.

Rendering: ``mujoco.Renderer`` with depth rendering (GL backend from MUJOCO_GL, see
``sim_hw.__init__``). MuJoCo >= 3 already linearises the reverse-Z depth buffer into metric Z
depth (verified: a wall 2.83 m ahead of a camera pitched 25 deg down reads 3.120 m on the optical
axis = 2.83 / cos 25 deg). Background reads as the far plane (hundreds of metres); everything
outside [min_range_m, max_range_m] becomes 0, as the sensor returns nothing there. Geometry nearer
than MuJoCo's near plane (0.01 * extent, ~0.1 m) is clipped away rather than read as 0.

Only world geoms (group 0) are drawn. The camera sits on the front of the head, so the real head
is never in view; our head collision sphere encloses the camera and the arm/torso capsules are
crude and oversized, so drawing robot groups would add occlusions the real camera does not have.
A hand raised in front of the real camera would be seen; that case is given up.

When no GL backend works (Renderer construction fails), ``mj_multiRay`` casts one ray per pixel
of a reduced grid (default 160 x 90) with the same intrinsics; one log line says so. Each process
tries GL once (MUJOCO_GL is read once per process).

Threading: a frame takes 4-125 ms on a CPU GL (see DEFAULT_RESOLUTION), far beyond the 1 ms
physics tick. Rendered on the emulator's physics thread (measured, 320x180, course scene) every
frame stalls the 1 kHz loop by the frame's time: 4-6x the baseline's late ticks and 27-37 ms
worst lateness. ``DepthCameraThread`` renders on its own thread from state snapshots (qpos,
qvel, time) into a private MjData + mj_forward (0.09 ms): the MjModel is only read, so sharing
it is safe; MuJoCo's bindings drop the GIL inside mjr_render / mj_multiRay; the physics thread
only copies two small vectors per frame. At 320x180 that kept 28-30 Hz with real-time factor
1.00. ``maybe_capture`` is the synchronous form (lockstep tools, tests).

The GIL claim does not fully hold on CPU GL (measured, 2 cores): a thread stepping MuJoCo beside a
thread rendering 320x180 frames saw 163 gaps over 2 ms in 3 s, up to 11 ms each, and creating the
renderer stalled the emulator's paced physics thread for 250-430 ms at every start (a resync:
simulated time lost to wall time, in every HIL run). The thread therefore renders in a child process
by default (``DepthCameraConfig.isolation``): it sends the snapshot down a pipe and waits for the
frame there, which holds nothing the physics thread needs (``bench/sim_hw.py`` compares the two).
"""
from __future__ import annotations

import logging
import math
import os
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from typing import Callable, Literal, NamedTuple

import mujoco
import numpy as np
import zenoh

from drivers import wire
from drivers.zenoh_link import Keys

log = logging.getLogger(__name__)

Backend = Literal["auto", "render", "raycast"]
# Median frame time on CPU GL (Mesa llvmpipe, osmesa or egl alike; 2 cores shared with a training
# run): 320x180 6-28 ms, 640x360 14-65 ms, native 1280x720 41-125 ms. In the running emulator only
# 320x180 held 30 Hz (28-30 Hz; 640x360 10-24 Hz, 1280x720 4-6 Hz). With a GPU (MUJOCO_GL=egl
# on NVIDIA) choose the native size; that was not measured here.
DEFAULT_RESOLUTION = (320, 180)
_TICK_SLACK_S = 1e-6
_gl_error: str | None = None  # why this process's GL backend failed, once known


@dataclass(frozen=True)
class DepthCameraConfig:
    width: int = DEFAULT_RESOLUTION[0]
    height: int = DEFAULT_RESOLUTION[1]
    rate_hz: float = 30.0
    min_range_m: float = 0.17  # 335L minimum range (spec sheet, unverified)
    max_range_m: float = 10.0  # the SDK examples keep 20-10000 mm
    camera: str = "depth_camera"
    geomgroups: tuple[int, ...] = (0,)  # sim_hw.mjcf: 0 = world, 1-2 = robot
    backend: Backend = "auto"  # auto: render, or ray-cast when GL is unavailable
    fallback_resolution: tuple[int, int] = (160, 90)  # ray-cast grid (width, height)
    isolation: Literal["process", "thread"] = "process"  # where DepthCameraThread renders (see the module doc)

    def __post_init__(self) -> None:
        for w, h in ((self.width, self.height), self.fallback_resolution):
            if not (32 <= w <= 4096 and 18 <= h <= 4096):
                raise ValueError(f"depth resolution {w}x{h} must be within 32x18 .. 4096x4096")
        if not 0.0 < self.rate_hz <= 120.0:
            raise ValueError(f"rate_hz {self.rate_hz} must be in (0, 120]")
        if not 0.0 <= self.min_range_m < self.max_range_m <= 65.0:  # 65 m: the u16 mm wire limit
            raise ValueError(f"need 0 <= min_range_m < max_range_m <= 65, got {self.min_range_m}, {self.max_range_m}")
        if not self.geomgroups or not all(0 <= g < mujoco.mjNGROUP for g in self.geomgroups):
            raise ValueError(f"geomgroups {self.geomgroups} must be MuJoCo groups 0..{mujoco.mjNGROUP - 1}")
        if self.backend not in ("auto", "render", "raycast"):
            raise ValueError(f"backend must be auto, render or raycast, not {self.backend!r}")
        if self.isolation not in ("process", "thread"):
            raise ValueError(f"isolation must be process or thread, not {self.isolation!r}")


@dataclass(frozen=True)
class DepthFrame:
    depth_m: np.ndarray  # (H, W) float32, metres along the optical axis, 0 = no return
    sim_time: float  # s, the simulated time of the pose it shows
    stamp_ns: int  # capture stamp on the publisher's clock (what goes on the wire)
    source: Literal["render", "raycast"]


class Snapshot(NamedTuple):
    """The state a frame is rendered from, taken on the physics thread."""

    qpos: np.ndarray
    qvel: np.ndarray
    t: float  # sim time, s: paces captures at rate_hz of simulated time
    stamp_ns: int  # the emulator's clock at that instant (wall monotonic, or sim time in lockstep)


def snapshot_of(data: mujoco.MjData, stamp_ns: int) -> Snapshot:
    return Snapshot(data.qpos.copy(), data.qvel.copy(), float(data.time), stamp_ns)


class _Schedule:
    """Frames due every period of sim time: no burst after a stall, a restart when time runs back (reset)."""

    def __init__(self, rate_hz: float):
        self.period = 1.0 / rate_hz
        self.next_t = -math.inf
        self.dropped = 0  # due frames skipped because a call came more than a period late

    def due(self, t: float) -> bool:
        ahead = t - self.next_t  # >= 0: a frame is due
        if -self.period - _TICK_SLACK_S <= ahead < -_TICK_SLACK_S:
            return False
        if -_TICK_SLACK_S <= ahead < self.period:
            self.next_t += self.period
        else:  # the first frame, a period or more late, or time ran back: restart the schedule here
            if self.period <= ahead < math.inf:
                self.dropped += int(ahead / self.period)
            self.next_t = t + self.period
        return True


class EmulatedDepthCamera:
    """Renders (or ray-casts) the head camera's depth for a given MjData; create and use on one thread."""

    def __init__(self, model: mujoco.MjModel, cfg: DepthCameraConfig = DepthCameraConfig()):
        self.model, self.cfg = model, cfg
        self._cam = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, cfg.camera)
        if self._cam < 0:
            raise ValueError(f"MJCF has no camera named {cfg.camera!r}")
        self._groups = np.zeros(mujoco.mjNGROUP, dtype=np.uint8)
        self._groups[list(cfg.geomgroups)] = 1
        self._schedule = _Schedule(cfg.rate_hz)
        self._renderer = self._make_renderer() if cfg.backend != "raycast" else None
        self.source: Literal["render", "raycast"] = "render" if self._renderer is not None else "raycast"
        if self._renderer is None:
            self._rays = self._pixel_rays(*cfg.fallback_resolution)

    @property
    def resolution(self) -> tuple[int, int]:
        """(width, height) of the frames this camera produces."""
        return (self.cfg.width, self.cfg.height) if self.source == "render" else self.cfg.fallback_resolution

    def _make_renderer(self) -> mujoco.Renderer | None:
        global _gl_error
        w, h, vis = self.cfg.width, self.cfg.height, self.model.vis.global_
        if w > vis.offwidth or h > vis.offheight:
            raise ValueError(f"depth {w}x{h} exceeds the model's offscreen buffer {vis.offwidth}x{vis.offheight}")
        if _gl_error is None:
            try:
                renderer = mujoco.Renderer(self.model, height=h, width=w)
            except Exception as e:  # any GL/platform failure: FatalError, RuntimeError, ImportError
                _gl_error = f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}"
                if self.cfg.backend == "render":
                    raise
                log.warning("depth camera: no OpenGL backend (MUJOCO_GL=%s; %s); using the mj_multiRay "
                            "fallback at %dx%d", os.environ.get("MUJOCO_GL", ""), _gl_error,
                            *self.cfg.fallback_resolution)
                return None
            renderer.enable_depth_rendering()
            self._option = mujoco.MjvOption()
            self._option.geomgroup[:] = self._groups
            return renderer
        if self.cfg.backend == "render":
            raise RuntimeError(f"no OpenGL backend in this process: {_gl_error}")
        return None

    def _pixel_rays(self, w: int, h: int) -> np.ndarray:
        """(h*w, 3) camera-frame rays through pixel centres, scaled to unit length along the optical axis.

        MuJoCo cameras look along -z with y up; fovy is vertical, the horizontal extent follows the
        aspect ratio, as in the renderer. With unit axial length, mj_multiRay's distance IS Z depth.
        """
        tan_y = math.tan(math.radians(self.model.cam_fovy[self._cam]) / 2.0)
        u = ((np.arange(w) + 0.5) * 2.0 / w - 1.0) * tan_y * w / h
        v = (1.0 - (np.arange(h) + 0.5) * 2.0 / h) * tan_y
        uu, vv = np.meshgrid(u, v)
        return np.stack([uu.ravel(), vv.ravel(), -np.ones(w * h)], axis=1)

    def capture(self, data: mujoco.MjData, stamp_ns: int | None = None) -> DepthFrame:
        """One frame now, from ``data`` as it is (kinematics must be current)."""
        stamp = time.monotonic_ns() if stamp_ns is None else stamp_ns
        depth = self._render(data) if self._renderer is not None else self._raycast(data)
        depth[(depth < self.cfg.min_range_m) | (depth > self.cfg.max_range_m)] = 0.0
        return DepthFrame(depth, float(data.time), stamp, self.source)

    def maybe_capture(self, data: mujoco.MjData, t_now: float, stamp_ns: int | None = None) -> DepthFrame | None:
        """A frame if one is due at sim time ``t_now`` (rate_hz), else None after two comparisons."""
        return self.capture(data, stamp_ns) if self._schedule.due(t_now) else None

    def _render(self, data: mujoco.MjData) -> np.ndarray:
        self._renderer.update_scene(data, self._cam, self._option)
        return self._renderer.render()

    def _raycast(self, data: mujoco.MjData) -> np.ndarray:
        n = len(self._rays)
        world = np.ascontiguousarray(self._rays @ data.cam_xmat[self._cam].reshape(3, 3).T).ravel()
        geom = np.empty(n, dtype=np.int32)
        dist = np.empty(n, dtype=np.float64)
        mujoco.mj_multiRay(self.model, data, data.cam_xpos[self._cam].copy(), world, self._groups, 1, -1,
                           geom, dist, None, n, math.inf)
        w, h = self.cfg.fallback_resolution
        return np.where(geom >= 0, dist, 0.0).astype(np.float32).reshape(h, w)

    def close(self) -> None:
        """Free the GL context (a closed render camera raises on capture)."""
        if self._renderer is not None:
            self._renderer.close()


class DepthPublisher:
    """Publishes frames as wire DEPTH messages stamped with their capture time; drops under congestion (by default)."""

    def __init__(self, session: zenoh.Session, keys: Keys, scale: float = 0.001,
                 congestion: zenoh.CongestionControl = zenoh.CongestionControl.DROP):
        # Below control traffic (joint state, IMU use REAL_TIME) and, by default, never blocking the camera
        # thread (a lockstep emulator blocks instead: it drops nothing)
        self.publisher = session.declare_publisher(keys.depth, priority=zenoh.Priority.DATA, congestion_control=congestion)
        self._seq = wire.Sequencer()
        self.scale = scale
        self.published = 0

    def __call__(self, frame: DepthFrame) -> None:
        self.publisher.put(wire.encode(wire.DepthMsg(frame.depth_m, self.scale), self._seq.next(), frame.stamp_ns))
        self.published += 1

    def close(self) -> None:
        self.publisher.undeclare()


@dataclass
class CameraStats:
    frames: int = 0
    dropped: int = 0  # due frames never captured: rendering (or the snapshot) fell a period behind
    errors: int = 0
    render_ms_last: float = 0.0  # snapshot -> frame, mj_forward and capture
    render_ms_max: float = 0.0
    source: str = ""
    resolution: tuple[int, int] = (0, 0)
    first_frame_s: float = 0.0  # time.monotonic() of the first frame

    def rate_hz(self) -> float:
        """Mean frames per wall second since the first frame."""
        span = time.monotonic() - self.first_frame_s
        return (self.frames - 1) / span if self.frames > 1 and span > 0 else 0.0


class _SnapshotCamera:
    """An EmulatedDepthCamera that renders snapshots into a private MjData (the MjModel is only read)."""

    def __init__(self, model: mujoco.MjModel, cfg: DepthCameraConfig):
        self.model, self._camera, self._data = model, EmulatedDepthCamera(model, cfg), mujoco.MjData(model)
        self.source, self.resolution = self._camera.source, self._camera.resolution

    def capture(self, snap: Snapshot) -> DepthFrame:
        self._data.qpos[:], self._data.qvel[:], self._data.time = snap.qpos, snap.qvel, snap.t
        mujoco.mj_forward(self.model, self._data)
        return self._camera.capture(self._data, snap.stamp_ns)

    def alive(self) -> bool:
        return True

    def close(self) -> None:
        self._camera.close()


def _render_worker(read_fd: int, write_fd: int) -> None:
    """Child-process loop (``python -c``, see _RenderProcess): (model, cfg) first, then a snapshot in,
    (True, frame) or (False, error) out; None or EOF ends it."""
    from multiprocessing.connection import Connection

    inbox, outbox = Connection(read_fd, writable=False), Connection(write_fd, readable=False)
    try:
        camera = _SnapshotCamera(*inbox.recv())
    except Exception as e:
        outbox.send((False, f"{type(e).__name__}: {e}"))
        return
    outbox.send((True, (camera.source, camera.resolution)))
    try:
        while (snap := inbox.recv()) is not None:
            try:
                outbox.send((True, camera.capture(snap)))
            except Exception as e:  # one bad frame: reported, the worker goes on
                outbox.send((False, f"{type(e).__name__}: {e}"))
    except EOFError:  # the parent is gone
        pass
    finally:
        camera.close()


class _RenderProcess:
    """_SnapshotCamera in a child process (its own GL context and GIL), same interface.

    A plain ``python -c`` child over two pipes, not multiprocessing's spawn: spawn re-runs the parent's
    main module, which breaks under any launcher script without a ``__main__`` guard."""

    def __init__(self, model: mujoco.MjModel, cfg: DepthCameraConfig, start_timeout_s: float = 60.0):
        from multiprocessing.connection import Connection

        self.model = model
        down_r, down_w = os.pipe()
        up_r, up_w = os.pipe()
        code = f"from sim_hw.depth_camera import _render_worker; _render_worker({down_r}, {up_w})"
        self._proc = subprocess.Popen([sys.executable, "-c", code], pass_fds=(down_r, up_w))
        os.close(down_r)
        os.close(up_w)
        self._send, self._recv = Connection(down_w, readable=False), Connection(up_r, writable=False)
        try:
            self._send.send((model, cfg))
            if not self._recv.poll(start_timeout_s):
                raise RuntimeError(f"depth render process did not start within {start_timeout_s:.0f} s")
            ok, info = self._recv.recv()
            if not ok:
                raise RuntimeError(f"depth render process failed to start: {info}")
        except BaseException:
            self.close()
            raise
        self.source, self.resolution = info

    def capture(self, snap: Snapshot) -> DepthFrame:
        self._send.send(snap)
        ok, value = self._recv.recv()
        if not ok:
            raise RuntimeError(f"depth render process: {value}")
        return value

    def alive(self) -> bool:
        return self._proc.poll() is None

    def close(self) -> None:
        try:
            self._send.send(None)
        except (OSError, ValueError):
            pass
        try:
            self._proc.wait(2.0)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self._proc.wait(2.0)
        self._send.close()
        self._recv.close()


class DepthCameraThread:
    """Captures at ``rate_hz`` of simulated time on its own thread; the physics thread only gives snapshots.

    ``get_snapshot`` is called from this thread and must return a consistent state (the emulator runs
    it on its physics thread between ticks). Frames are due every period of simulated time, like
    ``maybe_capture`` (a reset that turns time back restarts them); between frames the thread
    sleeps for the simulated time still to go (taken as wall time, re-checked at least every 1 ms
    .. one period), so at real-time speed a frame lands within ~1 ms of its due time. A paused emulator gets no
    frames of its frozen state. When rendering cannot keep up (or a lockstep emulator runs faster
    than real time) due frames are dropped, never queued, and the thread rests as long as the late
    frame took, so a slow GL renders at most half the time and the physics thread keeps its CPU;
    ``EmulatedDepthCamera.maybe_capture`` on the stepping thread gives every frame. ``set_model``
    swaps the scene (the emulator's load_scene replaces the MjModel).
    """

    def __init__(self, model: mujoco.MjModel, get_snapshot: Callable[[], Snapshot],
                 publish: Callable[[DepthFrame], None], cfg: DepthCameraConfig = DepthCameraConfig()):
        self.cfg = cfg
        self._model = model
        self._get_snapshot, self._publish = get_snapshot, publish
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.stats = CameraStats()

    def set_model(self, model: mujoco.MjModel) -> None:
        with self._lock:
            self._model = model

    def start(self) -> None:
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="emulator-depth", daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 5.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None

    def _run(self) -> None:
        schedule = _Schedule(self.cfg.rate_hz)
        period = schedule.period
        camera: _SnapshotCamera | _RenderProcess | None = None
        wait = 0.0
        try:
            while not self._stop.wait(wait):
                wait = period  # after an error: retry a period later
                try:
                    snap = self._get_snapshot()
                    if not schedule.due(snap.t):
                        wait = min(max(schedule.next_t - snap.t, 1e-3), period)
                        continue
                    self.stats.dropped = schedule.dropped
                    with self._lock:
                        model = self._model  # read after the snapshot: a scene swap precedes it
                    if camera is None or camera.model is not model:
                        if camera is not None:
                            camera.close()
                        camera = (_RenderProcess if self.cfg.isolation == "process" else _SnapshotCamera)(model, self.cfg)
                        self.stats.source, self.stats.resolution = camera.source, camera.resolution
                    t0 = time.perf_counter()
                    frame = camera.capture(snap)
                    elapsed = time.perf_counter() - t0
                    self._account(elapsed * 1e3)
                    self._publish(frame)
                    # a frame that overran its period is followed by as long a pause: the physics comes first
                    wait = elapsed if elapsed > period else max(schedule.next_t - snap.t - elapsed, 0.0)
                except Exception:  # a bad frame must not end the camera: count, log the first
                    self.stats.errors += 1
                    if camera is not None and not camera.alive():  # a dead render process: start another
                        camera.close()
                        camera = None
                    if self.stats.errors == 1:
                        log.exception("depth camera frame failed; further failures are only counted")
        finally:
            if camera is not None:
                camera.close()

    def _account(self, ms: float) -> None:
        s = self.stats
        if s.frames == 0:
            s.first_frame_s = time.monotonic()
        s.frames += 1
        s.render_ms_last, s.render_ms_max = ms, max(s.render_ms_max, ms)
