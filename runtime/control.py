"""The hard-timed control loop: a dedicated thread ticking on absolute deadlines.

Each tick: wake (sleep until ``spin_us`` before the deadline, then spin), observe (the latest joint
state, IMU and pose), decide (e-stop, watchdogs, bus health, fall, the slow side's requests), infer
(the policy in WALK, towards the goal ``runtime.goals`` keeps), send (the state machine's command
through the safety layer). Wake, observe, infer and send times are recorded per tick.
A tick that wakes later than ``overrun_ms`` re-sends the last safe command instead of computing;
``overruns_to_damp`` consecutive ones damp the robot. An e-stop does not wait for a tick: the
caller's thread puts damping on the bus at once (on the wall clock), and every later send of the
loop is damping until the tick has latched DAMP. A fault's DAMP stays latched, across restarts too
(``runtime.latch``), until a ``reset`` with the robot still. Deadlines advance by whole periods, never by
"now + period", so there is no drift. Time comes from a ``runtime.clock.Clock``: the wall on the
robot, simulated time in a lockstep rig; what the work costs is measured on the wall either way.

High-rate I/O lives in the drivers' own threads; this thread only reads their latest values.
"""
from __future__ import annotations

import gc
import logging
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Protocol

import numpy as np

from drivers.joint_bus import JointBus, JointCommand
from drivers.kinematics import quat_gravity_yaw
from drivers.robot import ROBOT, RobotDescription
from policy.contract import PolicyContract, pose_command
from runtime.clock import Clock, WallClock
from runtime.config import RuntimeConfig
from runtime.gc_schedule import TickGc
from runtime.goals import Goal, GoalKeeper
from runtime.latch import LatchFile
from runtime.policy_runner import PolicyRunner
from runtime.safety import SafetyLayer, check_watchdogs
from runtime.state_machine import Mode, StateMachine
from runtime.sched_stats import ThreadsCpu, ThreadSchedStat
from runtime.timing import LATE_WAKE_MS, TickStats

log = logging.getLogger(__name__)


def freeze_startup_heap() -> None:
    """Move everything allocated so far (torch, zenoh, numpy, MuJoCo) to the permanent generation.

    A full collection walks every tracked object while holding the GIL, which stops the control
    thread and the CAN threads with it: ~100-200 ms in a process of a few 100 k objects, longer than
    the CAN motors' 50 ms command timeout and most of a watchdog's max age. Frozen objects are never
    walked again, so later collections only see what the loop itself allocates. Call it once the
    process is built and before the drivers start.
    """
    gc.collect()
    gc.freeze()


def default_goal_budget(cfg: RuntimeConfig, contract: PolicyContract, distance_m: float) -> float:
    """The time budget of a goal given without one: the configured fixed budget, else the contract's
    training rule for the goal's distance plus ``extra_time_budget_s`` (why: ``RuntimeConfig``)."""
    if cfg.default_time_budget_s is not None:
        return cfg.default_time_budget_s
    return float(contract.default_time_budget(distance_m)) + cfg.extra_time_budget_s


class ImuSource(Protocol):
    def latest(self) -> tuple[int, int, Any] | None: ...


class PoseSource(Protocol):
    label: str

    def latest(self) -> tuple[int, np.ndarray, np.ndarray] | None: ...


class ExteroSource(Protocol):
    """Height scan (encoded, 187) and depth (18x32, transformed) for the policy, with their stamps."""

    def height_scan(self, base_pos: np.ndarray, base_yaw: float) -> tuple[int, np.ndarray] | None: ...

    def depth(self) -> tuple[int, np.ndarray] | None: ...


@dataclass
class LoopState:
    """What the slow tasks (status, teleop, telemetry) read; written by the control thread only."""

    mode: str = Mode.PASSIVE.value
    reason: str = "boot"
    pose: tuple[float, float, float] = (0.0, 0.0, 0.0)
    goal_distance: float | None = None
    faults: list[str] = field(default_factory=list)
    ticks: int = 0
    healthy: bool = True
    goal_reached: bool = False
    time_to_goal_s: float | None = None
    fell: bool = False


