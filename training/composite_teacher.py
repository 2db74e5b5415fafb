"""The frozen composite teacher pi_t(o) = pi_lt(DWA(o), o): the locomotion teacher's actor from its
checkpoint; the navigation env (``training.nav_env``) supplies DWA's (v, omega) as its command and
turns its residual action into the contract's action space.

The loader reads the teacher's preset and final gain blend from the checkpoint, so the navigation
env runs the physics (PD gains) the teacher was trained with, and the student's contract records
those same gains.
"""
from __future__ import annotations

import copy
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from drivers.robot import ROBOT
from training.distributed import LocalRunner
from training.env import KuavoLocoEnv
from training.nav_env import TeacherFn
from training.teacher import train_config


@dataclass
class TeacherCheckpoint:
    path: Path
    preset: str
    gain_blend: float
    iteration: int
    residual_reference: bool
    arms_active: bool = False  # trained with the arms driven (else held at nominal, their outputs unused)

    @classmethod
    def read(cls, path: str | Path) -> "TeacherCheckpoint":
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"no teacher checkpoint at {path}")
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
        infos = ckpt.get("infos") or {}
        if "preset" not in infos:
            raise ValueError(f"{path} is not a locomotion-teacher checkpoint (no preset in its infos)")
        return cls(path, infos["preset"], float(infos.get("gain_blend", 1.0)), int(ckpt.get("iter", 0)),
                   bool(infos.get("residual_reference", False)), bool(infos.get("arms_active", False)))

    def gains(self) -> tuple[np.ndarray, np.ndarray]:
        """The nominal joint PD gains at this checkpoint's gain blend (all 28 joints)."""
        b = self.gain_blend
        return b * ROBOT.hold_kp + (1 - b) * ROBOT.kp, b * ROBOT.hold_kd + (1 - b) * ROBOT.kd


def load_teacher(ckpt: TeacherCheckpoint, env: KuavoLocoEnv) -> TeacherFn:
    """The teacher actor's deterministic policy over ``env``'s ``policy`` observation group."""
    env.set_gain_blend(ckpt.gain_blend)
    cfg = copy.deepcopy(train_config(ckpt.preset, amp=False))
    runner = LocalRunner(env, cfg, log_dir=None, device="cpu")
    runner.load(str(ckpt.path), load_cfg={"actor": True}, strict=False)
    actor = runner.alg.actor.eval()
    for p in actor.parameters():
        p.requires_grad_(False)

    def teacher(obs) -> torch.Tensor:
        return actor(obs)

    return teacher
