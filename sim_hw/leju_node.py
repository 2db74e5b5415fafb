"""The emulator's stand-in for Leju's hardware node: the same DDS topics, types and QoS, the documented
start-up, and the node's command semantics (leju_sdk.md §1).

- Start-up: ``initializing`` for ``init_s``, then a move of every joint to 0 rad at 60 deg/s, then
  ``ready_ok``, holding zero until the first command arrives. ``/rt/hardware/state`` at 1 Hz.
- Commands are rejected unless the state is ``ready_ok`` and all six arrays have 28 entries (and
  here also unless finite, with CSP or CST modes); an accepted one is held by the drives for ever:
  the node has no command timeout, which is why ``guidewalk-guard`` exists.
- CSP in the emulator's 1 kHz PD: tau = kp (q* - q) + kd (v* - v) + tau_ff, clamped to the effort limit.
- Any ``/rt/hardware/stop`` sample: ``stopped``, the drives go limp and the 1 kHz streams end, as the
  node shuts the hardware down.
- Faults for tests (control op ``leju_fault``): a forced hardware state, a silent joint-state stream,
  joint-state arrays of the wrong length; ``never_ready`` keeps the node initializing.

Latency, loss and reordering of commands and sensor latency are the emulator's (``Faults``), as for
its other links. The node's own start-up gains are not documented; the hold gains stand in for them.
"""
from __future__ import annotations

import logging
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from drivers.joint_bus import JointCommand
from drivers.kinematics import quat_gravity_yaw
from drivers.leju import messages as m
from drivers.leju.bus import LejuEndpoints, PolledReader
from drivers.leju.domain import DdsConfig
from drivers.leju.joint_map import VendorJointMap
from drivers.robot import RobotDescription

log = logging.getLogger(__name__)

MOVE_TO_ZERO_RAD_S = np.deg2rad(60.0)  # JointMoveTo(all 0 rad, 60 deg/s)
GRAVITY_M_S2 = 9.81


@dataclass
class LejuNodeFaults:
    hardware_state: str | None = None  # report this state (and act on it: error/stopped refuse commands)
    state_silent: bool = False  # publish no joint states
    state_length: int | None = None  # publish joint-state arrays of this length

    def update(self, req: dict) -> None:
        if "hardware_state" in req:
            s = req["hardware_state"]
            if s is not None:
                m.HardwareState(s)  # ValueError on an unknown state
            self.hardware_state = s
        if "state_silent" in req:
            self.state_silent = bool(req["state_silent"])
        if "state_length" in req:
            n = req["state_length"]
            if n is not None and (not isinstance(n, int) or not 0 <= n <= 64):
                raise ValueError("state_length must be an integer in [0, 64] or null")
            self.state_length = n


@dataclass
class CommandLog:
    """Arrival times (monotonic ns) of the commands this node accepted: when the last stiff one came and
    when damping first followed it (the dead-man guard's figure)."""

    accepted: int = 0
    rejected: Counter = field(default_factory=Counter)
    last_stiff_ns: int = 0
    first_damping_after_stiff_ns: int = 0
    stiff_after_damping: int = 0  # stiff commands that came after a damping one (a conflict, or a restart)

    def record(self, damping: bool, now_ns: int) -> None:
        self.accepted += 1
        if not damping:
            if self.first_damping_after_stiff_ns:
                self.stiff_after_damping += 1
            self.last_stiff_ns, self.first_damping_after_stiff_ns = now_ns, 0
        elif self.last_stiff_ns and not self.first_damping_after_stiff_ns:
            self.first_damping_after_stiff_ns = now_ns

    def report(self) -> dict:
        gap = (self.first_damping_after_stiff_ns - self.last_stiff_ns) / 1e6 if self.first_damping_after_stiff_ns else None
        return {"accepted": self.accepted, "rejected": dict(self.rejected), "last_stiff_ns": self.last_stiff_ns,
                "damping_after_stiff_ms": gap, "stiff_after_damping": self.stiff_after_damping}


