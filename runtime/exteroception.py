"""The runtime's exteroception sources: the LiDAR chain's pose and height scan, and the depth stream.

- ``LidarExteroception``: the chain (``LidarPerception``) inside this process;
- ``GroundTruthExteroception`` (``--sim`` only): the height scan from the emulator scene's exact heights
  at the pose the loop passes (the ground-truth pose), the depth from the emulated camera;
- ``RemoteExteroception``: the chain in its own process (``runtime.perception_service``, the default),
  read over zenoh, so the registration's Python work never shares a GIL with the 50 Hz tick:
  the latest pose and height scan, each strictly decoded, with the service's health.
Both serve the control loop as its pose source and extero source; depth comes from a depth source.
"""
from __future__ import annotations

import copy

import numpy as np
import zenoh

from drivers import wire
from drivers.depth_source import DepthSource
from drivers.livox.receiver import LivoxReceiver
from drivers.zenoh_bus import LatestSubscriber, PolledLatest
from drivers.zenoh_link import Keys
from perception.mapping import TerrainPerception
from perception.odometry import LidarOdometry, OdometryConfig, base_T_lidar
from runtime.clock import Clock, WallClock


class LidarPerception:
    """The LiDAR chain in one object: MID-360 (Livox UDP) -> LiDAR odometry (+ IMU) -> elevation map ->
    height scan. On the robot the receiver binds the MID-360's host ports; in ``--sim`` the emulator
    sends its ray-cast packets to them on 127.0.0.1."""

    def __init__(self, host: str = "127.0.0.1", point_port: int = 0, imu_port: int = 0):
        """The receiver binds at once (port 0 = any free port: read ``ports``)."""
        self.terrain = TerrainPerception()
        self.odometry = LidarOdometry(OdometryConfig(), base_T_lidar(), on_scan=self.terrain.on_scan)
        self.receiver = LivoxReceiver(host, point_port, imu_port, on_frame=self.odometry.on_frame,
                                      on_imu=self.odometry.on_imu)

    @property
    def ports(self) -> tuple[int, int]:
        return self.receiver.point_address[1], self.receiver.imu_address[1]

    def start(self) -> None:
        self.receiver.start()

    def stop(self) -> None:
        self.receiver.stop()

    def latest(self) -> tuple[int, np.ndarray, np.ndarray] | None:
        """(stamp_ns, position, quaternion wxyz) of the base in the odometry frame."""
        return self.odometry.latest()

    def height_scan(self, base_pos: np.ndarray, base_yaw: float) -> tuple[int, np.ndarray] | None:
        return self.terrain.height_scan(base_pos, base_yaw)

    def health(self) -> dict:
        return {"odometry": self.odometry.health(), "terrain": self.terrain.health(),
                "receiver": dict(self.receiver.counters)}


class _WithDepth:
    depth_source: DepthSource | None
    provides_pose = True  # also the control loop's pose source

    def depth(self) -> tuple[int, np.ndarray] | None:
        return self.depth_source.latest()

    def _start_depth(self) -> None:
        if self.depth_source is None:
            raise RuntimeError("no depth source attached")
        self.depth_source.start()


class LidarExteroception(_WithDepth):
    label = "lidar_odometry"

    def __init__(self, depth: DepthSource | None = None, host: str = "127.0.0.1", point_port: int = 0,
                 imu_port: int = 0):
        self.chain = LidarPerception(host, point_port, imu_port)
        self.depth_source = depth

    @property
    def ports(self) -> tuple[int, int]:
        return self.chain.ports

    def start(self) -> None:
        self._start_depth()
        self.chain.start()

    def stop(self) -> None:
        self.chain.stop()
        self.depth_source.stop()

    def latest(self) -> tuple[int, np.ndarray, np.ndarray] | None:
        return self.chain.latest()

    def height_scan(self, base_pos: np.ndarray, base_yaw: float) -> tuple[int, np.ndarray] | None:
        return self.chain.height_scan(base_pos, base_yaw)

    def health(self) -> dict:
        return {**self.chain.health(), "depth": self.depth_source.health().__dict__}


class GroundTruthExteroception(_WithDepth):
    """Simulation only, labelled as such: what a perfect elevation map would give. ``scene`` is the
    emulator's (``sim_hw.geometry.Scene``, imported by the sim-only caller)."""

    label = "ground truth (emulator scene)"
    provides_pose = False  # the loop's pose is the emulator's ground truth

    def __init__(self, scene, depth: DepthSource | None = None, clock: Clock = WallClock()):
        from perception.height_scan import HeightScanGrid

        self.scene, self.grid, self.depth_source, self.clock = scene, HeightScanGrid(), depth, clock

    def start(self) -> None:
        self._start_depth()

    def stop(self) -> None:
        self.depth_source.stop()

    def height_scan(self, base_pos: np.ndarray, base_yaw: float) -> tuple[int, np.ndarray] | None:
        pos = np.asarray(base_pos, dtype=np.float64)[None]
        heights = self.grid.sample(self.scene.height_at, pos, np.array([base_yaw]))
        return self.clock.now_ns(), self.grid.encode(pos[:, 2], heights)[0]  # sampled now, on the loop's clock

    def health(self) -> dict:
        return {"ok": True, "source": self.label, "depth": self.depth_source.health().__dict__}


class RemoteExteroception(_WithDepth):
    """The perception service's outputs. Its height scan is sampled at the service's own latest pose,
    the same pose this object serves, so the ``base_pos``/``base_yaw`` arguments are not needed."""

    label = "lidar_odometry (perception service)"

    def __init__(self, session: zenoh.Session, keys: Keys, depth: DepthSource | None = None):
        self._pose = LatestSubscriber(session, keys.odometry_pose, wire.MsgType.POSE, "perception pose")
        self._scan = LatestSubscriber(session, keys.height_scan, wire.MsgType.HEIGHT_SCAN, "height scan")
        # polled in health(), not called back: no Python on zenoh's threads (docs/realtime.md)
        self._status = PolledLatest(session, keys.perception_status, wire.MsgType.STATUS, "perception status")
        self.session, self.keys, self.depth_source = session, keys, depth

    def start(self) -> None:
        self._start_depth()
        self._pose.start()
        self._scan.start()
        self._status.start()

    def stop(self) -> None:
        self._pose.stop()
        self._scan.stop()
        self._status.stop()
        self.depth_source.stop()

    def latest(self) -> tuple[int, np.ndarray, np.ndarray] | None:
        m = self._pose.latest_message()
        return None if m is None else (m[0], m[2].pos, m[2].quat)

    def height_scan(self, base_pos: np.ndarray, base_yaw: float) -> tuple[int, np.ndarray] | None:
        m = self._scan.latest_message()
        return None if m is None else (m[0], m[2].scan)

    def health(self) -> dict:
        latest, _ = self._status.poll()
        status = copy.deepcopy(latest[1].body) if latest is not None else {"ok": False, "flags": ["no_status"]}
        self._pose.latest_message(), self._scan.latest_message()  # polled: what waits is decoded (and counted)
        rejected = {d.name: dict(d.rejected) for d in (self._pose.decoder, self._scan.decoder, self._status.decoder)
                    if d.rejected}
        return {**status, "rejected": rejected, "depth": self.depth_source.health().__dict__}
