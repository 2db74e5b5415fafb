"""Zenoh sessions and key expressions shared by the emulator, the runtime and teleop.

Deterministic by construction: multicast scouting is always off and peers meet on explicit TCP
endpoints. One process listens (the emulator, or the runtime for teleop), the others connect.
Defaults are loopback (``tcp/127.0.0.1:PORT``); a robot config may name another interface.
"""
from __future__ import annotations

import json
import re
import socket
import time
from dataclasses import dataclass

import zenoh

DEFAULT_SIM_PORT = 7450  # emulator's endpoint
DEFAULT_TELEOP_PORT = 7451  # runtime's teleop endpoint
_ENDPOINT = re.compile(r"^tcp/(?P<host>[0-9.]+|\[[0-9a-fA-F:]+\]|localhost):(?P<port>\d{1,5})$")


def loopback_endpoint(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


def free_port() -> int:
    """A free TCP port on 127.0.0.1 (for tests and ad-hoc runs)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def validate_endpoint(endpoint: str) -> str:
    m = _ENDPOINT.match(endpoint)
    if not m or not (0 < int(m["port"]) < 65536):
        raise ValueError(f"zenoh endpoint {endpoint!r} must look like tcp/127.0.0.1:7450")
    return endpoint


def make_config(listen: list[str] | None = None, connect: list[str] | None = None) -> zenoh.Config:
    """A peer config with multicast scouting disabled and explicit endpoints only."""
    cfg = zenoh.Config()
    cfg.insert_json5("mode", '"peer"')
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("listen/endpoints", json.dumps([validate_endpoint(e) for e in (listen or [])]))
    cfg.insert_json5("connect/endpoints", json.dumps([validate_endpoint(e) for e in (connect or [])]))
    if connect:
        # keep retrying a peer that is not up yet (the emulator may still be starting)
        cfg.insert_json5("connect/timeout_ms", "-1")
        cfg.insert_json5("connect/exit_on_failure", "false")
    return cfg


def open_session(listen: list[str] | None = None, connect: list[str] | None = None) -> zenoh.Session:
    return zenoh.open(make_config(listen, connect))


@dataclass(frozen=True)
class Keys:
    """Key expressions under one namespace (one robot or one emulator instance)."""

    prefix: str = "guidewalk"

    @property
    def joint_cmd(self) -> str:
        return f"{self.prefix}/joint/cmd"

    @property
    def joint_state(self) -> str:
        return f"{self.prefix}/joint/state"

    @property
    def imu(self) -> str:
        return f"{self.prefix}/imu"

    @property
    def ground_truth(self) -> str:
        return f"{self.prefix}/sim/ground_truth"

    @property
    def sim_control(self) -> str:
        return f"{self.prefix}/sim/control"

    @property
    def depth(self) -> str:
        return f"{self.prefix}/camera/depth"

    @property
    def odometry_pose(self) -> str:
        return f"{self.prefix}/perception/pose"

    @property
    def height_scan(self) -> str:
        return f"{self.prefix}/perception/height_scan"

    @property
    def perception_status(self) -> str:
        return f"{self.prefix}/perception/status"

    @property
    def teleop(self) -> str:
        return f"{self.prefix}/teleop/request"

    @property
    def status(self) -> str:
        return f"{self.prefix}/status"


def realtime_publisher(session: zenoh.Session, key: str) -> zenoh.Publisher:
    """Publisher for control-path traffic: no batching, highest priority, drop rather than block."""
    return session.declare_publisher(key, express=True, priority=zenoh.Priority.REAL_TIME,
                                     congestion_control=zenoh.CongestionControl.DROP)


def wait_for_queryable(session: zenoh.Session, key: str, timeout_s: float) -> bool:
    """True once this session knows a queryable on ``key`` (nothing is sent), False after ``timeout_s``.

    A fresh session's first query can leave before the peer's queryable declaration has arrived and
    then has no route: it times out although the server is up (seen on a loaded CI box)."""
    querier = session.declare_querier(key)
    try:
        deadline = time.monotonic() + timeout_s
        while not querier.matching_status.matching:
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.002)
        return True
    finally:
        querier.undeclare()


def request_raw(session: zenoh.Session, key: str, payload: bytes, reply_type, timeout_s: float = 5.0) -> dict:
    """Send one already-encoded request to a queryable (once, after the route to it is known) and decode
    the first good reply's JSON body.

    Raises TimeoutError when nobody answers within ``timeout_s``, ``WireError`` on a malformed reply.
    """
    from drivers import wire

    t0 = time.monotonic()
    if not wait_for_queryable(session, key, timeout_s):
        raise TimeoutError(f"no queryable on {key} within {timeout_s:g} s")
    remaining = max(timeout_s - (time.monotonic() - t0), 0.05)
    for reply in session.get(key, payload=payload, timeout=remaining):
        if reply.ok is None:
            continue
        _, msg = wire.decode(reply.ok.payload.to_bytes(), reply_type)
        return msg.body
    raise TimeoutError(f"no reply on {key} within {timeout_s:g} s")


def request(session: zenoh.Session, key: str, body: dict, timeout_s: float = 5.0, kind: str = "CONTROL") -> dict:
    """One JSON request/reply (``kind`` CONTROL for the emulator, TELEOP for the runtime)."""
    from drivers import wire

    data = wire.encode(wire.JsonMsg(wire.MsgType[f"{kind}_REQ"], body), 0)
    return request_raw(session, key, data, wire.MsgType[f"{kind}_REP"], timeout_s)
