"""The wheel is what a user installs: built from the repository, installed outside it (no editable
install on the path first), it carries the shipped student and the reference gait and no training
state, and ``guidewalk-run --sim`` runs from it with the shipped student."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import zipfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def test_the_wheel_carries_its_data_and_runs_the_shipped_student_outside_the_repository(tmp_path):
    dist = tmp_path / "dist"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(dist),
                    str(REPO)], check=True, capture_output=True, timeout=600, cwd=tmp_path)
    wheel = next(dist.glob("guidewalk_kuavo-*.whl"))
    names = set(zipfile.ZipFile(wheel).namelist())
    for needed in ("policy/weights/student.pt", "policy/weights/provenance.json", "training/data/reference_gait.npz",
                   "runtime/cli.py", "sim_hw/emulator.py"):
        assert needed in names, needed
    assert not any(n.startswith("training/checkpoints/") for n in names)  # resumable state stays in the repository
    assert wheel.stat().st_size < 10e6
    site = tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target", str(site), str(wheel)],
                   check=True, capture_output=True, timeout=600)
    env = {**os.environ, "PYTHONPATH": str(site)}  # ahead of the editable install of the checkout
    where = subprocess.run([sys.executable, "-c", "import runtime, training.amp as a, os; "
                            "print(runtime.__file__); print(os.path.exists(a.DEFAULT_DATA_PATH))"],
                           capture_output=True, text=True, env=env, cwd=tmp_path, timeout=120)
    lines = where.stdout.split()
    assert lines[0].startswith(str(site)) and lines[1] == "True", where.stdout + where.stderr
    out = tmp_path / "run"
    run = subprocess.run([sys.executable, "-m", "runtime.cli", "--sim", "--rig", "lockstep", "--scene", "flat",
                          "--goal", "1,0,0", "--duration", "6", "--no-status", "--out", str(out),
                          "--teleop-endpoint", f"tcp/127.0.0.1:{_free_port()}"],
                         capture_output=True, text=True, env=env, cwd=tmp_path, timeout=300)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["policy"].startswith(str(site)), summary["policy"]
    events = json.loads((out / "events.json").read_text())
    pre = next(e for e in events if e["kind"] == "preflight")
    assert pre["policy"] == "verified", (pre, run.stderr[-1000:])


def _free_port() -> int:
    from drivers.zenoh_link import free_port

    return free_port()
