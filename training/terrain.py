"""Training terrain: a grid of scene tiles (types x difficulty levels) composed into one Scene.

Tile (level l, type t) is the shared scene builder's scene for that type at difficulty l, moved to
x = l * tile_length, y = t * tile_width. Robots spawn at a tile's start and walk +x, so walking
off a tile leads into the next, harder level of the same type: a curriculum by geography, as in
legged_gym. Level 0 of every type is nearly flat.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from sim_hw.geometry import Box, Cylinder, Frustum, HeightGrid, Scene
from sim_hw.scenes import build_scene

TERRAIN_TYPES = ("flat", "stairs_up", "stairs_down", "slope_up", "slope_down", "beam")
NAV_TERRAIN_TYPES = ("obstacles", "detour", *TERRAIN_TYPES)  # the navigation task adds clutter to the terrains


@dataclass(frozen=True)
class TerrainConfig:
    types: tuple[str, ...] = TERRAIN_TYPES
    levels: int = 5
    tile_length: float = 8.0
    tile_width: float = 4.0
    grid_resolution: float = 0.02  # height lookup grid for training (exact scene heights, sampled)
    # Obstacle and detour tile (level l, row t) is laid out with seed obstacle_seed + l * len(types) + t:
    # every such row of a grid is a different layout, and evaluation draws from a seed range of its own.
    obstacle_seed: int = 0
    # Stairs-down tiles as pyramids (flights down every side of the start platform): robots turning off a
    # one-flight platform's edges were most of the falls (docs/training_recipe.md, pyramid stairs).
    pyramid_stairs: bool = False
    # Stairs up and both slopes as hills that go down again past the landing, so walking on past the goal
    # is not a fall off a drop (docs/training_recipe.md, hills).
    hills: bool = False

    def validate(self) -> None:
        unknown = set(self.types) - set(NAV_TERRAIN_TYPES)
        if unknown:
            raise ValueError(f"unknown terrain types {sorted(unknown)}; choose from {NAV_TERRAIN_TYPES}")
        if not (1 <= self.levels <= 20) or self.tile_length < 6.0 or self.tile_width < 2.0:
            raise ValueError("levels in [1, 20], tile_length >= 6 m, tile_width >= 2 m")
        if isinstance(self.obstacle_seed, bool) or not isinstance(self.obstacle_seed, int) or self.obstacle_seed < 0:
            raise ValueError(f"obstacle_seed must be an integer >= 0, got {self.obstacle_seed!r}")


def level_params(kind: str, level: int, levels: int, tile_width: float, seed: int = 0,
                 pyramid_stairs: bool = False, hills: bool = False) -> dict:
    """Builder parameters of terrain ``kind`` at difficulty ``level`` (0 = easiest); ``seed`` lays out clutter,
    ``pyramid_stairs`` builds stairs down as a pyramid and ``hills`` the up tiles as hills (``TerrainConfig``)."""
    d = level / max(1, levels - 1)
    width = tile_width - 0.4
    if kind in ("stairs_up", "stairs_down"):
        stairs = dict(step_height=round(0.02 + 0.12 * d, 3), step_depth=0.30, n_steps=5, width=width, start_x=1.5)
        pyramid = pyramid_stairs if kind == "stairs_down" else hills
        return stairs | {"pyramid": True} if pyramid else stairs
    if kind in ("slope_up", "slope_down"):
        slope = dict(angle_deg=round(2.0 + 13.0 * d, 2), length=2.5, width=width, start_x=1.5)
        if hills:  # the hill's foot reaches 5 cm short of the tiles beside it
            return slope | {"hill": True, "width": tile_width - 0.1}
        return slope
    if kind == "obstacles":  # clutter between start and a goal 6 m ahead, denser with the level; a wall from halfway
        half = tile_width / 2 - 0.3
        n = 1 + round(2 * d)
        return dict(n_boxes=n, n_cylinders=n + 1, n_walls=int(d >= 0.5), region=(1.0, 5.5, -half, half),
                    min_gap=0.6, seed=seed)
    if kind == "detour":  # a wall across the line to the goal, longer and with posts beside it with the level
        rng = np.random.default_rng(seed)
        return dict(wall_length=round(float(rng.uniform(0.8, 1.2 + 0.6 * d)), 3),
                    wall_distance=round(float(rng.uniform(2.0, 3.0)), 3), offset=round(float(rng.uniform(-0.25, 0.25)), 3),
                    yaw_deg=round(float(rng.uniform(-30.0, 30.0)), 1), n_posts=round(2 * d), seed=seed)
    if kind == "beam":
        return dict(width=round(0.6 - 0.35 * d, 3), length=5.0, height=round(0.03 + 0.12 * d, 3), start_x=1.0)
    return {}


def _moved(scene: Scene, dx: float, dy: float, prefix: str) -> tuple[list[Box], list[Cylinder], list[Frustum]]:
    boxes = [replace(b, name=prefix + b.name, center=(b.center[0] + dx, b.center[1] + dy, b.center[2]))
             for b in scene.boxes]
    cyls, hills = ([replace(p, name=prefix + p.name, center=(p.center[0] + dx, p.center[1] + dy)) for p in prims]
                   for prims in (scene.cylinders, scene.frustums))
    return boxes, cyls, hills


@dataclass(frozen=True, eq=False)
class TerrainGrid:
    cfg: TerrainConfig
    scene: Scene
    origins: np.ndarray  # (levels, types, 2) spawn xy of each tile
    goals: np.ndarray  # (levels, types, 2) each tile scene's own goal xy (on an up tile's landing, say)
    heights: HeightGrid

    @classmethod
    def build(cls, cfg: TerrainConfig = TerrainConfig()) -> "TerrainGrid":
        cfg.validate()
        boxes: list[Box] = []
        cyls: list[Cylinder] = []
        hills: list[Frustum] = []
        origins = np.zeros((cfg.levels, len(cfg.types), 2))
        x_min = -2.0  # or farther back, where a tile's own extent reaches behind its start (a slope-down hill's back)
        goals = np.zeros_like(origins)
        for t, kind in enumerate(cfg.types):
            for lvl in range(cfg.levels):
                seed = cfg.obstacle_seed + lvl * len(cfg.types) + t
                sc = build_scene(kind, **level_params(kind, lvl, cfg.levels, cfg.tile_width, seed, cfg.pyramid_stairs,
                                                        cfg.hills))
                ox, oy = lvl * cfg.tile_length, t * cfg.tile_width
                b, c, h = _moved(sc, ox, oy, f"L{lvl}T{t}_")
                boxes += b
                cyls += c
                hills += h
                origins[lvl, t] = (ox + sc.start[0], oy + sc.start[1])
                goals[lvl, t] = (ox + sc.goal[0], oy + sc.goal[1])
                x_min = min(x_min, ox + sc.extent[0])
        x_max = cfg.levels * cfg.tile_length + 2.0
        y_max = len(cfg.types) * cfg.tile_width
        scene = Scene("terrain_grid", tuple(boxes), tuple(cyls), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0),
                      (x_min, x_max, -cfg.tile_width / 2, y_max - cfg.tile_width / 2), {"terrain": cfg.__dict__},
                      tuple(hills))
        return cls(cfg, scene, origins, goals, scene.height_grid(cfg.grid_resolution, margin=2.0))
