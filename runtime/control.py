"""The hard-timed control loop: a dedicated thread ticking on absolute deadlines.

Each tick: wake (sleep until ``spin_us`` before the deadline, then spin), observe (latest joint
state, IMU, pose and exteroception; watchdogs; fall check), decide (state machine, policy in
WALK), filter (safety layer), send. Wake, observe, infer and send times are recorded per tick.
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
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Callable, Protocol

import numpy as np

from drivers.joint_bus import JointBus, JointCommand
from drivers.kinematics import quat_gravity_yaw
from drivers.robot import ROBOT, RobotDescription
from policy.contract import PolicyContract, pose_command
from runtime.clock import Clock, WallClock
from runtime.config import RuntimeConfig
from runtime.latch import LatchFile
from runtime.policy_runner import PolicyRunner
from runtime.safety import SafetyLayer, check_watchdogs
from runtime.state_machine import Mode, StateMachine
from runtime.timing import TickStats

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
class Goal:
    x: float
    y: float
    yaw: float
    budget_s: float
    t_set: float  # the runtime clock's seconds
    halt: str | None = None  # why the goal is where the robot was: a halt (``ControlLoop.halt``)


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
        self._goal: Goal | None = None
        self._halt_reason: str | None = None  # a halt asked for, for the control thread to place
        self._halt_track: deque[tuple[float, float, float, float]] = deque()  # (t, x, y, yaw) while halting
        self._goal_lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._last_cmd: JointCommand | None = None
        self._consecutive_overruns = 0
        self._walk_started: float | None = None
        self._seen: dict[str, np.ndarray] | None = None  # the height scan and depth the policy saw this tick
        self.required_inputs = {"joint_state", "imu"}
        self.rt_report: dict | None = None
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
        with self._goal_lock:
            self._goal = goal
            self._halt_reason = None

    def _replace_goal(self, old: Goal, new: Goal | None) -> bool:
        """The control thread's own goal change, unless the slow side set another goal meanwhile."""
        with self._goal_lock:
            if self._goal is not old:
                return False
            self._goal, self._halt_reason = new, None
            return True

    def _halt_motion(self, t: float) -> tuple[float, float]:
        """Mean ground speed and yaw rate over the last ``halt_window_s`` of a halt (inf until then)."""
        track = self._halt_track
        while len(track) > 1 and track[1][0] <= t - self.cfg.halt_window_s:
            track.popleft()
        t0, x0, y0, yaw0 = track[0]
        if t - t0 < self.cfg.halt_window_s - 1e-6:
            return float("inf"), float("inf")
        _, x, y, yaw = track[-1]
        turned = abs((yaw - yaw0 + np.pi) % (2 * np.pi) - np.pi)
        return float(np.hypot(x - x0, y - y0) / (t - t0)), float(turned / (t - t0))

    def halt(self, reason: str) -> bool:
        """Stop walking the way the policy stops at a goal: from the next tick the goal is where the robot
        is, and the loop STANDs once it stands still (``halt_speed_m_s``, ``halt_turn_rad_s``), or ``halt_s``
        later. False, and nothing changes, when no goal is being walked or it is already halting."""
        with self._goal_lock:
            if self._goal is None or self._goal.halt is not None or self._halt_reason is not None:
                return False
            self._halt_reason = reason
            return True

    @property
    def halting(self) -> bool:
        """A halt is asked for or under way (the loop STANDs when it ends)."""
        with self._goal_lock:
            return self._halt_reason is not None or (self._goal is not None and self._goal.halt is not None)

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
        deadline = clock.now() + period
        try:
            while not self._stop.is_set():
                clock.sleep_until(deadline, spin, self._stop)
                if self._stop.is_set():
                    break
                wake = clock.now()
                lateness = wake - deadline
                late = lateness * 1e3 > self.cfg.safety.overrun_ms
                if late:  # woke too late to act on fresh data: hold the last targets
                    self._overrun(lateness)
                else:
                    self._tick(wake, lateness)
                deadline += period
                behind = clock.now() - deadline
                if behind > 0:  # the work ran past the next deadline: an overrun; skip whole periods
                    if not late:
                        self._overrun(behind)
                    deadline += (int(behind / period) + 1) * period
                elif not late:
                    self._consecutive_overruns = 0
        except Exception as e:  # never leave the robot driven by a dead loop
            log.exception("control loop crashed")
            self.state.healthy = False
            self.state.faults.append(f"control loop crashed: {type(e).__name__}: {e}")
            self._send_damping("crash")
            self.state.mode, self.state.reason = Mode.DAMP.value, "control loop crashed"
        finally:
            clock.detach()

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
        now_ns = self.clock.now_ns()
        w_wake = time.perf_counter()
        sm = self.sm
        # -- observe
        js = self.bus.latest()
        imu = self.imu.latest()
        pose = self.pose_src.latest() if self.pose_src is not None else None
        ages = {"joint_state": None if js is None else (now_ns - js.stamp_ns) / 1e6,
                "imu": None if imu is None else (now_ns - imu[0]) / 1e6,
                "odometry": None if pose is None else (now_ns - pose[0]) / 1e6}
        q = js.q if js is not None else np.zeros(self.robot.num_joints)
        gravity, yaw = (quat_gravity_yaw(imu[2].quat) if imu is not None else (np.array([0, 0, -1.0]), 0.0))
        base_pos = pose[1] if pose is not None else None
        if pose is not None:
            _, yaw = quat_gravity_yaw(pose[2])
            self.state.pose = (float(base_pos[0]), float(base_pos[1]), yaw)
        t_obs = time.perf_counter()
        # -- decide: e-stop first, then watchdogs, falls, requests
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
        if imu is not None and sm.mode in (Mode.STAND, Mode.WALK, Mode.STANDUP):
            fall = self.safety.fallen(gravity, None)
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
        # -- infer
        policy_targets = None
        self._seen = None
        if sm.mode == Mode.WALK and self.policy is not None:
            policy_targets = self._policy_targets(js, imu, base_pos, yaw, gravity, wake)
        t_inf = time.perf_counter()
        c = self.policy.contract if self.policy is not None else None
        cmd = sm.command(wake, q, policy_targets, None if c is None else np.asarray(c.kp),
                         None if c is None else np.asarray(c.kd))
        if sm.mode not in (Mode.DAMP, Mode.PASSIVE):
            cmd = self.safety.filter(cmd, q, self.cfg.period_s)
        # -- send
        cmd = self._send(cmd)
        self._heartbeat(True)
        t_send = time.perf_counter()
        s2c = None if js is None else (now_ns - js.stamp_ns) / 1e6 + (t_send - w_wake) * 1e3
        self.stats.tick(lateness, t_obs - w_wake, t_inf - t_obs, t_send - t_inf, s2c, ages["joint_state"], ages["imu"])
        st = self.state
        st.mode, st.reason, st.ticks = sm.mode.value, sm.reason, st.ticks + 1
        if self.recorder is not None:
            goal = self._goal
            self.recorder.record_tick(t=wake, state=sm.mode.value, q=q, targets=cmd.q, kp=cmd.kp,
                                      base=None if pose is None else np.concatenate([pose[1][:3], pose[2]]),
                                      goal=None if goal is None else (goal.x, goal.y, goal.yaw),
                                      goal_distance=st.goal_distance, perception=self._seen,
                                      action=None if self.policy is None else self.policy.last_action,
                                      obs=None if policy_targets is None else self.policy.proprio,
                                      lateness_ms=lateness * 1e3, observe_ms=(t_obs - w_wake) * 1e3,
                                      infer_ms=(t_inf - t_obs) * 1e3, send_ms=(t_send - t_inf) * 1e3,
                                      pose=st.pose, faults=st.faults[-1:] if st.faults else [])

    def _policy_targets(self, js, imu, base_pos, yaw, gravity, t: float) -> np.ndarray | None:
        with self._goal_lock:
            goal, halt = self._goal, self._halt_reason
        if goal is None or base_pos is None or self.extero is None:
            self.sm.request("stand", t, js.q, "no goal" if goal is None else "no pose/exteroception")
            return None
        scan = self.extero.height_scan(base_pos, yaw)
        depth = self.extero.depth()
        if scan is None or depth is None:
            self.sm.request("stand", t, js.q, "exteroception unavailable")
            return None
        self._seen = {"height_scan": scan[1], "depth": depth[1]}  # what the policy saw, for the recorder
        dist = float(np.hypot(goal.x - base_pos[0], goal.y - base_pos[1]))
        self.state.goal_distance = dist
        time_left = goal.budget_s - (t - goal.t_set)
        if goal.halt is not None:
            self._halt_track.append((t, float(base_pos[0]), float(base_pos[1]), yaw))
            speed, turn = self._halt_motion(t)
            still = speed < self.cfg.halt_speed_m_s and turn < self.cfg.halt_turn_rad_s
            if (t - goal.t_set >= self.cfg.halt_s or still) and self._replace_goal(goal, None):
                measured = np.isfinite(speed)  # not yet over a whole window (halt_s 0): unknown, not infinite
                self.on_event("halted", {"reason": goal.halt, "goal_distance": dist, "time_s": t - goal.t_set,
                                         "speed_m_s": speed if measured else None, "turn_rad_s": turn if measured else None})
                self.sm.request("stand", t, js.q, goal.halt)
                return None
        elif dist < self.cfg.goal_tolerance_m or halt is not None or time_left < -self.cfg.budget_grace_s:
            # at the goal as at a spent budget or a cancel: the policy stops the robot where it is, then STAND.
            # Switching to the PD hold at walking speed, mid-stride, can topple it (seen at a goal on flat)
            if dist < self.cfg.goal_tolerance_m and halt is None:
                halt = "goal reached"
                self.state.goal_reached = True
                self.state.time_to_goal_s = t - goal.t_set
                self.on_event("goal_reached", {"distance": dist, "time_s": t - goal.t_set})
            elif halt is None:
                halt = "time budget exhausted"
                self.on_event("goal_timeout", {"distance": dist, "budget_s": goal.budget_s})
            # the budget a goal this near gets (time left, as the policy sees it, as at any new goal)
            budget = float(self.policy.contract.default_time_budget(0.0))
            here = Goal(float(base_pos[0]), float(base_pos[1]), yaw, budget, t, halt)
            if self._replace_goal(goal, here):
                self._halt_track.clear()
                self.on_event("halting", {"reason": halt, "goal_distance": dist, "halt_s": self.cfg.halt_s})
            # this tick walks towards the halt's goal (or the slow side's new one): the next decides afresh
            return self._policy_targets(js, imu, base_pos, yaw, gravity, t)
        cmd = pose_command(base_pos[None, :2], np.array([yaw]), np.array([[goal.x, goal.y]]), np.array([goal.yaw]))
        contract = self.policy.contract
        n = len(contract.joint_names)
        # the gait clock runs on time since WALK began: a late tick does not slow the gait down
        walk_steps = np.array([round((t - self._walk_started) / contract.dt)])
        action = self.policy.infer(pose_cmd=cmd, base_ang_vel=imu[2].gyro[None], projected_gravity=gravity[None],
                                   joint_pos=js.q[None, :n], joint_vel=js.qd[None, :n],
                                   time_left=np.array([max(time_left, 0.0)]), walk_steps=walk_steps,
                                   height_scan=scan[1][None], depth=depth[1][None])
        return self.policy.targets(action)
