"""Scene geometry: MuJoCo primitive boxes, vertical cylinders and convex frustum meshes (hills), and the
Scene that holds them, with its exact height lookup, obstacle footprints and MJCF emission.

One Scene is shared by the hardware emulator (as MJCF geoms), the training environments (terrain height,
exact or gridded) and navigation/perception scoring (obstacle footprints), so every answer here comes from
the same primitives and needs no MuJoCo. Heightfields are avoided on purpose: they cost ~2.5x in contacts
and ~9x in ray casting. A hill's corners, where two slopes meet, are beyond any union of boxes: the
frustum (eight vertices, one convex mesh) is the one non-primitive, and its top is still exact in closed form.
The named scenes built from these are in ``sim_hw.scenes``; code that makes its own Scene (training's
terrain grid, tests) needs only this module.

Conventions: world x forward, y left, z up; the ground plane z = 0 lies under everything and is added by
the model builder (geom "floor"), not here. Box orientation is MuJoCo's default intrinsic 'xyz' Euler
sequence in radians; the MJCF carries it as a quaternion so no <compiler angle=...> setting can misread it.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass, replace
from functools import cached_property
from typing import Literal, Sequence

import numpy as np

Kind = Literal["terrain", "obstacle"]
_KINDS = ("terrain", "obstacle")
_NAME_RE = re.compile(r"[A-Za-z_][A-Za-z0-9_.\-]*")
_CELL = 0.05  # m, smallest cell of height_at's lookup table
_MAX_CELLS = 1 << 18
EPS = 1e-9  # m, slack of the exact primitive tests against rounding
_HILL_FOOT = 0.05  # m, how far a frustum's mesh reaches below the ground


def check_finite(what: str, values: Sequence[float]) -> None:
    """ValueError naming ``what`` unless every value is a finite number: the one check on user-given
    numbers, shared by the primitives, Scene and the scene builders."""
    try:
        ok = all(math.isfinite(float(v)) for v in values)
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise ValueError(f"{what} must be finite numbers, got {tuple(values)!r}")


def _check_name(name: str) -> None:
    if not isinstance(name, str) or not _NAME_RE.fullmatch(name) or name == "floor":
        raise ValueError(f"primitive name {name!r} must match {_NAME_RE.pattern} and not be 'floor'")


def rotation_matrix(euler: tuple[float, float, float]) -> np.ndarray:
    """World-from-body rotation for MuJoCo's intrinsic 'xyz' Euler angles: R = Rx(a) @ Ry(b) @ Rz(c)."""
    (ca, cb, cc), (sa, sb, sc) = np.cos(euler), np.sin(euler)
    rx = np.array([[1.0, 0.0, 0.0], [0.0, ca, -sa], [0.0, sa, ca]])
    ry = np.array([[cb, 0.0, sb], [0.0, 1.0, 0.0], [-sb, 0.0, cb]])
    rz = np.array([[cc, -sc, 0.0], [sc, cc, 0.0], [0.0, 0.0, 1.0]])
    return rx @ ry @ rz


def euler_to_quat(euler: tuple[float, float, float]) -> np.ndarray:
    """MuJoCo (w, x, y, z) quaternion of the same rotation as rotation_matrix(euler)."""
    def mul(p: np.ndarray, q: np.ndarray) -> np.ndarray:
        w1, v1, w2, v2 = p[0], p[1:], q[0], q[1:]
        return np.concatenate([[w1 * w2 - v1 @ v2], w1 * v2 + w2 * v1 + np.cross(v1, v2)])

    q = np.array([1.0, 0.0, 0.0, 0.0])
    for axis, angle in enumerate(euler):
        e = np.zeros(4)
        e[0], e[1 + axis] = math.cos(angle / 2), math.sin(angle / 2)
        q = mul(q, e)
    return q


