"""Training II: the navigation env, the composite teacher's labels, DAgger's aggregation, PPO + BC,
the smoke pipeline end to end (Stage 1 + Stage 2 + export + contract check) and the evaluation run."""
from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pytest
import torch

from policy.export import load_policy
from training.composite_teacher import TeacherCheckpoint
from training.distill import AggregatedDataset
from training.nav_env import KuavoNavEnv, NavConfig
from training.student import StudentRun, make_env, nav_config, train_student
from training.teacher import train_teacher
from training.terrain import TerrainConfig


def _not_json(token: str):
    """``json.loads(parse_constant=...)``: NaN and Infinity are Python's extension, not JSON."""
    raise AssertionError(f"{token} in a file meant to be JSON")


@pytest.fixture(scope="module")
def teacher_ckpt(tmp_path_factory):
    torch.set_num_threads(1)
    return train_teacher("smoke", tmp_path_factory.mktemp("teacher"), iterations=2, nthread=1)


@pytest.fixture(scope="module")
def env(teacher_ckpt):
    t = TeacherCheckpoint.read(teacher_ckpt)
    e = make_env(t, nav_config("smoke", t, seed=3, nthread=1, route=True))
    yield e
    e.close()


def test_checkpoint_records_how_the_teacher_acts(teacher_ckpt):
    t = TeacherCheckpoint.read(teacher_ckpt)
    assert t.preset == "smoke" and t.residual_reference and 0.0 <= t.gain_blend <= 1.0
    kp, _ = t.gains()
    assert kp.shape == (28,)


def test_student_groups_follow_the_contract(env):
    c = env.contract
    obs = env.get_observations()
    assert obs["proprio"].shape == (env.num_envs, c.proprio_size)
    assert obs["height_scan"].shape == (env.num_envs, *c.height_scan_shape)
    assert obs["depth"].shape == (env.num_envs, *c.depth_shape)
    assert obs["teacher_action"].shape == (env.num_envs, 26)
    assert obs["guidance"].shape == (env.num_envs, 2)
    np.testing.assert_array_equal(obs["guidance"].numpy(), env.commands.astype(np.float32))  # DWA's (v, omega)
    assert obs["critic"].shape[1] == obs["policy"].shape[1] + 4
    for k in ("proprio", "height_scan", "depth", "teacher_action", "guidance"):
        assert torch.isfinite(obs[k]).all(), k
    assert (obs["depth"] >= -0.5).all() and (obs["depth"] <= 0.5).all()
    time_left = obs["proprio"][:, -3] / 0.1  # before the gait clock, scale 0.1
    assert torch.allclose(time_left, torch.as_tensor(env.time_left(), dtype=torch.float32), atol=1e-4)


def test_teacher_scans_the_walkable_ground_and_the_student_the_obstacles_too(env):
    """The locomotion teacher never met obstacles in training (the guidance steers round them): its
    privileged scan reads the walkable ground, while the student's scan, like the robot's elevation map,
    holds whatever stands there."""
    obs = env.get_observations()
    offset = 0
    for term in env.terms:
        if term.name == "height_scan":
            break
        offset += term.dim
    scene = env.terrain.scene
    assert scene.obstacles() and not scene.walkable.obstacles()
    ground = env.scan_grid.sample(scene.walkable.height_at, env.base_pos, env.yaw)
    expected = env.scan_grid.encode(env.base_pos[:, 2], ground)
    np.testing.assert_allclose(obs["policy"][:, offset:offset + term.dim], expected, atol=1e-6)
    # a robot in front of an obstacle: only the student's scan sees it
    cx, cy, _ = scene.obstacle_circles()[0]
    kept = env.base_pos.copy(), env.yaw.copy()
    env.base_pos[0, :2], env.yaw[0] = (cx - 0.6, cy), 0.0
    moved = env._observations()
    pos, yaw = env.base_pos[:1], env.yaw[:1]
    full = env.scan_grid.encode(pos[:, 2], env.scan_grid.sample(scene.height_at, pos, yaw))[0]
    walk = env.scan_grid.encode(pos[:, 2], env.scan_grid.sample(scene.walkable.height_at, pos, yaw))[0]
    assert np.abs(full - walk).max() > 0.3
    np.testing.assert_allclose(moved["policy"][0, offset:offset + term.dim], walk, atol=1e-6)
    student = moved["height_scan"][0].reshape(-1).numpy()
    assert np.abs(student - full).max() < 0.5 * np.abs(student - walk).max()
    env.base_pos[:], env.yaw[:] = kept


