"""The goal being walked and how a walk ends, shared by the slow side (set, halt) and the control thread.

A walk ends in a *halt*, never in STAND at speed: reaching the goal, a spent time budget (plus grace)
or an operator's cancel moves the goal to where the robot is, and the policy stops it there; the
loop STANDs once the robot stands still over ``halt_window_s`` or ``halt_s`` after the halt began.
Switching to the PD hold mid-stride can topple the robot (seen at a goal on flat ground).
"""
from __future__ import annotations

import threading
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from runtime.config import RuntimeConfig


@dataclass
class Goal:
    x: float
    y: float
    yaw: float
    budget_s: float
    t_set: float  # the runtime clock's seconds
    halt: str | None = None  # why the goal is where the robot was: a halt (``GoalKeeper.halt``)


@dataclass
class GoalStep:
    """What this tick does with the goal: walk to ``goal`` with ``time_left``, or STAND for ``stand``."""

    goal: Goal | None
    stand: str | None = None
    time_left: float = 0.0
    distance: float | None = None  # to the goal walked this tick (a halt's goal: where the robot stopped)
    reached_after_s: float | None = None  # set on the tick the goal was reached
    events: list[tuple[str, dict]] = field(default_factory=list)


class GoalKeeper:
    """The one goal and its halt. ``set``/``halt`` from any thread; ``step`` from the control thread only."""

    def __init__(self, cfg: RuntimeConfig):
        self.cfg = cfg
        self._lock = threading.Lock()
        self._goal: Goal | None = None
        self._halt_reason: str | None = None  # a halt asked for, for the control thread to place
        self._track: deque[tuple[float, float, float, float]] = deque()  # (t, x, y, yaw) while halting

    @property
    def goal(self) -> Goal | None:
        return self._goal

    def set(self, goal: Goal | None) -> None:
        with self._lock:
            self._goal, self._halt_reason = goal, None

    def halt(self, reason: str) -> bool:
        """Ask the walk to halt; False, and nothing changes, when no goal is walked or it already halts."""
        with self._lock:
            if self._goal is None or self._goal.halt is not None or self._halt_reason is not None:
                return False
            self._halt_reason = reason
            return True

    @property
    def halting(self) -> bool:
        """A halt is asked for or under way (the loop STANDs when it ends)."""
        with self._lock:
            return self._halt_reason is not None or (self._goal is not None and self._goal.halt is not None)

    def _replace(self, old: Goal, new: Goal | None) -> bool:
        """The control thread's own goal change, unless the slow side set another goal meanwhile."""
        with self._lock:
            if self._goal is not old:
                return False
            self._goal, self._halt_reason = new, None
            return True

    def _motion(self, t: float) -> tuple[float, float]:
        """Mean ground speed and yaw rate over the last ``halt_window_s`` of a halt (inf until then)."""
        track = self._track
        while len(track) > 1 and track[1][0] <= t - self.cfg.halt_window_s:
            track.popleft()
        t0, x0, y0, yaw0 = track[0]
        if t - t0 < self.cfg.halt_window_s - 1e-6:
            return float("inf"), float("inf")
        _, x, y, yaw = track[-1]
        turned = abs((yaw - yaw0 + np.pi) % (2 * np.pi) - np.pi)
        return float(np.hypot(x - x0, y - y0) / (t - t0)), float(turned / (t - t0))

    def step(self, t: float, x: float, y: float, yaw: float, halt_budget_s: float) -> GoalStep:
        """This tick's goal for a robot at (x, y, yaw). ``halt_budget_s``: the time left a halt's goal
        shows the policy (the budget a goal this near gets, as at any new goal)."""
        with self._lock:
            goal, halt = self._goal, self._halt_reason
        if goal is None:
            return GoalStep(None, "no goal")
        dist = float(np.hypot(goal.x - x, goal.y - y))
        cfg = self.cfg
        if goal.halt is not None:
            self._track.append((t, x, y, yaw))
            speed, turn = self._motion(t)
            still = speed < cfg.halt_speed_m_s and turn < cfg.halt_turn_rad_s
            if (t - goal.t_set >= cfg.halt_s or still) and self._replace(goal, None):
                measured = np.isfinite(speed)  # not yet over a whole window (halt_s 0): unknown, not infinite
                done = {"reason": goal.halt, "goal_distance": dist, "time_s": t - goal.t_set,
                        "speed_m_s": speed if measured else None, "turn_rad_s": turn if measured else None}
                return GoalStep(None, goal.halt, distance=dist, events=[("halted", done)])
            return GoalStep(goal, time_left=goal.budget_s - (t - goal.t_set), distance=dist)
        time_left = goal.budget_s - (t - goal.t_set)
        if not (dist < cfg.goal_tolerance_m or halt is not None or time_left < -cfg.budget_grace_s):
            return GoalStep(goal, time_left=time_left, distance=dist)
        events: list[tuple[str, dict]] = []
        reached = None
        if dist < cfg.goal_tolerance_m and halt is None:
            halt, reached = "goal reached", t - goal.t_set
            events.append(("goal_reached", {"distance": dist, "time_s": reached}))
        elif halt is None:
            halt = "time budget exhausted"
            events.append(("goal_timeout", {"distance": dist, "budget_s": goal.budget_s}))
        if self._replace(goal, Goal(x, y, yaw, halt_budget_s, t, halt)):
            self._track.clear()
            events.append(("halting", {"reason": halt, "goal_distance": dist, "halt_s": cfg.halt_s}))
        # this tick walks towards the halt's goal (or the slow side's new one): the next decides afresh
        then = self.step(t, x, y, yaw, halt_budget_s)
        then.events[:0] = events
        if then.reached_after_s is None:  # the slow side's new goal may have been reached on this tick too
            then.reached_after_s = reached
        return then
