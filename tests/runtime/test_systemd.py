"""sd_notify over real AF_UNIX datagram sockets, watchdog pinging, unit rendering, RT requests."""
from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import uuid
from pathlib import Path
from typing import Iterator

import pytest

from runtime.systemd import SdNotifier, WatchdogPinger, render_unit, request_realtime, watchdog_interval_s


def _receiver(address: str) -> socket.socket:
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind("\0" + address[1:] if address.startswith("@") else address)
    s.settimeout(2.0)
    return s


@pytest.fixture(params=["path", "abstract"])
def notify_socket(request, monkeypatch) -> Iterator[tuple[str, socket.socket]]:
    """A bound receiver and $NOTIFY_SOCKET pointing at it (short /tmp path: sun_path is ~108 bytes)."""
    tmp = tempfile.mkdtemp(prefix="sdn")
    address = os.path.join(tmp, "notify") if request.param == "path" else f"@gw-test-{uuid.uuid4().hex}"
    rx = _receiver(address)
    monkeypatch.setenv("NOTIFY_SOCKET", address)
    yield address, rx
    rx.close()
    shutil.rmtree(tmp)


def test_messages_arrive_in_order(notify_socket) -> None:
    _, rx = notify_socket
    n = SdNotifier()
    assert n.active
    assert n.ready() and n.status("walking 0.4 m/s") and n.watchdog() and n.stopping()
    got = [rx.recv(4096) for _ in range(4)]
    assert got == [b"READY=1", b"STATUS=walking 0.4 m/s", b"WATCHDOG=1", b"STOPPING=1"]
    assert (n.sent, n.failures) == (4, 0)
    n.close()


def test_notify_multiple_keys_one_datagram(notify_socket) -> None:
    _, rx = notify_socket
    n = SdNotifier()
    assert n.notify(READY=1, STATUS="two\nlines", MAINPID=os.getpid())
    assert rx.recv(4096) == f"READY=1\nSTATUS=two lines\nMAINPID={os.getpid()}".encode()
    assert not n.notify()


def test_inactive_without_socket(monkeypatch) -> None:
    monkeypatch.delenv("NOTIFY_SOCKET", raising=False)
    n = SdNotifier()
    assert not n.active
    assert not n.ready() and not n.watchdog()
    assert (n.sent, n.failures) == (0, 0)


def test_missing_receiver_counts_failures_never_raises(monkeypatch) -> None:
    monkeypatch.setenv("NOTIFY_SOCKET", f"/tmp/no-such-dir-{uuid.uuid4().hex}/notify")
    n = SdNotifier()
    assert not n.ready() and not n.status("x")
    assert (n.sent, n.failures) == (0, 2)
    n2 = SdNotifier(f"@gw-nobody-{uuid.uuid4().hex}")
    assert not n2.watchdog() and n2.failures == 1


def test_watchdog_interval_from_env(monkeypatch) -> None:
    monkeypatch.delenv("WATCHDOG_PID", raising=False)
    monkeypatch.delenv("WATCHDOG_USEC", raising=False)
    assert watchdog_interval_s() is None
    monkeypatch.setenv("WATCHDOG_USEC", "2000000")
    assert watchdog_interval_s() == pytest.approx(1.0)
    monkeypatch.setenv("WATCHDOG_PID", str(os.getpid()))
    assert watchdog_interval_s() == pytest.approx(1.0)
    monkeypatch.setenv("WATCHDOG_PID", str(os.getpid() + 1))
    assert watchdog_interval_s() is None
    monkeypatch.setenv("WATCHDOG_PID", str(os.getpid()))
    for bad in ("0", "-5", "soon", ""):
        monkeypatch.setenv("WATCHDOG_USEC", bad)
        assert watchdog_interval_s() is None