@dataclass(frozen=True)
class Box:
    name: str
    center: tuple[float, float, float]
    half_size: tuple[float, float, float]
    euler: tuple[float, float, float] = (0.0, 0.0, 0.0)  # rad, MuJoCo default intrinsic 'xyz'
    kind: Kind = "terrain"

    def __post_init__(self) -> None:
        _check_name(self.name)
        if len(self.center) != 3 or len(self.half_size) != 3 or len(self.euler) != 3:
            raise ValueError(f"box {self.name}: center, half_size and euler need 3 values each")
        check_finite(f"box {self.name} numbers", (*self.center, *self.half_size, *self.euler))
        if min(self.half_size) <= 0:
            raise ValueError(f"box {self.name}: half_size must be > 0, got {self.half_size}")
        if self.kind not in _KINDS:
            raise ValueError(f"box {self.name}: kind must be one of {_KINDS}, got {self.kind!r}")


@dataclass(frozen=True)
class Cylinder:
    """Vertical cylinder standing on z = base_z; top at base_z + height."""

    name: str
    center: tuple[float, float]
    radius: float
    height: float
    base_z: float = 0.0
    kind: Kind = "obstacle"

    def __post_init__(self) -> None:
        _check_name(self.name)
        if len(self.center) != 2:
            raise ValueError(f"cylinder {self.name}: center is (x, y)")
        check_finite(f"cylinder {self.name} numbers", (*self.center, self.radius, self.height, self.base_z))
        if self.radius <= 0 or self.height <= 0:
            raise ValueError(f"cylinder {self.name}: radius and height must be > 0")
        if self.kind not in _KINDS:
            raise ValueError(f"cylinder {self.name}: kind must be one of {_KINDS}, got {self.kind!r}")


@dataclass(frozen=True)
class Frustum:
    """A hill standing on the ground: a level top rectangle ``height`` high over center +- top_half, whose
    four sides fall as planes to the ground ``runs`` metres further out (back -x, front +x, right -y,
    left +y). It is convex, so its top is min(height, the four side planes) over its footprint, corners
    included; MuJoCo collides with it as one convex mesh."""

    name: str
    center: tuple[float, float]
    top_half: tuple[float, float]
    height: float
    runs: tuple[float, float, float, float]
    kind: Kind = "terrain"

    def __post_init__(self) -> None:
        _check_name(self.name)
        if len(self.center) != 2 or len(self.top_half) != 2 or len(self.runs) != 4:
            raise ValueError(f"frustum {self.name}: center (x, y), top_half (hx, hy) and runs (back, front, right, "
                             "left) are needed")
        check_finite(f"frustum {self.name} numbers", (*self.center, *self.top_half, self.height, *self.runs))
        if min(*self.top_half, self.height, *self.runs) <= 0:
            raise ValueError(f"frustum {self.name}: top_half, height and runs must be > 0")
        if self.kind != "terrain":  # navigation's obstacle footprints are boxes and cylinders
            raise ValueError(f"frustum {self.name}: kind must be 'terrain', got {self.kind!r}")

    def planes(self) -> np.ndarray:
        """(5, 3) planes z = a*x + b*y + c: the top, then the back, front, right and left sides."""
        (cx, cy), (hx, hy), h = self.center, self.top_half, self.height
        rb, rf, rr, rl = self.runs
        return np.array([(0.0, 0.0, h),
                         (h / rb, 0.0, h - h / rb * (cx - hx)), (-h / rf, 0.0, h + h / rf * (cx + hx)),
                         (0.0, h / rr, h - h / rr * (cy - hy)), (0.0, -h / rl, h + h / rl * (cy + hy))])

    def footprint(self, z: float = 0.0) -> tuple[float, float, float, float]:
        """xmin, xmax, ymin, ymax where the sides, extended, cut the level z (<= height)."""
        (cx, cy), (hx, hy), h = self.center, self.top_half, self.height
        rb, rf, rr, rl = (r * (h - z) / h for r in self.runs)
        return cx - hx - rb, cx + hx + rf, cy - hy - rr, cy + hy + rl


