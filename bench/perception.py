"""Perception bench: LiDAR odometry against emulator ground truth, elevation map against exact terrain.

    python -m bench.perception [--laps 2] [--voxels 0.3[,0.5,...]] [--point-rate 200000] [--no-udp]

Odometry: the robot body is moved kinematically (qpos + mj_forward every 5 ms, constant base
height, the standing pose's pitch) along a smooth closed loop around the course's wall and post,
at 0.6 m/s after a 0.5 s stand and a 1 s speed ramp. The emulated MID-360 (``Mid360Emulator``,
torso mount, native 200k pts/s, per-point times, 2 cm range noise) ray-casts its packets; they
are decoded and cut into 10 Hz frames in-process (``FrameAssembler``, no sockets) and fed to one
``LidarOdometry`` per voxel size. The sensor's IMU (gyro, specific force, from the scripted motion,
with noise and bias) goes through the same packets. One 3 s segment also runs in real time
through loopback UDP into ``LivoxReceiver(on_frame=..., on_imu=...)`` at the emulator's default
point rate. Drift is the final position error over the distance walked; the loop ends where it
started, so the maximum error along the way is printed too.

Elevation: on flat, slope_up and stairs_up (the robot on the feature), the height-scan heights
(unknown cells filled as ``perception.mapping`` documents) against ``Scene.height_at`` at the
same points: after standing 1 s with odometry poses, and after walking 2 m in and standing 1 s
with ground-truth poses (those scenes give the odometry nothing steep to hold on to, see the
degenerate share), which measures the map itself.

Prints one line per figure and a final JSON line. Timings depend on the machine's load.
"""
from __future__ import annotations

import sys as _sys
from pathlib import Path as _Path

_sys.path[0] = str(_Path(__file__).resolve().parents[1])  # run as a script, this file would shadow the package

import argparse
import json
import time
from typing import Callable

import mujoco
import numpy as np
from scipy.interpolate import CubicSpline
from scipy.spatial.transform import Rotation

from drivers.kinematics import rpy_matrix, standing_base_pose
from drivers.livox import ImuPacket, LidarFrame, LidarImuSample, LivoxReceiver, decode
from drivers.livox.codec import G
from drivers.livox.receiver import FrameAssembler
from perception.mapping import TerrainPerception
from perception.odometry import LidarOdometry, OdometryConfig, RegisteredScan, base_T_lidar
from sim_hw.lidar import DEFAULT_POINT_RATE, NATIVE_POINT_RATE, LivoxUdpSender, Mid360Emulator, RayCaster
from sim_hw.physics import EmulatedRobot
from sim_hw.geometry import Scene
from sim_hw.scenes import build_scene

TICK_S = 0.005  # pose update and emulator batch
# Around the wall (x 2.55..2.95, |y| < 0.6) and outside the post (4.3, -0.5), between the ramp
# (y > 1.5) and the steps (y < -1.5); counter-clockwise, starting on the south run heading +x.
LOOP = np.array([(1.4, -1.0), (2.75, -1.1), (4.0, -1.15), (4.9, -0.9), (5.35, 0.0), (4.8, 0.95), (3.6, 1.05),
                 (2.75, 1.05), (1.4, 1.0), (0.1, 0.8), (-0.5, 0.0), (0.1, -0.8)])
BASE_HEIGHT, BASE_PITCH = standing_base_pose()
PosePath = Callable[[float], np.ndarray]  # t -> world_T_base (4, 4)


def _pose(x: float, y: float, z: float, yaw: float, pitch: float = BASE_PITCH) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = rpy_matrix((0.0, pitch, yaw))
    out[:3, 3] = x, y, z
    return out


