"""The safety layer: always on, independent of the policy, applied to every outgoing command.

- position clamp to the joint limits (minus a margin);
- rate limit on targets (rad/s), so no state switch or policy glitch makes a target jump;
- torque-aware gain limit: the position error is clipped so that kp * |error| never asks for more
  than the joint's effort limit (the drive would saturate anyway; this keeps the request honest);
- fall detection from the IMU tilt and, where odometry knows it, the base height;
- per-input max-age watchdogs with a configured action each (hold, stop walking, damp).
"""
from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from drivers.joint_bus import JointCommand
from drivers.robot import ROBOT, RobotDescription
from runtime.config import SafetyConfig, WatchdogConfig

_SEVERITY = {"hold": 0, "stop_walking": 1, "damp": 2}


@dataclass
class WatchdogVerdict:
    action: str  # "ok" or the most severe action triggered
    stale: dict[str, float]  # input -> age in ms, for the inputs past their max age


class SafetyLayer:
    def __init__(self, cfg: SafetyConfig, robot: RobotDescription = ROBOT):
        self.cfg = cfg
        self.robot = robot
        self.lower = robot.lower + cfg.joint_limit_margin_rad
        self.upper = robot.upper - cfg.joint_limit_margin_rad
        self.effort = robot.effort_limit
        self._last_q: np.ndarray | None = None

    def reset(self, q_measured: np.ndarray) -> None:
        """Start rate limiting from the measured pose (on arming and after DAMP)."""
        self._last_q = np.clip(q_measured, self.lower, self.upper).copy()

    def filter(self, cmd: JointCommand, q_measured: np.ndarray, dt: float) -> JointCommand:
        """Clamp, rate-limit and gain-limit a command in place; returns it."""
        q = np.clip(cmd.q, self.lower, self.upper)
        if self._last_q is None:
            self.reset(q_measured)
        step = self.cfg.max_target_rate_rad_s * dt
        q = np.clip(q, self._last_q - step, self._last_q + step)
        # torque-aware: kp * |q* - q| <= effort (+ the feed-forward headroom left)
        with np.errstate(divide="ignore", invalid="ignore"):
            max_err = np.where(cmd.kp > 0, np.maximum(self.effort - np.abs(cmd.tau_ff), 0.0) / cmd.kp, np.inf)
        q = np.clip(q, q_measured - max_err, q_measured + max_err)
        q = np.clip(q, self.lower, self.upper)
        self._last_q = q.copy()
        cmd.q = q
        cmd.tau_ff = np.clip(cmd.tau_ff, -self.effort, self.effort)
        return cmd

    def fallen(self, projected_gravity: np.ndarray, base_height: float | None) -> str | None:
        """Reason string if the robot is falling or down, else None."""
        tilt = float(np.arccos(np.clip(-projected_gravity[2], -1.0, 1.0)))
        if tilt > self.cfg.max_tilt_rad:
            return f"tilt {tilt:.2f} rad > {self.cfg.max_tilt_rad}"
        if base_height is not None and base_height < self.cfg.min_base_height_m:
            return f"base height {base_height:.2f} m < {self.cfg.min_base_height_m}"
        return None

    def damping(self) -> JointCommand:
        return JointCommand.damping(self.robot.kd * self.cfg.damping_kd_scale)


def check_watchdogs(cfg: WatchdogConfig, ages_ms: dict[str, float | None], required: set[str]) -> WatchdogVerdict:
    """Compare input ages with their max ages. ``None`` = never received; only ``required`` inputs count."""
    worst, stale = "ok", {}
    for f in fields(cfg):
        name = f.name
        if name not in required:
            continue
        w = getattr(cfg, name)
        age = ages_ms.get(name)
        if age is None or age > w.max_age_ms:
            stale[name] = float("inf") if age is None else age
            if worst == "ok" or _SEVERITY[w.action] > _SEVERITY[worst]:
                worst = w.action
    return WatchdogVerdict(worst, stale)
