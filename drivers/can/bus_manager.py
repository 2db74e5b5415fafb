"""``CanJointBus``: the JointBus for the Motorevo arm and head motors, over one or more python-can buses.

Each configured channel gets one thread running a fixed-rate cycle: send one frame to every motor
(the command, or a rest/enable frame while that motor is being brought up), then collect the one
reply each motor owes within ``reply_window`` of the period. A motor is brought up by the documented
sequence, rest (FD) then enable (FC), with its replies checked; ``request_recovery`` reruns it for
faulted motors. Error codes, silent motors, bus-off and send failures show in ``health()`` as soon
as the reply (or the missing reply, at the cycle's end) is seen.

Counters: ``cycles``; ``sent`` frames; ``received`` feedback frames; ``lost``: frames not answered
within their cycle's window; ``late``: replies that came after it (so also counted lost);
``errors`` = ``decode_errors`` + ``error_frames`` + ``send_errors`` + ``recv_errors``;
``overruns``: cycles that ran past their period; ``clipped``: command frames with a value clipped
to its range. ``counters()`` adds request->feedback and full-cycle latency p50/p99 in µs.

The same code runs in simulation (python-can's ``socketcand`` client against
``sim_hw.can_motors.SocketcandServer``) and on the robot (``socketcan`` on ``can0``, CAN-FD).

Rate limits. A channel with bit rates (every ``socketcan`` one) refuses a rate whose frames fill
more than ``max_wire_load`` of the wire: the robot's 14 motors on one 1/2 Mbit/s CAN-FD bus need
2.31 ms a cycle, so at most ~390 Hz there (Leju runs 250 Hz); 500 Hz-1 kHz needs the motors split
over more buses (the power board has separate left-arm, right-arm and neck connectors) or a faster
data phase. The emulator's TCP link has no wire; there the limit is the two Python processes.
"""
from __future__ import annotations

import logging
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from enum import Enum
from typing import Any, Mapping, Sequence

import can
import numpy as np

from drivers.can.codec import (CanDecodeError, CanMotor, CommandPacker, SpecialCommand, can_motors,
                               decode_feedback, describe_error, encode_special,
                               error_clearable, frame_wire_time_s, is_bus_off, ranges_of)
from drivers.joint_bus import BusHealth, JointCommand, JointState
from drivers.robot import ROBOT, RobotDescription


@dataclass(frozen=True)
class CanChannelConfig:
    """One python-can bus and the robot-description channel (``BusSlot.channel``) it carries."""

    name: str = "can0"
    interface: str = "socketcan"
    channel: str = "can0"
    fd: bool = False
    options: Mapping[str, Any] = field(default_factory=dict)  # more python-can kwargs (host, port, ...)
    # The wire's bit rates, for the cycle-time budget (set on the adapter, e.g. ``ip link``, not here);
    # None: no wire (the emulator's TCP link), no budget.
    bitrate: float | None = None
    data_bitrate: float | None = None  # CAN-FD data phase; None: classic CAN

    def cycle_wire_time_s(self, motors: int) -> float:
        """Bus time of one cycle: a command and its reply per motor (0 without a wire)."""
        return 0.0 if self.bitrate is None else 2 * motors * frame_wire_time_s(
            self.bitrate, self.data_bitrate if self.fd else None)

    @classmethod
    def socketcand(cls, host: str, port: int, channel: str = "can0", name: str | None = None) -> "CanChannelConfig":
        """The emulator: python-can's socketcand client, TCP_NODELAY on (``tcp_tune``)."""
        return cls(name or channel, "socketcand", channel, False, {"host": host, "port": port, "tcp_tune": True})

    @classmethod
    def socketcan(cls, channel: str = "can0", fd: bool = True, name: str | None = None) -> "CanChannelConfig":
        """The robot: kernel SocketCAN (the BUSMUST adapter), CAN-FD at 1/2 Mbit/s as the LLD configures it."""
        return cls(name or channel, "socketcan", channel, fd, bitrate=1e6, data_bitrate=2e6 if fd else None)

    def open(self) -> can.BusABC:
        if self.interface == "socketcand":
            _quiet_partial_reads()
        return can.Bus(interface=self.interface, channel=self.channel, fd=self.fd, **dict(self.options))