def test_guidance_routes_to_each_episodes_goal(env):
    """The waypoint router plans for the goal and tile of each env's current episode (re-planned at reset)."""
    env.step(torch.zeros(env.num_envs, 26))
    env._reset_envs(np.array([0]))
    env.goal[0, :2] += 0.3  # as the evaluation's one-start figure does after the reset
    env._obs_calls = 0  # the next observation runs the guidance
    env._observations()
    np.testing.assert_array_equal(env.router.goal, env.goal[:, :2])
    np.testing.assert_array_equal(env.router.origin, env.terrain.origins[env.level, env.tile_type])
    assert not env._route_stale.any()


def test_uniform_levels_keep_every_difficulty_in_the_data_whatever_the_student_does():
    """Under the success curriculum failing robots sink to level 0; drawn uniformly, every level stays."""
    cfg = NavConfig(levels="uniform")
    cfg.env = replace(cfg.env, num_envs=48, nthread=1, terrain=TerrainConfig(types=("flat",), levels=3))
    env = KuavoNavEnv(cfg)
    try:
        ids = np.arange(env.num_envs)
        assert set(env.level.tolist()) == {0, 1, 2}  # the first episodes too
        env._terminated = np.ones(env.num_envs, dtype=bool)  # every episode ended in a fall
        for _ in range(2):
            env._update_curriculum(ids)
            assert set(env.level.tolist()) == {0, 1, 2}
        env.nav = replace(cfg, levels="curriculum")
        for _ in range(2):
            env._update_curriculum(ids)
        assert set(env.level.tolist()) == {0}
    finally:
        env.close()
    with pytest.raises(ValueError, match="levels must be one of"):
        KuavoNavEnv(replace(cfg, levels="random"))


def test_goals_on_up_tiles_lie_on_their_landing_and_elsewhere_as_before():
    types = ("stairs_up", "slope_up", "flat", "stairs_down")
    cfg = NavConfig(levels="uniform")
    cfg.env = replace(cfg.env, num_envs=200, nthread=1, terrain=TerrainConfig(types=types, levels=3))
    env = KuavoNavEnv(cfg)
    try:
        ahead = env.goal[:, 0] - env.terrain.origins[env.level, env.tile_type][:, 0]
        kind = np.asarray(types)[env.tile_type]
        up = np.isin(kind, ("stairs_up", "slope_up"))
        landing = env.terrain.goals[env.level, env.tile_type][:, 0] - env.terrain.origins[env.level, env.tile_type][:, 0]
        assert up.sum() > 50 and (~up).sum() > 50
        assert np.all(np.abs(ahead[up] - landing[up]) <= cfg.landing_goal_x)  # on the landing's middle metre
        ground = env.terrain.scene.height_at(env.goal[:, 0], env.goal[:, 1])
        top = env.terrain.scene.height_at(*env.terrain.goals[env.level, env.tile_type].T)
        raised = up & (env.level > 0)
        np.testing.assert_allclose(ground[raised], top[raised], atol=1e-9)  # as high as the landing's goal
        assert np.all(ground[raised] > 0.04)
        assert np.all((ahead[~up] >= cfg.goal_ahead[0]) & (ahead[~up] <= cfg.goal_ahead[1]))
    finally:
        env.close()
    with pytest.raises(ValueError, match="landing_goal_x"):
        KuavoNavEnv(replace(cfg, landing_goal_x=1.0))


