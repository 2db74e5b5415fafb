"""The paper's student network: an elevation CNN and a depth CNN, features concatenated with the
proprioceptive terms, then a shared MLP [512, 256, 128] -> 26 actions (appendix "Network").

One addition to the paper's network, the guidance head: a small MLP from the same features to the
navigation guidance's (v, omega), trained in Stage 1 against DWA's command (the command the composite
teacher walks by) and fed, detached, into the action MLP with the features. The student thus has the
composite teacher's factorisation pi_lt(DWA(o), o): without it, behaviour cloning of 26 joint actions
weighed the small yaw component of the labels little next to the gait, and the student walked straight
to a wall and turned only on contact (6 of 16 held-out HIL detours arrived; docs/experiment_record.md).

Plain ``torch.nn`` so it scripts to TorchScript as is; ``forward(proprio, height_scan, depth)``
is the signature the exporter, loader and runtime use.
"""
from __future__ import annotations

import torch
from torch import nn

from policy.contract import DEFAULT_CONTRACT, PolicyContract


def conv_encoder(in_hw: tuple[int, int], channels: tuple[int, ...], out_dim: int) -> nn.Sequential:
    """Conv 3x3 -> max-pool 2x2 -> ELU per stage, then a linear layer to ``out_dim``.

    The pool comes before the ELU: the ELU is monotonic, so max(ELU(a), ELU(b)) = ELU(max(a, b)) and the
    output is the same, with the ELU run on a quarter of the elements (the depth CNN is most of a
    DAgger step). Neither layer has parameters, so the parameter names are those of the other order."""
    layers: list[nn.Module] = []
    c_in = 1
    for c in channels:
        layers += [nn.Conv2d(c_in, c, kernel_size=3, padding=1), nn.MaxPool2d(2, ceil_mode=True), nn.ELU()]
        c_in = c
    h, w = in_hw
    for _ in channels:
        h, w = (h + 1) // 2, (w + 1) // 2
    layers += [nn.Flatten(), nn.Linear(c_in * h * w, out_dim), nn.ELU()]
    return nn.Sequential(*layers)


HIDDEN = (512, 256, 128)
SCAN_FEATURES = 64
DEPTH_FEATURES = 64
GUIDANCE_HIDDEN = 64
GUIDANCE_DIM = 2  # (v, omega) of the navigation guidance


def scan_encoder(contract: PolicyContract) -> nn.Sequential:
    return conv_encoder(contract.height_scan_shape[1:], (16, 32), SCAN_FEATURES)


def depth_encoder(contract: PolicyContract) -> nn.Sequential:
    return conv_encoder(contract.depth_shape[1:], (16, 32, 32), DEPTH_FEATURES)


def guidance_head(in_dim: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(in_dim, GUIDANCE_HIDDEN), nn.ELU(), nn.Linear(GUIDANCE_HIDDEN, GUIDANCE_DIM))


class StudentNet(nn.Module):
    """Parameter names (``scan_encoder``, ``depth_encoder``, ``guidance_head``, ``mlp.<i>``) are shared with
    Stage 2's ``training.finetune.StudentActor``, so weights move between the two by ``load_state_dict``."""

    def __init__(self, contract: PolicyContract = DEFAULT_CONTRACT, hidden: tuple[int, ...] = HIDDEN):
        super().__init__()
        self.scan_encoder = scan_encoder(contract)
        self.depth_encoder = depth_encoder(contract)
        features = contract.proprio_size + SCAN_FEATURES + DEPTH_FEATURES
        self.guidance_head = guidance_head(features)
        dims = [features + GUIDANCE_DIM, *hidden]
        mlp: list[nn.Module] = []
        for a, b in zip(dims[:-1], dims[1:]):
            mlp += [nn.Linear(a, b), nn.ELU()]
        mlp.append(nn.Linear(dims[-1], len(contract.joint_names)))
        self.mlp = nn.Sequential(*mlp)

    def forward(self, proprio: torch.Tensor, height_scan: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
        return self.act_and_guide(proprio, height_scan, depth)[0]

    def act_and_guide(self, proprio: torch.Tensor, height_scan: torch.Tensor,
                      depth: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Actions and the guidance estimate (v, omega) that they were conditioned on."""
        z = torch.cat([proprio, self.scan_encoder(height_scan), self.depth_encoder(depth)], dim=-1)
        guidance = self.guidance_head(z)
        return self.mlp(torch.cat([z, guidance.detach()], dim=-1)), guidance
