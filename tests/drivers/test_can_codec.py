"""Motorevo CAN codec: round trips at the range edges, hand-computed bytes, strict decoding, fuzz."""
from __future__ import annotations

from dataclasses import replace

import can
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.can.codec import (COMMAND_FIELDS, FIELD_BITS, POSITION_BITS, CanDecodeError, CommandPacker,
                               MotorCommand, MotorError, MotorFeedback, SpecialCommand, can_motors,
                               decode_command, decode_feedback, describe_error, encode_command,
                               encode_feedback, encode_special, error_clearable, frame_wire_time_s, ranges_of,
                               step)
from drivers.robot import ROBOT, CanRange

MOTORS = can_motors(ROBOT)
RANGES = ranges_of(MOTORS)
BITS = dict(zip(COMMAND_FIELDS, (POSITION_BITS, FIELD_BITS, FIELD_BITS, FIELD_BITS, FIELD_BITS)))


def msg(arbitration_id: int, data: bytes, **kw) -> can.Message:
    return can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=kw.pop("is_extended_id", False),
                       **kw)


def test_robot_has_the_documented_can_motors() -> None:
    assert sorted(MOTORS) == list(range(0x01, 0x0F))
    assert MOTORS[0x01].joint_name == "zarm_l2_joint" and MOTORS[0x07].joint_name == "zarm_r2_joint"
    assert MOTORS[0x0D].joint_name == "zhead_1_joint" and MOTORS[0x0E].joint_name == "zhead_2_joint"


def _edge_values(span: tuple[float, float], bits: int) -> list[float]:
    lo, hi = span
    d = step(span, bits)
    return [lo, lo + d, lo + 0.5 * d, lo + 0.49 * d, 0.5 * (lo + hi), hi - 0.51 * d, hi - d, hi]


@pytest.mark.parametrize("motor_id", sorted(MOTORS))
@pytest.mark.parametrize("field", COMMAND_FIELDS)
def test_command_round_trip_at_edges(motor_id: int, field: str) -> None:
    span = getattr(RANGES[motor_id], field)
    for x in _edge_values(span, BITS[field]):
        values = {f: 0.5 * sum(getattr(RANGES[motor_id], f)) for f in COMMAND_FIELDS} | {field: x}
        frame = encode_command(motor_id, MotorCommand(**values), RANGES)
        assert frame.clipped == ()
        got_id, got = decode_command(frame.message(), RANGES)
        assert got_id == motor_id and isinstance(got, MotorCommand)
        err = abs(getattr(got, field) - x)
        assert err <= 0.5 * step(span, BITS[field]) + 1e-9, (field, x, err)
    # the edges themselves are exact codes
    for x in span:
        _, got = decode_command(encode_command(motor_id, MotorCommand(**{
            f: (x if f == field else getattr(RANGES[motor_id], f)[0]) for f in COMMAND_FIELDS}), RANGES).message(),
            RANGES)
        assert getattr(got, field) == pytest.approx(x, abs=1e-12)


@settings(max_examples=300, deadline=None)
@given(motor_id=st.sampled_from(sorted(MOTORS)), u=st.tuples(*[st.floats(0.0, 1.0)] * 5))
def test_command_round_trip_within_one_step(motor_id: int, u: tuple[float, ...]) -> None:
    rng = RANGES[motor_id]
    values = {f: getattr(rng, f)[0] + ui * (getattr(rng, f)[1] - getattr(rng, f)[0])
              for f, ui in zip(COMMAND_FIELDS, u)}
    frame = encode_command(motor_id, MotorCommand(**values), RANGES)
    _, got = decode_command(frame.message(), RANGES)
    assert isinstance(got, MotorCommand)  # never a special frame
    # The all-max corner would read as a special frame; the encoder backs the torque off 4 steps there.
    guarded = frame.clipped == ("torque",)
    assert frame.clipped in ((), ("torque",))
    for f in COMMAND_FIELDS:
        steps = 4 if guarded and f == "torque" else 1
        assert abs(getattr(got, f) - values[f]) <= steps * step(getattr(rng, f), BITS[f]) + 1e-9


def test_out_of_range_is_clipped_and_reported() -> None:
    rng = RANGES[0x01]
    frame = encode_command(0x01, MotorCommand(100.0, -99.0, 300.0, 10.0, 0.0), RANGES)
    assert frame.clipped == ("position", "velocity", "kp")
    _, got = decode_command(frame.message(), RANGES)
    assert got.position == pytest.approx(rng.position[1])
    assert got.velocity == pytest.approx(rng.velocity[0])
    assert got.kp == pytest.approx(rng.kp[1])
    with pytest.raises(ValueError):
        encode_command(0x01, MotorCommand(float("nan"), 0.0, 0.0, 0.0, 0.0), RANGES)


