"""The project's CycloneDDS configuration: one interface, multicast off, explicit unicast peers.

Leju's shipped ``cyclonedds.xml`` binds to ``lo`` with multicast allowed and no peers (leju_sdk.md §3).
Ours never multicasts: a participant announces itself to the peers listed here (the robot's own
loopback by default), and the vendor node answers by unicast, so the two meet on ``lo`` without any
traffic leaving the machine. Tests and ``--sim`` use loopback only (``DdsConfig.validate(loopback_only=True)``).
Leju's shared-memory transport (iceoryx) is not used: CycloneDDS falls back to UDP on loopback for a
participant that has none, at ~0.1 ms per sample.
"""
from __future__ import annotations

import ipaddress
import re
import socket
import threading
from dataclasses import dataclass, field

from cyclonedds.domain import Domain, DomainParticipant

MAX_DOMAIN_ID = 232  # RTPS port mapping: 7400 + 250 * domain must stay below 65536
_IFACE_NAME = re.compile(r"^[A-Za-z0-9_.:-]{1,15}$")


def _ip(text: str) -> ipaddress.IPv4Address | ipaddress.IPv6Address | None:
    try:
        return ipaddress.ip_address(text)
    except ValueError:
        return None


def _is_loopback(address: str) -> bool:
    ip = _ip(address)
    return ip.is_loopback if ip is not None else address == "lo"


@dataclass(frozen=True)
class DdsConfig:
    """Where the DDS participants of this process live: ``domain_id`` (the vendor's is 0), the one
    interface they bind to (an address or an interface name) and the unicast peers they announce to."""

    domain_id: int = 0
    interface: str = "127.0.0.1"
    peers: tuple[str, ...] = ("127.0.0.1",)
    max_participants: int = 32  # unicast discovery probes this many participant indices per peer

    def validate(self, loopback_only: bool = False) -> "DdsConfig":
        if not isinstance(self.domain_id, int) or isinstance(self.domain_id, bool) or not 0 <= self.domain_id <= MAX_DOMAIN_ID:
            raise ValueError(f"DDS domain id must be an integer in [0, {MAX_DOMAIN_ID}], got {self.domain_id!r}")
        if not isinstance(self.interface, str) or not _IFACE_NAME.match(self.interface):
            raise ValueError(f"DDS interface must be an address or an interface name, got {self.interface!r}")
        if not self.peers or not all(isinstance(p, str) for p in self.peers):
            raise ValueError("DDS peers must be a non-empty list of addresses")
        for peer in self.peers:
            if _ip(peer) is None:
                raise ValueError(f"DDS peer {peer!r} must be an IP address")
        if not 2 <= self.max_participants <= 120:
            raise ValueError("DDS max_participants must be within [2, 120]")
        if loopback_only:
            off = [a for a in (self.interface, *self.peers) if not _is_loopback(a)]
            if off:
                raise ValueError(f"DDS here is loopback only (interface 127.0.0.1, peers 127.0.0.1): refusing {off}")
        return self

    def xml(self) -> str:
        iface = (f'<NetworkInterface address="{self.interface}"/>' if _ip(self.interface) is not None
                 else f'<NetworkInterface name="{self.interface}"/>')
        peers = "".join(f'<Peer Address="{p}"/>' for p in self.peers)
        return ('<CycloneDDS xmlns="https://cdds.io/config"><Domain Id="any">'
                f"<General><Interfaces>{iface}</Interfaces><AllowMulticast>false</AllowMulticast></General>"
                "<Discovery><ParticipantIndex>auto</ParticipantIndex>"
                f"<MaxAutoParticipantIndex>{self.max_participants - 1}</MaxAutoParticipantIndex>"
                f"<Peers>{peers}</Peers></Discovery>"
                "</Domain></CycloneDDS>")


@dataclass
class _Domains:
    """CycloneDDS allows one configured ``Domain`` per id and process: the first config wins, another is refused."""

    lock: threading.Lock = field(default_factory=threading.Lock)
    made: dict[int, tuple[Domain, str]] = field(default_factory=dict)


_DOMAINS = _Domains()


def participant(cfg: DdsConfig) -> DomainParticipant:
    """A new participant in ``cfg``'s domain, configured as ``cfg`` says (validated first)."""
    cfg.validate()
    xml = cfg.xml()
    with _DOMAINS.lock:
        made = _DOMAINS.made.get(cfg.domain_id)
        if made is None:
            _DOMAINS.made[cfg.domain_id] = (Domain(cfg.domain_id, xml), xml)
        elif made[1] != xml:
            raise ValueError(f"DDS domain {cfg.domain_id} is already configured differently in this process")
    return DomainParticipant(cfg.domain_id)


def free_domain_id(low: int = 100, high: int = 200) -> int:
    """A domain id in [low, high) whose first participant's discovery port (7410 + 250 d) nobody on this
    host holds: a domain no other run here uses (tests, ``--sim``)."""
    import random

    for d in random.sample(range(low, high), high - low):
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            try:
                s.bind(("127.0.0.1", 7410 + 250 * d))
            except OSError:
                continue
            return d
    raise RuntimeError(f"no free DDS domain id in [{low}, {high})")