class _DropPartialReads(logging.Filter):
    """python-can's socketcand client warns whenever a TCP read ends mid-frame, which is routine."""

    def filter(self, record: logging.LogRecord) -> bool:
        return not record.getMessage().startswith("Got incomplete message")


def _quiet_partial_reads() -> None:
    log = logging.getLogger("can.interfaces.socketcand.socketcand")
    if not any(isinstance(f, _DropPartialReads) for f in log.filters):
        log.addFilter(_DropPartialReads())


@dataclass(frozen=True)
class CanBusConfig:
    channels: tuple[CanChannelConfig, ...] = (CanChannelConfig(),)
    rate_hz: float = 500.0
    reply_window: float = 0.95  # fraction of the period spent waiting for the cycle's replies
    max_wire_load: float = 0.9  # refuse a rate whose frames would fill more of the wire than this
    max_missed: int = 3  # consecutive missing replies before a motor counts as not answering
    bringup_attempts: int = 5  # cycles each of rest and enable may take before the motor fails ...
    # ... and, for missing replies, at least this long: a loaded host stalls a cycle thread for 20 ms
    # (5 cycles at 250 Hz) now and then, which must not fail a motor that is merely not heard yet
    bringup_timeout_s: float = 0.3
    startup_timeout_s: float = 1.0  # start() waits this long for every motor to come up
    command_stale_s: float | None = 0.25  # no send() for this long: damp, and say so in health()
    stats_window: int = 4096  # latency samples kept for p50/p99 (about 0.6 s of replies at 500 Hz)


class Phase(Enum):
    REST = "rest"  # sending rest (FD), waiting for its reply
    ENABLE = "enable"  # sending enable (FC), waiting for an error-free reply
    ACTIVE = "active"  # sending commands
    FAILED = "failed"  # bring-up failed; polled with damping commands so its feedback stays visible


@dataclass
class _Link:
    """What the host knows about one motor."""

    spec: CanMotor
    phase: Phase = Phase.REST
    attempts: int = 0
    unanswered_since_ns: int | None = None  # the first missed reply of this bring-up phase
    missed: int = 0
    answered: bool = False
    waiting: bool = False  # this cycle's frame is not answered yet
    # Unanswered frames, oldest first. Replies keep their order but carry no sequence number, so a
    # reply answers the oldest frame still expected. Two views with different patience:
    recent: deque[tuple[int, int]] = field(default_factory=deque)  # (cycle, sent ns), for timing: one period
    bringup: deque[tuple[int, Phase]] = field(default_factory=deque)  # (sent ns, phase), for bring-up: long
    q: float = float("nan")
    qd: float = float("nan")
    tau: float = float("nan")
    temperature: int = 0
    error: int = 0
    fail_reason: str = ""


class _Ring:
    """The last ``n`` samples, for percentiles."""

    def __init__(self, n: int) -> None:
        self._a = np.zeros(n)
        self._i = 0
        self._full = False

    def add(self, x: float) -> None:
        self._a[self._i] = x
        self._i = (self._i + 1) % len(self._a)
        self._full = self._full or self._i == 0

    def samples(self) -> np.ndarray:
        return (self._a if self._full else self._a[:self._i]).copy()


BRINGUP_EXPIRY_S = 0.1  # far beyond any reply latency, so a slow reply cannot pass for a later frame's

COUNTERS = ("cycles", "sent", "received", "late", "lost", "errors", "decode_errors", "error_frames",
            "send_errors", "recv_errors", "overruns", "clipped")


