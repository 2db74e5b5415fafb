"""How long the garbage collector held the GIL: every collection of the process, timed (``gc.callbacks``).

A collection runs in whichever thread allocated past the threshold and holds the GIL throughout,
so a full (generation 2) pass over a few 10 k objects stops the control thread for milliseconds,
whatever the switch interval. ``runtime.control.freeze_startup_heap`` keeps the start-up heap out of
those passes; this says what the rest of the run cost.
"""
from __future__ import annotations

import gc
import time


class GcWatch:
    """Counts and times collections per generation from construction until ``close``."""

    def __init__(self) -> None:
        self.count = [0, 0, 0]
        self.total_ms = [0.0, 0.0, 0.0]
        self.max_ms = [0.0, 0.0, 0.0]
        self._started: float | None = None
        gc.callbacks.append(self._on_gc)

    def _on_gc(self, phase: str, info: dict) -> None:
        if phase == "start":
            self._started = time.perf_counter()
            return
        if self._started is None:
            return
        ms = (time.perf_counter() - self._started) * 1e3
        g = min(int(info.get("generation", 0)), 2)
        self.count[g] += 1
        self.total_ms[g] += ms
        self.max_ms[g] = max(self.max_ms[g], ms)
        self._started = None

    def report(self) -> dict:
        return {f"gen{g}": {"collections": self.count[g], "total_ms": round(self.total_ms[g], 3),
                            "max_ms": round(self.max_ms[g], 3)} for g in range(3)}

    def close(self) -> None:
        if self._on_gc in gc.callbacks:
            gc.callbacks.remove(self._on_gc)
