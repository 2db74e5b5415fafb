"""Versioned binary wire formats between the runtime, the emulator and teleop (one definition).

Every message = 24-byte header + payload, little-endian::

    off size field
      0    2 magic      0x4B47 ("GK")
      2    1 version    WIRE_VERSION
      3    1 type       MsgType
      4    4 seq        u32, per publisher, +1 per message
      8    8 stamp_ns   u64, sender's time.monotonic_ns() when the content was valid (same host:
                        CLOCK_MONOTONIC is shared by processes, so stamps compare across them)
     16    4 length     u32, payload bytes
     20    4 reserved   0

Payloads (float32 unless stated; n = joint count, always the robot's 28 in robot order):
- JOINT_CMD    u8 n, 3 pad, then q[n], qd[n], kp[n], kd[n], tau_ff[n]
- JOINT_STATE  u8 n, u8 flags (bit0 motors damping: command timeout; bit1 the applied command damps
               every joint, kp = 0), 2 pad, u32 applied_cmd_seq,
               u64 applied_cmd_stamp_ns, u64 applied_at_ns, then q[n], qd[n], tau[n]
- IMU          gyro[3] rad/s (body), acc[3] m/s^2 (specific force, body), quat[4] (w, x, y, z)
- GROUND_TRUTH f64: sim_time, pos[3], quat[4] (w, x, y, z), linvel_world[3], angvel_body[3]
- DEPTH        u16 width, u16 height, f32 metres per unit, then u16 depth[height*width] row-major
               (0 = no return)
- JSON kinds   (CONTROL_REQ/REP, TELEOP_REQ/REP, STATUS): UTF-8 JSON object; schema checked by the
               receiver of each kind (low-rate, variable content)

Decoding is strict: magic, version, type, exact lengths, finiteness and value ranges are checked;
any violation raises ``WireError`` with a short reason. ``Decoder`` wraps that for receive loops:
it counts rejects per reason, logs each reason once, and returns None, so no loop ever dies on a
bad message.
"""
from __future__ import annotations

import json
import logging
import math
import struct
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from enum import IntEnum
from typing import Any, ClassVar

import numpy as np

from drivers.robot import NUM_JOINTS

log = logging.getLogger(__name__)

MAGIC = 0x4B47
WIRE_VERSION = 1
_HEADER = struct.Struct("<HBBIQII")
HEADER_SIZE = _HEADER.size  # 24
MAX_PAYLOAD = 8 * 1024 * 1024

# Plausibility bounds: far outside anything the robot does, tight enough to catch garbage.
MAX_ABS_Q = 4.0 * np.pi
MAX_ABS_QD = 100.0
MAX_KP = 5000.0
MAX_KD = 500.0
MAX_ABS_TAU = 1000.0


class MsgType(IntEnum):
    JOINT_CMD = 1
    JOINT_STATE = 2
    IMU = 3
    GROUND_TRUTH = 4
    DEPTH = 5
    POSE = 6
    HEIGHT_SCAN = 7
    CONTROL_REQ = 10
    CONTROL_REP = 11
    TELEOP_REQ = 12
    TELEOP_REP = 13
    STATUS = 14


class WireError(ValueError):
    def __init__(self, reason: str, detail: str = ""):
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason


def _check(arr: np.ndarray, bound: float, what: str, lo: float | None = None) -> None:
    if not np.all(np.isfinite(arr)):
        raise WireError("non_finite", what)
    low = -bound if lo is None else lo
    if np.any(arr < low) or np.any(arr > bound):
        raise WireError("out_of_range", f"{what} outside [{low}, {bound}]")


@dataclass
class Header:
    type: MsgType
    seq: int
    stamp_ns: int


def encode_frame(msg_type: MsgType, seq: int, stamp_ns: int, payload: bytes) -> bytes:
    return _HEADER.pack(MAGIC, WIRE_VERSION, int(msg_type), seq & 0xFFFFFFFF, stamp_ns, len(payload), 0) + payload


