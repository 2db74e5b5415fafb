"""The dead-man guard against the emulated Leju hardware node: the node holds a dead runtime's last
command (no timeout); ``guidewalk-guard`` replaces it with damping within its bound, and yields to a
runtime that is back and healthy. All processes real, DDS and zenoh on loopback."""
from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from drivers.leju.domain import free_domain_id
from drivers.zenoh_link import Keys, free_port, loopback_endpoint, open_session, request

# The guard's bound on this rig: the robot's 50 ms is 2.5 control periods, and on a VM with CPU steal a
# walking runtime's heartbeat went quiet for longer than that twice in a minute (the guard tripped, as it
# should). Three times the room, as the desktop rig gives the runtime's own watchdogs.
BOUND_MS = 150.0


def _status(session) -> dict:
    return request(session, Keys().sim_control, {"op": "status", "qpos": True}, timeout_s=5.0)


def _runtime(endpoint: str, domain: int, out: Path, *extra: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "runtime.cli", "--sim", "--connect", endpoint, "--bus", "leju",
                             "--dds-domain", str(domain), "--rig", "desktop", "--scene", "flat", "--out", str(out),
                             "--no-status", "--duration", "90", *extra],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def _wait(pred, timeout_s: float, what: str, proc: subprocess.Popen | None = None):
    deadline = time.monotonic() + timeout_s
    while True:
        value = pred()
        if value:
            return value
        if proc is not None and proc.poll() is not None:
            pytest.fail(f"{what}: the runtime exited with {proc.returncode}: {proc.stderr.read()[-1500:]}")
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.05)


@pytest.mark.slow
def test_guard_damps_a_killed_runtime_and_yields_to_a_healthy_one(tmp_path):
    domain, endpoint = free_domain_id(), loopback_endpoint(free_port())
    emu = subprocess.Popen([sys.executable, "-m", "sim_hw.cli", "--scene", "flat", "--harness", "--endpoint", endpoint,
                            "--leju-dds", "--dds-domain", str(domain), "--depth", "--quiet"],
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    session = open_session(connect=[endpoint])
    procs = [emu]
    try:
        _wait(lambda: _try(lambda: _status(session)), 30, "the emulator")
        leju = lambda: _status(session)["leju"]["commands"]  # noqa: E731

        # 1. without a guard, the node holds a killed runtime's stiff command (the vendor's behaviour)
        first = _runtime(endpoint, domain, tmp_path / "r1", "--stand-only")
        procs.append(first)
        _wait(lambda: leju()["last_stiff_ns"] > 0 and leju()["damping_after_stiff_ms"] is None, 40, "a stiff stand", first)
        time.sleep(1.0)
        first.send_signal(signal.SIGKILL)
        first.wait()
        time.sleep(1.0)
        held = leju()
        assert held["damping_after_stiff_ms"] is None, held  # nothing damped it: the stiff command is held

        # 2. with the guard: kill the runtime mid-walk, damping follows within the bound (the robot, which the
        # first runtime had let out of the harness, is hung back in it and the node powered up again)
        request(session, Keys().sim_control, {"op": "reset", "harness": True}, timeout_s=10.0)
        status_file = tmp_path / "guard.json"
        guard_cfg = tmp_path / "guard_config.json"
        guard_cfg.write_text(json.dumps({"guard": {"bound_ms": BOUND_MS}}))
        guard = subprocess.Popen([sys.executable, "-m", "runtime.guard", "--config", str(guard_cfg), "--dds-domain", str(domain),
                                  "--status", str(status_file)], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        procs.append(guard)
        second = _runtime(endpoint, domain, tmp_path / "r2", "--goal", "5,0,0")
        procs.append(second)
        _wait(lambda: _status(session)["qpos"][0] > 0.4, 60, "the robot walking", second)
        guard_state = json.loads(status_file.read_text())
        assert guard_state["state"] == "watching" and guard_state["trips"] == 0, guard_state
        second.send_signal(signal.SIGKILL)
        second.wait()
        killed_at = time.monotonic()
        gap = _wait(lambda: leju()["damping_after_stiff_ms"], 2.0, "damping after the kill")
        # measured on the emulator: from the runtime's last stiff command to the guard's first damping
        print(f"damping reached the node {gap:.1f} ms after the last stiff command")
        assert BOUND_MS <= gap <= BOUND_MS + 40.0, gap  # it looks every 2 ms; the rest is DDS and a loaded box
        time.sleep(0.5)
        after = leju()
        assert after["damping_after_stiff_ms"] == gap, after  # no stiff command since: the robot is damped
        guard_state = _wait(lambda: _json(status_file) if _json(status_file)["trips"] == 1 else None, 3, "the guard's trip")
        assert guard_state["state"] == "damping" and guard_state["damping_sent"] > 0, guard_state
        assert time.monotonic() - killed_at < 5

        # 3. a runtime that is back and healthy gets the robot back: the guard yields (the robot, which
        # the damping let down to the floor, is hung back in the harness and the node powered up again)
        request(session, Keys().sim_control, {"op": "reset", "harness": True}, timeout_s=10.0)
        third = _runtime(endpoint, domain, tmp_path / "r3", "--stand-only")
        procs.append(third)
        state = _wait(lambda: _json(status_file) if _json(status_file)["rearms"] == 1 else None, 40, "the guard yielding", third)
        assert state["state"] == "watching", state
    finally:
        session.close()
        for p in reversed(procs):
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
                try:
                    p.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    p.kill()


def _json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return {"trips": -1, "rearms": -1, "state": "?"}


def _try(fn):
    try:
        return fn()
    except (TimeoutError, RuntimeError):
        return None
