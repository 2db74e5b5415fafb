"""``--bus can``: the robot's topology through the emulator's socketcand motors (python-can's own client)."""
from __future__ import annotations

import time

import pytest

from drivers.joint_bus import CompositeJointBus
from drivers.robot import ROBOT
from drivers.zenoh_bus import ZenohJointBus
from runtime.state_machine import Mode


@pytest.fixture
def hil(hil_factory):
    h = hil_factory(f"can{time.monotonic_ns() % 100000}", bus="can")
    h.stand()
    return h


def test_buses_split_the_joints_as_the_bus_map_says():
    assert sorted(ROBOT.joints_on("can")) == [13, 14, 15, 16, 17, 18, 20, 21, 22, 23, 24, 25, 26, 27]
    with pytest.raises(ValueError, match="same joint"):
        CompositeJointBus([ZenohJointBus(None, None, joint_indices=[0, 1]), ZenohJointBus(None, None, joint_indices=[1])])


def test_stand_ten_seconds_through_can(hil):
    t0 = time.monotonic()
    while time.monotonic() - t0 < 10.0:
        assert hil.loop.state.mode == Mode.STAND.value, hil.loop.state.faults
        time.sleep(0.1)
    assert hil.link.control("status")["fallen"] is False
    counters = hil.can.health().counters
    assert counters["received"] > 10 * hil.cfg.can_rate_hz * 14 * 0.5  # at least half the replies, on a loaded box


def test_injected_motor_error_is_reported_and_the_runtime_damps(hil, wait_for):
    hil.link.control("can_error", motor_id=0x03, code=0x0A, persistent=True)  # left elbow: winding over-temperature
    wait_for(lambda: hil.loop.state.mode == Mode.DAMP.value, 2, "DAMP after a motor error")
    assert any("joint bus" in f for f in hil.loop.state.faults)
    assert ROBOT.joint_names.index("zarm_l4_joint") in hil.can.health().faulted_joints


def test_silent_bus_is_detected_within_the_max_age(hil, wait_for):
    hil.link.control("can_bus_off", on=True)
    t0 = time.monotonic()
    wait_for(lambda: hil.loop.state.mode == Mode.DAMP.value, 2, "DAMP after the bus went silent")
    max_age = hil.cfg.watchdogs.joint_state.max_age_ms / 1e3
    assert time.monotonic() - t0 < max_age + 3 / hil.cfg.can_rate_hz + 0.1
    st = hil.bus.latest()
    assert st.source.startswith("CAN "), st.source  # the composite view's oldest part: the silent bus
    stale = [f for f in hil.loop.state.faults if f.startswith("stale input")]
    assert all("joint_state" in f and "(CAN " in f for f in stale), stale  # the fault names it too
