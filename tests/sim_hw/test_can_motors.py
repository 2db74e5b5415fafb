"""Emulated Motorevo motors, the socketcand server, and CanJointBus through python-can's socketcand client."""
from __future__ import annotations

import random
import re
import socket
import time
from dataclasses import dataclass
from typing import Callable, Iterator

import can
import numpy as np
import pytest

from drivers.can.bus_manager import CanBusConfig, CanChannelConfig, CanJointBus
from drivers.can.codec import (FIELD_BITS, POSITION_BITS, MotorCommand, MotorError, SpecialCommand,
                               decode_feedback, dequantise, encode_command, encode_special, quantise, step)
from drivers.joint_bus import JointCommand
from drivers.robot import NUM_JOINTS, ROBOT
from sim_hw.can_motors import CanMotorBank, MotorMode, SocketcandServer, ThermalModel

RATE_HZ = 100.0  # server and bus thread share one process (and two busy cores) here; bench/can_bus.py times it


class FakeClock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def reply(bank: CanMotorBank, frame_msg: can.Message):
    out = bank.handle(frame_msg)
    return decode_feedback(out[0], bank.ranges) if out else None


def special(bank: CanMotorBank, mid: int, s: SpecialCommand):
    return reply(bank, encode_special(mid, s, bank.ranges).message())


def command(bank: CanMotorBank, mid: int, *values: float):
    return reply(bank, encode_command(mid, MotorCommand(*values), bank.ranges).message())


def row(bank: CanMotorBank, mid: int) -> int:
    return list(bank.motors).index(mid)


# --- the motors, frame by frame (no network) ----------------------------------------------------------
def test_motor_starts_at_rest_and_obeys_only_after_enable() -> None:
    bank = CanMotorBank(clock=FakeClock())
    t = bank.targets()
    assert not t.enabled.any() and not t.damping.any() and np.all(t.kp == 0) and np.all(t.kd == 0)
    fb = command(bank, 0x03, 0.4, 0.0, 20.0, 1.0, 0.0)
    assert fb is not None and fb.error == 0 and bank.targets().kp[row(bank, 0x03)] == 0.0  # ignored at rest
    assert special(bank, 0x03, SpecialCommand.ENABLE).error == 0
    command(bank, 0x03, 0.4, 0.1, 20.0, 1.0, 0.5)
    t, k = bank.targets(), row(bank, 0x03)
    assert t.enabled[k] and t.joint_indices[k] == ROBOT.joint_names.index("zarm_l4_joint")
    rng = bank.ranges[0x03]
    expect = [dequantise(quantise(x, s, b)[0], s, b) for x, s, b in (
        (0.4, rng.position, POSITION_BITS), (0.1, rng.velocity, FIELD_BITS), (20.0, rng.kp, FIELD_BITS),
        (1.0, rng.kd, FIELD_BITS), (0.5, rng.torque, FIELD_BITS))]
    assert [t.q[k], t.qd[k], t.kp[k], t.kd[k], t.tau_ff[k]] == pytest.approx(expect, abs=1e-12)
    assert t.q[k] != 0.4  # the motor sees the quantised value, not the host's float


def test_own_command_timeout_damps_and_needs_rest_then_enable() -> None:
    clock = FakeClock()
    bank = CanMotorBank(clock=clock, timeout_s=0.05, damping_kd=1.5)
    special(bank, 0x01, SpecialCommand.ENABLE)
    command(bank, 0x01, 0.2, 0.0, 30.0, 2.0, 0.0)
    clock.t += 0.049
    assert bank.targets().enabled[0]
    clock.t += 0.002  # 51 ms without a command
    t = bank.targets()
    assert t.damping[0] and not t.enabled[0] and t.kp[0] == 0.0 and t.kd[0] == 1.5
    fb = command(bank, 0x01, 0.2, 0.0, 30.0, 2.0, 0.0)  # ignored while damping
    assert fb.error == MotorError.CAN_TIMEOUT and bank.targets().damping[0]
    assert special(bank, 0x01, SpecialCommand.ENABLE).error == MotorError.CAN_TIMEOUT  # enable alone: refused
    assert special(bank, 0x01, SpecialCommand.REST).error == 0
    assert special(bank, 0x01, SpecialCommand.ENABLE).error == 0 and bank.targets().enabled[0]


