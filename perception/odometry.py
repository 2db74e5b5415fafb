"""LiDAR odometry for the MID-360: kiss-icp deskew and voxelisation, point-to-plane ICP with a gyro prior.

Frames. Each scan is moved into the base frame through the mount extrinsic (constant for the torso
mount, a function of the measured head angles for the head mount), so the registration tracks the
base itself: its first frame is the base at start and head motion does not disturb the prediction.
The odometry frame is the base frame at start, levelled by the mean accelerometer of the IMU
samples received before the first scan (yaw and position stay those of the start); the same
samples give the gyro bias when the robot is still. Without IMU samples it is the base frame at start.

Registration. kiss-icp's preprocessor deskews every point with its own time (times normalised per
scan, points moved to the last point's time) under the predicted motion, and its voxel filter
thins the scan. The prediction is constant velocity for translation and the integrated gyro for
rotation. ICP is point-to-plane against a map of planar voxel patches (``PlaneMap``) with a
Geman-McClure kernel, the gyro rotation as a prior term, and solution remapping for horizontal
directions no steep surface constrains (``point_to_plane``).

Why point-to-plane and not kiss-icp's own point-to-point ICP, and why 0.3 m plane patches: the
floor fills ~90 % of a scan and point-to-point ICP on it slides towards a standstill; the figures
are in ``docs/perception.md``.

Pose between scans (``pose_at``/``latest``): orientation integrates the bias-corrected gyro from
the last scan's orientation (with the last scan's extrinsic); position follows the last scan's
velocity. Both are valid for at most ``max_propagation_s`` after the last scan and the returned
stamp says so, so a stopped scan stream shows up as a stale pose in the runtime's watchdog.

Health (one scan's verdict; ``counts`` keeps the totals):
  * ``too_few_points``: fewer than ``min_points`` valid points after the range gates; skipped;
  * ``registration_failed``: an exception; the scan is skipped;
  * ``degenerate``: fewer than ``min_matches`` points matched to planes, or a horizontal
    direction the matched steep surfaces barely constrain: ``sigma_m`` = residual_sigma /
    sqrt(smallest eigenvalue of sum n_xy n_xy^T over them), the 1-sigma error of that direction
    per scan, above ``max_sigma_m``. An open floor gives inf, a corridor a large one;
  * ``jump``: translation or rotation between consecutive scans beyond ``max_step_m``/``max_step_rad``.
"""
from __future__ import annotations

import logging
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Callable

import numpy as np
from kiss_icp.preprocess import Preprocessor
from kiss_icp.voxelization import voxel_down_sample
from scipy.spatial.transform import Rotation

from drivers.kinematics import axis_rotation, link_frames, rpy_matrix
from drivers.livox.receiver import LidarFrame, LidarImuSample
from drivers.robot import ROBOT, RobotDescription, SensorMount

log = logging.getLogger(__name__)

FLAGS = ("no_scan", "too_few_points", "registration_failed", "degenerate", "jump")


@dataclass(frozen=True)
class OdometryConfig:
    voxel_size: float = 0.3  # m, plane-patch voxel of the map (measured, module docstring)
    source_voxel: float = 0.1  # m, scan thinning for registration and map insertion
    max_range: float = 20.0  # m; indoor. The map is pruned beyond it too
    min_range: float = 0.6  # m from the sensor: the robot's own arms and hands
    max_points_per_voxel: int = 100  # a patch stops learning once this full
    min_patch_points: int = 5
    max_flatness: float = 0.1  # smallest / middle patch eigenvalue: planar enough to register to
    level_snap_deg: float = 2.0  # patch normals this close to vertical are taken as exactly vertical
    kernel: float = 0.1  # m, Geman-McClure scale
    max_residual: float = 0.5  # m, point-to-plane gate
    max_iterations: int = 20
    convergence: float = 1e-4  # |increment|
    gyro_prior_sigma: float = 0.0003  # rad per scan: MEMS bias drift ~0.2 deg/s over 0.1 s
    min_eigenvalue: float = 3.0  # horizontal information (~ points on steep surfaces) to move a direction
    motion_prior_sigma: float = 0.015  # m per scan, constant-velocity translation prior (gait: ~1 cm)
    residual_sigma: float = 0.03  # m, point-to-plane noise: prior weighting and the sigma_m estimate
    max_threads: int = 1  # kiss-icp deskew threads
    still_gyro_std: float = 0.02  # rad/s; below it the start samples give the gyro bias
    min_points: int = 300
    min_matches: int = 100
    max_sigma_m: float = 0.05  # m, degenerate above this predicted weakest-direction error
    max_step_m: float = 0.25  # per scan: 2.5 m/s at 10 Hz
    max_step_rad: float = 0.3  # per scan: 170 deg/s at 10 Hz
    max_propagation_s: float = 0.3  # pose_at never extrapolates further from the last scan
    imu_buffer: int = 400  # samples kept (2 s at 200 Hz)


