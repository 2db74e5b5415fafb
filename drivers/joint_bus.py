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
    source: str = ""  # the backend whose measurement ``stamp_ns`` is (a composite view's oldest part)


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

    def health(self, stats: bool = True) -> BusHealth:
        """ok/reason/faults; ``stats=False`` skips costly statistics (the 50 Hz tick only needs the verdict)."""


class CompositeJointBus:
    """Several backends as one full-robot bus: each drives and reports its own ``joint_indices``.

    ``latest`` merges the newest state of every backend; its stamp is the OLDEST of them, so a stale
    backend makes the whole view stale for the runtime's watchdog. Health is the first failing part.
    """

    def __init__(self, buses: Sequence[JointBus]):
        owned = [i for b in buses for i in b.joint_indices]
        if len(owned) != len(set(owned)):
            raise ValueError("two buses claim the same joint")
        self.buses = list(buses)
        self.joint_indices = tuple(sorted(owned))

    def start(self) -> None:
        for b in self.buses:
            b.start()

    def stop(self) -> None:
        for b in self.buses:
            b.stop()

    def send(self, cmd: JointCommand) -> None:
        for b in self.buses:
            b.send(cmd)

    def latest(self) -> JointState | None:
        parts = [(b, b.latest()) for b in self.buses]
        if any(st is None for _, st in parts):
            return None
        first = parts[0][1]
        q, qd, tau = first.q.copy(), first.qd.copy(), first.tau.copy()
        for b, st in parts[1:]:
            i = list(b.joint_indices)
            q[i], qd[i], tau[i] = st.q[i], st.qd[i], st.tau[i]
        oldest_bus, oldest = min(parts, key=lambda p: p[1].stamp_ns)
        return JointState(q, qd, tau, oldest.stamp_ns, max(st.received_ns for _, st in parts),
                          source=oldest.source or type(oldest_bus).__name__)

    def health(self, stats: bool = True) -> BusHealth:
        counters: dict[str, int] = {}
        for b in self.buses:
            h = b.health(stats)
            counters.update({f"{type(b).__name__}.{k}": v for k, v in h.counters.items() if isinstance(v, int)})
            if not h.ok:
                return BusHealth(False, f"{type(b).__name__}: {h.reason}", counters, h.faulted_joints)
        return BusHealth(True, "", counters)
