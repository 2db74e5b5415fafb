"""Where a thread's time went, by the kernel's own accounting (``/proc/thread-self/schedstat``).

Three parts: on a CPU, runnable but waiting for one (the scheduler's share of lateness: other work on
the core), and the rest, asleep (a timer, I/O, or a lock: in this process, the GIL). A tick that woke
late with little run-queue time waited for the GIL or its timer, not for a core; a tick's work that
took longer than its CPU and run-queue time was blocked (the GIL, or the send's I/O). One ``pread`` of
a procfs file, ~3 us: cheap enough for every tick.
"""
from __future__ import annotations

import os
import time


class ThreadSchedStat:
    """Construct it in the thread to be measured: ``/proc/thread-self`` names the opening thread."""

    def __init__(self) -> None:
        try:
            self._fd: int | None = os.open("/proc/thread-self/schedstat", os.O_RDONLY)
        except OSError:  # not Linux, or no schedstats: the figures are then missing, nothing else
            self._fd = None

    @property
    def available(self) -> bool:
        return self._fd is not None

    def read(self) -> tuple[int, int] | None:
        """(ns on a CPU, ns runnable and waiting for one) since the thread began; None if unavailable.

        The CPU time is ``CLOCK_THREAD_CPUTIME_ID``'s: schedstat's own first field moves only at the
        scheduler's ticks and switches, so a thread that runs without a switch would read 0 there. The
        wait is schedstat's, brought up to date each time the thread gets a CPU."""
        if self._fd is None:
            return None
        try:
            _, waiting, _ = os.pread(self._fd, 128, 0).split()
            return time.thread_time_ns(), int(waiting)
        except (OSError, ValueError):
            return None

    def close(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None


class ThreadsCpu:
    """Every thread of this process and its time on a CPU, to name the ones that ran while the control
    thread waited (``RuntimeConfig.trace_late_wakes``): a thread that held the GIL through a late wake ran
    in it. Each thread's schedstat stays open, so a snapshot is one ``pread`` per thread (~2 us each)."""

    def __init__(self) -> None:
        self._fds: dict[int, int] = {}

    def snapshot(self) -> dict[int, int]:
        """Thread id -> ns on a CPU so far (schedstat's, current as of each thread's last switch)."""
        out = {}
        try:
            tids = [int(t) for t in os.listdir("/proc/self/task")]
        except OSError:
            return out
        for tid in tids:
            fd = self._fds.get(tid)
            try:
                if fd is None:
                    fd = self._fds[tid] = os.open(f"/proc/self/task/{tid}/schedstat", os.O_RDONLY)
                out[tid] = int(os.pread(fd, 128, 0).split()[0])
            except (OSError, ValueError, IndexError):  # the thread ended
                if fd is not None:
                    os.close(self._fds.pop(tid))
        return out

    @staticmethod
    def ran(before: dict[int, int], after: dict[int, int], skip: int, top: int = 3) -> list[tuple[int, float]]:
        """The threads (but ``skip``) that ran most between two snapshots: (thread id, ms), largest first."""
        used = [(tid, (ns - before.get(tid, ns)) / 1e6) for tid, ns in after.items() if tid != skip]
        return sorted((u for u in used if u[1] > 0.0), key=lambda u: -u[1])[:top]

    def close(self) -> None:
        for fd in self._fds.values():
            os.close(fd)
        self._fds.clear()
