"""``guidewalk-train eval``: an exported student on fixed scenes, scored the paper's way.

Scenes: the obstacle field (NSR, T, PO, trajectory smoothness), the detour (a wall across the line to
the goal: NSR, T, PO, beside the table) and the six terrains (TSR), each at a
fixed difficulty level and seed, ``envs`` robots per scene, deterministic policy (the TorchScript
file, loaded through the contract check). Joint acceleration is the mean over 400-step rollouts on
the terrains. Writes ``eval.json``, ``eval.md`` (the layout of the paper's Table 1, one row per
policy) and ``trajectories.png`` (32 robots from one start with random headings to one goal among
the same obstacles) into the output folder.

``--teacher CKPT`` scores the frozen composite teacher (DWA + locomotion teacher, privileged
observations) on the same scenes instead: the upper bound a distilled student can reach, and the
check to run before spending hours on distillation.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from tensordict import TensorDict
from tqdm import tqdm

from drivers import wire
from drivers.robot import NUM_POLICY_JOINTS, ROBOT
from policy.export import LoadedPolicy, load_policy
from sim_hw.mjcf import home_qpos
from training.composite_teacher import TeacherCheckpoint, load_teacher
from training.env import ARMS
from training.metrics import (EpisodeRecord, mean_joint_acceleration, navigation_metrics, outcomes,
                              terrain_success_rate, trajectory_smoothness)
from training.nav_env import KuavoNavEnv, NavConfig
from training.terrain import TERRAIN_TYPES, TerrainConfig

NAV_SCENES = ("obstacles", "detour")  # scored by navigation metrics; "detour" is the HIL acceptance case
SCENES = (*NAV_SCENES, *TERRAIN_TYPES)
PAPER_TABLE1 = {  # GuideWalk, paper Table 1
    "T": 15.51, "NSR": 99.0, "PO": 0.65, "flat": 100.0, "stairs_up": 96.8, "stairs_down": 98.5,
    "slope_up": 98.8, "slope_down": 96.9, "beam": 99.8}
JOINT_ACC_STEPS = 400
# Difficulty levels are those of the training curriculum (the teacher's TerrainConfig): level l of a
# scene has the terrain parameters of curriculum level l, difficulty l / (EVAL_LEVELS - 1).
EVAL_LEVELS = TerrainConfig().levels
# Obstacle fields and detours: EVAL_OBSTACLE_LAYOUTS layouts per level, seeded from a range training never draws
# from (training's obstacle seeds are small: obstacle_seed 0 + level * rows + row), the robots dealt
# round-robin over them.
EVAL_OBSTACLE_SEED = 1_000_000
EVAL_OBSTACLE_LAYOUTS = 4


def difficulty(level: int) -> float:
    """Difficulty in [0, 1] of evaluation ``level``; refuses a level the curriculum does not have."""
    if isinstance(level, bool) or not isinstance(level, int) or not 0 <= level < EVAL_LEVELS:
        raise ValueError(f"level must be an integer in [0, {EVAL_LEVELS - 1}] (the training curriculum's "
                         f"levels), got {level!r}")
    return level / (EVAL_LEVELS - 1)


def gain_blend_of(policy: LoadedPolicy) -> float:
    """The hold/policy gain blend the policy's contract gains correspond to (legs, where they differ)."""
    kp, lo, hi = np.asarray(policy.contract.kp), ROBOT.kp[:NUM_POLICY_JOINTS], ROBOT.hold_kp[:NUM_POLICY_JOINTS]
    legs = np.abs(hi - lo) > 1e-9
    return float(np.clip(np.mean((kp[legs] - lo[legs]) / (hi[legs] - lo[legs])), 0.0, 1.0))


def arms_active_of(policy: LoadedPolicy) -> bool:
    """Whether the env drives the arms for this policy: yes unless its contract holds them, as the
    runtime does (``PolicyContract.held_joints``). Only the arms can be held: training holds nothing else."""
    held, arms = set(policy.contract.held_joints), set(ROBOT.policy_joint_names[ARMS])
    if held - arms or (held and held != arms):
        raise ValueError(f"{policy.path}: held joints {sorted(held)} are not the arms, all of them: "
                         "no training environment holds those")
    return not held


