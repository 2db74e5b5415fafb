"""The physics backends: training's rollout of position actuators and the HIL emulator's explicit drives."""
from __future__ import annotations

import mujoco
import numpy as np
import pytest

from drivers.robot import ROBOT
from sim_hw.mjcf import build_mjcf
from sim_hw.scenes import build_scene
from training.physics_backend import EmulatorDriveBackend, RolloutBackend, StateLayout


def _position_model(dt: float = 0.005) -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_string(build_mjcf(ROBOT, build_scene("flat"), "position", dt))


def _home_state(model: mujoco.MjModel, n: int) -> np.ndarray:
    d = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, d, model.key("home").id)
    state = np.zeros(mujoco.mj_stateSize(model, StateLayout.SPEC))
    mujoco.mj_getState(model, d, state, StateLayout.SPEC)
    return np.tile(state, (n, 1))


def _hold_home(backend, model: mujoco.MjModel, steps: int) -> np.ndarray:
    state = _home_state(model, backend.num_envs)
    control = np.tile(model.key("home").ctrl, (backend.num_envs, backend.nstep, 1))
    for _ in range(steps):
        states, _ = backend.step(state, control)
        state = states[:, -1].copy()
    return state


def test_emulator_drives_hold_the_home_pose_like_the_position_actuators():
    model = _position_model()
    layout = StateLayout(model)
    rollout = RolloutBackend([model], 1, 4, nthread=1)
    emulator = EmulatorDriveBackend([model], 1, 4)
    a, b = _hold_home(rollout, model, 50), _hold_home(emulator, model, 50)  # 1 s
    rollout.close()
    qa, qb = a[0, layout.qpos], b[0, layout.qpos]
    assert qb[2] > 0.7 and abs(qa[2] - qb[2]) < 0.005  # both stand (home 0.86 m, settled 0.79 m), alike
    assert np.abs(qa[7:] - qb[7:]).max() < 0.01


def test_emulator_drives_take_the_variants_gains_as_they_are_now():
    model = _position_model()
    emulator = EmulatorDriveBackend([model], 1, 4)
    model.actuator_gainprm[:, 0] = 0.0  # the gain curriculum writes the variants in place
    model.actuator_biasprm[:, 1:3] = 0.0
    state = _hold_home(emulator, model, 50)
    assert state[0, StateLayout(model).qpos][2] < 0.6  # no stiffness: it collapses


def test_emulator_drives_need_a_whole_number_of_substeps():
    with pytest.raises(ValueError, match="not a multiple"):
        EmulatorDriveBackend([_position_model(0.0025)], 1, 4, emulator_dt=0.001)
