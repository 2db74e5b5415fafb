"""Benches that cannot rot: every script in bench/ runs with ``--quick`` (the same code path, seconds long)
and exits 0. The figures are the benches' own business; here only that they still run."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[1] / "bench"
SCRIPTS = sorted(p.name for p in BENCH.glob("*.py") if not p.name.startswith("_"))
OWN_TESTS = {"teleop_flood.py": "tests/runtime/test_teleop_flood.py"}  # run by a test of their own


def test_every_bench_is_listed():
    assert len(SCRIPTS) >= 12 and "teleop_flood.py" in SCRIPTS


@pytest.mark.parametrize("script", [s for s in SCRIPTS if s not in OWN_TESTS])
def test_bench_runs_quick(script, tmp_path):
    extra = ["--out", str(tmp_path / "out")] if "--out" in (BENCH / script).read_text() else []
    proc = subprocess.run([sys.executable, str(BENCH / script), "--quick", *extra], capture_output=True, text=True,
                          timeout=600, cwd=tmp_path)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
