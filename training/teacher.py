"""Locomotion-teacher training: presets, the rsl_rl runner around ``KuavoLocoEnv``, atomic checkpoints.

Presets: ``smoke`` (seconds, for tests), ``cpu`` (sized for 2 cores), ``paper`` (the paper's PPO
table: 2048 envs, 24 steps per env, 4 minibatches, 5 epochs, [512, 256, 128], lr 1e-3,
entropy 0.005, desired KL 0.01). Training runs in chunks; after each chunk the checkpoint is
written to a temporary file and renamed, so an interrupted run never leaves a torn file, and
``--resume`` continues from ``latest.pt`` with the learning iteration restored.
"""
from __future__ import annotations

import copy
import json
import math
import os
import time
from dataclasses import asdict, replace
from pathlib import Path

import torch
from rsl_rl.runners import OnPolicyRunner
from tqdm import tqdm

from training.distributed import DataParallelRunner, check_in_sync, init
from training.env import ARMS, CommandConfig, EnvConfig, KuavoLocoEnv
from training.rewards import RewardConfig
from training.terrain import TerrainConfig
from training.update_threads import LoadAwareUpdateThreads

# The recipe: every setting the cpu teacher needed, each answering a measured failure (the terrain shares,
# straight commands, pyramids, the progress curriculum, heading hold, hills, arms, the gain curriculum
# counted on flat tiles): docs/training_recipe.md. The presets differ only in scale.
RECIPE = dict(amp=True, residual_reference=True, rewards=RewardConfig(tracking_sigma=0.1),
              type_weights=(1.0, 2.0, 2.0, 1.0, 1.5, 1.5),
              commands=CommandConfig(straight_fraction=0.4, heading_gain=0.5), level_rule="progress",
              arms_active=True, gain_blend_terrain="flat", gain_blend_window=64)

PRESETS: dict[str, dict] = {
    "smoke": {
        "env": dict(num_envs=16, episode_s=2.0, terrain=TerrainConfig(levels=2), amp=True, residual_reference=True),
        "dr_variants": 2, "steps": 8, "hidden": [64, 64], "epochs": 1, "minibatches": 2, "iterations": 2,
    },
    "cpu": {
        "env": dict(num_envs=512, episode_s=20.0, terrain=TerrainConfig(levels=5, pyramid_stairs=True, hills=True),
                    **RECIPE),
        # KL target doubled: at std ~0.2 over 26 actions the paper's 0.01 held the adaptive learning
        # rate at its 1e-5 floor for most of the first 480 iterations
        "desired_kl": 0.02, "dr_variants": 16, "steps": 24, "hidden": [256, 128, 128], "epochs": 4, "minibatches": 4, "iterations": 3000,
    },
    "paper": {  # the paper's scale (its 4096 environments, 10 levels, network and PPO epochs) on the same recipe
        "env": dict(num_envs=4096, episode_s=20.0, terrain=TerrainConfig(levels=10, pyramid_stairs=True, hills=True),
                    **RECIPE),
        "dr_variants": 64, "steps": 24, "hidden": [512, 256, 128], "epochs": 5, "minibatches": 4, "iterations": 20000,
        "physics": "warp",  # 4096 worlds are a GPU's work (MuJoCo Warp); --physics rollout overrides it
    },
}


def preset_physics(preset: str, physics: str | None = None) -> str:
    """``physics`` when given, else the preset's backend (``paper``: MuJoCo Warp; the others rollout)."""
    return physics or PRESETS[preset].get("physics", "rollout")


def env_config(preset: str, seed: int = 0, nthread: int = 2, physics: str | None = None) -> EnvConfig:
    """The preset's env on the ``physics`` backend (``training.physics_backend.PHYSICS``; None: the preset's)."""
    p = PRESETS[preset]
    cfg = EnvConfig(seed=seed, nthread=nthread, physics=preset_physics(preset, physics), **p["env"])
    cfg.dr = replace(cfg.dr, variants=p["dr_variants"])
    return cfg


