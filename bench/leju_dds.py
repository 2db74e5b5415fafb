"""The Leju DDS bus against the emulated hardware node (``guidewalk-sim-hw --leju-dds``), on loopback.

1. Command-to-state round trip at 1 kHz: a client publishes ``/rt/joint_cmd`` every millisecond with
   the robot hung in the harness, every joint held except one wrist joint, whose feed-forward torque
   steps through eight levels; the emulator applies it in its 1 kHz PD and its ``/rt/joint_state``
   reports the applied torque, so each state names the newest command it reflects. p50/p99 of
   (state received - that command written), commands lost (written vs. accepted by the node) and
   joint states lost (published by the node vs. received, through a 64-deep reader).
2. Publish cost per 28-joint JointCmd: our hand-packed XCDR1 against cyclonedds' generic serialiser,
   and a zenoh put of the same 1204 bytes, in the same run (ratios).
3. The runtime's tick lateness and send time with this bus, beside the zenoh bus in the same run
   (``guidewalk-run --sim --stand-only`` for N seconds each).
4. With ``--hil``: the shipped student through the DDS bus to a 5 m goal on ``flat`` and on ``detour``
   (desktop rig), standing 10 s after it; the summaries go in the JSON.

Prints the figures and writes ``leju_dds.json`` and ``leju_dds.png`` (round-trip histogram) to ``--out``.
Run: python bench/leju_dds.py [--seconds 20] [--hil] [--quick]
"""
from __future__ import annotations

import sys as _sys
from pathlib import Path as _Path

_sys.path[0] = str(_Path(__file__).resolve().parents[1])  # bench/perception.py would shadow the package

import argparse
import bisect
import json
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from bench._hil import run_sim
from drivers.leju import messages as m
from drivers.leju.bus import LejuEndpoints
from drivers.leju.domain import DdsConfig, free_domain_id
from drivers.leju.joint_map import VendorJointMap
from drivers.robot import ROBOT
from drivers.zenoh_link import Keys, free_port, loopback_endpoint, open_session, realtime_publisher, request

PROBE_JOINT = ROBOT.joint_names.index("zarm_l7_joint")  # wrist pitch: light, and 12 N·m of effort
LEVELS = np.arange(8) - 3.5  # N·m, 1 N·m apart against the emulator's 0.1 N·m torque noise


def _pct(values, qs=(50, 99)) -> dict:
    a = np.asarray(values, dtype=float)
    return {f"p{q}": round(float(np.percentile(a, q)), 4) for q in qs} | {"max": round(float(a.max()), 4)}


