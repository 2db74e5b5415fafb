"""The runtime on the Leju DDS bus against the emulated hardware node: faults the node or its link can
have, and what the runtime does about each (leju_sdk.md §1 behaviour, issue figures: DAMP within the
joint-state max age)."""
from __future__ import annotations

import json
import re
import subprocess
import sys
import time

import numpy as np
import pytest

from runtime.state_machine import Mode


@pytest.fixture
def leju_hil(hil_factory):
    h = hil_factory(f"leju{time.monotonic_ns() % 100000}", bus="leju")
    h.stand()
    time.sleep(0.3)
    return h


def _fault_age_ms(h, what: str) -> float:
    fault = next(f for f in h.loop.state.faults if what in f)
    return float(re.search(r"joint_state (\d+) ms", fault).group(1)), fault


def test_all_28_joints_stand_through_the_node_and_the_head_is_held(leju_hil):
    h = leju_hil
    time.sleep(1.0)
    assert h.loop.state.mode == Mode.STAND.value, h.loop.state.faults
    js = h.bus.latest()
    from drivers.robot import ROBOT

    # every joint, the CAN arms and head included, reaches the stand pose through the node's CSP drives
    err = np.abs(js.q - ROBOT.default_q)
    assert err.max() < 0.08, dict(zip(ROBOT.joint_names, np.round(err, 3)))
    health = h.bus.health()
    assert health.ok and health.counters["sent"] > 50 and health.counters["rejected"] == 0, health
    node = h.link.control("status")["leju"]
    assert node["state"] == "ready_ok" and node["commands"]["rejected"] == {}, node


def test_silent_joint_states_damp_within_the_max_age(leju_hil, wait_for):
    h = leju_hil
    h.link.control("leju_fault", state_silent=True)
    t0 = time.monotonic()
    wait_for(lambda: h.loop.state.mode == Mode.DAMP.value, 3, "DAMP after the joint states stopped")
    assert time.monotonic() - t0 < 1.5
    age_ms, fault = _fault_age_ms(h, "stale input: joint_state")
    max_age = h.cfg.watchdogs.joint_state.max_age_ms
    assert max_age - 1 <= age_ms <= max_age + 20 + 5, fault
    assert float(np.max(h.loop._last_cmd.kp)) == 0.0


def test_wrong_length_joint_states_are_counted_dropped_and_damp(leju_hil, wait_for):
    h = leju_hil
    h.link.control("leju_fault", state_length=27)
    wait_for(lambda: h.loop.state.mode == Mode.DAMP.value, 3, "DAMP after malformed joint states")
    assert h.bus.rejected["bad_length"] >= 3, h.bus.rejected
    assert any("27 entries, expected 28" in f for f in h.loop.state.faults), h.loop.state.faults


def test_hardware_error_while_standing_damps_and_names_it(leju_hil, wait_for):
    h = leju_hil
    h.link.control("leju_fault", hardware_state="error")
    wait_for(lambda: h.loop.state.mode == Mode.DAMP.value, 4, "DAMP after the node reported error")
    assert any("Leju's hardware node reports 'error'" in f for f in h.loop.state.faults), h.loop.state.faults
    # the node refuses commands while in error: our damping is counted as not_ready there, the drives hold
    node = h.link.control("status")["leju"]
    assert node["state"] == "error" and node["commands"]["rejected"].get("not_ready", 0) > 0, node


def _start_against(tmp_path, *emulator_flags: str, fault: dict | None = None) -> subprocess.CompletedProcess:
    """``guidewalk-run --sim --bus leju --stand-only`` against an emulator started with ``emulator_flags``
    (and ``fault`` injected before the runtime starts)."""
    from drivers.leju.domain import free_domain_id
    from drivers.zenoh_link import Keys, free_port, loopback_endpoint, open_session, request

    domain, endpoint = free_domain_id(), loopback_endpoint(free_port())
    emu = subprocess.Popen([sys.executable, "-m", "sim_hw.cli", "--scene", "flat", "--harness", "--endpoint", endpoint,
                            "--leju-dds", "--dds-domain", str(domain), "--quiet", *emulator_flags],
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        if fault is not None:
            with open_session(connect=[endpoint]) as s:
                request(s, Keys().sim_control, {"op": "leju_fault", **fault}, timeout_s=30.0)
        cfg = tmp_path / "cfg.json"
        cfg.write_text(json.dumps({"io": {"leju": {"ready_timeout_s": 3.0}}}))
        return subprocess.run([sys.executable, "-m", "runtime.cli", "--sim", "--connect", endpoint, "--bus", "leju",
                               "--dds-domain", str(domain), "--config", str(cfg), "--stand-only", "--duration", "20",
                               "--out", str(tmp_path / "run"), "--no-status"], capture_output=True, text=True, timeout=90)
    finally:
        emu.terminate()
        emu.wait(timeout=10)


def test_a_node_that_never_gets_ready_is_refused_with_the_reason(tmp_path):
    proc = _start_against(tmp_path, "--leju-never-ready")
    assert proc.returncode != 0
    assert "refusing to arm: Leju's hardware node reports 'initializing', not 'ready_ok' after 3 s" in proc.stderr, \
        proc.stderr[-1500:]


def test_joint_states_of_the_wrong_length_refuse_the_start_and_say_so(tmp_path):
    proc = _start_against(tmp_path, fault={"state_length": 27})
    assert proc.returncode != 0
    assert "preflight failed" in proc.stderr and "q has 27 entries, expected 28" in proc.stderr, proc.stderr[-1500:]


def test_a_hardware_stop_makes_the_node_go_limp_and_the_runtime_damps(leju_hil, wait_for):
    from drivers.leju import messages as m

    h = leju_hil
    stop = h.bus.endpoints.writer(m.TOPIC_HARDWARE_STOP, m.StringData, reliable=True)
    time.sleep(0.5)  # the node's reader matched
    sec, nsec = m.header_now()
    stop.write(m.StringData(sec, nsec, ""))  # publishStopRobot(): an empty string with the current time
    wait_for(lambda: h.link.control("status")["leju"]["state"] == "stopped", 3, "the node stopped")
    wait_for(lambda: h.loop.state.mode == Mode.DAMP.value, 5, "DAMP after the stop")
    faults = " | ".join(h.loop.state.faults)
    assert "'stopped'" in faults or "stale input: joint_state" in faults, faults
