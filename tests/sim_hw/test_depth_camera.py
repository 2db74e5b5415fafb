"""Emulated depth camera: geometry of both paths, config and rate, the zenoh loop into ZenohDepthSource."""
from __future__ import annotations

import logging
import math
import os
import subprocess
import sys
import time
from typing import Callable, Iterator

import sim_hw  # noqa: F401  (first: it picks the GL backend, which MuJoCo reads once, on import)
import mujoco
import numpy as np
import pytest

from drivers import wire
from drivers.depth_source import DepthSourceUnavailable, ZenohDepthSource
from drivers.orbbec import PIP_PACKAGE, OrbbecDepthSource, depth_to_metres
from drivers.robot import DEPTH_HFOV_DEG, ROBOT
from drivers.zenoh_link import Keys, free_port, loopback_endpoint, open_session
from perception.depth import DepthTransform
from sim_hw.depth_camera import (DepthCameraConfig, DepthCameraThread, DepthFrame, DepthPublisher,
                                 EmulatedDepthCamera, Snapshot, _RenderProcess, _SnapshotCamera, snapshot_of)
from sim_hw.mjcf import build_mjcf
from sim_hw.geometry import Box, Scene

WALL_X = 2.95  # the wall's near face; it spans y +-4 m, z 0..3 m: the whole view is wall or floor


def _model(wall: bool = True) -> tuple[mujoco.MjModel, mujoco.MjData]:
    boxes = (Box("wall", (WALL_X + 0.05, 0.0, 1.5), (0.05, 4.0, 1.5), kind="obstacle"),) if wall else ()
    scene = Scene(name="wall", boxes=boxes, cylinders=(), start=(0.0, 0.0, 0.0), goal=(2.0, 0.0, 0.0),
                  extent=(-1.0, 4.0, -4.0, 4.0), params={})
    model = mujoco.MjModel.from_xml_string(build_mjcf(scene=scene))
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, model.key("home").id)
    mujoco.mj_forward(model, data)
    return model, data


@pytest.fixture(scope="module")
def wall() -> tuple[mujoco.MjModel, mujoco.MjData]:
    return _model()


@pytest.fixture
def camera(wall) -> Iterator[Callable[..., EmulatedDepthCamera]]:
    made: list[EmulatedDepthCamera] = []

    def make(model: mujoco.MjModel | None = None, **cfg) -> EmulatedDepthCamera:
        made.append(EmulatedDepthCamera(model if model is not None else wall[0], DepthCameraConfig(**cfg)))
        return made[-1]

    yield make
    for cam in made:
        cam.close()


def _expected_depth(model: mujoco.MjModel, data: mujoco.MjData, w: int, h: int) -> np.ndarray:
    """Analytic Z depth of the wall face / floor per pixel centre, from the robot's 90 deg HFOV (inf: no hit)."""
    tan_x = math.tan(math.radians(DEPTH_HFOV_DEG) / 2) * (w / h) / (16 / 9)  # HFOV is 90 deg at 16:9
    tan_y = math.tan(math.radians(DEPTH_HFOV_DEG) / 2) * 9 / 16
    x = ((np.arange(w) + 0.5) / w * 2 - 1) * tan_x
    y = (1 - (np.arange(h) + 0.5) / h * 2) * tan_y
    rays = np.stack(np.broadcast_arrays(x[None, :], y[:, None], -1.0), axis=-1)  # camera frame, -z forward
    world = rays @ data.camera("depth_camera").xmat.reshape(3, 3).T  # unit length along the optical axis
    p = data.camera("depth_camera").xpos
    with np.errstate(divide="ignore", invalid="ignore"):
        t_wall = np.where(world[..., 0] > 0, (WALL_X - p[0]) / world[..., 0], np.inf)
        t_floor = np.where(world[..., 2] < 0, -p[2] / world[..., 2], np.inf)
    has_wall = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "wall") >= 0
    return np.minimum(t_wall if has_wall else np.inf, t_floor)


# --- geometry ----------------------------------------------------------------------------------------
@pytest.mark.parametrize("backend, size", [("render", (320, 180)), ("raycast", (160, 90))])  # "render": no fallback
def test_depth_matches_wall_and_floor_geometry(wall, camera, backend: str, size: tuple[int, int]) -> None:
    model, data = wall
    cam = camera(backend=backend)
    frame = cam.capture(data, stamp_ns=123)
    assert cam.source == backend and cam.resolution == size
    assert frame.depth_m.shape == size[::-1] and frame.depth_m.dtype == np.float32
    assert frame.stamp_ns == 123 and frame.sim_time == data.time and frame.source == backend
    expected = _expected_depth(model, data, *size)
    assert np.isfinite(expected).all() and 1.5 < expected.min() and expected.max() < 3.5
    err = np.abs(frame.depth_m - expected)
    assert np.percentile(err, 99) < 1e-4 and err.max() < 1e-3, (np.percentile(err, 99), err.max())  # measured ~1e-6
    # the camera looks along the mount's x axis with image-right = the mount's -y; the image is upright
    cam, mount = data.camera("depth_camera").xmat.reshape(3, 3), data.site("depth_camera").xmat.reshape(3, 3)
    np.testing.assert_allclose(-cam[:, 2], mount[:, 0], atol=1e-9)
    np.testing.assert_allclose(cam[:, 0], -mount[:, 1], atol=1e-9)
    assert frame.depth_m[-1].mean() < frame.depth_m[0].mean()  # floor (near) at the bottom, wall at the top


