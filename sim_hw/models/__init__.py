"""Static model files, Menagerie style, generated from the robot description: ``kuavo_s45/kuavo.xml`` (the
robot alone) and ``kuavo_s45/scene.xml`` (it, a floor and a light), so that
``python -m mujoco.viewer --mjcf=sim_hw/models/kuavo_s45/scene.xml`` opens the robot without our code.

``python -m sim_hw.models`` rewrites them; a test fails when the committed files and the generator differ.
"""
from __future__ import annotations

from pathlib import Path

from drivers.robot import ROBOT, RobotDescription
from sim_hw.mjcf import WORLD_ASSETS, build_mjcf, world_geoms

MODEL_DIR = Path(__file__).resolve().parent / "kuavo_s45"


def model_files(robot: RobotDescription = ROBOT) -> dict[str, str]:
    """File name -> text of the committed model (position actuators at the policy gains' targets: the
    viewer's sliders then move joints, as Menagerie's models do)."""
    scene = f"""<mujoco model="{robot.name} scene">
  <include file="kuavo.xml"/>
  <statistic center="0 0 0.8" extent="1.8"/>
  <asset>
{WORLD_ASSETS}
  </asset>
  <worldbody>
{world_geoms()}
  </worldbody>
</mujoco>
"""
    return {"kuavo.xml": build_mjcf(robot, actuators="position", world=False), "scene.xml": scene}


def write(directory: Path = MODEL_DIR) -> list[Path]:
    directory.mkdir(parents=True, exist_ok=True)
    out = []
    for name, text in model_files().items():
        path = directory / name
        path.write_text(text)
        out.append(path)
    return out
