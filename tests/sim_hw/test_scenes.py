"""Behaviour of the primitive-only scenes: exact heights, obstacle geometry, MJCF agreement with MuJoCo."""
from __future__ import annotations

import math
import time

import mujoco
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sim_hw.geometry import Box, Cylinder, HeightGrid, Scene, euler_to_quat, rotation_matrix
from sim_hw.scenes import SCENE_NAMES, build_scene

TAN10 = math.tan(math.radians(10.0))
_angle = st.floats(-math.pi, math.pi, allow_nan=False)
_half = st.floats(0.05, 1.0, allow_nan=False)
_angle_small = st.floats(-0.4, 0.4, allow_nan=False)


def custom(boxes=(), cylinders=(), extent=(-3.0, 3.0, -3.0, 3.0)) -> Scene:
    return Scene("custom", tuple(boxes), tuple(cylinders), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0), extent, {})


def compile_scene(scene: Scene, angle: str = "degree") -> tuple[mujoco.MjModel, mujoco.MjData]:
    xml = (f'<mujoco><compiler angle="{angle}"/><default><default class="terrain"/><default class="obstacle"/>'
           f'</default><worldbody><geom name="floor" type="plane" size="10 10 .1"/>{scene.mjcf_worldbody()}'
           "</worldbody></mujoco>")
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    return model, data


