"""Soak: ``guidewalk-run --sim --rig desktop`` walking goals set over teleop in a loop, for 30 minutes.

The bench is the operator: whenever the robot stands, it sends the next corner of a square around
the start (each corner's yaw along the next side) on the operator's key, and it samples the
runtime's resident memory (and its flight recorder's process) every second. At the end the
runtime's summary.json gives overruns, faults and lateness of the whole run.

Figures: RSS growth after the first minute (goal < 5 MB), goals sent / reached / timed out, faults,
overruns. Writes soak.json and soak.png (RSS over time, goals marked) to ``--out``.
Run: python bench/teleop_soak.py [--minutes 30] [--quick]
"""
from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from drivers import wire  # noqa: E402
from drivers.zenoh_link import free_port, loopback_endpoint, open_session  # noqa: E402
from runtime.roles import role_key  # noqa: E402
from runtime.teleop_cli import query  # noqa: E402

PREFIX = "guidewalk"
SIDE_M = 1.5
WARM_UP_S = 60.0  # RSS growth counts from here: imports, JIT and the first allocations are done by then


def rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def children(pid: int) -> list[int]:
    try:
        return [int(c) for t in Path(f"/proc/{pid}/task").iterdir()
                for c in (t / "children").read_text().split()]
    except OSError:
        return []


def recorder_pid(pid: int) -> int | None:
    for c in children(pid):
        try:
            if b"runtime.recorder_process" in Path(f"/proc/{c}/cmdline").read_bytes():
                return c
        except OSError:
            continue
    return None


class Operator:
    def __init__(self, endpoint: str):
        self.session = open_session(connect=[endpoint])
        self.seq = 0

    def ask(self, role: str, body: dict, timeout_s: float = 3.0) -> dict:
        self.seq += 1
        # one client name per role: the server's per-client interval would refuse a goal right after a status
        msg = wire.JsonMsg(wire.MsgType.TELEOP_REQ, {"client": f"soak-{role}", "seq": self.seq, **body})
        return query(self.session, role_key(PREFIX, role), wire.encode(msg, self.seq), timeout_s)

    def status(self) -> dict | None:
        try:
            return self.ask("observer", {"op": "status"})["status"]
        except (TimeoutError, KeyError, RuntimeError, wire.WireError):
            return None


def corners(x0: float, y0: float, yaw0: float) -> list[tuple[float, float, float]]:
    """The square's corners in the odometry frame, walked anticlockwise from the start pose."""
    out = []
    for k in range(1, 5):
        fx, fy = [(1, 0), (1, 1), (0, 1), (0, 0)][k - 1]
        dx, dy = SIDE_M * fx, SIDE_M * fy
        x = x0 + dx * math.cos(yaw0) - dy * math.sin(yaw0)
        y = y0 + dx * math.sin(yaw0) + dy * math.cos(yaw0)
        out.append((x, y, math.remainder(yaw0 + k * math.pi / 2, 2 * math.pi)))
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--minutes", type=float, default=30.0)
    p.add_argument("--quick", action="store_true", help="50 s: one goal, growth from 20 s: the code path")
    p.add_argument("--scene", default="flat")
    p.add_argument("--config", type=Path, default=None, help="runtime config JSON")
    p.add_argument("--out", type=Path, default=Path("runs/bench_soak"))
    args = p.parse_args(argv)
    duration = 50.0 if args.quick else args.minutes * 60.0
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "run" / "latch.json").unlink(missing_ok=True)
    endpoint = loopback_endpoint(free_port())
    cmd = [sys.executable, "-m", "runtime.cli", "--sim", "--rig", "desktop", "--scene", args.scene,
           "--duration", str(duration), "--no-status", "--teleop-endpoint", endpoint, "--out", str(args.out / "run"),
           *(["--config", str(args.config)] if args.config else [])]
    run = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    op = Operator(endpoint)
    t0 = time.monotonic()
    samples: list[dict] = []
    goals: list[dict] = []
    route: list[tuple[float, float, float]] = []
    walking = False
    stand_since: float | None = None
    try:
        while run.poll() is None:
            now = time.monotonic() - t0
            st = op.status()
            rec = recorder_pid(run.pid)
            samples.append({"t": round(now, 1), "rss_mb": rss_mb(run.pid), "recorder_rss_mb": rss_mb(rec) if rec else None,
                            "state": st and st["state"], "overruns": st and st["overruns"]})
            if st is not None:
                if st["state"] == "WALK":
                    walking, stand_since = True, None
                elif st["state"] == "STAND":
                    stand_since = stand_since or now
                    if walking:  # the last goal ended: reached (near it) or out of time
                        walking = False
                        d = st.get("goal_distance_m")
                        goals[-1].update(ended_s=round(now, 1), distance_m=d)
                    free = now - stand_since > 1.0 and now < duration - 25.0 and not (args.quick and goals)
                    if free and (not goals or "ended_s" in goals[-1]):
                        if not route:
                            route = corners(*st["pose"])
                        x, y, yaw = route[len(goals) % 4]
                        try:
                            rep = op.ask("operator", {"op": "goal", "x": x, "y": y, "yaw": yaw})
                        except (TimeoutError, wire.WireError) as e:
                            rep = {"accepted": False, "reason": f"no answer: {e}"}
                        if not rep.get("accepted"):
                            print(f"\ngoal refused: {rep.get('reason')}", flush=True)
                        goals.append({"sent_s": round(now, 1), "goal": [round(x, 3), round(y, 3), round(yaw, 3)],
                                      "accepted": rep.get("accepted"), "reason": rep.get("reason")})
                elif st["state"] == "DAMP":
                    walking = False
            rss = samples[-1]["rss_mb"]
            print(f"\r t {now:6.0f}/{duration:.0f} s | {st and st['state']} | goals {len(goals)} | "
                  f"RSS {rss or 0:6.1f} MB | overruns {st and st['overruns']}   ", end="", flush=True)
            time.sleep(1.0)
    finally:
        if run.poll() is None:
            run.terminate()
        _, err = run.communicate(timeout=120)
        op.session.close()
    print()
    summary_path = args.out / "run" / "summary.json"
    if not summary_path.exists():
        sys.exit(f"guidewalk-run ended without a summary: {err[-2000:]}")
    s = json.loads(summary_path.read_text())
    warm_up = 20.0 if args.quick else WARM_UP_S
    out = figures(samples, goals, s, warm_up)
    (args.out / "soak.json").write_text(json.dumps({**out, "samples": samples, "goals_detail": goals}, indent=1))
    plot(samples, goals, args.out / "soak.png", warm_up)
    g = out["goals"]
    print(f"RSS after {warm_up:g} s: {out['rss_at_warm_up_mb']} MB -> end {out['rss_end_mb']} MB "
          f"(growth {out['rss_growth_mb']} MB, max {out['rss_max_mb']} MB; goal: growth < 5 MB); "
          f"recorder process growth {out['recorder_rss_growth_mb']} MB")
    print(f"goals sent {g['sent']}, reached {g['reached']}, ended out of reach {g['not_reached']}; faults {s['faults']}; "
          f"overruns {s['overruns']} of {s['ticks']} ticks; lateness p99 {s['lateness_ms']['p99']} ms, "
          f"max {s['lateness_ms']['max']} ms; stop: {s['stop_reason']}")
    print(json.dumps(out))
    return 0


