"""Training throughput on this machine, in one run:
- raw physics of the chosen backend (``--physics rollout``: mujoco.rollout, 2 threads; ``--physics warp``:
  MuJoCo Warp on the device it finds, a CUDA GPU or Warp's CPU device): physics steps/s and policy
  steps/s, from a standing robot (the cheapest contacts) and from the env's live states (walking,
  falling, resets);
- the teacher env's full env-steps/s (observations, rewards, resets and PPO actor inference), as a
  ratio to the live-state raw policy-step figure (goal >= 0.5);
- the iteration split of the cpu preset's PPO(+AMP) iteration: physics, the env's own logic,
  actor inference and rollout storage, and the update (seconds per iteration and shares); the update
  also with rsl_rl's own mirror loss (the baseline, same run) and at the threads the measured load
  leaves free (``training.update_threads``);
- the student (navigation) env with ray-cast noisy depth, DWA at 10 Hz, composite-teacher labels and
  student inference: env-steps/s; and the time per policy update of DAgger (one minibatch) and of
  PPO + BC (one minibatch), the pair the paper reports as 0.08 s vs 0.24 s.
Run: python bench/train_throughput.py [--envs 512] [--student-envs 128] [--physics warp] [--quick]
(Warp compiles its kernels on the first step of a model, ~1 min on a CPU, then reads them from its cache;
that step is outside every timing.)
"""
from __future__ import annotations

import sys as _sys
from pathlib import Path as _Path

_sys.path[0] = str(_Path(__file__).resolve().parents[1])  # bench/perception.py would shadow the package

import argparse
import copy
import json
import math
import time

import numpy as np
import torch
from rsl_rl.extensions import Symmetry
from rsl_rl.runners import OnPolicyRunner

from training.env import KuavoLocoEnv
from training.physics_backend import TRAINING_PHYSICS
from training.student import PRESETS as STUDENT_PRESETS
from training.teacher import PRESETS, env_config, train_config
from training.update_threads import LoadAwareUpdateThreads


_TEACHER = _Path(__file__).resolve().parents[1] / "training" / "checkpoints" / "teacher_cpu" / "latest.pt"