def ray_heights(model, data, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    gid = np.zeros(1, np.int32)
    down = np.array([0.0, 0.0, -1.0])
    return np.array([5.0 - mujoco.mj_ray(model, data, np.array([a, b, 5.0]), down, None, 1, -1, gid)
                     for a, b in zip(x, y)])


def brute_box_top(box: Box, x: float, y: float) -> float:
    """Independent check: intersect the vertical line with each of the 6 face planes, keep the hits that lie
    on the face, take the highest (-inf if none)."""
    r, c, h = rotation_matrix(box.euler), np.array(box.center), np.array(box.half_size)
    best = -np.inf
    for k in range(3):
        n = r[:, k]
        if abs(n[2]) < 1e-12:
            continue
        for sign in (-1.0, 1.0):
            point_on_face = c + sign * h[k] * n
            z = point_on_face[2] - (n[0] * (x - point_on_face[0]) + n[1] * (y - point_on_face[1])) / n[2]
            q = r.T @ (np.array([x, y, z]) - c)
            if np.all(np.abs(q) <= h + 1e-9):
                best = max(best, z)
    return best


# ---- exact heights on known points --------------------------------------------------------------------

def test_flat_is_ground_everywhere():
    s = build_scene("flat")
    assert s.goal[:2] == (5.0, 0.0) and s.boxes == () and s.cylinders == ()
    np.testing.assert_array_equal(s.height_at(np.linspace(-9, 9, 7), 1.0), np.zeros(7))


def test_stairs_up_treads_landing_and_ground():
    s = build_scene("stairs_up")  # 0.10 x 0.30, 6 rises from x = 1.5
    treads = 1.5 + (np.arange(5) + 0.5) * 0.3
    np.testing.assert_allclose(s.height_at(treads, 0.3), 0.1 * np.arange(1, 6), atol=1e-12)
    np.testing.assert_allclose(s.height_at([1.5 + 5 * 0.3 + 0.05, s.goal[0]], [0.0, s.goal[1]]), [0.6, 0.6], atol=1e-12)
    assert s.height_at(1.49, 0.0) == 0.0 and s.height_at(1.51, 0.0) == pytest.approx(0.1)
    assert s.height_at(treads[2], 1.01) == 0.0  # beside the 2 m wide flight
    assert s.height_at(*s.start[:2]) == 0.0


def test_stairs_down_starts_on_platform():
    s = build_scene("stairs_down", step_height=0.12, n_steps=4)
    assert s.height_at(*s.start[:2]) == pytest.approx(0.48)
    treads = 1.5 + (np.arange(3) + 0.5) * 0.3
    np.testing.assert_allclose(s.height_at(treads, -0.5), [0.36, 0.24, 0.12], atol=1e-12)
    assert s.height_at(*s.goal[:2]) == 0.0 and s.goal[0] > 1.5 + 3 * 0.3


def test_pyramid_stairs_down_step_down_every_side_and_refuse_a_tile_too_narrow():
    s = build_scene("stairs_down", step_height=0.08, n_steps=5, width=3.6, pyramid=True)
    assert s.height_at(*s.start[:2]) == pytest.approx(0.40)
    treads = (np.arange(4) + 0.5) * 0.3
    expected = [0.32, 0.24, 0.16, 0.08]
    np.testing.assert_allclose(s.height_at(1.5 + treads, 0.0), expected, atol=1e-12)  # ahead: the flight
    np.testing.assert_allclose(s.height_at(-0.6 - treads, 0.0), expected, atol=1e-12)  # behind the start
    for side in (1.0, -1.0):  # beside it, as wide as the platform leaves of the 3.6 m
        np.testing.assert_allclose(s.height_at(0.5, side * (0.6 + treads)), expected, atol=1e-12)
    # nowhere a drop of more than one rise: walk a ring of rays out from the start in every direction
    angles = np.linspace(-np.pi, np.pi, 72, endpoint=False)
    r = np.linspace(0.0, 4.0, 801)[:, None]
    h = s.height_at(r * np.cos(angles), r * np.sin(angles))
    assert np.abs(np.diff(h, axis=0)).max() == pytest.approx(0.08) and h[-1].max() == 0.0
    assert s.height_at(*s.goal[:2]) == 0.0
    with pytest.raises(ValueError, match="pyramid of 5 steps"):
        build_scene("stairs_down", n_steps=5, width=3.0, pyramid=True)


def test_stairs_up_as_a_hill_step_down_past_the_landing_and_beside_it():
    s = build_scene("stairs_up", step_height=0.08, n_steps=5, width=3.6, pyramid=True)
    treads = (np.arange(4) + 0.5) * 0.3
    np.testing.assert_allclose(s.height_at(1.5 + treads, 0.0), [0.08, 0.16, 0.24, 0.32], atol=1e-12)  # the flight up
    assert s.height_at(*s.goal[:2]) == pytest.approx(0.40)  # the goal on the 2 m top landing
    np.testing.assert_allclose(s.height_at(4.7 + treads, 0.0), [0.32, 0.24, 0.16, 0.08], atol=1e-12)  # down past it
    np.testing.assert_allclose(s.height_at(3.7, 0.6 + treads), [0.32, 0.24, 0.16, 0.08], atol=1e-12)  # and beside it
    # from the landing, nowhere a drop of more than one rise
    angles = np.linspace(-np.pi, np.pi, 72, endpoint=False)
    r = np.linspace(0.0, 4.0, 801)[:, None]
    h = s.height_at(3.7 + r * np.cos(angles), r * np.sin(angles))
    assert np.abs(np.diff(h, axis=0)).max() == pytest.approx(0.08) and h[-1].max() == 0.0
    assert s.height_at(*s.start[:2]) == 0.0 and s.extent[0] <= -1.0 and s.extent[1] >= 5.9 + 1.0
    with pytest.raises(ValueError, match="pyramid of 5 steps"):
        build_scene("stairs_up", n_steps=5, width=3.0, pyramid=True)


def test_slope_up_as_a_hill_ramps_down_past_its_landing_and_beside_it():
    s = build_scene("slope_up", angle_deg=10.0, length=2.5, width=3.9, hill=True)
    rise = 2.5 * TAN10
    (hill,) = s.frustums
    assert s.height_at(*s.goal[:2]) == pytest.approx(rise) and s.goal[0] == pytest.approx(4.5)
    assert hill.runs == (2.5, 2.5, 1.35, 1.35) and hill.top_half == pytest.approx((0.5, 0.6))
    xs, ys = np.meshgrid(np.linspace(-1.0, 9.0, 1001), np.linspace(-2.5, 2.5, 501), indexing="ij")
    h = s.height_at(xs, ys)
    assert np.abs(np.diff(h, axis=0)).max() < 0.01 and np.abs(np.diff(h, axis=1)).max() < 0.01  # no step anywhere
    np.testing.assert_allclose(s.height_at(5.0 + np.array([0.5, 1.25, 2.0]), 0.0), rise * np.array([0.8, 0.5, 0.2]),
                               atol=1e-12)
    np.testing.assert_allclose(s.height_at(1.5 + np.array([0.0, 1.25, 2.5]), 0.0), rise * np.array([0.0, 0.5, 1.0]),
                               atol=1e-12)
    assert s.height_at(4.5, 1.275) == pytest.approx(rise / 2)  # beside the landing: half way down its side
    assert s.height_at(0.0, 0.0) == 0.0 and s.extent[1] >= 7.5
    plain = build_scene("slope_up", angle_deg=10.0, length=2.5, width=3.6)
    assert plain.height_at(4.5, 1.8 + 1e-6) == 0.0 and plain.height_at(6.0 + 1e-6, 0.0) == 0.0  # the drops it replaces


def test_slope_down_as_a_hill_falls_away_on_every_side_without_a_step():
    """The start platform is the top of a frustum: the ramp ahead, the same ramp mirrored behind, and sides
    falling over what the width leaves beside a 1.2 m top; no step anywhere, corners included."""
    s = build_scene("slope_down", angle_deg=10.0, length=2.5, width=3.9, hill=True)
    rise = 2.5 * TAN10
    (hill,) = s.frustums
    assert not s.boxes and hill.top_half[1] == pytest.approx(0.6) and hill.runs == (2.5, 2.5, 1.35, 1.35)
    xs, ys = np.meshgrid(np.linspace(-5.0, 6.5, 1151), np.linspace(-2.5, 2.5, 501), indexing="ij")
    h = s.height_at(xs, ys)
    assert np.abs(np.diff(h, axis=0)).max() < 0.01 and np.abs(np.diff(h, axis=1)).max() < 0.01
    assert h.max() == pytest.approx(rise) and s.height_at(*s.start[:2]) == pytest.approx(rise)
    np.testing.assert_allclose(s.height_at(np.array([-1.0, -2.25, -3.5, 2.75]), 0.0), rise * np.array([1, 0.5, 0, 0.5]),
                               atol=1e-12)
    # beside the top the sides fall over 1.35 m; at a corner the steeper of the two sides governs
    np.testing.assert_allclose(s.height_at(0.0, np.array([0.6, 1.275, -1.95])), rise * np.array([1, 0.5, 0]),
                               atol=1e-12)
    assert s.height_at(2.75, 1.275) == pytest.approx(rise * 0.5)  # 0.5 of both runs: the same height
    assert s.height_at(2.0, 1.275) == pytest.approx(rise * 0.5) and s.height_at(2.75, 0.9) == pytest.approx(rise * 0.5)
    assert s.extent[0] <= -3.5 - 1.0 and s.extent[2] <= -1.95
    plain = build_scene("slope_down", angle_deg=10.0, length=2.5, width=3.6)
    assert plain.height_at(-1.0 - 1e-6, 0.0) == 0.0 and plain.height_at(0.0, 1.8 + 1e-6) == 0.0  # the drops it replaces
    with pytest.raises(ValueError, match="hill needs width"):
        build_scene("slope_down", width=1.2, hill=True)
    with pytest.raises(ValueError, match="no parameter"):
        build_scene("slope_down", descent=True)


def test_a_hill_in_mujoco_is_where_its_heights_say():
    """The frustum's convex mesh, compiled by MuJoCo, meets downward rays at height_at, corners and foot
    included: a mesh geom without pos/quat keeps its vertices where mjcf_assets wrote them."""
    s = build_scene("slope_down", angle_deg=12.0, length=2.0, width=3.4, hill=True)
    xml = (f'<mujoco><asset>{s.mjcf_assets()}</asset><default><default class="terrain"/></default><worldbody>'
           f'<geom name="floor" type="plane" size="10 10 .1"/>{s.mjcf_worldbody()}</worldbody></mujoco>')
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    rng = np.random.default_rng(3)
    x, y = rng.uniform(-4.0, 5.5, 400), rng.uniform(-2.2, 2.2, 400)
    np.testing.assert_allclose(np.maximum(ray_heights(model, data, x, y), 0.0), s.height_at(x, y), atol=1e-6)
    grid = s.height_grid(0.02)
    np.testing.assert_allclose(grid.lookup(x, y), s.height_at(x, y), atol=2e-3)


def test_frustums_refuse_bad_shapes():
    from sim_hw.geometry import Frustum

    Frustum("ok", (0.0, 0.0), (1.0, 0.5), 0.2, (1.0, 1.0, 0.5, 0.5))
    for kwargs, match in (({"height": 0.0}, "> 0"), ({"runs": (1.0, 1.0, 0.5)}, "runs"),
                          ({"top_half": (1.0, float("nan"))}, "finite"), ({"kind": "obstacle"}, "terrain")):
        args = dict(name="bad", center=(0.0, 0.0), top_half=(1.0, 0.5), height=0.2, runs=(1.0, 1.0, 0.5, 0.5)) | kwargs
        with pytest.raises(ValueError, match=match):
            Frustum(**args)


@pytest.mark.parametrize("name", ["stairs_up", "stairs_down"])
def test_shared_tread_faces_leave_no_hole(name):
    """Exactly on the face two treads share, the surface is one of theirs, never the ground below (a
    rounding miss there once left a 0 m trench in the height grid and the elevation bench)."""
    s = build_scene(name)
    faces = 1.5 + np.arange(1, 6) * 0.3
    h = s.height_at(faces, np.zeros_like(faces))
    below, above = s.height_at(faces - 1e-6, 0.0), s.height_at(faces + 1e-6, 0.0)
    assert np.all((np.isclose(h, below) | np.isclose(h, above)) & (h > 0.05))


def test_slope_up_exact_on_pitched_face():
    s = build_scene("slope_up")  # 10 deg over 3 m from x = 1.5
    for d in (0.01, 0.3, 1.5, 2.99):
        assert s.height_at(1.5 + d, 0.7) == pytest.approx(d * TAN10, abs=1e-12)
    assert s.height_at(1.5 - 1e-6, 0.0) == 0.0
    assert s.height_at(*s.goal[:2]) == pytest.approx(3.0 * TAN10, abs=1e-12)
    assert s.height_at(3.0, 1.01) == 0.0


def test_slope_down_mirrors():
    s = build_scene("slope_down", angle_deg=20.0, length=1.0)
    rise = math.tan(math.radians(20.0))
    assert s.height_at(*s.start[:2]) == pytest.approx(rise)
    assert s.height_at(1.75, 0.0) == pytest.approx(0.75 * rise, abs=1e-12)
    assert s.height_at(*s.goal[:2]) == 0.0


def test_beam_top_versus_beside():
    s = build_scene("beam")  # 0.25 wide, 4 m long, 0.15 high from x = 1.0
    assert s.height_at(3.0, 0.0) == pytest.approx(0.15) and s.height_at(3.0, 0.124) == pytest.approx(0.15)
    assert s.height_at(3.0, 0.126) == 0.0 and s.height_at(3.0, -0.3) == 0.0
    assert s.height_at(*s.start[:2]) == 0.0 and s.height_at(*s.goal[:2]) == pytest.approx(0.15)


@settings(max_examples=30, deadline=None)
@given(e1=st.tuples(_angle_small, _angle_small, _angle), e2=st.tuples(_angle_small, _angle_small, _angle),
       seed=st.integers(0, 2**31 - 1))
def test_overlapping_boxes_take_the_highest_surface(e1, e2, seed):
    rng = np.random.default_rng(seed)
    boxes = [Box("low", (0.0, 0.0, 0.2), (1.0, 0.8, 0.2), e1),
             Box("high", tuple(rng.uniform(-0.8, 0.8, 2)) + (0.3,), tuple(rng.uniform(0.05, 0.4, 3)), e2)]
    s = custom(boxes, [Cylinder("pin", tuple(rng.uniform(-0.8, 0.8, 2)), 0.07, 0.3, base_z=0.3)])
    xy = rng.uniform(-1.5, 1.5, size=(300, 2))
    pin = s.cylinders[0]
    expected = [max(0.0, *(brute_box_top(b, x, y) for b in boxes),
                    pin.base_z + pin.height if math.hypot(x - pin.center[0], y - pin.center[1]) <= pin.radius else 0.0)
                for x, y in xy]
    np.testing.assert_allclose(s.height_at(xy[:, 0], xy[:, 1]), expected, atol=1e-9)


def test_obstacles_count_in_height_and_broadcasting():
    s = custom(cylinders=[Cylinder("post", (1.0, 0.0), 0.2, 0.8, base_z=0.1)])
    assert s.height_at(1.0, 0.1) == pytest.approx(0.9) and s.height_at(1.0, 0.21) == 0.0
    assert s.height_at(np.zeros((4, 1)), np.zeros((1, 5))).shape == (4, 5)
    assert np.shape(s.height_at(0.0, 0.0)) == ()
    assert np.isnan(s.height_at([np.nan, np.inf], [0.0, 0.0])).all()


@settings(max_examples=40, deadline=None)
@given(euler=st.tuples(_angle, _angle, _angle), half=st.tuples(_half, _half, _half),
       seed=st.integers(0, 2**31 - 1))
def test_rotated_box_matches_brute_force(euler, half, seed):
    box = Box("b", (0.3, -0.2, 0.4), half, euler)
    s = custom([box])
    xy = np.random.default_rng(seed).uniform(-2.0, 2.0, size=(60, 2))
    expected = [max(brute_box_top(box, x, y), 0.0) for x, y in xy]
    np.testing.assert_allclose(s.height_at(xy[:, 0], xy[:, 1]), expected, atol=1e-9)


# ---- obstacles ----------------------------------------------------------------------------------------

def test_obstacle_layout_is_seeded_and_respects_gaps():
    a, b = build_scene("obstacles", seed=3), build_scene("obstacles", seed=3)
    assert a == b and a.mjcf_worldbody() == b.mjcf_worldbody()
    assert build_scene("obstacles", seed=4).boxes != a.boxes
    for seed in range(4):
        s = build_scene("obstacles", seed=seed, min_gap=0.5)
        obs = s.obstacles()
        assert len(s.boxes) == 6 and len(s.cylinders) == 6 and len(obs) == 12 and s.goal[:2] == (8.0, 0.0)
        for box in s.boxes:
            assert all(0.1 <= h <= 0.3 for h in box.half_size[:2]) and 0.5 <= 2 * box.half_size[2] <= 1.2
        for cyl in s.cylinders:
            assert 0.1 <= cyl.radius <= 0.3 and 0.5 <= cyl.height <= 1.2
        assert s.distance_to_obstacles(*s.start[:2]) >= 1.0 and s.distance_to_obstacles(*s.goal[:2]) >= 1.0
        _assert_inside_and_apart(obs, (1.0, 7.0, -2.5, 2.5), 0.5)
    for seed in range(3):  # a region around start and goal: they are still kept 1 m clear
        s = build_scene("obstacles", seed=seed, n_boxes=8, n_cylinders=8, region=(-2.0, 10.0, -2.0, 2.0), min_gap=0.3)
        assert s.distance_to_obstacles(*s.start[:2]) >= 1.0 and s.distance_to_obstacles(*s.goal[:2]) >= 1.0
        _assert_inside_and_apart(s.obstacles(), (-2.0, 10.0, -2.0, 2.0), 0.3)


def _assert_inside_and_apart(obs, region, gap):
    xmin, xmax, ymin, ymax = region
    for o in obs:
        pts = footprint_points(o)
        assert (pts[:, 0] >= xmin).all() and (pts[:, 0] <= xmax).all()
        assert (pts[:, 1] >= ymin).all() and (pts[:, 1] <= ymax).all()
        others = custom([p for p in obs if p is not o and isinstance(p, Box)],
                        [p for p in obs if p is not o and isinstance(p, Cylinder)])
        assert others.distance_to_obstacles(pts[:, 0], pts[:, 1]).min() >= gap - 1e-9


def test_a_layout_that_does_not_fit_is_drawn_again_and_one_that_fitted_stays():
    """Seeds 15 and 16 of the densest navigation tile paint the one-by-one placement into a corner
    on their first draw; they are drawn again. Every other seed keeps the layout it always had."""
    from sim_hw.scenes import _Crowded, _obstacle_layout

    dense = dict(n_boxes=3, n_cylinders=4, n_walls=1, region=(1.0, 5.5, -1.7, 1.7), min_gap=0.6)
    for seed in (14, 15, 16, 17):
        s = build_scene("obstacles", seed=seed, **dense)
        assert len(s.obstacles()) == 8
        _assert_inside_and_apart(s.obstacles(), dense["region"], 0.6)
        try:
            first = _obstacle_layout(np.random.default_rng(seed), **dense)
        except _Crowded:
            assert seed in (15, 16)
        else:
            assert seed not in (15, 16) and tuple(first["boxes"]) == s.boxes
    with pytest.raises(ValueError, match="could not place 0 walls, 40 boxes and 40 cylinders.*in 20 layouts"):
        build_scene("obstacles", n_boxes=40, n_cylinders=40)



def test_walls_join_the_clutter_with_the_same_gaps():
    plain = build_scene("obstacles", seed=2)
    for seed in range(4):
        s = build_scene("obstacles", seed=seed, n_walls=2, n_boxes=3, n_cylinders=3, min_gap=0.5)
        walls = [b for b in s.boxes if b.name.startswith("obs_wall_")]
        assert len(walls) == 2 and len(s.obstacles()) == 8
        for w in walls:
            assert 0.8 <= 2 * w.half_size[0] <= 1.4 and 0.2 <= 2 * w.half_size[1] <= 0.4 and w.kind == "obstacle"
            others = [p for p in s.obstacles() if p is not w]
            gap = custom([p for p in others if isinstance(p, Box)], [p for p in others if isinstance(p, Cylinder)])
            pts = footprint_points(w)
            assert gap.distance_to_obstacles(pts[:, 0], pts[:, 1]).min() >= 0.5 - 1e-9
        assert s.distance_to_obstacles(*s.start[:2]) >= 1.0 and s.distance_to_obstacles(*s.goal[:2]) >= 1.0
    assert build_scene("obstacles", seed=2, n_walls=0) == plain
    assert not any(b.name.startswith("obs_wall_") for b in plain.boxes)

def test_walkable_ground_drops_the_obstacles_and_keeps_the_terrain():
    ramp = Box("ramp", (0.0, 0.0, 0.0), (1.0, 1.0, 0.1), (0.0, 0.2, 0.0))
    post, column = Box("post", (2.0, 0.0, 0.5), (0.2, 0.2, 0.5), kind="obstacle"), Cylinder("c", (-2.0, 0.0), 0.3, 1.0)
    scene = custom([ramp, post], [column])
    ground = scene.walkable
    assert ground.obstacles() == () and ground.boxes == (ramp,) and ground.name == "custom_walkable"
    assert scene.height_at(2.0, 0.0) == pytest.approx(1.0) and ground.height_at(2.0, 0.0) == 0.0
    assert scene.height_at(-2.0, 0.0) == pytest.approx(1.0) and ground.height_at(-2.0, 0.0) == 0.0
    x, y = np.meshgrid(np.linspace(-1.2, 1.2, 25), np.linspace(-1.2, 1.2, 25))
    np.testing.assert_array_equal(ground.height_at(x, y), scene.height_at(x, y))  # the ramp is ground
    assert scene.walkable is ground  # built once


def footprint_points(o: Box | Cylinder, n: int = 25) -> np.ndarray:
    """Points filling an obstacle footprint, boundary included."""
    u, v = (g.ravel() for g in np.meshgrid(np.linspace(-1, 1, n), np.linspace(-1, 1, n)))
    if isinstance(o, Cylinder):
        keep = u**2 + v**2 <= 1.0
        return np.stack([o.center[0] + o.radius * u[keep], o.center[1] + o.radius * v[keep]], 1)
    lx, ly = u * o.half_size[0], v * o.half_size[1]
    c, s = math.cos(o.euler[2]), math.sin(o.euler[2])
    return np.stack([o.center[0] + c * lx - s * ly, o.center[1] + s * lx + c * ly], 1)


@pytest.mark.parametrize("max_radius", [0.3, 0.12])
def test_obstacle_circles_cover_every_footprint(max_radius):
    wall = Box("wall", (2.0, 1.0, 0.5), (1.2, 0.05, 0.5), (0.0, 0.0, 0.4), "obstacle")
    big = Box("big", (-1.0, -1.0, 0.5), (0.7, 0.45, 0.5), (0.0, 0.0, -1.1), "obstacle")
    small = Box("small", (0.0, 2.0, 0.2), (0.1, 0.05, 0.2), kind="obstacle")
    ramp = Box("ramp", (0.0, 0.0, 0.0), (1.0, 1.0, 0.1), (0.0, 0.2, 0.0))  # terrain: not an obstacle
    scenes = [custom([wall, big, small, ramp], [Cylinder("c", (1.0, -2.0), 0.45, 1.0)]),
              *(build_scene("obstacles", seed=k) for k in range(3)), build_scene("course")]
    for s in scenes:
        circles = s.obstacle_circles(max_radius)
        for o in s.obstacles():
            pts = footprint_points(o)
            d = np.hypot(pts[:, None, 0] - circles[:, 0], pts[:, None, 1] - circles[:, 1]) - circles[:, 2]
            assert (d.min(axis=1) <= 1e-12).all(), o.name
    # Order: wall and big box (split), the small box (one circumcircle), the cylinder (kept whole).
    circles = scenes[0].obstacle_circles(max_radius)
    assert len(circles) > 4
    assert (circles[:-1, 2] <= max_radius + 1e-12).all()
    np.testing.assert_allclose(circles[-2], [0.0, 2.0, math.hypot(0.1, 0.05)])
    assert circles[-1].tolist() == [1.0, -2.0, 0.45]
    with pytest.raises(ValueError, match="max_radius"):
        scenes[0].obstacle_circles(0.0)


def test_distance_to_obstacles_known_values():
    s = custom([Box("b", (2.0, 0.0, 0.5), (0.5, 0.25, 0.5), kind="obstacle"),
                Box("r", (-2.0, 0.0, 0.5), (0.5, 0.25, 0.5), (0.0, 0.0, math.pi / 2), "obstacle"),
                Box("terrain", (0.0, 0.0, 0.1), (0.2, 0.2, 0.1))],
               [Cylinder("c", (0.0, 3.0), 0.5, 1.0)])
    x = np.array([3.5, 2.0, 3.5, 2.1, -2.0, -2.0, 0.0, 0.0, 0.0])
    y = np.array([0.0, 1.25, 1.25, 0.1, 1.5, -0.75, 4.0, 3.1, 0.0])
    expected = [1.0, 1.0, math.sqrt(2.0), 0.0, 1.0, 0.25, 0.5, 0.0, 1.5]  # the terrain box is no obstacle
    np.testing.assert_allclose(s.distance_to_obstacles(x, y), expected, atol=1e-12)
    assert s.distance_to_obstacles(np.zeros((3, 1)), np.zeros((1, 2))).shape == (3, 2)
    assert np.isinf(custom().distance_to_obstacles(0.0, 0.0))
    assert custom().obstacle_circles().shape == (0, 3)


def test_course_blocks_straight_line():
    s = build_scene("course")
    assert s == build_scene("course")
    (sx, sy, _), (gx, gy, _) = s.start, s.goal
    assert 5.0 <= math.hypot(gx - sx, gy - sy) <= 6.0
    line = np.linspace(0.0, 1.0, 501)
    assert s.distance_to_obstacles(sx + line * (gx - sx), sy + line * (gy - sy)).min() == 0.0
    assert s.distance_to_obstacles(sx, sy) > 0.5 and s.distance_to_obstacles(gx, gy) > 0.5
    assert s.height_at(sx, sy) == 0.0 and s.height_at(gx, gy) == 0.0
    assert any(b.kind == "terrain" and b.euler[1] != 0.0 for b in s.boxes)  # a ramp
    steps = sorted({round(2 * b.half_size[2], 6) for b in s.boxes if b.kind == "terrain" and not any(b.euler)})
    assert steps[:2] == [0.08, 0.16]


def test_course_is_a_room_and_its_ways_round_the_wall_keep_clear_of_the_terrain():
    s = build_scene("course")
    r = np.linspace(0.0, 12.0, 1201)
    for a in np.linspace(-math.pi, math.pi, 72, endpoint=False):  # every bearing from the start meets a wall
        assert s.distance_to_obstacles(r * math.cos(a), r * math.sin(a)).min() == 0.0
    xmin, xmax, ymin, ymax = s.extent
    assert all(xmin <= b.center[0] <= xmax and ymin <= b.center[1] <= ymax for b in s.boxes)
    wall = next(b for b in s.boxes if b.name == "course_wall")
    inner = min(abs(b.center[1]) - b.half_size[1] for b in s.boxes if b.kind == "terrain")
    assert inner - (abs(wall.center[1]) + wall.half_size[1]) >= 1.5 - 1e-9  # the ramp's and steps' side faces


def test_detour_wall_blocks_the_line_and_leaves_a_way_round():
    s = build_scene("detour")
    assert s == build_scene("detour") and s.goal == (5.0, 0.0, 0.0) and s.params["wall_length"] == 1.2
    line = np.linspace(0.0, 5.0, 501)
    assert s.distance_to_obstacles(line, np.zeros_like(line)).min() == 0.0  # in between
    for seed in range(20):
        rng = np.random.default_rng(seed)
        length, distance = rng.uniform(0.8, 1.8), rng.uniform(2.0, 3.0)
        d = build_scene("detour", seed, wall_length=length, wall_distance=distance, offset=rng.uniform(-0.3, 0.3),
                        yaw_deg=rng.uniform(-30, 30), n_posts=2)
        (wall,), posts = d.boxes, d.cylinders
        assert wall.kind == "obstacle" and len(posts) == 2 and d.height_at(0.0, 0.0) == 0.0
        assert d.distance_to_obstacles(line, np.zeros_like(line)).min() == 0.0
        assert d.distance_to_obstacles(0.0, 0.0) >= 1.0 and d.distance_to_obstacles(5.0, 0.0) >= 1.0
        # the posts stand >= 0.8 m clear of the wall's bounding circle: a 0.7 m wide robot passes
        for p in posts:
            assert math.hypot(p.center[0] - distance, p.center[1] - wall.center[1]) - p.radius \
                - math.hypot(0.15, length / 2) >= 0.8 - 1e-9
    assert build_scene("detour", 1, n_posts=2).cylinders != build_scene("detour", 2, n_posts=2).cylinders


# ---- MuJoCo agreement ---------------------------------------------------------------------------------

def tilted_scene() -> Scene:
    return custom([Box("ridge", (0.0, 0.0, 0.3), (0.6, 0.4, 0.3), (0.7, 0.5, 0.3)),
                   Box("wedge", (1.2, -1.0, 0.0), (0.5, 0.5, 0.5), (0.0, math.pi / 4, 0.2)),
                   Box("crate", (-1.2, 1.0, 0.25), (0.3, 0.2, 0.25), (0.0, 0.0, 0.9), "obstacle"),
                   Box("platform", (-1.2, -1.2, 0.1), (0.6, 0.6, 0.1))],
                  [Cylinder("stone", (1.5, 1.5), 0.4, 0.2, kind="terrain"),
                   Cylinder("post", (-1.3, -1.1), 0.1, 1.0, base_z=0.2)])  # stands on the platform


@pytest.mark.parametrize("name", [*SCENE_NAMES, "obstacles_seed7", "tilted"])
def test_mjcf_compiles_and_rays_agree_with_height_at(name):
    s = tilted_scene() if name == "tilted" else build_scene("obstacles", seed=7) if name == "obstacles_seed7" \
        else build_scene(name)
    model, data = compile_scene(s)
    prims = (*s.boxes, *s.cylinders)
    assert model.ngeom == 1 + len(prims) and mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "floor") == 0
    xml = s.mjcf_worldbody()
    for p in prims:
        assert mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, p.name) > 0
        assert f'name="{p.name}" class="{p.kind}"' in xml
    assert "plane" not in xml
    xmin, xmax, ymin, ymax = s.extent
    rng = np.random.default_rng(0)
    x, y = rng.uniform(xmin - 0.5, xmax + 0.5, 400), rng.uniform(ymin - 0.5, ymax + 0.5, 400)
    if prims:  # also aim at every primitive, so small ones are hit for sure
        x = np.concatenate([x, [p.center[0] for p in prims]])
        y = np.concatenate([y, [p.center[1] for p in prims]])
    np.testing.assert_allclose(ray_heights(model, data, x, y), s.height_at(x, y), atol=1e-6, rtol=0)


