"""Shared fixtures: real emulators on free loopback ports, real zenoh sessions."""
from __future__ import annotations

import time
from typing import Callable, Iterator

import pytest

from drivers.zenoh_link import Keys, free_port, loopback_endpoint, open_session, request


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