@dataclass
class Observed:
    """What one tick read of its inputs (the observe phase), for the phases after it."""

    now_ns: int
    js: Any  # the joint bus's latest JointState, or None
    imu: tuple[int, int, Any] | None
    pose: tuple[int, np.ndarray, np.ndarray] | None
    ages: dict[str, float | None]  # ms
    q: np.ndarray
    gravity: np.ndarray
    yaw: float


class ControlLoop:
    def __init__(self, cfg: RuntimeConfig, bus: JointBus, imu: ImuSource, pose: PoseSource | None = None,
                 extero: ExteroSource | None = None, policy: PolicyRunner | None = None,
                 recorder: Any | None = None, robot: RobotDescription = ROBOT,
                 on_event: Callable[[str, dict], None] | None = None, clock: Clock | None = None,
                 latch: LatchFile | None = None):
        cfg.validate()
        self.clock = clock or WallClock()
        self.cfg, self.bus, self.imu, self.pose_src, self.extero = cfg, bus, imu, pose, extero
        self.policy, self.recorder, self.robot = policy, recorder, robot
        self.safety = SafetyLayer(cfg.safety, robot)
        self.sm = StateMachine(cfg, robot, policy_available=policy is not None)
        self.stats = TickStats()
        self.state = LoopState()
        self.on_event = on_event or (lambda kind, data: None)
        self._requests: list[tuple[str, str]] = []
        self._req_lock = threading.Lock()
        self._estop = threading.Event()
        self._send_lock = threading.Lock()  # the tick's send and an e-stop's immediate damping
        self._immediate_estop = not getattr(self.clock, "simulated", False)  # lockstep: the tick is the instant
        self.latch = latch
        self._stop = threading.Event()
        self.goals = GoalKeeper(cfg)
        self._thread: threading.Thread | None = None
        self._last_cmd: JointCommand | None = None
        self._consecutive_overruns = 0
        self._walk_started: float | None = None
        self._seen: dict[str, np.ndarray] | None = None  # the height scan and depth the policy saw this tick
        self._halt_budget_s: float | None = None
        self.required_inputs = {"joint_state", "imu"}
        self.rt_report: dict | None = None
        self.tick_gc: TickGc | None = None  # made by the control thread
        self._bus_unhealthy_since: float | None = None
        latched = latch.read() if latch is not None else None
        if latched is not None:  # a fault before a restart: stay damped until someone resets it
            self.sm.request("damp", self.clock.now(), np.zeros(robot.num_joints), f"latched before restart: {latched}")
            self.state.mode, self.state.reason = Mode.DAMP.value, self.sm.reason
            self.state.faults.append(self.sm.reason)

    # --- thread-safe API for the slow side ---------------------------------------------------
    def request(self, op: str, reason: str = "") -> None:
        with self._req_lock:
            self._requests.append((op, reason))

    def estop(self) -> None:
        """Highest priority: damping goes on the bus now, from the caller's thread (on the wall clock),
        and the very next tick latches DAMP; until it has, every send of the loop is damping."""
        self._estop.set()
        if self._immediate_estop and self._thread is not None:
            self._send(self.safety.damping())

    def _send(self, cmd: JointCommand) -> JointCommand:
        """The one way a command reaches the bus: damping instead while an e-stop is pending."""
        with self._send_lock:
            if self._estop.is_set():
                cmd = self.safety.damping()
            self.bus.send(cmd)
            self._last_cmd = cmd
        return cmd

    def set_goal(self, goal: Goal | None) -> None:
        self.goals.set(goal)

    def halt(self, reason: str) -> bool:
        """Stop walking the way the policy stops at a goal (``runtime.goals``); False when no goal is
        being walked or it is already halting."""
        return self.goals.halt(reason)

    @property
    def halting(self) -> bool:
        return self.goals.halting

    def start(self) -> None:
        self.clock.attach()  # before the thread runs: a simulated clock must not move on without it
        self._thread = threading.Thread(target=self._run, name="control-50Hz", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        self._send_damping("stopped")

    @property
    def native_id(self) -> int | None:
        """The control thread's kernel id (None before start)."""
        return None if self._thread is None else self._thread.native_id

    @property
    def alive(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    # --- the loop ---------------------------------------------------------------------------
    def _run(self) -> None:
        from runtime.systemd import request_realtime

        self.rt_report = request_realtime(self.cfg.rt_priority, self.cfg.cpu_affinity)
        self.on_event("realtime", self.rt_report)
        period = self.cfg.period_s
        spin = self.cfg.spin_us * 1e-6
        clock = self.clock
        sched = ThreadSchedStat()  # what each late wake and each tick's work waited for (runtime.sched_stats)
        before = sched.read()
        threads = ThreadsCpu() if self.cfg.trace_late_wakes else None  # who ran while it waited
        ran_since = threads.snapshot() if threads is not None else None
        me = threading.get_native_id()
        tick_gc = TickGc()  # no collection in another thread while this one must wake (runtime.gc_schedule)
        self.tick_gc = tick_gc
        deadline = clock.now() + period
        try:
            while not self._stop.is_set():
                clock.sleep_until(deadline, spin, self._stop)
                if self._stop.is_set():
                    break
                wake = clock.now()
                woke, work_t0 = sched.read(), time.perf_counter()
                lateness = wake - deadline
                if lateness * 1e3 > LATE_WAKE_MS and woke is not None and before is not None:
                    self.stats.late_wake(lateness * 1e3, (woke[1] - before[1]) / 1e6)
                    if threads is not None:
                        self._trace_late_wake(threads, ran_since, me)
                late = lateness * 1e3 > self.cfg.safety.overrun_ms
                if late:  # woke too late to act on fresh data: hold the last targets
                    self._overrun(lateness)
                else:
                    self._tick(wake, lateness)
                before = sched.read()
                if threads is not None:
                    ran_since = threads.snapshot()
                if not late and woke is not None and before is not None:
                    self.stats.work_split((time.perf_counter() - work_t0) * 1e3, (before[0] - woke[0]) / 1e6,
                                          (before[1] - woke[1]) / 1e6)
                deadline += period
                behind = clock.now() - deadline
                if behind > 0:  # the work ran past the next deadline: an overrun; skip whole periods
                    if not late:
                        self._overrun(behind)
                    deadline += (int(behind / period) + 1) * period
                elif not late:
                    self._consecutive_overruns = 0
                tick_gc.collect_due(deadline - clock.now())
        except Exception as e:  # never leave the robot driven by a dead loop
            log.exception("control loop crashed")
            self.state.healthy = False
            self.state.faults.append(f"control loop crashed: {type(e).__name__}: {e}")
            self._send_damping("crash")
            self.state.mode, self.state.reason = Mode.DAMP.value, "control loop crashed"
        finally:
            tick_gc.close()
            sched.close()
            if threads is not None:
                threads.close()
            clock.detach()

    def _trace_late_wake(self, threads: ThreadsCpu, since: dict[int, int], me: int) -> None:
        """The threads that ran most since the last tick ended, by name (a GIL holder through the wait is
        among them); zenoh's and torch's native threads by their kernel name."""
        names = {t.native_id: t.name for t in threading.enumerate()}
        for tid, ms in ThreadsCpu.ran(since, threads.snapshot(), skip=me):
            name = names.get(tid)
            if name is None:
                try:
                    with open(f"/proc/self/task/{tid}/comm") as f:
                        name = f"native {f.read().strip()}"
                except OSError:
                    name = f"native {tid}"
            self.stats.late_wake_thread(name, ms)

    def _heartbeat(self, on_time: bool) -> None:
        """The tick's liveness beside its command, for a bus that carries one (Leju's: ``guidewalk-guard``
        watches it). Healthy: on time and not damping for a fault."""
        beat = getattr(self.bus, "heartbeat", None)
        if beat is not None:
            beat(self.sm.mode.value, on_time and self.sm.mode != Mode.DAMP)

    def _overrun(self, lateness: float) -> None:
        self._consecutive_overruns += 1
        self.stats.overrun(lateness)
        if self._last_cmd is not None and lateness * 1e3 > self.cfg.safety.overrun_ms:
            self._send(self._last_cmd)  # a late wake: re-send the last targets, compute nothing
            self._heartbeat(False)
        if self._consecutive_overruns >= self.cfg.safety.overruns_to_damp and self.sm.mode != Mode.DAMP:
            self._fault(f"{self._consecutive_overruns} consecutive overruns", self.clock.now(), None)

    def _fault(self, reason: str, t: float, q: np.ndarray | None) -> None:
        self.sm.request("damp", t, q if q is not None else np.zeros(self.robot.num_joints), reason)
        self.state.faults.append(reason)
        self.on_event("fault", {"reason": reason})
        # files: keep them off the control thread (the latch, then the recorder's last 10 s)
        if self.latch is not None:
            threading.Thread(target=self.latch.set, args=(reason,), name="latch-write", daemon=True).start()
        if self.recorder is not None:
            threading.Thread(target=self.recorder.dump, args=(reason,), name="fault-dump", daemon=True).start()

    def _send_damping(self, reason: str) -> None:
        self._send(self.safety.damping())

    def reset_refusal(self, js=None, ages: dict[str, float | None] | None = None) -> str | None:
        """Why a ``reset`` would be refused now (None: it would be granted): DAMP must be latched, the
        joint state and IMU fresh, and every joint slower than ``reset_max_joint_speed_rad_s``. Safe to
        call from any thread (it reads the drivers' latest samples)."""
        if self.sm.mode != Mode.DAMP:
            return f"nothing to reset: the robot is in {self.sm.mode.value}"
        if ages is None:
            now_ns, js, imu = self.clock.now_ns(), self.bus.latest(), self.imu.latest()
            ages = {"joint_state": None if js is None else (now_ns - js.stamp_ns) / 1e6,
                    "imu": None if imu is None else (now_ns - imu[0]) / 1e6}
        w = self.cfg.watchdogs
        for name, dog in (("joint_state", w.joint_state), ("imu", w.imu)):
            age = ages.get(name)
            if age is None or age > dog.max_age_ms:
                return f"reset refused: {name} is {'missing' if age is None else f'{age:.0f} ms old'}"
        fastest = float(np.max(np.abs(js.qd)))
        limit = self.cfg.safety.reset_max_joint_speed_rad_s
        if not fastest <= limit:
            return f"reset refused: joints still moving ({fastest:.2f} rad/s > {limit:g} rad/s)"
        return None

    def _reset(self, js, ages: dict[str, float | None], t: float) -> tuple[bool, str]:
        """Clear a latched DAMP back to PASSIVE (``reset_refusal`` says when it may)."""
        refusal = self.reset_refusal(js, ages)
        if refusal is not None:
            return False, refusal
        ok, why = self.sm.request("reset", t, js.q)
        if ok and self.latch is not None:
            self.latch.clear()
        return ok, why

    @property
    def latched(self) -> str | None:
        """Why DAMP is latched, or None when it is not."""
        return self.sm.reason if self.sm.mode == Mode.DAMP else None

    def _tick(self, wake: float, lateness: float) -> None:
        w_wake = time.perf_counter()
        seen = self._observe()
        t_obs = time.perf_counter()
        self._decide(seen, wake)
        policy_targets = self._infer(seen, wake)
        t_inf = time.perf_counter()
        cmd = self._send(self._command(seen.q, policy_targets, wake))
        self._heartbeat(True)
        t_send = time.perf_counter()
        self._account(seen, wake, lateness, cmd, policy_targets, (w_wake, t_obs, t_inf, t_send))

    def _observe(self) -> Observed:
        now_ns = self.clock.now_ns()
        js, imu = self.bus.latest(), self.imu.latest()
        pose = self.pose_src.latest() if self.pose_src is not None else None
        ages = {"joint_state": None if js is None else (now_ns - js.stamp_ns) / 1e6,
                "imu": None if imu is None else (now_ns - imu[0]) / 1e6,
                "odometry": None if pose is None else (now_ns - pose[0]) / 1e6}
        q = js.q if js is not None else np.zeros(self.robot.num_joints)
        gravity, yaw = (quat_gravity_yaw(imu[2].quat) if imu is not None else (np.array([0, 0, -1.0]), 0.0))
        if pose is not None:
            _, yaw = quat_gravity_yaw(pose[2])
            self.state.pose = (float(pose[1][0]), float(pose[1][1]), yaw)
        return Observed(now_ns, js, imu, pose, ages, q, gravity, yaw)

    def _decide(self, seen: Observed, wake: float) -> None:
        """E-stop first, then the watchdogs, the bus, a fall, and the slow side's requests."""
        sm, js, q, ages = self.sm, seen.js, seen.q, seen.ages
        if self._estop.is_set():
            if sm.mode != Mode.DAMP:
                self._fault("e-stop", wake, q)
            self._estop.clear()  # DAMP is latched now: the machine itself keeps the bus damped
        required = set(self.required_inputs)
        if sm.mode == Mode.WALK:
            required |= {"odometry"}
        verdict = check_watchdogs(self.cfg.watchdogs, ages, required)
        if verdict.action == "damp" and sm.mode not in (Mode.DAMP, Mode.PASSIVE):
            parts = [f"{k} {v:.0f} ms" + (f" ({js.source})" if k == "joint_state" and js is not None and js.source else "")
                     for k, v in verdict.stale.items()]
            self._fault("stale input: " + ", ".join(parts), wake, q)
        elif verdict.action == "stop_walking" and sm.mode == Mode.WALK:
            sm.request("stand", wake, q, "stale input: " + ", ".join(verdict.stale))
        if sm.mode not in (Mode.DAMP, Mode.PASSIVE):
            # a bus fault (motor error, bus-off, silence) damps once it persists for the joint-state max age:
            # single lost replies are the bus manager's business, a motor that stays faulted is ours
            health = self.bus.health(stats=False)
            if health.ok:
                self._bus_unhealthy_since = None
            else:
                self._bus_unhealthy_since = self._bus_unhealthy_since or wake
                if (wake - self._bus_unhealthy_since) * 1e3 >= self.cfg.watchdogs.joint_state.max_age_ms:
                    self._fault(f"joint bus: {health.reason}", wake, q)
        if seen.imu is not None and sm.mode in (Mode.STAND, Mode.WALK, Mode.STANDUP):
            fall = self.safety.fallen(seen.gravity, None)
            if fall is not None:
                self.state.fell = True
                self._fault("fall: " + fall, wake, q)
        with self._req_lock:
            requests, self._requests = self._requests, []
        for op, reason in requests:
            if js is None and op in ("stand", "reset"):
                self.on_event("rejected", {"op": op, "reason": "no joint state yet"})
                continue
            ok, why = self._reset(js, ages, wake) if op == "reset" else sm.request(op, wake, q, reason)
            self.on_event("request", {"op": op, "accepted": ok, "reason": why})
            if ok and op == "stand" and sm.mode == Mode.STANDUP:
                self.safety.reset(q)
            if ok and op == "walk" and self.policy is not None:
                self.policy.reset()
                self._walk_started = wake

    def _infer(self, seen: Observed, wake: float) -> np.ndarray | None:
        self._seen = None
        if self.sm.mode != Mode.WALK or self.policy is None:
            return None
        base_pos = seen.pose[1] if seen.pose is not None else None
        return self._policy_targets(seen.js, seen.imu, base_pos, seen.yaw, seen.gravity, wake)

    def _command(self, q: np.ndarray, policy_targets: np.ndarray | None, wake: float) -> JointCommand:
        """The state machine's command, through the safety filter unless damped or passive."""
        c = self.policy.contract if self.policy is not None else None
        cmd = self.sm.command(wake, q, policy_targets, None if c is None else np.asarray(c.kp),
                              None if c is None else np.asarray(c.kd))
        if self.sm.mode not in (Mode.DAMP, Mode.PASSIVE):
            cmd = self.safety.filter(cmd, q, self.cfg.period_s)
        return cmd

    def _account(self, seen: Observed, wake: float, lateness: float, cmd: JointCommand,
                 policy_targets: np.ndarray | None, marks: tuple[float, float, float, float]) -> None:
        """The tick's statistics, the state the slow side reads, and the flight recorder's record."""
        w_wake, t_obs, t_inf, t_send = marks
        js, sm, st = seen.js, self.sm, self.state
        s2c = None if js is None else (seen.now_ns - js.stamp_ns) / 1e6 + (t_send - w_wake) * 1e3
        self.stats.tick(lateness, t_obs - w_wake, t_inf - t_obs, t_send - t_inf, s2c, seen.ages["joint_state"],
                        seen.ages["imu"])
        st.mode, st.reason, st.ticks = sm.mode.value, sm.reason, st.ticks + 1
        if self.recorder is not None:
            goal, pose = self.goals.goal, seen.pose
            self.recorder.record_tick(t=wake, state=sm.mode.value, q=seen.q, targets=cmd.q, kp=cmd.kp,
                                      base=None if pose is None else (*pose[1][:3], *pose[2]),
                                      goal=None if goal is None else (goal.x, goal.y, goal.yaw),
                                      goal_distance=st.goal_distance, perception=self._seen,
                                      action=None if self.policy is None else self.policy.last_action,
                                      obs=None if policy_targets is None else self.policy.proprio,
                                      lateness_ms=lateness * 1e3, observe_ms=(t_obs - w_wake) * 1e3,
                                      infer_ms=(t_inf - t_obs) * 1e3, send_ms=(t_send - t_inf) * 1e3,
                                      pose=st.pose, faults=st.faults[-1:] if st.faults else [])

    def _policy_targets(self, js, imu, base_pos, yaw, gravity, t: float) -> np.ndarray | None:
        if self.goals.goal is None or base_pos is None or self.extero is None:
            self.sm.request("stand", t, js.q, "no goal" if self.goals.goal is None else "no pose/exteroception")
            return None
        scan = self.extero.height_scan(base_pos, yaw)
        depth = self.extero.depth()
        if scan is None or depth is None:
            self.sm.request("stand", t, js.q, "exteroception unavailable")
            return None
        self._seen = {"height_scan": scan[1], "depth": depth[1]}  # what the policy saw, for the recorder
        contract = self.policy.contract
        if self._halt_budget_s is None:  # the budget a goal this near gets: a halt's goal shows the policy this
            self._halt_budget_s = float(contract.default_time_budget(0.0))
        step = self.goals.step(t, float(base_pos[0]), float(base_pos[1]), yaw, self._halt_budget_s)
        for kind, data in step.events:
            self.on_event(kind, data)
        if step.distance is not None:
            self.state.goal_distance = step.distance
        if step.reached_after_s is not None:
            self.state.goal_reached, self.state.time_to_goal_s = True, step.reached_after_s
        goal = step.goal
        if goal is None:
            self.sm.request("stand", t, js.q, step.stand)
            return None
        cmd = pose_command(base_pos[None, :2], np.array([yaw]), np.array([[goal.x, goal.y]]), np.array([goal.yaw]))
        n = len(contract.joint_names)
        # the gait clock runs on time since WALK began: a late tick does not slow the gait down
        walk_steps = np.array([round((t - self._walk_started) / contract.dt)])
        action = self.policy.infer(pose_cmd=cmd, base_ang_vel=imu[2].gyro[None], projected_gravity=gravity[None],
                                   joint_pos=js.q[None, :n], joint_vel=js.qd[None, :n],
                                   time_left=np.array([max(step.time_left, 0.0)]), walk_steps=walk_steps,
                                   height_scan=scan[1][None], depth=depth[1][None])
        return self.policy.targets(action)