def test_mjcf_rotation_convention_independent_of_compiler_angle():
    s = tilted_scene()
    for angle in ("degree", "radian"):
        model, _ = compile_scene(s, angle)
        for b in s.boxes:
            gid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, b.name)
            mat = np.zeros(9)
            mujoco.mju_quat2Mat(mat, model.geom_quat[gid])
            np.testing.assert_allclose(mat.reshape(3, 3), rotation_matrix(b.euler), atol=1e-12)
    # Box.euler means what MuJoCo's own euler attribute means (intrinsic 'xyz', radians).
    euler = (0.7, -0.5, 1.9)
    model = mujoco.MjModel.from_xml_string(
        '<mujoco><compiler angle="radian"/><worldbody>'
        f'<geom type="box" size="1 1 1" euler="{" ".join(map(str, euler))}"/></worldbody></mujoco>')
    np.testing.assert_allclose(model.geom_quat[0], euler_to_quat(euler), atol=1e-12)


# ---- height grid --------------------------------------------------------------------------------------

def test_height_grid_lookup():
    s = build_scene("slope_up")
    g = s.height_grid(resolution=0.02, margin=0.5)
    nx, ny = g.heights.shape
    gx = g.origin[0] + np.arange(nx) * g.resolution
    gy = g.origin[1] + np.arange(ny) * g.resolution
    assert gx[0] <= s.extent[0] - 0.5 and gx[-1] >= s.extent[1] + 0.5 - 1e-9 and gy[-1] >= s.extent[3] + 0.5 - 1e-9
    np.testing.assert_allclose(g.lookup(gx[:, None], gy[None, :]), g.heights, atol=1e-12)
    # Where the terrain is one plane over a cell's neighbourhood (away from edges and kinks), the bilinear
    # lookup is exact: flat parts and the ramp alike. Planarity is judged on a 7x7 stencil over +-1.5 cells.
    rng = np.random.default_rng(1)
    x, y = rng.uniform(s.extent[0], s.extent[1], 4000), rng.uniform(s.extent[2], s.extent[3], 4000)
    dx, dy = (o.ravel() for o in np.meshgrid(*2 * [np.linspace(-1.5, 1.5, 7) * g.resolution], indexing="ij"))
    around = s.height_at(x[:, None] + dx, y[:, None] + dy)
    a = np.stack([dx, dy, np.ones_like(dx)], 1)
    residual = np.abs(around - (around @ np.linalg.pinv(a).T) @ a.T).max(axis=1)
    planar = residual < 1e-9
    assert planar.mean() > 0.8 and (np.abs(s.height_at(x[planar], y[planar]) - 0.0) > 0.01).sum() > 100
    np.testing.assert_allclose(g.lookup(x[planar], y[planar]), s.height_at(x[planar], y[planar]), atol=1e-9)
    assert g.lookup(np.zeros((2, 1)), np.zeros(3)).shape == (2, 3)


