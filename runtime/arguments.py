"""``guidewalk-run``'s command line: the arguments, and the checks that refuse a wrong combination
before any port, bus or child process opens (exit 2)."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from runtime.config import DESKTOP_RIG, DESKTOP_RIG_MOTOR_TIMEOUT_MS, RuntimeConfig, load_config, with_desktop_rig

DEFAULT_POLICY = Path(__file__).resolve().parents[1] / "policy" / "weights" / "student.pt"
RUN_DESCRIPTION = ("The GuideWalk runtime: on the robot, or --sim against the MuJoCo emulator. The control loop runs "
                   "in its own hard-timed thread; whatever ends the run, the robot is left damped and the run "
                   "folder is written.")


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="guidewalk-run", description=RUN_DESCRIPTION)
    p.add_argument("--sim", action="store_true", help="hardware-in-the-loop against guidewalk-sim-hw")
    p.add_argument("--connect", metavar="ENDPOINT",
                   help="use a running emulator (tcp/127.0.0.1:PORT, or tls/HOST:PORT with --tls-*) instead of a child")
    for name, what in (("ca", "CA certificate"), ("key", "private key"), ("cert", "certificate")):
        p.add_argument(f"--tls-{name}", type=Path, default=None, help=f"mutual TLS {what} for --connect tls/HOST:PORT")
    p.add_argument("--prefix", default="guidewalk", help="zenoh key prefix")
    p.add_argument("--scene", default="course", help="emulator scene (--sim; guidewalk-sim-hw --help lists them)")
    p.add_argument("--scene-params", default=None, metavar="JSON",
                   help='the scene builder\'s parameters (--sim), e.g. \'{"offset": 0.2, "yaw_deg": 15}\' for detour')
    p.add_argument("--goal", metavar="X,Y,YAW", help="walk to this goal once standing (odometry frame)")
    p.add_argument("--time-budget", type=float, default=None, help="seconds allowed for the goal")
    p.add_argument("--duration", type=float, default=0.0, help="stop after S seconds (0 = until goal/fall/Ctrl-C)")
    p.add_argument("--stand-after-goal", type=float, default=0.0, metavar="S",
                   help="at the --goal, stand S seconds before the run ends (a HIL check that it stays up); "
                        "goals set over teleop never end the run")
    p.add_argument("--policy", type=Path, default=None, help=f"exported student (default {DEFAULT_POLICY.name} if installed)")
    p.add_argument("--stand-only", action="store_true",
                   help="load no policy, never WALK (bring-up, and HIL of the safety chain)")
    p.add_argument("--out", type=Path, default=Path("runs/latest"), help="run folder")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--latency-ms", type=float, default=2.0, help="emulator command latency (--sim)")
    p.add_argument("--motor-timeout-ms", type=float, default=None,
                   help="emulated motors damp after this long without a command (--sim; emulator default 100)")
    p.add_argument("--rig", choices=("robot", "desktop", "lockstep"), default="robot",
                   help="--sim timing: real time with the robot's watchdogs (default); real time with the slack a shared "
                        f"desktop needs (stale inputs after {DESKTOP_RIG['watchdogs']['joint_state']['max_age_ms']:g} ms, "
                        f"overruns of {DESKTOP_RIG['safety']['overrun_ms']:g} ms "
                        f"{DESKTOP_RIG['safety']['overruns_to_damp']} in a row, emulated motors time out after "
                        f"{DESKTOP_RIG_MOTOR_TIMEOUT_MS:g} ms); or lockstep: the runtime on the emulator's simulated "
                        "time, one control period per step, the robot's watchdogs, repeatable (zenoh bus and "
                        "ground-truth odometry only)")
    p.add_argument("--bus", choices=("zenoh", "can", "leju"), default="zenoh",
                   help="joint transport: zenoh for all joints; can: the robot's direct topology (arms 2-7 and head "
                        "on emulated CAN via socketcand, legs and shoulder pitch on the zenoh link standing in for "
                        "EtherCAT); leju: all joints and the IMU through the emulated Leju hardware node (CycloneDDS "
                        "on loopback), as on the robot")
    p.add_argument("--dds-domain", type=int, default=None,
                   help="with --bus leju: the DDS domain (default: a free one; loopback only)")
    p.add_argument("--config", type=Path, default=None, help="runtime config JSON")
    p.add_argument("--odometry", choices=("groundtruth", "lidar"), default="groundtruth",
                   help="pose source in --sim: the emulator's ground truth, or the full exteroception path "
                        "(emulated MID-360 over Livox UDP -> LiDAR odometry -> elevation map; depth camera over zenoh)")
    p.add_argument("--perception", choices=("process", "inline"), default="process",
                   help="with --odometry lidar: the LiDAR chain in its own process (guidewalk-perception, over zenoh), "
                        "or inside the runtime process, where its GIL-bound work raises tick jitter")
    p.add_argument("--teleop-endpoint", default=None,
                   help="zenoh endpoint the teleop server listens on (default the config's teleop.endpoint, "
                        "tcp/127.0.0.1:7451; off loopback only tls/HOST:PORT with the config's teleop TLS files)")
    p.add_argument("--foxglove", type=int, nargs="?", const=8765, default=None, metavar="PORT",
                   help="serve a live view in Foxglove (WebSocket protocol) on ws://127.0.0.1:PORT (default 8765; "
                        "1024-65535, or 0 for a free port); docs/foxglove_layout.json is its layout, for a "
                        "recording too")
    p.add_argument("--no-status", action="store_true", help="no live status line")
    p.add_argument("--print-service", action="store_true", help="print a systemd unit for this runtime and exit")
    return p.parse_args(argv)


def parse_goal(text: str | None) -> tuple[float, float, float] | None:
    if text is None:
        return None
    try:
        x, y, yaw = (float(v) for v in text.split(","))
    except ValueError:
        raise ValueError(f"--goal must be X,Y,YAW (three numbers), got {text!r}") from None
    if not all(np.isfinite([x, y, yaw])):
        raise ValueError("--goal must be finite")
    return x, y, yaw


def check_foxglove_port(port: int) -> int:
    """A TCP port the Foxglove server may bind: 1024-65535 (no privileged ports), or 0 for any free one."""
    if not isinstance(port, int) or isinstance(port, bool) or not (port == 0 or 1024 <= port <= 65535):
        raise ValueError(f"foxglove port must be 0 or in 1024-65535, got {port!r}")
    return port


def checked_config(args: argparse.Namespace) -> RuntimeConfig:
    """The runtime config for these arguments; ValueError, naming the problem, for a wrong combination."""
    cfg = load_config(args.config)
    if args.rig != "robot" and not args.sim:
        raise ValueError(f"--rig {args.rig} is for --sim: the robot runs on its own clock and watchdogs")
    if args.rig == "desktop":
        cfg = with_desktop_rig(cfg)
    if args.rig == "lockstep" and (args.bus != "zenoh" or args.odometry != "groundtruth"):
        raise ValueError("--rig lockstep runs the zenoh bus and ground-truth odometry only: the CAN motors "
                         "(socketcand), the Leju hardware node (DDS) and the LiDAR chain run on the wall clock")
    if args.dds_domain is not None:
        if args.bus != "leju":
            raise ValueError("--dds-domain is for --bus leju")
        from drivers.leju.domain import DdsConfig

        DdsConfig(args.dds_domain).validate(loopback_only=True)
    parse_goal(args.goal)
    if args.foxglove is not None:
        check_foxglove_port(args.foxglove)
    if args.sim:
        from runtime.sim_link import scene_params

        scene_params(args.scene, args.seed, args.scene_params)
    if args.stand_only and (args.policy is not None or args.goal is not None):
        raise ValueError("--stand-only excludes --policy and --goal")
    if not 0.0 <= args.stand_after_goal <= 600.0:
        raise ValueError("--stand-after-goal must be within [0, 600] s")
    if args.connect is not None:
        from drivers.zenoh_link import tls_files, validate_endpoint

        tls = tls_files(args.tls_ca, args.tls_key, args.tls_cert)
        validate_endpoint(args.connect, tls)
        if tls is not None:
            tls.validate()
    if args.teleop_endpoint is not None:
        cfg.teleop.endpoint = args.teleop_endpoint
        cfg.validate()
    return cfg


def service_unit(args: argparse.Namespace, cfg: RuntimeConfig) -> str:
    """The systemd unit that runs this runtime with this config (``--print-service``)."""
    from runtime.systemd import SERVICE_USER, render_unit

    # the control thread asks for its own SCHED_FIFO priority (rt_priority) with the unit's CAP_SYS_NICE:
    # a process-wide FIFO would put every thread (zenoh, recorder, teleop) at the control loop's priority
    config = args.config.resolve() if args.config else Path("/etc/guidewalk/runtime.json")
    # the unit's CPUAffinity is the process's and its children's: with runtime_cpus the runtime places its
    # threads and children itself, so the unit leaves them every CPU
    affinity = " ".join(map(str, cfg.cpu_affinity)) if cfg.cpu_affinity and cfg.runtime_cpus is None else None
    guard = ["guidewalk-guard.service"] if cfg.io.joint_bus == "leju" else None  # the node holds a dead runtime's command
    return render_unit(exec_start=f"{sys.executable} -m runtime.cli --config {config} --out %S/guidewalk/run --no-status",
                       user=SERVICE_USER, fifo_priority=None, cpu_affinity=affinity, wants=guard)
