"""The presets are the recipe: the `cpu` preset builds today exactly the config the committed teacher
checkpoint was trained with (its config.json), so resuming or retraining it reproduces that run."""
from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

from training.teacher import env_config, train_config

COMMITTED = Path(__file__).resolve().parents[2] / "training" / "checkpoints" / "teacher_cpu" / "config.json"


def as_json(value):
    return json.loads(json.dumps(value, default=str))


def differences(committed, today, path: str = "") -> list[str]:
    """Where ``today`` differs from ``committed`` in a key the committed file has (new keys are additions)."""
    if isinstance(committed, dict):
        if not isinstance(today, dict):
            return [f"{path}: {committed!r} -> {today!r}"]
        return [d for k, v in committed.items() for d in differences(v, today.get(k, "<missing>"), f"{path}.{k}")]
    return [] if committed == today else [f"{path}: {committed!r} -> {today!r}"]


def test_the_cpu_preset_builds_the_committed_teachers_config():
    committed = json.loads(COMMITTED.read_text())
    assert committed["preset"] == "cpu"
    env = as_json(asdict(env_config("cpu", seed=committed["seed"], nthread=committed["env"]["nthread"])))
    train = as_json(train_config("cpu"))
    # the reference-gait file is named by its absolute path on the machine that trained
    committed["train"]["algorithm"]["amp_cfg"].pop("data_path")
    train["algorithm"]["amp_cfg"].pop("data_path")
    assert differences(committed["env"], env, "env") == []
    assert differences(committed["train"], train, "train") == []


def test_the_paper_preset_is_the_same_recipe_at_the_papers_scale():
    from training.teacher import RECIPE

    cpu, paper = asdict(env_config("cpu")), asdict(env_config("paper"))
    assert all(cpu[k] == paper[k] for k in RECIPE), [k for k in RECIPE if cpu[k] != paper[k]]
    assert paper["num_envs"] == 4096 and paper["terrain"]["levels"] == 10
    scale = {"num_envs", "terrain", "dr", "physics"}  # physics: 4096 worlds are a GPU's work
    assert {k for k in cpu if cpu[k] != paper[k]} <= scale


def test_the_paper_presets_train_on_warp_unless_told_otherwise():
    from training.cli import _preset_physics
    from training.student import StudentRun

    assert env_config("paper").physics == "warp" and env_config("cpu").physics == "rollout"
    assert env_config("paper", physics="rollout").physics == "rollout"
    assert _preset_physics("teacher", "paper") == _preset_physics("student", "paper") == "warp"
    assert _preset_physics("teacher", "cpu") == _preset_physics("student", "cpu") == "rollout"
    assert StudentRun(Path("t.pt"), "paper").physics == "warp" and StudentRun(Path("t.pt"), "cpu").physics == "rollout"
