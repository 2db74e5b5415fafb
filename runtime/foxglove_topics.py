"""The Foxglove view of a run: one definition of its topics, schemas and messages.

The live WebSocket view (``runtime.live_view``) and the flight MCAP (``runtime.recorder``) both take
their messages from :func:`tick_messages` and :func:`event_messages`, so one Foxglove layout
(``docs/foxglove_layout.json``) shows a live run and a recording alike. Standard Foxglove schemas
(protobuf, from ``foxglove-sdk``) where one fits; JSON with a JSON schema for the runtime's own state.

Frames: ``world`` (odometry) -> ``base_link`` (the base pose) -> every link of the robot description,
one transform per joint as robot_state_publisher would send from the URDF (origin, then the joint's
rotation), plus the fixed ``depth_camera`` and ``lidar`` frames. The height scan is a grid in the
``base_yaw`` frame placed at world z = 0, its cells the terrain height in metres (world z), decoded
from the policy's encoding; the depth image is in metres, decoded from the policy's normalisation.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import numpy as np
from foxglove import messages as fg

from drivers.kinematics import quat_gravity_yaw
from drivers.robot import ROBOT, RobotDescription
from perception.depth import DepthTransform
from perception.height_scan import HeightScanGrid

WORLD, BASE, BASE_YAW = "world", "base_link", "base_yaw"
CAMERA_FRAME, LIDAR_FRAME = "depth_camera", "lidar"

TOPIC_TF = "/tf"
TOPIC_JOINTS = "/joint_states"
TOPIC_BASE = "/base_pose"
TOPIC_GOAL = "/goal"
TOPIC_SCAN = "/height_scan"
TOPIC_DEPTH = "/depth"
TOPIC_STATE = "/runtime/state"
TOPIC_TIMINGS = "/runtime/timings"
TOPIC_LOG = "/runtime/log"

STATE_SCHEMA = {
    "title": "guidewalk.RuntimeState",
    "type": "object",
    "properties": {"state": {"type": "string", "description": "state machine mode"},
                   "faults": {"type": "array", "items": {"type": "string"}, "description": "newest fault"},
                   "goal_distance_m": {"type": ["number", "null"]}},
}
TIMINGS_SCHEMA = {
    "title": "guidewalk.TickTimings",
    "type": "object",
    "description": "one control tick's phases, ms",
    "properties": {k: {"type": ["number", "null"]} for k in ("lateness_ms", "observe_ms", "infer_ms", "send_ms")},
}
_FAULT_EVENTS = ("fault", "rejected")  # events shown as errors in the log panel; the rest as info


@dataclass(frozen=True)
class TopicSchema:
    """What an MCAP channel or a WebSocket channel needs to announce a topic."""

    name: str
    encoding: str  # schema encoding: "protobuf" | "jsonschema"
    data: bytes
    message_encoding: str  # "protobuf" | "json"


Message = tuple[str, TopicSchema, bytes]  # topic, schema, encoded payload


@lru_cache(maxsize=None)
def _proto_schema(cls: type) -> TopicSchema:
    s = cls.get_schema()
    return TopicSchema(s.name, s.encoding, bytes(s.data), "protobuf")


def _json_schema(schema: dict) -> TopicSchema:
    return TopicSchema(schema["title"], "jsonschema", json.dumps(schema).encode(), "json")


_STATE = _json_schema(STATE_SCHEMA)
_TIMINGS = _json_schema(TIMINGS_SCHEMA)


def _stamp(log_ns: int) -> fg.Timestamp:
    return fg.Timestamp(sec=log_ns // 1_000_000_000, nsec=log_ns % 1_000_000_000)


def _quat(w: float, x: float, y: float, z: float) -> fg.Quaternion:
    return fg.Quaternion(x=float(x), y=float(y), z=float(z), w=float(w))


@dataclass(frozen=True)
class _JointFrames:
    """The description's joint tree as arrays: the per-tick transforms are one vectorised step."""

    parents: tuple[str, ...]
    children: tuple[str, ...]
    origins: np.ndarray  # (n, 3)
    axes: np.ndarray  # (n, 3) unit
    fixed: tuple[tuple[str, str, tuple[float, ...], tuple[float, float, float, float]], ...]