Actor = Callable[[TensorDict], torch.Tensor]  # the env's observation groups -> contract-space actions


@dataclass(frozen=True)
class Subject:
    """What is evaluated: an exported student, or the composite teacher (``teacher`` set)."""

    act: Actor
    gain_blend: float
    teacher: TeacherCheckpoint | None = None
    provenance: dict | None = None
    arms_active: bool = False  # a student's: driven unless its contract holds them

    @classmethod
    def student(cls, path: Path) -> "Subject":
        policy = load_policy(path)
        return cls(lambda obs: policy(obs["proprio"], obs["height_scan"], obs["depth"]), gain_blend_of(policy),
                   provenance=policy.provenance, arms_active=arms_active_of(policy))

    @classmethod
    def composite_teacher(cls, path: Path) -> "Subject":
        ckpt = TeacherCheckpoint.read(path)
        return cls(lambda obs: obs["teacher_action"], ckpt.gain_blend, ckpt,
                   {"teacher": str(path), "teacher_iteration": ckpt.iteration, "preset": ckpt.preset})


def _scene_env(scene: str, envs: int, seed: int, level: int, subject: Subject, spawn_yaw: float = 0.5,
               same_start: bool = False, physics: str = "rollout") -> KuavoNavEnv:
    difficulty(level)
    rows = EVAL_OBSTACLE_LAYOUTS if scene in NAV_SCENES and not same_start else 1
    cfg = NavConfig(spawn_yaw=spawn_yaw, halt_fraction=0.0)  # the paper's metrics: every goal stays put
    residual = subject.teacher.residual_reference if subject.teacher else cfg.env.residual_reference
    arms = subject.teacher.arms_active if subject.teacher else subject.arms_active
    cfg.env = replace(cfg.env, num_envs=envs, seed=seed, gain_blend_start=subject.gain_blend, max_init_level=0,
                      terrain=TerrainConfig(types=(scene,) * rows, levels=EVAL_LEVELS,
                                            obstacle_seed=EVAL_OBSTACLE_SEED + seed),
                      residual_reference=residual, arms_active=arms,
                      physics=physics, dr=replace(cfg.env.dr, push_interval_s=1e9, variants=1))
    env = KuavoNavEnv(cfg)
    if subject.teacher is not None:
        env.teacher = load_teacher(subject.teacher, env)
    env.level[:] = level
    env.tile_type[:] = np.arange(envs) % rows
    if same_start:  # one start and one goal for everyone (the trajectory figure); headings stay random
        env.rng = np.random.default_rng(seed)
    ids = np.arange(envs)
    env._reset_envs(ids)
    if same_start:
        origin = env.terrain.origins[level, 0]
        env.spawn_xy[:] = origin
        for i in ids:
            yaw = env.rng.uniform(-math.pi, math.pi)
            env.state[i, env.layout.qpos] = home_qpos(ROBOT, tuple(origin), float(yaw), 0.01, env.standing_pose)
        env.goal[:] = (*(origin + np.array([6.0, 0.0])), 0.0)
    env._refresh_views(ids)
    env.obs = env._observations()
    return env