def test_pinger_only_while_healthy_and_at_interval(notify_socket, monkeypatch) -> None:
    _, rx = notify_socket
    monkeypatch.setenv("WATCHDOG_USEC", "250000")
    monkeypatch.setenv("WATCHDOG_PID", str(os.getpid()))
    now = [0.0]
    p = WatchdogPinger(SdNotifier(), clock=lambda: now[0])
    assert p.interval_s == 0.125
    sent = []
    for step in range(40):  # slow loop at 32 Hz (exact binary times); control loop stalls for steps 10..19
        now[0] = step / 32
        sent.append(p.tick(healthy=not 10 <= step < 20))
    assert [i for i, s in enumerate(sent) if s] == [0, 4, 8, 20, 24, 28, 32, 36]
    assert p.pings == 8
    rx.settimeout(0.2)
    assert [rx.recv(64) for _ in range(8)] == [b"WATCHDOG=1"] * 8
    with pytest.raises(socket.timeout):
        rx.recv(64)


def test_pinger_idle_without_watchdog(notify_socket, monkeypatch) -> None:
    monkeypatch.delenv("WATCHDOG_USEC", raising=False)
    p = WatchdogPinger(SdNotifier())
    assert p.interval_s is None
    assert not any(p.tick(True) for _ in range(10))


REQUIRED = [
    "[Unit]", "[Service]", "[Install]", "Type=notify", "NotifyAccess=main", "WatchdogSec=2000ms",
    "Restart=on-failure", "RestartSec=", "StartLimitIntervalSec=", "StartLimitBurst=",
    "CPUSchedulingPolicy=fifo", "CPUSchedulingPriority=80", "CPUSchedulingResetOnFork=true",
    "CPUAffinity=2-3", "LimitRTPRIO=99", "LimitMEMLOCK=infinity", "KillSignal=SIGINT", "TimeoutStopSec=",
    "After=network-online.target", "Wants=network-online.target", "WantedBy=multi-user.target",
    "Description=", "User=root", "WorkingDirectory=/tmp",
]


def _unit(**kw) -> str:
    kw.setdefault("exec_start", f"{sys.executable} -m runtime --config /etc/guidewalk/robot.json")
    return render_unit(**kw)


def test_render_unit_directives() -> None:
    text = _unit(user="root", fifo_priority=80, cpu_affinity="2-3", working_dir="/tmp",
                 environment={"GW_MODE": "robot", "GW_NOTE": 'say "hi" 100%'})
    lines = text.splitlines()
    for d in REQUIRED:
        assert any(line.startswith(d) for line in lines), d
    assert 'Environment="GW_NOTE=say \\"hi\\" 100%%"' in lines
    assert lines.index("[Unit]") < lines.index("StartLimitBurst=5") < lines.index("[Service]")
    plain = _unit().splitlines()
    assert not any(line.startswith(("CPUScheduling", "CPUAffinity", "User=")) for line in plain)
    assert "WatchdogSec=500ms" in _unit(watchdog_s=0.5)


def test_render_unit_rejects_bad_values() -> None:
    for kw in ({"fifo_priority": 0}, {"fifo_priority": 100}, {"watchdog_s": 0},
               {"environment": {"A": "x\nExecStartPre=/bin/evil"}}, {"exec_start": "/bin/true\nUser=root"}):
        with pytest.raises(ValueError):
            _unit(**kw)


@pytest.mark.parametrize("kw", [{}, {"user": "root", "fifo_priority": 80, "cpu_affinity": "0-1",
                                     "working_dir": "/tmp", "environment": {"A": 'b "c" 5%'}}])
def test_render_unit_passes_systemd_analyze(tmp_path: Path, kw: dict) -> None:
    analyze = shutil.which("systemd-analyze")
    if analyze is None:
        pytest.skip("systemd-analyze not installed")
    unit = tmp_path / "guidewalk-test.service"
    unit.write_text(_unit(**kw))
    r = subprocess.run([analyze, "verify", "--man=no", str(unit)], capture_output=True, text=True, timeout=30)
    ours = [line for line in (r.stdout + r.stderr).splitlines() if "guidewalk-test" in line]
    assert r.returncode == 0 and not ours, r.stdout + r.stderr  # unknown keys are only warned about


