"""Export a student to TorchScript with its contract and golden observation->action pairs embedded,
and load it back refusing anything that does not match.

The file is self-describing: ``_extra_files`` carries ``contract.json``, ``golden.json`` (a few
seeded observations with the actions the exporting process computed) and ``provenance.json``.
The loader checks the contract against the robot description and the contract the runtime
expects, re-runs every golden pair (tolerance 1e-5), and raises ``ContractError`` listing exactly
what differs. Nothing arms on a policy that fails any check.
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from drivers.robot import ROBOT, RobotDescription
from policy.contract import DEFAULT_CONTRACT, PolicyContract

GOLDEN_TOLERANCE = 1e-5
_EXTRA = ("contract.json", "golden.json", "provenance.json")


class ContractError(RuntimeError):
    def __init__(self, problems: list[str]):
        super().__init__("policy refused: " + "; ".join(problems))
        self.problems = problems


def golden_inputs(contract: PolicyContract, n: int = 4, seed: int = 0) -> list[tuple[torch.Tensor, ...]]:
    """Seeded, plausible observations (one per pair) spanning the clip ranges of each group."""
    g = torch.Generator().manual_seed(seed)
    out = []
    for _ in range(n):
        out.append((torch.randn(1, contract.proprio_size, generator=g).clamp(-3, 3),
                    torch.rand(1, *contract.height_scan_shape, generator=g) * 2.0 + 0.8,
                    torch.rand(1, *contract.depth_shape, generator=g) - 0.5))
    return out


def export_policy(model: torch.nn.Module, path: str | Path, contract: PolicyContract = DEFAULT_CONTRACT,
                  provenance: dict[str, Any] | None = None, n_golden: int = 4) -> Path:
    """Script ``model`` and write it atomically with contract, golden pairs and provenance."""
    path = Path(path)
    model = model.eval().cpu()
    scripted = torch.jit.script(model)
    golden = []
    with torch.no_grad():
        for inputs in golden_inputs(contract, n_golden):
            action = scripted(*inputs)
            golden.append({"inputs": [x.flatten().tolist() for x in inputs], "action": action.flatten().tolist()})
    files = {"contract.json": contract.to_json(), "golden.json": json.dumps(golden),
             "provenance.json": json.dumps(provenance or {}, default=str)}
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.jit.save(scripted, str(tmp), _extra_files=files)
    os.replace(tmp, path)
    return path


@dataclass
class LoadedPolicy:
    module: torch.jit.ScriptModule
    contract: PolicyContract
    provenance: dict[str, Any]
    path: Path

    def __call__(self, proprio: torch.Tensor, height_scan: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
        return self.module(proprio, height_scan, depth)


def load_policy(path: str | Path, expected: PolicyContract = DEFAULT_CONTRACT,
                robot: RobotDescription = ROBOT) -> LoadedPolicy:
    """Load and verify an exported policy; raise ``ContractError`` on any mismatch."""
    path = Path(path)
    if not path.is_file():
        raise ContractError([f"{path}: no such policy file"])
    files = {k: "" for k in _EXTRA}
    try:
        module = torch.jit.load(str(path), map_location="cpu", _extra_files=files)
    except Exception as e:  # truncated or not TorchScript: refuse, do not crash the caller
        raise ContractError([f"{path}: not a loadable TorchScript file ({type(e).__name__}: {str(e)[:120]})"]) from None
    problems: list[str] = []
    try:
        contract = PolicyContract.from_json(files["contract.json"])
    except Exception as e:
        raise ContractError([f"{path}: missing or unreadable contract.json ({e})"]) from None
    problems += [f"contract {p}" for p in expected.differences(contract)]
    problems += [f"robot {p}" for p in contract.check_robot(robot)]
    try:
        golden = json.loads(files["golden.json"])
    except json.JSONDecodeError:
        golden = []
    if not golden:
        problems.append("no golden observation->action pairs embedded")
    shapes = ((1, contract.proprio_size), (1, *contract.height_scan_shape), (1, *contract.depth_shape))
    module.eval()
    with torch.no_grad():
        for i, pair in enumerate(golden):
            try:
                inputs = [torch.tensor(v, dtype=torch.float32).reshape(s) for v, s in zip(pair["inputs"], shapes)]
                action = module(*inputs).flatten().numpy()
            except Exception as e:
                problems.append(f"golden pair {i}: the policy cannot run on contract-shaped inputs ({type(e).__name__})")
                break
            expected_action = np.asarray(pair["action"], dtype=np.float32)
            if action.shape != expected_action.shape:
                problems.append(f"golden pair {i}: action size {action.shape[0]} != {expected_action.shape[0]}")
                continue
            err = float(np.abs(action - expected_action).max())
            if err > GOLDEN_TOLERANCE:
                problems.append(f"golden pair {i}: max action error {err:.2e} > {GOLDEN_TOLERANCE:g}")
    if problems:
        raise ContractError(problems)
    try:
        provenance = json.loads(files["provenance.json"] or "{}")
    except json.JSONDecodeError:
        provenance = {}
    return LoadedPolicy(module, contract, provenance, path)
