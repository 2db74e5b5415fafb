"""The runtime's control loop in this process against an emulator subprocess: boot, stand, e-stop, a dead
emulator. Its own module, so the module-scoped rig (emulator + 50 Hz loop) is gone before the
``guidewalk-run`` subprocess tests in ``test_hil.py`` start: on two cores its load starved them."""
from __future__ import annotations

import re
import time

import numpy as np

from runtime.state_machine import Mode


def test_boot_standup_and_stand_ten_seconds(hil):
    assert hil.loop.state.mode == Mode.PASSIVE.value
    hil.stand()
    t0, ticks0 = time.monotonic(), hil.loop.state.ticks
    while time.monotonic() - t0 < 10.0:
        assert hil.loop.state.mode == Mode.STAND.value, hil.loop.state.faults
        time.sleep(0.1)
    window_s, window_ticks = time.monotonic() - t0, hil.loop.state.ticks - ticks0
    status = hil.link.control("status")
    assert status["fallen"] is False and status["harness"] is False
    z = hil.gt.latest()[1][2]
    assert 0.8 < z < 0.9
    s = hil.loop.stats.summary()
    # 50 Hz through the ten seconds, with room for one stall of the shared CI box (a late loop skips ticks)
    assert window_ticks >= 0.9 * 50 * window_s and s["lateness_ms"]["p50"] < 1.0


def test_walk_is_refused_without_a_trained_policy(hil, wait_for):
    hil.loop.request("walk")
    wait_for(lambda: any(k == "request" and d["op"] == "walk" for k, d in hil.events), 2, "walk answer")
    answer = [d for k, d in hil.events if k == "request" and d["op"] == "walk"][-1]
    assert answer["accepted"] is False and "no trained policy" in answer["reason"]
    assert hil.loop.state.mode == Mode.STAND.value


def test_estop_damps_within_one_tick(hil, wait_for):
    """The tick count is taken where the fault is raised, in the control thread: read after the wait, it
    also counted the ticks this thread slept through on a loaded box."""
    assert hil.loop.state.mode == Mode.STAND.value
    raised, report = [], hil.loop.on_event
    hil.loop.on_event = lambda kind, data: (raised.append((kind, hil.loop.state.ticks)), report(kind, data))
    try:
        ticks = hil.loop.state.ticks
        hil.loop.estop()
        wait_for(lambda: hil.loop.state.mode == Mode.DAMP.value, 1, "DAMP")
    finally:
        hil.loop.on_event = report
    fault_ticks = [t for kind, t in raised if kind == "fault"]
    assert fault_ticks and fault_ticks[0] - ticks <= 1, raised
    assert float(np.max(hil.loop._last_cmd.kp)) == 0.0
    assert "e-stop" in hil.loop.state.faults


def test_killed_emulator_is_detected_as_stale_joints_and_damps(hil_factory, wait_for):
    h = hil_factory("hilkill")
    h.stand()
    time.sleep(0.5)
    max_age = h.cfg.watchdogs.joint_state.max_age_ms / 1e3
    h.link.child.kill()
    t_kill = time.monotonic()
    wait_for(lambda: h.loop.state.mode == Mode.DAMP.value, 2, "DAMP after the emulator died")
    assert time.monotonic() - t_kill < 1.0
    fault = next(f for f in h.loop.state.faults if "stale input: joint_state" in f)
    age_ms = float(re.search(r"joint_state (\d+) ms", fault).group(1))
    # detected at the first tick past the max age (the message rounds to whole ms): <= max age + one 20 ms tick
    assert max_age * 1e3 - 1 <= age_ms <= max_age * 1e3 + 20 + 5, fault


def test_a_frozen_startup_heap_is_not_walked_by_later_full_collections():
    import gc

    from runtime.control import freeze_startup_heap

    def full_collection_s() -> float:  # this thread's CPU time: the other threads and processes do not count
        """Best of three full passes that really ran: CPython runs one collection at a time, and a
        ``gc.collect()`` made while another thread is inside one (preempted in a finaliser, say: a
        leftover thread of an earlier test) returns 0 at once. A fresh cycle makes a real pass find >= 1."""
        best, passes, deadline = float("inf"), 0, time.monotonic() + 30.0
        while passes < 3:
            cycle: list = []
            cycle.append(cycle)
            del cycle
            t0 = time.thread_time()
            found = gc.collect()
            spent = time.thread_time() - t0
            if found == 0:
                assert time.monotonic() < deadline, "another thread stayed inside a collection for 30 s"
                time.sleep(0.01)
                continue
            best, passes = min(best, spent), passes + 1
        return best

    ballast = [[i] for i in range(300_000)]  # a built process: torch, zenoh, MuJoCo, numpy objects
    before = full_collection_s()
    freeze_startup_heap()
    after = full_collection_s()
    assert gc.get_freeze_count() >= len(ballast)
    assert after < 0.5 * before, (before, after)