def rollout(act: Actor, env: KuavoNavEnv, steps: int | None = None) -> tuple[list[EpisodeRecord], np.ndarray]:
    """Run every env once (no resets counted: an env's episode ends at its first done); returns the
    episode records and the joint accelerations (T, N, 26) of the live envs (0 after their end)."""
    n = env.num_envs
    horizon = steps or int(env.budget_steps.max())
    xy, gd, od, fall, coll = (np.zeros((horizon, n, 2)), np.zeros((horizon, n)), np.full((horizon, n), np.inf),
                              np.zeros((horizon, n), bool), np.zeros((horizon, n), bool))
    qdd = np.zeros((horizon, n, 26))
    done = np.zeros(n, dtype=bool)
    ended_at = np.full(n, horizon)
    limit = env.budget_steps.copy()
    obs = env.get_observations()
    with torch.inference_mode():
        for t in range(horizon):
            action = act(obs)
            pre_xy, pre_goal = env.base_pos[:, :2].copy(), env.goal[:, :2].copy()
            obs, _, dones, extras = env.step(action)
            d = dones.numpy()
            terminated = d & ~extras["time_outs"].numpy()
            live = ~done
            # an env that ended this step was reset; record its last state from before the reset
            xy[t] = np.where(d[:, None], pre_xy, env.base_pos[:, :2])
            gd[t] = np.where(d, np.linalg.norm(pre_goal - pre_xy, axis=1), env.goal_distance())
            od[t] = env.terrain.scene.distance_to_obstacles(xy[t, :, 0], xy[t, :, 1])
            fall[t] = terminated & ~env.collided
            coll[t] = terminated & env.collided
            qdd[t] = np.where(live[:, None], env.qdd[:, :NUM_POLICY_JOINTS], 0.0)
            ended_at[live & d] = t + 1
            done |= d
            if done.all() and steps is None:
                horizon = t + 1
                break
    records = []
    for i in range(n):
        end = min(ended_at[i], horizon)
        records.append(EpisodeRecord(xy[:end, i], gd[:end, i], od[:end, i], fall[:end, i], coll[:end, i],
                                     env.cfg.policy_dt, float(limit[i] * env.cfg.policy_dt)))
    return records, qdd[:horizon]


def evaluate(policy_path: Path, envs: int = 64, seed: int = 0, level: int = 1, out: Path | None = None,
             name: str = "ours", teacher: bool = False, physics: str = "rollout") -> dict:
    """Score an exported student (or, with ``teacher``, the composite teacher of that checkpoint).

    ``physics="emulator"`` steps the scenes with the HIL emulator's drive physics (explicit 1 kHz PD):
    the sim-to-sim check before a ``guidewalk-run --sim`` run."""
    torch.set_num_threads(1)
    subject = Subject.composite_teacher(policy_path) if teacher else Subject.student(policy_path)
    result: dict = {"policy": str(policy_path), "name": name, "envs": envs, "seed": seed, "level": level,
                    "difficulty": difficulty(level), "physics": physics,
                    "subject": "composite teacher" if teacher else "student", "provenance": subject.provenance}
    accs = []
    for scene in tqdm(SCENES, desc=f"eval[{name}]", unit="scene"):
        env = _scene_env(scene, envs, seed, level, subject, physics=physics)
        records, qdd = rollout(subject.act, env)
        result.setdefault("outcomes", {})[scene] = outcomes(records)
        if scene == "obstacles":
            result.update(navigation_metrics(records))
            result["smoothness"] = float(np.mean([trajectory_smoothness(r.xy) for r in records]))
        elif scene == "detour":
            result["detour"] = navigation_metrics(records)
        else:
            result[scene] = terrain_success_rate(records)
            env_acc = _scene_env(scene, envs, seed + 1, level, subject, physics=physics)
            _, qdd = rollout(subject.act, env_acc, steps=JOINT_ACC_STEPS)
            accs.append(mean_joint_acceleration(qdd))
            env_acc.close()
        env.close()
    result["joint_acc"] = float(np.mean(accs))
    result["trajectories"] = trajectory_figure(subject, seed, level, out, physics=physics) if out else None
    if out:
        out.mkdir(parents=True, exist_ok=True)
        (out / "eval.json").write_text(json.dumps(wire.json_safe(result), indent=1))  # NaN (no success) -> null
        scope = (f"Level {level} of {EVAL_LEVELS} (difficulty {difficulty(level):.2f}), {envs} robots per scene, "
                 f"seed {seed}, {physics} physics.\n\n")
        (out / "eval.md").write_text(scope + table([result]) + "\n" + outcome_table(result))
    return result


