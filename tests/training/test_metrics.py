"""The paper's evaluation metrics on hand-made trajectories with known answers."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from training.cli import main
from training.evaluate import table
from training.metrics import (EpisodeRecord, mean_joint_acceleration, navigation_metrics, outcomes,
                              terrain_success_rate, trajectory_smoothness)

DT = 0.1


def straight_walk(steps: int, speed: float = 0.5, goal_x: float = 5.0, limit_s: float = 20.0,
                  fall_at: int | None = None, collide_at: int | None = None, obstacle_gap: float = 0.8) -> EpisodeRecord:
    x = speed * DT * np.arange(1, steps + 1)
    xy = np.stack([x, np.zeros(steps)], 1)
    fallen, collided = np.zeros(steps, bool), np.zeros(steps, bool)
    if fall_at is not None:
        fallen[fall_at] = True
    if collide_at is not None:
        collided[collide_at] = True
    return EpisodeRecord(xy, np.abs(goal_x - x), np.full(steps, obstacle_gap), fallen, collided, DT, limit_s)


def test_arrival_time_success_rate_and_proximity():
    ok = straight_walk(120)  # first closer than 1 m at x = 4.05 m, after step 81 -> 8.1 s
    late = straight_walk(120, speed=0.2, limit_s=10.0)  # 2 m after 10 s: never within 1 m in time
    crashed = straight_walk(120, collide_at=30, obstacle_gap=0.1)  # collides before arriving
    m = navigation_metrics([ok, late, crashed])
    assert m["NSR"] == 100.0 / 3
    assert math.isclose(m["T"], 8.1)
    assert math.isclose(m["PO"], (0.8 + 0.8 + 0.1) / 3)
    assert math.isnan(navigation_metrics([late])["T"])


def test_collision_after_arrival_still_counts_as_success():
    assert navigation_metrics([straight_walk(120, collide_at=100)])["NSR"] == 100.0


def test_terrain_success_rate_counts_falls_and_time_limits():
    eps = [straight_walk(120), straight_walk(120, fall_at=40), straight_walk(120, fall_at=110),
           straight_walk(120, speed=0.2, limit_s=10.0)]
    assert terrain_success_rate(eps) == 50.0  # fall after arrival still traversed; the slow one is late


def test_outcomes_name_what_happened_first():
    eps = [straight_walk(120), straight_walk(120, fall_at=40), straight_walk(120, collide_at=20),
           straight_walk(120, speed=0.2, limit_s=10.0)]
    o = outcomes(eps)
    assert (o["arrived"], o["fell"], o["collided"], o["timed_out"]) == (25.0, 25.0, 25.0, 25.0)
    # best progress toward x = 5: on it at step 100, 2.05 m at the fall, 1.05 m at the collision, 2 m of 4.98 late
    expected = [1.0, 1 - 2.95 / 4.95, 1 - 3.95 / 4.95, 1 - 3.0 / 4.98]
    assert math.isclose(o["progress"], 100 * np.mean(expected), rel_tol=1e-9)


def test_smoothness_formula():
    assert trajectory_smoothness(np.stack([np.arange(10.0), np.zeros(10)], 1)) == 0.0
    # heading alternates +-45 deg: every turn is 90 deg
    zig = np.array([[i, i % 2] for i in range(6)], dtype=float)
    assert math.isclose(trajectory_smoothness(zig), math.pi / 2)
    # one 90 deg corner among n = 5 points: sqrt(pi^2/4 / 3)
    corner = np.array([[0, 0], [1, 0], [2, 0], [2, 1], [2, 2]], dtype=float)
    assert math.isclose(trajectory_smoothness(corner), math.sqrt((math.pi / 2) ** 2 / 3))
    # headings across +-pi wrap: a tiny wiggle around the -x direction is smooth
    back = np.array([[0, 0], [-1, 0.01], [-2, 0.0], [-3, 0.01]])
    assert trajectory_smoothness(back) < 0.05


def test_joint_acceleration_is_mean_absolute():
    assert mean_joint_acceleration(np.array([[1.0, -3.0], [0.0, 4.0]])) == 2.0


def test_table_has_the_paper_layout():
    md = table([{"name": "ours", "T": 12.0, "NSR": 50.0, "PO": 0.5, "flat": 90.0}])
    lines = md.splitlines()
    assert lines[0].startswith("| Method | T (s) | NSR (%) | PO (m) | flat TSR (%)")
    assert lines[2] == "| ours | 12.00 | 50.0 | 0.50 | 90.0 | -- | -- | -- | -- | -- |"
    assert lines[3].startswith("| GuideWalk (paper) | 15.51 | 99.0 | 0.65 | 100.0")


def test_table_command_writes_the_rows_in_order_and_refuses_an_unfinished_eval(tmp_path, capsys):
    def result(nsr: float) -> dict:
        return {"name": "ours", "level": 1, "envs": 256, "T": 8.0, "NSR": nsr, "PO": 0.6,
                "flat": 100.0, "stairs_up": 90.0, "stairs_down": 80.0, "slope_up": 70.0, "slope_down": 60.0, "beam": 50.0}

    a, b = tmp_path / "a.json", tmp_path / "b.json"
    a.write_text(json.dumps(result(82.0)))
    b.write_text(json.dumps(result(75.5)))
    out = tmp_path / "t" / "table.md"
    assert main(["table", "--row", "w/o Stage 2", str(a), "--row", "ours", str(b), "--out", str(out)]) == 0
    rows = [line for line in out.read_text().splitlines() if line.startswith("| ") and "Method" not in line]
    assert rows[0] == "| w/o Stage 2 | 8.00 | 82.0 | 0.60 | 100.0 | 90.0 | 80.0 | 70.0 | 60.0 | 50.0 |"
    assert rows[1].startswith("| ours | 8.00 | 75.5 |") and rows[2].startswith("| GuideWalk (paper) |")
    assert [r["name"] for r in json.loads(out.with_suffix(".json").read_text())] == ["w/o Stage 2", "ours"]
    b.write_text(json.dumps(result(0.0) | {"T": float("nan"), "PO": float("nan")}))  # no arrival: NaN, as older evals wrote
    assert main(["table", "--row", "none arrived", str(b), "--out", str(out)]) == 0
    assert "| none arrived | -- | 0.0 | -- | 100.0 |" in out.read_text()
    strict = json.loads(out.with_suffix(".json").read_text(), parse_constant=lambda t: pytest.fail(f"{t}: not JSON"))
    assert strict[0]["T"] is None and strict[0]["NSR"] == 0.0
    capsys.readouterr()
    unfinished = {k: v for k, v in result(80.0).items() if k != "beam"}
    b.write_text(json.dumps(unfinished))
    with pytest.raises(SystemExit):
        main(["table", "--row", "ours", str(b), "--out", str(out)])
    assert "no beam: not a finished guidewalk-train eval" in capsys.readouterr().err
    b.write_text('{"NSR": 8')  # truncated
    with pytest.raises(SystemExit):
        main(["table", "--row", "ours", str(b), "--out", str(out)])
    assert "not a readable eval.json" in capsys.readouterr().err
