"""What the HIL benches share: one ``guidewalk-run --sim`` subprocess and its summary.json."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from drivers.zenoh_link import free_port, loopback_endpoint  # noqa: E402


def run_sim(args: list[str], out: Path, policy: str | None = None, time_budget: float | None = None) -> dict:
    """``guidewalk-run --sim ARGS`` into ``out`` on a free teleop port, quiet; its summary.json."""
    cmd = [sys.executable, "-m", "runtime.cli", "--sim", *args, "--out", str(out), "--no-status",
           "--teleop-endpoint", loopback_endpoint(free_port())]
    if policy:
        cmd += ["--policy", policy]
    if time_budget is not None:
        cmd += ["--time-budget", str(time_budget)]
    (out / "latch.json").unlink(missing_ok=True)  # an earlier run's fault would boot this one latched in DAMP
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    if not (out / "summary.json").exists():
        raise RuntimeError(f"{' '.join(args)}: no summary: {proc.stderr[-1500:]}")
    return json.loads((out / "summary.json").read_text())
