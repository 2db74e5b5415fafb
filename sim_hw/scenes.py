"""The scene catalogue: the named scenes (flat, stairs, slopes, beam, obstacles, detour, the demo course)
as builders of ``sim_hw.geometry`` primitives, their parameter checks, and ``build_scene``.

The emulator, training evaluation and the benchmarks build scenes by name and parameters (``--scene``,
``--scene-params``); kept apart from the geometry, a new or changed scene touches only this module.
"""
from __future__ import annotations

import inspect
import json
import math
from typing import Callable

import numpy as np

from sim_hw.geometry import Box, Cylinder, Frustum, Scene, check_finite


def _positive(**values: float) -> None:
    for k, v in values.items():
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
            raise ValueError(f"{k} must be a finite number > 0, got {v!r}")


def _start_x(start_x: float) -> None:
    if isinstance(start_x, bool) or not isinstance(start_x, (int, float)) or not (0.3 <= start_x < 1e3):
        raise ValueError(f"start_x must be in [0.3, 1000) m so the robot starts clear of the feature, got {start_x!r}")


def _count(name: str, n: int, minimum: int) -> None:
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {n!r}")


def _flight(prefix: str, x0: float, yc: float, width: float, rise: float, depth: float, n: int,
            end_length: float, up: bool) -> list[Box]:
    """n rises of `rise` starting at x0: n-1 treads plus a landing (up), or a platform ending at x0
    plus n-1 treads down to the ground (down)."""
    hy = width / 2

    def block(name: str, xa: float, xb: float, z: float) -> Box:
        return Box(name, ((xa + xb) / 2, yc, z / 2), ((xb - xa) / 2, hy, z / 2))

    treads = [block(f"{prefix}step_{i}", x0 + i * depth, x0 + (i + 1) * depth, (i + 1 if up else n - 1 - i) * rise)
              for i in range(n - 1)]
    if up:
        x_top = x0 + (n - 1) * depth
        return [*treads, block(f"{prefix}landing", x_top, x_top + end_length, n * rise)]
    return [block(f"{prefix}platform", x0 - end_length, x0, n * rise), *treads]


def _ramp(name: str, x0: float, yc: float, width: float, length: float, angle: float, up: bool) -> Box:
    """Box pitched about y whose top face runs from (x0, 0) to (x0 + length, rise) (up), or from
    (x0, rise) down to (x0 + length, 0); it is thick enough to reach below the ground everywhere, and
    its end faces lean under the neighbouring landing/platform or the ground, never above the top face."""
    rise = length * math.tan(angle)
    thick = rise / math.cos(angle) + 0.05
    pitch = -angle if up else angle
    normal = np.array([math.sin(pitch), 0.0, math.cos(pitch)])  # box z axis in world
    center = np.array([x0 + length / 2, yc, rise / 2]) - thick / 2 * normal
    return Box(name, tuple(center.tolist()), (length / math.cos(angle) / 2, width / 2, thick / 2), (0.0, pitch, 0.0))


def _flat() -> dict:
    """Flat ground, goal 5 m ahead."""
    return dict(boxes=(), cylinders=(), goal=(5.0, 0.0, 0.0), extent=(-1.0, 6.0, -2.0, 2.0))


def _rings(xa: float, xb: float, hp: float, rise: float, depth: float, n: int) -> list[Box]:
    """A platform n*rise high over [xa, xb] x [-hp, hp], ringed on every side by n-1 treads down to the
    ground: nested boxes standing on the ground, each ring one tread wider all round and one rise lower."""
    def ring(name: str, grow: float, z: float) -> Box:
        return Box(name, ((xa + xb) / 2, 0.0, z / 2), ((xb - xa) / 2 + grow, hp + grow, z / 2))

    return [ring("platform", 0.0, n * rise), *(ring(f"step_{i}", (i + 1) * depth, (n - 1 - i) * rise)
                                               for i in range(n - 1))]


def _ring_half_width(width: float, depth: float, n: int) -> float:
    """Half-width of the platform that n-1 treads of ``depth`` all round leave of ``width`` (>= 0.5 m)."""
    hp = width / 2 - (n - 1) * depth
    if hp < 0.5:
        raise ValueError(f"a pyramid of {n} steps of {depth} m needs width >= {2 * (0.5 + (n - 1) * depth):.2f} m, "
                         f"got {width}")
    return hp