@dataclass(frozen=True, eq=False)
class HeightGrid:
    """Terrain heights sampled on a regular grid: heights[i, j] at (origin_x + i*res, origin_y + j*res)."""

    origin: tuple[float, float]
    resolution: float
    heights: np.ndarray

    def __post_init__(self) -> None:
        h = np.array(self.heights, dtype=np.float64)
        if h.ndim != 2 or min(h.shape) < 2 or not np.isfinite(h).all():
            raise ValueError(f"heights must be a finite (nx>=2, ny>=2) array, got shape {h.shape}")
        if not (math.isfinite(self.resolution) and self.resolution > 0):
            raise ValueError(f"resolution must be > 0, got {self.resolution}")
        h.setflags(write=False)
        object.__setattr__(self, "heights", h)

    def lookup(self, x, y) -> np.ndarray:
        """Bilinear height at (x, y), any broadcastable shapes; outside the grid the border value holds."""
        x, y = np.broadcast_arrays(np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64))
        h = self.heights
        nx, ny = h.shape
        fx = np.clip((x - self.origin[0]) / self.resolution, 0.0, nx - 1.0)
        fy = np.clip((y - self.origin[1]) / self.resolution, 0.0, ny - 1.0)
        i = np.minimum(fx.astype(np.intp), nx - 2)
        j = np.minimum(fy.astype(np.intp), ny - 2)
        tx, ty = fx - i, fy - j
        low = h[i, j] + (h[i + 1, j] - h[i, j]) * tx
        high = h[i, j + 1] + (h[i + 1, j + 1] - h[i, j + 1]) * tx
        return low + (high - low) * ty


