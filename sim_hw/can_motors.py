"""Emulated Motorevo arm/head motors on CAN, served to the runtime over a socketcand TCP server.

The runtime talks to these motors through python-can's own ``socketcand`` client, exactly the code
path it would use against a real socketcand daemon; only the motors behind it are emulated. Each
motor behaves as kuavo.md §7 describes: it starts at rest, answers every frame it reads with one
feedback frame, quantises both ways, runs its own command watchdog (error 0x10, then damping),
heats with torque², latches error codes until rest (FD) then enable (FC), and can be made to fail
(an error code, silence, a lossy or bus-off bus; losses are seeded and repeatable).

The physics emulator reads ``CanMotorBank.targets()`` and writes ``update_measurements``; the
socketcand server threads call ``handle``; a lock keeps the two sides consistent.
"""
from __future__ import annotations

import argparse
import math
import random
import select
import socket
import sys
import threading
import time
from dataclasses import dataclass, field, replace
from enum import Enum
from typing import Callable

import can
import numpy as np

from drivers.can.codec import (CAN_ERR_BUSOFF, CanDecodeError, CanMotor, MotorCommand, MotorError,
                               MotorFeedback, SpecialCommand, can_motors, decode_command, encode_feedback,
                               error_clearable, ranges_of)
from drivers.robot import ROBOT, RobotDescription

Clock = Callable[[], float]


class MotorMode(Enum):
    REST = "rest"  # output off (no torque); the power-up state and after FD
    RUNNING = "running"  # force-position law on the latest command
    DAMPING = "damping"  # faulted or timed out while running: pure damping until rest + enable


@dataclass(frozen=True)
class ThermalModel:
    """First-order winding temperature: T -> ambient + heating * tau² * time_constant."""

    ambient_c: float = 25.0
    heating_c_per_nm2_s: float = 0.002
    time_constant_s: float = 600.0
    winding_limit_c: float = 110.0  # raises WINDING_OVER_TEMPERATURE
    hysteresis_c: float = 10.0  # must cool this far below the limit before rest clears it

    def step(self, temp_c: float, tau: float, dt: float) -> float:
        steady = self.ambient_c + self.heating_c_per_nm2_s * tau * tau * self.time_constant_s
        return steady + (temp_c - steady) * math.exp(-dt / self.time_constant_s)


@dataclass
class EmulatedMotor:
    """One Motorevo motor. Bus values are relative to its zero; joint values are the robot's."""

    spec: CanMotor
    timeout_s: float
    thermal: ThermalModel
    damping_kd: float
    range_faults: bool
    mode: MotorMode = MotorMode.REST
    error: int = 0
    persistent_error: bool = False  # an injected fault that rest cannot clear
    silent: bool = False  # reads nothing, answers nothing (cut cable, no power)
    command: MotorCommand = MotorCommand(0.0, 0.0, 0.0, 0.0, 0.0)
    last_command_s: float = 0.0
    zero_offset: float = 0.0  # joint angle that reads 0 on the bus
    q: float = 0.0
    qd: float = 0.0
    tau: float = 0.0
    temperature_c: float = 25.0

    def receive(self, payload: MotorCommand | SpecialCommand, now: float) -> MotorFeedback:
        self.tick(now)
        if payload is SpecialCommand.ENABLE:
            if self.error == 0:
                self.mode, self.last_command_s = MotorMode.RUNNING, now
                self.command = MotorCommand(self.q - self.zero_offset, 0.0, 0.0, 0.0, 0.0)
        elif payload is SpecialCommand.REST:
            self.mode = MotorMode.REST
            if self._clearable():
                self.error = 0
                if self.temperature_c > self.thermal.winding_limit_c:  # the cause is still there
                    self.error = MotorError.WINDING_OVER_TEMPERATURE
        elif payload is SpecialCommand.SET_ZERO:
            if self.mode is MotorMode.REST:  # zeroing a running motor would jump its setpoint
                self.zero_offset = self.q
        elif self.mode is MotorMode.RUNNING:
            self.command, self.last_command_s = payload, now
        return self.feedback()

    def _clearable(self) -> bool:
        if self.persistent_error or not error_clearable(self.error):
            return False
        if self.error == MotorError.WINDING_OVER_TEMPERATURE:
            return self.temperature_c < self.thermal.winding_limit_c - self.thermal.hysteresis_c
        return True

    def raise_error(self, code: int) -> None:
        if self.error == 0:
            self.error = code
        if self.mode is MotorMode.RUNNING:
            self.mode = MotorMode.DAMPING

    def tick(self, now: float) -> None:
        """The watchdog, evaluated lazily: its expiry time does not depend on when it is checked."""
        if self.mode is MotorMode.RUNNING and now - self.last_command_s > self.timeout_s:
            self.raise_error(MotorError.CAN_TIMEOUT)

    def measure(self, q: float, qd: float, tau: float, dt: float) -> None:
        self.q, self.qd, self.tau = q, qd, tau
        self.temperature_c = self.thermal.step(self.temperature_c, tau, dt)
        if self.temperature_c > self.thermal.winding_limit_c:
            self.raise_error(MotorError.WINDING_OVER_TEMPERATURE)
        if self.range_faults:
            rng = self.spec.can_range
            if not rng.position[0] <= q - self.zero_offset <= rng.position[1]:
                self.raise_error(MotorError.ANGLE_OUT_OF_RANGE)
            if not rng.velocity[0] <= qd <= rng.velocity[1]:
                self.raise_error(MotorError.SPEED_OUT_OF_RANGE)

    def feedback(self) -> MotorFeedback:
        return MotorFeedback(self.spec.motor_id, self.q - self.zero_offset, self.qd, self.tau,
                             int(round(self.temperature_c)), self.error)

    def output(self) -> tuple[float, float, float, float, float]:
        """(q*, qd*, kp, kd, tau_ff) in joint terms for the physics, per mode."""
        if self.mode is MotorMode.RUNNING:
            c = self.command
            return c.position + self.zero_offset, c.velocity, c.kp, c.kd, c.torque
        if self.mode is MotorMode.DAMPING:
            return self.q, 0.0, 0.0, self.damping_kd, 0.0
        return self.q, 0.0, 0.0, 0.0, 0.0


