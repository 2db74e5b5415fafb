"""HIL on this machine: the real-time desktop rig against the lockstep rig, same student, same scene.

Runs ``guidewalk-run --sim`` ``--runs`` times per rig (default: the shipped student, flat, goal 5 m
ahead) and prints, per rig, arrivals and falls, time to goal, the runtime's sensor-to-command p99,
the emulator's late physics steps, and simulated seconds per wall second. Writes hil_rigs.json and
hil_rigs.png (time to goal and sensor-to-command per run) into ``--out``.

    python bench/hil_rigs.py [--runs 3] [--scene flat] [--goal 5,0,0] [--out runs/bench_hil]
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from _hil import run_sim  # bench/ is the script's directory; _hil puts the repo on the path

RIGS = ("desktop", "lockstep")


def one_run(rig: str, scene: str, goal: str, out: Path, policy: str | None, duration: float = 40.0) -> dict:
    s = run_sim(["--rig", rig, "--scene", scene, "--goal", goal, "--duration", str(duration)], out, policy)
    emu = s.get("emulator") or {}
    ls = s.get("lockstep") or {}
    return {"rig": rig, "arrived": bool(s["goal_reached"]), "fell": bool(s["fell"]), "time_to_goal_s": s["time_to_goal_s"],
            "s2c_p99_ms": s["sensor_to_command_ms"]["p99"], "overruns": s["overruns"],
            "emulator_late_steps": (emu.get("counters") or {}).get("overruns"),
            "sim_per_wall": ls.get("sim_per_wall", emu.get("rtf_last_s")), "stop_reason": s["stop_reason"]}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--runs", type=int, default=3)
    p.add_argument("--scene", default="flat")
    p.add_argument("--goal", default="5,0,0")
    p.add_argument("--policy", default=None, help="exported student (default: the shipped one)")
    p.add_argument("--out", type=Path, default=Path("runs/bench_hil"))
    p.add_argument("--quick", action="store_true", help="one run per rig for 3 s: the code path in seconds")
    a = p.parse_args()
    if a.quick:
        a.runs = 1
    results = {rig: [] for rig in RIGS}
    for i in range(a.runs):  # interleaved, so both rigs see the same machine load
        for rig in RIGS:
            r = one_run(rig, a.scene, a.goal, a.out / f"{rig}_{i}", a.policy, 3.0 if a.quick else 40.0)
            results[rig].append(r)
            print(f"{rig:8s} run {i}: {'arrived' if r['arrived'] else 'FELL' if r['fell'] else 'no arrival'}"
                  f" ({r['stop_reason']}), s2c p99 {r['s2c_p99_ms']} ms, emulator late steps {r['emulator_late_steps']}",
                  flush=True)
    print(f"\n{a.scene}, goal {a.goal}, {a.runs} runs per rig")
    print(f"{'rig':9s} {'arrived':>8s} {'fell':>5s} {'T mean s':>9s} {'s2c p99 ms':>11s} {'late steps':>11s} {'sim/wall':>9s}")
    summary = {}
    for rig, rs in results.items():
        t = [r["time_to_goal_s"] for r in rs if r["arrived"]]
        row = {"arrived": sum(r["arrived"] for r in rs), "fell": sum(r["fell"] for r in rs),
               "time_to_goal_s_mean": round(float(np.mean(t)), 3) if t else None,
               "s2c_p99_ms_median": round(float(np.median([r["s2c_p99_ms"] for r in rs])), 2),
               "emulator_late_steps_median": float(np.median([r["emulator_late_steps"] or 0 for r in rs])),
               "sim_per_wall_median": round(float(np.median([r["sim_per_wall"] or 0 for r in rs])), 3)}
        summary[rig] = row
        print(f"{rig:9s} {row['arrived']:>5d}/{len(rs):<2d} {row['fell']:>5d} {str(row['time_to_goal_s_mean']):>9s} "
              f"{row['s2c_p99_ms_median']:>11.2f} {row['emulator_late_steps_median']:>11.0f} {row['sim_per_wall_median']:>9.3f}")
    ratio = summary["desktop"]["s2c_p99_ms_median"] / max(summary["lockstep"]["s2c_p99_ms_median"], 1e-9)
    print(f"sensor-to-command p99, desktop / lockstep: {ratio:.1f}x")
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "hil_rigs.json").write_text(json.dumps({"scene": a.scene, "goal": a.goal, "summary": summary,
                                                     "s2c_p99_ratio": round(ratio, 2), "runs": results}, indent=1))
    plot(results, a.out / "hil_rigs.png")
    print(f"wrote {a.out / 'hil_rigs.json'} and hil_rigs.png")


def plot(results: dict, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.5))
    for k, (rig, rs) in enumerate(results.items()):
        x = np.arange(len(rs)) + 0.2 * k
        axes[0].bar(x, [r["time_to_goal_s"] or 0 for r in rs], width=0.2, label=rig)
        axes[1].bar(x, [r["s2c_p99_ms"] for r in rs], width=0.2, label=rig)
    axes[0].set_title("time to goal (0 = did not arrive)")
    axes[0].set_ylabel("s")
    axes[1].set_title("sensor-to-command p99")
    axes[1].set_ylabel("ms")
    for ax in axes:
        ax.set_xlabel("run")
        ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    main()
