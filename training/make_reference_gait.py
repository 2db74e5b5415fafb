"""Write the AMP reference dataset and check, by replaying it in MuJoCo, that the reference walks.

    python -m training.make_reference_gait            # writes training/data/reference_gait.npz
    python -m training.make_reference_gait --check    # also replays a few commands and reports

The replay drives our MJCF's position actuators to the reference joint targets, open loop, starting
from the reference state at phase 0. The base is held upright by a soft harness that applies only a
roll/pitch corrective torque (no vertical, lateral, forward or yaw support), so forward progress and
step length come from the feet alone. Gains: ``"hold"`` (the robot description's PD-only hold gains,
which can carry the robot's weight) or ``"policy"`` (the RL gains; with those the open-loop
reference sags into a crouch even when standing still: the policy must learn the offsets).
"""
from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import mujoco
import numpy as np

from drivers.robot import ROBOT
from sim_hw.mjcf import build_mjcf
from training.reference_gait import NUM_POLICY_JOINTS, ReferenceGait, generate_dataset, rotation

DEFAULT_PATH = Path(__file__).parent / "data" / "reference_gait.npz"
POLICY_DT = 0.02  # s, 50 Hz policy
PHYSICS_DT = 0.005


@dataclass(frozen=True)
class ReplayReport:
    vx: float
    wz: float
    seconds: float
    distance: float  # m, base path length after the first cycle, sampled once per cycle (no sway)
    planned_distance: float  # vx * the same time
    stride: float  # m, mean world distance between successive touch-downs of the same foot
    planned_stride: float  # vx * period
    yaw_rate: float  # rad/s, measured after the first cycle
    min_height: float  # m, lowest base height
    harness_torque_mean: float  # N m, mean |roll/pitch torque| the harness applied
    harness_torque_max: float
    joint_error_rms: float  # rad, policy joints against the reference targets

    @property
    def progress_ratio(self) -> float:
        return self.distance / self.planned_distance

    @property
    def stride_ratio(self) -> float:
        return self.stride / self.planned_stride


