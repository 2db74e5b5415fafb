"""The planned reference gait: exact IK of our legs, standing at zero command, symmetric alternating
steps whose length follows the command, a small committed dataset, and a MuJoCo replay that walks."""
from __future__ import annotations

import numpy as np
import pytest

from drivers.kinematics import link_frames
from drivers.robot import ROBOT
from training.make_reference_gait import DEFAULT_PATH, replay
from training.reference_gait import ReferenceGait, generate_dataset, leg_ik, rotation

GAIT = ReferenceGait()
DEFAULT = ROBOT.default_q[:26]
# joints whose sign flips under the left/right mirror (rotations about x or z)
_MIRROR = np.ones(26)
for side in range(2):
    _MIRROR[6 * side + np.array([0, 1, 5])] = -1.0
for side in range(2):
    _MIRROR[12 + 7 * side + np.array([1, 2, 4, 5])] = -1.0


def _full(q26: np.ndarray) -> np.ndarray:
    return np.concatenate([q26, ROBOT.default_q[26:]])


def _swap_sides(q: np.ndarray) -> np.ndarray:
    """Left-right mirror of (N, 26) joint angles: swap the sides, flip roll/yaw signs."""
    swapped = np.concatenate([q[:, 6:12], q[:, 0:6], q[:, 19:26], q[:, 12:19]], axis=1)
    return swapped * _MIRROR


def _cmd(n: int, vx: float, wz: float) -> tuple[np.ndarray, np.ndarray]:
    return np.full(n, vx), np.full(n, wz)


def test_leg_ik_round_trips_random_poses_through_fk():
    rng = np.random.default_rng(0)
    worst = 0.0
    for _ in range(100):
        q = ROBOT.default_q.copy()
        q[:12] += rng.uniform(-0.3, 0.3, 12)
        q[[3, 9]] = rng.uniform(0.1, 1.5, 2)  # knees bent forward (the IK branch)
        frames = link_frames(q)
        for i, side in enumerate("lr"):
            r, p = frames[f"leg_{side}6_link"]
            sol = leg_ik(side, p[None], r[None])[0]
            np.testing.assert_allclose(sol, q[6 * i:6 * i + 6], atol=1e-9)
            q_sol = q.copy()
            q_sol[6 * i:6 * i + 6] = sol
            worst = max(worst, np.abs(link_frames(q_sol)[f"leg_{side}6_link"][1] - p).max())
    assert worst < 1e-3


@pytest.mark.parametrize("vx,wz", [(0.3, 0.0), (0.8, 0.0), (0.5, 0.8), (0.0, -1.0)])
def test_planned_feet_are_reached_with_level_soles(vx, wz):
    phase = np.linspace(0.0, 1.0, 24, endpoint=False)
    q = GAIT.joint_targets(phase, *_cmd(24, vx, wz))
    pos, yaw = GAIT.foot_positions(phase, *_cmd(24, vx, wz))
    to_heading = rotation(1, np.array(GAIT.base_pitch))
    for k in range(len(phase)):
        frames = link_frames(_full(q[k]))
        for i, side in enumerate("lr"):
            r, p = frames[f"leg_{side}6_link"]
            assert np.linalg.norm(to_heading @ p - pos[k, i]) < 1e-3
            np.testing.assert_allclose(to_heading @ r, rotation(2, yaw[k, i]), atol=1e-6)  # level, yawed sole


def test_zero_command_is_exactly_the_default_pose():
    phase = np.linspace(0.0, 1.0, 50, endpoint=False)
    zero = _cmd(50, 0.0, 0.0)
    np.testing.assert_allclose(GAIT.joint_targets(phase, *zero), np.broadcast_to(DEFAULT, (50, 26)), atol=1e-12)
    np.testing.assert_allclose(GAIT.joint_velocities(phase, *zero), 0.0, atol=1e-9)
    np.testing.assert_array_equal(GAIT.foot_heights(phase, *zero), 0.0)
    lin, ang = GAIT.base_velocity(phase, *zero)
    np.testing.assert_array_equal(lin, 0.0)
    np.testing.assert_array_equal(ang, 0.0)
    assert GAIT.base_height(*zero)[0] == GAIT.standing_height


def test_stance_and_swing_alternate():
    phase = np.linspace(0.0, 1.0, 100, endpoint=False)
    stance = GAIT.stance_mask(phase)
    np.testing.assert_array_equal(stance[:, 0], phase >= 0.5)
    np.testing.assert_array_equal(stance[:, 0], ~stance[:, 1])  # always exactly one foot down
    h = GAIT.foot_heights(phase)
    assert np.all(h[stance] == 0.0) and np.all(h[~stance] >= 0.0)
    assert np.isclose(h[:, 0].max(), GAIT.swing_height, rtol=1e-3) and np.argmax(h[:, 0]) == 25
    np.testing.assert_allclose(GAIT.foot_heights(phase + 0.5)[:, ::-1], h, atol=1e-12)


