"""Teleop server: strict, rate-limited operator requests over zenoh, plus a 10 Hz status stream.

Each role (``runtime.roles``) has its own queryable, ``<prefix>/teleop/<role>``; requests arrive as
TELEOP_REQ JSON. One answer thread validates them against the role, ``TeleopBounds`` and the current
pose, hands accepted ones to the runtime's ``handle`` and replies TELEOP_REP
``{"accepted", "reason", "op", "seq"}`` (plus ``"status"`` for op status). Nothing is trusted: the
size is checked before anything is read, the JSON's depth and members are bounded, every field is
type-, finiteness- and range-checked and unknown fields are refused, so a typo never turns into motion.

Load cannot starve the robot: zenoh holds each role's requests in a ring (it drops the oldest of a
flood in its own threads, with no Python and no GIL), and each role's answer thread takes at most its
share of ``max_processed_hz`` of them per second. An idle server runs no Python: every answer thread
waits inside zenoh's ``recv()``, which releases the GIL, so no thread of the runtime's process wakes
until a request comes (a 1 kHz poll here held the GIL for 8 % of the time any thread did). The e-stop
role has a thread of its own, e-stops skip the rate limit, and an e-stop on the operator's key jumps
that queue. Answers are taken one at a time. A failure in one request is answered and counted; a dead
answer thread is restarted by the status thread, and both show in ``health()`` and in the events.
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
from runtime.roles import ALL_OPS, ROLE_OPS, ROLES, role_key
from runtime.teleop_auth import AUTH_FIELDS, AuthError, RequestVerifier

log = logging.getLogger(__name__)

OPS = ALL_OPS
_COMMON = frozenset({"op", "client", "seq"})
_GOAL_REQUIRED = _COMMON | {"x", "y", "yaw"}
_GOAL_OPTIONAL = frozenset({"time_budget_s"})
_CLIENT = re.compile(r"^[A-Za-z0-9_.:@-]{1,64}$")
_MAX_SEQ = 2**53
_NO_POSE = (math.nan, math.nan, math.nan)
_RING = {"operator": 64, "observer": 16, "estop": 16}  # queries zenoh holds per role before dropping the oldest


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
    max_processed_hz: float = 400.0  # requests read and answered per second, whatever arrives (GIL budget)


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
    optional = optional | AUTH_FIELDS  # checked by the verifier, when the robot requires signatures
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


class TokenBucket:
    """``rate_hz`` tokens a second, at most ``burst`` saved up."""

    def __init__(self, rate_hz: float, burst: int):
        self.rate_hz, self.burst = rate_hz, burst
        self._tokens = float(burst)
        self._refilled = time.monotonic()

    def take(self, now: float) -> bool:
        self._tokens = min(float(self.burst), self._tokens + (now - self._refilled) * self.rate_hz)
        self._refilled = now
        if self._tokens < 1.0:
            return False
        self._tokens -= 1.0
        return True

    def refund(self) -> None:
        self._tokens = min(float(self.burst), self._tokens + 1.0)


class RateLimiter:
    """Per-client minimum interval plus an overall token bucket; only admitted requests count."""

    def __init__(self, min_interval_s: float, rate_hz: float, burst: int):
        self.min_interval_s, self.rate_hz, self.burst = min_interval_s, rate_hz, burst
        self._bucket = TokenBucket(rate_hz, burst)
        self._last: dict[str, float] = {}

    def admit(self, client: str, now: float) -> None:
        """Raise ``TeleopRejected('rate_limited')`` or record the request as admitted."""
        last = self._last.get(client)
        if last is not None and now - last < self.min_interval_s:
            raise TeleopRejected("rate_limited", f"{client} sent again within {self.min_interval_s:g} s")
        if not self._bucket.take(now):
            raise TeleopRejected("rate_limited", f"over {self.rate_hz:g} requests/s overall")
        self._last[client] = now
        if len(self._last) > 1024:  # forget clients whose interval has passed: the table stays small
            self._last = {c: t for c, t in self._last.items() if now - t < self.min_interval_s}


@dataclass(eq=False)  # identity: pending.remove() must take out this very query
class _Incoming:
    query: zenoh.Query
    role: str  # the role whose key it came on
    body: dict[str, Any] | None  # None: undecodable, see error
    error: wire.WireError | None = None

    @property
    def is_estop(self) -> bool:
        return self.body is not None and self.body.get("op") == "estop"


def _echo(body: dict[str, Any] | None, name: str, kind: type) -> Any:
    v = body.get(name) if body is not None else None
    return v if isinstance(v, kind) and not isinstance(v, bool) and len(str(v)) <= 64 else None


class TeleopServer:
    """Answers teleop requests on each role's key and publishes ``status()`` on ``keys.status``.

    ``handle``, ``status`` and ``pose`` are called from the server's own threads (never zenoh's),
    so they must be thread-safe and quick; ``handle`` returns (accepted, reason). ``status`` requests
    are answered from ``status()`` without calling ``handle``. With a ``verifier`` every request must be
    signed (``runtime.teleop_auth``) and may do only what both its key's role and its certificate's role
    allow. The session stays the caller's. ``on_event(kind, data)`` hears of restarts.
    """

    def __init__(self, session: zenoh.Session, keys: Keys, bounds: TeleopBounds,
                 handle: Callable[[TeleopRequest], tuple[bool, str]], status: Callable[[], dict],
                 pose: Callable[[], tuple[float, float, float]], status_rate_hz: float = 10.0,
                 verifier: RequestVerifier | None = None, on_event: Callable[[str, dict], None] | None = None):
        self.session, self.keys, self.bounds = session, keys, bounds
        self._handle, self._status, self._pose = handle, status, pose
        self._verifier = verifier
        self._on_event = on_event or (lambda kind, data: None)
        self._period = 1.0 / status_rate_hz
        self._limiter = RateLimiter(bounds.min_interval_s, bounds.max_rate_hz, bounds.burst)
        # what the answer thread may read per second from each role's ring (the e-stop role's apart)
        self._budgets = {role: TokenBucket(bounds.max_processed_hz * share, max(4, int(bounds.max_processed_hz * share / 20)))
                         for role, share in (("operator", 1.0), ("observer", 0.25), ("estop", 0.5))}
        self._rep_seq, self._status_seq = wire.Sequencer(), wire.Sequencer()
        self._lock = threading.Lock()
        self._accepted: Counter[str] = Counter()  # per op
        self._rejected: Counter[str] = Counter()  # per reason code
        self._status_errors = 0
        self._restarts = 0
        self._last_error: str | None = None
        self._stop = threading.Event()
        self._answer: dict[str, threading.Thread] = {}  # per role, each waiting in its ring's recv()
        self._answer_lock = threading.Lock()  # one answer at a time: the limiter, verifier and handle are shared
        self._status_thread: threading.Thread | None = None
        self._queryables: dict[str, Any] = {}
        self.serving = False  # True from start() until stop() began: requests are being taken

    # --- lifecycle --------------------------------------------------------------------------
    def start(self) -> None:
        self._queryables = {role: self.session.declare_queryable(role_key(self.keys.prefix, role),
                                                                 zenoh.handlers.RingChannel(_RING[role]))
                            for role in ROLES}
        self._publisher = self.session.declare_publisher(self.keys.status)
        self._stop.clear()
        self._answer = {role: self._spawn_answer(role) for role in ROLES}
        self._status_thread = threading.Thread(target=self._publish_status, name="teleop-status", daemon=True)
        self._status_thread.start()
        self.serving = True

    def _spawn_answer(self, role: str) -> threading.Thread:
        t = threading.Thread(target=self._serve, args=(role,), name=f"teleop-{role}", daemon=True)
        t.start()
        return t

    def _wake(self, role: str) -> None:
        """A local query to the role's key: its thread returns from ``recv()`` and sees the stop."""
        try:
            self.session.get(role_key(self.keys.prefix, role), timeout=0.05)
        except Exception:  # noqa: BLE001 - a closed session: recv() has returned already
            log.debug("no wake-up query for %s", role, exc_info=True)

    def stop(self) -> None:
        """Stop taking requests at once, then the threads, then the queryables."""
        self.serving = False
        self._stop.set()  # the answer threads take nothing more; what waits in the rings is dropped below
        for role in self._answer:
            self._wake(role)
        for t in (*self._answer.values(), self._status_thread):
            if t is not None:
                t.join(timeout=2.0)
        for role, q in self._queryables.items():
            try:
                q.undeclare()
            except RuntimeError:  # its thread is still inside recv(): the session's close ends both
                log.warning("teleop %s queryable still in use at stop; left to the session's close", role)
        self._queryables = {}
        if self._status_thread is not None:
            self._publisher.undeclare()
        self._answer, self._status_thread = {}, None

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

    def health(self) -> dict[str, Any]:
        """Whether requests are being answered (an operator must never see a healthy robot that cannot
        be e-stopped), how often the answer thread was restarted, and its last failure."""
        alive = len(self._answer) == len(ROLES) and all(t.is_alive() for t in self._answer.values())
        with self._lock:
            return {"serving": self.serving and alive, "restarts": self._restarts, "last_error": self._last_error,
                    "signed": self._verifier is not None,
                    "answered": sum(self._accepted.values()) + sum(self._rejected.values())}

    # --- requests ---------------------------------------------------------------------------
    def _serve(self, role: str) -> None:
        pending: deque[_Incoming] = deque()
        while not self._stop.is_set():
            try:
                self._serve_once(role, pending)
            except zenoh.ZError:  # the ring is closed: the session is going away
                if self._stop.is_set() or not self.serving:
                    return
                log.exception("teleop %s ring failed; it goes on", role)
                time.sleep(0.1)
            except Exception as e:  # a zenoh call that failed: count it and carry on taking requests
                log.exception("teleop answer loop failed; it goes on")
                with self._lock:
                    self._last_error = f"{type(e).__name__}: {e}"[:200]
                    self._rejected["internal_error"] += 1
                time.sleep(0.01)

    def _serve_once(self, role: str, pending: deque[_Incoming]) -> None:
        """One step of a role's thread: wait for a request (without the GIL), take the few behind it,
        answer one, e-stops first."""
        if not pending:
            query = self._queryables[role].recv()
            if self._stop.is_set():
                query.drop()
                return
            self._wait_for_budget(role)
            pending.append(self._incoming(query, role))
            self._take(role, pending)
        item = next((p for p in pending if p.is_estop), pending[0])
        pending.remove(item)
        with self._answer_lock:
            self._answer_safely(item)

    def _wait_for_budget(self, role: str) -> None:
        """Over the role's processing budget, sleep: what comes meanwhile waits in zenoh's ring."""
        budget = self._budgets[role]
        while not budget.take(time.monotonic()) and not self._stop.is_set():
            time.sleep(0.001)

    def _take(self, role: str, pending: deque[_Incoming]) -> None:
        """Move up to 8 of the role's waiting queries into ``pending`` (within its processing budget),
        so an e-stop among them is answered first; the rest wait in zenoh's ring."""
        queryable, budget = self._queryables[role], self._budgets[role]
        while len(pending) < 8 and budget.take(time.monotonic()):
            query = queryable.try_recv()
            if query is None:
                budget.refund()
                return
            pending.append(self._incoming(query, role))

    def _incoming(self, query: zenoh.Query, role: str) -> _Incoming:
        """Decode one query, refusing an oversized payload before a byte of it is copied."""
        payload = query.payload
        size = 0 if payload is None else len(payload)
        cap = wire.HEADER_SIZE + wire.MAX_JSON_BYTES[wire.MsgType.TELEOP_REQ]
        if size > cap:
            return _Incoming(query, role, None, wire.WireError("too_large", f"request of {size} bytes (max {cap})"))
        try:
            _, msg = wire.decode(payload.to_bytes() if payload is not None else b"", wire.MsgType.TELEOP_REQ)
            return _Incoming(query, role, msg.body)
        except wire.WireError as e:
            return _Incoming(query, role, None, e)

    def _answer_safely(self, item: _Incoming) -> None:
        try:
            self._answer_one(item)
        except Exception as e:  # one bad request must never take the teleop channel down
            log.exception("teleop request failed")
            with self._lock:
                self._last_error = f"{type(e).__name__}: {e}"[:200]
            try:
                self._reject(item, TeleopRejected("internal_error", type(e).__name__))
            except Exception:
                log.debug("could not answer a failed request", exc_info=True)

    def _answer_one(self, item: _Incoming) -> None:
        if item.error is not None:
            self._reply(item, None, None, item.error.reason, str(item.error))
            return
        try:
            role = self._authorised_role(item)
            pose = self._goal_pose() if item.body.get("op") == "goal" else _NO_POSE
            req = parse_request(item.body, self.bounds, pose)
            if req.op not in ROLE_OPS[role]:
                raise TeleopRejected("forbidden", f"{req.op} is not allowed to the {role} role "
                                                  f"(it may: {', '.join(sorted(ROLE_OPS[role]))})")
            if req.op != "estop":
                self._limiter.admit(req.client, time.monotonic())
        except TeleopRejected as e:
            self._reject(item, e)
            return
        try:
            if req.op == "status":
                status = wire.json_safe({**self._status(), "teleop": self.health()})
                self._reply(item, req.op, req.seq, None, "ok", {"status": status})
                return
            ok, reason = self._handle(req)
        except Exception as e:
            log.exception("teleop %s failed on %s", "status()" if req.op == "status" else "handler", req)
            self._reject(item, TeleopRejected("handler_error", f"{type(e).__name__}: {e}"), req)
            return
        self._reply(item, req.op, req.seq, None if ok else "refused", str(reason))

    def _authorised_role(self, item: _Incoming) -> str:
        """The role this request may act with: its key's, narrowed to its certificate's when signed."""
        if self._verifier is None:
            return item.role
        try:
            _, cert_role = self._verifier.verify(item.body)
        except AuthError as e:
            raise TeleopRejected("unauthenticated", str(e)) from None
        if cert_role != item.role:
            raise TeleopRejected("forbidden", f"a {cert_role} certificate on the {item.role} key")
        return cert_role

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
        item.query.reply(role_key(self.keys.prefix, item.role),
                         wire.encode(wire.JsonMsg(wire.MsgType.TELEOP_REP, body), self._rep_seq.next()))
        item.query.drop()

    # --- status and supervision ------------------------------------------------------------
    def _supervise(self) -> None:
        """Restart a dead answer thread (it catches per request, so only a bug can kill it)."""
        for role, thread in list(self._answer.items()):
            if self._stop.is_set() or thread.is_alive():
                continue
            with self._lock:
                self._restarts += 1
                n = self._restarts
            log.error("teleop %s answer thread died; restarting it (restart %d)", role, n)
            self._on_event("teleop_restarted", {"restarts": n, "role": role})
            self._answer[role] = self._spawn_answer(role)

    def _publish_status(self) -> None:
        logged: set[str] = set()
        due = time.monotonic()
        while not self._stop.wait(max(0.0, due - time.monotonic())):
            due = max(due + self._period, time.monotonic())  # no catch-up bursts after a stall
            try:
                self._supervise()
                msg = wire.JsonMsg(wire.MsgType.STATUS, wire.json_safe({**self._status(), "teleop": self.health()}))
                self._publisher.put(wire.encode(msg, self._status_seq.next()))
            except Exception as e:  # a bad status() must not stop the stream for good
                with self._lock:
                    self._status_errors += 1
                if type(e).__name__ not in logged:
                    logged.add(type(e).__name__)
                    log.exception("teleop status publication failed; further %s are only counted",
                                  type(e).__name__)
