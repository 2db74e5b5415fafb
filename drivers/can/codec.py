"""Motorevo ("ruiwo") MIT-style CAN frames of the Kuavo arm and head motors (kuavo.md §7).

Command (host -> motor, standard id = motor id, DLC 8):
    B0-1 position[15:0] (hi, lo), B2 vel[11:4], B3 vel[3:0]<<4 | kp[11:8], B4 kp[7:0],
    B5 kd[11:4], B6 kd[3:0]<<4 | torque[11:8], B7 torque[7:0].
Feedback (motor -> host, one per command, DLC 8):
    B0 motor id, B1-2 position, B3 + B4[7:4] velocity, B4[3:0] + B5 torque, B6 temperature °C, B7 error.
Special frames: FF x7 then FC (enable), FD (rest: disable and clear fault), FE (set zero).

Values map linearly, ``u = round((x - min) / (max - min) * (2^bits - 1))``, after clipping to the
range. The ranges come from each joint's ``BusSlot.can_range`` in the robot description, never from
literals here. We round (error <= half a step) where MIT reference code truncates; the motor's
inverse map is the same either way.

Decoding is strict: anything that is not exactly a frame of the expected kind raises
``CanDecodeError`` with a short reason, so a bus thread can count it and carry on.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntEnum
from typing import Mapping, Sequence

import can
import numpy as np

from drivers.robot import CanRange, RobotDescription

POSITION_BITS = 16
FIELD_BITS = 12
FRAME_DLC = 8
SPECIAL_PREFIX = b"\xff" * 7
CAN_ERR_BUSOFF = 0x40  # SocketCAN error class bit (linux/can/error.h), as socketcand forwards it


def frame_wire_time_s(bitrate: float, data_bitrate: float | None = None) -> float:
    """Bus time of one 8-byte standard-id frame, with typical bit stuffing and the 3-bit gap.

    Classic CAN: 47 overhead + 64 data bits, a stuff bit every 5 of the 98 stuffable bits at worst
    (we take half of that, ~10), 3 interframe bits. CAN-FD with bit-rate switch (``data_bitrate``
    set): 30 bits at the nominal rate (arbitration, ACK, EOF, gap) and 96 in the data phase (ESI,
    DLC, data, stuff count, CRC-17 with its fixed stuff bits) plus ~9 dynamic stuff bits. One
    command and its reply cost twice this; 14 motors on one 1/2 Mbit/s CAN-FD bus need ~2.4 ms.
    """
    if bitrate <= 0 or (data_bitrate is not None and data_bitrate <= 0):
        raise ValueError("bit rates must be positive")
    if data_bitrate is None:
        return (47 + 8 * FRAME_DLC + 10 + 3) / bitrate
    return 30 / bitrate + (96 + 9) / data_bitrate


class CanDecodeError(ValueError):
    """A frame that does not decode; ``reason`` is a short stable tag for counters and logs."""

    def __init__(self, reason: str, detail: str = "") -> None:
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason


class SpecialCommand(IntEnum):
    ENABLE = 0xFC  # "enter motor"
    REST = 0xFD  # "enter rest": disable output and clear a clearable fault
    SET_ZERO = 0xFE


_SPECIAL_CODES = frozenset(int(s) for s in SpecialCommand)
_MIN_SPECIAL = min(_SPECIAL_CODES)


class MotorError(IntEnum):
    """Feedback byte 7 (Motorevo Driver User Guide v0.2.3 via LLD ``motor_def.h``)."""

    NONE = 0x00
    BUS_OVER_VOLTAGE = 0x01
    BUS_UNDER_VOLTAGE = 0x02
    ENCODER_ELECTRICAL_ANGLE = 0x03
    DRV_FAULT = 0x04
    BUS_OVER_CURRENT = 0x05
    PHASE_A_OVER_CURRENT = 0x06
    PHASE_B_OVER_CURRENT = 0x07
    PHASE_C_OVER_CURRENT = 0x08
    BOARD_OVER_TEMPERATURE = 0x09
    WINDING_OVER_TEMPERATURE = 0x0A
    ENCODER_FAULT = 0x0B
    CURRENT_SENSOR_FAULT = 0x0C
    ANGLE_OUT_OF_RANGE = 0x0D
    SPEED_OUT_OF_RANGE = 0x0E
    STALL = 0x0F
    CAN_TIMEOUT = 0x10
    SELF_TEST = 0x81  # first of the self-test failures, 0x81..0xFF

    @classmethod
    def of(cls, code: int) -> "MotorError | None":
        """The documented error a raw byte stands for; None for the undocumented 0x11..0x80."""
        if code >= cls.SELF_TEST:
            return cls.SELF_TEST
        try:
            return cls(code)
        except ValueError:
            return None

    @property
    def description(self) -> str:
        return _DESCRIPTIONS[self]

    @property
    def clearable(self) -> bool:
        """Whether rest (FD) then enable (FC) clears it; self-test failures need service."""
        return self is not MotorError.SELF_TEST


_DESCRIPTIONS = {
    MotorError.NONE: "no error",
    MotorError.BUS_OVER_VOLTAGE: "bus over-voltage",
    MotorError.BUS_UNDER_VOLTAGE: "bus under-voltage",
    MotorError.ENCODER_ELECTRICAL_ANGLE: "encoder electrical-angle fault",
    MotorError.DRV_FAULT: "gate-driver (DRV) fault",
    MotorError.BUS_OVER_CURRENT: "bus over-current",
    MotorError.PHASE_A_OVER_CURRENT: "phase A over-current",
    MotorError.PHASE_B_OVER_CURRENT: "phase B over-current",
    MotorError.PHASE_C_OVER_CURRENT: "phase C over-current",
    MotorError.BOARD_OVER_TEMPERATURE: "driver board over-temperature",
    MotorError.WINDING_OVER_TEMPERATURE: "motor winding over-temperature",
    MotorError.ENCODER_FAULT: "encoder fault",
    MotorError.CURRENT_SENSOR_FAULT: "current sensor fault",
    MotorError.ANGLE_OUT_OF_RANGE: "angle outside the communication range",
    MotorError.SPEED_OUT_OF_RANGE: "speed outside the communication range",
    MotorError.STALL: "stall",
    MotorError.CAN_TIMEOUT: "CAN command timeout",
    MotorError.SELF_TEST: "self-test failure (not clearable)",
}


def describe_error(code: int) -> str:
    err = MotorError.of(code)
    return f"0x{code:02X} {err.description}" if err is not None else f"0x{code:02X} undocumented error"


def error_clearable(code: int) -> bool:
    """Undocumented codes count as not clearable: nothing says rest/enable is safe for them."""
    err = MotorError.of(code)
    return err is not None and err.clearable


@dataclass(frozen=True)
class MotorCommand:
    """One force-position setpoint in SI units: tau = kp (position - q) + kd (velocity - qd) + torque."""

    position: float
    velocity: float
    kp: float
    kd: float
    torque: float


@dataclass(frozen=True)
class MotorFeedback:
    motor_id: int
    position: float
    velocity: float
    torque: float
    temperature: int  # °C
    error: int  # raw byte 7; see MotorError.of


@dataclass(frozen=True)
class EncodedFrame:
    arbitration_id: int
    data: bytes
    clipped: tuple[str, ...] = ()  # fields that were outside their range and were clipped

    def message(self, fd: bool = False) -> can.Message:
        return can.Message(arbitration_id=self.arbitration_id, data=self.data, is_extended_id=False,
                           is_fd=fd, bitrate_switch=fd)


def step(span: tuple[float, float], bits: int) -> float:
    """One quantisation step of a field."""
    return (span[1] - span[0]) / ((1 << bits) - 1)


def _check_motor_id(motor_id: int, ranges: Mapping[int, CanRange]) -> CanRange:
    if motor_id not in ranges:
        raise ValueError(f"motor id 0x{motor_id:02X} is not a CAN motor of this robot")
    return ranges[motor_id]


COMMAND_FIELDS = ("position", "velocity", "kp", "kd", "torque")
_COMMAND_BITS = (POSITION_BITS, FIELD_BITS, FIELD_BITS, FIELD_BITS, FIELD_BITS)


class CommandPacker:
    """Command frames for a fixed list of motors in one numpy pass: the bus thread's hot path."""

    def __init__(self, motor_ids: Sequence[int], ranges: Mapping[int, CanRange]) -> None:
        self.motor_ids = tuple(motor_ids)
        rows = [_check_motor_id(m, ranges) for m in self.motor_ids]
        spans = np.array([[getattr(r, f) for f in COMMAND_FIELDS] for r in rows], dtype=np.float64)  # (N, 5, 2)
        self._lo, self._hi = spans[..., 0], spans[..., 1]
        self._scale = (np.array([(1 << b) - 1 for b in _COMMAND_BITS], dtype=np.float64)
                       / (self._hi - self._lo))

    def pack(self, values: np.ndarray) -> tuple[list[bytes], np.ndarray]:
        """``values`` (N, 5) in COMMAND_FIELDS order -> (data per motor, clipped mask (N, 5))."""
        if not np.all(np.isfinite(values)):
            raise ValueError("cannot encode non-finite command values")
        clipped = (values < self._lo) | (values > self._hi)
        u = np.rint((np.clip(values, self._lo, self._hi) - self._lo) * self._scale).astype(np.int64)
        p, v, kp, kd, t = u.T
        b = np.stack((p >> 8, p & 0xFF, v >> 4, (v & 0xF) << 4 | kp >> 8, kp & 0xFF,
                      kd >> 4, (kd & 0xF) << 4 | t >> 8, t & 0xFF), axis=1).astype(np.uint8)
        # Every field at its maximum would read as a special frame (set zero!): back the torque off.
        special = np.all(b[:, :7] == 0xFF, axis=1) & (b[:, 7] >= _MIN_SPECIAL)
        b[special, 7] = _MIN_SPECIAL - 1
        clipped[special, 4] = True
        return [row.tobytes() for row in b], clipped


