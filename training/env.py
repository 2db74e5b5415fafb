"""The batched Kuavo locomotion environment: an rsl_rl ``VecEnv`` over the physics backend.

Per policy step (50 Hz): actions -> joint targets (target = default + scale * action; arms held
at nominal until ``arms_active``), actuator latency of 0-4 physics steps per env, ``decimation``
physics steps of 5 ms, then observations and named reward terms in numpy (zero-copy torch).

Observation groups (TensorDict):
- ``policy``: the locomotion teacher's terms (paper, appendix "Observation Terms for Locomotion
  Teacher"): velocity command, gait clock, height scan (exact scene heights), base angular velocity,
  projected gravity, joint positions/velocities, last action, and the privileged terms (base linear
  velocity, joint torques and accelerations, feet velocities, contact forces, heights and air time,
  mass, friction, CoM, action delay, push force/torque). The teacher is privileged, so its actor and
  critic see the same group.
- ``amp``: AMP features of the current state (``training.amp.amp_features``).

Every term has a sagittal mirror (a permutation and signs), which ``mirror_observations`` /
``mirror_actions`` apply for rsl_rl's ``Symmetry`` extension.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable

import mujoco
import numpy as np
import torch
from rsl_rl.env import VecEnv
from tensordict import TensorDict

from drivers.kinematics import standing_base_pose
from drivers.robot import NUM_POLICY_JOINTS, ROBOT
from policy.contract import DEFAULT_CONTRACT
from perception.height_scan import HeightScanGrid
from sim_hw.mjcf import build_mjcf, home_qpos
from training.physics_backend import PHYSICS, EmulatorDriveBackend, RolloutBackend
from training.reference_gait import ReferenceGait
from training.rewards import REWARD_TERMS, RewardConfig
from training.terrain import TerrainConfig, TerrainGrid

NUM_ACTIONS = NUM_POLICY_JOINTS
LEGS = slice(0, 12)
ARMS = slice(12, 26)


@dataclass
class CommandConfig:
    vx: tuple[float, float] = (0.0, 1.0)
    wz: tuple[float, float] = (-1.0, 1.0)
    initial_vx_max: float = 0.5  # command curriculum: grows to vx[1] as tracking improves
    curriculum_rms: float = 0.236  # m/s: tracking error under which the command ranges widen
    initial_wz_max: float = 0.5
    standing_fraction: float = 0.1
    resample_s: tuple[float, float] = (4.0, 8.0)
    # Share of the walking commands that go (nearly) straight, |wz| <= straight_wz: the guidance walks
    # straight at stairs and ramps, and under uniform turns few robots ever walked up a flight head on.
    straight_fraction: float = 0.0
    straight_wz: float = 0.2
    # Heading hold (legged_gym's heading commands), 1/s: a walking robot's yaw-rate command gains
    # heading_gain x (the heading its drawn yaw rate would have reached - its heading), within wz, so a
    # robot turned away is told to turn back for as long as it is away; with open-loop rates a turn off
    # the command cost only the seconds of turning (docs/training_recipe.md, heading hold).
    heading_gain: float = 0.0

    def validate(self) -> None:
        if not (0.0 <= self.standing_fraction <= 1.0 and 0.0 <= self.straight_fraction <= 1.0):
            raise ValueError(f"standing_fraction and straight_fraction must be in [0, 1], got "
                             f"{self.standing_fraction!r}, {self.straight_fraction!r}")
        if not self.straight_wz > 0.0:
            raise ValueError(f"straight_wz must be > 0 rad/s, got {self.straight_wz!r}")
        if not self.heading_gain >= 0.0:
            raise ValueError(f"heading_gain must be >= 0 1/s, got {self.heading_gain!r}")


@dataclass
class DomainRandConfig:
    variants: int = 16  # model variants (masses, CoM, friction, gains); env -> variant reassigned on reset
    torso_mass: tuple[float, float] = (-2.0, 5.0)  # kg added
    com_shift: float = 0.04  # m, torso CoM box half-width
    friction: tuple[float, float] = (0.4, 1.5)
    kp_scale: tuple[float, float] = (0.85, 1.15)
    kd_scale: tuple[float, float] = (0.85, 1.15)
    strength: tuple[float, float] = (0.9, 1.1)
    latency_steps: tuple[int, int] = (0, 4)  # physics steps of actuator latency (5 ms each)
    push_interval_s: float = 6.0
    push_velocity: float = 0.4  # m/s, max base velocity change of a push


LEVEL_RULES = ("distance", "survival", "progress")


@dataclass
class EnvConfig:
    num_envs: int = 1024
    nthread: int = 2
    dt: float = 0.005
    decimation: int = 4
    episode_s: float = 20.0
    action_scale: float = 0.25
    spawn_yaw: float = 0.3  # rad, half-range of the heading at reset
    action_clip: float = 10.0
    arms_active: bool = False
    gait_period: float = DEFAULT_CONTRACT.gait_period_s  # the student's gait clock runs on the same period
    seed: int = 0
    terrain: TerrainConfig = field(default_factory=TerrainConfig)
    commands: CommandConfig = field(default_factory=CommandConfig)
    dr: DomainRandConfig = field(default_factory=DomainRandConfig)
    rewards: RewardConfig = field(default_factory=RewardConfig)
    amp: bool = True
    max_init_level: int = 0
    # Terrain curriculum: "distance" (legged_gym's), "survival" (no fall) or "progress" (got past the
    # tile's feature; the cpu preset's). Why progress: docs/training_recipe.md, terrain curriculum.
    level_rule: str = "survival"
    # Share of the robots on each terrain type (terrain.types order; None: equal shares). Robots keep
    # their type for the whole run, so the shares say where the policy gets its practice.
    type_weights: tuple[float, ...] | None = None
    # Gain curriculum: joint PD gains blend from the robot's hold gains (blend 1: it stands with zero
    # action) to the policy gains (blend 0) as the fall rate drops, so PPO learns balance from a
    # stable start instead of from a collapse; the blend is a privileged observation.
    gain_blend_start: float = 1.0
    gain_blend_step: float = 0.05
    gain_blend_fall_rate: float = 0.15  # lower the blend when fewer episodes than this end in a fall
    gain_blend_window: int = 256  # episode ends per fall-rate check of the gain curriculum
    # Which episode ends the gain curriculum counts: "all", or "flat" (only robots on flat tiles). The
    # terrain curriculum keeps every other robot at a level it falls on about half the time, so over all
    # robots the fall rate never drops below the threshold and the blend stalls short of the policy gains.
    gain_blend_terrain: str = "all"
    # Residual teacher: leg targets = planned reference gait at (phase, command) + scale * action, so
    # stepping forward is the zero-action behaviour and PPO learns balance corrections around it
    # (training.md 9: from-scratch PPO on a CPU budget stands still). The reference is in the
    # teacher's action only; ``full_actions`` turns it into the contract's default-relative action.
    residual_reference: bool = False
    # "rollout": MuJoCo position actuators at dt (training). "emulator": the HIL emulator's explicit
    # 1 kHz PD with its torque-speed roll-off (``EmulatorDriveBackend``), for sim-to-sim evaluation.
    # "warp": the same model as "rollout" on MuJoCo Warp (``training.physics_warp``), all envs as one batch
    # of worlds on the GPU when there is one (Warp's CPU device otherwise); needs mujoco-warp.
    physics: str = "rollout"

    @property
    def policy_dt(self) -> float:
        return self.dt * self.decimation


def _quat_to_mat(q: np.ndarray) -> np.ndarray:
    """(N, 4) wxyz -> (N, 3, 3) world-from-body."""
    w, x, y, z = q.T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


@dataclass(frozen=True)
class ObsTerm:
    """One term of the teacher's observation, the one table of it: what it reads, its scale and clip,
    and its sagittal mirror. The observation is the terms in table order, each clip(read * scale)."""

    name: str
    dim: int
    perm: np.ndarray  # mirror permutation within the term
    sign: np.ndarray  # mirror signs
    read: Callable[[Any], np.ndarray]  # env -> (num_envs, dim), before scale and clip
    scale: float = 1.0
    clip: tuple[float, float] | None = None  # of the scaled value

    def value(self, env: Any) -> np.ndarray:
        v = self.read(env) * self.scale if self.scale != 1.0 else self.read(env)
        if v.shape[1:] != (self.dim,):
            raise ValueError(f"observation term {self.name!r} read shape {v.shape}, its table says {self.dim}")
        return v if self.clip is None else np.clip(v, *self.clip)


def _vec3(name: str, flip: str, read: Callable[[Any], np.ndarray], scale: float = 1.0) -> ObsTerm:
    """A 3-vector mirrored about the x-z plane: 'y' flips y (positions, forces); 'xz' flips x and z (axial)."""
    sign = {"y": np.array([1.0, -1.0, 1.0]), "xz": np.array([-1.0, 1.0, -1.0])}[flip]
    return ObsTerm(name, 3, np.arange(3), sign, read, scale)


def _joints(name: str, read: Callable[[Any], np.ndarray], scale: float = 1.0, n: int = NUM_ACTIONS) -> ObsTerm:
    return ObsTerm(name, n, ROBOT.mirror_perm[:n].copy(), ROBOT.mirror_sign[:n].copy(), read, scale)


def _feet(name: str, read: Callable[[Any], np.ndarray], per_foot: int = 1, flip_y: bool = False,
          scale: float = 1.0, clip: tuple[float, float] | None = None) -> ObsTerm:
    perm = np.concatenate([np.arange(per_foot) + per_foot, np.arange(per_foot)])
    sign = np.ones(2 * per_foot)
    if flip_y and per_foot == 3:
        sign[[1, 4]] = -1.0
    return ObsTerm(name, 2 * per_foot, perm, sign, read, scale, clip)


def _scan_term(grid: HeightScanGrid) -> ObsTerm:
    """The exact terrain under the 17x11 scan points, in the student contract's encoding."""
    pts = grid.local_points()  # (187, 2) base-frame xy in the contract's flatten order
    mirrored = pts * np.array([1.0, -1.0])
    perm = np.array([int(np.argmin(np.abs(pts - m).sum(1))) for m in mirrored])

    def read(env: Any) -> np.ndarray:
        heights = grid.sample(env.terrain.scene.walkable.height_at, env.base_pos, env.yaw)
        return grid.encode(env.base_pos[:, 2], heights)

    return ObsTerm("height_scan", len(pts), perm, np.ones(len(pts)), read)


