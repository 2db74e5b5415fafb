"""The dead-man guard's decisions on a stepped clock, over real DDS on loopback (in this process): waits
for the runtime, trips after the bound, damps and nothing else, yields only to a healthy runtime."""
from __future__ import annotations

import time

import numpy as np

from drivers.joint_bus import JointCommand
from drivers.leju import messages as m
from drivers.leju.bus import CommandPublisher, LejuBusConfig, LejuEndpoints
from drivers.leju.domain import DdsConfig, free_domain_id
from drivers.robot import ROBOT
from runtime.config import GuardConfig
from runtime.guard import DeadManGuard

MS = 1_000_000


def _runtime_side(dds: DdsConfig):
    e = LejuEndpoints(dds)
    return e, CommandPublisher(e), e.writer(m.TOPIC_HEARTBEAT, m.Heartbeat, reliable=False), \
        e.reader(m.TOPIC_JOINT_CMD, m.JointCmd)


def _beat(writer, healthy: bool = True) -> None:
    sec, nsec = m.header_now()
    writer.write(m.Heartbeat(sec, nsec, 1, "STAND", healthy))


def test_guard_trips_after_the_bound_damps_only_and_yields_to_a_healthy_runtime():
    dds = DdsConfig(free_domain_id())
    guard = DeadManGuard(GuardConfig(bound_ms=50.0, rearm_s=0.2), LejuBusConfig(dds), ROBOT.kd * 1.5)
    _, commands, beats, seen = _runtime_side(dds)
    stiff = JointCommand(ROBOT.default_q.copy(), np.zeros(28), ROBOT.hold_kp, ROBOT.hold_kd, np.zeros(28))

    def alive(now: int, healthy: bool = True) -> str:
        commands.publish(stiff)
        _beat(beats, healthy)
        time.sleep(0.02)  # delivered on loopback
        return guard.step(now)

    t = 10_000 * MS
    assert guard.step(t) == "waiting" and guard.step(t + 500 * MS) == "waiting"  # no runtime yet: hands off
    assert alive(t + 600 * MS) == "watching"
    seen.take(N=64)
    assert guard.step(t + 640 * MS) == "watching"  # 40 ms of silence: within the bound
    assert guard.step(t + 651 * MS) == "damping" and guard.stats.trips == 1
    assert "commands and heartbeat silent for more than 50 ms" in guard.stats.last_trip_reason
    time.sleep(0.05)
    damping = [s for s in seen.take(N=64) if hasattr(s, "kp")]
    assert damping, "no damping command published"
    for s in damping:  # kp 0 on every joint, the runtime's DAMP kd (here 1.5 x), nothing else
        assert s.kp == [0.0] * 28 and s.q == [0.0] * 28 and s.tau == [0.0] * 28 and s.modes == [m.Mode.CSP] * 28
        np.testing.assert_allclose(s.kd, ROBOT.kd * 1.5)
    # a runtime that is back but unhealthy (damping for a fault) does not get the robot back
    for k in range(12):
        assert alive(t + (700 + 20 * k) * MS, healthy=False) == "damping"
    # a healthy one does, after the re-arm window (0.2 s) without a silent gap
    states = [alive(t + (1000 + 20 * k) * MS) for k in range(12)]
    assert states[:10] == ["damping"] * 10 and states[-1] == "watching", states
    assert guard.stats.rearms == 1
