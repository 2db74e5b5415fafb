"""Runtime configuration: one validated dataclass tree, loadable from a JSON robot config file.

Validation is in one place and complete: every field is checked against its annotated type (a JSON
``"50"`` is not a number, ``true`` is not an int, NaN and infinities are refused) and every number
against its range in ``RANGES``, which a test holds to cover every numeric field; each error names
the key and what it allows. Safety settings have ranges that keep them on: the joint-state and IMU
watchdogs always damp and their max ages are bounded, DAMP always damps.
"""
from __future__ import annotations

import json
import math
import types
import typing
from dataclasses import asdict, dataclass, field, fields, is_dataclass, replace
from pathlib import Path
from typing import Any, Literal

from runtime.robot_io import RobotIOConfig
from runtime.roles import ROLES, role_of

WatchdogAction = Literal["hold", "stop_walking", "damp"]


@dataclass
class InputWatchdog:
    max_age_ms: float
    action: WatchdogAction


@dataclass
class WatchdogConfig:
    joint_state: InputWatchdog = field(default_factory=lambda: InputWatchdog(50.0, "damp"))
    imu: InputWatchdog = field(default_factory=lambda: InputWatchdog(50.0, "damp"))
    odometry: InputWatchdog = field(default_factory=lambda: InputWatchdog(300.0, "stop_walking"))
    elevation_map: InputWatchdog = field(default_factory=lambda: InputWatchdog(500.0, "stop_walking"))
    depth: InputWatchdog = field(default_factory=lambda: InputWatchdog(300.0, "stop_walking"))
    teleop_goal: InputWatchdog = field(default_factory=lambda: InputWatchdog(120000.0, "hold"))


@dataclass
class SafetyConfig:
    max_tilt_rad: float = 0.8  # fall: base tilt beyond this -> DAMP
    min_base_height_m: float = 0.45  # fall: base below this above the terrain (when odometry knows it)
    max_target_rate_rad_s: float = 12.0  # rate limit on joint targets
    joint_limit_margin_rad: float = 0.02
    damping_kd_scale: float = 1.0  # DAMP uses kd = scale * policy kd, kp = 0
    overruns_to_damp: int = 5  # consecutive late ticks -> DAMP
    overrun_ms: float = 5.0  # a tick whose work ends this late after its deadline is an overrun
    reset_max_joint_speed_rad_s: float = 0.3  # a latched DAMP is reset only with every joint slower than this


@dataclass
class TeleopConfig:
    """The teleop server's endpoint and, off loopback, its mutual-TLS identity and who may be which role.

    With TLS files every request must also be signed by a certificate of the same CA
    (``runtime.teleop_auth``); ``common_names`` lists the certificate names zenoh lets reach each role."""

    endpoint: str = "tcp/127.0.0.1:7451"
    tls_ca: str | None = None
    tls_key: str | None = None
    tls_cert: str | None = None
    common_names: dict[str, list[str]] = field(default_factory=lambda: {r: [r] for r in ROLES})
    max_message_bytes: int = 65536  # zenoh drops any larger message on the teleop session


@dataclass
class GuardConfig:
    """``guidewalk-guard``, the dead-man guard beside the runtime on Leju's hardware node: it damps when
    the runtime's commands or heartbeat stop for ``bound_ms``, and yields once both have been back, and
    the heartbeat healthy, for ``rearm_s``."""

    bound_ms: float = 50.0
    rearm_s: float = 0.5
    rate_hz: float = 500.0  # how often it looks (the trip comes at most 2 ms after the bound), and repeats damping
    rt_priority: int | None = 60  # its unit's SCHED_FIFO priority: the runtime's load must not starve it