def test_all_max_command_never_reads_as_a_special_frame() -> None:
    rng = RANGES[0x02]
    frame = encode_command(0x02, MotorCommand(*(getattr(rng, f)[1] for f in COMMAND_FIELDS)), RANGES)
    assert frame.data == bytes.fromhex("FFFFFFFFFFFFFFFB") and "torque" in frame.clipped
    assert isinstance(decode_command(frame.message(), RANGES)[1], MotorCommand)


# --- independent byte-by-byte checks (values worked out by hand from kuavo.md §7) -----------------
def test_command_bytes_by_hand() -> None:
    # position 12.5 -> 0xFFFF, velocity -10 -> 0x000, kp 250 -> 0xFFF, kd 0 -> 0x000, torque 50 -> 0xFFF
    frame = encode_command(0x01, MotorCommand(12.5, -10.0, 250.0, 0.0, 50.0), RANGES)
    assert frame.arbitration_id == 0x01
    assert frame.data == bytes([0xFF, 0xFF, 0x00, 0x0F, 0xFF, 0x00, 0x0F, 0xFF])
    # position 1.0: 13.5/25*65535 = 35388.9 -> 35389 = 0x8A3D; velocity 2.0: 12/20*4095 = 2457 = 0x999;
    # kp 30: 491.4 -> 0x1EB; kd 3: 245.7 -> 246 = 0x0F6; torque -5: 45/100*4095 = 1842.75 -> 1843 = 0x733
    frame = encode_command(0x0C, MotorCommand(1.0, 2.0, 30.0, 3.0, -5.0), RANGES)
    assert frame.arbitration_id == 0x0C
    assert frame.data == bytes([0x8A, 0x3D, 0x99, 0x91, 0xEB, 0x0F, 0x67, 0x33])


def test_feedback_bytes_by_hand() -> None:
    # position -1.0: 11.5/25*65535 = 30146.1 -> 0x75C2; velocity 0.5: 10.5/20*4095 = 2149.875 -> 0x866;
    # torque 1.0: 51/100*4095 = 2088.45 -> 0x828; 40 °C; error 0x0A
    data = bytes([0x0D, 0x75, 0xC2, 0x86, 0x68, 0x28, 0x28, 0x0A])
    frame = encode_feedback(MotorFeedback(0x0D, -1.0, 0.5, 1.0, 40, 0x0A), RANGES)
    assert frame.arbitration_id == 0x0D and frame.data == data
    fb = decode_feedback(msg(0x0D, data), RANGES)
    assert fb.motor_id == 0x0D and fb.temperature == 40 and fb.error == MotorError.WINDING_OVER_TEMPERATURE
    assert fb.position == pytest.approx(-12.5 + 0x75C2 * 25.0 / 65535)
    assert fb.velocity == pytest.approx(-10.0 + 0x866 * 20.0 / 4095)
    assert fb.torque == pytest.approx(-50.0 + 0x828 * 100.0 / 4095)


def test_special_frames_by_hand() -> None:
    for special, last in ((SpecialCommand.ENABLE, 0xFC), (SpecialCommand.REST, 0xFD), (SpecialCommand.SET_ZERO, 0xFE)):
        frame = encode_special(0x03, special, RANGES)
        assert frame.arbitration_id == 0x03 and frame.data == bytes([0xFF] * 7 + [last])
        assert decode_command(frame.message(), RANGES) == (0x03, special)


@settings(max_examples=200, deadline=None)
@given(motor_id=st.sampled_from(sorted(MOTORS)), u=st.tuples(*[st.floats(0.0, 1.0)] * 3),
       temp=st.integers(0, 255), error=st.integers(0, 255))
def test_feedback_round_trip(motor_id: int, u: tuple[float, ...], temp: int, error: int) -> None:
    rng = RANGES[motor_id]
    x = [s[0] + ui * (s[1] - s[0]) for s, ui in zip((rng.position, rng.velocity, rng.torque), u)]
    frame = encode_feedback(MotorFeedback(motor_id, *x, temp, error), RANGES)
    assert frame.clipped == ()
    fb = decode_feedback(frame.message(), RANGES)
    for got, want, span, bits in zip((fb.position, fb.velocity, fb.torque), x,
                                     (rng.position, rng.velocity, rng.torque), (POSITION_BITS, FIELD_BITS, FIELD_BITS)):
        assert abs(got - want) <= 0.5 * step(span, bits) + 1e-9
    assert (fb.motor_id, fb.temperature, fb.error) == (motor_id, temp, error)


