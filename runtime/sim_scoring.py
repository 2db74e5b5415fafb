"""The ``--sim`` run's score against the emulator's ground truth: odometry and height-scan error, the
emulator's pacing and the closest approach to an obstacle. The robot has no ground truth: there only
the exteroception's health is reported."""
from __future__ import annotations

import logging
from typing import Any, Callable

import numpy as np

from drivers.kinematics import quat_gravity_yaw
from perception.height_scan import HeightScanGrid

log = logging.getLogger("guidewalk")


def extero_report(extero: Any, gt: Any, scene: Any) -> dict:
    """Odometry against ground truth and the height scan the policy would see against the scene."""
    out = {"health": extero.health()}
    if not extero.provides_pose or gt is None:
        return out
    odo, truth = extero.latest(), gt.latest()
    if odo is not None and truth is not None:
        out["odometry_error_m"] = round(float(np.linalg.norm(odo[1][:2] - truth[1][:2])), 4)
        yaw = quat_gravity_yaw(truth[2])[1]
        scan = extero.height_scan(odo[1], quat_gravity_yaw(odo[2])[1])  # in the odometry frame
        if scan is not None:
            grid = HeightScanGrid()
            true_h = grid.sample(scene.height_at, truth[1][None], np.array([yaw]))[0]
            enc_true = grid.encode(np.array([truth[1][2]]), true_h[None])[0]
            out["height_scan_rmse_m"] = round(float(np.sqrt(np.mean((scan[1] - enc_true) ** 2))) / grid.scale, 4)
            # the terrain prior's anchor for unseen cells assumes the nominal standing height
            ground = float(scene.height_at(truth[1][0], truth[1][1]))
            out["base_height_above_ground_m"] = round(float(truth[1][2]) - ground, 4)
    return out


def final_extero_report(extero: Any, gt: Any, scene: Callable[[], Any] | None) -> dict | None:
    """``extero_report`` (the scene built on demand; None: health alone, as on the robot), or the error
    it raised: scoring must not stop the shutdown."""
    if extero is None:
        return None
    try:
        if scene is None:
            return {"health": extero.health()}
        return extero_report(extero, gt, scene())
    except Exception as e:  # noqa: BLE001 - scoring must not stop the shutdown
        log.warning("exteroception report failed: %s", e)
        return {"error": str(e)}


def emulator_report(link: Any) -> dict | None:
    """The emulator's pacing at the end of a --sim run: a physics thread that fell behind wall time
    (overruns, resyncs that drop simulated time) is a HIL result's context, as the tick figures are."""
    if link is None:
        return None
    try:
        s = link.control("status")
    except Exception as e:  # an emulator that died must not cost the run folder
        return {"error": repr(e)}
    return {"sim_time_s": s.get("sim_time"), "rtf_last_s": s.get("rtf"),
            "max_lateness_ms": s.get("max_lateness_ms"), "counters": s.get("counters")}


def min_obstacle_distance(scene: Any, traj: np.ndarray) -> float | None:
    """The closest the base came to an obstacle (m), None in a scene without obstacles."""
    if not len(traj) or not scene.obstacles():
        return None
    return round(float(scene.distance_to_obstacles(traj[:, 1], traj[:, 2]).min()), 3)
