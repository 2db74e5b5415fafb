"""The navigation environment of Training II: reach a goal pose across terrain and clutter.

Each env spawns at a terrain tile's start (obstacle fields included) with a goal pose 4.5-6.5 m ahead
and a time budget. Every ``guidance_every`` steps the batched DWA (``training.dwa``) turns the
pose, goal and nearby obstacle circles into (v, omega), which become the locomotion teacher's
velocity command: the composite teacher pi_t = pi_lt(DWA(o), o). DWA aims at the goal, or, with
``route`` set and a wall on the straight line to it, at a point down the shortest path (``training.route``).
The env then carries, per step:
- ``policy``: the locomotion teacher's privileged observation (``KuavoLocoEnv``);
- ``proprio``, ``height_scan``, ``depth``: the student's observation, built by the contract's one
  ``assemble`` from a noisy height scan and a ray-cast depth image with the shared noise model and
  depth transform;
- ``critic``: the teacher observation plus pose command and time left (privileged critic, Stage 2);
- ``teacher_action``: the composite teacher's label for this state in the contract's action space
  (target = default + scale * action), when a teacher is attached;
- ``guidance``: the (v, omega) command the locomotion teacher walks by (DWA's, or the robot's own
  velocity in the "w/o nav. guidance" ablation), the label of the student's guidance head.

Actions given to ``step`` are the student's, in the contract's space; the residual reference of the
teacher env is subtracted before the physics, so targets mean the same for both.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Callable

import mujoco
import numpy as np
import torch
from tensordict import TensorDict

from drivers.robot import ROBOT
from perception.depth import depth_transform_torch
from perception.depth_noise import DepthNoise, DepthNoiseConfig
from policy.contract import DEFAULT_CONTRACT, PolicyContract, assemble, pose_command
from drivers.robot import DEPTH_HFOV_DEG
from sim_hw.mjcf import build_mjcf, home_qpos
from training.dwa import DWA, DWAConfig
from training.route import GridRouter, RouteConfig
from training.env import NUM_ACTIONS, EnvConfig, KuavoLocoEnv
from training.nav_rewards import NAV_REWARD_TERMS, NavRewardConfig
from training.terrain import NAV_TERRAIN_TYPES, TerrainConfig

LEVEL_SAMPLING = ("curriculum", "uniform")
LANDING_TYPES = ("stairs_up", "slope_up")  # tiles whose feature ends on a raised landing (NavConfig.landing_goal_x)
TeacherFn = Callable[[TensorDict], torch.Tensor]  # teacher observation group -> teacher (residual) actions


@dataclass
class NavConfig:
    env: EnvConfig = field(default_factory=lambda: EnvConfig(
        num_envs=128, amp=False, residual_reference=True, terrain=TerrainConfig(types=NAV_TERRAIN_TYPES, levels=3)))
    goal_ahead: tuple[float, float] = (4.5, 6.5)  # m along the tile
    goal_lateral: float = 1.0  # m, half-range
    # On tiles that end on a raised landing the goal is drawn on it, +- this along x (the landing is 2 m long),
    # not past its far drop (docs/training_recipe.md, landing goals).
    landing_goal_x: float = 0.5
    spawn_yaw: float = math.pi  # rad, half-range of the initial heading (the paper: random headings)
    guidance_every: int = 5  # DWA at 10 Hz
    depth_every: int = 5  # depth refresh at 10 Hz
    scan_noise_m: float = 0.02  # per-point height noise of the student's scan
    scan_bias_m: float = 0.03  # per-episode height offset (elevation-map drift)
    collision_margin_m: float = 0.15  # base centre closer than this to an obstacle footprint = collision
    # The guidance stops 0.4 m from the goal, inside the 0.5 m reach radius, and looks 3 s ahead with a
    # 0.15 m margin (docs/training_recipe.md, navigation guidance).
    dwa: DWAConfig = field(default_factory=lambda: DWAConfig(control_dt=0.1, goal_tolerance=0.4, horizon=3.0,
                                                             safety_margin=0.15))
    # Waypoints down the shortest path when the line to the goal is blocked (training.route); None, the
    # default, is the paper's DWA aimed at the goal (docs/training_recipe.md, routing).
    route: RouteConfig | None = None
    # Each episode's level: "curriculum" (up after a success, down after a failure) or "uniform" (drawn at
    # every reset); docs/training_recipe.md, student levels.
    levels: str = "curriculum"
    rewards: NavRewardConfig = field(default_factory=NavRewardConfig)
    depth_noise: DepthNoiseConfig = field(default_factory=DepthNoiseConfig)
    # ablation (paper 4.1) "w/o nav. guidance": the command is the robot's current (v, omega), not DWA's
    navigation_guidance: bool = True
    # Halts: in this share of episodes the goal moves to where the robot stands, as the runtime's halt does,
    # from halt_after_s on, so the student learns to stop from a walk (docs/training_recipe.md, halts).
    halt_fraction: float = 0.15
    halt_after_s: float = 1.0
    # Extra seconds on each goal's budget (the contract's rule), drawn per episode from this range, so the
    # student sees slack and hurry alike; (0, 0) is the paper's rule (docs/training_recipe.md, budgets).
    extra_budget_s: tuple[float, float] = (0.0, 0.0)

    def validate(self) -> None:
        lo, hi = self.extra_budget_s
        if not (math.isfinite(lo) and math.isfinite(hi) and 0.0 <= lo <= hi <= 120.0):
            raise ValueError(f"extra_budget_s must be a range within [0, 120] s, got {self.extra_budget_s!r}")


class DepthRaycaster:
    """Depth images of the static world from per-env camera poses, by ``mj_multiRay`` (one call per env).

    Why rays and not the renderer: training needs hundreds of tiny (18 x 32) images per step without a GL
    context; the emulator renders the real camera. Only world geoms (group 0) are hit: the robot's own
    body is not in the image (its arms stay below the camera's view at nominal pose)."""

    def __init__(self, model: mujoco.MjModel, contract: PolicyContract = DEFAULT_CONTRACT):
        self.model = model
        self.data = mujoco.MjData(model)
        mujoco.mj_forward(model, self.data)
        w, h = contract.depth.out_w, contract.depth.out_h
        tan_x = math.tan(math.radians(DEPTH_HFOV_DEG) / 2.0)
        u = ((np.arange(w) + 0.5) * 2.0 / w - 1.0) * tan_x
        v = (1.0 - (np.arange(h) + 0.5) * 2.0 / h) * tan_x * h / w
        uu, vv = np.meshgrid(u, v)
        self.rays = np.stack([uu.ravel(), vv.ravel(), -np.ones(w * h)], axis=1)  # camera frame, unit z depth
        self.shape = (h, w)
        self.groups = np.array([1, 0, 0, 0, 0, 0], dtype=np.uint8)
        self._geom = np.empty(w * h, dtype=np.int32)
        self._dist = np.empty(w * h, dtype=np.float64)
        self.cutoff = contract.depth.far * 2.0

    def render(self, cam_pos: np.ndarray, cam_rot: np.ndarray) -> np.ndarray:
        """(B, H, W) z-depth in metres (0 = no hit) for camera positions (B, 3) and rotations (B, 3, 3)."""
        out = np.zeros((len(cam_pos), *self.shape), dtype=np.float32)
        n = len(self.rays)
        for i in range(len(cam_pos)):
            world = np.ascontiguousarray(self.rays @ cam_rot[i].T).ravel()
            mujoco.mj_multiRay(self.model, self.data, cam_pos[i], world, self.groups, 1, -1,
                               self._geom, self._dist, None, n, self.cutoff)
            out[i] = np.where(self._geom >= 0, self._dist, 0.0).reshape(self.shape)
        return out


def _camera_in_base() -> tuple[np.ndarray, np.ndarray]:
    """Depth camera pose in the base frame at the nominal head pose (head joints are held in training)."""
    from sim_hw.scenes import build_scene

    m = mujoco.MjModel.from_xml_string(build_mjcf(ROBOT, build_scene("flat"), "position", 0.005))
    d = mujoco.MjData(m)
    d.qpos[:] = home_qpos(ROBOT, (0.0, 0.0), 0.0, 0.0)
    mujoco.mj_forward(m, d)  # mj_kinematics leaves cameras unset
    base, cam = m.body("base_link").id, m.camera("depth_camera").id
    r_b = d.xmat[base].reshape(3, 3)
    return r_b.T @ (d.cam_xpos[cam] - d.xpos[base]), r_b.T @ d.cam_xmat[cam].reshape(3, 3)


class KuavoNavEnv(KuavoLocoEnv):
    """Goal-reaching over the terrain grid, with the composite teacher's labels and the student's observation."""

    reward_terms = NAV_REWARD_TERMS

    def __init__(self, cfg: NavConfig = NavConfig(), teacher: TeacherFn | None = None,
                 contract: PolicyContract = DEFAULT_CONTRACT):
        cfg.validate()
        self.nav = cfg
        self.contract = contract
        self.teacher = teacher
        n = cfg.env.num_envs
        self.goal = np.zeros((n, 3))
        self.budget_steps = np.ones(n, dtype=np.int64)
        self.halt_step = np.full(n, -1, dtype=np.int64)  # the episode step of its halt; -1: none
        self.scan_bias = np.zeros(n)
        self.min_obstacle_distance = np.full(n, np.inf)
        self.student_action = np.zeros((n, NUM_ACTIONS))
        self.router = GridRouter(n, cfg.route) if cfg.route is not None else None
        self._route_stale = np.ones(n, dtype=bool)  # goal or tile changed since the last plan
        self._obs_calls = 0
        self._depth = None
        cfg.rewards.validate(NAV_REWARD_TERMS)
        if not 0.0 <= cfg.landing_goal_x < 1.0:
            raise ValueError(f"landing_goal_x must be in [0, 1) m (the landing is 2 m long), got {cfg.landing_goal_x}")
        if not (0.0 <= cfg.halt_fraction <= 1.0 and 0.0 < cfg.halt_after_s < 60.0):
            raise ValueError(f"halt_fraction must be in [0, 1] and halt_after_s in (0, 60) s, got "
                             f"{cfg.halt_fraction}, {cfg.halt_after_s}")
        if cfg.levels not in LEVEL_SAMPLING:
            raise ValueError(f"levels must be one of {LEVEL_SAMPLING}, not {cfg.levels!r}")
        if (cfg.env.gait_period, cfg.env.policy_dt) != (contract.gait_period_s, contract.dt):
            raise ValueError(f"the env's gait period and step ({cfg.env.gait_period}, {cfg.env.policy_dt}) s must be "
                             f"the contract's ({contract.gait_period_s}, {contract.dt}) s: the student's clock is the teacher's")
        env_cfg = replace(cfg.env, rewards=cfg.rewards, amp=False, spawn_yaw=cfg.spawn_yaw)
        if cfg.levels == "uniform":
            env_cfg = replace(env_cfg, max_init_level=env_cfg.terrain.levels - 1)
        super().__init__(env_cfg)
        self.dwa = DWA(cfg.dwa)
        self.raycaster = DepthRaycaster(self.base_model, contract)
        self.cam_pos_b, self.cam_rot_b = _camera_in_base()
        self.depth_noise = DepthNoise(cfg.depth_noise)
        self.torch_gen = torch.Generator().manual_seed(cfg.env.seed)
        self._circles, self._circle_mask = self._tile_obstacles()
        self._depth = np.zeros((n, *self.raycaster.shape), dtype=np.float32)
        self._refresh_depth()
        self.obs = self._observations()

    # --- setup ------------------------------------------------------------------------------
    def _tile_obstacles(self) -> tuple[np.ndarray, np.ndarray]:
        """Obstacle circles per tile (levels, types, M, 3), padded, with a validity mask."""
        circles = self.terrain.scene.obstacle_circles()
        lv, ty = self.terrain.origins.shape[:2]
        t = self.terrain.cfg
        per_tile = [[[] for _ in range(ty)] for _ in range(lv)]
        for c in circles:
            li, ti = int(c[0] // t.tile_length), int(round(c[1] / t.tile_width))
            if 0 <= li < lv and 0 <= ti < ty:
                per_tile[li][ti].append(c)
        m = max(1, max(len(p) for row in per_tile for p in row))
        out, mask = np.zeros((lv, ty, m, 3)), np.zeros((lv, ty, m), dtype=bool)
        for li in range(lv):
            for ti in range(ty):
                k = len(per_tile[li][ti])
                if k:
                    out[li, ti, :k] = per_tile[li][ti]
                    mask[li, ti, :k] = True
        return out, mask

    # --- episodes ---------------------------------------------------------------------------
    def _reset_envs(self, ids: np.ndarray, initial: bool = False) -> None:
        super()._reset_envs(ids, initial)
        if len(ids) == 0:
            return
        cfg, rng, k = self.nav, self.rng, len(ids)
        origin = self.terrain.origins[self.level[ids], self.tile_type[ids]]
        u = rng.uniform(0.0, 1.0, k)  # where along its range each goal lies
        ahead = cfg.goal_ahead[0] + u * (cfg.goal_ahead[1] - cfg.goal_ahead[0])
        goal_xy = origin + np.stack([ahead, rng.uniform(-cfg.goal_lateral, cfg.goal_lateral, k)], 1)
        landing = np.isin(np.asarray(self.cfg.terrain.types)[self.tile_type[ids]], LANDING_TYPES)
        if landing.any():
            on_landing = self.terrain.goals[self.level[ids], self.tile_type[ids]][landing, 0]
            goal_xy[landing, 0] = on_landing + (2.0 * u[landing] - 1.0) * cfg.landing_goal_x
        self.goal[ids] = np.concatenate([goal_xy, rng.uniform(-math.pi, math.pi, (k, 1))], 1)
        dist = np.linalg.norm(goal_xy - self.spawn_xy[ids], axis=1)
        budget = self.contract.default_time_budget(dist)
        lo, hi = cfg.extra_budget_s
        if hi > 0:  # drawn only then, so that without it the random stream is as before
            budget = budget + rng.uniform(lo, hi, k)
        self.budget_steps[ids] = np.round(budget / self.cfg.policy_dt).astype(np.int64)
        self.scan_bias[ids] = rng.uniform(-cfg.scan_bias_m, cfg.scan_bias_m, k)
        self.min_obstacle_distance[ids] = np.inf
        self.student_action[ids] = 0.0
        self.commands[ids] = 0.0
        self._route_stale[ids] = True
        self.halt_step[ids] = -1
        if cfg.halt_fraction > 0:  # drawn only then, so that without halts the random stream is as before
            first = round(cfg.halt_after_s / self.cfg.policy_dt)
            at = rng.integers(first, np.maximum(self.budget_steps[ids], first + 1))  # before the budget's last step
            self.halt_step[ids] = np.where(rng.uniform(0.0, 1.0, k) < cfg.halt_fraction, at, -1)

    def _resample_commands(self, ids: np.ndarray) -> None:
        """Commands come from the navigation guidance; the goal is what changes mid-episode, at a halt."""
        self.cmd_timer[ids] = np.inf
        self._halt(np.flatnonzero(self.episode_length_buf.numpy() == self.halt_step))

    def _halt(self, ids: np.ndarray) -> None:
        """The runtime's halt: the goal moves to the robot's pose, with a fresh budget for a goal that near."""
        if len(ids) == 0:
            return
        self.goal[ids] = np.stack([self.base_pos[ids, 0], self.base_pos[ids, 1], self.yaw[ids]], 1)
        fresh = round(float(self.contract.default_time_budget(0.0)) / self.cfg.policy_dt)
        self.budget_steps[ids] = self.episode_length_buf.numpy()[ids] + fresh
        self.halt_step[ids] = -1
        self._route_stale[ids] = True

    def _hold_heading(self) -> None:
        """No heading hold: the guidance closes the loop on the goal itself."""

    def episode_limit(self) -> np.ndarray:
        return self.budget_steps

    def _advance_phase(self) -> None:
        """The contract's free-running gait clock: the student sees it, so the teacher's reference runs
        on it too (it does not rest while the guidance stops; at zero command the reference stands anyway)."""
        self.phase = self.contract.gait_phase(self.episode_length_buf.numpy())

    def time_left(self) -> np.ndarray:
        return (self.budget_steps - self.episode_length_buf.numpy()) * self.cfg.policy_dt

    def goal_distance(self) -> np.ndarray:
        return np.linalg.norm(self.goal[:, :2] - self.base_pos[:, :2], axis=1)

    def _terminations(self, fallen: np.ndarray) -> np.ndarray:
        d = self.terrain.scene.distance_to_obstacles(self.base_pos[:, 0], self.base_pos[:, 1])
        self.min_obstacle_distance = np.minimum(self.min_obstacle_distance, d)
        self.collided = d < self.nav.collision_margin_m
        return fallen | self.collided

    # --- stepping ---------------------------------------------------------------------------
    def _as_residual(self, actions: np.ndarray, origin: np.ndarray) -> np.ndarray:
        """Student actions are in contract space: the teacher env's residual origin is removed first."""
        self.student_action = actions.copy()
        return actions - (origin - self.default_q) / self.cfg.action_scale

    def _update_guidance(self) -> None:
        pose = np.stack([self.base_pos[:, 0], self.base_pos[:, 1], self.yaw], 1)
        if self.nav.navigation_guidance:
            # The dynamic window is centred on the last command, not on the measured body velocity: a
            # walking humanoid's forward and yaw rates swing by +-0.5 m/s and +-1 rad/s within a stride,
            # so a window on the measurement jumps from call to call, often with nothing admissible, and
            # the guidance chattered between a stop and full speed (0 -> 0.98 -> 0 m/s in 0.2 s). The
            # teacher tracks the command; the window bounds how fast the command may change.
            vel = self.commands[:, :2].copy()
            circles = self._circles[self.level, self.tile_type]
            mask = self._circle_mask[self.level, self.tile_type]
            aim = self.goal[:, :2]
            if self.router is not None:
                stale = np.flatnonzero(self._route_stale)
                if len(stale):
                    origin = self.terrain.origins[self.level[stale], self.tile_type[stale]]
                    self.router.plan(stale, origin, self.goal[stale, :2], circles[stale], mask[stale])
                    self._route_stale[stale] = False
                aim = self.router.carrots(pose[:, :2])
            v, w = self.dwa(torch.from_numpy(pose), torch.from_numpy(vel), torch.from_numpy(aim),
                            torch.from_numpy(circles), torch.from_numpy(mask))
            v, w = v.numpy(), w.numpy()
        else:  # ablation "w/o nav. guidance" (paper 4.1): the command is the robot's own current velocity
            v = np.clip(self.base_lin_vel[:, 0], 0.0, self.nav.dwa.v_max)
            w = np.clip(self.base_ang_vel[:, 2], -self.nav.dwa.omega_max, self.nav.dwa.omega_max)
        self.commands[:, 0], self.commands[:, 1] = v, w

    def _refresh_depth(self) -> None:
        cam_pos = self.base_pos + np.einsum("nij,j->ni", self.rot, self.cam_pos_b)
        cam_rot = self.rot @ self.cam_rot_b
        raw = torch.from_numpy(self.raycaster.render(cam_pos, cam_rot))
        noisy = self.depth_noise(raw, self.torch_gen)
        self._depth = depth_transform_torch(noisy, self.contract.depth).numpy()

    def _observations(self) -> TensorDict:
        if self._depth is None:  # during the base constructor
            return super()._observations()
        if self._obs_calls % self.nav.guidance_every == 0:
            self._update_guidance()
        if self._obs_calls % self.nav.depth_every == 0:
            self._refresh_depth()
        self._obs_calls += 1
        teacher_obs = super()._observations()
        n = self.num_envs
        heights = self.scan_grid.sample(self.terrain.scene.height_at, self.base_pos, self.yaw)
        heights = heights + self.scan_bias[:, None] + self.rng.normal(0.0, self.nav.scan_noise_m, heights.shape)
        scan = self.scan_grid.encode(self.base_pos[:, 2], heights)
        pose_cmd = pose_command(self.base_pos[:, :2], self.yaw, self.goal[:, :2], self.goal[:, 2])
        student = assemble(self.contract, pose_cmd=pose_cmd, base_ang_vel=self.base_ang_vel, projected_gravity=self.gravity,
                           joint_pos=self.q[:, :NUM_ACTIONS], joint_vel=self.qd[:, :NUM_ACTIONS],
                           last_action=self.student_action, time_left=self.time_left(),
                           walk_steps=self.episode_length_buf.numpy(), height_scan=scan,
                           depth=self._depth)
        policy = teacher_obs["policy"]
        extra = np.concatenate([pose_cmd, self.time_left()[:, None] * 0.1], 1).astype(np.float32)
        groups = {"policy": policy, "critic": torch.cat([policy, torch.from_numpy(extra)], 1),
                  "guidance": torch.from_numpy(self.commands[:, :2].astype(np.float32)),
                  **{k: torch.from_numpy(v) for k, v in student.items()}}
        if self.teacher is not None:
            with torch.inference_mode():
                residual = self.teacher(TensorDict({"policy": policy}, batch_size=[n])).numpy()
            groups["teacher_action"] = torch.from_numpy(self.full_actions(residual).astype(np.float32))
        return TensorDict(groups, batch_size=[n])

    def _episode_log(self, done_ids: np.ndarray) -> dict[str, float]:
        log = super()._episode_log(done_ids)
        if len(done_ids):
            reached = self.goal_distance()[done_ids] < 1.0
            log["Nav/success"] = float((reached & ~self._terminated[done_ids]).mean())
            log["Nav/collision"] = float(self.collided[done_ids].mean())
        return log

    def _update_curriculum(self, done_ids: np.ndarray) -> None:
        """Level up on success, down on failure (the terrain grid's geography curriculum), or a fresh
        uniform draw (``NavConfig.levels``)."""
        if len(done_ids) == 0:
            return
        if self.nav.levels == "uniform":
            self.level[done_ids] = self.rng.integers(0, self.cfg.terrain.levels, len(done_ids))
            return
        ok = (self.goal_distance()[done_ids] < 1.0) & ~self._terminated[done_ids]
        lvl = self.level[done_ids] + ok.astype(int) - (~ok).astype(int)
        self.level[done_ids] = np.clip(lvl, 0, self.cfg.terrain.levels - 1)
