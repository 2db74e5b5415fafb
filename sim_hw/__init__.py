"""GuideWalk-Kuavo sim_hw: Kuavo MJCF, scenes and the MuJoCo hardware emulator.

MuJoCo reads MUJOCO_GL once, when it is first imported; choose the offscreen backend here,
before any submodule imports it: ``egl`` where a GPU is visible, ``osmesa`` on CPU (libosmesa6).
"""
import os as _os
import shutil as _shutil

_os.environ.setdefault("MUJOCO_GL", "egl" if _shutil.which("nvidia-smi") else "osmesa")
