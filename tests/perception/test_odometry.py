"""LiDAR odometry and terrain perception on emulated MID-360 scans of a kinematically moved robot.

The scanner below casts the emulator's scan pattern from the MJCF's "lidar" site in 5 ms batches
(every point carries its own time, as from the real sensor), cuts 10 Hz frames and derives the
site's IMU from the scripted motion, at half the MID-360's point rate to keep the tests short.
"""
from __future__ import annotations

from typing import Callable

import mujoco
import numpy as np
import pytest
from scipy.interpolate import CubicSpline
from scipy.spatial.transform import Rotation

from drivers.kinematics import rpy_matrix, standing_base_pose
from drivers.livox import LidarFrame, LidarImuSample
from drivers.robot import ROBOT, RobotDescription
from perception.mapping import TerrainPerception
from perception.odometry import LidarOdometry, OdometryConfig, base_T_lidar
from sim_hw.lidar import RayCaster, ScanPattern
from sim_hw.physics import EmulatedRobot

HEIGHT, PITCH = standing_base_pose()
RATE = 100_000.0  # pts/s
BATCH = 0.005
Path = Callable[[float], np.ndarray]  # t -> world_T_base


def pose(x: float, y: float, yaw: float, z: float = HEIGHT, pitch: float = PITCH) -> np.ndarray:
    """world_T_base; the default pitch is the standing pose's (level soles)."""
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = rpy_matrix((0.0, pitch, yaw)), (x, y, z)
    return out


class Scanner:
    """A kinematic robot in a scene feeding ``on_frame``/``on_imu`` like a LivoxReceiver would."""

    def __init__(self, scene: str, robot: RobotDescription = ROBOT, seed: int = 0) -> None:
        self.sim = EmulatedRobot(scene, robot=robot)
        self.site = self.sim.model.site("lidar").id
        self.head = [self.sim.model.joint(n).qposadr[0] for n in ("zhead_1_joint", "zhead_2_joint")]
        self.caster, self.pattern = RayCaster(seed=seed), ScanPattern()
        self.rng = np.random.default_rng(seed)
        self.gyro_bias = self.rng.normal(0.0, 0.001, 3)
        self.q_head = np.zeros(2)  # the "measured" head angles of the last pose set
        self._next = 0

    def _set(self, path: Path, t: float, head: Callable[[float], np.ndarray] | None) -> tuple[np.ndarray, np.ndarray]:
        m, d = self.sim.model, self.sim.data
        p = path(t)
        d.qpos[:3] = p[:3, 3]
        mujoco.mju_mat2Quat(d.qpos[3:7], p[:3, :3].ravel())
        if head is not None:
            self.q_head = head(t)
            d.qpos[self.head] = self.q_head
        mujoco.mj_kinematics(m, d)
        return d.site_xmat[self.site].reshape(3, 3).copy(), d.site_xpos[self.site].copy()

    def _imu(self, path: Path, t: float, head: Callable[[float], np.ndarray] | None, h: float = 1e-3) -> LidarImuSample:
        (ra, pa), (rb, pb), (rc, pc) = (self._set(path, t + dt, head) for dt in (-h, 0.0, h))
        d = rc @ ra.T
        w_world = np.array([d[2, 1] - d[1, 2], d[0, 2] - d[2, 0], d[1, 0] - d[0, 1]]) / (4 * h)
        acc_world = (pa - 2 * pb + pc) / h**2 + np.array([0.0, 0.0, 9.81])
        return LidarImuSample(t, rb.T @ w_world + self.gyro_bias + self.rng.normal(0, 0.002, 3),
                              rb.T @ acc_world + self.rng.normal(0, 0.01, 3))

    def run(self, path: Path, t0: float, t1: float, odom: LidarOdometry,
            head: Callable[[float], np.ndarray] | None = None, imu_only_after: float = np.inf) -> None:
        """Frames [k/10, (k+1)/10) for t0 <= t < t1 (t0 a multiple of 0.1 s); IMU only after ``imu_only_after``."""
        per_batch = round(RATE * BATCH)
        pts, times = [], []
        for b in range(round(t0 / BATCH), round(t1 / BATCH)):
            t = b * BATCH
            if b % round(0.1 / BATCH) == 0 and pts:
                odom.on_frame(_frame(np.vstack(pts), np.concatenate(times)))
                pts, times = [], []
            odom.on_imu(self._imu(path, t, head))
            if t >= imu_only_after:
                continue
            self._set(path, t + BATCH, head)  # cast at the batch's end, like the emulator
            xyz, _ = self.caster.cast(self.sim.model, self.sim.data, self.pattern.directions(self._next, per_batch))
            stamps = t + np.arange(per_batch) / RATE
            self._next += per_batch
            hit = xyz.any(axis=1)
            pts.append(xyz[hit])
            times.append(stamps[hit])
        if pts and t1 <= imu_only_after:
            odom.on_frame(_frame(np.vstack(pts), np.concatenate(times)))