def figures(samples: list[dict], goals: list[dict], s: dict, warm_up: float) -> dict:
    def at(key: str, t: float) -> float | None:
        vals = [x[key] for x in samples if x["t"] >= t and x[key] is not None]
        return vals[0] if vals else None

    def last(key: str) -> float | None:
        """The last sample while the runtime still answered: its shutdown (the run folder's plots) is not
        the run's memory."""
        vals = [x[key] for x in samples if x[key] is not None and x["state"] is not None]
        return vals[-1] if vals else None

    def growth(key: str) -> float | None:
        a, b = at(key, warm_up), last(key)
        return None if a is None or b is None else round(b - a, 2)

    reached = [g for g in goals if g.get("distance_m") is not None and g["distance_m"] < 0.35]
    ended = [g for g in goals if "ended_s" in g]
    return {"seconds": samples[-1]["t"] if samples else 0, "warm_up_s": warm_up, "rss_at_warm_up_mb": at("rss_mb", warm_up),
            "rss_end_mb": last("rss_mb"), "rss_growth_mb": growth("rss_mb"),
            "rss_max_mb": max((x["rss_mb"] for x in samples if x["rss_mb"] and x["state"] is not None), default=None),
            "recorder_rss_growth_mb": growth("recorder_rss_mb"),
            "goals": {"sent": len(goals), "reached": len(reached), "not_reached": len(ended) - len(reached)},
            "faults": s["faults"], "overruns": s["overruns"], "ticks": s["ticks"], "lateness_ms": s["lateness_ms"],
            "stop_reason": s["stop_reason"], "recorder": s.get("recorder")}


def plot(samples: list[dict], goals: list[dict], path: Path, warm_up: float) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    samples = [x for x in samples if x["state"] is not None]  # the run, not its shutdown
    t = [x["t"] for x in samples if x["rss_mb"]]
    fig, ax = plt.subplots(figsize=(8, 3.5))
    ax.plot(t, [x["rss_mb"] for x in samples if x["rss_mb"]], label="guidewalk-run")
    rec = [(x["t"], x["recorder_rss_mb"]) for x in samples if x["recorder_rss_mb"]]
    if rec:
        ax.plot(*zip(*rec), label="flight recorder process")
    for g in goals:
        ax.axvline(g["sent_s"], color="0.85", lw=0.6, zorder=0)
    ax.axvline(warm_up, color="#c0392b", ls="--", lw=0.8, label=f"growth counted from {warm_up:g} s")
    ax.set_xlabel("time [s] (grey: a goal sent over teleop)")
    ax.set_ylabel("resident memory [MB]")
    ax.set_title(f"soak: {len(goals)} teleop goals")
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
