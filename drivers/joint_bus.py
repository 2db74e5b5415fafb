"""The joint-bus interface: what the runtime's control loop sees of any motor transport.

Backends (zenoh link to the emulator, CAN, later EtherCAT) each drive a subset of the 28 joints
(``joint_indices`` into the robot description's order). A composite bus merges several into one
full-robot view. Commands and states are always full 28-joint arrays in robot order; a backend
reads and writes only its own slots.

High-rate traffic runs in the backend's own thread; ``send`` only stores the latest command and
``latest`` only reads the latest state, so neither blocks the 50 Hz tick.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Protocol, Sequence

import numpy as np

from drivers.robot import NUM_JOINTS


@dataclass
class JointCommand:
    """Per-joint PD setpoints: tau = kp (q - q_meas) + kd (qd - qd_meas) + tau_ff."""

    q: np.ndarray
    qd: np.ndarray
    kp: np.ndarray
    kd: np.ndarray
    tau_ff: np.ndarray
    stamp_ns: int = 0

    @classmethod
    def damping(cls, kd: np.ndarray | float, n: int = NUM_JOINTS) -> "JointCommand":
        z = np.zeros(n)
        return cls(q=z.copy(), qd=z.copy(), kp=z.copy(), kd=np.broadcast_to(kd, (n,)).astype(float).copy(),
                   tau_ff=z.copy(), stamp_ns=time.monotonic_ns())

    def validate(self, n: int = NUM_JOINTS) -> None:
        for name in ("q", "qd", "kp", "kd", "tau_ff"):
            a = getattr(self, name)
            if a.shape != (n,):
                raise ValueError(f"JointCommand.{name} has shape {a.shape}, expected ({n},)")
            if not np.all(np.isfinite(a)):
                raise ValueError(f"JointCommand.{name} holds non-finite values")
        if np.any(self.kp < 0) or np.any(self.kd < 0):
            raise ValueError("JointCommand gains must be non-negative")


@dataclass
class JointState:
    q: np.ndarray
    qd: np.ndarray
    tau: np.ndarray
    stamp_ns: int  # time.monotonic_ns() when the measurement was taken (sender's clock, same host)
    received_ns: int = 0  # time.monotonic_ns() when this process received it
    fault: np.ndarray | None = None  # per-joint error code (0 = ok), where the bus reports one


@dataclass
class BusHealth:
    ok: bool
    reason: str = ""
    counters: dict[str, int] = field(default_factory=dict)
    faulted_joints: tuple[int, ...] = ()


class JointBus(Protocol):
    """A motor transport for a subset of the joints."""

    joint_indices: Sequence[int]

    def start(self) -> None: ...

    def stop(self) -> None: ...

    def send(self, cmd: JointCommand) -> None:
        """Store the latest command (full 28-joint arrays); the bus thread transmits it."""

    def latest(self) -> JointState | None:
        """The newest full-robot state view this bus has (its own joints filled), or None before any."""

    def health(self) -> BusHealth: ...
