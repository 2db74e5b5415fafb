"""The MJCF agrees with the robot description, and the robot stands under the PD law."""
from __future__ import annotations

import mujoco
import numpy as np
import pytest

from drivers.joint_bus import JointCommand
from drivers.kinematics import foot_corners, link_frames, standing_base_pose
from drivers.robot import ROBOT, RobotDescription
from sim_hw.mjcf import build_mjcf, home_qpos
from sim_hw.physics import EmulatedRobot


@pytest.fixture(scope="module")
def model() -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_string(build_mjcf())


def test_joint_names_and_order_match_description(model):
    names = [model.joint(i).name for i in range(1, model.njnt)]  # 0 is the free joint
    assert names == list(ROBOT.joint_names)
    assert list(model.actuator_trntype) == [mujoco.mjtTrn.mjTRN_JOINT] * 28
    assert [model.joint(model.actuator_trnid[i, 0]).name for i in range(model.nu)] == list(ROBOT.joint_names)


def test_ranges_effort_and_joint_properties_match(model):
    rng = model.jnt_range[1:]
    np.testing.assert_allclose(rng[:, 0], ROBOT.lower)
    np.testing.assert_allclose(rng[:, 1], ROBOT.upper)
    np.testing.assert_allclose(model.actuator_ctrlrange[:, 1], ROBOT.effort_limit)
    np.testing.assert_allclose(model.dof_armature[6:], ROBOT.armature)
    np.testing.assert_allclose(model.dof_frictionloss[6:], ROBOT.static_friction)
    np.testing.assert_allclose(model.dof_damping[6:], ROBOT.viscous_friction)


def test_position_actuators_implement_the_pd_gains():
    m = mujoco.MjModel.from_xml_string(build_mjcf(actuators="position", timestep=0.005))
    np.testing.assert_allclose(m.actuator_gainprm[:, 0], ROBOT.kp)
    np.testing.assert_allclose(-m.actuator_biasprm[:, 2], ROBOT.kd)
    np.testing.assert_allclose(m.actuator_forcerange[:, 1], ROBOT.effort_limit)


def test_total_mass_within_one_percent_of_documented(model):
    total = float(model.body_subtreemass[0])
    assert abs(total - ROBOT.documented_total_mass) / ROBOT.documented_total_mass < 0.01


def test_right_side_mirrors_left():
    for i in range(6):
        left, right = ROBOT.joints[i], ROBOT.joints[6 + i]
        if left.axis in "xz":
            assert (right.lower, right.upper) == pytest.approx((-left.upper, -left.lower))
        else:
            assert (right.lower, right.upper) == pytest.approx((left.lower, left.upper))
        # Leju's right thigh and shank are up to 1.2 g lighter than the left's
        assert right.inertial.mass == pytest.approx(left.inertial.mass, rel=1e-3)


def _link_inertial(link: str):
    return ROBOT.torso if link == "base_link" else next(j.inertial for j in ROBOT.joints if j.child == link)


@pytest.mark.parametrize("link", ["base_link", "leg_l3_link", "leg_r3_link", "zarm_l4_link", "zarm_r4_link",
                                  "zarm_r7_link"])
def test_body_inertias_are_the_full_tensors_of_the_description(model, link: str):
    """MuJoCo keeps principal moments and axes; rebuilt, they are the description's tensor, products included."""
    inertial, body = _link_inertial(link), model.body(link)
    axes = np.zeros(9)
    mujoco.mju_quat2Mat(axes, body.iquat)
    axes = axes.reshape(3, 3)
    tensor = axes @ np.diag(body.inertia) @ axes.T
    assert np.abs(inertial.tensor - np.diag(np.diag(inertial.tensor))).max() > 1e-5  # products that matter
    np.testing.assert_allclose(tensor, inertial.tensor, rtol=0.0, atol=1e-9)
    np.testing.assert_allclose(body.ipos, inertial.com, rtol=0.0, atol=1e-9)
    assert body.mass[0] == pytest.approx(inertial.mass)


