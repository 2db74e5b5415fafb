"""Training throughput on this machine, in one run:
- raw physics of the CPU backend (mujoco.rollout, 2 threads): physics steps/s and policy steps/s;
- the teacher env's full env-steps/s (observations, rewards, resets and PPO actor inference), as a
  ratio to the raw policy-step figure (goal >= 0.5);
- the PPO(+AMP) update time per iteration of the cpu preset.
Run: python bench/train_throughput.py [--envs 512]
"""
from __future__ import annotations

import sys as _sys
from pathlib import Path as _Path

_sys.path[0] = str(_Path(__file__).resolve().parents[1])  # bench/perception.py would shadow the package

import argparse
import copy
import json
import time

import numpy as np
import torch
from rsl_rl.runners import OnPolicyRunner

from training.env import KuavoLocoEnv
from training.teacher import PRESETS, env_config, train_config


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--envs", type=int, default=PRESETS["cpu"]["env"]["num_envs"])
    p.add_argument("--steps", type=int, default=40)
    args = p.parse_args()
    torch.set_num_threads(1)
    cfg = env_config("cpu")
    cfg.num_envs = args.envs
    env = KuavoLocoEnv(cfg)
    be, n = env.backend, env.num_envs
    control = np.repeat(env.targets[:, None, :], cfg.decimation, axis=1)
    state = env.state.copy()
    be.step(state, control)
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
        t0 = time.perf_counter()
        steps = runner.cfg["num_steps_per_env"]
        for _ in range(steps):
            actions = alg.act(obs)
            obs, rew, dones, extras = env.step(actions)
            alg.process_env_step(obs, rew, dones, extras)
        full = steps * n / (time.perf_counter() - t0)
        alg.compute_returns(obs)
    t0 = time.perf_counter()
    alg.update()
    update_s = time.perf_counter() - t0
    policy_raw = raw / cfg.decimation
    print(f"raw physics ({n} envs, nthread {cfg.nthread}): {raw:,.0f} physics steps/s = {policy_raw:,.0f} policy steps/s")
    print(f"teacher env, full step incl. obs/rewards/resets/PPO inference: {full:,.0f} env-steps/s "
          f"(ratio {full / policy_raw:.2f}, goal >= 0.5)")
    print(f"PPO+AMP update per iteration (cpu preset, {n} x {steps} samples): {update_s:.2f} s")
    print("student env with depth: not built yet (Training II)")
    print(json.dumps({"envs": n, "physics_steps_per_s": round(raw), "policy_steps_per_s_raw": round(policy_raw),
                      "env_steps_per_s": round(full), "ratio": round(full / policy_raw, 3), "ppo_update_s": round(update_s, 3)}))
    env.close()


if __name__ == "__main__":
    main()
