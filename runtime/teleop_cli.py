"""guidewalk-teleop: send one operator request to a running GuideWalk runtime, or watch its status.

On loopback no credentials are needed. Off loopback (``--endpoint tls/HOST:PORT``) give the client's
``--key``, ``--cert`` and ``--ca`` (``guidewalk-credentials`` makes them): the link is mutual TLS and
every request is signed with that key; the role is the certificate's.

Exit codes: 0 accepted, 1 rejected (the reason is printed), 2 no answer or usage error.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import signal
from pathlib import Path
import sys
import threading
import time
from typing import Any

import zenoh

from drivers import wire
from drivers.zenoh_link import DEFAULT_TELEOP_PORT, Keys, TlsFiles, loopback_endpoint, open_session, request_raw
from runtime.roles import ROLE_OPS, ROLES, role_key

EXIT_ACCEPTED, EXIT_REJECTED, EXIT_NO_ANSWER = 0, 1, 2


def query(session: zenoh.Session, key: str, payload: bytes, timeout_s: float) -> dict[str, Any]:
    """Send one raw request (once: a goal is never repeated); the decoded TELEOP_REP body."""
    body = request_raw(session, key, payload, wire.MsgType.TELEOP_REP, timeout_s)
    if not isinstance(body.get("accepted"), bool) or not isinstance(body.get("reason"), str):
        raise wire.WireError("bad_reply", "TELEOP_REP without accepted/reason")
    return body


def format_status(s: dict[str, Any]) -> str:
    """One readable line from a status dict (keys: state, pose, goal_distance_m, tick_p99_ms, faults)."""
    pose = s.get("pose")
    pose_txt = "(" + ", ".join(_num(v, "{:.2f}") for v in pose) + ")" if isinstance(pose, list) else "-"
    goal = s.get("goal_distance_m")
    goal_txt = f"{_num(goal, '{:.1f}')} m" if goal is not None else "none"
    faults = s.get("faults") or []
    faults_txt = ", ".join(map(str, faults)) if isinstance(faults, list) and faults else "none"
    return (f"state {s.get('state', '-')} | pose {pose_txt} | goal {goal_txt} | "
            f"tick p99 {_num(s.get('tick_p99_ms'), '{:.1f}')} ms | faults: {faults_txt}")


def _num(v: Any, fmt: str) -> str:
    return fmt.format(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else "-"


def _finite(text: str) -> float:
    v = float(text)
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"{text} is not a finite number")
    return v


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="guidewalk-teleop", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--endpoint", default=loopback_endpoint(DEFAULT_TELEOP_PORT),
                   help="the runtime's teleop endpoint (default %(default)s)")
    p.add_argument("--prefix", default="guidewalk", help="key namespace (default %(default)s)")
    p.add_argument("--timeout", type=float, default=3.0, help="seconds to wait for an answer (default %(default)s)")
    p.add_argument("--client", default=f"cli-{os.getpid()}", help="client id (rate limits are per client)")
    p.add_argument("--role", choices=ROLES, default=None,
                   help="the role to ask as (default: the certificate's; on loopback operator, or estop for estop)")
    p.add_argument("--key", type=Path, help="client private key (TLS and request signing)")
    p.add_argument("--cert", type=Path, help="client certificate")
    p.add_argument("--ca", type=Path, help="the robot's CA certificate")
    sub = p.add_subparsers(dest="op", required=True)
    goal = sub.add_parser("goal", help="walk to X Y (m) facing YAW (rad), odometry frame")
    for name in ("x", "y", "yaw"):
        goal.add_argument(name, type=_finite, metavar=name.upper())
    goal.add_argument("--time", type=_finite, dest="time_budget_s", help="time budget in seconds")
    for op, what in (("cancel", "drop the current goal"), ("estop", "emergency stop (latches DAMP)"),
                     ("reset", "clear a latched DAMP (robot still) back to PASSIVE"),
                     ("stand", "stand still"), ("walk", "resume walking"), ("damp", "damp the motors")):
        sub.add_parser(op, help=what)
    status = sub.add_parser("status", help="print the latest status")
    status.add_argument("--follow", action="store_true", help="print a line per update until Ctrl-C")
    return p


def _request_body(args: argparse.Namespace) -> dict[str, Any]:
    body: dict[str, Any] = {"op": args.op, "client": args.client, "seq": 1}
    if args.op == "goal":
        body.update(x=args.x, y=args.y, yaw=args.yaw)
        if args.time_budget_s is not None:
            body["time_budget_s"] = args.time_budget_s
    return body


def _follow(session: zenoh.Session, keys: Keys, timeout_s: float) -> int:
    sub = session.declare_subscriber(keys.status, zenoh.handlers.FifoChannel(16))
    decoder = wire.Decoder("teleop status", wire.MsgType.STATUS)
    start, last, stale_said = time.monotonic(), None, False
    # Ctrl-C sets a flag the loop checks, rather than raising wherever it lands (inside zenoh's calls)
    stop = threading.Event()
    previous = signal.signal(signal.SIGINT, lambda *_: stop.set())
    try:
        while not stop.is_set():
            sample = sub.try_recv()
            out = decoder(sample.payload.to_bytes()) if sample is not None else None
            now = time.monotonic()
            if out is not None:
                print(format_status(out[1].body), flush=True)
                last, stale_said = now, False
                continue
            if last is None and now - start > timeout_s:
                print(f"no status on {keys.status} within {timeout_s:g} s", file=sys.stderr)
                return EXIT_NO_ANSWER
            if last is not None and now - last > 1.0 and not stale_said:
                print(f"(no status update for {now - last:.1f} s)", flush=True)
                stale_said = True
            stop.wait(0.02)
        return EXIT_ACCEPTED
    finally:
        signal.signal(signal.SIGINT, previous)
        sub.undeclare()


def _role(args: argparse.Namespace, signer) -> str:
    """The role to ask as: the certificate's if signed; else --role, or the narrowest that may do the op."""
    if signer is not None:
        if args.role is not None and args.role != signer.role:
            raise ValueError(f"--role {args.role}: the certificate is a {signer.role}'s")
        return signer.role
    if args.role is not None:
        return args.role
    return "estop" if args.op == "estop" else "operator"


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    keys = Keys(args.prefix)
    files = (args.key, args.cert, args.ca)
    try:
        if any(files) and not all(files):
            raise ValueError("--key, --cert and --ca go together")
        tls = TlsFiles(args.ca, args.key, args.cert).validate() if all(files) else None
        signer = None
        if tls is not None:
            from runtime.teleop_auth import RequestSigner

            signer = RequestSigner(args.key, args.cert)
        role = _role(args, signer)
        if args.op not in ROLE_OPS[role]:
            raise ValueError(f"a {role} may not {args.op} (it may: {', '.join(sorted(ROLE_OPS[role]))})")
        session = open_session(connect=[args.endpoint], tls=tls)
    except ValueError as e:  # a malformed --endpoint, missing or unsafe credentials
        print(f"guidewalk-teleop: {e}", file=sys.stderr)
        return EXIT_NO_ANSWER
    try:
        if args.op == "status" and args.follow:
            return _follow(session, keys, args.timeout)
        body = _request_body(args)
        if signer is not None:
            body = signer.sign(body)
        payload = wire.encode(wire.JsonMsg(wire.MsgType.TELEOP_REQ, body), 1)
        try:
            rep = query(session, role_key(args.prefix, role), payload, args.timeout)
        except (TimeoutError, wire.WireError) as e:
            print(f"no answer: {e}", file=sys.stderr)
            return EXIT_NO_ANSWER
        if not rep["accepted"]:
            print(f"rejected: {rep['reason']}", file=sys.stderr)
            return EXIT_REJECTED
        if args.op == "status":
            print(json.dumps(rep.get("status"), indent=2, sort_keys=True))
        else:
            print(f"accepted: {rep['reason']}")
        return EXIT_ACCEPTED
    finally:
        session.close()


if __name__ == "__main__":
    sys.exit(main())
