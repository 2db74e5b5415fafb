"""DWA navigation guidance (training/dwa.py), checked in a 2D sandbox.

The sandbox integrates the DWA's commands at 10 Hz on a unicycle whose (v, ω) track the command with
a first-order lag, and counts a collision whenever the robot's disc touches any obstacle, in view or not.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from training.dwa import DWA, DWAConfig

CFG = DWAConfig()
R = CFG.robot_radius
TRACK_TAU = 0.2  # s, first-order lag of the simulated velocity tracking
SUBSTEPS = 5
REACH = 0.3  # m, success radius


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """The sandbox runs thousands of small ops; on shared cores one thread is faster and steadier."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


# ----------------------------------------------------------------------------- sandbox
def layouts(n: int, seed: int, m: int = 12, gap: float = 2 * R + 0.3):
    """Start at the origin with a random heading, goal 5-8 m ahead, up to m circles in between.

    Every pair of obstacles is more than `gap` apart edge to edge, wider than the robot, so the
    obstacles grown by the robot radius are disjoint and the free space is connected: every layout has
    a path, and no dead end a local planner cannot leave. Obstacles keep clear of start and goal.
    Circles that do not fit after 50 tries become padding (mask False, NaN values).
    """
    rng = np.random.default_rng(seed)
    dist = rng.uniform(5.0, 8.0, n)
    goal = np.stack([dist, rng.uniform(-1.5, 1.5, n)], 1)
    obs = np.full((n, m, 3), np.nan)
    for j in range(m):
        todo = np.ones(n, bool)
        for _ in range(50):
            idx = np.flatnonzero(todo)
            if idx.size == 0:
                break
            c = np.stack([rng.uniform(0.5, dist[idx]), rng.uniform(-2.5, 2.5, idx.size),
                          rng.uniform(0.1, 0.5, idx.size)], 1)
            ok = np.hypot(c[:, 0], c[:, 1]) - c[:, 2] > R + 0.3
            ok &= np.hypot(c[:, 0] - goal[idx, 0], c[:, 1] - goal[idx, 1]) - c[:, 2] > R + 0.2
            prev = obs[idx, :j]
            apart = np.hypot(prev[..., 0] - c[:, None, 0], prev[..., 1] - c[:, None, 1])
            apart -= prev[..., 2] + c[:, None, 2]
            ok &= np.all(np.isnan(apart) | (apart > gap), axis=1)
            obs[idx[ok], j] = c[ok]
            todo[idx[ok]] = False
    yaw = rng.uniform(-math.pi, math.pi, n)
    mask = ~np.isnan(obs[..., 0])
    t = lambda a: torch.as_tensor(a, dtype=torch.float32)  # noqa: E731
    return t(yaw), t(goal), t(obs), torch.as_tensor(mask)


def arc_points(pose: torch.Tensor, v: torch.Tensor, w: torch.Tensor, horizon: float, k: int = 81):
    """Exact unicycle positions (N, k, 2) under constant (v, ω), written independently of the DWA."""
    t = torch.linspace(0.0, horizon, k, dtype=pose.dtype)
    yaw0, v, w = pose[:, 2:3], v[:, None], w[:, None]
    straight = w.abs() < 1e-6
    w_safe = torch.where(straight, torch.ones_like(w), w)
    x = torch.where(straight, v * t * torch.cos(yaw0), v / w_safe * (torch.sin(yaw0 + w * t) - torch.sin(yaw0)))
    y = torch.where(straight, v * t * torch.sin(yaw0), -v / w_safe * (torch.cos(yaw0 + w * t) - torch.cos(yaw0)))
    return torch.stack([pose[:, 0:1] + x, pose[:, 1:2] + y], dim=-1)


