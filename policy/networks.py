"""The paper's student network: an elevation CNN and a depth CNN, features concatenated with the
proprioceptive terms, then a shared MLP [512, 256, 128] -> 26 actions (appendix "Network").

Plain ``torch.nn`` so it scripts to TorchScript as is; ``forward(proprio, height_scan, depth)``
is the signature the exporter, loader and runtime use.
"""
from __future__ import annotations

import torch
from torch import nn

from policy.contract import DEFAULT_CONTRACT, PolicyContract


def _conv_encoder(in_hw: tuple[int, int], channels: tuple[int, ...], out_dim: int) -> nn.Sequential:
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


class StudentNet(nn.Module):
    def __init__(self, contract: PolicyContract = DEFAULT_CONTRACT, hidden: tuple[int, ...] = (512, 256, 128),
                 scan_features: int = 64, depth_features: int = 64):
        super().__init__()
        self.scan_encoder = _conv_encoder(contract.height_scan_shape[1:], (16, 32), scan_features)
        self.depth_encoder = _conv_encoder(contract.depth_shape[1:], (16, 32, 32), depth_features)
        dims = [contract.proprio_size + scan_features + depth_features, *hidden]
        mlp: list[nn.Module] = []
        for a, b in zip(dims[:-1], dims[1:]):
            mlp += [nn.Linear(a, b), nn.ELU()]
        mlp.append(nn.Linear(dims[-1], len(contract.joint_names)))
        self.mlp = nn.Sequential(*mlp)

    def forward(self, proprio: torch.Tensor, height_scan: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
        z = torch.cat([proprio, self.scan_encoder(height_scan), self.depth_encoder(depth)], dim=-1)
        return self.mlp(z)