def _clock(env: Any) -> np.ndarray:
    return np.stack([np.sin(2 * np.pi * env.phase), np.cos(2 * np.pi * env.phase)], 1)


def _one(value: Callable[[Any], Any]) -> Callable[[Any], np.ndarray]:
    """A per-robot scalar (or one shared value) as a (num_envs, 1) column."""
    return lambda env: np.broadcast_to(np.asarray(value(env), dtype=float).reshape(-1, 1), (env.num_envs, 1))


def teacher_obs_terms(grid: HeightScanGrid) -> list[ObsTerm]:
    """The locomotion teacher's observation (paper appendix, "Observation Terms for Locomotion Teacher")."""
    return [
        ObsTerm("command", 2, np.arange(2), np.array([1.0, -1.0]), lambda e: e.commands),
        ObsTerm("clock", 2, np.arange(2), np.array([-1.0, -1.0]), _clock),  # mirror = half a cycle later
        _scan_term(grid),
        _vec3("base_ang_vel", "xz", lambda e: e.base_ang_vel, 0.25),
        _vec3("projected_gravity", "y", lambda e: e.gravity),
        _joints("joint_pos", lambda e: e.q[:, :NUM_ACTIONS] - e.default_q),
        _joints("joint_vel", lambda e: e.qd[:, :NUM_ACTIONS], 0.05),
        _joints("last_action", lambda e: e.last_actions),
        _vec3("base_lin_vel", "y", lambda e: e.base_lin_vel, 2.0),
        _joints("joint_torque", lambda e: e.tau[:, :NUM_ACTIONS], 0.02),
        _joints("joint_acc", lambda e: e.qdd[:, :NUM_ACTIONS], 0.001),
        _feet("feet_vel", lambda e: e.feet_vel.reshape(e.num_envs, 6), 3, flip_y=True),
        _feet("feet_force", lambda e: e.feet_force, scale=1 / 300.0, clip=(0.0, 3.0)),
        _feet("feet_height", lambda e: e.feet_height, scale=5.0, clip=(-2.5, 5.0)),
        _feet("feet_air_time", lambda e: e.air_time, clip=(0.0, 2.0)),
        # torso mass delta, friction, CoM xyz, kp, kd, strength scale: only the CoM's y flips
        ObsTerm("dynamics", 8, np.arange(8), np.array([1, 1, 1, -1, 1, 1, 1, 1], dtype=float),
                lambda e: e.variant_params[e.backend.variant_of_env]),
        ObsTerm("action_delay", 1, np.arange(1), np.ones(1), _one(lambda e: e.latency), 0.25),
        ObsTerm("gain_blend", 1, np.arange(1), np.ones(1), _one(lambda e: e.gain_blend)),
        _vec3("push_force", "y", lambda e: e.push[:, :3], 1 / 1000.0),
        _vec3("push_torque", "xz", lambda e: e.push[:, 3:], 1 / 100.0),
    ]