@dataclass(frozen=True)
class RegisteredScan:
    """One registered scan for mapping: all deskewed points in the odometry frame at time ``t``."""

    t: float  # sensor clock, s (the scan's last point)
    stamp_ns: int  # the same instant on the host's monotonic clock
    odom_T_base: np.ndarray  # (4, 4)
    sensor_origin: np.ndarray  # (3,) odometry frame
    points: np.ndarray  # (N, 3) odometry frame


def base_T_lidar(q_head: np.ndarray | None = None, mount: SensorMount | None = None,
                 robot: RobotDescription = ROBOT) -> np.ndarray:
    """4x4 LiDAR pose in the base frame; ``q_head`` (yaw, pitch) moves it only on a head-link mount."""
    mount = mount or robot.lidar_mount
    q = robot.default_q.copy()
    if q_head is not None:
        q[[robot.joint_names.index("zhead_1_joint"), robot.joint_names.index("zhead_2_joint")]] = q_head
    r_link, p_link = link_frames(q, robot)[mount.link]
    out = np.eye(4)
    out[:3, :3] = r_link @ rpy_matrix(mount.rpy)
    out[:3, 3] = p_link + r_link @ np.asarray(mount.pos)
    return out


def _exp(w: np.ndarray) -> np.ndarray:
    angle = float(np.linalg.norm(w))
    return np.eye(3) if angle < 1e-12 else axis_rotation(w / angle, angle)


def _angle(r: np.ndarray) -> float:
    return float(np.arccos(np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0)))


def _level(up_base: np.ndarray) -> np.ndarray:
    """Roll-pitch rotation (no yaw) taking the measured up direction in the base frame to +z."""
    ux, uy, uz = up_base / np.linalg.norm(up_base)
    return rpy_matrix((float(np.arctan2(uy, uz)), float(np.arctan2(-ux, np.hypot(uy, uz))), 0.0))


_OFFSET, _BITS = 1 << 20, 21  # voxel index packing: +-1M voxels per axis


def _keys(points: np.ndarray, res: float) -> np.ndarray:
    i = np.floor(points / res).astype(np.int64) + _OFFSET
    return (i[:, 0] << 2 * _BITS) | (i[:, 1] << _BITS) | i[:, 2]


def _centres(keys: np.ndarray, res: float) -> np.ndarray:
    mask = (1 << _BITS) - 1
    idx = np.stack([keys >> 2 * _BITS, (keys >> _BITS) & mask, keys & mask], axis=1) - _OFFSET
    return (idx + 0.5) * res


