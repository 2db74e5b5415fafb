"""Terrain perception: registered LiDAR scans -> robot-centric elevation map -> the policy's height scan.

Each registered scan (``LidarOdometry``'s ``on_scan``: deskewed points in the odometry frame) is
fused into an ``ElevationMap`` recentred on the base. ``height_scan`` samples the inpainted map
on the 17 x 11 grid around the given base pose (odometry frame) and encodes it.

Unknown cells (never seen, or holes too large to inpaint) are explicitly set to the base's own
ground height: the inpainted map under the base, or, where that is unknown too, the base height
minus the nominal standing height. To the policy, unknown terrain then reads as flat ground at
the level it stands on, which is neither a step nor a drop it would react to. The unknown
fraction of the last height scan is reported in ``health`` (flag ``unknown_cells`` above
``max_unknown_fraction``) so the runtime can refuse to walk blind.

The torso-mounted MID-360 cannot see the ground within ~0.4 m ahead of the base nor anything
behind it: standing still, 76-82 % of the footprint stays unknown (bench.perception); the map
fills it from what the robot saw while walking up (0 % unknown after a 2 m approach). Measured
RMSE of the height-scan heights there: 0.6 / 0.8 / 1.1 cm on flat / slope_up / stairs_up.
"""
from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field

import numpy as np

from drivers.kinematics import standing_base_pose
from perception.elevation import ElevationConfig, ElevationMap
from perception.height_scan import HeightScanGrid
from perception.odometry import RegisteredScan


@dataclass(frozen=True)
class TerrainConfig:
    elevation: ElevationConfig = field(default_factory=ElevationConfig)
    grid: HeightScanGrid = field(default_factory=HeightScanGrid)
    standing_height: float = field(default_factory=lambda: standing_base_pose()[0])  # base above the soles, m
    max_unknown_fraction: float = 0.2


class TerrainPerception:
    """Thread-safe: ``on_scan`` on the LiDAR thread, ``height_scan`` from the control loop."""

    def __init__(self, cfg: TerrainConfig = TerrainConfig()) -> None:
        self.cfg = cfg
        self._map = ElevationMap(cfg.elevation)
        self._lock = threading.Lock()
        self._stamp_ns: int | None = None
        self._health = {"ok": False, "flags": ["no_map"], "scans": 0, "last_update_ms": None,
                        "unknown_fraction": None}

    def on_scan(self, scan: RegisteredScan) -> None:
        t0 = time.perf_counter()
        with self._lock:
            self._map.move_to(scan.odom_T_base[:2, 3], scan.t)
            self._map.update(scan.points, scan.sensor_origin, scan.t)
            self._stamp_ns = scan.stamp_ns
            self._health["scans"] += 1
            if self._health["flags"] == ["no_map"]:
                self._health["flags"], self._health["ok"] = [], True
            self._health["last_update_ms"] = 1e3 * (time.perf_counter() - t0)

    def heights(self, base_pos: np.ndarray, base_yaw: float) -> tuple[int, np.ndarray, np.ndarray] | None:
        """(map stamp_ns, heights (187,) with unknown cells filled, unknown mask (187,)); None before any scan."""
        base_pos = np.asarray(base_pos, np.float64)
        with self._lock:
            if self._stamp_ns is None:
                return None
            query = lambda x, y: self._map.query(x, y, inpaint=True)  # noqa: E731
            h = self.cfg.grid.sample(query, base_pos[None], np.array([base_yaw]))[0].astype(np.float64)
            ground = float(query(base_pos[0], base_pos[1]))
            stamp = self._stamp_ns
        if not np.isfinite(ground):
            ground = float(base_pos[2]) - self.cfg.standing_height
        unknown = ~np.isfinite(h)
        h[unknown] = ground
        fraction = float(unknown.mean())
        with self._lock:
            self._health["unknown_fraction"] = fraction
            flags = ["unknown_cells"] if fraction > self.cfg.max_unknown_fraction else []
            self._health["flags"], self._health["ok"] = flags, not flags
        return stamp, h, unknown

    def height_scan(self, base_pos: np.ndarray, base_yaw: float) -> tuple[int, np.ndarray] | None:
        """(stamp_ns, encoded (187,)) for the policy (runtime ExteroSource); None before any scan."""
        out = self.heights(base_pos, base_yaw)
        if out is None:
            return None
        stamp, h, _ = out
        return stamp, self.cfg.grid.encode(np.array([float(base_pos[2])]), h[None])[0]

    def health(self) -> dict:
        """``ok``, ``flags`` (``no_map``, ``unknown_cells``), ``scans``, ``last_update_ms``, ``unknown_fraction``."""
        with self._lock:
            return {**self._health, "flags": list(self._health["flags"])}
