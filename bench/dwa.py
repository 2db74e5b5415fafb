"""Time one batched DWA call (training/dwa.py) for 256 and 2048 environments.

Each environment has 12 circular obstacles (radius 0.1-0.5 m) scattered within 3 m of the robot, so a
few are in the camera's view, as in a cluttered training terrain. Prints one line per N (median over
the timed calls after warm-up) and a final JSON line.

    python bench/dwa.py [--device cpu|cuda] [--threads T] [--calls 20]
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from training.dwa import DWA, DWAConfig  # noqa: E402


def scene(n: int, m: int, device: torch.device, seed: int = 0):
    gen = torch.Generator().manual_seed(seed)
    yaw = torch.rand(n, 1, generator=gen) * 2 * math.pi - math.pi
    pose = torch.cat([torch.rand(n, 2, generator=gen) * 20 - 10, yaw], 1)
    vel = torch.cat([torch.rand(n, 1, generator=gen), torch.rand(n, 1, generator=gen) * 2 - 1], 1)
    goal = pose[:, :2] + torch.randn(n, 2, generator=gen) * 5
    rho = 0.8 + 2.2 * torch.rand(n, m, generator=gen)
    phi = torch.rand(n, m, generator=gen) * 2 * math.pi
    obstacles = torch.stack([pose[:, 0:1] + rho * torch.cos(phi), pose[:, 1:2] + rho * torch.sin(phi),
                             0.1 + 0.4 * torch.rand(n, m, generator=gen)], -1)
    mask = torch.ones(n, m, dtype=torch.bool)
    return tuple(t.to(device) for t in (pose, vel, goal, obstacles, mask))


def time_call(dwa: DWA, args, calls: int, warmup: int = 5) -> float:
    sync = torch.cuda.synchronize if dwa.device.type == "cuda" else (lambda: None)
    for _ in range(warmup):
        dwa(*args)
    times = []
    for _ in range(calls):
        sync()
        t0 = time.perf_counter()
        dwa(*args)
        sync()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=torch.get_num_threads())
    parser.add_argument("--calls", type=int, default=20)
    parser.add_argument("--obstacles", type=int, default=12)
    parser.add_argument("--quick", action="store_true", help="3 calls on 4 obstacles: the code path in seconds")
    args = parser.parse_args()
    if args.quick:
        args.calls, args.obstacles = 3, 4
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    cfg = DWAConfig()
    dwa = DWA(cfg, device)
    results = []
    for n in (256, 2048):
        inputs = scene(n, args.obstacles, device)
        seconds = time_call(dwa, inputs, args.calls)
        pose, _, goal, obstacles, _ = inputs
        ox, oy, _, _ = dwa._to_robot_frame(pose, obstacles, goal)
        in_view = dwa._in_fov(ox, oy, obstacles[..., 2]).sum(1).float()  # the cost grows with the max
        results.append(dict(n_envs=n, ms_per_call=round(seconds * 1e3, 3),
                            in_view_mean=round(float(in_view.mean()), 2), in_view_max=int(in_view.max())))
        print(f"DWA {device.type} threads={args.threads}: N={n:5d} envs x {args.obstacles} obstacles, "
              f"{cfg.n_v}x{cfg.n_omega} samples: {seconds * 1e3:8.2f} ms/call (median of {args.calls}; "
              f"in view: mean {in_view.mean():.1f}, max {int(in_view.max())})")
    print(json.dumps(dict(bench="dwa", device=str(device), threads=args.threads, torch=torch.__version__,
                          samples=cfg.n_v * cfg.n_omega, obstacles=args.obstacles, calls=args.calls,
                          results=results)))


if __name__ == "__main__":
    main()