class LejuNodeEmulator:
    """The hardware node's interface on DDS around the emulator's physics (driven from its physics thread)."""

    def __init__(self, robot: RobotDescription, dds: DdsConfig, init_s: float = 1.0, never_ready: bool = False):
        self.robot = robot
        self.dds = dds.validate(loopback_only=True)
        self.map = VendorJointMap.build(robot)
        self.init_s, self.never_ready = init_s, never_ready
        n, r = robot.num_joints, robot
        self._all, self._zeros = np.arange(n), np.zeros(n)
        z = self._zeros
        self._fixed = {"limp": (self._all, z, z, z, z, z), "damping": (self._all, z, z, z, r.kd, z),
                       "hold_zero": (self._all, z, z, r.hold_kp, r.hold_kd, z)}
        self.faults = LejuNodeFaults()
        self.log = CommandLog()
        self.published: Counter = Counter()
        self.endpoints: LejuEndpoints | None = None
        self.reset(0.0)

    # --- lifecycle --------------------------------------------------------------------------
    def start(self) -> None:
        e = self.endpoints = LejuEndpoints(self.dds)
        self._writers = {"state": e.writer(m.TOPIC_JOINT_STATE, m.JointState, reliable=False),
                         "imu": e.writer(m.TOPIC_IMU, m.ImuData, reliable=False),
                         "hardware": e.writer(m.TOPIC_HARDWARE_STATE, m.StringData, reliable=True)}
        self._cmds = PolledReader(e.reader(m.TOPIC_JOINT_CMD, m.JointCmd), "leju node commands")
        self._stop = PolledReader(e.reader(m.TOPIC_HARDWARE_STOP, m.StringData), "leju node stop")

    def reset(self, sim_time: float) -> None:
        """Power-up: initializing again, holding nothing until the move to zero."""
        self.phase = m.HardwareState.INITIALIZING
        self.phase_since = sim_time
        self.move_from: np.ndarray | None = None
        self.hold = False  # the node holds zero from ready_ok until the first command reaches the drives
        self._last_report = -np.inf

    @property
    def state(self) -> m.HardwareState:
        forced = self.faults.hardware_state
        return m.HardwareState(forced) if forced is not None else self.phase

    @property
    def streaming(self) -> bool:
        """The 1 kHz sensor loop runs from the end of the move to zero until a stop (start-up step 4)."""
        return self.phase == m.HardwareState.READY_OK

    # --- the node's own motion: start-up and stop ---------------------------------------------
    def drive_override(self, t: float, q: np.ndarray) -> tuple[np.ndarray, ...] | None:
        """The node's own targets for the drives at sim time ``t`` (None once commands drive them)."""
        if self.phase == m.HardwareState.STOPPED:
            return self._fixed["limp"]
        if self.phase == m.HardwareState.INITIALIZING:
            if self.never_ready or t - self.phase_since < self.init_s:
                return self._fixed["damping"]  # drives enabled, damping, while the hardware comes up
            if self.move_from is None:
                self.move_from, self.phase_since = q.copy(), t
            step = MOVE_TO_ZERO_RAD_S * (t - self.phase_since)
            target = np.sign(self.move_from) * np.maximum(np.abs(self.move_from) - step, 0.0)
            if not np.any(target):
                self.phase, self.hold = m.HardwareState.READY_OK, True
                log.info("emulated hardware node: ready_ok")
            r, z = self.robot, self._zeros
            return self._all, target, z, r.hold_kp, r.hold_kd, z
        return self._fixed["hold_zero"] if self.hold else None

    def on_applied(self) -> None:
        """A command reached the drives: from now on they hold what the commands say."""
        self.hold = False

    # --- DDS: commands in, sensors out --------------------------------------------------------
    def poll_commands(self, now_ns: int) -> list[tuple[int, JointCommand]]:
        """Accepted commands since the last poll: (header stamp in Unix ns, command in description order)."""
        out = []
        stop = self._stop.take()
        if stop is not None:
            self.phase, self.hold = m.HardwareState.STOPPED, False
            log.warning("emulated hardware node: stop received, hardware shut down")
        samples = self._take_all()
        for s in samples:
            reason = self._refusal(s)
            if reason is not None:
                self.log.rejected[reason] += 1
                continue
            to = self.map.to_robot_order
            cmd = JointCommand(to(s.q, "q"), to(s.v, "v"), to(s.kp, "kp"), to(s.kd, "kd"), to(s.tau, "tau"),
                               m.header_ns(s))
            self.log.record(not bool(np.any(cmd.kp > 0)), now_ns)
            out.append((m.header_ns(s), cmd))
        return out

    def _take_all(self) -> list:
        """Every command since the last poll (the reader keeps the newest; the guard's and the runtime's
        writers each deliver theirs)."""
        try:
            return [s for s in self._cmds.reader.take(N=16) if hasattr(s, "q")]
        except Exception as e:  # an undecodable sample
            self._cmds.reject("undecodable", e)
            return []

    def _refusal(self, s: m.JointCmd) -> str | None:
        if self.state != m.HardwareState.READY_OK:
            return "not_ready"
        n = self.map.size
        if any(len(a) != n for a in (s.q, s.v, s.tau, s.kp, s.kd, s.modes)):
            return "bad_length"
        if any(mode not in (m.Mode.CSP, m.Mode.CST) for mode in s.modes):
            return "unsupported_mode"
        arrays = np.array([s.q, s.v, s.tau, s.kp, s.kd], dtype=float)
        if not np.all(np.isfinite(arrays)) or np.any(arrays[3:] < 0):
            return "bad_values"
        return None

    def samples(self, t: float, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray, tau: np.ndarray,
                gyro: np.ndarray, acc: np.ndarray, quat: np.ndarray) -> dict[str, object]:
        """This tick's samples by writer (joint state and IMU every tick while streaming, state at 1 Hz)."""
        sec, nsec = m.header_now()
        out: dict[str, object] = {}
        if t - self._last_report >= 1.0:
            self._last_report = t
            out["hardware"] = m.StringData(sec, nsec, self.state.value)
        if not self.streaming:
            return out
        if not self.faults.state_silent:
            v = self.map.to_vendor_order
            n = self.faults.state_length
            cut = (lambda a: v(a).tolist()) if n is None else (lambda a: np.resize(v(a), n).tolist())
            out["state"] = m.JointState(sec, nsec, cut(q), cut(qd), cut(qdd), cut(tau))
        free_acc = acc + GRAVITY_M_S2 * quat_gravity_yaw(quat)[0]  # specific force minus gravity's reaction
        out["imu"] = m.ImuData(sec, nsec, gyro.tolist(), acc.tolist(), free_acc.tolist(), quat.tolist())
        return out

    def write(self, kind: str, sample: object) -> None:
        self._writers[kind].write(sample)
        self.published[kind] += 1

    def report(self) -> dict:
        return {"state": self.state.value, "domain_id": self.dds.domain_id, "published": dict(self.published),
                "commands": self.log.report(), "faults": vars(self.faults).copy()}
