"""The sources and sinks of ``guidewalk-run --sim``: the emulator child (or ``--connect``), the joint bus
the run asked for (zenoh; CAN over socketcand beside the zenoh stand-in for EtherCAT; or the Leju
hardware node over DDS), the IMU, ground truth, and the exteroception the odometry choice needs. The
emulator itself is reached only through ``runtime.sim_link``."""
from __future__ import annotations

import argparse
from dataclasses import dataclass
from typing import Any, Callable

from drivers.robot import ROBOT
from runtime.config import DESKTOP_RIG_MOTOR_TIMEOUT_MS, RuntimeConfig


@dataclass
class SimIO:
    bus: Any
    imu: Any
    extero: Any
    pose_src: Any
    parts: list
    keys: Any
    link: Any
    gt: Any
    perception: Any
    closers: list[Callable[[], None]]


def sim_joint_bus(args: argparse.Namespace, cfg: RuntimeConfig, link, dds_domain: int | None,
                  on_event: Callable[[str, dict], None]):
    """The joint bus for ``--bus``, and its IMU when the bus brings one (else None: the zenoh IMU)."""
    from drivers.zenoh_bus import ZenohJointBus

    if args.bus == "zenoh":
        return ZenohJointBus(link.session, link.keys), None
    if args.bus == "leju":
        from drivers.leju.bus import LejuBusConfig
        from drivers.leju.domain import DdsConfig
        from runtime.robot_io import open_leju

        bus, imu = open_leju(LejuBusConfig(DdsConfig(dds_domain).validate(loopback_only=True),
                                           ready_timeout_s=cfg.io.leju.ready_timeout_s))
        on_event("joint_bus", {"leju": list(bus.joint_indices), "dds_domain": dds_domain})
        return bus, imu
    from drivers.can.bus_manager import CanBusConfig, CanChannelConfig, CanJointBus
    from drivers.joint_bus import CompositeJointBus

    port = link.control("status").get("can_port")
    if port is None:
        raise SystemExit("guidewalk-run: the emulator serves no CAN motors (start it with --can-port)")
    can_bus = CanJointBus(CanBusConfig(channels=(CanChannelConfig.socketcand("127.0.0.1", port),),
                                       rate_hz=cfg.can_rate_hz, max_missed=cfg.can_max_missed))
    ethercat = ZenohJointBus(link.session, link.keys, joint_indices=ROBOT.joints_on("ethercat"))
    on_event("joint_bus", {"can": list(can_bus.joint_indices), "ethercat_via_zenoh": list(ethercat.joint_indices)})
    return CompositeJointBus([ethercat, can_bus]), None


def open_sim_io(args: argparse.Namespace, cfg: RuntimeConfig, clock, scene: Callable[[], Any], policy,
                on_event: Callable[[str, dict], None]) -> SimIO:
    """Start (or connect to) the emulator with what this run needs and open every sim-side source."""
    from drivers.zenoh_bus import ZenohGroundTruthPose, ZenohImu
    from drivers.zenoh_link import tls_files
    from runtime.sim_link import start_emulator

    dds_domain = None
    extra = ["--can-port", "0"] if args.bus == "can" else []
    if args.bus == "leju":
        from drivers.leju.domain import free_domain_id

        dds_domain = args.dds_domain if args.dds_domain is not None else free_domain_id()
        extra += ["--leju-dds", "--dds-domain", str(dds_domain)]
    if args.rig == "lockstep":
        extra.append("--lockstep")
    motor_timeout_ms = args.motor_timeout_ms
    if motor_timeout_ms is None and args.rig == "desktop":
        motor_timeout_ms = DESKTOP_RIG_MOTOR_TIMEOUT_MS
    if motor_timeout_ms is not None:
        extra += ["--motor-timeout-ms", str(motor_timeout_ms)]
    extero = perception = None
    if args.odometry == "lidar" and args.perception == "inline":
        from runtime.exteroception import LidarExteroception

        extero = LidarExteroception()
        extra += ["--lidar-ports", *map(str, extero.ports), "--depth"]
    elif args.odometry == "groundtruth" and policy is not None:
        from runtime.exteroception import GroundTruthExteroception

        extero = GroundTruthExteroception(scene(), clock=clock)
        extra += ["--depth"]
    elif args.odometry == "lidar":
        from runtime.exteroception import RemoteExteroception
        from runtime.perception_service import start_perception_service

        perception = start_perception_service(args.prefix)
        extero = RemoteExteroception(perception.session, perception.keys)
        extra += ["--lidar-ports", *map(str, perception.ports), "--depth"]
    if args.scene_params:
        extra += ["--scene-params", args.scene_params]
    link = start_emulator(args.scene, args.seed, args.latency_ms, args.prefix, args.connect, extra_args=extra,
                          tls=tls_files(args.tls_ca, args.tls_key, args.tls_cert))
    bus, imu = sim_joint_bus(args, cfg, link, dds_domain, on_event)
    imu = imu or ZenohImu(link.session, link.keys)
    gt = ZenohGroundTruthPose(link.session, link.keys)
    parts = [bus, imu, gt]
    if extero is not None:
        from drivers.depth_source import ZenohDepthSource
        from perception.depth import DepthTransform

        # the policy's own depth definition (its contract), so the runtime feeds what it was trained on
        transform = policy.contract.depth if policy is not None else DepthTransform()
        extero.depth_source = ZenohDepthSource(link.session, link.keys, transform)
        parts.append(extero)
    pose_src = extero if extero is not None and extero.provides_pose else gt
    closers = [link.close] + ([perception.close] if perception is not None else [])
    return SimIO(bus, imu, extero, pose_src, parts, link.keys, link, gt, perception, closers)
