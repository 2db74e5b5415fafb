"""Emulated MID-360: scan pattern, ray-cast geometry, packet timing, and the full UDP loop to LivoxReceiver."""
from __future__ import annotations

import socket
import threading
import time

import mujoco
import numpy as np
import pytest

from drivers.livox import LidarFrame, LivoxReceiver, decode
from sim_hw.lidar import LivoxUdpSender, Mid360Emulator, RayCaster, ScanPattern

WALL_LO, WALL_HI = np.array([4.9, -3.0, 0.0]), np.array([5.1, 3.0, 2.0])


def _scene(site_euler: str = "0 0 0", extra: str = "") -> tuple[mujoco.MjModel, mujoco.MjData]:
    """Floor at z = 0 and a wall face at x = 4.9 (world, group 0); the sensor sits at z = 1 inside a
    robot sphere of radius 0.3 (robot collision, group 1), which the default rays must not see."""
    xml = f"""<mujoco><worldbody>
      <geom type="plane" size="0 0 1" group="0"/>
      <geom type="box" pos="5 0 1" size="0.1 3 1" group="0"/>
      {extra}
      <body name="robot" pos="0 0 1"><freejoint/>
        <geom type="sphere" size="0.3" group="1"/>
        <site name="lidar" euler="{site_euler}"/>
      </body></worldbody></mujoco>"""
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    return model, data


