"""A planned walking reference for the Kuavo: foot and pelvis plans through analytic leg IK.

Why planned and not a hand-tuned joint oscillator: the training notes (training.md §9, docs/references.md) found
that open-loop joint patterns walk backwards or step in place, so the reference here is built the
way a model-based walker is: a pelvis moving at the commanded twist, level soles that stay fixed on
the ground in stance and follow a smooth swing in between, and our own leg geometry inverted
exactly (the hip pitch offset below the roll/yaw axes and the small link x offsets included).

Conventions: phase in [0, 1) over one gait cycle; the left foot swings in [0, 0.5) and the right one
in [0.5, 1). The pelvis (base_link) keeps the default standing pitch and height, sways laterally
over the stance foot as a linear inverted pendulum does, and at zero command everything reduces to
the default standing pose (no stepping in place).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from drivers.kinematics import link_frames, standing_base_pose
from drivers.robot import NUM_POLICY_JOINTS, ROBOT, RobotDescription

GRAVITY = 9.81
SIDES = ("l", "r")


def rotation(axis: int, angle: np.ndarray) -> np.ndarray:
    """Batched rotation matrices (..., 3, 3) about a principal axis (0 = x, 1 = y, 2 = z)."""
    angle = np.asarray(angle, dtype=np.float64)
    c, s = np.cos(angle), np.sin(angle)
    r = np.zeros(angle.shape + (3, 3))
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    r[..., axis, axis] = 1.0
    r[..., i, i] = c
    r[..., j, j] = c
    r[..., i, j] = -s
    r[..., j, i] = s
    return r


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2.0 * np.pi) - np.pi


def _leg_offsets(side: str, robot: RobotDescription) -> tuple[np.ndarray, ...]:
    """Joint origins of one leg: hip roll (in base), hip yaw, hip pitch, knee, ankle pitch, ankle roll."""
    first = 0 if side == "l" else 6
    return tuple(np.asarray(robot.joints[first + i].origin, dtype=np.float64) for i in range(6))


def leg_ik(side: str, ankle_pos: np.ndarray, foot_rot: np.ndarray, robot: RobotDescription = ROBOT) -> np.ndarray:
    """Exact IK of one leg: ankle (leg_*6_link origin) position (N, 3) and foot rotation (N, 3, 3),
    both in the base frame, to the six joint angles (N, 6) hip roll, yaw, pitch, knee, ankle pitch, roll.

    The chain is Rx(q1) Rz(q2) [hip pitch offset] Ry(q3) [thigh] Ry(q4) [shank] Ry(q5) Rx(q6); the
    hip yaw and the two ankle axes intersect, the pitch axes are parallel. The y axis of the
    pitch plane is both Rx(q1) Rz(q2) e_y and R_foot Rx(-q6) e_y, and the ankle must lie in that
    plane (up to the hip pitch origin's small y offset): one equation for q6, then q1, q2 follow
    from that axis and the sagittal 2-link problem gives q3, q4; q5 closes the foot orientation.
    """
    o_roll, o_yaw, o_pitch, o_knee, o_ankle, o_aroll = _leg_offsets(side, robot)
    if np.any(o_yaw) or np.any(o_aroll) or o_knee[1] or o_ankle[1]:
        raise ValueError("leg_ik assumes intersecting hip-yaw/ankle axes and planar thigh/shank links")
    v = ankle_pos - o_roll
    y_f, z_f = foot_rot[..., :, 1], foot_rot[..., :, 2]
    a = np.einsum("ni,ni->n", y_f, v)
    b = np.einsum("ni,ni->n", z_f, v)
    # a cos q6 - b sin q6 = o_pitch_y  <=>  r cos(q6 + phi) = o_pitch_y
    r, phi = np.hypot(a, b), np.arctan2(b, a)
    gamma = np.arccos(np.clip(o_pitch[1] / r, -1.0, 1.0))
    cands = np.stack([_wrap(gamma - phi), _wrap(-gamma - phi)])
    q6 = np.take_along_axis(cands, np.argmin(np.abs(cands), axis=0)[None], axis=0)[0]
    y_p = np.cos(q6)[:, None] * y_f - np.sin(q6)[:, None] * z_f  # pitch-plane y axis, base frame
    q2 = -np.arcsin(np.clip(y_p[:, 0], -1.0, 1.0))
    q1 = np.arctan2(y_p[:, 2], y_p[:, 1])
    r_p = rotation(0, q1) @ rotation(2, q2)
    m = np.swapaxes(r_p, -1, -2) @ foot_rot @ rotation(0, -q6)
    theta = np.arctan2(m[:, 0, 2], m[:, 0, 0])  # q3 + q4 + q5
    w = np.einsum("nji,nj->ni", r_p, v) - o_pitch
    # |o_knee + Ry(q4) o_ankle| = |w| (x-z plane): p cos q4 + s sin q4 = k
    p = o_knee[0] * o_ankle[0] + o_knee[2] * o_ankle[2]
    s = o_knee[0] * o_ankle[2] - o_knee[2] * o_ankle[0]
    k = 0.5 * (np.sum(w * w, axis=1) - o_knee @ o_knee - o_ankle @ o_ankle)
    q4 = np.arctan2(s, p) + np.arccos(np.clip(k / np.hypot(p, s), -1.0, 1.0))  # knee bent forward (q4 > 0)
    ux = o_knee[0] + np.cos(q4) * o_ankle[0] + np.sin(q4) * o_ankle[2]
    uz = o_knee[2] - np.sin(q4) * o_ankle[0] + np.cos(q4) * o_ankle[2]
    q3 = _wrap(np.arctan2(w[:, 0], w[:, 2]) - np.arctan2(ux, uz))
    q5 = _wrap(theta - q3 - q4)
    return np.stack([q1, q2, q3, q4, q5, q6], axis=1)


def _ground_drift(p0: np.ndarray, vx: np.ndarray, wz: np.ndarray, tau: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Where a ground-fixed point that is at ``p0`` (N, 2) at time 0 appears in a frame moving with
    twist (vx, 0, wz) after ``tau`` seconds: p = Rz(-a) p0 - vx tau (sinc a, (1 - cos a) / a), a = wz tau.
    Returns (N, 2) position and the point's yaw -a. Exact for turning; no singularity at wz = 0."""
    a = wz * tau
    c, s = np.cos(a), np.sin(a)
    small = np.abs(a) < 1e-6
    a_safe = np.where(small, 1.0, a)
    sinc = np.where(small, 1.0 - a * a / 6.0, s / a_safe)
    cosc = np.where(small, a / 2.0, (1.0 - c) / a_safe)
    x = c * p0[:, 0] + s * p0[:, 1] - vx * tau * sinc
    y = -s * p0[:, 0] + c * p0[:, 1] - vx * tau * cosc
    return np.stack([x, y], axis=1), -a


def _batch(phase: np.ndarray, vx: np.ndarray, wz: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Phase wrapped to [0, 1) and commands broadcast to its (N,) shape, as float64."""
    phase = np.asarray(phase, dtype=np.float64) % 1.0
    return (phase, np.broadcast_to(np.asarray(vx, dtype=np.float64), phase.shape),
            np.broadcast_to(np.asarray(wz, dtype=np.float64), phase.shape))


def _cycloid(s: np.ndarray) -> np.ndarray:
    """0 -> 1 with zero slope at both ends: the swing foot leaves and lands with zero ground speed."""
    return s - np.sin(2.0 * np.pi * s) / (2.0 * np.pi)


@dataclass
class ReferenceGait:
    """Vectorised walking reference; all methods take (N,) phase and command arrays."""

    period: float = 0.8  # s, one gait cycle (two steps)
    swing_height: float = 0.08  # m, sole apex over the ground at full activation
    arm_swing_gain: float = 1.2  # rad of shoulder pitch per m of same-side foot excursion
    sway: float = 1.0  # scale of the LIPM lateral sway (0 disables it)
    activation_speed: float = 0.1  # m/s: swing height and sway ramp up to full between 0 and this speed
    activation_turn: float = 0.2  # rad/s: the same for turning
    min_knee: float = 0.25  # rad: the stance knee stays at least this bent (reach limit sets the crouch)
    robot: RobotDescription = ROBOT

    def __post_init__(self) -> None:
        self.standing_height, self.base_pitch = standing_base_pose(self.robot.default_q, self.robot)
        frames = link_frames(self.robot.default_q, self.robot)
        r_pitch = rotation(1, np.array(self.base_pitch))
        # default ankle positions in the heading frame (level, yaw-aligned, at the base origin)
        self._ankle_nominal = np.stack([r_pitch @ frames[f"leg_{s}6_link"][1] for s in SIDES])
        self._hip_nominal = np.stack([r_pitch @ frames[f"leg_{s}3_link"][1] for s in SIDES])
        o_knee, o_ankle = _leg_offsets("l", self.robot)[3:5]
        self._max_reach = float(np.linalg.norm(o_knee + rotation(1, np.array(self.min_knee)) @ o_ankle))
        self._lipm_omega = np.sqrt(GRAVITY / self.standing_height)
        arms = [self.robot.joint_names.index(f"zarm_{s}1_joint") for s in SIDES]
        self._shoulder_pitch = np.array(arms)

    # --- plan -----------------------------------------------------------------------------------
    def activation(self, vx: np.ndarray, wz: np.ndarray) -> np.ndarray:
        """0 at zero command (stand still), 1 once walking: scales foot lift and sway."""
        return np.clip(np.maximum(np.abs(vx) / self.activation_speed, np.abs(wz) / self.activation_turn), 0.0, 1.0)

    def base_height(self, vx: np.ndarray, wz: np.ndarray) -> np.ndarray:
        """Pelvis height: the default standing height unless the stride needs a crouch to stay
        reachable with the knee bent by ``min_knee`` anywhere in the cycle (swing overshoot included)."""
        vx, wz = np.asarray(vx, dtype=np.float64), np.asarray(wz, dtype=np.float64)
        d = self._ankle_nominal - self._hip_nominal  # (2, 3) default hip -> ankle, heading frame
        step = np.abs(vx[:, None] - wz[:, None] * self._ankle_nominal[None, :, 1]) * self.period / 2.0
        s = np.linspace(0.0, 1.0, 17)  # swing progress; s = 0 and 1 are the stance extremes
        x = d[None, :, 0, None] + step[..., None] * (2.0 * _cycloid(s) - s - 0.5)
        h = (self.swing_height * self.activation(vx, wz))[:, None, None] * 0.5 * (1.0 - np.cos(2.0 * np.pi * s))
        dz_max = np.sqrt(np.maximum(self._max_reach ** 2 - x ** 2 - d[None, :, 1, None] ** 2, 0.0))
        crouch = np.maximum(-(d[None, :, 2, None] + h) - dz_max, 0.0).max(axis=(1, 2))
        return self.standing_height - crouch

    def _sway(self, phase: np.ndarray, act: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Lateral pelvis offset and velocity: the periodic LIPM solution for a support point that
        alternates between the feet each step (left stance = phase [0.5, 1) -> sway to +y)."""
        ts = self.period / 2.0
        w = self._lipm_omega
        half = np.mean(np.abs(self._ankle_nominal[:, 1]))
        sign = np.where(phase >= 0.5, 1.0, -1.0)
        t = (phase % 0.5) * self.period - ts / 2.0  # time from mid-stance
        amp = self.sway * act * half * sign / np.cosh(w * ts / 2.0)
        return amp * (np.cosh(w * ts / 2.0) - np.cosh(w * t)), -amp * w * np.sinh(w * t)

    def foot_heights(self, phase: np.ndarray, vx: np.ndarray | None = None,
                     wz: np.ndarray | None = None) -> np.ndarray:
        """Desired sole heights over the ground (N, 2) [left, right]; the full swing profile, or,
        given the command (vx and wz), the one the joint targets realise (scaled by the activation)."""
        phase = np.asarray(phase, dtype=np.float64) % 1.0
        s = np.stack([phase, (phase + 0.5) % 1.0], axis=1) * 2.0  # swing progress in [0, 1) when < 1
        h = np.where(s < 1.0, self.swing_height * 0.5 * (1.0 - np.cos(2.0 * np.pi * s)), 0.0)
        if vx is not None:
            h = h * self.activation(np.asarray(vx, dtype=np.float64), np.asarray(wz, dtype=np.float64))[:, None]
        return h

    def stance_mask(self, phase: np.ndarray) -> np.ndarray:
        """(N, 2) bool [left, right]: True where the foot is planned on the ground."""
        phase = np.asarray(phase, dtype=np.float64) % 1.0
        return np.stack([phase >= 0.5, phase < 0.5], axis=1)

    def foot_positions(self, phase: np.ndarray, vx: np.ndarray, wz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Planned ankle (leg_*6_link) positions (N, 2, 3) and sole yaws (N, 2) [left, right] in the
        heading frame: at the base origin, yaw-aligned with the pelvis, level."""
        phase, vx, wz = _batch(phase, vx, wz)
        half = self.period / 4.0  # half a stance phase, s
        act = self.activation(vx, wz)
        sway_y, _ = self._sway(phase, act)
        heights = self.foot_heights(phase, vx, wz)
        drop = self.standing_height - self.base_height(vx, wz)
        pos = np.empty(phase.shape + (2, 3))
        yaw = np.empty(phase.shape + (2,))
        for i, offset in enumerate((0.0, 0.5)):
            p = (phase + offset) % 1.0  # this foot's own phase: swing in [0, 0.5)
            p0 = np.broadcast_to(self._ankle_nominal[i, :2], phase.shape + (2,))
            stance = p >= 0.5
            tau_stance = (p - 0.75) * self.period  # 0 at mid-stance
            s = np.where(stance, 0.0, 2.0 * p)  # swing progress
            # swing: keep drifting with the ground, then add the world displacement that brings
            # the foot from lift-off to the next touch-down, along a zero-speed-at-ends profile
            land, land_yaw = _ground_drift(p0, vx, wz, np.full_like(p, -half))
            drift, drift_yaw = _ground_drift(p0, vx, wz, half + s * self.period / 2.0)
            far, far_yaw = _ground_drift(p0, vx, wz, np.full_like(p, half + self.period / 2.0))  # drift at s = 1
            c = _cycloid(s)
            swing_xy = drift + (land - far) * c[:, None]
            swing_yaw = drift_yaw + (land_yaw - far_yaw) * c
            stance_xy, stance_yaw = _ground_drift(p0, vx, wz, tau_stance)
            xy = np.where(stance[:, None], stance_xy, swing_xy)
            pos[:, i, 0] = xy[:, 0]
            pos[:, i, 1] = xy[:, 1] - sway_y
            pos[:, i, 2] = self._ankle_nominal[i, 2] + drop + heights[:, i]
            yaw[:, i] = np.where(stance, stance_yaw, swing_yaw)
        return pos, yaw

    # --- public API -----------------------------------------------------------------------------
    def joint_targets(self, phase: np.ndarray, vx: np.ndarray, wz: np.ndarray) -> np.ndarray:
        """Reference joint angles (N, 26) in policy joint order (within the joint limits: only the
        ankle pitch at the fastest turning walks, about 1 m/s with 1 rad/s, is clipped, by < 0.01 rad)."""
        phase, vx, wz = _batch(phase, vx, wz)
        pos, yaw = self.foot_positions(phase, vx, wz)
        r_base = rotation(1, np.array(-self.base_pitch))  # heading frame -> base frame
        q = np.broadcast_to(self.robot.default_q[:NUM_POLICY_JOINTS], phase.shape + (NUM_POLICY_JOINTS,)).copy()
        for i, side in enumerate(SIDES):
            ankle = pos[:, i] @ r_base.T
            rot = r_base @ rotation(2, yaw[:, i])
            q[:, 6 * i:6 * i + 6] = leg_ik(side, ankle, rot, self.robot)
            excursion = pos[:, i, 0] - self._ankle_nominal[i, 0]
            q[:, self._shoulder_pitch[i]] += self.arm_swing_gain * excursion  # arm back when the foot is ahead
        return np.clip(q, self.robot.lower[:NUM_POLICY_JOINTS], self.robot.upper[:NUM_POLICY_JOINTS])

    def joint_velocities(self, phase: np.ndarray, vx: np.ndarray, wz: np.ndarray, eps: float = 1e-4) -> np.ndarray:
        """d/dt of the joint targets at a constant command (N, 26), rad/s (central difference in phase)."""
        phase = np.asarray(phase, dtype=np.float64)
        dq = self.joint_targets(phase + eps, vx, wz) - self.joint_targets(phase - eps, vx, wz)
        return dq / (2.0 * eps * self.period)

    def base_velocity(self, phase: np.ndarray, vx: np.ndarray, wz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Planned pelvis linear and angular velocity in the base (body) frame, (N, 3) each."""
        phase, vx, wz = _batch(phase, vx, wz)
        sway_y, sway_v = self._sway(phase, self.activation(vx, wz))
        zeros = np.zeros_like(phase)
        lin = np.stack([vx - wz * sway_y, sway_v, zeros], axis=1)
        ang = np.stack([zeros, zeros, wz], axis=1)
        r_base = rotation(1, np.array(-self.base_pitch))
        return lin @ r_base.T, ang @ r_base.T


def generate_dataset(speeds: np.ndarray | tuple[float, ...] = tuple(np.linspace(0.0, 1.0, 6)),
                     turn_rates: np.ndarray | tuple[float, ...] = tuple(np.linspace(-1.0, 1.0, 5)),
                     fps: float = 50.0, seconds: float = 2.4, gait: ReferenceGait | None = None
                     ) -> dict[str, np.ndarray]:
    """Reference clips, one per (speed, turn rate) pair at a constant command, starting at phase 0.

    The gait is periodic, so a few cycles per command are enough; keep ``fps`` equal to the policy
    rate, since AMP compares consecutive frames with consecutive policy steps.
    """
    gait = ReferenceGait() if gait is None else gait
    frames = int(round(seconds * fps))
    commands = np.array([(v, w) for v in speeds for w in turn_rates], dtype=np.float64)
    phase = np.tile((np.arange(frames) / fps / gait.period) % 1.0, len(commands))
    vx = np.repeat(commands[:, 0], frames)
    wz = np.repeat(commands[:, 1], frames)
    lin, ang = gait.base_velocity(phase, vx, wz)
    f32 = np.float32
    return {
        "joint_pos": gait.joint_targets(phase, vx, wz).astype(f32),
        "joint_vel": gait.joint_velocities(phase, vx, wz).astype(f32),
        "base_lin_vel": lin.astype(f32),
        "base_ang_vel": ang.astype(f32),
        "base_height": gait.base_height(vx, wz)[:, None].astype(f32),
        "command": np.stack([vx, wz], axis=1).astype(f32),
        "phase": phase.astype(f32),
        "clip": np.repeat(np.arange(len(commands), dtype=np.int32), frames),
        "clip_command": commands.astype(f32),
        "fps": np.array(fps),
        "period": np.array(gait.period),
        "joint_names": np.array(gait.robot.policy_joint_names),
    }
