"""Garbage collection on the control thread's schedule: the automatic collector off, each due
generation collected by the control thread in the slack after a tick.

Why: an automatic collection runs in whichever thread allocates past the threshold and holds the GIL
throughout, without yielding at the switch interval. When that thread is not the control thread, a
tick that wakes during it waits for the whole pass, and for any preemption of the collecting thread
on top: a 6.6 ms generation-1 pass in a 120 s run with the robot's settings (docs/realtime.md).
Collected here, a pass costs the control thread its own slack instead, after the tick's command is
sent and only when the next deadline is far enough away.

The generations are kept as CPython keeps them: the youngest is due when its count reaches its
threshold (``gc.get_threshold``), an older one when its count exceeds its own too, and ``gc.collect(g)``
advances the next generation's count. (CPython also defers a full pass until a quarter of the
long-lived objects are new; with the start-up heap frozen, a full pass here walks only the loop's own.)
"""
from __future__ import annotations

import gc

# a generation-1 pass of the loop's own garbage takes 0.3-3 ms on this machine: leave room for it
MIN_SLACK_S = 0.008


class TickGc:
    """Owns the collector while a control loop runs: ``collect_due`` after each tick, ``close`` at its end."""

    def __init__(self) -> None:
        self.thresholds = gc.get_threshold()
        self.collections = [0, 0, 0]
        self.skipped_for_slack = 0
        self._was_enabled = gc.isenabled()
        gc.disable()

    def due(self) -> int | None:
        """The oldest generation whose count has passed its threshold, or None."""
        counts = gc.get_count()
        gen = None
        for g in range(3):
            if self.thresholds[g] and counts[g] >= self.thresholds[g] + (g > 0):
                gen = g
            else:
                break
        return gen

    def collect_due(self, slack_s: float) -> None:
        """Collect the due generation when ``slack_s`` (time to the next deadline) leaves room for it."""
        gen = self.due()
        if gen is None:
            return
        if slack_s < MIN_SLACK_S:
            self.skipped_for_slack += 1
            return
        gc.collect(gen)
        self.collections[gen] += 1

    def report(self) -> dict:
        return {"collections": list(self.collections), "skipped_for_slack": self.skipped_for_slack,
                "thresholds": list(self.thresholds)}

    def close(self) -> None:
        """The automatic collector back as it was (tests and tools run loops in their own process)."""
        if self._was_enabled:
            gc.enable()
