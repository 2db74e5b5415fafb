"""Teleop server: strict, rate-limited operator requests over zenoh, plus a 10 Hz status stream.

Requests arrive on a queryable (``keys.teleop``) as TELEOP_REQ JSON, one answer thread validates
them against ``TeleopBounds`` and the current pose, hands accepted ones to the runtime's ``handle``
and replies TELEOP_REP ``{"accepted", "reason", "op", "seq"}`` (plus ``"status"`` for op status).
Nothing is trusted: every field is type-, finiteness- and range-checked and unknown fields are
refused, so a typo never turns into motion. E-stops skip the rate limit and jump the queue.
"""
from __future__ import annotations

import logging
import math
import re
import threading
import time
from collections import Counter, deque
from dataclasses import dataclass
from typing import Any, Callable

import zenoh

from drivers import wire
from drivers.zenoh_link import Keys

log = logging.getLogger(__name__)

OPS = frozenset({"goal", "cancel", "estop", "stand", "walk", "damp", "status"})
_COMMON = frozenset({"op", "client", "seq"})
_GOAL_REQUIRED = _COMMON | {"x", "y", "yaw"}
_GOAL_OPTIONAL = frozenset({"time_budget_s"})
_CLIENT = re.compile(r"^[A-Za-z0-9_.:@-]{1,64}$")
_MAX_SEQ = 2**53
_NO_POSE = (math.nan, math.nan, math.nan)
_MAX_PENDING = 256  # queued requests beyond this are refused at once (e-stops never are)


@dataclass(frozen=True)
class TeleopBounds:
    """What an operator may ask for: goal geometry in the odometry frame, time budget, request rate."""

    max_goal_distance_m: float = 20.0  # from the current pose
    max_abs_xy_m: float = 100.0  # |x|, |y| of a goal in the odometry frame
    max_abs_yaw_rad: float = 2.0 * math.pi  # accepted, then wrapped to [-pi, pi]
    min_time_budget_s: float = 2.0
    max_time_budget_s: float = 120.0
    min_interval_s: float = 0.05  # per client, between admitted requests
    max_rate_hz: float = 20.0  # all clients together (token bucket refill)
    burst: int = 10  # token bucket size


@dataclass(frozen=True)
class TeleopRequest:
    """One validated request; x, y, yaw (wrapped) are set for goals only."""

    op: str
    client: str
    seq: int
    x: float | None = None
    y: float | None = None
    yaw: float | None = None
    time_budget_s: float | None = None  # None: the runtime's default


class TeleopRejected(ValueError):
    """A refused request; ``reason`` is a short code (counted), the message explains it."""

    def __init__(self, reason: str, detail: str):
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


def _number(body: dict[str, Any], name: str) -> float:
    v = body[name]
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise TeleopRejected("not_a_number", f"{name} must be a JSON number, got {type(v).__name__} {v!r:.40}")
    try:
        f = float(v)
    except OverflowError:
        raise TeleopRejected("out_of_bounds", f"{name} is too large") from None
    if not math.isfinite(f):
        raise TeleopRejected("non_finite", f"{name} is {f}")
    return f


def _within(name: str, v: float, lo: float, hi: float) -> float:
    if not lo <= v <= hi:
        raise TeleopRejected("out_of_bounds", f"{name}={v:g} outside [{lo:g}, {hi:g}]")
    return v


def parse_request(body: dict[str, Any], bounds: TeleopBounds,
                  current_pose: tuple[float, float, float]) -> TeleopRequest:
    """Validate one decoded request body; raise ``TeleopRejected`` (a ValueError) naming the problem."""
    op = body.get("op")
    if not isinstance(op, str) or op not in OPS:
        raise TeleopRejected("unknown_op", f"op {op!r:.40} is not one of {sorted(OPS)}")
    required, optional = (_GOAL_REQUIRED, _GOAL_OPTIONAL) if op == "goal" else (_COMMON, frozenset())
    missing = sorted(required - body.keys())
    if missing:
        raise TeleopRejected("missing_field", f"{op} needs {', '.join(missing)}")
    extra = sorted(str(k) for k in body.keys() - required - optional)
    if extra:
        raise TeleopRejected("extra_field", f"{op} does not take {', '.join(extra)}")
    client, seq = body["client"], body["seq"]
    if not isinstance(client, str) or not _CLIENT.match(client):
        raise TeleopRejected("bad_client", "client must be 1-64 characters of [A-Za-z0-9_.:@-]")
    if isinstance(seq, bool) or not isinstance(seq, int) or not 0 <= seq < _MAX_SEQ:
        raise TeleopRejected("bad_seq", f"seq must be an integer in [0, 2^53), got {seq!r:.40}")
    if op != "goal":
        return TeleopRequest(op, client, seq)

    b = bounds
    x = _within("x", _number(body, "x"), -b.max_abs_xy_m, b.max_abs_xy_m)
    y = _within("y", _number(body, "y"), -b.max_abs_xy_m, b.max_abs_xy_m)
    yaw = _within("yaw", _number(body, "yaw"), -b.max_abs_yaw_rad, b.max_abs_yaw_rad)
    budget = None
    if "time_budget_s" in body:
        budget = _within("time_budget_s", _number(body, "time_budget_s"), b.min_time_budget_s, b.max_time_budget_s)
    px, py, _ = current_pose
    if not (math.isfinite(px) and math.isfinite(py)):
        raise TeleopRejected("pose_unknown", "the current pose is not known, goals are refused")
    dist = math.hypot(x - px, y - py)
    if dist > b.max_goal_distance_m:
        raise TeleopRejected("too_far", f"goal is {dist:.1f} m from the current pose (max {b.max_goal_distance_m:g} m)")
    return TeleopRequest(op, client, seq, x, y, math.remainder(yaw, 2.0 * math.pi), budget)


