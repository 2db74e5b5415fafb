"""The layers of ARCHITECTURE.md hold: import-linter's contracts in pyproject.toml, over every import
(lazy ones inside functions included). A wrong import fails here, naming the chain of modules."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def test_the_import_contracts_hold():
    lint = Path(sys.executable).with_name("lint-imports")
    proc = subprocess.run([str(lint), "--config", str(REPO / "pyproject.toml"), "--no-cache"], cwd=REPO,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-2000:]
    assert "5 kept, 0 broken" in proc.stdout


def _zenoh_callbacks(path: Path) -> list[str]:
    """``declare_subscriber``/``declare_queryable`` calls in ``path`` whose handler is not one of zenoh's
    channels (``zenoh.handlers.*``): a Python callable run on zenoh's threads."""
    import ast

    found = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if not (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)
                and node.func.attr in ("declare_subscriber", "declare_queryable")):
            continue
        handler = node.args[1] if len(node.args) > 1 else next(
            (k.value for k in node.keywords if k.arg == "handler"), None)
        if handler is None or not ast.unparse(handler).startswith("zenoh.handlers."):
            found.append(f"{path.relative_to(REPO)}:{node.lineno} {ast.unparse(node)[:80]}")
    return found


def test_the_runtime_process_runs_no_python_on_zenohs_threads():
    """A callback would take the GIL on a zenoh I/O thread, off the control thread's CPU (docs/realtime.md):
    the runtime process's subscribers and queryables hand samples to zenoh's channels instead."""
    files = [f for layer in ("runtime", "drivers", "perception", "policy") for f in (REPO / layer).rglob("*.py")]
    assert len(files) > 40
    assert [c for f in files for c in _zenoh_callbacks(f)] == []
    assert _zenoh_callbacks(REPO / "sim_hw" / "emulator.py")  # the check finds one (the emulator may use them)