class PlaneMap:
    """Voxel patches (count, sum, sum of outer products) with their plane (mean, normal, planar?).

    Normals within ``level_snap_deg`` of ``up`` are snapped to it: real floors are level to well
    under that, and the patches' noise tilt would otherwise give an open floor a false grip on x and y.
    """

    def __init__(self, cfg: OdometryConfig, up: np.ndarray) -> None:
        self.cfg = cfg
        self.up = up / np.linalg.norm(up)
        self.horizontal = np.linalg.svd(self.up[None])[2][1:].T  # (3, 2): an orthonormal basis of the level plane
        self.keys = np.zeros(0, np.int64)  # sorted
        self._n = np.zeros(0)
        self._s = np.zeros((0, 3))
        self._ss = np.zeros((0, 3, 3))
        self.mean = np.zeros((0, 3))
        self.normal = np.zeros((0, 3))
        self.planar = np.zeros(0, bool)

    def __len__(self) -> int:
        return len(self.keys)

    def insert(self, points: np.ndarray) -> None:
        cfg = self.cfg
        uk, inv = np.unique(_keys(points, cfg.voxel_size), return_inverse=True)
        inv = inv.ravel()
        pos = np.searchsorted(self.keys, uk)
        inside = pos < len(self.keys)
        new = np.ones(len(uk), bool)
        new[inside] = self.keys[pos[inside]] != uk[inside]
        if new.any():
            at = pos[new]
            self.keys = np.insert(self.keys, at, uk[new])
            self._n = np.insert(self._n, at, 0.0)
            self._s = np.insert(self._s, at, 0.0, axis=0)
            self._ss = np.insert(self._ss, at, 0.0, axis=0)
            self.mean = np.insert(self.mean, at, 0.0, axis=0)
            self.normal = np.insert(self.normal, at, 0.0, axis=0)
            self.planar = np.insert(self.planar, at, False)
        slot = np.searchsorted(self.keys, uk)[inv]
        room = self._n[slot] < cfg.max_points_per_voxel
        slot, points = slot[room], points[room]
        np.add.at(self._n, slot, 1.0)
        np.add.at(self._s, slot, points)
        np.add.at(self._ss, slot, points[:, :, None] * points[:, None, :])
        touched = np.unique(slot)
        n = self._n[touched]
        mean = self._s[touched] / n[:, None]
        cov = self._ss[touched] / n[:, None, None] - mean[:, :, None] * mean[:, None, :]
        eigval, eigvec = np.linalg.eigh(cov)
        normal = eigvec[:, :, 0]
        along = normal @ self.up
        level = np.abs(along) > np.cos(np.radians(cfg.level_snap_deg))
        normal[level] = np.sign(along[level])[:, None] * self.up
        self.mean[touched], self.normal[touched] = mean, normal
        self.planar[touched] = (n >= cfg.min_patch_points) & (eigval[:, 0] < cfg.max_flatness * eigval[:, 1])

    def prune(self, centre: np.ndarray, radius: float) -> None:
        keep = np.linalg.norm(_centres(self.keys, self.cfg.voxel_size) - centre, axis=1) <= radius
        if not keep.all():
            for name in ("keys", "_n", "_s", "_ss", "mean", "normal", "planar"):
                setattr(self, name, getattr(self, name)[keep])

    def match(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Indices of the points whose voxel holds a plane, and those patches."""
        k = _keys(points, self.cfg.voxel_size)
        slot = np.minimum(np.searchsorted(self.keys, k), len(self.keys) - 1)
        hit = np.flatnonzero((self.keys[slot] == k) & self.planar[slot])
        return hit, slot[hit]


def point_to_plane(plane_map: PlaneMap, source: np.ndarray, guess: np.ndarray, cfg: OdometryConfig,
                   rot_prior: np.ndarray | None = None) -> tuple[np.ndarray, float, int]:
    """Gauss-Newton on point-to-plane residuals: (pose, horizontal information, matches).

    Increments rotate about the current position, so translation and rotation decouple. Priors:
    the predicted translation with weight (residual_sigma / motion_prior_sigma)^2 and ``rot_prior``
    (the gyro) with (residual_sigma / gyro_prior_sigma)^2. A horizontal direction with less than
    ``min_eigenvalue`` of that information does not move at all (solution remapping, Zhang et al.,
    ICRA 2016): floors and ramps cannot see it, and the few-degree tilt noise of their patches would
    otherwise push it a few cm per scan.
    The horizontal information is the smallest eigenvalue of sum(n_xy n_xy^T) over matches on
    steep surfaces (|n_xy| > 0.5): about the number of points that pin the weakest horizontal direction.
    """
    pose = guess.copy()
    w_t = (cfg.residual_sigma / cfg.motion_prior_sigma) ** 2
    w_r = (cfg.residual_sigma / cfg.gyro_prior_sigma) ** 2
    horizontal, matched = 0.0, 0
    for _ in range(cfg.max_iterations):
        p = source @ pose[:3, :3].T + pose[:3, 3]
        hit, slot = plane_map.match(p)
        p, n = p[hit], plane_map.normal[slot]
        r = np.einsum("ij,ij->i", n, p - plane_map.mean[slot])
        gate = np.abs(r) < cfg.max_residual
        p, n, r = p[gate], n[gate], r[gate]
        matched = len(r)
        w = (cfg.kernel**2 / (cfg.kernel**2 + r**2)) ** 2
        jac = np.hstack([n, np.cross(p - pose[:3, 3], n)])
        h = (jac * w[:, None]).T @ jac
        g = (jac * w[:, None]).T @ r
        n_level = n @ plane_map.horizontal
        steep = n_level[np.linalg.norm(n_level, axis=1) > 0.5]
        eigval, eigvec = np.linalg.eigh(steep.T @ steep)
        horizontal = float(eigval[0])
        weak = plane_map.horizontal @ eigvec[:, eigval < cfg.min_eigenvalue]  # unseen by steep surfaces
        h[:3, :3] += w_t * np.eye(3)
        g[:3] += w_t * (pose[:3, 3] - guess[:3, 3])
        if rot_prior is not None:
            h[3:, 3:] += w_r * np.eye(3)
            g[3:] += w_r * Rotation.from_matrix(pose[:3, :3] @ rot_prior.T).as_rotvec()
        step = -np.linalg.solve(h, g)
        step[:3] -= weak @ (weak.T @ step[:3])  # such directions keep the prediction
        pose[:3, :3] = _exp(step[3:]) @ pose[:3, :3]
        pose[:3, 3] += step[:3]
        if np.linalg.norm(step) < cfg.convergence:
            break
    return pose, horizontal, matched


class _ClockOffset:
    """Host monotonic minus sensor time, as the least-delayed arrival; it may rise by 100 ppm to follow drift."""

    DRIFT = 1e-4

    def __init__(self) -> None:
        self._offset: float | None = None
        self._host: float = 0.0

    def update(self, sensor_t: float) -> None:
        host = time.monotonic()
        sample = host - sensor_t
        if self._offset is None:
            self._offset = sample
        else:
            self._offset = min(self._offset + self.DRIFT * (host - self._host), sample)
        self._host = host

    def to_ns(self, sensor_t: float) -> int:
        return round((sensor_t + (self._offset or 0.0)) * 1e9)


@dataclass
class _Registration:
    t: float
    b0_T_b: np.ndarray
    b_T_l: np.ndarray
    deskewed: np.ndarray  # base frame at t, all points
    matches: int
    sigma_m: float


class LidarOdometry:
    """Feed ``on_frame``/``on_imu`` (LivoxReceiver callbacks); read ``pose_at``, ``latest``, ``health``.

    ``mount_extrinsic``: base_T_lidar (4, 4), or a callable returning it now (head mount: built
    from the measured head angles by ``base_T_lidar(q_head)``). It is read once per scan: the gyro
    prior over a scan interval uses the extrinsics at both ends, so head motion between scans is
    not mistaken for base motion, but head motion within a scan is not deskewed.
    ``on_scan`` receives every registered scan (e.g. ``TerrainPerception.on_scan``), on the caller's thread.
    """

    label = "lidar_odometry"

    def __init__(self, cfg: OdometryConfig, mount_extrinsic: Callable[[], np.ndarray] | np.ndarray,
                 on_scan: Callable[[RegisteredScan], None] | None = None) -> None:
        self.cfg = cfg
        self._extrinsic = mount_extrinsic if callable(mount_extrinsic) else (lambda: np.asarray(mount_extrinsic))
        self._on_scan = on_scan
        self._deskew = Preprocessor(cfg.max_range, 0.0, True, cfg.max_threads)
        self._map: PlaneMap | None = None  # made at the first scan, once "up" is known
        self._b0_T_b = np.eye(4)  # registration state, guarded by _register_lock
        self._delta = np.eye(4)  # motion over the last scan interval (constant-velocity model)
        self._register_lock = threading.Lock()
        self._lock = threading.Lock()  # everything below
        self._clock = _ClockOffset()
        self._rot_bl = np.asarray(self._extrinsic())[:3, :3]  # at the last scan
        self._imu: deque[tuple[float, np.ndarray, np.ndarray]] = deque(maxlen=cfg.imu_buffer)  # t, gyro, acc (sensor)
        self._gyro_bias = np.zeros(3)  # sensor frame
        self._odom_T_b0: np.ndarray | None = None
        self._scan: tuple[float, np.ndarray, np.ndarray] | None = None  # t, odom_T_base, velocity
        self._prop: tuple[float, np.ndarray] = (0.0, np.eye(3))  # propagated (t, odom_R_lidar) cache
        self._health = {"ok": False, "flags": ["no_scan"], "last_scan_ms": None, "scans": 0, "matches": 0,
                        "sigma_m": None, "gravity_aligned": False, "counts": dict.fromkeys(FLAGS[1:], 0)}

    # --- inputs ------------------------------------------------------------------------------
    def on_imu(self, sample: LidarImuSample) -> None:
        with self._lock:
            self._clock.update(sample.t)
            self._imu.append((sample.t, np.asarray(sample.gyro, np.float64), np.asarray(sample.acc, np.float64)))
            if self._scan is not None and sample.t > self._prop[0]:
                self._prop = (sample.t, self._integrate(*self._prop, sample.t))

    def on_frame(self, frame: LidarFrame) -> None:
        """Register one frame. Failures become health flags, never exceptions (one from ``on_scan`` propagates)."""
        with self._register_lock:
            t0 = time.perf_counter()
            flags: set[str] = set()
            reg = None
            try:
                reg = self._register(frame, flags)
            except Exception:  # noqa: BLE001 - a bad scan must not kill the receive thread
                flags.add("registration_failed")
                if not self._health["counts"]["registration_failed"]:
                    log.exception("LiDAR registration failed (further failures are only counted)")
            scan = self._commit(reg, flags, 1e3 * (time.perf_counter() - t0))
        if scan is not None and self._on_scan is not None:
            self._on_scan(scan)

    def _register(self, frame: LidarFrame, flags: set[str]) -> _Registration | None:
        cfg = self.cfg
        pts, times = np.asarray(frame.points, np.float64), np.asarray(frame.times, np.float64)
        r = np.linalg.norm(pts, axis=1)
        keep = np.isfinite(r) & (r >= cfg.min_range) & (r <= cfg.max_range) & np.isfinite(times)
        if keep.sum() < cfg.min_points:
            flags.add("too_few_points")
            return None
        pts, times = pts[keep], times[keep]
        t = float(times.max())
        b_T_l = np.asarray(self._extrinsic(), np.float64)
        pts_b = pts @ b_T_l[:3, :3].T + b_T_l[:3, 3]
        delta, rot_prior = self._delta.copy(), None
        with self._lock:
            if self._odom_T_b0 is None:
                self._odom_T_b0 = self._alignment(t, b_T_l[:3, :3])
                self._map = PlaneMap(cfg, self._odom_T_b0[2, :3])  # odometry +z in the start base frame
            if self._scan is not None and self._imu and self._imu[-1][0] >= t - 0.02:
                # the sensor's rotation over the interval, seen from the base at both ends (head motion)
                delta[:3, :3] = self._rot_bl @ self._integrate(self._scan[0], np.eye(3), t) @ b_T_l[:3, :3].T
                rot_prior = self._b0_T_b[:3, :3] @ delta[:3, :3]
        deskewed = self._deskew.preprocess(pts_b, times, delta)
        source = voxel_down_sample(deskewed, cfg.source_voxel)
        guess = self._b0_T_b @ delta
        if len(self._map):
            pose, horizontal, matches = point_to_plane(self._map, source, guess, cfg, rot_prior)
            sigma_m = cfg.residual_sigma / np.sqrt(horizontal) if horizontal > 0 else float("inf")
            if matches < cfg.min_matches or sigma_m > cfg.max_sigma_m:
                flags.add("degenerate")
        else:
            pose, matches, sigma_m = guess, 0, float("nan")  # the first scan starts the map
        self._map.insert(source @ pose[:3, :3].T + pose[:3, 3])
        self._map.prune(pose[:3, 3], cfg.max_range)
        self._delta = np.linalg.inv(self._b0_T_b) @ pose
        self._b0_T_b = pose
        return _Registration(t, pose.copy(), b_T_l, deskewed, matches, sigma_m)

    def _commit(self, reg: _Registration | None, flags: set[str], ms: float) -> RegisteredScan | None:
        cfg = self.cfg
        with self._lock:
            h = self._health
            h["last_scan_ms"] = ms
            scan = None
            if reg is not None:
                t = reg.t
                self._clock.update(t)
                odom_T_b = self._odom_T_b0 @ reg.b0_T_b
                velocity = np.zeros(3)
                if self._scan is not None and t > self._scan[0]:
                    t_prev, prev, _ = self._scan
                    step = np.linalg.inv(prev) @ odom_T_b
                    if np.linalg.norm(step[:3, 3]) > cfg.max_step_m or _angle(step[:3, :3]) > cfg.max_step_rad:
                        flags.add("jump")
                    velocity = (odom_T_b[:3, 3] - prev[:3, 3]) / (t - t_prev)
                self._scan = (t, odom_T_b, velocity)
                self._rot_bl = reg.b_T_l[:3, :3]
                t_imu = max(t, self._imu[-1][0]) if self._imu else t
                self._prop = (t_imu, self._integrate(t, odom_T_b[:3, :3] @ self._rot_bl, t_imu))
                h["scans"] += 1
                h["matches"], h["sigma_m"] = reg.matches, reg.sigma_m
                o_T_l = odom_T_b @ reg.b_T_l
                scan = RegisteredScan(t, self._clock.to_ns(t), odom_T_b.copy(), o_T_l[:3, 3].copy(),
                                      reg.deskewed @ odom_T_b[:3, :3].T + odom_T_b[:3, 3])
            elif self._scan is None:
                flags.add("no_scan")
            for f in flags - {"no_scan"}:
                h["counts"][f] += 1
            h["flags"] = sorted(flags)
            h["ok"] = not flags
            return scan

    def _alignment(self, t: float, rot_bl: np.ndarray) -> np.ndarray:
        """odom_T_base0: level the start frame with the mean specific force of the samples up to ``t``,
        and take the gyro bias from them if the robot was still."""
        out = np.eye(4)
        start = [(g, a) for ti, g, a in self._imu if ti <= t]
        if start:
            gyro, acc = (np.array(v) for v in zip(*start))
            out[:3, :3] = _level(rot_bl @ acc.mean(axis=0))
            self._health["gravity_aligned"] = True
            if len(start) > 1 and gyro.std(axis=0).max() < self.cfg.still_gyro_std:
                self._gyro_bias = gyro.mean(axis=0)
        return out

    # --- outputs -----------------------------------------------------------------------------
    def _integrate(self, t0: float, rot: np.ndarray, t1: float) -> np.ndarray:
        """Sensor orientation at ``t1`` from ``rot`` at ``t0``: buffered gyro samples (zero-order hold
        on each sample over the interval ending at it), then the newest rate held beyond the last sample."""
        t, w = t0, np.zeros(3)
        for ti, wi, _ in self._imu:
            if ti <= t0:
                continue
            w = wi - self._gyro_bias
            if ti >= t1:
                break
            rot, t = rot @ _exp(w * (ti - t)), ti
        return rot @ _exp(w * (t1 - t)) if t1 > t else rot

    def pose_at(self, t: float) -> tuple[float, np.ndarray, np.ndarray] | None:
        """(stamp, position (3,), quaternion wxyz (4,)) of the base in the odometry frame at sensor time
        ``t``, clamped to [last scan, last scan + max_propagation_s]; the stamp is the clamped time."""
        with self._lock:
            if self._scan is None:
                return None
            t_k, odom_T_b, velocity = self._scan
            t = min(max(t, t_k), t_k + self.cfg.max_propagation_s)
            start = self._prop if self._prop[0] <= t else (t_k, odom_T_b[:3, :3] @ self._rot_bl)
            rot = self._integrate(*start, t) @ self._rot_bl.T
            pos = odom_T_b[:3, 3] + velocity * (t - t_k)
        x, y, z, w = Rotation.from_matrix(rot).as_quat()
        return t, pos, np.array([w, x, y, z])

    def latest(self) -> tuple[int, np.ndarray, np.ndarray] | None:
        """(stamp_ns host monotonic, position, quaternion wxyz) at the newest IMU sample (runtime PoseSource)."""
        with self._lock:
            if self._scan is None:
                return None
            t = max(self._scan[0], self._imu[-1][0]) if self._imu else self._scan[0]
        pose = self.pose_at(t)
        if pose is None:
            return None
        with self._lock:
            stamp_ns = self._clock.to_ns(pose[0])
        return stamp_ns, pose[1], pose[2]

    def health(self) -> dict:
        """``ok``, ``flags`` (of the last scan), ``last_scan_ms``, ``scans`` and diagnostics."""
        with self._lock:
            h = dict(self._health)
            h["flags"], h["counts"] = list(h["flags"]), dict(h["counts"])
            return h