def _frame(points: np.ndarray, times: np.ndarray) -> LidarFrame:
    n = len(points)
    t0 = np.floor(times[0] * 10 + 1e-9) / 10 if n else 0.0
    return LidarFrame(points, times, np.zeros(n, np.uint8), np.zeros(n, np.uint8), t0, t0 + 0.1)


def spline_path(waypoints: list[tuple[float, float]], speed: float, stand_s: float,
                ramp_s: float = 0.5) -> tuple[Path, float]:
    """(path, length): stand, then walk the spline at ``speed`` after a linear ramp; yaw along the
    tangent, base height constant."""
    pts = np.asarray(waypoints, float)
    u = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    spline = CubicSpline(u, pts)
    fine = np.linspace(0, u[-1], 4000)
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(spline(fine), axis=0), axis=1))])

    def at(t: float) -> np.ndarray:
        tt = max(0.0, t - stand_s)
        s = speed * (tt**2 / (2 * ramp_s) if tt < ramp_s else tt - ramp_s / 2)
        uu = float(np.interp(min(s, arc[-1]), arc, fine))
        (x, y), (dx, dy) = spline(uu), spline(uu, 1)
        return pose(x, y, float(np.arctan2(dy, dx)))

    return at, float(arc[-1])


def odom_truth(path: Path, t: float) -> np.ndarray:
    """Ground-truth base pose in the odometry frame (the start base position and yaw, levelled)."""
    start = path(0.0)
    return np.linalg.inv(pose(*start[:2, 3], yaw_of(start[:3, :3]), z=start[2, 3], pitch=0.0)) @ path(t)


def yaw_of(r: np.ndarray) -> float:
    return float(np.arctan2(r[1, 0], r[0, 0]))


def quat_matrix(q: np.ndarray) -> np.ndarray:
    return Rotation.from_quat([q[1], q[2], q[3], q[0]]).as_matrix()


# --- the course: ~6 m past the wall and round the post ------------------------------------------
COURSE = [(1.4, -1.0), (2.75, -1.1), (4.0, -1.15), (4.9, -0.9), (5.35, 0.0), (4.8, 0.95)]
STAND_S, SPEED = 0.5, 0.6


@pytest.fixture(scope="module")
def course_run() -> dict:
    """The walk, scan poses, per-scan health; then 80 ms of IMU only (no frame) at walking speed."""
    path, length = spline_path(COURSE, SPEED, STAND_S)
    scans = []
    odom = LidarOdometry(OdometryConfig(), base_T_lidar(), on_scan=scans.append)
    healths = []
    scanner = Scanner("course")
    t_end = np.floor((STAND_S + length / SPEED - 0.5) * 10) / 10  # still walking
    for k in range(round(t_end * 10)):
        scanner.run(path, k / 10, (k + 1) / 10, odom)
        healths.append(odom.health())
    scanner.run(path, t_end, t_end + 0.085, odom, imu_only_after=t_end)
    return {"path": path, "odom": odom, "scans": scans, "healths": healths}


def test_course_drift_within_bounds_and_healthy(course_run: dict) -> None:
    path, scans = course_run["path"], course_run["scans"]
    assert len(scans) >= 90
    errors, yaw_errors = [], []
    for s in scans:
        truth = odom_truth(path, s.t)
        errors.append(np.linalg.norm(s.odom_T_base[:3, 3] - truth[:3, 3]))
        yaw_errors.append(abs(np.degrees(yaw_of(s.odom_T_base[:3, :3]) - yaw_of(truth[:3, :3]))))
    travelled = np.linalg.norm(np.diff([odom_truth(path, s.t)[:2, 3] for s in scans], axis=0), axis=1).sum()
    assert travelled > 5.0
    assert errors[-1] / travelled < 0.03 and max(errors) / travelled < 0.03
    assert max(yaw_errors) < 2.0
    h = course_run["healths"][-1]
    assert h["ok"] and h["flags"] == [] and h["gravity_aligned"] and h["scans"] == len(scans)
    assert h["counts"]["jump"] == 0 and h["counts"]["registration_failed"] == 0
    assert sum(x["ok"] for x in course_run["healths"]) > 0.9 * len(scans)
    assert 0.0 < h["last_scan_ms"] < 1000.0