def round_trip(seconds: float, out: Path) -> dict:
    domain, endpoint = free_domain_id(), loopback_endpoint(free_port())
    emu = subprocess.Popen([sys.executable, "-m", "sim_hw.cli", "--scene", "flat", "--harness", "--endpoint", endpoint,
                            "--leju-dds", "--dds-domain", str(domain), "--quiet"],
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    session = open_session(connect=[endpoint])
    try:
        e = LejuEndpoints(DdsConfig(domain))
        from cyclonedds.qos import Policy, Qos
        from cyclonedds.sub import DataReader

        states = DataReader(e.participant, e.topic(m.TOPIC_JOINT_STATE, m.JointState),
                            qos=Qos(Policy.Reliability.BestEffort, Policy.History.KeepLast(64)))
        hw = e.reader(m.TOPIC_HARDWARE_STATE, m.StringData)
        writer = e.writer(m.TOPIC_JOINT_CMD, m.JointCmd, reliable=True)
        deadline = time.monotonic() + 30
        while not any(s.data == "ready_ok" for s in hw.take(N=4) if hasattr(s, "data")):
            if time.monotonic() > deadline:
                raise SystemExit("the emulated node never reported ready_ok")
            time.sleep(0.05)
        jm = VendorJointMap.build()
        probe = int(jm.from_vendor[PROBE_JOINT])
        kp, kd = ROBOT.hold_kp.copy(), ROBOT.hold_kd.copy()
        kp[PROBE_JOINT] = kd[PROBE_JOINT] = 0.0
        z = [0.0] * 28
        vendor = jm.to_vendor_order
        q_t, kp_t, kd_t = vendor(ROBOT.default_q).tolist(), vendor(kp).tolist(), vendor(kd).tolist()
        received: list[tuple[int, int, float]] = []  # (perf ns received, header Unix ns, probe torque)
        draining = threading.Event()
        draining.set()

        def drain() -> None:  # its own thread: the 1 kHz command loop must not wait for the states
            while draining.is_set():
                for s in states.take(N=64):
                    if hasattr(s, "tau"):
                        received.append((time.perf_counter_ns(), m.header_ns(s), float(s.tau[probe])))
                time.sleep(0.0003)

        reader = threading.Thread(target=drain, daemon=True)
        reader.start()
        t_before, before = _status(session)
        sent_at: list[int] = []  # write time of command k (level k % 8)
        t0 = time.perf_counter_ns()
        k = 0
        while (time.perf_counter_ns() - t0) < seconds * 1e9:
            due = t0 + k * 1_000_000
            while time.perf_counter_ns() < due:
                time.sleep(0.0002)
            tau = list(z)
            tau[probe] = float(LEVELS[k % 8])
            sec, ns = m.header_now()
            sent_at.append(time.perf_counter_ns())
            writer.write(m.JointCmd(sec, ns, q_t, z, tau, kp_t, kd_t, [2] * 28))
            k += 1
        time.sleep(0.05)  # the last commands reach the node
        t_after, after = _status(session)
        time.sleep(0.05)
        draining.clear()
        reader.join()
    finally:
        session.close()
        emu.terminate()
        emu.wait(timeout=10)
    rtt_ms = []
    for recv, _, torque in received:
        if recv > sent_at[-1] + 8_000_000:  # after the last command: nothing new to reflect
            continue
        level = int(np.argmin(np.abs(LEVELS - torque)))
        i = bisect.bisect_left(sent_at, recv) - 1  # the newest command written before this state arrived
        j = i - ((i - level) % 8)  # ... of that level (eight commands apart: unambiguous up to 8 ms)
        if j >= 20:
            rtt_ms.append((recv - sent_at[j]) / 1e6)
    in_window = sum(1 for _, stamp, _ in received if t_before <= stamp <= t_after)
    accepted = after["commands"]["accepted"] - before["commands"]["accepted"]
    published = after["published"]["state"] - before["published"]["state"]
    fig = out / "leju_dds.png"
    _histogram(rtt_ms, fig)
    return {"commands_sent": k, "commands_accepted": accepted, "command_loss": round(1 - accepted / k, 5),
            "states_published": published, "states_received": in_window,
            "state_loss": round(max(0.0, 1 - in_window / max(published, 1)), 5),
            "round_trip_ms": _pct(rtt_ms), "round_trip_samples": len(rtt_ms), "histogram_png": str(fig)}


def _status(session) -> tuple[int, dict]:
    """The emulated node's report, and the Unix time (ns) it was taken at (the midpoint of the query)."""
    t0 = time.time_ns()
    rep = request(session, Keys().sim_control, {"op": "status"})["leju"]
    return (t0 + time.time_ns()) // 2, rep


def _histogram(rtt_ms: list[float], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.2))
    ax.hist(np.clip(rtt_ms, 0, 8), bins=80, color="#3a7")
    ax.set_xlabel("command -> joint state reflecting it (ms)")
    ax.set_ylabel("samples")
    ax.set_yscale("log")
    ax.set_title("Leju DDS bus: 1 kHz round trip through the emulated node")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def publish_cost(n: int) -> dict:
    """Per 28-joint command (us): the whole DDS write (our XCDR1 packing inside), the packing alone
    against cyclonedds' generic serialiser, and a zenoh put of the same 1204 bytes."""
    import zenoh
    from cyclonedds.idl import IdlStruct

    e = LejuEndpoints(DdsConfig(free_domain_id()))
    writer = e.writer(m.TOPIC_JOINT_CMD, m.JointCmd, reliable=True)
    _reader = e.reader(m.TOPIC_JOINT_CMD, m.JointCmd)  # a matched reader, as the node is  # noqa: F841
    q = list(np.linspace(-1, 1, 28))
    sample = m.JointCmd(1, 2, q, q, q, q, q, [2] * 28)
    ep = loopback_endpoint(free_port())
    a, b = open_session(listen=[ep]), open_session(connect=[ep])
    sub = b.declare_subscriber("bench/leju", zenoh.handlers.RingChannel(1))
    pub = realtime_publisher(a, "bench/leju")
    payload = sample.serialize()
    time.sleep(0.5)
    out = {}
    for name, fn in (("dds_write", lambda: writer.write(sample)), ("zenoh_put", lambda: pub.put(payload))):
        ts = []
        for _ in range(n):
            t0 = time.perf_counter_ns()
            fn()
            ts.append((time.perf_counter_ns() - t0) / 1e3)
            time.sleep(0.001)  # at a control loop's pace, not a hot loop's
        out[name] = _pct(ts)
    for name, fn in (("serialize_fast", sample.serialize), ("serialize_generic", lambda: IdlStruct.serialize(sample))):
        ts = []  # CPU work alone: back to back, best of 5 rounds of n/5 (the machine is shared)
        for _ in range(5):
            t0 = time.perf_counter_ns()
            for _ in range(max(n // 5, 1)):
                fn()
            ts.append((time.perf_counter_ns() - t0) / 1e3 / max(n // 5, 1))
        out[name] = {"p50": round(float(min(ts)), 2)}
    sub.undeclare()
    a.close()
    b.close()
    out["generic_over_fast_p50"] = round(out["serialize_generic"]["p50"] / out["serialize_fast"]["p50"], 2)
    out["dds_over_zenoh_p50"] = round(out["dds_write"]["p50"] / out["zenoh_put"]["p50"], 2)
    return out


def runtime_ticks(seconds: float, out: Path, buses: tuple[str, ...] = ("zenoh", "leju")) -> dict:
    res = {}
    for bus in buses:
        s = run_sim(["--bus", bus, "--scene", "flat", "--stand-only", "--duration", str(seconds)], out / f"runtime_{bus}")
        res[bus] = {k: s[k] for k in ("ticks", "overruns", "lateness_ms", "send_ms", "sensor_to_command_ms")}
        res[bus]["faults"] = s["faults"]
    if "zenoh" not in res:
        return res
    res["lateness_p99_leju_over_zenoh"] = round(res["leju"]["lateness_ms"]["p99"] / max(res["zenoh"]["lateness_ms"]["p99"], 1e-6), 2)
    res["send_p99_leju_over_zenoh"] = round(res["leju"]["send_ms"]["p99"] / max(res["zenoh"]["send_ms"]["p99"], 1e-6), 2)
    return res


def hil(out: Path) -> dict:
    res = {}
    for scene, params in (("flat", None), ("detour", None)):  # detour: the scene's default layout
        args = ["--bus", "leju", "--rig", "desktop", "--scene", scene, "--goal", "5,0,0", "--duration", "60",
                "--stand-after-goal", "10"]
        s = run_sim(args + (["--scene-params", params] if params else []), out / f"hil_{scene}")
        events = json.loads((out / f"hil_{scene}" / "events.json").read_text())
        stood_s = next((ev["seconds"] for ev in events if ev["kind"] == "stood_after_goal"), None)
        res[scene] = {"goal_reached": s["goal_reached"], "time_to_goal_s": s["time_to_goal_s"], "fell": s["fell"],
                      "final_state": s["final_state"], "stood_after_goal_s": stood_s, "faults": s["faults"],
                      "overruns": s["overruns"], "lateness_ms": s["lateness_ms"], "joint_bus": s["joint_bus"],
                      "min_obstacle_distance_m": s.get("min_obstacle_distance_m")}
    return res


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seconds", type=float, default=20.0, help="round-trip window and each runtime run")
    p.add_argument("--hil", action="store_true", help="also walk the shipped student to 5 m on flat and detour")
    p.add_argument("--out", type=Path, default=Path("runs/bench_leju_dds"))
    p.add_argument("--quick", action="store_true", help="2 s windows, 200 publishes: the code path in seconds")
    args = p.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    seconds = 2.0 if args.quick else args.seconds
    rt = round_trip(seconds, args.out)
    print(f"round trip at 1 kHz ms: p50 {rt['round_trip_ms']['p50']:.3f}  p99 {rt['round_trip_ms']['p99']:.3f}  "
          f"max {rt['round_trip_ms']['max']:.3f} ({rt['round_trip_samples']} samples)")
    print(f"commands: sent {rt['commands_sent']}, accepted {rt['commands_accepted']} (not applied {rt['command_loss']:.4%}: "
          "the node keeps the newest only); "
          f"states: published {rt['states_published']}, received {rt['states_received']} (loss {rt['state_loss']:.4%})")
    pc = publish_cost(200 if args.quick else 2000)
    print(f"publish us per 28-joint JointCmd: DDS write p50 {pc['dds_write']['p50']:.1f} p99 {pc['dds_write']['p99']:.1f} "
          f"(zenoh put of the same bytes p50 {pc['zenoh_put']['p50']:.1f}: {pc['dds_over_zenoh_p50']}x); serialise p50 "
          f"{pc['serialize_fast']['p50']:.1f} packed by hand, {pc['serialize_generic']['p50']:.1f} by cyclonedds "
          f"({pc['generic_over_fast_p50']}x)")
    ticks = runtime_ticks(3.0, args.out, ("leju",)) if args.quick else runtime_ticks(seconds, args.out)
    for bus in [b for b in ("zenoh", "leju") if b in ticks]:
        t = ticks[bus]
        print(f"runtime [{bus}]: ticks {t['ticks']}, overruns {t['overruns']}, lateness ms p50 {t['lateness_ms']['p50']:.3f} "
              f"p99 {t['lateness_ms']['p99']:.3f} max {t['lateness_ms']['max']:.3f}; send ms p50 {t['send_ms']['p50']:.3f} "
              f"p99 {t['send_ms']['p99']:.3f}; sensor-to-command p99 {t['sensor_to_command_ms']['p99']:.2f}")
    if "zenoh" in ticks:
            print(f"leju / zenoh: tick lateness p99 {ticks['lateness_p99_leju_over_zenoh']}x, send p99 {ticks['send_p99_leju_over_zenoh']}x")
    result = {"round_trip": rt, "publish_cost_us": pc, "runtime": ticks}
    if args.hil and not args.quick:
        result["hil"] = hil(args.out)
        for scene, h in result["hil"].items():
            print(f"HIL [{scene}]: goal reached {h['goal_reached']} in {h['time_to_goal_s']} s, fell {h['fell']}, "
                  f"stood {h['stood_after_goal_s']} s after it, faults {h['faults']}")
    (args.out / "leju_dds.json").write_text(json.dumps(result, indent=1))
    print(json.dumps(result))


if __name__ == "__main__":
    main()