def test_height_grid_bilinear_and_clamped():
    g = HeightGrid((0.0, 0.0), 1.0, np.array([[0.0, 1.0], [2.0, 3.0]]))
    np.testing.assert_allclose(g.lookup([0.5, 0.25, -5.0, 5.0, 5.0, 0.5], [0.5, 0.0, -5.0, 5.0, 0.5, -9.0]),
                               [1.5, 0.5, 0.0, 3.0, 2.5, 1.0])
    with pytest.raises(ValueError):
        HeightGrid((0.0, 0.0), 0.1, np.zeros((1, 5)))
    with pytest.raises(ValueError):
        HeightGrid((0.0, 0.0), 0.0, np.zeros((3, 5)))


# ---- validation ---------------------------------------------------------------------------------------

@pytest.mark.parametrize("name, params, match", [
    ("stairs", {}, "valid names: flat, stairs_up"),
    ("flat", {"length": 3.0}, "valid parameters: none"),
    ("stairs_up", {"step_hieght": 0.1}, "step_height"),
    ("stairs_up", {"step_height": -0.1}, "step_height"),
    ("stairs_up", {"n_steps": 0}, "n_steps"),
    ("stairs_down", {"n_steps": 2.5}, "n_steps"),
    ("stairs_down", {"width": float("nan")}, "width"),
    ("slope_up", {"angle_deg": 45.0}, "angle_deg"),
    ("slope_down", {"length": float("inf")}, "length"),
    ("beam", {"start_x": 0.0}, "start_x"),
    ("beam", {"height": "tall"}, "height"),
    ("obstacles", {"region": (1.0, 1.2, -2.0, 2.0)}, "region"),
    ("obstacles", {"min_gap": -0.1}, "min_gap"),
    ("obstacles", {"n_boxes": 40, "n_cylinders": 40}, "could not place"),
    ("course", {"seed_": 1}, "valid parameters: none"),
    ("detour", {"offset": 0.7}, "must cross the line"),
    ("detour", {"yaw_deg": 75.0}, "must cross the line"),
    ("detour", {"wall_distance": 1.1}, "leave 1 m"),
    ("detour", {"wall_distance": 4.2}, "leave 1 m"),
    ("detour", {"wall_length": 0.0}, "wall_length"),
    ("detour", {"n_posts": 60}, "could not place 60 posts"),
])
def test_bad_names_and_params_raise(name, params, match):
    with pytest.raises(ValueError, match=match):
        build_scene(name, **params)


