"""The committed Menagerie-style model is the generator's output, and it loads and stands as the
emulator's model does."""
from __future__ import annotations

import mujoco
import numpy as np

from drivers.robot import ROBOT
from sim_hw.mjcf import load_model
from sim_hw.models import MODEL_DIR, model_files


def test_the_committed_model_files_are_what_the_generator_writes():
    for name, text in model_files().items():
        committed = (MODEL_DIR / name).read_text()
        assert committed == text, f"{name} differs from the generator: run python -m sim_hw.models"


def test_the_scene_opens_with_the_robot_floor_and_home_pose():
    m = mujoco.MjModel.from_xml_path(str(MODEL_DIR / "scene.xml"))
    emu = load_model()
    assert (m.nq, m.nv, m.nu, m.nkey) == (emu.nq, emu.nv, ROBOT.num_joints, 1)
    assert m.geom("floor").type == mujoco.mjtGeom.mjGEOM_PLANE
    np.testing.assert_allclose(m.body_subtreemass[0], emu.body_subtreemass[0])
    names = [m.joint(i).name for i in range(1, m.njnt)]
    assert names == list(ROBOT.joint_names)
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, 0)
    mujoco.mj_forward(m, d)
    assert d.qpos[2] > 0.7 and not np.isnan(d.qacc).any()
