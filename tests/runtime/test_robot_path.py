"""``guidewalk-run`` without ``--sim``: the robot path from a validated config, against the emulator.

The emulator stands in for the hardware on loopback: its CAN motors over socketcand (python-can's
client, as on the robot's socketcan), its IMU as an Xsens MTi on a pseudo-terminal (the real serial
driver), its MID-360 over Livox UDP into the perception service, depth over zenoh, and (the one
stand-in the robot lacks) the EtherCAT joints over its zenoh link."""
from __future__ import annotations

import json
import socket
import subprocess
import sys
import time

import pytest

from drivers.zenoh_link import Keys, free_port, loopback_endpoint, open_session, request
from runtime.config import load_config


def _free_udp_ports(n: int) -> list[int]:
    socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(n)]
    for s in socks:
        s.bind(("127.0.0.1", 0))
    ports = [s.getsockname()[1] for s in socks]
    for s in socks:
        s.close()
    return ports


def test_direct_buses_without_ethercat_refuse_naming_the_ethercat_joints(tmp_path):
    path = tmp_path / "cfg.json"
    path.write_text(json.dumps({"io": {"joint_bus": "direct", "imu": "xsens"}}))
    proc = subprocess.run([sys.executable, "-m", "runtime.cli", "--config", str(path), "--out", str(tmp_path / "run"),
                           "--no-status"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert "no EtherCAT backend exists" in proc.stderr and "leg_l1_joint" in proc.stderr and "zarm_r1_joint" in proc.stderr


@pytest.mark.parametrize("io, match", [
    ({"imu": "mpu6050"}, "io.imu must be one of"),
    ({"can_channels": [{"name": "c", "interface": "udp_multicast", "channel": "x"}]}, "never udp_multicast"),
    ({"can_channels": []}, "non-empty list"),
    ({"can_channels": [{"name": "can0", "interface": "socketcan", "channel": "can0", "bitrate": "1M"}]}, "bit rate"),
    ({"lidar_point_port": 0}, r"io.lidar_point_port = 0 is outside \[1, 65535\]"),
    ({"gpu": True}, "unknown keys"),
    ({"joint_bus": "ethercat"}, "io.joint_bus must be one of"),
    ({"imu": "xsens"}, "the hardware node owns the IMU's serial port"),
    ({"joint_bus": "direct"}, "io.imu 'leju' reads the hardware node's IMU"),
    ({"leju": {"domain_id": 300}}, r"io.leju.domain_id = 300 is outside \[0, 232\]"),
    ({"leju": {"interface": "eth0; reboot"}}, "DDS interface must be an address or an interface name"),
    ({"leju": {"peers": ["robot.local"]}}, "must be an IP address"),
    ({"leju": {"ready_timeout_s": 0}}, r"io.leju.ready_timeout_s = 0 is outside"),
])
def test_bad_io_config_is_rejected_with_the_key(tmp_path, io, match):
    path = tmp_path / "cfg.json"
    path.write_text(json.dumps({"io": io}))
    with pytest.raises(ValueError, match=match):
        load_config(path)


def test_robot_path_stands_against_the_emulator(tmp_path, sim_rig):
    ep = loopback_endpoint(free_port())
    point_port, imu_port = _free_udp_ports(2)
    emu = subprocess.Popen([sys.executable, "-m", "sim_hw.cli", "--scene", "flat", "--endpoint", ep, "--can-port", "0",
                            "--xsens-pty", "--lidar-ports", str(point_port), str(imu_port), "--lidar-rate", "5000",
                            "--motor-timeout-ms", str(sim_rig.motor_timeout_ms), "--harness", "--quiet", "--exit-with-parent"])
    session = open_session(connect=[ep])
    try:
        status = None
        deadline = time.monotonic() + 30
        while status is None:
            try:
                status = request(session, Keys().sim_control, {"op": "status"}, timeout_s=2.0)
            except TimeoutError:
                assert time.monotonic() < deadline and emu.poll() is None, "emulator did not come up"
        # the emulator, the perception service, the runtime and pytest share 2 cores here: the rig's slack
        # (conftest.SimRig) for stale inputs, overruns and motor timeouts. No depth frames are served: only
        # WALK needs them, and rendering would take a core
        cfg = {**sim_rig.config, "io": {"joint_bus": "direct", "can_channels": [{"name": "can0", "interface": "socketcand", "channel": "can0",
                                        "options": {"host": "127.0.0.1", "port": status["can_port"], "tcp_tune": True}}],
                      "ethercat": "zenoh", "imu": "xsens", "imu_device": status["xsens_device"],
                      "lidar_host": "127.0.0.1", "lidar_point_port": point_port, "lidar_imu_port": imu_port,
                      "perception": "process", "depth": "zenoh", "zenoh_endpoint": ep}}
        path = tmp_path / "robot.json"
        path.write_text(json.dumps(cfg))
        out = tmp_path / "run"
        proc = subprocess.run([sys.executable, "-m", "runtime.cli", "--config", str(path), "--duration", "6",
                               "--stand-only", "--out", str(out), "--no-status"], capture_output=True, text=True, timeout=120)
        assert proc.returncode == 0, proc.stderr[-3000:]
        s = json.loads((out / "summary.json").read_text())
        events = json.loads((out / "events.json").read_text())
        assert s["fell"] is False and s["faults"] == [] and s["ticks"] > 150  # 6 s at 50 Hz; a loaded CI box ran 35 Hz
        stand = [e for e in events if e["kind"] == "request" and e["op"] == "stand"]
        assert stand and stand[0]["accepted"]
        pre = next(e for e in events if e["kind"] == "preflight")
        assert pre["imu"] and pre["joint_state"] and pre["odometry_source"].startswith("lidar_odometry")
        bus = next(e for e in events if e["kind"] == "joint_bus")
        assert bus["ethercat"] == "zenoh" and len(bus["can"]) == 14
    finally:
        session.close()
        emu.terminate()
        emu.wait(timeout=10)
