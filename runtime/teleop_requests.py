"""What the runtime does with a teleop request, and the status it answers with.

The teleop server (``runtime.teleop``) authenticates, bounds and queues requests; this decides: an
e-stop damps at once from the caller's thread, a latched DAMP refuses everything but ``reset``
(which itself waits for a still robot), a goal walks there through the run's one ``walk_to``, and a
``cancel`` halts the walk rather than standing at speed.
"""
from __future__ import annotations

from typing import Any, Callable

import numpy as np

from runtime.control import ControlLoop
from runtime.state_machine import LATCHED, NO_POLICY


class TeleopRequests:
    """The handler and status callbacks of one run's teleop server."""

    def __init__(self, loop: ControlLoop, halt_s: float,
                 walk_to: Callable[[float, float, float, float | None, str, str], float],
                 on_event: Callable[[str, dict], None], on_operator_damp: Callable[[], None]):
        self.loop, self.halt_s = loop, halt_s
        self.walk_to, self.on_event, self.on_operator_damp = walk_to, on_event, on_operator_damp

    def handle(self, req: Any) -> tuple[bool, str]:
        loop = self.loop
        self.on_event("teleop", {"op": req.op, "client": req.client, "seq": req.seq})
        if req.op == "estop":
            self.on_operator_damp()
            loop.estop()
            return True, "e-stop: damping"
        if req.op == "reset":
            refusal = loop.reset_refusal()
            if refusal is not None:
                return False, refusal
            loop.request("reset", f"reset from {req.client}")
            return True, "reset: PASSIVE at the next tick; 'stand' stands up"
        if req.op in ("goal", "walk", "stand") and loop.latched is not None:
            return False, LATCHED.format(loop.latched)
        if req.op == "goal":
            if loop.policy is None:
                return False, NO_POLICY
            self.walk_to(req.x, req.y, req.yaw, req.time_budget_s, f"teleop {req.client}",
                         f"teleop goal from {req.client}")
            return True, "goal set"
        if req.op == "cancel":
            return True, self.cancel(req.client)
        if req.op == "walk" and loop.policy is None:
            return False, NO_POLICY
        if req.op == "damp":
            self.on_operator_damp()
        loop.request(req.op, f"teleop {req.client}")
        return True, f"{req.op} queued for the next tick"

    def cancel(self, client: str) -> str:
        """A walk halts first (STAND at speed falls); a second cancel does not cut the halt short."""
        loop = self.loop
        halt_end = f"STAND once still (at most {self.halt_s:g} s)"
        if loop.halt(f"cancel from {client}"):
            return f"goal cancelled: halting, {halt_end}"
        if loop.halting:  # 'stand' cuts it short, on purpose
            return f"already halting: {halt_end}; 'stand' stands at once"
        loop.set_goal(None)
        loop.request("stand", f"cancel from {client}")
        return "goal cancelled"

    def status(self) -> dict:
        loop = self.loop
        st = loop.state
        late = loop.stats.lateness_ms(last=250)
        return {"state": st.mode, "reason": st.reason, "pose": list(st.pose), "goal_distance_m": st.goal_distance,
                "tick_p99_ms": float(np.percentile(late, 99)) if len(late) else None, "ticks": st.ticks,
                "overruns": loop.stats.overruns, "faults": st.faults[-5:], "fell": st.fell,
                "latched": loop.latched, "input_age_max_ms": loop.stats.recent_input_age_max_ms()}
