"""``guidewalk-guard``: the dead-man guard beside the runtime on Leju's hardware node.

The node has no command timeout: when the runtime dies or hangs, the last command stays in the drives,
a walking pose held stiff. The guard is a small separate process (its own systemd unit, started
before the runtime) that watches the runtime's commands on ``/rt/joint_cmd`` and its heartbeat; when
either has been silent for longer than ``guard.bound_ms`` (50 ms: two and a half control periods) it
publishes damping itself, and repeats it, until the runtime is back: commands and heartbeat fresh,
the heartbeat healthy, for ``guard.rearm_s``. It never commands anything but damping (kp 0, the
damping kd of the runtime's DAMP), and it does nothing before it has first seen the runtime, so the
node's own start-up hold is left alone. A restarted runtime boots PASSIVE, which damps too, for longer
than the re-arm window, so the two never command against each other.

States: ``waiting`` (no runtime seen yet) -> ``watching`` -> ``damping`` -> ``watching`` ...
"""
from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from drivers.joint_bus import JointCommand
from drivers.leju import messages as m
from drivers.leju.bus import CommandPublisher, LejuBusConfig, LejuEndpoints, PolledReader
from drivers.leju.domain import DdsConfig
from drivers.robot import ROBOT, RobotDescription
from runtime.config import GuardConfig, RuntimeConfig, load_config

log = logging.getLogger("guidewalk.guard")


@dataclass
class GuardStats:
    trips: int = 0
    damping_sent: int = 0
    rearms: int = 0
    last_trip_reason: str = ""


class DeadManGuard:
    """Watch the runtime on the node's DDS interface; damp when it goes silent (call ``step`` often)."""

    def __init__(self, cfg: GuardConfig, bus_cfg: LejuBusConfig, damping_kd: np.ndarray,
                 robot: RobotDescription = ROBOT):
        self.cfg, self.robot = cfg, robot
        self.endpoints = LejuEndpoints(bus_cfg.dds)
        e = self.endpoints
        # its own damping must not count as the runtime's commands: ignore this participant's writers
        self._cmds = PolledReader(e.reader(m.TOPIC_JOINT_CMD, m.JointCmd, ignore_local=True), "guard: runtime commands")
        self._beats = PolledReader(e.reader(m.TOPIC_HEARTBEAT, m.Heartbeat), "guard: runtime heartbeat")
        self._commands = CommandPublisher(e, robot)
        self._damping = JointCommand.damping(np.asarray(damping_kd, dtype=float), robot.num_joints)
        self.state = "waiting"
        self.stats = GuardStats()
        self._last_cmd_ns = self._last_beat_ns = 0
        self._healthy = False
        self._back_since: int | None = None
        self._next_damping_ns = 0

    def _observe(self, now: int) -> None:
        if self._cmds.take() is not None:
            self._last_cmd_ns = now
        beat = self._beats.take()
        if beat is not None:
            self._last_beat_ns, self._healthy = now, bool(beat.healthy)

    def silence(self, now: int) -> str | None:
        """What has been silent longer than the bound (None when the runtime is alive)."""
        bound = int(self.cfg.bound_ms * 1e6)
        quiet = [name for name, at in (("commands", self._last_cmd_ns), ("heartbeat", self._last_beat_ns))
                 if now - at > bound]
        return None if not quiet else " and ".join(quiet) + f" silent for more than {self.cfg.bound_ms:g} ms"

    def step(self, now: int | None = None) -> str:
        """One look (and, while damping, one damping command when due); returns the state."""
        now = time.monotonic_ns() if now is None else now
        self._observe(now)
        silent = self.silence(now)
        if self.state == "waiting":
            if self._last_cmd_ns and self._last_beat_ns and silent is None:
                self.state = "watching"
                log.info("runtime seen: watching its commands and heartbeat")
        elif self.state == "watching":
            if silent is not None:
                self.state, self._back_since = "damping", None
                self.stats.trips += 1
                self.stats.last_trip_reason = silent
                self._next_damping_ns = 0
                log.error("runtime %s: damping the robot", silent)
        elif self.state == "damping":
            if silent is None and self._healthy:
                self._back_since = self._back_since or now
                if now - self._back_since >= self.cfg.rearm_s * 1e9:
                    self.state = "watching"
                    self.stats.rearms += 1
                    log.warning("runtime back and healthy for %g s: guard yields", self.cfg.rearm_s)
            else:
                self._back_since = None
        if self.state == "damping" and now >= self._next_damping_ns:
            self._send_damping()
            self._next_damping_ns = now + int(1e9 / self.cfg.rate_hz)
        return self.state

    def _send_damping(self) -> None:
        self._damping.stamp_ns = time.monotonic_ns()
        self._commands.publish(self._damping)
        self.stats.damping_sent += 1

    def run(self, stop: threading.Event, on_tick=None) -> None:
        period = 1.0 / self.cfg.rate_hz
        next_t = time.monotonic()
        while not stop.is_set():
            self.step()
            if on_tick is not None:
                on_tick(self)
            next_t += period
            delay = next_t - time.monotonic()
            if delay > 0:
                stop.wait(delay)
            else:
                next_t = time.monotonic()

    def report(self) -> dict:
        return {"state": self.state, **vars(self.stats)}


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="guidewalk-guard", description=__doc__.split("\n\n")[0])
    p.add_argument("--config", type=Path, default=None,
                   help="the runtime's config JSON (its io.leju and guard sections; the same file the runtime reads)")
    p.add_argument("--dds-domain", type=int, default=None,
                   help="the DDS domain on loopback (for the emulator; overrides io.leju.domain_id)")
    p.add_argument("--status", type=Path, default=None, help="write the guard's state as JSON here once a second")
    p.add_argument("--print-service", action="store_true", help="print the guard's systemd unit and exit")
    return p.parse_args(argv)


