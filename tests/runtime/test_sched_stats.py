"""What a tick waited for: the kernel's accounting tells a thread on a CPU from one asleep (a lock, a
timer), and the tick statistics split late wakes and slow work by it."""
from __future__ import annotations

import threading
import time

import numpy as np

from runtime.sched_stats import ThreadSchedStat
from runtime.timing import TickStats


def _measure(work) -> tuple[float, float]:
    """(ms on a CPU, ms of wall time) of ``work`` run in a fresh thread."""
    out = {}

    def run() -> None:
        s = ThreadSchedStat()
        a, t0 = s.read(), time.perf_counter()
        work()
        b = s.read()
        out["cpu"], out["wall"] = (b[0] - a[0]) / 1e6, (time.perf_counter() - t0) * 1e3
        s.close()

    t = threading.Thread(target=run)
    t.start()
    t.join()
    return out["cpu"], out["wall"]


def test_spinning_is_on_a_cpu_and_waiting_for_a_lock_is_not():
    def spin() -> None:
        end = time.perf_counter() + 0.1
        while time.perf_counter() < end:
            pass

    lock = threading.Lock()
    lock.acquire()
    cpu_spin, wall_spin = _measure(spin)
    threading.Timer(0.1, lock.release).start()
    cpu_wait, wall_wait = _measure(lambda: lock.acquire())
    assert ThreadSchedStat().available
    assert cpu_spin > 0.5 * wall_spin and wall_spin >= 100.0
    assert cpu_wait < 10.0 and wall_wait >= 90.0  # 100 ms blocked on a lock: asleep, not on a CPU


def test_late_wakes_and_slow_work_are_split_by_what_they_waited_for():
    stats = TickStats(capacity=1000)
    stats.late_wake(4.0, 3.5)  # mostly waiting for a core
    stats.late_wake(2.0, 0.1)  # mostly the GIL or the timer
    stats.late_wake(1.0, 7.0)  # run-queue time beyond the lateness (it queued before the deadline): capped
    why = stats.lateness_causes()
    assert why["count"] == 3 and why["mostly_cpu"] == 2 and why["mostly_gil_or_timer"] == 1
    assert why["waiting_for_a_cpu_ms"] == 4.6 and why["waiting_for_the_gil_or_timer_ms"] == 2.4
    for i in range(200):
        stats.tick(0.0, 1e-4, 5e-4, 2e-4, 1.0)
        wall = 9.0 if i == 7 else 1.0  # one tick blocked for 8 ms (the GIL, say)
        stats.work_split(wall, 0.9, 0.05)
    work = stats.work_causes()
    assert work["slowest_1pct_mean_ms"]["blocked"] > 3.0 and work["on_cpu_ms"] == 0.9
    assert np.isclose(work["runnable_ms"], 0.05, atol=1e-4)
    assert stats.summary()["late_wakes"]["count"] == 3


def test_the_thread_that_ran_is_named_first():
    from runtime.sched_stats import ThreadsCpu

    threads = ThreadsCpu()
    stop = threading.Event()

    def spin() -> None:
        while not stop.is_set():
            pass

    t = threading.Thread(target=spin, name="busy")
    t.start()
    time.sleep(0.05)
    before = threads.snapshot()
    time.sleep(0.1)  # this thread sleeps (and drops the GIL): the spinner runs
    ran = ThreadsCpu.ran(before, threads.snapshot(), skip=threading.get_native_id())
    stop.set()
    t.join()
    threads.close()
    assert ran and ran[0][0] == t.native_id and ran[0][1] > 30.0, ran
    stats = TickStats(capacity=10)
    stats.late_wake(3.0, 0.0)
    stats.late_wake_thread("busy", ran[0][1])
    assert stats.lateness_causes()["threads_that_ran"]["busy"]["late_wakes"] == 1