@dataclass
class RuntimeConfig:
    rate_hz: float = 50.0
    spin_us: float = 1500.0  # sleep until this long before the deadline, then spin
    standup_s: float = 3.0
    blend_s: float = 0.5  # stand <-> walk target/gain blend
    goal_tolerance_m: float = 0.5
    goal_heading_tolerance_rad: float = 0.5
    default_time_budget_s: float | None = None  # None: the policy contract's rule plus extra_time_budget_s
    # seconds added to the contract's training rule (d / 0.5 m/s + 4 s) for a goal given without a budget: the
    # shipped student detours reliably only with slack (docs/training_recipe.md, runtime time budget).
    extra_time_budget_s: float = 16.0
    budget_grace_s: float = 2.0  # WALK past the goal's time budget by this much -> halt
    # halt (a spent budget, a teleop cancel): the goal moves to where the robot is, with the budget of a
    # goal that near, and the loop STANDs once the robot's mean speed and yaw rate over halt_window_s are
    # below halt_speed_m_s and halt_turn_rad_s, or halt_s later (runtime.goals). STAND straight from a
    # walk at speed falls (docs/safety_chain.md, halts). halt_s 0: STAND at once.
    halt_speed_m_s: float = 0.1
    halt_turn_rad_s: float = 0.1
    halt_window_s: float = 0.5
    halt_s: float = 4.0
    torch_threads: int = 1
    rt_priority: int | None = None  # SCHED_FIFO priority for the control thread (robot: e.g. 80)
    can_rate_hz: float = 250.0  # CAN command/feedback cycle (Leju's SDK runs 250 Hz; see bench/can_bus.py)
    # consecutive cycles without a reply before a motor (or, all of them silent, the bus) is a fault that
    # damps: 12 ms at 250 Hz on the robot, where a healthy bus never drops three replies in a row
    can_max_missed: int = 3
    cpu_affinity: list[int] | None = None
    # the CPUs of every other thread of the runtime's process (zenoh's, teleop, depth, the supervisor), its
    # child processes moved off them: on the control thread's CPU a GIL holder is never preempted by work
    # elsewhere on the machine (docs/realtime.md). None: left where the scheduler puts them
    runtime_cpus: list[int] | None = None
    # a thread that wants the GIL waits up to this for a busy holder (CPython's default is 5 ms, a
    # quarter of a tick): it bounds what the teleop, recorder and subscriber threads cost the control
    # thread and what an e-stop waits behind them (docs/realtime.md)
    gil_switch_interval_ms: float = 1.0
    # name the threads that ran before each late wake (summary.json late_wakes.threads_that_ran): a
    # diagnostic, ~50 us of the control thread's time a tick
    trace_late_wakes: bool = False
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    watchdogs: WatchdogConfig = field(default_factory=WatchdogConfig)
    teleop: TeleopConfig = field(default_factory=TeleopConfig)
    # where a latched DAMP (e-stop, fall, stale input) is kept across restarts: None = $STATE_DIRECTORY
    # (systemd's StateDirectory) or, without it, the run folder
    latch_file: str | None = None
    io: RobotIOConfig = field(default_factory=RobotIOConfig)  # the robot's drivers (without --sim)
    guard: GuardConfig = field(default_factory=GuardConfig)

    def validate(self) -> None:
        check_types(self, "config")
        check_ranges(self)
        if not self.spin_us < 1e6 / self.rate_hz:
            raise ValueError(f"spin_us {self.spin_us:g} must be shorter than one tick ({1e6 / self.rate_hz:g} us)")
        for name in ("cpu_affinity", "runtime_cpus"):
            cpus = getattr(self, name)
            if cpus is not None and (not cpus or len(set(cpus)) != len(cpus)):
                raise ValueError(f"{name} must be null or a non-empty list of distinct CPU numbers")
        for f in fields(self.watchdogs):
            w: InputWatchdog = getattr(self.watchdogs, f.name)
            allowed = WATCHDOG_ACTIONS.get(f.name, ("stop_walking", "damp"))
            if w.action not in allowed:
                raise ValueError(f"watchdogs.{f.name}.action must be one of {list(allowed)}, got {w.action!r}")
        validate_teleop(self.teleop)
        self.io.validate()

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_hz


# The allowed range of every numeric field, by its dotted path ([lo, hi], inclusive). Bounds that keep a
# safety function on: DAMP damps (kd scale >= 0.5), a rate limit exists, a fall is a fall, the joint-state
# and IMU watchdogs fire within half a second and damp (WATCHDOG_ACTIONS).
RANGES: dict[str, tuple[float, float]] = {
    "rate_hz": (10.0, 500.0), "spin_us": (0.0, 20000.0), "standup_s": (0.5, 20.0), "blend_s": (0.05, 5.0),
    "goal_tolerance_m": (0.1, 2.0), "goal_heading_tolerance_rad": (0.05, math.pi),
    "default_time_budget_s": (1.0, 600.0), "extra_time_budget_s": (0.0, 120.0), "budget_grace_s": (0.0, 60.0),
    "halt_speed_m_s": (0.01, 1.0), "halt_turn_rad_s": (0.01, 1.0), "halt_window_s": (0.1, 2.0), "halt_s": (0.0, 10.0),
    "torch_threads": (1, 64), "rt_priority": (1, 99), "can_rate_hz": (10.0, 1000.0), "can_max_missed": (2, 250), "cpu_affinity[]": (0, 1023), "runtime_cpus[]": (0, 1023),
    "gil_switch_interval_ms": (0.05, 5.0),
    "safety.max_tilt_rad": (0.1, 1.5), "safety.min_base_height_m": (0.1, 1.2),
    "safety.max_target_rate_rad_s": (0.5, 30.0), "safety.joint_limit_margin_rad": (0.0, 0.2),
    "safety.damping_kd_scale": (0.5, 5.0), "safety.overruns_to_damp": (1, 50), "safety.overrun_ms": (1.0, 100.0),
    "safety.reset_max_joint_speed_rad_s": (0.05, 1.0),
    "watchdogs.joint_state.max_age_ms": (1.0, 500.0), "watchdogs.imu.max_age_ms": (1.0, 500.0),
    "watchdogs.odometry.max_age_ms": (1.0, 5000.0), "watchdogs.elevation_map.max_age_ms": (1.0, 5000.0),
    "watchdogs.depth.max_age_ms": (1.0, 5000.0), "watchdogs.teleop_goal.max_age_ms": (1.0, 600000.0),
    "teleop.max_message_bytes": (4096, 1 << 20),
    "io.leju.domain_id": (0, 232), "io.leju.ready_timeout_s": (0.5, 300.0),
    "guard.bound_ms": (10.0, 500.0), "guard.rearm_s": (0.05, 10.0), "guard.rate_hz": (50.0, 1000.0), "guard.rt_priority": (1, 99),
    "io.imu_baud": (9600, 4000000), "io.lidar_point_port": (1, 65535), "io.lidar_imu_port": (1, 65535),
}
# The watchdogs' allowed actions (others: stop_walking or damp). Stale joints or IMU must damp.
WATCHDOG_ACTIONS: dict[str, tuple[str, ...]] = {"joint_state": ("damp",), "imu": ("damp",),
                                                "teleop_goal": ("hold", "stop_walking", "damp")}


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", None) or str(tp).replace("typing.", "")


