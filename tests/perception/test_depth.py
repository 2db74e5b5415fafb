"""Depth transform (numpy + torch twin) and the training noise model."""
from __future__ import annotations

import math
import time

import cv2
import numpy as np
import pytest
import torch

from perception.depth import DepthTransform, depth_transform_torch
from perception.depth_noise import DepthNoise, DepthNoiseConfig, occlusion_mask

W, H = 1280, 720
FX = 0.5 * W / math.tan(math.radians(45.0))  # 90 deg HFOV, square pixels
CX, CY = (W - 1) / 2, (H - 1) / 2
WALL_Z, POLE_Z, POLE_X, POLE_WIDTH, FLOOR_Y = 2.5, 1.0, 0.3, 0.02, 0.8


def pinhole_scene() -> np.ndarray:
    """Z-depth of a wall at 2.5 m, a floor 0.8 m below the camera and a 2 cm pole at 1.0 m, 0.3 m right."""
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    depth = np.full((H, W), WALL_Z)
    below = v > CY
    floor = np.where(below, FLOOR_Y * FX / np.maximum(v - CY, 1e-9), np.inf)
    depth = np.minimum(depth, floor)
    x_at_pole = (u - CX) * POLE_Z / FX
    pole = np.abs(x_at_pole - POLE_X) <= POLE_WIDTH / 2
    return np.where(pole, np.minimum(depth, POLE_Z), depth).astype(np.float32)


