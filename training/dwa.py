"""Batched Dynamic Window Approach: the composite teacher's navigation guidance (GuideWalk §3.2).

Fox, Burgard & Thrun (1997): search (v, ω) inside V_r = V_s ∩ V_d ∩ V_a and take
argmax G = σ(α·heading + β·dist + γ·velocity), with the robot moving as a unicycle (differential
drive) because the locomotion teacher tracks forward and yaw commands better than lateral ones.

Everything is batched over N environments in torch (CPU or CUDA). A constant (v, ω) rollout is a
circular arc, so its clearance to a circle is computed in closed form: the collision check is exact
over the whole horizon instead of at sampled instants, and its cost does not grow with the horizon.

Beyond the textbook form, each found necessary in the sandbox of tests/training/test_dwa.py:
- the clearance of commands slower than `crawl_speed` is taken along the arc they turn onto;
- speed earns no reward beyond what the robot can use to reach the goal (no orbiting it);
- |v·ω| is bounded and obstacles right beside the robot count even outside the camera's FoV
  (no turning at speed into an obstacle just passed);
- a robot blocked at a standstill turns in place, away from the obstacles.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import torch

Tensor = torch.Tensor

_TWO_PI = 2.0 * math.pi
_MIN_TURN = 1e-3  # arcs sweeping less than this (rad) are bent to it, a sagitta of length/8000


@dataclass(frozen=True)
class DWAConfig:
    """DWA tunables. Lengths in m, angles in rad, times in s. Defaults tuned in the 2D sandbox of
    tests/training/test_dwa.py (Kuavo-sized robot, 10 Hz, first-order command tracking)."""

    # V_s: the locomotion teacher's command ranges, v in [0, v_max] (forward only: the depth camera
    # looks forward) and |ω| <= omega_max.
    v_max: float = 1.0
    omega_max: float = 1.0
    # |v·ω| bound (inf disables): a tight turn at speed sweeps the robot's flank, which the camera
    # does not see; it is also a gentler command to track for a walking robot.
    lateral_accel_max: float = 0.6
    # V_d: velocities reachable within one control interval (set control_dt to the call period).
    control_dt: float = 0.1
    accel_v: float = 1.0
    decel_v: float = 1.0  # braking: lower edge of the window and Fox's stopping condition
    accel_omega: float = 2.0
    # Grid search: samples spread over each environment's dynamic window.
    n_v: int = 11
    n_omega: int = 21
    # Rollouts: 2 s at 1 m/s stays inside the 3 m sensing range.
    horizon: float = 2.0
    rollout_dt: float = 0.1  # step of the trajectories returned for plotting; the collision check is exact
    # Geometry. Kuavo 4 Pro: shoulders at y = ±0.29 m plus the arms.
    robot_radius: float = 0.35
    safety_margin: float = 0.05  # extra clearance V_a demands, for command-tracking error
    fov: float = math.pi / 2  # Gemini 335Lg horizontal FoV, apex at the robot's centre
    fov_range: float = 3.0
    # Obstacles whose edge is this close to the robot's body count even outside the FoV: a 90° sector
    # from the centre cannot see the robot's flanks, and turning into an obstacle just passed ended
    # ~1% of sandbox runs in a collision. 0 gives the paper's FoV-only set.
    near_range: float = 0.2
    # Objective, every term normalised to [0, 1]. Speed dominates, as in PythonRobotics' DWA: with a
    # heavier heading the robot parks in front of obstacles that sit on the line to the goal.
    alpha: float = 0.5  # heading
    beta: float = 0.5  # clearance ("dist")
    gamma: float = 1.0  # velocity
    clearance_cap: float = 1.0  # clearance beyond this scores the same
    crawl_speed: float = 0.5  # slower commands are scored on the arc they turn onto at this speed
    smooth_sigma: float = 1.0  # σ: Gaussian std over the (v, ω) grid, in samples; 0 disables it
    # Speed is credited in full while the goal's bearing is within this angle of the heading, then less
    # with cos(bearing), down to turning_speed from 90° on: a robot facing away from its goal turns
    # towards it on a tight arc (turning_speed / omega_max radius) instead of looping out at speed.
    # Without it a robot spawned facing away swept a 2-3 m loop (v·ω <= lateral_accel_max), off the side
    # of a 3.6 m flight of stairs or up it from the side. Crediting no speed at all stalled the robot
    # into the turn-in-place fallback, which left 17 % of sandbox runs circling short of the goal.
    full_speed_bearing: float = math.pi / 4
    turning_speed: float = 0.3
    # A goal further than this behind on the right is treated as on the left, so a robot facing away always
    # turns the same way; off (π) by default: docs/training_recipe.md, behind bearing.
    behind_bearing: float = math.pi
    goal_tolerance: float = 0.2
    stall_speed: float = 0.06  # best command and current speed both below this: blocked, turn in place

    def __post_init__(self) -> None:
        positive = ("v_max", "omega_max", "control_dt", "accel_v", "decel_v", "accel_omega", "horizon",
                    "rollout_dt", "fov", "fov_range", "clearance_cap", "crawl_speed", "goal_tolerance",
                    "full_speed_bearing", "turning_speed")
        for name in positive:
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"DWAConfig.{name} must be finite and > 0, got {value}")
        nonnegative = ("robot_radius", "safety_margin", "near_range", "alpha", "beta", "gamma", "smooth_sigma",
                       "stall_speed")
        for name in nonnegative:
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"DWAConfig.{name} must be finite and >= 0, got {value}")
        if not self.lateral_accel_max > 0:
            raise ValueError(f"DWAConfig.lateral_accel_max must be > 0, got {self.lateral_accel_max}")
        if self.n_v < 1 or self.n_omega < 1:
            raise ValueError(f"need n_v, n_omega >= 1, got {self.n_v}, {self.n_omega}")
        if self.full_speed_bearing >= math.pi / 2:
            raise ValueError(f"DWAConfig.full_speed_bearing must be < π/2, got {self.full_speed_bearing}")
        if not math.pi / 2 < self.behind_bearing <= math.pi:
            raise ValueError(f"DWAConfig.behind_bearing must be in (π/2, π], got {self.behind_bearing}")
        if self.fov > _TWO_PI:
            raise ValueError(f"DWAConfig.fov must be <= 2π, got {self.fov}")


class _Arcs(NamedTuple):
    """Constant-(v, ω) rollouts from the origin along +x: circle centre (0, rho), turn sign, end point
    and signed heading change."""

    rho: Tensor
    sgn: Tensor
    end_x: Tensor
    end_y: Tensor
    sweep: Tensor


def _smoothing_matrix(n: int, sigma: float) -> Tensor:
    """(n, n) matrix applying a normalised Gaussian (std sigma samples, radius 2σ) with replicated edges."""
    radius = math.ceil(2.0 * sigma)
    offsets = torch.arange(-radius, radius + 1)
    weights = torch.exp(-0.5 * (offsets / sigma) ** 2)
    rows = torch.arange(n)[:, None].expand(n, offsets.numel())
    cols = (rows + offsets).clamp(0, n - 1)
    m = torch.zeros(n, n, dtype=torch.float64)
    m.index_put_((rows, cols), weights.to(torch.float64).expand_as(rows), accumulate=True)
    return m / m.sum(dim=1, keepdim=True)


class DWA:
    """Batched DWA. Call with world-frame poses; returns the commands (v, ω), each of shape (N,)."""

    def __init__(self, cfg: DWAConfig = DWAConfig(), device: torch.device | str = "cpu") -> None:
        self.cfg = cfg
        # Unit grids, scaled to each environment's dynamic window on every call.
        # (A single sample sits at the top of the v window and the middle of the ω window.)
        self._u_v = torch.linspace(0.0, 1.0, cfg.n_v, device=device) if cfg.n_v > 1 else torch.ones(1, device=device)
        self._u_w = (torch.linspace(0.0, 1.0, cfg.n_omega, device=device) if cfg.n_omega > 1
                     else torch.full((1,), 0.5, device=device))
        self.device = self._u_v.device
        n_steps = max(1, round(cfg.horizon / cfg.rollout_dt))
        self._t = torch.linspace(0.0, cfg.horizon, n_steps + 1, device=self.device)
        # σ as two small matrices: G_v · score · G_ωᵀ over each environment's (v, ω) grid.
        self._smooth_v = self._smooth_w = None
        if cfg.smooth_sigma > 0:
            self._smooth_v = _smoothing_matrix(cfg.n_v, cfg.smooth_sigma).to(self.device)
            self._smooth_w = _smoothing_matrix(cfg.n_omega, cfg.smooth_sigma).T.contiguous().to(self.device)
        # Fox's stopping condition v <= sqrt(2·dist·decel): a candidate is only kept when its whole rollout
        # is collision-free, so the verified free path is v·horizon and the condition becomes this cap.
        self._v_stop = 2.0 * cfg.decel_v * cfg.horizon
        # Near-straight arcs are bent to this curvature: every arc then has a finite centre.
        self._kappa_min = _MIN_TURN / (max(cfg.v_max, cfg.crawl_speed) * cfg.horizon)
        # A rollout turns by at most ω_max·horizon; past half a turn the arc test needs more cases.
        self._long_arcs = cfg.omega_max * cfg.horizon > math.pi
        self._last: tuple[Tensor, Tensor, Tensor] | None = None

    # ------------------------------------------------------------------ API
    def __call__(self, pose: Tensor, vel: Tensor, goal: Tensor, obstacles: Tensor,
                 obstacle_mask: Tensor) -> tuple[Tensor, Tensor]:
        """pose (N, 3) world x, y, yaw; vel (N, 2) current forward and yaw velocity; goal (N, 2) world
        x, y; obstacles (N, M, 3) world circles x, y, r with obstacle_mask (N, M), False for padding
        (whose values are ignored)."""
        pose, vel, goal, obstacles, obstacle_mask = self._validate(pose, vel, goal, obstacles, obstacle_mask)
        cfg = self.cfg
        n = pose.shape[0]

        # Robot frame: x forward, y left.
        ox, oy, gx, gy = self._to_robot_frame(pose, obstacles, goal)
        if cfg.behind_bearing < math.pi:  # π: off, and no atan2 over the batch
            gy = torch.where(torch.atan2(gy, gx) < -cfg.behind_bearing, -gy, gy)  # right behind: turn left
        r = torch.where(obstacle_mask, obstacles[..., 2], 0.0)
        near = torch.hypot(ox, oy) - r < cfg.robot_radius + cfg.near_range
        valid = obstacle_mask & (self._in_fov(ox, oy, r) | near)

        # V_s ∩ V_d, sampled on a grid spread over each window.
        v0, w0 = vel.unbind(-1)
        v_lo = (v0 - cfg.decel_v * cfg.control_dt).clamp(0.0, cfg.v_max)
        v_hi = (v0 + cfg.accel_v * cfg.control_dt).clamp(0.0, cfg.v_max)
        w_lo = (w0 - cfg.accel_omega * cfg.control_dt).clamp(-cfg.omega_max, cfg.omega_max)
        w_hi = (w0 + cfg.accel_omega * cfg.control_dt).clamp(-cfg.omega_max, cfg.omega_max)
        u_v, u_w = self._u_v.to(pose.dtype), self._u_w.to(pose.dtype)
        grid = (n, cfg.n_v, cfg.n_omega)  # flattened to S = n_v·n_omega samples, v major
        v = (v_lo[:, None, None] + (v_hi - v_lo)[:, None, None] * u_v[:, None]).expand(grid).reshape(n, -1)
        w = (w_lo[:, None, None] + (w_hi - w_lo)[:, None, None] * u_w).expand(grid).reshape(n, -1)

        # Only obstacles in view (or near) matter: move them to the front, cut columns no env uses.
        # Pairwise tensors are (N, K obstacles, S samples): the long sample axis is innermost.
        ox, oy, r_eff = self._compact(ox, oy, r, valid)
        px, py, r_col = ox[..., None], oy[..., None], r_eff[..., None]
        arcs = self._arcs(v, w)
        gap = self._arc_distance(arcs, px, py).sub_(r_col).amin(1) - cfg.robot_radius
        gap0 = (torch.hypot(ox, oy) - r_eff).amin(1) - cfg.robot_radius
        # The clearance term takes commands slower than crawl_speed along the arc they turn onto at that
        # speed (curvature ω/crawl_speed): otherwise stopping, or turning in place, in front of an obstacle
        # would keep the current clearance and beat every command that goes around it (Fox et al. measure
        # dist along the curvature for the same reason). That arc depends on ω only: one row per env.
        w_row = w[:, :cfg.n_omega]
        crawl = self._arcs(torch.full_like(w_row, cfg.crawl_speed), w_row)
        gap_crawl = self._arc_distance(crawl, px, py).sub_(r_col).amin(1) - cfg.robot_radius
        gap_score = torch.where(v < cfg.crawl_speed, gap_crawl.repeat(1, cfg.n_v), gap)
        to_goal = self._arc_distance(arcs, gx[:, None, None], gy[:, None, None])[:, 0]

        # V_a: collision-free over the whole horizon, with the safety margin; a robot already inside the
        # margin may take any command that does not bring it closer, so it can always back out of it.
        need = torch.minimum(torch.full_like(gap0, cfg.safety_margin), gap0 - 1e-6).clamp(min=0.0)
        admissible = (gap > need[:, None]) & (v <= self._v_stop) & ((v * w).abs() <= cfg.lateral_accel_max)

        # Objective terms in [0, 1]. heading: the angle between the end heading and the end-to-goal line.
        dx, dy = gx[:, None] - arcs.end_x[:, 0], gy[:, None] - arcs.end_y[:, 0]
        yaw_end = w * cfg.horizon
        c, s = torch.cos(yaw_end), torch.sin(yaw_end)
        heading = 1.0 - torch.atan2((c * dy - s * dx).abs(), c * dx + s * dy) / math.pi
        heading = torch.where(to_goal < cfg.goal_tolerance, 1.0, heading)  # passes through the goal
        clearance = gap_score.clamp(0.0, cfg.clearance_cap) / cfg.clearance_cap
        # No reward for speed the robot cannot use at the goal: its rollout should end there, not beyond,
        # and it must be able to turn onto it instead of orbiting it. The tightest radius at speed v is
        # max(v/ω_max, v²/a_lat); reaching a point at distance d and bearing b needs d / (2 sin|b|).
        d_goal, bearing = torch.hypot(gx, gy), torch.atan2(gy, gx)
        reach = d_goal / (2.0 * bearing.sin().abs()).clamp(min=1e-6)
        v_use = torch.minimum(torch.minimum(d_goal / cfg.horizon, cfg.omega_max * reach),
                              torch.sqrt(cfg.lateral_accel_max * reach))
        facing = (bearing.cos() / math.cos(cfg.full_speed_bearing)).clamp(0.0, 1.0)
        v_use = torch.minimum(v_use, (cfg.v_max * facing).clamp(min=cfg.turning_speed))
        velocity = torch.minimum(v, v_use[:, None]) / cfg.v_max
        score = cfg.alpha * heading + cfg.beta * clearance + cfg.gamma * velocity
        score = self._smooth(torch.where(admissible, score, 0.0), n)
        best = torch.where(admissible, score, -torch.inf).argmax(dim=1, keepdim=True)
        v_cmd, w_cmd = v.gather(1, best)[:, 0], w.gather(1, best)[:, 0]

        # Nothing admissible, or blocked (the best is to stay at a standstill): stop and turn in place,
        # which a circular robot can always do without colliding.
        w_fb = self._fallback_turn(ox, oy, r_eff, gx, gy).clamp(w_lo, w_hi)
        go = admissible.any(dim=1) & ((v_cmd >= cfg.stall_speed) | (v0 >= cfg.stall_speed))
        v_cmd = torch.where(go, v_cmd, 0.0)
        w_cmd = torch.where(go, w_cmd, w_fb)

        at_goal = d_goal < cfg.goal_tolerance
        v_cmd = torch.where(at_goal, 0.0, v_cmd)
        w_cmd = torch.where(at_goal, 0.0, w_cmd)
        self._last = (pose, v_cmd, w_cmd)
        return v_cmd, w_cmd

    def rollout(self, pose: Tensor, v: Tensor, omega: Tensor) -> Tensor:
        """Unicycle trajectory (N, T + 1, 3) of x, y, yaw under constant (v, ω), at rollout_dt steps."""
        t = self._t.to(pose.dtype)
        half = 0.5 * omega[:, None] * t
        chord = v[:, None] * t * torch.sinc(half / math.pi)
        yaw0 = pose[:, 2:3]
        x = pose[:, 0:1] + chord * torch.cos(yaw0 + half)
        y = pose[:, 1:2] + chord * torch.sin(yaw0 + half)
        return torch.stack([x, y, yaw0 + 2.0 * half], dim=-1)

    def chosen_trajectories(self) -> Tensor:
        """Rollouts (N, T + 1, 3) of the commands returned by the last call, for plotting and debugging."""
        if self._last is None:
            raise RuntimeError("DWA has not been called yet")
        return self.rollout(*self._last)

    # ------------------------------------------------------------ internals
    def _validate(self, pose: Tensor, vel: Tensor, goal: Tensor, obstacles: Tensor,
                  obstacle_mask: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
        named = {"pose": pose, "vel": vel, "goal": goal, "obstacles": obstacles, "obstacle_mask": obstacle_mask}
        for name, t in named.items():
            if not isinstance(t, torch.Tensor):
                raise ValueError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
            if t.device != self.device:
                raise ValueError(f"{name} is on {t.device}, the DWA on {self.device}")
        if pose.ndim != 2 or pose.shape[1] != 3 or pose.shape[0] == 0:
            raise ValueError(f"pose must be (N, 3) with N >= 1, got {tuple(pose.shape)}")
        n = pose.shape[0]
        for name, t, shape in (("vel", vel, (n, 2)), ("goal", goal, (n, 2))):
            if tuple(t.shape) != shape:
                raise ValueError(f"{name} must be {shape}, got {tuple(t.shape)}")
        if obstacles.ndim != 3 or obstacles.shape[0] != n or obstacles.shape[2] != 3:
            raise ValueError(f"obstacles must be ({n}, M, 3), got {tuple(obstacles.shape)}")
        if tuple(obstacle_mask.shape) != tuple(obstacles.shape[:2]):
            raise ValueError(f"obstacle_mask must be {tuple(obstacles.shape[:2])}, "
                             f"got {tuple(obstacle_mask.shape)}")
        if obstacle_mask.dtype != torch.bool:
            raise ValueError(f"obstacle_mask must be bool, got {obstacle_mask.dtype}")
        for name in ("pose", "vel", "goal", "obstacles"):
            if not named[name].is_floating_point():
                raise ValueError(f"{name} must be floating point, got {named[name].dtype}")
        dtype = pose.dtype
        vel, goal, obstacles = vel.to(dtype), goal.to(dtype), obstacles.to(dtype)
        for name, t in (("pose", pose), ("vel", vel), ("goal", goal)):
            if not bool(torch.isfinite(t).all()):
                raise ValueError(f"{name} has non-finite values")
        used = obstacles[obstacle_mask]
        if not bool(torch.isfinite(used).all()):
            raise ValueError("obstacles has non-finite values where obstacle_mask is True")
        if bool((used[:, 2] < 0).any()):
            raise ValueError("obstacle radii must be >= 0")
        return pose, vel, goal, obstacles, obstacle_mask

    @staticmethod
    def _to_robot_frame(pose: Tensor, obstacles: Tensor, goal: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        c, s = torch.cos(pose[:, 2]), torch.sin(pose[:, 2])
        dx = torch.nan_to_num(obstacles[..., 0] - pose[:, 0:1])  # padding may hold NaN
        dy = torch.nan_to_num(obstacles[..., 1] - pose[:, 1:2])
        gdx, gdy = goal[:, 0] - pose[:, 0], goal[:, 1] - pose[:, 1]
        return (c[:, None] * dx + s[:, None] * dy, c[:, None] * dy - s[:, None] * dx,
                c * gdx + s * gdy, c * gdy - s * gdx)

    def _in_fov(self, ox: Tensor, oy: Tensor, r: Tensor) -> Tensor:
        """Whether any part of each circle lies in the camera's sector (apex at the robot, facing +x)."""
        half, rng = 0.5 * self.cfg.fov, self.cfg.fov_range
        dist = torch.hypot(ox, oy)
        inside_angle = torch.atan2(oy, ox).abs() <= half
        # Outside the angular span the nearest sector point lies on the nearer edge ray, a segment of length rng.
        ux, uy = math.cos(half), math.sin(half) * torch.where(oy >= 0, 1.0, -1.0)
        t = (ox * ux + oy * uy).clamp(0.0, rng)
        to_edge = torch.hypot(ox - t * ux, oy - t * uy)
        to_sector = torch.where(inside_angle, (dist - rng).clamp(min=0.0), to_edge)
        return to_sector <= r

    def _arcs(self, v: Tensor, w: Tensor) -> _Arcs:
        """Rollouts (N, S) as circle arcs leaving the origin along +x, each field (N, 1, S)."""
        kappa = w / v.clamp(min=1e-6)
        bent = torch.copysign(torch.full_like(kappa, self._kappa_min), kappa)
        kappa = torch.where(kappa.abs() < self._kappa_min, bent, kappa)
        length = v * self.cfg.horizon
        sweep = kappa * length
        chord = length * torch.sinc(0.5 * sweep / math.pi)
        end_x, end_y = chord * torch.cos(0.5 * sweep), chord * torch.sin(0.5 * sweep)
        return _Arcs(*(f[:, None, :] for f in (1.0 / kappa, torch.sign(kappa), end_x, end_y, sweep)))

    def _arc_distance(self, arcs: _Arcs, px: Tensor, py: Tensor) -> Tensor:
        """Distance (N, K, S) from points (N, K, 1) to the arcs: the exact minimum over the continuous
        arc, not over sampled instants. The pairwise tensors are the big ones: three are allocated, the
        rest is done in place."""
        rho, sgn, xe, ye = arcs.rho, arcs.sgn, arcs.end_x, arcs.end_y
        dyc = py - rho
        # The closest point is on the circle when the point's projection falls on the arc: seen from the
        # centre, at most `sweep` past the start in the direction of travel. The start-side test is
        # px >= 0, the end-side one a cross product with the centre-to-end vector; an arc longer than
        # half a turn needs either, one of a full turn neither.
        work = px * (sgn * (ye - rho))
        before_end = work.addcmul_(dyc, sgn * xe, value=-1.0) >= 0
        after_start = px >= 0
        if self._long_arcs:
            turn = arcs.sweep.abs()
            on_arc = torch.where(turn > math.pi, before_end | after_start, before_end & after_start)
            on_arc |= turn >= _TWO_PI
        else:
            on_arc = before_end.logical_and_(after_start)
        to_end = torch.hypot(torch.sub(px, xe, out=work), py - ye, out=work)
        to_end = torch.minimum(to_end, torch.hypot(px, py), out=to_end)
        to_circle = torch.hypot(px, dyc, out=dyc).sub_(rho.abs()).abs_()
        return torch.where(on_arc, to_circle, to_end, out=to_end)

    @staticmethod
    def _compact(ox: Tensor, oy: Tensor, r: Tensor, valid: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Obstacles in view first, as few columns as the busiest environment needs (at least one);
        the radius of unused columns is -inf so their clearance is +inf."""
        if valid.shape[1] == 0:
            zero = torch.zeros(valid.shape[0], 1, dtype=ox.dtype, device=ox.device)
            return zero, zero, zero - torch.inf
        r = torch.where(valid, r, -torch.inf)
        k = max(1, int(valid.sum(dim=1).max()))
        order = torch.argsort(valid.to(torch.uint8), dim=1, descending=True, stable=True)[:, :k]
        return ox.gather(1, order), oy.gather(1, order), r.gather(1, order)

    def _smooth(self, score: Tensor, n: int) -> Tensor:
        """σ: Gaussian smoothing over the (v, ω) grid; inadmissible samples enter as 0, which favours
        commands with admissible neighbours (Fox et al.: more side clearance)."""
        if self._smooth_v is None:
            return score
        grid = score.view(n, self.cfg.n_v, self.cfg.n_omega)
        return (self._smooth_v.to(score.dtype) @ grid @ self._smooth_w.to(score.dtype)).reshape(n, -1)

    def _fallback_turn(self, ox: Tensor, oy: Tensor, r_eff: Tensor, gx: Tensor, gy: Tensor) -> Tensor:
        """Turn away from the side the obstacles in view crowd (weighted by closeness), or toward the
        goal when none is. Never toward the goal past a blocking obstacle: that only undoes the turn."""
        dist = torch.hypot(ox, oy).clamp(min=1e-6)
        gap = (dist - r_eff - self.cfg.robot_radius).clamp(min=0.05)  # +inf for unused columns
        crowd = (oy / dist / gap).sum(dim=1)
        toward_goal = torch.where(gy >= 0, 1.0, -1.0)
        turn = torch.where(crowd > 0, -1.0, torch.where(crowd < 0, 1.0, toward_goal))
        return turn * self.cfg.omega_max