def _pyramid(x0: float, width: float, rise: float, depth: float, n: int) -> list[Box]:
    """legged_gym's pyramid stairs down: the platform ends at x0 and reaches as far behind the start (the
    origin) as to either side of it, so a robot turning off it steps down a flight wherever it goes instead
    of off a cliff."""
    hp = _ring_half_width(width, depth, n)
    return _rings(-hp, x0, hp, rise, depth, n)


def _hill(x0: float, width: float, rise: float, depth: float, n: int, top: float) -> list[Box]:
    """Stairs up as a stepped hill: the flight rises from x0 to a ``top`` m platform and goes down again
    past it and on both sides, so walking on past the landing steps down instead of off a cliff."""
    hp = _ring_half_width(width, depth, n)
    xa = x0 + (n - 1) * depth
    return _rings(xa, xa + top, hp, rise, depth, n)


def _stairs(step_height: float, step_depth: float, n_steps: int, width: float, start_x: float, up: bool,
            pyramid: bool = False) -> dict:
    """One flight up or down; ``pyramid``: down every side of the start platform (stairs down) or a
    stepped hill, up to the landing and down past it and beside it (stairs up)."""
    _positive(step_height=step_height, step_depth=step_depth, width=width)
    _count("n_steps", n_steps, 1)
    _start_x(start_x)
    if step_height > 0.3:
        raise ValueError(f"step_height must be <= 0.3 m, got {step_height}")
    if pyramid and up:
        boxes = _hill(start_x, width, step_height, step_depth, n_steps, top=2.0)
    elif pyramid:
        boxes = _pyramid(start_x, width, step_height, step_depth, n_steps)
    else:
        boxes = _flight("", start_x, 0.0, width, step_height, step_depth, n_steps, 2.0 if up else start_x + 1.0, up)
    x_end = start_x + (n_steps - 1) * step_depth
    goal_x = x_end + 1.0 if up else x_end + 1.5
    x_min = min(b.center[0] - b.half_size[0] for b in boxes) - 1.0 if pyramid and not up else -1.0
    x_max = max(max(b.center[0] + b.half_size[0] for b in boxes) + 1.0, goal_x + 1.0)
    return dict(boxes=tuple(boxes), cylinders=(), goal=(goal_x, 0.0, 0.0),
                extent=(x_min, x_max, -width / 2 - 1.0, width / 2 + 1.0))


def _stairs_up(step_height: float = 0.10, step_depth: float = 0.30, n_steps: int = 6, width: float = 2.0,
               start_x: float = 1.5, pyramid: bool = False) -> dict:
    """A flight of n_steps rises from flat ground to a 2 m top landing; goal on the landing. ``pyramid``:
    the landing is the top of a stepped hill (``_hill``), with flights down past it and beside it."""
    return _stairs(step_height, step_depth, n_steps, width, start_x, up=True, pyramid=pyramid)


def _stairs_down(step_height: float = 0.10, step_depth: float = 0.30, n_steps: int = 6, width: float = 2.0,
                 start_x: float = 1.5, pyramid: bool = False) -> dict:
    """Start on a platform n_steps*step_height high ending at start_x, walk down n_steps drops to the ground;
    ``pyramid``: the same flight down every side of the platform (``_pyramid``), not only ahead."""
    return _stairs(step_height, step_depth, n_steps, width, start_x, up=False, pyramid=pyramid)


def _slope(angle_deg: float, length: float, width: float, start_x: float, up: bool, hill: bool = False) -> dict:
    _positive(angle_deg=angle_deg, length=length, width=width)
    _start_x(start_x)
    if angle_deg >= 45:
        raise ValueError(f"angle_deg must be in (0, 45), got {angle_deg}")
    angle = math.radians(angle_deg)
    rise = length * math.tan(angle)
    x_end = start_x + length
    if hill:
        return _slope_hill(rise, length, width, start_x, up)
    ramp = _ramp("ramp", start_x, 0.0, width, length, angle, up)
    if up:
        end = Box("landing", (x_end + 1.0, 0.0, rise / 2), (1.0, width / 2, rise / 2))
        boxes, goal_x = (ramp, end), x_end + 1.0
    else:
        end = Box("platform", ((start_x - 1.0) / 2, 0.0, rise / 2), ((start_x + 1.0) / 2, width / 2, rise / 2))
        boxes, goal_x = (end, ramp), x_end + 1.5
    return dict(boxes=boxes, cylinders=(), goal=(goal_x, 0.0, 0.0),
                extent=(-1.0, x_end + 3.0 if up else goal_x + 1.0, -width / 2 - 1.0, width / 2 + 1.0))


