"""The lockstep rig: the runtime on the emulator's simulated time (runtime.clock, runtime.lockstep)."""
from __future__ import annotations

import json
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from drivers import wire
from drivers.zenoh_link import free_port, loopback_endpoint, open_session
from runtime.roles import role_key
from runtime import teleop_cli
from runtime.clock import ClockStopped, SimClock


def _sleeper(clock: SimClock, deadline: float, stop: threading.Event, woke: list) -> threading.Thread:
    def run() -> None:
        try:
            clock.sleep_until(deadline, 0.0, stop)
            woke.append(clock.now())
        except ClockStopped as e:
            woke.append(e)
    t = threading.Thread(target=run, daemon=True)
    t.start()
    return t


def test_sim_clock_wakes_sleepers_only_when_advanced_and_reports_idle_participants():
    clock, stop = SimClock(), threading.Event()
    assert clock.wait_idle(0.05) is None  # nobody attached: nothing to step for
    clock.attach()
    clock.attach()
    woke: list = []
    a = _sleeper(clock, 0.02, stop, woke)
    assert clock.wait_idle(0.2) is None  # one of two participants still works: time must not move
    b = _sleeper(clock, 0.1, stop, woke)
    assert clock.wait_idle(2.0) == 20_000_000  # both asleep: the earliest deadline
    clock.advance_to(10_000_000)
    a.join(0.2)
    assert a.is_alive() and woke == []  # 10 ms < 20 ms
    clock.advance_to(20_000_000)
    a.join(2.0)
    assert woke == [0.02]
    clock.detach()  # a's thread is done with the clock
    assert clock.wait_idle(2.0) == 100_000_000
    clock.fail("driver gone")
    b.join(2.0)
    assert isinstance(woke[1], ClockStopped) and "driver gone" in str(woke[1])


