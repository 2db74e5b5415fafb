"""The Leju hardware node's DDS types and topics, written from the documented layout
(``leju_sdk.md`` §1, docs/references.md): module ``leju::msgs``, every struct ``@final`` and keyless,
member names, order and types exactly as the vendor's, samples XCDR1 little endian.

The vendor ships no IDL; these classes are the IDL (cyclonedds' Python IDL dataclasses), so a name,
an order or a type changed here breaks compatibility with the robot: ``tests/drivers/test_leju_messages.py``
byte-checks the serialised layout by hand.

``guidewalk::msgs::Heartbeat`` is ours: the runtime's liveness beside its commands, for ``guidewalk-guard``.
"""
# no ``from __future__ import annotations``: cyclonedds resolves the member types at run time
import enum
import sys
import time
from dataclasses import dataclass

from cyclonedds.idl import IdlStruct
from cyclonedds.idl._support import Endianness
from cyclonedds.idl.annotations import final
from cyclonedds.idl.types import array, float32, float64, int32, sequence, uint8, uint32
from cyclonedds.qos import Policy, Qos
from cyclonedds.util import duration

from drivers.leju.fast_cdr import CdrWriter

TOPIC_JOINT_CMD = "/rt/joint_cmd"
TOPIC_JOINT_STATE = "/rt/joint_state"
TOPIC_IMU = "/rt/imu_state"
TOPIC_JOY = "/rt/joy"
TOPIC_HARDWARE_STATE = "/rt/hardware/state"
TOPIC_HARDWARE_STOP = "/rt/hardware/stop"
TOPIC_HEARTBEAT = "/rt/guidewalk/heartbeat"  # ours, not the vendor's

JOINT_CMD_BYTES_28 = 1204  # a 28-joint JointCmd, encapsulation included (leju_sdk.md §1)


class Mode(enum.IntEnum):
    """Per-joint control mode codes (``modes`` of JointCmd)."""

    CST = 0  # torque
    CSV = 1  # velocity (undocumented beyond the enum)
    CSP = 2  # position: the drive's PD, tau = kp (q - q_meas) + kd (v - v_meas) + tau_ff, clamped


class HardwareState(enum.Enum):
    """``/rt/hardware/state`` strings; the node boots initializing -> (move to zero) -> ready_ok."""

    UNKNOWN = "unknown"
    STOPPED = "stopped"
    ERROR = "error"
    INITIALIZING = "initializing"
    READY_OK = "ready_ok"


def fast_xcdr1(cls):
    """Give ``cls`` a ``serialize`` that packs by its ``_pack`` (``drivers.leju.fast_cdr``) for the default
    encoding (XCDR1, little endian) and by cyclonedds' generic serialiser for any other. A decorator, not
    a base class: cyclonedds' type builder would take a base class for IDL inheritance."""

    def serialize(self, buffer=None, endianness=None, use_version_2=None) -> bytes:
        little = endianness == Endianness.Little or (endianness is None and sys.byteorder == "little")
        if buffer is None and not use_version_2 and little:
            return self._pack()
        return IdlStruct.serialize(self, buffer=buffer, endianness=endianness, use_version_2=use_version_2)

    cls.serialize = serialize
    return cls


@fast_xcdr1
@final
@dataclass
class JointCmd(IdlStruct, typename="leju::msgs::JointCmd"):
    header_sec: int32
    header_nanosec: uint32
    q: sequence[float64]
    v: sequence[float64]
    tau: sequence[float64]
    kp: sequence[float64]
    kd: sequence[float64]
    modes: sequence[uint8]

    def _pack(self) -> bytes:
        w = CdrWriter().header(self.header_sec, self.header_nanosec)
        return w.doubles(self.q).doubles(self.v).doubles(self.tau).doubles(self.kp).doubles(self.kd).octets(self.modes).done()