def _touchdown_xy(z: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """World xy of a foot at each touch-down: the sole comes below 5 mm after being above 2 cm."""
    out, airborne = [], False
    for k in range(len(z)):
        if z[k] > 0.02:
            airborne = True
        elif airborne and z[k] < 0.005:
            out.append(xy[k])
            airborne = False
    return np.array(out).reshape(-1, 2)


def replay(vx: float, wz: float = 0.0, seconds: float = 4.0, gains: Literal["hold", "policy"] = "hold",
           gait: ReferenceGait | None = None, harness_kp: float = 2000.0, harness_kd: float = 200.0) -> ReplayReport:
    """Open-loop replay of the reference at a constant command under the roll/pitch harness."""
    gait = ReferenceGait() if gait is None else gait
    m = mujoco.MjModel.from_xml_string(build_mjcf(ROBOT, actuators="position", timestep=PHYSICS_DT))
    if gains == "hold":
        m.actuator_gainprm[:, 0] = ROBOT.hold_kp
        m.actuator_biasprm[:, 1] = -ROBOT.hold_kp
        m.actuator_biasprm[:, 2] = -ROBOT.hold_kd
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, 0)
    cmd = (np.array([vx]), np.array([wz]))
    pitch = rotation(1, np.array(gait.base_pitch))
    lin, ang = gait.base_velocity(np.zeros(1), *cmd)
    d.qpos[2] = gait.base_height(*cmd)[0]
    d.qpos[7:7 + NUM_POLICY_JOINTS] = gait.joint_targets(np.zeros(1), *cmd)[0]
    d.qvel[:3] = pitch @ lin[0]
    d.qvel[3:6] = ang[0]  # the free joint's angular velocity is in the body frame
    d.qvel[6:6 + NUM_POLICY_JOINTS] = gait.joint_velocities(np.zeros(1), *cmd)[0]
    mujoco.mj_forward(m, d)

    base = m.body("base_link").id
    feet = [m.site("l_foot").id, m.site("r_foot").id]
    steps = int(round(seconds / POLICY_DT))
    per_cycle = int(round(gait.period / POLICY_DT))
    base_xy, yaws, heights, torques, errors, foot_pos = [], [], [], [], [], []
    for k in range(steps):
        target = gait.joint_targets(np.array([(k * POLICY_DT / gait.period) % 1.0]), *cmd)[0]
        d.ctrl[:NUM_POLICY_JOINTS] = target
        for _ in range(int(round(POLICY_DT / PHYSICS_DT))):
            r = d.xmat[base].reshape(3, 3)
            r_err = rotation(2, np.array(np.arctan2(r[1, 0], r[0, 0]))) @ pitch @ r.T
            tilt = 0.5 * np.array([r_err[2, 1] - r_err[1, 2], r_err[0, 2] - r_err[2, 0], 0.0])
            omega = r @ d.qvel[3:6]
            torque = harness_kp * tilt - harness_kd * np.array([omega[0], omega[1], 0.0])
            d.xfrc_applied[base, 3:6] = torque
            torques.append(np.abs(r.T @ torque)[:2])
            mujoco.mj_step(m, d)
        r = d.xmat[base].reshape(3, 3)
        base_xy.append(d.qpos[:2].copy())
        yaws.append(np.arctan2(r[1, 0], r[0, 0]))
        heights.append(d.qpos[2])
        errors.append(d.qpos[7:7 + NUM_POLICY_JOINTS] - target)
        foot_pos.append(d.site_xpos[feet].copy())

    base_xy, foot_pos = np.array(base_xy), np.array(foot_pos)
    cycles = base_xy[per_cycle - 1::per_cycle]
    strides = [np.linalg.norm(np.diff(_touchdown_xy(foot_pos[:, i, 2], foot_pos[:, i, :2]), axis=0), axis=1)
               for i in range(2)]
    strides = np.concatenate(strides)
    t_after = (len(cycles) - 1) * gait.period
    return ReplayReport(
        vx=vx, wz=wz, seconds=seconds,
        distance=float(np.linalg.norm(np.diff(cycles, axis=0), axis=1).sum()),
        planned_distance=abs(vx) * t_after,
        stride=float(strides.mean()) if len(strides) else 0.0,
        planned_stride=abs(vx) * gait.period,
        yaw_rate=float((np.unwrap(yaws)[-1] - np.unwrap(yaws)[per_cycle - 1]) / ((steps - per_cycle) * POLICY_DT)),
        min_height=float(np.min(heights)),
        harness_torque_mean=float(np.mean(torques)),
        harness_torque_max=float(np.max(torques)),
        joint_error_rms=float(np.sqrt(np.mean(np.square(errors)))),
    )


def write_dataset(path: Path = DEFAULT_PATH, seconds: float = 2.4) -> dict[str, np.ndarray]:
    data = generate_dataset(seconds=seconds)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, **data)
    return data


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=DEFAULT_PATH)
    parser.add_argument("--seconds", type=float, default=2.4, help="length of each constant-command clip")
    parser.add_argument("--check", action="store_true", help="replay the reference in MuJoCo and report")
    args = parser.parse_args(argv)
    data = write_dataset(args.out, args.seconds)
    print(f"wrote {args.out}: {len(data['phase'])} frames, {len(data['clip_command'])} clips, "
          f"{args.out.stat().st_size / 1e6:.2f} MB")
    if not args.check:
        return 0
    ok = True
    for gains in ("hold", "policy"):
        for vx, wz in ((0.0, 0.0), (0.2, 0.0), (0.4, 0.0), (0.7, 0.0), (1.0, 0.0), (0.0, 0.5), (0.4, 0.5)):
            rep = replay(vx, wz, gains=gains)
            progress = f"distance {rep.distance:.2f}/{rep.planned_distance:.2f} m, stride {rep.stride:.3f}/" \
                       f"{rep.planned_stride:.3f} m" if vx else f"distance {rep.distance:.3f} m"
            print(f"{gains:6s} vx {vx:.1f} wz {wz:+.1f}: {progress}, yaw rate {rep.yaw_rate:+.2f} rad/s, "
                  f"min height {rep.min_height:.3f} m, harness |tau| mean {rep.harness_torque_mean:.0f} max "
                  f"{rep.harness_torque_max:.0f} N m, joint err rms {rep.joint_error_rms:.3f} rad")
            if gains == "hold" and vx and wz == 0.0:
                ok &= abs(rep.progress_ratio - 1.0) < 0.3 and abs(rep.stride_ratio - 1.0) < 0.3
    print("check", "passed" if ok else "FAILED", "(hold gains, straight walking: distance and stride within 30 %)")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
