"""The runtime's exteroception: MID-360 (Livox UDP) -> LiDAR odometry -> elevation map -> height scan,
and the depth camera stream. One object serves as the control loop's pose source and extero source.

The same wiring runs on the robot (the receiver bound to the MID-360's host ports) and in ``--sim``
(the emulator sends its ray-cast MID-360 packets to these ports on 127.0.0.1).
"""
from __future__ import annotations

import numpy as np

from drivers.depth_source import DepthSource
from drivers.livox.receiver import LivoxReceiver
from perception.mapping import TerrainPerception
from perception.odometry import LidarOdometry, OdometryConfig, base_T_lidar


class LidarExteroception:
    label = "lidar_odometry"

    def __init__(self, depth: DepthSource | None = None, host: str = "127.0.0.1", point_port: int = 0,
                 imu_port: int = 0):
        """The receiver binds at once (port 0 = any free port: read ``ports``); ``depth`` may be set before start."""
        self.terrain = TerrainPerception()
        self.odometry = LidarOdometry(OdometryConfig(), base_T_lidar(), on_scan=self.terrain.on_scan)
        self.receiver = LivoxReceiver(host, point_port, imu_port, on_frame=self.odometry.on_frame,
                                      on_imu=self.odometry.on_imu)
        self.depth_source = depth

    @property
    def ports(self) -> tuple[int, int]:
        return self.receiver.point_address[1], self.receiver.imu_address[1]

    def start(self) -> None:
        if self.depth_source is None:
            raise RuntimeError("no depth source attached")
        self.receiver.start()
        self.depth_source.start()

    def stop(self) -> None:
        self.receiver.stop()
        self.depth_source.stop()

    # PoseSource
    def latest(self) -> tuple[int, np.ndarray, np.ndarray] | None:
        return self.odometry.latest()

    # ExteroSource
    def height_scan(self, base_pos: np.ndarray, base_yaw: float) -> tuple[int, np.ndarray] | None:
        return self.terrain.height_scan(base_pos, base_yaw)

    def depth(self) -> tuple[int, np.ndarray] | None:
        return self.depth_source.latest()

    def health(self) -> dict:
        return {"odometry": self.odometry.health(), "terrain": self.terrain.health(),
                "receiver": dict(self.receiver.counters), "depth": self.depth_source.health().__dict__}