def _expected_range(origin: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """Analytic first hit of each world ray on the floor or the wall box (slab test); inf if none."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t_floor = np.where(dirs[:, 2] < 0, -origin[2] / dirs[:, 2], np.inf)
        t1, t2 = (WALL_LO - origin) / dirs, (WALL_HI - origin) / dirs
    t_near = np.nanmax(np.minimum(t1, t2), axis=1)
    t_far = np.nanmin(np.maximum(t1, t2), axis=1)
    t_box = np.where((t_near <= t_far) & (t_far > 0), t_near, np.inf)
    t = np.minimum(t_floor, t_box)
    return np.where(t <= 40.0, t, np.inf)


def _world_dirs(data: mujoco.MjData, sensor_dirs: np.ndarray) -> np.ndarray:
    return sensor_dirs @ data.site_xmat[0].reshape(3, 3).T


# --- scan pattern ----------------------------------------------------------------------------------
def test_pattern_covers_fov_evenly_within_one_native_frame() -> None:
    d = ScanPattern().directions(0, 20_000)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0)
    el = np.rad2deg(np.arcsin(d[:, 2]))
    az = np.rad2deg(np.arctan2(d[:, 1], d[:, 0])) % 360
    assert el.min() >= -7.0 - 1e-9 and el.max() <= 52.0 + 1e-9
    assert el.min() < -6.9 and el.max() > 51.9
    # 36 azimuth x 10 equal-solid-angle elevation cells: every cell within 15 % of the mean count
    sin_edges = np.linspace(np.sin(np.deg2rad(-7)), np.sin(np.deg2rad(52)), 11)
    counts, _, _ = np.histogram2d(az, d[:, 2], bins=[np.linspace(0, 360, 37), sin_edges])
    assert counts.min() > 0.85 * counts.mean() and counts.max() < 1.15 * counts.mean()


def test_consecutive_frames_are_not_identical() -> None:
    pattern = ScanPattern()
    a, b = pattern.directions(0, 2000), pattern.directions(2000, 2000)
    assert (a @ b.T).max() < 1.0 - 1e-9  # no direction of frame 2 repeats one of frame 1
    np.testing.assert_array_equal(pattern.directions(1990, 20), np.concatenate([a[-10:], b[:10]]))


# --- ray casting -----------------------------------------------------------------------------------------
@pytest.mark.parametrize("euler", ["0 0 0", "180 14 0", "15 -10 40"])  # upright, Kuavo-style inverted, skewed
def test_ranges_match_floor_and_wall_within_noise(euler: str) -> None:
    model, data = _scene(site_euler=euler)
    dirs = ScanPattern().directions(0, 20_000)
    points, refl = RayCaster(seed=3).cast(model, data, dirs)
    expected = _expected_range(data.site_xpos[0], _world_dirs(data, dirs))
    returned = points.any(axis=1)
    np.testing.assert_array_equal(returned, np.isfinite(expected))  # misses exactly where nothing is there
    assert returned.sum() > 2000
    r = np.linalg.norm(points[returned], axis=1)
    err = r - expected[returned]
    assert np.abs(err).max() < 6 * 0.02 and abs(err.mean()) < 0.002 and 0.018 < err.std() < 0.022
    np.testing.assert_allclose(points[returned] / r[:, None], dirs[returned], atol=1e-12)
    assert (refl[returned] >= 40).all() and (refl[~returned] == 0).all()


def test_inverted_mount_reports_points_in_the_sensor_frame() -> None:
    model, data = _scene(site_euler="180 0 0")  # sensor z points down: the floor is at sensor z = +1
    dirs = ScanPattern().directions(0, 5000)
    points, _ = RayCaster().cast(model, data, dirs)
    floor = (dirs[:, 2] > 0.05) & (dirs[:, 0] < 0)  # world-down rays heading away from the wall
    assert floor.sum() > 500 and points[floor].any(axis=1).all()
    assert np.abs(points[floor, 2] - 1.0).max() < 6 * 0.02  # z = 1 + dir_z * noise
    assert not points[(dirs[:, 2] < -0.05) & (dirs[:, 0] < 0)].any()  # world-up rays away from the wall: nothing


def test_blind_zone_max_range_and_geom_groups() -> None:
    dirs = ScanPattern().directions(0, 3000)
    for radius, returns in [(0.05, 0.0), (0.2, 1.0), (39.0, 1.0), (45.0, 0.0)]:
        sphere = f'<geom type="sphere" size="{radius}" pos="0 0 1" group="4" contype="0" conaffinity="0"/>'
        model, data = _scene(extra=sphere)
        caster = RayCaster(geomgroups=(4,))
        points, _ = caster.cast(model, data, dirs)
        r = np.linalg.norm(points, axis=1)
        assert points.any(axis=1).mean() == returns, radius
        if returns:
            assert r.min() >= 0.1 and r.max() <= 40.0 and abs(r.mean() - radius) < 0.003
    model, data = _scene()
    points, _ = RayCaster(geomgroups=(0, 1)).cast(model, data, dirs)  # now the robot's sphere is seen
    assert abs(np.linalg.norm(points, axis=1).mean() - 0.3) < 0.003


def test_project_mjcf_rays_skip_the_robot() -> None:
    """On the emulator's own Kuavo MJCF (flat floor, home pose) the default rays only ever see the floor."""
    from sim_hw.mjcf import load_model

    model = load_model()
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, model.key("home").id)
    mujoco.mj_forward(model, data)
    site = model.site("lidar").id
    dirs = ScanPattern().directions(0, 5000)

    def world_z(groups: tuple[int, ...]) -> np.ndarray:
        points, _ = RayCaster(geomgroups=groups).cast(model, data, dirs)
        hit = points[points.any(axis=1)]
        return (data.site_xpos[site] + hit @ data.site_xmat[site].reshape(3, 3).T)[:, 2]

    z = world_z((0,))
    assert len(z) > 0.5 * len(dirs) and np.abs(z).max() < 0.12  # the inverted torso mount sees the ground
    assert (np.abs(world_z((0, 1))) > 0.12).any()  # robot collision geoms would be in view
    assert len(world_z((0, 1, 2))) == 0  # the LiDAR's own shell (group 2) sits inside the blind zone


def test_noise_is_seeded() -> None:
    model, data = _scene()
    dirs = ScanPattern().directions(0, 500)
    a, b, c = (RayCaster(seed=s).cast(model, data, dirs)[0] for s in (1, 1, 2))
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


# --- emulator packets ------------------------------------------------------------------------------------
@pytest.fixture()
def collector():
    """A plain UDP socket standing in for the host, to see exactly what the emulator sends."""
    socks = []
    for _ in range(2):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
        s.bind(("127.0.0.1", 0))
        s.settimeout(0.5)
        socks.append(s)
    sender = LivoxUdpSender(point_port=socks[0].getsockname()[1], imu_port=socks[1].getsockname()[1])
    yield sender, socks
    sender.close()
    for s in socks:
        s.close()


def _drain(sock: socket.socket, n: int) -> list:
    return [decode(sock.recv(2048)) for _ in range(n)]