def test_halts_move_the_goal_under_the_robot_with_a_fresh_budget_as_the_runtime_does():
    cfg = NavConfig(levels="uniform", halt_fraction=0.5, halt_after_s=0.1)
    cfg.env = replace(cfg.env, num_envs=24, nthread=1, terrain=TerrainConfig(types=("flat",), levels=2))
    env = KuavoNavEnv(cfg)
    try:
        halting = env.halt_step >= 0
        assert 4 <= halting.sum() <= 20 and np.all(env.halt_step[halting] >= 5)
        assert np.all(env.halt_step[halting] < env.budget_steps[halting])
        env.halt_step[halting] = 8  # all halts at the eighth step, for the test
        before = env.goal.copy()
        for _ in range(8):
            env.step(torch.zeros(env.num_envs, 26))
        pose = np.stack([env.base_pos[:, 0], env.base_pos[:, 1], env.yaw], 1)
        np.testing.assert_allclose(env.goal[halting], pose[halting])
        np.testing.assert_array_equal(env.goal[~halting], before[~halting])
        fresh = env.contract.default_time_budget(0.0)
        np.testing.assert_allclose(env.time_left()[halting], fresh)
        assert np.all(env.halt_step[halting] == -1)  # one halt an episode
        obs = env.get_observations()  # the student sees the goal where it stands, and the fresh budget
        np.testing.assert_allclose(obs["proprio"][halting, -3].numpy() / 0.1, fresh, atol=1e-4)
        assert np.all(env.goal_distance()[halting] < 1e-9)
        for _ in range(cfg.guidance_every):  # the guidance, run once since, commands a stop at the goal
            env.step(torch.zeros(env.num_envs, 26))
        near = halting & (env.goal_distance() < 0.3)
        assert near.sum() >= 4 and np.all(env.commands[near, :2] == 0.0)
    finally:
        env.close()
    for bad in (dict(halt_fraction=1.5), dict(halt_after_s=0.0)):
        with pytest.raises(ValueError, match="halt_fraction"):
            KuavoNavEnv(replace(cfg, **bad))


def test_goal_budgets_are_the_rule_plus_a_drawn_extra_within_bounds_and_the_cpu_preset_draws_them():
    from training.student import PRESETS

    cfg = NavConfig(levels="uniform", halt_fraction=0.0, extra_budget_s=(2.0, 10.0))
    cfg.env = replace(cfg.env, num_envs=64, nthread=1, terrain=TerrainConfig(types=("flat",), levels=1))
    env = KuavoNavEnv(cfg)
    try:
        dist = np.linalg.norm(env.goal[:, :2] - env.spawn_xy, axis=1)
        extra = env.time_left() - env.contract.default_time_budget(dist)
        assert np.all((extra >= 2.0 - 0.02) & (extra <= 10.0 + 0.02)), extra
        assert extra.max() - extra.min() > 4.0  # drawn, not fixed
        np.testing.assert_array_equal(env.episode_limit(), env.budget_steps)  # an episode runs to its own budget
    finally:
        env.close()
    assert PRESETS["cpu"]["extra_budget_s"] == (0.0, 16.0)
    assert NavConfig().extra_budget_s == (0.0, 0.0)  # evaluation keeps the paper's rule
    for bad in ((5.0, 1.0), (-1.0, 2.0), (0.0, float("inf")), (0.0, 500.0)):
        with pytest.raises(ValueError, match="extra_budget_s"):
            KuavoNavEnv(replace(cfg, extra_budget_s=bad))


def test_student_clock_is_the_phase_of_the_teachers_reference(env):
    """The teacher's actions ride on a phase-indexed reference: the student's gait clock must be that phase,
    step after step, whatever the guidance commands (the teacher env's clock rests at zero command)."""
    for _ in range(12):
        obs, *_ = env.step(torch.zeros(env.num_envs, 26))
        angle = 2 * np.pi * torch.as_tensor(env.phase, dtype=torch.float32)
        np.testing.assert_allclose(obs["proprio"][:, -2:], torch.stack([angle.sin(), angle.cos()], 1), atol=1e-5)
    steps = env.episode_length_buf.numpy()
    assert steps.max() >= 12
    np.testing.assert_allclose(env.phase, (steps * 0.02 / 0.8) % 1.0, atol=1e-9)