def decode_header(buf: bytes | memoryview) -> tuple[Header, memoryview]:
    mv = memoryview(buf)
    if len(mv) < HEADER_SIZE:
        raise WireError("short", f"{len(mv)} bytes < header {HEADER_SIZE}")
    magic, version, mtype, seq, stamp, length, _ = _HEADER.unpack_from(mv)
    if magic != MAGIC:
        raise WireError("bad_magic", hex(magic))
    if version != WIRE_VERSION:
        raise WireError("bad_version", f"{version} != {WIRE_VERSION}")
    try:
        t = MsgType(mtype)
    except ValueError:
        raise WireError("bad_type", str(mtype)) from None
    if length != len(mv) - HEADER_SIZE or length > MAX_PAYLOAD:
        raise WireError("bad_length", f"header says {length}, payload is {len(mv) - HEADER_SIZE}")
    return Header(t, seq, stamp), mv[HEADER_SIZE:]


def _floats(mv: memoryview, offset: int, count: int) -> np.ndarray:
    """float32 fields as float64. A signalling NaN on the wire (a flipped bit) raises the FPU's invalid
    flag in the cast: it becomes a quiet NaN, which the message's own checks then judge, so no warning."""
    with np.errstate(invalid="ignore"):
        return np.frombuffer(mv, dtype="<f4", count=count, offset=offset).astype(np.float64)


@dataclass
class JointCmdMsg:
    TYPE: ClassVar[MsgType] = MsgType.JOINT_CMD
    q: np.ndarray
    qd: np.ndarray
    kp: np.ndarray
    kd: np.ndarray
    tau_ff: np.ndarray

    def payload(self) -> bytes:
        n = len(self.q)
        return struct.pack("<B3x", n) + np.concatenate(
            [self.q, self.qd, self.kp, self.kd, self.tau_ff]).astype("<f4").tobytes()

    @classmethod
    def parse(cls, mv: memoryview) -> "JointCmdMsg":
        n = NUM_JOINTS
        if len(mv) != 4 + 5 * 4 * n:
            raise WireError("bad_length", f"JOINT_CMD payload {len(mv)} != {4 + 20 * n}")
        if mv[0] != n:
            raise WireError("joint_count", f"{mv[0]} != {n}")
        a = _floats(mv, 4, 5 * n).reshape(5, n)
        _check(a[0], MAX_ABS_Q, "q")
        _check(a[1], MAX_ABS_QD, "qd")
        _check(a[2], MAX_KP, "kp", lo=0.0)
        _check(a[3], MAX_KD, "kd", lo=0.0)
        _check(a[4], MAX_ABS_TAU, "tau_ff")
        return cls(*a)


@dataclass
class JointStateMsg:
    TYPE: ClassVar[MsgType] = MsgType.JOINT_STATE
    q: np.ndarray
    qd: np.ndarray
    tau: np.ndarray
    damping: bool = False
    applied_cmd_seq: int = 0
    applied_cmd_stamp_ns: int = 0
    applied_at_ns: int = 0
    commanded_damping: bool = False  # the applied command has kp = 0 on every joint
    _FIXED: ClassVar[struct.Struct] = struct.Struct("<BB2xIQQ")

    def payload(self) -> bytes:
        flags = int(self.damping) | (int(self.commanded_damping) << 1)
        return self._FIXED.pack(len(self.q), flags, self.applied_cmd_seq & 0xFFFFFFFF,
                                self.applied_cmd_stamp_ns, self.applied_at_ns) + \
            np.concatenate([self.q, self.qd, self.tau]).astype("<f4").tobytes()

    @classmethod
    def parse(cls, mv: memoryview) -> "JointStateMsg":
        n = NUM_JOINTS
        if len(mv) != cls._FIXED.size + 12 * n:
            raise WireError("bad_length", f"JOINT_STATE payload {len(mv)} != {cls._FIXED.size + 12 * n}")
        count, flags, seq, cstamp, applied = cls._FIXED.unpack_from(mv)
        if count != n:
            raise WireError("joint_count", f"{count} != {n}")
        if flags & ~0x03:
            raise WireError("bad_flags", hex(flags))
        a = _floats(mv, cls._FIXED.size, 3 * n).reshape(3, n)
        _check(a[0], MAX_ABS_Q, "q")
        _check(a[1], MAX_ABS_QD, "qd")
        _check(a[2], MAX_ABS_TAU, "tau")
        return cls(a[0], a[1], a[2], bool(flags & 1), seq, cstamp, applied, bool(flags & 2))


