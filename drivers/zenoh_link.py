"""Zenoh sessions and key expressions shared by the emulator, the runtime and teleop.

Deterministic by construction: multicast scouting is always off and peers meet on explicit
endpoints. One process listens (the emulator, or the runtime for teleop), the others connect.
Defaults are loopback (``tcp/127.0.0.1:PORT``). Off loopback only zenoh's TLS transport with mutual
authentication is allowed (``tls/HOST:PORT`` with ``TlsFiles``): a plaintext endpoint that is not
loopback is refused before anything opens.
"""
from __future__ import annotations

import ipaddress
import json
import os
import re
import socket
import stat
import time
from dataclasses import dataclass
from pathlib import Path

import zenoh

DEFAULT_SIM_PORT = 7450  # emulator's endpoint
DEFAULT_TELEOP_PORT = 7451  # runtime's teleop endpoint
_ENDPOINT = re.compile(r"^(?P<proto>tcp|tls)/(?P<host>[0-9.]+|\[[0-9a-fA-F:]+\]|[A-Za-z0-9.-]{1,253}):(?P<port>\d{1,5})$")


@dataclass(frozen=True)
class TlsFiles:
    """One zenoh peer's mutual-TLS identity: the CA that signs every peer, its own key and certificate
    (``guidewalk-credentials`` makes them). The key must be readable by its owner only."""

    ca: Path
    key: Path
    cert: Path

    def validate(self) -> "TlsFiles":
        for name in ("ca", "key", "cert"):
            path = Path(getattr(self, name))
            if not path.is_file():
                raise ValueError(f"TLS {name} file {path} does not exist")
        mode = os.stat(self.key).st_mode
        if mode & (stat.S_IRWXG | stat.S_IRWXO):
            raise ValueError(f"TLS key {self.key} is readable by others (mode {stat.filemode(mode)}): chmod 600 it")
        return self

    def zenoh_json(self) -> dict:
        key, cert = str(self.key), str(self.cert)
        return {"root_ca_certificate": str(self.ca), "enable_mtls": True, "verify_name_on_connect": True,
                "listen_private_key": key, "listen_certificate": cert,
                "connect_private_key": key, "connect_certificate": cert}


def tls_files(ca: str | Path | None, key: str | Path | None, cert: str | Path | None) -> TlsFiles | None:
    """``TlsFiles`` from three optional paths (all three or none: ValueError otherwise)."""
    given = [v is not None and str(v) != "" for v in (ca, key, cert)]
    if not any(given):
        return None
    if not all(given):
        raise ValueError("the TLS CA, key and certificate go together (all three or none)")
    return TlsFiles(Path(ca), Path(key), Path(cert))


def is_loopback_host(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def loopback_endpoint(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


def free_port() -> int:
    """A free TCP port on 127.0.0.1 (for tests and ad-hoc runs)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def validate_endpoint(endpoint: str, tls: TlsFiles | None = None) -> str:
    """``endpoint`` if it is one this project may use: ``tcp/`` on loopback only, ``tls/`` anywhere but
    only with TLS files given. Raises ValueError saying which rule it breaks."""
    m = _ENDPOINT.match(endpoint) if isinstance(endpoint, str) else None
    if not m or not (0 < int(m["port"]) < 65536):
        raise ValueError(f"zenoh endpoint {endpoint!r} must look like tcp/127.0.0.1:7450 or tls/HOST:7450")
    if m["proto"] == "tcp" and not is_loopback_host(m["host"]):
        raise ValueError(f"zenoh endpoint {endpoint!r}: plaintext tcp is for loopback only; off loopback use "
                         "tls/HOST:PORT with mutual TLS (a CA, a key and a certificate: guidewalk-credentials)")
    if m["proto"] == "tls" and tls is None:
        raise ValueError(f"zenoh endpoint {endpoint!r} is TLS: give the CA, key and certificate for it")
    return endpoint


def make_config(listen: list[str] | None = None, connect: list[str] | None = None, tls: TlsFiles | None = None,
                acl: dict | None = None, max_message_size: int | None = None) -> zenoh.Config:
    """A peer config with multicast scouting disabled and explicit endpoints only; with ``tls`` its
    mutual-TLS identity, with ``acl`` zenoh's access control, with ``max_message_size`` a cap on any
    message this session accepts (zenoh drops a larger one before it costs this process anything)."""
    if tls is not None:
        tls.validate()
    cfg = zenoh.Config()
    cfg.insert_json5("mode", '"peer"')
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("listen/endpoints", json.dumps([validate_endpoint(e, tls) for e in (listen or [])]))
    cfg.insert_json5("connect/endpoints", json.dumps([validate_endpoint(e, tls) for e in (connect or [])]))
    if tls is not None:
        cfg.insert_json5("transport/link/tls", json.dumps(tls.zenoh_json()))
    if acl is not None:
        cfg.insert_json5("access_control", json.dumps(acl))
    if max_message_size is not None:
        cfg.insert_json5("transport/link/rx/max_message_size", str(int(max_message_size)))
    if connect:
        # keep retrying a peer that is not up yet (the emulator may still be starting)
        cfg.insert_json5("connect/timeout_ms", "-1")
        cfg.insert_json5("connect/exit_on_failure", "false")
    return cfg


def open_session(listen: list[str] | None = None, connect: list[str] | None = None, tls: TlsFiles | None = None,
                 acl: dict | None = None, max_message_size: int | None = None) -> zenoh.Session:
    return zenoh.open(make_config(listen, connect, tls, acl, max_message_size))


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
