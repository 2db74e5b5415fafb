"""Physics behind a small interface: N robots stepped with per-substep controls, state in and out.

CPU backend: native MuJoCo through ``mujoco.rollout`` (one call per policy step, ``nstep`` =
decimation, threads release the GIL). Each env can have its own model variant (domain
randomisation of masses, friction, gains); all variants share one size signature. A GPU backend
(MuJoCo Warp) implements the same three methods over device arrays.
"""
from __future__ import annotations

from typing import Protocol, Sequence

import mujoco
import mujoco.rollout
import numpy as np


class PhysicsBackend(Protocol):
    nstate: int
    nsensor: int

    def step(self, state: np.ndarray, control: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Advance every env from ``state`` (N, nstate) under ``control`` (N, nstep, nu).

        Returns the state after each substep (N, nstep, nstate) and sensors (N, nstep, nsensor)."""

    def set_variants(self, env_ids: np.ndarray, variant_ids: np.ndarray) -> None:
        """Assign model variants to envs (applied from the next step)."""


class StateLayout:
    """Offsets of qpos and qvel inside a ``mjSTATE_FULLPHYSICS`` vector (components are stored in bit order)."""

    SPEC = mujoco.mjtState.mjSTATE_FULLPHYSICS

    def __init__(self, model: mujoco.MjModel):
        size = lambda spec: mujoco.mj_stateSize(model, spec)  # noqa: E731
        s = mujoco.mjtState
        self.nstate = size(self.SPEC)
        self.qpos = slice(size(s.mjSTATE_TIME), size(s.mjSTATE_TIME) + model.nq)
        start = size(s.mjSTATE_TIME | s.mjSTATE_QPOS)
        self.qvel = slice(start, start + model.nv)


class RolloutBackend:
    def __init__(self, variants: Sequence[mujoco.MjModel], num_envs: int, nstep: int, nthread: int = 2):
        self.variants = list(variants)
        base = self.variants[0]
        self.layout = StateLayout(base)
        self.nstate = self.layout.nstate
        self.nsensor = base.nsensordata
        self.nstep = nstep
        self.num_envs = num_envs
        self.variant_of_env = np.arange(num_envs) % len(self.variants)
        self._models = [self.variants[k] for k in self.variant_of_env]
        self._rollout = mujoco.rollout.Rollout(nthread=nthread)
        self._datas = [mujoco.MjData(base) for _ in range(max(1, nthread))]
        self._state_out = np.zeros((num_envs, nstep, self.nstate))
        self._sens_out = np.zeros((num_envs, nstep, self.nsensor))

    def set_variants(self, env_ids: np.ndarray, variant_ids: np.ndarray) -> None:
        self.variant_of_env[env_ids] = variant_ids
        for i, k in zip(env_ids, variant_ids):
            self._models[i] = self.variants[k]

    def step(self, state: np.ndarray, control: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        self._rollout.rollout(self._models, self._datas, state, control, nstep=self.nstep,
                              state=self._state_out, sensordata=self._sens_out, skip_checks=True)
        return self._state_out, self._sens_out

    def close(self) -> None:
        self._rollout.close()
