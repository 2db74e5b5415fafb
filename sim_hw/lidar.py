"""Emulated Livox MID-360: non-repetitive scan, MuJoCo ray casting, SDK2 UDP packets.

The emulator's MJCF carries a site (default ``"lidar"``) whose frame IS the sensor frame (x forward,
z up of the sensor; an inverted mount is just a rotated site). Each ``step(model, data, t_now)``
casts, in one ``mj_multiRay`` batch, every point whose scan time has come since the last cast,
and sends the full type-1 packets (96 points); leftover points wait for the next call. Casting is
batched every ``batch_s`` (5 ms) of sim time, so a 1 ms physics tick usually costs one comparison.
All points of a batch see the scene as it is at the cast (at most ``batch_s`` of pose lag); their
timestamps are their exact scan times.

Rays see only geoms whose group is in ``geomgroups`` (MuJoCo groups 0..5; ``RayCaster`` argument).
The default, group 0 only, follows ``sim_hw.mjcf``: 0 = world (floor, terrain, obstacles),
1 = robot collision, 2 = robot decoration (the LiDAR's own shell), 4 = sites. A model with other
conventions passes its world groups. MuJoCo rays also skip geoms whose rgba alpha is 0.

Points with no return (nothing within 40 m, or inside the 0.1 m blind zone) are sent as (0, 0, 0)
records like the real sensor, which keeps the packet timing exact; the receiver drops them.
"""
from __future__ import annotations

import math
import socket
from typing import Sequence

import mujoco
import numpy as np

from drivers.livox.codec import G, POINTS_PER_PACKET, TIME_INTERVAL_UNIT_S, encode_imu, encode_points

NATIVE_POINT_RATE = 200_000.0  # pts/s of the real MID-360
# Emulated default, measured with bench/livox.py (real-time 1 kHz loop, shared 2-core dev box):
# with box/plane terrain the full cast + encode + send path sustains ~0.3-1M pts/s per core (native
# 200k costs ~18-25 % of a core), but a 200x200 heightfield costs ~7-13 µs per ray: only ~100-150k
# pts/s per core, so the native rate cannot run in real time there (no scene of ours has one).
# 60k pts/s (30 % of native, ~6,000 points per 100 ms frame) costs ~6-20 % of a core on box terrain
# and is what the odometry needs: over the bench's course loop, drift 0.13 % at 60k, 0.14 % at
# the native 200k, but 6.7 % at 20k, where the wall and post get too few points to pin x and y.
DEFAULT_POINT_RATE = 60_000.0
ELEVATION_DEG = (-7.0, 52.0)
BLIND_M = 0.1
MAX_RANGE_M = 40.0
RANGE_NOISE_M = 0.02
IMU_RATE_HZ = 200.0
MAX_TIME_INTERVAL = 0xFFFF  # the u16 header field, in 0.1 µs
WORLD_GROUPS = (0,)  # sim_hw.mjcf: group 0 is the world, 1-2 the robot
_TICK_SLACK_S = 1e-6  # tick times like k * 1e-3 land a hair before the batch boundary

# R2 sequence (Roberts 2018): the 2-D generalisation of the golden ratio, 1/g and 1/g^2 with g the
# plastic number. Consecutive points land far apart and any window of points covers the FoV
# evenly, yet the pattern never repeats, like the MID-360's non-repetitive scan.
_PLASTIC = 1.324717957244746
_R2 = (1.0 / _PLASTIC, 1.0 / _PLASTIC**2)


class ScanPattern:
    """Sensor-frame ray direction of scan point i; uniform in solid angle over the FoV."""

    def __init__(self, elevation_deg: tuple[float, float] = ELEVATION_DEG) -> None:
        lo, hi = np.deg2rad(elevation_deg)
        self._sin_lo, self._sin_hi = math.sin(lo), math.sin(hi)

    def directions(self, start: int, count: int) -> np.ndarray:
        """(count, 3) unit vectors for points start .. start + count - 1."""
        i = np.arange(start, start + count, dtype=np.float64)
        u = np.mod(0.5 + i * _R2[0], 1.0)
        v = np.mod(0.5 + i * _R2[1], 1.0)
        azimuth = 2.0 * np.pi * u
        sin_el = self._sin_lo + (self._sin_hi - self._sin_lo) * v
        cos_el = np.sqrt(1.0 - sin_el**2)
        return np.stack([cos_el * np.cos(azimuth), cos_el * np.sin(azimuth), sin_el], axis=1)


