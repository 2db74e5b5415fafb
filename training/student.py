"""The student pipeline: composite teacher -> Stage 1 (DAgger) -> Stage 2 (PPO + BC) -> exported student.

Presets: ``smoke`` (seconds, for CI), ``cpu`` (sized for 2 cores), ``paper`` (the paper's PPO table:
2048 envs x 24 steps, minibatch 6 x 2048, 5 epochs, lr 1e-3, entropy 0.005, KL 0.01, lambda 0.2).
The paper's ablations (section 4.1) are flags:
- ``no_nav_guidance``: no Stage 1; the Stage 2 command is the robot's own current velocity;
- ``no_loco_teacher``: no Stage 1 and no BC term (RL objective only);
- ``no_stage1``: Stage 2 from a fresh student;
- ``no_stage2``: Stage 1 only.
Every stage checkpoints atomically into the run folder and resumes from it.
"""
from __future__ import annotations

import copy
import json
import subprocess
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import torch
from tqdm import tqdm

from drivers.robot import ROBOT
from policy.contract import DEFAULT_CONTRACT, PolicyContract
from policy.export import export_policy
from policy.networks import HIDDEN, StudentNet
from training.composite_teacher import TeacherCheckpoint, load_teacher
from training.distill import DAgger, DAggerConfig, run_dagger
from training.distributed import DataParallelRunner, check_in_sync, init
from training.env import ARMS
from training.nav_env import KuavoNavEnv, NavConfig
from training.physics_backend import PHYSICS
from training.route import RouteConfig
from training.teacher import atomic_save, trained_modules
from training.terrain import TERRAIN_TYPES, TerrainConfig
from training.update_threads import LoadAwareUpdateThreads

ABLATIONS = ("no_nav_guidance", "no_loco_teacher", "no_stage1", "no_stage2")

PRESETS: dict[str, dict] = {
    "smoke": {"envs": 8, "levels": 1, "obstacle_rows": 1, "detour_rows": 1, "dagger": DAggerConfig(rounds=2, steps_per_round=6, batch_size=32, buffer_capacity=512, updates_per_round=2,
                                         teacher_rounds=1),
              "ppo_iterations": 2, "steps": 6, "epochs": 1, "minibatches": 2, "lr": 1e-3, "critic_warmup": 1},
    # cpu: a tenth of the paper's learning rate and 20 critic-only updates first (see training.finetune.PPOBC)
    "cpu": {"envs": 128, "levels": 3, "obstacle_rows": 3, "detour_rows": 2, "dagger": DAggerConfig(rounds=300, steps_per_round=24),
            "ppo_iterations": 1000, "steps": 24, "epochs": 4, "minibatches": 4, "lr": 1e-4, "critic_warmup": 20,
            "extra_budget_s": (0.0, 16.0)},
    "paper": {"envs": 2048, "levels": 10, "obstacle_rows": 3, "detour_rows": 2, "dagger": DAggerConfig(rounds=1000, steps_per_round=24, buffer_capacity=1_000_000,
                                                                 batch_size=12288, updates_per_round=20),
              "ppo_iterations": 5000, "steps": 24, "epochs": 5, "minibatches": 4, "lr": 1e-3, "critic_warmup": 0,
              "physics": "warp"},  # a GPU's work (MuJoCo Warp), as the paper teacher's
}


@dataclass
class StudentRun:
    teacher: Path
    preset: str = "cpu"
    out: Path = Path("runs/student")
    ablation: str | None = None
    seed: int = 0
    nthread: int = 2
    route: bool = False  # DWA aimed down a shortest path round walls (training.route)
    levels: str = "curriculum"  # each episode's difficulty level (NavConfig.levels)
    physics: str | None = None  # the envs' backend (training.physics_backend.PHYSICS; None: the preset's)

    def __post_init__(self) -> None:
        if self.preset not in PRESETS:
            raise ValueError(f"unknown preset {self.preset!r}; choose from {sorted(PRESETS)}")
        if self.ablation is not None and self.ablation not in ABLATIONS:
            raise ValueError(f"unknown ablation {self.ablation!r}; choose from {ABLATIONS}")
        self.physics = self.physics or PRESETS[self.preset].get("physics", "rollout")
        if self.physics not in PHYSICS:
            raise ValueError(f"unknown physics {self.physics!r}; choose from {PHYSICS}")

    @property
    def stage1(self) -> bool:
        return self.ablation not in ("no_nav_guidance", "no_loco_teacher", "no_stage1")

    @property
    def stage2(self) -> bool:
        return self.ablation != "no_stage2"


