"""The shipped scenes through the lockstep rig, a few seeds each: what ``make sim`` shows, repeated.

Each run is ``guidewalk-run --sim --rig lockstep --scene S --seed N --duration 45`` towards the scene's
own goal (course 5.5 m, detour 5 m ahead). The seed moves the emulator's friction and sensor noise,
so the runs differ while each repeats exactly. Prints arrivals, falls, time to goal and path length per
scene, and writes hil_seeds.json into ``--out`` (each run's folder beside it: trajectory.png, summary.json).

    python bench/hil_seeds.py [--scenes course,detour] [--seeds 0,1,2,3] [--policy FILE] [--time-budget S]
                              [--out runs/bench_hil_seeds]
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from _hil import run_sim  # bench/ is the script's directory; _hil puts the repo on the path
from sim_hw.scenes import build_scene

KEYS = ("goal_reached", "fell", "time_to_goal_s", "time_budget_s", "path_length_m", "min_obstacle_distance_m",
        "stop_reason")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenes", default="course,detour")
    p.add_argument("--seeds", default="0,1,2,3")
    p.add_argument("--policy", default=None, help="exported student (default: the shipped one)")
    p.add_argument("--time-budget", type=float, default=None, help="seconds for the goal (default: the runtime's)")
    p.add_argument("--out", type=Path, default=Path("runs/bench_hil_seeds"))
    p.add_argument("--quick", action="store_true", help="one scene and seed for 3 s of simulated time: the code path in seconds")
    a = p.parse_args()
    if a.quick:
        a.scenes, a.seeds = "detour", "0"
    duration = "3" if a.quick else "45"
    seeds = [int(s) for s in a.seeds.split(",")]
    rows, summary = [], {}
    for scene in a.scenes.split(","):
        goal = ",".join(f"{v:g}" for v in build_scene(scene, seed=0).goal)
        for seed in seeds:
            s = run_sim(["--rig", "lockstep", "--scene", scene, "--goal", goal, "--duration", duration, "--seed", str(seed)],
                        a.out / f"{scene}_{seed}", a.policy, a.time_budget)
            rows.append({"scene": scene, "goal": goal, "seed": seed, **{k: s[k] for k in KEYS}})
            r = rows[-1]
            print(f"{scene} seed {seed}: {'arrived in %.2f s' % r['time_to_goal_s'] if r['goal_reached'] else r['stop_reason']}"
                  f"{', FELL' if r['fell'] else ''}, path {r['path_length_m']} m, closest {r['min_obstacle_distance_m']} m",
                  flush=True)
        mine = [r for r in rows if r["scene"] == scene]
        t = [r["time_to_goal_s"] for r in mine if r["goal_reached"]]
        summary[scene] = {"arrived": sum(r["goal_reached"] for r in mine), "fell": sum(r["fell"] for r in mine),
                          "runs": len(mine), "time_to_goal_s": [round(min(t), 2), round(max(t), 2)] if t else None,
                          "time_to_goal_s_mean": round(float(np.mean(t)), 2) if t else None}
    print("\nlockstep HIL, seeds " + a.seeds + (f", time budget {a.time_budget:g} s" if a.time_budget else ""))
    for scene, r in summary.items():
        print(f"{scene:8s} arrived {r['arrived']}/{r['runs']}, fell {r['fell']}, T {r['time_to_goal_s']} s")
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "hil_seeds.json").write_text(json.dumps({"time_budget_s": a.time_budget, "summary": summary,
                                                      "runs": rows}, indent=1))
    print(f"wrote {a.out / 'hil_seeds.json'}")


if __name__ == "__main__":
    main()
