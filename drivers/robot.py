"""Kuavo 4 Pro robot description: the one source of truth for joints, links, gains and buses.

Variant: s45 kinematics and inertias (legs and arms identical to s48/s49; the URDF total of 51.7 kg
is the documented figure we check the model against) with the Orbbec Gemini 335L head camera as
mounted on s49 (the camera GuideWalk's depth pipeline targets). The s49 torso (28.35 kg) is the
only other difference; choose it with ``torso_mass=S49_TORSO_MASS`` if your unit is an s49.

Inertials are Leju's URDF (``biped_s45.urdf``): mass, CoM and the full inertia tensor, products
included, of every link. The right side is the mirror of the left except where Leju's own figures
differ (``_RIGHT_ORIGINS``, ``_RIGHT_INERTIALS``).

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

S45_TORSO_MASS = 22.11293803
S49_TORSO_MASS = 28.348
S45_TOTAL_MASS = 51.7  # URDF total, kuavo.md §1


@dataclass(frozen=True)
class Inertial:
    """A link's mass, CoM and inertia tensor about the CoM, all in the link frame (Leju's URDF inertial
    origins have rpy = 0, so its tensors are in the link frame as written)."""

    mass: float
    com: tuple[float, float, float]
    inertia: tuple[float, float, float, float, float, float]  # ixx iyy izz ixy ixz iyz (MuJoCo fullinertia order)

    def __post_init__(self) -> None:
        # MuJoCo refuses a non-physical body at compile time; fail here, naming the figures
        if not self.mass > 0.0:
            raise ValueError(f"link mass {self.mass} kg must be positive")
        a, b, c = self.principal_moments
        if a <= 0.0:
            raise ValueError(f"inertia {self.inertia} is not positive definite (principal moments {a:g} {b:g} {c:g})")
        if a + b < c:
            raise ValueError(f"inertia {self.inertia} violates the triangle inequality A + B >= C "
                             f"(principal moments {a:g} {b:g} {c:g})")

    @property
    def tensor(self) -> np.ndarray:
        ixx, iyy, izz, ixy, ixz, iyz = self.inertia
        return np.array([[ixx, ixy, ixz], [ixy, iyy, iyz], [ixz, iyz, izz]])

    @property
    def principal_moments(self) -> np.ndarray:
        """Ascending eigenvalues of the tensor (what MuJoCo stores as ``body_inertia``, in its own order)."""
        return np.linalg.eigvalsh(self.tensor)

    def mirrored(self) -> "Inertial":
        """The link reflected through the sagittal plane (y -> -y): its twin on the other side."""
        x, y, z = self.com
        ixx, iyy, izz, ixy, ixz, iyz = self.inertia
        return Inertial(self.mass, (x, -y, z), (ixx, iyy, izz, -ixy, ixz, -iyz))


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

# Leju's right side where it is not the mirror of its left, beyond the CAD export's rounding (um, mg):
# the hip pitch, knee, ankle and wrist roll origins (the right ankle sits 0.22 mm ahead of and 1 mm
# outboard of the left's mirror), the thigh, shank and foot CoMs and masses, and the hand's tensor.
# The rest of the right side is the mirror of the left tables below.
_RIGHT_ORIGINS: dict[str, tuple[float, float, float]] = {
    "leg_r3_joint": (-0.0000488, 0.0, -0.1287),
    "leg_r4_joint": (0.0001471, 0.0, -0.284),
    "leg_r5_joint": (0.0001198, 0.0, -0.346),
    "zarm_r6_joint": (0.0, 0.0, -0.10646),
}
_RIGHT_INERTIALS: dict[str, Inertial] = {
    "leg_r3_link": Inertial(4.50385993, (0.00208315, -0.01199644, -0.08411379),
                            (0.03893478, 0.03942522, 0.01000016, -7.792e-05, 0.00103064, -0.00219154)),
    "leg_r4_link": Inertial(1.62655699, (0.00743231, -5.343e-05, -0.11558701),
                            (0.01241258, 0.0122692, 0.00097927, 2.28e-06, 6.289e-05, 2.902e-05)),
    "leg_r6_link": Inertial(0.49861272, (0.03734098, -2.22e-06, -0.03882684),
                            (0.00039238, 0.00158655, 0.00172579, 3e-08, 4.618e-05, 0.0)),
    "zarm_r7_link": Inertial(0.64, (0.00186, -0.01014, -0.09044), (0.00069, 0.00068, 0.00012, -1e-05, 2e-05, 5e-05)),
}


def _sided(side: str, joint: str, link: str, origin: tuple[float, float, float],
           inertial: Inertial) -> tuple[tuple[float, float, float], Inertial]:
    """Origin and inertial of one side from the left's: the right's own where Leju's differ, else the mirror."""
    if side == "l":
        return origin, inertial
    x, y, z = origin
    return _RIGHT_ORIGINS.get(joint, (x, -y, z)), _RIGHT_INERTIALS.get(link, inertial.mirrored())


