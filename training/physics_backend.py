"""Physics behind a small interface: N robots stepped with per-substep controls, state in and out.

CPU backend: native MuJoCo through ``mujoco.rollout`` (one call per policy step, ``nstep`` =
decimation, threads release the GIL). Each env can have its own model variant (domain
randomisation of masses, friction, gains); all variants share one size signature. The MuJoCo Warp
backend (``training.physics_warp.WarpBackend``, ``physics="warp"``) implements the same three methods
over one batch of worlds on a Warp device (a CUDA GPU, or Warp's CPU device); it is imported lazily,
so nothing else here needs mujoco-warp.
"""
from __future__ import annotations

import copy
from typing import Protocol, Sequence

import mujoco
import mujoco.rollout
import numpy as np

from drivers.pd_law import pd_torque
from drivers.robot import ROBOT


PHYSICS = ("rollout", "emulator", "warp")  # the backends an env can be built on (``EnvConfig.physics``)
TRAINING_PHYSICS = ("rollout", "warp")  # fast enough to train on (the emulator's 1 kHz drives are for evaluation)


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


class EmulatorDriveBackend:
    """The HIL emulator's drive physics behind the backend interface: a sim-to-sim check in training's envs.

    Each variant becomes a torque-actuated copy stepped at ``emulator_dt`` (1 kHz, as ``sim_hw.physics``
    does), with the joint torques of ``drivers.pd_law.pd_torque`` (torque-speed roll-off included) from
    the variant's current gains and force limits every physics step. ``mujoco.rollout`` runs open-loop
    controls only, and this PD needs the state of every millisecond, so it is a Python loop per env:
    about 1 ms per env and policy step, for evaluation, not training.
    """

    def __init__(self, variants: Sequence[mujoco.MjModel], num_envs: int, nstep: int, emulator_dt: float = 0.001):
        self.variants = list(variants)  # training's position-actuated models: the source of gains and limits
        base = self.variants[0]
        ratio = base.opt.timestep / emulator_dt
        if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
            raise ValueError(f"training dt {base.opt.timestep} s is not a multiple of the emulator's {emulator_dt} s")
        self.substeps = int(round(ratio))
        self._motor_models = [self._torque_twin(m, emulator_dt) for m in self.variants]
        self.layout = StateLayout(base)
        self.nstate, self.nsensor, self.nstep, self.num_envs = self.layout.nstate, base.nsensordata, nstep, num_envs
        self.variant_of_env = np.arange(num_envs) % len(self.variants)
        self._data = mujoco.MjData(self._motor_models[0])
        self._velocity_limit = ROBOT.velocity_limit
        self._zero = np.zeros(base.nu)  # no velocity target, no feed-forward torque
        self._state_out = np.zeros((num_envs, nstep, self.nstate))
        self._sens_out = np.zeros((num_envs, nstep, self.nsensor))

    @staticmethod
    def _torque_twin(model: mujoco.MjModel, dt: float) -> mujoco.MjModel:
        twin = copy.deepcopy(model)
        twin.opt.timestep = dt
        twin.actuator_gainprm[:] = 0.0
        twin.actuator_gainprm[:, 0] = 1.0
        twin.actuator_biasprm[:] = 0.0
        twin.actuator_ctrllimited[:] = 0
        return twin

    def set_variants(self, env_ids: np.ndarray, variant_ids: np.ndarray) -> None:
        self.variant_of_env[env_ids] = variant_ids

    def step(self, state: np.ndarray, control: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        d, spec, vel_limit, zero = self._data, StateLayout.SPEC, self._velocity_limit, self._zero
        for i in range(self.num_envs):
            k = self.variant_of_env[i]
            source, model = self.variants[k], self._motor_models[k]
            kp, kd = source.actuator_gainprm[:, 0], -source.actuator_biasprm[:, 2]
            effort = source.actuator_forcerange[:, 1]
            mujoco.mj_setState(model, d, state[i], spec)
            for s in range(self.nstep):
                for _ in range(self.substeps):
                    d.ctrl[:] = pd_torque(control[i, s], d.qpos[7:], zero, d.qvel[6:], kp, kd, zero, effort, vel_limit)
                    mujoco.mj_step(model, d)
                mujoco.mj_getState(model, d, self._state_out[i, s], spec)
                self._sens_out[i, s] = d.sensordata
        return self._state_out, self._sens_out

    def close(self) -> None:
        pass
