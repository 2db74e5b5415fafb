"""``--rig lockstep``: the runtime on the emulator's simulated time, one control period at a time.

Why: on a shared desktop the 1 kHz physics, its camera and the runtime together overrun the CPU;
the emulator then falls behind the wall and the runtime acts on samples tens of milliseconds old,
which no robot would see. In lockstep nothing runs on the wall: the emulator steps only when asked,
the runtime's clock (``runtime.clock.SimClock``) only moves when this driver moves it, and every
result is repeatable. The physics is unchanged (1 kHz PD, command latency and jitter in simulated
time, the same wire formats over zenoh); only waiting is removed.

One period:
1. wait until the control loop sleeps towards its next deadline: its tick for now is done and
   its command sent;
2. ask the emulator to step to that deadline once it has received that command (``wait_cmd_seq``);
3. wait until every input the runtime reads holds the last sample the step published (the reply
   names their stamps); a sample that never arrives is waited for ``arrival_timeout_s`` and then
   left to the runtime's watchdogs, as a lost message would be;
4. move the clock to the step's end: the control loop wakes and ticks.

The driver first waits until the emulator sees a subscriber on every input topic (a sample
published before then would be lost, and waited for in vain), then steps one period, so that
preflight finds samples; after that only the threads attached to the clock (the control loop,
the supervisor) move time, each at its own deadlines, and a run repeats exactly for a seed.
"""
from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field
from typing import Callable

from runtime.clock import SimClock
from runtime.sim_link import SimLink

log = logging.getLogger(__name__)

StampReader = Callable[[], "int | None"]


@dataclass
class LockstepStats:
    periods: int = 0
    late_arrivals: dict[str, int] = field(default_factory=dict)  # input -> samples given up on
    step_wall_ms_max: float = 0.0  # one period: step request to clock advance
    wall_s: float = 0.0

    def report(self, sim_s: float) -> dict:
        return {"periods": self.periods, "sim_s": round(sim_s, 3), "wall_s": round(self.wall_s, 3),
                "sim_per_wall": round(sim_s / self.wall_s, 3) if self.wall_s > 0 else None,
                "step_wall_ms_max": round(self.step_wall_ms_max, 2), "late_arrivals": dict(self.late_arrivals)}


class LockstepDriver:
    """Steps a lockstep emulator (over ``link``) in step with ``clock``'s sleepers; see the module doc."""

    def __init__(self, link: SimLink, clock: SimClock, period_s: float, inputs: dict[str, StampReader],
                 last_command_seq: Callable[[], int], arrival_timeout_s: float = 1.0):
        status = link.control("status")
        if status.get("clock") != "lockstep":
            raise RuntimeError(f"the emulator runs the {status.get('clock')!r} clock; --rig lockstep needs --lockstep")
        self.dt_ns = int(round(float(status["dt"]) * 1e9))
        self.period_ns = int(round(period_s * 1e9))
        if self.period_ns % self.dt_ns:
            raise ValueError(f"the control period {period_s} s is not a whole number of physics steps ({status['dt']} s)")
        self.link, self.clock, self.inputs = link, clock, inputs
        self.last_command_seq, self.arrival_timeout_s = last_command_seq, arrival_timeout_s
        clock.advance_to(int(round(float(status["sim_time"]) * 1e9)))
        self.stats = LockstepStats()
        self.error: str | None = None
        self._stop = threading.Event()
        self._primed = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        self._t0 = time.monotonic()
        self._thread = threading.Thread(target=self._run, name="lockstep", daemon=True)
        self._thread.start()

    def wait_primed(self, timeout_s: float = 30.0) -> None:
        """Block until the first period is stepped and its samples arrived (before anything reads the clock)."""
        if not self._primed.wait(timeout_s) or self.error is not None:
            raise RuntimeError(f"lockstep: the first step did not complete: {self.error or f'{timeout_s} s passed'}")

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        self.clock.fail(self.error or "lockstep driver stopped")

    def report(self) -> dict:
        return {**self.stats.report(self.clock.now()), "error": self.error}

    def _run(self) -> None:
        try:
            self._await_subscriptions()
            self.step_to(self.clock.now_ns() + self.period_ns)  # the first samples, for preflight
            self._primed.set()
            while not self._stop.is_set():
                deadline = self.clock.wait_idle(0.05)
                if deadline is not None and not self._stop.is_set():
                    self.step_to(deadline)
        except Exception as e:  # the clock must not hang its sleepers: they get ClockStopped and damp
            self.error = f"{type(e).__name__}: {e}"
            log.exception("lockstep driver failed")
            self.clock.fail(self.error)
            self._primed.set()

    def step_to(self, target_ns: int) -> None:
        """One step request to ``target_ns`` (rounded up to whole physics steps), then the clock moves."""
        t0 = time.monotonic()
        n = max(1, -(-(target_ns - self.clock.now_ns()) // self.dt_ns))
        seq = self.last_command_seq()
        rep = self.link.control("step", n=n, **({"wait_cmd_seq": seq} if seq else {}))
        self._await_inputs(rep.get("stamps", {}))
        self.clock.advance_to(int(round(float(rep["sim_time"]) * 1e9)))
        s = self.stats
        s.periods += 1
        s.step_wall_ms_max = max(s.step_wall_ms_max, (time.monotonic() - t0) * 1e3)
        s.wall_s = time.monotonic() - self._t0

    def _await_subscriptions(self, timeout_s: float = 10.0) -> None:
        deadline = time.monotonic() + timeout_s
        while not set(self.inputs) <= set(self.link.control("status").get("subscribed", ())):
            if time.monotonic() > deadline or self._stop.is_set():
                raise TimeoutError(f"the emulator saw no subscriber on some of {sorted(self.inputs)} within {timeout_s} s")
            time.sleep(0.01)

    def _await_inputs(self, stamps: dict[str, int]) -> None:
        pending = {k: int(v) for k, v in stamps.items() if k in self.inputs}
        deadline = time.monotonic() + self.arrival_timeout_s
        while pending:
            for name in [k for k, want in pending.items() if _at_least(self.inputs[k](), want)]:
                del pending[name]
            if not pending:
                return
            if time.monotonic() > deadline:
                for name in pending:
                    self.stats.late_arrivals[name] = self.stats.late_arrivals.get(name, 0) + 1
                return
            time.sleep(0.0001)


def _at_least(stamp: int | None, want: int) -> bool:
    return stamp is not None and stamp >= want