def test_bad_primitives_and_scenes_raise():
    with pytest.raises(ValueError, match="half_size"):
        Box("b", (0, 0, 0), (0.1, -0.1, 0.1))
    with pytest.raises(ValueError, match="finite"):
        Box("b", (0, float("nan"), 0), (0.1, 0.1, 0.1))
    with pytest.raises(ValueError, match="radius"):
        Cylinder("c", (0, 0), 0.0, 1.0)
    with pytest.raises(ValueError, match="name"):
        Cylinder('bad"name', (0, 0), 0.1, 1.0)
    with pytest.raises(ValueError, match="unique"):
        custom([Box("b", (0, 0, 0), (1, 1, 1))], [Cylinder("b", (0, 0), 0.1, 1.0)])
    with pytest.raises(ValueError, match="upright"):
        custom([Box("b", (0, 0, 0), (1, 1, 1), (0.1, 0.0, 0.0), "obstacle")])


def test_params_recorded_and_height_fast():
    s = build_scene("stairs_up", n_steps=3)
    assert s.params == {"step_height": 0.1, "step_depth": 0.3, "n_steps": 3, "width": 2.0, "start_x": 1.5,
                        "pyramid": False}
    assert build_scene("obstacles", seed=5).params["seed"] == 5
    s = build_scene("obstacles", n_boxes=15, n_cylinders=15, region=(1.0, 12.0, -4.0, 4.0), min_gap=0.3)
    rng = np.random.default_rng(0)
    x, y = rng.uniform(-1.0, 13.0, (256, 187)), rng.uniform(-5.0, 5.0, (256, 187))
    s.height_at(x, y)
    best = min(_timed(s.height_at, x, y) for _ in range(5))
    assert best < 0.05  # typically ~1-2 ms; the bound only catches an accidental O(points x primitives) path


def _timed(f, *args) -> float:
    t0 = time.perf_counter()
    f(*args)
    return time.perf_counter() - t0
