"""Robot-centric 2.5-D elevation map from LiDAR points: per-cell Kalman fusion in numpy.

Each cell holds a height and a variance. A point of range d has variance sigma_z^2 = noise_factor * d^2
(elevation_mapping_cupy's model). Our noise_factor is calibrated: 4e-4 gives 2 cm at 1 m, the
MID-360's 2 cm range noise at the head-to-ground distances that matter. The cells fuse as
sequential 1-D Kalman updates, h <- (var*z + var_z*h) / (var + var_z). That is order-independent,
so a whole scan is fused at once in information form with ``np.bincount``.

Outliers follow ANYbotics elevation_mapping:
  * within one scan, the cell keeps the highest surface. Points more than thresh * sqrt(2 var_z)
    below it are ignored, as ANYbotics ignores a lower point from the same scan. The surface
    height is the cell's second-highest point, so one spurious high return cannot claim a cell
    (a lone point above the surface is dropped as well);
  * against the map (earlier scans), a point with |z - h| > thresh * sqrt(var + var_z) is rejected.
    A cell whose points in a scan are all rejected gains ``outlier_variance`` per point. A real
    change (an obstacle moved in) is then accepted after a few scans. A stray return in a cell
    that also holds agreeing points changes nothing.
Variance grows with time (``time_variance`` per s) and with travelled distance (``motion_variance``
per m, the odometry drift). It is clamped to ``max_variance``. A cell is known once observed and
stays known until it leaves the map.

Inpainting (``inpaint=True``) fills unknown regions up to ``inpaint_max_area`` with a
harmonic (Laplace) interpolation of their borders. The main one is the disc under the robot
removed by the self-filter. Larger unknown regions stay NaN.

Grid: ``heights()[i, j]`` is the cell centred at (cx + (i - n/2 + 0.5) * res, cy + (j - n/2 + 0.5) * res).
i runs along world x and j along world y. The map centre (cx, cy) snaps to a multiple of ``res``
so that recentring shifts the arrays by whole cells.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy import sparse
from scipy.sparse.linalg import spsolve


@dataclass(frozen=True)
class ElevationConfig:
    resolution: float = 0.04  # m per cell (elevation_mapping_cupy)
    length: float = 4.0  # m, side of the square map; covers the +/-0.8 m height scan with margin to move
    noise_factor: float = 4e-4  # var_z = noise_factor * range^2
    min_variance: float = 9e-6  # ANYbotics default: never more confident than 3 mm
    max_variance: float = 1.0
    mahalanobis_thresh: float = 2.5  # ANYbotics default
    outlier_variance: float = 0.01  # m^2 added to a cell per rejected point (cupy)
    time_variance: float = 5e-4  # m^2/s (cupy: 1e-4 per 5 Hz tick)
    motion_variance: float = 4e-4  # m^2 per m travelled (about 2 cm drift per m)
    min_range: float = 0.3  # m; MID-360 blind zone is 0.1 m
    max_range: float = 8.0  # m
    max_height_above_sensor: float = 0.3  # m; drops ceilings and overhangs (cupy uses 1.0)
    self_filter_radius: float = 0.3  # m, horizontal radius around the sensor: the robot's own body
    inpaint_max_area: float = 0.5  # m^2; larger unknown regions stay NaN

    @property
    def cells(self) -> int:
        return int(round(self.length / self.resolution))


class ElevationMap:
    def __init__(self, cfg: ElevationConfig = ElevationConfig()) -> None:
        self.cfg = cfg
        n = cfg.cells
        self._h = np.full((n, n), np.nan, np.float32)
        self._var = np.full((n, n), np.inf, np.float32)
        self._centre = np.zeros(2, np.int64)  # map centre in whole cells
        self._robot_xy: np.ndarray | None = None
        self._t: float | None = None
        self._inpainted: np.ndarray | None = None

    @property
    def centre(self) -> np.ndarray:
        """World xy of the map centre (a cell corner)."""
        return self._centre * self.cfg.resolution

    def cell_centres(self) -> tuple[np.ndarray, np.ndarray]:
        """World x of rows and world y of columns, each (n,)."""
        n, res = self.cfg.cells, self.cfg.resolution
        offs = (np.arange(n) - n / 2 + 0.5) * res
        return self.centre[0] + offs, self.centre[1] + offs

    def heights(self, inpaint: bool = False) -> np.ndarray:
        """(n, n) heights, NaN where unknown. With ``inpaint``, small holes are filled (cached per map state)."""
        return self._layer(inpaint).copy()

    def variance(self) -> np.ndarray:
        """(n, n) height variance, inf where unknown."""
        return self._var.copy()

    def query(self, x: np.ndarray, y: np.ndarray, inpaint: bool = False) -> np.ndarray:
        """Nearest-cell height at world (x, y), any matching shapes. NaN outside the map or where unknown."""
        h = self._layer(inpaint)
        n, res = self.cfg.cells, self.cfg.resolution
        lo = self.centre - n / 2 * res
        i = np.floor((np.asarray(x, np.float64) - lo[0]) / res).astype(np.int64)
        j = np.floor((np.asarray(y, np.float64) - lo[1]) / res).astype(np.int64)
        inside = (i >= 0) & (i < n) & (j >= 0) & (j < n)
        return np.where(inside, h[np.clip(i, 0, n - 1), np.clip(j, 0, n - 1)], np.float32(np.nan))

    def _layer(self, inpaint: bool) -> np.ndarray:
        if not inpaint:
            return self._h
        if self._inpainted is None:
            self._inpainted = self._inpaint()
        return self._inpainted

    def move_to(self, robot_xy: np.ndarray, t: float) -> None:
        """Age the map to ``t``, add drift variance for the distance moved, and recentre on ``robot_xy``."""
        xy = np.asarray(robot_xy, np.float64)[:2]
        self._age(t)
        if self._robot_xy is not None:
            travelled = float(np.hypot(*(xy - self._robot_xy)))
            self._grow_variance(self.cfg.motion_variance * travelled)
        self._robot_xy = xy
        new_centre = np.round(xy / self.cfg.resolution).astype(np.int64)
        di, dj = (new_centre - self._centre).tolist()
        if di or dj:
            self._h = _shift(self._h, di, dj, np.nan)
            self._var = _shift(self._var, di, dj, np.inf)
            self._centre = new_centre
            self._inpainted = None

    def update(self, points_world: np.ndarray, sensor_origin_world: np.ndarray, t: float) -> None:
        """Fuse one scan: (N, 3) world points seen from ``sensor_origin_world`` at time ``t`` (s)."""
        cfg = self.cfg
        self._age(t)
        flat, z, var_z = self._gate(np.asarray(points_world, np.float64), np.asarray(sensor_origin_world, np.float64))
        n2 = cfg.cells * cfg.cells
        if flat.size == 0:
            return
        top = _supported_top(flat, z, n2)[flat]
        same_scan_ok = np.abs(z - top) <= cfg.mahalanobis_thresh * np.sqrt(2.0 * var_z)
        flat, z, var_z = flat[same_scan_ok], z[same_scan_ok], var_z[same_scan_ok]

        h, var = self._h.reshape(-1), self._var.reshape(-1)
        prior_h, prior_var = h[flat].astype(np.float64), var[flat].astype(np.float64)
        outlier = np.abs(z - prior_h) > cfg.mahalanobis_thresh * np.sqrt(prior_var + var_z)  # NaN prior: False
        n_out = np.bincount(flat[outlier], minlength=n2)

        inl = ~outlier
        w = 1.0 / var_z[inl]
        info = np.bincount(flat[inl], w, n2)
        info_z = np.bincount(flat[inl], w * z[inl], n2)
        cells = np.flatnonzero(info)
        old_h, old_var = h[cells].astype(np.float64), var[cells].astype(np.float64)
        old_info = np.where(np.isfinite(old_h), 1.0 / old_var, 0.0)  # unknown cells have no prior
        new_var = 1.0 / (old_info + info[cells])
        new_h = new_var * (np.where(old_info > 0, old_h * old_info, 0.0) + info_z[cells])
        h[cells] = new_h
        var[cells] = np.clip(new_var, cfg.min_variance, cfg.max_variance)
        bumped = np.flatnonzero((n_out > 0) & (info == 0))  # contradicted, with no agreeing point
        var[bumped] = np.minimum(var[bumped] + cfg.outlier_variance * n_out[bumped], cfg.max_variance)
        self._inpainted = None

    def _gate(self, pts: np.ndarray, origin: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Points kept (flat cell index, z, var_z) after range, ceiling, self-body and map-extent gates."""
        cfg = self.cfg
        rel = pts - origin
        r2 = np.einsum("ij,ij->i", rel, rel)
        xy2 = rel[:, 0] ** 2 + rel[:, 1] ** 2
        n, res = cfg.cells, cfg.resolution
        lo = self.centre - n / 2 * res
        i = np.floor((pts[:, 0] - lo[0]) / res)
        j = np.floor((pts[:, 1] - lo[1]) / res)
        keep = (np.isfinite(r2) & (r2 >= cfg.min_range**2) & (r2 <= cfg.max_range**2)
                & (rel[:, 2] <= cfg.max_height_above_sensor) & (xy2 >= cfg.self_filter_radius**2)
                & (i >= 0) & (i < n) & (j >= 0) & (j < n))
        flat = i[keep].astype(np.int64) * n + j[keep].astype(np.int64)
        return flat, pts[keep, 2], cfg.noise_factor * r2[keep]

    def _age(self, t: float) -> None:
        if self._t is not None and t > self._t:
            self._grow_variance(self.cfg.time_variance * (t - self._t))
        self._t = t if self._t is None else max(self._t, t)

    def _grow_variance(self, amount: float) -> None:
        if amount > 0.0:
            np.minimum(self._var + np.float32(amount), np.float32(self.cfg.max_variance), out=self._var,
                       where=np.isfinite(self._var))

    def _inpaint(self) -> np.ndarray:
        """Harmonic fill of the unknown regions up to ``inpaint_max_area``; larger ones stay NaN."""
        holes = ~np.isfinite(self._h)
        _, labels, stats, _ = cv2.connectedComponentsWithStats(holes.astype(np.uint8), connectivity=4)
        small = stats[:, cv2.CC_STAT_AREA] <= self.cfg.inpaint_max_area / self.cfg.resolution**2
        small[0] = False  # label 0 is the known region
        return _harmonic_fill(self._h, small[labels] & holes)


