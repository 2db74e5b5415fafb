"""Teleop under hostile input, over real loopback zenoh: nesting, size, floods, a dying answer thread,
and roles. Each case ends with an e-stop that must still be answered."""
from __future__ import annotations

import threading
import time
from typing import Any, Iterator

import pytest

from drivers import wire
from drivers.zenoh_link import Keys, free_port, loopback_endpoint, open_session, wait_for_queryable
from runtime.roles import role_key
from runtime.teleop import TeleopBounds, TeleopRequest, TeleopServer
from runtime.teleop_cli import query

POSE = (0.0, 0.0, 0.0)


class Server:
    def __init__(self, max_message_size: int | None = None):
        self.endpoint = loopback_endpoint(free_port())
        self.session = open_session(listen=[self.endpoint], max_message_size=max_message_size)
        self.keys = Keys(f"hard{free_port()}")
        self.handled: list[TeleopRequest] = []
        self.events: list[tuple[str, dict]] = []
        self.server = TeleopServer(self.session, self.keys, TeleopBounds(), self.handle, lambda: {"state": "STAND"},
                                   lambda: POSE, on_event=lambda k, d: self.events.append((k, d)))
        self.server.start()
        self.clients: list[Any] = []

    def handle(self, req: TeleopRequest) -> tuple[bool, str]:
        self.handled.append(req)
        return True, "ok"

    def client(self):
        c = open_session(connect=[self.endpoint])
        self.clients.append(c)
        for role in ("operator", "estop", "observer"):
            assert wait_for_queryable(c, role_key(self.keys.prefix, role), 20.0)
        return c

    def ask(self, client, body: dict, role: str = "operator", timeout_s: float = 5.0) -> dict:
        return self.ask_raw(client, wire.encode(wire.JsonMsg(wire.MsgType.TELEOP_REQ, body), 1), role, timeout_s)

    def ask_raw(self, client, payload: bytes, role: str = "operator", timeout_s: float = 5.0) -> dict:
        return query(client, role_key(self.keys.prefix, role), payload, timeout_s)

    def close(self) -> None:
        self.server.stop()
        for c in self.clients:
            c.close()
        self.session.close()


@pytest.fixture
def srv() -> Iterator[Server]:
    s = Server()
    yield s
    s.close()


def _estop(seq: int = 99) -> dict:
    return {"op": "estop", "client": "pendant", "seq": seq}


def _frame(payload: bytes) -> bytes:
    return wire.encode_frame(wire.MsgType.TELEOP_REQ, 1, 0, payload)


def test_a_request_nested_1000_deep_is_refused_and_the_server_lives_on(srv: Server) -> None:
    c = srv.client()
    deep = b'{"op":"goal","x":' + b"[" * 1000 + b"]" * 1000 + b"}"
    rep = srv.ask_raw(c, _frame(deep))
    assert not rep["accepted"] and rep["reason"].startswith("too_deep:"), rep
    nested = b'{"op":"estop","client":"t","seq":1,"x":{"y":{"z":1}}}'  # parsable, too deep for a request
    assert srv.ask_raw(c, _frame(nested))["reason"].startswith("too_deep:")
    assert srv.ask(c, _estop(), role="estop")["accepted"]
    assert srv.server.health()["serving"] and srv.server.counters()["rejected"]["too_deep"] == 2


def test_an_oversized_request_is_refused_before_it_is_read(srv: Server) -> None:
    c = srv.client()
    big = _frame(b'{"op":"status","client":"t","seq":1,"pad":"' + b"x" * 1_200_000 + b'"}')
    rep = srv.ask_raw(c, big)
    assert not rep["accepted"] and rep["reason"].startswith("too_large:"), rep["reason"][:80]
    many = _frame(b'{"op":"status","client":"t","seq":1' + b"".join(b',"k%d":1' % i for i in range(40)) + b"}")
    assert srv.ask_raw(c, many)["reason"].startswith("too_many_members:")
    assert srv.ask(c, _estop(), role="estop")["accepted"]


def test_with_the_session_cap_large_requests_are_dropped_or_refused_and_the_server_answers_on() -> None:
    """zenoh's rx max_message_size drops a 70 kB request in zenoh's threads; a 1 MB one it delivered in
    zenoh 1.10 (fragmented messages pass the cap), where the size check refuses it before it is read."""
    s = Server(max_message_size=65536)
    try:
        c = s.client()
        for size in (70_000, 1_200_000):
            big = _frame(b'{"op":"status","client":"t","seq":1,"pad":"' + b"x" * size + b'"}')
            try:
                rep = s.ask_raw(c, big, timeout_s=1.5)
                assert not rep["accepted"] and rep["reason"].startswith("too_large:"), rep["reason"][:80]
            except TimeoutError:  # dropped before it reached Python
                pass
        c2 = s.client()  # zenoh may close the offending link; a fresh client is served
        assert s.ask(c2, _estop(), role="estop")["accepted"]
        assert s.server.counters()["accepted"] == {"estop": 1}
    finally:
        s.close()