def in_fov(pose: torch.Tensor, obs: torch.Tensor, mask: torch.Tensor, cfg: DWAConfig = CFG) -> torch.Tensor:
    """Brute force: an obstacle is in view when its centre or one of 64 rim points is in the sector."""
    phi = torch.linspace(0.0, 2 * math.pi, 65)[:-1]
    ring = torch.cat([torch.zeros(1), torch.ones(64)])[None, None] * obs[..., 2:3]
    px = obs[..., 0:1] + ring * torch.cat([torch.zeros(1), torch.cos(phi)]) - pose[:, None, 0:1]
    py = obs[..., 1:2] + ring * torch.cat([torch.zeros(1), torch.sin(phi)]) - pose[:, None, 1:2]
    bearing = torch.remainder(torch.atan2(py, px) - pose[:, None, 2:3] + math.pi, 2 * math.pi) - math.pi
    inside = (bearing.abs() <= cfg.fov / 2) & (torch.hypot(px, py) <= cfg.fov_range)
    return mask & inside.any(-1)


def clearance(points: torch.Tensor, obs: torch.Tensor, consider: torch.Tensor) -> torch.Tensor:
    """Smallest robot-to-obstacle-edge gap (N,) over points (N, k, 2) and the obstacles considered."""
    d = torch.hypot(points[:, :, None, 0] - obs[:, None, :, 0], points[:, :, None, 1] - obs[:, None, :, 1])
    d = d - obs[:, None, :, 2] - R
    return torch.where(consider[:, None, :], d, torch.inf).amin(dim=(1, 2))


def simulate(dwa: DWA, yaw, goal, obs, mask, t_max: float = 40.0):
    """Run until every env reached the goal or collided. Also checks, at every call, that the chosen
    command's rollout clears every obstacle in view and that v, ω stay in V_s and the dynamic window."""
    cfg, n = dwa.cfg, yaw.shape[0]
    pose = torch.zeros(n, 3)
    pose[:, 2] = yaw
    vel = torch.zeros(n, 2)
    reached = torch.zeros(n, dtype=torch.bool)
    crashed = torch.zeros(n, dtype=torch.bool)
    min_gap = torch.full((n,), torch.inf)
    obs0 = torch.nan_to_num(obs, nan=0.0)
    h = cfg.control_dt / SUBSTEPS
    for _ in range(round(t_max / cfg.control_dt)):
        act = torch.nonzero(~(reached | crashed)).squeeze(1)
        if act.numel() == 0:
            break
        p, vl, g, o, m = pose[act], vel[act], goal[act], obs0[act], mask[act]
        v, w = dwa(p, vl, g, obs[act], m)

        seen = in_fov(p, o, m)
        rollout_gap = clearance(arc_points(p, v, w, cfg.horizon), o, seen)
        assert bool((rollout_gap > -1e-4).all()), "a chosen rollout hits an obstacle in view"
        assert bool(((v >= 0) & (v <= cfg.v_max) & (w.abs() <= cfg.omega_max)).all())
        assert bool(((v * w).abs() <= cfg.lateral_accel_max + 1e-5).all())
        dt = cfg.control_dt
        v_in = (v >= vl[:, 0] - cfg.decel_v * dt - 1e-5) & (v <= vl[:, 0] + cfg.accel_v * dt + 1e-5)
        w_in = (w - vl[:, 1]).abs() <= cfg.accel_omega * dt + 1e-5
        assert bool((v_in | (v == 0)).all()), "v left the dynamic window other than by stopping"
        assert bool((w_in | ((v == 0) & (w == 0))).all()), "ω left the dynamic window other than at the goal"

        cmd = torch.stack([v, w], 1)
        hit = torch.zeros(act.numel(), dtype=torch.bool)
        got = torch.zeros(act.numel(), dtype=torch.bool)
        for _ in range(SUBSTEPS):
            vl = vl + (cmd - vl) * (h / TRACK_TAU)
            p = p + torch.stack([vl[:, 0] * torch.cos(p[:, 2]), vl[:, 0] * torch.sin(p[:, 2]), vl[:, 1]], 1) * h
            gap = clearance(p[:, None, :2], o, m)
            min_gap[act] = torch.minimum(min_gap[act], gap)
            hit |= gap <= 0
            got |= ~hit & (torch.hypot(g[:, 0] - p[:, 0], g[:, 1] - p[:, 1]) < REACH)
        pose[act], vel[act] = p, vl
        crashed[act] |= hit
        reached[act] |= got & ~hit
    return reached, crashed, min_gap