def guard_unit(config: Path, cfg: RuntimeConfig) -> str:
    """The guard's systemd unit: started before the runtime (``guidewalk.service`` wants it)."""
    from runtime.systemd import SERVICE_USER, render_unit

    return render_unit(exec_start=f"{sys.executable} -m runtime.guard --config {config}", user=SERVICE_USER,
                       fifo_priority=cfg.guard.rt_priority, description="GuideWalk-Kuavo dead-man guard",
                       before=["guidewalk.service"], watchdog_s=1.0)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        cfg = load_config(args.config)
        leju = cfg.io.leju
        dds = DdsConfig(leju.domain_id, leju.interface, tuple(leju.peers))
        if args.dds_domain is not None:
            dds = DdsConfig(args.dds_domain).validate(loopback_only=True)
        bus_cfg = LejuBusConfig(dds).validate()
    except ValueError as e:
        print(f"guidewalk-guard: {e}", file=sys.stderr)
        return 2
    if args.print_service:
        print(guard_unit(args.config.resolve() if args.config else Path("/etc/guidewalk/runtime.json"), cfg))
        return 0
    from runtime.systemd import SdNotifier

    kd = ROBOT.kd * cfg.safety.damping_kd_scale  # the runtime's DAMP, exactly
    guard = DeadManGuard(cfg.guard, bus_cfg, kd)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    notify = SdNotifier()
    notify.ready()
    last = [0.0]

    def on_tick(g: DeadManGuard) -> None:
        now = time.monotonic()
        if now - last[0] >= 0.25:
            last[0] = now
            notify.watchdog()
            notify.status(f"guard {g.state}, trips {g.stats.trips}")
            if args.status is not None:
                tmp = args.status.with_suffix(".tmp")
                tmp.write_text(json.dumps(g.report()))
                tmp.replace(args.status)

    log.info("guard up on DDS domain %d: bound %g ms, re-arm %g s", dds.domain_id, cfg.guard.bound_ms, cfg.guard.rearm_s)
    guard.run(stop, on_tick)
    log.info("guard stopped: %s", guard.report())
    return 0


if __name__ == "__main__":
    sys.exit(main())
