"""The whole runtime against the training environment: held-out detours through the lockstep rig.

``guidewalk-train eval`` scores the student in the batched training env; this runs the same kind of
scene through ``guidewalk-run --sim --rig lockstep`` (zenoh, 1 kHz PD, 2 ms command latency, the
rendered depth camera, the runtime's safety chain), one run per layout, and prints arrivals, falls
and closest approaches, so the two figures can be set side by side. The layouts are the detour
curriculum's (``training.terrain.level_params``) at an evaluation level, from evaluation's held-out
seed range; the goal is the scene's, 5 m ahead; every run starts facing +x.

    python bench/hil_detours.py [--layouts 8] [--level 1] [--policy FILE] [--time-budget S]
                                [--out runs/bench_hil_detours]
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from _hil import run_sim  # bench/ is the script's directory; _hil puts the repo on the path
from training.evaluate import EVAL_LEVELS, EVAL_OBSTACLE_SEED
from training.terrain import TerrainConfig, level_params


def layout(level: int, k: int) -> dict:
    params = level_params("detour", level, EVAL_LEVELS, TerrainConfig().tile_width, seed=EVAL_OBSTACLE_SEED + k)
    params.pop("seed")
    return params


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--layouts", type=int, default=8)
    p.add_argument("--level", type=int, default=1)
    p.add_argument("--policy", default=None, help="exported student (default: the shipped one)")
    p.add_argument("--time-budget", type=float, default=None,
                   help="seconds for the goal (default: the runtime's, 30 s for 5 m)")
    p.add_argument("--out", type=Path, default=Path("runs/bench_hil_detours"))
    p.add_argument("--quick", action="store_true", help="one layout for 3 s of simulated time: the code path in seconds")
    a = p.parse_args()
    if a.quick:
        a.layouts = 1
    duration = "3" if a.quick else "40"
    rows = []
    for k in range(a.layouts):
        params, out = layout(a.level, k), a.out / f"layout_{k}"
        s = run_sim(["--rig", "lockstep", "--scene", "detour", "--seed", str(k), "--scene-params", json.dumps(params),
                     "--goal", "5,0,0", "--duration", duration], out, a.policy, a.time_budget)
        row = {"layout": k, "params": params, "arrived": bool(s["goal_reached"]), "fell": bool(s["fell"]),
               "time_to_goal_s": s["time_to_goal_s"], "time_budget_s": s["time_budget_s"],
               "min_obstacle_distance_m": s["min_obstacle_distance_m"], "stop_reason": s["stop_reason"]}
        rows.append(row)
        print(f"layout {k}: wall {params['wall_length']} m at {params['wall_distance']} m, offset {params['offset']}, "
              f"yaw {params['yaw_deg']} deg, {params['n_posts']} posts -> "
              f"{'arrived in %.2f s' % s['time_to_goal_s'] if row['arrived'] else row['stop_reason']}, "
              f"closest {row['min_obstacle_distance_m']} m", flush=True)
    n = len(rows)
    arrived, fell = sum(r["arrived"] for r in rows), sum(r["fell"] for r in rows)
    t = [r["time_to_goal_s"] for r in rows if r["arrived"]]
    summary = {"level": a.level, "layouts": n, "time_budget_s": a.time_budget,
               "arrived_pct": round(100 * arrived / n, 1), "fell_pct": round(100 * fell / n, 1),
               "time_to_goal_s_mean": round(float(np.mean(t)), 2) if t else None,
               "closest_median_m": round(float(np.median([r["min_obstacle_distance_m"] for r in rows])), 3)}
    print(f"\nlockstep HIL, {n} held-out level-{a.level} detours: arrived {arrived}/{n} ({summary['arrived_pct']} %), "
          f"fell {fell}/{n}, T {summary['time_to_goal_s_mean']} s, closest approach median {summary['closest_median_m']} m")
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "hil_detours.json").write_text(json.dumps({"summary": summary, "runs": rows}, indent=1))
    montage(a.out, rows, a.out / "hil_detours.png")
    print(f"wrote {a.out / 'hil_detours.json'} and hil_detours.png (each run's folder beside them: trajectory.png, "
          "summary.json)")


def montage(out: Path, rows: list[dict], path: Path) -> None:
    """The runs' trajectory plots on one page, each titled with its outcome."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = 4
    fig, axes = plt.subplots(-(-len(rows) // cols), cols, figsize=(4 * cols, 2.9 * -(-len(rows) // cols)), squeeze=False)
    for ax in axes.flat:
        ax.axis("off")
    for ax, r in zip(axes.flat, rows):
        ax.imshow(plt.imread(out / f"layout_{r['layout']}" / "trajectory.png"))
        outcome = f"arrived {r['time_to_goal_s']:.1f} s" if r["arrived"] else r["stop_reason"]
        ax.set_title(f"layout {r['layout']}: {outcome}", color="#1e7b34" if r["arrived"] else "#b03a2e", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


if __name__ == "__main__":
    main()