def train_config(preset: str, amp: bool = True, amp_data: str | None = None) -> dict:
    p = PRESETS[preset]
    dist = {"class_name": "GaussianDistribution", "init_std": 0.2, "std_type": "log"}
    algorithm = {
        "class_name": "training.amp:AMPPPO" if amp else "PPO", "num_learning_epochs": p["epochs"], "num_mini_batches": p["minibatches"],
        "clip_param": 0.2, "gamma": 0.99, "lam": 0.95, "value_loss_coef": 1.0, "entropy_coef": 0.005,
        "learning_rate": 1e-3, "max_grad_norm": 1.0, "schedule": "adaptive", "desired_kl": p.get("desired_kl", 0.01),
        "symmetry_cfg": {"data_augmentation_func": "training.env:mirror_augmentation",
                         "use_data_augmentation": False, "use_mirror_loss": True, "mirror_loss_coeff": 0.5},
    }
    if amp:
        from training.amp import default_amp_cfg

        algorithm["amp_cfg"] = default_amp_cfg(amp_data)
        # the task reward is dt-scaled (<~0.3 per step); a style coef of 0.3 keeps the two comparable
        algorithm["amp_cfg"]["style_reward_coef"] = 0.3
    return {
        "num_steps_per_env": p["steps"], "save_interval": 10 ** 9, "obs_groups": {"actor": ["policy"], "critic": ["policy"]},
        "algorithm": algorithm,
        "actor": {"class_name": "MLPModel", "hidden_dims": p["hidden"], "activation": "elu", "obs_normalization": True,
                  "distribution_cfg": dist},
        "critic": {"class_name": "MLPModel", "hidden_dims": p["hidden"], "activation": "elu", "obs_normalization": True},
        "logger": "tensorboard", "check_for_nan": True,
    }


def activate_arms(runner: OnPolicyRunner, arm_std: float = 0.2) -> None:
    """Hand the arms to a teacher trained with them held: its arm outputs start at zero (the arms follow
    the reference swing) with the initial exploration noise, and its normalisers stop dividing by zero.

    While the arms were held their outputs were ignored, so PPO's entropy bonus grew their std to ~e^20
    and the held arms' last actions had a variance of zero; either would throw the robot on the first step.
    """
    actor = runner.alg.actor
    last = actor.mlp[-1]
    with torch.no_grad():
        last.weight[ARMS] = 0.0
        last.bias[ARMS] = 0.0
        actor.distribution.log_std_param[ARMS] = math.log(arm_std)
        for model in (actor, runner.alg.critic):
            norm = getattr(model, "obs_normalizer", None)
            if norm is None or not hasattr(norm, "_std"):
                continue
            dead = norm._std < 1e-6  # constant entries: the held arms' last actions (and true constants)
            norm._mean[dead] = 0.0
            norm._var[dead] = arm_std ** 2
            norm._std[dead] = arm_std


def _weights(env: KuavoLocoEnv) -> list[float] | None:
    return None if env.cfg.type_weights is None else [float(w) for w in env.cfg.type_weights]


def trained_modules(runner: OnPolicyRunner) -> dict[str, torch.nn.Module]:
    """What an update changes (the ranks must agree on all of it)."""
    modules = {"actor": runner.alg.actor, "critic": runner.alg.critic}
    if hasattr(runner.alg, "discriminator"):
        modules["discriminator"] = runner.alg.discriminator
    return modules


def atomic_save(runner: OnPolicyRunner, path: Path, infos: dict) -> None:
    tmp = path.with_suffix(".tmp")
    runner.save(str(tmp), infos)
    os.replace(tmp, path)


