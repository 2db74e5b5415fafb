"""Teleop server and CLI over real loopback zenoh sessions: strict validation, rate limit, e-stop
priority, the 10 Hz status stream and the CLI's exit codes."""
from __future__ import annotations

import json
import math
import signal
import statistics
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers import wire
from drivers.zenoh_link import Keys, free_port, loopback_endpoint, open_session, wait_for_queryable
from runtime.roles import role_key
from runtime.teleop import TeleopBounds, TeleopRejected, TeleopRequest, TeleopServer, parse_request
from runtime.teleop_cli import format_status, query

REPO = Path(__file__).resolve().parents[2]
POSE = (1.0, 2.0, 0.0)
STATUS = {"state": "WALK", "pose": [1.2, 0.3, 0.1], "goal_distance_m": 3.4, "tick_p99_ms": 0.4,
          "faults": [], "battery": float("nan")}
STATUS_LINE = "state WALK | pose (1.20, 0.30, 0.10) | goal 3.4 m | tick p99 0.4 ms | faults: none"


@dataclass
class Rig:
    server: TeleopServer
    client: Any  # zenoh.Session connected to the server's
    keys: Keys
    endpoint: str
    handled: list[TeleopRequest] = field(default_factory=list)
    goal_delay_s: float = 0.0
    broken: bool = False  # pose() and handle("cancel") raise

    def handle(self, req: TeleopRequest) -> tuple[bool, str]:
        self.handled.append(req)
        if req.op == "cancel" and self.broken:
            raise RuntimeError("boom")
        if req.op == "goal" and self.goal_delay_s:
            time.sleep(self.goal_delay_s)  # a busy runtime, so that later requests queue up
        if req.op == "damp":
            return False, "not while walking"
        return True, "ok"

    def pose(self) -> tuple[float, float, float]:
        if self.broken:
            raise RuntimeError("localisation lost")
        return POSE

    def ask(self, body: dict[str, Any]) -> dict[str, Any]:
        return self.ask_raw(wire.encode(wire.JsonMsg(wire.MsgType.TELEOP_REQ, body), 1))

    def ask_raw(self, payload: bytes) -> dict[str, Any]:
        return query(self.client, role_key(self.keys.prefix, "operator"), payload, timeout_s=5.0)


@pytest.fixture
def rig() -> Iterator[Rig]:
    endpoint = loopback_endpoint(free_port())
    server_session = open_session(listen=[endpoint])
    client = open_session(connect=[endpoint])
    keys = Keys(f"teleop{free_port()}")
    r = Rig(None, client, keys, endpoint)  # type: ignore[arg-type]
    r.server = TeleopServer(server_session, keys, TeleopBounds(), r.handle, lambda: dict(STATUS), r.pose)
    r.server.start()
    yield r
    r.server.stop()
    client.close()
    server_session.close()


def _goal(client: str = "t", **kw: Any) -> dict[str, Any]:
    return {"op": "goal", "client": client, "seq": 7, "x": 3.0, "y": 4.0, "yaw": 0.5, **kw}


def test_valid_goal_is_accepted_and_delivered(rig: Rig) -> None:
    rep = rig.ask(_goal(time_budget_s=30))
    assert rep == {"accepted": True, "reason": "ok", "op": "goal", "seq": 7}
    assert rig.handled == [TeleopRequest("goal", "t", 7, 3.0, 4.0, 0.5, 30.0)]
    assert rig.ask(_goal("u", yaw=4.0))["accepted"]  # yaw within 2 pi is wrapped, not refused
    assert rig.handled[-1].yaw == pytest.approx(4.0 - 2 * math.pi) and rig.handled[-1].time_budget_s is None
    assert rig.server.counters()["accepted"] == {"goal": 2}