def test_right_links_sit_where_lejus_urdf_puts_them(model):
    """The right ankle and wrist from Leju's right-side origins (biped_s45.urdf), not the left's mirror."""
    urdf = {  # sums of the URDF joint origins at q = 0, base frame
        "leg_r6_link": (-0.0024999 - 4.88006581e-05 + 1.47138573e-04 + 1.19806051e-04, -0.087,
                        -0.066 - 0.1287 - 0.283999983 - 0.345999979),
        "zarm_r6_link": (-0.017499853 + 0.02 - 0.02 + 0.0, -0.2927, 0.4245 - 0.2837 - 0.127037274 - 0.106462726),
    }
    frames = link_frames(np.zeros(ROBOT.num_joints))
    d = mujoco.MjData(model)
    d.qpos[:] = 0.0
    d.qpos[3] = 1.0
    mujoco.mj_kinematics(model, d)
    for link, expected in urdf.items():
        left = frames[link.replace("_r", "_l", 1)][1]
        assert abs(left[0] - expected[0]) > 1e-4  # the left's mirror would be 0.2 mm off
        np.testing.assert_allclose(frames[link][1], expected, rtol=0.0, atol=1e-6)
        np.testing.assert_allclose(d.body(link).xpos - d.body("base_link").xpos, expected, rtol=0.0, atol=1e-6)
    # and the numpy FK and MuJoCo agree on the whole right side at a random pose
    q = np.random.default_rng(0).uniform(ROBOT.lower, ROBOT.upper)
    d.qpos[7:] = q
    mujoco.mj_kinematics(model, d)
    frames = link_frames(q)
    for j in ROBOT.joints:
        if j.name.startswith(("leg_r", "zarm_r")):
            np.testing.assert_allclose(d.body(j.child).xpos - d.body("base_link").xpos, frames[j.child][1],
                                       rtol=0.0, atol=1e-9, err_msg=j.child)
            np.testing.assert_allclose(d.body(j.child).xmat.reshape(3, 3), frames[j.child][0], atol=1e-9)


def test_named_sites_and_camera(model):
    for site in ("imu", "lidar", "depth_camera", "l_foot", "r_foot", "l_foot_toe", "l_foot_heel", "r_foot_toe"):
        assert model.site(site).id >= 0
    assert model.site("imu").bodyid[0] == model.body("base_link").id
    assert model.body(model.site("depth_camera").bodyid[0]).name == "zhead_2_link"
    assert model.camera("depth_camera").id >= 0


@pytest.mark.parametrize("mount, link", [("torso", "base_link"), ("head", "zhead_2_link")])
def test_lidar_mount_is_configurable(mount: str, link: str):
    m = mujoco.MjModel.from_xml_string(build_mjcf(ROBOT.with_lidar_mount(mount)))
    assert m.body(m.site("lidar").bodyid[0]).name == link
    assert abs(m.body_subtreemass[0] - ROBOT.documented_total_mass) < 1e-6 + 0.01 * ROBOT.documented_total_mass


def test_wrong_configuration_is_rejected():
    with pytest.raises(ValueError, match="LiDAR mount"):
        ROBOT.with_lidar_mount("knee")
    with pytest.raises(ValueError):
        build_mjcf(actuators="velocity")


def test_home_keyframe_puts_level_soles_on_the_ground(model):
    d = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, d, 0)
    mujoco.mj_forward(model, d)
    for side in "lr":
        for tag in ("toe", "heel"):
            assert abs(d.site(f"{side}_foot_{tag}").xpos[2]) < 1e-3
    # the numpy FK (drivers.kinematics) and MuJoCo agree on the foot corners in the base frame
    base_r = d.body("base_link").xmat.reshape(3, 3)
    base_p = d.body("base_link").xpos
    toe_mj = base_r.T @ (d.site("l_foot_toe").xpos - base_p)
    corners = foot_corners("l", ROBOT.default_q)
    toe_fk = corners[:2].mean(axis=0)
    np.testing.assert_allclose(toe_mj, toe_fk, atol=1e-9)


def test_stands_ten_seconds_under_pd_at_default_pose():
    sim = EmulatedRobot("flat")
    r = ROBOT
    z = np.zeros(r.num_joints)
    hold = JointCommand(r.default_q.copy(), z, r.hold_kp.copy(), r.hold_kd.copy(), z)
    for _ in range(500):  # 10 s at 1 kHz, a fresh command every 20 ms like the runtime's 50 Hz tick
        sim.drives.accept(hold, sim.time)
        sim.step(20)
        assert not sim.fallen()
    predicted_height, _ = standing_base_pose()
    assert abs(sim.data.qpos[2] - predicted_height) < 0.02
    assert np.abs(sim.data.qpos[7:] - r.default_q).max() < 0.1


def test_policy_gains_alone_cannot_hold_the_pose():
    """Documents why hold gains exist: the policy's ankle kp is below the inverted pendulum's stiffness."""
    sim = EmulatedRobot("flat")
    r = ROBOT
    z = np.zeros(r.num_joints)
    soft = JointCommand(r.default_q.copy(), z, r.kp.copy(), r.kd.copy(), z)
    for _ in range(250):
        sim.drives.accept(soft, sim.time)
        sim.step(20)
    assert sim.fallen()


def test_torso_mass_variant():
    from drivers.robot import S49_TORSO_MASS

    s49: RobotDescription = ROBOT.with_torso_mass(S49_TORSO_MASS)
    m = mujoco.MjModel.from_xml_string(build_mjcf(s49))
    assert abs(m.body_subtreemass[0] - s49.documented_total_mass) / s49.documented_total_mass < 0.01
    assert home_qpos(s49)[2] == pytest.approx(home_qpos()[2])