def quantise(x: float, span: tuple[float, float], bits: int) -> tuple[int, bool]:
    """Unsigned code of ``x`` (clipped to ``span``) and whether clipping happened."""
    if not math.isfinite(x):
        raise ValueError(f"cannot encode non-finite value {x}")
    lo, hi = span
    clipped = x < lo or x > hi
    x = min(max(x, lo), hi)
    return round((x - lo) / (hi - lo) * ((1 << bits) - 1)), clipped


def dequantise(u: int, span: tuple[float, float], bits: int) -> float:
    lo, hi = span
    return lo + u * (hi - lo) / ((1 << bits) - 1)


def encode_command(motor_id: int, cmd: MotorCommand, ranges: Mapping[int, CanRange]) -> EncodedFrame:
    packer = CommandPacker((motor_id,), ranges)
    data, clipped = packer.pack(np.array([[getattr(cmd, f) for f in COMMAND_FIELDS]], dtype=np.float64))
    return EncodedFrame(motor_id, data[0], tuple(f for f, c in zip(COMMAND_FIELDS, clipped[0]) if c))


def encode_special(motor_id: int, special: SpecialCommand, ranges: Mapping[int, CanRange]) -> EncodedFrame:
    _check_motor_id(motor_id, ranges)
    return EncodedFrame(motor_id, SPECIAL_PREFIX + bytes((int(special),)))