def _check_value(value: Any, tp: Any, where: str) -> None:
    """Raise ValueError unless ``value`` (as parsed from JSON) is of the annotated type ``tp``."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return
        inner = [a for a in args if a is not type(None)]
        errors = []
        for a in inner:
            try:
                return _check_value(value, a, where)
            except ValueError as e:
                errors.append(str(e))
        raise ValueError(errors[0] if len(inner) == 1 else f"{where} has the wrong type: {' / '.join(errors)}")
    if origin is Literal:
        if value not in args:
            raise ValueError(f"{where} must be one of {list(args)}, got {value!r:.60}")
        return
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f"{where} must be a number, got {type(value).__name__} {value!r:.40}")
        if not math.isfinite(value):
            raise ValueError(f"{where} must be finite, got {value!r}")
        return
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError(f"{where} must be an integer, got {type(value).__name__} {value!r:.40}")
        return
    if tp in (bool, str):
        if not isinstance(value, tp):
            raise ValueError(f"{where} must be a {tp.__name__}, got {type(value).__name__} {value!r:.40}")
        return
    if origin is list:
        if not isinstance(value, list):
            raise ValueError(f"{where} must be a list, got {type(value).__name__} {value!r:.40}")
        for i, v in enumerate(value):
            _check_value(v, args[0], f"{where}[{i}]")
        return
    if origin is dict:
        if not isinstance(value, dict):
            raise ValueError(f"{where} must be an object, got {type(value).__name__} {value!r:.40}")
        for k, v in value.items():
            _check_value(k, args[0], f"{where} key")
            _check_value(v, args[1], f"{where}.{k}")
        return
    if is_dataclass(tp):
        if not is_dataclass(value):
            raise ValueError(f"{where} must be an object, got {type(value).__name__} {value!r:.40}")
        check_types(value, where)
        return
    if tp is Any or tp is typing.Any:
        return
    raise TypeError(f"{where}: no type check for {_type_name(tp)}")  # a new field type: add its check


def check_types(obj: Any, where: str) -> None:
    """Every field of the dataclass ``obj`` (recursively) has its annotated type."""
    hints = typing.get_type_hints(type(obj))
    for f in fields(obj):
        _check_value(getattr(obj, f.name), hints[f.name], f"{where}.{f.name}" if where != "config" else f.name)


def numeric_paths(obj: Any = None, prefix: str = "") -> list[str]:
    """The dotted paths of every numeric field (lists of numbers as ``name[]``), for ``RANGES``."""
    obj = RuntimeConfig() if obj is None else obj
    hints = typing.get_type_hints(type(obj))
    out = []
    for f in fields(obj):
        path, tp = prefix + f.name, hints[f.name]
        value = getattr(obj, f.name)
        if is_dataclass(value):
            out += numeric_paths(value, path + ".")
            continue
        args = set(typing.get_args(tp)) | {tp}
        if args & {int, float}:
            out.append(path)
        elif any(typing.get_origin(a) is list and set(typing.get_args(a)) & {int, float} for a in args):
            out.append(path + "[]")
    return out


def check_ranges(cfg: "RuntimeConfig") -> None:
    for path in numeric_paths(cfg):
        lo, hi = RANGES[path]
        node: Any = cfg
        for part in path.removesuffix("[]").split("."):
            node = getattr(node, part)
        for v in ([] if node is None else node if path.endswith("[]") else [node]):
            if not lo <= v <= hi:
                raise ValueError(f"{path.removesuffix('[]')} = {v!r} is outside [{lo:g}, {hi:g}]")


def validate_teleop(t: TeleopConfig) -> None:
    from drivers.zenoh_link import TlsFiles, validate_endpoint

    files = (t.tls_ca, t.tls_key, t.tls_cert)
    if any(files) and not all(files):
        raise ValueError("teleop: tls_ca, tls_key and tls_cert go together (all three or none)")
    tls = TlsFiles(Path(t.tls_ca), Path(t.tls_key), Path(t.tls_cert)) if all(files) else None
    try:
        validate_endpoint(t.endpoint, tls)
        if tls is not None:
            tls.validate()
    except ValueError as e:
        raise ValueError(f"teleop: {e}") from None
    unknown = set(t.common_names) - set(ROLES)
    if unknown:
        raise ValueError(f"teleop.common_names: unknown roles {sorted(unknown)} (roles: {', '.join(ROLES)})")
    for role, names in t.common_names.items():
        for cn in names:
            try:
                if role_of(cn) != role:
                    raise ValueError(f"{cn!r} carries the role {role_of(cn)}")
            except ValueError as e:
                raise ValueError(f"teleop.common_names.{role}: {e}") from None


def teleop_tls(t: TeleopConfig):
    """The teleop server's ``TlsFiles``, or None on plain loopback."""
    from drivers.zenoh_link import TlsFiles

    return TlsFiles(Path(t.tls_ca), Path(t.tls_key), Path(t.tls_cert)) if t.tls_ca else None


