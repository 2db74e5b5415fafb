"""The latched e-stop end to end: ``guidewalk-run --sim`` against the emulator, an independent zenoh
client as the operator. After an e-stop the robot stays damped whatever anyone asks, until a ``reset``
with the robot still; the latch outlives a restart; a run that ends latched exits non-zero."""
from __future__ import annotations

import json
import subprocess
import sys
import time

from drivers import wire
from drivers.zenoh_link import free_port, loopback_endpoint, open_session
from runtime.roles import role_key
from runtime.teleop_cli import query

PREFIX = "latch"


def _start(out, duration: float, teleop: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "runtime.cli", "--sim", "--rig", "desktop", "--stand-only",
                             "--prefix", PREFIX, "--duration", str(duration), "--no-status", "--teleop-endpoint", teleop,
                             "--out", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _ask(session, role: str, op: str, seq: int) -> dict:
    body = {"op": op, "client": f"{op}{seq}", "seq": seq}
    return query(session, role_key(PREFIX, role), wire.encode(wire.JsonMsg(wire.MsgType.TELEOP_REQ, body), 1), 5.0)


def _status(session) -> dict:
    return _ask(session, "observer", "status", int(time.monotonic() * 1000) % 100000)["status"]


def _wait(session, pred, timeout_s: float, what: str) -> dict:
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            st = _status(session)
            if pred(st):
                return st
        except TimeoutError:
            st = None
        assert time.monotonic() < deadline, f"timed out waiting for {what}: {st}"
        time.sleep(0.1)


def test_an_estop_latches_until_reset_and_survives_a_restart(tmp_path) -> None:
    teleop = loopback_endpoint(free_port())
    run = _start(tmp_path / "run", 25.0, teleop)
    try:
        with open_session(connect=[teleop]) as op:
            _wait(op, lambda s: s["state"] == "STAND", 60, "STAND")
            assert _ask(op, "estop", "estop", 1)["accepted"]
            st = _wait(op, lambda s: s["state"] == "DAMP", 2, "DAMP")
            assert st["latched"] == "e-stop"
            for ask in ("stand", "walk"):  # any operator's stand used to undo an e-stop within 2 ms
                rep = _ask(op, "operator", ask, 2)
                assert not rep["accepted"] and "latched" in rep["reason"], rep
            time.sleep(1.0)
            assert _status(op)["state"] == "DAMP"
            rep = _ask(op, "estop", "reset", 3)  # a pendant may stop, never restart
            assert not rep["accepted"] and rep["reason"].startswith("forbidden:")
            # the robot fell limp when damped; once it lies still, an operator may reset it
            deadline = time.monotonic() + 15
            while not (rep := _ask(op, "operator", "reset", 4))["accepted"]:
                assert time.monotonic() < deadline and "moving" in rep["reason"], rep
                time.sleep(0.3)
            st = _wait(op, lambda s: s["state"] == "PASSIVE", 2, "PASSIVE")
            assert st["latched"] is None
            assert _ask(op, "estop", "estop", 5)["accepted"]  # latch again: it must outlive the process
            _wait(op, lambda s: s["state"] == "DAMP", 2, "DAMP")
        _, err = run.communicate(timeout=60)
        assert run.returncode == 1 and "DAMP latched: e-stop" in err, (run.returncode, err[-800:])
    finally:
        if run.poll() is None:
            run.kill()
    assert json.loads((tmp_path / "run" / "latch.json").read_text())["reason"] == "e-stop"

    again = _start(tmp_path / "run", 6.0, teleop)  # the same run folder: the same latch file
    try:
        with open_session(connect=[teleop]) as op:
            st = _wait(op, lambda s: s["ticks"] > 50, 60, "the restarted loop")
            assert st["state"] == "DAMP" and st["latched"] == "latched before restart: e-stop", st
        _, err = again.communicate(timeout=60)
    finally:
        if again.poll() is None:
            again.kill()
    events = json.loads((tmp_path / "run" / "events.json").read_text())
    boot = next(e for e in events if e["kind"] == "request" and e["op"] == "stand")
    assert not boot["accepted"] and "latched" in boot["reason"]
    assert again.returncode == 1


def test_a_dead_emulator_ends_the_run_at_once_non_zero_naming_it(tmp_path) -> None:
    import os
    import signal

    teleop = loopback_endpoint(free_port())
    run = _start(tmp_path / "run", 60.0, teleop)
    try:
        with open_session(connect=[teleop]) as op:
            _wait(op, lambda s: s["state"] == "STAND", 60, "STAND")
        children = subprocess.run(["pgrep", "-P", str(run.pid), "-f", "sim_hw.cli"], capture_output=True,
                                  text=True).stdout.split()
        assert len(children) == 1, children  # the emulator (the flight recorder's process is the other child)
        os.kill(int(children[0]), signal.SIGKILL)
        t0 = time.monotonic()
        _, err = run.communicate(timeout=30)
        elapsed = time.monotonic() - t0
    finally:
        if run.poll() is None:
            run.kill()
    assert run.returncode == 1 and "the emulator exited with code -9" in err, (run.returncode, err[-800:])
    assert "Traceback" not in err and elapsed < 8.0, (elapsed, err[-800:])
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["stop_reason"] == "the emulator exited with code -9"
