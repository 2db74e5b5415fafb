"""Compatibility with Leju's hardware node on the wire: our IDL against the documented layout
(leju_sdk.md §1), byte by byte, and our readers against an independent writer."""
from __future__ import annotations

import struct
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest
from cyclonedds.idl import IdlStruct
from cyclonedds.idl._type_normalize import get_idl_annotations
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.leju import messages as m
from drivers.leju.domain import DdsConfig, free_domain_id
from drivers.leju.joint_map import VENDOR_JOINT_ORDER, VendorJointMap
from drivers.robot import ROBOT


def test_type_and_topic_names_are_the_vendors():
    names = {cls.__idl_typename__.replace(".", "::") for cls in (m.JointCmd, m.JointState, m.ImuData, m.Joy, m.StringData)}
    assert names == {f"leju::msgs::{n}" for n in ("JointCmd", "JointState", "ImuData", "Joy", "StringData")}
    assert (m.TOPIC_JOINT_CMD, m.TOPIC_JOINT_STATE, m.TOPIC_IMU, m.TOPIC_HARDWARE_STATE, m.TOPIC_HARDWARE_STOP) == (
        "/rt/joint_cmd", "/rt/joint_state", "/rt/imu_state", "/rt/hardware/state", "/rt/hardware/stop")
    for cls in (m.JointCmd, m.JointState, m.ImuData, m.Joy, m.StringData):
        assert get_idl_annotations(cls).get("extensibility") == "final", cls
        cls.__idl__.populate()
        assert cls.__idl__.keyless, cls
        fields = list(cls.__dataclass_fields__)
        assert fields[:2] == ["header_sec", "header_nanosec"], fields
    assert list(m.JointCmd.__dataclass_fields__)[2:] == ["q", "v", "tau", "kp", "kd", "modes"]
    assert list(m.JointState.__dataclass_fields__)[2:] == ["q", "v", "vd", "tau"]
    assert list(m.ImuData.__dataclass_fields__)[2:] == ["gyro", "acc", "free_acc", "quat"]
    assert [s.value for s in m.HardwareState] == ["unknown", "stopped", "error", "initializing", "ready_ok"]
    assert (m.Mode.CST, m.Mode.CSV, m.Mode.CSP) == (0, 1, 2)


def test_a_28_joint_joint_cmd_is_1204_bytes_laid_out_as_documented():
    q, v, tau, kp, kd = (np.arange(28) * 0.5 + k for k in range(5))
    sample = m.JointCmd(1766300000, 123456789, q.tolist(), v.tolist(), tau.tolist(), kp.tolist(), kd.tolist(), [2] * 28)
    data = sample.serialize()
    assert len(data) == m.JOINT_CMD_BYTES_28 == 1204
    # by hand: encapsulation CDR_LE, header, then per sequence<double> a uint32 count at a 4-aligned offset and
    # the doubles from the next 8-aligned offset of the body (offsets below are in the body, after 4 bytes)
    assert data[:4] == b"\x00\x01\x00\x00"
    body = data[4:]
    assert struct.unpack_from("<iI", body, 0) == (1766300000, 123456789)
    offsets = {"q": (8, 16), "v": (240, 248), "tau": (472, 480), "kp": (704, 712), "kd": (936, 944)}
    for name, values in zip(offsets, (q, v, tau, kp, kd)):
        count_at, data_at = offsets[name]
        assert struct.unpack_from("<I", body, count_at) == (28,), name
        assert body[count_at + 4:data_at] == b"\x00" * 4, name  # padding to the doubles' alignment
        np.testing.assert_array_equal(struct.unpack_from("<28d", body, data_at), values, err_msg=name)
    assert struct.unpack_from("<I", body, 1168) == (28,)
    assert body[1172:1200] == bytes([2] * 28) and len(body) == 1200
    # and cyclonedds' own generic serialiser agrees with our fast one
    assert IdlStruct.serialize(sample) == data


floats = st.floats(allow_nan=False, allow_infinity=False, width=64)


