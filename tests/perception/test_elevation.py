"""Elevation map against known terrain, scanned by simulated LiDAR rays with 2 cm range noise."""
from __future__ import annotations

import time
from typing import Callable

import numpy as np
import pytest

from perception.elevation import ElevationConfig, ElevationMap

Terrain = Callable[[np.ndarray, np.ndarray], np.ndarray]
SENSOR_HEIGHT = 0.7


def flat(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    return np.zeros_like(x)


def slope(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    return 0.2 * x - 0.1 * y


def stairs(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Three steps up along +x: 0.3 m treads, 0.15 m risers, the first riser at x = 0.3."""
    return np.clip(np.floor((x - 0.3) / 0.3) + 1, 0, 3) * 0.15


def lidar_scan(terrain: Terrain, origin: np.ndarray, rng: np.random.Generator, n: int = 20_000,
               noise: float = 0.02) -> np.ndarray:
    """First terrain hits of rays at random azimuth and -60..-2 deg elevation, with Gaussian range noise."""
    az = rng.uniform(-np.pi, np.pi, n)
    el = np.radians(rng.uniform(-60.0, -2.0, n))
    dirs = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=1)
    steps = np.arange(0.05, 6.0, 0.05)
    p = origin + dirs[:, None, :] * steps[None, :, None]
    under = p[..., 2] <= terrain(p[..., 0], p[..., 1])
    hit = under.any(axis=1)
    k = under.argmax(axis=1)
    lo, hi = steps[np.maximum(k - 1, 0)], steps[k]
    for _ in range(12):  # bisection to the surface between the last free and the first blocked step
        mid = 0.5 * (lo + hi)
        q = origin + dirs * mid[:, None]
        below = q[:, 2] <= terrain(q[:, 0], q[:, 1])
        hi, lo = np.where(below, mid, hi), np.where(below, lo, mid)
    r = hi + rng.normal(0.0, noise, n)
    return (origin + dirs * r[:, None])[hit]


def mapped(terrain: Terrain, scans: int = 5, cfg: ElevationConfig = ElevationConfig(),
           seed: int = 0) -> ElevationMap:
    rng = np.random.default_rng(seed)
    emap = ElevationMap(cfg)
    origin = np.array([0.0, 0.0, terrain(np.zeros(1), np.zeros(1))[0] + SENSOR_HEIGHT])
    for k in range(scans):
        emap.update(lidar_scan(terrain, origin, rng), origin, t=0.1 * k)
    return emap


def truth(emap: ElevationMap, terrain: Terrain) -> np.ndarray:
    xs, ys = emap.cell_centres()
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    return terrain(gx, gy)


def rmse(emap: ElevationMap, terrain: Terrain, radius: float = 1.8) -> tuple[float, float]:
    """RMSE over known cells within ``radius`` of the robot, and the fraction of such cells known."""
    xs, ys = emap.cell_centres()
    near = np.hypot(*np.meshgrid(xs, ys, indexing="ij")) < radius
    h = emap.heights()
    known = np.isfinite(h) & near
    err = h[known] - truth(emap, terrain)[known]
    return float(np.sqrt(np.mean(err**2))), float(known.sum() / near.sum())


@pytest.mark.parametrize("terrain, bound", [(flat, 0.03), (slope, 0.03), (stairs, 0.05)])
def test_rmse_on_known_terrain(terrain: Terrain, bound: float) -> None:
    emap = mapped(terrain)
    err, coverage = rmse(emap, terrain)
    assert err < bound
    assert coverage > 0.8  # the self-filter disc (r = 0.3 m) is the main gap


def test_outliers_are_rejected() -> None:
    """5 % gross outliers (0.2-0.5 m up or down) after three clean scans.

    Cells hit by one point per scan cannot tell an outlier from a change, so a few of them (< 0.2 %) may move.
    """
    rng = np.random.default_rng(1)
    emap = mapped(flat, scans=3)
    known = np.isfinite(emap.heights())
    origin = np.array([0.0, 0.0, SENSOR_HEIGHT])
    for k in range(5):
        pts = lidar_scan(flat, origin, rng)
        bad = rng.random(len(pts)) < 0.05
        pts[bad, 2] += rng.choice([-1.0, 1.0], bad.sum()) * rng.uniform(0.2, 0.5, bad.sum())
        emap.update(pts, origin, t=1.0 + 0.1 * k)
    err, _ = rmse(emap, flat)
    assert err < 0.02
    assert np.mean(np.abs(emap.heights()[known]) > 0.1) < 0.002


def test_single_spike_cannot_claim_a_cell_in_a_fresh_map() -> None:
    rng = np.random.default_rng(2)
    origin = np.array([0.0, 0.0, SENSOR_HEIGHT])
    pts = lidar_scan(flat, origin, rng)
    ground = pts[np.argmin(np.abs(np.hypot(pts[:, 0], pts[:, 1]) - 1.0))]  # a ground return about 1 m out
    spike = ground + np.array([0.0, 0.0, 0.6])  # into the same cell
    emap = ElevationMap()
    emap.update(np.vstack([pts, spike]), origin, t=0.0)
    assert abs(emap.query(ground[:1], ground[1:2])[0]) < 0.05


def test_real_change_is_accepted_after_a_few_scans() -> None:
    """A 0.3 m box appears in front of the robot: its outlier points inflate the variance until they fuse."""
    rng = np.random.default_rng(3)
    emap = mapped(flat, scans=3)
    origin = np.array([0.0, 0.0, SENSOR_HEIGHT])

    def boxed(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return np.where((np.abs(x - 1.0) < 0.2) & (np.abs(y) < 0.2), 0.3, 0.0)

    for k in range(6):
        emap.update(lidar_scan(boxed, origin, rng), origin, t=1.0 + 0.1 * k)
    assert emap.query(np.array([1.0]), np.array([0.0]))[0] == pytest.approx(0.3, abs=0.03)


def test_points_above_the_sensor_are_ignored() -> None:
    rng = np.random.default_rng(4)
    origin = np.array([0.0, 0.0, SENSOR_HEIGHT])
    ceiling = np.column_stack([rng.uniform(-1.5, 1.5, (5000, 2)), np.full(5000, SENSOR_HEIGHT + 0.5)])
    emap = ElevationMap()
    emap.update(np.vstack([lidar_scan(flat, origin, rng), ceiling]), origin, t=0.0)
    assert np.nanmax(emap.heights()) < 0.1


def test_recentring_keeps_world_heights() -> None:
    emap = mapped(slope, scans=3)
    before = emap.heights()
    xs, ys = emap.cell_centres()
    qx, qy = np.meshgrid(xs[40:70], ys[30:60], indexing="ij")
    h0 = emap.query(qx, qy)
    emap.move_to(np.array([0.52, -0.31]), t=1.0)  # 13 cells in x, -7.75 -> -8 cells in y
    np.testing.assert_allclose(emap.centre, [0.52, -0.32], atol=1e-9)
    np.testing.assert_array_equal(emap.query(qx, qy), h0)
    after = emap.heights()
    np.testing.assert_array_equal(after[:-13, 8:], before[13:, :-8])
    assert np.isnan(after[-13:]).all() and np.isnan(after[:, :8]).all()  # newly exposed cells are unknown


def test_variance_grows_with_time_and_motion() -> None:
    cfg = ElevationConfig()
    emap = mapped(flat, scans=1, cfg=cfg)
    emap.move_to(np.zeros(2), t=0.0)  # first pose: nothing travelled yet
    var0 = emap.variance()
    emap.move_to(np.zeros(2), t=2.0)
    emap.move_to(np.array([0.24, 0.32]), t=2.0)  # 0.4 m
    di, dj = np.round(emap.centre / cfg.resolution).astype(int)
    n = cfg.cells
    known = np.isfinite(var0[di:, dj:])
    expected = np.minimum(var0[di:, dj:] + cfg.time_variance * 2.0 + cfg.motion_variance * 0.4, cfg.max_variance)
    np.testing.assert_allclose(emap.variance()[: n - di, : n - dj][known], expected[known], rtol=1e-5)


def test_inpainting_fills_a_small_hole_only() -> None:
    rng = np.random.default_rng(5)
    origin = np.array([0.0, 0.0, SENSOR_HEIGHT])
    emap = ElevationMap()
    for k in range(3):
        pts = lidar_scan(slope, origin, rng)
        gap = (np.abs(pts[:, 0] - 1.0) < 0.12) & (np.abs(pts[:, 1] - 0.6) < 0.12)
        emap.update(pts[~gap & (pts[:, 1] < 1.0)], origin, t=0.1 * k)  # y > 1 m: a large unseen strip
    qx, qy = np.array([1.0, 0.98, 1.05]), np.array([0.6, 0.62, 0.55])
    assert np.isnan(emap.query(qx, qy)).all()
    np.testing.assert_allclose(emap.query(qx, qy, inpaint=True), slope(qx, qy), atol=0.03)
    under_robot = emap.query(np.zeros(1), np.zeros(1), inpaint=True)  # the self-filter disc
    assert abs(under_robot[0]) < 0.03
    assert np.isnan(emap.query(np.array([0.0, 1.0]), np.array([1.5, 1.9]), inpaint=True)).all()


def test_update_time_20k_points() -> None:
    rng = np.random.default_rng(6)
    origin = np.array([0.0, 0.0, SENSOR_HEIGHT])
    scans = [lidar_scan(stairs, origin, rng) for _ in range(4)]
    emap = ElevationMap()
    times = []
    for k in range(12):
        t0 = time.perf_counter()
        emap.update(scans[k % 4], origin, t=0.1 * k)
        times.append(time.perf_counter() - t0)
    assert np.median(times) < 0.025  # target < 10 ms; generous for shared CI cores