@dataclass
class ImuMsg:
    TYPE: ClassVar[MsgType] = MsgType.IMU
    gyro: np.ndarray
    acc: np.ndarray
    quat: np.ndarray

    def payload(self) -> bytes:
        return np.concatenate([self.gyro, self.acc, self.quat]).astype("<f4").tobytes()

    @classmethod
    def parse(cls, mv: memoryview) -> "ImuMsg":
        if len(mv) != 40:
            raise WireError("bad_length", f"IMU payload {len(mv)} != 40")
        a = _floats(mv, 0, 10)
        _check(a[:3], 50.0, "gyro")
        _check(a[3:6], 50.0 * 9.81, "acc")
        _check(a[6:], 1.0 + 1e-3, "quat")
        if abs(np.linalg.norm(a[6:]) - 1.0) > 1e-2:
            raise WireError("out_of_range", "quat is not unit")
        return cls(a[:3], a[3:6], a[6:])


@dataclass
class GroundTruthMsg:
    TYPE: ClassVar[MsgType] = MsgType.GROUND_TRUTH
    sim_time: float
    pos: np.ndarray
    quat: np.ndarray
    linvel: np.ndarray
    angvel: np.ndarray

    def payload(self) -> bytes:
        return np.concatenate([[self.sim_time], self.pos, self.quat, self.linvel, self.angvel]).astype("<f8").tobytes()

    @classmethod
    def parse(cls, mv: memoryview) -> "GroundTruthMsg":
        if len(mv) != 14 * 8:
            raise WireError("bad_length", f"GROUND_TRUTH payload {len(mv)} != 112")
        a = np.frombuffer(mv, dtype="<f8", count=14)
        _check(a, 1e9, "ground truth")
        return cls(float(a[0]), a[1:4].copy(), a[4:8].copy(), a[8:11].copy(), a[11:14].copy())


@dataclass
class DepthMsg:
    TYPE: ClassVar[MsgType] = MsgType.DEPTH
    depth_m: np.ndarray  # (H, W) float32 metres, 0 = no return
    scale: float = 0.001

    def payload(self) -> bytes:
        h, w = self.depth_m.shape
        units = np.clip(np.nan_to_num(self.depth_m / self.scale, nan=0.0, posinf=0.0), 0, 65535).astype("<u2")
        return struct.pack("<HHf", w, h, self.scale) + units.tobytes()

    @classmethod
    def parse(cls, mv: memoryview) -> "DepthMsg":
        if len(mv) < 8:
            raise WireError("bad_length", "DEPTH payload shorter than its 8-byte preamble")
        w, h, scale = struct.unpack_from("<HHf", mv)
        if not (0 < w <= 4096 and 0 < h <= 4096) or len(mv) != 8 + 2 * w * h:
            raise WireError("bad_length", f"DEPTH {w}x{h} does not match {len(mv)} bytes")
        if not (np.isfinite(scale) and 1e-5 <= scale <= 0.1):
            raise WireError("out_of_range", f"depth scale {scale}")
        units = np.frombuffer(mv, dtype="<u2", count=w * h, offset=8).reshape(h, w)
        return cls(units.astype(np.float32) * np.float32(scale), scale)


MAX_ABS_POSITION = 1e6  # m: anything farther is a corrupt odometry frame
MAX_SCAN_POINTS = 4096


