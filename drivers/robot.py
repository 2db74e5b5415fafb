"""Kuavo 4 Pro robot description: the one source of truth for joints, links, gains and buses.

Variant: s45 kinematics and inertias (legs and arms identical to s48/s49; the URDF total of 51.7 kg
is the documented figure we check the model against) with the Orbbec Gemini 335L head camera as
mounted on s49 (the camera GuideWalk's depth pipeline targets). The s49 torso (28.35 kg) is the
only other difference; choose it with ``torso_mass=S49_TORSO_MASS`` if your unit is an s49.

Everything here is plain numbers and numpy: the runtime imports it on the robot without MuJoCo.
The MJCF (``sim_hw.mjcf``), the emulator, the CAN codec, the policy contract and training all
read these tables; none of them repeats a figure.

Joint order (28): legs L (6), legs R (6), arms L (7), arms R (7), head (yaw, pitch).
The 26 policy joints are the first 26 (legs + arms); the head is held by PD.
Frames: x forward, y left, z up; MuJoCo quaternions are (w, x, y, z).
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from functools import cached_property
from typing import Literal

import numpy as np

Axis = Literal["x", "y", "z"]
BusKind = Literal["ethercat", "can"]

S45_TORSO_MASS = 22.113
S49_TORSO_MASS = 28.348
S45_TOTAL_MASS = 51.7  # URDF total, kuavo.md §1


@dataclass(frozen=True)
class Inertial:
    mass: float
    com: tuple[float, float, float]
    diag: tuple[float, float, float]  # ixx, iyy, izz about the CoM
    ixz: float = 0.0


@dataclass(frozen=True)
class CanRange:
    """Linear map limits of one MIT-style motor frame (kuavo.md §7); min..max per field."""

    position: tuple[float, float] = (-12.5, 12.5)
    velocity: tuple[float, float] = (-10.0, 10.0)
    torque: tuple[float, float] = (-50.0, 50.0)
    kp: tuple[float, float] = (0.0, 250.0)
    kd: tuple[float, float] = (0.0, 50.0)


@dataclass(frozen=True)
class BusSlot:
    """Where a joint's motor sits: bus kind, channel name and motor id on that bus."""

    kind: BusKind
    channel: str
    motor_id: int
    can_range: CanRange | None = None


@dataclass(frozen=True)
class Joint:
    name: str
    role: str
    parent: str  # parent link name
    child: str  # child link name
    origin: tuple[float, float, float]  # child frame origin in the parent frame (rpy = 0 everywhere)
    axis: Axis
    lower: float
    upper: float
    velocity_limit: float  # rad/s
    effort_limit: float  # N·m, the RL effort limits (kuavo.md §6/§11)
    default: float  # standing pose, rad
    kp: float
    kd: float
    armature: float  # kg·m² reflected rotor inertia
    static_friction: float  # Coulomb friction, N·m
    viscous_friction: float  # N·m·s/rad
    bus: BusSlot
    inertial: Inertial  # of the child link
    policy: bool = True  # driven by the learned policy (legs, arms) or PD-held (head)
    hold_kp: float | None = None  # PD-only hold gains (STANDUP/STAND); None = the policy gains
    hold_kd: float | None = None

    @property
    def axis_vector(self) -> np.ndarray:
        return np.eye(3)["xyz".index(self.axis)]


@dataclass(frozen=True)
class SensorMount:
    """A sensor frame fixed to a link: position and rpy (rad) in that link's frame."""

    link: str
    pos: tuple[float, float, float]
    rpy: tuple[float, float, float]


# --- Sensor mounts (kuavo.md §8) ---------------------------------------------------------------
# Gemini 335L on the head pitch link as on s49, pitched 22 deg down. We model it upright (the s49
# unit is mounted rolled by pi; the driver un-flips the image), so the rpy here keeps only the pitch.
DEPTH_CAMERA = SensorMount("zhead_2_link", (0.10242, -0.0475, 0.12619), (0.0, 0.38397, 0.0))
DEPTH_HFOV_DEG = 90.0
DEPTH_NATIVE_RESOLUTION = (1280, 720)  # width, height

