"""Emulator demo: the Kuavo held standing over zenoh by a 50 Hz client, with a live status line.

A stand-in for the main job until ``guidewalk-run --sim`` exists: it exercises the same path
(emulator at 1 kHz, joint commands and states over zenoh loopback) and writes a snapshot PNG and
a JSON summary to ``--out``.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from drivers.joint_bus import JointCommand
from drivers.robot import ROBOT
from drivers.zenoh_bus import ZenohJointBus
from drivers.zenoh_link import Keys, free_port, loopback_endpoint, open_session, request
from sim_hw.emulator import EmulatorConfig, HardwareEmulator
from sim_hw.render import snapshot
from sim_hw.scenes import SCENE_NAMES


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--scene", default="course", choices=SCENE_NAMES)
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--out", default="runs/demo")
    args = p.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    endpoint = loopback_endpoint(free_port())
    with HardwareEmulator(EmulatorConfig(scene=args.scene, endpoint=endpoint, prefix="demo")) as emu:
        session = open_session(connect=[endpoint])
        keys = Keys("demo")
        request(session, keys.sim_control, {"op": "ping"}, timeout_s=10)
        bus = ZenohJointBus(session, keys)
        bus.start()
        z = np.zeros(ROBOT.num_joints)
        cmd = JointCommand(ROBOT.default_q.copy(), z, ROBOT.hold_kp.copy(), ROBOT.hold_kd.copy(), z)
        t0 = time.monotonic()
        next_tick = t0
        while time.monotonic() - t0 < args.seconds:
            bus.send(cmd)
            next_tick += 0.02
            st = bus.latest()
            if st is not None and bus.sent % 25 == 0:
                age_ms = (time.monotonic_ns() - st.stamp_ns) / 1e6
                print(f"\rt {time.monotonic() - t0:5.1f} s | sim {emu.sim.time:6.2f} s | rtf {emu.stats.rtf:4.2f} | "
                      f"base z {emu.sim.data.qpos[2]:.3f} m | state age {age_ms:4.1f} ms | "
                      f"{'FALLEN' if emu.sim.fallen() else 'standing'}", end="", flush=True)
            time.sleep(max(0.0, next_tick - time.monotonic()))
        print()
        summary = {"scene": args.scene, "sim_time_s": emu.sim.time, "fallen": emu.sim.fallen(),
                   "base_height_m": float(emu.sim.data.qpos[2]), "commands_sent": bus.sent,
                   "emulator": request(session, keys.sim_control, {"op": "status"})}
        bus.stop()
        session.close()
        snapshot(emu.sim.model, emu.sim.data, str(out / "snapshot.png"))
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    print(f"wrote {out / 'summary.json'} and {out / 'snapshot.png'}")
    return 0 if not summary["fallen"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