def test_sandbox_reaches_goals_without_collisions():
    yaw, goal, obs, mask = layouts(1000, seed=2024)
    assert mask.sum(1).float().mean() > 9 and not bool(mask.all())  # mostly full layouts, some padding
    reached, crashed, min_gap = simulate(DWA(CFG), yaw, goal, obs, mask)
    print(f"sandbox: reached {reached.float().mean():.3f}, collisions {int(crashed.sum())}, "
          f"closest approach {float(min_gap.min()):.3f} m")
    assert not bool(crashed.any()), "the robot collided"
    assert reached.float().mean() >= 0.99


# -------------------------------------------------------------------------- unit checks
def _open_space(n: int):
    pose = torch.zeros(n, 3)
    goal = torch.tensor([[5.0, 0.0]]).expand(n, 2).clone()
    return pose, goal, torch.zeros(n, 0, 3), torch.zeros(n, 0, dtype=torch.bool)


def test_commands_stay_in_static_and_dynamic_windows():
    gen = torch.Generator().manual_seed(0)
    n = 512
    pose = torch.cat([torch.rand(n, 2, generator=gen) * 4 - 2, torch.rand(n, 1, generator=gen) * 6.3 - 3.15], 1)
    vel = torch.cat([torch.rand(n, 1, generator=gen) * 1.4 - 0.2, torch.rand(n, 1, generator=gen) * 2.6 - 1.3], 1)
    goal = torch.rand(n, 2, generator=gen) * 20 - 10
    obs = torch.tensor([[[30.0, 30.0, 0.5]]]).expand(n, 1, 3)  # far away: something is always admissible
    far_from_goal = torch.hypot(goal[:, 0] - pose[:, 0], goal[:, 1] - pose[:, 1]) > 1.0
    v, w = DWA(CFG)(pose, vel, goal, obs, torch.ones(n, 1, dtype=torch.bool))
    dt = CFG.control_dt
    # V_s, and the dynamic window around the current velocity clipped to V_s.
    assert bool(((v >= 0) & (v <= CFG.v_max) & (w.abs() <= CFG.omega_max)).all())
    assert bool(((v * w).abs() <= CFG.lateral_accel_max + 1e-6).all())
    v_lo = (vel[:, 0] - CFG.decel_v * dt).clamp(0.0, CFG.v_max)
    v_hi = (vel[:, 0] + CFG.accel_v * dt).clamp(0.0, CFG.v_max)
    w_lo = (vel[:, 1] - CFG.accel_omega * dt).clamp(-CFG.omega_max, CFG.omega_max)
    w_hi = (vel[:, 1] + CFG.accel_omega * dt).clamp(-CFG.omega_max, CFG.omega_max)
    moving = far_from_goal & (v > 0)
    assert moving.sum() > n // 2
    assert bool(((v >= v_lo - 1e-6) & (v <= v_hi + 1e-6))[moving].all())
    assert bool(((w >= w_lo - 1e-6) & (w <= w_hi + 1e-6))[far_from_goal].all())


def test_chosen_rollouts_clear_visible_obstacles_in_random_clutter():
    gen = torch.Generator().manual_seed(1)
    n, m = 2000, 16
    pose = torch.cat([torch.zeros(n, 2), torch.rand(n, 1, generator=gen) * 6.3 - 3.15], 1)
    vel = torch.cat([torch.rand(n, 1, generator=gen), torch.rand(n, 1, generator=gen) * 2 - 1], 1)
    goal = torch.rand(n, 2, generator=gen) * 16 - 8
    obs = torch.cat([torch.rand(n, m, 2, generator=gen) * 6 - 3, torch.rand(n, m, 1, generator=gen) * 0.5], 2)
    mask = torch.rand(n, m, generator=gen) < 0.8
    free_now = clearance(pose[:, None, :2], obs, mask) > 0
    dwa = DWA(CFG)
    v, w = dwa(pose, vel, goal, obs, mask)
    gap = clearance(arc_points(pose, v, w, CFG.horizon, k=401), obs, in_fov(pose, obs, mask))
    assert bool((gap[free_now] > -1e-4).all())
    assert (v > 0).float().mean() > 0.3  # not trivially safe by standing still
    # The debugging rollouts are the chosen commands' arcs.
    traj = dwa.chosen_trajectories()
    assert traj.shape == (n, round(CFG.horizon / CFG.rollout_dt) + 1, 3)
    ref = arc_points(pose, v, w, CFG.horizon, k=traj.shape[1])
    torch.testing.assert_close(traj[..., :2], ref, atol=1e-4, rtol=0)


