"""The hardware emulator behaves like hardware: PD response, friction, latency, lockstep, timeouts."""
from __future__ import annotations

from perception.depth import DepthTransform

import os
import subprocess
import sys
import time

import mujoco
import numpy as np
import pytest

from drivers import wire
from drivers.joint_bus import JointCommand
from drivers.pd_law import pd_step_rise_time
from drivers.robot import ROBOT
from drivers.zenoh_bus import ZenohJointBus
from drivers.zenoh_link import free_port, loopback_endpoint, request
from sim_hw.emulator import Faults
from sim_hw.lidar import DEFAULT_POINT_RATE
from sim_hw.physics import EmulatedRobot

R = ROBOT
Z = np.zeros(R.num_joints)


def hold(kp_scale: float = 1.0) -> JointCommand:
    return JointCommand(R.default_q.copy(), Z.copy(), R.hold_kp * kp_scale, R.hold_kd.copy(), Z.copy())


def test_pd_step_response_matches_gain_prediction():
    """0.2 rad step of the (gravity-free) head yaw joint, robot held in the harness."""
    sim = EmulatedRobot("flat", harness=True, noise=None)
    j = R.joint_names.index("zhead_1_joint")
    cmd = hold()
    for _ in range(50):
        sim.drives.accept(cmd, sim.time)
        sim.step(10)
    q0 = sim.data.qpos[7 + j]
    step = hold()
    step.q[j] = q0 + 0.2
    full_m = np.zeros((sim.model.nv, sim.model.nv))
    mujoco.mj_fullM(sim.model, sim.data, full_m)
    inertia = full_m[6 + j, 6 + j]  # link inertia about the axis + rotor armature
    # the joint's viscous friction adds to the drive's kd
    predicted = pd_step_rise_time(R.kp[j], R.kd[j] + R.viscous_friction[j], float(inertia))
    sim.drives.accept(step, sim.time)
    t0 = sim.time
    while sim.data.qpos[7 + j] - q0 < 0.9 * 0.2:
        sim.step(1)
        assert sim.time - t0 < 1.0, "never reached 90 % of the step"
    t90 = sim.time - t0
    # friction (0.05 N·m) and the 1 ms step make it a little slower than the linear prediction, never faster
    assert 0.8 * predicted <= t90 <= 1.3 * predicted + 0.002, (t90, predicted)


def test_static_friction_holds_a_joint_under_sub_threshold_torque():
    j = R.joint_names.index("zhead_1_joint")
    for scale, should_move in ((0.5, False), (4.0, True)):
        sim = EmulatedRobot("flat", harness=True)
        cmd = hold()
        cmd.kp[j] = cmd.kd[j] = 0.0
        cmd.tau_ff[j] = scale * R.static_friction[j]
        start = None
        for _ in range(100):
            sim.drives.accept(cmd, sim.time)
            sim.step(10)
            start = sim.data.qpos[7 + j] if start is None else start
        moved = abs(sim.data.qpos[7 + j] - start)
        assert (moved > 0.05) == should_move, (scale, moved)


def _run_bus(bus: ZenohJointBus, seconds: float, rate_hz: float = 100.0) -> float:
    """Send and read the bus as the control loop does: a command and a ``latest()`` each period.
    Returns the monotonic time of the last send."""
    period = 1.0 / rate_hz
    t_end = time.monotonic() + seconds
    last_send = time.monotonic()
    while time.monotonic() < t_end:
        bus.send(hold())
        last_send = time.monotonic()
        bus.latest()
        time.sleep(period)
    return last_send


def test_injected_command_latency_measured_end_to_end(emulator_factory, client_factory):
    """The injected latency shows up end to end: measured at 0 and 20 ms on the same emulator, the
    difference is the injected 20 ms (transport and the 1 ms physics step cancel)."""
    emu = emulator_factory()
    session, keys = client_factory(emu.cfg.endpoint, emu.cfg.prefix)
    medians = {}
    for latency_ms in (0.0, 20.0):
        emu.handle({"op": "set_faults", "cmd_latency_ms": latency_ms})
        bus = ZenohJointBus(session, keys)
        bus.start()
        _run_bus(bus, 1.5)
        bus.stop()
        lat = np.array(bus.applied_latency_ns[20:]) / 1e6
        assert len(lat) > 50
        medians[latency_ms] = float(np.median(lat))
    # zenoh transport (~0.2 ms) + up to one 1 ms physics step: 1.2-2 ms quiet; a VM with CPU steal
    # measured 3.3-3.8 ms, hence the room. The difference below is the measurement that matters
    assert medians[0.0] < 10.0, medians
    # quiet: within 0.3 ms of 20; a VM with CPU steal, where the 1 kHz physics falls behind, 1.2-2 ms over
    assert abs(medians[20.0] - medians[0.0] - 20.0) < 3.0, medians


