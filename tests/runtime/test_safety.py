"""Safety layer, state machine blending and the overrun policy, on the real classes."""
from __future__ import annotations

import json

import time

import numpy as np
import pytest

from drivers.joint_bus import BusHealth, JointCommand, JointState
from drivers.robot import ROBOT
from runtime.config import (DESKTOP_RIG_MOTOR_TIMEOUT_MS, RuntimeConfig, SafetyConfig, WatchdogConfig, config_from_dict,
                            load_config, with_desktop_rig)
from runtime.control import ControlLoop
from runtime.safety import SafetyLayer, check_watchdogs
from runtime.state_machine import Mode, StateMachine

R = ROBOT
Z = np.zeros(R.num_joints)


def test_clamp_rate_and_torque_limits():
    s = SafetyLayer(SafetyConfig(max_target_rate_rad_s=10.0))
    q = R.default_q.copy()
    s.reset(q)
    cmd = JointCommand(q + 5.0, Z.copy(), R.hold_kp.copy(), R.hold_kd.copy(), Z.copy())
    out = s.filter(cmd, q, dt=0.02)
    assert np.all(out.q <= R.upper) and np.all(out.q >= R.lower)
    assert np.abs(out.q - q).max() <= 10.0 * 0.02 + 1e-12  # rate limit
    assert np.all(R.hold_kp * np.abs(out.q - q) <= R.effort_limit + 1e-9)  # torque-aware


def test_fall_detection():
    s = SafetyLayer(SafetyConfig(max_tilt_rad=0.8))
    assert s.fallen(np.array([0.0, 0.0, -1.0]), 0.85) is None
    assert "tilt" in s.fallen(np.array([np.sin(1.0), 0.0, -np.cos(1.0)]), 0.85)
    assert "height" in s.fallen(np.array([0.0, 0.0, -1.0]), 0.3)


def test_watchdog_picks_the_most_severe_action():
    cfg = WatchdogConfig()
    v = check_watchdogs(cfg, {"joint_state": 10.0, "imu": 500.0, "odometry": None}, {"joint_state", "imu", "odometry"})
    assert v.action == "damp" and set(v.stale) == {"imu", "odometry"}
    assert check_watchdogs(cfg, {"joint_state": 10.0, "imu": 5.0}, {"joint_state", "imu"}).action == "ok"
    assert check_watchdogs(cfg, {"odometry": 900.0}, {"odometry"}).action == "stop_walking"


def test_targets_never_jump_through_standup_and_stand():
    cfg = RuntimeConfig()
    sm = StateMachine(cfg)
    q0 = R.default_q + np.random.default_rng(0).uniform(-0.4, 0.4, R.num_joints)  # a slumped pose
    t = 0.0
    sm.request("stand", t, q0)
    prev = q0.copy()
    max_step = 0.0
    while sm.mode != Mode.STAND or t < cfg.standup_s + 1.0:
        t += cfg.period_s
        cmd = sm.command(t, q0, None)
        max_step = max(max_step, float(np.abs(cmd.q - prev).max()))
        prev = cmd.q
    assert sm.mode == Mode.STAND
    np.testing.assert_allclose(prev, R.default_q)
    # a cosine blend over 3 s of at most 0.4 rad moves at most pi/2 * 0.4 / 150 ticks per tick
    assert max_step <= np.pi / 2 * 0.4 / (cfg.standup_s / cfg.period_s) * 1.05


def test_walk_needs_a_policy_and_damp_is_latched():
    sm = StateMachine(RuntimeConfig(), policy_available=False)
    ok, why = sm.request("walk", 0.0, Z)
    assert not ok and "no trained policy" in why
    sm.request("estop", 0.0, Z)
    assert sm.mode == Mode.DAMP
    assert float(sm.command(0.02, Z, None).kp.max()) == 0.0
    assert sm.request("walk", 0.04, Z)[0] is False and sm.mode == Mode.DAMP


def test_damp_is_latched_until_reset_and_reset_only_leaves_damp():
    sm = StateMachine(RuntimeConfig(), policy_available=True)
    assert sm.request("reset", 0.0, Z) == (False, "nothing to reset: the robot is in PASSIVE")
    sm.request("damp", 0.0, Z, "e-stop")
    for op in ("stand", "walk"):
        ok, why = sm.request(op, 0.02, Z)
        assert not ok and why.startswith("DAMP is latched (e-stop)") and sm.mode == Mode.DAMP
    assert float(sm.command(0.04, Z, None).kp.max()) == 0.0
    assert sm.request("reset", 0.06, Z)[0] and sm.mode == Mode.PASSIVE
    assert sm.request("stand", 0.08, Z)[0] and sm.mode == Mode.STANDUP