def encode_feedback(fb: MotorFeedback, ranges: Mapping[int, CanRange]) -> EncodedFrame:
    rng = _check_motor_id(fb.motor_id, ranges)
    p, cp = quantise(fb.position, rng.position, POSITION_BITS)
    v, cv = quantise(fb.velocity, rng.velocity, FIELD_BITS)
    t, ct = quantise(fb.torque, rng.torque, FIELD_BITS)
    temp = min(max(int(round(fb.temperature)), 0), 255)
    if not 0 <= fb.error <= 0xFF:
        raise ValueError(f"error code {fb.error} does not fit a byte")
    data = bytes((fb.motor_id & 0xFF, p >> 8, p & 0xFF, v >> 4, (v & 0xF) << 4 | t >> 8, t & 0xFF,
                  temp, fb.error))
    clipped = tuple(n for n, c in (("position", cp), ("velocity", cv), ("torque", ct),
                                   ("temperature", temp != fb.temperature)) if c)
    return EncodedFrame(fb.motor_id, data, clipped)


def _check_frame(msg: can.Message, ranges: Mapping[int, CanRange]) -> CanRange:
    if msg.is_error_frame:
        raise CanDecodeError("error frame", f"class 0x{msg.arbitration_id:X}")
    if msg.is_remote_frame:
        raise CanDecodeError("remote frame")
    if msg.is_extended_id:
        raise CanDecodeError("extended id", f"0x{msg.arbitration_id:08X}")
    if msg.arbitration_id not in ranges:
        raise CanDecodeError("unknown id", f"0x{msg.arbitration_id:03X}")
    if msg.dlc != FRAME_DLC or len(msg.data) != FRAME_DLC:
        raise CanDecodeError("wrong dlc", f"dlc {msg.dlc}, {len(msg.data)} data bytes")
    return ranges[msg.arbitration_id]


