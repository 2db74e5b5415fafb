"""TerrainPerception's height scan where the LiDAR has not looked: the terrain-prior fill."""
from __future__ import annotations

from typing import Callable

import numpy as np
import pytest

from perception.mapping import TerrainConfig, TerrainPerception
from perception.odometry import RegisteredScan

Terrain = Callable[[np.ndarray, np.ndarray], np.ndarray]
STANDING = TerrainConfig().standing_height


def seen_ahead(terrain: Terrain, rng: np.random.Generator, n: int = 20_000, x_min: float = 0.55) -> np.ndarray:
    """Ground points as the torso LiDAR returns them standing still: from ~0.5 m ahead outwards only."""
    x, y = rng.uniform(x_min, 2.5, n), rng.uniform(-1.2, 1.2, n)
    return np.column_stack([x, y, terrain(x, y) + rng.normal(0.0, 0.01, n)])


def heights_after(terrain: Terrain, points: np.ndarray, sag: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(filled heights, unknown mask, true heights) of the height scan after three scans of ``points``, the
    base ``sag`` below its nominal standing height."""
    perception = TerrainPerception()
    ground = float(terrain(np.zeros(1), np.zeros(1))[0])
    base = np.eye(4)
    base[2, 3] = ground + STANDING - sag
    for k in range(3):
        perception.on_scan(RegisteredScan(0.1 * k, k, base, base[:3, 3] + [0.13, 0.0, 0.35], points))
    _, h, unknown = perception.heights(base[:3, 3], 0.0)
    xy = perception.cfg.grid.scan_points(base[None, :3, 3], np.zeros(1))[0]
    return h, unknown, terrain(xy[:, 0], xy[:, 1])


@pytest.mark.parametrize("terrain, bound", [
    (lambda x, y: 0.25 * x, 0.01),  # a 14 deg ramp: the plane continues under and behind the robot
    (lambda x, y: np.floor(x / 0.3 + 0.5) * 0.1, 0.04),  # 0.1 m stairs: their incline, within half a step
])
def test_unseen_cells_continue_the_terrain_the_robot_stands_on(terrain: Terrain, bound: float) -> None:
    h, unknown, true = heights_after(terrain, seen_ahead(terrain, np.random.default_rng(0)))
    assert unknown.mean() > 0.6  # most of the footprint was never seen
    assert np.sqrt(np.mean((h - true) ** 2)) < bound
    assert np.sqrt(np.mean((true[unknown] - true[unknown].mean()) ** 2)) > 2 * bound  # flat filling would fail


@pytest.mark.parametrize("sag", [0.03, -0.04])
def test_the_seen_ground_corrects_the_nominal_standing_height(sag: float) -> None:
    ramp = lambda x, y: 0.1 * x  # noqa: E731
    h, unknown, true = heights_after(ramp, seen_ahead(ramp, np.random.default_rng(3)), sag=sag)
    assert np.abs(h[unknown] - true[unknown]).max() < 0.01  # not off by the sag


def test_an_obstacle_does_not_tilt_the_prior() -> None:
    floor = lambda x, y: np.where((x > 1.0) & (x < 1.6) & (np.abs(y) < 0.6), 0.5, 0.0)  # noqa: E731
    h, unknown, _ = heights_after(floor, seen_ahead(floor, np.random.default_rng(1)))
    assert np.abs(h[unknown]).max() < 0.01


def test_too_little_seen_leaves_flat_ground_at_the_base() -> None:
    ramp = lambda x, y: 0.25 * x  # noqa: E731
    h, unknown, _ = heights_after(ramp, seen_ahead(ramp, np.random.default_rng(2), n=12))
    assert unknown.mean() > 0.9
    assert np.allclose(h[unknown], 0.0, atol=1e-6)