def test_out_of_range_pixels_are_zero(camera) -> None:
    model, data = _model(wall=False)  # open floor: the top rows look above the horizon
    cam = camera(model, max_range_m=3.0)
    depth = cam.capture(data).depth_m
    expected = _expected_depth(model, data, *cam.resolution)
    clear = np.abs(expected - 3.0) > 0.02  # away from the cut, where depth precision could flip a pixel
    np.testing.assert_array_equal((depth == 0)[clear], (expected > 3.0)[clear])
    assert (depth[0] == 0).all() and (depth[-1] > 0).all()


def test_robot_geoms_do_not_occlude(wall, camera) -> None:
    """An arm raised in front of the lens is not drawn (world groups only); with robot groups it would be."""
    model, _ = wall
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, model.key("home").id)
    for name, q in (("zarm_l1_joint", -1.5), ("zarm_l2_joint", -0.3), ("zarm_l4_joint", -1.0)):
        data.qpos[7 + ROBOT.joint_names.index(name)] = q
    mujoco.mj_forward(model, data)
    default = camera(width=160, height=90).capture(data).depth_m
    with_robot = camera(width=160, height=90, geomgroups=(0, 1, 2)).capture(data).depth_m
    expected = _expected_depth(model, data, 160, 90)
    assert np.abs(default - expected).max() < 0.02
    assert np.mean(with_robot < expected - 0.5) > 0.05  # the arm covers > 5 % of the view when drawn


# --- config and rate ---------------------------------------------------------------------------------
def test_resolution_and_rate_config(wall, camera) -> None:
    model, data = wall
    cam = camera(width=160, height=90, rate_hz=10.0)
    frames = [f for k in range(1001) if (f := cam.maybe_capture(data, k * 1e-3, stamp_ns=k)) is not None]
    assert [f.stamp_ns for f in frames] == list(range(0, 1001, 100))  # 10 Hz of sim time, due times exact
    assert all(f.depth_m.shape == (90, 160) for f in frames)
    assert cam.maybe_capture(data, 1.05) is None
    assert cam.maybe_capture(data, 5.0) is not None and cam.maybe_capture(data, 5.05) is None  # no burst after a stall
    assert cam.maybe_capture(data, 5.1) is not None
    assert cam.maybe_capture(data, 0.0) is not None and cam.maybe_capture(data, 0.05) is None  # a reset restarts
    assert cam.maybe_capture(data, 0.1) is not None
    for bad in ({"width": 2048}, {"width": 16}, {"rate_hz": 0.0}, {"max_range_m": 100.0}, {"geomgroups": (7,)},
                {"backend": "vulkan"}):
        with pytest.raises(ValueError):
            camera(**bad)


def test_no_gl_backend_falls_back_to_ray_casting_with_one_log_line() -> None:
    """glfw without a display cannot make a context: the camera ray-casts and says so once per process."""
    code = """
import logging, sys
logging.basicConfig(level=logging.INFO, stream=sys.stderr, format="LOG %(name)s %(message)s")
import sim_hw
from sim_hw.depth_camera import EmulatedDepthCamera
from sim_hw.mjcf import load_model
model = load_model()
import mujoco
data = mujoco.MjData(model); mujoco.mj_forward(model, data)
cams = [EmulatedDepthCamera(model) for _ in range(2)]
print(cams[0].source, cams[1].source, cams[0].capture(data).depth_m.shape)
"""
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    env["MUJOCO_GL"] = "glfw"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=60,
                         cwd=os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))
    assert out.returncode == 0, out.stderr
    assert out.stdout.split("\n")[0] == "raycast raycast (90, 160)"
    lines = [ln for ln in out.stderr.splitlines() if ln.startswith("LOG sim_hw.depth_camera")]
    assert len(lines) == 1 and "no OpenGL backend" in lines[0] and "mj_multiRay fallback at 160x90" in lines[0]


# --- zenoh loop --------------------------------------------------------------------------------------
@pytest.fixture
def link() -> Iterator[tuple]:
    """Two real zenoh sessions on loopback (the emulator listens, the runtime connects)."""
    ep = loopback_endpoint(free_port())
    a = open_session(listen=[ep])
    b = open_session(connect=[ep])
    yield a, b, Keys(f"depthtest{free_port()}")
    b.close()
    a.close()


