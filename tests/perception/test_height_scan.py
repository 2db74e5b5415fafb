"""Height-scan grid: flatten order, yaw alignment, encoding, numpy/torch agreement, contract dict."""
from __future__ import annotations

import json

import numpy as np
import torch

from perception.elevation import ElevationMap
from perception.height_scan import HeightScanGrid

GRID = HeightScanGrid()


def world_x(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    return x


def test_grid_and_flatten_order_y_fastest() -> None:
    pts = GRID.local_points()
    assert GRID.n_points == 187 and pts.shape == (187, 2)
    np.testing.assert_allclose(GRID.xs, np.round(np.arange(-0.8, 0.81, 0.1), 10))
    np.testing.assert_allclose(GRID.ys, np.round(np.arange(-0.5, 0.51, 0.1), 10))
    k = np.arange(187)
    np.testing.assert_array_equal(pts[:, 0], GRID.xs[k // 11])
    np.testing.assert_array_equal(pts[:, 1], GRID.ys[k % 11])
    np.testing.assert_allclose(pts[1] - pts[0], [0.0, 0.1])  # neighbours in memory differ in y


def test_yaw_alignment_on_h_equals_world_x() -> None:
    base = np.array([[1.0, 2.0, 0.9], [1.0, 2.0, 0.9]])
    yaw = np.array([0.0, np.pi / 2])
    h = GRID.sample(world_x, base, yaw).reshape(2, 17, 11)
    # yaw 0: local x is world x, so the scan varies along ix only
    np.testing.assert_allclose(h[0], 1.0 + GRID.xs[:, None] * np.ones((1, 11)), atol=1e-12)
    # yaw 90 deg: local y points along world -x, so it varies along iy only
    np.testing.assert_allclose(h[1], 1.0 - np.ones((17, 1)) * GRID.ys[None, :], atol=1e-12)


def test_scan_points_centred_on_base() -> None:
    pts = GRID.scan_points(np.array([[3.0, -1.0, 0.8]]), np.array([0.7]))
    np.testing.assert_allclose(pts[0].mean(axis=0), [3.0, -1.0], atol=1e-12)
    np.testing.assert_allclose(pts[0, 187 // 2], [3.0, -1.0], atol=1e-12)  # (ix 8, iy 5) is the base


def test_encode_offset_clip_scale() -> None:
    base_z = np.array([0.86, 0.86, 0.86])
    heights = np.array([[0.0] * 187, [-5.0] * 187, [2.0] * 187])
    obs = GRID.encode(base_z, heights)
    np.testing.assert_allclose(obs[0], (0.86 - 0.0 - 0.5) * 5.0)
    np.testing.assert_allclose(obs[1], 5.0)  # deep drop: clipped at +clip * scale
    np.testing.assert_allclose(obs[2], -5.0)  # wall above the base: clipped at -clip * scale


def test_numpy_and_torch_agree() -> None:
    rng = np.random.default_rng(0)
    base = rng.uniform(-3, 3, (16, 3))
    yaw = rng.uniform(-np.pi, np.pi, 16)

    def terrain(x, y):
        return 0.3 * x * x - 0.2 * y

    h_np = GRID.sample(terrain, base, yaw)
    h_t = GRID.sample(terrain, torch.from_numpy(base), torch.from_numpy(yaw))
    assert isinstance(h_t, torch.Tensor) and h_t.shape == (16, 187)
    np.testing.assert_allclose(h_t.numpy(), h_np, atol=1e-12)
    obs_t = GRID.encode(torch.from_numpy(base[:, 2]), h_t)
    np.testing.assert_allclose(obs_t.numpy(), GRID.encode(base[:, 2], h_np), atol=1e-12)


def test_contract_dict_round_trip() -> None:
    d = json.loads(json.dumps(GRID.to_dict()))
    assert d["flatten"] == "y_fastest" and d["n_points"] == 187 and abs(d["dx"] - 0.1) < 1e-12
    assert HeightScanGrid.from_dict(d) == GRID


def test_runtime_path_on_the_elevation_map() -> None:
    """The runtime samples the (inpainted) map through the same grid: a flat floor at 0 reads 1.8."""
    emap = ElevationMap()
    xs, ys = emap.cell_centres()
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    far = np.hypot(gx, gy) > 0.35
    pts = np.column_stack([gx[far], gy[far], np.zeros(far.sum())])
    emap.update(pts, np.array([0.0, 0.0, 1.5]), t=0.0)
    base = np.array([[0.0, 0.0, 0.86]])
    h = GRID.sample(lambda x, y: emap.query(x, y, inpaint=True), base, np.array([0.3]))
    np.testing.assert_allclose(GRID.encode(base[:, 2], h), 1.8, atol=1e-5)
