"""The supervisor's track keeps the last samples in time order in a ring whose memory never grows."""
from __future__ import annotations

import numpy as np

from runtime.trajectory import TrajectoryLog


def test_the_ring_keeps_the_last_samples_in_order_without_growing():
    log = TrajectoryLog(capacity=5)
    before = log._a.nbytes
    assert log.array().shape == (0, 4) and len(log) == 0
    for i in range(12):
        log.append(float(i), i * 0.1, 0.0, 0.0)
    assert log.n == 12 and len(log) == 5 and log._a.nbytes == before
    assert np.array_equal(log.array()[:, 0], [7.0, 8.0, 9.0, 10.0, 11.0])
    short = TrajectoryLog(capacity=5)
    short.append(0.0, 1.0, 2.0, 3.0)
    assert short.array().tolist() == [[0.0, 1.0, 2.0, 3.0]]