class LoopPath:
    """A periodic spline through ``LOOP``, walked ``laps`` times: stand, cosine speed ramp, cruise, stop."""

    def __init__(self, laps: float = 2.0, speed: float = 0.6, stand_s: float = 0.5, ramp_s: float = 1.0) -> None:
        pts = np.vstack([LOOP, LOOP[:1]])
        u = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
        self._spline = CubicSpline(u, pts, bc_type="periodic")
        fine = np.linspace(0.0, u[-1], 20_000)
        arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(self._spline(fine), axis=0), axis=1))])
        self._lap_u, self._lap_s = u[-1], arc[-1]
        self._u_of_s = lambda s: np.interp(s % arc[-1], arc, fine) + (s // arc[-1]) * u[-1]
        self.length = laps * arc[-1]
        cruise_s = (self.length - speed * ramp_s) / speed  # two half-ramps cover speed * ramp_s
        self.duration = stand_s + 2 * ramp_s + cruise_s + stand_s
        t = np.arange(0.0, self.duration + TICK_S, 1e-3)
        ramp = lambda tt: 0.5 - 0.5 * np.cos(np.pi * np.clip(tt / ramp_s, 0.0, 1.0))  # noqa: E731
        v = speed * ramp(t - stand_s) * ramp(stand_s + 2 * ramp_s + cruise_s - t)
        self._t, self._s = t, np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * 1e-3)])

    def distance(self, t: float) -> float:
        return float(np.interp(t, self._t, self._s))

    def __call__(self, t: float) -> np.ndarray:
        u = self._u_of_s(self.distance(t)) % self._lap_u
        (x, y), (dx, dy) = self._spline(u), self._spline(u, 1)
        return _pose(x, y, BASE_HEIGHT, float(np.arctan2(dy, dx)))


class InProcessLink:
    """The sensor's UDP packets decoded and framed in-process, as LivoxReceiver does, without sockets."""

    def __init__(self, on_frame: Callable[[LidarFrame], None], on_imu: Callable[[LidarImuSample], None]) -> None:
        self._on_frame, self._on_imu = on_frame, on_imu
        self._assembler = FrameAssembler(0.1)

    def send_points(self, packet: bytes) -> None:
        pkt = decode(packet)
        keep = pkt.xyz.any(axis=1)
        for frame in self._assembler.add(pkt.xyz[keep], pkt.point_times()[keep], pkt.reflectivity[keep],
                                         pkt.tag[keep]):
            self._on_frame(frame)

    def send_imu(self, packet: bytes) -> None:
        pkt = decode(packet)
        assert isinstance(pkt, ImuPacket)
        self._on_imu(LidarImuSample(pkt.header.timestamp_ns * 1e-9, pkt.gyro, pkt.acc_g * G))

    def flush(self) -> None:
        frame = self._assembler.flush()
        if frame is not None:
            self._on_frame(frame)


class ScriptedScanner:
    """Moves the robot along ``path`` in a scene and runs the emulated MID-360 and its IMU on ``sender``."""

    def __init__(self, scene: Scene, path: PosePath, sender: LivoxUdpSender | InProcessLink,
                 point_rate: float = NATIVE_POINT_RATE, seed: int = 0) -> None:
        self.robot = EmulatedRobot(scene)
        self.path = path
        self.emulator = Mid360Emulator(sender, point_rate=point_rate, caster=RayCaster(seed=seed))
        self._b_T_l = base_T_lidar()
        self._rng = np.random.default_rng(seed)
        self._gyro_bias, self._acc_bias = self._rng.normal(0, 0.001, 3), self._rng.normal(0, 0.02, 3)

    def lidar_pose(self, t: float) -> np.ndarray:
        return self.path(t) @ self._b_T_l

    def imu(self, t: float, h: float = 1e-3) -> tuple[np.ndarray, np.ndarray]:
        """Sensor-frame gyro (rad/s) and specific force (m/s^2) from the scripted motion, with noise."""
        a, b, c = self.lidar_pose(t - h), self.lidar_pose(t), self.lidar_pose(t + h)
        d = c[:3, :3] @ a[:3, :3].T
        w_world = np.array([d[2, 1] - d[1, 2], d[0, 2] - d[2, 0], d[1, 0] - d[0, 1]]) / (2 * 2 * h)  # small angle
        acc_world = (a[:3, 3] - 2 * b[:3, 3] + c[:3, 3]) / h**2 + np.array([0.0, 0.0, 9.81])
        r = b[:3, :3].T
        return (r @ w_world + self._gyro_bias + self._rng.normal(0, 0.002, 3),
                r @ acc_world + self._acc_bias + self._rng.normal(0, 0.01, 3))

    def run(self, t_end: float, realtime: bool = False) -> None:
        """Sim time 0 .. t_end in 5 ms ticks; ``realtime`` paces the ticks to the wall clock."""
        m, d = self.robot.model, self.robot.data
        wall0 = time.monotonic()
        for tick in range(round(t_end / TICK_S) + 1):
            t = tick * TICK_S
            pose = self.path(t)
            d.qpos[:3] = pose[:3, 3]
            mujoco.mju_mat2Quat(d.qpos[3:7], pose[:3, :3].ravel())
            mujoco.mj_forward(m, d)
            self.emulator.emit_imu(t, *self.imu(t))
            self.emulator.step(m, d, t)
            if realtime:
                time.sleep(max(0.0, wall0 + t - time.monotonic()))