def test_thermal_model_and_winding_over_temperature() -> None:
    clock = FakeClock()
    thermal = ThermalModel(ambient_c=25.0, heating_c_per_nm2_s=0.01, time_constant_s=100.0, winding_limit_c=110.0)
    bank = CanMotorBank(clock=clock, thermal=thermal, timeout_s=1e6)
    special(bank, 0x02, SpecialCommand.ENABLE)
    z = np.zeros(NUM_JOINTS)
    tau = z.copy()
    tau[bank.motors[0x02].spec.joint_index] = 5.0
    bank.update_measurements(z, z, tau)
    clock.t += 50.0
    bank.update_measurements(z, z, tau)  # steady state 25 + 0.01*25*100 = 50 °C, tau = 100 s
    expect = 50.0 + (25.0 - 50.0) * np.exp(-0.5)
    assert bank.snapshot(0x02).temperature_c == pytest.approx(expect)
    assert bank.snapshot(0x01).temperature_c == pytest.approx(25.0)  # no torque, no heating
    tau[bank.motors[0x02].spec.joint_index] = 12.0  # steady 169 °C
    for _ in range(20):
        clock.t += 10.0
        command(bank, 0x02, 0.0, 0.0, 0.0, 1.0, 0.0)
        bank.update_measurements(z, z, tau)
    fb = special(bank, 0x02, SpecialCommand.REST)
    assert fb.error == MotorError.WINDING_OVER_TEMPERATURE and fb.temperature > 110  # too hot to clear
    tau[:] = 0.0
    for _ in range(30):
        clock.t += 10.0
        bank.update_measurements(z, z, tau)
    assert special(bank, 0x02, SpecialCommand.REST).error == 0


def test_injected_errors_silence_and_seeded_drops() -> None:
    bank = CanMotorBank(clock=FakeClock())
    special(bank, 0x04, SpecialCommand.ENABLE)
    bank.inject_error(0x04, MotorError.STALL)
    assert bank.targets().damping[row(bank, 0x04)]
    assert special(bank, 0x04, SpecialCommand.REST).error == 0  # clearable
    bank.inject_error(0x04, MotorError.DRV_FAULT, persistent=True)
    assert special(bank, 0x04, SpecialCommand.REST).error == MotorError.DRV_FAULT
    bank.clear_injected(0x04)
    assert special(bank, 0x04, SpecialCommand.REST).error == 0
    bank.inject_error(0x04, 0x85)  # self-test failure: never clears
    assert special(bank, 0x04, SpecialCommand.REST).error == 0x85
    bank.set_silent(0x05)
    assert special(bank, 0x05, SpecialCommand.ENABLE) is None and bank.snapshot(0x05).mode is MotorMode.REST

    def losses(seed: int) -> list[bool]:
        b = CanMotorBank(clock=FakeClock(), seed=seed)
        b.set_drop_fraction(0.2)
        return [special(b, 0x01, SpecialCommand.REST) is None for _ in range(2000)]

    a = losses(7)
    assert a == losses(7) and a != losses(8)
    assert 0.30 < np.mean(a) < 0.42  # 1 - 0.8² = 0.36 either way


def test_set_zero_only_at_rest_and_range_faults() -> None:
    bank = CanMotorBank(clock=FakeClock())
    q = np.zeros(NUM_JOINTS)
    j = bank.motors[0x0D].spec.joint_index
    q[j] = 0.5
    bank.update_measurements(q, np.zeros(NUM_JOINTS), np.zeros(NUM_JOINTS))
    assert special(bank, 0x0D, SpecialCommand.SET_ZERO).position == pytest.approx(0.0, abs=step((-12.5, 12.5), 16))
    special(bank, 0x0D, SpecialCommand.ENABLE)
    command(bank, 0x0D, 0.1, 0.0, 10.0, 1.0, 0.0)
    k = row(bank, 0x0D)
    assert bank.targets().q[k] == pytest.approx(0.6, abs=1e-3)  # setpoints are relative to the new zero
    q[j] = 0.7
    bank.update_measurements(q, np.zeros(NUM_JOINTS), np.zeros(NUM_JOINTS))
    assert special(bank, 0x0D, SpecialCommand.SET_ZERO).position == pytest.approx(0.2, abs=1e-3)  # refused: running
    qd = np.zeros(NUM_JOINTS)
    qd[j] = 11.0  # beyond the ±10 rad/s the frame can carry
    bank.update_measurements(q, qd, np.zeros(NUM_JOINTS))
    assert command(bank, 0x0D, 0.1, 0.0, 10.0, 1.0, 0.0).error == MotorError.SPEED_OUT_OF_RANGE
    assert bank.targets().damping[k]


