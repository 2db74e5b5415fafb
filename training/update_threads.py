"""Torch threads for the policy update, chosen by the load measured during the collection before it.

An iteration collects at one torch thread (the physics has its own threads) and then updates; on an
idle two-core machine a second thread speeds the update up ~1.5x, but with another job on the other
core the same update took 17-25 s at two threads against 5 s at one (issue 25 §5): a thread that
waits for a busy core stalls every matrix product it shares. So the update's thread count is not a
constant: before each update, the CPU time that *other* processes used since the last update ended
(``/proc/stat`` minus this process's own ``/proc/self/stat``) says how many cores are free.
"""
from __future__ import annotations

import math
import os
import time
from collections.abc import Callable
from pathlib import Path

import torch

# A core counts as free when others use at most this much of it: a half-busy core already makes a
# second thread a loss (the wait for its share of each product), so round down early.
FREE_CORE_SLACK = 0.25
_TICKS_PER_S = os.sysconf("SC_CLK_TCK")


def _machine_busy_s() -> float:
    """CPU seconds all processes have run, summed over the cores (``/proc/stat``: all but idle and iowait)."""
    fields = [int(v) for v in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
    idle = fields[3] + (fields[4] if len(fields) > 4 else 0)
    return (sum(fields[:8]) - idle) / _TICKS_PER_S


def _own_busy_s() -> float:
    """CPU seconds of this process, every thread (the physics' included)."""
    times = os.times()
    return times.user + times.system


def free_cores(others_busy_cores: float, cores: int) -> int:
    """Cores left to us when other processes keep ``others_busy_cores`` busy on average."""
    return max(1, math.floor(cores - others_busy_cores + FREE_CORE_SLACK))


class LoadAwareUpdateThreads:
    """Wraps an algorithm's ``update`` so it runs at ``min(most, free cores)`` torch threads and the
    collection after it at ``collect_threads``. ``most = 1`` keeps one thread throughout."""

    def __init__(self, most: int | None = None, collect_threads: int = 1) -> None:
        self.cores = len(os.sched_getaffinity(0))
        self.most = self.cores if most is None else most
        if self.most < 1 or collect_threads < 1:
            raise ValueError(f"thread counts must be >= 1 (got most={most}, collect_threads={collect_threads})")
        self.collect_threads = collect_threads
        self.history: list[int] = []  # threads of each update, for the run's log
        self._mark()

    def _mark(self) -> None:
        self._t, self._machine, self._own = time.monotonic(), _machine_busy_s(), _own_busy_s()

    def others_busy_cores(self) -> float:
        """Average number of cores other processes kept busy since the last mark."""
        elapsed = time.monotonic() - self._t
        if elapsed <= 0.0:
            return 0.0
        return max(0.0, (_machine_busy_s() - self._machine) - (_own_busy_s() - self._own)) / elapsed

    def choose(self) -> int:
        if self.most == 1:
            return 1
        return min(self.most, free_cores(self.others_busy_cores(), self.cores))

    def install(self, owner, method: str = "update") -> "LoadAwareUpdateThreads":
        """Make ``owner.<method>`` (rsl_rl's ``alg.update``, once an iteration; DAgger's ``_fit``, once a
        round) run at the free cores."""
        update: Callable = getattr(owner, method)

        def update_at_the_free_cores():
            threads = self.choose()
            self.history.append(threads)
            torch.set_num_threads(threads)
            try:
                return update()
            finally:
                torch.set_num_threads(self.collect_threads)
                self._mark()

        setattr(owner, method, update_at_the_free_cores)
        return self
