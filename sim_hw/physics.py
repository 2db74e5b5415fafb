"""The emulated robot's physics core: MuJoCo at 1 kHz, motor drives, harness, encoders and IMU.

No transport and no clock in here, so it is deterministic for a given seed and command sequence;
``sim_hw.emulator`` adds zenoh, latency/fault injection and real-time pacing around it.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np

from drivers.joint_bus import JointCommand
from drivers.pd_law import pd_torque
from drivers.robot import ROBOT, RobotDescription
from sim_hw.geometry import Scene
from sim_hw.mjcf import build_mjcf
from sim_hw.scenes import build_scene


@dataclass
class SensorNoise:
    """Noise figures (1 sigma). IMU from the Xsens-class sheet in kuavo.md §8 at ~250 Hz bandwidth."""

    q: float = 2e-4  # rad
    qd: float = 0.02  # rad/s
    tau: float = 0.1  # N·m
    gyro: float = 0.002  # rad/s
    gyro_bias: float = 0.001  # rad/s, drawn once per reset
    acc: float = 0.01  # m/s²
    acc_bias: float = 0.02  # m/s², drawn once per reset
    quat: float = 1e-3  # rad, small-angle orientation noise of the IMU's own filter


@dataclass
class RobotState:
    q: np.ndarray
    qd: np.ndarray
    tau: np.ndarray
    damping: bool


@dataclass
class ImuReading:
    gyro: np.ndarray
    acc: np.ndarray
    quat: np.ndarray


@dataclass
class MotorDrives:
    """Per-joint drives: latest command, their own command timeout -> damping, as real drives do."""

    robot: RobotDescription
    timeout_s: float
    command: JointCommand | None = None
    last_command_time: float = -np.inf
    damping: bool = True  # drives power up in damping until the first command
    # joints driven by another transport (emulated CAN motors): (indices, q, qd, kp, kd, tau_ff)
    override: tuple[np.ndarray, ...] | None = None

    def accept(self, cmd: JointCommand, t: float) -> None:
        self.command = cmd
        self.last_command_time = t
        self.damping = False

    def torque(self, q: np.ndarray, qd: np.ndarray, t: float) -> np.ndarray:
        r = self.robot
        if self.override is not None and len(self.override[0]) == len(q):  # another transport drives them all
            i, oq, oqd, okp, okd, off = self.override
            return pd_torque(oq, q, oqd, qd, okp, okd, off, r.effort_limit, r.velocity_limit)
        if self.command is None or t - self.last_command_time > self.timeout_s:
            self.damping = True
            z = np.zeros_like(q)
            tau = pd_torque(z, z, z, qd, z, r.kd, z, r.effort_limit, r.velocity_limit)
        else:
            c = self.command
            tau = pd_torque(c.q, q, c.qd, qd, c.kp, c.kd, c.tau_ff, r.effort_limit, r.velocity_limit)
        if self.override is not None:
            i, oq, oqd, okp, okd, off = self.override
            tau[i] = pd_torque(oq, q[i], oqd, qd[i], okp, okd, off, r.effort_limit[i], r.velocity_limit[i])
        return tau


@dataclass
class Harness:
    """A gantry spring on the base (as on a real test stand) until released."""

    engaged: bool = False
    anchor: np.ndarray = field(default_factory=lambda: np.zeros(3))
    stiffness: float = 4000.0  # N/m
    damping: float = 400.0  # N·s/m
    angular_stiffness: float = 800.0  # N·m/rad
    angular_damping: float = 80.0


class EmulatedRobot:
    """MuJoCo model of the Kuavo in a scene, stepped with the drive model at ``dt``."""

    def __init__(self, scene: Scene | str = "flat", robot: RobotDescription = ROBOT, dt: float = 0.001,
                 seed: int = 0, motor_timeout_s: float = 0.1, noise: SensorNoise | None = None,
                 harness: bool = False):
        self.robot = robot
        self.dt = dt
        self.noise = noise or SensorNoise()
        self.motor_timeout_s = motor_timeout_s
        self.load_scene(scene if isinstance(scene, Scene) else build_scene(scene), seed, harness)

    def load_scene(self, scene: Scene, seed: int = 0, harness: bool = False) -> None:
        self.scene = scene
        self.model = mujoco.MjModel.from_xml_string(build_mjcf(self.robot, scene, "motor", self.dt))
        self.data = mujoco.MjData(self.model)
        self._base_body = self.model.body("base_link").id
        self._sensor = {n: self.model.sensor(n).adr[0] for n in ("imu_gyro", "imu_acc", "imu_quat")}
        self.reset(seed, harness)

    def reset(self, seed: int = 0, harness: bool = False) -> None:
        self.rng = np.random.default_rng(seed)
        mujoco.mj_resetDataKeyframe(self.model, self.data, self.model.key("home").id)
        mujoco.mj_forward(self.model, self.data)
        self.drives = MotorDrives(self.robot, self.motor_timeout_s)
        self.harness = Harness(engaged=harness, anchor=self.data.qpos[:3].copy())
        n = self.noise
        self.gyro_bias = self.rng.normal(0.0, n.gyro_bias, 3)
        self.acc_bias = self.rng.normal(0.0, n.acc_bias, 3)
        self._home_quat = self.data.qpos[3:7].copy()

    @property
    def time(self) -> float:
        return float(self.data.time)

    def step(self, n: int = 1) -> None:
        d = self.data
        for _ in range(n):
            d.ctrl[:] = self.drives.torque(d.qpos[7:], d.qvel[6:], d.time)
            if self.harness.engaged:
                self._apply_harness()
            mujoco.mj_step(self.model, d)

    def _apply_harness(self) -> None:
        h, d = self.harness, self.data
        f = h.stiffness * (h.anchor - d.qpos[:3]) - h.damping * d.qvel[:3]
        err = np.zeros(3)
        mujoco.mju_subQuat(err, self._home_quat, d.qpos[3:7])  # body-frame rotation error
        rot = np.zeros(9)
        mujoco.mju_quat2Mat(rot, d.qpos[3:7])
        torque = rot.reshape(3, 3) @ (h.angular_stiffness * err - h.angular_damping * d.qvel[3:6])
        d.xfrc_applied[self._base_body, :3] = f
        d.xfrc_applied[self._base_body, 3:] = torque

    def release_harness(self) -> None:
        self.harness.engaged = False
        self.data.xfrc_applied[self._base_body] = 0.0

    # --- measurements -----------------------------------------------------------------------
    def joint_state(self) -> RobotState:
        d, n, r = self.data, self.noise, self.rng
        nj = self.robot.num_joints
        return RobotState(q=d.qpos[7:] + r.normal(0.0, n.q, nj), qd=d.qvel[6:] + r.normal(0.0, n.qd, nj),
                          tau=d.ctrl[:] + r.normal(0.0, n.tau, nj), damping=self.drives.damping)

    def imu(self) -> ImuReading:
        d, n, r, s = self.data, self.noise, self.rng, self._sensor
        gyro = d.sensordata[s["imu_gyro"]:s["imu_gyro"] + 3] + self.gyro_bias + r.normal(0.0, n.gyro, 3)
        acc = d.sensordata[s["imu_acc"]:s["imu_acc"] + 3] + self.acc_bias + r.normal(0.0, n.acc, 3)
        quat = d.sensordata[s["imu_quat"]:s["imu_quat"] + 4].copy()
        dq = np.concatenate([[1.0], 0.5 * r.normal(0.0, n.quat, 3)])
        out = np.zeros(4)
        mujoco.mju_mulQuat(out, quat, dq / np.linalg.norm(dq))
        return ImuReading(gyro, acc, out)

    def ground_truth(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Base position, quaternion (w, x, y, z), world linear velocity, body angular velocity."""
        d = self.data
        return d.qpos[:3].copy(), d.qpos[3:7].copy(), d.qvel[:3].copy(), d.qvel[3:6].copy()

    def fallen(self, min_height: float = 0.45, max_tilt_rad: float = 1.0) -> bool:
        """Base too low above the local terrain or tilted too far (the stand test's criterion)."""
        pos = self.data.qpos[:3]
        ground = float(self.scene.height_at(np.array(pos[0]), np.array(pos[1])))
        zaxis_z = 1.0 - 2.0 * (self.data.qpos[4] ** 2 + self.data.qpos[5] ** 2)
        return bool(pos[2] - ground < min_height or zaxis_z < np.cos(max_tilt_rad))