def test_lockstep_runs_are_bit_for_bit_repeatable(emulator_factory, client_factory):
    finals = []
    for _ in range(2):
        emu = emulator_factory(clock="lockstep", seed=3, faults=Faults(cmd_latency_ms=3.0, cmd_jitter_ms=2.0))
        session, keys = client_factory(emu.cfg.endpoint, emu.cfg.prefix)
        bus = ZenohJointBus(session, keys)
        bus.start()
        for k in range(60):
            cmd = hold()
            cmd.q[12:19] += 0.3 * np.sin(0.2 * k)  # wave the left arm
            bus.send(cmd)
            rep = request(session, keys.sim_control, {"op": "step", "n": 20, "wait_cmd_seq": bus.last_sent_seq})
            assert rep["ok"], rep
        status = request(session, keys.sim_control, {"op": "status", "qpos": True})
        bus.stop()
        finals.append(np.array(status["qpos"]))
        emu.stop()
    assert status["sim_time"] == pytest.approx(1.2)
    assert np.array_equal(finals[0], finals[1])
    assert np.abs(finals[0][7 + 12] - R.default_q[12]) > 0.01  # the arm really moved


def test_lockstep_steps_report_their_last_samples_and_render_every_due_depth_frame(emulator_factory, client_factory,
                                                                                    wait_for):
    from drivers.depth_source import ZenohDepthSource
    from drivers.zenoh_bus import ZenohImu

    emu = emulator_factory(clock="lockstep", depth_camera=True)
    session, keys = client_factory(emu.cfg.endpoint, emu.cfg.prefix)
    bus, imu, depth = ZenohJointBus(session, keys), ZenohImu(session, keys), ZenohDepthSource(session, keys, DepthTransform())
    frames: list[int] = []
    counter = session.declare_subscriber(keys.depth, lambda sample: frames.append(1))
    for part in (bus, imu, depth):
        part.start()
    wait_for(lambda: {"state", "imu", "depth"} <= set(request(session, keys.sim_control, {"op": "status"})["subscribed"]),
             10.0, "the emulator to see the subscribers")
    status = request(session, keys.sim_control, {"op": "status"})
    assert status["dt"] == 0.001 and status["sim_time"] == 0.0
    for n in range(1, 11):
        rep = request(session, keys.sim_control, {"op": "step", "n": 100}, timeout_s=30.0)
        assert rep["ok"], rep
        # the step's last samples are stamped at its end (500 Hz state and IMU, 100 Hz ground truth)
        assert rep["stamps"]["state"] == rep["stamps"]["imu"] == rep["stamps"]["gt"] == n * 100_000_000
        wait_for(lambda: bus.latest() is not None and bus.latest().stamp_ns == rep["stamps"]["state"], 5.0, "state")
        wait_for(lambda: imu.latest() is not None and imu.latest()[0] == rep["stamps"]["imu"], 5.0, "imu")
        wait_for(lambda: depth.latest() is not None and depth.latest()[0] == rep["stamps"]["depth"], 5.0, "depth")
    # 1 s of simulated time at 30 Hz, however long the frames took on the wall: frames at 1, 34.3, ... 967.7 ms
    assert len(frames) == 30 and rep["stamps"]["depth"] == pytest.approx(1e6 * (1 + 29 * 1000 / 30), abs=1e6)
    assert depth.latest()[1].shape == (18, 32)
    counter.undeclare()
    for part in (bus, imu, depth):
        part.stop()


def test_scene_params_lay_out_the_emulated_scene(emulator_factory, client_factory):
    emu = emulator_factory(clock="lockstep", scene="detour", scene_params={"offset": 0.3, "yaw_deg": 20.0})
    assert emu.sim.scene.params["offset"] == 0.3 and emu.sim.scene.params["yaw_deg"] == 20.0
    wall = next(b for b in emu.sim.scene.boxes if b.name == "detour_wall")
    assert wall.center[1] == 0.3 and wall.euler[2] == pytest.approx(np.radians(20.0))
    with pytest.raises(ValueError, match="no parameter"):
        emulator_factory(scene="detour", scene_params={"width": 1.0})