@fast_xcdr1
@final
@dataclass
class JointState(IdlStruct, typename="leju::msgs::JointState"):
    header_sec: int32
    header_nanosec: uint32
    q: sequence[float64]
    v: sequence[float64]
    vd: sequence[float64]
    tau: sequence[float64]

    def _pack(self) -> bytes:
        w = CdrWriter().header(self.header_sec, self.header_nanosec)
        return w.doubles(self.q).doubles(self.v).doubles(self.vd).doubles(self.tau).done()


@fast_xcdr1
@final
@dataclass
class ImuData(IdlStruct, typename="leju::msgs::ImuData"):
    header_sec: int32
    header_nanosec: uint32
    gyro: array[float64, 3]  # rad/s, body frame
    acc: array[float64, 3]  # m/s², gravity included (specific force)
    free_acc: array[float64, 3]  # acc with gravity removed
    quat: array[float64, 4]  # w, x, y, z: body orientation in the world frame

    def _pack(self) -> bytes:
        if not (len(self.gyro) == len(self.acc) == len(self.free_acc) == 3 and len(self.quat) == 4):
            raise ValueError("ImuData arrays must have 3, 3, 3 and 4 entries")
        w = CdrWriter().header(self.header_sec, self.header_nanosec)
        return w.doubles([*self.gyro, *self.acc, *self.free_acc, *self.quat], count=False).done()


@final
@dataclass
class Joy(IdlStruct, typename="leju::msgs::Joy"):
    header_sec: int32
    header_nanosec: uint32
    axes: sequence[float32]
    buttons: sequence[int32]


@fast_xcdr1
@final
@dataclass
class StringData(IdlStruct, typename="leju::msgs::StringData"):
    header_sec: int32
    header_nanosec: uint32
    data: str

    def _pack(self) -> bytes:
        return CdrWriter().header(self.header_sec, self.header_nanosec).string(self.data).done()


@fast_xcdr1
@final
@dataclass
class Heartbeat(IdlStruct, typename="guidewalk::msgs::Heartbeat"):
    """The runtime's tick, one per control period: ``healthy`` is False while it damps for a fault."""

    header_sec: int32
    header_nanosec: uint32
    seq: uint32
    state: str
    healthy: bool

    def _pack(self) -> bytes:
        w = CdrWriter().header(self.header_sec, self.header_nanosec).u32(self.seq).string(self.state)
        return w.boolean(self.healthy).done()


def header_now() -> tuple[int, int]:
    """(sec, nanosec) of Unix wall-clock time, as the hardware node stamps."""
    ns = time.time_ns()
    return ns // 1_000_000_000, ns % 1_000_000_000


def header_ns(sample) -> int:
    """A sample's header stamp in Unix nanoseconds."""
    return int(sample.header_sec) * 1_000_000_000 + int(sample.header_nanosec)


_BOTH_REPRESENTATIONS = Policy.DataRepresentation(use_cdrv0_representation=True, use_xcdrv2_representation=True)


def sensor_writer_qos() -> Qos:
    """The node's 1 kHz sensor writers: best effort, latest only (leju_sdk.md §1 QoS)."""
    return Qos(Policy.Reliability.BestEffort, Policy.History.KeepLast(1), Policy.Durability.Volatile,
               _BOTH_REPRESENTATIONS)


def reliable_writer_qos() -> Qos:
    """The default (reliable) writers: joint_cmd, joy, hardware state and stop."""
    return Qos(Policy.Reliability.Reliable(duration(milliseconds=100)), Policy.History.KeepLast(1),
               Policy.Durability.Volatile, _BOTH_REPRESENTATIONS)


def reader_qos(ignore_local: bool = False) -> Qos:
    """Every reader: best effort, latest only; ``ignore_local`` hides this participant's own writers."""
    policies = [Policy.Reliability.BestEffort, Policy.History.KeepLast(1), Policy.Durability.Volatile,
                _BOTH_REPRESENTATIONS]
    if ignore_local:
        policies.append(Policy.IgnoreLocal.Participant)
    return Qos(*policies)
