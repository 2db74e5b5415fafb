"""The hardware emulator: the physics core behind the robot's own wire formats over zenoh.

It behaves like hardware, not like a training env: commands arrive asynchronously and take effect
after the configured latency (fixed + jitter, loss and reordering injected, all seeded); drives
that hear nothing for their timeout go to damping; encoders and IMU publish at their own rates
with noise and optional latency; ground truth goes on a separate topic that only evaluation reads.

Clocks:
- realtime: paced to the wall clock (``speed`` 1.0; 0 = as fast as possible, for benchmarks); it
  reports its real-time factor and overruns;
- lockstep: physics advances only on ``step`` requests, deterministic for a seed. The head camera
  then renders on the stepping thread, every frame due in simulated time, and each step's reply
  carries the stamps of the last sample published per topic, so a lockstep client
  (``runtime.lockstep``) can wait for exactly what the step produced before it reads its inputs.

Control channel (zenoh queryable, JSON request/reply in the wire envelope): ping, status, reset,
load_scene, pause, resume, step, set_faults, release_harness, engage_harness.
"""
from __future__ import annotations

import heapq
import itertools
import logging
import queue
import threading
import time
from dataclasses import asdict, dataclass, field, fields
from typing import Any, Callable, Literal

import numpy as np
import zenoh

from drivers import wire
from drivers.joint_bus import JointCommand
from drivers.robot import ROBOT, RobotDescription
from drivers.zenoh_link import (DEFAULT_SIM_PORT, Keys, TlsFiles, loopback_endpoint, open_session, realtime_publisher,
                                validate_endpoint)
from sim_hw.depth_camera import (CameraStats, DepthCameraConfig, DepthCameraThread, DepthPublisher, EmulatedDepthCamera,
                                 snapshot_of)
from sim_hw.lidar import DEFAULT_POINT_RATE
from sim_hw.physics import EmulatedRobot
from sim_hw.scenes import SCENE_NAMES, build_scene

log = logging.getLogger(__name__)

Clock = Literal["realtime", "lockstep"]