@lru_cache(maxsize=4)
def _joint_frames(robot: RobotDescription) -> _JointFrames:
    from scipy.spatial.transform import Rotation

    fixed = []
    for frame, mount in ((CAMERA_FRAME, robot.depth_camera), (LIDAR_FRAME, robot.lidar_mount)):
        x, y, z, w = Rotation.from_euler("xyz", mount.rpy).as_quat()  # URDF rpy: extrinsic x, y, z
        fixed.append((mount.link, frame, tuple(mount.pos), (w, x, y, z)))
    return _JointFrames(tuple(j.parent for j in robot.joints), tuple(j.child for j in robot.joints),
                        np.array([j.origin for j in robot.joints], dtype=float),
                        np.array([j.axis_vector for j in robot.joints], dtype=float), tuple(fixed))


def joint_transforms(q: np.ndarray, robot: RobotDescription = ROBOT) -> list[tuple[str, str, np.ndarray, np.ndarray]]:
    """(parent, child, translation, wxyz rotation) of every joint at angles ``q`` (robot order)."""
    jf = _joint_frames(robot)
    half = 0.5 * np.asarray(q, dtype=float)[: len(jf.children)]
    quats = np.concatenate([np.cos(half)[:, None], np.sin(half)[:, None] * jf.axes], axis=1)
    out = [(p, c, jf.origins[i], quats[i]) for i, (p, c) in enumerate(zip(jf.parents, jf.children))]
    out += [(p, c, np.asarray(t), np.asarray(r)) for p, c, t, r in jf.fixed]
    return out


def _transform(ts: fg.Timestamp, parent: str, child: str, t, r) -> fg.FrameTransform:
    return fg.FrameTransform(timestamp=ts, parent_frame_id=parent, child_frame_id=child,
                             translation=fg.Vector3(x=float(t[0]), y=float(t[1]), z=float(t[2])),
                             rotation=_quat(*r))


def _finite(values: Any, n: int) -> np.ndarray | None:
    """``values`` as n floats when it holds n finite numbers, else None (a recording may hold nulls)."""
    if values is None:
        return None
    try:
        a = np.asarray(values, dtype=float).ravel()
    except (TypeError, ValueError):
        return None
    return a if a.size == n and np.isfinite(a).all() else None


def _pose(ts: fg.Timestamp, frame: str, xyz, wxyz) -> fg.PoseInFrame:
    return fg.PoseInFrame(timestamp=ts, frame_id=frame, pose=fg.Pose(
        position=fg.Vector3(x=float(xyz[0]), y=float(xyz[1]), z=float(xyz[2])), orientation=_quat(*wxyz)))


def _yaw_quat(yaw: float) -> tuple[float, float, float, float]:
    return math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)


def height_grid(ts: fg.Timestamp, encoded: np.ndarray, base_z: float, grid: HeightScanGrid) -> fg.Grid:
    """The encoded 17x11 scan as terrain height (m, world z) on a grid in the base_yaw frame, at world z 0.

    Clipped cells (terrain more than ``offset + clip/scale`` below the base or ``clip/scale - offset``
    above it) read NaN, so the view never shows a clip limit as terrain.
    """
    enc = np.asarray(encoded, dtype=np.float32).reshape(grid.nx, grid.ny)
    h = (base_z - grid.offset - enc / grid.scale).astype(np.float32)
    h[np.abs(enc) >= grid.clip * grid.scale - 1e-6] = np.nan
    dx = (grid.x_max - grid.x_min) / (grid.nx - 1)
    dy = (grid.y_max - grid.y_min) / (grid.ny - 1)
    cells = np.ascontiguousarray(h.T)  # Foxglove rows run along the grid's y, cells along its x
    corner = (grid.x_min - dx / 2, grid.y_min - dy / 2, -base_z)  # the frame is at the base: the grid on the ground
    return fg.Grid(timestamp=ts, frame_id=BASE_YAW, pose=fg.Pose(
        position=fg.Vector3(x=corner[0], y=corner[1], z=corner[2]), orientation=_quat(1, 0, 0, 0)),
        column_count=grid.nx, cell_size=fg.Vector2(x=dx, y=dy), row_stride=4 * grid.nx, cell_stride=4,
        fields=[fg.PackedElementField(name="height", offset=0, type=fg.PackedElementFieldNumericType.Float32)],
        data=cells.tobytes())


def depth_image(ts: fg.Timestamp, depth: np.ndarray, transform: DepthTransform = DepthTransform()) -> fg.RawImage:
    """The policy's depth input as a 32FC1 image in metres (its normalisation undone)."""
    obs = np.asarray(depth, dtype=np.float32).reshape(np.shape(depth)[-2:])
    img = np.ascontiguousarray(transform.to_metres(obs), dtype=np.float32)
    return fg.RawImage(timestamp=ts, frame_id=CAMERA_FRAME, width=img.shape[1], height=img.shape[0],
                       encoding="32FC1", step=4 * img.shape[1], data=img.tobytes())