@dataclass(frozen=True)
class _Tables:
    """Precomputed arrays for height_at.

    The scene's footprint is cut into square cells. Where one primitive face provably gives the top
    surface over a whole cell, the cell keeps that face's plane z = a*x + b*y + c; the other cells with
    primitives are 'mixed' and keep their candidates for the exact evaluation. Most points then cost one
    plane evaluation, which is what makes 256 envs x 187 scan points cheap.
    """

    origin: tuple[float, float]
    cell: float
    shape: tuple[int, int]
    plane: np.ndarray  # (3, nx*ny) a, b, c per flat cell index i*ny + j; the border ring is bare ground
    mixed: np.ndarray  # (nx*ny,) bool
    cand: np.ndarray  # (nx*ny, K) primitive ids (boxes, then cylinders), -1 padded
    coef: np.ndarray  # (n_box, 3 axes, 3) u = cx*x + cy*y + c0 per box axis
    half: np.ndarray  # (n_box, 3) slab half-width: in t for sloped axes, in u for horizontal ones
    vertical: np.ndarray  # (n_box, 3) box axis is horizontal: the vertical line is inside its slab always or never
    cyl: np.ndarray  # (n_cyl, 4) cx, cy, r^2, top
    hill: np.ndarray  # (n_frustum, 5, 3) Frustum.planes

    def tops(self, prim: np.ndarray, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Exact top z of primitive `prim` on the vertical line through (x, y) (-inf where it misses),
        and the face that gives it (the box axis 0-2, 3 for a cylinder top, 4 + a frustum's plane)."""
        top, face = np.full(prim.shape, -np.inf), np.full(prim.shape, 3)
        n_box, n_round = len(self.coef), len(self.coef) + len(self.cyl)
        b = prim < n_box
        f = prim >= n_round
        p = self.hill[prim[f] - n_round]
        z = p[..., 0] * x[f, None] + p[..., 1] * y[f, None] + p[..., 2]
        face[f] = 4 + z.argmin(axis=1)
        z = z.min(axis=1)
        top[f] = np.where(z >= -EPS, np.maximum(z, 0.0), -np.inf)
        coef, w, vert = self.coef[prim[b]], self.half[prim[b]], self.vertical[prim[b]]
        u = coef[..., 0] * x[b, None] + coef[..., 1] * y[b, None] + coef[..., 2]
        # EPS: where two abutting boxes share a face (stair treads), both slab tests must not miss
        # the shared line by a rounding error and leave a hole down to the ground there
        hi = np.where(vert, np.where(np.abs(u) <= w + EPS, np.inf, -np.inf), u + w)
        face[b] = hi.argmin(axis=1)
        hi = hi.min(axis=1)
        lo = np.where(vert, -np.inf, u - w).max(axis=1)
        top[b] = np.where(lo <= hi + EPS, hi, -np.inf)
        r = ~b & ~f
        c = self.cyl[prim[r] - n_box]
        hit = (x[r] - c[:, 0]) ** 2 + (y[r] - c[:, 1]) ** 2 <= c[:, 2] + EPS
        top[r] = np.where(hit, c[:, 3], -np.inf)
        return top, face


def _slabs(boxes: tuple[Box, ...]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per box axis k, the vertical line through (x, y) is inside the box's slab k for t in u +- w, with
    u = cx*x + cy*y + c0 (axes with a vertical component), or always/never as |u| <= w (horizontal axes)."""
    coef, half = np.zeros((len(boxes), 3, 3)), np.zeros((len(boxes), 3))
    vertical = np.zeros((len(boxes), 3), dtype=bool)
    for n, b in enumerate(boxes):
        r, c, h = rotation_matrix(b.euler), np.array(b.center), np.array(b.half_size)
        for k in range(3):
            # Box coordinate along axis k of the point (x, y, t): q = a.(x, y, t) - a.c = q0 + d*t.
            a, d = r[:, k], r[2, k]
            q0 = np.array([a[0], a[1], -a @ c])
            if abs(d) < 1e-12:
                vertical[n, k], coef[n, k], half[n, k] = True, q0, h[k]
            else:  # |q0 + d t| <= h  <=>  |t - u| <= h/|d| with u = -q0/d
                coef[n, k], half[n, k] = -q0 / d, h[k] / abs(d)
    return coef, half, vertical


def _candidates(bounds: np.ndarray) -> tuple[tuple[float, float], float, tuple[int, int], np.ndarray]:
    """Cells and, per cell, every primitive whose footprint AABB (xmin, xmax, ymin, ymax) touches it,
    inside a ring of empty cells onto which queries from outside are clamped."""
    if not len(bounds):
        return (0.0, 0.0), _CELL, (1, 1), np.full((1, 1), -1, dtype=np.intp)
    lo, hi = bounds[:, [0, 2]].min(0), bounds[:, [1, 3]].max(0)
    cell = max(_CELL, math.sqrt(np.prod(hi - lo + 4 * _CELL) / _MAX_CELLS))
    x0, y0 = lo - 2 * cell
    nx, ny = int((hi[0] - x0) / cell) + 3, int((hi[1] - y0) / cell) + 3
    spans = [(int((xa - x0) / cell), int((xb - x0) / cell) + 1, int((ya - y0) / cell), int((yb - y0) / cell) + 1)
             for xa, xb, ya, yb in bounds]
    count = np.zeros((nx, ny), dtype=np.intp)
    for i0, i1, j0, j1 in spans:
        count[i0:i1, j0:j1] += 1
    cand = np.full((nx, ny, int(count.max())), -1, dtype=np.intp)
    fill = np.zeros((nx, ny, 1), dtype=np.intp)
    for p, (i0, i1, j0, j1) in enumerate(spans):
        np.put_along_axis(cand[i0:i1, j0:j1], fill[i0:i1, j0:j1], p, axis=2)
        fill[i0:i1, j0:j1] += 1
    return (float(x0), float(y0)), cell, (nx, ny), cand.reshape(nx * ny, -1)


def _build_tables(boxes: tuple[Box, ...], cylinders: tuple[Cylinder, ...], frustums: tuple[Frustum, ...]) -> _Tables:
    bounds, zmax = [], []  # footprint AABB and highest point of every primitive: boxes, cylinders, frustums
    for b in boxes:
        r, c, h = rotation_matrix(b.euler), b.center, np.array(b.half_size)
        ex, ey = np.abs(r[0]) @ h, np.abs(r[1]) @ h
        bounds.append((c[0] - ex, c[0] + ex, c[1] - ey, c[1] + ey))
        zmax.append(c[2] + np.abs(r[2]) @ h)
    for c in cylinders:
        (x, y), r = c.center, c.radius
        bounds.append((x - r, x + r, y - r, y + r))
        zmax.append(c.base_z + c.height)
    for f in frustums:
        bounds.append(f.footprint())
        zmax.append(f.height)
    zmax = np.array(zmax + [-np.inf])  # [-1]: the padding slot of the candidate table
    cyl = np.array([(*c.center, c.radius**2, c.base_z + c.height) for c in cylinders]).reshape(-1, 4)
    hill = np.array([f.planes() for f in frustums]).reshape(-1, 5, 3)
    origin, cell, (nx, ny), cand = _candidates(np.array(bounds).reshape(-1, 4))
    plane, mixed = np.zeros((3, nx * ny)), cand[:, 0] >= 0
    t = _Tables(origin, cell, (nx, ny), plane, mixed, cand, *_slabs(boxes), cyl, hill)

    # A candidate owns a cell when it meets the vertical lines at the 4 corners of the (slightly grown)
    # cell through the same face (a face projects to a convex set, so it then covers the whole cell with
    # one plane), is >= 0 there, and beats every other candidate: planes compared at the corners, partial
    # candidates by their highest point.
    cells = np.flatnonzero(mixed)
    cc = cand[cells]  # (C, K)
    eps = 1e-9
    cx = origin[0] + (cells[:, None] // ny + np.array([0, 1, 0, 1])) * cell + np.array([-eps, eps, -eps, eps])
    cy = origin[1] + (cells[:, None] % ny + np.array([0, 0, 1, 1])) * cell + np.array([-eps, -eps, eps, eps])
    prim = np.broadcast_to(cc[:, :, None], cc.shape + (4,))
    valid = prim >= 0
    top, face = np.full(prim.shape, -np.inf), np.full(prim.shape, -1)
    top[valid], face[valid] = t.tops(prim[valid], *(np.broadcast_to(v[:, None], prim.shape)[valid] for v in (cx, cy)))
    full = (top > -np.inf).all(-1) & (face == face[..., :1]).all(-1)
    pmin = top.min(-1)
    beats = (full[:, None, :] & (top[:, :, None] >= top[:, None, :]).all(-1)) \
        | (~full[:, None, :] & (zmax[cc][:, None, :] <= pmin[:, :, None])) | np.eye(cc.shape[1], dtype=bool)
    owner = full & (pmin >= 0) & beats.all(-1)
    owned = owner.any(1)
    k = owner.argmax(1)[owned]
    p, f = cc[owned, k], face[owned, k, 0]
    n_round = len(boxes) + len(cylinders)
    pl, bx, hl = np.zeros((len(p), 3)), p < len(boxes), p >= n_round
    pl[bx] = t.coef[p[bx], f[bx]]
    pl[bx, 2] += t.half[p[bx], f[bx]]
    rd = ~bx & ~hl
    pl[rd, 2] = cyl[p[rd] - len(boxes), 3]
    pl[hl] = hill[p[hl] - n_round, f[hl] - 4]
    plane[:, cells[owned]] = pl.T
    mixed[cells[owned]] = False
    return t


@dataclass(frozen=True)
class Scene:
    name: str
    boxes: tuple[Box, ...]
    cylinders: tuple[Cylinder, ...]
    start: tuple[float, float, float]  # x, y, yaw; the robot stands at height_at(x, y)
    goal: tuple[float, float, float]  # x, y, yaw
    extent: tuple[float, float, float, float]  # xmin, xmax, ymin, ymax of the interesting area
    params: dict  # builder parameters, for provenance
    frustums: tuple[Frustum, ...] = ()

    def __post_init__(self) -> None:
        object.__setattr__(self, "boxes", tuple(self.boxes))
        object.__setattr__(self, "cylinders", tuple(self.cylinders))
        object.__setattr__(self, "frustums", tuple(self.frustums))
        names = [p.name for p in (*self.boxes, *self.cylinders, *self.frustums)]
        if len(set(names)) != len(names):
            raise ValueError(f"scene {self.name}: primitive names must be unique, got {names}")
        for b in self.boxes:
            if b.kind == "obstacle" and (b.euler[0] != 0.0 or b.euler[1] != 0.0):
                raise ValueError(f"obstacle box {b.name} must stand upright (yaw only): its footprint is a rectangle")
        check_finite(f"scene {self.name} start/goal/extent", (*self.start, *self.goal, *self.extent))
        xmin, xmax, ymin, ymax = self.extent
        if not (xmin < xmax and ymin < ymax):
            raise ValueError(f"scene {self.name}: extent must be (xmin < xmax, ymin < ymax), got {self.extent}")

    # ---- terrain height -------------------------------------------------------------------------------

    @cached_property
    def walkable(self) -> "Scene":
        """This scene without its obstacles: the ground a locomotion controller steps on. The locomotion
        teacher's privileged height scan reads it (navigation, not the legs, deals with obstacles)."""
        return replace(self, name=f"{self.name}_walkable", boxes=tuple(b for b in self.boxes if b.kind != "obstacle"),
                       cylinders=tuple(c for c in self.cylinders if c.kind != "obstacle"))

    @cached_property
    def _tables(self) -> _Tables:
        return _build_tables(self.boxes, self.cylinders, self.frustums)

    def height_at(self, x, y) -> np.ndarray:
        """Exact top-surface height at (x, y) over all primitives (obstacles included), 0 on bare ground,
        NaN for non-finite queries; any broadcastable shapes.

        Boxes are met by the vertical line with the slab method in the box frame, so any orientation is
        exact, and frustums by their lowest plane; most points are answered by their cell's plane (see _Tables).
        """
        x, y = np.broadcast_arrays(np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64))
        shape, x, y = x.shape, x.ravel(), y.ravel()
        t = self._tables
        nx, ny = t.shape
        # fmax/fmin send NaN to 0 and clamp the rest onto the bare border ring, where 0*x + 0*y + 0
        # gives NaN back for every non-finite query.
        ix = np.fmin(np.fmax((x - t.origin[0]) / t.cell, 0.0), nx - 1).astype(np.intp)
        iy = np.fmin(np.fmax((y - t.origin[1]) / t.cell, 0.0), ny - 1).astype(np.intp)
        flat = ix * ny + iy
        with np.errstate(invalid="ignore"):
            height = t.plane[0].take(flat) * x + t.plane[1].take(flat) * y + t.plane[2].take(flat)
        m = np.flatnonzero(t.mixed.take(flat))
        if len(m):
            cand = t.cand[flat[m]]
            valid = cand >= 0
            tops = np.full(cand.shape, -np.inf)
            tops[valid] = t.tops(cand[valid], *(np.broadcast_to(v[m, None], cand.shape)[valid] for v in (x, y)))[0]
            height[m] = np.maximum(tops.max(axis=1), 0.0)
        return height.reshape(shape)

    def height_grid(self, resolution: float = 0.02, margin: float = 1.0) -> HeightGrid:
        """height_at sampled over extent + margin, for cheap bilinear lookups in training."""
        if not (math.isfinite(resolution) and resolution > 0 and math.isfinite(margin) and margin >= 0):
            raise ValueError(f"need resolution > 0 and margin >= 0, got {resolution}, {margin}")
        xmin, xmax, ymin, ymax = self.extent
        ox, oy = xmin - margin, ymin - margin
        nx = math.ceil((xmax - xmin + 2 * margin) / resolution - 1e-9) + 1
        ny = math.ceil((ymax - ymin + 2 * margin) / resolution - 1e-9) + 1
        gx = ox + np.arange(nx) * resolution
        gy = oy + np.arange(ny) * resolution
        return HeightGrid((ox, oy), resolution, self.height_at(gx[:, None], gy[None, :]))

    # ---- obstacles ------------------------------------------------------------------------------------

    def obstacles(self) -> tuple[Box | Cylinder, ...]:
        """Primitives of kind 'obstacle' (boxes first), the things navigation must go around."""
        return tuple(p for p in (*self.boxes, *self.cylinders) if p.kind == "obstacle")

    def obstacle_circles(self, max_radius: float = 0.3) -> np.ndarray:
        """(M, 3) circles x, y, r whose union covers every obstacle footprint, for DWA.

        A box is split into nx*ny equal cells whose circumcircles have radius <= max_radius (the smallest
        count over a range of nx; one circumcircle if the box is already that small); a cylinder is its own
        circle, whatever its radius.
        """
        if not (math.isfinite(max_radius) and max_radius > 0):
            raise ValueError(f"max_radius must be > 0, got {max_radius}")
        out = []
        for p in self.obstacles():
            if isinstance(p, Cylinder):
                out.append((p.center[0], p.center[1], p.radius))
                continue
            hx, hy = p.half_size[0], p.half_size[1]
            if math.hypot(hx, hy) <= max_radius:
                out.append((p.center[0], p.center[1], math.hypot(hx, hy)))
                continue
            best = None
            for nx in range(math.floor(hx / max_radius) + 1, math.ceil(4 * hx / max_radius) + 3):
                ny = math.ceil(hy / math.sqrt(max_radius**2 - (hx / nx) ** 2))
                if math.hypot(hx / nx, hy / ny) > max_radius:  # rounding at the boundary
                    ny += 1
                if best is None or nx * ny < best[0] * best[1]:
                    best = (nx, ny)
            nx, ny = best
            cyaw, syaw = math.cos(p.euler[2]), math.sin(p.euler[2])
            r = math.hypot(hx / nx, hy / ny)
            for i in range(nx):
                for j in range(ny):
                    lx, ly = (2 * i + 1 - nx) * hx / nx, (2 * j + 1 - ny) * hy / ny
                    out.append((p.center[0] + cyaw * lx - syaw * ly, p.center[1] + syaw * lx + cyaw * ly, r))
        return np.array(out, dtype=np.float64).reshape(-1, 3)

    def distance_to_obstacles(self, x, y) -> np.ndarray:
        """Exact 2D distance from (x, y) to the nearest obstacle footprint (0 inside; inf with none)."""
        x, y = np.broadcast_arrays(np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64))
        x, y = x[..., None], y[..., None]
        obs = self.obstacles()
        boxes = np.array([(*b.center[:2], *b.half_size[:2], b.euler[2]) for b in obs if isinstance(b, Box)])
        cyls = np.array([(*c.center, c.radius) for c in obs if isinstance(c, Cylinder)])
        dist = np.full(x.shape[:-1], np.inf)
        if len(boxes):
            cx, cy, hx, hy, yaw = boxes.T
            dx, dy = x - cx, y - cy
            lx = np.abs(np.cos(yaw) * dx + np.sin(yaw) * dy) - hx
            ly = np.abs(-np.sin(yaw) * dx + np.cos(yaw) * dy) - hy
            dist = np.minimum(dist, np.hypot(np.maximum(lx, 0.0), np.maximum(ly, 0.0)).min(axis=-1))
        if len(cyls):
            cx, cy, r = cyls.T
            dist = np.minimum(dist, np.maximum(np.hypot(x - cx, y - cy) - r, 0.0).min(axis=-1))
        return dist

    # ---- MuJoCo ---------------------------------------------------------------------------------------

    def mjcf_assets(self) -> str:
        """<mesh/> lines for the <asset> section: one convex mesh per frustum, its vertices in world
        coordinates, its base 5 cm below the ground (the side planes extended) so no seam opens at z = 0."""
        lines = []
        for f in self.frustums:
            (cx, cy), (hx, hy), h = f.center, f.top_half, f.height
            xa, xb, ya, yb = f.footprint(-_HILL_FOOT)
            top = [(cx - hx, cy - hy, h), (cx + hx, cy - hy, h), (cx + hx, cy + hy, h), (cx - hx, cy + hy, h)]
            base = [(xa, ya, -_HILL_FOOT), (xb, ya, -_HILL_FOOT), (xb, yb, -_HILL_FOOT), (xa, yb, -_HILL_FOOT)]
            lines.append(f'<mesh name="{f.name}" vertex="{_fmt(v for p in top + base for v in p)}"/>')
        return "\n".join(lines)

    def mjcf_worldbody(self) -> str:
        """<geom/> lines for the worldbody (no ground plane; the model builder adds the plane 'floor').

        Boxes carry their rotation as quat, not euler, so the text means the same under any
        <compiler angle=...>; cylinders sit at mid-height with size (radius, half-height); frustums are
        the meshes of ``mjcf_assets`` at the world origin.
        """
        lines = []
        for b in self.boxes:
            rot = "" if not any(b.euler) else f' quat="{_fmt(euler_to_quat(b.euler))}"'
            lines.append(f'<geom name="{b.name}" class="{b.kind}" type="box" pos="{_fmt(b.center)}" '
                         f'size="{_fmt(b.half_size)}"{rot}/>')
        for c in self.cylinders:
            pos = (*c.center, c.base_z + c.height / 2)
            lines.append(f'<geom name="{c.name}" class="{c.kind}" type="cylinder" pos="{_fmt(pos)}" '
                         f'size="{_fmt((c.radius, c.height / 2))}"/>')
        for f in self.frustums:
            lines.append(f'<geom name="{f.name}" class="{f.kind}" type="mesh" mesh="{f.name}"/>')
        return "\n".join(lines)


def _fmt(values) -> str:
    return " ".join(repr(float(v)) for v in values)