def train_teacher(preset: str, out: Path, iterations: int | None = None, resume: bool = False, seed: int = 0,
                  nthread: int = 2, torch_threads: int = 1, chunk: int = 10, amp: bool = True,
                  physics: str | None = None, update_threads: int | None = None) -> Path:
    """Train (or continue) the locomotion teacher; returns the checkpoint path.

    ``torch_threads``: while collecting; ``update_threads``: the most the update may use (None: the
    CPUs this process may run on), as many as other processes leave free (``training.update_threads``).

    Under ``torchrun`` every rank runs its own environments (its own seed) and the updates are
    data-parallel (``training.distributed``); rank 0 alone writes the checkpoint and the logs, and a
    checkpoint resumes at any world size (a rank whose robots' levels were not saved draws them anew).
    ``physics``: the backend the envs step on (None: the preset's; "rollout", or "warp" for MuJoCo Warp: the same model, contacts
    and solver settings, so a checkpoint of one can be resumed or evaluated on the other; how closely the
    two agree is measured in tests/training/test_warp_backend.py)."""
    torch.set_num_threads(torch_threads)
    ranks = init("cpu")
    out.mkdir(parents=True, exist_ok=True)
    ecfg = env_config(preset, ranks.seed(seed), nthread, physics)
    ecfg.amp = amp
    env = KuavoLocoEnv(ecfg)
    cfg = train_config(preset, amp)
    runner = DataParallelRunner(env, copy.deepcopy(cfg), log_dir=str(out / "tb") if ranks.is_main else None, device="cpu")
    threads = LoadAwareUpdateThreads(update_threads, torch_threads).install(runner.alg)
    ckpt = out / "latest.pt"
    if not (resume and ckpt.exists()):
        # start from "do nothing": zero mean actions hold the default pose (stable at the curriculum's
        # initial hold gains), so early episodes teach balance instead of recovering from random offsets
        last = runner.alg.actor.mlp[-1]
        with torch.no_grad():
            last.weight.mul_(0.01)
            last.bias.zero_()
    if resume and ckpt.exists():
        infos = runner.load(str(ckpt)) or {}  # restores the next learning iteration to run
        env.vx_max, env.wz_max = infos.get("vx_max", env.vx_max), infos.get("wz_max", env.wz_max)
        env.set_gain_blend(infos.get("gain_blend", env.gain_blend))
        if ecfg.arms_active and not infos.get("arms_active", False):
            activate_arms(runner)
        if len(infos.get("levels", [])) == env.num_envs:
            env.level[:] = infos["levels"]
            # a robot's level belongs to its terrain type; a checkpoint from before types were saved, or
            # from other type weights, keeps the freshly drawn types (the curriculum re-levels within episodes)
            types = infos.get("tile_types")
            if types is not None and len(types) == env.num_envs and infos.get("type_weights") == _weights(env):
                env.tile_type[:] = types
    total = iterations if iterations is not None else PRESETS[preset]["iterations"]
    start = runner.current_learning_iteration
    if ranks.is_main:
        (out / "config.json").write_text(json.dumps({"preset": preset, "seed": seed, "world_size": ranks.world_size,
                                                     "env": asdict(env.cfg), "train": {k: v for k, v in cfg.items()}},
                                                    indent=1, default=str))
    bar = tqdm(total=total, initial=min(start, total), desc=f"teacher[{preset}]", unit="it", disable=not ranks.is_main)
    t0 = time.time()
    while runner.current_learning_iteration < total:
        n = min(chunk, total - runner.current_learning_iteration)
        runner.learn(n, init_at_random_ep_len=runner.current_learning_iteration == 0)
        runner.current_learning_iteration += 1
        bar.update(n)
        bar.set_postfix_str(f"vx_max {env.vx_max:.2f} level {env.level.mean():.2f} gains {env.gain_blend:.2f} "
                            f"update threads {threads.history[-1]}")
        check_in_sync(trained_modules(runner))
        if not ranks.is_main:
            continue
        atomic_save(runner, ckpt, {"preset": preset, "seed": seed, "vx_max": env.vx_max, "wz_max": env.wz_max,
                                   "levels": env.level.tolist(), "tile_types": env.tile_type.tolist(),
                                   "type_weights": _weights(env), "gain_blend": env.gain_blend, "wall_s": time.time() - t0,
                                   "residual_reference": env.cfg.residual_reference,
                                   "arms_active": env.cfg.arms_active})
    bar.close()
    env.close()
    return ckpt
