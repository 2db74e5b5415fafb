"""The emulated Xsens MTi: the body IMU as MTData2 frames on a pseudo-terminal, 400 Hz.

The runtime's robot path reads it with the same driver (``drivers.xsens``) it uses on the Kuavo,
so ``guidewalk-run`` without ``--sim`` can be exercised against the emulator. Writes never block the
physics loop: with nobody reading, the pty buffer fills and frames are counted as dropped.
"""
from __future__ import annotations

import fcntl
import os
import tty

import numpy as np

from drivers.xsens import MID_MTDATA2, frame, mtdata2


class XsensPty:
    def __init__(self, rate_hz: float = 400.0, physics_hz: float = 1000.0):
        self._master, self._slave = os.openpty()  # the slave stays open so writes never see EIO
        tty.setraw(self._slave)  # no line discipline, no echo, like a USB serial port
        fcntl.fcntl(self._master, fcntl.F_SETFL, fcntl.fcntl(self._master, fcntl.F_GETFL) | os.O_NONBLOCK)
        self.device = os.ttyname(self._slave)
        self._every = physics_hz / rate_hz
        self._next = 0.0
        self.sent = self.dropped = 0

    def due(self, step: int) -> bool:
        if step >= self._next:
            self._next += self._every
            return True
        return False

    def emit(self, quat: np.ndarray, gyro: np.ndarray, acc: np.ndarray, step: int) -> None:
        data = frame(MID_MTDATA2, mtdata2(quat=quat, gyro=gyro, acc=acc, sample_time_fine=10 * step, counter=self.sent))
        try:
            os.write(self._master, data)
            self.sent += 1
        except BlockingIOError:
            self.dropped += 1

    def close(self) -> None:
        for fd in (self._master, self._slave):
            os.close(fd)