BAD_BODIES = [
    (_goal(x="nan"), "not_a_number"),
    (_goal(yaw="inf"), "not_a_number"),
    (_goal(y="-Infinity"), "not_a_number"),
    (_goal(x="3.0"), "not_a_number"),
    (_goal(x=True), "not_a_number"),
    (_goal(x=None), "not_a_number"),
    (_goal(x=[1.0]), "not_a_number"),
    (_goal(time_budget_s="nan"), "not_a_number"),
    (_goal(x=10**400), "out_of_bounds"),
    (_goal(x=150.0), "out_of_bounds"),
    (_goal(y=-100.5), "out_of_bounds"),
    (_goal(yaw=7.0), "out_of_bounds"),
    (_goal(time_budget_s=1.0), "out_of_bounds"),
    (_goal(time_budget_s=121), "out_of_bounds"),
    (_goal(x=30.0, y=2.0), "too_far"),  # inside the frame, 29 m from the pose
    ({**_goal(), "op": "fly"}, "unknown_op"),
    ({"client": "t", "seq": 1}, "unknown_op"),
    ({"op": ["goal"], "client": "t", "seq": 1}, "unknown_op"),
    ({k: v for k, v in _goal().items() if k != "yaw"}, "missing_field"),
    ({"op": "cancel", "client": "t"}, "missing_field"),
    (_goal(speed=1.0), "extra_field"),
    ({"op": "cancel", "client": "t", "seq": 1, "x": 1.0}, "extra_field"),
    (_goal(client=""), "bad_client"),
    (_goal(client="a b"), "bad_client"),
    (_goal(seq=-1), "bad_seq"),
    (_goal(seq="1"), "bad_seq"),
    (_goal(seq=1.0), "bad_seq"),
]


def _frame(msg_type: wire.MsgType, payload: bytes) -> bytes:
    return wire.encode_frame(msg_type, 1, 0, payload)


BAD_PAYLOADS = [
    (_frame(wire.MsgType.TELEOP_REQ, b'{"op":"goal","client":"t","seq":1,"x":1e400,"y":0,"yaw":0}'), "non_finite"),
    (_frame(wire.MsgType.TELEOP_REQ, b'{"op":"goal","client":"t","seq":1,"x":NaN,"y":0,"yaw":0}'), "bad_json"),
    (_frame(wire.MsgType.TELEOP_REQ, b'{"op":"goal","client":'), "bad_json"),
    (_frame(wire.MsgType.TELEOP_REQ, b'["goal", 1, 2, 0]'), "bad_json"),
    (_frame(wire.MsgType.TELEOP_REQ, b"\xff\xfe"), "bad_json"),
    (wire.encode(wire.JsonMsg(wire.MsgType.CONTROL_REQ, _goal()), 1), "unexpected_type"),
    (wire.encode(wire.JsonMsg(wire.MsgType.STATUS, _goal()), 1), "unexpected_type"),
    (json.dumps(_goal()).encode(), "bad_magic"),  # JSON without the wire envelope
    (b"hi", "short"),
    (b"", "short"),
]


def test_bad_requests_are_rejected_with_a_reason_and_never_handled(rig: Rig) -> None:
    payloads = [(rig.ask_raw, wire.encode(wire.JsonMsg(wire.MsgType.TELEOP_REQ, b), 1), r) for b, r in BAD_BODIES]
    for _, payload, reason in payloads + [(rig.ask_raw, p, r) for p, r in BAD_PAYLOADS]:
        rep = rig.ask_raw(payload)
        assert rep["accepted"] is False, (payload, rep)
        assert rep["reason"].startswith(reason + ":"), (payload, rep)
    assert rig.handled == []
    rejected = rig.server.counters()["rejected"]
    assert sum(rejected.values()) == len(BAD_BODIES) + len(BAD_PAYLOADS)
    assert rejected["too_far"] == 1 and rejected["bad_json"] == 4
    assert rig.ask(_goal(seq=1))["accepted"]  # the channel still works after all that


def test_rejection_echoes_op_and_seq_when_they_are_readable(rig: Rig) -> None:
    assert rig.ask(_goal(x="nan", seq=42)) == {
        "accepted": False, "reason": "not_a_number: x must be a JSON number, got str 'nan'", "op": "goal", "seq": 42}
    assert rig.ask_raw(b"")["op"] is None


def test_handler_refusal_is_passed_on(rig: Rig) -> None:
    rep = rig.ask({"op": "damp", "client": "t", "seq": 3})
    assert rep == {"accepted": False, "reason": "not while walking", "op": "damp", "seq": 3}
    assert rig.server.counters()["rejected"] == {"refused": 1}


def test_failing_callbacks_are_answered_and_estop_still_works(rig: Rig) -> None:
    rig.broken = True
    assert rig.ask(_goal())["reason"].startswith("pose_unknown:")
    assert rig.ask({"op": "cancel", "client": "t", "seq": 2})["reason"] == "handler_error: RuntimeError: boom"
    assert rig.ask({"op": "estop", "client": "t", "seq": 3})["accepted"]
    assert [r.op for r in rig.handled] == ["cancel", "estop"]


