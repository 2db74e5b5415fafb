"""systemd integration without libsystemd: sd_notify, watchdog pinging, unit rendering, RT requests.

The runtime runs as a ``Type=notify`` service. It says READY=1 once the robot link is up, and sends
WATCHDOG=1 only while the control loop reports itself healthy, so a stalled control loop (not just a
dead process) makes systemd kill and restart the service (``Restart=on-failure`` covers watchdog
timeouts). Protocol: one AF_UNIX datagram of newline-separated ``KEY=VALUE`` lines to the path in
``$NOTIFY_SOCKET``; a leading ``@`` names the abstract namespace (a leading NUL byte).
"""
from __future__ import annotations

import os
import socket
import time
from typing import Callable


class SdNotifier:
    """Send sd_notify messages; inactive when ``$NOTIFY_SOCKET`` is unset; never raises (counts failures).

    The socket is non-blocking: a full receive queue on systemd's side must not stall the caller.
    """

    def __init__(self, address: str | None = None) -> None:
        addr = os.environ.get("NOTIFY_SOCKET") if address is None else address
        self.address: str | None = addr or None
        self.sent = 0
        self.failures = 0
        self._sock: socket.socket | None = None

    @property
    def active(self) -> bool:
        return self.address is not None

    def notify(self, **kv: object) -> bool:
        """Send ``KEY=VALUE`` lines in argument order; True when the datagram went out."""
        if self.address is None or not kv:
            return False
        try:
            payload = "\n".join(f"{k}={_one_line(v)}" for k, v in kv.items()).encode()
            if self._sock is None:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
                self._sock.setblocking(False)
            target = "\0" + self.address[1:] if self.address.startswith("@") else self.address
            self._sock.sendto(payload, target)
        except Exception:  # noqa: BLE001 - notification must never take the runtime down
            self.failures += 1
            return False
        self.sent += 1
        return True

    def ready(self) -> bool:
        return self.notify(READY=1)

    def status(self, text: str) -> bool:
        return self.notify(STATUS=text)

    def watchdog(self) -> bool:
        return self.notify(WATCHDOG=1)

    def stopping(self) -> bool:
        return self.notify(STOPPING=1)

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None


def _one_line(value: object) -> str:
    """A value containing a newline would start a bogus KEY=VALUE line."""
    return str(value).replace("\n", " ")


def watchdog_interval_s() -> float | None:
    """Recommended ping interval (half of ``$WATCHDOG_USEC``), or None when off or not ours."""
    pid = os.environ.get("WATCHDOG_PID")
    if pid is not None and pid.strip() != str(os.getpid()):
        return None
    try:
        usec = int(os.environ.get("WATCHDOG_USEC", ""))
    except ValueError:
        return None
    return usec / 2e6 if usec > 0 else None


