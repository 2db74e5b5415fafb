"""The policy contract: what the student sees and what its actions mean, and the one ``assemble``.

The student's observation (paper, appendix "Observation Terms for Student Policy") in three groups:
- ``proprio`` (1-D): pose command (goal x, y in the base-yaw frame, heading error), base angular
  velocity, projected gravity, joint positions relative to the default, joint velocities, last
  action, time left, gait clock — each with its scale and clip below;
- ``height_scan`` (1, 17, 11): the shared sampler's encoding (``perception.height_scan``);
- ``depth`` (1, 18, 32): the shared depth transform's output (``perception.depth``).
Actions: 26 numbers in policy-joint order; joint target = default + action_scale * clip(action),
except for the ``held_joints`` a policy was trained with held (training ignored its outputs for them
and held them at the default): their target is the default, whatever the network says.

The gait clock (sin, cos of 2 pi t / gait period, t counted from the start of WALK, the episode
start in training) is not in the paper's table. It is there because the locomotion teacher is a
residual on a phase-indexed reference gait: its actions depend on a phase that nothing else in the
student's observation carries, and a student without it plateaued at imitating them (DAgger loss
0.077, every rollout fell within 2 % of its path). The clock is a free-running function of time, so
the robot computes it exactly as training did.

``assemble`` is the only code that builds an observation from measurements: the runtime calls it
every tick and the training environments call it on their batched state, so the two cannot drift.
The contract serialises to JSON, which the exporter embeds in the TorchScript file and the loader
checks against the robot description.
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np

from drivers.robot import NUM_POLICY_JOINTS, ROBOT, RobotDescription
from perception.depth import DepthTransform
from perception.height_scan import HeightScanGrid

CONTRACT_VERSION = 2  # 2: the gait clock
# per-policy fields: the gains are bounded by check_robot, the held joints checked against the joint names
_OWN_FIELDS = frozenset({"kp", "kd", "held_joints"})


@dataclass(frozen=True)
class Term:
    name: str
    size: int
    scale: float
    clip: float


PROPRIO_TERMS: tuple[Term, ...] = (
    Term("pose_command", 3, 1.0, 10.0),  # goal dx, dy (m, base-yaw frame) and heading error (rad)
    Term("base_ang_vel", 3, 0.25, 10.0),
    Term("projected_gravity", 3, 1.0, 1.0),
    Term("joint_pos", NUM_POLICY_JOINTS, 1.0, 10.0),  # relative to the default pose
    Term("joint_vel", NUM_POLICY_JOINTS, 0.05, 10.0),
    Term("last_action", NUM_POLICY_JOINTS, 1.0, 10.0),
    Term("time_left", 1, 0.1, 10.0),  # seconds left for the current pose command
    Term("gait_clock", 2, 1.0, 1.0),  # sin, cos of the gait phase (see the module docstring)
)


@dataclass(frozen=True)
class PolicyContract:
    version: int = CONTRACT_VERSION
    robot: str = ROBOT.name
    joint_names: tuple[str, ...] = ROBOT.policy_joint_names
    default_q: tuple[float, ...] = tuple(float(x) for x in ROBOT.default_q[:NUM_POLICY_JOINTS])
    kp: tuple[float, ...] = tuple(float(x) for x in ROBOT.kp[:NUM_POLICY_JOINTS])
    kd: tuple[float, ...] = tuple(float(x) for x in ROBOT.kd[:NUM_POLICY_JOINTS])
    action_scale: float = 0.25
    action_clip: float = 10.0
    dt: float = 0.02
    proprio: tuple[Term, ...] = PROPRIO_TERMS
    history: int = 1
    height_scan: HeightScanGrid = field(default_factory=HeightScanGrid)
    depth: DepthTransform = field(default_factory=DepthTransform)
    goal_range_m: float = 20.0  # pose commands farther than this are rejected
    time_budget_s: tuple[float, float] = (2.0, 60.0)
    # default time budget of a goal at distance d, as in training: d / nominal speed + margin, clipped
    nominal_speed_m_s: float = 0.5
    budget_margin_s: float = 4.0
    gait_period_s: float = 0.8  # one gait cycle (two steps) of the teacher's reference gait
    quaternion: str = "wxyz"  # MuJoCo convention, everywhere
    # joints the policy was trained with held at the default (e.g. the arms of an arms-held teacher):
    # their outputs were never applied in training, so the robot must never receive them either
    held_joints: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        # ``assemble`` writes one frame of proprioception: a stacked history would leave its tail unset
        if self.history != 1:
            raise ValueError(f"history {self.history!r}: observation history stacking is not implemented (1 only)")
        unknown = [j for j in self.held_joints if j not in self.joint_names]
        if unknown or len(set(self.held_joints)) != len(self.held_joints):
            raise ValueError(f"held_joints must be distinct policy joints; unknown or repeated: "
                             f"{unknown or list(self.held_joints)}")
        held = np.zeros(len(self.joint_names), dtype=bool)
        held[[self.joint_names.index(j) for j in self.held_joints]] = True
        object.__setattr__(self, "_held_mask", held)  # frozen: a derived cache, not a field

    @property
    def proprio_size(self) -> int:
        return sum(t.size for t in self.proprio) * self.history

    @property
    def depth_shape(self) -> tuple[int, int, int]:
        return (1, self.depth.out_h, self.depth.out_w)

    @property
    def height_scan_shape(self) -> tuple[int, int, int]:
        return (1, self.height_scan.nx, self.height_scan.ny)

    def to_json(self) -> str:
        d = asdict(self)
        d["proprio"] = [asdict(t) for t in self.proprio]
        d["height_scan"] = self.height_scan.to_dict()
        d["depth"] = asdict(self.depth)
        return json.dumps(d, sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> "PolicyContract":
        d = json.loads(text)
        d["proprio"] = tuple(Term(**t) for t in d["proprio"])
        d["height_scan"] = HeightScanGrid.from_dict(d["height_scan"])
        d["depth"] = DepthTransform(**d["depth"])
        for k in ("joint_names", "default_q", "kp", "kd", "time_budget_s", "held_joints"):
            if k in d:  # held_joints: absent in files written before it existed (nothing held)
                d[k] = tuple(d[k])
        return cls(**d)

    def differences(self, other: "PolicyContract") -> list[str]:
        """Human-readable list of every field that differs (empty when equal). The PD gains are not
        compared: they are the policy's own (trained with them) and ``check_robot`` bounds them."""
        a, b = json.loads(self.to_json()), json.loads(other.to_json())
        return [f"{k}: expected {a.get(k)!r}, file has {b.get(k)!r}" for k in sorted(set(a) | set(b))
                if k not in _OWN_FIELDS and a.get(k) != b.get(k)]

    def check_robot(self, robot: RobotDescription = ROBOT) -> list[str]:
        """Mismatches between this contract and the robot description (joint order, count, defaults, gains)."""
        problems = []
        names = robot.policy_joint_names
        if tuple(self.joint_names) != tuple(names):
            if len(self.joint_names) != len(names):
                problems.append(f"joint count: contract has {len(self.joint_names)}, robot has {len(names)}")
            else:
                bad = [f"{i}: {a} != {b}" for i, (a, b) in enumerate(zip(self.joint_names, names)) if a != b]
                problems.append("joint order differs at " + ", ".join(bad[:5]))
        mine, theirs = self.default_q, robot.default_q[:NUM_POLICY_JOINTS]
        if len(mine) != len(theirs) or not np.allclose(mine, theirs, atol=1e-9):
            problems.append("default_q differs from the robot description")
        for name, gains, lo, hi in (("kp", self.kp, robot.kp, robot.hold_kp), ("kd", self.kd, robot.kd, robot.hold_kd)):
            lo, hi = np.minimum(lo, hi)[:NUM_POLICY_JOINTS], np.maximum(lo, hi)[:NUM_POLICY_JOINTS]
            g = np.asarray(gains, dtype=np.float64)
            if len(g) != len(lo):
                problems.append(f"{name}: contract has {len(g)} gains, robot has {len(lo)} policy joints")
                continue
            bad = np.nonzero((g < lo - 1e-9) | (g > hi + 1e-9))[0]
            if len(bad):
                problems.append(f"{name} outside the robot's [policy, hold] gain range at "
                                + ", ".join(f"{self.joint_names[i]}={g[i]:g}" for i in bad[:5]))
        return problems

    def with_gains(self, kp: np.ndarray, kd: np.ndarray) -> "PolicyContract":
        """This contract with the PD gains a policy was trained with (they travel with the policy)."""
        return replace(self, kp=tuple(float(x) for x in kp[:NUM_POLICY_JOINTS]),
                       kd=tuple(float(x) for x in kd[:NUM_POLICY_JOINTS]))

    def default_time_budget(self, distance_m: np.ndarray | float) -> np.ndarray | float:
        """The time budget training gives a goal this far away (the runtime's default too)."""
        return np.clip(np.asarray(distance_m) / self.nominal_speed_m_s + self.budget_margin_s, *self.time_budget_s)

    def with_held_joints(self, names: tuple[str, ...] | list[str]) -> "PolicyContract":
        """This contract for a policy trained with ``names`` held at the default pose."""
        return replace(self, held_joints=tuple(names))

    def targets(self, action: np.ndarray) -> np.ndarray:
        """Joint targets (policy joints) for an action; the held joints stay at the default."""
        default = np.asarray(self.default_q)
        targets = default + self.action_scale * np.clip(action, -self.action_clip, self.action_clip)
        return np.where(self._held_mask, default, targets)

    def gait_phase(self, walk_steps: np.ndarray | int) -> np.ndarray:
        """Gait phase in [0, 1) after ``walk_steps`` policy ticks of WALK (episode steps in training)."""
        return (np.asarray(walk_steps, dtype=np.float64) * self.dt / self.gait_period_s) % 1.0