def _lockstep_run(out, *args: str) -> dict:
    proc = subprocess.run([sys.executable, "-m", "runtime.cli", "--sim", "--rig", "lockstep", "--seed", "0",
                           "--teleop-endpoint", loopback_endpoint(free_port()), "--out", str(out), "--no-status", *args],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode in (0, 1) and (out / "summary.json").exists(), proc.stderr[-2000:]
    return json.loads((out / "summary.json").read_text())


def test_lockstep_stand_runs_on_simulated_time_with_every_sample(tmp_path):
    s = _lockstep_run(tmp_path / "run", "--scene", "flat", "--stand-only", "--duration", "3")
    ls = s["lockstep"]
    assert s["stop_reason"] == "duration" and s["final_state"] == "DAMP" and not s["fell"]
    assert ls["error"] is None and ls["late_arrivals"] == {}  # blocking publishers: nothing lost, nothing waited for
    assert 3.0 <= ls["sim_s"] <= 3.3 and ls["periods"] >= 150  # one step per 20 ms control period
    assert s["overruns"] == 0 and s["lateness_ms"]["max"] <= 0.01  # ticks wake at their deadline, exactly
    # the freshest joint state is at most one 500 Hz period old in simulated time, plus the tick's work
    assert s["sensor_to_command_ms"]["p50"] < 5.0
    assert s["emulator"]["counters"]["cmd_applied"] >= 140


def _ticks(out) -> dict[float, dict]:
    """The flight recorder's ticks of a run, by their (simulated) time."""
    from mcap.reader import make_reader

    with open(out / "flight.mcap", "rb") as f:
        ticks = [json.loads(m.data) for _, ch, m in make_reader(f).iter_messages() if ch.topic == "tick"]
    return {t["t"]: t for t in ticks}


def test_shipped_student_walks_to_the_flat_goal_in_lockstep_and_repeats_exactly(tmp_path):
    """The main job through the whole runtime (zenoh bus, depth camera, 1 kHz PD, 2 ms command latency)
    on simulated time: arrives without falling, and the same seed gives the same run (a second, shorter
    run repeats the first one's ticks exactly, standing up and walking)."""
    s = _lockstep_run(tmp_path / "run0", "--scene", "flat", "--goal", "5,0,0", "--duration", "30")
    assert s["goal_reached"] and not s["fell"] and s["stop_reason"] == "goal reached", s["faults"]
    assert s["lockstep"]["late_arrivals"] == {} and s["overruns"] == 0
    assert 4.5 <= s["path_length_m"] <= 6.0
    # no budget given: training's rule for the goal's distance at the start, plus the runtime's extra
    extra = s["config"]["extra_time_budget_s"]
    assert s["time_budget_s"] == pytest.approx(5.0 / 0.5 + 4.0 + extra, abs=0.3)
    assert s["time_to_goal_s"] < s["time_budget_s"]
    again = _lockstep_run(tmp_path / "run1", "--scene", "flat", "--goal", "5,0,0", "--duration", "8")
    assert again["stop_reason"] == "duration" and again["recorder"]["dropped"] == s["recorder"]["dropped"] == 0
    first, second = _ticks(tmp_path / "run0"), _ticks(tmp_path / "run1")
    end = max(second) - 0.1  # the second run's own ending (duration, then the shutdown) is not the first's
    common = [t for t in sorted(second) if t < end]
    assert len(common) > 300 and sum(second[t]["state"] == "WALK" for t in common) > 150
    for t in common:
        a, b = first[t], second[t]
        assert (a["state"], a["q"], a["targets"], a["base"]) == (b["state"], b["q"], b["targets"], b["base"]), t


def _halts(events: list[dict], reason: str, fell: bool = False) -> None:
    """The walk ended in a halt for ``reason``: walking towards a goal where the robot stopped, then STAND
    once it stood still, or ``halt_s`` after the halt began (unless it ``fell`` on the way)."""
    from runtime.config import RuntimeConfig

    found = {e["kind"]: e for e in reversed(events) if e["kind"] in ("halting", "halted")}
    assert "halting" in found and reason in found["halting"]["reason"], events
    assert "goal_reached" not in [e["kind"] for e in events]
    if fell:
        return
    halting, halted = found["halting"], found.get("halted")
    assert halted is not None and halted["reason"] == halting["reason"], events
    cfg = RuntimeConfig()
    still = halted["speed_m_s"] is not None and halted["speed_m_s"] < cfg.halt_speed_m_s \
        and halted["turn_rad_s"] < cfg.halt_turn_rad_s
    assert halted["t"] - halting["t"] == pytest.approx(cfg.halt_s, abs=0.03) or still, halted


def test_a_spent_time_budget_halts_the_walk_and_stands_without_falling(tmp_path):
    """STAND straight from a walk at speed fell 0.6-1.0 s after every budget expiry (the shipped student, flat
    ground): the walk now halts first, walking towards where the robot was when the budget ran out."""
    out = tmp_path / "run"
    s = _lockstep_run(out, "--scene", "flat", "--goal", "8,0,0", "--time-budget", "4", "--duration", "16")
    events = json.loads((out / "events.json").read_text())
    timeout = next(e for e in events if e["kind"] == "goal_timeout")
    assert timeout["distance"] > 2.0  # it was walking, a long way from the goal
    _halts(events, "time budget exhausted")
    assert not s["fell"] and not s["goal_reached"] and s["stop_reason"] == "duration", s["faults"]  # it stood on
    from mcap.reader import make_reader

    with open(out / "flight.mcap", "rb") as f:
        ticks = [json.loads(m.data) for _, ch, m in make_reader(f).iter_messages() if ch.topic == "tick"]
    t0 = ticks[0]["t"]
    halted = next(e for e in events if e["kind"] == "halted")["t"]
    modes = {tk["state"] for tk in ticks if halted + 0.1 < tk["t"] - t0 < 15.9}
    assert modes == {"STAND"}, modes  # from the halt's end to the run's


def test_teleop_cancel_halts_a_walk_in_progress(tmp_path):
    """A goal and then a cancel from the teleop client: the cancel lands while the walk is on; a second one
    while it halts leaves the halt alone."""
    endpoint = loopback_endpoint(free_port())
    out = tmp_path / "run"
    run = subprocess.Popen([sys.executable, "-m", "runtime.cli", "--sim", "--rig", "lockstep", "--seed", "0", "--scene",
                            "flat", "--duration", "30", "--out", str(out), "--no-status", "--teleop-endpoint", endpoint],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    teleop = [sys.executable, "-m", "runtime.teleop_cli", "--endpoint", endpoint, "--timeout", "60"]
    try:
        deadline = time.monotonic() + 120
        while True:  # until it stands
            st = subprocess.run([*teleop, "status"], capture_output=True, text=True, timeout=90)
            if st.returncode == 0 and json.loads(st.stdout)["state"] == "STAND":
                break
            assert time.monotonic() < deadline and run.poll() is None, st.stdout + st.stderr
            time.sleep(0.3)
        goal = subprocess.run([*teleop, "goal", "8", "0", "0"], capture_output=True, text=True, timeout=90)
        assert goal.returncode == 0, goal.stdout + goal.stderr
        # two cancels back to back from one session (a halt can end within 0.5 s: no session start between)
        session = open_session(connect=[endpoint])
        try:
            first, again = (teleop_cli.query(session, role_key("guidewalk", "operator"), wire.encode(wire.JsonMsg(
                wire.MsgType.TELEOP_REQ, {"op": "cancel", "client": client, "seq": 1}), 1), 60.0)
                for client in ("first", "again"))
        finally:
            session.close()
        assert first["accepted"] and "halting" in first["reason"], first
        assert again["accepted"] and again["reason"].startswith("already halting"), again  # the halt goes on
        run.wait(timeout=180)
    finally:
        if run.poll() is None:
            run.terminate()
            run.wait(timeout=30)
    # whether the shipped student then stands is chaotic (see RuntimeConfig.halt_s): this checks the halt
    s = json.loads((out / "summary.json").read_text())
    _halts(json.loads((out / "events.json").read_text()), "cancel from", fell=s["fell"])


def test_lockstep_refuses_the_wall_clock_parts(capsys):
    from runtime.cli import main  # in-process: refused before anything opens (the process: test_hil)

    for extra in (["--bus", "can"], ["--odometry", "lidar"]):
        assert main(["--sim", "--rig", "lockstep", *extra]) == 2
        assert "--rig lockstep runs the zenoh bus and ground-truth odometry only" in capsys.readouterr().err
    assert main(["--rig", "lockstep"]) == 2
    assert "--rig lockstep is for --sim" in capsys.readouterr().err


def test_a_dead_lockstep_emulator_stops_the_run_damped_with_the_reason(tmp_path, wait_for):
    """Simulated time that stops must not hang the runtime: the clock fails, the loop damps, the run ends."""
    endpoint, out = loopback_endpoint(free_port()), tmp_path / "run"
    emulator = subprocess.Popen([sys.executable, "-m", "sim_hw.cli", "--lockstep", "--scene", "flat", "--harness",
                                 "--endpoint", endpoint, "--prefix", "dead", "--quiet"])
    try:
        run = subprocess.Popen([sys.executable, "-m", "runtime.cli", "--sim", "--rig", "lockstep", "--connect", endpoint,
                                "--prefix", "dead", "--stand-only", "--teleop-endpoint", loopback_endpoint(free_port()),
                                "--out", str(out), "--no-status"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        wait_for(lambda: (out / "flight.mcap").exists() or run.poll() is not None, 60.0, "the runtime to start")
        time.sleep(8.0)  # standing in the harness by now (simulated time runs at 0.3-1x the wall here)
        emulator.kill()
        stdout, stderr = run.communicate(timeout=60)
    finally:
        emulator.kill()
    s = json.loads((out / "summary.json").read_text())
    assert "lockstep" in s["stop_reason"] or "control loop" in s["stop_reason"], (s["stop_reason"], stderr[-1500:])
    assert s["final_state"] == "DAMP" and s["lockstep"]["error"]


def test_the_ground_truth_height_scan_is_stamped_on_the_loop_clock():
    from runtime.exteroception import GroundTruthExteroception
    from sim_hw.scenes import build_scene

    clock = SimClock(start_ns=7_000_000_000)
    extero = GroundTruthExteroception(build_scene("flat", seed=0), clock=clock)
    stamp, scan = extero.height_scan(np.array([0.0, 0.0, 0.8]), 0.0)
    assert stamp == 7_000_000_000 and scan.shape == (187,) and np.isfinite(scan).all()