@dataclass
class MotorTargets:
    """Per CAN motor, in ``joint_indices`` order (indices into the robot's 28 joints)."""

    joint_indices: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    kp: np.ndarray
    kd: np.ndarray
    tau_ff: np.ndarray
    enabled: np.ndarray  # running the force-position law
    damping: np.ndarray  # faulted or timed out: kp = 0, kd = damping kd


class CanMotorBank:
    """All emulated motors of one CAN channel, plus the bus-level fault knobs."""

    def __init__(self, robot: RobotDescription = ROBOT, channel: str = "can0", timeout_s: float = 0.05,
                 thermal: ThermalModel = ThermalModel(), damping_kd: float = 1.0, range_faults: bool = True,
                 seed: int = 0, clock: Clock = time.monotonic) -> None:
        specs = can_motors(robot, channel)
        if not specs:
            raise ValueError(f"the robot has no CAN motors on {channel!r}")
        self.channel = channel
        self.ranges = ranges_of(specs)
        self.motors = {mid: EmulatedMotor(s, timeout_s, thermal, damping_kd, range_faults,
                                          temperature_c=thermal.ambient_c) for mid, s in sorted(specs.items())}
        self.joint_indices = np.array([m.spec.joint_index for m in self.motors.values()], dtype=np.int64)
        self.counters = {"frames_in": 0, "frames_out": 0, "dropped": 0, "rejected": 0}
        self.rejected_reasons: dict[str, int] = {}
        self._clock = clock
        self._rng = random.Random(seed)
        self._drop_fraction = 0.0
        self._last_measure_s: float | None = None
        self._lock = threading.Lock()

    # --- the bus side ------------------------------------------------------------------------
    def handle(self, msg: can.Message) -> list[can.Message]:
        """The frames the motors put on the bus in answer to ``msg`` (zero or one)."""
        return self.handle_many([msg])

    def handle_many(self, msgs: list[can.Message]) -> list[can.Message]:
        """The motors' answers to ``msgs`` in bus order, under one lock (the server's hot path)."""
        out = []
        with self._lock:
            now = self._clock()
            for msg in msgs:
                self.counters["frames_in"] += 1
                try:
                    motor_id, payload = decode_command(msg, self.ranges)
                except CanDecodeError as e:
                    self.counters["rejected"] += 1
                    self.rejected_reasons[e.reason] = self.rejected_reasons.get(e.reason, 0) + 1
                    continue
                motor = self.motors[motor_id]
                if motor.silent or self._lost():
                    continue
                fb = motor.receive(payload, now)
                if self._lost():
                    continue
                self.counters["frames_out"] += 1
                out.append(encode_feedback(fb, self.ranges).message(fd=msg.is_fd))
        return out

    def _lost(self) -> bool:
        if self._drop_fraction > 0.0 and self._rng.random() < self._drop_fraction:
            self.counters["dropped"] += 1
            return True
        return False

    # --- the physics side --------------------------------------------------------------------
    def targets(self) -> MotorTargets:
        with self._lock:
            now = self._clock()
            rows = []
            for m in self.motors.values():
                m.tick(now)
                rows.append(m.output())
            a = np.array(rows, dtype=np.float64).reshape(len(rows), 5)
            modes = [m.mode for m in self.motors.values()]
        return MotorTargets(self.joint_indices.copy(), a[:, 0], a[:, 1], a[:, 2], a[:, 3], a[:, 4],
                            np.array([md is MotorMode.RUNNING for md in modes]),
                            np.array([md is MotorMode.DAMPING for md in modes]))

    def update_measurements(self, q: np.ndarray, qd: np.ndarray, tau: np.ndarray) -> None:
        """Full robot-order arrays (all 28 joints); each motor takes its own joint."""
        with self._lock:
            now = self._clock()
            dt = 0.0 if self._last_measure_s is None else max(now - self._last_measure_s, 0.0)
            self._last_measure_s = now
            for m in self.motors.values():
                i = m.spec.joint_index
                m.measure(float(q[i]), float(qd[i]), float(tau[i]), dt)

    # --- fault injection ---------------------------------------------------------------------
    def inject_error(self, motor_id: int, code: int, persistent: bool = False) -> None:
        """Latch ``code`` as if the motor detected it; ``persistent`` keeps rest from clearing it."""
        with self._lock:
            m = self.motors[motor_id]
            m.raise_error(code)
            m.persistent_error = persistent

    def clear_injected(self, motor_id: int) -> None:
        """The injected cause is gone; the latched code still needs rest then enable."""
        with self._lock:
            self.motors[motor_id].persistent_error = False

    def set_silent(self, motor_id: int, silent: bool = True) -> None:
        with self._lock:
            self.motors[motor_id].silent = silent

    def set_drop_fraction(self, fraction: float) -> None:
        """Lose this fraction of frames in each direction (seeded, so runs repeat)."""
        if not 0.0 <= fraction <= 1.0:
            raise ValueError("drop fraction must be within [0, 1]")
        with self._lock:
            self._drop_fraction = fraction

    def snapshot(self, motor_id: int) -> EmulatedMotor:
        """A copy of one motor's state, for tests and tools."""
        with self._lock:
            return replace(self.motors[motor_id])


