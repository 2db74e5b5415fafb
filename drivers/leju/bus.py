"""All 28 joints and the IMU through Leju's hardware node (LejuLab SDK) over CycloneDDS.

The node owns EtherCAT (legs, shoulder pitch), the CAN arms and head, the knee and ankle
transmissions and the IMU; it takes joint-space commands on ``/rt/joint_cmd`` and publishes
``/rt/joint_state`` and ``/rt/imu_state`` at 1 kHz and ``/rt/hardware/state`` at 1 Hz (leju_sdk.md §1).

Commands go out in CSP mode, SI units, as the state machine and the policy contract set them: q and
v targets, feed-forward torque, kp and kd (the drive runs the PD; DAMP is kp 0 with the damping kd).
Leju's own RL controller instead sends the measured q with a software P term as torque; we send
true CSP, so the drive's PD runs at its own rate between our 50 Hz commands.

Inputs are polled, never called back (one take and decode per tick, as ``drivers.zenoh_bus`` does):
a DDS listener would run Python on the listener thread 2000 times a second. A joint state with the
wrong array length or a non-finite value is counted and dropped; a run of them makes the bus
unhealthy, and the control loop damps. The bus refuses to arm until the node reports ``ready_ok``;
``error`` or ``stopped`` while running, or a node that stops reporting, is a fault that names it.

Stamps: the node stamps Unix wall-clock time. A sample's age (wall now - stamp, never negative) is
carried onto this process's monotonic clock, which the runtime's watchdogs read.
"""
from __future__ import annotations

import logging
import threading
import time
from collections import Counter
from dataclasses import dataclass, field, replace

import numpy as np
from cyclonedds.internal import InvalidSample
from cyclonedds.pub import DataWriter
from cyclonedds.sub import DataReader
from cyclonedds.topic import Topic

from drivers import wire
from drivers.joint_bus import BusHealth, JointCommand, JointState
from drivers.leju import messages as m
from drivers.leju.domain import DdsConfig, participant
from drivers.leju.joint_map import VendorJointMap
from drivers.robot import ROBOT, RobotDescription

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class LejuBusConfig:
    dds: DdsConfig = field(default_factory=DdsConfig)
    ready_timeout_s: float = 30.0  # the node's start-up includes a move to zero at 60 deg/s
    hardware_state_max_age_s: float = 3.5  # the node reports at 1 Hz: three missed reports are a fault
    bad_states_to_fault: int = 5  # consecutive malformed joint states before the bus is unhealthy

    def validate(self) -> "LejuBusConfig":
        self.dds.validate()
        if not 0.5 <= self.ready_timeout_s <= 300:
            raise ValueError("ready_timeout_s must be within [0.5, 300] s")
        if not 1.5 <= self.hardware_state_max_age_s <= 30:
            raise ValueError("hardware_state_max_age_s must be within [1.5, 30] s")
        if not 1 <= self.bad_states_to_fault <= 1000:
            raise ValueError("bad_states_to_fault must be within [1, 1000]")
        return self


class LejuEndpoints:
    """One participant's topics, readers and writers on the node's interface (made once, on demand)."""

    def __init__(self, dds: DdsConfig):
        self.participant = participant(dds)
        self._topics: dict[str, Topic] = {}
        self._lock = threading.Lock()

    def topic(self, name: str, kind: type) -> Topic:
        with self._lock:
            if name not in self._topics:
                self._topics[name] = Topic(self.participant, name, kind)
            return self._topics[name]

    def reader(self, name: str, kind: type, ignore_local: bool = False) -> DataReader:
        return DataReader(self.participant, self.topic(name, kind), qos=m.reader_qos(ignore_local))

    def writer(self, name: str, kind: type, reliable: bool) -> DataWriter:
        qos = m.reliable_writer_qos() if reliable else m.sensor_writer_qos()
        return DataWriter(self.participant, self.topic(name, kind), qos=qos)


def wall_age_ns(stamp_unix_ns: int, now_unix_ns: int | None = None) -> int:
    """How old a wall-clock stamp is (0 for one from the future: clocks on one host agree)."""
    return max(0, (now_unix_ns if now_unix_ns is not None else time.time_ns()) - stamp_unix_ns)


class PolledReader:
    """The newest sample of one reader, taken on demand; undecodable samples are counted, never raised."""

    def __init__(self, reader: DataReader, name: str):
        self.reader, self.name = reader, name
        self.rejected: Counter = Counter()
        self.accepted = 0
        self._lock = threading.Lock()

    def take(self):
        """The newest sample since the last take, or None."""
        with self._lock:
            try:
                samples = self.reader.take(N=8)
            except Exception as e:  # a sample cyclonedds cannot deserialise
                self.reject("undecodable", e)
                return None
        good = [s for s in samples if not isinstance(s, InvalidSample)]  # writer gone: no data in it
        return good[-1] if good else None

    def reject(self, reason: str, detail: object) -> None:
        """Count a dropped sample by reason (the first of each reason is logged)."""
        if reason not in self.rejected:
            log.warning("%s: dropped a bad sample (%s: %s); further ones are only counted", self.name, reason, detail)
        self.rejected[reason] += 1


