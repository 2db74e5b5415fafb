"""Stage 2 reward terms (paper, appendix "Reward Terms"): DWA velocity tracking, the locomotion
regularisers (shared with the teacher, ``training.rewards``), and the goal terms.

Paper conventions kept: tracking kernels exp(-err^2 / 0.25) (the paper prints the exponent without
its sign and scale); "correct direction" = heading within 105 deg of the goal bearing; "static" =
planar speed below 0.1 m/s. Terms are dt-scaled like the teacher's, except the termination event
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

CORRECT_DIRECTION = np.radians(105.0)
STANDING_Q = ROBOT.default_q[:NUM_POLICY_JOINTS]


def _bearing_error(e: "KuavoNavEnv") -> np.ndarray:
    d = e.goal[:, :2] - e.base_pos[:, :2]
    bearing = np.arctan2(d[:, 1], d[:, 0])
    return np.abs((bearing - e.yaw + np.pi) % (2 * np.pi) - np.pi)


def _final(e, seconds: float) -> np.ndarray:
    return e.time_left() < seconds


def _heading_error(e) -> np.ndarray:
    return np.abs((e.goal[:, 2] - e.yaw + np.pi) % (2 * np.pi) - np.pi)


def _dwa_lin(e, _t):
    return np.exp(-((e.base_lin_vel[:, 0] - e.commands[:, 0]) ** 2 + e.base_lin_vel[:, 1] ** 2) / 0.25)


def _dwa_ang(e, _t):
    return np.exp(-((e.base_ang_vel[:, 2] - e.commands[:, 1]) ** 2) / 0.25)


def _termination(e, t):
    timed_out_away = (e.episode_length_buf.numpy() >= e.budget_steps) & (e.goal_distance() > 1.0)
    return (t | timed_out_away).astype(float)


def _soft_position(e, _t):
    return _final(e, 2.0) / (1.0 + (e.goal_distance() / 2.0) ** 2)


def _tight_position(e, _t):
    return _final(e, 1.0) / (1.0 + (e.goal_distance() / 0.5) ** 2)


def _heading(e, _t):
    return _final(e, 2.0) * (e.goal_distance() < 2.0) / (1.0 + _heading_error(e) ** 2)


def _standing_posture(e, _t):
    at_goal = _final(e, 1.0) & (e.goal_distance() < 0.5)
    return at_goal * np.abs(e.q[:, :NUM_POLICY_JOINTS] - STANDING_Q).sum(1)


def _agile_speed(e, _t):
    correct = _bearing_error(e) < CORRECT_DIRECTION
    return np.maximum(np.maximum(e.base_lin_vel[:, 0] / 4.5 * correct, 0.0), (e.goal_distance() < 0.5).astype(float))


def _stall(e, _t):
    static = np.linalg.norm(e.base_lin_vel[:, :2], axis=1) < 0.1
    return (static & (_bearing_error(e) >= CORRECT_DIRECTION) & (e.goal_distance() > 2.0)).astype(float)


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

    def validate(self, terms=NAV_REWARD_TERMS) -> None:
        super().validate(terms)