# --- socketcand server ---------------------------------------------------------------------------
# Protocol: linux-can/socketcand doc/protocol.md. Greeting "< hi >", "< open BUS >" -> "< ok >" (BCM
# mode), "< rawmode >" -> "< ok >", then every bus frame goes out as "< frame ID SECS.USECS HEX >" and
# "< send ID DLC B0 B1 .. >" puts a frame on the bus. Error frames go out as "< error CLASS SECS.USECS >".

RAW_GRACE_S = 0.02
"""Bus frames reach a raw-mode client only once it has sent a command since its rawmode "< ok >"
(so it has read that reply), or after this long for a client that only listens: python-can's client
reads each handshake reply with one recv() and compares it whole, so a frame riding in the same TCP
segment would break its handshake. Frames from before then are dropped, as a raw socket not yet
bound would miss them."""

MAX_COMMAND_CHARS = 512
MAX_BACKLOG_BYTES = 1 << 20  # a client that stops reading loses frames beyond this, as a full socket queue would


@dataclass
class _Client:
    """One TCP connection. Only its own thread writes its socket, so a client that stops reading
    never stalls the others; other threads append to ``out`` and wake it."""

    sock: socket.socket
    state: str = "nobus"  # nobus | bcm | raw
    raw_ready_at: float = math.inf  # monotonic time from which bus frames are forwarded
    out: bytearray = field(default_factory=bytearray)
    lock: threading.Lock = field(default_factory=threading.Lock)
    closing: bool = False  # refused "open": socketcand answers, then hangs up
    wake_r: socket.socket = field(init=False)
    wake_w: socket.socket = field(init=False)

    def __post_init__(self) -> None:
        self.wake_r, self.wake_w = socket.socketpair()
        for s in (self.sock, self.wake_r, self.wake_w):
            s.setblocking(False)

    def queue(self, data: bytes) -> bool:
        """Append for sending; False when the backlog is full and ``data`` was dropped."""
        with self.lock:
            if len(self.out) + len(data) > MAX_BACKLOG_BYTES:
                return False
            self.out += data
        return True

    def wake(self) -> None:
        try:
            self.wake_w.send(b"!")
        except OSError:
            pass  # already awake (pipe full) or closing

    def write(self) -> None:
        """Send what the socket takes now; keep the rest for when select says writable."""
        with self.lock:
            if not self.out:
                return
            try:
                n = self.sock.send(self.out)
            except BlockingIOError:
                return
            del self.out[:n]

    def pending(self) -> bool:
        with self.lock:
            return bool(self.out)

    def close(self) -> None:
        for s in (self.sock, self.wake_r, self.wake_w):
            s.close()