class _Channel:
    """One bus and its motors, cycled by its own thread."""

    def __init__(self, cfg: CanChannelConfig, robot: RobotDescription, bus_cfg: CanBusConfig,
                 owner: "CanJointBus") -> None:
        specs = can_motors(robot, cfg.name)
        if not specs:
            raise ValueError(f"the robot has no CAN motors on channel {cfg.name!r}")
        wire_s = cfg.cycle_wire_time_s(len(specs))
        if wire_s * bus_cfg.rate_hz > bus_cfg.max_wire_load:
            raise ValueError(
                f"{bus_cfg.rate_hz:g} Hz is more than channel {cfg.name!r} can carry: {len(specs)} motors need "
                f"{wire_s * 1e3:.2f} ms of wire time per cycle at {cfg.bitrate / 1e6:g}"
                f"{'/' + format(cfg.data_bitrate / 1e6, 'g') if cfg.fd and cfg.data_bitrate else ''} Mbit/s; "
                f"at most {bus_cfg.max_wire_load / wire_s:.0f} Hz (split the motors over more buses for more)")
        self.cfg, self.bus_cfg, self.owner = cfg, bus_cfg, owner
        self.ranges = ranges_of(specs)
        self.links = {mid: _Link(s) for mid, s in sorted(specs.items())}
        self.packer = CommandPacker(tuple(self.links), self.ranges)
        # (command, phases, frames, clipped frames); the command by identity: send() stores a fresh copy
        self._packed: tuple[JointCommand | None, tuple[Phase, ...], list[tuple[int, can.Message]], int] | None = None
        self.joint_of = np.array([lk.spec.joint_index for lk in self.links.values()], dtype=np.int64)
        # Before the first command, when commands go stale and for failed motors: damping at the joint's kd.
        self.idle_values = np.zeros((len(self.links), 5))
        self.idle_values[:, 3] = robot.kd[self.joint_of]
        self.counters = dict.fromkeys(COUNTERS, 0)
        self.decode_reasons: dict[str, int] = {}
        self.latency_us = _Ring(bus_cfg.stats_window)
        self.cycle_us = _Ring(bus_cfg.stats_window)
        self.bus_off = False
        self.bus_off_cycle = 0  # the cycle that saw the bus-off report; only a later cycle's reply clears it
        self.cycle = 0  # number of the cycle in progress
        self.period_ns = int(1e9 / bus_cfg.rate_hz)
        self.bus_error = ""
        self.silent_cycles = 0  # consecutive cycles in which no motor answered
        self.lock = threading.Lock()  # guards everything above against health()/latest() readers
        self.state_ns = (0, 0)  # (newest reply, cycle end) monotonic ns
        self.started = threading.Event()  # every motor through its first bring-up (up or failed)
        self.stop_flag = threading.Event()
        self.recover_ids: set[int] = set()
        self.bus: can.BusABC | None = None
        self.thread = threading.Thread(target=self._run, name=f"can-{cfg.name}", daemon=True)
        self.crash = ""

    # --- the cycle ---------------------------------------------------------------------------
    def _run(self) -> None:
        period = 1.0 / self.bus_cfg.rate_hz
        next_t = time.monotonic()
        try:
            while not self.stop_flag.is_set():
                # Replies get the window from the actual start: a late start must not cost a cycle's replies.
                self._cycle(time.monotonic() + self.bus_cfg.reply_window * period)
                next_t += period
                delay = next_t - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                else:
                    with self.lock:
                        self.counters["overruns"] += 1
                    next_t = time.monotonic()
        except Exception as e:  # surfaced by health(); the motors' watchdogs take over
            self.crash = repr(e)
            raise

    def _cycle(self, deadline: float) -> None:
        bus = self.bus
        assert bus is not None
        self._drain(bus)
        self._take_recovery()
        frames = self._frames()
        t0 = time.perf_counter_ns()
        with self.lock:
            self.counters["cycles"] += 1
            self.cycle = self.counters["cycles"]
        for mid, msg in frames:
            link = self.links[mid]
            try:
                bus.send(msg)
            except (can.CanError, OSError) as e:
                with self.lock:
                    self.counters["send_errors"] += 1
                    self.counters["errors"] += 1
                    self.bus_error = f"send failed: {e}"
                continue
            sent_ns = time.perf_counter_ns()
            link.waiting = True
            self._expire(link, sent_ns)  # bounds the queues of a motor that never answers
            link.recent.append((self.cycle, sent_ns))
            link.bringup.append((sent_ns, link.phase))
            with self.lock:
                self.counters["sent"] += 1
        self._collect(bus, deadline)
        with self.lock:
            now_ns = time.perf_counter_ns()
            self.cycle_us.add((now_ns - t0) / 1e3)
            for link in self.links.values():
                if link.waiting:
                    link.waiting = False
                    link.missed += 1
                    self.counters["lost"] += 1
                    self._bringup_missed(link, now_ns)
            self.silent_cycles = self.silent_cycles + 1 if all(lk.missed > 0 for lk in self.links.values()) else 0
            self.state_ns = (self.state_ns[0], time.monotonic_ns())
        if all(lk.phase in (Phase.ACTIVE, Phase.FAILED) for lk in self.links.values()):
            self.started.set()

    def _frames(self) -> list[tuple[int, can.Message]]:
        """This cycle's frames. The runtime commands at 50 Hz and the bus cycles at 250-1000 Hz, so the
        frames of one (command, bring-up phases) pair are packed once and resent: packing costs a
        few hundred µs, a sixth of a 500 Hz cycle, that the replies would otherwise lose."""
        cmd = self.owner.command_for_cycle()
        phases = tuple(lk.phase for lk in self.links.values())
        if self._packed is None or self._packed[0] is not cmd or self._packed[1] != phases:
            self._packed = (cmd, phases, *self._pack(cmd))
        _, _, out, clipped = self._packed
        if clipped:
            with self.lock:
                self.counters["clipped"] += clipped
        return out

    def _pack(self, cmd: JointCommand | None) -> tuple[list[tuple[int, can.Message]], int]:
        values = self.idle_values.copy()
        if cmd is not None:
            live = np.array([lk.phase is Phase.ACTIVE for lk in self.links.values()])
            j = self.joint_of[live]
            values[live] = np.stack((cmd.q[j], cmd.qd[j], cmd.kp[j], cmd.kd[j], cmd.tau_ff[j]), axis=1)
        data, clipped = self.packer.pack(values)
        out = []
        for (mid, link), d in zip(self.links.items(), data):
            if link.phase is Phase.REST:
                d = encode_special(mid, SpecialCommand.REST, self.ranges).data
            elif link.phase is Phase.ENABLE:
                d = encode_special(mid, SpecialCommand.ENABLE, self.ranges).data
            out.append((mid, can.Message(arbitration_id=mid, data=d, is_extended_id=False, is_fd=self.cfg.fd,
                                         bitrate_switch=self.cfg.fd)))
        return out, int(np.count_nonzero(clipped.any(axis=1)))

    def _drain(self, bus: can.BusABC) -> None:
        """Frames already queued before this cycle sends anything."""
        while True:
            msg = self._recv(bus, 0.0)
            if msg is None:
                return
            self._handle(msg)

    def _collect(self, bus: can.BusABC, deadline: float) -> None:
        while any(lk.waiting for lk in self.links.values()):
            left = deadline - time.monotonic()
            if left <= 0:
                return
            msg = self._recv(bus, left)
            if msg is not None:
                self._handle(msg)

    def _recv(self, bus: can.BusABC, timeout: float) -> can.Message | None:
        try:
            return bus.recv(timeout)
        except (can.CanError, OSError) as e:
            with self.lock:
                self.counters["recv_errors"] += 1
                self.counters["errors"] += 1
                self.bus_error = f"receive failed: {e}"
            return None

    def _handle(self, msg: can.Message) -> None:
        now_pc, now_mono = time.perf_counter_ns(), time.monotonic_ns()
        with self.lock:
            if msg.is_error_frame:
                self.counters["error_frames"] += 1
                self.counters["errors"] += 1
                if is_bus_off(msg):
                    self.bus_off, self.bus_off_cycle = True, self.cycle
                return
            try:
                fb = decode_feedback(msg, self.ranges)
            except CanDecodeError as e:
                self.counters["decode_errors"] += 1
                self.counters["errors"] += 1
                self.decode_reasons[e.reason] = self.decode_reasons.get(e.reason, 0) + 1
                return
            link = self.links[fb.motor_id]
            self.counters["received"] += 1
            on_time = self._time_reply(link, now_pc)
            link.q, link.qd, link.tau = fb.position, fb.velocity, fb.torque
            link.temperature, link.error = fb.temperature, fb.error
            link.missed, link.answered = 0, True
            if on_time and self.cycle > self.bus_off_cycle:
                self.bus_off, self.bus_error = False, ""  # a frame sent since the report got through
            self.state_ns = (now_mono, self.state_ns[1])
            self._bringup_reply(link, self._bringup_answered(link, now_pc))

    def _time_reply(self, link: _Link, now_ns: int) -> bool:
        """Match a reply to its frame for the statistics; True when it answers this cycle's frame.

        Frames more than a period old are given up on here: were they kept, one lost reply would
        shift every later reply onto the frame before its own, and each would look late.
        """
        self._expire(link, now_ns)
        q = link.recent
        if not q:
            self.counters["late"] += 1  # answers a frame already given up on
            return False
        cycle, sent_ns = q.popleft()
        self.latency_us.add((now_ns - sent_ns) / 1e3)
        if cycle == self.cycle and link.waiting:
            link.waiting = False
            return True
        self.counters["late"] += 1
        return False

    def _bringup_answered(self, link: _Link, now_ns: int) -> Phase | None:
        """The phase of the frame a reply answers, for bring-up, with a long memory.

        Feedback carries no motor state, so this is what keeps a slow reply to rest (or to a
        command, which a resting motor answers just the same) from passing as the acceptance of a
        later enable.
        """
        return link.bringup.popleft()[1] if link.bringup else None

    def _expire(self, link: _Link, now_ns: int) -> None:
        while link.recent and now_ns - link.recent[0][1] > self.period_ns:
            link.recent.popleft()
        while link.bringup and now_ns - link.bringup[0][0] > BRINGUP_EXPIRY_S * 1e9:
            link.bringup.popleft()

    # --- bring-up (rest, then enable) ----------------------------------------------------------
    def _bringup_reply(self, link: _Link, answers: Phase | None) -> None:
        if link.phase is not answers:
            return
        if link.phase is Phase.REST:
            if link.error and not error_clearable(link.error):
                self._fail(link, f"rest left {describe_error(link.error)}")
            else:
                link.phase, link.attempts, link.unanswered_since_ns = Phase.ENABLE, 0, None
        elif link.phase is Phase.ENABLE:
            if link.error == 0:
                link.phase, link.attempts, link.unanswered_since_ns = Phase.ACTIVE, 0, None
            else:
                link.attempts += 1
                if link.attempts >= self.bus_cfg.bringup_attempts:
                    self._fail(link, f"enable refused: {describe_error(link.error)}")

    def _bringup_missed(self, link: _Link, now_ns: int) -> None:
        if link.phase in (Phase.REST, Phase.ENABLE):
            link.attempts += 1
            if link.unanswered_since_ns is None:
                link.unanswered_since_ns = now_ns
            waited_s = (now_ns - link.unanswered_since_ns) / 1e9
            if link.attempts >= self.bus_cfg.bringup_attempts and waited_s >= self.bus_cfg.bringup_timeout_s:
                self._fail(link, f"no reply to {link.phase.value}")

    @staticmethod
    def _fail(link: _Link, reason: str) -> None:
        link.phase, link.fail_reason, link.attempts, link.unanswered_since_ns = Phase.FAILED, reason, 0, None

    def _take_recovery(self) -> None:
        with self.lock:
            ids, self.recover_ids = self.recover_ids, set()
            for mid in ids:
                link = self.links[mid]
                if link.phase is Phase.FAILED or link.error:
                    link.phase, link.attempts, link.fail_reason, link.unanswered_since_ns = Phase.REST, 0, "", None


