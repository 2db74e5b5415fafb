"""rsl_rl's mirror loss, computed from the actor pass PPO has just made.

``rsl_rl.extensions.Symmetry.compute_loss`` (mirror loss, no data augmentation) runs the actor over
[obs; mirror(obs)] and compares the means on the mirrored half with the mirrored means of the
original half, which it detaches. Those original means are the ones PPO's own forward over the same
mini-batch has just produced (same weights, no step in between), so running the actor over the
original rows again is pure cost: a third of the update's actor work (issue 25 §5). This subclass
takes them from PPO's forward and runs the actor over the mirrored rows only: the same loss and the
same gradients, up to float rounding of a differently-sized matrix product.
"""
from __future__ import annotations

import torch
from rsl_rl.extensions import Symmetry
from rsl_rl.models import MLPModel
from rsl_rl.storage import RolloutStorage


class MirrorLossFromPPOForward(Symmetry):
    """``Symmetry`` whose mirror loss reuses the means of PPO's forward (``PPO.update`` calls
    ``compute_loss`` right after its stochastic actor pass over ``batch.observations``)."""

    @classmethod
    def replacing(cls, symmetry: Symmetry) -> "MirrorLossFromPPOForward":
        """The same configuration as an rsl_rl ``Symmetry`` that PPO built from ``symmetry_cfg``."""
        return cls(env=symmetry.env, data_augmentation_func=symmetry.data_augmentation_func,
                   use_data_augmentation=symmetry.use_data_augmentation, use_mirror_loss=symmetry.use_mirror_loss,
                   mirror_loss_coeff=symmetry.mirror_loss_coeff)

    def compute_loss(self, actor: MLPModel, batch: RolloutStorage.Batch, original_batch_size: int) -> torch.Tensor:
        if self.use_data_augmentation:  # PPO's pass covered the mirrored rows too: rsl_rl's own loss fits
            return super().compute_loss(actor, batch, original_batch_size)
        means = actor.output_distribution_params[0]
        if means.shape[0] != original_batch_size:
            raise RuntimeError(f"the actor's last pass saw {means.shape[0]} rows, the mini-batch has "
                               f"{original_batch_size}: compute_loss must follow PPO's forward on this batch")
        augmented, _ = self.data_augmentation_func(env=self.env, obs=batch.observations, actions=None)
        means_on_mirrored = actor(augmented[original_batch_size:].detach().clone())
        _, mirrored_means = self.data_augmentation_func(env=self.env, obs=None, actions=means.detach())
        loss = torch.nn.functional.mse_loss(means_on_mirrored, mirrored_means[original_batch_size:])
        return loss if self.use_mirror_loss else loss.detach()