def test_rate_limit_rejects_a_burst_but_estop_goes_through(rig: Rig) -> None:
    same = [rig.ask(_goal("burst", seq=i))["accepted"] for i in range(5)]
    assert same[0] and not any(same[1:])  # one client: min interval between requests
    t0 = time.monotonic()
    many = [rig.ask(_goal(f"c{i}", seq=i)) for i in range(30)]  # many clients: the overall budget
    elapsed = time.monotonic() - t0
    n_ok = sum(r["accepted"] for r in many)
    assert 5 <= n_ok <= 9 + math.ceil(elapsed * 20) + 1, (n_ok, elapsed)
    assert all(r["reason"].startswith("rate_limited:") for r in many if not r["accepted"])
    for i in range(3):
        assert rig.ask({"op": "estop", "client": "burst", "seq": 100 + i})["accepted"]
    assert [r.op for r in rig.handled[-3:]] == ["estop"] * 3


def test_estop_jumps_the_queue(rig: Rig) -> None:
    rig.goal_delay_s = 0.3
    assert wait_for_queryable(rig.client, role_key(rig.keys.prefix, "operator"), 30.0)  # the raw gets below do not wait for it
    def send(body: dict[str, Any]) -> Any:
        return rig.client.get(role_key(rig.keys.prefix, "operator"), timeout=5.0,
                              payload=wire.encode(wire.JsonMsg(wire.MsgType.TELEOP_REQ, body), 1))
    first = send(_goal("a"))
    time.sleep(0.1)  # the handler is now busy with goal a
    queued = [send({"op": "stand", "client": "b", "seq": 1}), send({"op": "walk", "client": "c", "seq": 1}),
              send({"op": "estop", "client": "d", "seq": 1})]
    for receiver in [first, *queued]:
        assert all(wire.decode(r.ok.payload.to_bytes())[1].body["accepted"] for r in receiver)
    assert [r.op for r in rig.handled] == ["goal", "estop", "stand", "walk"]


def test_status_is_published_at_10_hz_and_answered_on_request(rig: Rig) -> None:
    got: list[tuple[wire.Header, dict]] = []
    lock = threading.Lock()

    def on_status(sample: Any) -> None:
        header, msg = wire.decode(sample.payload.to_bytes(), wire.MsgType.STATUS)
        with lock:
            got.append((header, msg.body))

    sub = rig.client.declare_subscriber(rig.keys.status, on_status)
    time.sleep(0.5)  # the subscription has reached the server
    with lock:
        got.clear()
    time.sleep(1.5)
    sub.undeclare()
    with lock:
        headers, bodies = [h for h, _ in got], [b for _, b in got]
    # by the sender's stamps, so a loaded test machine's late wakeups do not count as a slow stream
    period_s = statistics.median(b.stamp_ns - a.stamp_ns for a, b in zip(headers, headers[1:])) * 1e-9
    assert 0.09 <= period_s <= 0.11 and 8 <= len(headers) <= 17, (period_s, len(headers))
    assert [h.seq for h in headers] == list(range(headers[0].seq, headers[0].seq + len(headers)))
    teleop = bodies[-1].pop("teleop")  # the server's own health rides along
    assert teleop == {"serving": True, "restarts": 0, "last_error": None, "signed": False, "answered": 0}
    assert bodies[-1] == {**STATUS, "battery": None}  # NaN goes out as null: strict JSON
    assert format_status(bodies[-1]) == STATUS_LINE
    rep = rig.ask({"op": "status", "client": "s", "seq": 9})
    assert rep["accepted"] and rep["status"]["state"] == "WALK" and rig.handled == []


def test_format_status_tolerates_missing_fields() -> None:
    assert format_status({}) == "state - | pose - | goal none | tick p99 - ms | faults: none"
    assert format_status({"faults": ["imu_stale", "cmd_timeout"], "pose": [1, None, 0]}).endswith(
        "faults: imu_stale, cmd_timeout")


_VALUE = st.one_of(st.floats(-25, 25), st.floats(-25, 25), st.floats(), st.integers(-10**30, 10**30),
                   st.sampled_from(["nan", "inf", "1.0"]), st.booleans(), st.none())
_GOALS = st.fixed_dictionaries(
    {"op": st.just("goal"), "client": st.just("t"), "seq": st.integers(0, 2**32), "x": _VALUE, "y": _VALUE,
     "yaw": _VALUE}, optional={"time_budget_s": st.one_of(_VALUE, st.floats(0, 200))})


