"""Livox path benchmark: codec, loopback receiver throughput, emulated ray casting, real-time point rate.

Run from the repo root: ``python -m bench.livox`` (about 20 s). Loopback only (127.0.0.1, OS-chosen ports).
"""
from __future__ import annotations

import sys as _sys
from pathlib import Path as _Path

_sys.path[0] = str(_Path(__file__).resolve().parents[1])  # bench/perception.py would shadow the package

import argparse
import socket
import time

import mujoco
import numpy as np

from drivers.livox import DataType, LivoxReceiver, decode, encode_imu, encode_points
from sim_hw.lidar import DEFAULT_POINT_RATE, NATIVE_POINT_RATE, LivoxUdpSender, Mid360Emulator, RayCaster, ScanPattern

# A stand-in emulator scene: floor, walls and clutter in group 0 (world, as in sim_hw.mjcf); a
# robot-sized cluster of 30 capsules in group 1 around the sensor that the rays must skip.
_ROBOT = "".join(
    f'<geom type="capsule" size="0.05 0.15" group="1" '
    f'pos="{0.15 * np.cos(a):.3f} {0.15 * np.sin(a):.3f} {0.2 + 0.03 * i:.3f}"/>'
    for i, a in enumerate(np.linspace(0, 2 * np.pi, 30, endpoint=False)))
_CLUTTER = "".join(
    f'<geom type="box" size="0.3 0.3 {0.2 + 0.1 * (i % 5):.1f}" group="0" '
    f'pos="{3 * np.cos(i):.2f} {3 * np.sin(i) + 2:.2f} 0.3"/>'
    for i in range(12))
SCENE = f"""<mujoco><worldbody>
<geom type="plane" size="0 0 1" group="0"/>
<geom type="box" size="0.1 8 2" pos="8 0 2" group="0"/><geom type="box" size="0.1 8 2" pos="-8 0 2" group="0"/>
<geom type="box" size="8 0.1 2" pos="0 8 2" group="0"/><geom type="box" size="8 0.1 2" pos="0 -8 2" group="0"/>
{_CLUTTER}
<body name="robot" pos="0 0 0.5"><freejoint/>{_ROBOT}<site name="lidar" pos="0.13 0 0.35" euler="180 14 0"/></body>
</worldbody></mujoco>"""
HFIELD_SCENE = f"""<mujoco><asset><hfield name="terrain" nrow="200" ncol="200" size="10 10 0.3 0.1"/></asset>
<worldbody><geom type="hfield" hfield="terrain" group="0"/>
<body name="robot" pos="0 0 0.5"><freejoint/>{_ROBOT}<site name="lidar" pos="0.13 0 0.35" euler="180 14 0"/></body>
</worldbody></mujoco>"""


def bench_decode(repeats: int) -> None:
    rng = np.random.default_rng(0)
    xyz = rng.uniform(-20, 20, (96, 3))
    for dt in (DataType.CARTESIAN_HIGH, DataType.CARTESIAN_LOW, DataType.SPHERICAL):
        pkt = encode_points(xyz, 10**9, 4750, data_type=dt)
        t = time.perf_counter()
        for _ in range(repeats):
            decode(pkt)
        print(f"decode type {int(dt)} ({len(pkt)} B): {(time.perf_counter() - t) / repeats * 1e6:6.1f} us/packet")
    pkt = encode_imu(np.zeros(3), np.array([0, 0, 1.0]), 10**9)
    t = time.perf_counter()
    for _ in range(repeats):
        decode(pkt)
    print(f"decode IMU    ({len(pkt)} B): {(time.perf_counter() - t) / repeats * 1e6:6.1f} us/packet")
    t = time.perf_counter()
    for i in range(repeats):
        encode_points(xyz, 10**9 + i, 4750)
    print(f"encode type 1: {(time.perf_counter() - t) / repeats * 1e6:6.1f} us/packet")


def _send_paced(sender: LivoxUdpSender, packets: list[bytes], rate: float, seconds: float) -> int:
    n = int(rate * seconds)
    t0 = time.perf_counter()
    for i in range(n):
        while time.perf_counter() - t0 < i / rate:
            if i / rate - (time.perf_counter() - t0) > 0.002:
                time.sleep(0.001)
        sender.send_points(packets[i % len(packets)])
    return n