UNSAFE = [  # each of these used to be accepted, or ended in a traceback
    ({"safety": {"damping_kd_scale": -1}}, r"safety.damping_kd_scale = -1 is outside \[0.5, 5\]"),
    ({"safety": {"overrun_ms": -5}}, r"safety.overrun_ms = -5 is outside"),
    ({"safety": {"overruns_to_damp": 1e12}}, r"safety.overruns_to_damp must be an integer"),
    ({"safety": {"overruns_to_damp": 10**12}}, r"safety.overruns_to_damp = 1000000000000 is outside \[1, 50\]"),
    ({"safety": {"max_target_rate_rad_s": float("inf")}}, r"safety.max_target_rate_rad_s must be finite"),
    ({"can_rate_hz": -250}, r"can_rate_hz = -250 is outside"),
    ({"can_max_missed": 1}, r"can_max_missed = 1 is outside \[2, 250\]"),
    ({"safety": {"min_base_height_m": -100}}, r"safety.min_base_height_m = -100 is outside"),
    ({"goal_tolerance_m": -1}, r"goal_tolerance_m = -1 is outside"),
    ({"rt_priority": 1000}, r"rt_priority = 1000 is outside \[1, 99\]"),
    ({"cpu_affinity": [-1, 99999]}, r"cpu_affinity = -1 is outside \[0, 1023\]"),
    ({"cpu_affinity": []}, r"cpu_affinity must be null or a non-empty list"),
    ({"runtime_cpus": [1, 1]}, r"runtime_cpus must be null or a non-empty list of distinct"),
    ({"runtime_cpus": [5000]}, r"runtime_cpus = 5000 is outside \[0, 1023\]"),
    ({"watchdogs": {"joint_state": {"max_age_ms": 1e7, "action": "hold"}}}, r"watchdogs.joint_state.max_age_ms"),
    ({"watchdogs": {"joint_state": {"max_age_ms": 50, "action": "hold"}}}, r"watchdogs.joint_state.action must be one of \['damp'\]"),
    ({"watchdogs": {"imu": {"max_age_ms": 1e7, "action": "damp"}}}, r"watchdogs.imu.max_age_ms = 10000000.0 is outside \[1, 500\]"),
    ({"watchdogs": {"odometry": {"max_age_ms": 100, "action": "hold"}}}, r"watchdogs.odometry.action"),
    ({"rate_hz": "50"}, r"rate_hz must be a number, got str '50'"),
    ({"safety": 5}, r"safety must be an object, got int 5"),
    ({"torch_threads": -4}, r"torch_threads = -4 is outside \[1, 64\]"),
    ({"torch_threads": 2.0}, r"torch_threads must be an integer"),
    ({"teleop": {"endpoint": "tcp/0.0.0.0:7451"}}, r"plaintext tcp is for loopback only.*tls/HOST:PORT"),
    ({"teleop": {"tls_ca": "/nonexistent/ca.pem"}}, r"tls_ca, tls_key and tls_cert go together"),
    ({"teleop": {"common_names": {"admin": ["admin"]}}}, r"unknown roles \['admin'\]"),
    ({"teleop": {"common_names": {"operator": ["observer-bob"]}}}, r"carries the role observer"),
    ({"io": {"imu_baud": True}}, r"io.imu_baud must be an integer, got bool"),
]


@pytest.mark.parametrize("data, match", UNSAFE)
def test_no_config_can_turn_a_safety_setting_off(data, match):
    from runtime.config import config_from_dict

    with pytest.raises(ValueError, match=match):
        config_from_dict(data)


def test_every_numeric_config_field_has_a_range():
    from runtime.config import RANGES, numeric_paths

    assert set(numeric_paths()) == set(RANGES), set(numeric_paths()) ^ set(RANGES)


def test_a_bad_config_exits_2_naming_the_key_before_anything_opens(tmp_path, capsys):
    import socket
    import subprocess
    import sys

    from drivers.zenoh_link import free_port
    from runtime.cli import main

    port = free_port()
    for bad, key in (({"safety": 5}, "safety must be an object"), ({"rate_hz": "50"}, "rate_hz must be a number"),
                     ({"teleop": {"endpoint": f"tcp/127.0.0.1:{port}"}, "torch_threads": -4}, "torch_threads")):
        p = tmp_path / "c.json"
        p.write_text(json.dumps(bad))
        argv = ["--config", str(p), "--out", str(tmp_path / "r")]
        if "torch_threads" in bad:  # the process once; main in-process for the rest (imports cost seconds)
            proc = subprocess.Popen([sys.executable, "-m", "runtime.cli", *argv], stdout=subprocess.PIPE,
                                    stderr=subprocess.PIPE, text=True)
            _, err = proc.communicate(timeout=60)
            code = proc.returncode
        else:
            code, err = main(argv), capsys.readouterr().err
        assert code == 2 and key in err and "Traceback" not in err, (code, err)
        with socket.socket() as s:  # the teleop port was never opened
            s.bind(("127.0.0.1", port))
    assert not (tmp_path / "r").exists()


