"""Data parallelism under ``torchrun``: torch.distributed with gloo on CPU ranks and NCCL on CUDA ranks.

Each rank steps its own environments (its own seed), computes its gradients, and the ranks average
them before every optimiser step, so that every rank holds the same parameters after each update:
rsl_rl's multi-GPU path for PPO (gradients in buckets, KL and learning rate, observation normalisers),
and the same for what this project adds (the AMP discriminator, DAgger's student, PPO+BC).

Written here, not taken whole from rsl_rl: its runner initialises NCCL only and insists on
``cuda:LOCAL_RANK``, so CPU ranks (gloo), which a CI machine and a CPU cluster have, could not run.
Everything else is rsl_rl's or torch's own.
"""
from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist
from rsl_rl.algorithms import PPO
from rsl_rl.runners import OnPolicyRunner
from rsl_rl.utils.utils import reduce_gradients_in_buckets

GRAD_BUCKET_MB = 25.0  # as rsl_rl's PPO: gradients are averaged in buffers of at most this size


@dataclass(frozen=True)
class Ranks:
    """Where this process stands in a ``torchrun`` job (its environment variables), or alone."""

    world_size: int = 1
    rank: int = 0
    local_rank: int = 0

    @classmethod
    def from_env(cls) -> "Ranks":
        try:
            world = int(os.environ.get("WORLD_SIZE", "1"))
            rank = int(os.environ.get("RANK", "0"))
            local = int(os.environ.get("LOCAL_RANK", "0"))
        except ValueError as e:
            raise ValueError(f"torchrun's WORLD_SIZE, RANK and LOCAL_RANK must be integers: {e}") from None
        if world < 1 or not (0 <= rank < world) or not (0 <= local < world):
            raise ValueError(f"inconsistent torchrun ranks: WORLD_SIZE {world}, RANK {rank}, LOCAL_RANK {local}")
        return cls(world, rank, local)

    @property
    def distributed(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        """Rank 0: the one that writes checkpoints, logs and progress bars."""
        return self.rank == 0

    def seed(self, seed: int) -> int:
        """Each rank's own seed: other environments, terrain draws and exploration noise per rank."""
        return seed + 7919 * self.rank



def init(device: str) -> Ranks:
    """Join the ``torchrun`` job (if any): gloo for CPU ranks, NCCL for CUDA ones. Idempotent."""
    ranks = Ranks.from_env()
    if ranks.distributed and not dist.is_initialized():
        backend = "nccl" if device.startswith("cuda") else "gloo"
        if backend == "nccl":
            torch.cuda.set_device(ranks.local_rank)
        dist.init_process_group(backend=backend, rank=ranks.rank, world_size=ranks.world_size)
    return ranks


def _world() -> int:
    return dist.get_world_size() if dist.is_available() and dist.is_initialized() else 1


def average_gradients(module: torch.nn.Module) -> None:
    """Average ``module``'s gradients over the ranks (after backward, before the optimiser step)."""
    if _world() > 1:
        reduce_gradients_in_buckets(module.parameters(), _world(), GRAD_BUCKET_MB)


def broadcast_module(module: torch.nn.Module) -> None:
    """Every rank takes rank 0's parameters and buffers (at start and after a resume)."""
    if _world() > 1:
        for tensor in module.state_dict().values():
            dist.broadcast(tensor, src=0)


def check_in_sync(modules: dict[str, torch.nn.Module]) -> None:
    """Raise if any rank's parameters differ from rank 0's: a desynchronised job would otherwise train
    N diverging policies and save one of them. Two float64 sums per module, one all-gather."""
    world = _world()
    if world == 1:
        return
    sums = []
    for module in modules.values():
        flat = torch.cat([t.detach().reshape(-1).double().cpu() for t in module.state_dict().values()
                          if t.is_floating_point()])
        weights = torch.arange(1, flat.numel() + 1, dtype=torch.float64) / flat.numel()
        sums.append(torch.stack([flat.sum(), (flat * weights).sum()]))
    mine = torch.stack(sums)
    device = "cuda" if dist.get_backend() == "nccl" else "cpu"
    gathered = [torch.zeros_like(mine, device=device) for _ in range(world)]
    dist.all_gather(gathered, mine.to(device))
    ref = gathered[0].cpu()
    for r, other in enumerate(gathered[1:], start=1):
        diff = (other.cpu() - ref).abs().amax(dim=1)
        bad = [name for name, d, s in zip(modules, diff, ref.abs().amax(dim=1)) if d > 1e-9 * max(1.0, float(s))]
        if bad:
            raise RuntimeError(f"rank {r}'s parameters differ from rank 0's ({', '.join(bad)}): the ranks are out of sync")


class DataParallelRunner(OnPolicyRunner):
    """rsl_rl's runner, joining the ``torchrun`` job with gloo on CPU or NCCL on CUDA (see the module doc)."""

    joins_the_job = True

    def _configure_multi_gpu(self) -> None:
        ranks = init(self.device) if self.joins_the_job else Ranks()
        self.gpu_world_size, self.gpu_global_rank, self.gpu_local_rank = ranks.world_size, ranks.rank, ranks.local_rank
        self.is_distributed = ranks.distributed
        if not ranks.distributed:
            self.cfg["multi_gpu"] = None
            return
        if self.device.startswith("cuda") and self.device != f"cuda:{ranks.local_rank}":
            raise ValueError(f"device {self.device!r} is not this rank's cuda:{ranks.local_rank}")
        self.cfg["multi_gpu"] = {"global_rank": ranks.rank, "local_rank": ranks.local_rank, "world_size": ranks.world_size}


class AdvantagesOverRanks:
    """Mixin for an rsl_rl PPO: advantages normalised with the mean and std of every rank's rollout.

    rsl_rl normalises each rank's advantages with its own statistics, so N ranks do not make the
    update that one process on all their environments would; here they do (one all-reduce of
    three numbers per update)."""

    def compute_returns(self, obs) -> None:
        if not self.is_multi_gpu or self.normalize_advantage_per_mini_batch:
            return super().compute_returns(obs)
        self.normalize_advantage_per_mini_batch = True  # the parent's returns, left unnormalised
        try:
            super().compute_returns(obs)
        finally:
            self.normalize_advantage_per_mini_batch = False
        adv = self.storage.advantages
        stats = torch.stack([adv.sum(), adv.square().sum(), torch.tensor(float(adv.numel()), device=adv.device)]).double()
        dist.all_reduce(stats)
        total, square, n = stats
        mean = total / n
        std = ((square - n * mean * mean) / (n - 1)).clamp_min(0.0).sqrt()  # unbiased, as torch.std
        self.storage.advantages = (adv - mean.to(adv.dtype)) / (std.to(adv.dtype) + 1e-8)


class SyncedPPO(AdvantagesOverRanks, PPO):
    """rsl_rl's PPO with the advantages normalised over every rank (``AdvantagesOverRanks``)."""


class LocalRunner(DataParallelRunner):
    """rsl_rl's runner that never joins a ``torchrun`` job: for loading a frozen policy (the composite
    teacher that labels DAgger's states, an evaluation) inside a rank, where a plain runner would
    try to join the job itself."""

    joins_the_job = False