def test_bank_counts_frames_it_cannot_read() -> None:
    bank = CanMotorBank(clock=FakeClock())
    for m in (can.Message(arbitration_id=0x01, data=b"\x00" * 7, is_extended_id=False),
              can.Message(arbitration_id=0x30, data=b"\x00" * 8, is_extended_id=False),
              can.Message(arbitration_id=0x01, data=b"\x00" * 8, is_extended_id=True)):
        assert bank.handle(m) == []
    assert bank.counters["rejected"] == 3
    assert bank.rejected_reasons == {"wrong dlc": 1, "unknown id": 1, "extended id": 1}


# --- the socketcand server ------------------------------------------------------------------------------
def _read_until(sock: socket.socket, text: str, timeout: float = 2.0) -> str:
    sock.settimeout(timeout)
    got = ""
    while text not in got:
        got += sock.recv(4096).decode("ascii")
    return got


def test_socketcand_protocol_raw() -> None:
    with SocketcandServer() as server:
        with socket.create_connection((server.host, server.port)) as s:
            assert _read_until(s, "< hi >") == "< hi >"
            s.sendall(b"< open can0 >< rawmode >< echo >")  # several commands in one segment
            assert _read_until(s, "< echo >") == "< ok >< ok >< echo >"
            s.sendall(b"< send 00D 8 ff ff ff ff ff ff ff fc >")  # enable the head yaw motor
            got = _read_until(s, " >")
            assert got.startswith("< frame 00D ") and got.endswith(" 0D80008008001900 >")
            assert server.motors.snapshot(0x0D).mode is MotorMode.RUNNING
        with socket.create_connection((server.host, server.port)) as s:
            _read_until(s, "< hi >")
            s.sendall(b"< open can9 >")
            assert _read_until(s, "error") == "< error could not open bus >"
        with pytest.raises(can.CanError):
            can.Bus(interface="socketcand", channel="can9", host=server.host, port=server.port)


def test_python_can_client_talks_to_the_motors() -> None:
    with SocketcandServer() as server:
        bus = can.Bus(interface="socketcand", channel="can0", host=server.host, port=server.port, tcp_tune=True)
        try:
            bus.send(encode_special(0x07, SpecialCommand.ENABLE, server.motors.ranges).message())
            fb = decode_feedback(bus.recv(2.0), server.motors.ranges)
            assert fb.motor_id == 0x07 and fb.error == 0
            assert server.motors.snapshot(0x07).mode is MotorMode.RUNNING
        finally:
            bus.shutdown()


# --- CanJointBus against the emulator, through python-can's socketcand client --------------------------
@dataclass
class Rig:
    bank: CanMotorBank
    server: SocketcandServer
    bus: CanJointBus

    def cycles(self) -> int:
        return self.bus.counters()["cycles"]

    def wait_cycles(self, n: int) -> None:
        c0 = self.cycles()
        wait_for(lambda: self.cycles() >= c0 + n)


def wait_for(pred: Callable[[], bool], timeout: float = 3.0, why: Callable[[], object] = lambda: "") -> None:
    end = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > end:
            raise AssertionError(f"condition not reached in time {why()}")
        time.sleep(0.001)


def make_bus(server: SocketcandServer, **cfg) -> CanJointBus:
    return CanJointBus(CanBusConfig(channels=(CanChannelConfig.socketcand(server.host, server.port),),
                                    rate_hz=RATE_HZ, **cfg))


@pytest.fixture
def rig() -> Iterator[Rig]:
    bank = CanMotorBank(timeout_s=0.05)
    with SocketcandServer(motors=bank) as server:
        r = Rig(bank, server, make_bus(server))
        try:
            yield r
        finally:
            r.bus.stop()  # the test may have swapped in a differently configured bus
        assert server.counters["internal_errors"] == 0, server.last_internal_error


