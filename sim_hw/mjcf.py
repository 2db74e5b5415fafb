"""Our MJCF of the Kuavo 4 Pro, generated from the robot description (never hand-copied figures).

Menagerie conventions: default classes per joint kind and per geom role, ``implicitfast``, every
body, joint, geom, site and actuator named, primitive collision geoms only:
- feet: one box per foot spanning the documented toe/heel/side corners (4 contacts on flat ground);
- shank/thigh/arm capsules, torso boxes and a head sphere so falls and obstacle hits are real;
- no self-collision (robot geoms only collide with the world), which is what matters for a
  walking policy and keeps contacts cheap.

Geom groups: 0 = world (floor, terrain, obstacles: what LiDAR and depth rays see), 1 = robot
collision (visible), 2 = robot decoration (no contact). Sites are group 4.

Actuators: ``motor`` (torque; the emulator runs the PD law of ``drivers.pd_law`` itself at 1 kHz)
or ``position`` (kp, kv = kd, forcerange = effort: training's exact twin of that law).
"""
from __future__ import annotations

import re
from typing import TYPE_CHECKING, Literal
from xml.sax.saxutils import quoteattr

import numpy as np

from drivers.kinematics import rpy_matrix, standing_base_pose
from drivers.robot import (FOOT_HALF_WIDTH, FOOT_HEEL_X, FOOT_SOLE_Z, FOOT_TOE_X, ROBOT, Inertial, Joint,
                           RobotDescription, SensorMount)

if TYPE_CHECKING:
    from sim_hw.geometry import Scene

ActuatorKind = Literal["motor", "position"]

FLOOR_FRICTION = "1.0 0.02 0.01"
# Collision capsules/boxes per link: (geom type, size, fromto or pos). Figures: kuavo.md §5.
_LINK_GEOMS: dict[str, list[str]] = {
    "base_link": [
        'type="box" size="0.1 0.12 0.15" pos="0 0 0.15"',
        'type="box" size="0.11 0.17 0.12" pos="-0.02 0 0.42"',
    ],
    "leg_{s}3_link": ['type="capsule" size="0.06" fromto="0 0 -0.03 0 0 -0.25"'],
    "leg_{s}4_link": ['type="capsule" size="0.04" fromto="0 0 -0.03 0 0 -0.30"'],
    "zarm_{s}3_link": ['type="capsule" size="0.04" fromto="0 0 -0.03 0.01 0 -0.26"'],
    "zarm_{s}5_link": ['type="capsule" size="0.035" fromto="0 0 0 0 0 -0.09"'],
    "zarm_{s}7_link": ['type="box" size="0.03 0.04 0.07" pos="0 0 -0.08"'],
    "zhead_2_link": ['type="sphere" size="0.1" pos="0.03 0 0.1"'],
}


def _f(*xs: float, digits: int = 6) -> str:
    return " ".join(f"{x:.{digits}g}" for x in xs)


def _joint_class(j: Joint) -> str:
    return j.name.replace("_joint", "").replace("leg_l", "leg").replace("leg_r", "leg") \
        .replace("zarm_l", "arm").replace("zarm_r", "arm").replace("zhead_", "head")


def _defaults(robot: RobotDescription) -> str:
    classes = {}
    for j in robot.joints:
        classes.setdefault(_joint_class(j), j)  # L and R share figures (ranges differ: set per joint)
    joint_defaults = "\n".join(
        f'      <default class="{c}"><joint axis="{_f(*j.axis_vector)}" armature="{j.armature:g}" '
        f'damping="{j.viscous_friction:g}" frictionloss="{j.static_friction:g}"/></default>'
        for c, j in classes.items())
    return f"""  <default>
    <default class="kuavo">
      <geom contype="2" conaffinity="1" condim="3" group="1" density="0" rgba="0.75 0.77 0.8 1"/>
      <site group="4" size="0.01"/>
{joint_defaults}
      <default class="foot"><geom type="box" condim="3" friction="{FLOOR_FRICTION}" rgba="0.2 0.2 0.22 1"/></default>
      <default class="decor"><geom contype="0" conaffinity="0" group="2"/></default>
    </default>
    <default class="terrain"><geom type="box" contype="1" conaffinity="2" group="0" rgba="0.55 0.6 0.66 1"/></default>
    <default class="obstacle"><geom contype="1" conaffinity="2" group="0" rgba="0.8 0.45 0.3 1"/></default>
  </default>"""


