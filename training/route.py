"""Shortest-path waypoints for the navigation guidance: DWA aims at a point down the path to the goal.

Why: DWA's heading term points straight at the goal. With a wall centred across that line (the
default course: goal 5.5 m behind a 1.2 m wall) the robot turns off to one side, the wall leaves
the camera's view, the heading term swings it back, and it orbits at full speed. In the 2D sandbox
(unicycle, first-order tracking; tests/training/test_route.py) plain DWA reached that goal from
headings of +-0.3 rad in 22 % of 32 runs and from straight ahead in none; a composite teacher cannot teach the student what its
guidance cannot do. A path over the scene's obstacle list (privileged, like the DWA's obstacles)
settles which way round before the wall is reached, and every step of it stays consistent with
where the robot already is, so DAgger's labels follow the student's own choice of side.

What DWA is given is the "carrot": the point ``lookahead`` metres of grid path ahead of the robot,
or the goal itself when the straight line to it is clear (then nothing changes from the paper's
DWA). The collision checks stay DWA's: only obstacles in the camera's view, exact over the horizon.

Written by hand: the grid is a few thousand cells per env, planned once per episode with
``scipy.sparse.csgraph.dijkstra`` (the search itself is the library's); what is ours is the
occupancy, the clearance cost and the batched carrot lookup.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

_NEIGHBOURS = ((1, 0), (0, 1), (1, 1), (1, -1))  # (dx, dy) in cells; the graph is undirected


@dataclass(frozen=True)
class RouteConfig:
    """Lengths in m. The window is laid around each env's tile origin (robots walk +x from it)."""

    resolution: float = 0.1
    window: tuple[float, float, float, float] = (-2.5, 9.0, -3.5, 3.5)  # x_min, x_max, y_min, y_max
    inflation: float = 0.5  # cells whose centre is closer to an obstacle are blocked: DWA's radius + margin
    clearance: float = 0.5  # beyond the inflation, cells within this cost more (paths keep off walls)
    clearance_cost: float = 2.0  # extra cost factor at the inflation edge, falling linearly to 0
    lookahead: float = 3.0  # DWA's horizon at full speed: its velocity term then sees no nearer goal

    def __post_init__(self) -> None:
        x0, x1, y0, y1 = self.window
        if not (x1 > x0 and y1 > y0):
            raise ValueError(f"RouteConfig.window must be (x_min, x_max, y_min, y_max) increasing, got {self.window}")
        for name in ("resolution", "lookahead"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                raise ValueError(f"RouteConfig.{name} must be finite and > 0")
        for name in ("inflation", "clearance", "clearance_cost"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) >= 0):
                raise ValueError(f"RouteConfig.{name} must be finite and >= 0")


