"""The paper's student network: an elevation CNN and a depth CNN, features concatenated with the
proprioceptive terms, then a shared MLP [512, 256, 128] -> 26 actions (appendix "Network").

Plain ``torch.nn`` so it scripts to TorchScript as is; ``forward(proprio, height_scan, depth)``
is the signature the exporter, loader and runtime use.
"""
from __future__ import annotations

import torch
from torch import nn

from policy.contract import DEFAULT_CONTRACT, PolicyContract


def conv_encoder(in_hw: tuple[int, int], channels: tuple[int, ...], out_dim: int) -> nn.Sequential:
    layers: list[nn.Module] = []
    c_in = 1
    for c in channels:
        layers += [nn.Conv2d(c_in, c, kernel_size=3, padding=1), nn.ELU(), nn.MaxPool2d(2, ceil_mode=True)]
        c_in = c
    h, w = in_hw
    for _ in channels:
        h, w = (h + 1) // 2, (w + 1) // 2
    layers += [nn.Flatten(), nn.Linear(c_in * h * w, out_dim), nn.ELU()]
    return nn.Sequential(*layers)


HIDDEN = (512, 256, 128)
SCAN_FEATURES = 64
DEPTH_FEATURES = 64


def scan_encoder(contract: PolicyContract) -> nn.Sequential:
    return conv_encoder(contract.height_scan_shape[1:], (16, 32), SCAN_FEATURES)


def depth_encoder(contract: PolicyContract) -> nn.Sequential:
    return conv_encoder(contract.depth_shape[1:], (16, 32, 32), DEPTH_FEATURES)


class StudentNet(nn.Module):
    """Parameter names (``scan_encoder``, ``depth_encoder``, ``mlp.<i>``) are shared with Stage 2's
    ``training.finetune.StudentActor``, so weights move between the two by ``load_state_dict``."""

    def __init__(self, contract: PolicyContract = DEFAULT_CONTRACT, hidden: tuple[int, ...] = HIDDEN):
        super().__init__()
        self.scan_encoder = scan_encoder(contract)
        self.depth_encoder = depth_encoder(contract)
        dims = [contract.proprio_size + SCAN_FEATURES + DEPTH_FEATURES, *hidden]
        mlp: list[nn.Module] = []
        for a, b in zip(dims[:-1], dims[1:]):
            mlp += [nn.Linear(a, b), nn.ELU()]
        mlp.append(nn.Linear(dims[-1], len(contract.joint_names)))
        self.mlp = nn.Sequential(*mlp)

    def forward(self, proprio: torch.Tensor, height_scan: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
        z = torch.cat([proprio, self.scan_encoder(height_scan), self.depth_encoder(depth)], dim=-1)
        return self.mlp(z)
