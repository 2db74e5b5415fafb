"""The runtime's clock: wall time on the robot, the emulator's simulated time in a lockstep rig.

Everything the runtime decides by time (tick deadlines, sensor ages, the gait clock, goal budgets,
the supervisor's waits) reads one ``Clock``, so ``--rig lockstep`` runs the unchanged runtime on
simulated time. What a tick costs (observe, infer, send) is always measured in wall time.
"""
from __future__ import annotations

import itertools
import threading
import time
from typing import Protocol

_SIM_TOLERANCE_NS = 1000  # simulated deadlines are float seconds; the emulator's clock is whole steps


class ClockStopped(RuntimeError):
    """The simulated clock will not advance any more (the lockstep driver failed or closed)."""


class Clock(Protocol):
    def now(self) -> float:
        """Seconds, monotonic."""

    def now_ns(self) -> int: ...

    def sleep_until(self, deadline: float, spin_s: float, stop: threading.Event) -> None:
        """Return at ``deadline`` (or once ``stop`` is set)."""

    def attach(self) -> None:
        """A thread that acts on this clock's time joins (see SimClock)."""

    def detach(self) -> None: ...


class WallClock:
    simulated = False
    """time.monotonic; ``sleep_until`` sleeps to ``spin_s`` before the deadline, then spins."""

    def now(self) -> float:
        return time.monotonic()

    def now_ns(self) -> int:
        return time.monotonic_ns()

    def sleep_until(self, deadline: float, spin_s: float, stop: threading.Event) -> None:
        ahead = deadline - time.monotonic()
        if ahead > spin_s:
            stop.wait(ahead - spin_s)
        while time.monotonic() < deadline and not stop.is_set():
            pass

    def attach(self) -> None:
        """Wall time moves on by itself: nothing to join."""

    def detach(self) -> None:
        """See attach."""


class SimClock:
    simulated = True
    """Simulated time, advanced only by a lockstep driver.

    Threads that act on this time ``attach`` (the control loop, the supervisor). ``wait_idle`` is
    the driver's half of the handshake: it returns once every attached thread sleeps towards a
    deadline in the future, i.e. has finished its work for the present instant, so time never
    moves under a thread that is still working, and a run repeats exactly."""

    def __init__(self, start_ns: int = 0):
        self._ns = start_ns
        self._cond = threading.Condition()
        self._participants = 0
        self._sleepers: dict[int, int] = {}  # token -> deadline ns
        self._tokens = itertools.count()
        self._error: str | None = None

    def now(self) -> float:
        return self._ns / 1e9

    def now_ns(self) -> int:
        return self._ns

    def attach(self) -> None:
        with self._cond:
            self._participants += 1

    def detach(self) -> None:
        with self._cond:
            self._participants -= 1
            self._cond.notify_all()

    def sleep_until(self, deadline: float, spin_s: float, stop: threading.Event) -> None:
        target = int(round(deadline * 1e9)) - _SIM_TOLERANCE_NS
        token = next(self._tokens)
        with self._cond:
            self._sleepers[token] = target
            self._cond.notify_all()
            try:
                while self._ns < target and self._error is None and not stop.is_set():
                    self._cond.wait(0.05)
            finally:
                del self._sleepers[token]
            if self._error is not None and self._ns < target:
                raise ClockStopped(self._error)

    def advance_to(self, t_ns: int) -> None:
        with self._cond:
            self._ns = max(self._ns, int(t_ns))
            self._cond.notify_all()

    def wait_idle(self, timeout_s: float) -> int | None:
        """The earliest deadline once all attached threads sleep towards the future; None after ``timeout_s``
        (also while nobody is attached)."""
        def idle() -> bool:
            return 0 < self._participants <= sum(d > self._ns for d in self._sleepers.values())

        with self._cond:
            if not self._cond.wait_for(idle, timeout_s):
                return None
            return min(d for d in self._sleepers.values() if d > self._ns) + _SIM_TOLERANCE_NS

    def fail(self, reason: str) -> None:
        """Wake every sleeper with ClockStopped: time will not advance again."""
        with self._cond:
            self._error = reason
            self._cond.notify_all()
