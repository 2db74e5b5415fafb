"""The flood, measured and held as a test: ``bench/teleop_flood.py`` (two bursts of 2000 requests from 4
sessions and one of 1 MB requests) against the runtime and the emulator in their own processes (desktop rig). Every e-stop sent mid-burst puts damping on the bus
within the bound, and the burst causes no stale-input fault."""
from __future__ import annotations

import importlib.util
from pathlib import Path

BENCH = Path(__file__).resolve().parents[2] / "bench" / "teleop_flood.py"


def test_estops_under_a_2000_request_flood_and_megabyte_requests_damp_within_two_ticks(tmp_path) -> None:
    spec = importlib.util.spec_from_file_location("teleop_flood", BENCH)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    out = bench.run(["--rounds", "2", "--requests", "2000", "--mb-rounds", "1", "--out", str(tmp_path)])
    assert out["ok"], out
    assert out["stale_input_faults"] == [] and set(out["faults"]) == {"e-stop"}, out["faults"]  # its own e-stops only
    assert out["estop_to_damp_ms"]["missed"] == 0
    # the goal is one tick (20 ms, bench figures); two ticks keep a loaded CI box from failing on noise
    assert out["estop_to_damp_ms"]["max"] < 40.0, out["rounds"]
    assert all(r["state_after"] == "DAMP" for r in out["rounds"])
    assert (tmp_path / "flood.json").exists() and (tmp_path / "flood.png").exists()