# MID-360. Head mount: s49 (inverted, pitched 13.9 deg). Torso mount (the paper's, our default):
# inverted on the chest plate, 0.13 m ahead of the base origin and 0.35 m up (in front of the
# torso box, below the arms' shoulder line), pitched 0.2429 rad like s49 so the -7..52 deg
# FoV of the inverted sensor covers the ground from the feet to ~4 m ahead.
LIDAR_MOUNTS = {
    "torso": SensorMount("base_link", (0.13, 0.0, 0.35), (np.pi, 0.2429, 0.0)),
    "head": SensorMount("zhead_2_link", (0.01936, 0.0, 0.11304), (np.pi, 0.2429, 0.0)),
}
LIDAR_MASS = 0.269  # s45 "radar" link
CAMERA_MASS = 0.050  # s49 Gemini 335L

# Foot contact corners in the leg_*6_link frame (kuavo.md §5).
FOOT_TOE_X = 0.17084
FOOT_HEEL_X = -0.073164
FOOT_HALF_WIDTH = 0.04773
FOOT_SOLE_Z = -0.0595

IMU_LINK = "base_link"  # imu_in_torso = [0, 0, 0]


# PD-only hold gains for the legs. The policy gains (ankle kp 40) cannot hold the robot still by
# themselves: the body is an inverted pendulum about the ankles with m*g*h ~ 430 N*m/rad of
# gravity stiffness against 2 x 40 N*m/rad, so the trained policy balances actively. States that
# hold a pose without the policy (standup, stand, the emulator's stand test) use these instead;
# measured in MuJoCo: 10 s stand at the default pose, joint errors < 0.04 rad.
LEG_HOLD_KP = (500.0, 300.0, 500.0, 500.0, 800.0, 300.0)
LEG_HOLD_KD = (10.0, 6.0, 10.0, 12.0, 10.0, 6.0)


def _leg(side: str) -> list[Joint]:
    s = 1.0 if side == "l" else -1.0
    ec = "ethercat0"
    first_slave = 1 if side == "l" else 7

    def rng(lo: float, hi: float, mirror: bool) -> tuple[float, float]:
        return (-hi, -lo) if (mirror and side == "r") else (lo, hi)

    hip_pitch_origin = (0.0005, -0.001, -0.1287) if side == "l" else (-0.00005, 0.0, -0.1287)
    rows = [
        # role, origin, axis, range, mirror, vel, effort, kp, kd, armature, static, inertial
        ("hip roll", (-0.0025, s * 0.087, -0.066), "x", (-0.3142, 0.6632), True, 14.0, 180.0, 100.0, 4.0, 0.05, 1.0,
         Inertial(1.711, (-0.0043, 0.0, -0.0085), (0.00206, 0.00277, 0.00371))),
        ("hip yaw", (0.0, 0.0, 0.0), "z", (-0.8727, 0.7854), True, 23.0, 100.0, 100.0, 4.0, 0.025, 0.5,
         Inertial(0.580, (0.0, s * -0.0023, -0.0906), (0.00224, 0.00123, 0.00146))),
        ("hip pitch", hip_pitch_origin, "y", (-2.0071, 1.5708), False, 23.0, 100.0, 100.0, 4.0, 0.025, 0.5,
         Inertial(4.504, (0.0015, s * 0.0120, -0.0841), (0.0389, 0.0394, 0.0100))),
        ("knee", (-0.00007, 0.0, -0.284), "y", (0.0, 2.5307), False, 14.0, 180.0, 150.0, 8.0, 0.05, 1.0,
         Inertial(1.628, (0.0070, s * 0.0001, -0.1155), (0.01244, 0.01230, 0.00098))),
        ("ankle pitch", (-0.00043, 0.0, -0.346), "y", (-0.8727, 0.3491), False, 10.0, 72.0, 40.0, 4.0, 0.05, 0.2,
         Inertial(0.072, (0.0, 0.0, 0.0), (1e-5, 1e-5, 1e-5))),
        ("ankle roll", (0.0, 0.0, 0.0), "x", (-0.2618, 0.2618), True, 10.0, 36.0, 40.0, 4.0, 0.05, 0.2,
         Inertial(0.499, (0.0373, 0.0, -0.0388), (0.00039, 0.00159, 0.00173))),
    ]
    defaults = (0.0, 0.0, -0.27, 0.52, -0.3, 0.0)
    joints = []
    parent = "base_link"
    for i, (role, origin, axis, r, mirror, vel, eff, kp, kd, arm, fs, inertial) in enumerate(rows):
        child = f"leg_{side}{i + 1}_link"
        lo, hi = rng(*r, mirror)
        joints.append(Joint(
            name=f"leg_{side}{i + 1}_joint", role=f"{'left' if s > 0 else 'right'} {role}", parent=parent,
            child=child, origin=origin, axis=axis, lower=lo, upper=hi, velocity_limit=vel, effort_limit=eff,
            default=defaults[i], kp=kp, kd=kd, armature=arm, static_friction=fs, viscous_friction=0.2,
            bus=BusSlot("ethercat", ec, first_slave + i), inertial=inertial,
            hold_kp=LEG_HOLD_KP[i], hold_kd=LEG_HOLD_KD[i]))
        parent = child
    return joints