def test_thin_pole_survives_and_values_are_true_distances() -> None:
    tf = DepthTransform()
    depth = pinhole_scene()
    out = tf(depth)
    assert out.shape == (18, 32) and out.dtype == np.float32
    assert out.min() >= -0.5 and out.max() <= 0.5
    metres = tf.to_metres(out)
    pole_u = CX + POLE_X * FX / POLE_Z  # the pole is ~13 px wide: a third of one 40 px cell
    pole_col = int(pole_u // 40)
    np.testing.assert_allclose(metres[:, pole_col], POLE_Z, atol=1e-5)
    other = [c for c in range(32) if c != pole_col]
    np.testing.assert_allclose(metres[:8, other], WALL_Z, atol=1e-5)  # upper rows: the wall
    nearest_floor = FLOOR_Y * FX / (H - 1 - CY)  # bottom pixel row is the nearest floor
    np.testing.assert_allclose(metres[17, other], nearest_floor, atol=1e-5)
    # the reason for the min-pool: an area average washes the pole into the wall
    area = cv2.resize(depth, (32, 18), interpolation=cv2.INTER_AREA)
    assert area[5, pole_col] > POLE_Z + 0.9


def test_invalid_pixels_handled_explicitly() -> None:
    tf = DepthTransform()
    depth = np.full((H, W), 2.0, np.float32)
    depth[0:40, 0:40:2] = 0.0  # half the pixels of cell (0, 0) missing: the others still count
    depth[40:80, 40:80] = 0.0  # a whole-cell hole -> filled from its neighbours
    depth[80:120, 80:120] = np.nan  # NaN: a hole as well
    depth[80:120, 160:200] = -1.0  # negative: a hole
    depth[0:40, 400:440] = np.inf  # a ray that hit nothing: beyond range
    depth[0:40, 480:520] = 9.0  # beyond far: saturates
    depth[0:40, 560:600] = 0.05  # nearer than near: clipped to near
    depth[360:, 1040:] = 0.0  # 6 x 9 cell hole: more than 2 fill iterations deep
    out = tf.to_metres(tf(depth))
    assert np.isfinite(out).all()
    np.testing.assert_allclose(out[0, 0], 2.0, atol=1e-5)
    np.testing.assert_allclose(out[1, 1], 2.0, atol=1e-5)
    np.testing.assert_allclose(out[2, 2], 2.0, atol=1e-5)
    np.testing.assert_allclose(out[2, 4], 2.0, atol=1e-5)
    np.testing.assert_allclose(out[0, [10, 12]], tf.far, atol=1e-5)
    np.testing.assert_allclose(out[0, 14], tf.near, atol=1e-5)
    np.testing.assert_allclose(out[10:12, 26:28], 2.0, atol=1e-5)  # hole edge: from neighbours
    np.testing.assert_allclose(out[14:, 29:], tf.far, atol=1e-5)  # hole centre: set to far


@pytest.mark.parametrize("shape", [(720, 1280), (800, 1280), (480, 848), (18, 32), (36, 64)])
def test_numpy_and_torch_are_identical(shape: tuple[int, int]) -> None:
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.05, 5.0, (3, *shape)).astype(np.float32)
    u = rng.random(depth.shape)
    depth[u < 0.4] = 0.0
    depth[(u > 0.4) & (u < 0.45)] = np.nan
    depth[(u > 0.45) & (u < 0.5)] = np.inf
    depth[(u > 0.5) & (u < 0.52)] = -np.inf
    depth[:, : shape[0] // 3, : shape[1] // 3] = 0.0  # large hole: exercises the fill
    tf = DepthTransform()
    batch = depth_transform_torch(torch.from_numpy(depth), tf).numpy()
    for img, ref in zip(depth, batch):
        assert np.array_equal(tf(img), ref)


def test_transform_time_1280x720() -> None:
    tf = DepthTransform()
    depth = pinhole_scene()
    tf(depth)
    times = []
    for _ in range(30):
        t0 = time.perf_counter()
        tf(depth)
        times.append(time.perf_counter() - t0)
    assert np.median(times) < 5e-3


def _only(**kw) -> DepthNoiseConfig:
    """A config with every stage off except those set in ``kw``."""
    off = dict(occlusion_prob=0.0, edge_drop_prob=0.0, conv_prob=0.0, gauss_std_base=0.0, gauss_std_quad=0.0,
               perlin_amp=0.0, scale_range=(1.0, 1.0), zero_rate_max=0.0, max_rate_max=0.0)
    return DepthNoiseConfig(**{**off, **kw})


def _wall(b: int = 64, h: int = 36, w: int = 64, d: float = 2.0) -> torch.Tensor:
    return torch.full((b, h, w), d)


def test_noise_is_seeded() -> None:
    noise = DepthNoise()
    depth = torch.from_numpy(np.stack([pinhole_scene()[::20, ::20]] * 8))
    a = noise(depth, torch.Generator().manual_seed(3))
    b = noise(depth, torch.Generator().manual_seed(3))
    c = noise(depth, torch.Generator().manual_seed(4))
    assert torch.equal(a, b) and not torch.equal(a, c)


def test_gaussian_std_grows_with_depth_squared() -> None:
    cfg = _only(gauss_std_base=0.003, gauss_std_quad=0.004, gauss_level=(1.0, 1.0))
    for d in (1.0, 3.0):
        out = DepthNoise(cfg)(_wall(d=d), torch.Generator().manual_seed(0))
        assert float((out - d).std()) == pytest.approx(0.003 + 0.004 * d * d, rel=0.05)
        assert abs(float((out - d).mean())) < 1e-3


def test_failure_rates_and_values() -> None:
    cfg = _only(zero_rate_max=0.02, max_rate_max=0.01)
    out = DepthNoise(cfg)(_wall(b=256), torch.Generator().manual_seed(0))
    assert float((out == 0).float().mean()) == pytest.approx(0.01, rel=0.15)  # U(0, 0.02) per image
    assert float((out == cfg.max_depth).float().mean()) == pytest.approx(0.005, rel=0.15)
    assert set(torch.unique(out).tolist()) == {0.0, 2.0, cfg.max_depth}


def test_scale_and_perlin_magnitudes() -> None:
    out = DepthNoise(_only(scale_range=(0.95, 1.05)))(_wall(b=256), torch.Generator().manual_seed(0))
    ratio = out / 2.0
    assert torch.allclose(ratio, ratio[:, :1, :1])  # one factor per image
    assert 0.95 <= float(ratio.min()) < 0.96 and 1.04 < float(ratio.max()) <= 1.05
    out = DepthNoise(_only(perlin_amp=0.03))(_wall(b=256), torch.Generator().manual_seed(0))
    rel = out / 2.0 - 1.0
    assert 0.005 < float(rel.abs().amax()) <= 0.03 * 1.1  # bicubic may overshoot the lattice slightly
    neighbour_step = (rel[:, :, 1:] - rel[:, :, :-1]).abs().mean()
    assert float(neighbour_step) < 0.3 * float(rel.abs().mean())  # smooth: white noise gives about 1.1


def test_occlusion_shadow_matches_stereo_geometry() -> None:
    """A box at 1 m before a wall at 3 m: the left camera sees a shadow of fx*b*(1/1 - 1/3) px left of the box."""
    w, b = 320, 0.095
    depth = torch.full((1, 10, w), 3.0)
    depth[:, :, 200:240] = 1.0
    shadow = occlusion_mask(depth, b, 90.0)[0, 0]
    fx = 0.5 * w  # tan(45 deg) = 1
    width = fx * b * (1.0 / 1.0 - 1.0 / 3.0)
    cols = torch.nonzero(shadow).flatten()
    assert cols.max() == 199 and abs(len(cols) - width) <= 1.0
    out = DepthNoise(_only(occlusion_prob=1.0))(depth, torch.Generator().manual_seed(0))
    assert torch.equal(out[0, 0] == 0, shadow)


def test_full_pipeline_output_range_and_transform_has_no_nan() -> None:
    rng = np.random.default_rng(1)
    scene = pinhole_scene()[::20, ::20]  # 36 x 64
    depth = torch.from_numpy(np.stack([scene] * 32))
    depth[:4, :5] = float("inf")
    depth[4:8, :, :3] = float("nan")
    depth[8:] *= torch.from_numpy(rng.uniform(0.5, 3.0, (24, 1, 1)).astype(np.float32))
    cfg = DepthNoiseConfig()
    out = DepthNoise(cfg)(depth, torch.Generator().manual_seed(0))
    assert torch.isfinite(out).all()
    valid = out[out > 0]
    assert float(valid.min()) >= cfg.min_depth and float(valid.max()) <= cfg.max_depth
    obs = depth_transform_torch(out)
    assert obs.shape == (32, 18, 32) and torch.isfinite(obs).all()
    assert float(obs.min()) >= -0.5 and float(obs.max()) <= 0.5
