"""Named reward terms of the locomotion teacher; weights live in ``RewardConfig``.

Each term maps the env's derived state to an (N,) array; the env multiplies by its weight and by
the policy dt (except the ``unscaled`` event terms) and logs per-term episode sums. Besides the
paper's regularisers, the gait priors that make a humanoid gait reachable on a CPU budget:
- ``gait_contact``: stance/swing of each foot matching the gait clock (left swings first half);
- ``feet_air_time``: reward at touchdown for swings of about the reference step time;
- ``reference_pose``: closeness of the legs to the planned IK reference gait at this phase and
  command, so forward stepping is the easy direction rather than standing (training.md §9);
- ``low_speed``: penalty for moving much slower than the command (the standing trap);
- ``swing_clearance``: a swing foot no lower than the reference's swing height over the highest
  ground just ahead of it. The reference lifts 8 cm over flat ground; at teacher iteration 1100
  robots walked their toes into level-2 (8 cm) risers, stood there and fell backwards.
AMP's style reward is mixed in by the algorithm (``training.amp``), not here.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Callable

import numpy as np

from drivers.robot import NUM_POLICY_JOINTS

if TYPE_CHECKING:
    from training.env import KuavoLocoEnv

N = NUM_POLICY_JOINTS


def _tracking_lin_vel(e: "KuavoLocoEnv", _t) -> np.ndarray:
    err = (e.base_lin_vel[:, 0] - e.commands[:, 0]) ** 2 + e.base_lin_vel[:, 1] ** 2
    return np.exp(-err / e.cfg.rewards.tracking_sigma)


def _tracking_ang_vel(e, _t) -> np.ndarray:
    return np.exp(-((e.base_ang_vel[:, 2] - e.commands[:, 1]) ** 2) / 0.25)


def _moving(e) -> np.ndarray:
    return np.abs(e.commands).max(1) > 0.05


def _gait_contact(e, _t) -> np.ndarray:
    stance = e.ref.stance_mask(e.phase)  # (N, 2)
    match = (stance == e.contact).sum(1) / 2.0
    both_down = e.contact.all(1).astype(float)
    return np.where(_moving(e), match, both_down)


def _feet_air_time(e, _t) -> np.ndarray:
    target = 0.5 * e.cfg.gait_period
    rew = np.clip(e.first_contact_air_time, 0.0, target) - 0.5 * target
    return np.where(_moving(e), (rew * (e.first_contact_air_time > 0)).sum(1), 0.0)


def _reference_pose(e, _t) -> np.ndarray:
    ref = e.ref.joint_targets(e.phase, e.commands[:, 0], e.commands[:, 1])
    err = np.square(e.q[:, :12] - ref[:, :12]).sum(1)
    return np.exp(-err / 0.3)


def _low_speed(e, _t) -> np.ndarray:
    cmd = e.commands[:, 0]
    return ((cmd > 0.2) & (e.base_lin_vel[:, 0] < 0.5 * cmd)).astype(float)


CLEARANCE_LOOKAHEAD = np.array([0.0, 0.1, 0.2])  # m ahead of the sole centre, along the heading: toe and next tread


def _swing_clearance(e, _t) -> np.ndarray:
    swing = ~e.ref.stance_mask(e.phase) & _moving(e)[:, None]  # (N, 2)
    heading = np.stack([np.cos(e.yaw), np.sin(e.yaw)], 1)  # (N, 2)
    ahead = e.feet_pos[:, :, None, :2] + CLEARANCE_LOOKAHEAD[None, None, :, None] * heading[:, None, None, :]
    ground = e.terrain.scene.walkable.height_at(ahead[..., 0], ahead[..., 1]).max(-1)  # (N, 2)
    want = ground + e.ref.foot_heights(e.phase, e.commands[:, 0], e.commands[:, 1])
    return (np.clip(want - e.feet_pos[..., 2], 0.0, 0.2) * swing).sum(1)


def _feet_distance(e, _t) -> np.ndarray:
    d = e.feet_pos[:, 0] - e.feet_pos[:, 1]
    lateral = -np.sin(e.yaw) * d[:, 0] + np.cos(e.yaw) * d[:, 1]
    return np.clip(0.16 - lateral, 0.0, None)


def _hip_deviation(e, _t) -> np.ndarray:
    idx = [0, 1, 6, 7]  # hip roll, hip yaw L/R
    return np.square(e.q[:, idx] - e.default_q[idx]).sum(1)


_TERMS: dict[str, Callable] = {
    "tracking_lin_vel": _tracking_lin_vel,
    "tracking_ang_vel": _tracking_ang_vel,
    "lin_vel_z": lambda e, _t: np.square(e.base_lin_vel[:, 2]),
    "ang_vel_xy": lambda e, _t: np.square(e.base_ang_vel[:, :2]).sum(1),
    "orientation": lambda e, _t: np.square(e.gravity[:, :2]).sum(1),
    "base_height": lambda e, _t: np.square(e.base_pos[:, 2] - e.ground_under_base - 0.84),
    "joint_vel": lambda e, _t: np.square(e.qd[:, :N]).sum(1),
    "joint_acc": lambda e, _t: np.square(e.qdd[:, :N]).sum(1),
    "joint_torque": lambda e, _t: np.square(e.tau[:, :N]).sum(1),
    "joint_power": lambda e, _t: np.abs(e.tau[:, :N] * e.qd[:, :N]).sum(1),
    "action_rate": lambda e, _t: np.square(e.actions - e.last_actions).sum(1),
    "action_smoothness": lambda e, _t: np.square(e.actions - 2 * e.last_actions + e.last_last_actions).sum(1),
    "joint_limit": lambda e, _t: (np.clip(e.q[:, :N] - e.upper, 0, None) + np.clip(e.lower - e.q[:, :N], 0, None)).sum(1),
    "feet_slide": lambda e, _t: (np.square(e.feet_vel[..., :2]).sum(-1) * e.contact).sum(1),
    "contact_force": lambda e, _t: np.clip(e.feet_force - 700.0, 0, None).sum(1),
    "gait_contact": _gait_contact,
    "feet_air_time": _feet_air_time,
    "reference_pose": _reference_pose,
    "low_speed": _low_speed,
    "swing_clearance": _swing_clearance,
    "feet_distance": _feet_distance,
    "hip_deviation": _hip_deviation,
    "termination": lambda e, t: t.astype(float),
}
REWARD_TERMS = _TERMS


@dataclass
class RewardConfig:
    """Weights per term. The regularisers are the paper's (its tracking weights are 5 and 3)."""

    weights: dict[str, float] = field(default_factory=lambda: {
        "tracking_lin_vel": 5.0, "tracking_ang_vel": 3.0,
        "lin_vel_z": -1.0, "ang_vel_xy": -0.05, "orientation": -5.0, "base_height": -20.0,
        "joint_vel": -2.0e-3, "joint_acc": -2.5e-7, "joint_torque": -1.0e-5, "joint_power": -2.0e-5,
        "action_rate": -0.005, "action_smoothness": -0.01, "joint_limit": -1.0, "feet_slide": -0.1,
        "contact_force": -0.001,
        "gait_contact": 1.5, "feet_air_time": 4.0, "reference_pose": 2.0, "low_speed": -2.0,
        "swing_clearance": -10.0, "feet_distance": -20.0, "hip_deviation": -2.0,
        "termination": -20.0,
    })
    unscaled: frozenset[str] = frozenset({"termination"})
    # kernel width of the linear-velocity tracking term, m^2/s^2. legged_gym's 0.25 pays 78 % for a
    # 0.25 m/s error, which at commands up to 0.5 m/s lets stepping in place pass for walking.
    tracking_sigma: float = 0.25
    # legged_gym's only_positive_rewards: the per-step sum of the shaping terms is clipped at zero
    only_positive: bool = True

    def validate(self, terms: dict[str, Callable] = REWARD_TERMS) -> None:
        unknown = set(self.weights) - set(terms)
        if unknown:
            raise ValueError(f"unknown reward terms {sorted(unknown)}; known: {sorted(terms)}")