def tick_messages(tick: dict, log_ns: int, perception: dict | None = None,
                  robot: RobotDescription = ROBOT, grid: HeightScanGrid = HeightScanGrid()) -> list[Message]:
    """The Foxglove messages of one recorded tick (the recorder's JSON-ready snapshot).

    ``perception`` holds the policy's ``height_scan`` and ``depth`` arrays of the tick, when the
    recorder passes them on. Missing or non-finite fields leave their topic out of this tick.
    """
    ts = _stamp(log_ns)
    out: list[Message] = []
    base = _finite(tick.get("base"), 7)  # x y z, then the wxyz quaternion
    if base is not None:
        out.append((TOPIC_BASE, _proto_schema(fg.PoseInFrame), _pose(ts, WORLD, base[:3], base[3:]).encode()))
    q = _finite(tick.get("q"), robot.num_joints)
    transforms = []
    if base is not None:
        transforms.append(_transform(ts, WORLD, BASE, base[:3], base[3:]))
        _, yaw = quat_gravity_yaw(base[3:])
        transforms.append(_transform(ts, WORLD, BASE_YAW, base[:3], _yaw_quat(yaw)))
    if q is not None:
        transforms += [_transform(ts, p, c, t, r) for p, c, t, r in joint_transforms(q, robot)]
        joints = [fg.JointState(name=n, position=float(a)) for n, a in zip(robot.joint_names, q)]
        out.append((TOPIC_JOINTS, _proto_schema(fg.JointStates), fg.JointStates(timestamp=ts, joints=joints).encode()))
    if transforms:
        out.append((TOPIC_TF, _proto_schema(fg.FrameTransforms), fg.FrameTransforms(transforms=transforms).encode()))
    goal = _finite(tick.get("goal"), 3)  # x y yaw in the world frame
    if goal is not None:
        z = float(base[2]) if base is not None else 0.0
        out.append((TOPIC_GOAL, _proto_schema(fg.PoseInFrame),
                    _pose(ts, WORLD, (goal[0], goal[1], z), _yaw_quat(float(goal[2]))).encode()))
    faults = [str(f) for f in tick.get("faults") or []]
    state = {"state": str(tick.get("state", "")), "faults": faults, "goal_distance_m": tick.get("goal_distance")}
    out.append((TOPIC_STATE, _STATE, json.dumps(state).encode()))
    timings = {k: tick.get(k) for k in TIMINGS_SCHEMA["properties"]}
    out.append((TOPIC_TIMINGS, _TIMINGS, json.dumps(timings).encode()))
    if perception:
        scan = _finite(perception.get("height_scan"), grid.n_points)
        if scan is not None and base is not None:
            out.append((TOPIC_SCAN, _proto_schema(fg.Grid), height_grid(ts, scan, float(base[2]), grid).encode()))
        depth = perception.get("depth")
        if depth is not None and np.ndim(depth) >= 2:
            out.append((TOPIC_DEPTH, _proto_schema(fg.RawImage), depth_image(ts, depth).encode()))
    return out


def event_messages(event: dict, log_ns: int) -> list[Message]:
    """A runtime event (state change, fault, teleop request) as one Foxglove log line."""
    kind = str(event.get("kind", "event"))
    level = fg.LogLevel.Error if kind in _FAULT_EVENTS else fg.LogLevel.Info
    detail = {k: v for k, v in event.items() if k not in ("kind", "t")}
    text = f"{kind}: {json.dumps(detail, default=str, separators=(', ', ': '))}" if detail else kind
    msg = fg.Log(timestamp=_stamp(log_ns), level=level, message=text, name="guidewalk-run")
    return [(TOPIC_LOG, _proto_schema(fg.Log), msg.encode())]


def topic_table() -> dict[str, TopicSchema]:
    """Every topic the view publishes and its schema (the layout and the tests read this)."""
    return {TOPIC_TF: _proto_schema(fg.FrameTransforms), TOPIC_JOINTS: _proto_schema(fg.JointStates),
            TOPIC_BASE: _proto_schema(fg.PoseInFrame), TOPIC_GOAL: _proto_schema(fg.PoseInFrame),
            TOPIC_SCAN: _proto_schema(fg.Grid), TOPIC_DEPTH: _proto_schema(fg.RawImage),
            TOPIC_STATE: _STATE, TOPIC_TIMINGS: _TIMINGS, TOPIC_LOG: _proto_schema(fg.Log)}