@pytest.mark.parametrize("vx,wz", [(0.4, 0.0), (0.8, 0.0), (0.4, 0.6)])
def test_left_at_phase_mirrors_right_half_a_cycle_later(vx, wz):
    phase = np.linspace(0.0, 1.0, 40, endpoint=False)
    q = GAIT.joint_targets(phase, *_cmd(40, vx, wz))
    q_mirror = _swap_sides(GAIT.joint_targets(phase + 0.5, *_cmd(40, vx, -wz)))
    # the robot itself is mirror-symmetric up to sub-mm hip pitch origin offsets
    np.testing.assert_allclose(q, q_mirror, atol=5e-3)


def test_stride_and_turn_per_step_follow_the_command():
    phase = np.linspace(0.5, 1.0, 101)  # the left stance
    travel = []
    for vx in (0.2, 0.4, 0.6, 0.8):
        pos, _ = GAIT.foot_positions(phase, *_cmd(101, vx, 0.0))
        travel.append(pos[0, 0, 0] - pos[-1, 0, 0])
        np.testing.assert_allclose(travel[-1], vx * GAIT.period / 2.0, rtol=1e-6)
    assert np.all(np.diff(travel) > 0)
    # turning: a stance foot yaws by wz * period / 2 relative to the pelvis, through the hip yaw
    q = GAIT.joint_targets(phase[[0, -1]], *_cmd(2, 0.0, 0.8))
    yaws = [np.arctan2(*link_frames(_full(qk))["leg_l6_link"][0][[1, 0], 0]) for qk in q]
    assert yaws[0] - yaws[1] == pytest.approx(0.8 * GAIT.period / 2.0, rel=0.02)
    assert abs(q[0, 1] - q[1, 1]) > 0.25


def test_arms_swing_against_the_same_side_leg_and_grow_with_speed():
    phase = np.linspace(0.0, 1.0, 80, endpoint=False)
    amp = []
    for vx in (0.3, 0.8):
        q = GAIT.joint_targets(phase, *_cmd(80, vx, 0.0))
        hip, shoulder, other = q[:, 2], q[:, 12], q[:, 19]
        assert np.corrcoef(hip, shoulder)[0, 1] < -0.5  # leg forward (hip pitch < 0) -> arm back
        assert np.corrcoef(shoulder, other)[0, 1] < -0.8  # the arms swing in counter-phase
        amp.append(np.ptp(shoulder))
    assert amp[1] > 2.0 * amp[0] > 0.1


def test_joint_velocities_match_the_motion():
    phase = np.linspace(0.0, 1.0, 401)
    cmd = _cmd(401, 0.6, 0.3)
    q = GAIT.joint_targets(phase, *cmd)
    qd = GAIT.joint_velocities(phase, *cmd)
    dt = GAIT.period / 400
    integral = np.concatenate([np.zeros((1, 26)), np.cumsum(0.5 * (qd[1:] + qd[:-1]) * dt, axis=0)])
    np.testing.assert_allclose(q - q[0], integral, atol=2e-3)
    assert np.all(q >= ROBOT.lower[:26]) and np.all(q <= ROBOT.upper[:26])


def test_committed_dataset_is_small_and_current():
    assert DEFAULT_PATH.stat().st_size < 2e6
    fresh = generate_dataset()
    with np.load(DEFAULT_PATH) as data:
        assert set(data.files) == set(fresh)
        for key in fresh:
            if fresh[key].dtype.kind == "f":
                np.testing.assert_allclose(data[key], fresh[key], atol=1e-6, err_msg=key)
            else:
                np.testing.assert_array_equal(data[key], fresh[key], err_msg=key)
    n = len(fresh["phase"])
    shapes = {"joint_pos": (n, 26), "joint_vel": (n, 26), "base_lin_vel": (n, 3), "base_ang_vel": (n, 3),
              "base_height": (n, 1), "command": (n, 2)}
    assert {k: fresh[k].shape for k in shapes} == shapes
    assert fresh["clip_command"][:, 0].min() == 0.0 and fresh["clip_command"][:, 0].max() == 1.0
    assert fresh["clip_command"][:, 1].min() == -1.0 and fresh["clip_command"][:, 1].max() == 1.0


def test_replay_in_mujoco_walks_the_planned_stride():
    """Position actuators (hold gains) at the reference targets, base held only in roll/pitch by a torque."""
    rep = replay(0.4, 0.0, seconds=3.2)
    assert abs(rep.progress_ratio - 1.0) < 0.3, rep
    assert abs(rep.stride_ratio - 1.0) < 0.3, rep
    assert rep.min_height > 0.8 and rep.joint_error_rms < 0.1
    turn = replay(0.0, 0.5, seconds=2.4)
    assert turn.yaw_rate == pytest.approx(0.5, rel=0.2) and turn.distance < 0.1
    still = replay(0.0, 0.0, seconds=1.6)
    assert still.distance < 0.01 and still.min_height > 0.85
