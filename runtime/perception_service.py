"""``guidewalk-perception``: the LiDAR chain in its own process, publishing over zenoh.

Why a process: the registration and the map update are numpy-heavy Python (tens of ms per scan at
10 Hz); in the runtime process they hold the GIL long enough to stretch the 50 Hz tick (p99 ~2.6 ms
measured). Here they cost the control loop nothing but two small decodes per tick.

Published under the robot's key prefix, at ``rate_hz`` (50 by default, the control rate):
- ``perception/pose`` (POSE): the odometry pose, header stamp = the pose's host-monotonic time;
- ``perception/height_scan`` (HEIGHT_SCAN): the encoded scan at that pose (stamp = the map's);
- ``perception/status`` (STATUS JSON, 2 Hz): odometry, map and receiver health.
A pose or scan that is not there yet is simply not published: the runtime's max-age watchdogs decide.

On start-up one JSON line goes to stdout: ``{"ready": true, "point_port": .., "imu_port": .., "endpoint": ..}``,
so a parent that asked for port 0 learns the bound ports (``start_perception_service`` reads it).
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import selectors
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass

import zenoh

from drivers import wire
from drivers.zenoh_link import Keys, free_port, loopback_endpoint, open_session
from drivers.kinematics import quat_gravity_yaw
from runtime.exteroception import LidarPerception

log = logging.getLogger(__name__)


class PerceptionService:
    def __init__(self, session, keys: Keys, chain: LidarPerception, rate_hz: float = 50.0, status_hz: float = 2.0):
        if not 1.0 <= rate_hz <= 500.0:
            raise ValueError(f"rate_hz must be in [1, 500], got {rate_hz}")
        self.chain, self.keys, self.period = chain, keys, 1.0 / rate_hz
        self.status_every = max(1, round(rate_hz / status_hz))
        self._pose_pub = session.declare_publisher(keys.odometry_pose)
        self._scan_pub = session.declare_publisher(keys.height_scan)
        self._status_pub = session.declare_publisher(keys.perception_status)
        self._seq = wire.Sequencer()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="perception-publish", daemon=True)
        self.published = {"pose": 0, "height_scan": 0, "status": 0}
        self._last_pose_stamp = -1

    def start(self) -> None:
        self.chain.start()
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.chain.stop()
        for pub in (self._pose_pub, self._scan_pub, self._status_pub):
            pub.undeclare()

    def _run(self) -> None:
        next_t, k = time.monotonic(), 0
        while not self._stop.is_set():
            try:
                self.publish_once(status=k % self.status_every == 0)
            except Exception:  # a failing update must not end the service: log, and go on next tick
                log.exception("perception publish failed")
            k += 1
            next_t += self.period
            self._stop.wait(max(0.0, next_t - time.monotonic()))

    def publish_once(self, status: bool = False) -> None:
        pose = self.chain.latest()
        if pose is not None and pose[0] != self._last_pose_stamp:
            stamp, pos, quat = pose
            self._last_pose_stamp = stamp
            self._pose_pub.put(wire.encode(wire.PoseMsg(pos, quat), self._seq.next(), stamp))
            self.published["pose"] += 1
            yaw = quat_gravity_yaw(quat)[1]
            scan = self.chain.height_scan(pos, yaw)
            if scan is not None:
                self._scan_pub.put(wire.encode(wire.HeightScanMsg(pos, yaw, scan[1]), self._seq.next(), scan[0]))
                self.published["height_scan"] += 1
        if status:
            health = self.chain.health()
            ok = bool(health["odometry"].get("ok")) and bool(health["terrain"].get("ok"))
            body = {"ok": ok, **health, "published": dict(self.published)}
            self._status_pub.put(wire.encode(wire.JsonMsg(wire.MsgType.STATUS, wire.json_safe(body)), self._seq.next()))
            self.published["status"] += 1


@dataclass
class PerceptionProcess:
    """A running ``guidewalk-perception`` child and the session the runtime reads it through."""

    child: subprocess.Popen
    session: zenoh.Session
    keys: Keys
    endpoint: str
    ports: tuple[int, int]

    def close(self) -> None:
        self.session.close()
        if self.child.poll() is None:
            self.child.terminate()
            try:
                self.child.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.child.kill()


def start_perception_service(prefix: str, wait_s: float = 30.0, extra_args: list[str] | None = None) -> PerceptionProcess:
    """Spawn the service on a free loopback endpoint, wait for its ready line, connect to it."""
    args = [sys.executable, "-m", "runtime.perception_service", "--prefix", prefix, "--exit-with-parent", *(extra_args or [])]
    child = subprocess.Popen(args, stdout=subprocess.PIPE, text=True)
    sel = selectors.DefaultSelector()
    sel.register(child.stdout, selectors.EVENT_READ)
    deadline = time.monotonic() + wait_s
    ready = None
    while ready is None:
        left = deadline - time.monotonic()
        if left <= 0 or child.poll() is not None:
            child.kill()
            raise RuntimeError(f"guidewalk-perception did not start (exit code {child.poll()}) within {wait_s} s")
        if sel.select(timeout=min(left, 0.5)):
            line = child.stdout.readline()
            try:
                msg = json.loads(line)
            except json.JSONDecodeError:
                continue
            if isinstance(msg, dict) and msg.get("ready"):
                ready = msg
    sel.close()
    session = open_session(connect=[ready["endpoint"]])
    return PerceptionProcess(child, session, Keys(prefix), ready["endpoint"], (int(ready["point_port"]), int(ready["imu_port"])))


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="guidewalk-perception", description=__doc__.split("\n")[0])
    p.add_argument("--listen", default=None, help="zenoh endpoint to listen on (default a free 127.0.0.1 port)")
    p.add_argument("--connect", default=None, help="zenoh endpoint to connect to instead")
    p.add_argument("--prefix", default="guidewalk", help="key prefix of this robot")
    p.add_argument("--host", default="127.0.0.1", help="address the Livox receiver binds (the MID-360's host side)")
    p.add_argument("--point-port", type=int, default=0)
    p.add_argument("--imu-port", type=int, default=0)
    p.add_argument("--rate-hz", type=float, default=50.0)
    p.add_argument("--exit-with-parent", action="store_true", help="stop when the parent process dies")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s perception %(levelname)s %(message)s", stream=sys.stderr)
    endpoint = args.connect or args.listen or loopback_endpoint(free_port())
    session = open_session(connect=[endpoint]) if args.connect else open_session(listen=[endpoint])
    chain = LidarPerception(args.host, args.point_port, args.imu_port)
    service = PerceptionService(session, Keys(args.prefix), chain, args.rate_hz)
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    service.start()
    point_port, imu_port = chain.ports
    print(json.dumps({"ready": True, "point_port": point_port, "imu_port": imu_port, "endpoint": endpoint}), flush=True)
    parent = os.getppid()
    try:
        while not stop.wait(0.2):
            if args.exit_with_parent and os.getppid() != parent:
                break
    finally:
        service.stop()
        session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