def _wait(cond: Callable[[], bool], timeout: float = 10.0) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.01)


def test_thread_publishes_and_zenoh_source_transforms(wall, link) -> None:
    model, data = wall
    emu, runtime, keys = link
    t0, frozen = time.monotonic(), [None]

    def get_snapshot() -> Snapshot:  # a realtime emulator: sim time follows the wall clock unless frozen
        snap = snapshot_of(data, time.monotonic_ns())
        return snap._replace(t=frozen[0] if frozen[0] is not None else time.monotonic() - t0)

    published: list[DepthFrame] = []
    pub = DepthPublisher(emu, keys)
    source = ZenohDepthSource(runtime, keys, DepthTransform(), stale_ms=250.0)
    source.start()
    thread = DepthCameraThread(model, get_snapshot, lambda f: (published.append(f), pub(f)), DepthCameraConfig())
    thread.start()
    try:
        _wait(lambda: source.health().counters["frames"] >= 6)
        stamp, obs = source.latest()
        assert obs.shape == (18, 32) and obs.dtype == np.float32
        sent = {f.stamp_ns: f for f in published}
        assert stamp in sent and 0 <= time.monotonic_ns() - stamp < 0.5e9  # the capture stamp, and fresh
        wire_depth = wire.DepthMsg.parse(memoryview(wire.DepthMsg(sent[stamp].depth_m).payload())).depth_m
        np.testing.assert_array_equal(obs, DepthTransform()(wire_depth))
        health = source.health()
        assert health.ok and health.last_stamp_ns >= stamp and health.counters["rejected"] == 0
        _wait(lambda: source.latest()[0] > stamp)  # stamps keep advancing
        assert thread.stats.source == "render" and thread.stats.errors == 0
        frozen[0] = time.monotonic() - t0  # pause the emulator: no new frames of a frozen state
        _wait(lambda: not source.health().ok)
        assert "stale" in source.health().reason
        n = thread.stats.frames
        time.sleep(0.15)
        assert thread.stats.frames == n
        logging.getLogger(__name__).info("camera thread: %.1f Hz, last capture %.1f ms",
                                         thread.stats.rate_hz(), thread.stats.render_ms_last)
    finally:
        thread.stop()
        source.stop()
        pub.close()


def test_thread_follows_a_scene_swap(wall) -> None:
    """load_scene replaces the MjModel and resets time to 0: frames go on, showing the new scene (no wall)."""
    (model, data), (open_model, _) = wall, _model(wall=False)
    frames: list[DepthFrame] = []
    t0 = [time.monotonic() - 30.0]  # the old scene's frames are 30 s of sim time in

    def get_snapshot() -> Snapshot:
        return snapshot_of(data, time.monotonic_ns())._replace(t=time.monotonic() - t0[0])

    thread = DepthCameraThread(model, get_snapshot, frames.append, DepthCameraConfig(width=160, height=90))
    thread.start()
    try:
        _wait(lambda: len(frames) >= 2)
        assert (frames[-1].depth_m[0] > 0).all()  # the wall fills the top row
        thread.set_model(open_model)
        t0[0] = time.monotonic()  # the emulator's reset: sim time starts again from 0
        # the top row sees the sky, in a frame from after the reset: a schedule that did not restart
        # would give none before sim time passed 30 s again, long after the wait's 10 s
        _wait(lambda: (frames[-1].depth_m[0] == 0).all() and frames[-1].sim_time < 10.0)
    finally:
        thread.stop()
    assert thread.stats.errors == 0


def test_render_process_gives_the_in_process_frames_and_exits_on_close(wall) -> None:
    model, data = wall
    cfg = DepthCameraConfig(width=160, height=90)
    snap = snapshot_of(data, 123)
    local = _SnapshotCamera(model, cfg)
    child = _RenderProcess(model, cfg)
    try:
        assert (child.source, child.resolution) == (local.source, local.resolution) == ("render", (160, 90))
        a, b = local.capture(snap), child.capture(snap)
        assert b.stamp_ns == 123 and b.sim_time == snap.t
        np.testing.assert_allclose(b.depth_m, a.depth_m, atol=1e-4)
        assert child.alive()
    finally:
        local.close()
        child.close()
    assert not child.alive()
    with pytest.raises(ValueError, match="isolation"):
        DepthCameraConfig(isolation="fork")


