"""Wire codecs: round trips, hand-checked bytes, strict rejects, and a fuzz test of the decoder."""
from __future__ import annotations

import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers import wire
from drivers.robot import NUM_JOINTS

RNG = np.random.default_rng(0)


def _cmd() -> wire.JointCmdMsg:
    n = NUM_JOINTS
    return wire.JointCmdMsg(RNG.uniform(-2, 2, n), RNG.uniform(-5, 5, n), RNG.uniform(0, 500, n),
                            RNG.uniform(0, 20, n), RNG.uniform(-10, 10, n))


def _samples() -> list[wire.Message]:
    n = NUM_JOINTS
    q = np.array([1.0, 0.0, 0.0, 0.0])
    return [
        _cmd(),
        wire.JointStateMsg(RNG.uniform(-2, 2, n), RNG.uniform(-5, 5, n), RNG.uniform(-50, 50, n), True, 7, 123, 456),
        wire.ImuMsg(np.array([0.1, -0.2, 0.3]), np.array([0.0, 0.1, 9.81]), q),
        wire.GroundTruthMsg(1.5, np.array([1.0, 2.0, 0.86]), q, np.zeros(3), np.ones(3)),
        wire.DepthMsg(np.round(RNG.uniform(0.2, 5.0, (18, 32)), 3).astype(np.float32)),
        wire.JsonMsg(wire.MsgType.TELEOP_REQ, {"op": "goal", "x": 1.0, "y": 2.0, "yaw": 0.5}),
        wire.PoseMsg(np.array([3.0, -1.0, 0.9]), np.array([np.cos(0.2), 0.0, 0.0, np.sin(0.2)])),
        wire.HeightScanMsg(np.array([3.0, -1.0, 0.9]), 0.4, RNG.uniform(-1, 1, 187).astype(np.float32)),
    ]


@pytest.mark.parametrize("msg", _samples(), ids=lambda m: type(m).__name__)
def test_round_trip(msg):
    data = wire.encode(msg, seq=42, stamp_ns=987654321)
    header, out = wire.decode(data)
    assert (header.seq, header.stamp_ns) == (42, 987654321)
    assert type(out) is type(msg)
    for name, value in vars(msg).items():
        got = getattr(out, name)
        if isinstance(value, np.ndarray):
            np.testing.assert_allclose(got, value, rtol=1e-6, atol=1e-3 if name == "depth_m" else 1e-5)
        elif isinstance(value, float):
            assert got == pytest.approx(value, rel=1e-6)
        else:
            assert got == value


def test_header_bytes_by_hand():
    data = wire.encode(wire.ImuMsg(np.zeros(3), np.zeros(3), np.array([1.0, 0, 0, 0])), seq=0x01020304,
                       stamp_ns=0x1122334455667788)
    assert data[:2] == b"GK"  # 0x4B47 little-endian
    assert data[2] == wire.WIRE_VERSION and data[3] == wire.MsgType.IMU
    assert data[4:8] == bytes([4, 3, 2, 1])
    assert data[8:16] == bytes.fromhex("8877665544332211")
    assert data[16:20] == (40).to_bytes(4, "little")
    assert data[24 + 24:24 + 28] == struct.pack("<f", 1.0)  # quat w after gyro and acc


def test_rejects_carry_a_reason():
    good = wire.encode(_cmd(), 1)
    cases = {
        "short": good[:10],
        "bad_magic": b"XX" + good[2:],
        "bad_version": good[:2] + bytes([99]) + good[3:],
        "bad_type": good[:3] + bytes([200]) + good[4:],
        "bad_length": good[:-4],
    }
    for reason, data in cases.items():
        with pytest.raises(wire.WireError) as e:
            wire.decode(data)
        assert e.value.reason == reason
    nan_cmd = _cmd()
    nan_cmd.q[3] = np.nan
    with pytest.raises(wire.WireError, match="non_finite"):
        wire.decode(wire.encode(nan_cmd, 1))
    neg = _cmd()
    neg.kp[0] = -1.0
    with pytest.raises(wire.WireError, match="out_of_range"):
        wire.decode(wire.encode(neg, 1))
    with pytest.raises(wire.WireError, match="unexpected_type"):
        wire.decode(good, expect=wire.MsgType.IMU)
    bad_json = wire.encode_frame(wire.MsgType.TELEOP_REQ, 1, 0, b'{"x": NaN}')
    with pytest.raises(wire.WireError, match="bad_json"):
        wire.decode(bad_json)


