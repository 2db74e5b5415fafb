"""Perception timings: depth transform, depth noise batches, elevation-map update.

    python bench/perception_depth_map.py [--threads N]

Prints the median of repeated runs. Inputs are synthetic: a wall, floor and pole depth scene, and
LiDAR-like points on stairs.
"""
from __future__ import annotations

import sys as _sys
from pathlib import Path as _Path

_sys.path[0] = str(_Path(__file__).resolve().parents[1])  # bench/perception.py would shadow the package

import argparse
import time
from typing import Callable

import numpy as np
import torch

from perception.depth import DepthTransform, depth_transform_torch
from perception.depth_noise import DepthNoise
from perception.elevation import ElevationMap


def median_ms(fn: Callable[[], object], repeats: int) -> float:
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(times))


def depth_scene(w: int, h: int) -> np.ndarray:
    """Z-depth, 90 deg HFOV: wall at 2.5 m, floor 0.8 m below, a 2 cm pole at 1 m, 5 % dropped pixels."""
    fx = 0.5 * w
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    depth = np.minimum(2.5, np.where(v > h / 2, 0.8 * fx / np.maximum(v - h / 2, 1e-9), np.inf))
    depth = np.where(np.abs((u - w / 2) / fx - 0.3) < 0.01, np.minimum(depth, 1.0), depth)
    depth[np.random.default_rng(0).random(depth.shape) < 0.05] = 0.0
    return depth.astype(np.float32)


def lidar_points(n: int, rng: np.random.Generator) -> np.ndarray:
    """n ground hits on 0.15 m stairs around a sensor at 0.7 m, with 2 cm noise."""
    r = 0.4 + 2.0 * np.sqrt(rng.random(n))
    a = rng.uniform(-np.pi, np.pi, n)
    x, y = r * np.cos(a), r * np.sin(a)
    z = np.clip(np.floor((x - 0.3) / 0.3) + 1, 0, 3) * 0.15 + rng.normal(0.0, 0.02, n)
    return np.column_stack([x, y, z])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    parser.add_argument("--quick", action="store_true", help="accepted for the CI bench check (this bench takes seconds as it is)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    print(f"torch threads: {torch.get_num_threads()}")

    tf = DepthTransform()
    raw = depth_scene(1280, 720)
    print(f"depth transform numpy 1280x720 -> 32x18: {median_ms(lambda: tf(raw), 200):.3f} ms")
    batch = torch.from_numpy(np.stack([raw] * 8))
    print(f"depth transform torch 8 x 1280x720: {median_ms(lambda: depth_transform_torch(batch), 10):.1f} ms")

    noise, gen = DepthNoise(), torch.Generator().manual_seed(0)
    for w, h in ((32, 18), (64, 36)):
        clean = torch.from_numpy(np.stack([depth_scene(w, h)] * 256))
        t_noise = median_ms(lambda: noise(clean, gen), 10)
        t_both = median_ms(lambda: depth_transform_torch(noise(clean, gen)), 10)
        print(f"depth noise batch 256 at {w}x{h}: {t_noise:.1f} ms (with transform to 32x18: {t_both:.1f} ms)")

    rng = np.random.default_rng(0)
    scans = [lidar_points(20_000, rng) for _ in range(8)]
    emap, origin, k = ElevationMap(), np.array([0.0, 0.0, 0.7]), [0]

    def update() -> None:
        k[0] += 1
        emap.update(scans[k[0] % len(scans)], origin, t=0.1 * k[0])

    print(f"elevation update, 20k-point scan: {median_ms(update, 50):.2f} ms")

    def inpaint() -> None:
        update()
        emap.heights(inpaint=True)

    print(f"elevation update + inpaint: {median_ms(inpaint, 20):.2f} ms")


if __name__ == "__main__":
    main()