def trajectory_figure(subject: Subject, seed: int, level: int, out: Path, robots: int = 32,
                      physics: str = "rollout") -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle

    env = _scene_env("obstacles", robots, seed, level, subject, same_start=True, physics=physics)
    goal, start = env.goal[0].copy(), env.spawn_xy[0].copy()  # before the rollout's resets redraw them
    records, _ = rollout(subject.act, env)
    fig, ax = plt.subplots(figsize=(7, 5))
    for x, y, r in env.terrain.scene.obstacle_circles():
        ax.add_patch(Circle((x, y), r, color="0.5", alpha=0.7))
    for rec in records:
        ok = navigation_metrics([rec])["NSR"] > 0
        ax.plot(rec.xy[:, 0], rec.xy[:, 1], color="tab:blue" if ok else "tab:red", lw=1, alpha=0.8)
    ax.add_patch(Circle((goal[0], goal[1]), 1.0, fill=False, color="tab:green", ls="--"))
    ax.plot(*start, "ko")
    span = np.concatenate([np.stack([start, goal[:2]]), *(r.xy for r in records)])
    ax.set_xlim(span[:, 0].min() - 1.0, span[:, 0].max() + 1.0)  # this tile, not the whole grid
    ax.set_ylim(span[:, 1].min() - 1.0, span[:, 1].max() + 1.0)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(f"{robots} robots, random initial headings (blue: reached, red: failed)")
    path = out / "trajectories.png"
    out.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)
    env.close()
    return str(path)


def outcome_table(result: dict) -> str:
    """Markdown: per scene, how the episodes ended first (%) and the mean best progress to the goal (%)."""
    keys = ("arrived", "fell", "collided", "timed_out", "progress")
    lines = ["| scene | " + " | ".join(keys) + " |", "|" + "---|" * (len(keys) + 1)]
    for scene, o in result.get("outcomes", {}).items():
        lines.append(f"| {scene} | " + " | ".join(f"{o[k]:.1f}" for k in keys) + " |")
    return "\n".join(lines) + "\n"


TABLE_KEYS = ("T", "NSR", "PO", *TERRAIN_TYPES)


def read_result(path: Path) -> dict:
    """One ``eval.json``, checked for the Table-1 figures (a run cut short has none of them)."""
    try:
        result = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"{path}: not a readable eval.json ({e})") from None
    missing = [k for k in TABLE_KEYS if not isinstance(result, dict) or k not in result]
    if missing:
        raise ValueError(f"{path}: no {', '.join(missing)}: not a finished guidewalk-train eval")
    return result


def write_table(rows: list[tuple[str, Path]], out: Path) -> str:
    """Table 1 with one row per (name, eval.json), in that order, then the paper's: ``out`` (markdown) and
    ``out`` with .json (the rows' figures and where they came from)."""
    results = [read_result(path) | {"name": name, "source": str(path)} for name, path in rows]
    levels = sorted({(r.get("level"), r.get("envs")) for r in results}, key=str)
    scope = "; ".join(f"level {lv}, {n} robots per scene" for lv, n in levels)
    md = f"Rows from {len(results)} evaluations ({scope}).\n\n" + table(results)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(md)
    out.with_suffix(".json").write_text(json.dumps(wire.json_safe(
        [{k: r.get(k) for k in ("name", "source", "level", "envs", "seed", *TABLE_KEYS)} for r in results]), indent=1))
    return md


def table(results: list[dict], with_paper: bool = True) -> str:
    """Markdown in the layout of the paper's Table 1 (T, NSR, PO on obstacles; TSR per terrain)."""
    cols = TABLE_KEYS
    head = "| Method | T (s) | NSR (%) | PO (m) | " + " | ".join(f"{c} TSR (%)" for c in TERRAIN_TYPES) + " |"
    lines = [head, "|" + "---|" * (len(cols) + 1)]
    rows = [(r["name"], r) for r in results] + ([("GuideWalk (paper)", PAPER_TABLE1)] if with_paper else [])
    for name, r in rows:
        cells = []
        for c in cols:
            v = r.get(c, float("nan"))
            cells.append("--" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.2f}" if c in ("T", "PO") else f"{v:.1f}")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