@dataclass
class PoseMsg:
    """Odometry pose of the base in the odometry frame (header stamp: the pose's host monotonic time)."""

    TYPE: ClassVar[MsgType] = MsgType.POSE
    pos: np.ndarray
    quat: np.ndarray  # w, x, y, z

    def payload(self) -> bytes:
        return np.concatenate([self.pos, self.quat]).astype("<f8").tobytes()

    @classmethod
    def parse(cls, mv: memoryview) -> "PoseMsg":
        if len(mv) != 7 * 8:
            raise WireError("bad_length", f"POSE payload {len(mv)} != 56")
        a = np.frombuffer(mv, dtype="<f8", count=7)
        _check(a, MAX_ABS_POSITION, "pose")
        if abs(np.linalg.norm(a[3:]) - 1.0) > 1e-2:
            raise WireError("out_of_range", "quat is not unit")
        return cls(a[:3].copy(), a[3:].copy())


@dataclass
class HeightScanMsg:
    """The encoded height scan (contract order; NaN = unknown cell) sampled at ``base_pos``/``base_yaw``."""

    TYPE: ClassVar[MsgType] = MsgType.HEIGHT_SCAN
    base_pos: np.ndarray
    base_yaw: float
    scan: np.ndarray

    def payload(self) -> bytes:
        head = struct.pack("<I", len(self.scan)) + np.concatenate([self.base_pos, [self.base_yaw]]).astype("<f8").tobytes()
        return head + np.asarray(self.scan, dtype="<f4").tobytes()

    @classmethod
    def parse(cls, mv: memoryview) -> "HeightScanMsg":
        if len(mv) < 36:
            raise WireError("bad_length", "HEIGHT_SCAN payload shorter than its 36-byte preamble")
        (n,) = struct.unpack_from("<I", mv)
        if not 0 < n <= MAX_SCAN_POINTS or len(mv) != 36 + 4 * n:
            raise WireError("bad_length", f"HEIGHT_SCAN of {n} points does not match {len(mv)} bytes")
        pose = np.frombuffer(mv, dtype="<f8", count=4, offset=4)
        _check(pose, MAX_ABS_POSITION, "height-scan pose")
        scan = np.frombuffer(mv, dtype="<f4", count=n, offset=36)
        if np.isinf(scan).any():
            raise WireError("non_finite", "height scan has an infinite value (unknown cells are NaN)")
        return cls(pose[:3].copy(), float(pose[3]), scan.astype(np.float32))


def json_safe(value: Any) -> Any:
    """A JSON-ready copy of a health/status tree: numpy scalars and arrays to lists, non-finite floats
    (which JSON cannot carry, and ``JsonMsg`` refuses) to null, other objects to their ``str``."""
    if value is None or isinstance(value, (bool, int, str)):
        return value
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, np.generic):
        return json_safe(value.item())
    if isinstance(value, np.ndarray):
        return json_safe(value.tolist())
    if isinstance(value, dict):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple, set, frozenset)):
        return [json_safe(v) for v in value]
    return str(value)


# JSON payload bounds, checked before (size) and right after (depth, members) parsing: an operator's
# request is a flat object of a few fields, so anything larger or nested is refused, never walked far.
MAX_JSON_BYTES = {MsgType.TELEOP_REQ: 4096}  # per kind; other JSON kinds: MAX_JSON_BYTES_DEFAULT
MAX_JSON_BYTES_DEFAULT = 256 * 1024
MAX_JSON_DEPTH = {MsgType.TELEOP_REQ: 2}
MAX_JSON_DEPTH_DEFAULT = 16
MAX_JSON_MEMBERS = {MsgType.TELEOP_REQ: 32}  # keys and list items, all levels together
MAX_JSON_MEMBERS_DEFAULT = 100_000


def _json_shape(value: Any) -> tuple[int, int]:
    """(depth, members) of a parsed JSON value, walked without recursion; containers count a level each."""
    deepest = members = 0
    stack = [(value, 1)]
    while stack:
        v, depth = stack.pop()
        items = v.values() if isinstance(v, dict) else v if isinstance(v, list) else None
        if items is None:
            continue
        deepest = max(deepest, depth)
        for item in items:
            members += 1
            stack.append((item, depth + 1))
    return deepest, members