@settings(max_examples=60, deadline=None)
@given(st.lists(floats, max_size=30), st.lists(floats, max_size=30), st.lists(floats, min_size=4, max_size=4),
       st.integers(-2**31, 2**31 - 1), st.integers(0, 2**32 - 1), st.text(max_size=20))
def test_fast_serialisation_is_cyclonedds_own(a, b, quat, sec, nsec, text):
    for sample in (m.JointState(sec, nsec, a, b, a, b), m.JointCmd(sec, nsec, a, b, a, b, a, [2] * len(b)),
                   m.ImuData(sec, nsec, quat[:3], quat[1:], quat[:3], quat), m.StringData(sec, nsec, text),
                   m.Heartbeat(sec, nsec, nsec, text, bool(sec & 1))):
        fast = sample.serialize()
        assert fast == IdlStruct.serialize(sample), type(sample).__name__
        assert type(sample).deserialize(fast) == sample


def test_the_vendor_joint_order_maps_by_name_and_refuses_a_mismatch():
    jm = VendorJointMap.build()
    assert [ROBOT.joint_names[i] for i in jm.to_vendor[:26]] == list(VENDOR_JOINT_ORDER[:26])
    assert [ROBOT.joints[i].child for i in jm.to_vendor[26:]] == ["zhead_1_link", "zhead_2_link"]
    values = np.arange(28.0)
    np.testing.assert_array_equal(jm.to_robot_order(jm.to_vendor_order(values), "q"), values)
    with pytest.raises(ValueError, match="q has 27 entries, expected 28"):
        jm.to_robot_order(np.zeros(27), "q")
    renamed = tuple("leg_l9_joint" if n == "leg_l4_joint" else n for n in VENDOR_JOINT_ORDER)
    with pytest.raises(ValueError, match="'leg_l9_joint' is not in the robot description"):
        VendorJointMap.build(ROBOT, renamed)
    with pytest.raises(ValueError, match="lacks zhead_2_joint"):
        VendorJointMap.build(ROBOT, VENDOR_JOINT_ORDER[:27])


def test_dds_config_is_loopback_only_here_and_never_multicasts():
    xml = DdsConfig(7).validate(loopback_only=True).xml()
    assert "<AllowMulticast>false</AllowMulticast>" in xml and '<Peer Address="127.0.0.1"/>' in xml
    assert '<NetworkInterface address="127.0.0.1"/>' in xml
    for bad, why in ((DdsConfig(7, interface="192.0.2.10"), "loopback only"), (DdsConfig(7, peers=("192.0.2.1",)), "loopback only"),
                     (DdsConfig(233), "domain id"), (DdsConfig(7, peers=()), "non-empty"),
                     (DdsConfig(7, interface="eth0; rm"), "interface"), (DdsConfig(7, peers=("robot.local",)), "IP address")):
        with pytest.raises(ValueError, match=why):
            bad.validate(loopback_only=True)
    DdsConfig(0, interface="enp3s0", peers=("192.0.2.10",)).validate()  # a LAN config is allowed on the robot


