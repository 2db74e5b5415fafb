"""``guidewalk-train ddp-check``: does data parallelism average exactly on this machine?

One PPO update (two epochs, one minibatch) on a synthetic rollout, run twice: by N ranks that each
hold 1/N of the environments (gloo on CPU, NCCL on GPUs, spawned here on loopback), and by one
process that holds them all. Averaged gradients, the KL that adapts the learning rate, the
advantage normalisation and the observation normalisers all see every rank's data, so the two must
agree to float tolerance; and every rank must end with the same parameters. Run it before a long
job on a new cluster; CI runs it on two CPU ranks.
"""
from __future__ import annotations

import os
import tempfile
from pathlib import Path

import torch
from tensordict import TensorDict

from drivers.zenoh_link import free_port

OBS_DIM, NUM_ACTIONS, STEPS, ENVS_PER_RANK = 10, 4, 8, 6


class _SyntheticEnv:
    """The few attributes rsl_rl's algorithm construction reads from an env."""

    def __init__(self, num_envs: int):
        self.num_envs, self.num_actions = num_envs, NUM_ACTIONS


def _config(multi_gpu: dict | None) -> dict:
    return {
        "num_steps_per_env": STEPS, "obs_groups": {"actor": ["policy"], "critic": ["policy"]}, "multi_gpu": multi_gpu,
        "algorithm": {"class_name": "training.distributed:SyncedPPO", "num_learning_epochs": 2, "num_mini_batches": 1,
                      "clip_param": 0.2, "gamma": 0.99, "lam": 0.95, "value_loss_coef": 1.0, "entropy_coef": 0.005,
                      "learning_rate": 1e-3, "max_grad_norm": 1.0, "schedule": "adaptive", "desired_kl": 0.01},
        "actor": {"class_name": "MLPModel", "hidden_dims": [32, 32], "activation": "elu", "obs_normalization": True,
                  "distribution_cfg": {"class_name": "GaussianDistribution", "init_std": 0.5, "std_type": "log"}},
        "critic": {"class_name": "MLPModel", "hidden_dims": [32, 32], "activation": "elu", "obs_normalization": True},
    }


def one_update(world_size: int, rank: int, data_ranks: int, seed: int = 0):
    """The algorithm after one update on this rank's share of a rollout of ``data_ranks`` ranks'
    environments (all of it when ``world_size`` is 1)."""
    from rsl_rl.algorithms import PPO

    total = ENVS_PER_RANK * data_ranks
    g = torch.Generator().manual_seed(seed)  # the same rollout on every rank; each takes its slice
    obs = torch.randn(STEPS + 1, total, OBS_DIM, generator=g) * 2.0 + 1.0
    actions = torch.randn(STEPS, total, NUM_ACTIONS, generator=g)
    rewards = torch.randn(STEPS, total, generator=g)
    dones = torch.rand(STEPS, total, generator=g) < 0.1
    mine = slice(rank * ENVS_PER_RANK, (rank + 1) * ENVS_PER_RANK) if world_size > 1 else slice(0, total)
    n = mine.stop - mine.start
    multi = {"global_rank": rank, "local_rank": rank, "world_size": world_size} if world_size > 1 else None
    td = lambda x: TensorDict({"policy": x[mine]}, batch_size=[n])  # noqa: E731
    torch.manual_seed(seed)  # the same initial weights everywhere (the runner broadcasts them too)
    alg = PPO.construct_algorithm(td(obs[0]), _SyntheticEnv(n), _config(multi), "cpu")
    if world_size > 1:
        alg.broadcast_parameters()
    for t in range(STEPS):
        alg.act(td(obs[t]))
        a = actions[t, mine]  # the rollout's own actions, not this process's random draws
        alg.transition.actions = a
        alg.transition.actions_log_prob = alg.actor.get_output_log_prob(a).detach()
        alg.process_env_step(td(obs[t + 1]), rewards[t, mine], dones[t, mine], {})
    alg.compute_returns(td(obs[STEPS]))
    alg.update()
    return alg


def _modules(alg) -> dict:
    return {"actor": alg.actor, "critic": alg.critic}


def _parameters(alg) -> dict[str, torch.Tensor]:
    return {f"{name}.{k}": v.detach().clone() for name, m in _modules(alg).items() for k, v in m.state_dict().items()}


def _rank_main(rank: int, world_size: int, port: int, out: str, perturb_rank: int | None) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), WORLD_SIZE=str(world_size), RANK=str(rank),
                      LOCAL_RANK=str(rank), GLOO_SOCKET_IFNAME=os.environ.get("GLOO_SOCKET_IFNAME", "lo"))
    torch.set_num_threads(1)
    from training.distributed import check_in_sync, init

    init("cpu")
    try:
        alg = one_update(world_size, rank, world_size)
        if rank == perturb_rank:  # a rank gone astray, for the check's own test
            with torch.no_grad():
                next(alg.actor.parameters()).add_(1e-4)
        try:
            check_in_sync(_modules(alg))
            verdict = ""
        except RuntimeError as e:
            verdict = str(e)
        torch.save({"parameters": _parameters(alg), "sync_error": verdict}, Path(out) / f"rank{rank}.pt")
    finally:
        torch.distributed.destroy_process_group()


def check(world_size: int = 2, perturb_rank: int | None = None) -> dict:
    """Run the N-rank and the one-process update; the largest differences found, and what
    ``check_in_sync`` said on rank 0 (``perturb_rank`` nudges that rank's actor after the update)."""
    if world_size < 2:
        raise ValueError("ddp-check needs at least 2 ranks")
    import torch.multiprocessing as mp

    torch.set_num_threads(1)
    reference = _parameters(one_update(1, 0, world_size))
    with tempfile.TemporaryDirectory() as tmp:
        mp.start_processes(_rank_main, args=(world_size, free_port(), tmp, perturb_rank), nprocs=world_size,
                           start_method="spawn")
        ranks = [torch.load(Path(tmp) / f"rank{r}.pt") for r in range(world_size)]
    params = [r["parameters"] for r in ranks]
    between = max(float((params[r][k] - params[0][k]).abs().max()) for r in range(1, world_size) for k in params[0])
    to_single = max(float((params[0][k] - reference[k]).abs().max()) for k in reference)
    return {"world_size": world_size, "max_diff_between_ranks": between, "max_diff_to_one_process": to_single,
            "sync_error": ranks[0]["sync_error"]}


def report(nproc: int = 2, tolerance: float = 1e-5) -> int:
    """Run ``check`` and print one line; 0 when the ranks agree bit for bit and with one process."""
    r = check(nproc)
    ok = r["max_diff_between_ranks"] == 0.0 and r["max_diff_to_one_process"] <= tolerance and not r["sync_error"]
    print(f"{nproc} ranks: parameters differ between ranks by {r['max_diff_between_ranks']:.3g}, "
          f"from one process on the whole batch by {r['max_diff_to_one_process']:.3g} -> {'ok' if ok else 'FAILED'}")
    return 0 if ok else 1