def nav_config(preset: str, teacher: TeacherCheckpoint, seed: int = 0, nthread: int = 2,
               navigation_guidance: bool = True, num_envs: int | None = None, route: bool = False,
               levels: str = "curriculum", physics: str | None = None) -> NavConfig:
    """The preset's navigation env. Obstacle fields take ``obstacle_rows`` rows of the terrain grid and
    walls across the line to the goal ``detour_rows``, each a different layout at every level: a student
    that saw one layout per level learnt those layouts."""
    p = PRESETS[preset]
    types = ("obstacles",) * p["obstacle_rows"] + ("detour",) * p["detour_rows"] + TERRAIN_TYPES
    cfg = NavConfig(navigation_guidance=navigation_guidance, route=RouteConfig() if route else None, levels=levels,
                    extra_budget_s=p.get("extra_budget_s", (0.0, 0.0)))
    cfg.env = replace(cfg.env, num_envs=num_envs or p["envs"], seed=seed, nthread=nthread,
                      physics=physics or p.get("physics", "rollout"),
                      residual_reference=teacher.residual_reference, gain_blend_start=teacher.gain_blend,
                      arms_active=teacher.arms_active, terrain=TerrainConfig(types=types, levels=p["levels"]))
    return cfg


def make_env(teacher_ckpt: TeacherCheckpoint, cfg: NavConfig) -> KuavoNavEnv:
    """The navigation env with the composite teacher attached (its labels are ``teacher_action``)."""
    env = KuavoNavEnv(cfg)
    env.teacher = load_teacher(teacher_ckpt, env)
    env.obs = env._observations()
    return env


def stage2_config(preset: str, bc_coef: float) -> dict:
    p = PRESETS[preset]
    return {
        "num_steps_per_env": p["steps"], "save_interval": 10 ** 9,
        "obs_groups": {"actor": ["proprio"], "critic": ["critic"]},
        "algorithm": {"class_name": "training.finetune:PPOBC", "bc_coef": bc_coef, "critic_warmup_updates": p["critic_warmup"],
                      "num_learning_epochs": p["epochs"], "num_mini_batches": p["minibatches"], "clip_param": 0.2,
                      "gamma": 0.99, "lam": 0.95, "value_loss_coef": 1.0, "entropy_coef": 0.005, "learning_rate": p["lr"],
                      "max_grad_norm": 1.0, "schedule": "adaptive", "desired_kl": 0.01},
        "actor": {"class_name": "training.finetune:StudentActor", "hidden_dims": list(HIDDEN), "activation": "elu",
                  "obs_normalization": False,
                  "distribution_cfg": {"class_name": "GaussianDistribution", "init_std": 0.1, "std_type": "log"}},
        "critic": {"class_name": "MLPModel", "hidden_dims": list(HIDDEN), "activation": "elu", "obs_normalization": True},
        "logger": "tensorboard", "check_for_nan": True,
    }


def student_contract(teacher: TeacherCheckpoint) -> PolicyContract:
    """The contract a student distilled from ``teacher`` is exported with: the gains its env ran at, and
    the arms held when the teacher held them (training applied the default pose, never their outputs)."""
    held = () if teacher.arms_active else ROBOT.policy_joint_names[ARMS]
    return DEFAULT_CONTRACT.with_gains(*teacher.gains()).with_held_joints(held)