def _arm(side: str) -> list[Joint]:
    s = 1.0 if side == "l" else -1.0
    first_can = 0x01 if side == "l" else 0x07
    rows = [
        # role, origin, axis, range, mirror, vel, effort, kp, armature, static, inertial
        ("shoulder pitch", (-0.0175, s * 0.2927, 0.4245), "y", (-3.1416, 1.5708), False, 23.0, 100.0, 30.0, 0.025, 0.5,
         Inertial(0.962, (-0.0008, s * -0.0222, 0.0003), (0.00225, 0.00099, 0.00227))),
        ("shoulder roll", (0.0, 0.0, 0.0), "x", (-0.3491, 2.0944), True, 19.15, 50.0, 30.0, 0.02, 0.3,
         Inertial(0.570, (-0.0079, 0.0, -0.0466), (0.00163, 0.00211, 0.00122))),
        ("upper-arm yaw", (0.0, 0.0, 0.0), "z", (-1.5708, 1.5708), True, 18.84, 36.0, 30.0, 0.02, 0.2,
         Inertial(1.650, (0.0063, s * 0.0011, -0.2088), (0.00815, 0.00828, 0.00206))),
        ("elbow", (0.02, 0.0, -0.2837), "y", (-2.6180, 0.0), False, 18.84, 50.0, 20.0, 0.02, 0.3,
         Inertial(0.429, (-0.0161, s * 0.0014, -0.0486), (0.00135, 0.00114, 0.00083))),
        ("wrist yaw", (-0.02, 0.0, -0.12704), "z", (-1.5708, 1.5708), True, 21.67, 12.0, 10.0, 0.01, 0.1,
         Inertial(0.610, (-0.0021, s * 0.0002, -0.0508), (0.00107, 0.00146, 0.00083))),
        ("wrist roll", (0.0002, 0.0, -0.10646), "x", (-1.3090, 0.6981), True, 21.67, 12.0, 10.0, 0.01, 0.1,
         Inertial(0.331, (-0.0011, s * 0.0034, -0.0134), (0.00022, 0.00027, 0.00028))),
        ("wrist pitch", (0.0, 0.0, -0.0210), "y", (-0.6981, 0.6981), False, 21.67, 12.0, 10.0, 0.01, 0.1,
         Inertial(0.640, (0.0019, s * 0.0101, -0.0904), (0.00071, 0.00070, 0.00012))),
    ]
    defaults = (0.26, 0.0, 0.0, -0.52, 0.0, 0.0, 0.0)
    joints = []
    parent = "base_link"
    for i, (role, origin, axis, r, mirror, vel, eff, kp, arm, fs, inertial) in enumerate(rows):
        child = f"zarm_{side}{i + 1}_link"
        lo, hi = r
        if mirror and side == "r":
            lo, hi = -hi, -lo
        if i == 0:  # shoulder pitch: EtherCAT slaves 13 (L) and 14 (R)
            bus = BusSlot("ethercat", "ethercat0", 13 if side == "l" else 14)
        else:
            bus = BusSlot("can", "can0", first_can + i - 1, CanRange())
        joints.append(Joint(
            name=f"zarm_{side}{i + 1}_joint", role=f"{'left' if s > 0 else 'right'} {role}", parent=parent,
            child=child, origin=origin, axis=axis, lower=lo, upper=hi, velocity_limit=vel, effort_limit=eff,
            default=defaults[i], kp=kp, kd=3.0, armature=arm, static_friction=fs, viscous_friction=0.2,
            bus=bus, inertial=inertial))
        parent = child
    return joints


