"""Offscreen pictures of the emulated robot (README image, ``--snapshot``); GL backend: see sim_hw/__init__."""
from __future__ import annotations


def snapshot(model, data, path: str, width: int = 1280, height: int = 720, distance: float = 4.2,
             azimuth: float = 135.0, elevation: float = -22.0) -> str:
    """Render the scene from a free camera looking at the robot and write a PNG to ``path``."""
    import mujoco
    from PIL import Image

    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_FREE
    cam.lookat[:] = data.body("base_link").xpos + [1.2, 0.0, -0.35]
    cam.distance, cam.azimuth, cam.elevation = distance, azimuth, elevation
    with mujoco.Renderer(model, height=height, width=width) as renderer:
        renderer.update_scene(data, camera=cam)
        pixels = renderer.render()
    Image.fromarray(pixels).save(path)
    return path
