"""The paper's evaluation metrics (section 4.1 and appendix "smoothness"), as pure functions of
recorded trajectories, so they can be checked on hand-made cases with known answers.

- NSR: reaches within 1 m of the goal, without a collision before, within the time limit.
- T: mean time of the first arrival over the successful episodes.
- PO: minimum distance to the obstacles along the trajectory.
- TSR: traverses the terrain (reaches the goal past the feature) without falling within the limit.
- joint acceleration: mean |q''| over all joints and steps.
- outcomes (ours, to read a low rate): the share of episodes that arrived, fell, collided or ran out
  of time first, and the mean progress (fraction of the start's goal distance covered, at best).
- trajectory smoothness: sqrt(1/(n-2) sum_i (theta_i - theta_{i+1})^2), theta_i = heading of the
  segment i -> i+1 (differences wrapped to (-pi, pi]).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

SUCCESS_RADIUS_M = 1.0


@dataclass(frozen=True)
class EpisodeRecord:
    """One robot's rollout at the policy rate: positions (T, 2), goal distance (T,), obstacle distance
    (T,), fall and collision flags (T,), all sampled after each step of ``dt`` seconds."""

    xy: np.ndarray
    goal_distance: np.ndarray
    obstacle_distance: np.ndarray
    fallen: np.ndarray
    collided: np.ndarray
    dt: float
    time_limit_s: float


def arrival_step(ep: EpisodeRecord, radius: float = SUCCESS_RADIUS_M) -> int | None:
    """First step index within the limit where the goal is within ``radius`` before any fall or collision."""
    limit = min(len(ep.goal_distance), int(round(ep.time_limit_s / ep.dt)))
    bad = ep.fallen[:limit] | ep.collided[:limit]
    first_bad = int(np.argmax(bad)) if bad.any() else limit
    near = np.nonzero(ep.goal_distance[:first_bad] < radius)[0]
    return int(near[0]) if len(near) else None


def navigation_metrics(episodes: list[EpisodeRecord]) -> dict[str, float]:
    """NSR (%), T (s, mean over successes; NaN with none) and PO (m, mean over episodes of the minimum)."""
    arrivals = [arrival_step(e) for e in episodes]
    times = [(a + 1) * e.dt for a, e in zip(arrivals, episodes) if a is not None]
    po = [float(np.min(e.obstacle_distance)) for e in episodes if np.isfinite(e.obstacle_distance).any()]
    return {"NSR": 100.0 * len(times) / max(1, len(episodes)),
            "T": float(np.mean(times)) if times else float("nan"),
            "PO": float(np.mean(po)) if po else float("nan")}


def terrain_success_rate(episodes: list[EpisodeRecord]) -> float:
    """TSR (%): the goal past the terrain feature reached without a fall within the time limit."""
    ok = 0
    for e in episodes:
        limit = min(len(e.fallen), int(round(e.time_limit_s / e.dt)))
        fell = e.fallen[:limit]
        end = int(np.argmax(fell)) if fell.any() else limit
        ok += bool(np.any(e.goal_distance[:end] < SUCCESS_RADIUS_M))
    return 100.0 * ok / max(1, len(episodes))


def outcomes(episodes: list[EpisodeRecord]) -> dict[str, float]:
    """Shares (%) of episodes whose first event within the limit was arrival, a fall, a collision, or
    none (timed out), and the mean best progress toward the goal (%)."""
    counts = dict.fromkeys(("arrived", "fell", "collided", "timed_out"), 0)
    progress = []
    for e in episodes:
        limit = min(len(e.goal_distance), int(round(e.time_limit_s / e.dt)))
        arrived = arrival_step(e)
        bad = np.nonzero(e.fallen[:limit] | e.collided[:limit])[0]
        if arrived is not None:
            counts["arrived"] += 1
        elif len(bad):
            counts["fell" if e.fallen[bad[0]] else "collided"] += 1
        else:
            counts["timed_out"] += 1
        end = bad[0] + 1 if len(bad) else limit
        start = e.goal_distance[0] if len(e.goal_distance) else np.nan
        progress.append(1.0 - np.min(e.goal_distance[:max(end, 1)]) / start if start > 0 else np.nan)
    n = max(1, len(episodes))
    return {**{k: 100.0 * v / n for k, v in counts.items()},
            "progress": 100.0 * float(np.nanmean(progress)) if progress else float("nan")}


def mean_joint_acceleration(qdd: np.ndarray) -> float:
    """Mean |q''| (rad/s^2) over every joint, step and robot of an (..., J) array."""
    return float(np.mean(np.abs(qdd)))


def trajectory_smoothness(xy: np.ndarray, min_step: float = 1e-6) -> float:
    """The paper's smoothness of an (n, 2) trajectory (rad); steps shorter than ``min_step`` are skipped
    (a robot standing still has no heading)."""
    xy = np.asarray(xy, dtype=np.float64)
    d = np.diff(xy, axis=0)
    d = d[np.hypot(d[:, 0], d[:, 1]) > min_step]
    if len(d) < 2:
        return 0.0
    theta = np.arctan2(d[:, 1], d[:, 0])
    dtheta = (np.diff(theta) + np.pi) % (2 * np.pi) - np.pi
    return float(np.sqrt(np.sum(dtheta ** 2) / len(dtheta)))