_HILL_TOP_WIDTH = 1.2  # m, the narrowest top a slope hill keeps (its sides steepen to fit the width)


def _slope_hill(rise: float, length: float, width: float, start_x: float, up: bool) -> dict:
    """A hill (``Frustum``) whose front and back fall over ``length`` and whose sides fall over as much of
    it as ``width`` leaves beside a top of at least _HILL_TOP_WIDTH, so a robot turning off the top walks
    down a slope, never off a drop. Up: the ramp rises from start_x to a 1 m landing (the goal) and falls
    again past it. Down: the top is the start platform, x in [-1, start_x], with a ramp behind it too."""
    side = min(length, (width - _HILL_TOP_WIDTH) / 2)
    if side <= 0:
        raise ValueError(f"a hill needs width > {_HILL_TOP_WIDTH} m, got {width}")
    x0, x1 = (start_x + length, start_x + length + 1.0) if up else (-1.0, start_x)
    hill = Frustum("hill", ((x0 + x1) / 2, 0.0), ((x1 - x0) / 2, width / 2 - side), rise, (length, length, side, side))
    goal_x = x0 + 0.5 if up else start_x + length + 1.5
    extent = (-1.0, x1 + length + 2.0) if up else (-2.0 - length, goal_x + 1.0)
    return dict(boxes=(), cylinders=(), frustums=(hill,), goal=(goal_x, 0.0, 0.0),
                extent=(*extent, -width / 2 - 1.0, width / 2 + 1.0))


def _slope_up(angle_deg: float = 10.0, length: float = 3.0, width: float = 2.0, start_x: float = 1.5,
              hill: bool = False) -> dict:
    """A ramp (horizontal length `length`) rising at angle_deg to a 2 m landing; goal on the landing.
    ``hill``: a 1 m landing on top of a hill (``_slope_hill``), so walking on past the landing or turning
    off the ramp goes down a slope instead of off a cliff."""
    return _slope(angle_deg, length, width, start_x, up=True, hill=hill)


def _slope_down(angle_deg: float = 10.0, length: float = 3.0, width: float = 2.0, start_x: float = 1.5,
                hill: bool = False) -> dict:
    """Start on a platform at the ramp's top height, walk down the ramp to the ground. ``hill``: the
    platform is the top of a hill (``_slope_hill``) that falls away on every side, so neither a robot
    turning off it nor one walking on from the tile behind (the previous level of a training grid) meets
    a drop or a wall of the full rise."""
    return _slope(angle_deg, length, width, start_x, up=False, hill=hill)


def _beam(width: float = 0.25, length: float = 4.0, height: float = 0.15, start_x: float = 1.0) -> dict:
    """A narrow beam on flat ground (stepping off is possible); goal near its far end, on it."""
    _positive(width=width, length=length, height=height)
    _start_x(start_x)
    beam = Box("beam", (start_x + length / 2, 0.0, height / 2), (length / 2, width / 2, height / 2))
    goal_x = start_x + length - min(0.3, 0.25 * length)
    return dict(boxes=(beam,), cylinders=(), goal=(goal_x, 0.0, 0.0),
                extent=(-1.0, start_x + length + 1.0, -1.5, 1.5))


_OBSTACLES_START, _OBSTACLES_GOAL, _OBSTACLES_CLEARANCE = (0.0, 0.0), (8.0, 0.0), 1.0


class _Crowded(ValueError):
    """One draw of a layout did not fit."""


_LAYOUT_ATTEMPTS = 20