@settings(max_examples=300, deadline=None)
@given(_GOALS)
def test_parse_request_accepts_only_in_bounds_goals(body: dict[str, Any]) -> None:
    b = TeleopBounds()
    try:
        req = parse_request(body, b, POSE)
    except TeleopRejected as e:
        assert e.reason in {"not_a_number", "non_finite", "out_of_bounds", "too_far"}, e
        return
    assert all(isinstance(v, float) and math.isfinite(v) for v in (req.x, req.y, req.yaw))
    assert math.hypot(req.x - POSE[0], req.y - POSE[1]) <= b.max_goal_distance_m
    assert abs(req.yaw) <= math.pi and max(abs(req.x), abs(req.y)) <= b.max_abs_xy_m
    assert req.time_budget_s is None or b.min_time_budget_s <= req.time_budget_s <= b.max_time_budget_s


def test_goal_is_refused_without_a_pose() -> None:
    with pytest.raises(TeleopRejected, match="pose_unknown"):
        parse_request(_goal(), TeleopBounds(), (math.nan, 0.0, 0.0))


# --- CLI --------------------------------------------------------------------------------------
def _cli(rig_or_endpoint: Rig | str, *args: str, timeout_s: float = 3.0) -> subprocess.CompletedProcess:
    if isinstance(rig_or_endpoint, Rig):
        endpoint, prefix = rig_or_endpoint.endpoint, rig_or_endpoint.keys.prefix
    else:
        endpoint, prefix = rig_or_endpoint, "nobody"
    cmd = [sys.executable, "-m", "runtime.teleop_cli", "--endpoint", endpoint, "--prefix", prefix,
           "--timeout", str(timeout_s), *args]
    return subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=30)


def test_cli_exit_codes(rig: Rig) -> None:
    ok = _cli(rig, "goal", "2", "-1.5", "0.3", "--time", "30")
    assert ok.returncode == 0 and "accepted" in ok.stdout, ok
    assert rig.handled[-1] == TeleopRequest("goal", rig.handled[-1].client, 1, 2.0, -1.5, 0.3, 30.0)
    far = _cli(rig, "goal", "50", "2", "0")
    assert far.returncode == 1 and "too_far" in far.stderr, far
    refused = _cli(rig, "damp")
    assert refused.returncode == 1 and "not while walking" in refused.stderr, refused
    assert _cli(rig, "estop").returncode == 0
    status = _cli(rig, "status")
    assert status.returncode == 0 and json.loads(status.stdout)["state"] == "WALK", status
    for usage in (["goal", "1", "2"], ["goal", "nan", "0", "0"], ["fly"], ["--endpoint", "udp/x:1", "stand"]):
        assert _cli(rig, *usage).returncode == 2, usage
    assert [r.op for r in rig.handled] == ["goal", "damp", "estop"]


def test_cli_without_a_server_reports_no_answer() -> None:
    res = _cli(loopback_endpoint(free_port()), "stand", timeout_s=0.5)
    assert res.returncode == 2 and "no answer" in res.stderr, res


def test_cli_status_follow_prints_lines_until_ctrl_c(rig: Rig) -> None:
    cmd = [sys.executable, "-m", "runtime.teleop_cli", "--endpoint", rig.endpoint, "--prefix", rig.keys.prefix,
           "status", "--follow"]
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        lines = [proc.stdout.readline().strip() for _ in range(3)]
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=10) == 0
    finally:
        proc.kill()
    assert lines == [STATUS_LINE] * 3, (lines, proc.stderr.read())


def test_a_request_waits_for_the_route_and_fails_fast_without_a_server() -> None:
    endpoint = loopback_endpoint(free_port())
    server, client = open_session(listen=[endpoint]), open_session(connect=[endpoint])
    try:
        key = f"route{free_port()}/teleop"
        t0 = time.monotonic()
        assert not wait_for_queryable(client, key, 0.3)
        with pytest.raises(TimeoutError, match="no queryable"):
            query(client, key, b"", timeout_s=0.3)
        assert time.monotonic() - t0 < 2.0
        queryable = server.declare_queryable(key, lambda q: q.reply(key, wire.encode(
            wire.JsonMsg(wire.MsgType.TELEOP_REP, {"accepted": True, "reason": "ok"}), 1)))
        assert wait_for_queryable(client, key, 10.0)
        assert query(client, key, b"", timeout_s=5.0) == {"accepted": True, "reason": "ok"}
        queryable.undeclare()
    finally:
        client.close()
        server.close()