DEFAULT_CONTRACT = PolicyContract()


def pose_command(base_xy: np.ndarray, base_yaw: np.ndarray, goal_xy: np.ndarray, goal_yaw: np.ndarray) -> np.ndarray:
    """(B, 3): goal position in the base-yaw frame and the wrapped heading error, batched numpy."""
    d = goal_xy - base_xy
    c, s = np.cos(base_yaw), np.sin(base_yaw)
    local = np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], -1)
    heading = (goal_yaw - base_yaw + np.pi) % (2 * np.pi) - np.pi
    return np.concatenate([local, heading[..., None]], -1)


def assemble(contract: PolicyContract, *, pose_cmd: np.ndarray, base_ang_vel: np.ndarray, projected_gravity: np.ndarray,
             joint_pos: np.ndarray, joint_vel: np.ndarray, last_action: np.ndarray, time_left: np.ndarray,
             walk_steps: np.ndarray, height_scan: np.ndarray, depth: np.ndarray,
             out: dict[str, np.ndarray] | None = None) -> dict[str, np.ndarray]:
    """The student observation groups from batched measurements (B leading dimension everywhere).

    ``joint_pos``/``joint_vel`` are the 26 policy joints (absolute angles; the default is removed here),
    ``walk_steps`` the policy ticks since WALK began (it sets the gait clock),
    ``height_scan`` the encoded (B, 187) scan, ``depth`` the transformed (B, 18, 32) image.
    ``out`` (preallocated float32 arrays) avoids allocation on the 50 Hz path.
    """
    angle = 2.0 * np.pi * contract.gait_phase(walk_steps).reshape(-1, 1)
    values = {"pose_command": pose_cmd, "base_ang_vel": base_ang_vel, "projected_gravity": projected_gravity,
              "joint_pos": joint_pos - np.asarray(contract.default_q), "joint_vel": joint_vel,
              "last_action": last_action, "time_left": time_left.reshape(-1, 1),
              "gait_clock": np.concatenate([np.sin(angle), np.cos(angle)], -1)}
    b = base_ang_vel.shape[0]
    if out is None:
        out = {"proprio": np.empty((b, contract.proprio_size), np.float32),
               "height_scan": np.empty((b, *contract.height_scan_shape), np.float32),
               "depth": np.empty((b, *contract.depth_shape), np.float32)}
    i = 0
    for t in contract.proprio:
        v = values[t.name]
        if v.shape[-1] != t.size:
            raise ValueError(f"observation term {t.name} has size {v.shape[-1]}, the contract says {t.size}")
        np.clip(v * t.scale, -t.clip, t.clip, out=out["proprio"][:, i:i + t.size], casting="unsafe")
        i += t.size
    hs = np.nan_to_num(height_scan, nan=0.0)  # unknown terrain reads as a flat floor at base level - offset
    out["height_scan"][:] = hs.reshape(b, *contract.height_scan_shape)
    out["depth"][:] = depth.reshape(b, *contract.depth_shape)
    return out


def contract_extra_files(contract: PolicyContract, golden: list[dict[str, Any]]) -> dict[str, str]:
    return {"contract.json": contract.to_json(), "golden.json": json.dumps(golden)}
