"""The 17 x 11 height-scan observation, one definition for the runtime (elevation map) and training (exact terrain).

Conventions (legged_gym, ``envs/base/legged_robot.py``):
  * points: x in [-0.8, 0.8] (17), y in [-0.5, 0.5] (11), 0.1 m apart. The grid is centred on the
    base and rotated by the base yaw only, so roll and pitch do not tilt the scan;
  * flatten order: **y fastest**. Point k = ix * ny + iy sits at (xs[ix], ys[iy]), which is
    legged_gym's ``meshgrid(x, y, indexing="ij")``. ``obs.reshape(B, 17, 11)`` is therefore
    the (x, y) image that the height-scan CNN reads as (1, 17, 11). IsaacLab uses x fastest;
    do not mix the two;
  * value: obs = clip(base_z - h - offset, -clip, clip) * scale, with offset 0.5, clip 1 and scale 5,
    legged_gym's ``clip(root_z - 0.5 - h, -1, 1) * obs_scales.height_measurements``. For Kuavo
    (base about 0.86 m above the soles) flat ground reads about 1.8, and the scan spans terrain
    from 1.5 m below the base to 0.5 m above it.
``height_fn(x, y)`` takes world-xy arrays of shape (B, 187) and returns heights of the same shape.
Training passes the exact terrain; the runtime passes ``ElevationMap.query``. NaN heights pass
through ``encode`` unchanged, so the caller decides what unknown terrain means.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any, Callable

import numpy as np
import torch

Array = np.ndarray | torch.Tensor


@dataclass(frozen=True)
class HeightScanGrid:
    x_min: float = -0.8
    x_max: float = 0.8
    nx: int = 17
    y_min: float = -0.5
    y_max: float = 0.5
    ny: int = 11
    offset: float = 0.5
    clip: float = 1.0
    scale: float = 5.0
    flatten: str = "y_fastest"  # k = ix * ny + iy; fixed, recorded for the policy contract
    frame: str = "base_yaw"  # base position, yaw-only rotation

    def __post_init__(self) -> None:
        if self.flatten != "y_fastest" or self.frame != "base_yaw":
            raise ValueError("only flatten='y_fastest', frame='base_yaw' are defined")

    @property
    def n_points(self) -> int:
        return self.nx * self.ny

    @property
    def xs(self) -> np.ndarray:
        return np.linspace(self.x_min, self.x_max, self.nx)

    @property
    def ys(self) -> np.ndarray:
        return np.linspace(self.y_min, self.y_max, self.ny)

    def local_points(self) -> np.ndarray:
        """(n_points, 2) scan points in the base-yaw frame, y fastest."""
        gx, gy = np.meshgrid(self.xs, self.ys, indexing="ij")
        return np.stack([gx.ravel(), gy.ravel()], axis=1)

    def scan_points(self, base_pos: Array, base_yaw: Array) -> Array:
        """World xy of the scan points: base_pos (B, 3) or (B, 2), base_yaw (B,) -> (B, n_points, 2)."""
        xp = torch if isinstance(base_pos, torch.Tensor) else np
        local = self.local_points()
        if xp is torch:
            local = torch.as_tensor(local, dtype=base_pos.dtype, device=base_pos.device)
        c, s = xp.cos(base_yaw)[:, None], xp.sin(base_yaw)[:, None]
        lx, ly = local[None, :, 0], local[None, :, 1]
        return xp.stack([base_pos[:, 0:1] + c * lx - s * ly, base_pos[:, 1:2] + s * lx + c * ly], -1)

    def sample(self, height_fn: Callable[[Array, Array], Array], base_pos: Array, base_yaw: Array) -> Array:
        """Raw terrain heights (B, n_points) under the scan points."""
        pts = self.scan_points(base_pos, base_yaw)
        return height_fn(pts[..., 0], pts[..., 1])

    def encode(self, base_z: Array, heights: Array) -> Array:
        """Policy observation (B, n_points): clip(base_z - h - offset, -clip, clip) * scale."""
        xp = torch if isinstance(heights, torch.Tensor) else np
        return xp.clip(base_z[:, None] - heights - self.offset, -self.clip, self.clip) * self.scale

    def to_dict(self) -> dict[str, Any]:
        """Fields plus the derived spacing and a formula string, for the policy contract JSON."""
        return {**asdict(self), "n_points": self.n_points,
                "dx": (self.x_max - self.x_min) / (self.nx - 1), "dy": (self.y_max - self.y_min) / (self.ny - 1),
                "value": "clip(base_z - h - offset, -clip, clip) * scale", "index": "k = ix * ny + iy"}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> HeightScanGrid:
        """Inverse of ``to_dict`` (derived keys are ignored)."""
        return cls(**{k: d[k] for k in cls.__dataclass_fields__})