def _inertial(i: Inertial) -> str:
    """All six tensor terms, at the URDF's precision (its figures have up to 8 significant digits)."""
    return (f'<inertial pos="{_f(*i.com, digits=9)}" mass="{i.mass:.9g}" '
            f'fullinertia="{_f(*i.inertia, digits=9)}"/>')


def _site(name: str, mount: SensorMount) -> str:
    r = rpy_matrix(mount.rpy)
    return f'<site name="{name}" pos="{_f(*mount.pos)}" xyaxes="{_f(*r[:, 0], *r[:, 1])}"/>'


def _camera(mount: SensorMount, hfov_deg: float, aspect: float) -> str:
    """MuJoCo cameras look along -z with y up; ours looks along the mount's x axis, image-right = -y."""
    r = rpy_matrix(mount.rpy)
    fovy = np.degrees(2.0 * np.arctan(np.tan(np.radians(hfov_deg) / 2.0) / aspect))
    return (f'<camera name="depth_camera" pos="{_f(*mount.pos)}" xyaxes="{_f(*(-r[:, 1]), *r[:, 2])}" '
            f'fovy="{fovy:.4f}"/>')


def _body_extras(robot: RobotDescription, link: str, side: str) -> list[str]:
    out = []
    key = re.sub(r"^(leg|zarm)_[lr]", r"\1_{s}", link)
    for i, spec in enumerate(_LINK_GEOMS.get(key, [])):
        out.append(f'<geom name="{link.replace("_link", "")}_col{i}" {spec}/>')
    if link.endswith("6_link") and link.startswith("leg_"):
        hx = (FOOT_TOE_X - FOOT_HEEL_X) / 2.0
        cx = (FOOT_TOE_X + FOOT_HEEL_X) / 2.0
        out.append(f'<geom name="{side}_foot" class="foot" size="{_f(hx, FOOT_HALF_WIDTH, 0.01)}" '
                   f'pos="{_f(cx, 0.0, FOOT_SOLE_Z + 0.01)}"/>')
        for tag, x in (("toe", FOOT_TOE_X), ("heel", FOOT_HEEL_X)):
            out.append(f'<site name="{side}_foot_{tag}" pos="{_f(x, 0.0, FOOT_SOLE_Z)}"/>')
        out.append(f'<site name="{side}_foot" pos="{_f(cx, 0.0, FOOT_SOLE_Z)}"/>')
        out.append(f'<site name="{side}_foot_touch" type="box" size="{_f(hx + 0.01, FOOT_HALF_WIDTH + 0.01, 0.02)}" '
                   f'pos="{_f(cx, 0.0, FOOT_SOLE_Z)}"/>')
    if link == robot.depth_camera.link:
        out.append(_site("depth_camera", robot.depth_camera))
        from drivers.robot import DEPTH_HFOV_DEG, DEPTH_NATIVE_RESOLUTION
        out.append(_camera(robot.depth_camera, DEPTH_HFOV_DEG, DEPTH_NATIVE_RESOLUTION[0] / DEPTH_NATIVE_RESOLUTION[1]))
        out.append(f'<body name="camera_link" pos="{_f(*robot.depth_camera.pos)}">'
                   f'<inertial pos="0 0 0" mass="{robot.camera_mass:g}" diaginertia="1e-5 1e-5 1e-5"/>'
                   f'<geom name="camera_shell" class="decor" type="box" size="0.012 0.045 0.012" rgba="0.1 0.1 0.1 1"/>'
                   f'</body>')
    if link == robot.lidar_mount.link:
        out.append(_site("lidar", robot.lidar_mount))
        out.append(f'<body name="lidar_link" pos="{_f(*robot.lidar_mount.pos)}">'
                   f'<inertial pos="0 0 0" mass="{robot.lidar_mass:g}" diaginertia="1e-4 1e-4 1e-4"/>'
                   f'<geom name="lidar_shell" class="decor" type="cylinder" size="0.033 0.03" rgba="0.1 0.1 0.1 1"/>'
                   f'</body>')
    return out


