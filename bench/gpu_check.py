"""The GPU check, one short script (under 10 minutes) for a machine with an NVIDIA GPU:
- the Warp equivalence test (``tests/training/test_warp_backend.py``) on the device Warp prefers;
- the teacher env of the ``paper`` preset (4096 robots) on ``--physics warp``: env-steps/s and the
  iteration split (physics, env logic, actor and storage, update);
- the time of one PPO+AMP update of the paper preset on those samples (on the CPU, where every training
  stage updates today: the env hands host tensors to the runner);
and writes it all to ``gpu_check.json`` in ``--out``. Without a CUDA device it says so and runs the same
steps on Warp's CPU device (the figures then say nothing about a GPU).
Run: python bench/gpu_check.py [--envs 4096] [--steps 24] [--out runs/gpu_check] [--quick]
"""
from __future__ import annotations

import sys as _sys
from pathlib import Path as _Path

_sys.path[0] = str(_Path(__file__).resolve().parents[1])  # bench/perception.py would shadow the package
_sys.path.append(str(_Path(__file__).resolve().parent))  # train_throughput's timers, after the packages

import argparse
import copy
import json
import subprocess
import sys
import time
from pathlib import Path

import torch
from rsl_rl.runners import OnPolicyRunner

from train_throughput import collect, iteration_split  # noqa: E402 - bench/ is on the path above
from training.env import KuavoLocoEnv
from training.teacher import PRESETS, env_config, train_config

REPO = Path(__file__).resolve().parents[1]


def devices() -> dict:
    """What this machine offers: Warp's devices and preferred one, torch's CUDA."""
    from training.physics_warp import import_mujoco_warp

    wp, mjw = import_mujoco_warp()
    wp.init()
    return {"warp_devices": [str(d) for d in wp.get_devices()], "warp_preferred": str(wp.get_preferred_device()),
            "mujoco_warp": getattr(mjw, "__version__", "unknown"), "torch_cuda": torch.cuda.is_available(),
            "gpu": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None}


def equivalence_test(timeout_s: float) -> dict:
    """The Warp-against-rollout test in a process of its own: its outcome, its last line and its time."""
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                           "tests/training/test_warp_backend.py"], cwd=REPO, capture_output=True, text=True,
                          timeout=timeout_s)
    lines = (proc.stdout or proc.stderr).strip().splitlines()
    return {"passed": proc.returncode == 0, "summary": lines[-1] if lines else "", "seconds": round(time.perf_counter() - t0, 1)}


def teacher_figures(envs: int, steps: int) -> dict:
    """The paper preset's teacher env on Warp: env-steps/s over one iteration's collection, its split, and
    one PPO+AMP update of the paper preset on those samples."""
    cfg = env_config("paper", physics="warp")
    cfg.num_envs = envs
    t0 = time.perf_counter()
    env = KuavoLocoEnv(cfg)
    build_s = time.perf_counter() - t0
    train = copy.deepcopy(train_config("paper"))
    train["num_steps_per_env"] = steps
    runner = OnPolicyRunner(env, train, log_dir=None, device="cpu")  # the env's tensors are host tensors
    alg = runner.alg
    obs = env.get_observations()
    t0 = time.perf_counter()
    with torch.inference_mode():
        obs, *_ = env.step(alg.act(obs))  # Warp compiles or loads its kernels and captures the CUDA graph
        first_step_s = time.perf_counter() - t0
        split = collect(env, alg, obs, steps)
    env_steps = split["steps"] * env.num_envs / split["collect_s"]
    t0 = time.perf_counter()
    alg.update()
    update_s = time.perf_counter() - t0
    shares = iteration_split(split, update_s)
    device = str(env.backend.device)
    env.close()
    return {"envs": env.num_envs, "steps_per_iteration": steps, "warp_device": device, "env_build_s": round(build_s, 2),
            "first_step_s": round(first_step_s, 2), "env_steps_per_s": round(env_steps),
            "physics_steps_per_s": round(split["steps"] * env.num_envs * cfg.decimation / max(split["physics_s"], 1e-9)),
            "ppo_amp_update_s": round(update_s, 3), "update_device": "cpu",
            "iteration_split_s": {k: round(v, 4) for k, v in shares["seconds"].items()},
            "iteration_shares": {k: round(shares[k], 3) for k in shares["seconds"]}}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--envs", type=int, default=PRESETS["paper"]["env"]["num_envs"])
    p.add_argument("--steps", type=int, default=PRESETS["paper"]["steps"], help="env steps per iteration")
    p.add_argument("--out", type=Path, default=Path("runs/gpu_check"))
    p.add_argument("--skip-test", action="store_true", help="leave the equivalence test out")
    p.add_argument("--quick", action="store_true", help="16 robots for 3 steps, no equivalence test: the code path")
    args = p.parse_args()
    if args.quick:
        args.envs, args.steps, args.skip_test = 16, 3, True
    torch.set_num_threads(1)
    from training.physics_warp import WarpUnavailable

    try:
        found = devices()
    except WarpUnavailable as e:
        p.error(str(e))
    cuda = found["warp_preferred"].startswith("cuda")
    print(f"Warp devices {found['warp_devices']}, preferred {found['warp_preferred']}; torch CUDA: {found['torch_cuda']}"
          + ("" if cuda else "  -- no CUDA device here: the figures below are Warp's CPU device, not a GPU"))
    result: dict = {"devices": found, "cuda": cuda}
    if not args.skip_test:
        result["equivalence_test"] = equivalence_test(timeout_s=420)
        print(f"equivalence test: {'passed' if result['equivalence_test']['passed'] else 'FAILED'} "
              f"({result['equivalence_test']['summary']}, {result['equivalence_test']['seconds']} s)")
    t = teacher_figures(args.envs, args.steps)
    result["teacher"] = t
    print(f"teacher env, paper preset, {t['envs']} robots on {t['warp_device']}: {t['env_steps_per_s']:,} env-steps/s "
          f"(physics alone {t['physics_steps_per_s']:,} physics steps/s); first step {t['first_step_s']} s")
    print(f"PPO+AMP update (paper preset, {t['envs']} x {t['steps_per_iteration']} samples, on {t['update_device']}): "
          f"{t['ppo_amp_update_s']:.2f} s")
    print("iteration split (s, share): " + ", ".join(
        f"{k} {v:.3f} s {t['iteration_shares'][k]:.0%}" for k, v in t["iteration_split_s"].items()))
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "gpu_check.json").write_text(json.dumps(result, indent=1))
    print(f"wrote {args.out / 'gpu_check.json'}")
    if not args.skip_test and not result["equivalence_test"]["passed"]:
        sys.exit(1)


if __name__ == "__main__":
    main()