class GridRouter:
    """Per-env shortest paths to the goal on an occupancy grid; ``plan`` once per goal, ``carrots`` per call."""

    def __init__(self, num_envs: int, cfg: RouteConfig = RouteConfig()):
        self.cfg = cfg
        x0, x1, y0, y1 = cfg.window
        self.nx = int(round((x1 - x0) / cfg.resolution)) + 1
        self.ny = int(round((y1 - y0) / cfg.resolution)) + 1
        gx, gy = np.meshgrid(x0 + cfg.resolution * np.arange(self.nx), y0 + cfg.resolution * np.arange(self.ny),
                             indexing="ij")
        self._cells = np.stack([gx.ravel(), gy.ravel()], 1)  # (C, 2) centres relative to the origin, x major
        self._edges = self._grid_edges()
        r = 3  # start-cell search: offsets within 0.3 m, nearest first
        off = np.array([(dx, dy) for dx in range(-r, r + 1) for dy in range(-r, r + 1)], dtype=float)
        self._start_offsets = off[np.argsort(np.hypot(off[:, 0], off[:, 1]), kind="stable")] * cfg.resolution
        c = self.nx * self.ny
        self.origin = np.zeros((num_envs, 2))
        self.goal = np.zeros((num_envs, 2))
        self.next_cell = np.full((num_envs, c), -1, dtype=np.int32)  # toward the goal; -1 at the goal or cut off
        self.blocked = np.zeros((num_envs, c), dtype=bool)
        self.planned = np.zeros(num_envs, dtype=bool)  # False: no path (goal blocked or outside): aim at the goal

    def _grid_edges(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Cell index pairs (a, b) of the 8-neighbourhood, each once, and their lengths."""
        ix, iy = np.meshgrid(np.arange(self.nx), np.arange(self.ny), indexing="ij")
        a, b, length = [], [], []
        for dx, dy in _NEIGHBOURS:
            jx, jy = ix + dx, iy + dy
            ok = (jx < self.nx) & (jy >= 0) & (jy < self.ny)
            a.append((ix * self.ny + iy)[ok])
            b.append((jx * self.ny + jy)[ok])
            length.append(np.full(int(ok.sum()), self.cfg.resolution * math.hypot(dx, dy)))
        return np.concatenate(a), np.concatenate(b), np.concatenate(length)

    def plan(self, ids: np.ndarray, origin: np.ndarray, goal: np.ndarray, circles: np.ndarray,
             mask: np.ndarray) -> None:
        """Plan for envs ``ids``: tile origins and goals (k, 2) in the world, obstacle circles (k, M, 3)
        with their validity mask (k, M)."""
        cfg = self.cfg
        a, b, length = self._edges
        for j, i in enumerate(np.asarray(ids)):
            self.origin[i], self.goal[i] = origin[j], goal[j]
            pts = self._cells + origin[j]
            c = circles[j][mask[j]]
            if len(c):
                gap = (np.hypot(pts[:, None, 0] - c[None, :, 0], pts[:, None, 1] - c[None, :, 1]) - c[None, :, 2]).min(1)
            else:
                gap = np.full(len(pts), np.inf)
            blocked = gap < cfg.inflation
            self.blocked[i] = blocked
            goal_cell = self._cell_of(goal[j:j + 1] - origin[j])[0]
            self.planned[i] = goal_cell >= 0 and not blocked[goal_cell]
            self.next_cell[i] = -1
            if not self.planned[i]:
                continue
            closeness = np.clip(1.0 - (gap - cfg.inflation) / max(cfg.clearance, 1e-9), 0.0, 1.0)
            near = 1.0 + cfg.clearance_cost * closeness
            free = ~blocked[a] & ~blocked[b]
            w = length[free] * 0.5 * (near[a[free]] + near[b[free]])
            n = len(pts)
            graph = coo_matrix((w, (a[free], b[free])), shape=(n, n)).tocsr()
            _, pred = dijkstra(graph, directed=False, indices=goal_cell, return_predecessors=True)
            self.next_cell[i] = np.where(pred >= 0, pred, -1)

    def _cell_of(self, rel: np.ndarray) -> np.ndarray:
        """Cell index of points relative to the origin (k, 2); -1 outside the window."""
        x0, _, y0, _ = self.cfg.window
        ix = np.round((rel[:, 0] - x0) / self.cfg.resolution).astype(np.int64)
        iy = np.round((rel[:, 1] - y0) / self.cfg.resolution).astype(np.int64)
        inside = (ix >= 0) & (ix < self.nx) & (iy >= 0) & (iy < self.ny)
        return np.where(inside, ix * self.ny + iy, -1)

    def carrots(self, xy: np.ndarray) -> np.ndarray:
        """Where DWA should aim (N, 2) for robots at ``xy`` (N, 2): the goal when the straight line to it is
        clear or no path is known, else the point ``lookahead`` m of path ahead."""
        cfg, n = self.cfg, len(xy)
        out = self.goal.copy()
        rows = np.arange(n)
        rel = xy - self.origin
        # line of sight: sample the segment to the goal every half cell
        steps = max(2, int(np.ceil(np.hypot(*(self.goal - xy).T).max() / (0.5 * cfg.resolution))) + 1)
        t = np.linspace(0.0, 1.0, steps)
        seg = rel[:, None, :] + t[None, :, None] * (self.goal - xy)[:, None, :]
        seg_cells = self._cell_of(seg.reshape(-1, 2)).reshape(n, steps)
        hit = np.where(seg_cells >= 0, self.blocked[rows[:, None], np.maximum(seg_cells, 0)], False).any(1)
        routed = self.planned & hit
        if not routed.any():
            return out
        cell = self._start_cells(rel, rows)
        routed &= cell >= 0
        idx = np.maximum(cell, 0)
        for _ in range(int(round(cfg.lookahead / cfg.resolution))):
            nxt = self.next_cell[rows, idx]
            idx = np.where(nxt >= 0, nxt, idx)
        carrot = self._cells[idx] + self.origin
        at_goal = self.next_cell[rows, idx] < 0  # the chase ended on the goal cell: aim at the goal itself
        out[routed & ~at_goal] = carrot[routed & ~at_goal]
        return out

    def _start_cells(self, rel: np.ndarray, rows: np.ndarray) -> np.ndarray:
        """The robot's cell, or the nearest connected one within 0.3 m when it stands in a blocked or
        cut-off cell (close to an obstacle); -1 when there is none."""
        cand = self._cell_of((rel[:, None, :] + self._start_offsets[None]).reshape(-1, 2)).reshape(len(rel), -1)
        ok = cand >= 0
        safe = np.maximum(cand, 0)
        connected = ok & ~self.blocked[rows[:, None], safe] & (self.next_cell[rows[:, None], safe] >= 0)
        first = connected.argmax(1)
        return np.where(connected.any(1), cand[rows, first], -1)