@dataclass
class JsonMsg:
    """A JSON object payload for the low-rate request/reply and status kinds."""

    type: MsgType
    body: dict[str, Any]

    def payload(self) -> bytes:
        return json.dumps(self.body, separators=(",", ":"), allow_nan=False).encode()

    @classmethod
    def parse_as(cls, msg_type: MsgType, mv: memoryview) -> "JsonMsg":
        cap = MAX_JSON_BYTES.get(msg_type, MAX_JSON_BYTES_DEFAULT)
        if len(mv) > cap:
            raise WireError("too_large", f"{msg_type.name} payload of {len(mv)} bytes (max {cap})")
        try:
            body = json.loads(bytes(mv).decode("utf-8"), parse_constant=_reject_constant)
        except RecursionError:  # nesting deeper than the interpreter's stack: refused, never a dead thread
            raise WireError("too_deep", f"{msg_type.name} JSON nested beyond the interpreter's limit") from None
        except (UnicodeDecodeError, json.JSONDecodeError, ValueError) as e:
            raise WireError("bad_json", str(e)[:80]) from None
        if not isinstance(body, dict):
            raise WireError("bad_json", "payload is not a JSON object")
        depth, members = _json_shape(body)
        max_depth = MAX_JSON_DEPTH.get(msg_type, MAX_JSON_DEPTH_DEFAULT)
        max_members = MAX_JSON_MEMBERS.get(msg_type, MAX_JSON_MEMBERS_DEFAULT)
        if depth > max_depth:
            raise WireError("too_deep", f"{msg_type.name} JSON nested {depth} levels (max {max_depth})")
        if members > max_members:
            raise WireError("too_many_members", f"{msg_type.name} JSON with {members} members (max {max_members})")
        return cls(msg_type, body)


def _reject_constant(name: str) -> None:
    raise ValueError(f"{name} is not allowed")


_BINARY = {c.TYPE: c for c in (JointCmdMsg, JointStateMsg, ImuMsg, GroundTruthMsg, DepthMsg, PoseMsg, HeightScanMsg)}
JSON_TYPES = (MsgType.CONTROL_REQ, MsgType.CONTROL_REP, MsgType.TELEOP_REQ, MsgType.TELEOP_REP, MsgType.STATUS)
Message = JointCmdMsg | JointStateMsg | ImuMsg | GroundTruthMsg | DepthMsg | PoseMsg | HeightScanMsg | JsonMsg


def encode(msg: Message, seq: int, stamp_ns: int | None = None) -> bytes:
    msg_type = msg.type if isinstance(msg, JsonMsg) else msg.TYPE
    return encode_frame(msg_type, seq, time.monotonic_ns() if stamp_ns is None else stamp_ns, msg.payload())


def decode(buf: bytes | memoryview, expect: MsgType | None = None) -> tuple[Header, Message]:
    """Strictly decode one message; raise ``WireError`` on anything malformed."""
    header, body = decode_header(buf)
    if expect is not None and header.type != expect:
        raise WireError("unexpected_type", f"{header.type.name} where {expect.name} was expected")
    if header.type in JSON_TYPES:
        return header, JsonMsg.parse_as(header.type, body)
    return header, _BINARY[header.type].parse(body)


@dataclass
class Decoder:
    """Receive-loop wrapper: counts rejects per reason, logs each reason once, never raises."""

    name: str
    expect: MsgType | None = None
    accepted: int = 0
    rejected: Counter = field(default_factory=Counter)
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def __call__(self, buf: bytes | memoryview) -> tuple[Header, Message] | None:
        try:
            out = decode(buf, self.expect)
        except WireError as e:
            with self._lock:
                first = e.reason not in self.rejected
                self.rejected[e.reason] += 1
            if first:
                log.warning("%s: dropped a bad message (%s); further ones with this reason are only counted",
                            self.name, e)
            return None
        with self._lock:
            self.accepted += 1
        return out


class Sequencer:
    """Per-publisher sequence numbers (thread-safe)."""

    def __init__(self) -> None:
        self._n = 0
        self._lock = threading.Lock()

    def next(self) -> int:
        with self._lock:
            self._n = (self._n + 1) & 0xFFFFFFFF
            return self._n
