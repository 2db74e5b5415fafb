"""Stage 2 reward terms (paper, appendix "Reward Terms"): DWA velocity tracking, the locomotion
regularisers (shared with the teacher, ``training.rewards``), and the goal terms.

Paper conventions kept (``NavRewardConfig``): tracking kernels exp(-err^2 / 0.25) (the paper prints
the exponent without its sign and scale); "correct direction" = heading within 105 deg of the goal
bearing; "static" = planar speed below 0.1 m/s. Terms are dt-scaled like the teacher's, except the termination event
(-700 once), which also covers a time-out without reaching the goal.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from drivers.robot import NUM_POLICY_JOINTS, ROBOT
from training.rewards import REWARD_TERMS, RewardConfig

if TYPE_CHECKING:
    from training.nav_env import KuavoNavEnv

STANDING_Q = ROBOT.default_q[:NUM_POLICY_JOINTS]


def _bearing_error(e: "KuavoNavEnv") -> np.ndarray:
    d = e.goal[:, :2] - e.base_pos[:, :2]
    bearing = np.arctan2(d[:, 1], d[:, 0])
    return np.abs((bearing - e.yaw + np.pi) % (2 * np.pi) - np.pi)


def _correct_direction(e) -> np.ndarray:
    return _bearing_error(e) < np.radians(e.cfg.rewards.correct_direction_deg)


def _final(e, seconds: float) -> np.ndarray:
    return e.time_left() < seconds


def _heading_error(e) -> np.ndarray:
    return np.abs((e.goal[:, 2] - e.yaw + np.pi) % (2 * np.pi) - np.pi)


def _dwa_lin(e, _t):
    err = (e.base_lin_vel[:, 0] - e.commands[:, 0]) ** 2 + e.base_lin_vel[:, 1] ** 2
    return np.exp(-err / e.cfg.rewards.dwa_sigma)


def _dwa_ang(e, _t):
    return np.exp(-((e.base_ang_vel[:, 2] - e.commands[:, 1]) ** 2) / e.cfg.rewards.dwa_sigma)


def _termination(e, t):
    away = e.goal_distance() > e.cfg.rewards.timeout_reached_m
    return (t | ((e.episode_length_buf.numpy() >= e.budget_steps) & away)).astype(float)


def _soft_position(e, _t):
    rc = e.cfg.rewards
    return _final(e, rc.soft_position_s) / (1.0 + (e.goal_distance() / rc.soft_position_m) ** 2)


def _tight_position(e, _t):
    rc = e.cfg.rewards
    return _final(e, rc.tight_position_s) / (1.0 + (e.goal_distance() / rc.tight_position_m) ** 2)


def _heading(e, _t):
    rc = e.cfg.rewards
    return _final(e, rc.heading_s) * (e.goal_distance() < rc.heading_m) / (1.0 + _heading_error(e) ** 2)


def _standing_posture(e, _t):
    rc = e.cfg.rewards
    at_goal = _final(e, rc.tight_position_s) & (e.goal_distance() < rc.at_goal_m)
    return at_goal * np.abs(e.q[:, :NUM_POLICY_JOINTS] - STANDING_Q).sum(1)


def _agile_speed(e, _t):
    rc = e.cfg.rewards
    fast = np.maximum(e.base_lin_vel[:, 0] / rc.agile_speed_m_s * _correct_direction(e), 0.0)
    return np.maximum(fast, (e.goal_distance() < rc.at_goal_m).astype(float))


def _stall(e, _t):
    rc = e.cfg.rewards
    static = np.linalg.norm(e.base_lin_vel[:, :2], axis=1) < rc.static_speed_m_s
    return (static & ~_correct_direction(e) & (e.goal_distance() > rc.stall_far_m)).astype(float)


_REGULARISERS = ("joint_vel", "joint_acc", "joint_torque", "joint_power", "action_rate", "action_smoothness",
                 "joint_limit", "feet_slide", "contact_force")
NAV_REWARD_TERMS = {
    **{k: REWARD_TERMS[k] for k in _REGULARISERS},
    "dwa_lin_vel": _dwa_lin, "dwa_ang_vel": _dwa_ang, "termination": _termination,
    "soft_position": _soft_position, "tight_position": _tight_position, "heading": _heading,
    "standing_posture": _standing_posture, "agile_speed": _agile_speed, "stall": _stall,
}


@dataclass
class NavRewardConfig(RewardConfig):
    """The paper's weights."""

    weights: dict[str, float] = field(default_factory=lambda: {
        "dwa_lin_vel": 5.0, "dwa_ang_vel": 3.0,
        "joint_vel": -2.0e-3, "joint_acc": -2.5e-7, "joint_torque": -1.0e-5, "joint_power": -2.0e-5,
        "action_rate": -0.005, "action_smoothness": -0.01, "joint_limit": -1.0, "feet_slide": -0.1,
        "contact_force": -0.001,
        "termination": -700.0, "soft_position": 60.0, "tight_position": 60.0, "heading": 30.0,
        "standing_posture": -100.0, "agile_speed": 1.0, "stall": -1.0,
    })
    only_positive: bool = False
    # the terms' parameters, the paper's
    dwa_sigma: float = 0.25  # DWA (v, w) tracking kernels, exp(-err^2 / sigma)
    correct_direction_deg: float = 105.0  # heading within this of the goal bearing is "correct"
    static_speed_m_s: float = 0.1  # planar speed below this is "static" (stall)
    stall_far_m: float = 2.0  # stall counts only this far from the goal
    agile_speed_m_s: float = 4.5  # agile_speed's normalising speed
    soft_position_s: float = 2.0  # soft_position: the last seconds of the budget...
    soft_position_m: float = 2.0  # ...and its distance scale
    tight_position_s: float = 1.0  # tight_position and standing_posture: the last seconds...
    tight_position_m: float = 0.5  # ...and tight_position's distance scale
    heading_s: float = 2.0  # heading: the last seconds...
    heading_m: float = 2.0  # ...within this distance of the goal
    at_goal_m: float = 0.5  # standing_posture and agile_speed's "at the goal"
    timeout_reached_m: float = 1.0  # a time-out farther than this from the goal is a termination

    def validate(self, terms=NAV_REWARD_TERMS) -> None:
        super().validate(terms)
        for name in ("dwa_sigma", "correct_direction_deg", "static_speed_m_s", "stall_far_m", "agile_speed_m_s",
                     "soft_position_s", "soft_position_m", "tight_position_s", "tight_position_m", "heading_s",
                     "heading_m", "at_goal_m", "timeout_reached_m"):
            value = getattr(self, name)
            if isinstance(value, bool) or not (isinstance(value, (int, float)) and 0.0 < value < float("inf")):
                raise ValueError(f"rewards.{name} must be a finite number > 0, got {value!r}")
