"""The run folder: summary.json, events.json, jitter.png and, for a ``--sim`` run, the top view with
its scene (trajectory.png). flight.mcap is the recorder's (``runtime.recorder``)."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np


def path_length(traj: np.ndarray) -> float:
    """Metres walked along a (t, x, y, yaw) trajectory."""
    return float(np.linalg.norm(np.diff(traj[:, 1:3], axis=0), axis=1).sum()) if len(traj) > 1 else 0.0


def bus_report(bus: Any) -> dict:
    """The joint buses' counters (CAN: sent, lost, late, latency p50/p99) and last verdict."""
    try:
        h = bus.health()
    except Exception as e:  # a bus that died must not cost the run folder
        return {"ok": False, "reason": f"health() failed: {e!r}"}
    return {"ok": h.ok, "reason": h.reason, "counters": h.counters}


def write_run_folder(out: Path, summary: dict, events: list[dict], stats: Any, simulated: bool,
                     traj: np.ndarray, scene: Any | None = None, goal: tuple[float, float, float] | None = None) -> None:
    """Write the folder's files; the trajectory picture only with a scene to draw it on."""
    out.mkdir(parents=True, exist_ok=True)
    if scene is not None and len(traj):
        plot_trajectory(scene, traj, out / "trajectory.png", goal)
    stats.histogram_png(str(out / "jitter.png"), simulated=simulated)
    (out / "events.json").write_text(json.dumps(events, indent=1, default=str))
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=str))


def plot_trajectory(scene, traj: np.ndarray, path: Path, goal) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle, Rectangle
    from matplotlib.transforms import Affine2D

    fig, ax = plt.subplots(figsize=(7, 5))
    for o in scene.obstacles():
        if hasattr(o, "half_size"):
            (cx, cy, _), (hx, hy, _) = o.center, o.half_size
            r = Rectangle((cx - hx, cy - hy), 2 * hx, 2 * hy, color="#c0703f")
            r.set_transform(Affine2D().rotate_around(cx, cy, o.euler[2]) + ax.transData)
            ax.add_patch(r)
        else:
            ax.add_patch(Circle(o.center, o.radius, color="#c0703f"))
    for b in scene.boxes:
        if b.kind == "terrain":
            (cx, cy, _), (hx, hy, _) = b.center, b.half_size
            ax.add_patch(Rectangle((cx - hx, cy - hy), 2 * hx, 2 * hy, color="#9aa5b1", alpha=0.5))
    for f in scene.frustums:  # its foot, and its top drawn darker
        for (xa, xb, ya, yb), alpha in ((f.footprint(), 0.3), (f.footprint(f.height), 0.5)):
            ax.add_patch(Rectangle((xa, ya), xb - xa, yb - ya, color="#9aa5b1", alpha=alpha))
    ax.plot(traj[:, 1], traj[:, 2], color="#1f4e8c", lw=2, label="base (ground truth)")
    ax.plot(*traj[0, 1:3], "go", label="start")
    if goal:
        ax.plot(goal[0], goal[1], "r*", ms=14, label="goal")
    ax.set_aspect("equal")
    xmin, xmax, ymin, ymax = scene.extent
    ax.set_xlim(xmin, xmax)
    ax.set_ylim(ymin, ymax)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.legend(loc="upper left")
    ax.set_title(f"guidewalk-run --sim: {scene.name}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