def _head() -> list[Joint]:
    # Head gains (our choice): kp 15 / kd 0.5 holds the 0.55 kg pitch link's ~0.6 N·m gravity load
    # within 0.04 rad and stays well inside the yaw motor's 1.5 N·m URDF effort at the ±0.1 rad
    # errors a walking torso causes. The head carries the camera (and optionally the LiDAR).
    return [
        Joint("zhead_1_joint", "head yaw", "base_link", "zhead_1_link", (-0.0185, 0.0, 0.6014), "z",
              -1.5708, 1.5708, 5.23, 1.5, 0.0, 15.0, 0.5, 0.005, 0.05, 0.2,
              BusSlot("can", "can0", 0x0D, CanRange()),
              Inertial(0.350, (0.0, 0.006, -0.0105), (7e-5, 5e-5, 5e-5)), policy=False),
        Joint("zhead_2_joint", "head pitch", "zhead_1_link", "zhead_2_link", (0.0, 0.0, 0.0), "y",
              -0.5236, 0.5236, 5.23, 12.0, 0.0, 15.0, 0.5, 0.005, 0.05, 0.2,
              BusSlot("can", "can0", 0x0E, CanRange()),
              Inertial(0.549, (0.0265, -0.0014, 0.1067), (0.00346, 0.00348, 0.00222)), policy=False),
    ]


