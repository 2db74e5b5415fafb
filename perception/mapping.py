"""Terrain perception: registered LiDAR scans -> robot-centric elevation map -> the policy's height scan.

Each registered scan (``LidarOdometry``'s ``on_scan``: deskewed points in the odometry frame) is
fused into an ``ElevationMap`` recentred on the base. ``height_scan`` samples the inpainted map
on the 17 x 11 grid around the given base pose (odometry frame) and encodes it.

Unknown cells (never seen, or holes too large to inpaint) are filled from a terrain prior: the
ground plane the known map cells within ``prior_radius`` of the base support (RANSAC, so obstacles
and drop edges do not tilt it), checked against the anchor, the ground under the base (the inpainted
map there, or the base height minus the nominal standing height): the plane is used when it passes
within ``prior_anchor_tolerance`` of the anchor, else the best plane through the anchor; with too
few known cells or only planes steeper than ``prior_max_grade``, flat ground at the anchor. To the
policy, unknown terrain then reads as the terrain it stands on continued: a slope stays a slope
under and behind the robot, a flight of stairs reads as its mean incline (error at most half a
step), and flat ground stays flat. The unknown fraction of the last height scan is reported in
``health`` (flag ``unknown_cells`` above ``max_unknown_fraction``) so the runtime can refuse to walk
blind.

The torso-mounted MID-360 cannot see the ground within ~0.5 m ahead of the base nor anything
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
    prior_radius: float = 1.5  # m around the base: known cells the terrain-prior plane is fitted to
    prior_outlier: float = 0.05  # m off the plane: not ground (an obstacle, a drop, the floor beside a beam)
    prior_hypotheses: int = 64  # RANSAC planes tried
    prior_anchor_tolerance: float = 0.06  # m: the measured plane may correct the anchor by this much
    prior_min_cells: int = 30  # fewer known cells: flat prior at the base's level
    prior_max_grade: float = 0.6  # |gradient| above this (31 deg) is no walkable plane: flat prior


class TerrainPerception:
    """Thread-safe: ``on_scan`` on the LiDAR thread, ``height_scan`` from the control loop."""

    def __init__(self, cfg: TerrainConfig = TerrainConfig()) -> None:
        self.cfg = cfg
        self._map = ElevationMap(cfg.elevation)
        self._lock = threading.Lock()
        self._stamp_ns: int | None = None
        self._health = {"ok": False, "flags": ["no_map"], "scans": 0, "last_update_ms": None,
                        "unknown_fraction": None}
        self._prior_cache: tuple[int, tuple[np.ndarray, float]] | None = None  # (scans, (gradient, offset))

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
            xy = self.cfg.grid.scan_points(base_pos[None], np.array([base_yaw]))[0]
            h = query(xy[:, 0], xy[:, 1]).astype(np.float64)
            ground = float(query(base_pos[0], base_pos[1]))
            if not np.isfinite(ground):
                ground = float(base_pos[2]) - self.cfg.standing_height
            unknown = ~np.isfinite(h)
            if unknown.any():
                h[unknown] = self._prior(base_pos[:2], ground, xy[unknown])
            stamp = self._stamp_ns
        fraction = float(unknown.mean())
        with self._lock:
            self._health["unknown_fraction"] = fraction
            flags = ["unknown_cells"] if fraction > self.cfg.max_unknown_fraction else []
            self._health["flags"], self._health["ok"] = flags, not flags
        return stamp, h, unknown

    def _prior(self, base_xy: np.ndarray, ground: float, xy: np.ndarray) -> np.ndarray:
        """Terrain-prior heights at ``xy`` (k, 2) around the anchor (base, ``ground``); see the module doc.

        The plane is fitted once per map update (10 Hz), not per height scan (50 Hz).
        """
        key = self._health["scans"]
        if self._prior_cache is None or self._prior_cache[0] != key:
            self._prior_cache = (key, self._fit_plane(base_xy, ground))
        grad, offset = self._prior_cache[1]
        return ground + offset + (xy - base_xy) @ grad

    def _fit_plane(self, base_xy: np.ndarray, ground: float) -> tuple[np.ndarray, float]:
        """(gradient, offset at the base from ``ground``) of the prior plane.

        The plane the known cells support best is used when it passes within ``prior_anchor_tolerance``
        of the anchor: the cells measure the ground, while the anchor's nominal standing height is a
        guess (the emulated Kuavo stands 2.9 cm lower). Otherwise (stairs, where one tread ahead
        outvotes the incline) the best plane through the anchor itself; flat at the anchor when
        neither fits. A ridge the robot stands on (a beam) is what no plane can continue.
        """
        cfg = self.cfg
        gx, gy = self._map.cell_centres()
        h = self._map.heights(inpaint=False)
        dx, dy = np.meshgrid(gx - base_xy[0], gy - base_xy[1], indexing="ij")
        sel = np.isfinite(h) & (dx * dx + dy * dy <= cfg.prior_radius ** 2)
        a = np.column_stack([dx[sel], dy[sel], np.ones(np.count_nonzero(sel))])
        z = h[sel].astype(np.float64) - ground
        plane = self._ransac(a, z)
        if plane is not None and abs(plane[2]) <= cfg.prior_anchor_tolerance:
            return plane[:2], float(plane[2])
        through_anchor = self._ransac(a[:, :2], z)
        return (through_anchor, 0.0) if through_anchor is not None else (np.zeros(2), 0.0)

    def _ransac(self, a: np.ndarray, z: np.ndarray) -> np.ndarray | None:
        """Plane coefficients (gradient[, offset]: ``a`` has 3 or 2 columns) with most cells within
        ``prior_outlier`` (RANSAC over minimal subsets, then least squares on the inliers); None with
        too few cells or inliers."""
        cfg = self.cfg
        k = a.shape[1]
        if len(z) < max(cfg.prior_min_cells, k):
            return None
        rng = np.random.default_rng(0)  # same map, same prior
        subsets = rng.integers(0, len(z), (cfg.prior_hypotheses, k))
        m = a[subsets]
        ok = np.abs(np.linalg.det(m)) > 1e-6
        coefs = np.linalg.solve(m[ok], z[subsets[ok]][..., None])[..., 0]
        coefs = np.vstack([np.zeros((1, k)), coefs[np.hypot(coefs[:, 0], coefs[:, 1]) <= cfg.prior_max_grade]])
        inliers = np.abs(a @ coefs.T - z[:, None]) <= cfg.prior_outlier
        keep = inliers[:, int(np.argmax(inliers.sum(0)))]
        if np.count_nonzero(keep) < cfg.prior_min_cells:
            return None
        coef = np.linalg.lstsq(a[keep], z[keep], rcond=None)[0]
        if not np.all(np.isfinite(coef)) or np.hypot(coef[0], coef[1]) > cfg.prior_max_grade:
            return None
        return coef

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