# ``guidewalk-run --sim --rig desktop``: timing slack for hardware-in-the-loop on a shared desktop, where
# the emulator, the perception process and the runtime compete for a few cores and a thread stalls for
# 50-200 ms now and then (clean-clone CI runs saw 160-195 ms); the robot's defaults (stale joints after
# 50 ms, motors that damp after 100 ms without a command) then fire although nothing is wrong. The slack
# keeps the order of the robot's safety chain (the runtime notices a stale input before the motors give
# up on it), with six times the room. On a VM with CPU steal a third of the ticks ran late (93 of 336,
# ten in a row), so the overruns that damp are half a second of them, and the emulated CAN motors went
# unheard for 28 cycles (112 ms at 250 Hz), so the bus may be silent as long as a joint state may be stale.
DESKTOP_RIG: dict[str, Any] = {
    "watchdogs": {k: {"max_age_ms": 300.0, "action": "damp"} for k in ("joint_state", "imu")},
    "safety": {"overrun_ms": 20.0, "overruns_to_damp": 25},  # a tick late by a whole period, 25 in a row
    "can_max_missed": 75,  # 300 ms at the default 250 Hz
}
DESKTOP_RIG_MOTOR_TIMEOUT_MS = 600.0  # the emulated motors' command timeout (robot: 100 ms)


def _build(default: Any, data: dict[str, Any], where: str) -> Any:
    """``default`` (a dataclass instance) with the keys in ``data`` replaced, recursively."""
    if not isinstance(data, dict):
        raise ValueError(f"{where} must be an object, got {type(data).__name__} {data!r:.40}")
    known = {f.name for f in fields(default)}
    unknown = set(data) - known
    if unknown:
        raise ValueError(f"{where}: unknown keys {sorted(unknown)}; known: {sorted(known)}")
    kwargs = {}
    for name, value in data.items():
        current = getattr(default, name)
        if is_dataclass(current):
            kwargs[name] = _build(current, value, f"{where}.{name}")
        else:
            kwargs[name] = value
    return replace(default, **kwargs)


def config_from_dict(data: dict[str, Any], where: str = "config") -> RuntimeConfig:
    """Defaults with the keys in ``data`` replaced, validated; raises ValueError naming the bad key."""
    if not isinstance(data, dict):
        raise ValueError(f"{where}: the config must be a JSON object")
    cfg = _build(RuntimeConfig(), data, where)
    cfg.validate()
    return cfg


def with_desktop_rig(cfg: RuntimeConfig) -> RuntimeConfig:
    """``cfg`` with the desktop rig's watchdog and overrun slack (``DESKTOP_RIG``)."""
    out = _build(cfg, DESKTOP_RIG, "desktop rig")
    out.validate()
    return out


def load_config(path: str | Path | None) -> RuntimeConfig:
    """Defaults, overridden by a JSON file if given; raises ValueError naming the bad key."""
    if path is None:
        return config_from_dict({})
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"cannot read runtime config {path}: {e}") from None
    return config_from_dict(data, str(path))


def config_dict(cfg: RuntimeConfig) -> dict[str, Any]:
    return asdict(cfg)