def test_silent_client_makes_the_motors_damp(emulator_factory, client_factory):
    emu = emulator_factory(motor_timeout_ms=50.0)
    session, keys = client_factory(emu.cfg.endpoint, emu.cfg.prefix)
    bus = ZenohJointBus(session, keys)
    bus.start()
    t_silent = _run_bus(bus, 0.5)
    assert not bus.damping_reported
    while not bus.damping_reported:
        time.sleep(0.001)
        assert time.monotonic() - t_silent < 1.0
    silent_s = time.monotonic() - t_silent
    # never before the drives' 50 ms timeout; after it, one state period + transport (10-30 ms quiet;
    # a VM with CPU steal took 40 ms more)
    assert 0.05 <= silent_s < 0.05 + 0.15, silent_s
    assert not bus.health().ok
    bus.stop()


def test_bad_messages_are_counted_and_the_emulator_lives_on(emulator_factory, client_factory):
    emu = emulator_factory()
    session, keys = client_factory(emu.cfg.endpoint, emu.cfg.prefix)
    pub = session.declare_publisher(keys.joint_cmd)
    nan_cmd = hold()
    nan_cmd.q[0] = np.nan
    msg = wire.JointCmdMsg(nan_cmd.q, nan_cmd.qd, nan_cmd.kp, nan_cmd.kd, nan_cmd.tau_ff)
    for data in (b"junk", b"\x00" * 100, wire.encode(msg, 1)[:-3], wire.encode(msg, 2)):
        pub.put(data)
    time.sleep(0.3)
    status = request(session, keys.sim_control, {"op": "status"})
    assert status["bad_commands"] == {"short": 1, "bad_magic": 1, "bad_length": 1, "non_finite": 1}
    assert status["counters"]["cmd_applied"] == 0
    for bad in ({"op": "teleport"}, {"op": "step", "n": 5}, {"op": "set_faults", "cmd_loss": 2.0},
                {"op": "load_scene", "scene": "moon"}):
        rep = request(session, keys.sim_control, bad)
        assert rep["ok"] is False and rep["error"]
    assert request(session, keys.sim_control, {"op": "ping"})["ok"]
    pub.undeclare()


def test_cli_lockstep_subprocess(client_factory):
    port = free_port()
    endpoint = loopback_endpoint(port)
    proc = subprocess.Popen([sys.executable, "-m", "sim_hw.cli", "--lockstep", "--scene", "flat", "--endpoint",
                             endpoint, "--prefix", "cli", "--quiet"], env={**os.environ})
    try:
        session, keys = client_factory(endpoint, "cli")
        assert request(session, keys.sim_control, {"op": "step", "n": 100})["sim_time"] == pytest.approx(0.1)
        status = request(session, keys.sim_control, {"op": "status"})
        assert status["clock"] == "lockstep" and status["damping"] is True
    finally:
        proc.terminate()
        assert proc.wait(timeout=10) == 0


def test_cli_rejects_bad_config():
    out = subprocess.run([sys.executable, "-m", "sim_hw.cli", "--scene", "flat", "--loss", "3"],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "cmd_loss" in out.stderr


def test_emulated_lidar_streams_livox_packets_to_a_receiver(emulator_factory):
    from drivers.livox import LivoxReceiver

    with LivoxReceiver(point_port=0, imu_port=0) as rx:
        emu = emulator_factory(scene="course", lidar_ports=(rx.point_address[1], rx.imu_address[1]))
        frames = [rx.get_frame(timeout=3.0) for _ in range(3)]
        assert all(f is not None for f in frames)
        imu = rx.get_imu(timeout=1.0)
    assert emu.stats.counters["published"] > 0
    for f in frames[1:]:
        assert 1000 < len(f.points) <= DEFAULT_POINT_RATE * 0.1 + 96  # the default rate in 100 ms windows
        r = np.linalg.norm(f.points, axis=1)
        assert r.min() >= 0.1 and np.isfinite(r).all()  # blind zone respected
    assert imu is not None and abs(np.linalg.norm(imu.acc) - 9.81) < 0.3