@dataclass
class Faults:
    """Injected transport faults; every field settable at run time over the control channel."""

    cmd_latency_ms: float = 0.0
    cmd_jitter_ms: float = 0.0  # uniform [0, jitter] added to each command's latency
    sensor_latency_ms: float = 0.0
    cmd_loss: float = 0.0  # probability a command message is lost
    cmd_reorder: float = 0.0  # probability a command is held back behind the next one(s)

    def validate(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if not isinstance(v, (int, float)) or not np.isfinite(v) or v < 0:
                raise ValueError(f"{f.name} must be a finite number >= 0, got {v!r}")
        if self.cmd_loss > 1 or self.cmd_reorder > 1:
            raise ValueError("cmd_loss and cmd_reorder are probabilities in [0, 1]")
        if max(self.cmd_latency_ms, self.cmd_jitter_ms, self.sensor_latency_ms) > 1000:
            raise ValueError("latencies above 1000 ms are not a hardware model")


@dataclass
class EmulatorConfig:
    scene: str = "course"
    scene_params: dict[str, Any] = field(default_factory=dict)  # builder parameters (sim_hw.scenes)
    seed: int = 0
    clock: Clock = "realtime"
    speed: float = 1.0  # realtime pacing factor; 0 = unpaced
    dt: float = 0.001  # physics step, 1 kHz
    state_rate_hz: float = 500.0
    imu_rate_hz: float = 500.0
    ground_truth_rate_hz: float = 100.0
    motor_timeout_ms: float = 100.0
    harness: bool = False  # hang the robot in a gantry spring until released
    can_port: int | None = None  # serve the CAN motors (arms 2-7, head) as socketcand on 127.0.0.1 (0 = any)
    lidar_ports: tuple[int, int] | None = None  # emulated MID-360: (point, IMU) UDP ports on 127.0.0.1
    lidar_point_rate: float = DEFAULT_POINT_RATE  # points/s (native 200k; see sim_hw.lidar)
    depth_camera: bool = False  # render the head depth camera (320x180 at 30 Hz) and publish it on zenoh
    depth: DepthCameraConfig = field(default_factory=DepthCameraConfig)  # with depth_camera
    xsens_pty: bool = False  # also stream the IMU as an Xsens MTi (MTData2 at 400 Hz) on a pseudo-terminal
    leju_dds: bool = False  # all joints and the IMU on Leju's hardware-node interface (DDS) instead of zenoh
    dds_domain: int = 0  # with leju_dds: the DDS domain (loopback only)
    leju_never_ready: bool = False  # with leju_dds: the node never leaves initializing (a fault test)
    endpoint: str = loopback_endpoint(DEFAULT_SIM_PORT)
    prefix: str = "guidewalk"
    faults: Faults = field(default_factory=Faults)
    tls: TlsFiles | None = None  # mutual TLS for an endpoint off loopback (tls/HOST:PORT)

    def validate(self) -> None:
        validate_endpoint(self.endpoint, self.tls)
        if self.tls is not None:
            self.tls.validate()
        if self.scene not in SCENE_NAMES:
            raise ValueError(f"unknown scene {self.scene!r}; choose one of {', '.join(SCENE_NAMES)}")
        if self.clock not in ("realtime", "lockstep"):
            raise ValueError(f"clock must be realtime or lockstep, not {self.clock!r}")
        if not (self.speed == 0 or 0.05 <= self.speed <= 20):
            raise ValueError("speed must be 0 (unpaced) or within [0.05, 20]")
        for name in ("state_rate_hz", "imu_rate_hz", "ground_truth_rate_hz"):
            rate = getattr(self, name)
            if not (0 < rate <= 1.0 / self.dt):
                raise ValueError(f"{name} {rate} must be in (0, {1.0 / self.dt:g}]")
        if self.can_port is not None and (self.clock != "realtime" or not (0 <= self.can_port < 65536)):
            raise ValueError("CAN motors need the realtime clock and a port in [0, 65535] (0 = any free port)")
        if self.leju_dds:
            from drivers.leju.domain import DdsConfig  # cyclonedds only for an emulator that serves DDS

            if self.clock != "realtime" or self.can_port is not None:
                raise ValueError("the Leju DDS interface needs the realtime clock and drives every joint (no --can-port)")
            DdsConfig(self.dds_domain).validate(loopback_only=True)
        if not (1.0 <= self.motor_timeout_ms <= 10000):
            raise ValueError("motor_timeout_ms must be within [1, 10000]")
        self.faults.validate()


@dataclass(order=True)
class _Pending:
    due_ns: int
    order: int
    seq: int = field(compare=False)
    stamp_ns: int = field(compare=False)
    cmd: JointCommand = field(compare=False)


class _Stats:
    def __init__(self) -> None:
        self.counters: dict[str, int] = {"cmd_received": 0, "cmd_applied": 0, "cmd_lost": 0, "cmd_reordered": 0,
                                         "cmd_stale": 0, "overruns": 0, "resyncs": 0, "published": 0}
        self.rtf = 0.0
        self.max_lateness_ms = 0.0
        self.publish_ns = 0


class HardwareEmulator:
    """Emulated Kuavo on zenoh. ``start()`` spawns the physics and control threads."""

    def __init__(self, cfg: EmulatorConfig, robot: RobotDescription = ROBOT):
        cfg.validate()
        self.cfg = cfg
        self.robot = robot
        self.keys = Keys(cfg.prefix)
        # Leju's node holds the last command for ever (no timeout): its drives never time out here either
        timeout_s = float("inf") if cfg.leju_dds else cfg.motor_timeout_ms / 1000.0
        self.sim = EmulatedRobot(build_scene(cfg.scene, seed=cfg.seed, **cfg.scene_params), robot, cfg.dt, cfg.seed,
                                 timeout_s, harness=cfg.harness)
        self.faults = cfg.faults
        self.stats = _Stats()
        self._rng = np.random.default_rng(cfg.seed + 7919)
        self._pending: list[_Pending] = []
        self._pending_lock = threading.Lock()
        self._order = itertools.count()
        self._outbox: list[tuple[int, int, str, int, bytes]] = []  # (due_ns, order, topic, stamp, bytes)
        self._last_cmd_seq_received = 0
        self._applied_seq = 0
        self._applied_stamp = 0
        self._applied_damps = True  # no command yet: the drives damp
        self._applied_at = 0
        self._actions: queue.Queue[tuple[Callable[[], Any], queue.Queue]] = queue.Queue()
        self._running = threading.Event()
        self._paused = cfg.clock == "lockstep"
        self._seq = {k: wire.Sequencer() for k in ("state", "imu", "gt", "rep")}
        self._last_stamp: dict[str, int] = {}  # topic -> header stamp of the last sample put on it
        self._depth: DepthCameraThread | None = None  # realtime: the camera's own thread
        self._stepped_camera: tuple[EmulatedDepthCamera, DepthPublisher] | None = None  # lockstep
        self._cmd_decoder = wire.Decoder("emulator joint commands", wire.MsgType.JOINT_CMD)
        self._ctl_decoder = wire.Decoder("emulator control", wire.MsgType.CONTROL_REQ)
        self._session: zenoh.Session | None = None
        self._threads: list[threading.Thread] = []
        steps_per_s = round(1.0 / cfg.dt)
        self._every = {"state": max(1, round(steps_per_s / cfg.state_rate_hz)),
                       "imu": max(1, round(steps_per_s / cfg.imu_rate_hz)),
                       "gt": max(1, round(steps_per_s / cfg.ground_truth_rate_hz))}
        self._step_count = 0
        self.lidar = None
        if cfg.lidar_ports is not None:
            from sim_hw.lidar import LivoxUdpSender, Mid360Emulator

            sender = LivoxUdpSender("127.0.0.1", *cfg.lidar_ports)
            self.lidar = Mid360Emulator(sender, point_rate=cfg.lidar_point_rate, imu_rate_hz=200)
        self.xsens = None
        if cfg.xsens_pty:
            from sim_hw.xsens_pty import XsensPty

            self.xsens = XsensPty()
        self.leju = None
        if cfg.leju_dds:
            from drivers.leju.domain import DdsConfig
            from sim_hw.leju_node import LejuNodeEmulator

            self.leju = LejuNodeEmulator(robot, DdsConfig(cfg.dds_domain), never_ready=cfg.leju_never_ready)
            self._leju_seq = itertools.count(1)
        self.can_bank = self.can_server = None
        if cfg.can_port is not None:
            from sim_hw.can_motors import CanMotorBank, SocketcandServer

            self.can_bank = CanMotorBank(robot, timeout_s=cfg.motor_timeout_ms / 1000.0, seed=cfg.seed, range_faults=False)
            self.can_server = SocketcandServer("127.0.0.1", cfg.can_port, motors=self.can_bank)

    # --- clock ------------------------------------------------------------------------------
    def now_ns(self) -> int:
        """The emulator's clock: wall monotonic in realtime, simulated time in lockstep."""
        if self.cfg.clock == "lockstep":
            return int(round(self.sim.time * 1e9))
        return time.monotonic_ns()

    # --- lifecycle --------------------------------------------------------------------------
    def start(self) -> None:
        self._session = open_session(listen=[self.cfg.endpoint], tls=self.cfg.tls)
        s = self._session
        if self.cfg.clock == "realtime":  # late is lost: drop under congestion, as the robot's buses do
            self._pub = {"state": realtime_publisher(s, self.keys.joint_state),
                         "imu": realtime_publisher(s, self.keys.imu),
                         "gt": s.declare_publisher(self.keys.ground_truth)}
        else:  # nothing runs on the wall: block rather than drop, so a run repeats exactly
            self._pub = {k: s.declare_publisher(key, express=True, congestion_control=zenoh.CongestionControl.BLOCK)
                         for k, key in (("state", self.keys.joint_state), ("imu", self.keys.imu),
                                        ("gt", self.keys.ground_truth))}
        self._keymap = {"state": self.keys.joint_state, "imu": self.keys.imu, "gt": self.keys.ground_truth}
        self._sub = s.declare_subscriber(self.keys.joint_cmd, self._on_command)
        self._queryable = s.declare_queryable(self.keys.sim_control, zenoh.handlers.FifoChannel(64))
        if self.leju is not None:
            self.leju.start()
            log.info("Leju hardware-node interface on DDS domain %d (loopback)", self.cfg.dds_domain)
        if self.can_server is not None:
            self.can_server.start()
            log.info("CAN motors served as socketcand on 127.0.0.1:%d", self.can_server.port)
        self._running.set()
        self._threads = [threading.Thread(target=self._physics_loop, name="emulator-physics", daemon=True),
                         threading.Thread(target=self._control_loop, name="emulator-control", daemon=True)]
        for t in self._threads:
            t.start()
        if self.cfg.depth_camera and self.cfg.clock == "lockstep":  # rendered per due frame inside step requests
            publisher = DepthPublisher(s, self.keys, congestion=zenoh.CongestionControl.BLOCK)
            # made on the physics thread, which renders with it (a GL context belongs to its thread)
            self._stepped_camera = (self._on_physics_thread(lambda: EmulatedDepthCamera(self.sim.model, self.cfg.depth)),
                                    publisher)
        if self.cfg.depth_camera and self.cfg.clock == "realtime":
            self._depth = DepthCameraThread(self.sim.model, lambda: self._on_physics_thread(
                lambda: snapshot_of(self.sim.data, self.now_ns())), DepthPublisher(s, self.keys), self.cfg.depth)
            self._depth.start()
        log.info("emulator up: scene %s, %s clock, endpoint %s", self.cfg.scene, self.cfg.clock, self.cfg.endpoint)

    @property
    def camera_stats(self) -> CameraStats | None:
        """The real-time depth camera thread's rate and error counts (None without one)."""
        return None if self._depth is None else self._depth.stats

    def stop(self) -> None:
        if self._depth is not None:
            self._depth.stop()  # first: a pending snapshot needs the physics loop
        self._running.clear()
        for t in self._threads:
            t.join(timeout=2.0)
        if self._stepped_camera is not None:
            camera, publisher = self._stepped_camera
            camera.close()
            publisher.close()
            self._stepped_camera = None
        if self.can_server is not None:
            self.can_server.stop()
        if self.xsens is not None:
            self.xsens.close()
        if self._session is not None:
            self._sub.undeclare()
            self._queryable.undeclare()
            self._session.close()
            self._session = None

    def __enter__(self) -> "HardwareEmulator":
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # --- command path -----------------------------------------------------------------------
    def _on_command(self, sample: zenoh.Sample) -> None:
        out = self._cmd_decoder(sample.payload.to_bytes())
        if out is None:
            return
        header, msg = out
        self.stats.counters["cmd_received"] += 1
        try:
            self._schedule_command(header, msg)
        finally:  # only now: a lockstep step waiting for this seq must find the command already queued
            self._last_cmd_seq_received = max(self._last_cmd_seq_received, header.seq)

    def _schedule_command(self, header: wire.Header, msg: wire.JointCmdMsg) -> None:
        self._schedule(header.seq, JointCommand(msg.q, msg.qd, msg.kp, msg.kd, msg.tau_ff, header.stamp_ns))

    def _schedule(self, seq: int, cmd: JointCommand) -> None:
        """Queue a command for the drives after the injected latency (lost or held back as the faults say)."""
        f = self.faults
        if f.cmd_loss and self._rng.random() < f.cmd_loss:
            self.stats.counters["cmd_lost"] += 1
            return
        delay_ms = f.cmd_latency_ms + (self._rng.uniform(0.0, f.cmd_jitter_ms) if f.cmd_jitter_ms else 0.0)
        if f.cmd_reorder and self._rng.random() < f.cmd_reorder:
            delay_ms += 2.0 + 3.0 * self._rng.random()  # overtaken by the next one or two commands
            self.stats.counters["cmd_reordered"] += 1
        item = _Pending(self.now_ns() + int(delay_ms * 1e6), next(self._order), seq, cmd.stamp_ns, cmd)
        with self._pending_lock:
            heapq.heappush(self._pending, item)

    def _apply_due_commands(self, now: int) -> None:
        with self._pending_lock:
            due = []
            while self._pending and self._pending[0].due_ns <= now:
                due.append(heapq.heappop(self._pending))
        for p in due:
            if self.leju is not None:
                if self.leju.state.value != "ready_ok":  # stopped or faulted meanwhile: the node drops it
                    continue
                self.leju.on_applied()
            if p.seq < self._applied_seq:
                self.stats.counters["cmd_stale"] += 1  # a reordered command: drives apply what arrives
            self.sim.drives.accept(p.cmd, self.sim.time)
            self._applied_seq, self._applied_stamp, self._applied_at = p.seq, p.stamp_ns, time.monotonic_ns()
            self._applied_damps = not bool(np.any(p.cmd.kp > 0))
            self.stats.counters["cmd_applied"] += 1

    # --- physics and sensors ----------------------------------------------------------------
    def _tick(self) -> None:
        now = self.now_ns()
        leju = self.leju
        if leju is not None:
            for _, cmd in leju.poll_commands(now):
                self.stats.counters["cmd_received"] += 1
                self._schedule(next(self._leju_seq), cmd)
        self._apply_due_commands(now)
        if leju is not None:
            self.sim.drives.override = leju.drive_override(self.sim.time, self.sim.data.qpos[7:])
        k = self._step_count + 1
        bank = self.can_bank
        if bank is not None and k % 2 == 1:  # CAN motors: 500 Hz exchange with the physics
            tg = bank.targets()
            self.sim.drives.override = (tg.joint_indices, tg.q, tg.qd, tg.kp, tg.kd, tg.tau_ff)
        self.sim.step()
        self._step_count = k
        if bank is not None and k % 2 == 0:
            d = self.sim.data
            bank.update_measurements(d.qpos[7:], d.qvel[6:], d.ctrl)
        if leju is not None:
            self._leju_samples(now)
        elif k % self._every["state"] == 0:
            s = self.sim.joint_state()
            self._emit("state", wire.JointStateMsg(s.q, s.qd, s.tau, s.damping, self._applied_seq,
                                                   self._applied_stamp, self._applied_at, self._applied_damps), now)
        if leju is None and k % self._every["imu"] == 0:
            i = self.sim.imu()
            self._emit("imu", wire.ImuMsg(i.gyro, i.acc, i.quat), now)
        if self.xsens is not None and self.xsens.due(k):
            i = self.sim.imu()
            self.xsens.emit(i.quat, i.gyro, i.acc, k)
        if self.lidar is not None:
            self._lidar_step(k)
        if k % self._every["gt"] == 0:
            pos, quat, lin, ang = self.sim.ground_truth()
            self._emit("gt", wire.GroundTruthMsg(self.sim.time, pos, quat, lin, ang), now)
        if self._stepped_camera is not None:
            self._stepped_depth_frame()
        self._flush_outbox(self.now_ns())

    def _leju_samples(self, now: int) -> None:
        """The hardware node's 1 kHz joint state and IMU (and its 1 Hz state), through the sensor latency."""
        s, i, d = self.sim.joint_state(), self.sim.imu(), self.sim.data
        for kind, sample in self.leju.samples(self.sim.time, s.q, s.qd, d.qacc[6:], s.tau, i.gyro, i.acc, i.quat).items():
            self._emit_sample(f"leju_{kind}", sample, now)

    def _stepped_depth_frame(self) -> None:
        """Lockstep: the frame due at this simulated instant, rendered here (the step waits for it)."""
        camera, publisher = self._stepped_camera
        try:
            if camera.model is not self.sim.model:  # load_scene swapped the model
                camera.close()
                camera = EmulatedDepthCamera(self.sim.model, self.cfg.depth)
                self._stepped_camera = (camera, publisher)
            frame = camera.maybe_capture(self.sim.data, self.sim.time, self.now_ns())
        except Exception:  # a bad frame must not stop the physics: counted, the first one logged
            self.stats.counters["depth_errors"] = self.stats.counters.get("depth_errors", 0) + 1
            if self.stats.counters["depth_errors"] == 1:
                log.exception("lockstep depth frame failed; further failures are only counted")
            return
        if frame is not None:
            publisher(frame)
            self._last_stamp["depth"] = frame.stamp_ns

    def _lidar_step(self, k: int) -> None:
        """Points due this tick, and the sensor's own IMU at 200 Hz (the body's rates in the LiDAR frame)."""
        sim = self.sim
        self.lidar.step(sim.model, sim.data, sim.time)
        if k % 5 == 0:
            site = sim.data.site("lidar")
            r_world_lidar = site.xmat.reshape(3, 3)
            r_world_base = sim.data.body("base_link").xmat.reshape(3, 3)
            gyro = r_world_lidar.T @ (r_world_base @ sim.data.qvel[3:6])
            acc = r_world_lidar.T @ np.array([0.0, 0.0, 9.81])  # gravity reaction; motion terms left out
            self.lidar.emit_imu(sim.time, gyro, acc)

    def _emit(self, kind: str, msg: wire.Message, now: int) -> None:
        stamp = self.now_ns()  # the measurement's instant (after the step), on the emulator's clock
        self._emit_sample(kind, wire.encode(msg, self._seq[kind].next(), stamp), now, stamp)

    def _emit_sample(self, kind: str, data: object, now: int, stamp: int | None = None) -> None:
        """Publish ``data`` (wire bytes, or a DDS sample for a ``leju_`` kind) now or after the sensor latency."""
        stamp = self.now_ns() if stamp is None else stamp
        lat = self.faults.sensor_latency_ms
        if lat > 0:
            heapq.heappush(self._outbox, (now + int(lat * 1e6), next(self._order), kind, stamp, data))
        else:
            self._put(kind, stamp, data)

    def _flush_outbox(self, now: int) -> None:
        while self._outbox and self._outbox[0][0] <= now:
            _, _, kind, stamp, data = heapq.heappop(self._outbox)
            self._put(kind, stamp, data)

    def _put(self, kind: str, stamp: int, data: object) -> None:
        t0 = time.perf_counter_ns()
        if kind.startswith("leju_"):
            self.leju.write(kind[5:], data)
        else:
            self._pub[kind].put(data)
        self.stats.publish_ns += time.perf_counter_ns() - t0
        self.stats.counters["published"] += 1
        self._last_stamp[kind] = stamp

    def _physics_loop(self) -> None:
        dt_ns = int(self.cfg.dt * 1e9)
        t0 = time.monotonic_ns()
        k = 0
        window_wall, window_sim = time.monotonic_ns(), self.sim.time
        try:
            while self._running.is_set():
                self._run_actions()
                if self._paused:
                    time.sleep(0.0005)
                    t0, k = time.monotonic_ns(), 0
                    window_wall, window_sim = t0, self.sim.time
                    continue
                if self.cfg.speed > 0:
                    target = t0 + int((k + 1) * dt_ns / self.cfg.speed)
                    lag = time.monotonic_ns() - target
                    if lag < 0:
                        time.sleep(-lag / 1e9)
                    elif lag > 2 * dt_ns:
                        self.stats.counters["overruns"] += 1
                        self.stats.max_lateness_ms = max(self.stats.max_lateness_ms, lag / 1e6)
                        if lag > 100 * dt_ns:  # far behind: resynchronise rather than sprint
                            self.stats.counters["resyncs"] += 1  # simulated time lost to wall time
                            t0, k = time.monotonic_ns(), 0
                self._tick()
                k += 1
                wall = time.monotonic_ns()
                if wall - window_wall >= 1e9:
                    self.stats.rtf = (self.sim.time - window_sim) / ((wall - window_wall) / 1e9)
                    window_wall, window_sim = wall, self.sim.time
        except Exception:  # the emulator must never die silently: log, damp and keep serving control
            log.exception("physics loop crashed; robot left in damping")
            self.sim.drives.command = None
            raise

    def _run_actions(self) -> None:
        while True:
            try:
                fn, reply = self._actions.get_nowait()
            except queue.Empty:
                return
            try:
                reply.put((True, fn()))
            except Exception as e:  # reported to the requester, never fatal
                reply.put((False, f"{type(e).__name__}: {e}"))

    def _on_physics_thread(self, fn: Callable[[], Any], timeout: float = 30.0) -> Any:
        reply: queue.Queue = queue.Queue()
        self._actions.put((fn, reply))
        ok, value = reply.get(timeout=timeout)
        if not ok:
            raise RuntimeError(value)
        return value

    # --- control channel --------------------------------------------------------------------
    def _control_loop(self) -> None:
        while self._running.is_set():
            try:
                query = self._queryable.try_recv()
            except Exception:
                query = None
            if query is None:
                time.sleep(0.001)
                continue
            try:
                self._answer(query)
            except Exception:  # a request must never take the control channel down
                log.exception("control request failed")

    def _answer(self, query: zenoh.Query) -> None:
        payload = query.payload.to_bytes() if query.payload is not None else b""
        out = self._ctl_decoder(payload)
        if out is None:
            body = {"ok": False, "error": "malformed control request"}
        else:
            try:
                body = {"ok": True, **self.handle(out[1].body)}
            except (ValueError, KeyError, TypeError, RuntimeError, queue.Empty) as e:
                body = {"ok": False, "error": str(e) or type(e).__name__}
        msg = wire.JsonMsg(wire.MsgType.CONTROL_REP, body)
        query.reply(self.keys.sim_control, wire.encode(msg, self._seq["rep"].next()))

    def handle(self, req: dict[str, Any]) -> dict[str, Any]:
        """Execute one control request (also callable in-process); raises ValueError on bad input."""
        op = req.get("op")
        if op == "ping":
            return {"sim_time": self.sim.time}
        if op == "status":
            out = {"sim_time": self.sim.time, "clock": self.cfg.clock, "dt": self.cfg.dt, "scene": self.sim.scene.name,
                   "rtf": round(self.stats.rtf, 3), "max_lateness_ms": round(self.stats.max_lateness_ms, 2),
                   "paused": self._paused, "harness": self.sim.harness.engaged,
                   "damping": self.sim.drives.damping, "counters": dict(self.stats.counters),
                   "bad_commands": dict(self._cmd_decoder.rejected), "faults": asdict(self.faults),
                   "fallen": self.sim.fallen(), "subscribed": self._subscribed(),
                   "can_port": None if self.can_server is None else self.can_server.port,
                   "xsens_device": None if self.xsens is None else self.xsens.device,
                   "leju": None if self.leju is None else self.leju.report()}
            if req.get("qpos"):
                out["qpos"] = self._on_physics_thread(lambda: self.sim.data.qpos.tolist())
            return out
        if op == "reset":
            seed = int(req.get("seed", self.cfg.seed))
            harness = bool(req.get("harness", self.cfg.harness))
            self._on_physics_thread(lambda: self._reset(seed, harness))
            return {"sim_time": self.sim.time}
        if op == "load_scene":
            name = req.get("scene")
            if name not in SCENE_NAMES:
                raise ValueError(f"unknown scene {name!r}; choose one of {', '.join(SCENE_NAMES)}")
            params = req.get("params", {})
            if not isinstance(params, dict):
                raise ValueError("params must be an object")
            scene = build_scene(name, seed=int(req.get("seed", self.cfg.seed)), **params)
            self._on_physics_thread(lambda: (self.sim.load_scene(scene, self.cfg.seed, self.cfg.harness),
                                             self._reset_queues()))
            return {"scene": name}
        if op in ("pause", "resume"):
            if self.cfg.clock == "lockstep":
                raise ValueError("a lockstep emulator only advances on step requests")
            self._on_physics_thread(lambda: setattr(self, "_paused", op == "pause"))
            return {"paused": op == "pause"}
        if op == "step":
            return self._lockstep(req)
        if op == "set_faults":
            new = Faults(**{**asdict(self.faults), **{k: v for k, v in req.items() if k != "op"}})
            new.validate()
            self._on_physics_thread(lambda: setattr(self, "faults", new))
            return {"faults": asdict(new)}
        if op in ("release_harness", "engage_harness"):
            def toggle() -> None:
                if op == "release_harness":
                    self.sim.release_harness()
                else:
                    self.sim.harness.engaged = True
                    self.sim.harness.anchor = self.sim.data.qpos[:3].copy()
            self._on_physics_thread(toggle)
            return {"harness": op == "engage_harness"}
        if op == "leju_fault":
            if self.leju is None:
                raise ValueError("this emulator does not serve the Leju DDS interface (--leju-dds)")
            fields_ = {k: v for k, v in req.items() if k != "op"}
            self._on_physics_thread(lambda: self.leju.faults.update(fields_))
            return {"leju": self.leju.report()}
        if op in ("can_error", "can_silent", "can_bus_off", "can_clear"):
            return self._can_fault(op, req)
        raise ValueError(f"unknown op {op!r}")

    def _subscribed(self) -> list[str]:
        """The sensor topics some subscriber listens to now (a lockstep client waits for its own)."""
        pubs = dict(self._pub) if self._session is not None else {}
        if self._stepped_camera is not None:
            pubs["depth"] = self._stepped_camera[1].publisher
        return sorted(k for k, p in pubs.items() if p.matching_status.matching)

    def _can_fault(self, op: str, req: dict[str, Any]) -> dict[str, Any]:
        """Fault injection on the emulated CAN motors (a motor error code, a silent motor, a bus-off bus)."""
        if self.can_bank is None:
            raise ValueError("this emulator serves no CAN motors (--can-port)")
        if op == "can_bus_off":
            self.can_server.set_bus_off(bool(req.get("on", True)))
            return {"bus_off": bool(req.get("on", True))}
        motor = req.get("motor_id")
        if motor not in self.can_bank.motors:
            raise ValueError(f"motor_id must be one of {sorted(self.can_bank.motors)}")
        if op == "can_error":
            code = req.get("code")
            if not isinstance(code, int) or not (1 <= code <= 0xFF):
                raise ValueError("code must be an error code in [1, 255]")
            self.can_bank.inject_error(motor, code, bool(req.get("persistent", False)))
        elif op == "can_silent":
            self.can_bank.set_silent(motor, bool(req.get("on", True)))
        else:
            self.can_bank.clear_injected(motor)
        return {"motor_id": motor}

    def _lockstep(self, req: dict[str, Any]) -> dict[str, Any]:
        if self.cfg.clock != "lockstep":
            raise ValueError("step is only for a lockstep emulator")
        n = req.get("n", 1)
        if not isinstance(n, int) or not (1 <= n <= 100000):
            raise ValueError("n must be an integer in [1, 100000]")
        wait_seq = req.get("wait_cmd_seq")
        if wait_seq is not None:
            deadline = time.monotonic() + 2.0
            while self._last_cmd_seq_received < int(wait_seq):
                if time.monotonic() > deadline:
                    raise ValueError(f"command seq {wait_seq} never arrived")
                time.sleep(0.0002)

        def run() -> tuple[float, dict[str, int]]:
            for _ in range(n):
                self._tick()
            return self.sim.time, dict(self._last_stamp)
        sim_time, stamps = self._on_physics_thread(run)
        return {"sim_time": sim_time, "stamps": stamps}

    def _reset(self, seed: int, harness: bool) -> None:
        self.sim.reset(seed, harness)
        if self.leju is not None:
            self.leju.reset(self.sim.time)
        self._rng = np.random.default_rng(seed + 7919)
        self._reset_queues()

    def _reset_queues(self) -> None:
        with self._pending_lock:
            self._pending.clear()
        self._outbox.clear()
        self._last_stamp.clear()
        self._applied_seq = self._applied_stamp = self._applied_at = 0
        self._step_count = 0
        if self._depth is not None:
            self._depth.set_model(self.sim.model)