@pytest.mark.parametrize("rate, per_packet, interval", [(20_000, 96, 47_500), (5_000, 33, 64_000)])
def test_step_emits_due_points_with_exact_times(collector, rate: int, per_packet: int, interval: int) -> None:
    """Below ~14.5k pts/s packets shrink so that time_interval (u16, 0.1 us) cannot overflow."""
    sender, (points_sock, _) = collector
    model, data = _scene()
    emu = Mid360Emulator(sender, point_rate=rate, caster=RayCaster())
    sent = sum(emu.step(model, data, k * 1e-3) for k in range(501))  # 0 .. 0.5 s at 1 kHz
    scanned = rate // 2 + 1
    assert emu.points_scanned == scanned and sent == scanned // per_packet == sender.sent["points"]
    packets = _drain(points_sock, sent)
    assert [p.header.udp_cnt for p in packets] == list(range(sent))
    assert all(p.header.dot_num == per_packet and p.header.time_interval == interval for p in packets)
    times = np.concatenate([p.point_times() for p in packets])
    np.testing.assert_allclose(times, np.arange(sent * per_packet) / rate, atol=1e-9)


def test_stall_skips_ahead_instead_of_bursting(collector) -> None:
    sender, (points_sock, _) = collector
    model, data = _scene()
    emu = Mid360Emulator(sender, point_rate=20_000, caster=RayCaster())
    emu.step(model, data, 0.0)
    sent = emu.step(model, data, 10.0)
    assert emu.skipped_points == 198_000 and sent == 2000 // 96
    first = _drain(points_sock, sent)[0]
    assert first.point_times()[0] == pytest.approx(198_001 / 20_000, abs=1e-9)


def test_imu_packets_at_200_hz(collector) -> None:
    sender, (_, imu_sock) = collector
    emu = Mid360Emulator(sender)
    sent = sum(emu.emit_imu(k * 1e-3, np.array([0.0, 0.0, 0.5]), np.array([0.0, 0.0, -9.80665])) for k in range(1000))
    assert sent == 200
    pkt = _drain(imu_sock, 1)[0]
    np.testing.assert_allclose(pkt.acc_g, [0.0, 0.0, -1.0], rtol=1e-6)


# --- full loop --------------------------------------------------------------------------------------------
def test_emulator_to_receiver_loop_over_udp() -> None:
    frames: list[LidarFrame] = []
    lock = threading.Lock()

    def on_frame(f: LidarFrame) -> None:
        with lock:
            frames.append(f)

    model, data = _scene(site_euler="180 14 20")  # inverted and pitched like the Kuavo mounts, yawed
    with LivoxReceiver(point_port=0, imu_port=0, on_frame=on_frame, idle_flush_s=0.1) as rx:
        sender = LivoxUdpSender(point_port=rx.point_address[1], imu_port=rx.imu_address[1])
        emu = Mid360Emulator(sender, point_rate=20_000, caster=RayCaster(seed=5))
        for k in range(351):  # 0 .. 0.35 s of sim time at 1 kHz
            emu.step(model, data, k * 1e-3)
            emu.emit_imu(k * 1e-3, np.zeros(3), np.array([0.0, 0.0, -9.80665]))
        sample = rx.get_imu(timeout=1.0)
        deadline = time.monotonic() + 2.0
        while len(frames) < 4 and time.monotonic() < deadline:
            time.sleep(0.01)
        counters = rx.counters
        sender.close()
    assert counters["packets"] == sender.sent["points"] == 7001 // 96
    assert counters["imu_packets"] == sender.sent["imu"] == 71
    assert counters["gaps"] == counters["reordered"] == counters["bad_crc"] == 0
    assert [round(f.t_start, 3) for f in frames] == [0.0, 0.1, 0.2, 0.3]
    for f in frames[:3]:
        assert 0.5 * 2000 < len(f.times) <= 2000
        assert f.times.min() >= f.t_start and f.times.max() < f.t_end
        r = np.linalg.norm(f.points, axis=1)
        expected = _expected_range(data.site_xpos[0], _world_dirs(data, f.points / r[:, None]))
        assert np.mean(np.abs(r - expected) < 0.12) > 0.99
    assert not np.array_equal(frames[0].points[:100], frames[1].points[:100])
    assert sample is not None and sample.t == 0.0
    np.testing.assert_allclose(sample.acc, [0.0, 0.0, -9.80665], rtol=1e-6)