def _git_commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def train_student(run: StudentRun, dagger_rounds: int | None = None, ppo_iterations: int | None = None,
                  torch_threads: int = 1, update_threads: int | None = None) -> Path:
    """Run the stages the ablation keeps, then export; returns the exported TorchScript path.

    ``torch_threads``: while collecting; ``update_threads``: the most an update (a DAgger round's fit,
    a PPO + BC update) may use (None: this process's CPUs), as many as other processes leave free.

    Under ``torchrun`` both stages are data-parallel (``training.distributed``): each rank its own
    environments and seed (DAgger: its own reservoir), the gradients averaged; rank 0 alone writes."""
    torch.set_num_threads(torch_threads)
    ranks = init("cpu")
    torch.manual_seed(run.seed)  # the same initial student everywhere (and rank 0's is broadcast)
    run.out.mkdir(parents=True, exist_ok=True)
    p = PRESETS[run.preset]
    teacher = TeacherCheckpoint.read(run.teacher)
    cfg = nav_config(run.preset, teacher, ranks.seed(run.seed), run.nthread,
                     navigation_guidance=run.ablation != "no_nav_guidance", route=run.route, levels=run.levels,
                     physics=run.physics)
    env = make_env(teacher, cfg)
    student = StudentNet()
    timings: dict[str, float] = {}
    provenance: dict = {"teacher": str(run.teacher), "teacher_iteration": teacher.iteration, "preset": run.preset,
                        "ablation": run.ablation, "seed": run.seed, "route": run.route, "levels": run.levels,
                        "physics": run.physics, "commit": _git_commit()}
    t0 = time.time()
    if run.stage1:
        dcfg = replace(p["dagger"], seed=ranks.seed(run.seed))
        dagger = DAgger(env, student, dcfg)
        LoadAwareUpdateThreads(update_threads, torch_threads).install(dagger, "_fit")
        ckpt = run.out / "stage1.pt"
        if ckpt.exists():
            dagger.load_state_dict(torch.load(ckpt, map_location="cpu", weights_only=False))
        run_dagger(dagger, run.out, dagger_rounds or dcfg.rounds)
        timings["dagger_minibatch_s"] = sum(dagger.update_times) / max(1, len(dagger.update_times))
        provenance["stage1_rounds"] = dagger.round_index
    if run.stage2:
        bc = 0.0 if run.ablation == "no_loco_teacher" else 0.2
        runner = DataParallelRunner(env, copy.deepcopy(stage2_config(run.preset, bc)),
                                    log_dir=str(run.out / "tb") if ranks.is_main else None, device="cpu")
        LoadAwareUpdateThreads(update_threads, torch_threads).install(runner.alg)
        ckpt = run.out / "stage2.pt"
        if ckpt.exists():
            runner.load(str(ckpt))
        elif run.stage1:
            runner.alg.actor.load_student(student)
        total = ppo_iterations or p["ppo_iterations"]
        bar = tqdm(total=total, initial=min(runner.current_learning_iteration, total), desc="stage2[ppo+bc]", unit="it",
                   disable=not ranks.is_main)
        while runner.current_learning_iteration < total:
            n = min(10, total - runner.current_learning_iteration)
            runner.learn(n)
            runner.current_learning_iteration += 1
            bar.update(n)
            check_in_sync(trained_modules(runner))
            if ranks.is_main:
                atomic_save(runner, ckpt, {})
        bar.close()
        alg = runner.alg
        per_update = sum(alg.update_times) / max(1, len(alg.update_times))
        timings["ppo_bc_minibatch_s"] = per_update / (alg.num_learning_epochs * alg.num_mini_batches)
        provenance["stage2_iterations"] = runner.current_learning_iteration
        student = runner.alg.actor.student_net()
    env.close()
    provenance["wall_s"] = time.time() - t0
    provenance["update_time_s"] = timings  # per gradient step (one minibatch), the paper's 0.08 s vs 0.24 s
    if not ranks.is_main:
        return run.out / "student.pt"  # rank 0's, once it has written it
    path = export_policy(student, run.out / "student.pt", student_contract(teacher), provenance=provenance)
    (run.out / "provenance.json").write_text(json.dumps(provenance, indent=1))
    (run.out / "config.json").write_text(json.dumps({"run": {k: str(v) for k, v in asdict(run).items()},
                                                     "nav": asdict(cfg)}, indent=1, default=str))
    return path