class _Placer:
    """Rejection sampling of footprint centres on bounding circles: inside the region, >= 1 m from the
    start and the goal, and >= min_gap from every circle placed or reserved before."""

    def __init__(self, rng: np.random.Generator, region: tuple[float, float, float, float], min_gap: float,
                 goal: tuple[float, float], what: str):
        self.rng, self.region, self.min_gap, self.goal, self.what = rng, region, min_gap, goal, what
        self.placed: list[tuple[float, float, float]] = []

    def reserve(self, cx: float, cy: float, bound: float) -> None:
        self.placed.append((cx, cy, bound))

    def place(self, bound: float) -> tuple[float, float]:
        xmin, xmax, ymin, ymax = self.region
        for _ in range(2000):
            cx, cy = float(self.rng.uniform(xmin + bound, xmax - bound)), float(self.rng.uniform(ymin + bound, ymax - bound))
            if (all(math.hypot(cx - px, cy - py) - bound >= _OBSTACLES_CLEARANCE for px, py in (_OBSTACLES_START, self.goal))
                    and all(math.hypot(cx - px, cy - py) - bound - pr >= self.min_gap for px, py, pr in self.placed)):
                self.reserve(cx, cy, bound)
                return cx, cy
        raise _Crowded(f"could not place {self.what} in region {self.region} with min_gap={self.min_gap}: "
                         "use fewer obstacles, a larger region or a smaller gap")


def _region(region: tuple[float, float, float, float], min_gap: float) -> tuple[float, float, float, float]:
    if not isinstance(region, (tuple, list)) or len(region) != 4:
        raise ValueError(f"region must be (xmin, xmax, ymin, ymax), got {region!r}")
    check_finite("region", region)
    xmin, xmax, ymin, ymax = map(float, region)
    if xmax - xmin < 1.0 or ymax - ymin < 1.0:
        raise ValueError(f"region must be at least 1 m in x and y, got {region!r}")
    if isinstance(min_gap, bool) or not isinstance(min_gap, (int, float)) or not (0 <= min_gap < 1e3):
        raise ValueError(f"min_gap must be a finite number >= 0, got {min_gap!r}")
    return xmin, xmax, ymin, ymax


def _obstacles(n_boxes: int = 6, n_cylinders: int = 6,
               region: tuple[float, float, float, float] = (1.0, 7.0, -2.5, 2.5),
               min_gap: float = 0.6, seed: int = 0, n_walls: int = 0) -> dict:
    """Seeded clutter: upright boxes (random yaw, 0.2-0.6 m sides, 0.5-1.2 m tall), cylinders
    (r 0.1-0.3 m, 0.5-1.2 m tall) and walls (0.8-1.4 m long, 0.2-0.4 m thick, 0.8-1.2 m tall, random
    yaw; the detours a post does not teach) in region, footprints >= min_gap apart and >= 1 m from
    start and goal. Walls are placed first, then boxes, then cylinders; with no walls a seed gives the
    layout it always gave.

    Placement is rejection sampling on bounding circles, so the gaps hold conservatively. Placing one
    footprint after another can paint itself into a corner that a fresh draw would not: a layout that
    does not fit is drawn again (up to ``_LAYOUT_ATTEMPTS`` times, from the seed and the attempt) before
    the request counts as too dense."""
    _count("n_boxes", n_boxes, 0)
    _count("n_cylinders", n_cylinders, 0)
    _count("n_walls", n_walls, 0)
    _count("seed", seed, 0)
    region = _region(region, min_gap)
    for attempt in range(_LAYOUT_ATTEMPTS):
        try:  # attempt 0 draws from the seed alone: every layout that fitted first time stays as it was
            rng = np.random.default_rng(seed if attempt == 0 else (seed, attempt))
            return _obstacle_layout(rng, n_boxes, n_cylinders, region, min_gap, n_walls)
        except _Crowded as crowded:
            error = crowded
    raise ValueError(f"{error} (in {_LAYOUT_ATTEMPTS} layouts)")


