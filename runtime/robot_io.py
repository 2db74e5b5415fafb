"""The robot's I/O for ``guidewalk-run`` without ``--sim``: which driver serves each input and output,
from the ``io`` section of the runtime config file, validated before anything opens.

Joints: ``joint_bus: "leju"`` drives all 28 joints and reads the IMU through Leju's hardware node
over CycloneDDS (``drivers.leju``): the node owns EtherCAT (legs, shoulder pitch), the CAN arms and
head and the transmissions, as on every Kuavo that runs Leju's software. ``joint_bus: "direct"``
drives the arms and head on CAN (python-can; ``socketcan`` on the robot) and needs an EtherCAT
backend for the legs and shoulder pitch, which does not exist yet: unless a stand-in is configured
(``ethercat: "zenoh"``, a bench or emulator link), the runtime then refuses to start and names the
joints it cannot drive. Other drivers: Xsens MTi IMU on a serial port (``direct`` only: with
``leju`` the node owns it), MID-360 through the perception service (or inline), Orbbec depth camera.
The stand-ins (``zenoh`` for EtherCAT, IMU and depth) exist so the whole robot path runs against
``guidewalk-sim-hw`` on one machine; on the robot they stay off.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Callable

from drivers.robot import ROBOT, RobotDescription
from perception.depth import DepthTransform

if TYPE_CHECKING:
    from drivers.can.bus_manager import CanChannelConfig

_IFACES = ("socketcan", "socketcand", "virtual")
JOINT_BUSES = ("leju", "direct")


@dataclass
class LejuIOConfig:
    """Where Leju's hardware node is: its DDS domain (the vendor's is 0), the interface and peers our
    participants use (the robot's loopback), and how long to wait for it to report ``ready_ok``."""

    domain_id: int = 0
    interface: str = "127.0.0.1"
    peers: list[str] = field(default_factory=lambda: ["127.0.0.1"])
    ready_timeout_s: float = 30.0

    def bus_config(self):
        from drivers.leju.bus import LejuBusConfig
        from drivers.leju.domain import DdsConfig

        return LejuBusConfig(DdsConfig(self.domain_id, self.interface, tuple(self.peers)),
                             ready_timeout_s=self.ready_timeout_s).validate()


@dataclass
class RobotIOConfig:
    joint_bus: str = "leju"  # "leju" (Leju's hardware node, all joints and the IMU) | "direct" (CAN + io.ethercat)
    leju: LejuIOConfig = field(default_factory=LejuIOConfig)
    can_channels: list[dict[str, Any]] = field(default_factory=lambda: [
        {"name": "can0", "interface": "socketcan", "channel": "can0", "fd": True}])
    ethercat: str = "none"  # "none" (no backend: refuse to start) | "zenoh" (stand-in link at zenoh_endpoint)
    imu: str = "leju"  # "leju" (the hardware node's /rt/imu_state) | "xsens" | "zenoh" (stand-in)
    imu_device: str = "/dev/ttyUSB0"
    imu_baud: int = 2000000
    lidar_host: str = "127.0.0.1"  # the host-side address the MID-360 sends to (robot: e.g. 192.168.1.50)
    lidar_point_port: int = 56301
    lidar_imu_port: int = 56401
    perception: str = "process"  # "process" | "inline"
    depth: str = "orbbec"  # "orbbec" | "zenoh" (stand-in)
    zenoh_endpoint: str = "tcp/127.0.0.1:7450"  # the stand-ins' link (an emulator or a bench bridge)
    zenoh_tls_ca: str | None = None  # mutual TLS for a zenoh_endpoint off loopback (tls/HOST:PORT)
    zenoh_tls_key: str | None = None
    zenoh_tls_cert: str | None = None
    prefix: str = "guidewalk"

    @property
    def zenoh_tls(self):
        from drivers.zenoh_link import tls_files

        return tls_files(self.zenoh_tls_ca, self.zenoh_tls_key, self.zenoh_tls_cert)

    def validate(self) -> None:
        for key, value, allowed in (("joint_bus", self.joint_bus, JOINT_BUSES), ("ethercat", self.ethercat, ("none", "zenoh")),
                                    ("imu", self.imu, ("leju", "xsens", "zenoh")),
                                    ("perception", self.perception, ("process", "inline")),
                                    ("depth", self.depth, ("orbbec", "zenoh"))):
            if value not in allowed:
                raise ValueError(f"io.{key} must be one of {allowed}, got {value!r}")
        if self.joint_bus == "leju" and self.imu == "xsens":
            raise ValueError("io.imu: with io.joint_bus 'leju' the hardware node owns the IMU's serial port: set io.imu to 'leju'")
        if self.imu == "leju" and self.joint_bus != "leju":
            raise ValueError("io.imu 'leju' reads the hardware node's IMU: it needs io.joint_bus 'leju'")
        if self.joint_bus == "leju":
            try:
                self.leju.bus_config()
            except ValueError as e:
                raise ValueError(f"io.leju: {e}") from None
        if not isinstance(self.can_channels, list) or not self.can_channels:
            raise ValueError("io.can_channels must be a non-empty list of channel objects")
        for i, ch in enumerate(self.can_channels):
            if not isinstance(ch, dict) or not {"name", "interface", "channel"} <= set(ch):
                raise ValueError(f"io.can_channels[{i}] needs name, interface and channel")
            unknown = set(ch) - {"name", "interface", "channel", "fd", "options", "bitrate", "data_bitrate"}
            if unknown:
                raise ValueError(f"io.can_channels[{i}]: unknown keys {sorted(unknown)}")
            if ch["interface"] not in _IFACES:
                raise ValueError(f"io.can_channels[{i}].interface must be one of {_IFACES} (never udp_multicast)")
            for key in ("bitrate", "data_bitrate"):
                rate = ch.get(key)
                if rate is not None and (not isinstance(rate, (int, float)) or not 1e4 <= rate <= 8e6):
                    raise ValueError(f"io.can_channels[{i}].{key} must be a bit rate in [1e4, 8e6] bit/s or null")
        for key in ("lidar_point_port", "lidar_imu_port"):
            if not 1 <= getattr(self, key) <= 65535:
                raise ValueError(f"io.{key} must be a UDP port in [1, 65535]")
        from drivers.zenoh_link import validate_endpoint

        try:
            tls = self.zenoh_tls
            validate_endpoint(self.zenoh_endpoint, tls)
            if tls is not None:
                tls.validate()
        except ValueError as e:
            raise ValueError(f"io.zenoh_endpoint: {e}") from None

    def undrivable(self, robot: RobotDescription = ROBOT) -> list[str]:
        """Joints no configured backend can drive (empty when every joint has one)."""
        if self.joint_bus == "leju" or self.ethercat != "none":
            return []
        return [robot.joint_names[i] for i in robot.joints_on("ethercat")]


@dataclass
class RobotIO:
    bus: Any
    imu: Any
    extero: Any
    parts: list
    closers: list[Callable[[], None]]
    keys: Any



def _can_channel(ch: dict[str, Any]) -> CanChannelConfig:
    """A channel of the config; a real bus (socketcan) defaults to the LLD's 1 Mbit/s (2 Mbit/s FD data)."""
    from drivers.can.bus_manager import CanChannelConfig

    fd = bool(ch.get("fd", False))
    wire = ch["interface"] == "socketcan"
    return CanChannelConfig(ch["name"], ch["interface"], ch["channel"], fd, dict(ch.get("options", {})),
                            ch.get("bitrate", 1e6 if wire else None),
                            ch.get("data_bitrate", 2e6 if wire and fd else None))


def open_leju(cfg) -> tuple:
    """The joint bus and IMU over Leju's hardware node, sharing one DDS participant (nothing started)."""
    from drivers.leju.bus import LejuEndpoints, LejuImu, LejuJointBus

    endpoints = LejuEndpoints(cfg.dds)
    return LejuJointBus(cfg, endpoints=endpoints), LejuImu(cfg, endpoints=endpoints)


def open_robot_io(cfg: RobotIOConfig, can_rate_hz: float, can_max_missed: int, on_event: Callable[[str, dict], None],
                  depth_transform: DepthTransform | None = None) -> RobotIO:
    """Open every driver the config names (nothing started yet); raise SystemExit with the reason."""
    from drivers.can.bus_manager import CanBusConfig, CanJointBus
    from drivers.joint_bus import CompositeJointBus
    from drivers.zenoh_link import Keys, open_session

    missing = cfg.undrivable()
    if missing:
        raise SystemExit("guidewalk-run: refusing to start: no EtherCAT backend exists, so these joints cannot be "
                         f"driven: {', '.join(missing)} (io.joint_bus is 'direct' and io.ethercat 'none'; the CAN "
                         "bus drives the arm and head joints only; io.joint_bus 'leju' drives them all through "
                         "Leju's hardware node)")
    keys, closers, parts = Keys(cfg.prefix), [], []
    session = None
    if "zenoh" in (cfg.ethercat, cfg.imu, cfg.depth):
        session = open_session(connect=[cfg.zenoh_endpoint], tls=cfg.zenoh_tls)
        closers.append(session.close)
    if cfg.joint_bus == "leju":
        bus, leju_imu = open_leju(cfg.leju.bus_config())
        on_event("joint_bus", {"leju": list(bus.joint_indices), "dds_domain": cfg.leju.domain_id})
    else:
        channels = tuple(_can_channel(ch) for ch in cfg.can_channels)
        can_bus = CanJointBus(CanBusConfig(channels=channels, rate_hz=can_rate_hz, max_missed=can_max_missed))
        buses = [can_bus]
        if cfg.ethercat == "zenoh":
            from drivers.zenoh_bus import ZenohJointBus

            buses.insert(0, ZenohJointBus(session, keys, joint_indices=ROBOT.joints_on("ethercat")))
        bus = buses[0] if len(buses) == 1 else CompositeJointBus(buses)
        on_event("joint_bus", {"can": list(can_bus.joint_indices), "ethercat": cfg.ethercat})
    if cfg.imu == "leju":
        imu = leju_imu
    elif cfg.imu == "xsens":
        from drivers.xsens import XsensImu

        imu = XsensImu(cfg.imu_device, cfg.imu_baud)
    else:
        from drivers.zenoh_bus import ZenohImu

        imu = ZenohImu(session, keys)
    transform = depth_transform or DepthTransform()  # the policy contract's, when a policy is armed
    if cfg.depth == "orbbec":
        from drivers.depth_source import DepthSourceUnavailable
        from drivers.orbbec import OrbbecDepthSource

        try:
            depth = OrbbecDepthSource(transform)
        except DepthSourceUnavailable as e:
            for close in closers:
                close()
            raise SystemExit(f"guidewalk-run: io.depth 'orbbec': {e}") from None
    else:
        from drivers.depth_source import ZenohDepthSource

        depth = ZenohDepthSource(session, keys, transform)
    if cfg.perception == "inline":
        from runtime.exteroception import LidarExteroception

        extero = LidarExteroception(depth, cfg.lidar_host, cfg.lidar_point_port, cfg.lidar_imu_port)
    else:
        from runtime.exteroception import RemoteExteroception
        from runtime.perception_service import start_perception_service

        service = start_perception_service(cfg.prefix, extra_args=[
            "--host", cfg.lidar_host, "--point-port", str(cfg.lidar_point_port), "--imu-port", str(cfg.lidar_imu_port)])
        closers.insert(0, service.close)
        extero = RemoteExteroception(service.session, service.keys, depth)
    parts += [bus, imu, extero]
    return RobotIO(bus, imu, extero, parts, closers, keys)