INDEPENDENT_WRITER = textwrap.dedent('''
    # the documented layout, written independently of drivers.leju (leju_sdk.md section 1)
    import sys, time
    from dataclasses import dataclass
    from cyclonedds.domain import Domain, DomainParticipant
    from cyclonedds.topic import Topic
    from cyclonedds.pub import DataWriter
    from cyclonedds.qos import Qos, Policy
    from cyclonedds.idl import IdlStruct
    from cyclonedds.idl.annotations import final
    from cyclonedds.idl.types import int32, uint32, float64, sequence, array

    @final
    @dataclass
    class JointState(IdlStruct, typename="leju::msgs::JointState"):
        header_sec: int32
        header_nanosec: uint32
        q: sequence[float64]
        v: sequence[float64]
        vd: sequence[float64]
        tau: sequence[float64]

    @final
    @dataclass
    class ImuData(IdlStruct, typename="leju::msgs::ImuData"):
        header_sec: int32
        header_nanosec: uint32
        gyro: array[float64, 3]
        acc: array[float64, 3]
        free_acc: array[float64, 3]
        quat: array[float64, 4]

    @final
    @dataclass
    class StringData(IdlStruct, typename="leju::msgs::StringData"):
        header_sec: int32
        header_nanosec: uint32
        data: str

    domain = int(sys.argv[1])
    keep = Domain(domain, '<CycloneDDS xmlns="https://cdds.io/config"><Domain Id="any"><General><Interfaces>'
           '<NetworkInterface address="127.0.0.1"/></Interfaces><AllowMulticast>false</AllowMulticast></General>'
           '<Discovery><ParticipantIndex>auto</ParticipantIndex><Peers><Peer Address="127.0.0.1"/></Peers>'
           '</Discovery></Domain></CycloneDDS>')
    dp = DomainParticipant(domain)  # in the configured domain while 'keep' lives
    be = Qos(Policy.Reliability.BestEffort, Policy.History.KeepLast(1))
    ws = DataWriter(dp, Topic(dp, "/rt/joint_state", JointState), qos=be)
    wi = DataWriter(dp, Topic(dp, "/rt/imu_state", ImuData), qos=be)
    wh = DataWriter(dp, Topic(dp, "/rt/hardware/state", StringData))
    q = [0.01 * k for k in range(28)]  # vendor slot k holds 0.01 k
    t_end = time.time() + 8
    while time.time() < t_end:
        now = time.time_ns()
        sec, ns = now // 10**9, now % 10**9
        ws.write(JointState(sec, ns, q, [-x for x in q], [0.0] * 28, [2 * x for x in q]))
        wi.write(ImuData(sec, ns, [0.1, 0.2, 0.3], [0.0, 0.0, 9.81], [0.0, 0.0, 0.0], [0.9238795, 0.0, 0.0, 0.3826834]))
        wh.write(StringData(sec, ns, "ready_ok"))
        time.sleep(0.005)
''')


def test_our_reader_decodes_an_independent_writers_samples(tmp_path):
    from drivers.leju.bus import LejuBusConfig
    from runtime.robot_io import open_leju

    domain = free_domain_id()
    script = tmp_path / "writer.py"
    script.write_text(INDEPENDENT_WRITER)
    writer = subprocess.Popen([sys.executable, str(script), str(domain)], stderr=subprocess.PIPE, text=True)
    try:
        bus, imu = open_leju(LejuBusConfig(DdsConfig(domain)))
        bus.start()
        imu.start()
        assert bus.wait_ready(6.0) is None, (bus.ready_refusal(), writer.poll())
        deadline = time.monotonic() + 5
        while (bus.latest() is None or imu.latest() is None) and time.monotonic() < deadline:
            time.sleep(0.01)
        js, (stamp, received, msg) = bus.latest(), imu.latest()
    finally:
        writer.terminate()
        err = writer.communicate(timeout=10)[1]
    assert js is not None, err
    jm = VendorJointMap.build()
    expected_q = 0.01 * jm.from_vendor  # joint i sits in vendor slot from_vendor[i]
    np.testing.assert_allclose(js.q, expected_q)
    np.testing.assert_allclose(js.qd, -expected_q)
    np.testing.assert_allclose(js.tau, 2 * expected_q)
    assert 0 <= (received - js.stamp_ns) / 1e6 < 50  # the wall-clock stamp, carried onto the monotonic clock
    np.testing.assert_allclose(msg.gyro, [0.1, 0.2, 0.3])
    np.testing.assert_allclose(msg.acc, [0.0, 0.0, 9.81])
    np.testing.assert_allclose(msg.quat, [0.9238795, 0.0, 0.0, 0.3826834], atol=1e-6)  # w, x, y, z: 45 deg of yaw
    from drivers.kinematics import quat_gravity_yaw

    gravity, yaw = quat_gravity_yaw(msg.quat)
    np.testing.assert_allclose(gravity, [0, 0, -1], atol=1e-6)
    assert yaw == pytest.approx(np.pi / 4, abs=1e-6)
