"""Runtime timing figures: ``guidewalk-run --sim`` for N seconds with the emulator on the same machine.

Prints tick lateness p50/p99/max, overruns, sensor-to-command latency (joint-state stamp at the
emulator -> command sent) and, separately, policy inference p50/p99 of the exported-student path
(PolicyRunner with a random-weight student: a timing fixture only, never a shipped policy) —
the runtime itself only runs inference in WALK, which needs a trained policy.
Run: python bench/runtime_jitter.py [--seconds 60]
"""
from __future__ import annotations

import sys as _sys
from pathlib import Path as _Path

_sys.path[0] = str(_Path(__file__).resolve().parents[1])  # bench/perception.py would shadow the package

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch


def inference_ms(calls: int = 2000) -> dict:
    from policy.export import export_policy, load_policy
    from policy.networks import StudentNet
    from runtime.policy_runner import PolicyRunner

    with tempfile.TemporaryDirectory() as d:
        torch.manual_seed(0)
        path = export_policy(StudentNet(), Path(d) / "fixture.pt", provenance={"what": "timing fixture"})
        runner = PolicyRunner(load_policy(path), threads=1)
    c = runner.contract
    meas = dict(pose_cmd=np.zeros((1, 3)), base_ang_vel=np.zeros((1, 3)), projected_gravity=np.array([[0, 0, -1.0]]),
                joint_pos=np.asarray(c.default_q)[None], joint_vel=np.zeros((1, 26)), time_left=np.array([10.0]),
                height_scan=np.full((1, 187), 1.8), depth=np.zeros((1, 18, 32)))
    t = []
    for _ in range(calls):
        t0 = time.perf_counter()
        runner.infer(**meas)
        t.append((time.perf_counter() - t0) * 1e3)
        time.sleep(0.001)
    t = np.array(t)
    return {"p50": round(float(np.percentile(t, 50)), 4), "p99": round(float(np.percentile(t, 99)), 4)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--seconds", type=float, default=60.0)
    p.add_argument("--out", type=Path, default=Path("runs/bench_jitter"))
    p.add_argument("--config", type=Path, default=None, help="runtime config JSON (e.g. with rt_priority)")
    args = p.parse_args()
    proc = subprocess.run([sys.executable, "-m", "runtime.cli", "--sim", "--scene", "flat", "--duration", str(args.seconds),
                           "--out", str(args.out), "--no-status", *(["--config", str(args.config)] if args.config else [])],
                          capture_output=True, text=True)
    if proc.returncode != 0:
        sys.exit(f"guidewalk-run failed: {proc.stderr[-2000:]}")
    s = json.loads((args.out / "summary.json").read_text())
    inf = inference_ms()
    late, s2c = s["lateness_ms"], s["sensor_to_command_ms"]
    print(f"ticks {s['ticks']} over {args.seconds:g} s, overruns {s['overruns']}  (goal: 0)")
    print(f"tick lateness ms: p50 {late['p50']:.3f}  p99 {late['p99']:.3f}  max {late['max']:.3f}  (goal: p99 < 1 ms)")
    print(f"sensor-to-command ms: p50 {s2c['p50']:.2f}  p99 {s2c['p99']:.2f}")
    print(f"policy inference ms (exported student path, 1 thread): p50 {inf['p50']:.3f}  p99 {inf['p99']:.3f}")
    print(json.dumps({"ticks": s["ticks"], "overruns": s["overruns"], "lateness_ms": late, "sensor_to_command_ms": s2c,
                      "inference_ms": inf, "realtime": s.get("realtime"), "jitter_png": str(args.out / "jitter.png")}))


if __name__ == "__main__":
    main()
