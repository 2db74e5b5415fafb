"""Runtime timing figures: ``guidewalk-run --sim`` for N seconds with the emulator on the same machine.

Prints tick lateness p50/p99/max, overruns, sensor-to-command latency (joint-state stamp at the
emulator -> command sent) and, separately, policy inference p50/p99 of the exported-student path
(PolicyRunner with a random-weight student: a timing fixture only, never a shipped policy) —
the runtime itself only runs inference in WALK, which needs a trained policy.
With ``--odometry lidar`` it runs the full exteroception path twice, the LiDAR chain inline in the
runtime process and in its own process (the default), and prints both with their p99 ratio.
With ``--bus all`` it runs once per joint bus (zenoh, CAN over socketcand + zenoh, the Leju hardware node
over DDS) and prints each one's sensor-to-command latency beside the others.
With ``--without-rt`` a config's real-time settings (``rt_priority``, ``cpu_affinity``, ``runtime_cpus``) are taken out for a
second run, printed beside the first. Each run prints what its late wakes waited for (a core, or the
GIL and the timer: ``runtime.sched_stats``) and the machine's CPU use during it (/proc/stat).
Run: python bench/runtime_jitter.py [--seconds 60] [--odometry lidar] [--bus all] [--without-rt]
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
    """``PolicyRunner.infer`` (assemble, TorchScript student, finite check) at one thread, p50/p99 ms: back to
    back (the issue's figure) and paced as the control thread calls it (50 Hz on the runtime's clock).

    Why both: on this shared VM the paced call starts with caches that other work used for 19 ms, and
    takes 3-4x as long; at 1 kHz pacing the figures are those of back to back (docs/realtime.md).
    """
    import threading

    from policy.export import export_policy, load_policy
    from policy.networks import StudentNet
    from runtime.clock import WallClock
    from runtime.config import RuntimeConfig
    from runtime.policy_runner import PolicyRunner

    with tempfile.TemporaryDirectory() as d:
        torch.manual_seed(0)
        path = export_policy(StudentNet(), Path(d) / "fixture.pt", provenance={"what": "timing fixture"})
        runner = PolicyRunner(load_policy(path), threads=1)
    c = runner.contract
    meas = dict(pose_cmd=np.zeros((1, 3)), base_ang_vel=np.zeros((1, 3)), projected_gravity=np.array([[0, 0, -1.0]]),
                joint_pos=np.asarray(c.default_q)[None], joint_vel=np.zeros((1, 26)), time_left=np.array([10.0]),
                height_scan=np.full((1, 187), 1.8), depth=np.zeros((1, 18, 32)), walk_steps=np.array([0]))
    cfg, clock, never = RuntimeConfig(), WallClock(), threading.Event()

    def timed(period_s: float) -> dict:
        deadline, t = clock.now(), []
        for _ in range(calls):
            if period_s:  # sleeping then spinning to each deadline, as the control thread does
                deadline += period_s
                clock.sleep_until(deadline, cfg.spin_us * 1e-6, never)
            t0 = time.perf_counter()
            runner.infer(**meas)
            t.append((time.perf_counter() - t0) * 1e3)
        return {"p50": round(float(np.percentile(t, 50)), 4), "p99": round(float(np.percentile(t, 99)), 4)}

    return {"back_to_back": timed(0.0), "paced": timed(cfg.period_s)}


def cpu_times() -> list[int]:
    """The machine's jiffies: user, nice, system, idle, iowait, irq, softirq, steal."""
    return [int(v) for v in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:9]]


def cpu_use(before: list[int], after: list[int]) -> dict:
    """Percent of all CPUs' time between two ``cpu_times`` readings."""
    d = [b - a for a, b in zip(before, after)]
    total = max(sum(d), 1)
    names = ("user", "nice", "system", "idle", "iowait", "irq", "softirq", "steal")
    return {n: round(100.0 * v / total, 1) for n, v in zip(names, d)}


