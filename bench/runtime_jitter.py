"""Runtime timing figures: ``guidewalk-run --sim`` for N seconds with the emulator on the same machine.

Prints tick lateness p50/p99/max, overruns, sensor-to-command latency (joint-state stamp at the
emulator -> command sent) and, separately, policy inference p50/p99 of the exported-student path
(PolicyRunner with a random-weight student: a timing fixture only, never a shipped policy) —
the runtime itself only runs inference in WALK, which needs a trained policy.
With ``--odometry lidar`` it runs the full exteroception path twice, the LiDAR chain inline in the
runtime process and in its own process (the default), and prints both with their p99 ratio.
With ``--bus all`` it runs once per joint bus (zenoh, CAN over socketcand + zenoh, the Leju hardware node
over DDS) and prints each one's sensor-to-command latency beside the others.
Run: python bench/runtime_jitter.py [--seconds 60] [--odometry lidar] [--bus all]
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
                height_scan=np.full((1, 187), 1.8), depth=np.zeros((1, 18, 32)), walk_steps=np.array([0]))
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
    p.add_argument("--odometry", choices=("groundtruth", "lidar"), default="groundtruth")
    p.add_argument("--quick", action="store_true", help="3 s and 200 inference calls: the code path in seconds")
    p.add_argument("--bus", choices=("zenoh", "can", "leju", "all"), default="zenoh",
                   help="the joint bus of the runs (all: one run per bus)")
    p.add_argument("--rig", choices=("robot", "desktop"), default=None,
                   help="desktop: the shared-desktop watchdog slack (the CAN motors' 100 ms timeout trips on 2 busy cores); "
                        "default robot, or desktop with --quick (a code-path check on whatever box runs it)")
    p.add_argument("--hog", type=int, default=None, metavar="CPU",
                   help="run a busy process pinned to this CPU during the run (other work on the robot computer)")
    args = p.parse_args()
    if args.quick:
        args.seconds = 3.0
    if args.rig is None:
        args.rig = "desktop" if args.quick else "robot"
    buses = ("zenoh", "can", "leju") if args.bus == "all" else (args.bus,)
    if args.bus == "all" and args.odometry == "lidar":
        sys.exit("--bus all runs ground-truth odometry (one run per bus)")
    modes = ["process", "inline"] if args.odometry == "lidar" else [None]
    runs = [(bus, None) for bus in buses] if len(buses) > 1 else [(buses[0], mode) for mode in modes]
    results = {}
    for bus, mode in runs:
        out = args.out if mode is None and len(buses) == 1 else args.out / (mode or bus)
        cmd = [sys.executable, "-m", "runtime.cli", "--sim", "--scene", "flat", "--duration", str(args.seconds),
               "--bus", bus, "--rig", args.rig, "--out", str(out), "--no-status", *(["--config", str(args.config)] if args.config else [])]
        if mode is not None:
            cmd += ["--odometry", "lidar", "--perception", mode]
        (out / "latch.json").unlink(missing_ok=True)  # an earlier run's fault would boot this one latched
        hog = None
        if args.hog is not None:
            hog = subprocess.Popen([sys.executable, "-c", f"import os; os.sched_setaffinity(0, [{args.hog}])\nwhile True: pass"])
        try:
            proc = subprocess.run(cmd, capture_output=True, text=True)
        finally:
            if hog is not None:
                hog.kill()
                hog.wait()
        if not (out / "summary.json").exists():
            sys.exit(f"guidewalk-run failed: {proc.stderr[-2000:]}")
        s = json.loads((out / "summary.json").read_text())
        late, s2c = s["lateness_ms"], s["sensor_to_command_ms"]
        label = f"[perception {mode}] " if mode is not None else (f"[{bus} bus] " if len(buses) > 1 else "")
        if s["faults"]:  # a fault is a result here (late ticks that damped, stale inputs): shown, not hidden
            print(f"{label}the run ended in a fault: {s['stop_reason']}")
        print(f"{label}ticks {s['ticks']} over {args.seconds:g} s, overruns {s['overruns']}  (goal: 0)")
        print(f"{label}tick lateness ms: p50 {late['p50']:.3f}  p99 {late['p99']:.3f}  max {late['max']:.3f}  (goal: p99 < 1 ms)")
        print(f"{label}sensor-to-command ms: p50 {s2c['p50']:.2f}  p99 {s2c['p99']:.2f}")
        send = s["send_ms"]
        print(f"{label}send ms: p50 {send['p50']:.3f}  p99 {send['p99']:.3f}  max {send['max']:.3f}  (goal: p99 < 1 ms); "
              f"real-time settings {s.get('realtime')}" + (f"; CPU hog on CPU {args.hog}" if args.hog is not None else ""))
        results[mode or (bus if len(buses) > 1 else "default")] = {"ticks": s["ticks"], "overruns": s["overruns"], "lateness_ms": late,
                                      "sensor_to_command_ms": s2c, "send_ms": send, "realtime": s.get("realtime"),
                                      "hog_cpu": args.hog, "faults": s["faults"],
                                      "jitter_png": str(out / "jitter.png")}
    if len(buses) > 1:
        print("sensor-to-command p99 ms by bus: " + ", ".join(
            f"{b} {results[b]['sensor_to_command_ms']['p99']:.2f}" for b in buses))
    if len(runs) == 2 and len(buses) == 1 and len(modes) == 2:
        a, b = results["inline"]["lateness_ms"]["p99"], results["process"]["lateness_ms"]["p99"]
        print(f"tick lateness p99, inline / own process: {a:.3f} / {b:.3f} ms = {a / max(b, 1e-6):.1f}x")
    inf = inference_ms(200 if args.quick else 2000)
    print(f"policy inference ms (exported student path, 1 thread): p50 {inf['p50']:.3f}  p99 {inf['p99']:.3f}")
    print(json.dumps({**results, "inference_ms": inf}))


if __name__ == "__main__":
    main()