def joint_command(q: float = 0.1, kp: float = 20.0) -> JointCommand:
    c = JointCommand.damping(ROBOT.kd)
    c.q[:], c.kp[:], c.tau_ff[:] = q, kp, 0.25
    return c


def test_startup_rests_then_enables_every_motor(rig: Rig) -> None:
    rig.bank.inject_error(0x06, MotorError.STALL)  # a latched, clearable fault from before power-up
    assert rig.bus.latest() is None and not rig.bus.health().ok
    rig.bus.start()
    h = rig.bus.health()
    assert h.ok, h.reason
    modes = {m: (rig.bank.snapshot(m).mode, rig.bank.snapshot(m).error) for m in rig.bank.motors}
    assert all(mode is MotorMode.RUNNING for mode, _ in modes.values()), (modes, rig.bus.health())
    assert rig.bank.snapshot(0x06).error == 0  # rest cleared it before enable
    assert sorted(rig.bus.joint_indices) == sorted(rig.bank.joint_indices.tolist())


def test_command_reaches_motor_quantised_and_feedback_returns(rig: Rig) -> None:
    rig.bus.start()
    cmd = joint_command()
    cmd.q[ROBOT.joint_names.index("zarm_r5_joint")] = -0.737
    cmd.qd[ROBOT.joint_names.index("zarm_r5_joint")] = 0.33
    rig.bus.send(cmd)
    k = row(rig.bank, 0x0A)
    wait_for(lambda: rig.bank.targets().kp[k] > 0)
    t, rng = rig.bank.targets(), rig.bank.ranges[0x0A]
    assert t.q[k] == pytest.approx(dequantise(quantise(-0.737, rng.position, POSITION_BITS)[0], rng.position,
                                              POSITION_BITS), abs=1e-12)
    assert t.qd[k] == pytest.approx(dequantise(quantise(0.33, rng.velocity, FIELD_BITS)[0], rng.velocity,
                                               FIELD_BITS), abs=1e-12)
    assert t.kp[k] == pytest.approx(dequantise(quantise(20.0, rng.kp, FIELD_BITS)[0], rng.kp, FIELD_BITS))
    assert t.kd[k] == pytest.approx(dequantise(quantise(3.0, rng.kd, FIELD_BITS)[0], rng.kd, FIELD_BITS))
    assert t.enabled.all()

    q, qd, tau = (np.linspace(-1, 1, NUM_JOINTS) * s for s in (1.0, 2.0, 5.0))
    rig.bank.update_measurements(q, qd, tau)
    rig.wait_cycles(2)
    st = rig.bus.latest()
    mine = np.array(rig.bus.joint_indices)
    assert np.allclose(st.q[mine], q[mine], atol=step(rng.position, POSITION_BITS))
    assert np.allclose(st.qd[mine], qd[mine], atol=step(rng.velocity, FIELD_BITS))
    assert np.allclose(st.tau[mine], tau[mine], atol=step(rng.torque, FIELD_BITS))
    others = np.setdiff1d(np.arange(NUM_JOINTS), mine)
    assert np.isnan(st.q[others]).all() and (st.fault == 0).all()
    c = rig.bus.health().counters
    assert c["sent"] >= c["received"] > 0 and c["latency_p50_us"] > 0 and c["latency_p99_us"] >= c["latency_p50_us"]


def test_a_new_command_replaces_the_resent_frames(rig: Rig) -> None:
    rig.bus.start()
    k, j = row(rig.bank, 0x0A), ROBOT.joint_names.index("zarm_r5_joint")
    rng = rig.bank.ranges[0x0A]
    for target in (-0.5, 0.25):
        cmd = joint_command()
        cmd.q[j] = target
        rig.bus.send(cmd)
        wait_for(lambda: abs(rig.bank.targets().q[k] - target) <= step(rng.position, POSITION_BITS))
    clipped = rig.bus.health().counters["clipped"]
    cmd.kp[j] = 1e4  # beyond the kp range: clipped on every cycle it is sent, not once per command
    rig.bus.send(cmd)
    rig.wait_cycles(5)
    assert rig.bus.health().counters["clipped"] >= clipped + 4


