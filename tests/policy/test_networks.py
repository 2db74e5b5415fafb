"""The student network's encoders: pooling before the ELU gives the outputs of the paper's order
(conv, ELU, pool) with the same weights, and the parameter names of both orders are the same."""
from __future__ import annotations

import torch
from torch import nn

from policy.networks import StudentNet, conv_encoder


def _elu_then_pool(pooled_first: nn.Sequential) -> nn.Sequential:
    """The same layers in the paper's order: each (conv, pool, ELU) stage as (conv, ELU, pool)."""
    layers = list(pooled_first)
    out = []
    i = 0
    while i < len(layers):
        if isinstance(layers[i], nn.Conv2d):
            out += [layers[i], layers[i + 2], layers[i + 1]]
            i += 3
        else:
            out.append(layers[i])
            i += 1
    return nn.Sequential(*out)


def test_pooling_before_the_elu_changes_nothing_but_the_cost() -> None:
    torch.manual_seed(0)
    for hw, channels in (((18, 32), (16, 32, 32)), ((17, 11), (16, 32))):
        enc = conv_encoder(hw, channels, 64)
        assert isinstance(enc[1], nn.MaxPool2d) and isinstance(enc[2], nn.ELU)
        paper = _elu_then_pool(enc)
        assert [k for k, _ in enc.named_parameters()] == [k for k, _ in paper.named_parameters()]
        x = torch.randn(256, 1, *hw) * 3
        assert torch.equal(enc(x), paper(x))  # ELU is monotonic: exactly the same numbers


def test_the_shipped_students_weights_give_its_actions_in_this_order() -> None:
    """The shipped student was exported with the ELU before the pool: its weights in today's network give
    the actions its TorchScript file gives (the same golden inputs the loader checks)."""
    from pathlib import Path

    from policy.contract import DEFAULT_CONTRACT
    from policy.export import golden_inputs

    shipped = torch.jit.load(str(Path(__file__).resolve().parents[2] / "policy" / "weights" / "student.pt"))
    net = StudentNet().eval()
    net.load_state_dict(shipped.state_dict())
    with torch.no_grad():
        for inputs in golden_inputs(DEFAULT_CONTRACT, 8):
            torch.testing.assert_close(net(*inputs), shipped(*inputs), rtol=0, atol=1e-6)
