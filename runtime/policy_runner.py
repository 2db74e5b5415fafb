"""Steady-rate TorchScript inference for the 50 Hz tick: one intra-op thread, preallocated tensors, warm-up."""
from __future__ import annotations

import time

import numpy as np
import torch

from policy.contract import PolicyContract, assemble
from policy.export import LoadedPolicy


class PolicyRunner:
    def __init__(self, policy: LoadedPolicy, threads: int = 1, warmup: int = 50):
        torch.set_num_threads(threads)
        self.policy = policy
        self.contract: PolicyContract = policy.contract
        c = self.contract
        self._obs = {"proprio": np.zeros((1, c.proprio_size), np.float32),
                     "height_scan": np.zeros((1, *c.height_scan_shape), np.float32),
                     "depth": np.zeros((1, *c.depth_shape), np.float32)}
        self._tensors = {k: torch.from_numpy(v) for k, v in self._obs.items()}  # share memory with _obs
        self.last_action = np.zeros(len(c.joint_names))
        self.warmup_ms = self._warm_up(warmup)

    def _warm_up(self, n: int) -> float:
        t0 = time.perf_counter()
        with torch.inference_mode():
            for _ in range(n):
                self.policy(self._tensors["proprio"], self._tensors["height_scan"], self._tensors["depth"])
        return (time.perf_counter() - t0) / max(1, n) * 1e3

    @property
    def proprio(self) -> np.ndarray:
        """The proprioceptive observation of the last inference (the flight recorder keeps it)."""
        return self._obs["proprio"][0]

    def reset(self) -> None:
        """At the start of WALK (an episode start in training): no last action."""
        self.last_action[:] = 0.0

    def infer(self, **measurements: np.ndarray) -> np.ndarray:
        """Assemble the observation (``policy.contract.assemble``), run the policy, return the action."""
        assemble(self.contract, last_action=self.last_action[None], out=self._obs, **measurements)
        with torch.inference_mode():
            action = self.policy(self._tensors["proprio"], self._tensors["height_scan"], self._tensors["depth"])
        a = action.numpy()[0].astype(np.float64)
        if not np.all(np.isfinite(a)):
            raise FloatingPointError("policy produced a non-finite action")
        self.last_action[:] = a
        return a

    def targets(self, action: np.ndarray) -> np.ndarray:
        return self.contract.targets(action)
