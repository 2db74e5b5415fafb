"""The joint PD law, defined once: the emulator runs it at 1 kHz, training runs its exact MuJoCo twin.

    tau = clip(kp * (q* - q) + kd * (qd* - qd) + tau_ff, -tau_max(qd), +tau_max(qd))

``tau_max`` follows a motor's torque-speed curve: full effort up to ``knee`` times the velocity
limit, then falling linearly to zero at the limit for torque that drives the motion further
(braking torque is never reduced). Coulomb and viscous friction and armature are not part of the
law: they are joint properties (MuJoCo ``frictionloss``, ``damping``, ``armature``) in both the
emulator and training, taken from the robot description.

In training, MuJoCo ``position`` actuators (kp, kv = kd, forcerange = effort) implement this law
exactly for qd* = 0 and tau_ff = 0, minus the torque-speed roll-off, which the training env does
not model (the policy never runs joints near their velocity limits).
"""
from __future__ import annotations

import numpy as np

TORQUE_SPEED_KNEE = 0.6  # fraction of the velocity limit where the available drive torque starts to fall


def torque_limit(qd: np.ndarray, tau: np.ndarray, effort: np.ndarray, velocity_limit: np.ndarray,
                 knee: float = TORQUE_SPEED_KNEE) -> np.ndarray:
    """Available torque magnitude per joint, given the velocity and the sign of the requested torque."""
    speed = np.abs(qd)
    v_knee = knee * velocity_limit
    rolloff = np.clip(1.0 - (speed - v_knee) / (velocity_limit - v_knee), 0.0, 1.0)
    driving = (tau * qd) > 0.0
    return np.where(driving, effort * rolloff, effort)


def pd_torque(q_des: np.ndarray, q: np.ndarray, qd_des: np.ndarray, qd: np.ndarray, kp: np.ndarray,
              kd: np.ndarray, tau_ff: np.ndarray, effort: np.ndarray, velocity_limit: np.ndarray) -> np.ndarray:
    """Joint torques from the PD law with effort and torque-speed limits; all arrays broadcast."""
    tau = kp * (q_des - q) + kd * (qd_des - qd) + tau_ff
    lim = torque_limit(qd, tau, effort, velocity_limit)
    return np.clip(tau, -lim, lim)


def pd_step_rise_time(kp: float, kd: float, inertia: float, fraction: float = 0.9) -> float:
    """Time a PD-driven rotor of ``inertia`` needs to reach ``fraction`` of a small step (linear, no friction).

    Solves J x'' + kd x' + kp x = kp numerically; used by tests to predict the step response.
    """
    wn = np.sqrt(kp / inertia)
    zeta = kd / (2.0 * np.sqrt(kp * inertia))
    t = np.linspace(0.0, 20.0 / wn, 200001)
    if zeta < 1.0:
        wd = wn * np.sqrt(1.0 - zeta**2)
        x = 1.0 - np.exp(-zeta * wn * t) * (np.cos(wd * t) + zeta / np.sqrt(1.0 - zeta**2) * np.sin(wd * t))
    elif zeta == 1.0:
        x = 1.0 - np.exp(-wn * t) * (1.0 + wn * t)
    else:
        s1 = -wn * (zeta - np.sqrt(zeta**2 - 1.0))
        s2 = -wn * (zeta + np.sqrt(zeta**2 - 1.0))
        x = 1.0 - (s2 * np.exp(s1 * t) - s1 * np.exp(s2 * t)) / (s2 - s1)
    return float(t[np.argmax(x >= fraction)])
