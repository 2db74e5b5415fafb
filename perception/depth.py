"""Depth image -> the policy's 18 x 32 depth observation, identical on the robot (numpy) and in training (torch).

Pooling is a *min*-pool: each output cell keeps the nearest valid depth among its pixels. The depth
image exists for obstacle avoidance, and an average (cv2 INTER_AREA) would wash a thin pole or a
table leg 1 m away into the 3 m background behind it; the minimum keeps it at its true distance.

Pixel conventions, handled explicitly:
  * invalid (hole): 0, negative, NaN, -inf -- the sensor's "no measurement"; ignored by the pool;
  * beyond range: > far or +inf (a ray that hit nothing) -- a valid reading saturated to ``far``;
  * closer than ``near``: clipped to ``near`` (the Gemini 335L returns nothing below ~0.17-0.25 m).
An output cell with no valid pixel is a hole. Holes take the nearest depth among their valid 3x3
neighbours (repeated ``hole_fill_iters`` times), so a hole never opens free space beside an
obstacle; holes still left are set to ``far``.

Range 0.2 .. 3.0 m: 0.2 m is about the 335L's minimum range. 3.0 m covers the obstacle horizon of
a walking humanoid (about 3 s at 1 m/s), and stereo error grows with d^2 (1-2 % at 3 m). The
camera sits about 1.6 m up, pitched 22 deg down, so the ground at the image centre lies about 4 m
away. Anything beyond 3 m is background that the policy does not need.

Normalisation: (d - near) / (far - near) - 0.5, which gives [-0.5, 0.5] with near = -0.5. This is
the Extreme Parkour convention and keeps the input zero-centred.

Output bins follow ``torch.nn.functional.adaptive_max_pool2d`` (start = floor(i*H/h),
end = ceil((i+1)*H/h)). For 1280x720 -> 32x18 these are exact 40x40 blocks.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch
import torch.nn.functional as F

_ONE = np.uint32(1)
_KERNEL3 = np.ones((3, 3), np.uint8)


@dataclass(frozen=True)
class DepthTransform:
    """Config and numpy implementation of the depth observation (call it on one (H, W) image in metres)."""

    out_w: int = 32
    out_h: int = 18
    near: float = 0.2
    far: float = 3.0
    hole_fill_iters: int = 2

    def __post_init__(self) -> None:
        if not 0.0 < self.near < self.far:
            raise ValueError(f"need 0 < near < far, got {self.near}, {self.far}")

    def __call__(self, depth_m: np.ndarray) -> np.ndarray:
        depth = np.ascontiguousarray(depth_m, dtype=np.float32)
        if depth.ndim != 2:
            raise ValueError(f"expected an (H, W) image, got shape {depth.shape}")
        if depth.shape[0] < self.out_h or depth.shape[1] < self.out_w:
            raise ValueError(f"image {depth.shape} is smaller than the output ({self.out_h}, {self.out_w})")
        # Seen as uint32, positive floats keep their order, negatives and NaN sort above +inf, and
        # 0 sorts first. Subtracting 1 (wrapping 0 to the maximum) makes a plain integer min
        # skip every invalid pixel. That takes one pass and no float NaN checks.
        bits = depth.view(np.uint32) - _ONE
        pooled = (_min_pool_bits(bits, self.out_h, self.out_w) + _ONE).view(np.float32)
        cells = np.where(pooled > 0, np.minimum(pooled, np.float32(self.far)), np.float32(np.inf))
        cells = np.maximum(cells, np.float32(self.near))
        for _ in range(self.hole_fill_iters):
            cells = np.where(np.isinf(cells), _min3x3(cells), cells)
        cells = np.where(np.isinf(cells), np.float32(self.far), cells)
        return self._normalise(cells)

    def _normalise(self, cells: np.ndarray | torch.Tensor) -> np.ndarray | torch.Tensor:
        near, inv_span, half = np.float32(self.near), np.float32(1.0 / (self.far - self.near)), np.float32(0.5)
        return (cells - float(near)) * float(inv_span) - float(half)

    def to_metres(self, obs: np.ndarray | torch.Tensor) -> np.ndarray | torch.Tensor:
        """Inverse of the normalisation (for inspection and tests)."""
        return (obs + 0.5) * (self.far - self.near) + self.near


def depth_transform_torch(depth: torch.Tensor, cfg: DepthTransform = DepthTransform()) -> torch.Tensor:
    """Batched torch twin of ``DepthTransform.__call__``: (B, H, W) metres -> (B, out_h, out_w), bit-identical."""
    if depth.ndim != 3:
        raise ValueError(f"expected (B, H, W), got shape {tuple(depth.shape)}")
    depth = depth.to(torch.float32)
    inf = torch.tensor(float("inf"), dtype=torch.float32, device=depth.device)
    valid = torch.where(depth > 0, depth.clamp_max(cfg.far), inf)
    b, h, w = valid.shape
    if h % cfg.out_h == 0 and w % cfg.out_w == 0:  # exact blocks; torch's CPU pooling kernels are slow
        cells = valid.view(b, cfg.out_h, h // cfg.out_h, cfg.out_w, w // cfg.out_w).amin(dim=(2, 4))
    else:
        cells = -F.adaptive_max_pool2d(-valid[:, None], (cfg.out_h, cfg.out_w))[:, 0]
    cells = cells.clamp_min(cfg.near)
    for _ in range(cfg.hole_fill_iters):
        cells = torch.where(torch.isinf(cells), _min3x3_torch(cells), cells)
    cells = torch.where(torch.isinf(cells), torch.full_like(cells, cfg.far), cells)
    return cfg._normalise(cells)


def _min3x3_torch(cells: torch.Tensor) -> torch.Tensor:
    """3x3 min filter over (B, h, w), replicated borders, as shifted minima."""
    h, w = cells.shape[1:]
    p = F.pad(cells[:, None], (1, 1, 1, 1), mode="replicate")[:, 0]
    out = cells.clone()
    for k in range(9):
        out = torch.minimum(out, p[:, k // 3:k // 3 + h, k % 3:k % 3 + w])
    return out


def _bins(n: int, out: int) -> np.ndarray:
    """reduceat indices [s0, e0, s1, e1, ..., s_last] for adaptive-pool bins (even entries are the bins)."""
    i = np.arange(out)
    starts, ends = (i * n) // out, -((-(i + 1) * n) // out)
    return np.stack([starts, ends], axis=1).ravel()[:-1]


def _min_pool_bits(bits: np.ndarray, out_h: int, out_w: int) -> np.ndarray:
    h, w = bits.shape
    if h % out_h == 0 and w % out_w == 0:  # exact blocks: reshape is 3x faster than reduceat
        rows = bits.reshape(out_h, h // out_h, w).min(axis=1)
        return rows.reshape(out_h, out_w, w // out_w).min(axis=2)
    cols = np.minimum.reduceat(bits, _bins(w, out_w), axis=1)[:, ::2]  # along rows first: the fast axis
    return np.minimum.reduceat(cols, _bins(h, out_h), axis=0)[::2]


def _min3x3(cells: np.ndarray) -> np.ndarray:
    """3x3 min filter. Replicated borders add no value that the window does not already hold."""
    return cv2.erode(cells, _KERNEL3, borderType=cv2.BORDER_REPLICATE)