def _obstacle_layout(rng: np.random.Generator, n_boxes: int, n_cylinders: int,
                     region: tuple[float, float, float, float], min_gap: float, n_walls: int) -> dict:
    xmin, xmax, ymin, ymax = region
    placer = _Placer(rng, region, min_gap, _OBSTACLES_GOAL,
                     f"{n_walls} walls, {n_boxes} boxes and {n_cylinders} cylinders")
    boxes, cylinders = [], []
    walls = [(float(rng.uniform(0.4, 0.7)), float(rng.uniform(0.1, 0.2)), float(rng.uniform(-math.pi, math.pi)),
              float(rng.uniform(0.8, 1.2))) for _ in range(n_walls)]  # half-length, half-thickness, yaw, height
    for n, (hx, hy, yaw, tall) in enumerate(walls):
        cx, cy = placer.place(math.hypot(hx, hy))
        boxes.append(Box(f"obs_wall_{n}", (cx, cy, tall / 2), (hx, hy, tall / 2), (0.0, 0.0, yaw), "obstacle"))
    for n in range(n_boxes + n_cylinders):
        is_box = n < n_boxes
        tall = float(rng.uniform(0.5, 1.2))
        if is_box:
            hx, hy = (float(v) for v in rng.uniform(0.1, 0.3, size=2))
            yaw = float(rng.uniform(-math.pi, math.pi))
            bound = math.hypot(hx, hy)
        else:
            bound = float(rng.uniform(0.1, 0.3))
        cx, cy = placer.place(bound)
        if is_box:
            boxes.append(Box(f"obs_box_{n}", (cx, cy, tall / 2), (hx, hy, tall / 2), (0.0, 0.0, yaw), "obstacle"))
        else:
            cylinders.append(Cylinder(f"obs_cyl_{n - n_boxes}", (cx, cy), bound, tall))
    return dict(boxes=tuple(boxes), cylinders=tuple(cylinders), goal=(*_OBSTACLES_GOAL, 0.0),
                extent=(min(-1.0, xmin), max(9.0, xmax), min(-1.0, ymin), max(1.0, ymax)))


def _detour(wall_length: float = 1.2, wall_distance: float = 2.5, offset: float = 0.0, yaw_deg: float = 0.0,
            n_posts: int = 0, goal_x: float = 5.0, min_gap: float = 0.8, seed: int = 0) -> dict:
    """The obstacle-in-between case: flat ground, the goal goal_x ahead, and a wall (0.3 m thick, 1 m
    tall) across the straight line at wall_distance, its centre `offset` to the side and turned yaw_deg
    from square to the line; n_posts seeded posts (r 0.1-0.2 m) stand in the region around it.

    A random field rarely puts its obstacle on the line to the goal; a student that never met one there
    walked straight into it (behaviour cloning averages the teacher's go-left and go-right)."""
    _positive(wall_length=wall_length, wall_distance=wall_distance, goal_x=goal_x)
    _count("n_posts", n_posts, 0)
    _count("seed", seed, 0)
    check_finite("offset, yaw_deg", (offset, yaw_deg))
    half = wall_length / 2
    if not (abs(offset) < half and abs(yaw_deg) <= 60.0):
        raise ValueError(f"the wall must cross the line to the goal: need |offset| < wall_length/2 and "
                         f"|yaw_deg| <= 60, got offset={offset!r}, yaw_deg={yaw_deg!r}")
    if not (_OBSTACLES_CLEARANCE + half <= wall_distance <= goal_x - _OBSTACLES_CLEARANCE - half):
        raise ValueError(f"wall_distance must leave 1 m to the start and to the goal, got {wall_distance!r} "
                         f"for wall_length={wall_length!r}, goal_x={goal_x!r}")
    yaw = math.radians(yaw_deg)
    wall = Box("detour_wall", (wall_distance, offset, 0.5), (0.15, half, 0.5), (0.0, 0.0, yaw), "obstacle")
    placer = _Placer(np.random.default_rng(seed), _region((0.5, goal_x + 0.5, -1.8, 1.8), min_gap), min_gap,
                     (goal_x, 0.0), f"{n_posts} posts beside the wall")
    placer.reserve(wall_distance, offset, math.hypot(0.15, half))
    posts = []
    for n in range(n_posts):
        r = float(placer.rng.uniform(0.1, 0.2))
        posts.append(Cylinder(f"detour_post_{n}", placer.place(r), r, 1.0))
    return dict(boxes=(wall,), cylinders=tuple(posts), goal=(goal_x, 0.0, 0.0),
                extent=(-1.0, goal_x + 1.5, -2.0, 2.0))


def _room(prefix: str, x: tuple[float, float], y: tuple[float, float], height: float = 1.5,
          thickness: float = 0.2) -> tuple[Box, ...]:
    """Four walls round the inside rectangle x x y: the structure a lab gives the LiDAR in every direction."""
    (x0, x1), (y0, y1), t = x, y, thickness / 2
    cx, cy, hx, hy, hz = (x0 + x1) / 2, (y0 + y1) / 2, (x1 - x0) / 2 + thickness, (y1 - y0) / 2, height / 2
    return (Box(f"{prefix}wall_back", (x0 - t, cy, hz), (t, hy, hz), kind="obstacle"),
            Box(f"{prefix}wall_front", (x1 + t, cy, hz), (t, hy, hz), kind="obstacle"),
            Box(f"{prefix}wall_right", (cx, y0 - t, hz), (hx, t, hz), kind="obstacle"),
            Box(f"{prefix}wall_left", (cx, y1 + t, hz), (hx, t, hz), kind="obstacle"))


