"""Training-time stereo depth noise: batched, seeded torch. It is applied to clean renders before ``DepthTransform``.

The stages run in the order of "Now You See That" (reference section 4). Depth is in metres and 0
means "no measurement", as on the Orbbec Gemini 335L:

  1. stereo holes: left-right occlusion shadows (exact for a rectified pair, from the disparity)
     and random dropout of pixels at depth edges, where real matchers fail;
  2. random convolution: each image gets its own 3x3 kernel, mixed with the identity. It blurs
     valid pixels only, so foreground and background mix at edges (flying pixels);
  3. Gaussian noise with std = base + quad * d^2 (stereo error grows with d^2, via disparity);
  4. fractal value ("Perlin-like") noise: a smooth multiplicative field, the low-frequency matching
     and calibration error;
  5. scale randomisation: one depth scale factor per image (baseline/intrinsics calibration bias);
  6. zero-pixel failures: random pixels set to 0;
  7. max-pixel failures: random pixels set to ``max_depth``;
  8. clipping: readings outside [min_depth, max_depth] become 0, as the sensor reports no depth
     there. NYST's spatial crop is not used: the policy image keeps the camera's geometry.

Default magnitudes are plausible for the 335L (95 mm baseline, 90 deg HFOV; no datasheet was found):
Gaussian 7 mm at 1 m and 3.9 cm at 3 m (1.3 %); Perlin up to 3 % of depth; scale +/-3 %; failures
up to 2 % (zero) and 0.5 % (max) of the pixels. Each image draws its own level of each stage.
Every stage turns off when its probability, amplitude or rate is 0 (scale: range (1, 1)).

Applied at the camera resolution, the later min-pool sees the real effect of per-pixel noise (the
nearest of many noisy pixels lies about 3 sigma low). Applied at 18 x 32, each pixel stands for a
whole cell, so raise ``gauss_std_*`` if that bias matters.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F


@dataclass(frozen=True)
class DepthNoiseConfig:
    """Magnitudes per stage. "Per image" values are drawn U(0, max) unless a range is given."""

    hfov_deg: float = 90.0  # horizontal FoV of the image being noised (sets fx in pixels)
    baseline_m: float = 0.095  # Gemini 335L stereo baseline
    occlusion_prob: float = 0.8  # per image: cut the right-camera occlusion shadows
    edge_rel_jump: float = 0.1  # |neighbour jump| / depth above which a pixel is on a depth edge
    edge_drop_prob: float = 0.5  # chance of dropping each edge pixel
    conv_prob: float = 0.3  # per image: apply a random 3x3 convolution
    conv_max_mix: float = 0.5  # weight of the random kernel against the identity, U(0, max)
    gauss_std_base: float = 0.003  # m
    gauss_std_quad: float = 0.004  # m per m^2
    gauss_level: tuple[float, float] = (0.5, 1.5)  # per-image multiplier of the Gaussian std
    perlin_amp: float = 0.03  # max relative amplitude of the smooth field, per image U(0, max)
    perlin_octaves: int = 3
    perlin_cells: int = 2  # lattice cells across the image height at the lowest octave
    scale_range: tuple[float, float] = (0.97, 1.03)
    zero_rate_max: float = 0.02  # per image fraction U(0, max)
    max_rate_max: float = 0.005  # per image fraction U(0, max)
    min_depth: float = 0.17  # sensor minimum range (m)
    max_depth: float = 6.0  # sensor maximum range (m); max-pixel failures read this


class DepthNoise:
    """``noise(depth (B, H, W) metres, generator) -> (B, H, W)``. The same generator state gives the same output."""

    def __init__(self, cfg: DepthNoiseConfig = DepthNoiseConfig()) -> None:
        self.cfg = cfg

    def __call__(self, depth: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        if depth.ndim != 3:
            raise ValueError(f"expected (B, H, W), got shape {tuple(depth.shape)}")
        cfg, g = self.cfg, generator
        d = depth.to(torch.float32)
        d = torch.where(torch.isfinite(d) & (d > 0), d, torch.zeros_like(d))
        d = self._stereo_holes(d, g)
        d = self._random_conv(d, g)
        valid = d > 0
        std = (cfg.gauss_std_base + cfg.gauss_std_quad * d * d) * _uniform(d, g, *cfg.gauss_level)
        d = d + std * torch.randn(d.shape, generator=g, device=d.device)
        d = d * (1.0 + _uniform(d, g, 0.0, cfg.perlin_amp) * self._fractal_field(d, g))
        d = d * _uniform(d, g, *cfg.scale_range)
        d = torch.where(valid, d, torch.zeros_like(d))
        d = torch.where(_rand(d, g) < _uniform(d, g, 0.0, cfg.zero_rate_max), torch.zeros_like(d), d)
        d = torch.where(_rand(d, g) < _uniform(d, g, 0.0, cfg.max_rate_max), torch.full_like(d, cfg.max_depth), d)
        in_range = (d >= cfg.min_depth) & (d <= cfg.max_depth)
        return torch.where(in_range, d, torch.zeros_like(d))

    def _stereo_holes(self, d: torch.Tensor, g: torch.Generator) -> torch.Tensor:
        cfg = self.cfg
        shadow = occlusion_mask(d, cfg.baseline_m, cfg.hfov_deg) & (_uniform(d, g, 0.0, 1.0) < cfg.occlusion_prob)
        drop = _depth_edges(d, cfg.edge_rel_jump) & (_rand(d, g) < cfg.edge_drop_prob)
        return torch.where(shadow | drop, torch.zeros_like(d), d)

    def _random_conv(self, d: torch.Tensor, g: torch.Generator) -> torch.Tensor:
        b = d.shape[0]
        mix = _uniform(d, g, 0.0, self.cfg.conv_max_mix) * (_uniform(d, g, 0.0, 1.0) < self.cfg.conv_prob)
        rand_k = torch.rand((b, 9, 1, 1), generator=g, device=d.device)
        kernel = mix[:, None] * rand_k / rand_k.sum(1, keepdim=True)
        kernel[:, 4] += 1.0 - mix
        valid = (d > 0).to(d.dtype)
        num, den = _conv3x3(d * valid, kernel), _conv3x3(valid, kernel)
        return torch.where((valid > 0) & (den > 0), num / den.clamp_min(1e-12), torch.zeros_like(d))

    def _fractal_field(self, d: torch.Tensor, g: torch.Generator) -> torch.Tensor:
        """Random lattices, frequency doubling and weight halving per octave, summed on the finest
        lattice and upsampled once (bicubic) to the image: a smooth field in about [-1, 1]."""
        b, h, w = d.shape
        top_h = self.cfg.perlin_cells * 2 ** (self.cfg.perlin_octaves - 1)
        top = (top_h + 1, max(1, math.ceil(top_h * w / h)) + 1)
        field = torch.zeros((b, 1) + top, dtype=d.dtype, device=d.device)
        total = 0.0
        for octave in range(self.cfg.perlin_octaves):
            cells_h = self.cfg.perlin_cells * 2**octave
            cells_w = max(1, math.ceil(cells_h * w / h))
            lattice = torch.rand((b, 1, cells_h + 1, cells_w + 1), generator=g, device=d.device) * 2.0 - 1.0
            weight = 0.5**octave
            field = field + weight * F.interpolate(lattice, size=top, mode="bilinear", align_corners=True)
            total += weight
        return F.interpolate(field / total, size=(h, w), mode="bicubic", align_corners=True)[:, 0]


def occlusion_mask(d: torch.Tensor, baseline_m: float, hfov_deg: float) -> torch.Tensor:
    """Pixels of the left (reference) image that the right camera cannot see, for a rectified pair.

    A left pixel u at disparity disp = fx*b/d lands at r = u - disp in the right image. A nearer
    surface further right (u' > u) with r' <= r hides it, so the pixel is shadowed when the minimum
    of r over u' > u is at most r. One reversed cummin per row does this.
    """
    b, h, w = d.shape
    fx = 0.5 * w / math.tan(math.radians(hfov_deg) / 2.0)
    u = torch.arange(w, dtype=d.dtype, device=d.device)
    valid = d > 0
    r = torch.where(valid, u - fx * baseline_m / d.clamp_min(1e-6), torch.full_like(d, math.inf))
    suffix_min = torch.flip(torch.cummin(torch.flip(r, dims=[2]), dim=2).values, dims=[2])
    right_min = F.pad(suffix_min[:, :, 1:], (0, 1), value=math.inf)
    return valid & (right_min <= r)


def _depth_edges(d: torch.Tensor, rel_jump: float) -> torch.Tensor:
    """Valid pixels with a valid 4-neighbour more than ``rel_jump`` of their depth away."""
    edge = torch.zeros_like(d, dtype=torch.bool)
    for dim in (1, 2):
        n = d.shape[dim]
        a, c = d.narrow(dim, 0, n - 1), d.narrow(dim, 1, n - 1)
        jump = torch.where((a > 0) & (c > 0), (a - c).abs(), torch.zeros_like(a))
        edge.narrow(dim, 0, n - 1).logical_or_(jump > rel_jump * a)
        edge.narrow(dim, 1, n - 1).logical_or_(jump > rel_jump * c)
    return edge


def _conv3x3(x: torch.Tensor, kernel: torch.Tensor) -> torch.Tensor:
    """Per-image 3x3 correlation with zero padding: x (B, H, W), kernel (B, 9, 1, 1) in row-major taps."""
    h, w = x.shape[1:]
    p = F.pad(x, (1, 1, 1, 1))
    out = torch.zeros_like(x)
    for k in range(9):
        out += kernel[:, k] * p[:, k // 3:k // 3 + h, k % 3:k % 3 + w]
    return out


def _rand(d: torch.Tensor, g: torch.Generator) -> torch.Tensor:
    return torch.rand(d.shape, generator=g, device=d.device)


def _uniform(d: torch.Tensor, g: torch.Generator, lo: float, hi: float) -> torch.Tensor:
    """One U(lo, hi) draw per image, shaped (B, 1, 1) to broadcast over pixels."""
    return lo + (hi - lo) * torch.rand((d.shape[0], 1, 1), generator=g, device=d.device)