class WatchdogPinger:
    """Call ``tick(healthy)`` from the slow loop: WATCHDOG=1 at most once per interval, only while healthy.

    ``interval_s`` None takes :func:`watchdog_interval_s` (no watchdog there: never pings). The slow
    loop must tick more often than the interval, or pings come late.
    """

    def __init__(self, notifier: SdNotifier, interval_s: float | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.notifier = notifier
        self.interval_s = watchdog_interval_s() if interval_s is None else interval_s
        self.pings = 0
        self._clock = clock
        self._last: float | None = None

    def tick(self, healthy: bool) -> bool:
        """True when a ping was sent on this call."""
        if not healthy or not self.interval_s or not self.notifier.active:
            return False
        now = self._clock()
        if self._last is not None and now - self._last < self.interval_s:
            return False
        self._last = now
        if self.notifier.watchdog():
            self.pings += 1
            return True
        return False


def render_unit(exec_start: str, user: str | None = None, fifo_priority: int | None = None,
                cpu_affinity: str | None = None, watchdog_s: float = 2.0, working_dir: str | None = None,
                environment: dict[str, str] | None = None, description: str = "GuideWalk-Kuavo runtime",
                restart_s: float = 1.0, stop_timeout_s: float = 10.0,
                start_limit_interval_s: float = 60.0, start_limit_burst: int = 5, hardened: bool = True,
                before: list[str] | None = None, wants: list[str] | None = None) -> str:
    """Text of a ``.service`` unit for the runtime.

    ``exec_start`` is copied verbatim (systemd expands ``%`` specifiers in it; write ``%%`` for a
    literal percent). SIGINT is the stop signal because the runtime damps the joints on SIGINT;
    TimeoutStopSec bounds that before SIGKILL. ``before`` and ``wants`` order this unit against others
    (the dead-man guard starts before the runtime, which wants it). Raises ValueError on a priority outside 1..99,
    a non-positive watchdog, or a newline in any value.
    """
    if fifo_priority is not None and not 1 <= fifo_priority <= 99:
        raise ValueError(f"fifo_priority must be 1..99, got {fifo_priority}")
    if watchdog_s <= 0:
        raise ValueError(f"watchdog_s must be > 0, got {watchdog_s}")
    env = environment or {}
    for text in (exec_start, user, cpu_affinity, working_dir, description, *env, *env.values(),
                 *(before or []), *(wants or [])):
        if text is not None and ("\n" in str(text) or "\r" in str(text)):
            raise ValueError(f"newline in unit value {text!r}")
    unit = [
        "[Unit]",
        f"Description={description}",
        "After=network-online.target" + "".join(f" {w}" for w in wants or []),
        "Wants=network-online.target" + "".join(f" {w}" for w in wants or []),
        *([f"Before={' '.join(before)}"] if before else []),
        f"StartLimitIntervalSec={_ms(start_limit_interval_s)}",
        f"StartLimitBurst={start_limit_burst}",
        "",
        "[Service]",
        "Type=notify",
        "NotifyAccess=main",
        f"ExecStart={exec_start}",
        f"WatchdogSec={_ms(watchdog_s)}",
        "Restart=on-failure",
        f"RestartSec={_ms(restart_s)}",
        "KillSignal=SIGINT",
        f"TimeoutStopSec={_ms(stop_timeout_s)}",
        "LimitRTPRIO=99",
        "LimitMEMLOCK=infinity",
    ]
    if user is not None:
        unit.append(f"User={user}")
    if working_dir is not None:
        unit.append(f"WorkingDirectory={working_dir}")
    if fifo_priority is not None:
        unit += ["CPUSchedulingPolicy=fifo", f"CPUSchedulingPriority={fifo_priority}",
                 "CPUSchedulingResetOnFork=true"]
    if cpu_affinity is not None:
        unit.append(f"CPUAffinity={cpu_affinity}")
    unit += [f"Environment={_env_quote(k, v)}" for k, v in env.items()]
    if hardened:
        unit += HARDENING + ([] if working_dir is not None else ["WorkingDirectory=%S/guidewalk"])
    unit += ["", "[Install]", "WantedBy=multi-user.target", ""]
    return "\n".join(unit)


# The sandbox of the robot's unit: a dedicated user with the two capabilities real-time control needs
# (SCHED_FIFO: CAP_SYS_NICE; locked memory: CAP_IPC_LOCK) and nothing else, the devices it drives
# (serial IMU, USB camera), CAN and IP sockets, a private state folder for runs and the e-stop latch.
# Not used: MemoryDenyWriteExecute (TorchScript's fuser may emit code), PrivateDevices (the IMU and the
# camera are devices), PrivateNetwork and IPAddressDeny (zenoh, the LiDAR), RestrictRealtime (FIFO).
SERVICE_USER = "guidewalk"
HARDENING = [
    f"Group={SERVICE_USER}", "SupplementaryGroups=dialout video plugdev",
    "AmbientCapabilities=CAP_SYS_NICE CAP_IPC_LOCK", "CapabilityBoundingSet=CAP_SYS_NICE CAP_IPC_LOCK",
    "NoNewPrivileges=yes", "StateDirectory=guidewalk", "StateDirectoryMode=0700",
    "UMask=0077", "ProtectSystem=strict", "ProtectHome=yes", "PrivateTmp=yes", "PrivateUsers=no",
    "ProtectKernelTunables=yes", "ProtectKernelModules=yes", "ProtectKernelLogs=yes", "ProtectControlGroups=yes",
    "ProtectClock=yes", "ProtectHostname=yes", "ProtectProc=invisible", "RestrictNamespaces=yes",
    "RestrictSUIDSGID=yes", "LockPersonality=yes", "RemoveIPC=yes", "KeyringMode=private",
    "RestrictAddressFamilies=AF_UNIX AF_INET AF_INET6 AF_CAN AF_NETLINK",
    "DevicePolicy=closed", "DeviceAllow=char-ttyUSB rw", "DeviceAllow=char-usb_device rw", "DeviceAllow=char-video4linux rw",
    "SystemCallArchitectures=native", "SystemCallFilter=@system-service", "SystemCallFilter=~@privileged @obsolete",
    "SystemCallFilter=sched_setscheduler sched_setaffinity mlockall", "SystemCallErrorNumber=EPERM",
]


def _ms(seconds: float) -> str:
    return f"{round(seconds * 1000)}ms"


def _env_quote(key: str, value: object) -> str:
    """One double-quoted ``KEY=VALUE`` word: escape backslash and quote, double ``%`` (specifiers)."""
    text = f"{key}={value}".replace("\\", "\\\\").replace('"', '\\"').replace("%", "%%")
    return f'"{text}"'


def request_realtime(priority: int | None, cpus: list[int] | None) -> dict:
    """Ask for SCHED_FIFO ``priority`` and/or CPU affinity ``cpus`` for the calling thread; never raises.

    Both calls use pid 0, which Linux applies to the calling thread only. Returns
    ``{"rt_requested", "rt_granted", "affinity_requested", "affinity_granted", "errors"}``; in an
    unprivileged container FIFO is normally refused (EPERM), which lands in ``errors``.
    """
    report: dict = {"rt_requested": priority, "rt_granted": False,
                    "affinity_requested": None if cpus is None else list(cpus),
                    "affinity_granted": False, "errors": []}
    if priority is not None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            report["rt_granted"] = os.sched_getscheduler(0) == os.SCHED_FIFO
        except (OSError, ValueError, TypeError, OverflowError, AttributeError) as e:
            report["errors"].append(f"sched_setscheduler(SCHED_FIFO, {priority}): {e!r}")
    if cpus is not None:
        try:
            os.sched_setaffinity(0, cpus)
            report["affinity_granted"] = os.sched_getaffinity(0) == set(cpus)
        except (OSError, ValueError, TypeError, OverflowError, AttributeError) as e:
            report["errors"].append(f"sched_setaffinity({cpus}): {e!r}")
    return report


def _tasks(pid: int | str = "self") -> list[int]:
    try:
        return [int(t) for t in os.listdir(f"/proc/{pid}/task")]
    except OSError:
        return []


def _descendants(pid: int | str = "self") -> list[int]:
    """Children, their children and so on (the emulator's render worker is the runtime's grandchild)."""
    out = []
    for tid in _tasks(pid):
        try:
            with open(f"/proc/{pid}/task/{tid}/children") as f:
                children = [int(c) for c in f.read().split()]
        except OSError:
            continue
        for c in children:
            out += [c, *_descendants(c)]
    return out


def pin_runtime_threads(cpus: list[int], keep: set[int], python_threads: set[int]) -> dict:
    """The process's Python threads (``python_threads``, native ids) but ``keep`` (the control thread keeps
    its own CPU) onto ``cpus``; its native threads (zenoh's I/O, torch's pools) and its descendants (the
    recorder, perception and emulator processes) off them when other CPUs are left; never raises.

    Why: a thread holding the GIL that work elsewhere on the machine preempts holds up the control
    thread for that work's time slice (docs/realtime.md). On the control thread's CPU it only runs while
    the control thread sleeps, and gives the GIL back within the switch interval when it wakes. Native
    threads never take the GIL (the runtime has no Python callbacks on zenoh's threads), so on that CPU
    they would only stand between a GIL holder and the core. Threads started later inherit their
    creator's CPUs. Linux applies affinity per thread, so every thread is set by its id.
    """
    report: dict = {"cpus": list(cpus), "threads_pinned": 0, "native_threads_moved": 0, "children_moved": [],
                    "errors": []}
    elsewhere = sorted(set(range(os.cpu_count() or 1)) - set(cpus))
    for tid in _tasks():
        if tid in keep:
            continue
        python = tid in python_threads
        if not python and not elsewhere:
            continue
        try:
            os.sched_setaffinity(tid, cpus if python else elsewhere)
            report["threads_pinned" if python else "native_threads_moved"] += 1
        except OSError as e:
            report["errors"].append(f"thread {tid}: {e.strerror}")
    if elsewhere:
        for child in _descendants():
            try:
                for tid in _tasks(child):
                    os.sched_setaffinity(tid, elsewhere)
                report["children_moved"].append(child)
            except OSError as e:
                report["errors"].append(f"child {child}: {e.strerror}")
    return report