def test_decoder_counts_and_never_raises():
    dec = wire.Decoder("test")
    assert dec(b"garbage") is None
    assert dec(b"garbage!") is None
    assert dec(wire.encode(_cmd(), 3)) is not None
    assert dec.rejected["short"] == 2 and dec.accepted == 1


@settings(max_examples=400, deadline=None)
@given(st.binary(max_size=800))
def test_fuzz_random_bytes_never_raise(data):
    wire.Decoder("fuzz")(data)


_VALID = [wire.encode(m, 5) for m in _samples()]


@settings(max_examples=400, deadline=None)
@given(st.sampled_from(_VALID), st.integers(min_value=0, max_value=4000), st.integers(0, 7), st.booleans())
def test_fuzz_truncated_and_bit_flipped_never_raise(data, pos, bit, truncate):
    buf = bytearray(data)
    if truncate:
        buf = buf[: pos % len(buf)]
    else:
        buf[pos % len(buf)] ^= 1 << bit
    dec = wire.Decoder("fuzz")
    dec(bytes(buf))
    assert dec.accepted + sum(dec.rejected.values()) == 1


def test_a_signalling_nan_on_the_wire_is_judged_without_a_warning():
    import struct
    import warnings

    buf = bytearray(wire.encode(_cmd(), 1))
    struct.pack_into("<I", buf, len(buf) - 4, 0x7F800001)  # the last tau_ff: a signalling NaN
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(wire.WireError) as e:
            wire.decode(bytes(buf))
    assert "tau_ff" in str(e.value)  # refused by the field's own check, as any NaN is


def test_height_scan_keeps_unknown_cells_and_rejects_bad_ones():
    scan = np.full(187, np.nan, dtype=np.float32)
    _, out = wire.decode(wire.encode(wire.HeightScanMsg(np.zeros(3), 0.0, scan), 1))
    assert np.isnan(out.scan).all()  # unknown terrain travels as NaN; the contract's assemble fills it
    scan[3] = np.inf
    with pytest.raises(wire.WireError, match="infinite"):
        wire.decode(wire.encode(wire.HeightScanMsg(np.zeros(3), 0.0, scan), 1))
    good = wire.encode(wire.HeightScanMsg(np.zeros(3), 0.0, np.zeros(187, np.float32)), 1)
    with pytest.raises(wire.WireError) as e:
        wire.decode(good[:-4])
    assert e.value.reason == "bad_length"
    with pytest.raises(wire.WireError) as e:
        wire.decode(wire.encode(wire.HeightScanMsg(np.array([np.nan, 0, 0]), 0.0, np.zeros(187, np.float32)), 1))
    assert e.value.reason == "non_finite"


def test_pose_rejects_non_unit_quaternion_and_far_positions():
    with pytest.raises(wire.WireError, match="unit"):
        wire.decode(wire.encode(wire.PoseMsg(np.zeros(3), np.array([1.0, 1.0, 0.0, 0.0])), 1))
    with pytest.raises(wire.WireError) as e:
        wire.decode(wire.encode(wire.PoseMsg(np.array([2e6, 0, 0]), np.array([1.0, 0, 0, 0])), 1))
    assert e.value.reason == "out_of_range"


def test_json_safe_makes_health_trees_sendable():
    body = {"sigma": float("inf"), "nan": np.float64("nan"), "arr": np.array([1.0, np.inf]), "n": np.int32(3),
            "flags": ("a", "b"), "obj": object}
    safe = wire.json_safe(body)
    assert safe["sigma"] is None and safe["nan"] is None and safe["arr"] == [1.0, None] and safe["n"] == 3
    _, out = wire.decode(wire.encode(wire.JsonMsg(wire.MsgType.STATUS, safe), 1))
    assert out.body["flags"] == ["a", "b"]
    with pytest.raises(ValueError):
        wire.encode(wire.JsonMsg(wire.MsgType.STATUS, {"x": float("nan")}), 1)  # the raw tree is refused
