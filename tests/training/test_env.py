"""Teacher environment invariants, the symmetry tables, and the smoke preset training end to end."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from drivers.robot import ROBOT
from training.env import CommandConfig, EnvConfig, KuavoLocoEnv, mirror_augmentation
from training.rewards import REWARD_TERMS, RewardConfig
from training.terrain import TerrainConfig, TerrainGrid


@pytest.fixture(scope="module")
def env():
    torch.set_num_threads(1)
    e = KuavoLocoEnv(EnvConfig(num_envs=12, episode_s=1.0, terrain=TerrainConfig(levels=2), nthread=1))
    yield e
    e.close()


def test_shapes_and_groups(env):
    obs = env.get_observations()
    assert obs["policy"].shape == (12, env.obs_dim) and obs["amp"].shape == (12, 59)
    assert sum(t.dim for t in env.terms) == env.obs_dim
    assert env.num_actions == 26 and env.max_episode_length == 50


def test_resets_stand_robots_on_the_home_pose_of_the_robot_description(env):
    from sim_hw.mjcf import home_qpos

    ids = np.array([0, 5])
    env._reset_envs(ids)
    for i in ids:
        qpos = env.state[i, env.layout.qpos]
        ground = float(env.terrain.scene.height_at(qpos[:1], qpos[1:2])[0])
        yaw = 2.0 * np.arctan2(qpos[6], qpos[3])  # Rz(yaw) Ry(pitch): w = cy cp, z = sy cp
        assert np.allclose(qpos, home_qpos(ROBOT, (qpos[0], qpos[1]), yaw, ground + 0.01), atol=1e-12)


def test_step_rewards_finite_and_timeouts_reset(env):
    rng = torch.Generator().manual_seed(0)
    saw_timeout = False
    for _ in range(60):
        obs, rew, dones, extras = env.step(torch.randn(12, 26, generator=rng) * 0.3)
        assert torch.isfinite(obs["policy"]).all() and torch.isfinite(rew).all()
        saw_timeout |= bool(extras["time_outs"].any())
        assert (env.episode_length_buf[dones] == 0).all()  # done envs restart
    assert saw_timeout
    for name in RewardConfig().weights:
        assert np.isfinite(env.episode_sums[name]).all(), name


def test_reward_config_rejects_unknown_terms():
    with pytest.raises(ValueError, match="unknown reward terms"):
        RewardConfig(weights={"fly": 1.0}).validate()
    assert set(RewardConfig().weights) <= set(REWARD_TERMS)


def test_mirror_is_an_involution_and_matches_joint_ranges(env):
    obs = env.get_observations()
    twice = env.mirror_obs_array(env.mirror_obs_array(obs["policy"]))
    torch.testing.assert_close(twice, obs["policy"])
    aug_obs, aug_act = mirror_augmentation(env, obs, torch.ones(12, 26))
    assert aug_obs.batch_size[0] == 24 and aug_act.shape == (24, 26)
    lo, hi = ROBOT.lower * ROBOT.mirror_sign, ROBOT.upper * ROBOT.mirror_sign
    np.testing.assert_allclose(np.minimum(lo, hi)[ROBOT.mirror_perm], ROBOT.lower)
    np.testing.assert_allclose(np.maximum(lo, hi)[ROBOT.mirror_perm], ROBOT.upper)


def test_mirrored_state_gives_mirrored_observation(env):
    """Spawn a robot at a mirrored pose and compare observations term by term (the proprioceptive part)."""
    q = ROBOT.default_q.copy()
    q[:6] += [0.1, 0.05, -0.2, 0.3, -0.1, 0.05]  # bend the left leg only
    qm = (q * ROBOT.mirror_sign)[ROBOT.mirror_perm]
    ids = np.array([0, 1])
    env._reset_envs(ids)
    for i, pose in zip(ids, (q, qm)):
        env.state[i, env.layout.qpos][7:] = pose
        env.state[i, env.layout.qpos][:2] = (0.0, 0.0)
    env.commands[ids] = [[0.5, 0.3], [0.5, -0.3]]
    env._refresh_views(ids)
    obs = env._observations()["policy"][:2]
    mirrored = env.mirror_obs_array(obs[:1])
    offset = 0
    for t in env.terms:
        if t.name in ("command", "joint_pos", "projected_gravity"):
            torch.testing.assert_close(mirrored[0, offset:offset + t.dim], obs[1, offset:offset + t.dim],
                                       atol=1e-5, rtol=0)
        offset += t.dim


def test_gain_curriculum_applies_to_every_variant(env):
    env.set_gain_blend(0.0)
    np.testing.assert_allclose(env.variants[0].actuator_gainprm[:, 0], ROBOT.kp)
    env.set_gain_blend(1.0)
    np.testing.assert_allclose(env.variants[0].actuator_gainprm[:, 0], ROBOT.hold_kp)


def test_terrain_grid_origins_sit_on_their_tiles():
    g = TerrainGrid.build(TerrainConfig(levels=3))
    assert g.origins.shape == (3, 6, 2)
    stairs = g.cfg.types.index("stairs_down")
    x, y = g.origins[2, stairs]
    assert g.scene.height_at(x, y) > 0.1  # stairs_down spawns on its platform


def test_pyramid_stairs_replace_the_stairs_down_tiles_only_and_ship_in_the_teacher_presets():
    from training.teacher import PRESETS

    flights, pyramids = (TerrainGrid.build(TerrainConfig(levels=3, pyramid_stairs=p)) for p in (False, True))
    stairs = flights.cfg.types.index("stairs_down")
    x, y = flights.origins[2, stairs]
    behind = np.array([x - 1.65, y])  # behind the start platform: a drop to the ground, or the last tread (level 2)
    assert flights.scene.height_at(*behind) == 0.0 and pyramids.scene.height_at(*behind) == pytest.approx(0.14)
    assert np.array_equal(flights.origins, pyramids.origins)
    same = [b for b in flights.scene.boxes if f"T{stairs}_" not in b.name]
    assert same == [b for b in pyramids.scene.boxes if f"T{stairs}_" not in b.name]
    assert all(PRESETS[p]["env"]["terrain"].pyramid_stairs for p in ("cpu", "paper"))


def test_hills_replace_the_up_tiles_and_the_slopes_only_and_ship_in_the_teacher_presets():
    from training.teacher import PRESETS

    cliffs, hills = (TerrainGrid.build(TerrainConfig(levels=3, hills=h)) for h in (False, True))
    up = [cliffs.cfg.types.index(k) for k in ("stairs_up", "slope_up")]
    for t in up:  # 1.5 m past the goal on the landing: a drop to the ground before, the way down now
        x, y = cliffs.goals[2, t] + (1.5, 0.0)
        top = hills.scene.height_at(*hills.goals[2, t])
        assert cliffs.scene.height_at(x, y) == 0.0 and 0.0 < hills.scene.height_at(x, y) < top
    down = cliffs.cfg.types.index("slope_down")
    for lvl in (1, 2):  # 10 cm behind and beside the platform a robot met a wall or a drop; now a slope
        top = hills.scene.height_at(*hills.origins[lvl, down])
        for dxy in ((-1.1, 0.0), (0.0, 1.9), (0.0, -1.9)):
            x, y = cliffs.origins[lvl, down] + dxy
            assert cliffs.scene.height_at(x, y) == 0.0 and 0.0 < hills.scene.height_at(x, y) < top
        assert hills.scene.height_at(*(hills.origins[lvl, down] + (0.0, 2.0))) == 0.0  # the row beside is untouched
    assert len(hills.scene.frustums) == 6 and not cliffs.scene.frustums  # both slopes, three levels each
    slope_up = cliffs.cfg.types.index("slope_up")
    for side in (1.9, -1.9):  # beside the landing: a drop before, a slope down now
        x, y = cliffs.goals[2, slope_up] + (0.0, side)
        assert cliffs.scene.height_at(x, y) == 0.0 and hills.scene.height_at(x, y) > 0.0
    assert hills.scene.extent[0] < cliffs.scene.extent[0]  # level 0's back slope reaches behind the grid's old edge
    assert np.array_equal(cliffs.origins, hills.origins)
    changed = (*up, down)
    same = [b for b in cliffs.scene.boxes if not any(f"T{t}_" in b.name for t in changed)]
    assert same == [b for b in hills.scene.boxes if not any(f"T{t}_" in b.name for t in changed)]
    assert all(PRESETS[p]["env"]["terrain"].hills for p in ("cpu", "paper"))


def test_smoke_preset_trains_end_to_end(tmp_path):
    from training.teacher import train_teacher

    ckpt = train_teacher("smoke", tmp_path / "teacher", iterations=2, nthread=1)
    data = torch.load(ckpt, weights_only=False)
    assert data["iter"] >= 1 and "actor_state_dict" in data and "discriminator_state_dict" in str(list(data))
    # another seed draws other terrain types at construction: the checkpoint's must win
    ckpt2 = train_teacher("smoke", tmp_path / "teacher", iterations=3, resume=True, nthread=1, seed=1)
    data2 = torch.load(ckpt2, weights_only=False)
    assert data2["iter"] > data["iter"]
    # every robot keeps its terrain type (and so the level it reached there) across the resume
    assert data2["infos"]["tile_types"] == data["infos"]["tile_types"]
    assert len(data2["infos"]["levels"]) == len(data["infos"]["tile_types"])


def test_command_curriculum_widens_once_per_window_on_good_tracking():
    e = KuavoLocoEnv(EnvConfig(num_envs=4, episode_s=1.0, terrain=TerrainConfig(levels=1), nthread=1,
                               gain_blend_window=8))
    try:
        w = e.cfg.rewards.weights["tracking_lin_vel"]
        start = e.vx_max
        ids = np.arange(4)
        e.episode_length_buf[:] = 50  # 1 s lived at 50 Hz
        e._terminated = np.zeros(4, dtype=bool)
        e.episode_sums["tracking_lin_vel"][:] = 0.5 * w  # mean kernel 0.5 < exp(-0.236^2 / 0.25) = 0.8: poor
        e._update_curriculum(ids)
        e._update_curriculum(ids)  # a full window of 8 poor episodes
        assert e.vx_max == start
        e.episode_sums["tracking_lin_vel"][:] = 0.9 * w  # a short episode that tracked well: 0.9 per second
        e._update_curriculum(ids)
        assert e.vx_max == start  # half a window: no decision yet
        e._update_curriculum(ids)
        assert e.vx_max == pytest.approx(start + 0.05)  # one step per window, not per call
    finally:
        e.close()


@pytest.mark.parametrize("rule", ["survival", "distance"])
def test_terrain_curriculum_promotes_by_its_rule(rule):
    """Survival: a robot that lived its episode out goes up, one that fell down, however far it walked;
    distance (legged_gym's): up after half a tile, down after under a quarter of the commanded distance."""
    e = KuavoLocoEnv(EnvConfig(num_envs=4, episode_s=1.0, terrain=TerrainConfig(levels=2), nthread=1, level_rule=rule))
    try:
        ids = np.arange(4)
        e.level[:] = 0
        e.base_pos[:, :2] = e.spawn_xy  # nobody moved
        e.commands[:, 0] = 0.5
        e._terminated = np.array([True, False, True, False])  # every other episode ended in a fall
        e._update_curriculum(ids)
        e._update_curriculum(ids)
        if rule == "survival":
            np.testing.assert_array_equal(e.level, [0, 1, 0, 1])  # capped at level 1 of 2
        else:
            assert (e.level == 0).all()  # standing still is no progress, fall or not
    finally:
        e.close()
    with pytest.raises(ValueError, match="level_rule must be one of"):
        KuavoLocoEnv(EnvConfig(num_envs=2, terrain=TerrainConfig(levels=1), nthread=1, level_rule="height"))


def test_progress_rule_promotes_robots_past_their_tiles_feature_and_demotes_those_sent_there_that_stop():
    """Robots told to walk straight at 1 m/s for 6 s on a stairs-up tile (its goal 3.7 m ahead): robot 0 walks over the flight to the
    tile's goal, robot 1 stops at the first riser and walks along it, robot 2 falls on the flight, robot 5 falls past the
    goal (off the landing, say): up, down, down, up. Robot 3 stops too but was told to turn, robot 4 to stand: neither is
    judged, both stay."""
    e = KuavoLocoEnv(EnvConfig(num_envs=6, episode_s=8.0, terrain=TerrainConfig(types=("stairs_up",), levels=3),
                               nthread=1, level_rule="progress"))
    try:
        ids = np.arange(6)
        e.level[:] = 1
        e.tile_type[:] = 0
        e._reset_envs(ids)
        e.commands[:] = [[1.0, 0.0]] * 3 + [[1.0, 0.5], [0.0, 0.0], [1.0, 0.0]]
        start = e._last_xy[:] = e.terrain.origins[1, 0]  # the tile's start (spawns scatter +-0.3 m about it)
        goal_ahead = e.terrain.goals[1, 0, 0] - e.terrain.origins[1, 0, 0]
        for k in range(1, 301):  # 6 s at 50 Hz
            e.base_pos[:, :2] = start
            e.base_pos[[0, 5], 0] += (goal_ahead + 0.1) * k / 300  # over the flight to the goal
            e.base_pos[2, 0] += 2.0 * k / 300  # onto the flight
            e.base_pos[[1, 3], 0] += 1.3
            e.base_pos[1, 1] += 1.5 * k / 300  # along the riser
            e._track_progress()
        np.testing.assert_allclose(e.commanded_m, [6.0] * 4 + [0.0, 6.0])
        np.testing.assert_allclose(e.max_turn, [0.0] * 3 + [3.0, 0.0, 0.0])
        np.testing.assert_array_equal(e.crossed(ids), [True, False, False, False, False, True])
        e._terminated = np.array([False, False, True, False, False, True])
        e._update_curriculum(ids)
        np.testing.assert_array_equal(e.level, [2, 0, 0, 1, 1, 2])
    finally:
        e.close()


def test_type_weights_place_robots_by_their_shares_and_bad_weights_are_refused():
    cfg = EnvConfig(num_envs=40, episode_s=1.0, terrain=TerrainConfig(levels=1), nthread=1,
                    type_weights=(0.0, 1.0, 3.0, 0.0, 0.0, 0.0))
    e = KuavoLocoEnv(cfg)
    try:
        kinds = {cfg.terrain.types[t] for t in e.tile_type}
        assert kinds == {"stairs_up", "stairs_down"}
        assert (e.tile_type == cfg.terrain.types.index("stairs_down")).sum() > 20  # 3 of 4 expected
    finally:
        e.close()
    for bad in [(1.0, 1.0), (1.0, -1.0, 1.0, 1.0, 1.0, 1.0), (0.0,) * 6, (float("nan"),) * 6]:
        with pytest.raises(ValueError, match="type_weights must be 6 finite weights"):
            KuavoLocoEnv(EnvConfig(num_envs=2, terrain=TerrainConfig(levels=1), nthread=1, type_weights=bad))


def test_swing_clearance_asks_a_swing_foot_to_clear_the_riser_ahead_and_nothing_on_flat_ground(env):
    saved = {k: getattr(env, k).copy() for k in ("phase", "commands", "feet_pos", "yaw")}
    try:
        types = env.cfg.terrain.types
        riser_x, y = env.terrain.origins[1, types.index("stairs_up")] + (1.5, 0.0)  # level 1's first rise
        rise = float(env.terrain.scene.height_at(riser_x + 0.05, y))
        flat_x, flat_y = env.terrain.origins[1, types.index("flat")]
        env.phase[:], env.yaw[:] = 0.25, 0.0  # the left foot is mid-swing, the right one in stance
        env.commands[:] = (0.5, 0.0)  # vx, wz
        lift = float(env.ref.foot_heights(env.phase[:1], env.commands[:1, 0], env.commands[:1, 1])[0, 0])
        env.feet_pos[:] = (flat_x, flat_y, lift)  # both feet at the reference height over flat ground
        env.feet_pos[0, 0] = (riser_x - 0.1, y, lift)  # env 0: the swing sole 10 cm before the rise
        env.feet_pos[1, 1] = (riser_x - 0.1, y, 0.0)  # env 1: the stance foot there (no swing, no ask)
        env.commands[2] = 0.0  # env 2: told to stand, nothing asked
        env.feet_pos[2, 0] = (riser_x - 0.1, y, lift)
        value = REWARD_TERMS["swing_clearance"](env, None)
        assert rise > 0.05
        assert value[0] == pytest.approx(min(rise, 0.2), abs=1e-6)  # lift over the tread, not over the floor
        assert value[1] == 0.0 and value[2] == 0.0 and (value[3:] == 0.0).all()
    finally:
        for k, v in saved.items():
            getattr(env, k)[:] = v


def test_straight_commands_take_their_share_and_bad_shares_are_refused():
    def commands(fraction: float) -> np.ndarray:
        e = KuavoLocoEnv(EnvConfig(num_envs=200, episode_s=1.0, terrain=TerrainConfig(levels=1), nthread=1,
                                   commands=CommandConfig(standing_fraction=0.0, straight_fraction=fraction,
                                                          initial_wz_max=1.0)))
        try:
            e._resample_commands(np.arange(200))
            return e.commands.copy()
        finally:
            e.close()

    assert (np.abs(commands(1.0)[:, 1]) <= 0.2).all()
    share = (np.abs(commands(0.5)[:, 1]) <= 0.2).mean()
    assert 0.45 < share < 0.75  # half straight, plus the uniform draws that land within 0.2 (a tenth of the rest)
    assert (np.abs(commands(0.0)[:, 1]) > 0.5).mean() > 0.35  # uniform over +-1
    for bad in [dict(straight_fraction=1.5), dict(standing_fraction=-0.1), dict(straight_wz=0.0)]:
        with pytest.raises(ValueError, match="straight_fraction|straight_wz"):
            KuavoLocoEnv(EnvConfig(num_envs=2, terrain=TerrainConfig(levels=1), nthread=1,
                                   commands=CommandConfig(**bad)))


def test_heading_hold_steers_a_walking_robot_back_to_its_drawn_heading_and_leaves_standing_robots_alone():
    """Robots 0-2 are told (0.6 m/s, 0 rad/s), robot 3 (0.6, 0.4), robot 4 to stand. Robot 0 keeps its heading, robot 1
    has turned 90 deg left, robot 2 1 rad right, robot 3 keeps the heading it was told to turn to, robot 4 turned too."""
    e = KuavoLocoEnv(EnvConfig(num_envs=5, episode_s=4.0, terrain=TerrainConfig(levels=1), nthread=1,
                               commands=CommandConfig(heading_gain=0.5, resample_s=(100.0, 100.0))))
    try:
        e._reset_envs(np.arange(5))
        e._refresh_views(np.arange(5))
        e.commands[:] = [[0.6, 0.0]] * 3 + [[0.6, 0.4], [0.0, 0.0]]
        yaw0 = e.yaw.copy()
        e._hold_heading()  # the first hold after a draw takes the robots' headings as the targets
        np.testing.assert_allclose(e.commands[:, 1], [0.0, 0.0, 0.0, 0.4, 0.0])
        dt = e.cfg.policy_dt
        for k in range(1, 51):  # 1 s
            e.yaw = yaw0 + np.array([0.0, np.pi / 2, -1.0, 0.4 * k * dt, 2.0])
            e._hold_heading()
        np.testing.assert_allclose(e.commands[:, 1], [0.0, -np.pi / 4, 0.5, 0.4, 0.0], atol=1e-9)
        e._track_progress()  # the hold is not part of what the robot was told to turn
        np.testing.assert_allclose(e.commanded_turn, [0.0, 0.0, 0.0, 0.4 * dt, 0.0], atol=1e-9)
        e.yaw = yaw0 + np.array([0.0, np.pi, 0.0, 0.0, 0.0])  # 180 deg off: the hold is clipped to the wz range
        e._hold_heading()
        assert abs(e.commands[1, 1]) == pytest.approx(1.0)
        e._resample_commands(np.array([1]))  # a new draw forgets the old target
        e._hold_heading()
        assert e.heading_correction[1] == 0.0
    finally:
        e.close()
    with pytest.raises(ValueError, match="heading_gain"):
        KuavoLocoEnv(EnvConfig(num_envs=2, terrain=TerrainConfig(levels=1), nthread=1,
                               commands=CommandConfig(heading_gain=-1.0)))


def test_the_gain_curriculum_on_flat_counts_only_flat_robots_falls():
    """Robots on the terrain tiles fall about half the time by the terrain curriculum's design; counted,
    they hold the blend short of the policy gains for good."""
    e = KuavoLocoEnv(EnvConfig(num_envs=4, episode_s=1.0, terrain=TerrainConfig(types=("flat", "stairs_up"), levels=1),
                               nthread=1, gain_blend_window=4, gain_blend_terrain="flat", gain_blend_start=0.5))
    try:
        ids = np.arange(4)
        e.tile_type[:] = [0, 0, 1, 1]  # two on flat, two on stairs
        e._terminated = np.array([False, False, True, True])  # only the stairs robots fell
        e._update_curriculum(ids)
        assert e.gain_blend == pytest.approx(0.5)  # 2 of a 4-episode window
        e._update_curriculum(ids)
        assert e.gain_blend == pytest.approx(0.45)  # 4 flat episodes, none fell: one step towards the policy gains
        e._terminated = np.array([True, False, False, False])
        e._update_curriculum(ids)
        e._update_curriculum(ids)
        assert e.gain_blend == pytest.approx(0.45)  # a flat fall in four: 25 % > 15 %, no step
    finally:
        e.close()
    with pytest.raises(ValueError, match="gain_blend_terrain"):
        KuavoLocoEnv(EnvConfig(num_envs=2, terrain=TerrainConfig(levels=1), nthread=1, gain_blend_terrain="stairs"))


def test_arms_follow_the_reference_swing_when_active_and_held_arm_teachers_are_handed_them(tmp_path):
    import math

    from training.env import ARMS
    from training.teacher import activate_arms, train_teacher

    e = KuavoLocoEnv(EnvConfig(num_envs=2, episode_s=1.0, terrain=TerrainConfig(levels=1), nthread=1,
                               residual_reference=True, arms_active=True))
    try:
        e.commands[:, 0] = 0.8
        e.phase[:] = [0.1, 0.6]
        ref = e.ref.joint_targets(e.phase, e.commands[:, 0], e.commands[:, 1])
        np.testing.assert_allclose(e.action_origin()[:, ARMS], ref[:, ARMS])
        assert np.ptp(e.action_origin()[:, ARMS], axis=0).max() > 0.05  # the shoulders swing opposite ways
    finally:
        e.close()
    ckpt = train_teacher("smoke", tmp_path / "t", iterations=1, nthread=1)
    from rsl_rl.runners import OnPolicyRunner

    from training.teacher import env_config, train_config

    env = KuavoLocoEnv(env_config("smoke", nthread=1))
    try:
        runner = OnPolicyRunner(env, train_config("smoke"), log_dir=None, device="cpu")
        runner.load(str(ckpt))
        with torch.no_grad():
            runner.alg.actor.distribution.log_std_param[ARMS] = 20.0  # what PPO's entropy bonus does to unused outputs
        activate_arms(runner)
        std = runner.alg.actor.distribution.log_std_param.exp()
        assert torch.allclose(std[ARMS], torch.full((14,), 0.2)) and std[:12].max() < 1.0
        with torch.no_grad():
            out = runner.alg.actor(env.get_observations())
        assert float(out[:, ARMS].abs().max()) == 0.0
        assert float(runner.alg.actor.obs_normalizer._std.min()) > 1e-6
    finally:
        env.close()
    assert not math.isnan(float(std.sum()))


@pytest.mark.parametrize("bad", [dict(fall_height=True), dict(fall_height=0.0), dict(air_time_fraction="x"),
                                 dict(low_speed_fraction=1.5), dict(clearance_lookahead=(0.0, 0.9)),
                                 dict(clearance_lookahead=()), dict(tracking_ang_sigma=float("nan")),
                                 dict(contact_force_limit=-1.0), dict(moving_command=-0.1)])
def test_reward_parameters_and_fall_thresholds_are_validated(bad):
    with pytest.raises(ValueError, match="rewards"):
        RewardConfig(**bad).validate()


def test_the_teacher_observation_table_matches_what_its_terms_read():
    from training.env import ObsTerm, teacher_obs_terms

    e = KuavoLocoEnv(EnvConfig(num_envs=3, episode_s=1.0, terrain=TerrainConfig(levels=1), nthread=1))
    try:
        terms = teacher_obs_terms(e.scan_grid)
        assert [t.value(e).shape for t in terms] == [(3, t.dim) for t in terms]
        assert sum(t.dim for t in terms) == e.obs_dim == e.get_observations()["policy"].shape[1]
        wrong = ObsTerm("command", 3, np.arange(3), np.ones(3), lambda env: env.commands)
        with pytest.raises(ValueError, match="'command' read shape"):
            wrong.value(e)
    finally:
        e.close()