def _harmonic_fill(h: np.ndarray, fill: np.ndarray) -> np.ndarray:
    """Solve the discrete Laplace equation on the ``fill`` cells, with the known cells as boundary values.

    A plane (flat ground, a ramp) is harmonic, so it is filled exactly, and noise is smoothed rather
    than amplified. cv2.inpaint was measured against it: TELEA turns 5 mm of noise on float32 maps
    into metre-sized errors, and NS misses a 20 % slope by 3.5 cm across a 0.6 m hole. Neighbours
    that are unknown and not filled, or outside the map, are left out (zero-gradient boundary).
    """
    out = h.copy()
    cells = np.flatnonzero(fill)
    if cells.size == 0:
        return out
    n, m = h.shape
    index = np.full(h.size, -1, np.int64)
    index[cells] = np.arange(cells.size)
    known = np.isfinite(h).ravel()
    flat_h = np.nan_to_num(h.ravel())
    ci, cj = np.divmod(cells, m)
    rows, cols, diag, rhs = [], [], np.zeros(cells.size), np.zeros(cells.size)
    for di, dj in ((1, 0), (-1, 0), (0, 1), (0, -1)):
        ni, nj = ci + di, cj + dj
        inside = (ni >= 0) & (ni < n) & (nj >= 0) & (nj < m)
        nb = np.where(inside, ni * m + nj, 0)
        is_known, is_free = inside & known[nb], inside & (index[nb] >= 0)
        diag += is_known | is_free
        rhs += np.where(is_known, flat_h[nb], 0.0)
        rows.append(np.flatnonzero(is_free))
        cols.append(index[nb[is_free]])
    r, c = np.concatenate(rows), np.concatenate(cols)
    a = sparse.csr_matrix((np.concatenate([diag, -np.ones(r.size)]),
                           (np.concatenate([np.arange(cells.size), r]), np.concatenate([np.arange(cells.size), c]))),
                          shape=(cells.size, cells.size))
    out.ravel()[cells] = spsolve(a, rhs)
    return out


def _supported_top(flat: np.ndarray, z: np.ndarray, size: int) -> np.ndarray:
    """Per cell: the second-highest z of the scan (ties count twice; the highest if the cell has one point)."""
    top1 = np.full(size, -np.inf)
    np.maximum.at(top1, flat, z)
    below = z < top1[flat]
    top2 = np.full(size, -np.inf)
    np.maximum.at(top2, flat[below], z[below])
    tied = np.bincount(flat[~below], minlength=size) >= 2
    return np.where(tied | ~np.isfinite(top2), top1, top2)


def _shift(a: np.ndarray, di: int, dj: int, fill: float) -> np.ndarray:
    """out[i, j] = a[i + di, j + dj], ``fill`` where that falls outside."""
    n, m = a.shape
    out = np.full_like(a, fill)
    if abs(di) < n and abs(dj) < m:
        out[max(0, -di):n - max(0, di), max(0, -dj):m - max(0, dj)] = \
            a[max(0, di):n - max(0, -di), max(0, dj):m - max(0, -dj)]
    return out