def _in_thread(priority: int | None, cpus: list[int] | None) -> dict:
    """Run in a throwaway thread: scheduling and affinity are per thread, keep the test runner as is."""
    out: dict = {}
    t = threading.Thread(target=lambda: out.update(request_realtime(priority, cpus)))
    t.start()
    t.join(10)
    return out


def _well_formed(r: dict) -> None:
    assert set(r) == {"rt_requested", "rt_granted", "affinity_requested", "affinity_granted", "errors"}
    assert isinstance(r["rt_granted"], bool) and isinstance(r["affinity_granted"], bool)
    assert isinstance(r["errors"], list) and all(isinstance(e, str) for e in r["errors"])


def test_request_realtime_report() -> None:
    cpus = sorted(os.sched_getaffinity(0))
    r = _in_thread(10, cpus)
    _well_formed(r)
    assert r["rt_requested"] == 10 and r["affinity_requested"] == cpus
    assert r["affinity_granted"]
    assert r["rt_granted"] or any("SCHED_FIFO" in e for e in r["errors"])
    print("request_realtime here:", r)


def test_request_realtime_never_raises() -> None:
    nothing = _in_thread(None, None)
    _well_formed(nothing)
    assert nothing["errors"] == [] and not nothing["rt_granted"] and not nothing["affinity_granted"]
    bad = _in_thread(500, [1 << 20])
    _well_formed(bad)
    assert not bad["rt_granted"] and not bad["affinity_granted"] and len(bad["errors"]) == 2


