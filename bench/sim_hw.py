"""Emulator figures: raw mj_step time, real-time factor at 1 kHz with sensors over zenoh, publish cost,
and the paced physics thread's lateness with the head depth camera rendered on a thread vs in a child process.

Run: python bench/sim_hw.py [--seconds 5]. Prints one line per figure and a JSON summary line.
"""
from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from pathlib import Path

sys.path[0] = str(Path(__file__).resolve().parents[1])  # this file's name would shadow the sim_hw package

import mujoco
import numpy as np

from drivers.joint_bus import JointCommand
from drivers.robot import ROBOT
from drivers.zenoh_bus import ZenohImu, ZenohJointBus
from drivers.zenoh_link import Keys, free_port, loopback_endpoint, open_session, request
from sim_hw.depth_camera import DepthCameraConfig
from sim_hw.emulator import EmulatorConfig, HardwareEmulator
from sim_hw.physics import EmulatedRobot


def raw_step_us(scene: str, steps: int = 5000) -> float:
    sim = EmulatedRobot(scene)
    m, d = sim.model, sim.data
    d.ctrl[:] = 0.0
    t0 = time.perf_counter()
    for _ in range(steps):
        mujoco.mj_step(m, d)
        if d.qpos[2] < 0.5:
            mujoco.mj_resetDataKeyframe(m, d, 0)
    return (time.perf_counter() - t0) / steps * 1e6


def emulator_rtf(scene: str, seconds: float) -> dict:
    endpoint = loopback_endpoint(free_port())
    emu = HardwareEmulator(EmulatorConfig(scene=scene, speed=0.0, endpoint=endpoint, prefix="bench"))
    emu.start()
    session = open_session(connect=[endpoint])
    keys = Keys("bench")
    request(session, keys.sim_control, {"op": "ping"}, timeout_s=10)
    bus, imu = ZenohJointBus(session, keys), ZenohImu(session, keys)
    bus.start()
    imu.start()
    z = np.zeros(ROBOT.num_joints)
    cmd = JointCommand(ROBOT.default_q.copy(), z, ROBOT.hold_kp.copy(), ROBOT.hold_kd.copy(), z)
    stop = threading.Event()

    def commander() -> None:  # a 50 Hz client, as the runtime is
        while not stop.is_set():
            bus.send(cmd)
            time.sleep(0.02)

    threading.Thread(target=commander, daemon=True).start()
    time.sleep(0.5)
    sim0, wall0, pub0, pubns0 = emu.sim.time, time.monotonic(), emu.stats.counters["published"], emu.stats.publish_ns
    time.sleep(seconds)
    sim1, wall1, pub1, pubns1 = emu.sim.time, time.monotonic(), emu.stats.counters["published"], emu.stats.publish_ns
    stop.set()
    received = bus.health().counters["received"]
    bus.stop()
    imu.stop()
    session.close()
    emu.stop()
    return {"rtf": (sim1 - sim0) / (wall1 - wall0), "publish_us": (pubns1 - pubns0) / max(1, pub1 - pub0) / 1e3,
            "messages_per_sim_s": (pub1 - pub0) / (sim1 - sim0), "states_received": received}


def paced_lateness(scene: str, seconds: float, isolation: str | None) -> dict:
    """Real-time (paced) emulator with the depth camera rendered per ``isolation`` (None: no camera):
    late physics steps (> 2 ms behind) per second, worst lateness, resyncs, camera rate."""
    cfg = EmulatorConfig(scene=scene, endpoint=loopback_endpoint(free_port()), prefix="bench",
                         depth_camera=isolation is not None,
                         depth=DepthCameraConfig(isolation=isolation or "process"))
    emu = HardwareEmulator(cfg)
    emu.start()
    c0, w0 = emu.stats.counters["overruns"], time.monotonic()
    time.sleep(seconds)
    c1, w1 = emu.stats.counters["overruns"], time.monotonic()
    out = {"late_steps_per_s": (c1 - c0) / (w1 - w0), "max_lateness_ms": emu.stats.max_lateness_ms,
           "resyncs": emu.stats.counters["resyncs"],
           "camera_hz": emu.camera_stats.rate_hz() if emu.camera_stats is not None else 0.0}
    emu.stop()
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--seconds", type=float, default=5.0)
    p.add_argument("--scene", default="course")
    p.add_argument("--quick", action="store_true", help="one second: the code path in seconds")
    args = p.parse_args()
    if args.quick:
        args.seconds = 1.0
    step = raw_step_us(args.scene)
    print(f"raw mj_step ({args.scene}, 1 ms, standing robot): {step:.1f} us  (= {1e3 / step:.1f}x real time bare)")
    r = emulator_rtf(args.scene, args.seconds)
    print(f"emulator real-time factor at 1 kHz, encoders+IMU 500 Hz + GT 100 Hz over zenoh, unpaced: {r['rtf']:.2f}"
          f"  (goal >= 2.0)")
    print(f"per-message publish cost: {r['publish_us']:.1f} us ({r['messages_per_sim_s']:.0f} messages per sim second)")
    paced = {name: paced_lateness(args.scene, args.seconds + 5.0, iso)
             for name, iso in (("no camera", None), ("camera thread", "thread"), ("camera process", "process"))}
    for name, f in paced.items():
        print(f"paced 1 kHz, {name:14s}: {f['late_steps_per_s']:6.1f} late steps/s, worst {f['max_lateness_ms']:6.1f} ms, "
              f"{f['resyncs']} resyncs, camera {f['camera_hz']:.1f} Hz")
    ratio = paced["camera thread"]["max_lateness_ms"] / max(paced["camera process"]["max_lateness_ms"], 1e-3)
    print(f"worst physics lateness, camera thread / camera process: {ratio:.1f}x")
    print(json.dumps({"mj_step_us": round(step, 2), **{k: round(v, 3) for k, v in r.items()},
                      "paced": {k: {kk: round(vv, 2) for kk, vv in v.items()} for k, v in paced.items()}}))


if __name__ == "__main__":
    main()
