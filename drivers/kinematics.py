"""Forward kinematics of the robot description in numpy (no MuJoCo): link frames in the base frame.

Used to predict the standing height, place the home keyframe and plan reference gaits; it is an
independent check of the MJCF, which MuJoCo builds from the same tables.
"""
from __future__ import annotations

import numpy as np

from drivers.robot import (FOOT_HALF_WIDTH, FOOT_HEEL_X, FOOT_SOLE_Z, FOOT_TOE_X, ROBOT, RobotDescription)


def axis_rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rotation matrix for ``angle`` about a unit ``axis`` (Rodrigues)."""
    x, y, z = axis
    c, s = np.cos(angle), np.sin(angle)
    k = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    return np.eye(3) + s * k + (1.0 - c) * (k @ k)


def rot_y(angle: float) -> np.ndarray:
    return axis_rotation(np.array([0.0, 1.0, 0.0]), angle)


def rpy_matrix(rpy: tuple[float, float, float]) -> np.ndarray:
    """URDF fixed-axis roll-pitch-yaw: R = Rz(yaw) Ry(pitch) Rx(roll)."""
    r, p, y = rpy
    return axis_rotation(np.array([0.0, 0.0, 1.0]), y) @ rot_y(p) @ axis_rotation(np.array([1.0, 0.0, 0.0]), r)


def link_frames(q: np.ndarray, robot: RobotDescription = ROBOT) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """(R, p) of every link in the base frame for joint angles ``q`` (robot order)."""
    frames: dict[str, tuple[np.ndarray, np.ndarray]] = {"base_link": (np.eye(3), np.zeros(3))}
    for joint, angle in zip(robot.joints, q):
        r_parent, p_parent = frames[joint.parent]
        p = p_parent + r_parent @ np.asarray(joint.origin)
        frames[joint.child] = (r_parent @ axis_rotation(joint.axis_vector, float(angle)), p)
    return frames


def foot_corners(side: str, q: np.ndarray, robot: RobotDescription = ROBOT) -> np.ndarray:
    """The four sole corners (toe/heel x left/right) of one foot in the base frame, (4, 3)."""
    r, p = link_frames(q, robot)[f"leg_{side}6_link"]
    local = np.array([[x, y, FOOT_SOLE_Z] for x in (FOOT_TOE_X, FOOT_HEEL_X) for y in (FOOT_HALF_WIDTH, -FOOT_HALF_WIDTH)])
    return p + local @ r.T


def flat_foot_pitch(q: np.ndarray, robot: RobotDescription = ROBOT) -> float:
    """Base pitch that puts the left sole level (sagittal chain: hip pitch + knee + ankle pitch)."""
    r, _ = link_frames(q, robot)["leg_l6_link"]
    # sole x axis in base frame; pitch the base so that it becomes horizontal
    x_axis = r[:, 0]
    return float(np.arctan2(x_axis[2], x_axis[0]))


def standing_base_pose(q: np.ndarray | None = None, robot: RobotDescription = ROBOT) -> tuple[float, float]:
    """(base height, base pitch) of the robot standing on flat ground with level soles at pose ``q``."""
    q = robot.default_q if q is None else q
    pitch = flat_foot_pitch(q, robot)
    r = rot_y(pitch)
    corners = np.vstack([foot_corners("l", q, robot), foot_corners("r", q, robot)]) @ r.T
    return float(-corners[:, 2].min()), pitch


def quat_gravity_yaw(quat: np.ndarray) -> tuple[np.ndarray, float]:
    """Projected gravity in the body frame and yaw from a wxyz quaternion."""
    w, x, y, z = quat
    gravity = -np.array([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)])
    yaw = float(np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))
    return gravity, yaw
