"""The base's track at the supervisor's rate, in a ring of fixed size.

A service runs for days: a list of samples would grow without end (10 Hz is 100 MB a day in Python
tuples). The ring keeps the last ``capacity`` samples (2 h at 10 Hz) in one array allocated and
touched up front, so the run's resident memory does not creep with its length.
"""
from __future__ import annotations

import numpy as np


class TrajectoryLog:
    """(t, x, y, yaw) samples; ``array()`` gives the kept ones in time order."""

    def __init__(self, capacity: int = 72_000):
        self._a = np.full((capacity, 4), np.nan)  # written now: its pages count from the start, not as growth
        self.n = 0  # samples ever appended

    def append(self, t: float, x: float, y: float, yaw: float) -> None:
        self._a[self.n % len(self._a)] = (t, x, y, yaw)
        self.n += 1

    def array(self) -> np.ndarray:
        cap = len(self._a)
        if self.n <= cap:
            return self._a[:self.n].copy()
        i = self.n % cap
        return np.concatenate([self._a[i:], self._a[:i]])

    def __len__(self) -> int:
        return min(self.n, len(self._a))