def test_imu_propagation_gives_poses_between_scans(course_run: dict) -> None:
    path, odom = course_run["path"], course_run["odom"]
    t_scan = course_run["scans"][-1].t
    previous = None
    for i in range(1, 5):  # 50 Hz between the last scan and the next one that never comes
        t = t_scan + 0.02 * i
        stamp, pos, quat = odom.pose_at(t)
        truth = odom_truth(path, t)
        assert stamp == pytest.approx(t)
        assert np.linalg.norm(pos - truth[:3, 3]) < 0.05
        assert abs(np.degrees(yaw_of(quat_matrix(quat)) - yaw_of(truth[:3, :3]))) < 1.0
        if previous is not None:
            assert np.linalg.norm(pos - previous) == pytest.approx(SPEED * 0.02, rel=0.5)  # it moves
        previous = pos
    late = odom.pose_at(t_scan + 5.0)  # never extrapolated beyond max_propagation_s
    assert late[0] == pytest.approx(t_scan + odom.cfg.max_propagation_s)
    stamp_ns, pos, quat = odom.latest()  # at the newest IMU sample, on the host clock
    assert np.linalg.norm(quat) == pytest.approx(1.0) and pos.shape == (3,)
    assert isinstance(stamp_ns, int)


# --- health flags -----------------------------------------------------------------------------
def _static_odom(scene: str, seconds: float, cfg: OdometryConfig = OdometryConfig()) -> tuple[LidarOdometry, Scanner]:
    odom = LidarOdometry(cfg, base_T_lidar())
    scanner = Scanner(scene)
    here = lambda t: pose(1.0, -1.0, 0.0)  # noqa: E731 - course: the wall 1.5 m ahead
    scanner.run(here, 0.0, seconds, odom)
    return odom, scanner


def test_empty_and_broken_frames_raise_flags_not_exceptions() -> None:
    odom = LidarOdometry(OdometryConfig(), base_T_lidar())
    odom.on_frame(_frame(np.zeros((0, 3)), np.zeros(0)))
    h = odom.health()
    assert not h["ok"] and set(h["flags"]) == {"no_scan", "too_few_points"} and odom.pose_at(0.0) is None
    odom.on_frame(_frame(np.full((5000, 3), np.nan), np.linspace(0, 0.1, 5000)))  # no valid point
    assert "too_few_points" in odom.health()["flags"]
    pts = np.random.default_rng(0).uniform(-5, 5, (5000, 3))
    odom.on_frame(LidarFrame(pts, np.linspace(0, 0.1, 4000), np.zeros(5000, np.uint8), np.zeros(5000, np.uint8),
                             0.0, 0.1))  # times do not match the points
    h = odom.health()
    assert h["flags"] == ["no_scan", "registration_failed"] and h["counts"]["registration_failed"] == 1
    odom2, _ = _static_odom("course", 0.5)
    h = odom2.health()
    assert h["ok"] and h["scans"] == 5
    odom2.on_frame(_frame(np.zeros((10, 3)) + 3.0, np.linspace(0.5, 0.6, 10)))  # a near-empty frame later on
    h = odom2.health()
    assert not h["ok"] and h["flags"] == ["too_few_points"] and h["scans"] == 5
    assert odom2.pose_at(0.6) is not None  # the last good pose stays available


def test_open_floor_is_flagged_degenerate_and_holds_still() -> None:
    odom, _ = _static_odom("flat", 0.8)
    h = odom.health()
    assert "degenerate" in h["flags"] and h["sigma_m"] == np.inf
    _, pos, _ = odom.pose_at(0.8)
    assert np.linalg.norm(pos) < 0.03  # nothing constrains x, y: the prediction (standing) holds


def test_sudden_turn_is_flagged_as_jump() -> None:
    """The body turns 0.6 rad within one scan (a fall, a shove): the pose follows it and says so."""
    def turn(t: float) -> np.ndarray:
        return pose(1.0, -1.0, 6.0 * float(np.clip(t - 0.5, 0.0, 0.1)))

    odom = LidarOdometry(OdometryConfig(), base_T_lidar())
    scanner = Scanner("course")
    jumps = []
    for k in range(9):
        scanner.run(turn, k / 10, (k + 1) / 10, odom)
        jumps.append("jump" in odom.health()["flags"])
    assert jumps[5] and not any(jumps[:5]) and not any(jumps[7:])
    _, _, quat = odom.pose_at(0.9)
    assert abs(np.degrees(yaw_of(quat_matrix(quat)) - 0.6)) < 1.5


