"""Stage 2: PPO + lambda * BC fine-tuning of the student (paper 3.4, L = L_PPO + lambda L_BC, lambda = 0.2).

``PPOBC`` is rsl_rl's PPO with one extra loss term. It uses PPO's auxiliary-loss hook (the one its
``Symmetry`` extension uses): the hook runs after PPO's own actor forward pass on each minibatch, so
the BC term reads that pass's action means and costs no extra forward. The labels are the composite
teacher's actions, stored with the rollout as the ``teacher_action`` observation group.

``StudentActor`` is the contract's student as an rsl_rl model: the same encoders, guidance head and
MLP (same parameter names as ``policy.networks.StudentNet``) plus a Gaussian head; the critic is an
MLP over the privileged ``critic`` group. The guidance head is Stage 1's: its output enters the MLP
detached and no Stage-2 loss reaches it, so it stays DWA's estimate while PPO tunes the rest.
"""
from __future__ import annotations

import time

import torch
from rsl_rl.algorithms import PPO
from rsl_rl.models import MLPModel
from tensordict import TensorDict

from policy.contract import DEFAULT_CONTRACT
from policy.networks import (DEPTH_FEATURES, GUIDANCE_DIM, HIDDEN, SCAN_FEATURES, StudentNet, depth_encoder,
                             guidance_head, scan_encoder)
from training.distributed import AdvantagesOverRanks


STUDENT_PARTS = ("scan_encoder", "depth_encoder", "guidance_head", "mlp")


class StudentActor(MLPModel):
    """``proprio`` through rsl_rl's MLP path; ``height_scan`` and ``depth`` through the student's CNNs."""

    def __init__(self, obs: TensorDict, obs_groups: dict, obs_set: str, output_dim: int, **kwargs) -> None:
        kwargs.setdefault("hidden_dims", HIDDEN)
        super().__init__(obs, obs_groups, obs_set, output_dim, **kwargs)
        self.scan_encoder = scan_encoder(DEFAULT_CONTRACT)
        self.depth_encoder = depth_encoder(DEFAULT_CONTRACT)
        self.guidance_head = guidance_head(self.obs_dim + SCAN_FEATURES + DEPTH_FEATURES)

    def _get_latent_dim(self) -> int:
        return self.obs_dim + SCAN_FEATURES + DEPTH_FEATURES + GUIDANCE_DIM

    def get_latent(self, obs: TensorDict, masks=None, hidden_state=None) -> torch.Tensor:
        proprio = self.obs_normalizer(torch.cat([obs[g] for g in self.obs_groups], dim=-1))
        z = torch.cat([proprio, self.scan_encoder(obs["height_scan"]), self.depth_encoder(obs["depth"])], dim=-1)
        return torch.cat([z, self.guidance_head(z).detach()], dim=-1)

    def load_student(self, student: StudentNet) -> None:
        missing, unexpected = self.load_state_dict(student.state_dict(), strict=False)
        if unexpected or any(k.startswith(STUDENT_PARTS) for k in missing):
            raise ValueError(f"student weights do not fit the actor: missing {missing}, unexpected {unexpected}")

    def student_net(self) -> StudentNet:
        """The deterministic student (action mean) as the exportable ``StudentNet``."""
        net = StudentNet()
        state = {k: v for k, v in self.state_dict().items() if k.startswith(STUDENT_PARTS)}
        net.load_state_dict(state)
        return net


class BehaviourCloning:
    """The BC term in PPO's auxiliary-loss slot: MSE between the actor's action means and the teacher's."""

    use_data_augmentation = False
    use_mirror_loss = True

    def __init__(self, coef: float):
        self.mirror_loss_coeff = coef

    def augment_batch(self, batch, original_batch_size: int) -> None:
        pass

    def compute_loss(self, actor: MLPModel, batch, original_batch_size: int) -> torch.Tensor:
        mean = actor.output_mean[:original_batch_size]
        return torch.nn.functional.mse_loss(mean, batch.observations["teacher_action"][:original_batch_size])


class PPOBC(AdvantagesOverRanks, PPO):
    """PPO + bc_coef * BC. ``bc_coef = 0`` is the "w/o loco. teacher" ablation (RL objective only).

    ``critic_warmup_updates``: the first updates of this process train only the critic, the actor
    frozen. Stage 2 starts from a distilled actor and a fresh critic, and the fresh critic's advantages
    are noise: on the CPU preset, 30 iterations of PPO + BC from the start (lr 1e-3) took a Stage-1
    student that reached 56 % of the obstacle-field goals to falling in every episode.
    """

    def __init__(self, actor, critic, storage, bc_coef: float = 0.2, critic_warmup_updates: int = 0,
                 **kwargs) -> None:
        kwargs.pop("symmetry_cfg", None)
        super().__init__(actor, critic, storage, **kwargs)
        self.bc_coef = bc_coef
        self.symmetry = BehaviourCloning(bc_coef) if bc_coef > 0 else None
        self.critic_warmup_updates = critic_warmup_updates
        self.updates_done = 0
        self.update_times: list[float] = []

    def update(self) -> dict[str, float]:
        t0 = time.perf_counter()
        warming = self.updates_done < self.critic_warmup_updates
        for p in self.actor.parameters():
            p.requires_grad_(not warming)
        try:
            losses = super().update()
        finally:
            for p in self.actor.parameters():
                p.requires_grad_(True)
        self.updates_done += 1
        self.update_times.append(time.perf_counter() - t0)
        if "symmetry" in losses:
            losses["bc"] = losses.pop("symmetry")
        return losses