def test_a_rate_the_wire_cannot_carry_is_refused() -> None:
    robot_bus = (CanChannelConfig.socketcan("can0"),)  # 14 motors, CAN-FD at 1/2 Mbit/s: 2.31 ms a cycle
    CanJointBus(CanBusConfig(channels=robot_bus, rate_hz=250.0))
    with pytest.raises(ValueError, match=r"500 Hz is more than channel 'can0' can carry: 14 motors need 2\.31 ms.*at most 390 Hz"):
        CanJointBus(CanBusConfig(channels=robot_bus, rate_hz=500.0))
    CanJointBus(CanBusConfig(channels=(CanChannelConfig.socketcand("127.0.0.1", 1),), rate_hz=1000.0))  # no wire


def test_injected_error_reported_within_one_cycle(rig: Rig) -> None:
    rig.bus.start()
    rig.bus.send(joint_command())
    rig.wait_cycles(2)
    c0 = rig.cycles()
    rig.bank.inject_error(0x09, MotorError.STALL)
    wait_for(lambda: not rig.bus.health().ok)
    h = rig.bus.health()
    assert h.counters["cycles"] - c0 <= 2  # the cycle in flight, then one full cycle
    j = ROBOT.joint_names.index("zarm_r4_joint")
    assert h.faulted_joints == (j,) and "0x0F stall" in h.reason
    assert rig.bus.latest().fault[j] == MotorError.STALL
    rig.bus.request_recovery()
    wait_for(lambda: rig.bus.health().ok)
    assert rig.bank.snapshot(0x09).mode is MotorMode.RUNNING


def test_persistent_fault_fails_recovery(rig: Rig) -> None:
    rig.bus.start()
    rig.bank.inject_error(0x0E, MotorError.ENCODER_FAULT, persistent=True)
    wait_for(lambda: not rig.bus.health().ok)
    rig.bus.request_recovery()
    wait_for(lambda: "bring-up failed" in rig.bus.health().reason)
    h = rig.bus.health()
    # normally "enable refused: 0x0B encoder fault"; on a loaded box the refusing reply may miss its window
    assert "enable refused: 0x0B encoder fault" in h.reason or "no reply to enable" in h.reason, h.reason
    assert h.faulted_joints == (ROBOT.joint_names.index("zhead_2_joint"),)


def test_silent_motor_is_detected(rig: Rig) -> None:
    rig.bus.start()
    rig.bus.send(joint_command())
    c0 = rig.cycles()
    lost0 = rig.bus.counters()["lost"]
    rig.bank.set_silent(0x02)
    wait_for(lambda: not rig.bus.health().ok)
    h = rig.bus.health()
    assert h.counters["cycles"] - c0 <= rig.bus.config.max_missed + 2
    assert "not answering" in h.reason and h.faulted_joints == (ROBOT.joint_names.index("zarm_l3_joint"),)
    assert h.counters["lost"] - lost0 >= rig.bus.config.max_missed


def test_bus_off_surfaces_within_one_cycle_and_whole_bus_silence_within_max_missed(rig: Rig) -> None:
    rig.bus.start()
    rig.bus.send(joint_command())
    rig.wait_cycles(2)
    c0 = rig.cycles()
    rig.server.set_bus_off()
    wait_for(lambda: "bus-off" in rig.bus.health().reason, why=rig.bus.health)
    h = rig.bus.health()
    assert h.counters["cycles"] - c0 <= 2 and h.counters["error_frames"] >= 1
    wait_for(lambda: "no motor answered the last" in rig.bus.health().reason, why=rig.bus.health)
    silent = int(re.search(r"no motor answered the last (\d+) cycles", rig.bus.health().reason).group(1))
    assert silent >= rig.bus.config.max_missed  # one silent cycle is a stalled host's, not a dead bus
    rig.server.set_bus_off(False)
    wait_for(lambda: "bus-off" not in rig.bus.health().reason, why=rig.bus.health)


def test_motor_watchdog_damps_when_the_host_stops_then_restart_recovers(rig: Rig) -> None:
    rig.bus.start()
    rig.bus.send(joint_command())
    rig.wait_cycles(3)
    assert rig.bank.targets().enabled.all()
    rig.bus.stop()
    time.sleep(0.08)  # > 50 ms without a command
    t = rig.bank.targets()
    assert t.damping.all() and np.all(t.kp == 0) and np.all(t.kd > 0)
    assert all(rig.bank.snapshot(m).error == MotorError.CAN_TIMEOUT for m in rig.bank.motors)
    bus = make_bus(rig.server)  # a new host process: rest clears 0x10, enable resumes
    try:
        bus.start()
        assert bus.health().ok, bus.health().reason
        assert rig.bank.targets().enabled.all()
    finally:
        bus.stop()