def without_rt(config: Path | None, out: Path) -> Path:
    """The config with its real-time settings taken out (a second run's, beside the first)."""
    cfg = json.loads(config.read_text()) if config is not None else {}
    cfg = {k: v for k, v in cfg.items() if k not in ("rt_priority", "cpu_affinity", "runtime_cpus")}
    out.mkdir(parents=True, exist_ok=True)
    path = out / "config-without-rt.json"
    path.write_text(json.dumps(cfg))
    return path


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
    p.add_argument("--without-rt", action="store_true",
                   help="run a second time with the config's rt_priority, cpu_affinity and runtime_cpus taken out, beside the first")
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
    runs = [(bus, None, args.config) for bus in buses] if len(buses) > 1 else [(buses[0], mode, args.config) for mode in modes]
    if args.without_rt:
        if len(runs) > 1:
            sys.exit("--without-rt compares one run (one bus, ground-truth odometry)")
        runs.append((buses[0], None, without_rt(args.config, args.out)))
    results = {}
    for bus, mode, config in runs:
        rt_off = args.without_rt and config != args.config
        out = args.out / "without_rt" if rt_off else (args.out if mode is None and len(buses) == 1 else args.out / (mode or bus))
        cmd = [sys.executable, "-m", "runtime.cli", "--sim", "--scene", "flat", "--duration", str(args.seconds),
               "--bus", bus, "--rig", args.rig, "--out", str(out), "--no-status", *(["--config", str(config)] if config else [])]
        if mode is not None:
            cmd += ["--odometry", "lidar", "--perception", mode]
        (out / "latch.json").unlink(missing_ok=True)  # an earlier run's fault would boot this one latched
        hog = None
        if args.hog is not None:
            hog = subprocess.Popen([sys.executable, "-c", f"import os; os.sched_setaffinity(0, [{args.hog}])\nwhile True: pass"])
        cpu_before = cpu_times()
        try:
            proc = subprocess.run(cmd, capture_output=True, text=True)
        finally:
            cpu = cpu_use(cpu_before, cpu_times())
            if hog is not None:
                hog.kill()
                hog.wait()
        if not (out / "summary.json").exists():
            sys.exit(f"guidewalk-run failed: {proc.stderr[-2000:]}")
        s = json.loads((out / "summary.json").read_text())
        late, s2c = s["lateness_ms"], s["sensor_to_command_ms"]
        label = (f"[perception {mode}] " if mode is not None else (f"[{bus} bus] " if len(buses) > 1 else "")) \
            + ("[without real-time settings] " if rt_off else "")
        if s["faults"]:  # a fault is a result here (late ticks that damped, stale inputs): shown, not hidden
            print(f"{label}the run ended in a fault: {s['stop_reason']}")
        print(f"{label}ticks {s['ticks']} over {args.seconds:g} s, overruns {s['overruns']}  (goal: 0)")
        print(f"{label}tick lateness ms: p50 {late['p50']:.3f}  p99 {late['p99']:.3f}  max {late['max']:.3f}  (goal: p99 < 1 ms)")
        print(f"{label}sensor-to-command ms: p50 {s2c['p50']:.2f}  p99 {s2c['p99']:.2f}")
        send = s["send_ms"]
        print(f"{label}send ms: p50 {send['p50']:.3f}  p99 {send['p99']:.3f}  max {send['max']:.3f}  (goal: p99 < 1 ms); "
              f"real-time settings {s.get('realtime')}" + (f"; CPU hog on CPU {args.hog}" if args.hog is not None else ""))
        why, work = s.get("late_wakes") or {}, s.get("tick_work") or {}
        if why:
            print(f"{label}late wakes (> {why['threshold_ms']} ms): {why['count']}, waiting for a CPU {why['waiting_for_a_cpu_ms']} ms, "
                  f"for the GIL or the timer {why['waiting_for_the_gil_or_timer_ms']} ms (mostly CPU: {why['mostly_cpu']}, "
                  f"mostly GIL/timer: {why['mostly_gil_or_timer']})")
        if why.get("threads_that_ran"):  # a config with trace_late_wakes: who ran before each late wake
            print(f"{label}threads that ran most before the late wakes: " + ", ".join(
                f"{name} ({v['late_wakes']} wakes, {v['ran_ms']:.1f} ms)" for name, v in list(why["threads_that_ran"].items())[:6]))
        if work.get("wall_ms") is not None:
            print(f"{label}tick work p99 ms: wall {work['wall_ms']}  on a CPU {work['on_cpu_ms']}  runnable {work['runnable_ms']}  "
                  f"blocked (GIL or I/O) {work['blocked_ms']}")
        print(f"{label}machine CPU during the run (% of all cores): {cpu}")
        key = "without_rt" if rt_off else mode or (bus if len(buses) > 1 else "default")
        results[key] = {"late_wakes": why, "tick_work": work, "machine_cpu_pct": cpu,"ticks": s["ticks"], "overruns": s["overruns"], "lateness_ms": late,
                                      "sensor_to_command_ms": s2c, "send_ms": send, "realtime": s.get("realtime"),
                                      "hog_cpu": args.hog, "faults": s["faults"],
                                      "jitter_png": str(out / "jitter.png")}
    if len(buses) > 1:
        print("sensor-to-command p99 ms by bus: " + ", ".join(
            f"{b} {results[b]['sensor_to_command_ms']['p99']:.2f}" for b in buses))
    if len(runs) == 2 and len(buses) == 1 and len(modes) == 2:
        a, b = results["inline"]["lateness_ms"]["p99"], results["process"]["lateness_ms"]["p99"]
        print(f"tick lateness p99, inline / own process: {a:.3f} / {b:.3f} ms = {a / max(b, 1e-6):.1f}x")
    if args.without_rt:
        a, b = results["default"], results["without_rt"]
        for what in ("lateness_ms", "send_ms"):
            print(f"{what[:-3]} p99 / max ms, with / without real-time settings: {a[what]['p99']:.3f} / {b[what]['p99']:.3f}, "
                  f"{a[what]['max']:.3f} / {b[what]['max']:.3f}")
        print(f"overruns with / without real-time settings: {a['overruns']} / {b['overruns']}")
    inf = inference_ms(200 if args.quick else 2000)
    b, q = inf["back_to_back"], inf["paced"]
    print(f"policy inference ms (exported student path, 1 thread): back to back p50 {b['p50']:.3f}  p99 {b['p99']:.3f}"
          f"  |  paced at 50 Hz p50 {q['p50']:.3f}  p99 {q['p99']:.3f}")
    print(json.dumps({**results, "inference_ms": inf}))


if __name__ == "__main__":
    main()
