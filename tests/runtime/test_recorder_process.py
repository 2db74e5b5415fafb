"""The flight recorder in its own process: what the control thread records reaches the MCAP whole, a
dump holds the ticks up to the fault, a dead recorder costs the recording and never the caller, a
Foxglove port in use refuses to start, and a killed parent still leaves a finished file."""
from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest
from mcap.reader import make_reader

from runtime import foxglove_topics as ft
from runtime.recorder import is_finished
from runtime.recorder_process import RecorderError, RecorderProcess


def tick(i: int) -> dict:
    return dict(t=i * 0.02, state="WALK", q=np.full(28, i, float), targets=np.zeros(28), kp=np.ones(28),
                base=(0.0, 0.0, 0.8, 1.0, 0.0, 0.0, 0.0), goal=(1.0, 0.0, 0.0), goal_distance=1.0,
                action=np.zeros(26), lateness_ms=0.01, pose=(0.0, 0.0, 0.0), faults=[])


def topics(path) -> dict[str, int]:
    with open(path, "rb") as f:
        counts: dict[str, int] = {}
        for _, channel, _ in make_reader(f).iter_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
    return counts


def test_ticks_events_and_a_dump_reach_the_files(tmp_path):
    rec = RecorderProcess(tmp_path / "flight.mcap", perception_every=5)
    images = {"height_scan": np.zeros(187, np.float32), "depth": np.zeros((18, 32), np.float32)}
    for i in range(100):
        rec.record_tick(perception=images, **tick(i))
    rec.record_event("fault", reason="joint over temperature", bad=lambda: 0)  # an unpicklable value costs itself
    dump = rec.dump("joint over temperature")
    assert dump is not None and dump.exists()
    with open(dump, "rb") as f:
        ticks = [m for _, c, m in make_reader(f).iter_messages() if c.topic == "tick"]
    assert len(ticks) == 100  # every tick recorded before the dump was asked for is in it
    rec.close()
    s = rec.stats
    assert s["process"] == "closed" and s["ticks"] == 100 and s["dropped"] == 0 and s["unserialisable"] == 1
    counts = topics(tmp_path / "flight.mcap")
    assert counts["tick"] == 100 and counts["event"] == 2  # the fault and the dump's note
    assert counts[ft.TOPIC_DEPTH] == 20  # every fifth tick's images
    assert not list(tmp_path.glob("*.ring"))


def test_a_dead_recorder_costs_the_recording_not_the_caller(tmp_path):
    rec = RecorderProcess(tmp_path / "flight.mcap")
    rec._proc.kill()
    rec._proc.wait()
    for i in range(600):  # more than the ring holds: the rest are dropped and counted, nothing raises
        rec.record_tick(**tick(i))
    assert rec.dump("after death") is None
    s = rec.stats
    assert s["process"] == "died" and s["dropped"] >= 600 - 512
    rec.close()


def test_a_foxglove_port_in_use_refuses_to_start(tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        with pytest.raises(RecorderError):
            RecorderProcess(tmp_path / "flight.mcap", foxglove_port=s.getsockname()[1])


def test_a_killed_parent_leaves_a_finished_recording_and_no_ring(tmp_path):
    code = (
        "import sys, time, numpy as np\n"
        "from runtime.recorder_process import RecorderProcess\n"
        f"rec = RecorderProcess({str(tmp_path / 'flight.mcap')!r})\n"
        "print(rec._ring.path, rec._proc.pid, flush=True)\n"
        "for i in range(50): rec.record_tick(t=i * 0.02, q=np.zeros(28))\n"
        "print('recorded', flush=True)\n"
        "time.sleep(60)\n")
    parent = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    ring_path, _ = parent.stdout.readline().split()
    assert parent.stdout.readline().strip() == "recorded"
    time.sleep(0.3)  # the child reads the ring at 50 Hz
    os.kill(parent.pid, signal.SIGKILL)
    parent.wait()
    deadline = time.monotonic() + 20  # the child sees its stdin close, reads what is left and finishes
    while time.monotonic() < deadline and not is_finished(tmp_path / "flight.mcap"):
        time.sleep(0.05)
    assert is_finished(tmp_path / "flight.mcap") and topics(tmp_path / "flight.mcap")["tick"] == 50
    assert not os.path.exists(ring_path)
