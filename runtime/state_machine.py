"""PASSIVE -> STANDUP -> STAND -> WALK -> STAND, DAMP on fault, fall or e-stop; every switch blended.

The machine produces the pre-safety joint command for the current mode. Switches between driven
modes blend targets and gains with a cosine ramp from where the last command was, so targets
never jump; DAMP (kp = 0) is immediate and latched, as a hardware e-stop is: ``stand`` and ``walk``
are refused until a ``reset`` (which the control loop grants only with the robot still) returns
the machine to PASSIVE, from where ``stand`` stands it up again.
"""
from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

import numpy as np

from drivers.joint_bus import JointCommand
from drivers.robot import NUM_POLICY_JOINTS as NUM_POLICY
from drivers.robot import ROBOT, RobotDescription
from runtime.config import RuntimeConfig

NO_POLICY = "no trained policy armed (none installed, or --stand-only): STAND only"
LATCHED = "DAMP is latched ({}): send 'reset' with the robot still, then 'stand'"


class Mode(str, Enum):
    PASSIVE = "PASSIVE"
    STANDUP = "STANDUP"
    STAND = "STAND"
    WALK = "WALK"
    DAMP = "DAMP"


def _ramp(x: float) -> float:
    x = min(max(x, 0.0), 1.0)
    return 0.5 - 0.5 * np.cos(np.pi * x)


@dataclass
class _Blend:
    t0: float
    duration: float
    q: np.ndarray
    kp: np.ndarray
    kd: np.ndarray

    def alpha(self, t: float) -> float:
        return _ramp((t - self.t0) / self.duration)


class StateMachine:
    def __init__(self, cfg: RuntimeConfig, robot: RobotDescription = ROBOT, policy_available: bool = False):
        self.cfg = cfg
        self.robot = robot
        self.policy_available = policy_available
        self.mode = Mode.PASSIVE
        self.since = 0.0
        self.reason = "boot"
        self._blend: _Blend | None = None
        self._last = JointCommand.damping(robot.kd)
        self._soft_kp = robot.hold_kp * 0.2

    # --- requests (teleop, faults) ----------------------------------------------------------
    def request(self, op: str, t: float, q_measured: np.ndarray, reason: str = "") -> tuple[bool, str]:
        m = self.mode
        if op in ("damp", "estop"):
            self._enter(Mode.DAMP, t, reason or op)
            return True, "damping"
        if op == "reset":
            if m != Mode.DAMP:
                return False, f"nothing to reset: the robot is in {m.value}"
            self._enter(Mode.PASSIVE, t, reason or "reset")
            return True, "reset: PASSIVE, 'stand' stands up"
        if m == Mode.DAMP and op in ("stand", "walk"):
            return False, LATCHED.format(self.reason)
        if op == "stand":
            if m == Mode.PASSIVE:
                self._enter(Mode.STANDUP, t, reason or "stand requested", q_measured)
                return True, "standing up"
            if m == Mode.WALK:
                self._enter(Mode.STAND, t, reason or "stand requested")
                return True, "stopping"
            return True, f"already {m.value}"
        if op == "walk":
            if not self.policy_available:
                return False, NO_POLICY
            if m != Mode.STAND:
                return False, f"walk needs STAND, the robot is in {m.value}"
            self._enter(Mode.WALK, t, reason or "walk requested")
            return True, "walking"
        return False, f"unknown request {op!r}"

    def _enter(self, mode: Mode, t: float, reason: str, q_measured: np.ndarray | None = None) -> None:
        if mode == self.mode and mode == Mode.DAMP:
            return
        last = self._last
        if mode == Mode.STANDUP and q_measured is not None:
            # start from where the joints are, with soft gains
            self._blend = _Blend(t, self.cfg.standup_s, q_measured.copy(), self._soft_kp.copy(), self.robot.hold_kd.copy())
        elif mode in (Mode.STAND, Mode.WALK):
            self._blend = _Blend(t, self.cfg.blend_s, last.q.copy(), last.kp.copy(), last.kd.copy())
        else:
            self._blend = None
        self.mode, self.since, self.reason = mode, t, reason

    # --- per tick ---------------------------------------------------------------------------
    def command(self, t: float, q_measured: np.ndarray, policy_targets: np.ndarray | None,
                policy_kp: np.ndarray | None = None, policy_kd: np.ndarray | None = None) -> JointCommand:
        r = self.robot
        if self.mode in (Mode.PASSIVE, Mode.DAMP):
            cmd = JointCommand.damping(r.kd)
            cmd.q = q_measured.copy()  # so a later blend starts from the measured pose
        else:
            q_goal, kp_goal, kd_goal = r.default_q.copy(), r.hold_kp.copy(), r.hold_kd.copy()
            if self.mode == Mode.WALK and policy_targets is not None:
                q_goal[:NUM_POLICY] = policy_targets
                kp_goal[:NUM_POLICY], kd_goal[:NUM_POLICY] = policy_kp, policy_kd
            b = self._blend
            a = 1.0 if b is None else b.alpha(t)
            if b is not None:
                q_goal = (1 - a) * b.q + a * q_goal
                kp_goal = (1 - a) * b.kp + a * kp_goal
                kd_goal = (1 - a) * b.kd + a * kd_goal
            z = np.zeros(r.num_joints)
            cmd = JointCommand(q_goal, z, kp_goal, kd_goal, z.copy())
            if self.mode == Mode.STANDUP and a >= 1.0:
                self._enter(Mode.STAND, t, "standup complete")
                self._blend = None
        self._last = cmd
        return cmd