def test_thread_starts_a_new_render_process_when_one_dies(wall) -> None:
    model, data = wall
    frames: list[DepthFrame] = []
    t0 = time.monotonic()
    thread = DepthCameraThread(model, lambda: snapshot_of(data, time.monotonic_ns())._replace(t=time.monotonic() - t0),
                               frames.append, DepthCameraConfig(width=160, height=90, isolation="process"))
    thread.start()
    try:
        _wait(lambda: len(frames) >= 2)
        os.kill(_render_children()[0], 9)
        n = len(frames)
        _wait(lambda: len(frames) >= n + 3, timeout=30.0)
        assert thread.stats.errors >= 1 and len(_render_children()) == 1
    finally:
        thread.stop()
    _wait(lambda: not _render_children())


def _render_children() -> list[int]:
    """PIDs of this process's live depth-render children."""
    out = subprocess.run(["pgrep", "-P", str(os.getpid()), "-f", "_render_worker"], capture_output=True, text=True)
    return [int(p) for p in out.stdout.split()]


def test_malformed_depth_messages_are_counted_not_raised(link) -> None:
    emu, runtime, keys = link
    source = ZenohDepthSource(runtime, keys, DepthTransform())
    source.start()
    pub = emu.declare_publisher(keys.depth)
    good = wire.encode(wire.DepthMsg(np.full((36, 64), 1.5, np.float32)), 1)
    try:
        def put_and_wait(data: bytes, counter: str, value: int) -> None:
            pub.put(data)
            _wait(lambda: source.health().counters[counter] >= value)

        _wait(lambda: (pub.put(good), source.latest() is not None)[1])  # connected
        bad_length = bytearray(good)
        bad_length[24:26] = (65).to_bytes(2, "little")  # width 65 no longer matches the payload
        imu = wire.encode(wire.ImuMsg(np.zeros(3), np.zeros(3), np.array([1.0, 0, 0, 0])), 2)
        for i, data in enumerate((b"garbage" * 4, bytes(bad_length), imu)):
            put_and_wait(data, "rejected", i + 1)
        put_and_wait(wire.encode(wire.DepthMsg(np.ones((10, 10), np.float32)), 3), "bad_frames", 1)  # too small
        assert source.rejected == {"bad_magic": 1, "bad_length": 1, "unexpected_type": 1}
        pub.put(wire.encode(wire.DepthMsg(np.full((36, 64), 0.8, np.float32)), 4, 777))
        _wait(lambda: source.latest()[0] == 777)
        assert np.allclose(DepthTransform().to_metres(source.latest()[1]), 0.8, atol=1e-3)
        assert source.health().ok
    finally:
        source.stop()
        pub.undeclare()


def test_a_slow_transform_keeps_the_newest_frame_and_counts_the_skipped_ones(link) -> None:
    """A burst faster than the transform: the source ends on the burst's last frame, and the frames the ring
    replaced show as sequence gaps in ``dropped`` (so do frames lost before it)."""
    emu, runtime, keys = link
    fast = DepthTransform()

    def slow(depth_m: np.ndarray) -> np.ndarray:
        time.sleep(0.05)
        return fast(depth_m)

    source = ZenohDepthSource(runtime, keys, slow)
    source.start()
    pub = emu.declare_publisher(keys.depth)
    frame = lambda seq: wire.encode(wire.DepthMsg(np.full((36, 64), 1.5, np.float32)), seq, 1000 + seq)  # noqa: E731
    try:
        _wait(lambda: (pub.put(frame(1)), source.latest() is not None)[1])  # connected
        pub.put(frame(100))  # 98 frames lost on the way
        _wait(lambda: source.latest()[0] == 1100)
        at_100 = source.health().counters
        assert at_100["dropped"] == 98, at_100
        for seq in range(101, 121):
            pub.put(frame(seq))
        _wait(lambda: source.latest()[0] == 1120)
        c = source.health().counters
        used = c["frames"] - at_100["frames"]
        assert used < 20 and c["dropped"] == 98 + 20 - used, c  # each frame of the burst used or counted
    finally:
        source.stop()
        pub.undeclare()
    assert source._thread is None  # stop() ends the source's thread


# --- Orbbec ------------------------------------------------------------------------------------------
def test_orbbec_without_sdk_names_the_pip_package() -> None:
    try:
        import pyorbbecsdk  # noqa: F401
        pytest.skip("the Orbbec SDK is installed here")
    except ImportError:
        pass
    with pytest.raises(DepthSourceUnavailable, match=f"pip install {PIP_PACKAGE}"):
        OrbbecDepthSource(DepthTransform())


def test_orbbec_frames_become_upright_metres() -> None:
    raw = np.arange(12, dtype=np.uint16).reshape(3, 4) * 1000
    np.testing.assert_allclose(depth_to_metres(raw, 1.0, rotate_180=False), raw / 1000.0)
    upright = depth_to_metres(raw, 0.5, rotate_180=True)  # 0.5 mm units, mounted rolled by pi
    np.testing.assert_allclose(upright, raw[::-1, ::-1] / 2000.0)
    assert upright.dtype == np.float32 and upright.flags.c_contiguous and upright[0, 0] == pytest.approx(5.5)