class RateLimiter:
    """Per-client minimum interval plus an overall token bucket; only admitted requests count."""

    def __init__(self, min_interval_s: float, rate_hz: float, burst: int):
        self.min_interval_s, self.rate_hz, self.burst = min_interval_s, rate_hz, burst
        self._tokens = float(burst)
        self._refilled = time.monotonic()
        self._last: dict[str, float] = {}

    def admit(self, client: str, now: float) -> None:
        """Raise ``TeleopRejected('rate_limited')`` or record the request as admitted."""
        last = self._last.get(client)
        if last is not None and now - last < self.min_interval_s:
            raise TeleopRejected("rate_limited", f"{client} sent again within {self.min_interval_s:g} s")
        self._tokens = min(float(self.burst), self._tokens + (now - self._refilled) * self.rate_hz)
        self._refilled = now
        if self._tokens < 1.0:
            raise TeleopRejected("rate_limited", f"over {self.rate_hz:g} requests/s overall")
        self._tokens -= 1.0
        self._last[client] = now
        if len(self._last) > 1024:  # forget clients whose interval has passed: the table stays small
            self._last = {c: t for c, t in self._last.items() if now - t < self.min_interval_s}


@dataclass(eq=False)  # identity: pending.remove() must take out this very query
class _Incoming:
    query: zenoh.Query
    body: dict[str, Any] | None  # None: undecodable, see error
    error: wire.WireError | None = None

    @property
    def is_estop(self) -> bool:
        return self.body is not None and self.body.get("op") == "estop"


def _echo(body: dict[str, Any] | None, name: str, kind: type) -> Any:
    v = body.get(name) if body is not None else None
    return v if isinstance(v, kind) and not isinstance(v, bool) and len(str(v)) <= 64 else None