def test_packer_matches_single_frames() -> None:
    ids = sorted(MOTORS)
    rs = np.random.default_rng(1)
    values = rs.uniform(-60, 300, size=(len(ids), 5))
    data, clipped = CommandPacker(ids, RANGES).pack(values)
    for k, mid in enumerate(ids):
        one = encode_command(mid, MotorCommand(*values[k]), RANGES)
        assert one.data == data[k]
        assert one.clipped == tuple(f for f, c in zip(COMMAND_FIELDS, clipped[k]) if c)


def test_ranges_come_from_the_robot_description() -> None:
    joints = list(ROBOT.joints)
    i = MOTORS[0x05].joint_index
    wide = CanRange(position=(-25.0, 25.0), velocity=(-20.0, 20.0), torque=(-10.0, 10.0), kp=(0.0, 500.0),
                    kd=(0.0, 5.0))
    joints[i] = replace(joints[i], bus=replace(joints[i].bus, can_range=wide))
    robot = replace(ROBOT, joints=tuple(joints))
    ranges = ranges_of(can_motors(robot))
    assert ranges[0x05] == wide and ranges[0x04] == RANGES[0x04]
    cmd = MotorCommand(1.0, 2.0, 30.0, 3.0, -5.0)
    assert encode_command(0x05, cmd, ranges).data != encode_command(0x05, cmd, RANGES).data
    _, got = decode_command(encode_command(0x05, cmd, ranges).message(), ranges)
    assert got.kd == pytest.approx(3.0, abs=step(wide.kd, FIELD_BITS))


# --- strict decoding ---------------------------------------------------------------------------------
GOOD = encode_feedback(MotorFeedback(0x02, 0.1, 0.2, 0.3, 30, 0), RANGES).data


@pytest.mark.parametrize("frame, reason", [
    (msg(0x02, GOOD[:7]), "wrong dlc"),
    (msg(0x02, GOOD + b"\x00", is_fd=True), "wrong dlc"),
    (msg(0x02, b""), "wrong dlc"),
    (msg(0x2F, GOOD), "unknown id"),
    (msg(0x00, GOOD), "unknown id"),
    (msg(0x02, GOOD, is_extended_id=True), "extended id"),
    (msg(0x02, b"", is_remote_frame=True, dlc=8), "remote frame"),
    (msg(0x04, b"\x00" * 8, is_error_frame=True), "error frame"),
    (msg(0x03, GOOD), "id mismatch"),
])
def test_feedback_decoding_is_strict(frame: can.Message, reason: str) -> None:
    with pytest.raises(CanDecodeError) as e:
        decode_feedback(frame, RANGES)
    assert e.value.reason == reason


def test_command_decoding_is_strict() -> None:
    for frame, reason in ((msg(0x02, GOOD[:6]), "wrong dlc"), (msg(0x10, GOOD), "unknown id"),
                          (msg(0x02, GOOD, is_extended_id=True), "extended id")):
        with pytest.raises(CanDecodeError) as e:
            decode_command(frame, RANGES)
        assert e.value.reason == reason


@settings(max_examples=500, deadline=None)
@given(arb=st.integers(0, 0x1FFFFFFF), ext=st.booleans(), data=st.binary(max_size=8), remote=st.booleans(),
       error=st.booleans())
def test_random_frames_decode_or_raise_decode_error(arb: int, ext: bool, data: bytes, remote: bool,
                                                    error: bool) -> None:
    frame = can.Message(arbitration_id=arb if ext else arb & 0x7FF, is_extended_id=ext, data=data,
                        is_remote_frame=remote and not error, is_error_frame=error)
    for decode in (decode_feedback, decode_command):
        try:
            decode(frame, RANGES)
        except CanDecodeError:
            pass


# --- error table ---------------------------------------------------------------------------------------
def test_error_table() -> None:
    documented = list(range(0x01, 0x11))
    for code in documented:
        err = MotorError.of(code)
        assert err is not None and err.description and err.clearable and error_clearable(code)
        assert describe_error(code).startswith(f"0x{code:02X} ")
    assert MotorError.of(0x10) is MotorError.CAN_TIMEOUT and "timeout" in describe_error(0x10).lower()
    for code in (0x81, 0x90, 0xFF):
        assert MotorError.of(code) is MotorError.SELF_TEST and not error_clearable(code)
    assert MotorError.of(0x11) is None and not error_clearable(0x11) and "undocumented" in describe_error(0x11)
    assert MotorError.of(0) is MotorError.NONE


def test_frame_wire_time_by_hand() -> None:
    # classic: 47 + 64 + 10 stuff + 3 gap = 124 bits; FD: 30 nominal bits + 105 data-phase bits
    assert frame_wire_time_s(1e6) == pytest.approx(124e-6)
    assert frame_wire_time_s(1e6, 2e6) == pytest.approx(30e-6 + 52.5e-6)
    with pytest.raises(ValueError):
        frame_wire_time_s(0.0)