def _body_tree(robot: RobotDescription, parent: str, indent: int) -> str:
    pad = "  " * indent
    parts = []
    for j in robot.joints:
        if j.parent != parent:
            continue
        side = j.name.split("_")[1][0] if j.name.startswith(("leg_", "zarm_")) else ""
        inner = [
            _inertial(j.inertial),
            f'<joint name="{j.name}" class="{_joint_class(j)}" range="{_f(j.lower, j.upper)}"/>',
            *_body_extras(robot, j.child, side),
        ]
        body = "\n".join(pad + "  " + x for x in inner)
        children = _body_tree(robot, j.child, indent + 1)
        parts.append(f'{pad}<body name="{j.child}" pos="{_f(*j.origin)}">\n{body}\n{children}{pad}</body>\n')
    return "".join(parts)


def _actuators(robot: RobotDescription, kind: ActuatorKind) -> str:
    rows = []
    for j in robot.joints:
        if kind == "motor":
            rows.append(f'    <motor name="{j.name.replace("_joint", "")}" joint="{j.name}" '
                        f'ctrlrange="{_f(-j.effort_limit, j.effort_limit)}"/>')
        else:
            rows.append(f'    <position name="{j.name.replace("_joint", "")}" joint="{j.name}" kp="{j.kp:g}" '
                        f'kv="{j.kd:g}" ctrlrange="{_f(j.lower, j.upper)}" '
                        f'forcerange="{_f(-j.effort_limit, j.effort_limit)}"/>')
    return "  <actuator>\n" + "\n".join(rows) + "\n  </actuator>"


def _sensors() -> str:
    return """  <sensor>
    <gyro name="imu_gyro" site="imu"/>
    <accelerometer name="imu_acc" site="imu"/>
    <framequat name="imu_quat" objtype="site" objname="imu"/>
    <velocimeter name="imu_vel" site="imu"/>
    <touch name="l_foot_force" site="l_foot_touch"/>
    <touch name="r_foot_force" site="r_foot_touch"/>
    <framepos name="l_foot_pos" objtype="site" objname="l_foot"/>
    <framepos name="r_foot_pos" objtype="site" objname="r_foot"/>
    <framelinvel name="l_foot_vel" objtype="site" objname="l_foot"/>
    <framelinvel name="r_foot_vel" objtype="site" objname="r_foot"/>
  </sensor>"""


def home_qpos(robot: RobotDescription = ROBOT, xy: tuple[float, float] = (0.0, 0.0), yaw: float = 0.0,
              ground_z: float = 0.0, standing: tuple[float, float] | None = None) -> np.ndarray:
    """Free-joint + joint qpos of the robot standing at the default pose with level soles.
    ``standing``: ``standing_base_pose(robot.default_q, robot)`` when the caller holds it (the forward
    kinematics behind it costs ~1.4 ms, and a training env resets thousands of robots)."""
    height, pitch = standing_base_pose(robot.default_q, robot) if standing is None else standing
    # quaternion of Rz(yaw) Ry(pitch), MuJoCo (w, x, y, z)
    cy, sy, cp, sp = np.cos(yaw / 2), np.sin(yaw / 2), np.cos(pitch / 2), np.sin(pitch / 2)
    quat = np.array([cy * cp, -sy * sp, cy * sp, sy * cp])
    return np.concatenate([[xy[0], xy[1], ground_z + height], quat, robot.default_q])