class TeleopServer:
    """Answers teleop requests on ``keys.teleop`` and publishes ``status()`` on ``keys.status``.

    ``handle``, ``status`` and ``pose`` are called from the server's own threads (never zenoh's),
    so they must be thread-safe and quick; ``handle`` returns (accepted, reason). ``status`` requests
    are answered from ``status()`` without calling ``handle``. The session stays the caller's.
    """

    def __init__(self, session: zenoh.Session, keys: Keys, bounds: TeleopBounds,
                 handle: Callable[[TeleopRequest], tuple[bool, str]], status: Callable[[], dict],
                 pose: Callable[[], tuple[float, float, float]], status_rate_hz: float = 10.0):
        self.session, self.keys, self.bounds = session, keys, bounds
        self._handle, self._status, self._pose = handle, status, pose
        self._period = 1.0 / status_rate_hz
        self._limiter = RateLimiter(bounds.min_interval_s, bounds.max_rate_hz, bounds.burst)
        self._rep_seq, self._status_seq = wire.Sequencer(), wire.Sequencer()
        self._lock = threading.Lock()
        self._accepted: Counter[str] = Counter()  # per op
        self._rejected: Counter[str] = Counter()  # per reason code
        self._status_errors = 0
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []

    # --- lifecycle --------------------------------------------------------------------------
    def start(self) -> None:
        self._queryable = self.session.declare_queryable(self.keys.teleop, zenoh.handlers.FifoChannel(64))
        self._publisher = self.session.declare_publisher(self.keys.status)
        self._stop.clear()
        self._threads = [threading.Thread(target=self._serve, name="teleop-answer", daemon=True),
                         threading.Thread(target=self._publish_status, name="teleop-status", daemon=True)]
        for t in self._threads:
            t.start()

    def stop(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=2.0)
        if self._threads:
            self._queryable.undeclare()
            self._publisher.undeclare()
        self._threads = []

    def __enter__(self) -> "TeleopServer":
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def counters(self) -> dict[str, Any]:
        """Accepted requests per op, rejected per reason code, failed status publications."""
        with self._lock:
            return {"accepted": dict(self._accepted), "rejected": dict(self._rejected),
                    "status_errors": self._status_errors}

    # --- requests ---------------------------------------------------------------------------
    def _serve(self) -> None:
        pending: deque[_Incoming] = deque()
        while not self._stop.is_set():
            self._drain(pending)
            if not pending:
                time.sleep(0.001)
                continue
            item = next((p for p in pending if p.is_estop), pending[0])
            pending.remove(item)
            try:
                self._answer(item)
            except Exception:  # one bad request must never take the teleop channel down
                log.exception("teleop request failed")

    def _drain(self, pending: deque[_Incoming]) -> None:
        """Move every query zenoh holds into our queue, so its threads never wait on us."""
        while (query := self._queryable.try_recv()) is not None:
            payload = query.payload.to_bytes() if query.payload is not None else b""
            try:
                _, msg = wire.decode(payload, wire.MsgType.TELEOP_REQ)
                item = _Incoming(query, msg.body)
            except wire.WireError as e:
                item = _Incoming(query, None, e)
            if len(pending) >= _MAX_PENDING and not item.is_estop:
                self._reject(item, TeleopRejected("overloaded", "too many queued requests"))
            else:
                pending.append(item)

    def _answer(self, item: _Incoming) -> None:
        if item.error is not None:
            self._reply(item, None, None, item.error.reason, str(item.error))
            return
        try:
            pose = self._goal_pose() if item.body.get("op") == "goal" else _NO_POSE
            req = parse_request(item.body, self.bounds, pose)
            if req.op != "estop":
                self._limiter.admit(req.client, time.monotonic())
        except TeleopRejected as e:
            self._reject(item, e)
            return
        try:
            if req.op == "status":
                self._reply(item, req.op, req.seq, None, "ok", {"status": wire.json_safe(self._status())})
                return
            ok, reason = self._handle(req)
        except Exception as e:
            log.exception("teleop %s failed on %s", "status()" if req.op == "status" else "handler", req)
            self._reject(item, TeleopRejected("handler_error", f"{type(e).__name__}: {e}"), req)
            return
        self._reply(item, req.op, req.seq, None if ok else "refused", str(reason))

    def _goal_pose(self) -> tuple[float, float, float]:
        """Only goals need the pose, so a failing ``pose()`` can never hold up an e-stop."""
        try:
            return self._pose()
        except Exception:
            log.exception("teleop pose() failed; the goal is refused")
            return _NO_POSE

    def _reject(self, item: _Incoming, e: TeleopRejected, req: TeleopRequest | None = None) -> None:
        op = req.op if req else _echo(item.body, "op", str)
        seq = req.seq if req else _echo(item.body, "seq", int)
        self._reply(item, op, seq, e.reason, str(e))

    def _reply(self, item: _Incoming, op: str | None, seq: int | None, rejected: str | None, reason: str,
               extra: dict[str, Any] | None = None) -> None:
        """Count and answer; ``rejected`` is the reason code, None when accepted."""
        with self._lock:
            if rejected is None:
                self._accepted[str(op)] += 1
            else:
                self._rejected[rejected] += 1
        body = {"accepted": rejected is None, "reason": reason, "op": op, "seq": seq, **(extra or {})}
        item.query.reply(self.keys.teleop, wire.encode(wire.JsonMsg(wire.MsgType.TELEOP_REP, body),
                                                       self._rep_seq.next()))
        item.query.drop()

    # --- status -----------------------------------------------------------------------------
    def _publish_status(self) -> None:
        logged: set[str] = set()
        due = time.monotonic()
        while not self._stop.wait(max(0.0, due - time.monotonic())):
            due = max(due + self._period, time.monotonic())  # no catch-up bursts after a stall
            try:
                msg = wire.JsonMsg(wire.MsgType.STATUS, wire.json_safe(self._status()))
                self._publisher.put(wire.encode(msg, self._status_seq.next()))
            except Exception as e:  # a bad status() must not stop the stream for good
                with self._lock:
                    self._status_errors += 1
                if type(e).__name__ not in logged:
                    logged.add(type(e).__name__)
                    log.exception("teleop status publication failed; further %s are only counted",
                                  type(e).__name__)