OBS_CLIP = 50.0  # every term, after its own scale and clip


class KuavoLocoEnv(VecEnv):
    """Locomotion-teacher environment: velocity commands on the terrain curriculum."""

    reward_terms = REWARD_TERMS

    def __init__(self, cfg: EnvConfig, device: str = "cpu"):
        self.cfg = cfg
        self.device = device
        self.num_envs = n = cfg.num_envs
        self.num_actions = NUM_ACTIONS
        self.max_episode_length = int(round(cfg.episode_s / cfg.policy_dt))
        self.episode_length_buf = torch.zeros(n, dtype=torch.long)
        self.rng = np.random.default_rng(cfg.seed)
        self.terrain = TerrainGrid.build(cfg.terrain)
        self.scan_grid = HeightScanGrid()
        self.ref = ReferenceGait(period=cfg.gait_period)
        self.standing_pose = standing_base_pose()  # every reset's home pose: its kinematics once, not per robot
        self._build_models()
        r = ROBOT
        self.default_q = r.default_q[:NUM_ACTIONS]
        self.lower, self.upper = r.lower[:NUM_ACTIONS], r.upper[:NUM_ACTIONS]
        self.effort = r.effort_limit[:NUM_ACTIONS]
        self.terms = teacher_obs_terms(self.scan_grid)
        self.obs_dim = sum(t.dim for t in self.terms)
        # per-env state
        self.state = np.zeros((n, self.backend.nstate))
        self.actions = np.zeros((n, NUM_ACTIONS))
        self.last_actions = np.zeros((n, NUM_ACTIONS))
        self.last_last_actions = np.zeros((n, NUM_ACTIONS))
        self.targets = np.tile(r.default_q, (n, 1))
        self.prev_qd = np.zeros((n, r.num_joints))
        self.commands = np.zeros((n, 2))
        self.heading_target = np.zeros(n)  # where the drawn yaw rate has turned the heading (heading hold)
        self.heading_correction = np.zeros(n)  # the hold's share of commands[:, 1]
        self._heading_unset = np.ones(n, dtype=bool)  # drawn since the last hold: target from the next heading
        self.cmd_timer = np.zeros(n)
        self.phase = np.zeros(n)
        self.air_time = np.zeros((n, 2))
        self.last_contact = np.ones((n, 2), dtype=bool)
        self.latency = np.zeros(n, dtype=np.int64)
        self.push_timer = np.zeros(n)
        self.push = np.zeros((n, 6))
        self.level = np.zeros(n, dtype=np.int64)
        self.tile_type = np.zeros(n, dtype=np.int64)
        self.spawn_xy = np.zeros((n, 2))
        self.forward_m = np.zeros(n)  # walked this episode along the heading
        self.commanded_m = np.zeros(n)  # commanded forward speed integrated over this episode
        self.commanded_turn = np.zeros(n)  # commanded yaw rate integrated over this episode
        self.max_turn = np.zeros(n)  # the largest |commanded_turn| this episode
        self.ahead_m = np.zeros(n)  # furthest this episode along the tile (+x) from its start
        self.goal_ahead_m = np.zeros(n)  # how far along it the tile's goal lies
        self._last_xy = np.zeros((n, 2))
        self.vx_max, self.wz_max = cfg.commands.initial_vx_max, cfg.commands.initial_wz_max
        self.episode_sums = {k: np.zeros(n) for k in cfg.rewards.weights}
        self._fall_history: list[bool] = []
        self._track_history: list[float] = []  # per-second tracking of recent episode ends
        self.command_tracking = float("nan")  # mean tracking kernel of the last window
        self._reset_envs(np.arange(n), initial=True)
        self._compute_state_views(self.state[:, None, :], self._initial_sensors())
        self.obs = self._observations()

    # --- construction -----------------------------------------------------------------------
    def _build_models(self) -> None:
        cfg, dr = self.cfg, self.cfg.dr
        xml = build_mjcf(ROBOT, self.terrain.scene, "position", cfg.dt)
        base = mujoco.MjModel.from_xml_string(xml)
        base.opt.iterations, base.opt.ls_iterations = 10, 10
        self.base_model = base
        torso = base.body("base_link").id
        floor_geoms = [i for i in range(base.ngeom) if base.geom_bodyid[i] == 0]
        self.variant_params = np.zeros((dr.variants, 8))  # mass, friction, com xyz, kp, kd, strength
        variants = []
        for k in range(dr.variants):
            m = mujoco.MjModel.from_xml_string(xml) if k else base
            m.opt.iterations, m.opt.ls_iterations = 10, 10
            nominal = k == 0
            dm = 0.0 if nominal else self.rng.uniform(*dr.torso_mass)
            mu = 1.0 if nominal else self.rng.uniform(*dr.friction)
            com = np.zeros(3) if nominal else self.rng.uniform(-dr.com_shift, dr.com_shift, 3)
            kp_s = 1.0 if nominal else self.rng.uniform(*dr.kp_scale)
            kd_s = 1.0 if nominal else self.rng.uniform(*dr.kd_scale)
            st = 1.0 if nominal else self.rng.uniform(*dr.strength)
            m.body_mass[torso] += dm
            m.body_ipos[torso] += com
            m.geom_friction[floor_geoms, 0] = mu
            m.geom_friction[[base.geom("l_foot").id, base.geom("r_foot").id], 0] = mu
            m.actuator_gainprm[:, 0] *= kp_s * st
            m.actuator_biasprm[:, 1] *= kp_s * st
            m.actuator_biasprm[:, 2] *= kd_s * st
            m.actuator_forcerange *= st
            variants.append(m)
            self.variant_params[k] = (dm, mu, *com, kp_s, kd_s, st)
        self.total_mass_nominal = float(base.body_subtreemass[0])
        if cfg.physics == "rollout":
            self.backend = RolloutBackend(variants, self.num_envs, cfg.decimation, cfg.nthread)
        elif cfg.physics == "emulator":
            self.backend = EmulatorDriveBackend(variants, self.num_envs, cfg.decimation)
        elif cfg.physics == "warp":  # imported here: only this choice needs mujoco-warp (WarpUnavailable without)
            from training.physics_warp import WarpBackend

            self.backend = WarpBackend(variants, self.num_envs, cfg.decimation)
        else:
            raise ValueError(f"physics must be one of {PHYSICS}, not {cfg.physics!r}")
        if cfg.level_rule not in LEVEL_RULES:
            raise ValueError(f"level_rule must be one of {LEVEL_RULES}, not {cfg.level_rule!r}")
        if cfg.gain_blend_terrain not in ("all", "flat"):
            raise ValueError(f"gain_blend_terrain must be 'all' or 'flat', not {cfg.gain_blend_terrain!r}")
        self._flat_type = list(cfg.terrain.types).index("flat") if "flat" in cfg.terrain.types else -1
        self._type_p = self._type_shares(cfg)
        cfg.commands.validate()
        cfg.rewards.validate(self.reward_terms)
        self.layout = self.backend.layout
        self.variants = variants
        self._kp_scale = self.variant_params[:, 5:6] * self.variant_params[:, 7:8]  # kp x strength
        self._kd_scale = self.variant_params[:, 6:7] * self.variant_params[:, 7:8]
        self.force = np.stack([v.actuator_forcerange[:, 1] for v in variants])
        self.set_gain_blend(cfg.gain_blend_start)
        s = {n: base.sensor(n) for n in ("l_foot_force", "r_foot_force", "l_foot_pos", "r_foot_pos",
                                          "l_foot_vel", "r_foot_vel")}
        self._sens = {n: (v.adr[0], v.adr[0] + v.dim[0]) for n, v in s.items()}

    def set_gain_blend(self, blend: float) -> None:
        """Joint gains = blend * hold gains + (1 - blend) * policy gains, times each variant's DR scales."""
        self.gain_blend = float(np.clip(blend, 0.0, 1.0))
        r, b = ROBOT, self.gain_blend
        kp = b * r.hold_kp + (1 - b) * r.kp
        kd = b * r.hold_kd + (1 - b) * r.kd
        self.kp, self.kd = self._kp_scale * kp, self._kd_scale * kd  # (variants, 28)
        for k, m in enumerate(self.variants):
            m.actuator_gainprm[:, 0] = self.kp[k]
            m.actuator_biasprm[:, 1] = -self.kp[k]
            m.actuator_biasprm[:, 2] = -self.kd[k]

    @staticmethod
    def _type_shares(cfg: EnvConfig) -> np.ndarray | None:
        """Each type's share of the robots; None for equal shares (drawn as before weights existed)."""
        n = len(cfg.terrain.types)
        if cfg.type_weights is None:
            return None
        w = np.asarray(cfg.type_weights, dtype=float)
        if w.shape != (n,) or not np.isfinite(w).all() or (w < 0).any() or w.sum() <= 0:
            raise ValueError(f"type_weights must be {n} finite weights >= 0 with a positive sum (one per terrain "
                             f"type {cfg.terrain.types}), got {cfg.type_weights!r}")
        return w / w.sum()

    # --- resets -----------------------------------------------------------------------------
    def _initial_sensors(self) -> np.ndarray:
        return np.zeros((self.num_envs, 1, self.backend.nsensor))

    def _reset_envs(self, ids: np.ndarray, initial: bool = False) -> None:
        if len(ids) == 0:
            return
        cfg, rng, n = self.cfg, self.rng, len(ids)
        if initial:
            self.level[ids] = rng.integers(0, cfg.max_init_level + 1, n)
            n_types = len(cfg.terrain.types)
            self.tile_type[ids] = (rng.integers(0, n_types, n) if self._type_p is None
                                   else rng.choice(n_types, n, p=self._type_p))
        xy = self.terrain.origins[self.level[ids], self.tile_type[ids]] + rng.uniform(-0.3, 0.3, (n, 2))
        yaw = rng.uniform(-cfg.spawn_yaw, cfg.spawn_yaw, n)
        ground = self.terrain.scene.height_at(xy[:, 0], xy[:, 1])
        for j, i in enumerate(ids):
            qpos = home_qpos(ROBOT, tuple(xy[j]), float(yaw[j]), float(ground[j]) + 0.01, self.standing_pose)
            self.state[i] = 0.0
            self.state[i, self.layout.qpos] = qpos
        self.spawn_xy[ids] = self._last_xy[ids] = xy
        self.forward_m[ids] = self.commanded_m[ids] = self.commanded_turn[ids] = self.max_turn[ids] = 0.0
        self.ahead_m[ids] = -np.inf
        lvl, typ = self.level[ids], self.tile_type[ids]
        self.goal_ahead_m[ids] = self.terrain.goals[lvl, typ, 0] - self.terrain.origins[lvl, typ, 0]
        variants = rng.integers(0, cfg.dr.variants, n)
        self.backend.set_variants(ids, variants)
        self.latency[ids] = rng.integers(cfg.dr.latency_steps[0], cfg.dr.latency_steps[1] + 1, n)
        self.actions[ids] = self.last_actions[ids] = self.last_last_actions[ids] = 0.0
        self.targets[ids] = ROBOT.default_q
        self.prev_qd[ids] = 0.0
        self.air_time[ids] = 0.0
        self.last_contact[ids] = True
        self.phase[ids] = 0.0
        self.push[ids] = 0.0
        self.push_timer[ids] = rng.uniform(0.5, 1.0, n) * cfg.dr.push_interval_s
        self.episode_length_buf[torch.as_tensor(ids)] = 0
        self._resample_commands(ids)

    def _resample_commands(self, ids: np.ndarray) -> None:
        cfg, rng, n = self.cfg.commands, self.rng, len(ids)
        vx = rng.uniform(cfg.vx[0], self.vx_max, n)
        wz = rng.uniform(-self.wz_max, self.wz_max, n)
        if cfg.straight_fraction > 0.0:  # drawn only then: the other configurations keep their streams
            straight = rng.random(n) < cfg.straight_fraction
            wz[straight] = rng.uniform(-1.0, 1.0, int(straight.sum())) * min(cfg.straight_wz, self.wz_max)
        stand = rng.random(n) < cfg.standing_fraction
        vx[stand] = 0.0
        wz[stand] = 0.0
        self.commands[ids] = np.stack([vx, wz], 1)
        self.heading_correction[ids] = 0.0
        self._heading_unset[ids] = True
        self.cmd_timer[ids] = rng.uniform(*cfg.resample_s, n)

    def _hold_heading(self) -> None:
        """Add the heading hold (``CommandConfig.heading_gain``) to the walking robots' yaw-rate commands,
        once per policy step after resets, so the observation shows the command the reward checks."""
        gain = self.cfg.commands.heading_gain
        if gain <= 0.0:
            return
        drawn = self.commands[:, 1] - self.heading_correction
        new = self._heading_unset
        self.heading_target = np.where(new, self.yaw, self.heading_target + drawn * self.cfg.policy_dt)
        self._heading_unset[:] = False
        error = np.angle(np.exp(1j * (self.heading_target - self.yaw)))
        held = np.clip(drawn + gain * error, *self.cfg.commands.wz)
        walking = (self.commands[:, 0] != 0.0) | (drawn != 0.0)  # standing draws are exactly (0, 0)
        self.heading_correction = np.where(walking, held - drawn, 0.0)
        self.commands[:, 1] = drawn + self.heading_correction

    # --- stepping ---------------------------------------------------------------------------
    def get_observations(self) -> TensorDict:
        return self.obs

    def step(self, actions: torch.Tensor) -> tuple[TensorDict, torch.Tensor, torch.Tensor, dict]:
        cfg = self.cfg
        a = np.clip(actions.detach().cpu().numpy().astype(np.float64), -cfg.action_clip, cfg.action_clip)
        origin = self.action_origin()
        a = self._as_residual(a, origin)
        if not cfg.arms_active:
            a[:, ARMS] = 0.0
        self.last_last_actions[:] = self.last_actions
        self.last_actions[:] = self.actions
        self.actions[:] = a
        new_targets = self.targets.copy()
        new_targets[:, :NUM_ACTIONS] = np.clip(origin + cfg.action_scale * a, self.lower, self.upper)
        control = np.repeat(new_targets[:, None, :], cfg.decimation, axis=1)
        late = np.arange(cfg.decimation)[None, :] < self.latency[:, None]  # old targets during the latency
        control[late] = np.repeat(self.targets[:, None, :], cfg.decimation, axis=1)[late]
        self.targets = new_targets
        self._apply_pushes()
        states, sensors = self.backend.step(self.state, control)
        self.state[:] = states[:, -1]
        self._compute_state_views(states, sensors)
        self.episode_length_buf += 1
        self._track_progress()
        self._advance_phase()
        rewards, terminated = self._rewards()
        self._terminated = terminated
        time_out = self.episode_length_buf.numpy() >= self.episode_limit()
        dones = terminated | time_out
        self.cmd_timer -= cfg.policy_dt
        self._resample_commands(np.nonzero(self.cmd_timer <= 0)[0])
        done_ids = np.nonzero(dones)[0]
        self._update_curriculum(done_ids)  # before the log: it reads the episode sums the log resets
        extras = {"time_outs": torch.from_numpy(time_out & ~terminated), "log": self._episode_log(done_ids)}
        self._reset_envs(done_ids)
        if len(done_ids):
            self._refresh_views(done_ids)
        self._hold_heading()
        self.obs = self._observations()
        return self.obs, torch.from_numpy(rewards.astype(np.float32)), torch.from_numpy(dones), extras

    def _track_progress(self) -> None:
        xy = self.base_pos[:, :2]
        step = xy - self._last_xy
        self.forward_m += step[:, 0] * np.cos(self.yaw) + step[:, 1] * np.sin(self.yaw)
        self.commanded_m += self.commands[:, 0] * self.cfg.policy_dt
        self.commanded_turn += (self.commands[:, 1] - self.heading_correction) * self.cfg.policy_dt  # as drawn
        self.max_turn = np.maximum(self.max_turn, np.abs(self.commanded_turn))
        origin = self.terrain.origins[self.level, self.tile_type]
        self.ahead_m = np.maximum(self.ahead_m, xy[:, 0] - origin[:, 0])
        self._last_xy[:] = xy

    def crossed(self, ids: np.ndarray) -> np.ndarray:
        """Whether these robots got as far along their tile as its goal (past its feature) this episode."""
        return self.ahead_m[ids] >= self.goal_ahead_m[ids]

    def episode_limit(self) -> np.ndarray | int:
        """Policy steps after which each env times out."""
        return self.max_episode_length

    def action_origin(self) -> np.ndarray:
        """Joint targets of a zero action (N, 26): the default pose, or the reference gait's legs."""
        if not self.cfg.residual_reference:
            return np.broadcast_to(self.default_q, (self.num_envs, NUM_ACTIONS))
        ref = self.ref.joint_targets(self.phase, self.commands[:, 0], self.commands[:, 1])
        origin = np.tile(self.default_q, (self.num_envs, 1))
        origin[:, LEGS] = ref[:, LEGS]
        if self.cfg.arms_active:  # the arms swing as the reference (and the AMP motion data) do
            origin[:, ARMS] = ref[:, ARMS]
        return origin

    def _as_residual(self, actions: np.ndarray, origin: np.ndarray) -> np.ndarray:
        """The actions ``step`` receives, relative to ``origin``: the teacher's own already are."""
        return actions

    def full_actions(self, actions: np.ndarray) -> np.ndarray:
        """The contract's action (target = default + scale * action) for this step's teacher ``actions``
        (arms held at nominal unless ``arms_active``, as ``step`` does)."""
        actions = np.array(actions, dtype=np.float64)
        if not self.cfg.arms_active:
            actions[:, ARMS] = 0.0
        return (self.action_origin() - self.default_q) / self.cfg.action_scale + actions

    def _apply_pushes(self) -> None:
        self.push_timer -= self.cfg.policy_dt
        self.push[:] = 0.0
        ids = np.nonzero(self.push_timer <= 0)[0]
        if len(ids):
            dv = self.rng.uniform(-1, 1, (len(ids), 2)) * self.cfg.dr.push_velocity
            self.state[ids, self.layout.qvel.start:self.layout.qvel.start + 2] += dv
            self.push[ids, :2] = dv * self.total_mass_nominal / self.cfg.policy_dt  # equivalent mean force
            self.push_timer[ids] = self.cfg.dr.push_interval_s * self.rng.uniform(0.5, 1.5, len(ids))

    def _compute_state_views(self, states: np.ndarray, sensors: np.ndarray) -> None:
        """Derived quantities shared by observations and rewards, from the last substep."""
        last = states[:, -1]
        qpos, qvel = last[:, self.layout.qpos], last[:, self.layout.qvel]
        self.base_pos, self.base_quat = qpos[:, :3], qpos[:, 3:7]
        self.rot = _quat_to_mat(self.base_quat)
        self.base_lin_vel = np.einsum("nji,nj->ni", self.rot, qvel[:, :3])  # body frame
        self.base_ang_vel = qvel[:, 3:6]  # free joint angular velocity is in the body frame
        self.gravity = -self.rot[:, 2, :]  # world -z in body frame
        self.yaw = np.arctan2(self.rot[:, 1, 0], self.rot[:, 0, 0])
        self.q, self.qd = qpos[:, 7:], qvel[:, 6:]
        self.qdd = (self.qd - self.prev_qd) / self.cfg.policy_dt
        self.prev_qd = self.qd.copy()
        v = self.backend.variant_of_env
        err = self.targets - self.q
        self.tau = np.clip(self.kp[v] * err - self.kd[v] * self.qd, -self.force[v], self.force[v])
        sn = self._sens
        force = np.stack([sensors[:, :, slice(*sn["l_foot_force"])].max(1)[:, 0],
                          sensors[:, :, slice(*sn["r_foot_force"])].max(1)[:, 0]], 1)
        self.feet_force = force
        self.contact = force > 5.0
        self.feet_pos = np.stack([sensors[:, -1, slice(*sn["l_foot_pos"])], sensors[:, -1, slice(*sn["r_foot_pos"])]], 1)
        self.feet_vel = np.stack([sensors[:, -1, slice(*sn["l_foot_vel"])], sensors[:, -1, slice(*sn["r_foot_vel"])]], 1)
        ground = self.terrain.scene.height_at(self.feet_pos[..., 0], self.feet_pos[..., 1])
        self.feet_height = self.feet_pos[..., 2] - ground
        self.ground_under_base = self.terrain.scene.height_at(self.base_pos[:, 0], self.base_pos[:, 1])
        first_contact = self.contact & ~self.last_contact
        self.first_contact_air_time = np.where(first_contact, self.air_time, 0.0)
        self.air_time = np.where(self.contact, 0.0, self.air_time + self.cfg.policy_dt)
        self.last_contact = self.contact.copy()

    def _refresh_views(self, ids: np.ndarray) -> None:
        """After resets, recompute the views of the reset envs from their new state."""
        qpos = self.state[:, self.layout.qpos]
        self.base_pos[ids], self.base_quat[ids] = qpos[ids, :3], qpos[ids, 3:7]
        self.rot[ids] = _quat_to_mat(self.base_quat[ids])
        self.base_lin_vel[ids] = 0.0
        self.base_ang_vel[ids] = 0.0
        self.gravity[ids] = -self.rot[ids, 2, :]
        self.yaw[ids] = np.arctan2(self.rot[ids, 1, 0], self.rot[ids, 0, 0])
        self.q[ids], self.qd[ids], self.qdd[ids], self.tau[ids] = qpos[ids, 7:], 0.0, 0.0, 0.0
        self.prev_qd[ids] = 0.0
        self.feet_vel[ids] = 0.0
        self.feet_height[ids] = 0.0
        self.ground_under_base[ids] = self.terrain.scene.height_at(self.base_pos[ids, 0], self.base_pos[ids, 1])

    def _advance_phase(self) -> None:
        """One policy step of the gait clock; it rests at phase 0 while the command is (near) zero."""
        self.phase = (self.phase + self.cfg.policy_dt / self.cfg.gait_period) % 1.0
        self.phase[np.abs(self.commands).max(1) <= 0.05] = 0.0

    def _observations(self) -> TensorDict:
        n = self.num_envs
        parts = [term.value(self) for term in self.terms]
        obs = np.clip(np.concatenate(parts, 1), -OBS_CLIP, OBS_CLIP).astype(np.float32)
        groups = {"policy": torch.from_numpy(obs)}
        if self.cfg.amp:
            from training.amp import amp_features
            groups["amp"] = torch.from_numpy(amp_features(
                self.q[:, :NUM_ACTIONS], self.qd[:, :NUM_ACTIONS], self.base_lin_vel, self.base_ang_vel,
                (self.base_pos[:, 2] - self.ground_under_base)[:, None]).astype(np.float32))
        return TensorDict(groups, batch_size=[n])

    def _rewards(self) -> tuple[np.ndarray, np.ndarray]:
        """Weighted sum of the named terms. As legged_gym's ``only_positive_rewards``, the per-step sum of
        the shaping terms is clipped at zero (events such as termination are added after), so early on,
        when exploration noise makes the regularisers large, ending the episode never pays."""
        cfg = self.cfg
        height = self.base_pos[:, 2] - self.ground_under_base
        terminated = (height < cfg.rewards.fall_height) | (self.gravity[:, 2] > -cfg.rewards.fall_upright)
        shaping = np.zeros(self.num_envs)
        events = np.zeros(self.num_envs)
        terminated = self._terminations(terminated)
        for name, weight in cfg.rewards.weights.items():
            if weight == 0.0:
                continue
            value = self.reward_terms[name](self, terminated)
            if name in cfg.rewards.unscaled:
                scaled = weight * value
                events += scaled
            else:
                scaled = weight * value * cfg.policy_dt
                shaping += scaled
            self.episode_sums[name] += scaled
        if cfg.rewards.only_positive:
            shaping = np.maximum(shaping, 0.0)
        return shaping + events, terminated

    def _terminations(self, fallen: np.ndarray) -> np.ndarray:
        """Undesired terminations: falls here; subclasses add their own (collisions)."""
        return fallen

    def _episode_log(self, done_ids: np.ndarray) -> dict[str, float]:
        log = {}
        if len(done_ids):
            for k, s in self.episode_sums.items():
                log[f"Episode_Reward/{k}"] = float(s[done_ids].mean() / self.cfg.episode_s)
                s[done_ids] = 0.0
            log["Curriculum/vx_max"] = self.vx_max
            log["Curriculum/command_tracking"] = self.command_tracking
            log["Curriculum/wz_max"] = self.wz_max
            log["Curriculum/mean_level"] = float(self.level.mean())
            walked = done_ids[self.commanded_m[done_ids] >= 1.0]
            if len(walked):
                log["Curriculum/progress"] = float(np.mean(self.forward_m[walked] / self.commanded_m[walked]))
                log["Curriculum/crossed"] = float(np.mean(self.crossed(walked)))
            log["Curriculum/gain_blend"] = self.gain_blend
        moving = self.commands[:, 0] > 0.1
        if moving.any():
            log["Metrics/vx_error"] = float(np.abs(self.base_lin_vel[moving, 0] - self.commands[moving, 0]).mean())
            log["Metrics/vx_mean"] = float(self.base_lin_vel[moving, 0].mean())
        return log

    def _update_curriculum(self, done_ids: np.ndarray) -> None:
        if len(done_ids) == 0:
            return
        cfg = self.cfg
        if cfg.level_rule == "survival":
            down = self._terminated[done_ids]
            up = ~down
        elif cfg.level_rule == "progress":
            fell, crossed = self._terminated[done_ids], self.crossed(done_ids)
            sent = (self.commanded_m[done_ids] >= self.goal_ahead_m[done_ids] + 1.0) & (self.max_turn[done_ids] <= math.pi / 4)
            up = crossed
            down = ~crossed & (fell | sent)
        else:
            walked = np.linalg.norm(self.base_pos[done_ids, :2] - self.spawn_xy[done_ids], axis=1)
            up = walked > cfg.terrain.tile_length * 0.5
            down = walked < 0.25 * self.commands[done_ids, 0] * cfg.episode_s
        lvl = self.level[done_ids] + up.astype(int) - (down & ~up).astype(int)
        self.level[done_ids] = np.clip(lvl, 0, cfg.terrain.levels - 1)
        counted = done_ids if cfg.gain_blend_terrain == "all" else done_ids[self.tile_type[done_ids] == self._flat_type]
        self._fall_history.extend(self._terminated[counted].tolist())
        if len(self._fall_history) >= cfg.gain_blend_window:
            if np.mean(self._fall_history) < cfg.gain_blend_fall_rate and self.gain_blend > 0:
                self.set_gain_blend(self.gain_blend - cfg.gain_blend_step)
            self._fall_history.clear()
        self._update_command_curriculum(done_ids)

    def _update_command_curriculum(self, done_ids: np.ndarray) -> None:
        """Widen the command ranges by 0.05 once the last ``gain_blend_window`` episode ends tracked
        linear velocity, per second lived, better than a kernel value of ``exp(-rms^2 / sigma)`` with
        rms = ``commands.curriculum_rms`` (legged_gym's 80 % of the weight at its sigma of 0.25, i.e.
        0.24 m/s, whatever sigma the reward uses). Once per window, not per step (a per-step rule would
        jump to the full range the moment it first holds), and per second of the episode rather than
        of ``episode_s``, so a fall is not also counted as poor tracking."""
        cfg = self.cfg
        weight = cfg.rewards.weights.get("tracking_lin_vel", 0.0)
        if weight <= 0:
            return
        lived = self.episode_length_buf.numpy()[done_ids] * cfg.policy_dt
        # episode_sums hold weight * kernel * dt summed; per second lived that is weight * mean kernel
        self._track_history.extend((self.episode_sums["tracking_lin_vel"][done_ids] / np.maximum(lived, 1e-6)).tolist())
        if len(self._track_history) >= cfg.gain_blend_window:
            self.command_tracking = float(np.mean(self._track_history)) / weight  # mean kernel, logged
            if self.command_tracking > np.exp(-cfg.commands.curriculum_rms ** 2 / cfg.rewards.tracking_sigma):
                self.vx_max = min(cfg.commands.vx[1], self.vx_max + 0.05)
                self.wz_max = min(cfg.commands.wz[1], self.wz_max + 0.05)
            self._track_history.clear()

    # --- symmetry (rsl_rl Symmetry extension) -----------------------------------------------
    def mirror_obs_array(self, obs: torch.Tensor) -> torch.Tensor:
        perm, sign = self._mirror_tables()
        return obs[..., perm] * sign

    def _mirror_tables(self) -> tuple[torch.Tensor, torch.Tensor]:
        if not hasattr(self, "_mirror"):
            perms, signs, offset = [], [], 0
            for t in self.terms:
                perms.append(t.perm + offset)
                signs.append(t.sign)
                offset += t.dim
            self._mirror = (torch.as_tensor(np.concatenate(perms)), torch.as_tensor(np.concatenate(signs), dtype=torch.float32))
        return self._mirror

    def close(self) -> None:
        self.backend.close()


def mirror_augmentation(env: KuavoLocoEnv, obs: TensorDict | None, actions: torch.Tensor | None):
    """rsl_rl Symmetry data_augmentation_func: original samples followed by their sagittal mirrors."""
    out_obs = out_act = None
    if obs is not None:
        mirrored = obs.clone()
        mirrored["policy"] = env.mirror_obs_array(obs["policy"])
        out_obs = torch.cat([obs, mirrored], dim=0)
    if actions is not None:
        perm = torch.as_tensor(ROBOT.mirror_perm[:NUM_ACTIONS])
        sign = torch.as_tensor(ROBOT.mirror_sign[:NUM_ACTIONS], dtype=actions.dtype)
        out_act = torch.cat([actions, actions[..., perm] * sign], dim=0)
    return out_obs, out_act