WORLD_ASSETS = """    <texture name="grid" type="2d" builtin="checker" rgb1="0.32 0.36 0.40" rgb2="0.26 0.29 0.33" width="512" height="512"/>
    <material name="grid" texture="grid" texrepeat="1 1" texuniform="true" reflectance="0.05"/>
    <texture name="sky" type="skybox" builtin="gradient" rgb1="0.6 0.75 0.9" rgb2="0.15 0.2 0.3" width="256" height="256"/>"""


def world_geoms(floor_size: float = 30.0) -> str:
    """The sun and the floor (its contype/conaffinity pair with the robot's feet: the physics' contacts)."""
    return f"""    <light name="sun" pos="0 0 6" dir="0.3 0.2 -1" directional="true" diffuse="0.7 0.7 0.7"/>
    <geom name="floor" type="plane" size="{floor_size:g} {floor_size:g} 0.1" material="grid" contype="1" conaffinity="2" group="0" friction="{FLOOR_FRICTION}"/>"""


def build_mjcf(robot: RobotDescription = ROBOT, scene: "Scene | None" = None, actuators: ActuatorKind = "motor",
               timestep: float = 0.001, floor_size: float = 30.0, offscreen: tuple[int, int] = (1280, 720),
               world: bool = True) -> str:
    """The complete MJCF text: robot, floor, optional scene geoms, sensors, actuators, home keyframe.
    ``world=False``: the robot alone (no floor, light or sky), for a scene file to include."""
    if actuators not in ("motor", "position"):
        raise ValueError(f"actuators must be 'motor' or 'position', not {actuators!r}")
    if not (0.0 < timestep <= 0.01):
        raise ValueError(f"timestep {timestep} s is outside (0, 0.01]")
    torso_extras = "\n".join("      " + x for x in _body_extras(robot, "base_link", ""))
    start_xy, start_yaw, ground = (0.0, 0.0), 0.0, 0.0
    scene_geoms = scene_assets = ""
    if scene is not None:
        start_xy, start_yaw = scene.start[:2], scene.start[2]
        ground = float(scene.height_at(np.array(start_xy[0]), np.array(start_xy[1])))
        scene_geoms, scene_assets = scene.mjcf_worldbody(), scene.mjcf_assets()
    key = home_qpos(robot, start_xy, start_yaw, ground)
    name = quoteattr(f"{robot.name}" + (f" in {scene.name}" if scene is not None else ""))
    return f"""<mujoco model={name}>
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{timestep:g}" integrator="implicitfast" cone="pyramidal"/>
  <size memory="20M"/>
  <visual><global offwidth="{offscreen[0]}" offheight="{offscreen[1]}"/><quality shadowsize="4096"/></visual>
  <asset>
{WORLD_ASSETS if world else ""}
{scene_assets}
  </asset>
{_defaults(robot)}
  <worldbody>
{world_geoms(floor_size) if world else ""}
{scene_geoms}
    <body name="base_link" childclass="kuavo" pos="{_f(*key[:3])}" quat="{_f(*key[3:7])}">
      <freejoint name="floating_base"/>
      {_inertial(robot.torso)}
      <site name="imu" pos="0 0 0"/>
      <camera name="track" mode="trackcom" pos="1.6 -2.6 0.5" xyaxes="0.85 0.53 0 -0.12 0.2 0.97"/>
{torso_extras}
{_body_tree(robot, "base_link", 3)}    </body>
  </worldbody>
{_actuators(robot, actuators)}
{_sensors()}
  <keyframe>
    <key name="home" qpos="{_f(*key)}" ctrl="{_f(*(robot.default_q if actuators == 'position' else np.zeros(robot.num_joints)))}"/>
  </keyframe>
</mujoco>
"""


def load_model(robot: RobotDescription = ROBOT, scene: "Scene | None" = None, actuators: ActuatorKind = "motor",
               timestep: float = 0.001):
    """Compile the MJCF into a ``mujoco.MjModel`` (imports MuJoCo lazily: the robot path never needs it)."""
    import mujoco

    return mujoco.MjModel.from_xml_string(build_mjcf(robot, scene, actuators, timestep))