def test_each_role_may_do_only_its_ops(srv: Server) -> None:
    c = srv.client()
    goal = {"op": "goal", "client": "o", "seq": 1, "x": 1.0, "y": 0.0, "yaw": 0.0}
    for role, body in (("observer", goal), ("observer", _estop()), ("estop", goal), ("estop", {**_estop(), "op": "reset"})):
        rep = srv.ask(c, body, role=role)
        assert not rep["accepted"] and rep["reason"].startswith("forbidden:"), (role, rep)
    assert srv.ask(c, {"op": "status", "client": "o", "seq": 2}, role="observer")["accepted"]
    assert srv.ask(c, _estop(), role="estop")["accepted"]
    assert srv.ask(c, {**_estop(3), "op": "reset", "client": "op"})["accepted"]
    assert [r.op for r in srv.handled] == ["estop", "reset"]


@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")
def test_a_dead_answer_thread_is_restarted_and_shows_in_health(srv: Server, wait_for) -> None:
    c = srv.client()
    calls = {"n": 0}
    original = srv.server._serve_once

    def dies_once(role, pending):
        calls["n"] += 1
        if calls["n"] == 1:
            raise SystemExit("simulated death of an answer thread")  # not an Exception: the thread ends
        return original(role, pending)

    srv.server._serve_once = dies_once  # type: ignore[method-assign]
    # the threads wait inside recv(): a request brings the observer's back, and its next step dies
    assert srv.ask(c, {"op": "status", "client": "o", "seq": 1}, role="observer")["accepted"]
    wait_for(lambda: srv.server.health()["restarts"] == 1, 5.0, "the restart")
    assert srv.events and srv.events[0][0] == "teleop_restarted"
    assert srv.ask(c, _estop(), role="estop")["accepted"]
    assert srv.server.health()["serving"]


def test_a_burst_of_2000_requests_from_4_sessions_does_not_hold_up_an_estop(srv: Server) -> None:
    clients = [srv.client() for _ in range(4)]
    payload = wire.encode(wire.JsonMsg(wire.MsgType.TELEOP_REQ, {"op": "status", "client": "flood", "seq": 1}), 1)
    key = role_key(srv.keys.prefix, "operator")
    sent = {"n": 0}

    def flood(c) -> None:
        for _ in range(500):
            c.get(key, payload=payload, timeout=0.5, handler=lambda reply: None)
            sent["n"] += 1

    threads = [threading.Thread(target=flood, args=(c,)) for c in clients]
    t0 = time.monotonic()
    for t in threads:
        t.start()
    time.sleep(0.03)  # in the middle of the burst
    t_send = time.monotonic()
    rep = srv.ask(clients[0], _estop(), role="estop")
    latency_ms = (time.monotonic() - t_send) * 1e3
    answered_then = srv.server.health()["answered"]
    for t in threads:
        t.join()
    burst_s = time.monotonic() - t0
    assert rep["accepted"] and sent["n"] == 2000
    # the e-stop jumps the flood: answered long before the server has worked through it (the flood runs in
    # this process, so absolute times measure the GIL here; bench/teleop_flood.py measures them apart)
    assert answered_then < 1000, answered_then
    assert latency_ms < 200.0, f"e-stop answered {latency_ms:.1f} ms after it was sent, during a {burst_s:.2f} s burst"
    assert any(r.op == "estop" for r in srv.handled)
    assert srv.server.health()["serving"]


def _cpu_ms(thread: threading.Thread) -> float:
    """A thread's time on a CPU so far, by the kernel's accounting."""
    with open(f"/proc/self/task/{thread.native_id}/schedstat") as f:
        return int(f.read().split()[0]) / 1e6


def test_an_idle_server_runs_no_python_and_still_answers_at_once(srv: Server) -> None:
    c = srv.client()
    assert srv.ask(c, {"op": "status", "client": "o", "seq": 1}, role="observer")["accepted"]
    answer = [t for t in threading.enumerate() if t.name.startswith("teleop-") and t.name != "teleop-status"]
    assert sorted(t.name for t in answer) == ["teleop-estop", "teleop-observer", "teleop-operator"]
    before = {t.name: _cpu_ms(t) for t in answer}
    time.sleep(1.0)
    used = {t.name: _cpu_ms(t) - before[t.name] for t in answer}
    # each waits inside zenoh's recv(), without the GIL: a 1 kHz poll would spend tens of ms a second here
    assert all(ms < 2.0 for ms in used.values()), used
    t0 = time.monotonic()
    assert srv.ask(c, _estop(), role="estop")["accepted"]
    assert time.monotonic() - t0 < 1.0 and [r.op for r in srv.handled] == ["estop"]
