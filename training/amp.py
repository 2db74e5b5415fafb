"""Adversarial Motion Priors (Peng et al. 2021) as an rsl_rl 5.x PPO subclass.

AMP_for_hardware flavour (Escontrela et al. 2022): a least-squares discriminator on state
transitions (s_t, s_t+1) with targets +1 for reference data and -1 for policy data, a gradient
penalty on the reference samples, a style reward coef * max(0, 1 - (d - 1)^2 / 4), and the mix
r = (1 - lerp) * style + lerp * task. rsl_rl has no AMP, so ``AMPPPO`` hooks the two places the
training notes point at: ``process_env_step`` (mix the style reward in) and ``update`` (train the
discriminator after the PPO epochs).

The environment provides an observation group ``"amp"``: ``amp_features`` of the current state,
computed after every step (after a reset, the reset state's). The same function turns the
reference npz into expert transitions, so the two sides can never disagree on the layout.

Use with rsl_rl's runner: ``cfg["algorithm"] = {"class_name": "training.amp:AMPPPO", ...PPO args,
"amp_cfg": {...AMPConfig fields}}``.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn
from tensordict import TensorDict

from drivers.kinematics import standing_base_pose
from drivers.robot import NUM_POLICY_JOINTS, ROBOT
from rsl_rl.algorithms import PPO
from rsl_rl.models import MLPModel
from rsl_rl.storage import RolloutStorage

from training.distributed import AdvantagesOverRanks, average_gradients, broadcast_module
from training.mirror_loss import MirrorLossFromPPOForward

NUM_JOINTS = NUM_POLICY_JOINTS
JOINT_VEL_SCALE = 0.05  # ~10 rad/s swing velocities -> ~0.5, the size of the position deviations
ANG_VEL_SCALE = 0.25
HEIGHT_SCALE = 5.0  # a 0.1 m height change -> 0.5

# Feature layout (AMP_FEATURE_DIM = 59):
#   [0:26]  joint positions - ROBOT.default_q[:26] (rad)
#   [26:52] joint velocities * JOINT_VEL_SCALE
#   [52:55] base linear velocity, body frame (m/s)
#   [55:58] base angular velocity, body frame * ANG_VEL_SCALE
#   [58]    (base height - default standing height) * HEIGHT_SCALE
AMP_FEATURE_DIM = 2 * NUM_JOINTS + 7
_OFFSET = np.concatenate([ROBOT.default_q[:NUM_JOINTS], np.zeros(NUM_JOINTS + 6), [standing_base_pose()[0]]])
_SCALE = np.concatenate([np.ones(NUM_JOINTS), np.full(NUM_JOINTS, JOINT_VEL_SCALE), np.ones(3),
                         np.full(3, ANG_VEL_SCALE), [HEIGHT_SCALE]])
DEFAULT_DATA_PATH = str(Path(__file__).parent / "data" / "reference_gait.npz")

Array = np.ndarray | torch.Tensor


def amp_features(q: Array, qd: Array, base_lin_vel_body: Array, base_ang_vel_body: Array, base_height: Array) -> Array:
    """AMP features (N, 59) of a state, from numpy arrays (-> float32 numpy) or torch tensors (-> same
    dtype/device): q, qd (N, 26) policy joints, base velocities (N, 3) in the body frame, height (N, 1)."""
    parts = (q, qd, base_lin_vel_body, base_ang_vel_body, base_height)
    if isinstance(q, torch.Tensor):
        x = torch.cat(parts, dim=-1)
        return (x - x.new_tensor(_OFFSET)) * x.new_tensor(_SCALE)
    return ((np.concatenate(parts, axis=-1) - _OFFSET) * _SCALE).astype(np.float32)


def load_expert_transitions(path: str | Path) -> torch.Tensor:
    """Reference transitions (M, 2 * 59): consecutive frames of the same clip, features concatenated."""
    with np.load(path) as data:
        feats = amp_features(data["joint_pos"], data["joint_vel"], data["base_lin_vel"], data["base_ang_vel"],
                             data["base_height"])
        same_clip = data["clip"][1:] == data["clip"][:-1]
    return torch.from_numpy(np.concatenate([feats[:-1], feats[1:]], axis=1)[same_clip])


class Discriminator(nn.Module):
    """MLP scoring a transition (s, s'): ~+1 for reference motion, ~-1 for policy motion."""

    def __init__(self, feature_dim: int, hidden_dims: tuple[int, ...] | list[int] = (512, 256)) -> None:
        super().__init__()
        layers, dim = [], 2 * feature_dim
        for h in hidden_dims:
            layers += [nn.Linear(dim, h), nn.ReLU()]
            dim = h
        layers.append(nn.Linear(dim, 1))
        self.net = nn.Sequential(*layers)

    def forward(self, transitions: torch.Tensor) -> torch.Tensor:
        return self.net(transitions).squeeze(-1)

    @torch.no_grad()
    def style_reward(self, transitions: torch.Tensor, coef: float) -> torch.Tensor:
        return coef * torch.clamp(1.0 - 0.25 * (self(transitions) - 1.0) ** 2, min=0.0)

    def loss(self, expert: torch.Tensor, policy: torch.Tensor, grad_penalty: float
             ) -> tuple[torch.Tensor, dict[str, float]]:
        """Least-squares GAN loss plus grad_penalty * E||grad_x D(x_expert)||^2 (keeps D smooth on
        the data manifold, so the style reward gives the policy a usable slope)."""
        expert = expert.detach().requires_grad_(True)
        d_expert, d_policy = self(expert), self(policy)
        ls = 0.5 * ((d_expert - 1.0).square().mean() + (d_policy + 1.0).square().mean())
        grad = torch.autograd.grad(d_expert.sum(), expert, create_graph=True)[0]
        gp = grad_penalty * grad.square().sum(dim=-1).mean()
        stats = {"amp_discriminator": ls.item(), "amp_grad_penalty": gp.item(),
                 "amp_expert_score": d_expert.mean().item(), "amp_policy_score": d_policy.mean().item()}
        return ls + gp, stats


class TransitionBuffer:
    """Fixed-size FIFO of policy transitions, so D sees more than the latest rollout."""

    def __init__(self, capacity: int, width: int, device: str) -> None:
        self.data = torch.zeros(capacity, width, device=device)
        self.capacity, self.size, self.head = capacity, 0, 0

    def insert(self, rows: torch.Tensor) -> None:
        rows = rows[-self.capacity:]
        idx = (self.head + torch.arange(len(rows), device=self.data.device)) % self.capacity
        self.data[idx] = rows
        self.head = (self.head + len(rows)) % self.capacity
        self.size = min(self.size + len(rows), self.capacity)

    def sample(self, n: int) -> torch.Tensor:
        return self.data[torch.randint(0, self.size, (n,), device=self.data.device)]


@dataclass
class AMPConfig:
    """The ``amp_cfg`` dict of the algorithm config."""

    data_path: str = DEFAULT_DATA_PATH
    disc_hidden_dims: list[int] = field(default_factory=lambda: [512, 256])
    task_reward_lerp: float = 0.7  # r = (1 - lerp) * style + lerp * task
    style_reward_coef: float = 1.0
    grad_penalty: float = 10.0
    replay_buffer_size: int = 100_000
    batch_size: int = 1024  # per discriminator step; num_learning_epochs * num_mini_batches steps per update
    learning_rate: float = 1e-4
    weight_decay: float = 1e-4
    obs_group: str = "amp"


def default_amp_cfg(data_path: str | None = None) -> dict:
    """The default ``amp_cfg`` as a plain dict (for a runner config), optionally with another dataset."""
    cfg = asdict(AMPConfig())
    if data_path is not None:
        cfg["data_path"] = str(data_path)
    return cfg


class AMPPPO(AdvantagesOverRanks, PPO):
    """PPO whose rewards are mixed with an AMP style reward and which trains the discriminator.

    Under ``torchrun`` (``training.distributed``) the discriminator is data-parallel too: rank 0's
    weights at start, its gradients averaged over the ranks; each rank keeps its own replay of the
    policy's transitions (its own environments) and samples the same reference motion."""

    def __init__(self, actor: MLPModel, critic: MLPModel, storage: RolloutStorage, amp_cfg: dict | None = None,
                 **kwargs) -> None:
        super().__init__(actor, critic, storage, **kwargs)
        if self.symmetry is not None:  # the same mirror loss without a second actor pass over the batch
            self.symmetry = MirrorLossFromPPOForward.replacing(self.symmetry)
        self.amp_cfg = AMPConfig(**(amp_cfg or {}))
        group = self.amp_cfg.obs_group
        if group not in storage.observations.keys():
            raise KeyError(f"AMPPPO needs the env to provide an observation group {group!r} (amp_features)")
        self.expert = load_expert_transitions(self.amp_cfg.data_path).to(self.device)
        dim = self.expert.shape[1] // 2
        if storage.observations[group].shape[-1] != dim:
            raise ValueError(f"obs group {group!r} has {storage.observations[group].shape[-1]} features, "
                             f"the reference data {dim}: both must come from amp_features")
        self.discriminator = Discriminator(dim, self.amp_cfg.disc_hidden_dims).to(self.device)
        self.disc_optimizer = torch.optim.Adam(self.discriminator.parameters(), lr=self.amp_cfg.learning_rate,
                                               weight_decay=self.amp_cfg.weight_decay)
        self.replay = TransitionBuffer(self.amp_cfg.replay_buffer_size, 2 * dim, self.device)
        self._amp_state: torch.Tensor | None = None
        self._style_sum, self._style_count = 0.0, 0

    def act(self, obs: TensorDict) -> torch.Tensor:
        # clone: an env may hand out views of buffers it overwrites in the next step
        self._amp_state = obs[self.amp_cfg.obs_group].clone()
        return super().act(obs)

    def process_env_step(self, obs: TensorDict, rewards: torch.Tensor, dones: torch.Tensor,
                         extras: dict[str, torch.Tensor]) -> None:
        # After a done the group holds the reset state's features: that pair is not a transition,
        # so it gets no style reward and stays out of the discriminator's data.
        valid = ~dones.to(torch.bool).view(-1)
        pairs = torch.cat([self._amp_state, obs[self.amp_cfg.obs_group]], dim=-1)
        style = self.discriminator.style_reward(pairs, self.amp_cfg.style_reward_coef) * valid
        self.replay.insert(pairs[valid])
        self._style_sum += style.sum().item()
        self._style_count += style.numel()
        lerp = self.amp_cfg.task_reward_lerp
        super().process_env_step(obs, (1.0 - lerp) * style + lerp * rewards, dones, extras)

    def update(self) -> dict[str, float]:
        loss_dict = super().update()
        loss_dict.update(self._update_discriminator())
        loss_dict["amp_style_reward"] = self._style_sum / max(self._style_count, 1)
        self._style_sum, self._style_count = 0.0, 0
        return loss_dict

    def _update_discriminator(self) -> dict[str, float]:
        steps = self.num_learning_epochs * self.num_mini_batches
        totals: dict[str, float] = {}
        empty = torch.tensor(float(self.replay.size == 0), device=self.device)
        if self.is_multi_gpu:  # every rank steps, or none: a rank alone in an all-reduce would wait for ever
            torch.distributed.all_reduce(empty, op=torch.distributed.ReduceOp.MAX)
        if empty.item():
            return totals
        n = self.amp_cfg.batch_size
        for _ in range(steps):
            expert = self.expert[torch.randint(0, len(self.expert), (n,), device=self.device)]
            loss, stats = self.discriminator.loss(expert, self.replay.sample(n), self.amp_cfg.grad_penalty)
            self.disc_optimizer.zero_grad()
            loss.backward()
            average_gradients(self.discriminator)  # under torchrun: the ranks' mean, as PPO's own
            self.disc_optimizer.step()
            for k, v in stats.items():
                totals[k] = totals.get(k, 0.0) + v / steps
        return totals

    def broadcast_parameters(self) -> None:
        super().broadcast_parameters()
        broadcast_module(self.discriminator)

    def train_mode(self) -> None:
        super().train_mode()
        self.discriminator.train()

    def eval_mode(self) -> None:
        super().eval_mode()
        self.discriminator.eval()

    def save(self) -> dict:
        saved = super().save()
        saved["discriminator_state_dict"] = self.discriminator.state_dict()
        saved["discriminator_optimizer_state_dict"] = self.disc_optimizer.state_dict()
        saved["amp_cfg"] = asdict(self.amp_cfg)
        return saved

    def load(self, loaded_dict: dict, load_cfg: dict | None, strict: bool) -> bool:
        """As PPO.load; the discriminator loads with ``load_cfg=None`` or ``load_cfg["discriminator"]``."""
        load_iteration = super().load(loaded_dict, load_cfg, strict)
        if load_cfg is None or load_cfg.get("discriminator"):
            if "discriminator_state_dict" in loaded_dict:
                self.discriminator.load_state_dict(loaded_dict["discriminator_state_dict"], strict=strict)
                self.disc_optimizer.load_state_dict(loaded_dict["discriminator_optimizer_state_dict"])
            elif strict:
                raise KeyError("checkpoint has no discriminator; pass load_cfg without 'discriminator' to skip it")
        return load_iteration