# --- head mount ---------------------------------------------------------------------------------
HEAD_ROBOT = ROBOT.with_lidar_mount("head")


def test_head_mount_extrinsic_follows_the_head_joints() -> None:
    sim = EmulatedRobot("flat", robot=HEAD_ROBOT)
    m, d = sim.model, sim.data
    base, site = m.body("base_link").id, m.site("lidar").id
    adr = [m.joint(n).qposadr[0] for n in ("zhead_1_joint", "zhead_2_joint")]
    seen = []
    for q in ([0.0, 0.0], [0.5, 0.0], [0.0, -0.3], [-0.4, 0.25]):
        d.qpos[adr] = q
        mujoco.mj_kinematics(m, d)
        rb, pb = d.xmat[base].reshape(3, 3), d.xpos[base]
        expected = np.eye(4)
        expected[:3, :3] = rb.T @ d.site_xmat[site].reshape(3, 3)
        expected[:3, 3] = rb.T @ (d.site_xpos[site] - pb)
        got = base_T_lidar(np.array(q), robot=HEAD_ROBOT)
        np.testing.assert_allclose(got, expected, atol=1e-5)  # the MJCF carries ~6 digits
        seen.append(got)
    assert np.linalg.norm(seen[1][:3, 3] - seen[0][:3, 3]) > 0.005 and not np.allclose(seen[1][:3, :3], seen[0][:3, :3])
    np.testing.assert_allclose(base_T_lidar(np.array([0.5, 0.0])), base_T_lidar())  # torso mount: constant


def test_head_motion_is_not_taken_for_base_motion() -> None:
    """The base stands still while the head yaws 0.3 rad and pitches 0.1 rad; the extrinsic callable
    reads the 'measured' angles, so the base pose stays put."""
    scanner = Scanner("course", robot=HEAD_ROBOT)
    odom = LidarOdometry(OdometryConfig(), lambda: base_T_lidar(scanner.q_head, robot=HEAD_ROBOT))

    def head(t: float) -> np.ndarray:
        u = float(np.clip((t - 0.5) / 3.0, 0.0, 1.0))
        return np.array([0.3 * u, -0.1 * u])

    here = lambda t: pose(1.0, -1.0, 0.0)  # noqa: E731
    for k in range(40):
        scanner.run(here, k / 10, (k + 1) / 10, odom, head=head)
    _, pos, quat = odom.pose_at(4.0)
    assert np.linalg.norm(pos) < 0.03
    assert abs(np.degrees(yaw_of(quat_matrix(quat)))) < 1.0
    assert odom.health()["counts"]["jump"] == 0


# --- terrain perception -----------------------------------------------------------------------------
def test_height_scan_on_flat_ground_after_a_few_scans() -> None:
    terrain = TerrainPerception()
    assert terrain.height_scan(np.zeros(3), 0.0) is None and not terrain.health()["ok"]
    odom = LidarOdometry(OdometryConfig(), base_T_lidar(), on_scan=terrain.on_scan)
    Scanner("flat").run(lambda t: pose(0.0, 0.0, 0.0), 0.0, 0.5, odom)
    _, pos, quat = odom.pose_at(0.5)
    yaw = yaw_of(quat_matrix(quat))
    stamp, h, unknown = terrain.heights(pos, yaw)
    truth = -HEIGHT  # the ground in the odometry frame: the levelled start base is HEIGHT above it
    assert np.abs(h - truth).max() < 0.05  # observed cells and the filled unknown ones alike
    assert (~unknown).sum() >= 20 and unknown.any()  # the torso mount cannot see under the robot
    stamp_ns, encoded = terrain.height_scan(pos, yaw)
    assert stamp_ns == stamp and encoded.shape == (187,)
    expected = np.clip(pos[2] - truth - 0.5, -1.0, 1.0) * 5.0
    assert np.abs(encoded - expected).max() < 0.25
    health = terrain.health()
    assert health["scans"] == 5 and health["unknown_fraction"] == pytest.approx(unknown.mean())
    assert health["flags"] == ["unknown_cells"] and not health["ok"]  # most of the footprint is unseen