def test_stale_commands_fall_back_to_damping(rig: Rig) -> None:
    rig.bus = make_bus(rig.server, command_stale_s=0.05)
    rig.bus.start()
    rig.bus.send(joint_command(kp=40.0))
    wait_for(lambda: rig.bank.targets().kp[0] > 30)
    wait_for(lambda: "no command" in rig.bus.health().reason)
    rig.wait_cycles(2)
    t = rig.bank.targets()
    assert t.enabled.all() and np.all(t.kp == 0) and np.allclose(t.kd, ROBOT.kd[t.joint_indices], atol=0.02)


def test_fuzz_never_breaks_the_server_or_the_bus_thread(rig: Rig) -> None:
    rig.bus.start()
    rig.bus.send(joint_command())
    rnd = random.Random(3)
    errors0 = rig.bus.counters()["errors"]
    # garbage on the TCP side of the daemon
    with socket.create_connection((rig.server.host, rig.server.port)) as s:
        _read_until(s, "< hi >")
        s.sendall(b"< open can0 >< rawmode >")
        for _ in range(200):
            s.sendall(bytes(rnd.choice(b"<> send0123456789abcdefxyz\x00\xff") for _ in range(rnd.randint(1, 40))))
        s.sendall(b">< send 7FF 9 1 2 3 4 5 6 7 8 9 >< send 12 3 1 2 >< send 1 2 300 1 >< echo >")
        _read_until(s, "< echo >")  # everything before it has been read
    # random frames on the bus, as another node would send them (the bus client sees them all)
    injected = 0
    with can.Bus(interface="socketcand", channel="can0", host=rig.server.host, port=rig.server.port) as other:
        for _ in range(300):
            ext = rnd.random() < 0.3
            other.send(can.Message(arbitration_id=rnd.randrange(0x1FFFFFFF if ext else 0x7FF), is_extended_id=ext,
                                   data=bytes(rnd.randrange(256) for _ in range(rnd.randint(0, 8)))))
            injected += 1
        for _ in range(50):
            rig.server.inject(can.Message(arbitration_id=rnd.randrange(0x7FF), is_extended_id=False,
                                          data=bytes(rnd.randrange(256) for _ in range(rnd.randint(0, 8)))))
            injected += 1
        # (kept open until then: closing with frames unread would reset the connection and lose them)
        wait_for(lambda: rig.bus.counters()["errors"] - errors0 >= 0.9 * injected, why=rig.bus.counters)
    rig.wait_cycles(3)
    assert rig.server.counters["bad_commands"] > 0 and rig.server.counters["internal_errors"] == 0
    assert all(ch.thread.is_alive() for ch in rig.bus._channels) and not rig.bus._channels[0].crash
    c = rig.bus.counters()
    assert c["decode_errors"] > 0 and c["errors"] >= c["decode_errors"]


def test_lossy_bus_counts_lost_frames(rig: Rig) -> None:
    rig.bus.start()
    rig.bus.send(joint_command())
    rig.wait_cycles(2)
    c0, d0 = rig.bus.counters(), rig.bank.counters["dropped"]
    rig.bank.set_drop_fraction(0.1)
    rig.wait_cycles(40)
    rig.bank.set_drop_fraction(0.0)
    rig.wait_cycles(5)  # let late replies land
    c1, dropped = rig.bus.counters(), rig.bank.counters["dropped"] - d0
    lost, late = c1["lost"] - c0["lost"], c1["late"] - c0["late"]
    assert dropped > 0.08 * (c1["sent"] - c0["sent"])  # 1 - 0.9² = 0.19 of the frames lose a direction
    assert abs((lost - late) - dropped) <= 14  # lost = dropped + answered after the window (late)
    # Runs of lost commands may have tripped a motor's own 50 ms watchdog (0x10); recovery clears it.
    rig.bus.request_recovery()
    wait_for(lambda: (rig.bus.send(joint_command()), rig.bus.health().ok)[1], why=rig.bus.health)
