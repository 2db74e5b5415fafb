"""Shortest-path waypoints for DWA (training.route): the default course's wall, which plain DWA orbits in
front of, is driven around; with a clear line to the goal the guidance is the paper's DWA unchanged."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from sim_hw.scenes import build_scene
from training.dwa import DWA
from training.nav_env import NavConfig
from training.route import GridRouter, RouteConfig

TRACK_TAU = 0.3  # s, first-order command tracking of the walking robot


def _course(n: int):
    scene = build_scene("course")
    circles = np.broadcast_to(scene.obstacle_circles(), (n, *scene.obstacle_circles().shape)).copy()
    return scene, circles, np.ones(circles.shape[:2], dtype=bool)


def drive(n: int, routed: bool, seed: int = 0, t_max: float = 25.0):
    """Unicycle robots from the course start (headings +-0.3 rad) to the goal 5.5 m behind its wall."""
    torch.set_num_threads(1)
    scene, circles, mask = _course(n)
    dwa = DWA(NavConfig().dwa)
    goal = np.tile(scene.goal[:2], (n, 1))
    router = GridRouter(n)
    router.plan(np.arange(n), np.zeros((n, 2)), goal, circles, mask)
    rng = np.random.default_rng(seed)
    pose = np.stack([np.zeros(n), np.zeros(n), rng.uniform(-0.3, 0.3, n)], 1)
    vel, cmd = np.zeros((n, 2)), np.zeros((n, 2))
    reached, hit = np.zeros(n, bool), np.zeros(n, bool)
    obs, m = torch.from_numpy(circles), torch.from_numpy(mask)
    for _ in range(int(t_max / 0.1)):
        aim = router.carrots(pose[:, :2]) if routed else goal
        v, w = dwa(torch.from_numpy(pose), torch.from_numpy(cmd), torch.from_numpy(aim), obs, m)
        cmd = np.stack([v.numpy(), w.numpy()], 1)
        for _ in range(5):
            vel += (cmd - vel) * (0.02 / TRACK_TAU)
            pose += np.stack([vel[:, 0] * np.cos(pose[:, 2]), vel[:, 0] * np.sin(pose[:, 2]), vel[:, 1]], 1) * 0.02
            hit |= ~reached & (scene.distance_to_obstacles(pose[:, 0], pose[:, 1]) < 0.15)
            reached |= ~hit & (np.hypot(*(goal - pose[:, :2]).T) < 0.5)
    return reached, hit


def test_wall_centred_on_the_line_is_driven_around_with_waypoints():
    reached, hit = drive(32, routed=True)
    plain, plain_hit = drive(32, routed=False)
    print(f"course goal behind the wall: routed {reached.mean():.2f}, plain DWA {plain.mean():.2f}")
    assert not hit.any() and not plain_hit.any()
    assert reached.mean() >= 0.95
    assert plain.mean() < reached.mean() - 0.3  # what the waypoints are for: plain DWA orbits in front of it


def test_clear_line_to_the_goal_leaves_the_goal_as_the_aim():
    n = 3
    scene, circles, mask = _course(n)
    router = GridRouter(n)
    goal = np.array([[5.5, 0.0], [2.0, 1.5], [1.5, -1.0]])  # behind the wall; two in the open
    router.plan(np.arange(n), np.zeros((n, 2)), goal, circles, mask)
    aim = router.carrots(np.zeros((n, 2)))
    np.testing.assert_array_equal(aim[1:], goal[1:])
    # behind the wall: a point about lookahead metres down a path that leaves the line
    assert abs(aim[0, 1]) > 0.6 and 1.5 < np.hypot(*aim[0]) < 3.5
    assert scene.distance_to_obstacles(aim[0, 0], aim[0, 1]) > 0.4


def test_the_path_is_kept_from_wherever_the_robot_stands():
    """A robot already past the wall's edge on either side is led on round that side, not back."""
    n = 2
    scene, circles, mask = _course(n)
    router = GridRouter(n)
    router.plan(np.arange(n), np.zeros((n, 2)), np.tile([5.5, 0.0], (n, 1)), circles, mask)
    aim = router.carrots(np.array([[2.2, 1.2], [2.2, -1.2]]))
    assert (aim[:, 0] > 2.95).all()  # past the wall's back face
    assert aim[0, 1] > 0.3 and aim[1, 1] < -0.3  # on the side the robot is on


def test_no_path_means_aim_at_the_goal():
    n = 3
    _, circles, mask = _course(n)
    router = GridRouter(n)
    goal = np.array([[2.75, 0.0], [5.5, 0.0], [5.5, 0.0]])  # inside the wall; reachable; reachable
    router.plan(np.arange(n), np.zeros((n, 2)), goal, circles, mask)
    assert list(router.planned) == [False, True, True]
    xy = np.array([[0.0, 0.0], [-20.0, 0.0], [2.75, 0.0]])  # ok; outside the window; inside the wall
    aim = router.carrots(xy)
    np.testing.assert_array_equal(aim[0], goal[0])
    np.testing.assert_array_equal(aim[1], goal[1])
    np.testing.assert_array_equal(aim[2], goal[2])


@pytest.mark.parametrize("bad", [dict(window=(1.0, 0.0, -1.0, 1.0)), dict(resolution=0.0), dict(lookahead=float("nan")),
                                 dict(inflation=-0.1)])
def test_bad_config_raises(bad):
    with pytest.raises(ValueError, match="RouteConfig"):
        RouteConfig(**bad)