def _course() -> dict:
    """The demo course, in a 10 x 7 m room: flat start, goal 5.5 m ahead behind a wall that blocks the
    straight line, a post beside the detour, and off to the sides a 5 deg ramp with landing (left) and
    three 8 cm rises (right).

    The ways round the wall keep 1.5 m clear of the ramp's and the steps' side faces: no training tile
    puts a terrain edge beside a robot's path, and at 0.9 m the composite teacher fell beside them in
    15 of 16 runs. The room's walls pin the standing robot's LiDAR odometry, which the pieces at the
    sides did before (moved out without the room, it lost its fix: 0.13-0.76 m)."""
    wall = Box("course_wall", (2.75, 0.0, 0.5), (0.2, 0.6, 0.5), kind="obstacle")
    post = Cylinder("course_post", (4.3, -0.5), 0.15, 1.0)
    side = 2.6  # the pieces' centre lines; 1 m wide, so their inner faces stand 1.5 m from the wall's ends
    ramp = _ramp("course_ramp", 1.5, side, 1.0, 2.0, math.radians(5.0), up=True)
    rise = 2.0 * math.tan(math.radians(5.0))
    landing = Box("course_ramp_landing", (4.0, side, rise / 2), (0.5, 0.5, rise / 2))
    steps = _flight("course_", 1.5, -side, 1.0, 0.08, 0.3, 3, 1.0, up=True)
    room = _room("course_room_", (-1.5, 8.5), (-3.5, 3.5))  # the front wall 3 m past the goal: out of depth range
    return dict(boxes=(wall, ramp, landing, *steps, *room), cylinders=(post,), goal=(5.5, 0.0, 0.0),
                extent=(-1.7, 8.7, -3.7, 3.7))


_BUILDERS: dict[str, Callable[..., dict]] = {
    "flat": _flat, "stairs_up": _stairs_up, "stairs_down": _stairs_down, "slope_up": _slope_up,
    "slope_down": _slope_down, "beam": _beam, "obstacles": _obstacles, "detour": _detour,
    "course": _course,
}
SCENE_NAMES: tuple[str, ...] = tuple(_BUILDERS)


def parse_scene_params(name: str, seed: int, text: str | None) -> dict:
    """``--scene-params``: a JSON object of scene ``name``'s builder parameters (``{"offset": 0.2}``), checked
    by building the scene once; ValueError names the fault (not an object, unknown names, wrong types or values)."""
    if not text:
        return {}
    try:
        params = json.loads(text)
    except json.JSONDecodeError as e:
        raise ValueError(f"--scene-params must be a JSON object: {e}") from None
    if not isinstance(params, dict) or "seed" in params:
        raise ValueError("--scene-params must be a JSON object of builder parameters (the seed is --seed)")
    try:
        build_scene(name, seed=seed, **params)
    except TypeError as e:  # a parameter of the wrong type
        raise ValueError(f"--scene-params: {e}") from None
    return params


def build_scene(name: str, seed: int = 0, **params) -> Scene:
    """Build a named scene; the robot starts at the origin facing +x, features lie ahead along +x.

    `seed` matters only where the builder is random ('obstacles'); every other scene is deterministic.
    """
    if name not in _BUILDERS:
        raise ValueError(f"unknown scene {name!r}; valid names: {', '.join(SCENE_NAMES)}")
    builder = _BUILDERS[name]
    signature = inspect.signature(builder)
    valid = [p for p in signature.parameters if p != "seed"]
    unknown = sorted(set(params) - set(valid))
    if unknown:
        raise ValueError(f"scene {name!r} has no parameter(s) {unknown}; valid parameters: {valid or 'none'}")
    if "seed" in signature.parameters:
        params["seed"] = seed
    resolved = {p: v.default for p, v in signature.parameters.items()} | params
    return Scene(name=name, start=(0.0, 0.0, 0.0), params=resolved, **builder(**params))