def test_the_printed_unit_is_sandboxed_scores_medium_or_better_and_takes_the_config(tmp_path: Path) -> None:
    analyze = shutil.which("systemd-analyze")
    if analyze is None:
        pytest.skip("systemd-analyze not installed")
    cfg = tmp_path / "runtime.json"
    cfg.write_text('{"rt_priority": 80, "cpu_affinity": [2, 3]}')
    proc = subprocess.run([sys.executable, "-m", "runtime.cli", "--config", str(cfg), "--print-service"],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    for line in ("User=guidewalk", "CPUAffinity=2 3", "AmbientCapabilities=CAP_SYS_NICE CAP_IPC_LOCK",
                 "CapabilityBoundingSet=CAP_SYS_NICE CAP_IPC_LOCK", "NoNewPrivileges=yes", "ProtectSystem=strict",
                 "StateDirectory=guidewalk"):
        assert line in lines, line
    assert not any(line.startswith("CPUSchedulingPolicy") for line in lines)  # FIFO is the control thread's alone
    assert f"--config {cfg.resolve()}" in proc.stdout
    unit = tmp_path / "guidewalk.service"
    unit.write_text(proc.stdout)
    r = subprocess.run([analyze, "security", "--offline=true", "--no-pager", str(unit)], capture_output=True,
                       text=True, timeout=60)
    import re

    m = re.search(r"Overall exposure level for guidewalk.service: ([0-9.]+)", r.stdout + r.stderr)
    assert m, r.stdout[-500:] + r.stderr[-500:]
    assert float(m.group(1)) <= 5.0, r.stdout


def test_the_guard_has_its_own_unit_started_before_the_runtime_which_wants_it(tmp_path: Path) -> None:
    cfg = tmp_path / "runtime.json"
    cfg.write_text('{"guard": {"rt_priority": 70}}')
    guard = subprocess.run([sys.executable, "-m", "runtime.guard", "--config", str(cfg), "--print-service"],
                           capture_output=True, text=True, timeout=60)
    assert guard.returncode == 0, guard.stderr
    lines = guard.stdout.splitlines()
    for line in ("Type=notify", "Before=guidewalk.service", "CPUSchedulingPolicy=fifo", "CPUSchedulingPriority=70",
                 "User=guidewalk", "Restart=on-failure", "WatchdogSec=1000ms", "NoNewPrivileges=yes"):
        assert line in lines, line
    assert f"-m runtime.guard --config {cfg.resolve()}" in guard.stdout
    runtime = subprocess.run([sys.executable, "-m", "runtime.cli", "--config", str(cfg), "--print-service"],
                             capture_output=True, text=True, timeout=60)
    assert "After=network-online.target guidewalk-guard.service" in runtime.stdout.splitlines()
    assert "Wants=network-online.target guidewalk-guard.service" in runtime.stdout.splitlines()
    direct = tmp_path / "direct.json"
    direct.write_text('{"io": {"joint_bus": "direct", "imu": "xsens"}}')
    runtime = subprocess.run([sys.executable, "-m", "runtime.cli", "--config", str(direct), "--print-service"],
                             capture_output=True, text=True, timeout=60)
    assert "guidewalk-guard" not in runtime.stdout  # no hardware node holding commands: no guard needed
    bad = tmp_path / "bad.json"
    bad.write_text('{"guard": {"bound_ms": 5000}}')
    proc = subprocess.run([sys.executable, "-m", "runtime.guard", "--config", str(bad), "--print-service"],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "guard.bound_ms = 5000 is outside [10, 500]" in proc.stderr, proc.stderr


@pytest.mark.skipif((os.cpu_count() or 1) < 2, reason="needs two CPUs: one for the runtime's threads, one for the rest")
def test_python_threads_go_onto_their_cpus_native_threads_and_children_off_them() -> None:
    """In a process of its own (affinity is per thread; the test's must stay as it is): every Python thread
    but the kept one lands on CPU 1; zenoh's native threads, the child and the grandchild on the others."""
    code = (
        "import os, subprocess, sys, threading, time, json\n"
        "from drivers.zenoh_link import open_session\n"
        "from runtime.systemd import pin_runtime_threads\n"
        "session = open_session()\n"
        "stop = threading.Event()\n"
        "worker = threading.Thread(target=stop.wait); worker.start()\n"
        "kept = threading.Thread(target=stop.wait); kept.start()\n"
        "child = subprocess.Popen([sys.executable, '-c', 'import subprocess, sys, time; "
        "subprocess.Popen([sys.executable, \"-c\", \"import time; time.sleep(30)\"]); time.sleep(30)'])\n"
        "time.sleep(1.0)\n"
        "python = {t.native_id for t in threading.enumerate()}\n"
        "report = pin_runtime_threads([1], keep={kept.native_id}, python_threads=python)\n"
        "aff = lambda tid: sorted(os.sched_getaffinity(tid))\n"
        "native = [int(t) for t in os.listdir('/proc/self/task') if int(t) not in python]\n"
        "print(json.dumps({'report': report, 'main': aff(0), 'worker': aff(worker.native_id), "
        "'kept': aff(kept.native_id), 'native': [aff(t) for t in native], "
        "'children': [aff(c) for c in report['children_moved']]}))\n"
        "stop.set(); [subprocess.run(['kill', str(c)]) for c in report['children_moved']]\n"
        "session.close()\n")
    import json

    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    everything = sorted(range(os.cpu_count()))
    others = [x for x in everything if x != 1]
    assert out["main"] == out["worker"] == [1] and out["kept"] == everything, out
    assert out["native"] and all(n == others for n in out["native"]), out  # zenoh's I/O threads
    assert out["report"]["native_threads_moved"] == len(out["native"]), out
    assert len(out["report"]["children_moved"]) == 2 and not out["report"]["errors"], out
    assert all(c == others for c in out["children"]), out


def test_with_runtime_cpus_the_unit_leaves_the_process_every_cpu(tmp_path: Path) -> None:
    cfg = tmp_path / "runtime.json"
    cfg.write_text('{"rt_priority": 80, "cpu_affinity": [2], "runtime_cpus": [2]}')
    from runtime.arguments import parse_args, service_unit
    from runtime.config import load_config

    unit = service_unit(parse_args(["--config", str(cfg), "--print-service"]), load_config(cfg))
    assert not any(line.startswith("CPUAffinity") for line in unit.splitlines())  # the runtime places its own
