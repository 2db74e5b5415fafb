"""Joint bus and IMU over zenoh: the runtime's link to the hardware emulator (or a zenoh robot bridge).

Inputs are polled, not called back: each subscriber hands its samples to a one-slot zenoh ring (the
newest replaces the one before, in zenoh's own threads), and ``latest()`` takes and decodes what is
there when the control loop asks. A Python callback per sample would wake a Python thread 1000 times a
second per input, each time competing with the control thread for the GIL; polled, the inputs cost
one decode per tick.
"""
from __future__ import annotations

import threading
import time
from typing import Sequence

import numpy as np
import zenoh

from drivers import wire
from drivers.joint_bus import BusHealth, JointCommand, JointState
from drivers.robot import NUM_JOINTS
from drivers.zenoh_link import Keys, realtime_publisher


class PolledLatest:
    """The newest sample on ``key``, strictly decoded on demand: (header, message, received ns) or None.

    Thread-safe: zenoh's ring handler must not be read from two threads at once, so ``poll`` holds a lock."""

    def __init__(self, session: zenoh.Session, key: str, msg_type: wire.MsgType, name: str):
        self.session, self.key = session, key
        self.decoder = wire.Decoder(name, msg_type)
        self._lock = threading.Lock()
        self._latest: tuple[wire.Header, wire.Message, int] | None = None
        self._sub = None
        # a one-slot ring keeps only the newest sample, so a bad message that a good one followed before the
        # next poll is neither decoded nor counted: the counts are of what the loop would have used

    def start(self) -> None:
        self._sub = self.session.declare_subscriber(self.key, zenoh.handlers.RingChannel(1))

    def stop(self) -> None:
        with self._lock:
            if self._sub is not None:
                self._sub.undeclare()
                self._sub = None

    def poll(self) -> tuple[tuple[wire.Header, wire.Message, int] | None, bool]:
        """(newest decoded sample, whether it arrived since the last poll)."""
        with self._lock:
            sample = self._sub.try_recv() if self._sub is not None else None
            if sample is None:
                return self._latest, False
            out = self.decoder(sample.payload.to_bytes())
            if out is None:  # counted by the decoder; the last good sample stays
                return self._latest, False
            self._latest = (out[0], out[1], time.monotonic_ns())
            return self._latest, True


class ZenohJointBus:
    """Publishes JOINT_CMD, receives JOINT_STATE; ``send`` is one non-blocking put (~20 us)."""

    def __init__(self, session: zenoh.Session, keys: Keys, joint_indices: Sequence[int] = tuple(range(NUM_JOINTS))):
        self.session = session
        self.keys = keys
        self.joint_indices = tuple(joint_indices)
        self._mask = np.zeros(NUM_JOINTS, dtype=bool)
        self._mask[list(self.joint_indices)] = True
        self._states: PolledLatest | None = None  # made by start(): a bus that never starts needs no session
        self._decoder = wire.Decoder("joint states", wire.MsgType.JOINT_STATE)
        self._seq = wire.Sequencer()
        self._lock = threading.Lock()
        self._latest: JointState | None = None
        self._damping_reported = False
        self.sent = 0
        self.last_sent_seq = 0
        self._applied_latency_ns: list[int] = []  # command stamp -> applied in the drives, same host clock
        self._last_applied_seq = 0

    def start(self) -> None:
        self._pub = realtime_publisher(self.session, self.keys.joint_cmd)
        self._states = PolledLatest(self.session, self.keys.joint_state, wire.MsgType.JOINT_STATE, "joint states")
        self._states.decoder = self._decoder
        self._states.start()

    def stop(self) -> None:
        self._states.stop()
        self._pub.undeclare()

    @property
    def damping_reported(self) -> bool:
        """The newest joint state says the drives damp (their command timeout)."""
        self._poll()
        with self._lock:
            return self._damping_reported

    @property
    def applied_latency_ns(self) -> list[int]:
        """Command stamp -> applied in the drives, per applied command seen in a polled state."""
        self._poll()
        with self._lock:
            return list(self._applied_latency_ns)

    def _poll(self) -> None:
        if self._states is None:
            return
        out, new = self._states.poll()
        if not new:
            return
        header, msg, received = out
        st = JointState(msg.q, msg.qd, msg.tau, header.stamp_ns, received)
        with self._lock:
            self._latest = st
            self._damping_reported = msg.damping
            new_cmd = msg.applied_cmd_seq != self._last_applied_seq and msg.applied_at_ns > 0
            if new_cmd and len(self._applied_latency_ns) < 100000:
                self._applied_latency_ns.append(msg.applied_at_ns - msg.applied_cmd_stamp_ns)
            self._last_applied_seq = msg.applied_cmd_seq

    def send(self, cmd: JointCommand) -> None:
        stamp = time.monotonic_ns()
        c = cmd
        q = np.where(self._mask, c.q, 0.0)
        kp = np.where(self._mask, c.kp, 0.0)
        kd = np.where(self._mask, c.kd, 0.0)
        self.last_sent_seq = self._seq.next()
        self._pub.put(wire.encode(wire.JointCmdMsg(q, np.where(self._mask, c.qd, 0.0), kp, kd,
                                                   np.where(self._mask, c.tau_ff, 0.0)),
                                  self.last_sent_seq, stamp))
        self.sent += 1

    def latest(self) -> JointState | None:
        self._poll()
        with self._lock:
            return self._latest

    def health(self, stats: bool = True) -> BusHealth:  # counters are cheap here: ``stats`` changes nothing
        self._poll()
        with self._lock:
            damping = self._damping_reported
        rejected = sum(self._decoder.rejected.values())
        counters = {"sent": self.sent, "received": self._decoder.accepted, "rejected": rejected}
        if damping and self.sent:
            return BusHealth(False, "drives report damping (command timeout)", counters)
        return BusHealth(True, "", counters)


class LatestSubscriber:
    """Keeps the newest strictly-decoded message of one type from one key: (sensor stamp, received, message)."""

    def __init__(self, session: zenoh.Session, key: str, msg_type: wire.MsgType, name: str):
        self.session, self.key = session, key
        self._polled = PolledLatest(session, key, msg_type, name)
        self.decoder = self._polled.decoder

    def start(self) -> None:
        self._polled.start()

    def stop(self) -> None:
        self._polled.stop()

    def latest_message(self) -> tuple[int, int, wire.Message] | None:
        out, _ = self._polled.poll()
        return None if out is None else (out[0].stamp_ns, out[2], out[1])


class ZenohImu(LatestSubscriber):
    """Latest IMU sample (gyro rad/s, specific force m/s², quat w,x,y,z): ``latest()`` -> (stamp, received, ImuMsg)."""

    def __init__(self, session: zenoh.Session, keys: Keys):
        super().__init__(session, keys.imu, wire.MsgType.IMU, "imu")

    def latest(self) -> tuple[int, int, wire.ImuMsg] | None:
        return self.latest_message()


class ZenohGroundTruthPose(LatestSubscriber):
    """The emulator's ground-truth base pose as an odometry source (simulation only, clearly labelled)."""

    label = "ground truth (emulator)"

    def __init__(self, session: zenoh.Session, keys: Keys):
        super().__init__(session, keys.ground_truth, wire.MsgType.GROUND_TRUTH, "ground truth")

    def latest(self) -> tuple[int, np.ndarray, np.ndarray] | None:
        """(stamp ns, position (3,), quaternion wxyz (4,)) or None."""
        out = self.latest_message()
        if out is None:
            return None
        stamp, _, msg = out
        return stamp, msg.pos, msg.quat
