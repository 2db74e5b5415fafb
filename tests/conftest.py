"""Shared fixtures: real emulators on free loopback ports, real zenoh sessions."""
from __future__ import annotations

import argparse
import time
from dataclasses import dataclass
from typing import Callable, Iterator

import pytest

import sim_hw  # noqa: F401  (picks MuJoCo's offscreen GL backend before anything imports mujoco)

from drivers.zenoh_link import Keys, free_port, loopback_endpoint, open_session, request
from runtime.config import DESKTOP_RIG, DESKTOP_RIG_MOTOR_TIMEOUT_MS


@pytest.fixture(autouse=True)
def _frozen_heap() -> None:
    """Each test starts with pytest's heap so far frozen (``runtime.control.freeze_startup_heap``, as
    ``guidewalk-run`` does at startup): a full collection of a few 100 k objects holds the GIL for
    100-350 ms, which stalls a test's real-time threads (50 Hz loop, CAN cycle, emulated motors' timeout)."""
    from runtime.control import freeze_startup_heap

    freeze_startup_heap()


def _wait_for(pred: Callable[[], bool], timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not pred():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.005)


@pytest.fixture(scope="session")
def wait_for() -> Callable[[Callable[[], bool], float, str], None]:
    """``wait_for(predicate, timeout_s, what)``: poll until true, fail naming ``what``."""
    return _wait_for


@dataclass(frozen=True)
class SimRig:
    """The desktop rig's timing slack (``runtime.config.DESKTOP_RIG``, ``guidewalk-run --rig desktop``) for
    hardware-in-the-loop on this machine's two shared cores, where the emulator, the perception process,
    the runtime and pytest all compete."""

    motor_timeout_ms: float = DESKTOP_RIG_MOTOR_TIMEOUT_MS

    @property
    def config(self) -> dict:
        """The runtime config keys the rig changes (for in-process loops)."""
        return DESKTOP_RIG

    @property
    def runtime_args(self) -> list[str]:
        """``guidewalk-run --sim`` flags."""
        return ["--rig", "desktop"]


@pytest.fixture(scope="session")
def sim_rig() -> SimRig:
    return SimRig()


@pytest.fixture
def emulator_factory() -> Iterator[Callable]:
    """Start in-process ``HardwareEmulator``s on free ports; stopped at teardown."""
    from sim_hw.emulator import EmulatorConfig, HardwareEmulator

    started = []

    def make(**kw) -> HardwareEmulator:
        kw.setdefault("scene", "flat")
        kw.setdefault("endpoint", loopback_endpoint(free_port()))
        kw.setdefault("prefix", f"test{len(started)}")
        emu = HardwareEmulator(EmulatorConfig(**kw))
        emu.start()
        started.append(emu)
        return emu

    yield make
    for emu in started:
        emu.stop()


@pytest.fixture
def client_factory() -> Iterator[Callable]:
    """Zenoh client sessions connected to an endpoint, waiting until the peer answers pings."""
    sessions = []

    def make(endpoint: str, prefix: str):
        s = open_session(connect=[endpoint])
        sessions.append(s)
        keys = Keys(prefix)
        deadline = time.monotonic() + 10.0
        while True:
            try:
                request(s, keys.sim_control, {"op": "ping"}, timeout_s=1.0)
                break
            except TimeoutError:
                if time.monotonic() > deadline:
                    raise
        return s, keys

    yield make
    for s in sessions:
        s.close()


class Hil:
    """The runtime's control loop against a real emulator subprocess (zenoh, zenoh + socketcand CAN, or
    the emulated Leju hardware node on DDS)."""

    def __init__(self, prefix: str, bus: str = "zenoh", rig: SimRig = SimRig()):
        from drivers.zenoh_bus import ZenohGroundTruthPose, ZenohImu
        from runtime.config import config_from_dict
        from runtime.control import ControlLoop, freeze_startup_heap
        from runtime.sim_io import sim_joint_bus
        from runtime.sim_link import start_emulator

        self.cfg = config_from_dict(rig.config, "the HIL rig")
        self.dds_domain = None
        extra = ["--motor-timeout-ms", str(rig.motor_timeout_ms)] + (["--can-port", "0"] if bus == "can" else [])
        if bus == "leju":
            from drivers.leju.domain import free_domain_id

            self.dds_domain = free_domain_id()
            extra += ["--leju-dds", "--dds-domain", str(self.dds_domain)]
        self.link = start_emulator("flat", 0, 2.0, prefix, extra_args=extra)
        keys = self.link.keys
        self.imu = None
        # the bus exactly as ``guidewalk-run --sim --bus ...`` opens it
        self.bus, self.imu = sim_joint_bus(argparse.Namespace(bus=bus), self.cfg, self.link,
                                           self.dds_domain, lambda kind, data: None)
        if bus == "can":
            self.can = self.bus.buses[-1]
        self.imu = self.imu or ZenohImu(self.link.session, keys)
        self.gt = ZenohGroundTruthPose(self.link.session, keys)
        freeze_startup_heap()  # as guidewalk-run does: pytest's own heap must not stall the loop and CAN threads
        for p in (self.bus, self.imu, self.gt):
            p.start()
        if bus == "leju":
            assert self.bus.wait_ready(20) is None, self.bus.ready_refusal()
        self.events: list[tuple[str, dict]] = []
        self.loop = ControlLoop(self.cfg, self.bus, self.imu, pose=self.gt,
                                on_event=lambda k, d: self.events.append((k, d)))
        _wait_for(lambda: self.bus.latest() is not None and self.imu.latest() is not None, 10, "first sensor data")
        self.loop.start()

    def stand(self) -> None:
        from runtime.state_machine import Mode

        self.loop.request("stand")
        _wait_for(lambda: self.loop.state.mode in (Mode.STAND.value, Mode.DAMP.value), 20, "STAND")
        assert self.loop.state.mode == Mode.STAND.value, f"damped on the way to STAND: {self.loop.state.faults}"
        self.link.control("release_harness")

    def close(self) -> None:
        self.loop.stop()
        for p in (self.bus, self.imu, self.gt):
            p.stop()
        self.link.close()


@pytest.fixture
def hil_factory() -> Iterator[Callable[..., Hil]]:
    made: list[Hil] = []

    def make(prefix: str, bus: str = "zenoh") -> Hil:
        made.append(Hil(prefix, bus))
        return made[-1]

    yield make
    for h in made:
        h.close()


@pytest.fixture(scope="module")
def hil() -> Iterator[Hil]:
    """One zenoh HIL rig shared by a test module (boot, stand, e-stop in sequence)."""
    h = Hil(f"hil{time.monotonic_ns() % 100000}")
    yield h
    h.close()