class CanJointBus:
    """JointBus over CAN for every robot joint on the configured channels (arm joints 2-7, head)."""

    def __init__(self, config: CanBusConfig = CanBusConfig(), robot: RobotDescription = ROBOT) -> None:
        if not 0.0 < config.reply_window <= 1.0:
            raise ValueError("reply_window must be within (0, 1]")
        self.config, self.robot = config, robot
        self._channels = [_Channel(c, robot, config, self) for c in config.channels]
        self.joint_indices: Sequence[int] = sorted(
            lk.spec.joint_index for ch in self._channels for lk in ch.links.values())
        if len(set(self.joint_indices)) != len(self.joint_indices):
            raise ValueError("a joint is configured on two channels")
        self._cmd: JointCommand | None = None
        self._cmd_mono = 0.0
        self._cmd_lock = threading.Lock()
        self._running = False

    # --- JointBus ------------------------------------------------------------------------------
    def start(self) -> None:
        """Open the buses, bring every motor up (rest, enable) and start cycling; waits for bring-up."""
        if self._running:
            return
        if any(ch.thread.ident is not None for ch in self._channels):
            raise RuntimeError("a CanJointBus runs once; make a new one to start again")
        try:
            for ch in self._channels:
                ch.bus = ch.cfg.open()
        except Exception:
            for ch in self._channels:
                if ch.bus is not None:
                    ch.bus.shutdown()
            raise
        self._running = True
        for ch in self._channels:
            ch.thread.start()
        deadline = time.monotonic() + self.config.startup_timeout_s
        for ch in self._channels:
            ch.started.wait(max(deadline - time.monotonic(), 0.0))

    def stop(self) -> None:
        """Stop cycling; the motors' own command watchdogs then put them into damping."""
        if not self._running:
            return
        self._running = False
        for ch in self._channels:
            ch.stop_flag.set()
        for ch in self._channels:
            ch.thread.join(timeout=2.0)
            if ch.bus is not None:
                ch.bus.shutdown()

    def send(self, cmd: JointCommand) -> None:
        cmd.validate(self.robot.num_joints)
        stored = JointCommand(cmd.q.copy(), cmd.qd.copy(), cmd.kp.copy(), cmd.kd.copy(), cmd.tau_ff.copy(),
                              cmd.stamp_ns)
        with self._cmd_lock:
            self._cmd, self._cmd_mono = stored, time.monotonic()

    def latest(self) -> JointState | None:
        if not all(any(lk.answered for lk in ch.links.values()) for ch in self._channels):
            return None
        n = self.robot.num_joints
        q, qd, tau = np.full(n, np.nan), np.full(n, np.nan), np.full(n, np.nan)
        fault = np.zeros(n, dtype=np.int64)
        stamps, received = [], []
        for ch in self._channels:
            with ch.lock:
                for lk in ch.links.values():
                    i = lk.spec.joint_index
                    q[i], qd[i], tau[i], fault[i] = lk.q, lk.qd, lk.tau, lk.error
                stamps.append(ch.state_ns[0])
                received.append(ch.state_ns[1])
        oldest = int(np.argmin(stamps))
        return JointState(q=q, qd=qd, tau=tau, stamp_ns=stamps[oldest], received_ns=max(received), fault=fault,
                          source=f"CAN {self._channels[oldest].cfg.name}")

    def health(self, stats: bool = True) -> BusHealth:
        """``stats=False`` leaves out the latency percentiles (~1 ms to compute), for per-tick checks."""
        reasons: list[str] = []
        faulted: set[int] = set()
        if not self._running:
            reasons.append("not running")
        if self._command_stale():
            reasons.append(f"no command for over {self.config.command_stale_s} s: damping")
        for ch in self._channels:
            name = ch.cfg.name
            with ch.lock:
                if ch.crash:
                    reasons.append(f"{name}: bus thread died: {ch.crash}")
                if ch.bus_off:
                    reasons.append(f"{name}: bus-off")
                if ch.bus_error:
                    reasons.append(f"{name}: {ch.bus_error}")
                # as for one motor (max_missed): a loaded host stalls a cycle's replies past their window now
                # and then, and a single silent cycle (2 ms) is no proof that the bus is gone
                if ch.silent_cycles >= self.config.max_missed and self._running:
                    reasons.append(f"{name}: no motor answered the last {ch.silent_cycles} cycles")
                for mid, lk in ch.links.items():
                    what = self._motor_problem(lk)
                    if what:
                        faulted.add(lk.spec.joint_index)
                        reasons.append(f"{name} 0x{mid:02X} {lk.spec.joint_name}: {what}")
        return BusHealth(ok=not reasons, reason="; ".join(reasons), counters=self.counters(stats),
                         faulted_joints=tuple(sorted(faulted)))

    # --- beyond the protocol -------------------------------------------------------------------
    def _motor_problem(self, lk: _Link) -> str:
        if lk.phase is Phase.FAILED:
            return f"bring-up failed ({lk.fail_reason})"
        if lk.error:
            return describe_error(lk.error)
        if lk.missed >= self.config.max_missed:
            return f"not answering ({lk.missed} cycles)"
        if lk.phase is not Phase.ACTIVE:
            return f"coming up ({lk.phase.value})"
        return ""

    def counters(self, stats: bool = True) -> dict[str, int]:
        """Counters summed over channels, plus (``stats``) latency p50/p99 in µs (request -> reply, full cycle)."""
        out = dict.fromkeys(COUNTERS, 0)
        for ch in self._channels:
            with ch.lock:
                for k in COUNTERS:
                    out[k] += ch.counters[k]
        if not stats:
            return out
        lat, cyc = self.latency_us(), self.cycle_latency_us()
        out.update(latency_p50_us=_us(lat[0]), latency_p99_us=_us(lat[1]),
                   cycle_p50_us=_us(cyc[0]), cycle_p99_us=_us(cyc[1]))
        return out

    def latency_us(self, percentiles: Sequence[float] = (50.0, 99.0)) -> list[float]:
        """Request -> feedback latency percentiles over the recent replies, all channels."""
        return self._percentiles("latency_us", percentiles)

    def cycle_latency_us(self, percentiles: Sequence[float] = (50.0, 99.0)) -> list[float]:
        """First request -> last feedback (or the reply deadline) of a cycle."""
        return self._percentiles("cycle_us", percentiles)

    def _percentiles(self, attr: str, percentiles: Sequence[float]) -> list[float]:
        parts = []
        for ch in self._channels:
            with ch.lock:  # copy under the lock, sort outside it: the bus thread must not wait on us
                parts.append(getattr(ch, attr).samples())
        a = np.concatenate(parts)
        return [float(v) for v in np.percentile(a, percentiles)] if len(a) else [float("nan")] * len(percentiles)

    def request_recovery(self, joints: Sequence[int] | None = None) -> None:
        """Rerun rest then enable on the given joints (default: every faulted one) at the next cycle."""
        for ch in self._channels:
            with ch.lock:
                for mid, lk in ch.links.items():
                    if joints is None or lk.spec.joint_index in joints:
                        ch.recover_ids.add(mid)

    def decode_error_reasons(self) -> dict[str, int]:
        out: dict[str, int] = {}
        for ch in self._channels:
            with ch.lock:
                for k, v in ch.decode_reasons.items():
                    out[k] = out.get(k, 0) + v
        return out

    def command_for_cycle(self) -> JointCommand | None:
        """The command the bus threads transmit: the latest one, or None (damping) before any or when stale."""
        with self._cmd_lock:
            return None if self._command_stale_locked() else self._cmd

    def _command_stale(self) -> bool:
        with self._cmd_lock:
            return self._command_stale_locked()

    def _command_stale_locked(self) -> bool:
        limit = self.config.command_stale_s
        return (self._cmd is not None and limit is not None
                and time.monotonic() - self._cmd_mono > limit)


def _us(x: float) -> int:
    return -1 if np.isnan(x) else int(round(x))
