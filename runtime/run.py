"""One ``guidewalk-run`` session, from the links to the run folder.

The control loop runs in its own hard-timed thread; the asyncio loop here runs the slow tasks: the
live status line, the systemd watchdog, teleop, trajectory logging and the stop conditions (goal
reached, fall, ``--duration``, Ctrl-C/SIGTERM). Whatever ends the run, the robot is left damped and
the run folder is written. With ``--sim --rig lockstep`` all of it runs on the emulator's simulated
time (``runtime.lockstep``).
"""
from __future__ import annotations

import argparse
import asyncio
import collections
import logging
import signal
import sys
import threading
import time
from functools import cached_property
from pathlib import Path

import numpy as np

from drivers.robot import ROBOT
from runtime.arguments import DEFAULT_POLICY, parse_goal
from runtime.clock import Clock, ClockStopped, SimClock, WallClock
from runtime.config import RuntimeConfig, config_dict
from runtime.control import ControlLoop, default_goal_budget, freeze_startup_heap
from runtime.goals import Goal
from runtime.gc_watch import GcWatch
from runtime.state_machine import Mode
from runtime.trajectory import TrajectoryLog

log = logging.getLogger("guidewalk")

_SUPERVISOR_PERIOD_S = 0.1
# stop reasons that are faults: the run exits 1 (0 for goal reached, --duration, SIGINT/SIGTERM)
FAULT_STOPS = ("fall", "damped", "the emulator", "emulator:", "control loop", "lockstep")


def load_student(path: Path | None, stand_only: bool = False):
    """The exported student, verified; None (STAND only) when none is installed or asked for."""
    from policy.export import ContractError, load_policy

    if stand_only:
        print("guidewalk-run: --stand-only: no policy loaded, STAND only.")
        return None
    target = path or DEFAULT_POLICY
    if path is None and not target.exists():
        print("guidewalk-run: no trained policy installed (policy/weights/student.pt is absent): STAND only.")
        return None
    try:
        return load_policy(target)
    except ContractError as e:
        raise SystemExit(f"guidewalk-run: refusing to arm: {e}") from None