class LivoxUdpSender:
    """Sends point and IMU datagrams to a host; loopback by default. Send errors are counted."""

    def __init__(self, host: str = "127.0.0.1", point_port: int = 56301, imu_port: int = 56401, *,
                 bind_host: str = "127.0.0.1", src_point_port: int = 0, src_imu_port: int = 0) -> None:
        """Source ports default to ephemeral; the real sensor uses 56300 / 56400 (no receiver checks).

        ``bind_host`` 127.0.0.1 keeps the emulator on loopback: the kernel refuses (EINVAL, counted in
        ``sent["errors"]``) to send from it to any other ``host``; a real network needs both set.
        """
        self.point_address, self.imu_address = (host, point_port), (host, imu_port)
        self._point = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._point.bind((bind_host, src_point_port))
        self._imu = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._imu.bind((bind_host, src_imu_port))
        self.sent = {"points": 0, "imu": 0, "errors": 0}

    def send_points(self, packet: bytes) -> None:
        self._send(self._point, packet, self.point_address, "points")

    def send_imu(self, packet: bytes) -> None:
        self._send(self._imu, packet, self.imu_address, "imu")

    def _send(self, sock: socket.socket, packet: bytes, address: tuple[str, int], key: str) -> None:
        try:
            sock.sendto(packet, address)
            self.sent[key] += 1
        except OSError:  # e.g. ENOBUFS: a real sensor does not stop for a slow host either
            self.sent["errors"] += 1

    def close(self) -> None:
        self._point.close()
        self._imu.close()