def _leg(side: str) -> list[Joint]:
    s = 1.0 if side == "l" else -1.0
    ec = "ethercat0"
    first_slave = 1 if side == "l" else 7

    def rng(lo: float, hi: float, mirror: bool) -> tuple[float, float]:
        return (-hi, -lo) if (mirror and side == "r") else (lo, hi)

    rows = [
        # role, left origin, axis, range, mirror, vel, effort, kp, kd, armature, static, left inertial
        ("hip roll", (-0.0025, 0.087, -0.066), "x", (-0.3142, 0.6632), True, 14.0, 180.0, 100.0, 4.0, 0.05, 1.0,
         Inertial(1.71093115, (-0.00430148, -2.708e-05, -0.00851195),
                  (0.00206092, 0.00277274, 0.00370826, 1.97e-06, 6.944e-05, -5.1e-06))),
        ("hip yaw", (0.0, 0.0, 0.0), "z", (-0.8727, 0.7854), True, 23.0, 100.0, 100.0, 4.0, 0.025, 0.5,
         Inertial(0.58029165, (0.0, -0.00231118, -0.09062539),
                  (0.00223984, 0.00123175, 0.00146391, 0.0, 3e-08, -6.98e-06))),
        ("hip pitch", (0.0005004, -0.001, -0.1287), "y", (-2.0071, 1.5708), False, 23.0, 100.0, 100.0, 4.0, 0.025, 0.5,
         Inertial(4.50393141, (0.00150537, 0.01199614, -0.08411619),
                  (0.0389365, 0.03942609, 0.00999961, 7.866e-05, 0.00102086, 0.00219138))),
        ("knee", (-0.0000687, 0.0, -0.284), "y", (0.0, 2.5307), False, 14.0, 180.0, 150.0, 8.0, 0.05, 1.0,
         Inertial(1.62776815, (0.00696242, 5.314e-05, -0.11549851),
                  (0.01243912, 0.01229563, 0.00097937, -2.29e-06, 5.881e-05, -2.895e-05))),
        ("ankle pitch", (-0.0004316, 0.0, -0.346), "y", (-0.8727, 0.3491), False, 10.0, 72.0, 40.0, 4.0, 0.05, 0.2,
         Inertial(0.07193524, (0.0, 0.0, 0.0), (6.92e-06, 6.92e-06, 1.218e-05, 0.0, 0.0, 0.0))),
        ("ankle roll", (0.0, 0.0, 0.0), "x", (-0.2618, 0.2618), True, 10.0, 36.0, 40.0, 4.0, 0.05, 0.2,
         Inertial(0.49861272, (0.03732754, -2.22e-06, -0.03883977),
                  (0.00039242, 0.00158655, 0.00172576, 3e-08, 4.664e-05, 0.0))),
    ]
    defaults = (0.0, 0.0, -0.27, 0.52, -0.3, 0.0)
    joints = []
    parent = "base_link"
    for i, (role, origin, axis, r, mirror, vel, eff, kp, kd, arm, fs, inertial) in enumerate(rows):
        name, child = f"leg_{side}{i + 1}_joint", f"leg_{side}{i + 1}_link"
        origin, inertial = _sided(side, name, child, origin, inertial)
        lo, hi = rng(*r, mirror)
        joints.append(Joint(
            name=name, role=f"{'left' if s > 0 else 'right'} {role}", parent=parent,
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
        # role, left origin, axis, range, mirror, vel, effort, kp, armature, static, left inertial
        ("shoulder pitch", (-0.0175, 0.2927, 0.4245), "y", (-3.1416, 1.5708), False, 23.0, 100.0, 30.0, 0.025, 0.5,
         Inertial(0.962, (-0.00083, -0.02218, 0.00035), (0.00225, 0.00099, 0.00227, -3e-05, 0.0, -2e-05))),
        ("shoulder roll", (0.0, 0.0, 0.0), "x", (-0.3491, 2.0944), True, 19.15, 50.0, 30.0, 0.02, 0.3,
         Inertial(0.57, (-0.00791, 0.0, -0.04655), (0.00163, 0.00211, 0.00122, 0.0, 5e-05, 0.0))),
        ("upper-arm yaw", (0.0, 0.0, 0.0), "z", (-1.5708, 1.5708), True, 18.84, 36.0, 30.0, 0.02, 0.2,
         Inertial(1.65, (0.00628, 0.00107, -0.20878), (0.00815, 0.00828, 0.00206, -4e-05, 0.00085, 0.00014))),
        ("elbow", (0.02, 0.0, -0.2837), "y", (-2.6180, 0.0), False, 18.84, 50.0, 20.0, 0.02, 0.3,
         Inertial(0.429, (-0.01611, 0.00143, -0.04857), (0.00135, 0.00114, 0.00083, 0.0, -0.0001, 0.0))),
        ("wrist yaw", (-0.02, 0.0, -0.12704), "z", (-1.5708, 1.5708), True, 21.67, 12.0, 10.0, 0.01, 0.1,
         Inertial(0.61, (-0.00207, 0.00018, -0.05079), (0.00107, 0.00146, 0.00083, 0.0, -4e-05, 0.0))),
        ("wrist roll", (0.0002, 0.0, -0.10646), "x", (-1.3090, 0.6981), True, 21.67, 12.0, 10.0, 0.01, 0.1,
         Inertial(0.331, (-0.00111, 0.00335, -0.01335), (0.00022, 0.00027, 0.00028, 0.0, 0.0, 0.0))),
        ("wrist pitch", (0.0, 0.0, -0.0210), "y", (-0.6981, 0.6981), False, 21.67, 12.0, 10.0, 0.01, 0.1,
         Inertial(0.64, (0.00186, 0.01014, -0.09044), (0.00071, 0.0007, 0.00012, 1e-05, 2e-05, -4e-05))),
    ]
    defaults = (0.26, 0.0, 0.0, -0.52, 0.0, 0.0, 0.0)
    joints = []
    parent = "base_link"
    for i, (role, origin, axis, r, mirror, vel, eff, kp, arm, fs, inertial) in enumerate(rows):
        name, child = f"zarm_{side}{i + 1}_joint", f"zarm_{side}{i + 1}_link"
        origin, inertial = _sided(side, name, child, origin, inertial)
        lo, hi = r
        if mirror and side == "r":
            lo, hi = -hi, -lo
        if i == 0:  # shoulder pitch: EtherCAT slaves 13 (L) and 14 (R)
            bus = BusSlot("ethercat", "ethercat0", 13 if side == "l" else 14)
        else:
            bus = BusSlot("can", "can0", first_can + i - 1, CanRange())
        joints.append(Joint(
            name=name, role=f"{'left' if s > 0 else 'right'} {role}", parent=parent,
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
              Inertial(0.35, (2e-05, 0.00605, -0.01052), (7e-05, 5e-05, 5e-05, 0.0, 0.0, 0.0)), policy=False),
        Joint("zhead_2_joint", "head pitch", "zhead_1_link", "zhead_2_link", (0.0, 0.0, 0.0), "y",
              -0.5236, 0.5236, 5.23, 12.0, 0.0, 15.0, 0.5, 0.005, 0.05, 0.2,
              BusSlot("can", "can0", 0x0E, CanRange()),
              Inertial(0.5492, (0.02648, -0.00142, 0.10674), (0.00346, 0.00348, 0.00222, -3e-05, 0.00017, -7e-05)),
              policy=False),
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
    right = _leg("r") + _arm("r")
    stray = (set(_RIGHT_ORIGINS) | set(_RIGHT_INERTIALS)) - {n for j in right for n in (j.name, j.child)}
    if stray:
        raise ValueError(f"right-side figures for joints or links the right side does not have: {sorted(stray)}")
    joints = tuple(_leg("l") + right[:6] + _arm("l") + right[6:] + _head())
    torso = Inertial(S45_TORSO_MASS, (-0.0185005, 0.00031952, 0.1929569),
                     (0.93103133, 0.82590532, 0.27686612, 0.00011763, -0.07210993, 6.88e-06))
    return RobotDescription(name="kuavo4pro_s45", joints=joints, torso=torso)


ROBOT = kuavo_4pro()
NUM_JOINTS = ROBOT.num_joints
# the policy's joints: the first ones of the order (legs, arms); the rest (the head) are PD-held
NUM_POLICY_JOINTS = sum(j.policy for j in ROBOT.joints)
assert all(j.policy for j in ROBOT.joints[:NUM_POLICY_JOINTS]), "policy joints must lead the joint order"
JOINT_NAMES = ROBOT.joint_names
