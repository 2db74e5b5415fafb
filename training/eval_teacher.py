"""``guidewalk-train eval-teacher``: velocity tracking and fall rate of the locomotion teacher per terrain.

Fixed seeds, one terrain type per batch and grid (flat, stairs up/down, slopes up/down, beam) at a
chosen difficulty level, >= 100 episodes each, deterministic policy (the actor's mean), no pushes.
Commands are drawn once per episode from the full ranges (vx in [0.2, 1.0] m/s, wz in
[-1, 1] rad/s), or up to ``vx_max``/``wz_max`` (the range the command curriculum has reached, say).
``robot``: "randomised" draws training's domain-randomised variants (friction down to 0.4, +5 kg,
gains +-15 %; a different draw per terrain), "nominal" is the robot description as it is (actuator
latency still 0-20 ms). Besides falls it reports how far the robots walked, since a robot that stops in
front of a riser never falls: ``progress`` (the share of the commanded path walked forward, along the
heading) and ``crossed`` (of the robots commanded a metre or more past the tile's goal, the share that
got as far along the tile as the goal, past the stairs, ramp or beam). A robot that walks past the far
end of its tile's scene is done there, neither fallen nor timed out (``left_the_tile_ahead``): beyond
lies the next level's tile, whose start platform once made a wall that counted its falls against this
terrain. Prints a table and writes JSON next to the checkpoint.
"""
from __future__ import annotations

import copy
import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from drivers import wire
from sim_hw.geometry import Scene
from sim_hw.scenes import build_scene
from training.composite_teacher import TeacherCheckpoint
from training.distributed import LocalRunner
from training.env import KuavoLocoEnv
from training.teacher import env_config, train_config
from training.terrain import TERRAIN_TYPES, level_params

ROBOTS = ("randomised", "nominal")


def off_the_edge(kind: str, xy: np.ndarray, tile: Scene) -> np.ndarray:
    """Whether falls at tile-frame positions ``xy`` (N, 2; the start at the origin, +x ahead) lie beside the
    tile's feature or behind a down tile's start platform, by the tile scene's own primitives (a hill's
    top, not its foot): where a turning robot walks off a raised tile rather than over the stairs or the
    ramp. Stepping off is the beam's own test, and flat ground has no edge."""
    xy = np.atleast_2d(xy)
    rects = [(b.center[0] - b.half_size[0], b.center[1] - b.half_size[1], b.center[1] + b.half_size[1])
             for b in tile.boxes]
    rects += [(f.center[0] - f.top_half[0], f.center[1] - f.top_half[1], f.center[1] + f.top_half[1])
              for f in tile.frustums]
    if kind in ("flat", "beam") or not rects:
        return np.zeros(len(xy), dtype=bool)
    x_back, y_min, y_max = np.array(rects).T
    off = (xy[:, 1] < y_min.min()) | (xy[:, 1] > y_max.max())
    if kind.endswith("_down"):  # the platform the robot starts on is the rearmost primitive
        off |= xy[:, 0] < x_back.min()
    return off


