"""MuJoCo Warp (``--physics warp``) against mujoco.rollout, on Warp's CPU device or whatever device it finds.

Both backends step the teacher env's own model (its domain-randomised variants) from the same states
under the same controls; base pose and joint angles must agree within the tolerances below, on flat
ground and on a stairs tile, and each variant's physics (masses, gains) must reach its Warp world. Warp
compiles its kernels on the first step (about a minute on a CPU, then cached in Warp's kernel cache), so
every test here shares one model. Skipped only when mujoco-warp cannot be imported.
"""
from __future__ import annotations

import copy
import importlib
from dataclasses import replace

import mujoco
import numpy as np
import pytest
import torch

from drivers.robot import ROBOT
from sim_hw.mjcf import home_qpos
from training.env import EnvConfig, KuavoLocoEnv
from training.physics_backend import RolloutBackend, StateLayout
from training.terrain import TerrainConfig

try:
    for _name in ("warp", "mujoco_warp"):
        importlib.import_module(_name)
    _IMPORT_ERROR: str | None = None
except ImportError as e:
    _IMPORT_ERROR = str(e)

needs_warp = pytest.mark.skipif(_IMPORT_ERROR is not None, reason=f"mujoco-warp cannot import: {_IMPORT_ERROR}")

# Measured (Warp 1.20.1 CPU device, mujoco-warp 4.2.0 against mujoco 4.2.0, a 2-core x86 box), the largest
# difference of any world at any substep over POLICY_STEPS = 10 policy steps (40 substeps, 0.2 s) of the
# random PD targets below (sigma 0.3 rad), float32 against float64:
#   flat ground: base position 0.0033 mm, base orientation 0.0021 mrad, joint angles 0.0043 mrad;
#   stairs:      base position 0.0023 mm, base orientation 0.0044 mrad, joint angles 0.011 mrad;
#   sensors (the largest is a foot's touch force, of ~1000 N carried): 0.074 N.
# Over 60 policy steps (1.2 s; every robot has fallen by then): 0.052 mm, 0.13 mrad, 0.14 mrad, 0.87 N.
# Two variants (nominal and +8 kg torso, test_variants_reach_their_warp_worlds) differ by 12 mm, 37 mrad
# and 143 mrad in those 10 steps. With MuJoCo Warp's default box-box routine (not MuJoCo's contacts, see
# training.physics_warp) the stairs figures were 0.49 mm, 1.5 mrad and 12.7 mrad after 3 policy steps.
# The tolerances keep a margin of 25-45 over the 10-step figures and lie over 100 times below the
# difference between two variants.
POLICY_STEPS = 10
POS_TOL_M = 1e-4
ROT_TOL_RAD = 2e-4
JOINT_TOL_RAD = 5e-4
FORCE_TOL_N = 2.0

FLAT, STAIRS = [0, 1], [2, 3, 4, 5]


