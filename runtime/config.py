"""Runtime configuration: one validated dataclass tree, loadable from a JSON robot config file."""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, fields, is_dataclass, replace
from pathlib import Path
from typing import Any, Literal

from runtime.robot_io import RobotIOConfig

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


@dataclass
class RuntimeConfig:
    rate_hz: float = 50.0
    spin_us: float = 1500.0  # sleep until this long before the deadline, then spin
    standup_s: float = 3.0
    blend_s: float = 0.5  # stand <-> walk target/gain blend
    goal_tolerance_m: float = 0.5
    goal_heading_tolerance_rad: float = 0.5
    default_time_budget_s: float | None = None  # None: the policy contract's rule plus extra_time_budget_s
    # seconds added to the contract's training rule (d / 0.5 m/s + 4 s) for a goal given without a budget.
    # The student paces itself by its time left: pressed, it walks straight at a wall, turns late and, round
    # a wall's left end, loops back. Lockstep rig, shipped student (bench/hil_detours.py --layouts 16,
    # bench/hil_seeds.py; README, session 17): +0 s 18 of 24 runs arrived (flat 5 m in 7.3 s), +6 s 21,
    # +10 s 22 (flat 12.1 s), +16 s 24 of 24 with the course in 18.8 s and flat 5 m in 17.3 s. Reliability
    # first: a faster walk is a teleop --time or this key away.
    extra_time_budget_s: float = 16.0
    budget_grace_s: float = 2.0  # WALK past the goal's time budget by this much -> halt
    # halt (a spent budget, a teleop cancel): the goal moves to where the robot is, with the budget of a
    # goal that near, and the loop STANDs once the robot's mean speed and yaw rate over halt_window_s are
    # below halt_speed_m_s and halt_turn_rad_s, or halt_s later. STAND straight from a walk at speed falls:
    # the shipped student, lockstep rig, flat, budgets 0.5-8 s, fell after all 10 such STANDs; halting, it
    # fell in 3 of the 10, each before the STAND (the goal moved 1 m ahead instead: 2 of 4). halt_s 0: STAND at once.
    halt_speed_m_s: float = 0.1
    halt_turn_rad_s: float = 0.1
    halt_window_s: float = 0.5
    halt_s: float = 4.0
    torch_threads: int = 1
    rt_priority: int | None = None  # SCHED_FIFO priority for the control thread (robot: e.g. 80)
    can_rate_hz: float = 250.0  # CAN command/feedback cycle (Leju's SDK runs 250 Hz; see bench/can_bus.py)
    cpu_affinity: list[int] | None = None
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    watchdogs: WatchdogConfig = field(default_factory=WatchdogConfig)
    io: RobotIOConfig = field(default_factory=RobotIOConfig)  # the robot's drivers (without --sim)

    def validate(self) -> None:
        if not (10.0 <= self.rate_hz <= 500.0):
            raise ValueError(f"rate_hz {self.rate_hz} outside [10, 500]")
        if not (0.0 <= self.spin_us < 1e6 / self.rate_hz):
            raise ValueError("spin_us must be within one tick period")
        if not (0.5 <= self.standup_s <= 20.0) or not (0.05 <= self.blend_s <= 5.0):
            raise ValueError("standup_s in [0.5, 20], blend_s in [0.05, 5]")
        if not (0.0 <= self.budget_grace_s <= 60.0) or not (0.0 <= self.halt_s <= 10.0):
            raise ValueError(f"budget_grace_s {self.budget_grace_s} outside [0, 60] or halt_s {self.halt_s} outside [0, 10]")
        if not (0.0 < self.halt_speed_m_s <= 1.0 and 0.0 < self.halt_turn_rad_s <= 1.0 and 0.1 <= self.halt_window_s <= 2.0):
            raise ValueError(f"halt_speed_m_s {self.halt_speed_m_s} or halt_turn_rad_s {self.halt_turn_rad_s} outside "
                             f"(0, 1], or halt_window_s {self.halt_window_s} outside [0.1, 2]")
        if not 0.0 <= self.extra_time_budget_s <= 120.0:
            raise ValueError(f"extra_time_budget_s {self.extra_time_budget_s} outside [0, 120]")
        if self.default_time_budget_s is not None and not (1.0 <= self.default_time_budget_s <= 600.0):
            raise ValueError(f"default_time_budget_s {self.default_time_budget_s} outside [1, 600] (or null)")
        s = self.safety
        if not (0.1 <= s.max_tilt_rad <= 1.5) or s.overruns_to_damp < 1 or s.max_target_rate_rad_s <= 0:
            raise ValueError("safety: max_tilt_rad in [0.1, 1.5], overruns_to_damp >= 1, max_target_rate > 0")
        self.io.validate()
        for f in fields(self.watchdogs):
            w: InputWatchdog = getattr(self.watchdogs, f.name)
            if w.action not in ("hold", "stop_walking", "damp") or not (1.0 <= w.max_age_ms <= 1e7):
                raise ValueError(f"watchdog {f.name}: action in hold/stop_walking/damp, max_age_ms in [1, 1e7]")

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_hz


# ``guidewalk-run --sim --rig desktop``: timing slack for hardware-in-the-loop on a shared desktop, where
# the emulator, the perception process and the runtime compete for a few cores and a thread stalls for
# 50-200 ms now and then (clean-clone CI runs saw 160-195 ms); the robot's defaults (stale joints after
# 50 ms, motors that damp after 100 ms without a command) then fire although nothing is wrong. The slack
# keeps the order of the robot's safety chain (the runtime notices a stale input before the motors give
# up on it), with six times the room.
DESKTOP_RIG: dict[str, Any] = {
    "watchdogs": {k: {"max_age_ms": 300.0, "action": "damp"} for k in ("joint_state", "imu")},
    "safety": {"overrun_ms": 20.0, "overruns_to_damp": 10},  # a tick late by a whole period, ten in a row
}
DESKTOP_RIG_MOTOR_TIMEOUT_MS = 600.0  # the emulated motors' command timeout (robot: 100 ms)


def _build(default: Any, data: dict[str, Any], where: str) -> Any:
    """``default`` (a dataclass instance) with the keys in ``data`` replaced, recursively."""
    known = {f.name for f in fields(default)}
    unknown = set(data) - known
    if unknown:
        raise ValueError(f"{where}: unknown keys {sorted(unknown)}; known: {sorted(known)}")
    kwargs = {}
    for name, value in data.items():
        current = getattr(default, name)
        if is_dataclass(current) and isinstance(value, dict):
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