def bench_receiver(seconds: float) -> None:
    rng = np.random.default_rng(1)
    best = 0.0
    for rate in (2083.0, 5000.0, 10000.0, 20000.0, 40000.0):
        packets = [encode_points(rng.uniform(-10, 10, (96, 3)), int((i / rate) * 1e9) + 10**9, 4750, udp_cnt=i)
                   for i in range(int(rate * seconds))]
        with LivoxReceiver(point_port=0, imu_port=None) as rx:
            sender = LivoxUdpSender(point_port=rx.point_address[1])
            t = time.perf_counter()
            sent = _send_paced(sender, packets, rate, seconds)
            achieved = sent / (time.perf_counter() - t)
            deadline = time.monotonic() + 2.0
            while rx.counters["packets"] < sent and time.monotonic() < deadline:
                time.sleep(0.01)
            got = rx.counters["packets"]
            sender.close()
        print(f"receiver at {achieved:8.0f} pkt/s ({achieved * 96 / 1e3:6.0f}k pts/s): {got}/{sent} received")
        if got < sent or achieved < 0.95 * rate:
            break
        best = achieved
    print(f"receiver throughput without loss: >= {best:.0f} packets/s ({best / 2083:.1f}x the MID-360's 2083)")


def _scenes() -> dict[str, tuple[mujoco.MjModel, mujoco.MjData]]:
    scenes = {}
    for name, xml in (("boxes", SCENE), ("hfield 200x200", HFIELD_SCENE)):
        model = mujoco.MjModel.from_xml_string(xml)
        if model.nhfield:
            model.hfield_data[:] = np.random.default_rng(0).uniform(0, 1, model.hfield_data.shape)
        data = mujoco.MjData(model)
        mujoco.mj_forward(model, data)
        scenes[name] = (model, data)
    return scenes


def _sink() -> socket.socket:
    """A bound socket nobody reads: the kernel drops what overflows, the sender pays only the send."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    return sock


def _paced_run(model: mujoco.MjModel, data: mujoco.MjData, rate: float, seconds: float,
               port: int) -> tuple[float, float]:
    """Step the emulator in a real-time 1 kHz loop for ``seconds`` of wall time.

    Returns (busy fraction of one core, fraction of scan points skipped because the loop fell behind).
    """
    sender = LivoxUdpSender(point_port=port)
    emu = Mid360Emulator(sender, point_rate=rate)
    busy, k, t0 = 0.0, 0, time.perf_counter()
    while (now := time.perf_counter() - t0) < seconds:
        if now < k * 1e-3:
            time.sleep(k * 1e-3 - now)
        t = time.perf_counter()
        emu.step(model, data, t - t0)
        busy += time.perf_counter() - t
        k = max(k + 1, int((time.perf_counter() - t0) * 1e3))  # a late tick is not made up
    sender.close()
    return busy / (time.perf_counter() - t0), emu.skipped_points / max(1, emu.points_scanned)


def bench_emulator(seconds: float) -> None:
    sink = _sink()
    port = sink.getsockname()[1]
    caster, dirs = RayCaster(), ScanPattern().directions(0, 20_000)
    for name, (model, data) in _scenes().items():
        t = time.perf_counter()
        for i in range(0, len(dirs), 1000):
            caster.cast(model, data, dirs[i:i + 1000])
        cast_us = (time.perf_counter() - t) / len(dirs) * 1e9
        print(f"[{name}, {model.ngeom} geoms] ray cast: {cast_us:5.0f} us per 1000 points (batches of 1000)")
        for rate in (DEFAULT_POINT_RATE, NATIVE_POINT_RATE):
            busy, skipped = _paced_run(model, data, rate, seconds, port)
            verdict = "keeps up" if skipped == 0 else f"FALLS BEHIND, {skipped:.0%} of points skipped"
            print(f"[{name}] real-time 1 kHz loop at {rate / 1e3:3.0f}k pts/s (cast+encode+send): "
                  f"{busy:5.1%} of a core, {verdict}; ~{rate * (1 - skipped) / busy / 1e3:.0f}k pts/s per full core")
        print(f"[{name}] idle tick (no batch due): {_idle_tick_ns(model, data, port):.0f} ns")
    sink.close()


def _idle_tick_ns(model: mujoco.MjModel, data: mujoco.MjData, port: int) -> float:
    sender = LivoxUdpSender(point_port=port)
    emu = Mid360Emulator(sender)
    emu.step(model, data, 0.0)
    t = time.perf_counter()
    for _ in range(10_000):
        emu.step(model, data, 0.001)
    sender.close()
    return (time.perf_counter() - t) / 10_000 * 1e9


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seconds", type=float, default=2.0, help="duration of each throughput run")
    ap.add_argument("--quick", action="store_true", help="short runs: the code path in seconds")
    args = ap.parse_args()
    if args.quick:
        args.seconds = 0.3
    bench_decode(500 if args.quick else 5000)
    bench_receiver(args.seconds)
    bench_emulator(args.seconds)


if __name__ == "__main__":
    main()
