"""Hardware-in-the-loop runtime tests against a real emulator subprocess over zenoh loopback."""
from __future__ import annotations

import json
import socket
import subprocess
import sys
import time

import numpy as np
import pytest


def test_guidewalk_run_sim_writes_the_run_folder(tmp_path, sim_rig):
    out = tmp_path / "run"
    proc = subprocess.run([sys.executable, "-m", "runtime.cli", "--sim", *sim_rig.runtime_args, "--stand-only", "--scene", "flat", "--duration", "6",
                           "--out", str(out), "--no-status"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "--stand-only: no policy loaded, STAND only" in proc.stdout
    s = json.loads((out / "summary.json").read_text())
    for key in ("ticks", "overruns", "lateness_ms", "inference_ms", "sensor_to_command_ms", "final_state", "fell",
                "goal_reached", "time_to_goal_s", "path_length_m", "min_obstacle_distance_m"):
        assert key in s
    assert s["final_state"] == "DAMP" and s["fell"] is False and s["ticks"] > 200
    emu = s["emulator"]  # the emulator's pacing, read before the shutdown
    assert emu["sim_time_s"] > 5.0 and emu["counters"]["cmd_applied"] > 200 and emu["max_lateness_ms"] >= 0.0
    assert emu["counters"]["resyncs"] >= 0 and 0.0 < emu["rtf_last_s"] < 2.0
    assert (out / "trajectory.png").stat().st_size > 1000 and (out / "jitter.png").exists()
    from mcap.reader import make_reader

    with open(out / "flight.mcap", "rb") as f:
        topics = [ch.topic for _, ch, _ in make_reader(f).iter_messages()]
    assert topics.count("tick") == s["ticks"]
    assert topics.count("event") >= 3


def test_bad_config_is_rejected(tmp_path, capsys):
    """Refused before anything opens, exit status 2 naming the problem: the process once, then the same
    ``main`` in-process for the rest (each subprocess costs a few seconds of imports)."""
    from runtime.cli import main

    bad = tmp_path / "cfg.json"
    bad.write_text(json.dumps({"rate_hz": 50, "safety": {"max_tilt": 0.5}}))
    proc = subprocess.run([sys.executable, "-m", "runtime.cli", "--sim", "--config", str(bad)],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "unknown keys ['max_tilt']" in proc.stderr
    cases = [(["--sim", "--goal", "1,nan,0"], "finite"),
             (["--sim", "--stand-only", "--goal", "1,0,0"], "--stand-only excludes"),
             (["--rig", "desktop"], "--rig desktop is for --sim")]
    for params, why in (('{"ofset": 0.2}', "has no parameter(s) ['ofset']"), ("[0.2]", "must be a JSON object"),
                        ('{"offset": "left"}', "must be finite numbers"), ('{"offset": 2.0}', "must cross the line")):
        cases.append((["--sim", "--scene", "detour", "--scene-params", params], why))
    for argv, why in cases:
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert why in err, (argv, err[-500:])


def _runtime_output(run: subprocess.Popen, out) -> str:
    if run.poll() is None:
        run.terminate()
    stdout, stderr = run.communicate(timeout=30)
    events = (out / "events.json").read_text() if (out / "events.json").exists() else ""
    return f"\nruntime stdout: {stdout[-1500:]}\nstderr: {stderr[-1500:]}\nevents: {events[-3000:]}"


def test_teleop_estop_and_bad_requests_through_the_running_runtime(tmp_path, sim_rig):
    from drivers.zenoh_link import free_port, loopback_endpoint

    endpoint = loopback_endpoint(free_port())
    out = tmp_path / "run"
    run = subprocess.Popen([sys.executable, "-m", "runtime.cli", "--sim", *sim_rig.runtime_args, "--stand-only", "--scene", "flat", "--duration", "40",
                            "--out", str(out), "--no-status", "--teleop-endpoint", endpoint, "--prefix", "tele"],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    teleop = [sys.executable, "-m", "runtime.teleop_cli", "--endpoint", endpoint, "--prefix", "tele", "--timeout", "60"]
    try:
        deadline = time.monotonic() + 60
        port = int(endpoint.rsplit(":", 1)[1])
        while True:  # the runtime claims its teleop endpoint first thing; wait for it to listen
            try:
                socket.create_connection(("127.0.0.1", port), timeout=1).close()
                break
            except OSError:
                assert time.monotonic() < deadline and run.poll() is None, "the runtime never listened for teleop"
                time.sleep(0.2)
        while True:
            st = subprocess.run([*teleop, "status"], capture_output=True, text=True, timeout=60)
            if st.returncode == 0 and json.loads(st.stdout)["state"] == "STAND":
                break
            assert time.monotonic() < deadline and run.poll() is None, st.stdout + st.stderr + _runtime_output(run, out)
            time.sleep(1.0)
        bad = subprocess.run([*teleop, "goal", "1e9", "0", "0"], capture_output=True, text=True, timeout=60)
        assert bad.returncode == 1 and "out_of_bounds" in bad.stderr
        refused = subprocess.run([*teleop, "goal", "2", "0", "0"], capture_output=True, text=True, timeout=60)
        assert refused.returncode == 1 and "no trained policy" in refused.stderr
        st = json.loads(subprocess.run([*teleop, "status"], capture_output=True, text=True, timeout=60).stdout)
        assert st["state"] == "STAND", f"{st}{_runtime_output(run, out)}"  # rejected requests change nothing
        stop = subprocess.run([*teleop, "estop"], capture_output=True, text=True, timeout=60)
        assert stop.returncode == 0
        st = json.loads(subprocess.run([*teleop, "status"], capture_output=True, text=True, timeout=60).stdout)
        assert st["state"] == "DAMP" and st["latched"] == "e-stop", st  # held until a reset, the run goes on
        run.terminate()
        _, err = run.communicate(timeout=60)
        assert run.returncode == 1 and "DAMP latched: e-stop" in err, err[-1000:]  # it ended latched
    finally:
        if run.poll() is None:
            run.terminate()  # the runtime damps, writes its run folder and stops its emulator
            run.wait(timeout=30)
    s = json.loads((out / "summary.json").read_text())
    assert s["final_state"] == "DAMP" and "e-stop" in s["faults"]


def test_sd_notify_sequence_from_guidewalk_run(tmp_path, sim_rig):
    """READY=1 after preflight, STATUS= while running, STOPPING=1 at the end, on a real AF_UNIX socket."""
    path = str(tmp_path / "notify.sock")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(path)
    sock.settimeout(60)
    proc = subprocess.Popen([sys.executable, "-m", "runtime.cli", "--sim", *sim_rig.runtime_args, "--stand-only", "--scene", "flat", "--duration", "4",
                             "--out", str(tmp_path / "run"), "--no-status"],
                            env={**__import__("os").environ, "NOTIFY_SOCKET": path, "WATCHDOG_USEC": "1000000"},
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    messages = []
    try:
        while not any("STOPPING=1" in m for m in messages):
            messages.append(sock.recv(4096).decode())
    finally:
        proc.wait(timeout=60)
        sock.close()
    kinds = [m.split("=", 1)[0] for m in messages]
    assert kinds[0] == "READY" and kinds[-1] == "STOPPING"
    assert "STATUS" in kinds and "WATCHDOG" in kinds
    assert kinds.index("WATCHDOG") > kinds.index("READY")


@pytest.mark.parametrize("perception", ["process", "inline"])
def test_lidar_and_depth_feed_the_runtime_end_to_end(tmp_path, perception, sim_rig):
    """Emulated MID-360 (Livox UDP) -> odometry -> elevation map -> the height scan the policy would see,
    with the LiDAR chain in its own process (the default, over zenoh) or inside the runtime."""
    out = tmp_path / "run"
    proc = subprocess.run([sys.executable, "-m", "runtime.cli", "--sim", *sim_rig.runtime_args, "--scene", "course", "--odometry", "lidar",
                           "--perception", perception, "--duration", "8", "--out", str(out), "--no-status"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    s = json.loads((out / "summary.json").read_text())
    ext = s["exteroception"]
    assert s["fell"] is False
    # 10 Hz frames for ~8 s: quiet runs map 60-75 of them, one beside a training run 10 (the chain skips
    # frames it cannot keep up with)
    assert ext["health"]["terrain"]["scans"] > 8, ext
    # standing at the course's start (its room's walls pin x, y and yaw; an open floor would not): in its
    # own process quiet runs gave 0.24-0.27 cm odometry error and 0.5-0.6 cm height-scan RMSE at the
    # emulator's 60k pts/s (1.0-2.2 cm and 1.4-3.0 cm before the course had its room). Inline, sharing the runtime's GIL, most scans come out degenerate and the error
    # was 0.07-1.2 m: that mode only has to deliver the data.
    assert np.isfinite(ext["odometry_error_m"]) and np.isfinite(ext["height_scan_rmse_m"])
    if perception == "process":
        assert ext["odometry_error_m"] < 0.1
        # the bound for flat ground (the course's start), while the robot stands. The terrain prior
        # anchors the unseen cells (~80 % of the scan) at the nominal standing height under the base, so a
        # robot that damped and sagged 9 cm reads ~12 cm off: on a loaded box a stale input (joint state
        # late by over the rig's 300 ms) can damp it, and then only the odometry is held to a bound
        stood = s["faults"] == []  # (final_state is DAMP after any run: the shutdown damps)
        if stood:
            assert ext["height_scan_rmse_m"] < 0.03, ext
        else:
            assert all(f.startswith("stale input") for f in s["faults"]), s["faults"]
    assert ext["health"]["depth"]["counters"]["decoded"] > 20  # 30 Hz depth over zenoh: ~240 quiet, 38 loaded


def test_walk_path_runs_the_policy_and_stands_when_the_budget_runs_out(tmp_path):
    """WALK with an exported policy (a zero-action fixture: it holds the default pose at the hold gains the
    contract carries): observations from the ground-truth pose, scene heights and the emulated depth camera,
    inference every tick, then STAND once the goal's time budget (plus grace) is spent. In lockstep: what
    is checked is what the policy saw and when, which a loaded box must not blur (on a VM with CPU steal
    the wall-clock run fell a third of its ticks behind)."""
    from drivers.robot import ROBOT
    from policy.contract import DEFAULT_CONTRACT
    from policy.export import export_policy
    from policy.networks import StudentNet

    torch = pytest.importorskip("torch")
    net = StudentNet()
    with torch.no_grad():
        net.mlp[-1].weight.zero_()
        net.mlp[-1].bias.zero_()
    contract = DEFAULT_CONTRACT.with_gains(ROBOT.hold_kp, ROBOT.hold_kd)
    policy = export_policy(net, tmp_path / "zero.pt", contract, provenance={"what": "zero-action test fixture"})
    out = tmp_path / "run"
    proc = subprocess.run([sys.executable, "-m", "runtime.cli", "--sim", "--rig", "lockstep", "--scene", "flat", "--policy", str(policy),
                           "--goal", "5,0,0", "--time-budget", "2", "--duration", "9", "--out", str(out), "--no-status",
                           "--foxglove", "0"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    s = json.loads((out / "summary.json").read_text())
    events = json.loads((out / "events.json").read_text())
    walk = [e for e in events if e["kind"] == "request" and e["op"] == "walk"]
    assert walk and walk[0]["accepted"], events
    assert any(e["kind"] == "goal_timeout" for e in events), [e["kind"] for e in events]
    assert s["fell"] is False and s["inference_ms"]["p50"] is not None
    assert s["exteroception"]["health"]["depth"]["counters"]["decoded"] > 30
    # the flight recorder keeps what the policy saw: its gait clock starts at phase 0 with WALK and runs on
    # the tick clock (0.02 s per tick of a 0.8 s cycle), as the training env's does
    from mcap.reader import make_reader

    with open(out / "flight.mcap", "rb") as f:
        messages = [(ch.topic, m) for _, ch, m in make_reader(f).iter_messages()]
    ticks = [json.loads(m.data) for topic, m in messages if topic == "tick"]
    # the Foxglove topics, served live (--foxglove) and recorded: what the policy saw, every fifth tick
    from runtime import foxglove_topics as ft

    topics = [topic for topic, _ in messages]
    assert s["foxglove"]["url"].startswith("ws://127.0.0.1:") and s["foxglove"]["errors"] == 0
    assert topics.count(ft.TOPIC_TF) == topics.count(ft.TOPIC_JOINTS) == len(ticks)
    walking = sum(t.get("obs") is not None for t in ticks)
    assert walking > 50 and 0.15 * walking <= topics.count(ft.TOPIC_DEPTH) <= 0.25 * walking + 1
    assert topics.count(ft.TOPIC_SCAN) == topics.count(ft.TOPIC_DEPTH) and topics.count(ft.TOPIC_GOAL) > 0
    walked = [(t["t"], t["obs"]) for t in ticks if t.get("obs") is not None]
    assert len(walked) > 50 and len(walked[0][1]) == contract.proprio_size
    t0 = walked[0][0]
    for t, obs in walked[:100]:
        angle = 2 * np.pi * (round((t - t0) / 0.02) * 0.02 / 0.8)
        np.testing.assert_allclose(obs[-2:], [np.sin(angle), np.cos(angle)], atol=1e-5)