def test_config_validation_names_the_key(tmp_path):
    p = tmp_path / "c.json"
    p.write_text('{"watchdogs": {"imu": {"max_age_ms": 20, "action": "explode"}}}')
    with pytest.raises(ValueError, match="watchdogs.imu.action"):
        load_config(p)
    p.write_text("[1, 2]")
    with pytest.raises(ValueError, match="JSON object"):
        load_config(p)
    for bad, key in (('{"halt_s": -1}', "halt_s"), ('{"halt_turn_rad_s": 5}', "halt_turn_rad_s"),
                     ('{"halt_speed_m_s": 0}', "halt_speed_m_s"), ('{"budget_grace_s": 1e9}', "budget_grace_s"),
                     ('{"extra_time_budget_s": -1}', "extra_time_budget_s")):
        p.write_text(bad)
        with pytest.raises(ValueError, match=key):
            load_config(p)


def test_desktop_rig_loosens_timing_and_keeps_the_rest(tmp_path):
    p = tmp_path / "c.json"
    p.write_text('{"rate_hz": 40, "watchdogs": {"odometry": {"max_age_ms": 250, "action": "stop_walking"}}}')
    base = load_config(p)
    rig = with_desktop_rig(base)
    assert rig.watchdogs.joint_state.max_age_ms == rig.watchdogs.imu.max_age_ms == 300.0
    assert rig.watchdogs.joint_state.action == "damp" and base.watchdogs.joint_state.max_age_ms == 50.0
    assert (rig.safety.overrun_ms, rig.safety.overruns_to_damp) == (20.0, 25)
    # the CAN bus may be silent as long as a joint state may be stale (the robot: 3 cycles, 12 ms)
    assert base.can_max_missed == 3 and rig.can_max_missed / rig.can_rate_hz * 1e3 == rig.watchdogs.joint_state.max_age_ms
    assert rig.rate_hz == 40 and rig.watchdogs.odometry.max_age_ms == 250 and rig.safety.max_tilt_rad == base.safety.max_tilt_rad
    # the safety chain's order: a stale joint state is noticed before the emulated motors give up
    assert rig.watchdogs.joint_state.max_age_ms < DESKTOP_RIG_MOTOR_TIMEOUT_MS


class _SlowBus:
    """A real in-process joint bus whose sends take 30 ms: every tick overruns the next deadline."""

    joint_indices = tuple(range(R.num_joints))

    def __init__(self) -> None:
        self.sent: list[JointCommand] = []

    def start(self) -> None: ...

    def stop(self) -> None: ...

    def send(self, cmd: JointCommand) -> None:
        self.sent.append(cmd)
        time.sleep(0.03)

    def latest(self) -> JointState:
        return JointState(R.default_q.copy(), Z.copy(), Z.copy(), time.monotonic_ns())

    def health(self, stats: bool = True) -> BusHealth:
        return BusHealth(True)


class _Imu:
    def latest(self):
        from drivers.wire import ImuMsg
        return time.monotonic_ns(), time.monotonic_ns(), ImuMsg(np.zeros(3), np.array([0, 0, 9.81]), np.array([1.0, 0, 0, 0]))


def test_consecutive_overruns_damp():
    cfg = RuntimeConfig()
    cfg.safety.overruns_to_damp = 3
    bus = _SlowBus()
    loop = ControlLoop(cfg, bus, _Imu())
    loop.start()
    loop.request("stand")
    deadline = time.monotonic() + 3.0
    while loop.state.mode != Mode.DAMP.value and time.monotonic() < deadline:
        time.sleep(0.01)
    loop.stop()
    assert loop.state.mode == Mode.DAMP.value
    assert any("consecutive overruns" in f for f in loop.state.faults)
    assert loop.stats.overruns >= 3


def test_a_halt_is_asked_for_once_per_goal_and_a_second_one_changes_nothing():
    from runtime.goals import Goal

    loop = ControlLoop(RuntimeConfig(), _SlowBus(), _Imu())  # never started: only the slow side's API
    assert not loop.halt("cancel a") and not loop.halting  # no goal, nothing to halt
    loop.set_goal(Goal(5.0, 0.0, 0.0, 14.0, 0.0))
    assert not loop.halting
    assert loop.halt("cancel a") and loop.halting
    assert not loop.halt("cancel b") and loop.halting  # the first halt's reason stands
    loop.set_goal(None)
    assert not loop.halting


def test_a_goal_without_a_budget_gets_the_training_rule_plus_the_configured_extra():
    from policy.contract import PolicyContract
    from runtime.control import default_goal_budget

    contract = PolicyContract()
    extra = RuntimeConfig().extra_time_budget_s
    assert extra > 0  # the runtime gives more time than training's rule (why: RuntimeConfig)
    assert default_goal_budget(RuntimeConfig(), contract, 5.0) == pytest.approx(5.0 / 0.5 + 4.0 + extra)
    assert default_goal_budget(config_from_dict({"extra_time_budget_s": 0.0}), contract, 5.0) == pytest.approx(14.0)
    assert default_goal_budget(config_from_dict({"default_time_budget_s": 30.0}), contract, 5.0) == 30.0