class CommandPublisher:
    """``JointCommand`` (description order) -> ``/rt/joint_cmd`` (the node's order, CSP, SI units)."""

    def __init__(self, endpoints: LejuEndpoints, robot: RobotDescription = ROBOT):
        self.robot = robot
        self.map = VendorJointMap.build(robot)  # refuses a description the node's order does not match
        self._modes = [int(m.Mode.CSP)] * self.map.size
        self._writer = endpoints.writer(m.TOPIC_JOINT_CMD, m.JointCmd, reliable=True)

    def sample(self, cmd: JointCommand) -> m.JointCmd:
        cmd.validate(self.robot.num_joints)
        v = self.map.to_vendor_order
        sec, nsec = m.header_now()
        return m.JointCmd(sec, nsec, v(cmd.q).tolist(), v(cmd.qd).tolist(), v(cmd.tau_ff).tolist(),
                          v(cmd.kp).tolist(), v(cmd.kd).tolist(), self._modes)

    def publish(self, cmd: JointCommand) -> None:
        self._writer.write(self.sample(cmd))


class LejuJointBus:
    """The ``JointBus`` over the hardware node: all 28 joints, in the description's order to the runtime."""

    def __init__(self, cfg: LejuBusConfig | None = None, robot: RobotDescription = ROBOT,
                 endpoints: LejuEndpoints | None = None):
        self.cfg = (cfg or LejuBusConfig()).validate()
        self.robot = robot
        self.map = VendorJointMap.build(robot)  # refuses a description the node's order does not match
        self.joint_indices = tuple(range(robot.num_joints))
        self.endpoints = endpoints
        self._lock = threading.Lock()
        self._latest: JointState | None = None
        self._bad_streak = 0
        self._last_bad = ""
        self._hw_state: m.HardwareState | None = None
        self._hw_state_at = 0  # monotonic ns of the last hardware-state report
        self._started_at = 0
        self._was_ready = False
        self._heartbeat_seq = 0
        self.sent = 0
        self.publish_ns: list[int] = []  # per command: build + serialise + write (bounded)

    # --- lifecycle --------------------------------------------------------------------------
    def start(self) -> None:
        if self.endpoints is None:
            self.endpoints = LejuEndpoints(self.cfg.dds)
        e = self.endpoints
        self._commands = CommandPublisher(e, self.robot)
        self._heartbeat_writer = e.writer(m.TOPIC_HEARTBEAT, m.Heartbeat, reliable=False)
        self._states = PolledReader(e.reader(m.TOPIC_JOINT_STATE, m.JointState), "leju joint states")
        self._hw = PolledReader(e.reader(m.TOPIC_HARDWARE_STATE, m.StringData), "leju hardware state")
        self._started_at = time.monotonic_ns()

    def stop(self) -> None:
        """Nothing to send here: the runtime's last command (damping on shutdown) stays held by the node."""

    # --- commands ---------------------------------------------------------------------------
    def send(self, cmd: JointCommand) -> None:
        """Publish now: every control period and every state change (an e-stop's damping) is one sample."""
        t0 = time.perf_counter_ns()
        self._commands.publish(cmd)
        self.sent += 1
        if len(self.publish_ns) < 100000:
            self.publish_ns.append(time.perf_counter_ns() - t0)

    def heartbeat(self, state: str, healthy: bool) -> None:
        """The runtime's liveness for ``guidewalk-guard``: one per tick, beside the command."""
        self._heartbeat_seq = (self._heartbeat_seq + 1) & 0xFFFFFFFF
        sec, nsec = m.header_now()
        self._heartbeat_writer.write(m.Heartbeat(sec, nsec, self._heartbeat_seq, state, bool(healthy)))

    # --- state ------------------------------------------------------------------------------
    def _poll_state(self) -> None:
        sample = self._states.take()
        if sample is None:
            return
        received = time.monotonic_ns()
        try:
            to_robot = self.map.to_robot_order
            q, qd, tau = to_robot(sample.q, "q"), to_robot(sample.v, "v"), to_robot(sample.tau, "tau")
            to_robot(sample.vd, "vd")
            if not (np.all(np.isfinite(q)) and np.all(np.isfinite(qd)) and np.all(np.isfinite(tau))):
                raise ValueError("non-finite values")
        except (ValueError, TypeError) as e:
            self._states.reject("bad_length" if "entries" in str(e) else "non_finite", e)
            self._bad_streak += 1
            self._last_bad = f"joint state dropped: {e}"
            if self._latest is not None:  # a watchdog that finds the kept state stale says why it is
                self._latest = replace(self._latest, source=f"leju, {self._last_bad}")
            return
        self._states.accepted += 1
        self._bad_streak = 0
        stamp = received - wall_age_ns(m.header_ns(sample))
        self._latest = JointState(q, qd, tau, stamp, received, source="leju")

    def _poll_hardware(self) -> None:
        sample = self._hw.take()
        if sample is None:
            return
        try:
            state = m.HardwareState(sample.data)
        except ValueError:
            self._hw.reject("unknown_state", repr(sample.data)[:40])
            state = m.HardwareState.UNKNOWN
        self._hw.accepted += 1
        if state != self._hw_state:
            log.info("hardware node: %s", state.value)
        self._hw_state, self._hw_state_at = state, time.monotonic_ns()
        self._was_ready = self._was_ready or state == m.HardwareState.READY_OK

    def latest(self) -> JointState | None:
        with self._lock:
            self._poll_state()
            return self._latest

    @property
    def rejected(self) -> Counter:
        """Joint-state and hardware-state samples dropped, by reason."""
        return self._states.rejected + self._hw.rejected

    @property
    def hardware_state(self) -> m.HardwareState | None:
        with self._lock:
            self._poll_hardware()
            return self._hw_state

    def ready_refusal(self) -> str | None:
        """Why the runtime must not arm now (None once the node reports ``ready_ok``)."""
        state = self.hardware_state
        if state == m.HardwareState.READY_OK:
            return None
        if state is None:
            return "Leju's hardware node has not reported its state on /rt/hardware/state"
        return f"Leju's hardware node reports '{state.value}', not 'ready_ok'"

    def wait_ready(self, timeout_s: float | None = None) -> str | None:
        """Block until ``ready_ok`` or ``timeout_s`` (the config's by default); the refusal, or None."""
        deadline = time.monotonic() + (self.cfg.ready_timeout_s if timeout_s is None else timeout_s)
        while True:
            refusal = self.ready_refusal()
            if refusal is None or time.monotonic() >= deadline:
                return refusal
            time.sleep(0.02)

    def health(self, stats: bool = True) -> BusHealth:
        with self._lock:
            self._poll_hardware()
            self._poll_state()
            state, at, streak, bad = self._hw_state, self._hw_state_at, self._bad_streak, self._last_bad
        counters = {"sent": self.sent, "received": self._states.accepted,
                    "rejected": sum(self._states.rejected.values()) + sum(self._hw.rejected.values())}
        if stats and self.publish_ns:
            p = np.percentile(self.publish_ns, [50, 99]) / 1e3
            counters |= {"publish_p50_us": int(p[0]), "publish_p99_us": int(p[1])}
        if streak >= self.cfg.bad_states_to_fault:
            return BusHealth(False, f"{streak} malformed joint states in a row ({bad})", counters)
        if state is not None and state != m.HardwareState.READY_OK:
            return BusHealth(False, f"Leju's hardware node reports '{state.value}'", counters)
        age_s = (time.monotonic_ns() - (at or self._started_at)) / 1e9
        if age_s > self.cfg.hardware_state_max_age_s:
            what = "stopped reporting its state" if at else "never reported its state"
            return BusHealth(False, f"Leju's hardware node {what} ({age_s:.1f} s)", counters)
        return BusHealth(True, "", counters)


