"""Teleop under flood: e-stop latency and the robot's inputs while 4 zenoh sessions hammer the runtime.

Runs ``guidewalk-sim-hw`` and ``guidewalk-run --sim --connect --rig desktop|robot --stand-only`` as two
processes, as on a robot, and attacks the runtime's teleop endpoint from this one. Each round: the robot
stands (in the emulator's harness, so a damped robot hangs still and can be reset), a burst of
requests (status queries, 2000 by default, from 4 sessions; or 1 MB requests back to back) goes out,
and mid-burst an e-stop is sent on the pendant's key. The e-stop latency is from its send to the runtime's send
of the first all-damping (kp = 0) joint command, as the emulator reports the command it applied. Then
``reset`` and ``stand`` for the next round. At the end the runtime's summary.json gives the joint-state
and IMU ages, tick lateness, overruns and faults of the whole run.

Prints one line per round and a summary; writes JSON (and a PNG of the latencies) with ``--out``.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from drivers import wire  # noqa: E402
from drivers.zenoh_link import Keys, free_port, loopback_endpoint, open_session, wait_for_queryable  # noqa: E402
from runtime.roles import role_key  # noqa: E402
from runtime.sim_link import start_emulator  # noqa: E402
from runtime.teleop_cli import query  # noqa: E402

PREFIX = "flood"


def _teleop(session, role: str, body: dict, timeout_s: float = 3.0) -> dict:
    return query(session, role_key(PREFIX, role), wire.encode(wire.JsonMsg(wire.MsgType.TELEOP_REQ, body), 1), timeout_s)


def _status(session) -> dict:
    return _teleop(session, "observer", {"op": "status", "client": f"bench{time.monotonic_ns()}", "seq": 1})["status"]


def _wait_state(session, state: str, timeout_s: float) -> dict:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            st = _status(session)
            if st["state"] == state:
                return st
        except TimeoutError:
            pass
        time.sleep(0.1)
    raise TimeoutError(f"the runtime did not reach {state} within {timeout_s:g} s")


class DampWatch:
    """When the runtime sent the command that put damping on the bus, after ``arm()``: the send stamp of
    the first applied all-damping command (JOINT_STATE bit1), as the emulator reports it (CLOCK_MONOTONIC,
    shared with this process)."""

    def __init__(self, session, keys: Keys):
        self.t_damp: float | None = None
        self.t_applied: float | None = None
        self._armed_at: int | None = None
        self._sub = session.declare_subscriber(keys.joint_state, self._on_state)

    def arm(self) -> None:
        self.t_damp = self.t_applied = None
        self._armed_at = time.monotonic_ns()

    def _on_state(self, sample) -> None:
        if self._armed_at is None:
            return
        try:
            _, msg = wire.decode(sample.payload.to_bytes(), wire.MsgType.JOINT_STATE)
        except wire.WireError:
            return
        if msg.commanded_damping and msg.applied_cmd_stamp_ns >= self._armed_at:
            self.t_damp, self.t_applied = msg.applied_cmd_stamp_ns * 1e-9, msg.applied_at_ns * 1e-9
            self._armed_at = None


def _burst(endpoint: str, kind: str, count: int, sessions: int) -> dict:
    """Fire ``count`` requests from ``sessions`` zenoh sessions without waiting for replies (the attacker)."""
    key = role_key(PREFIX, "operator")
    if kind == "mb":
        payload = wire.encode_frame(wire.MsgType.TELEOP_REQ, 1, 0,
                                    b'{"op":"status","client":"big","seq":1,"pad":"' + b"x" * 1_000_000 + b'"}')
    else:
        payload = wire.encode(wire.JsonMsg(wire.MsgType.TELEOP_REQ, {"op": "status", "client": "flood", "seq": 1}), 1)
    clients = [open_session(connect=[endpoint]) for _ in range(sessions)]
    for c in clients:
        wait_for_queryable(c, key, 10.0)
    replies = {"n": 0}
    lock = threading.Lock()

    def on_reply(_reply) -> None:
        with lock:
            replies["n"] += 1

    def fire(c, n: int) -> None:
        for _ in range(n):
            c.get(key, payload=payload, timeout=1.0, handler=on_reply)

    per = count // len(clients)
    threads = [threading.Thread(target=fire, args=(c, per)) for c in clients]
    print("ready", flush=True)
    sys.stdin.readline()  # go
    t0 = time.monotonic()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    sent_s = time.monotonic() - t0
    time.sleep(1.0)  # replies still coming in
    for c in clients:
        c.close()
    return {"sent": per * len(clients), "send_s": sent_s, "replies": replies["n"], "t0": t0}


class Attacker:
    """The flood from its own process at nice 19: on the robot an attacker's CPU is not the robot's, and in
    one process its GIL would also delay this bench's own e-stop send."""

    def __init__(self, endpoint: str, kind: str, count: int, sessions: int):
        self.proc = subprocess.Popen([sys.executable, __file__, "--attacker", endpoint, kind, str(count), str(sessions)],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        assert self.proc.stdout.readline().strip() == "ready"

    def go(self) -> None:
        self.proc.stdin.write("go\n")
        self.proc.stdin.flush()

    def result(self) -> dict:
        out, _ = self.proc.communicate(timeout=120)
        return json.loads(out.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--attacker"]:
        os.nice(19)
        endpoint, kind, count, sessions = argv[1], argv[2], int(argv[3]), int(argv[4])
        print(json.dumps(_burst(endpoint, kind, count, sessions)), flush=True)
        return 0
    out = run(argv)
    return 0 if out["ok"] else 1


def run(argv: list[str] | None = None) -> dict:
    """The whole bench; returns its figures (``ok``: every e-stop honoured and no stale-input fault)."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--rounds", type=int, default=10, help="e-stops under flood (default %(default)s)")
    p.add_argument("--requests", type=int, default=2000, help="requests per burst (default %(default)s)")
    p.add_argument("--sessions", type=int, default=4)
    p.add_argument("--mb-rounds", type=int, default=2, help="rounds with 1 MB requests instead (default %(default)s)")
    p.add_argument("--quick", action="store_true", help="2 rounds of 400 requests and one 1 MB round: the code path in seconds")
    p.add_argument("--out", type=Path, default=None, help="write flood.json and flood.png here")
    p.add_argument("--rig", choices=("desktop", "robot"), default="desktop",
                   help="the runtime's watchdogs: the desktop rig's slack (default) or the robot's own (50 ms)")
    args = p.parse_args(argv)
    if args.quick:
        args.rounds, args.requests, args.mb_rounds = 2, 400, 1

    tmp = Path(tempfile.mkdtemp(prefix="teleop_flood_"))
    teleop_ep = loopback_endpoint(free_port())
    # the emulator child, waited for as guidewalk-run waits for its own (harness on, dies with this process)
    link = start_emulator("flat", 0, 0.0, PREFIX, extra_args=[
        "--motor-timeout-ms", "600" if args.rig == "desktop" else "100"], wait_s=60.0)
    emu_ep, emu_session, keys = link.endpoint, link.session, link.keys
    run = None
    try:
        run = subprocess.Popen([sys.executable, "-m", "runtime.cli", "--sim", "--connect", emu_ep, "--prefix", PREFIX,
                                "--rig", args.rig, "--stand-only", "--no-status", "--teleop-endpoint", teleop_ep,
                                "--duration", "3600", "--out", str(tmp / "run")], stdout=subprocess.DEVNULL,
                               stderr=subprocess.PIPE, text=True)
        operator = open_session(connect=[teleop_ep])
        watch = DampWatch(emu_session, keys)
        _wait_state(operator, "STAND", 60)
        time.sleep(1.5)  # the runtime lets the harness go 0.5 s after its first STAND: hang it back after that
        rows = []
        kinds = ["quiet"] + ["requests"] * args.rounds + ["mb"] * args.mb_rounds  # quiet: the baseline
        for i, kind in enumerate(kinds):
            _wait_state(operator, "STAND", 30)
            link.control("engage_harness")
            time.sleep(0.5)
            before = _status(operator)
            count = {"requests": args.requests, "mb": 20, "quiet": 0}[kind]
            attacker = Attacker(teleop_ep, kind, count, args.sessions) if count else None
            if attacker is not None:
                attacker.go()
                time.sleep(0.3 if kind == "requests" else 0.1)  # mid-burst
            watch.arm()
            t_send = time.monotonic()
            rep = _teleop(operator, "estop", {"op": "estop", "client": "pendant", "seq": i})
            t_reply = time.monotonic()
            result = attacker.result() if attacker is not None else {"sent": 0, "send_s": 0.0, "replies": 0}
            after = _wait_state(operator, "DAMP", 2.0)  # latched by the tick after the e-stop; its input ages:
            # the last 2 s, burst included
            answered = after["teleop"]["answered"] - before["teleop"]["answered"]
            latency = None if watch.t_damp is None else (watch.t_damp - t_send) * 1e3
            row = {"round": i, "kind": kind, "estop_accepted": rep["accepted"], "estop_to_damp_ms": latency,
                   "estop_reply_ms": (t_reply - t_send) * 1e3, "sent": result["sent"], "send_s": result["send_s"],
                   "replies": result["replies"], "answered_by_runtime": answered,
                   "absorbed_per_s": result["sent"] / max(result["send_s"], 1e-6),
                   "state_after": after["state"], "faults": after["faults"],
                   "input_age_max_ms": after["input_age_max_ms"]}
            rows.append(row)
            print(f"round {i} ({kind}): e-stop -> damping on the bus {latency if latency is None else round(latency, 2)} ms, "
                  f"reply {row['estop_reply_ms']:.1f} ms; {row['sent']} sent in {row['send_s'] * 1e3:.0f} ms, "
                  f"runtime answered {answered}, state {after['state']}, oldest joint state / IMU over the burst "
                  f"{after['input_age_max_ms']['joint_state']} / {after['input_age_max_ms']['imu']} ms", flush=True)
            time.sleep(1.0)  # the robot hangs still in the harness
            deadline = time.monotonic() + 10
            while not (r := _teleop(operator, "operator", {"op": "reset", "client": "bench", "seq": i}))["accepted"]:
                assert time.monotonic() < deadline, f"reset refused: {r['reason']}"
                time.sleep(0.3)
            _wait_state(operator, "PASSIVE", 5)
            _teleop(operator, "operator", {"op": "stand", "client": "bench2", "seq": i})
        operator.close()
    finally:
        if run is not None and run.poll() is None:
            run.send_signal(2)
            try:
                run.wait(timeout=30)
            except subprocess.TimeoutExpired:
                run.kill()
        link.close()
    summary = json.loads((tmp / "run" / "summary.json").read_text())
    flooded = [r for r in rows if r["kind"] != "quiet"]
    lat = np.array([r["estop_to_damp_ms"] for r in flooded if r["estop_to_damp_ms"] is not None])
    quiet = next(r for r in rows if r["kind"] == "quiet")
    stale = [f for f in summary["faults"] if f.startswith("stale input")]
    out = {
        "rounds": rows,
        "estop_to_damp_ms": {"p50": float(np.percentile(lat, 50)), "p99": float(np.percentile(lat, 99)),
                             "max": float(lat.max()), "n": int(len(lat)), "missed": len(flooded) - int(len(lat))},
        "quiet_estop_to_damp_ms": quiet["estop_to_damp_ms"],
        "input_age_max_ms": {"quiet": quiet["input_age_max_ms"],
                             "flood": {k: max(r["input_age_max_ms"][k] for r in flooded) for k in ("joint_state", "imu")}},
        "absorbed_per_s": float(np.median([r["absorbed_per_s"] for r in rows if r["kind"] == "requests"])),
        "stale_input_faults": stale, "faults": summary["faults"], "overruns": summary["overruns"],
        "lateness_ms": summary["lateness_ms"], "input_age_ms": summary["input_age_ms"], "rig": args.rig,
    }
    ja, ia = summary["input_age_ms"]["joint_state"], summary["input_age_ms"]["imu"]
    print(f"e-stop -> damping on the bus under flood: p50 {out['estop_to_damp_ms']['p50']:.2f} ms, "
          f"p99 {out['estop_to_damp_ms']['p99']:.2f} ms, max {out['estop_to_damp_ms']['max']:.2f} ms "
          f"({len(lat)} of {len(flooded)} rounds; quiet baseline {quiet['estop_to_damp_ms']} ms); "
          f"requests absorbed {out['absorbed_per_s']:.0f}/s")
    fa, qa = out["input_age_max_ms"]["flood"], out["input_age_max_ms"]["quiet"]
    print(f"oldest input a tick used: joint state {fa['joint_state']} ms under flood vs {qa['joint_state']} ms quiet "
          f"(x{fa['joint_state'] / max(qa['joint_state'], 1e-3):.2f}), IMU {fa['imu']} vs {qa['imu']} ms")
    print(f"runtime over the run: joint-state age p99 {ja['p99']} ms max {ja['max']} ms, IMU age p99 {ia['p99']} ms "
          f"max {ia['max']} ms, tick lateness p99 {summary['lateness_ms']['p99']} ms, overruns {summary['overruns']}, "
          f"stale-input faults {len(stale)}")
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "flood.json").write_text(json.dumps(out, indent=1))
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(6, 3))
        ax.bar(range(len(rows)), [r["estop_to_damp_ms"] or 0 for r in rows], color="#3b6ea8")
        ax.axhline(20.0, color="#c0392b", ls="--", label="one tick (20 ms)")
        ax.set_xlabel("round")
        ax.set_ylabel("e-stop -> damping [ms]")
        ax.legend()
        fig.tight_layout()
        fig.savefig(args.out / "flood.png", dpi=110)
        plt.close(fig)
    out["ok"] = len(lat) == len(flooded) and not stale
    return out


if __name__ == "__main__":
    sys.exit(main())