def test_depth_of_the_floor_matches_the_camera_geometry(env):
    """Straight down the optical axis of a level camera pitched by p at height h, the floor is h / sin(p) away."""
    h, pitch = 1.0, math.radians(30.0)
    c, s = math.cos(pitch), math.sin(pitch)
    # camera frame: x right, y up, -z forward; looking along +x world, pitched down by `pitch`
    forward, up = np.array([c, 0.0, -s]), np.array([s, 0.0, c])
    right = np.cross(forward, up)
    rot = np.stack([right, up, -forward], axis=1)
    pos = np.array([[-5.0, -20.0, h]])  # outside the terrain tiles: bare floor
    depth = env.raycaster.render(pos, rot[None])[0]
    hh, ww = depth.shape
    centre = depth[hh // 2 - 1:hh // 2 + 1, ww // 2 - 1:ww // 2 + 1].mean()
    assert abs(centre - h / s) < 0.08  # the four centre rays straddle the axis
    assert (depth[: hh // 4] == 0).sum() > 0 or depth[: hh // 4].min() > centre  # farther up the image


def test_teacher_label_reproduces_the_teacher_targets(env):
    """Stepping with the label in contract space gives the joint targets the teacher's own action gives."""
    obs = env.get_observations()
    label = obs["teacher_action"].clone()
    from tensordict import TensorDict

    residual = env.teacher(TensorDict({"policy": obs["policy"]}, batch_size=[env.num_envs])).numpy().copy()
    residual[:, 12:] = 0.0  # the arms are held at nominal in the teacher's training
    expected = np.clip(env.action_origin() + env.cfg.action_scale * residual, env.lower, env.upper)
    env.step(label)
    assert np.allclose(env.targets[:, :26], expected, atol=1e-5)


def test_reservoir_keeps_a_bounded_uniform_sample():
    ds = AggregatedDataset(1000, {"x": (1,)}, seed=0)
    for r in range(10):  # ten rounds of 1000 samples, each tagged with its round
        ds.add({"x": torch.full((1000, 1), float(r))})
    assert ds.size == 1000 and ds.seen == 10_000
    counts = np.bincount(ds.data["x"][:, 0].long().numpy(), minlength=10)
    assert counts.min() > 60 and counts.max() < 140  # ~100 per round, not only the last rounds


def test_dagger_fits_the_guidance_head_to_the_dwa_command(env):
    """Stage 1 trains the guidance head on the DWA labels: its error on the aggregated data falls, and
    the action MLP reads the estimate (changing the head's output changes the actions)."""
    import copy

    from policy.networks import StudentNet
    from training.distill import STUDENT_GROUPS, DAgger, DAggerConfig

    torch.manual_seed(0)
    student = StudentNet()
    untrained = copy.deepcopy(student)
    dagger = DAgger(env, student, DAggerConfig(steps_per_round=6, updates_per_round=30, batch_size=32,
                                               buffer_capacity=512, teacher_rounds=1))
    stats = dagger.round()
    data = dagger.dataset.sample(dagger.dataset.size)
    assert data["guidance"].abs().max() > 0.05  # the guidance commanded motion

    def guidance_error(net) -> float:
        with torch.no_grad():
            _, g = net.act_and_guide(*(data[k] for k in STUDENT_GROUPS))
        return torch.nn.functional.mse_loss(g, data["guidance"]).item()

    assert guidance_error(student) < 0.5 * guidance_error(untrained)
    assert math.isfinite(stats["guidance_loss"])
    with torch.no_grad():
        student.guidance_head[-1].bias.add_(torch.tensor([0.0, 1.0]))  # a hard turn
        turned = student(*(data[k][:4] for k in STUDENT_GROUPS))
        student.guidance_head[-1].bias.sub_(torch.tensor([0.0, 1.0]))
        assert (turned - student(*(data[k][:4] for k in STUDENT_GROUPS))).abs().max() > 1e-4


def test_smoke_pipeline_end_to_end_exports_a_checked_student(teacher_ckpt, tmp_path):
    path = train_student(StudentRun(teacher_ckpt, "smoke", tmp_path / "run", nthread=1))
    policy = load_policy(path)  # the loader's contract check and golden pairs
    prov = policy.provenance
    assert prov["stage1_rounds"] == 2 and prov["stage2_iterations"] == 2
    assert prov["update_time_s"]["dagger_minibatch_s"] > 0 and prov["update_time_s"]["ppo_bc_minibatch_s"] > 0
    assert (tmp_path / "run" / "stage1.pt").exists() and (tmp_path / "run" / "stage2.pt").exists()
    logged = [json.loads(line, parse_constant=_not_json)
              for line in (tmp_path / "run" / "stage1_log.jsonl").read_text().splitlines()]
    assert all(r["success"] is None or 0.0 <= r["success"] <= 1.0 for r in logged)
    assert [r["beta"] for r in logged] == [1.0, 0.0]  # DAgger: teacher first, then the student
    assert logged[1]["dataset"] > logged[0]["dataset"]  # aggregated, not replaced


@pytest.fixture(scope="module")
def no_stage2_student(teacher_ckpt, tmp_path_factory):
    """A smoke student without Stage 2 (trained once for the module: the ablation and the eval tests)."""
    run = tmp_path_factory.mktemp("s1")
    return run, train_student(StudentRun(teacher_ckpt, "smoke", run, "no_stage2", nthread=1))


def test_ablations_change_the_stages(teacher_ckpt, no_stage2_student, tmp_path):
    run, path = no_stage2_student
    assert load_policy(path).provenance.get("stage2_iterations") is None
    assert not (run / "stage2.pt").exists()
    path = train_student(StudentRun(teacher_ckpt, "smoke", tmp_path / "rl", "no_loco_teacher", nthread=1))
    assert load_policy(path).provenance.get("stage1_rounds") is None
    with pytest.raises(ValueError, match="unknown ablation"):
        StudentRun(teacher_ckpt, "smoke", tmp_path / "x", "no_everything")


def test_bc_term_pulls_the_actor_to_the_teacher(env):
    """PPOBC with lambda > 0 adds the BC loss; its gradient step reduces the action error on the batch."""
    import copy

    from rsl_rl.runners import OnPolicyRunner

    from training.student import stage2_config

    runner = OnPolicyRunner(env, copy.deepcopy(stage2_config("smoke", 5.0)), log_dir=None, device="cpu")
    alg = runner.alg
    with torch.no_grad():
        alg.actor.mlp[-1].bias.add_(1.0)  # start far from the teacher
    probe = env.get_observations().clone()

    def error() -> float:
        with torch.no_grad():
            return torch.nn.functional.mse_loss(alg.actor(probe), probe["teacher_action"]).item()

    def rollout_and_update(obs):
        for _ in range(6):
            with torch.inference_mode():
                actions = alg.act(obs)
            obs, rew, dones, extras = env.step(actions)
            alg.process_env_step(obs, rew, dones, extras)
        alg.compute_returns(obs)
        return obs, alg.update()

    before = error()
    critic_before = [p.detach().clone() for p in alg.critic.parameters()]
    assert alg.critic_warmup_updates == 1  # the smoke preset's: the first update trains the critic only
    obs, _ = rollout_and_update(probe)
    assert error() == pytest.approx(before, abs=1e-9)
    assert any(not torch.equal(a, b) for a, b in zip(critic_before, alg.critic.parameters()))
    head_before = [p.detach().clone() for p in alg.actor.guidance_head.parameters()]
    _, losses = rollout_and_update(obs)
    assert "bc" in losses and losses["bc"] > 0.5
    assert error() < before - 1e-3
    # the guidance head is Stage 1's: no Stage-2 loss moves it
    assert all(torch.equal(a, b) for a, b in zip(head_before, alg.actor.guidance_head.parameters()))


def test_eval_writes_table_json_and_figure(no_stage2_student, tmp_path):
    from training.evaluate import evaluate

    _, path = no_stage2_student
    result = evaluate(path, envs=2, seed=0, level=0, out=tmp_path / "eval")
    for k in ("NSR", "PO", "flat", "beam", "joint_acc", "smoothness"):
        assert k in result
    assert 0.0 <= result["NSR"] <= 100.0 and result["joint_acc"] > 0
    assert (tmp_path / "eval" / "eval.md").read_text().startswith("Level 0 of 5 (difficulty 0.00), 2 robots")
    assert "| scene | arrived | fell |" in (tmp_path / "eval" / "eval.md").read_text()
    for o in result["outcomes"].values():  # every episode ended one way or another
        assert math.isclose(o["arrived"] + o["fell"] + o["collided"] + o["timed_out"], 100.0)
    written = json.loads((tmp_path / "eval" / "eval.json").read_text(), parse_constant=_not_json)  # strict JSON
    assert written["name"] == "ours" and written["NSR"] == result["NSR"]
    assert (tmp_path / "eval" / "trajectories.png").stat().st_size > 10_000


def test_eval_levels_are_the_training_curriculums(teacher_ckpt):
    from sim_hw.scenes import build_scene
    from training.evaluate import EVAL_LEVELS, Subject, _scene_env, difficulty
    from training.terrain import TerrainConfig, level_params

    curriculum = TerrainConfig()
    assert EVAL_LEVELS == curriculum.levels and difficulty(0) == 0.0 and difficulty(EVAL_LEVELS - 1) == 1.0
    for bad in (-1, EVAL_LEVELS, 1.5, True):
        with pytest.raises(ValueError, match="level must be an integer"):
            difficulty(bad)
    # robots evaluated at level 1 climb the curriculum's level-1 stairs (5 cm rises), not its hardest
    env = _scene_env("stairs_up", 1, 0, 1, Subject.composite_teacher(teacher_ckpt))
    expected = build_scene("stairs_up", **level_params("stairs_up", 1, curriculum.levels, curriculum.tile_width))
    ox, oy = env.terrain.origins[1, 0]
    x = np.linspace(0.0, 7.0, 400)
    assert env.terrain.scene.height_at(ox + x, np.full_like(x, oy)).max() == pytest.approx(
        expected.height_at(x, np.zeros_like(x)).max())
    assert np.hypot(*(env.base_pos[0, :2] - (ox, oy))) < 0.5
    assert env.nav.halt_fraction == 0.0 and np.all(env.halt_step == -1)  # evaluation goals never move
    env.close()


def test_eval_scores_the_composite_teacher_on_the_same_scenes(teacher_ckpt):
    from training.evaluate import evaluate

    result = evaluate(teacher_ckpt, envs=2, seed=0, level=0, teacher=True)
    assert result["subject"] == "composite teacher" and result["provenance"]["teacher"] == str(teacher_ckpt)
    assert set(result["outcomes"]) == {"obstacles", "detour", "flat", "stairs_up", "stairs_down", "slope_up", "slope_down", "beam"}
    assert set(result["detour"]) == {"NSR", "T", "PO"}
    assert 0.0 <= result["NSR"] <= 100.0 and result["joint_acc"] > 0


def test_falls_beside_or_behind_a_raised_tile_count_as_off_its_edge():
    from sim_hw.scenes import build_scene
    from training.eval_teacher import off_the_edge

    xy = np.array([[2.0, 0.0], [2.0, 1.9], [0.5, -1.9], [-1.2, 0.0], [0.3, 0.2]])  # a 3.6 m wide tile
    tile = {k: build_scene(k, width=3.6) for k in ("stairs_down", "slope_up")}  # the down platform from x = -1 m
    np.testing.assert_array_equal(off_the_edge("stairs_down", xy, tile["stairs_down"]), [0, 1, 1, 1, 0])
    np.testing.assert_array_equal(off_the_edge("slope_up", xy, tile["slope_up"]), [0, 1, 1, 0, 0])
    hill = build_scene("slope_down", width=3.6, hill=True)  # its top: x from -1 m, |y| <= 0.6 m
    np.testing.assert_array_equal(off_the_edge("slope_down", xy, hill), [0, 1, 1, 1, 0])
    assert off_the_edge("slope_down", np.array([[0.0, 0.7]]), hill).all()
    assert not off_the_edge("beam", xy, build_scene("beam", width=0.5)).any()
    assert not off_the_edge("flat", xy, build_scene("flat")).any()


def test_eval_teacher_ends_an_episode_past_the_far_end_of_its_tile(teacher_ckpt, tmp_path, monkeypatch):
    """Beyond a tile lies the next level's: a robot that gets there is done, neither fallen nor counted on."""
    from sim_hw import scenes
    from training import eval_teacher

    def short(kind, **params):  # every tile ends 1 m behind its start: each robot is past it at once
        sc = scenes.build_scene(kind, **params)
        return replace(sc, extent=(sc.extent[0] - 1.0, -1.0, *sc.extent[2:]))

    monkeypatch.setattr(eval_teacher, "build_scene", short)
    results = eval_teacher.run(teacher_ckpt, "smoke", episodes=2, level=0, seed=1, out=tmp_path / "e.json")
    for r in results.values():
        assert r["left_the_tile_ahead"] == 2 and r["fall_rate"] == 0.0 and r["progress"] == 0.0
    assert "| left the tile ahead |" in (tmp_path / "e.md").read_text()


def test_eval_teacher_reports_every_terrain(teacher_ckpt, tmp_path):
    from training.eval_teacher import run
    from training.terrain import TERRAIN_TYPES

    out = tmp_path / "not_yet_made" / "eval_teacher.json"
    results = run(teacher_ckpt, "smoke", episodes=2, level=0, seed=1, out=out, vx_max=0.5)
    assert set(results) == set(TERRAIN_TYPES)
    for r in results.values():
        assert 0.0 <= r["fall_rate"] <= 1.0 and r["episodes"] == 2
        assert 0 <= r["falls_off_the_edge"] <= round(r["fall_rate"] * r["episodes"])
        assert len(r["fall_xy_m"]) == round(r["fall_rate"] * r["episodes"])
        assert r["vx_range"] == [0.2, 0.5] and r["wz_range"] == [-1.0, 1.0]
        assert abs(r["progress"]) < 2.0 and 0 <= r["crossed_of"] <= 2  # backwards is negative progress
        assert 0.0 <= r["crossed"] <= 1.0 if r["crossed_of"] else math.isnan(r["crossed"])
    with pytest.raises(ValueError, match="vx_max"):
        run(teacher_ckpt, "smoke", episodes=2, level=0, seed=1, out=out, vx_max=3.0)
    assert json.loads(out.read_text())["results"]["flat"]["episodes"] == 2
    assert out.with_suffix(".md").read_text().startswith("| terrain |")
    nominal = run(teacher_ckpt, "smoke", episodes=2, level=0, seed=1, out=out, robot="nominal")
    assert {r["robot"] for r in nominal.values()} == {"nominal"} and json.loads(out.read_text())["robot"] == "nominal"
    assert "| nominal |" in out.with_suffix(".md").read_text()
    with pytest.raises(ValueError, match="robot must be"):
        run(teacher_ckpt, "smoke", episodes=2, level=0, seed=1, out=out, robot="heavy")


@pytest.mark.parametrize("kind", ["obstacles", "detour"])
def test_obstacle_rows_are_layouts_of_their_own_and_evaluation_draws_unseen_ones(kind, teacher_ckpt):
    from training.evaluate import EVAL_OBSTACLE_LAYOUTS, EVAL_OBSTACLE_SEED
    from training.student import PRESETS
    from training.terrain import TerrainConfig, TerrainGrid

    def layouts(cfg: TerrainConfig, level: int) -> list[np.ndarray]:
        grid, out = TerrainGrid.build(cfg), []
        for row, row_kind in enumerate(cfg.types):
            if row_kind == kind:
                c = grid.scene.obstacle_circles()
                near = np.hypot(*(c[:, :2] - grid.origins[level, row]).T) < 6.0
                out.append(np.round(c[near] - (*grid.origins[level, row], 0.0), 3))
        return out

    rows = PRESETS["cpu"]["obstacle_rows" if kind == "obstacles" else "detour_rows"]
    train = nav_config("cpu", TeacherCheckpoint.read(teacher_ckpt)).env.terrain
    assert train.types.count(kind) == rows
    held_out = TerrainConfig(types=(kind,) * EVAL_OBSTACLE_LAYOUTS, levels=train.levels,
                             obstacle_seed=EVAL_OBSTACLE_SEED)
    for level in range(train.levels):
        seen, unseen = layouts(train, level), layouts(held_out, level)
        assert len(seen) == rows > 1 and len(unseen) == EVAL_OBSTACLE_LAYOUTS
        every = seen + unseen
        for i in range(len(every)):
            for j in range(i):
                assert every[i].shape != every[j].shape or not np.allclose(every[i], every[j])
    with pytest.raises(ValueError, match="obstacle_seed"):
        TerrainConfig(obstacle_seed=-1).validate()


def test_eval_runs_the_emulators_drive_physics_on_request(teacher_ckpt):
    from training.evaluate import Subject, _scene_env, rollout
    from training.physics_backend import EmulatorDriveBackend

    subject = Subject.composite_teacher(teacher_ckpt)
    env = _scene_env("flat", 2, 0, 0, subject, physics="emulator")
    assert isinstance(env.backend, EmulatorDriveBackend)
    _, qdd = rollout(subject.act, env, steps=25)
    assert np.isfinite(qdd).all() and (env.base_pos[:, 2] > 0.6).all()
    env.close()
    with pytest.raises(ValueError, match="physics must be"):
        _scene_env("flat", 1, 0, 0, subject, physics="isaac")


@pytest.mark.parametrize("arms_active", [False, True])
def test_the_runtime_sends_the_joint_targets_training_applied(teacher_ckpt, tmp_path, arms_active):
    """A student exported from this teacher, loaded as the runtime loads it: its targets for an action are
    the ones the navigation env applied for that action, arms included (held arms: the default pose)."""
    from policy.export import export_policy, load_policy
    from policy.networks import StudentNet
    from runtime.policy_runner import PolicyRunner
    from training.student import student_contract

    teacher = replace(TeacherCheckpoint.read(teacher_ckpt), arms_active=arms_active)
    env = make_env(teacher, nav_config("smoke", teacher, seed=5, nthread=1))
    try:
        path = export_policy(StudentNet(), tmp_path / "student.pt", student_contract(teacher))
        runtime = PolicyRunner(load_policy(path), warmup=1)
        assert runtime.contract.held_joints == (() if arms_active else runtime.contract.joint_names[12:26])
        action = np.random.default_rng(0).uniform(-0.4, 0.4, (env.num_envs, 26)).astype(np.float32)
        _, _, dones, _ = env.step(torch.from_numpy(action))
        sent = np.stack([runtime.targets(a) for a in action.astype(np.float64)])
        live = ~dones.numpy().astype(bool)  # a reset robot's targets are the reset's
        assert live.any()
        assert np.all((sent > env.lower[:26]) & (sent < env.upper[:26]))  # nothing clipped: the raw mapping
        np.testing.assert_allclose(env.targets[live, :26], sent[live], atol=1e-9)
        moved = np.abs(sent[:, 12:26] - np.asarray(runtime.contract.default_q)[12:26]).max()
        assert (moved > 0.05) == arms_active
    finally:
        env.close()


def test_the_evaluation_drives_the_arms_unless_the_contract_holds_them(tmp_path):
    from policy.contract import DEFAULT_CONTRACT
    from policy.export import export_policy, load_policy
    from policy.networks import StudentNet
    from training.evaluate import arms_active_of

    arms = DEFAULT_CONTRACT.joint_names[12:26]
    for name, held, driven in (("driven", (), True), ("held", arms, False)):
        path = export_policy(StudentNet(), tmp_path / f"{name}.pt", DEFAULT_CONTRACT.with_held_joints(held))
        assert arms_active_of(load_policy(path)) is driven
    path = export_policy(StudentNet(), tmp_path / "leg.pt", DEFAULT_CONTRACT.with_held_joints(DEFAULT_CONTRACT.joint_names[:1]))
    with pytest.raises(ValueError, match="not the arms"):
        arms_active_of(load_policy(path))