def test_arc_clearance_matches_dense_sampling():
    """The closed-form arc-to-circle distance equals the minimum over a finely sampled rollout."""
    gen = torch.Generator().manual_seed(2)
    cfg = DWAConfig(horizon=4.0, omega_max=2.0)  # sweeps up to 8 rad: also the longer-than-half-turn cases
    dwa = DWA(cfg)
    n, s, k = 16, 40, 6
    v = torch.rand(n, s, generator=gen, dtype=torch.float64) * cfg.v_max
    v[:, :4] = 0.0
    w = (torch.rand(n, s, generator=gen, dtype=torch.float64) * 2 - 1) * cfg.omega_max
    w[:, 4:8] = 0.0
    pts = torch.randn(n, k, 2, generator=gen, dtype=torch.float64) * 2
    r = torch.rand(n, k, 1, generator=gen, dtype=torch.float64) * 0.3
    exact = (dwa._arc_distance(dwa._arcs(v, w), pts[..., 0:1], pts[..., 1:2]) - r).amin(1)
    start = torch.zeros(n * s, 3, dtype=torch.float64)
    path = arc_points(start, v.reshape(-1), w.reshape(-1), cfg.horizon, k=4001)
    sampled = torch.full((n * s,), torch.inf, dtype=torch.float64)
    for j in range(k):  # 1 mm sampling step at 1 m/s
        c = pts[:, j].repeat_interleave(s, 0)[:, None, :]
        d = torch.linalg.vector_norm(path - c, dim=-1).amin(1) - r[:, j, 0].repeat_interleave(s, 0)
        sampled = torch.minimum(sampled, d)
    sampled = sampled.reshape(n, s)
    # Near-straight arcs are bent by at most 1e-3 rad: a sagitta of 0.5 mm over 4 m.
    assert bool((exact <= sampled + 1e-3).all())
    torch.testing.assert_close(exact, sampled, atol=2e-3, rtol=0)


def test_obstacles_outside_the_fov_are_ignored():
    pose, goal, _, _ = _open_space(3)
    # Behind the robot; beyond the 3 m range; and ahead but off to the side whose rim just enters the FoV.
    obs = torch.tensor([[[-1.0, 0.0, 0.3]], [[3.6, 0.0, 0.5]], [[1.0, 1.4, 0.45]]])
    mask = torch.ones(3, 1, dtype=torch.bool)
    dwa = DWA(CFG)
    vel = torch.tensor([[0.5, 0.0]]).expand(3, 2)
    ox, oy, _, _ = dwa._to_robot_frame(pose, obs, goal)
    assert dwa._in_fov(ox, oy, obs[..., 2]).squeeze(1).tolist() == [False, False, True]
    assert in_fov(pose, obs, mask).squeeze(1).tolist() == [False, False, True]
    free = dwa(pose, vel, goal, torch.zeros(3, 0, 3), torch.zeros(3, 0, dtype=torch.bool))
    seen = dwa(pose, vel, goal, obs, mask)
    for a, b in zip(free, seen):
        assert a[:2].tolist() == b[:2].tolist()  # the first two obstacles change nothing
    # Padding is ignored whatever it holds.
    pad = torch.cat([obs, torch.full((3, 2, 3), torch.nan)], 1)
    padded = dwa(pose, vel, goal, pad, torch.cat([mask, torch.zeros(3, 2, dtype=torch.bool)], 1))
    for a, b in zip(seen, padded):
        assert a.tolist() == b.tolist()