def _odom_T_world(path: PosePath) -> np.ndarray:
    """The odometry frame in the world: the start base position with its yaw, levelled."""
    start = path(0.0)
    yaw = float(np.arctan2(start[1, 0], start[0, 0]))
    return np.linalg.inv(_pose(*start[:3, 3], yaw, pitch=0.0))


def _yaw(r: np.ndarray) -> float:
    return float(np.arctan2(r[1, 0], r[0, 0]))


def _pct(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else float("nan")


class _Track:
    """Registered poses and per-frame timings of one odometry instance."""

    def __init__(self, cfg: OdometryConfig) -> None:
        self.poses: list[tuple[float, np.ndarray]] = []
        self.ms: list[float] = []
        self.odom = LidarOdometry(cfg, base_T_lidar(), on_scan=self._scan)

    def _scan(self, scan: RegisteredScan) -> None:
        self.poses.append((scan.t, scan.odom_T_base))

    def on_frame(self, frame: LidarFrame) -> None:
        self.odom.on_frame(frame)
        self.ms.append(self.odom.health()["last_scan_ms"])


def score_track(track: _Track, path: LoopPath) -> dict:
    o_T_w = _odom_T_world(path)
    err, yaw_err = [], []
    for t, est in track.poses:
        truth = o_T_w @ path(t)
        err.append(float(np.linalg.norm(est[:3, 3] - truth[:3, 3])))
        yaw_err.append(float(np.degrees(np.angle(np.exp(1j * (_yaw(est[:3, :3]) - _yaw(truth[:3, :3])))))))
    dist = path.distance(track.poses[-1][0])
    h = track.odom.health()
    return {"distance_m": dist, "scans": len(track.poses), "frames": len(track.ms),
            "drift_pct": 100 * err[-1] / dist, "max_err_pct": 100 * max(err) / dist,
            "yaw_deg_per_10m": abs(yaw_err[-1]) / dist * 10, "max_yaw_err_deg": max(map(abs, yaw_err)),
            "scan_ms_p50": _pct(track.ms, 50), "scan_ms_p99": _pct(track.ms, 99),
            "keeps_up_10hz": _pct(track.ms, 99) < 100.0, "flag_counts": h["counts"],
            "gravity_aligned": h["gravity_aligned"]}


def bench_odometry(laps: float, voxels: list[float], point_rate: float) -> dict[str, dict]:
    path = LoopPath(laps)
    tracks = {v: _Track(OdometryConfig(voxel_size=v)) for v in voxels}

    def on_frame(frame: LidarFrame) -> None:
        for tr in tracks.values():
            tr.on_frame(frame)

    def on_imu(sample: LidarImuSample) -> None:
        for tr in tracks.values():
            tr.odom.on_imu(sample)

    link = InProcessLink(on_frame, on_imu)
    t0 = time.perf_counter()
    ScriptedScanner(build_scene("course"), path, link, point_rate).run(path.duration)
    link.flush()
    print(f"course loop: {path.length:.1f} m in {path.duration:.1f} s sim, {time.perf_counter() - t0:.0f} s wall, "
          f"{point_rate:.0f} pts/s")
    out = {}
    for v, tr in tracks.items():
        s = out[f"{v:g}"] = score_track(tr, path)
        print(f"odometry v={v:g} m: drift {s['drift_pct']:.3f} % of {s['distance_m']:.1f} m "
              f"(max {s['max_err_pct']:.3f} %), yaw {s['yaw_deg_per_10m']:.3f} deg/10 m "
              f"(max err {s['max_yaw_err_deg']:.2f} deg), scan p50 {s['scan_ms_p50']:.1f} ms "
              f"p99 {s['scan_ms_p99']:.1f} ms, keeps up at 10 Hz: {s['keeps_up_10hz']}, "
              f"flags {s['flag_counts']}")
    return out


def bench_udp(seconds: float, voxel: float) -> dict:
    """The first ``seconds`` of the loop through real loopback UDP and LivoxReceiver, in real time."""
    path = LoopPath()
    track = _Track(OdometryConfig(voxel_size=voxel))
    receiver = LivoxReceiver("127.0.0.1", 0, 0, on_frame=track.on_frame, on_imu=track.odom.on_imu, frame_queue=0,
                             imu_queue=0)
    with receiver:
        sender = LivoxUdpSender("127.0.0.1", receiver.point_address[1], receiver.imu_address[1])
        try:
            ScriptedScanner(build_scene("course"), path, sender, DEFAULT_POINT_RATE).run(seconds, realtime=True)
            latest = track.odom.latest()  # as the runtime reads it, while the stream is live
            age_ms = None if latest is None else (time.monotonic_ns() - latest[0]) / 1e6
            time.sleep(0.5)  # idle flush of the last frame
        finally:
            sender.close()
    counters = receiver.counters
    s = score_track(track, path)
    out = {"frames": counters["frames"], "scans": s["scans"], "err_m": s["drift_pct"] * s["distance_m"] / 100,
           "distance_m": s["distance_m"], "pose_age_ms": age_ms, "health_ok": track.odom.health()["ok"],
           "late_points": counters["late_points"], "gaps": counters["gaps"],
           "callback_errors": counters["callback_errors"]}
    print(f"udp segment: {seconds:g} s real time, {out['frames']} frames -> {out['scans']} scans, "
          f"error {out['err_m'] * 100:.1f} cm after {out['distance_m']:.2f} m, health ok {out['health_ok']}, "
          f"pose age {out['pose_age_ms']:.1f} ms, gaps {out['gaps']}, late points {out['late_points']}, "
          f"callback errors {out['callback_errors']}")
    return out


ELEVATION_SITES = {"flat": (0.0, 0.0), "slope_up": (3.0, 0.0), "slope_down": (2.75, 0.0), "stairs_up": (2.2, 0.0),
                   "stairs_down": (2.0, 0.0), "beam": (2.5, 0.0)}  # on the feature


class WalkIn:
    """Stand ``stand_s``, walk ``approach_m`` along +x to the site (1 - cos speed profile peaking at
    ``speed``) and stand there; the base keeps its height above the terrain under the feet (+-0.15 m)."""

    def __init__(self, scene: Scene, site: tuple[float, float], approach_m: float, speed: float = 0.8,
                 stand_s: float = 0.3) -> None:
        self.scene, self.site, self.approach_m = scene, site, approach_m
        self._stand_s = stand_s if approach_m else 0.0
        self.t_arrive = self._stand_s + 2.0 * approach_m / speed  # the profile peaks at twice its mean

    def x(self, t: float) -> float:
        if t >= self.t_arrive or not self.approach_m:
            return self.site[0]
        u = np.clip((t - self._stand_s) / (self.t_arrive - self._stand_s), 0.0, 1.0)
        return self.site[0] - self.approach_m * (1.0 - (u - np.sin(2 * np.pi * u) / (2 * np.pi)))

    def __call__(self, t: float) -> np.ndarray:
        x, y = self.x(t), self.site[1]
        ground = float(np.mean(self.scene.height_at(x + np.linspace(-0.15, 0.15, 7), np.full(7, y))))
        return _pose(x, y, ground + BASE_HEIGHT, 0.0)


class _TruePoseMapper:
    """Feeds TerrainPerception with frames registered by the ground truth (pose per 5 ms cast batch)."""

    def __init__(self, terrain: TerrainPerception, scanner: ScriptedScanner, o_T_w: np.ndarray) -> None:
        self.terrain, self.scanner, self.o_T_w = terrain, scanner, o_T_w

    def on_frame(self, frame: LidarFrame) -> None:
        batch = np.ceil(frame.times / TICK_S - 1e-6).astype(np.int64)  # cast at the batch's end tick
        points = np.empty_like(frame.points)
        for b in np.unique(batch):
            sel = batch == b
            o_T_l = self.o_T_w @ self.scanner.lidar_pose(b * TICK_S)
            points[sel] = frame.points[sel] @ o_T_l[:3, :3].T + o_T_l[:3, 3]
        t = float(frame.times.max())
        self.terrain.on_scan(RegisteredScan(t, 0, self.o_T_w @ self.scanner.path(t),
                                            (self.o_T_w @ self.scanner.lidar_pose(t))[:3, 3], points))


def score_elevation(name: str, approach_m: float, voxel: float, point_rate: float, true_pose: bool,
                    seconds: float = 1.0) -> dict:
    """Height-scan heights after ``seconds`` of scans at the site, reached by walking ``approach_m``;
    the scans are registered by the odometry or (``true_pose``) by the ground truth."""
    scene = build_scene(name)
    path = WalkIn(scene, ELEVATION_SITES[name], approach_m)
    o_T_w = _odom_T_world(path)
    terrain = TerrainPerception()
    odom = LidarOdometry(OdometryConfig(voxel_size=voxel), base_T_lidar(),
                         on_scan=None if true_pose else terrain.on_scan)
    update_ms: list[float] = []
    degenerate: list[bool] = []

    def on_frame(frame: LidarFrame) -> None:
        odom.on_frame(frame)
        degenerate.append("degenerate" in odom.health()["flags"])
        if true_pose:
            mapper.on_frame(frame)
        update_ms.append(terrain.health()["last_update_ms"])

    link = InProcessLink(on_frame, odom.on_imu)
    scanner = ScriptedScanner(scene, path, link, point_rate)
    mapper = _TruePoseMapper(terrain, scanner, o_T_w)  # on_frame runs only once scanning starts
    t_end = path.t_arrive + seconds
    scanner.run(t_end)
    link.flush()
    if true_pose:
        base = o_T_w @ path(t_end)
        pos, yaw = base[:3, 3], _yaw(base[:3, :3])
    else:
        _, pos, quat = odom.pose_at(t_end)
        yaw = _yaw(Rotation.from_quat(np.roll(quat, -1)).as_matrix())
    _, h, unknown = terrain.heights(pos, yaw)
    w_T_o = np.linalg.inv(o_T_w)
    xy = terrain.cfg.grid.scan_points(pos[None], np.array([yaw]))[0]
    world = np.column_stack([xy, h]) @ w_T_o[:3, :3].T + w_T_o[:3, 3]
    err = world[:, 2] - scene.height_at(world[:, 0], world[:, 1])
    known = ~unknown
    return {"rmse_cm": 100 * float(np.sqrt(np.mean(err**2))),
            "rmse_observed_cm": 100 * float(np.sqrt(np.mean(err[known] ** 2))) if known.any() else None,
            "unknown_fraction": float(unknown.mean()), "scans": len(update_ms),
            "odometry_degenerate_fraction": float(np.mean(degenerate)),
            "update_ms_p50": _pct(update_ms, 50), "update_ms_p99": _pct(update_ms, 99)}


def bench_elevation(voxel: float, point_rate: float) -> dict[str, dict]:
    out = {}
    for name in ELEVATION_SITES:
        for approach_m, true_pose, label in ((0.0, False, "standing 1 s, odometry poses"),
                                             (2.0, True, "walked 2 m in + 1 s, true poses")):
            s = out[f"{name}/{label}"] = score_elevation(name, approach_m, voxel, point_rate, true_pose)
            observed = "-" if s["rmse_observed_cm"] is None else f"{s['rmse_observed_cm']:.2f}"
            print(f"elevation {name} ({label}): height-scan RMSE {s['rmse_cm']:.2f} cm, observed cells "
                  f"{observed} cm, unknown {100 * s['unknown_fraction']:.0f} %, map update p50 "
                  f"{s['update_ms_p50']:.1f} ms p99 {s['update_ms_p99']:.1f} ms ({s['scans']} scans), "
                  f"odometry degenerate {100 * s['odometry_degenerate_fraction']:.0f} % of scans")
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--laps", type=float, default=2.0, help="laps of the ~13.6 m course loop")
    parser.add_argument("--voxels", default=str(OdometryConfig.voxel_size), help="comma-separated voxel sizes, m")
    parser.add_argument("--point-rate", type=float, default=NATIVE_POINT_RATE, help="emulated pts/s")
    parser.add_argument("--no-udp", action="store_true", help="skip the real-time UDP segment")
    parser.add_argument("--quick", action="store_true", help="a tenth of a lap at a tenth of the points, no UDP segment or elevation sites: seconds")
    args = parser.parse_args()
    if args.quick:
        args.laps, args.no_udp, args.point_rate = 0.1, True, NATIVE_POINT_RATE / 10
    voxels = [float(v) for v in args.voxels.split(",")]
    result = {"odometry": bench_odometry(args.laps, voxels, args.point_rate)}
    if not args.no_udp:
        result["udp"] = bench_udp(3.0, voxels[0])
    if not args.quick:  # several sites, a scene build and a map each: the odometry above covers the code path
        result["elevation"] = bench_elevation(voxels[0], args.point_rate)
    print(json.dumps(result))


if __name__ == "__main__":
    main()