@dataclass(frozen=True)
class RobotDescription:
    name: str
    joints: tuple[Joint, ...]
    torso: Inertial
    lidar_mount_name: Literal["torso", "head"] = "torso"
    depth_camera: SensorMount = DEPTH_CAMERA
    lidar_mass: float = LIDAR_MASS
    camera_mass: float = CAMERA_MASS
    documented_total_mass: float = S45_TOTAL_MASS
    extra: dict = field(default_factory=dict, compare=False)

    # --- Tables in joint order (numpy, read-only by convention) -------------------------------
    @cached_property
    def joint_names(self) -> tuple[str, ...]:
        return tuple(j.name for j in self.joints)

    @property
    def num_joints(self) -> int:
        return len(self.joints)

    @cached_property
    def policy_joint_indices(self) -> np.ndarray:
        return np.array([i for i, j in enumerate(self.joints) if j.policy], dtype=np.int64)

    @cached_property
    def policy_joint_names(self) -> tuple[str, ...]:
        return tuple(self.joints[i].name for i in self.policy_joint_indices)

    def _column(self, attr: str) -> np.ndarray:
        a = np.array([getattr(j, attr) for j in self.joints], dtype=np.float64)
        a.setflags(write=False)
        return a

    @cached_property
    def lower(self) -> np.ndarray:
        return self._column("lower")

    @cached_property
    def upper(self) -> np.ndarray:
        return self._column("upper")

    @cached_property
    def velocity_limit(self) -> np.ndarray:
        return self._column("velocity_limit")

    @cached_property
    def effort_limit(self) -> np.ndarray:
        return self._column("effort_limit")

    @cached_property
    def default_q(self) -> np.ndarray:
        return self._column("default")

    @cached_property
    def kp(self) -> np.ndarray:
        return self._column("kp")

    @cached_property
    def kd(self) -> np.ndarray:
        return self._column("kd")

    @cached_property
    def hold_kp(self) -> np.ndarray:
        a = np.array([j.kp if j.hold_kp is None else j.hold_kp for j in self.joints])
        a.setflags(write=False)
        return a

    @cached_property
    def hold_kd(self) -> np.ndarray:
        a = np.array([j.kd if j.hold_kd is None else j.hold_kd for j in self.joints])
        a.setflags(write=False)
        return a

    @cached_property
    def armature(self) -> np.ndarray:
        return self._column("armature")

    @cached_property
    def static_friction(self) -> np.ndarray:
        return self._column("static_friction")

    @cached_property
    def viscous_friction(self) -> np.ndarray:
        return self._column("viscous_friction")

    @property
    def lidar_mount(self) -> SensorMount:
        return LIDAR_MOUNTS[self.lidar_mount_name]

    @cached_property
    def mirror_perm(self) -> np.ndarray:
        """Index of each joint's mirror partner (left <-> right; head joints map to themselves)."""
        names = list(self.joint_names)
        swap = {"_l": "_r", "_r": "_l"}
        out = []
        for n in names:
            for a, b in swap.items():
                if n.startswith(("leg" + a, "zarm" + a)):
                    n = n.replace(a, b, 1)
                    break
            out.append(names.index(n))
        return np.array(out, dtype=np.int64)

    @cached_property
    def mirror_sign(self) -> np.ndarray:
        """Sign of each joint angle under the sagittal mirror: roll (x) and yaw (z) joints flip."""
        return np.array([-1.0 if j.axis in "xz" else 1.0 for j in self.joints])

    def joint(self, name: str) -> Joint:
        return self.joints[self.joint_names.index(name)]

    def joints_on(self, kind: BusKind) -> list[int]:
        return [i for i, j in enumerate(self.joints) if j.bus.kind == kind]

    @property
    def total_mass(self) -> float:
        return self.torso.mass + sum(j.inertial.mass for j in self.joints) + self.lidar_mass + self.camera_mass

    def with_lidar_mount(self, mount: Literal["torso", "head"]) -> "RobotDescription":
        if mount not in LIDAR_MOUNTS:
            raise ValueError(f"unknown LiDAR mount {mount!r}; choose one of {sorted(LIDAR_MOUNTS)}")
        return replace(self, lidar_mount_name=mount)

    def with_torso_mass(self, mass: float) -> "RobotDescription":
        if not (10.0 < mass < 60.0):
            raise ValueError(f"torso mass {mass} kg is outside any Kuavo variant")
        return replace(self, torso=replace(self.torso, mass=mass),
                       documented_total_mass=self.documented_total_mass + mass - self.torso.mass)


def kuavo_4pro() -> RobotDescription:
    joints = tuple(_leg("l") + _leg("r") + _arm("l") + _arm("r") + _head())
    torso = Inertial(S45_TORSO_MASS, (-0.0185, 0.0003, 0.1930), (0.9310, 0.8259, 0.2769), ixz=-0.0721)
    return RobotDescription(name="kuavo4pro_s45", joints=joints, torso=torso)


ROBOT = kuavo_4pro()
NUM_JOINTS = ROBOT.num_joints
# the policy's joints: the first ones of the order (legs, arms); the rest (the head) are PD-held
NUM_POLICY_JOINTS = sum(j.policy for j in ROBOT.joints)
assert all(j.policy for j in ROBOT.joints[:NUM_POLICY_JOINTS]), "policy joints must lead the joint order"
JOINT_NAMES = ROBOT.joint_names