def test_boxed_in_robot_stops_and_turns_in_place():
    n = 4
    pose = torch.tensor([[0.0, 0.0, 0.0]]).expand(n, 3)
    vel = torch.tensor([[0.0, 0.0], [0.3, 0.0], [0.8, 0.5], [0.05, 0.0]])
    goal = torch.tensor([[4.0, 1.0]]).expand(n, 2)
    ring = torch.linspace(0, 2 * math.pi, 13)[:-1]
    obs = torch.stack([0.6 * torch.cos(ring), 0.6 * torch.sin(ring), torch.full_like(ring, 0.2)], 1)
    v, w = DWA(CFG)(pose, vel, goal, obs.expand(n, 12, 3), torch.ones(n, 12, dtype=torch.bool))
    assert v.tolist() == [0.0] * n
    assert bool((w.abs() > 0).all())
    assert bool(((w - vel[:, 1]).abs() <= CFG.accel_omega * CFG.control_dt + 1e-6).all())


def test_wall_across_the_line_to_the_goal_is_driven_around():
    """Touching circles, closed from y = -1.4 to 0.6, with the goal straight behind them."""
    obs = torch.tensor([[[1.5, y, 0.2] for y in (-1.2, -0.8, -0.4, 0.0, 0.4)]])
    reached, crashed, _ = simulate(DWA(CFG), torch.zeros(1), torch.tensor([[4.0, 0.0]]), obs,
                                   torch.ones(1, 5, dtype=torch.bool), t_max=30.0)
    assert bool(reached[0]) and not bool(crashed[0])


def test_goal_reached_gives_zero_command():
    pose = torch.tensor([[1.0, 1.0, 0.3], [1.0, 1.0, 2.0]])
    vel = torch.tensor([[0.4, 0.2], [0.0, 0.0]])
    goal = torch.tensor([[1.1, 1.05], [0.9, 1.0]])
    v, w = DWA(CFG)(pose, vel, goal, torch.zeros(2, 0, 3), torch.zeros(2, 0, dtype=torch.bool))
    assert v.tolist() == [0.0, 0.0] and w.tolist() == [0.0, 0.0]


def test_open_space_drives_toward_the_goal():
    pose, goal, obs, mask = _open_space(1)
    dwa, vel = DWA(CFG), torch.zeros(1, 2)
    for _ in range(30):
        v, w = dwa(pose, vel, goal, obs, mask)
        vel = torch.stack([v, w], 1)
        pose = dwa.rollout(pose, v, w)[:, 1]
    assert float(vel[0, 0]) == pytest.approx(CFG.v_max)
    assert abs(float(pose[0, 1])) < 1e-3 and abs(float(pose[0, 2])) < 1e-3


def test_a_robot_facing_away_from_its_goal_turns_on_a_tight_arc():
    """Goal 5 m ahead, robot facing it at 180° / 145° / 115° off: it turns back within ~1.4 m of the line
    to the goal (the speed term alone swept a 3 m loop out at 180°) and still gets there."""
    yaw = torch.tensor([math.pi - 0.01, 2.5, 2.0])
    n = len(yaw)
    pose = torch.zeros(n, 3)
    pose[:, 2] = yaw
    goal, vel, dwa = torch.tensor([[5.0, 0.0]]).expand(n, 2), torch.zeros(n, 2), DWA(CFG)
    lateral, reached = torch.zeros(n), torch.zeros(n, dtype=torch.bool)
    for _ in range(150):
        v, w = dwa(pose, vel, goal, torch.zeros(n, 0, 3), torch.zeros(n, 0, dtype=torch.bool))
        vel = vel + (torch.stack([v, w], 1) - vel) * 0.5  # the sandbox's tracking lag at 10 Hz
        pose = dwa.rollout(pose, vel[:, 0], vel[:, 1])[:, 1]
        lateral = torch.maximum(lateral, pose[:, 1].abs())
        reached |= torch.hypot(goal[:, 0] - pose[:, 0], goal[:, 1] - pose[:, 1]) < REACH
    assert bool(reached.all()) and float(lateral.max()) < 1.5, lateral


