"""``guidewalk-sim-hw``: the MuJoCo hardware emulator of the Kuavo 4 Pro, headless by default."""
from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import threading
import time

from drivers.zenoh_link import DEFAULT_SIM_PORT, loopback_endpoint, tls_files
from sim_hw.emulator import EmulatorConfig, Faults, HardwareEmulator
from sim_hw.lidar import DEFAULT_POINT_RATE
from sim_hw.scenes import SCENE_NAMES, build_scene, parse_scene_params


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="guidewalk-sim-hw", description=__doc__)
    p.add_argument("--scene", default="course", choices=SCENE_NAMES)
    p.add_argument("--scene-params", default=None, metavar="JSON",
                   help='the scene builder\'s parameters, e.g. \'{"offset": 0.2, "yaw_deg": 15}\' for detour')
    clock = p.add_mutually_exclusive_group()
    clock.add_argument("--realtime", dest="clock", action="store_const", const="realtime", default="realtime",
                       help="pace physics to the wall clock (default)")
    clock.add_argument("--lockstep", dest="clock", action="store_const", const="lockstep",
                       help="advance only on step requests (deterministic)")
    p.add_argument("--speed", type=float, default=1.0, help="realtime pacing factor; 0 = as fast as possible")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--latency-ms", type=float, default=0.0, help="command latency")
    p.add_argument("--jitter-ms", type=float, default=0.0, help="uniform extra command latency")
    p.add_argument("--sensor-latency-ms", type=float, default=0.0)
    p.add_argument("--loss", type=float, default=0.0, help="command loss probability")
    p.add_argument("--reorder", type=float, default=0.0, help="command reordering probability")
    p.add_argument("--motor-timeout-ms", type=float, default=100.0,
                   help="a motor (zenoh-driven or CAN) that hears no command this long damps; not with --leju-dds: "
                        "Leju's node holds the last command for ever (guidewalk-guard is the timeout)")
    p.add_argument("--harness", action="store_true", help="start hanging in a gantry spring until released")
    p.add_argument("--can-port", type=int, default=None,
                   help="serve the CAN motors (arms 2-7, head) as socketcand on 127.0.0.1:PORT (0 = any free port)")
    p.add_argument("--leju-dds", action="store_true",
                   help="serve every joint and the IMU as Leju's hardware node does: CycloneDDS topics /rt/joint_cmd, "
                        "/rt/joint_state, /rt/imu_state, /rt/hardware/state|stop on loopback (zenoh keeps control, "
                        "ground truth and the depth camera)")
    p.add_argument("--dds-domain", type=int, default=0, help="DDS domain id of --leju-dds (loopback only)")
    p.add_argument("--leju-never-ready", action="store_true",
                   help="with --leju-dds: the node never reports ready_ok (a fault test)")
    p.add_argument("--endpoint", default=loopback_endpoint(DEFAULT_SIM_PORT), help="zenoh listen endpoint")
    p.add_argument("--prefix", default="guidewalk", help="zenoh key prefix")
    for name, what in (("ca", "CA certificate"), ("key", "private key"), ("cert", "certificate")):
        p.add_argument(f"--tls-{name}", default=None, help=f"mutual TLS {what} (with --endpoint tls/HOST:PORT)")
    p.add_argument("--duration", type=float, default=0.0, help="stop after S wall seconds (0 = run until Ctrl-C)")
    p.add_argument("--snapshot", metavar="PNG", help="render the scene with the robot at home to PNG and exit")
    p.add_argument("--viewer", action="store_true", help="open the interactive MuJoCo viewer (needs a display)")
    p.add_argument("--quiet", action="store_true", help="no live status line")
    p.add_argument("--lidar-ports", type=int, nargs=2, metavar=("POINTS", "IMU"), default=None,
                   help="emulate the MID-360: Livox SDK2 UDP packets to 127.0.0.1 on these ports (e.g. 56301 56401)")
    p.add_argument("--depth", action="store_true", help="render and publish the head depth camera (30 Hz)")
    p.add_argument("--xsens-pty", action="store_true",
                   help="also stream the IMU as an Xsens MTi on a pseudo-terminal (its path is in the status reply)")
    p.add_argument("--lidar-rate", type=float, default=DEFAULT_POINT_RATE, help="emulated LiDAR points per second")
    p.add_argument("--state-rate", type=float, default=EmulatorConfig.state_rate_hz, metavar="HZ",
                   help="joint-state publish rate")
    p.add_argument("--imu-rate", type=float, default=EmulatorConfig.imu_rate_hz, metavar="HZ", help="IMU publish rate")
    p.add_argument("--exit-with-parent", action="store_true",
                   help="stop when the parent process dies (set by guidewalk-run for its child emulator)")
    return p.parse_args(argv)


def _status_line(emu: HardwareEmulator) -> str:
    c = emu.stats.counters
    return (f"\rsim {emu.sim.time:8.2f} s | rtf {emu.stats.rtf:5.2f} | cmd {c['cmd_applied']:7d} "
            f"(lost {c['cmd_lost']}, bad {sum(emu._cmd_decoder.rejected.values())}) | "
            f"{'DAMPING' if emu.sim.drives.damping else 'driven '} | overruns {c['overruns']}")


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    faults = Faults(args.latency_ms, args.jitter_ms, args.sensor_latency_ms, args.loss, args.reorder)
    try:
        scene_params = parse_scene_params(args.scene, args.seed, args.scene_params)
    except ValueError as e:
        print(f"guidewalk-sim-hw: {e}", file=sys.stderr)
        return 2
    try:
        tls = tls_files(args.tls_ca, args.tls_key, args.tls_cert)
    except ValueError as e:
        print(f"guidewalk-sim-hw: {e}", file=sys.stderr)
        return 2
    cfg = EmulatorConfig(scene=args.scene, scene_params=scene_params, seed=args.seed, clock=args.clock, speed=args.speed,
                         motor_timeout_ms=args.motor_timeout_ms, harness=args.harness, can_port=args.can_port,
                         lidar_ports=tuple(args.lidar_ports) if args.lidar_ports else None, lidar_point_rate=args.lidar_rate,
                         depth_camera=args.depth, xsens_pty=args.xsens_pty, leju_dds=args.leju_dds,
                         dds_domain=args.dds_domain, leju_never_ready=args.leju_never_ready,
                         state_rate_hz=args.state_rate, imu_rate_hz=args.imu_rate,
                         endpoint=args.endpoint,
                         prefix=args.prefix, faults=faults, tls=tls)
    try:
        cfg.validate()
    except ValueError as e:
        print(f"guidewalk-sim-hw: {e}", file=sys.stderr)
        return 2
    if args.snapshot:
        from sim_hw.physics import EmulatedRobot
        from sim_hw.render import snapshot

        sim = EmulatedRobot(build_scene(args.scene, seed=args.seed, **scene_params))
        print(snapshot(sim.model, sim.data, args.snapshot))
        return 0
    emu = HardwareEmulator(cfg)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    emu.start()
    t_end = time.monotonic() + args.duration if args.duration > 0 else float("inf")
    parent = os.getppid()
    viewer = None
    if args.viewer:
        import mujoco.viewer

        viewer = mujoco.viewer.launch_passive(emu.sim.model, emu.sim.data)
    try:
        while not stop.is_set() and time.monotonic() < t_end:
            if args.exit_with_parent and os.getppid() != parent:
                break
            if viewer is not None:
                viewer.sync()
            if not args.quiet:
                print(_status_line(emu), end="", flush=True)
            stop.wait(0.2 if viewer is None else 0.02)
    finally:
        if not args.quiet:
            print()
        emu.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
