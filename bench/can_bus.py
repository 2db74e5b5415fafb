"""Bench: CanJointBus full-cycle rate and request->feedback latency for all 14 emulated CAN motors.

The motors run in a separate process (``python -m sim_hw.can_motors``) behind the socketcand server;
the bus talks to it through python-can's socketcand client over loopback TCP, as in simulation.
Run from the repository root:  python bench/can_bus.py [--rates 500 1000] [--seconds 3] [--inprocess]
It also prints the wire budget of the robot's own bus, which no emulator figure can exceed on hardware.
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from drivers.can.bus_manager import CanBusConfig, CanChannelConfig, CanJointBus  # noqa: E402
from drivers.can.codec import frame_wire_time_s  # noqa: E402
from drivers.joint_bus import JointCommand  # noqa: E402
from drivers.robot import ROBOT  # noqa: E402
from sim_hw.can_motors import SocketcandServer  # noqa: E402


@contextmanager
def emulator(inprocess: bool) -> Iterator[int]:
    """The socketcand port of the emulated motors."""
    if inprocess:
        with SocketcandServer() as server:
            yield server.port
        return
    proc = subprocess.Popen([sys.executable, "-m", "sim_hw.can_motors"], cwd=ROOT, stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True)
    try:
        yield int(proc.stdout.readline().split()[1])
    finally:
        proc.stdin.close()
        proc.wait(timeout=5)


def run(port: int, rate_hz: float, seconds: float) -> dict[str, float]:
    bus = CanJointBus(CanBusConfig(channels=(CanChannelConfig.socketcand("127.0.0.1", port),), rate_hz=rate_hz))
    cmd = JointCommand.damping(ROBOT.kd)
    cmd.q[:], cmd.kp[:] = ROBOT.default_q, ROBOT.kp
    bus.start()
    try:
        bus.send(cmd)
        c0, t0 = bus.counters(), time.monotonic()
        while time.monotonic() - t0 < seconds:
            bus.send(cmd)  # the runtime's 50 Hz tick
            time.sleep(0.02)
        c1, dt = bus.counters(), time.monotonic() - t0
        healthy = bus.health().ok
    finally:
        bus.stop()
    sent = c1["sent"] - c0["sent"]
    return {"rate": rate_hz, "achieved": (c1["cycles"] - c0["cycles"]) / dt,
            "lost": (c1["lost"] - c0["lost"]) / max(sent, 1), "late": (c1["late"] - c0["late"]) / max(sent, 1),
            "overruns": c1["overruns"] - c0["overruns"], "p50": c1["latency_p50_us"], "p99": c1["latency_p99_us"],
            "cycle_p50": c1["cycle_p50_us"], "cycle_p99": c1["cycle_p99_us"], "ok": healthy}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rates", type=float, nargs="+", default=[500.0, 1000.0])
    ap.add_argument("--seconds", type=float, default=3.0)
    ap.add_argument("--inprocess", action="store_true", help="run the emulator in a thread of this process")
    ap.add_argument("--quick", action="store_true", help="one rate for half a second: the code path in seconds")
    args = ap.parse_args()
    if args.quick:
        args.rates, args.seconds = [250.0], 0.5
    n = len(ROBOT.joints_on("can"))
    where = "in-process thread" if args.inprocess else "subprocess"
    load = ", ".join(f"{x:.1f}" for x in os.getloadavg())
    print(f"{n} CAN motors, emulator in a {where}, python-can socketcand client over 127.0.0.1; "
          f"{os.cpu_count()} CPUs, load average {load}")
    fd = CanChannelConfig.socketcan("can0")
    wire = fd.cycle_wire_time_s(n)
    print(f"the robot's wire (one CAN-FD bus, 1/2 Mbit/s; {frame_wire_time_s(1e6, 2e6) * 1e6:.1f} us a frame): "
          f"{wire * 1e3:.2f} ms a cycle, at most {CanBusConfig().max_wire_load / wire:.0f} Hz at "
          f"{100 * CanBusConfig().max_wire_load:.0f} % load; the emulator's TCP link has no wire limit")
    print(f"{'target Hz':>9} {'achieved Hz':>11} {'lost %':>7} {'late %':>7} {'overruns':>8} "
          f"{'req->fb p50/p99 us':>19} {'full cycle p50/p99 us':>22} {'health':>6}")
    for rate in args.rates:
        with emulator(args.inprocess) as port:
            r = run(port, rate, args.seconds)
        print(f"{r['rate']:9.0f} {r['achieved']:11.1f} {100 * r['lost']:7.2f} {100 * r['late']:7.2f} "
              f"{r['overruns']:8d} {r['p50']:>9d}/{r['p99']:<9d} {r['cycle_p50']:>11d}/{r['cycle_p99']:<10d} "
              f"{'ok' if r['ok'] else 'NOT OK':>6}")


if __name__ == "__main__":
    main()
