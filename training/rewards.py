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
  ground just ahead of it: the reference lifts 8 cm over flat ground, no higher than a level-2 riser,
  into which robots otherwise walk their toes (docs/training_recipe.md).
AMP's style reward is mixed in by the algorithm (``training.amp``), not here.
"""
from __future__ import annotations

import math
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
    return np.exp(-((e.base_ang_vel[:, 2] - e.commands[:, 1]) ** 2) / e.cfg.rewards.tracking_ang_sigma)


def _moving(e) -> np.ndarray:
    return np.abs(e.commands).max(1) > e.cfg.rewards.moving_command


def _gait_contact(e, _t) -> np.ndarray:
    stance = e.ref.stance_mask(e.phase)  # (N, 2)
    match = (stance == e.contact).sum(1) / 2.0
    both_down = e.contact.all(1).astype(float)
    return np.where(_moving(e), match, both_down)


def _feet_air_time(e, _t) -> np.ndarray:
    target = e.cfg.rewards.air_time_fraction * e.cfg.gait_period
    rew = np.clip(e.first_contact_air_time, 0.0, target) - 0.5 * target
    return np.where(_moving(e), (rew * (e.first_contact_air_time > 0)).sum(1), 0.0)


def _reference_pose(e, _t) -> np.ndarray:
    ref = e.ref.joint_targets(e.phase, e.commands[:, 0], e.commands[:, 1])
    err = np.square(e.q[:, :12] - ref[:, :12]).sum(1)
    return np.exp(-err / e.cfg.rewards.reference_pose_sigma)


def _low_speed(e, _t) -> np.ndarray:
    cmd, rc = e.commands[:, 0], e.cfg.rewards
    return ((cmd > rc.low_speed_command) & (e.base_lin_vel[:, 0] < rc.low_speed_fraction * cmd)).astype(float)


def _swing_clearance(e, _t) -> np.ndarray:
    swing = ~e.ref.stance_mask(e.phase) & _moving(e)[:, None]  # (N, 2)
    heading = np.stack([np.cos(e.yaw), np.sin(e.yaw)], 1)  # (N, 2)
    lookahead = np.asarray(e.cfg.rewards.clearance_lookahead)
    ahead = e.feet_pos[:, :, None, :2] + lookahead[None, None, :, None] * heading[:, None, None, :]
    ground = e.terrain.scene.walkable.height_at(ahead[..., 0], ahead[..., 1]).max(-1)  # (N, 2)
    want = ground + e.ref.foot_heights(e.phase, e.commands[:, 0], e.commands[:, 1])
    return (np.clip(want - e.feet_pos[..., 2], 0.0, e.cfg.rewards.clearance_max) * swing).sum(1)


def _feet_distance(e, _t) -> np.ndarray:
    d = e.feet_pos[:, 0] - e.feet_pos[:, 1]
    lateral = -np.sin(e.yaw) * d[:, 0] + np.cos(e.yaw) * d[:, 1]
    return np.clip(e.cfg.rewards.feet_min_distance - lateral, 0.0, None)


def _hip_deviation(e, _t) -> np.ndarray:
    idx = [0, 1, 6, 7]  # hip roll, hip yaw L/R
    return np.square(e.q[:, idx] - e.default_q[idx]).sum(1)


_TERMS: dict[str, Callable] = {
    "tracking_lin_vel": _tracking_lin_vel,
    "tracking_ang_vel": _tracking_ang_vel,
    "lin_vel_z": lambda e, _t: np.square(e.base_lin_vel[:, 2]),
    "ang_vel_xy": lambda e, _t: np.square(e.base_ang_vel[:, :2]).sum(1),
    "orientation": lambda e, _t: np.square(e.gravity[:, :2]).sum(1),
    "base_height": lambda e, _t: np.square(e.base_pos[:, 2] - e.ground_under_base - e.cfg.rewards.base_height_target),
    "joint_vel": lambda e, _t: np.square(e.qd[:, :N]).sum(1),
    "joint_acc": lambda e, _t: np.square(e.qdd[:, :N]).sum(1),
    "joint_torque": lambda e, _t: np.square(e.tau[:, :N]).sum(1),
    "joint_power": lambda e, _t: np.abs(e.tau[:, :N] * e.qd[:, :N]).sum(1),
    "action_rate": lambda e, _t: np.square(e.actions - e.last_actions).sum(1),
    "action_smoothness": lambda e, _t: np.square(e.actions - 2 * e.last_actions + e.last_last_actions).sum(1),
    "joint_limit": lambda e, _t: (np.clip(e.q[:, :N] - e.upper, 0, None) + np.clip(e.lower - e.q[:, :N], 0, None)).sum(1),
    "feet_slide": lambda e, _t: (np.square(e.feet_vel[..., :2]).sum(-1) * e.contact).sum(1),
    "contact_force": lambda e, _t: np.clip(e.feet_force - e.cfg.rewards.contact_force_limit, 0, None).sum(1),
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
    # the terms' own parameters (legged_gym's where it has the term)
    tracking_ang_sigma: float = 0.25  # rad^2/s^2, yaw-rate tracking kernel
    moving_command: float = 0.05  # a command above this (m/s or rad/s) walks: the gait terms apply
    air_time_fraction: float = 0.5  # feet_air_time pays swings up to this share of the gait period
    reference_pose_sigma: float = 0.3  # rad^2 over the 12 leg joints
    low_speed_command: float = 0.2  # m/s: low_speed applies above this command...
    low_speed_fraction: float = 0.5  # ...to a robot slower than this share of it
    clearance_lookahead: tuple[float, ...] = (0.0, 0.1, 0.2)  # m ahead of the sole centre: toe and next tread
    clearance_max: float = 0.2  # m, the most one swing foot's shortfall counts
    feet_min_distance: float = 0.16  # m, lateral distance of the feet below which feet_distance applies
    base_height_target: float = 0.84  # m above the ground under the base
    contact_force_limit: float = 700.0  # N per foot
    # termination (a fall): the base lower than this over the ground under it, or tilted past the point
    # where the body z axis keeps this much of the vertical (0.5: 60 deg)
    fall_height: float = 0.5  # m
    fall_upright: float = 0.5

    def validate(self, terms: dict[str, Callable] = REWARD_TERMS) -> None:
        unknown = set(self.weights) - set(terms)
        if unknown:
            raise ValueError(f"unknown reward terms {sorted(unknown)}; known: {sorted(terms)}")
        positive = ("tracking_sigma", "tracking_ang_sigma", "reference_pose_sigma", "clearance_max",
                    "base_height_target", "contact_force_limit", "fall_height")
        numbers = positive + ("air_time_fraction", "low_speed_fraction", "fall_upright", "moving_command",
                              "low_speed_command", "feet_min_distance")
        for name in numbers:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ValueError(f"rewards.{name} must be a finite number, got {value!r}")
        for name in positive:
            if not getattr(self, name) > 0.0:
                raise ValueError(f"rewards.{name} must be > 0, got {getattr(self, name)!r}")
        for name in ("air_time_fraction", "low_speed_fraction", "fall_upright"):
            if not 0.0 < getattr(self, name) <= 1.0:
                raise ValueError(f"rewards.{name} must be in (0, 1], got {getattr(self, name)!r}")
        if not (self.moving_command >= 0.0 and self.low_speed_command >= 0.0 and self.feet_min_distance >= 0.0):
            raise ValueError("rewards.moving_command, low_speed_command and feet_min_distance must be >= 0")
        if not (self.clearance_lookahead and all(isinstance(d, (int, float)) and not isinstance(d, bool)
                                                 and 0.0 <= d <= 0.5 for d in self.clearance_lookahead)):
            raise ValueError(f"rewards.clearance_lookahead must be distances in [0, 0.5] m, "
                             f"got {self.clearance_lookahead!r}")