def quat_angle(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Rotation angle between unit quaternions (w, x, y, z), from the vector part of a* b (exact near 0)."""
    a = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b / np.linalg.norm(b, axis=-1, keepdims=True)
    v = a[..., :1] * b[..., 1:] - b[..., :1] * a[..., 1:] - np.cross(a[..., 1:], b[..., 1:])
    return 2 * np.arcsin(np.clip(np.linalg.norm(v, axis=-1), 0.0, 1.0))


def _placements(env: KuavoLocoEnv) -> list[tuple[float, float, float]]:
    """Robots 0-1 on the flat tile, 2-5 on the stairs of level 1 (0.14 m steps, 0.30 m treads from 1.5 m):
    mid-tread, feet just past a nose, across two steps (turned 90 degrees), toes over a nose."""
    (fx, fy), (sx, sy) = env.terrain.origins[1, 0], env.terrain.origins[1, 1]
    return [(fx, fy, 0.0), (fx + 1.0, fy + 0.5, 0.7),
            (sx + 1.65, sy, 0.0), (sx + 1.82, sy + 0.3, 0.0), (sx + 2.1, sy - 0.3, np.pi / 2), (sx + 2.34, sy, 0.3)]


def initial_states(env: KuavoLocoEnv, rng: np.random.Generator) -> np.ndarray:
    """A reset's standing pose 1 cm above the ground under each placement, plus joint and base-velocity noise."""
    layout, scene = env.layout, env.terrain.scene
    state = np.zeros((env.num_envs, layout.nstate))
    for i, (x, y, yaw) in enumerate(_placements(env)):
        gx, gy = np.meshgrid(np.linspace(x - 0.2, x + 0.2, 9), np.linspace(y - 0.2, y + 0.2, 9))
        state[i, layout.qpos] = home_qpos(ROBOT, (x, y), yaw, float(np.nanmax(scene.height_at(gx, gy))) + 0.01)
    state[:, layout.qpos.start + 7:layout.qpos.stop] += rng.normal(0.0, 0.03, (env.num_envs, ROBOT.num_joints))
    state[:, layout.qvel.start:layout.qvel.start + 6] += rng.normal(0.0, 0.1, (env.num_envs, 6))
    return state


def random_controls(n: int, nstep: int, steps: int, rng: np.random.Generator) -> list[np.ndarray]:
    """A seeded random policy's joint targets, held for each policy step's substeps (N, nstep, nu)."""
    return [np.repeat((ROBOT.default_q + np.clip(rng.normal(0.0, 0.3, (n, ROBOT.num_joints)), -0.5, 0.5))[:, None],
                      nstep, axis=1) for _ in range(steps)]


def run(backend, state: np.ndarray, controls: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """States and sensors of every substep of every policy step, (N, steps * nstep, ...)."""
    states, sensors = [], []
    for control in controls:
        s, e = backend.step(state, control)
        state = s[:, -1].copy()
        states.append(s.copy())
        sensors.append(e.copy())
    return np.concatenate(states, axis=1), np.concatenate(sensors, axis=1)


def errors(a: np.ndarray, b: np.ndarray, layout: StateLayout) -> dict[str, np.ndarray]:
    """Per world, the largest base-position, base-orientation and joint-angle difference over all substeps."""
    qa, qb = a[..., layout.qpos], b[..., layout.qpos]
    return {"pos": np.linalg.norm(qa[..., :3] - qb[..., :3], axis=-1).max(axis=1),
            "rot": quat_angle(qa[..., 3:7], qb[..., 3:7]).max(axis=1),
            "joint": np.abs(qa[..., 7:] - qb[..., 7:]).max(axis=(1, 2))}


@pytest.fixture(scope="module")
def pair():
    """The teacher env on ``physics="warp"`` (flat and stairs tiles, two DR variants) and a rollout twin."""
    torch.set_num_threads(1)
    cfg = EnvConfig(num_envs=6, nthread=1, episode_s=2.0,
                    terrain=TerrainConfig(types=("flat", "stairs_up"), levels=2), physics="warp")
    cfg.dr = replace(cfg.dr, variants=2)
    env = KuavoLocoEnv(cfg)
    rollout = RolloutBackend(env.variants, env.num_envs, cfg.decimation, nthread=1)
    yield env, rollout
    rollout.close()
    env.close()


@pytest.fixture(scope="module")
def trajectories(pair):
    env, rollout = pair
    warp_backend = env.backend
    variants = np.arange(env.num_envs) % 2
    rollout.set_variants(np.arange(env.num_envs), variants)
    warp_backend.set_variants(np.arange(env.num_envs), variants)
    rng = np.random.default_rng(0)
    state = initial_states(env, rng)
    controls = random_controls(env.num_envs, env.cfg.decimation, POLICY_STEPS, rng)
    return run(rollout, state, controls), run(warp_backend, state, controls)


def _assert_close(err: dict[str, np.ndarray], worlds: list[int]) -> None:
    assert err["pos"][worlds].max() < POS_TOL_M, err
    assert err["rot"][worlds].max() < ROT_TOL_RAD, err
    assert err["joint"][worlds].max() < JOINT_TOL_RAD, err


@needs_warp
@pytest.mark.timeout(900)  # the first Warp step compiles its kernels (cached afterwards)
def test_the_env_builds_on_warp_and_steps(pair):
    from training.physics_warp import WarpBackend

    env, _ = pair
    assert isinstance(env.backend, WarpBackend) and env.backend.nstate == env.layout.nstate
    obs, rew, dones, _ = env.step(torch.zeros(env.num_envs, env.num_actions))
    assert torch.isfinite(obs["policy"]).all() and torch.isfinite(rew).all()


@needs_warp
@pytest.mark.timeout(900)
def test_warp_matches_rollout_on_flat_ground(pair, trajectories):
    env, _ = pair
    (a, sa), (b, sb) = trajectories
    _assert_close(errors(a, b, env.layout), FLAT)
    assert np.isfinite(b).all() and np.abs(sa[FLAT] - sb[FLAT]).max() < FORCE_TOL_N


@needs_warp
@pytest.mark.timeout(900)
def test_warp_matches_rollout_on_stairs(pair, trajectories):
    env, _ = pair
    (a, sa), (b, sb) = trajectories
    z = a[STAIRS, 0, env.layout.qpos.start + 2]
    assert (z > 0.9).all()  # the robots stand on the steps (the home height is 0.86 m above bare ground)
    _assert_close(errors(a, b, env.layout), STAIRS)
    assert np.abs(sa[STAIRS] - sb[STAIRS]).max() < FORCE_TOL_N


@needs_warp
@pytest.mark.timeout(900)
def test_variants_reach_their_warp_worlds(pair):
    """Two variants (nominal, +8 kg torso) stepped on Warp match rollout per variant and differ from each
    other; swapping them swaps the trajectories; an in-place gain change (the gain curriculum) reaches Warp."""
    from training.physics_warp import WarpBackend

    env, _ = pair
    light = env.variants[0]
    heavy = copy.deepcopy(light)
    heavy.body_mass[heavy.body("base_link").id] += 8.0
    variants = [light, heavy]
    warp_backend = WarpBackend(variants, 2, env.cfg.decimation)
    rollout = RolloutBackend(variants, 2, env.cfg.decimation, nthread=1)
    rng = np.random.default_rng(1)
    state = np.repeat(initial_states(env, rng)[:1], 2, axis=0)  # one flat-ground start for both worlds
    controls = random_controls(2, env.cfg.decimation, POLICY_STEPS, rng)
    controls = [np.repeat(c[:1], 2, axis=0) for c in controls]
    layout = env.layout
    z = layout.qpos.start + 2
    for assignment in ([0, 1], [1, 0]):
        rollout.set_variants(np.arange(2), np.array(assignment))
        warp_backend.set_variants(np.arange(2), np.array(assignment))
        a, b = run(rollout, state, controls)[0], run(warp_backend, state, controls)[0]
        _assert_close(errors(a, b, layout), [0, 1])
        between = errors(b[:1], b[1:], layout)
        # measured 12 mm and 0.14 rad apart
        assert between["pos"][0] > 20 * POS_TOL_M and between["joint"][0] > 20 * JOINT_TOL_RAD
        light_i, heavy_i = assignment.index(0), assignment.index(1)
        assert b[heavy_i, -1, z] < b[light_i, -1, z] - 0.005  # the heavy one sits lower (measured 7.8 mm)
    heavy_before = b[heavy_i, -1, z]
    soft = heavy.actuator_gainprm[:, 0] * 0.5  # what set_gain_blend does to the variants, in place
    heavy.actuator_gainprm[:, 0], heavy.actuator_biasprm[:, 1] = soft, -soft
    a, b = run(rollout, state, controls)[0], run(warp_backend, state, controls)[0]
    _assert_close(errors(a, b, layout), [0, 1])
    assert b[heavy_i, -1, z] < heavy_before - 0.005  # half the stiffness: it sags further (measured 12 mm)
    rollout.close()


def test_warp_physics_without_mujoco_warp_is_one_clear_error(monkeypatch, capsys, tmp_path):
    """``--physics warp`` where mujoco-warp cannot import: argparse's one-line error naming the package."""
    import training.physics_warp as physics_warp
    from training.cli import main

    monkeypatch.setattr(physics_warp, "_WARP_MODULES", ("mujoco_warp_not_installed",))
    with pytest.raises(SystemExit) as exc:
        main(["teacher", "--preset", "smoke", "--physics", "warp", "--out", str(tmp_path)])
    assert exc.value.code == 2
    assert f"pip install mujoco-warp=={mujoco.__version__}" in capsys.readouterr().err
    with pytest.raises(physics_warp.WarpUnavailable, match="mujoco-warp"):
        KuavoLocoEnv(EnvConfig(num_envs=1, nthread=1, terrain=TerrainConfig(levels=1), physics="warp"))


@needs_warp
def test_unsupported_models_and_unequal_variants_are_refused_by_name():
    from training.physics_warp import WarpBackend, WarpUnsupported

    pgs = mujoco.MjModel.from_xml_string('<mujoco><option solver="PGS"/><worldbody><body><freejoint/>'
                                         '<geom size="0.1"/></body></worldbody></mujoco>')
    with pytest.raises(WarpUnsupported, match="PGS"):
        WarpBackend([pgs], 1, 1, device="cpu")
    other = copy.deepcopy(pgs)
    other.opt.timestep *= 2
    with pytest.raises(WarpUnsupported, match="opt.timestep"):
        WarpBackend([pgs, other], 2, 1, device="cpu")


@needs_warp
@pytest.mark.timeout(900)
def test_a_world_out_of_contact_room_is_an_error_naming_the_size(pair):
    from training.physics_warp import WarpCapacityError, contact_capacity

    env, _ = pair
    assert contact_capacity(env.base_model) == (66, 320)  # the module docstring's figures for the Kuavo
    backend = env.backend
    backend.data.overflow.assign(np.full(env.num_envs, int(backend.mjw.OverflowType.NEFC), dtype=np.int32))
    with pytest.raises(WarpCapacityError, match="njmax"):
        backend._check_overflow()
    backend.data.overflow.zero_()


@needs_warp
def test_a_rank_without_a_gpu_keeps_warps_preferred_device(monkeypatch):
    """Under torchrun each rank takes ``cuda:<LOCAL_RANK>`` when there are GPUs; without one (here) none is
    forced, and the backend's device is Warp's preferred."""
    from training.physics_warp import import_mujoco_warp, rank_device

    wp, _ = import_mujoco_warp()
    monkeypatch.delenv("LOCAL_RANK", raising=False)
    assert rank_device(wp) is None
    monkeypatch.setenv("LOCAL_RANK", "1")
    assert rank_device(wp) == (f"cuda:{1 % wp.get_cuda_device_count()}" if wp.is_cuda_available() else None)
