"""How a walk ends (runtime.goals): at the goal, at a spent budget or on a cancel the goal moves to where
the robot is, and STAND comes once it stands still or the halt's time is up; a new goal from the slow
side always wins over the control thread's own change."""
from __future__ import annotations

import pytest

from runtime.config import RuntimeConfig
from runtime.goals import Goal, GoalKeeper


def keeper(**cfg) -> GoalKeeper:
    c = RuntimeConfig()
    for k, v in cfg.items():
        setattr(c, k, v)
    return GoalKeeper(c)


def kinds(step) -> list[str]:
    return [k for k, _ in step.events]


def test_reaching_the_goal_halts_there_then_stands_once_still():
    g = keeper()
    g.set(Goal(5.0, 0.0, 0.0, budget_s=20.0, t_set=0.0))
    walk = g.step(1.0, 0.0, 0.0, 0.0, halt_budget_s=4.0)
    assert walk.goal is not None and walk.stand is None and walk.time_left == pytest.approx(19.0)
    assert walk.distance == pytest.approx(5.0) and walk.events == []
    at = g.step(10.0, 5.0 - 0.5 * g.cfg.goal_tolerance_m, 0.0, 0.1, halt_budget_s=4.0)
    assert kinds(at) == ["goal_reached", "halting"] and at.reached_after_s == pytest.approx(10.0)
    assert at.goal.halt == "goal reached" and (at.goal.x, at.goal.yaw) == (pytest.approx(5.0 - 0.5 * g.cfg.goal_tolerance_m), 0.1)
    assert at.time_left == pytest.approx(4.0) and g.halting
    t, step = 10.0, at
    while step.goal is not None:  # standing still at the halt's goal: STAND after one halt window
        t += 0.02
        step = g.step(t, at.goal.x, 0.0, 0.1, halt_budget_s=4.0)
    assert step.stand == "goal reached" and kinds(step) == ["halted"]
    assert step.events[0][1]["speed_m_s"] == pytest.approx(0.0)
    assert t - 10.0 == pytest.approx(g.cfg.halt_window_s, abs=0.03)
    assert g.goal is None and not g.halting
    assert g.step(t + 0.02, 0.0, 0.0, 0.0, 4.0).stand == "no goal"


def test_a_robot_that_keeps_moving_stands_when_the_halt_time_is_up():
    g = keeper()
    g.set(Goal(5.0, 0.0, 0.0, budget_s=1.0, t_set=0.0))
    spent = g.step(1.0 + g.cfg.budget_grace_s + 0.1, 1.0, 0.0, 0.0, halt_budget_s=4.0)
    assert kinds(spent) == ["goal_timeout", "halting"] and spent.reached_after_s is None
    t0, t, step = spent.goal.t_set, spent.goal.t_set, spent
    while step.goal is not None:
        t += 0.02
        step = g.step(t, 1.0 + (t - t0), 0.0, 0.0, 4.0)  # walking on at 1 m/s: never still
    assert step.stand == "time budget exhausted" and t - t0 == pytest.approx(g.cfg.halt_s, abs=0.03)


def test_cancel_halts_once_and_a_new_goal_replaces_a_halt():
    g = keeper()
    assert not g.halt("cancel") and not g.halting  # nothing walked: nothing to halt
    g.set(Goal(5.0, 0.0, 0.0, budget_s=20.0, t_set=0.0))
    assert g.halt("cancel from alice") and g.halting and not g.halt("again")
    step = g.step(1.0, 1.0, 0.0, 0.0, 4.0)
    assert kinds(step) == ["halting"] and step.goal.halt == "cancel from alice"
    g.set(Goal(3.0, 3.0, 0.0, budget_s=10.0, t_set=1.0))  # the operator's new goal during the halt
    step = g.step(1.02, 1.0, 0.0, 0.0, 4.0)
    assert step.goal.halt is None and (step.goal.x, step.goal.y) == (3.0, 3.0) and not g.halting


def test_the_control_threads_change_never_overwrites_a_goal_set_meanwhile():
    g = keeper()
    old = Goal(5.0, 0.0, 0.0, 20.0, 0.0)
    g.set(old)
    new = Goal(1.0, 1.0, 0.0, 20.0, 0.5)
    g.set(new)
    assert not g._replace(old, None) and g.goal is new


def test_a_zero_halt_time_stands_on_the_tick_the_goal_is_reached():
    g = keeper(halt_s=0.0)
    g.set(Goal(1.0, 0.0, 0.0, 20.0, 0.0))
    step = g.step(2.0, 1.0, 0.0, 0.0, 4.0)
    assert kinds(step) == ["goal_reached", "halting", "halted"] and step.stand == "goal reached"
    assert step.events[-1][1]["speed_m_s"] is None  # not measured over a whole window: unknown