class RayCaster:
    """Casts sensor-frame directions from a site into the scene; ranges with blind zone and noise."""

    def __init__(self, site: str = "lidar", geomgroups: Sequence[int] = WORLD_GROUPS, *,
                 blind_m: float = BLIND_M, max_range_m: float = MAX_RANGE_M,
                 range_noise_m: float = RANGE_NOISE_M, seed: int = 0) -> None:
        self.site = site
        self._groups = np.zeros(mujoco.mjNGROUP, dtype=np.uint8)
        self._groups[list(geomgroups)] = 1
        self.blind_m, self.max_range_m, self.range_noise_m = blind_m, max_range_m, range_noise_m
        self._rng = np.random.default_rng(seed)
        self._site_id: tuple[int, int] | None = None  # (id(model), site id)

    def _site(self, model: mujoco.MjModel) -> int:
        if self._site_id is None or self._site_id[0] != id(model):
            sid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, self.site)
            if sid < 0:
                raise ValueError(f"MJCF has no site named {self.site!r}")
            self._site_id = (id(model), sid)
        return self._site_id[1]

    def cast(self, model: mujoco.MjModel, data: mujoco.MjData, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Returns sensor-frame points (N, 3), (0, 0, 0) where there is no return, and reflectivity (N,) uint8.

        Reflectivity is a toy model, 40 + 160 * |cos(incidence)|, so the field carries some structure.
        """
        sid = self._site(model)
        n = len(directions)
        rot = data.site_xmat[sid].reshape(3, 3)
        world = np.ascontiguousarray(directions @ rot.T).ravel()
        geom = np.empty(n, dtype=np.int32)
        dist = np.empty(n, dtype=np.float64)
        normal = np.empty(3 * n, dtype=np.float64)
        mujoco.mj_multiRay(model, data, data.site_xpos[sid].copy(), world, self._groups, 1, -1, geom, dist, normal,
                           n, self.max_range_m)
        rng = dist + self._rng.normal(0.0, self.range_noise_m, n)
        # Both the true surface and the reported range must lie in [blind, max]: nothing inside the
        # blind zone is ever seen, and no reported range leaves the spec.
        hit = (geom >= 0) & (np.minimum(dist, rng) >= self.blind_m) & (np.maximum(dist, rng) <= self.max_range_m)
        rng = np.where(hit, rng, 0.0)
        cos_inc = np.abs(np.einsum("ij,ij->i", normal.reshape(n, 3), world.reshape(n, 3)))
        refl = np.where(hit, np.rint(40.0 + 160.0 * cos_inc), 0.0).astype(np.uint8)
        return directions * rng[:, None], refl


class Mid360Emulator:
    """The emulated sensor: call ``step`` every physics tick and ``emit_imu`` with the site's IMU values."""

    def __init__(self, sender: LivoxUdpSender, *, point_rate: float = DEFAULT_POINT_RATE,
                 caster: RayCaster | None = None, pattern: ScanPattern | None = None, batch_s: float = 0.005,
                 max_lag_s: float = 0.1, imu_rate_hz: float = IMU_RATE_HZ) -> None:
        """``max_lag_s``: after a stall longer than this the scan skips ahead instead of bursting.

        Packets carry 96 points like the real sensor, or fewer below ~14.5k pts/s, where 95 point
        intervals would overflow the u16 time_interval field (6.5535 ms).
        """
        if point_rate <= 0:
            raise ValueError("point_rate must be positive")
        self.sender = sender
        self.point_rate = point_rate
        self.points_per_packet = min(POINTS_PER_PACKET,
                                     math.floor(MAX_TIME_INTERVAL * TIME_INTERVAL_UNIT_S * point_rate) + 1)
        self.caster = caster or RayCaster()
        self.pattern = pattern or ScanPattern()
        self.batch_s, self.max_lag_s = batch_s, max_lag_s
        self._imu_period = 1.0 / imu_rate_hz
        self._interval = round((self.points_per_packet - 1) / point_rate / TIME_INTERVAL_UNIT_S)  # 0.1 µs units
        self._t0: float | None = None  # scan time of point 0
        self._next_point = 0
        self._next_cast_t = -math.inf
        self._next_imu_t = -math.inf
        self._pending_xyz = np.empty((0, 3))
        self._pending_refl = np.empty(0, dtype=np.uint8)
        self._pending_first = 0  # scan index of the first pending point
        self._udp_cnt = 0
        self._imu_cnt = 0
        self.skipped_points = 0

    @property
    def points_scanned(self) -> int:
        """Scan points cast so far (skipped ones included)."""
        return self._next_point

    def step(self, model: mujoco.MjModel, data: mujoco.MjData, t_now: float) -> int:
        """Cast the points due by ``t_now`` (sim seconds) and send full packets; returns packets sent."""
        if t_now < self._next_cast_t - _TICK_SLACK_S:
            return 0
        self._next_cast_t = t_now + self.batch_s
        if self._t0 is None:
            self._t0 = t_now
        due_end = math.floor((t_now - self._t0) * self.point_rate) + 1
        lag_limit = due_end - int(self.max_lag_s * self.point_rate)
        if self._next_point < lag_limit:
            self.skipped_points += lag_limit - self._next_point
            self._next_point = lag_limit
            self._pending_xyz, self._pending_refl = self._pending_xyz[:0], self._pending_refl[:0]
        if not len(self._pending_xyz):
            self._pending_first = self._next_point
        count = due_end - self._next_point
        if count > 0:
            xyz, refl = self.caster.cast(model, data, self.pattern.directions(self._next_point, count))
            self._pending_xyz = np.concatenate([self._pending_xyz, xyz])
            self._pending_refl = np.concatenate([self._pending_refl, refl])
            self._next_point = due_end
        return self._send_full_packets()

    def _send_full_packets(self) -> int:
        per = self.points_per_packet
        n_packets = len(self._pending_xyz) // per
        for p in range(n_packets):
            sl = slice(p * per, (p + 1) * per)
            t_first = self._t0 + (self._pending_first + sl.start) / self.point_rate
            self.sender.send_points(encode_points(self._pending_xyz[sl], round(t_first * 1e9), self._interval,
                                                  reflectivity=self._pending_refl[sl], udp_cnt=self._udp_cnt))
            self._udp_cnt = (self._udp_cnt + 1) & 0xFFFF
        used = n_packets * per
        self._pending_xyz, self._pending_refl = self._pending_xyz[used:], self._pending_refl[used:]
        self._pending_first += used
        return n_packets

    def emit_imu(self, t_now: float, gyro: np.ndarray, acc: np.ndarray) -> bool:
        """Send one IMU packet if its 200 Hz slot has come. gyro rad/s, acc m/s^2 (specific force), sensor frame."""
        if t_now < self._next_imu_t - _TICK_SLACK_S:
            return False
        due = self._next_imu_t + self._imu_period
        self._next_imu_t = due if due > t_now else t_now + self._imu_period  # no bursts after a stall
        self.sender.send_imu(encode_imu(np.asarray(gyro), np.asarray(acc) / G, round(t_now * 1e9),
                                        udp_cnt=self._imu_cnt))
        self._imu_cnt = (self._imu_cnt + 1) & 0xFFFF
        return True