def test_behind_bearing_turns_left_to_a_goal_behind():
    """behind_bearing 3π/4, goal 5 m ahead; the robot faces away from it by 170° either way and by 120° to
    the right and left of the goal: the first two turn left (a robot facing away turns the same way
    whichever side the goal is a hair to), the 120° ones towards the goal. With the default (π, off) the
    170° ones turn towards the goal's side again."""
    yaw = torch.tensor([math.pi - 0.17, -(math.pi - 0.17), 2.1, -2.1])
    pose = torch.zeros(4, 3)
    pose[:, 2] = yaw  # goal bearing = -yaw
    goal, none = torch.tensor([[5.0, 0.0]]).expand(4, 2), torch.zeros(4, 0, 3)
    _, w = DWA(DWAConfig(behind_bearing=3 * math.pi / 4))(pose, torch.zeros(4, 2), goal, none,
                                                          torch.zeros(4, 0, dtype=torch.bool))
    assert [math.copysign(1, float(x)) for x in w] == [1, 1, -1, 1], w
    _, w = DWA(CFG)(pose[:2], torch.zeros(2, 2), goal[:2], none[:2], torch.zeros(2, 0, dtype=torch.bool))
    assert [math.copysign(1, float(x)) for x in w] == [-1, 1], w
    with pytest.raises(ValueError, match="behind_bearing"):
        DWAConfig(behind_bearing=math.pi / 2)


def test_bad_speed_credit_settings_are_refused():
    with pytest.raises(ValueError, match="full_speed_bearing"):
        DWAConfig(full_speed_bearing=math.pi / 2)
    with pytest.raises(ValueError, match="turning_speed"):
        DWAConfig(turning_speed=0.0)


def test_float64_and_cuda():
    pose, goal, obs, mask = _open_space(2)
    v, w = DWA(CFG)(pose.double(), torch.zeros(2, 2, dtype=torch.float64), goal.double(), obs.double(), mask)
    assert v.dtype == torch.float64 and float(v[0]) > 0
    if torch.cuda.is_available():
        dwa = DWA(CFG, "cuda")
        vc, wc = dwa(pose.cuda(), torch.zeros(2, 2, device="cuda"), goal.cuda(), obs.cuda(), mask.cuda())
        assert vc.is_cuda
        torch.testing.assert_close(vc.cpu(), v.float())


def test_bad_inputs_raise():
    dwa = DWA(CFG)
    pose, vel, goal = torch.zeros(2, 3), torch.zeros(2, 2), torch.ones(2, 2)
    obs, mask = torch.zeros(2, 1, 3), torch.ones(2, 1, dtype=torch.bool)
    bad = [
        dict(pose=torch.zeros(2, 2)),
        dict(pose=torch.zeros(0, 3), vel=torch.zeros(0, 2), goal=torch.zeros(0, 2),
             obstacles=torch.zeros(0, 1, 3), obstacle_mask=torch.ones(0, 1, dtype=torch.bool)),
        dict(vel=torch.zeros(3, 2)),
        dict(goal=torch.zeros(2, 3)),
        dict(obstacles=torch.zeros(2, 1, 2)),
        dict(obstacle_mask=torch.ones(2, 2, dtype=torch.bool)),
        dict(obstacle_mask=torch.ones(2, 1)),
        dict(pose=torch.tensor([[0.0, float("nan"), 0.0], [0.0, 0.0, 0.0]])),
        dict(vel=torch.tensor([[float("inf"), 0.0], [0.0, 0.0]])),
        dict(obstacles=torch.full((2, 1, 3), float("nan"))),
        dict(obstacles=torch.tensor([[[1.0, 1.0, -0.1]], [[1.0, 1.0, 0.1]]])),
        dict(pose=torch.zeros(2, 3, dtype=torch.int64)),
        dict(goal=[[0.0, 0.0], [0.0, 0.0]]),
    ]
    for override in bad:
        args = dict(pose=pose, vel=vel, goal=goal, obstacles=obs, obstacle_mask=mask) | override
        with pytest.raises(ValueError):
            dwa(**args)
    for kwargs in (dict(v_max=0.0), dict(omega_max=-1.0), dict(horizon=float("nan")), dict(n_v=0),
                   dict(robot_radius=-0.1), dict(lateral_accel_max=0.0), dict(fov=7.0)):
        with pytest.raises(ValueError):
            DWAConfig(**kwargs)
    DWAConfig(lateral_accel_max=math.inf)