def _frame_text(msg: can.Message, now: float) -> str:
    secs, usecs = int(now), int((now % 1.0) * 1e6)
    if msg.is_error_frame:
        return f"< error {msg.arbitration_id:03X} {secs}.{usecs:06d} >"
    ident = f"{msg.arbitration_id:08X}" if msg.is_extended_id else f"{msg.arbitration_id:03X}"
    return f"< frame {ident} {secs}.{usecs:06d} {bytes(msg.data).hex().upper()} >"


def parse_send(tokens: list[str]) -> can.Message:
    """``send ID DLC B..`` (tokens without the brackets) as a frame; ValueError when malformed."""
    if len(tokens) < 3:
        raise ValueError("send needs an id and a dlc")
    ident, dlc = tokens[1], int(tokens[2])
    extended = len(ident) == 8
    can_id = int(ident, 16)
    if dlc > 8 or len(tokens) != 3 + dlc or can_id > (0x1FFFFFFF if extended else 0x7FF) or can_id < 0:
        raise ValueError("bad id or dlc")
    data = bytes(int(b, 16) for b in tokens[3:])  # int() > 255 makes bytes() raise ValueError
    return can.Message(arbitration_id=can_id, is_extended_id=extended, dlc=dlc, data=data)


class SocketcandServer:
    """A socketcand daemon for one emulated bus, in its own threads (one per client)."""

    def __init__(self, host: str = "127.0.0.1", port: int = 0, channel: str = "can0",
                 motors: CanMotorBank | None = None) -> None:
        self.channel = channel
        self.motors = motors if motors is not None else CanMotorBank(channel=channel)
        self.counters = {"connections": 0, "commands": 0, "bad_commands": 0, "frames_in": 0, "frames_out": 0,
                         "bus_off_dropped": 0, "backlog_dropped": 0, "internal_errors": 0}
        self.last_internal_error = ""
        self._listener = socket.create_server((host, port))
        self.host, self.port = self._listener.getsockname()[:2]
        self._clients: list[_Client] = []
        self._lock = threading.Lock()
        self._bus_off = False
        self._threads: list[threading.Thread] = []
        self._running = False

    def __enter__(self) -> "SocketcandServer":
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def start(self) -> None:
        self._running = True
        t = threading.Thread(target=self._accept_loop, name="socketcand-accept", daemon=True)
        t.start()
        self._threads.append(t)

    def stop(self) -> None:
        self._running = False
        try:
            self._listener.shutdown(socket.SHUT_RDWR)  # wakes the blocked accept() on Linux
        except OSError:
            pass
        self._listener.close()
        with self._lock:
            clients = list(self._clients)
        for c in clients:
            c.wake()
        for t in list(self._threads):
            t.join(timeout=2.0)

    def set_bus_off(self, bus_off: bool = True) -> None:
        """Bus-off: clients get a bus-off error frame, then nothing reaches the motors or anyone."""
        with self._lock:
            self._bus_off = bus_off
        if bus_off:
            self._deliver([can.Message(arbitration_id=CAN_ERR_BUSOFF, is_error_frame=True)], sender=None)

    def inject(self, msg: can.Message) -> None:
        """Put a frame on the bus as another node would (tests, tools)."""
        self._on_bus([msg], sender=None)

    def _count(self, key: str, n: int = 1) -> None:
        with self._lock:
            self.counters[key] += n

    # --- connections -------------------------------------------------------------------------
    def _accept_loop(self) -> None:
        while self._running:
            try:
                sock, _ = self._listener.accept()
            except OSError:
                return
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            client = _Client(sock)
            with self._lock:
                self._clients.append(client)
                self.counters["connections"] += 1
            t = threading.Thread(target=self._serve, args=(client,), name="socketcand-client", daemon=True)
            t.start()
            self._threads.append(t)

    def _serve(self, client: _Client) -> None:
        buf = ""
        try:
            client.queue(b"< hi >")
            client.write()
            while self._running and not (client.closing and not client.pending()):
                writers = [client.sock] if client.pending() else []
                readable, writable, _ = select.select([client.sock, client.wake_r], writers, [], 0.5)
                if client.wake_r in readable:
                    client.wake_r.recv(4096)
                if client.sock in readable:
                    chunk = client.sock.recv(65536)
                    if not chunk:
                        break
                    buf = self._commands(client, buf + chunk.decode("ascii", errors="replace"))
                client.write()
        except OSError:
            pass
        except Exception as e:  # a bug here must not take the daemon down with it
            with self._lock:
                self.counters["internal_errors"] += 1
                self.last_internal_error = repr(e)
        finally:
            with self._lock:
                self._clients.remove(client)
            client.close()

    # --- commands ----------------------------------------------------------------------------
    def _commands(self, client: _Client, buf: str) -> str:
        """Run every complete "< .. >" command in ``buf``; return the unfinished rest.

        Consecutive ``send`` frames go onto the bus as one batch, so a client that writes a whole
        cycle of frames gets its replies in one write instead of one wake-up per frame.
        """
        frames: list[can.Message] = []
        rest = ""
        while not client.closing:
            start = buf.find("<")
            if start < 0:
                if buf.strip():
                    self._count("bad_commands")
                break
            end = buf.find(">", start)
            if end < 0:
                if len(buf) - start > MAX_COMMAND_CHARS:
                    self._count("bad_commands")
                else:
                    rest = buf[start:]
                break
            if buf[:start].strip():
                self._count("bad_commands")
            tokens = buf[start + 1:end].split()
            buf = buf[end + 1:]
            if client.state == "raw" and tokens and tokens[0] == "send":  # hot path, ahead of _command's checks
                self._count("commands")
                client.raw_ready_at = min(client.raw_ready_at, time.monotonic())
                try:
                    frames.append(parse_send(tokens))
                except ValueError:
                    self._count("bad_commands")
                continue
            if frames:
                self._on_bus(frames, sender=client)
                frames = []
            self._command(client, tokens)
        if frames:
            self._on_bus(frames, sender=client)
        return rest

    def _command(self, client: _Client, tokens: list[str]) -> None:
        self._count("commands")
        verb = tokens[0] if tokens else ""
        if client.state == "raw":
            client.raw_ready_at = min(client.raw_ready_at, time.monotonic())
        if client.state == "nobus":
            if verb == "open" and len(tokens) == 2 and tokens[1] == self.channel:
                client.state = "bcm"
                client.queue(b"< ok >")
            else:
                self._count("bad_commands")
                client.queue(b"< error could not open bus >")
                client.closing = True
        elif verb == "rawmode":
            client.state, client.raw_ready_at = "raw", time.monotonic() + RAW_GRACE_S
            client.queue(b"< ok >")
        elif verb == "bcmmode":
            client.state, client.raw_ready_at = "bcm", math.inf
            client.queue(b"< ok >")
        elif verb == "echo":
            client.queue(b"< echo >")
        elif verb == "send":
            try:
                msg = parse_send(tokens)
            except ValueError:
                self._count("bad_commands")
                return
            self._on_bus([msg], sender=client)
        else:
            self._count("bad_commands")
            client.queue(b"< error unknown command >")

    # --- the bus -----------------------------------------------------------------------------
    def _on_bus(self, msgs: list[can.Message], sender: _Client | None) -> None:
        with self._lock:
            self.counters["frames_in"] += len(msgs)
            if self._bus_off:
                self.counters["bus_off_dropped"] += len(msgs)
                return
        self._deliver(msgs, sender=sender, include_sender=False)
        self._deliver(self.motors.handle_many(msgs), sender=sender)

    def _deliver(self, msgs: list[can.Message], sender: _Client | None, include_sender: bool = True) -> None:
        """Queue frames for every raw-mode client; the sender's own thread writes its socket itself."""
        if not msgs:
            return
        mono = time.monotonic()
        with self._lock:
            clients = [c for c in self._clients if c.state == "raw" and (
                include_sender if c is sender else mono >= c.raw_ready_at)]
        if not clients:
            return
        text = "".join(_frame_text(m, time.time()) for m in msgs).encode("ascii")
        for c in clients:
            if not c.queue(text):
                self._count("backlog_dropped", len(msgs))
                continue
            self._count("frames_out", len(msgs))
            if c is not sender:
                c.wake()


def main(argv: list[str] | None = None) -> None:
    """Serve the emulated motors until stdin closes (the bench runs this as a subprocess)."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port", type=int, default=0)
    ap.add_argument("--channel", default="can0")
    ap.add_argument("--timeout-s", type=float, default=0.05)
    args = ap.parse_args(argv)
    bank = CanMotorBank(channel=args.channel, timeout_s=args.timeout_s)
    with SocketcandServer(args.host, args.port, args.channel, bank) as server:
        print(f"PORT {server.port}", flush=True)
        sys.stdin.read()


if __name__ == "__main__":
    main()