def decode_command(msg: can.Message, ranges: Mapping[int, CanRange]) -> tuple[int, MotorCommand | SpecialCommand]:
    """What the motor side reads: (motor id, setpoint or special command)."""
    rng = _check_frame(msg, ranges)
    d = bytes(msg.data)
    if d[:7] == SPECIAL_PREFIX and d[7] in _SPECIAL_CODES:
        return msg.arbitration_id, SpecialCommand(d[7])
    p = d[0] << 8 | d[1]
    v = d[2] << 4 | d[3] >> 4
    kp = (d[3] & 0xF) << 8 | d[4]
    kd = d[5] << 4 | d[6] >> 4
    t = (d[6] & 0xF) << 8 | d[7]
    return msg.arbitration_id, MotorCommand(
        position=dequantise(p, rng.position, POSITION_BITS), velocity=dequantise(v, rng.velocity, FIELD_BITS),
        kp=dequantise(kp, rng.kp, FIELD_BITS), kd=dequantise(kd, rng.kd, FIELD_BITS),
        torque=dequantise(t, rng.torque, FIELD_BITS))


def decode_feedback(msg: can.Message, ranges: Mapping[int, CanRange]) -> MotorFeedback:
    rng = _check_frame(msg, ranges)
    d = bytes(msg.data)
    if d[0] != msg.arbitration_id:
        raise CanDecodeError("id mismatch", f"frame id 0x{msg.arbitration_id:03X}, B0 0x{d[0]:02X}")
    return MotorFeedback(
        motor_id=d[0], position=dequantise(d[1] << 8 | d[2], rng.position, POSITION_BITS),
        velocity=dequantise(d[3] << 4 | d[4] >> 4, rng.velocity, FIELD_BITS),
        torque=dequantise((d[4] & 0xF) << 8 | d[5], rng.torque, FIELD_BITS), temperature=d[6], error=d[7])


def is_bus_off(msg: can.Message) -> bool:
    return msg.is_error_frame and bool(msg.arbitration_id & CAN_ERR_BUSOFF)


@dataclass(frozen=True)
class CanMotor:
    """A CAN motor of the robot description: its id, channel, joint index and value ranges."""

    motor_id: int
    channel: str
    joint_index: int
    joint_name: str
    can_range: CanRange


def can_motors(robot: RobotDescription, channel: str | None = None) -> dict[int, CanMotor]:
    """The robot's CAN motors by motor id (optionally one channel's), ranges from its BusSlots."""
    out: dict[int, CanMotor] = {}
    for i, j in enumerate(robot.joints):
        b = j.bus
        if b.kind != "can" or (channel is not None and b.channel != channel):
            continue
        if b.can_range is None:
            raise ValueError(f"{j.name} is on CAN but its BusSlot has no can_range")
        if b.motor_id in out:
            raise ValueError(f"CAN id 0x{b.motor_id:02X} appears twice; pick one channel")
        out[b.motor_id] = CanMotor(b.motor_id, b.channel, i, j.name, b.can_range)
    return out


def ranges_of(motors: Mapping[int, CanMotor]) -> dict[int, CanRange]:
    return {mid: m.can_range for mid, m in motors.items()}