class StepTimer:
    """Wraps a backend's ``step`` on the instance and adds up its wall time: the physics share of an env step."""

    def __init__(self, backend) -> None:
        self.seconds = 0.0
        self._step = backend.step
        backend.step = self

    def __call__(self, state: np.ndarray, control: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        t0 = time.perf_counter()
        out = self._step(state, control)
        self.seconds += time.perf_counter() - t0
        return out


def backend_device(env: KuavoLocoEnv) -> str:
    """Where the physics runs, in words: the Warp device, or the CPU threads of mujoco.rollout."""
    device = getattr(env.backend, "device", None)
    return f"Warp device {device}" if device is not None else f"CPU, {env.cfg.nthread} mujoco.rollout threads"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--envs", type=int, default=PRESETS["cpu"]["env"]["num_envs"])
    p.add_argument("--steps", type=int, default=40)
    p.add_argument("--student-envs", type=int, default=STUDENT_PRESETS["cpu"]["envs"])
    p.add_argument("--physics", choices=TRAINING_PHYSICS, default="rollout", help="the physics backend to time")
    p.add_argument("--quick", action="store_true", help="16 robots for 3 steps: the code path in seconds")
    args = p.parse_args()
    if args.quick:
        args.envs, args.steps, args.student_envs = 16, 3, 8
    if args.physics == "warp":
        from training.physics_warp import WarpUnavailable, import_mujoco_warp

        try:
            import_mujoco_warp()
        except WarpUnavailable as e:
            p.error(str(e))
    torch.set_num_threads(1)
    cfg = env_config("cpu", physics=args.physics)
    cfg.num_envs = args.envs
    env = KuavoLocoEnv(cfg)
    be, n = env.backend, env.num_envs
    device = backend_device(env)
    control = np.repeat(env.targets[:, None, :], cfg.decimation, axis=1)
    state = env.state.copy()
    be.step(state, control)  # Warp: compiles (or loads) the kernels, captures the CUDA graph
    t0 = time.perf_counter()
    for _ in range(args.steps):
        be.step(state, control)  # always from the same upright state: the standing-contact cost
    raw = args.steps * n * cfg.decimation / (time.perf_counter() - t0)
    runner = OnPolicyRunner(env, copy.deepcopy(train_config("cpu")), log_dir=None, device="cpu")
    alg = runner.alg
    obs = env.get_observations()
    with torch.inference_mode():
        for _ in range(5):
            obs, *_ = env.step(alg.act(obs))
        load = LoadAwareUpdateThreads()  # measures the others' load during the collection, as training does
        split = collect(env, alg, obs, runner.cfg["num_steps_per_env"])
    full = split["steps"] * n / split["collect_s"]
    # raw physics again from the states the env is in now (stepping robots, falls, resets): the same
    # contact load as the full steps above, so the ratio isolates the env's own overhead
    live, live_control = env.state.copy(), np.repeat(env.targets[:, None, :], cfg.decimation, axis=1)
    t0 = time.perf_counter()
    for _ in range(args.steps):
        be.step(live.copy(), live_control)
    raw_live = args.steps * n * cfg.decimation / (time.perf_counter() - t0)
    update = update_figures(alg, load, reps=1 if args.quick else 2)
    update_s = update["update_s"]
    steps = split["steps"]
    policy_raw, policy_live = raw / cfg.decimation, raw_live / cfg.decimation
    print(f"physics: {args.physics} on {device}")
    print(f"raw physics ({n} envs), standing: {raw:,.0f} physics steps/s = {policy_raw:,.0f} "
          f"policy steps/s; from the env's live states: {raw_live:,.0f} = {policy_live:,.0f} policy steps/s")
    print(f"teacher env, full step incl. obs/rewards/resets/PPO inference: {full:,.0f} env-steps/s "
          f"(ratio {full / policy_live:.2f} to live-state physics, goal >= 0.5; {full / policy_raw:.2f} to standing)")
    print(f"PPO+AMP update per iteration (cpu preset, {n} x {steps} samples), one thread: {update_s:.2f} s; with "
          f"rsl_rl's mirror loss (a second actor pass over the batch) {update['rsl_rl_mirror_loss_s']:.2f} s "
          f"(ratio {update_s / update['rsl_rl_mirror_loss_s']:.2f}); at the {update['threads']} thread(s) the "
          f"measured load leaves free {update['at_free_threads_s']:.2f} s "
          f"(ratio {update['at_free_threads_s'] / update['rsl_rl_mirror_loss_s']:.2f})")
    shares = iteration_split(split, update_s)
    print("iteration split (s per iteration, share): " + ", ".join(
        f"{k} {v:.3f} s {shares[k]:.0%}" for k, v in shares["seconds"].items()))
    env.close()
    student = student_figures(args.student_envs, args.physics)
    print(f"student env ({args.student_envs} envs, depth 18x32 ray-cast at 10 Hz, DWA 10 Hz, teacher labels, student "
          f"inference): {student['env_steps_per_s']:,.0f} env-steps/s")
    print(f"time per policy update: DAgger {student['dagger_update_s']:.3f} s, PPO+BC {student['ppo_bc_update_s']:.3f} s "
          f"(ratio {student['ppo_bc_update_s'] / student['dagger_update_s']:.1f}; paper 0.08 s vs 0.24 s)")
    print(json.dumps({"physics": args.physics, "device": device, "envs": n, "physics_steps_per_s": round(raw),
                      "policy_steps_per_s_raw": round(policy_raw), "physics_steps_per_s_live": round(raw_live),
                      "env_steps_per_s": round(full), "ratio": round(full / policy_live, 3),
                      "ratio_to_standing": round(full / policy_raw, 3), "ppo_update_s": round(update_s, 3),
                      "update": {k: round(v, 3) for k, v in update.items()},
                      "iteration_split_s": {k: round(v, 4) for k, v in shares["seconds"].items()},
                      "student": {k: round(v, 4) for k, v in student.items()}}))


def collect(env: KuavoLocoEnv, alg, obs, steps: int) -> dict[str, float]:
    """One iteration's rollout collection, timed in parts: physics (the backend's ``step``), the rest of
    ``env.step`` (observations, rewards, resets), and the actor with the rollout storage."""
    timer = StepTimer(env.backend)
    env_s = 0.0
    t0 = time.perf_counter()
    for _ in range(steps):
        actions = alg.act(obs)
        t1 = time.perf_counter()
        obs, rew, dones, extras = env.step(actions)
        env_s += time.perf_counter() - t1
        alg.process_env_step(obs, rew, dones, extras)
    collect_s = time.perf_counter() - t0
    alg.compute_returns(obs)
    del env.backend.step  # the instance attribute: the class's step again
    return {"steps": steps, "collect_s": collect_s, "physics_s": timer.seconds, "env_s": env_s - timer.seconds,
            "policy_s": collect_s - env_s}


def update_figures(alg, load: LoadAwareUpdateThreads, reps: int) -> dict[str, float]:
    """One PPO+AMP update on the collected rollout, timed (best of ``reps``, interleaved) three ways: this
    project's mirror loss at one thread, rsl_rl's own at one thread, and ours at the threads ``load``
    leaves free. An update leaves the rollout in the storage, so each times the same work."""
    threads = load.choose()
    ours, reference = alg.symmetry, Symmetry(env=alg.symmetry.env, data_augmentation_func=alg.symmetry.data_augmentation_func,
                                             use_mirror_loss=True, mirror_loss_coeff=alg.symmetry.mirror_loss_coeff)
    best = {"update_s": math.inf, "rsl_rl_mirror_loss_s": math.inf, "at_free_threads_s": math.inf}
    for _ in range(reps):
        for key, symmetry, n in (("update_s", ours, 1), ("rsl_rl_mirror_loss_s", reference, 1),
                                 ("at_free_threads_s", ours, threads)):
            alg.symmetry = symmetry
            torch.set_num_threads(n)
            t0 = time.perf_counter()
            alg.update()
            best[key] = min(best[key], time.perf_counter() - t0)
    alg.symmetry = ours
    torch.set_num_threads(1)
    return {**best, "threads": threads}


def iteration_split(split: dict[str, float], update_s: float) -> dict:
    """Seconds per iteration of physics, env logic, actor + storage and update, and their shares."""
    seconds = {"physics": split["physics_s"], "env": split["env_s"], "actor+storage": split["policy_s"],
               "update": update_s}
    total = sum(seconds.values())
    return {"seconds": seconds, **{k: v / total for k, v in seconds.items()}}


def student_figures(num_envs: int, physics: str = "rollout") -> dict[str, float]:
    """The Stage 1 collection step and the two update times, with a random-weight teacher of the cpu
    preset's size (a timing fixture: the cost does not depend on the weights)."""
    from policy.networks import StudentNet
    from training.composite_teacher import TeacherCheckpoint
    from training.distill import AggregatedDataset, student_forward
    from training.nav_env import KuavoNavEnv
    from training.student import nav_config, stage2_config

    # the cpu preset's grid (obstacle and detour rows, a layout each); the committed checkpoint only sets the
    # physics the teacher was trained with (residual reference, gain blend), the timing fixture stays random
    cfg = nav_config("cpu", TeacherCheckpoint.read(_TEACHER), num_envs=num_envs, physics=physics)
    env = KuavoNavEnv(cfg)
    teacher = OnPolicyRunner(env, copy.deepcopy(train_config("cpu", amp=False)), log_dir=None, device="cpu").alg.actor
    env.teacher = teacher
    env.obs = env._observations()
    net = StudentNet()
    obs = env.get_observations()
    with torch.inference_mode():
        for _ in range(5):
            obs, *_ = env.step(student_forward(net, obs))
        steps = 25
        t0 = time.perf_counter()
        for _ in range(steps):
            obs, *_ = env.step(student_forward(net, obs))
        sps = steps * num_envs / (time.perf_counter() - t0)
    batch = min(4096, num_envs * 24)
    shapes = {k: tuple(obs[k].shape[1:]) for k in ("proprio", "height_scan", "depth", "teacher_action")}
    ds = AggregatedDataset(batch, shapes)
    while ds.size < batch:
        ds.add({k: obs[k] for k in shapes})
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    b = ds.sample(batch)
    t0 = time.perf_counter()
    for _ in range(3):
        loss = torch.nn.functional.mse_loss(student_forward(net, b), b["teacher_action"])
        opt.zero_grad()
        loss.backward()
        opt.step()
    dagger_s = (time.perf_counter() - t0) / 3
    runner = OnPolicyRunner(env, copy.deepcopy(stage2_config("cpu", 0.2)), log_dir=None, device="cpu")
    alg = runner.alg
    obs = env.get_observations()
    with torch.inference_mode():
        for _ in range(runner.cfg["num_steps_per_env"]):
            actions = alg.act(obs)
            obs, rew, dones, extras = env.step(actions)
            alg.process_env_step(obs, rew, dones, extras)
        alg.compute_returns(obs)
    alg.num_learning_epochs, alg.num_mini_batches = 1, max(1, num_envs * runner.cfg["num_steps_per_env"] // batch)
    alg.critic_warmup_updates = 0  # timed with the actor training: the warm-up's frozen actor has no backward pass
    t0 = time.perf_counter()
    alg.update()
    ppo_s = (time.perf_counter() - t0) / alg.num_mini_batches
    env.close()
    return {"env_steps_per_s": sps, "dagger_update_s": dagger_s, "ppo_bc_update_s": ppo_s, "minibatch": batch}


if __name__ == "__main__":
    main()