def evaluate_teacher(checkpoint: Path, preset: str = "cpu", episodes: int = 100, level: int = 2, seed: int = 123,
                     episode_s: float = 10.0, nthread: int = 2, vx_max: float | None = None,
                     wz_max: float | None = None, robot: str = "randomised") -> dict:
    if robot not in ROBOTS:
        raise ValueError(f"robot must be one of {ROBOTS}, not {robot!r}")
    torch.set_num_threads(1)
    ckpt = TeacherCheckpoint.read(checkpoint)  # the physics it was trained with: residual origin, gain blend
    results = {}
    for t, kind in enumerate(tqdm(TERRAIN_TYPES, desc="eval-teacher", unit="terrain")):
        cfg = env_config(preset, seed + t, nthread)
        # one terrain type per grid (as ``training.evaluate`` does): in the training grid a robot that
        # wandered sideways off its tile met the 9-10 cm side edges of the neighbouring stairs and ramps;
        # and the levels twice as far apart: a slope-down hill's back begins 3.5 m behind its start,
        # which in the training grid is 1 m short of the goal of the tile before
        cfg = replace(cfg, num_envs=episodes, episode_s=episode_s, max_init_level=0, type_weights=None,
                      terrain=replace(cfg.terrain, types=(kind,), tile_length=2 * cfg.terrain.tile_length),
                      residual_reference=ckpt.residual_reference, gain_blend_start=ckpt.gain_blend,
                      arms_active=ckpt.arms_active,
                      dr=replace(cfg.dr, push_interval_s=1e9, variants=1 if robot == "nominal" else cfg.dr.variants))
        vx_hi, wz_hi = vx_max or cfg.commands.vx[1], wz_max or cfg.commands.wz[1]
        if not (0.2 < vx_hi <= cfg.commands.vx[1] and 0 < wz_hi <= cfg.commands.wz[1]):
            raise ValueError(f"vx_max must be in (0.2, {cfg.commands.vx[1]}] and wz_max in (0, {cfg.commands.wz[1]}]")
        cfg.commands = replace(cfg.commands, initial_vx_max=vx_hi, initial_wz_max=wz_hi, resample_s=(1e9, 1e9),
                               standing_fraction=0.0, straight_fraction=0.0, vx=(0.2, vx_hi), wz=(-wz_hi, wz_hi),
                               heading_gain=0.0)  # open-loop rates, as the guidance gives them
        env = KuavoLocoEnv(cfg)
        env.tile_type[:] = 0
        lvl = min(level, cfg.terrain.levels - 1)
        env.level[:] = lvl
        env._reset_envs(np.arange(episodes))
        env._refresh_views(np.arange(episodes))
        runner = LocalRunner(env, copy.deepcopy(train_config(preset, amp=cfg.amp)), log_dir=None, device="cpu")
        runner.load(str(checkpoint), load_cfg={"actor": True}, strict=False)
        policy = runner.get_inference_policy()
        obs = env._observations()
        tile = level_params(kind, lvl, cfg.terrain.levels, cfg.terrain.tile_width,
                            pyramid_stairs=cfg.terrain.pyramid_stairs, hills=cfg.terrain.hills)
        tile_scene = build_scene(kind, **tile)
        origin = env.terrain.origins[lvl, 0]
        fell, left = np.zeros(episodes, dtype=bool), np.zeros(episodes, dtype=bool)
        done = np.zeros(episodes, dtype=bool)
        fall_xy = np.zeros((episodes, 2))
        walked, commanded, crossed = np.zeros(episodes), np.zeros(episodes), np.zeros(episodes, dtype=bool)
        goal_ahead = np.zeros(episodes)
        vx_err, wz_err = [[] for _ in range(episodes)], [[] for _ in range(episodes)]
        with torch.inference_mode():
            for _ in range(env.max_episode_length):
                before = env.base_pos[:, :2].copy()  # a step is reset by the time it returns
                # past the far end of its tile a robot walks the next level's: its episode ends there
                left |= ~done & (before[:, 0] - origin[0] > tile_scene.extent[1])
                done |= left
                live = ~done
                walked[live], commanded[live] = env.forward_m[live], env.commanded_m[live]
                crossed[live], goal_ahead[live] = env.crossed(np.flatnonzero(live)), env.goal_ahead_m[live]
                obs, _, dones, extras = env.step(policy(obs))
                err_v = np.abs(env.base_lin_vel[:, 0] - env.commands[:, 0])
                err_w = np.abs(env.base_ang_vel[:, 2] - env.commands[:, 1])
                for i in np.nonzero(live)[0]:
                    vx_err[i].append(err_v[i])
                    wz_err[i].append(err_w[i])
                d = dones.numpy() & live
                fall = d & ~extras["time_outs"].numpy()
                fell |= fall
                fall_xy[fall] = before[fall]  # one policy step before the fall
                done |= d
                if done.all():
                    break
        env.close()
        tile_xy = fall_xy[fell] - origin
        # crossed counts the robots whose commands alone would carry them a metre past the goal's line
        far = commanded >= goal_ahead + 1.0
        results[kind] = {"episodes": episodes, "level": lvl, "robot": robot, "vx_range": [0.2, vx_hi],
                         "wz_range": [-wz_hi, wz_hi],
                         "fall_rate": float(fell.mean()),
                         # forward walked / commanded path, and the share that got as far as the tile's
                         # goal (past the feature): a robot that stops in front of a riser never falls
                         "progress": float(np.mean(walked / np.maximum(commanded, 1e-6))),
                         "crossed": float(np.mean(crossed[far])) if far.any() else float("nan"),
                         "crossed_of": int(far.sum()),
                         # the tile's shape as the terrain built it: stairs down as a pyramid, the others as hills
                         "pyramid": kind == "stairs_down" and tile.get("pyramid", False),
                         "hill": kind != "stairs_down" and any(tile.get(k, False) for k in ("pyramid", "hill")),
                         "falls_off_the_edge": int(off_the_edge(kind, tile_xy, tile_scene).sum()),
                         "left_the_tile_ahead": int(left.sum()),
                         "fall_xy_m": np.round(tile_xy, 2).tolist(),  # tile frame: the start at 0, +x ahead
                         "vx_error_mps": float(np.mean([np.mean(e[25:]) for e in vx_err if len(e) > 25] or [np.nan])),
                         "wz_error_radps": float(np.mean([np.mean(e[25:]) for e in wz_err if len(e) > 25] or [np.nan]))}
    return results


def format_table(results: dict) -> str:
    rows = ["| terrain | episodes | level | robot | commands | fall rate | of them off the tile's edges | progress "
            "| crossed | left the tile ahead | vx error (m/s) | wz error (rad/s) |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for kind, r in results.items():
        cmd = f"vx {r['vx_range'][0]:g}-{r['vx_range'][1]:g}, wz ±{r['wz_range'][1]:g}"
        rows.append(f"| {kind} | {r['episodes']} | {r['level']} | {r['robot']} | {cmd} | "
                    f"{100 * r['fall_rate']:.1f} % | {r['falls_off_the_edge']} | {100 * r['progress']:.0f} % "
                    f"| {100 * r['crossed']:.0f} % of {r['crossed_of']} | {r['left_the_tile_ahead']} | {r['vx_error_mps']:.3f} "
                    f"| {r['wz_error_radps']:.3f} |")
    return "\n".join(rows)


def run(checkpoint: Path, preset: str, episodes: int, level: int, seed: int, out: Path | None,
        vx_max: float | None = None, wz_max: float | None = None, robot: str = "randomised") -> dict:
    results = evaluate_teacher(checkpoint, preset, episodes, level, seed, vx_max=vx_max, wz_max=wz_max, robot=robot)
    table = format_table(results)
    print(table)
    out = out or checkpoint.with_name("eval_teacher.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(wire.json_safe({"checkpoint": str(checkpoint), "preset": preset, "seed": seed,
                                              "robot": robot, "results": results}), indent=2))
    out.with_suffix(".md").write_text(table + "\n")
    return results