def imu_from_vendor(sample: m.ImuData) -> wire.ImuMsg:
    """The node's IMU sample in the contract's convention. Both are gyro in the body frame (rad/s),
    specific force with gravity (m/s²) and a (w, x, y, z) body-in-world quaternion, so this is a
    checked copy: ValueError on non-finite values or a quaternion that is not a unit one."""
    gyro, acc, quat = (np.asarray(x, dtype=float) for x in (sample.gyro, sample.acc, sample.quat))
    if gyro.shape != (3,) or acc.shape != (3,) or quat.shape != (4,):
        raise ValueError("IMU arrays must have 3, 3 and 4 entries")
    if not (np.all(np.isfinite(gyro)) and np.all(np.isfinite(acc)) and np.all(np.isfinite(quat))):
        raise ValueError("IMU sample holds non-finite values")
    norm = float(np.linalg.norm(quat))
    if not 0.9 <= norm <= 1.1:
        raise ValueError(f"IMU quaternion norm {norm:.3f} is not 1")
    return wire.ImuMsg(gyro, acc, quat / norm)


class LejuImu:
    """``/rt/imu_state`` as the runtime's IMU source: ``latest()`` -> (stamp, received, ImuMsg)."""

    def __init__(self, cfg: LejuBusConfig | None = None, endpoints: LejuEndpoints | None = None):
        self.cfg = (cfg or LejuBusConfig()).validate()
        self.endpoints = endpoints
        self._latest: tuple[int, int, wire.ImuMsg] | None = None
        self._lock = threading.Lock()

    def start(self) -> None:
        if self.endpoints is None:
            self.endpoints = LejuEndpoints(self.cfg.dds)
        self._reader = PolledReader(self.endpoints.reader(m.TOPIC_IMU, m.ImuData), "leju imu")

    def stop(self) -> None:
        pass

    @property
    def rejected(self) -> Counter:
        return self._reader.rejected

    def latest(self) -> tuple[int, int, wire.ImuMsg] | None:
        with self._lock:
            sample = self._reader.take()
            if sample is not None:
                received = time.monotonic_ns()
                try:
                    msg = imu_from_vendor(sample)
                except ValueError as e:
                    self._reader.reject("bad_imu", e)
                else:
                    self._reader.accepted += 1
                    self._latest = (received - wall_age_ns(m.header_ns(sample)), received, msg)
            return self._latest