class Run:
    """One runtime session: links, control loop, slow tasks, and the run folder at the end."""

    def __init__(self, args: argparse.Namespace, cfg: RuntimeConfig):
        self.args, self.cfg = args, cfg
        # bounded, as a service runs for days: events.json keeps the last of them, flight.mcap every one
        self.events: collections.deque[dict] = collections.deque(maxlen=10_000)
        self.trajectory = TrajectoryLog()
        self.clock: Clock = SimClock() if args.rig == "lockstep" else WallClock()
        self.lockstep = None  # the lockstep driver (--rig lockstep)
        self.t0 = self.clock.now()
        self.stop_reason = ""
        self.extero = None
        self.extero_final: dict | None = None  # the exteroception score, taken before the shutdown damp
        self.emulator_final: dict | None = None
        self.goal_budget_s: float | None = None  # the --goal's time budget, once it is set
        self.thread_pinning: dict | None = None  # runtime_cpus, as applied
        self.gc_watch: GcWatch | None = None
        self.operator_damped = False  # an operator's e-stop or damp: the sim run then holds the latch as the robot does
        self.teleop = None
        # set as the run opens its parts (main): the links, the sources, the recorder and the loop
        self.link = self.gt = self.perception = None
        self.closers: list = []
        self.recorder = self.notifier = self.pinger = self.loop = self.teleop_session = None
        self._teleop_serving = True

    def event(self, kind: str, data: dict) -> None:
        self.events.append({"t": round(self.clock.now() - self.t0, 3), "kind": kind, **data})
        if kind == "realtime" and ((data.get("rt_requested") and not data.get("rt_granted"))
                                   or (data.get("affinity_requested") and not data.get("affinity_granted"))):
            log.warning("real-time settings not granted (rt_priority %s, cpu_affinity %s): %s; the loop runs, "
                        "with more jitter", data.get("rt_requested"), data.get("affinity_requested"), data.get("errors"))
        if self.recorder is not None:
            self.recorder.record_event(kind, **data)
        log.info("%s %s", kind, data)

    async def main(self) -> int:
        from runtime.policy_runner import PolicyRunner

        args = self.args
        goal = parse_goal(args.goal)
        policy = load_student(args.policy, args.stand_only)
        runner = PolicyRunner(policy, self.cfg.torch_threads) if policy is not None else None
        self.open_recorder()  # a Foxglove port in use refuses the run before any link opens
        try:
            return await self.run_recorded(goal, policy, runner)
        finally:
            self.recorder.close()  # idempotent: a refusal after this point must not leave the child behind
            if self.gc_watch is not None:  # its callback would outlive the run (in-process callers run main() again)
                self.gc_watch.close()

    async def run_recorded(self, goal, policy, runner) -> int:
        """Open the links and drivers, arm the loop and supervise it; shut everything down after."""
        from runtime.systemd import SdNotifier, WatchdogPinger

        args = self.args
        if args.sim:  # claim the teleop endpoint first, so the emulator's free-port pick cannot take it
            self.teleop_session = self.open_teleop_session()
            bus, imu, extero, pose_src, parts, keys = self.open_sim(policy)
        else:  # the robot's drivers are refused (an undrivable joint, say) before any port is opened
            bus, imu, extero, pose_src, parts, keys = self.open_robot(policy)
            self.teleop_session = self.open_teleop_session()
        freeze_startup_heap()
        self.gc_watch = GcWatch()  # what the collector costs from here on (it holds the GIL throughout)
        try:
            for part in parts:
                part.start()
        except (OSError, RuntimeError) as e:
            self.close_io(parts)
            raise SystemExit(f"guidewalk-run: a driver did not start: {e}") from None
        self.notifier = SdNotifier()
        self.pinger = WatchdogPinger(self.notifier)
        loop = ControlLoop(self.cfg, bus, imu, pose=pose_src, extero=extero, policy=runner,
                           recorder=self.recorder, on_event=self.event, clock=self.clock, latch=self.latch_file())
        self.extero = extero
        self.loop = loop
        teleop = self.start_teleop(loop, keys)
        try:
            if isinstance(self.clock, SimClock):
                self.start_lockstep(bus, imu, extero)
            self.preflight(bus, imu, runner, pose_src)
            self.clock.attach()  # the supervisor acts on the clock's time too (it paces itself by it)
            try:
                loop.start()
                self.pin_runtime_threads(loop)
                self.notifier.ready()
                self.t0 = self.clock.now()  # --duration and the trajectory clock count from arming
                loop.request("stand", "boot")
                return await self.supervise(loop, goal)
            finally:
                self.clock.detach()
        finally:
            self.notifier.stopping()
            # scored before the shutdown damp: a damped robot sags while the map lags behind it (on a loaded
            # box the run folder took long enough for that to read as 12 cm of height-scan error)
            self.extero_final, self.emulator_final = self.scores()
            teleop.stop()  # no request is taken once the shutdown has begun
            loop.request("damp", "shutdown")
            await self.hold(0.1)
            loop.stop()
            if self.lockstep is not None:
                self.lockstep.stop()
            self.recorder.close()
            self.write_run_folder(loop)
            self.notifier.close()
            self.teleop_session.close()
            self.close_io(parts)

    def pin_runtime_threads(self, loop: ControlLoop) -> None:
        """``RuntimeConfig.runtime_cpus``: the process's other Python threads onto those CPUs, its native threads
        and children off them."""
        cpus = self.cfg.runtime_cpus
        if cpus is None:
            return
        from runtime.systemd import pin_runtime_threads

        python_threads = {t.native_id for t in threading.enumerate() if t.native_id is not None}
        self.thread_pinning = pin_runtime_threads(cpus, keep={loop.native_id}, python_threads=python_threads)
        self.event("runtime_threads", self.thread_pinning)
        if self.thread_pinning["errors"]:
            log.warning("runtime_cpus %s not applied everywhere: %s", cpus, self.thread_pinning["errors"])

    def open_recorder(self) -> None:
        """The flight recorder's process (``runtime.recorder_process``), serving the Foxglove view of
        ``--foxglove`` too; a killed run's torn recording is recovered first. A port the view cannot bind
        stops the run before anything is armed."""
        from runtime.recorder import part_paths, recover_torn
        from runtime.recorder_process import RecorderError, RecorderProcess

        out = self.args.out
        out.mkdir(parents=True, exist_ok=True)
        # a killed run's recording (its last part), before a new one overwrites it
        recovered = [r for part in part_paths(out / "flight.mcap") if (r := recover_torn(part)) is not None]
        simulated = getattr(self.clock, "simulated", False)
        try:
            recorder = RecorderProcess(out / "flight.mcap", rate_hz=self.cfg.rate_hz, foxglove_port=self.args.foxglove,
                                       lossless=simulated)
        except (RecorderError, OSError) as e:
            what = f"--foxglove {self.args.foxglove}" if self.args.foxglove is not None else "the flight recorder"
            raise SystemExit(f"guidewalk-run: {what}: {e}") from None
        self.recorder = recorder  # before the events below, so that they are recorded too
        for path in recovered:
            self.event("recording_recovered", {"path": str(path)})
        if recorder.view_url is not None:
            self.event("foxglove", {"url": recorder.view_url})

    def open_teleop_session(self):
        """The teleop server's own zenoh session: its endpoint, mutual TLS and access control when the
        config names TLS files, and a cap on message size (zenoh drops a larger one in its own threads)."""
        from drivers.zenoh_link import open_session
        from runtime.config import teleop_tls
        from runtime.roles import acl_config

        t = self.cfg.teleop
        tls = teleop_tls(t)
        acl = acl_config(self.args.prefix, t.common_names) if tls is not None else None
        try:
            return open_session(listen=[t.endpoint], tls=tls, acl=acl, max_message_size=t.max_message_bytes)
        except Exception as e:  # zenoh raises its own error type for a port in use
            raise SystemExit(f"guidewalk-run: cannot listen for teleop on {t.endpoint}: {e}") from None

    def latch_file(self):
        """Where a fault's latched DAMP survives a restart (``RuntimeConfig.latch_file``)."""
        import os

        from runtime.latch import LatchFile

        if self.cfg.latch_file:
            return LatchFile(self.cfg.latch_file)
        state_dir = os.environ.get("STATE_DIRECTORY")
        return LatchFile(Path(state_dir.split(":")[0]) / "latch.json" if state_dir else self.args.out / "latch.json")

    async def hold(self, seconds: float, wall_limit_s: float = 2.0) -> None:
        """Let ``seconds`` of the run's clock pass (the shutdown damp's ticks): on simulated time a wall-clock
        sleep would let as much simulated time pass as the machine's speed allows (0.3-0.5 s on a fast box)."""
        until, give_up = self.clock.now() + seconds, time.monotonic() + wall_limit_s
        while self.clock.now() < until and time.monotonic() < give_up:  # a stopped clock must not hang the exit
            await asyncio.sleep(0.005)

    def open_sim(self, policy):
        """The emulator child (or --connect) and the sim-side sources (``runtime.sim_io``); sets ``link``,
        ``gt``, ``perception`` and ``closers``."""
        from runtime.sim_io import open_sim_io

        io = open_sim_io(self.args, self.cfg, self.clock, lambda: self.scene, policy, self.event)
        self.link, self.gt, self.perception, self.closers = io.link, io.gt, io.perception, io.closers
        return io.bus, io.imu, io.extero, io.pose_src, io.parts, io.keys

    @cached_property
    def scene_params(self) -> dict:
        from runtime.sim_link import scene_params

        return scene_params(self.args.scene, self.args.seed, self.args.scene_params)

    @cached_property
    def scene(self):
        """The emulator's scene, as this run asked for it (ground-truth height scan, scoring, the plot)."""
        from runtime.sim_link import build_sim_scene

        return build_sim_scene(self.args.scene, self.args.seed, self.scene_params)

    def open_robot(self, policy):
        """The robot's drivers from the config's ``io`` section (no emulator, no ground truth); depth
        normalised as the armed policy's contract defines it."""
        from runtime.robot_io import open_robot_io

        depth = policy.contract.depth if policy is not None else None
        io = open_robot_io(self.cfg.io, self.cfg.can_rate_hz, self.cfg.can_max_missed, self.event, depth)
        self.link = self.gt = self.perception = None
        self.closers = io.closers
        return io.bus, io.imu, io.extero, io.extero, io.parts, io.keys

    def close_io(self, parts) -> None:
        for part in parts:
            try:
                part.stop()
            except Exception:  # a driver that never started may not stop cleanly: keep closing the rest
                log.debug("stopping %s failed", type(part).__name__, exc_info=True)
        for close in self.closers:
            close()

    def start_teleop(self, loop: ControlLoop, keys):
        from runtime.config import teleop_tls
        from runtime.teleop import TeleopBounds, TeleopServer
        from runtime.teleop_auth import RequestVerifier
        from runtime.teleop_requests import TeleopRequests

        requests = TeleopRequests(loop, self.cfg.halt_s, self.walk_to, self.event,
                                  lambda: setattr(self, "operator_damped", True))
        tls = teleop_tls(self.cfg.teleop)
        verifier = RequestVerifier(tls.ca) if tls is not None else None
        server = TeleopServer(self.teleop_session, keys, TeleopBounds(), requests.handle, requests.status,
                              lambda: loop.state.pose, verifier=verifier, on_event=self.event)
        server.start()
        self.teleop = server
        self.event("teleop_server", {"endpoint": self.cfg.teleop.endpoint, "signed_requests": verifier is not None})
        return server

    def walk_to(self, x: float, y: float, yaw: float, budget_s: float | None, source: str, reason: str) -> float:
        """The one way a goal starts, from the command line or teleop: its time budget (the given one, else
        the training rule's for its distance), the goal, then WALK. Returns the budget."""
        loop = self.loop
        budget = budget_s or self.default_budget(loop, x, y)
        loop.set_goal(Goal(x, y, yaw, budget, self.clock.now()))
        self.event("goal", {"source": source, "time_budget_s": round(budget, 3)})
        loop.request("walk", reason)
        return budget

    def default_budget(self, loop: ControlLoop, x: float, y: float) -> float:
        """``default_goal_budget`` for the goal's current distance."""
        pose = loop.state.pose
        return default_goal_budget(self.cfg, loop.policy.contract, float(np.hypot(x - pose[0], y - pose[1])))

    def start_lockstep(self, bus, imu, extero) -> None:
        """The lockstep driver, waiting for the inputs the control loop reads (``runtime.lockstep``)."""
        from runtime.lockstep import LockstepDriver

        def stamp(latest, of=lambda sample: sample[0]):  # the newest sample's stamp, None before the first
            return lambda: None if (sample := latest()) is None else of(sample)

        inputs = {"state": stamp(bus.latest, lambda js: js.stamp_ns), "imu": stamp(imu.latest), "gt": stamp(self.gt.latest)}
        if extero is not None and extero.depth_source is not None:
            inputs["depth"] = stamp(extero.depth_source.latest)
        try:
            self.lockstep = LockstepDriver(self.link, self.clock, self.cfg.period_s, inputs, lambda: bus.last_sent_seq)
            self.lockstep.start()
            self.lockstep.wait_primed()
        except (TimeoutError, RuntimeError, ValueError) as e:
            raise SystemExit(f"guidewalk-run: lockstep: {e}") from None
        self.event("lockstep", {"inputs": sorted(inputs), "dt_ms": self.lockstep.dt_ns / 1e6})

    def preflight(self, bus, imu, runner, pose) -> None:
        wait_ready = getattr(bus, "wait_ready", None)  # a bus behind a hardware node that must say it is ready
        if wait_ready is not None:
            refusal = wait_ready()
            self.event("hardware_ready", {"ready": refusal is None, "reason": refusal})
            if refusal is not None:
                raise SystemExit(f"guidewalk-run: refusing to arm: {refusal} after {bus.cfg.ready_timeout_s:g} s")
        deadline = time.monotonic() + 5.0
        while (bus.latest() is None or imu.latest() is None) and time.monotonic() < deadline:
            time.sleep(0.01)
        checks = {"joint_state": bus.latest() is not None, "imu": imu.latest() is not None,
                  "odometry": pose.latest() is not None,
                  "joint_count": bus.latest() is not None and len(bus.latest().q) == ROBOT.num_joints,
                  "policy": "verified" if runner is not None else "none installed: STAND only",
                  # trained held: the runtime sends their default pose, never the policy's output for them
                  "held_joints": list(runner.contract.held_joints) if runner is not None else [],
                  "odometry_source": pose.label}
        self.event("preflight", checks)
        if not (checks["joint_state"] and checks["imu"] and checks["joint_count"]):
            health = bus.health()  # e.g. joint states dropped for their array length: say so
            why = "" if health.ok else f" ({health.reason})"
            raise SystemExit(f"guidewalk-run: preflight failed{why}: {checks}")

    async def supervise(self, loop: ControlLoop, goal: tuple[float, float, float] | None) -> int:
        args = self.args
        stop = threading.Event()
        aio = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            aio.add_signal_handler(sig, lambda s=sig: (setattr(self, "stop_reason", s.name), stop.set()))
        harness_released = walk_requested = False
        stand_since = reached_at = None
        k = 0
        while not stop.is_set():
            st = loop.state
            now = self.clock.now()
            # the run folder scores ground truth in --sim, whatever the runtime's pose source; odometry on the robot
            truth = (self.gt or loop.pose_src).latest()
            if truth is not None:
                from drivers.kinematics import quat_gravity_yaw

                self.trajectory.append(now - self.t0, float(truth[1][0]), float(truth[1][1]), quat_gravity_yaw(truth[2])[1])
            if st.mode == Mode.STAND.value:
                stand_since = stand_since or now
                if not harness_released and self.link is None:
                    harness_released = True  # the robot has no emulator harness
                if not harness_released and now - stand_since > 0.5:
                    try:
                        self.link.control("release_harness")
                    except (TimeoutError, RuntimeError) as e:  # the emulator is gone or refuses: end the run
                        self.stop_reason = f"emulator: {e}"
                        break
                    harness_released = True
                    self.event("harness", {"released": True})
                if goal and not walk_requested and harness_released and now - stand_since > 1.5:
                    self.goal_budget_s = self.walk_to(*goal, args.time_budget, "command line", "goal from command line")
                    walk_requested = True
            else:
                stand_since = None
            self.pinger.tick(loop.alive and st.healthy)
            if self.trajectory.n % 10 == 0:
                self.notifier.status(self.status_line(loop))
            if not args.no_status:
                if sys.stdout.isatty():
                    print("\r" + self.status_line(loop), end="", flush=True)
                elif self.trajectory.n % 20 == 0:  # logs and pipes: one line every 2 s
                    print(self.status_line(loop), flush=True)
            # the command line's goal ends the run once reached; a teleop goal never does (a service walks
            # goal after goal)
            if goal is not None and st.goal_reached and st.mode == Mode.STAND.value:
                reached_at = reached_at or now
                if now - reached_at >= args.stand_after_goal:
                    self.stop_reason = "goal reached"
                    self.event("stood_after_goal", {"seconds": round(now - reached_at, 3)})
                    break
            if st.fell:
                self.stop_reason = "fall"
                break
            if self.link is not None and self.link.exited:
                self.stop_reason = self.link.exited
                break
            # in --sim a fault ends the run (a HIL result); an operator's e-stop or damp holds the latch until
            # 'reset', as the robot always does (it stays up, damped, for an operator to reset)
            if st.mode == Mode.DAMP.value and harness_released and self.args.sim and not self.operator_damped:
                self.stop_reason = f"damped: {st.reason}"
                break
            self.watch_teleop()
            if not loop.alive:
                self.stop_reason = "control loop died"
                break
            if args.duration and now - self.t0 >= args.duration:
                self.stop_reason = "duration"
                break
            # 10 Hz of the runtime's clock, half a control period off the tick grid (which starts at t0): on
            # simulated time the supervisor and the control loop then never wake at the same instant, where
            # which of the two reads the other's state first would be left to the scheduler
            k = max(k + 1, int((now - self.t0) / _SUPERVISOR_PERIOD_S) + 1)
            wake = self.t0 + k * _SUPERVISOR_PERIOD_S + self.cfg.period_s / 2
            try:
                await asyncio.to_thread(self.clock.sleep_until, wake, 0.0, stop)
            except ClockStopped as e:
                self.stop_reason = f"lockstep clock stopped: {e}"
                break
        if not args.no_status:
            print()
        self.event("stop", {"reason": self.stop_reason})
        latched = loop.latched
        faulted = self.stop_reason.startswith(FAULT_STOPS) or latched is not None
        if faulted:
            print(f"guidewalk-run: ended in a fault: {self.stop_reason}" + (f" (DAMP latched: {latched})" if latched else ""),
                  file=sys.stderr)
        return 1 if faulted else 0

    def watch_teleop(self) -> None:
        """A teleop server that stops answering is an event the operator sees (status, events.json)."""
        if self.teleop is None:
            return
        serving = self.teleop.health()["serving"]
        if serving != self._teleop_serving:
            self.event("teleop_health", self.teleop.health())
        self._teleop_serving = serving

    def scores(self) -> tuple[dict | None, dict | None]:
        """The exteroception report (ground-truth scores in --sim, health alone on the robot) and the
        emulator's; never raises, as the shutdown that follows must run."""
        from runtime.sim_scoring import emulator_report, final_extero_report

        scene = (lambda: self.scene) if self.args.sim else None
        return final_extero_report(self.extero, self.gt, scene), emulator_report(self.link)

    def status_line(self, loop: ControlLoop) -> str:
        st, s = loop.state, loop.stats
        late = s.lateness_ms(last=250)
        p99 = f"{np.percentile(late, 99):.2f}" if len(late) else "-"
        goal = f"{st.goal_distance:.2f} m" if st.goal_distance is not None else "-"
        x, y, yaw = st.pose
        return (f"{st.mode:7s} | t {self.clock.now() - self.t0:6.1f} s | pose ({x:5.2f}, {y:5.2f}, {yaw:5.2f}) | "
                f"goal {goal} | tick p99 {p99} ms | overruns {s.overruns} | faults {len(st.faults)}"
                + (" | LATCHED: reset needed" if loop.latched and st.mode == Mode.DAMP.value else "")
                + (" | TELEOP DOWN" if self.teleop is not None and not self.teleop.health()["serving"] else ""))

    def write_run_folder(self, loop: ControlLoop) -> None:
        from runtime.run_folder import bus_report, path_length, write_run_folder

        st, sim = loop.state, self.args.sim
        traj = self.trajectory.array()
        summary = {**loop.stats.summary(), "final_state": st.mode, "fell": st.fell, "goal_reached": st.goal_reached,
                   "time_to_goal_s": st.time_to_goal_s, "path_length_m": round(path_length(traj), 3),
                   "time_budget_s": None if self.goal_budget_s is None else round(self.goal_budget_s, 3),
                   "min_obstacle_distance_m": None, "stop_reason": self.stop_reason, "faults": st.faults,
                   "policy": str(self.args.policy or (DEFAULT_POLICY if DEFAULT_POLICY.exists() else None)),
                   "scene": self.args.scene if sim else None, "scene_params": self.scene_params if sim else None,
                   "seed": self.args.seed, "rig": self.args.rig if sim else None,
                   "command_latency_ms": self.args.latency_ms if sim else None, "realtime": loop.rt_report,
                   "runtime_threads": self.thread_pinning,
                   "gc": None if self.gc_watch is None else {
                       **self.gc_watch.report(), "on_the_control_thread": None if loop.tick_gc is None else loop.tick_gc.report()},
                   "recorder": self.recorder.stats, "config": config_dict(self.cfg),
                   "foxglove": self.recorder.view_stats,
                   "exteroception": self.extero_final, "joint_bus": bus_report(loop.bus),
                   "emulator": self.emulator_final, "lockstep": None if self.lockstep is None else self.lockstep.report()}
        scene = self.scene if sim else None
        if scene is not None:
            from runtime.sim_scoring import min_obstacle_distance

            summary["min_obstacle_distance_m"] = min_obstacle_distance(scene, traj)
        write_run_folder(self.args.out, summary, list(self.events), loop.stats, getattr(self.clock, "simulated", False),
                         traj, scene, parse_goal(self.args.goal))
        print(f"run folder: {self.args.out} ({self.stop_reason})")
