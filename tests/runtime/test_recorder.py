"""Flight recorder: MCAP written and read back with the mcap reader, fault ring, hostile input, cost."""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
from mcap.reader import make_reader

from runtime.recorder import FlightRecorder

NJ = 29


def _read(path: Path) -> dict[str, list[dict]]:
    """Decoded messages per topic; also checks schema/encoding and the summary written by close()."""
    out: dict[str, list[dict]] = {"tick": [], "event": []}
    views = 0  # the Foxglove topics beside them (tests/runtime/test_foxglove.py decodes those)
    with open(path, "rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages():
            if channel.topic not in out:
                views += 1
                continue
            assert channel.message_encoding == "json" and schema.encoding == "jsonschema"
            json.loads(schema.data)
            out[channel.topic].append(json.loads(message.data))
        summary = reader.get_summary()
    assert summary is not None and summary.statistics is not None
    assert summary.statistics.message_count == sum(map(len, out.values())) + views
    return out


def _tick(rec: FlightRecorder, i: int, rng: np.random.Generator) -> None:
    rec.record_tick(t=i * 0.02, state="WALK", obs=rng.normal(size=96), action=rng.normal(size=NJ),
                    targets=rng.normal(size=NJ), timings={"wake": 1e-4, "observe": 3e-4, "infer": 2e-3,
                                                          "send": 5e-5}, faults=[])


def test_ticks_and_events_round_trip(tmp_path: Path) -> None:
    path = tmp_path / "run" / "flight.mcap"
    rng = np.random.default_rng(0)
    with FlightRecorder(path) as rec:
        rec.record_event("state", old="IDLE", new="WALK")
        for i in range(300):
            _tick(rec, i, rng)
        rec.record_event("teleop", request="stop")
    msgs = _read(path)
    assert len(msgs["tick"]) == 300 and [m["kind"] for m in msgs["event"]] == ["state", "teleop"]
    first = msgs["tick"][0]
    assert set(first) == {"t", "state", "obs", "action", "targets", "timings", "faults"}
    assert [m["t"] for m in msgs["tick"]] == [i * 0.02 for i in range(300)]
    assert len(first["obs"]) == 96 and len(first["action"]) == NJ and first["timings"]["infer"] == 2e-3
    assert rec.stats["written"] == 302 and rec.stats["dropped"] == rec.stats["errors"] == 0


def test_a_long_recording_is_split_into_finished_parts_that_lose_no_tick(tmp_path: Path) -> None:
    """Parts of ``split_s``: every part finished (summary and footer), the ticks across them complete and in
    order; a new recording beside the same first file removes the parts of the earlier one."""
    from runtime.recorder import is_finished, part_paths

    path = tmp_path / "flight.mcap"
    rng = np.random.default_rng(0)
    with FlightRecorder(path, split_s=0.3) as rec:
        for i in range(100):
            _tick(rec, i, rng)
            time.sleep(0.01)
    parts = part_paths(path)
    assert parts == rec.parts and len(parts) >= 3 and rec.stats["parts"] == len(parts)
    assert [p.name for p in parts[:3]] == ["flight.mcap", "flight.001.mcap", "flight.002.mcap"]
    assert all(is_finished(p) for p in parts)
    ticks = [m["t"] for p in parts for m in _read(p)["tick"]]
    assert ticks == [i * 0.02 for i in range(100)]
    with FlightRecorder(path) as again:
        _tick(again, 0, rng)
    assert part_paths(path) == [path] and len(_read(path)["tick"]) == 1


def test_a_part_length_that_is_not_a_positive_number_is_refused(tmp_path: Path) -> None:
    import pytest

    for bad in (0, -1.0, float("nan"), float("inf"), True, "600"):
        with pytest.raises(ValueError, match="split_s"):
            FlightRecorder(tmp_path / "f.mcap", split_s=bad)


def test_nan_becomes_null_and_numpy_scalars_convert(tmp_path: Path) -> None:
    path = tmp_path / "f.mcap"
    with FlightRecorder(path) as rec:
        rec.record_tick(action=np.array([1.0, np.nan, np.inf]), q=np.float32(0.5), n=np.int64(3),
                        x=float("nan"), m=np.array([[1, 2], [3, 4]], dtype=np.int16), z=np.array(np.nan),
                        b=np.array([True, False]))
    (m,) = _read(path)["tick"]
    assert m["action"] == [1.0, None, None] and m["q"] == 0.5 and m["n"] == 3 and m["x"] is None
    assert m["m"] == [[1, 2], [3, 4]] and m["z"] is None and m["b"] == [True, False]
    assert isinstance(m["t"], float)  # defaulted to the monotonic clock


def test_snapshot_is_a_copy(tmp_path: Path) -> None:
    path = tmp_path / "f.mcap"
    a, timings = np.zeros(3), {"wake": 0.0}
    with FlightRecorder(path) as rec:
        rec.record_tick(action=a, timings=timings)
        a[:] = 7.0
        timings["wake"] = 9.0
    (m,) = _read(path)["tick"]
    assert m["action"] == [0.0, 0.0, 0.0] and m["timings"] == {"wake": 0.0}


def test_ring_keeps_last_ticks_and_dumps_on_fault(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    with FlightRecorder(tmp_path / "flight.mcap", ring_seconds=1.0, rate_hz=50.0) as rec:
        for i in range(200):
            _tick(rec, i, rng)
        rec.record_event("fault", code="joint_over_temp", joint=7)
        out = rec.dump("joint_over_temp")
    assert out is not None and out.exists() and out.parent == tmp_path and out != tmp_path / "flight.mcap"
    msgs = _read(out)
    ts = [m["t"] for m in msgs["tick"]]
    assert ts == [i * 0.02 for i in range(200 - 51, 200)]  # 1 s at 50 Hz (+1 tick), newest last
    assert [m["kind"] for m in msgs["event"]] == ["fault", "dump"]
    assert msgs["event"][1]["reason"] == "joint_over_temp"
    with open(out, "rb") as f:
        (meta,) = list(make_reader(f).iter_metadata())
    assert meta.name == "dump" and meta.metadata["reason"] == "joint_over_temp"
    assert rec.stats["dumps"] == 1
    assert len(_read(tmp_path / "flight.mcap")["tick"]) == 200


def test_ring_drops_ticks_older_than_ring_seconds(tmp_path: Path) -> None:
    rec = FlightRecorder(None, ring_seconds=0.2, rate_hz=1000.0, dump_dir=tmp_path)
    for i in range(10):
        rec.record_tick(i=i)
    time.sleep(0.3)
    for i in range(10, 15):
        rec.record_tick(i=i)
    out = rec.dump("test")
    rec.close()
    assert out is not None and out.parent == tmp_path
    assert [m["i"] for m in _read(out)["tick"]] == [10, 11, 12, 13, 14]


def test_weird_input_never_raises(tmp_path: Path) -> None:
    path = tmp_path / "f.mcap"
    loop: list = []
    loop.append(loop)
    with FlightRecorder(path, max_array_len=4096) as rec:
        rec.record_tick(huge=np.zeros(2_000_000), big_list=list(range(10_000)), obj=object(), s={1, 2},
                        c=np.array([1 + 2j]), raw=b"\x00\xff", loop=loop, nested={"a": {"b": [np.nan]}},
                        keys={(1, 2): 3, None: 4}, text="caf\u00e9 \ud800")
        rec.record_event("fault", exc=ValueError("boom"))
        rec.record_tick(t="not a number", state=None)
    msgs = _read(path)
    weird, odd = msgs["tick"]
    assert weird["huge"] == {"truncated": True, "shape": [2_000_000], "dtype": "float64"}
    assert weird["big_list"] == {"truncated": True, "len": 10_000}
    assert weird["obj"] == "<unserialisable object>" and weird["s"] == "<unserialisable set>"
    assert weird["c"] == ["<unserialisable complex>"] and weird["raw"] == "<unserialisable bytes>"
    assert weird["nested"] == {"a": {"b": [None]}} and weird["keys"] == {"(1, 2)": 3, "None": 4}
    assert msgs["event"][0]["exc"] == "<unserialisable ValueError>" and odd["t"] == "not a number"
    st = rec.stats
    assert st["truncated"] == 2 and st["unserialisable"] >= 6 and st["errors"] == 0
    assert st["ticks"] == 2 and st["written"] == 3


def test_never_blocks_when_queue_full(tmp_path: Path) -> None:
    rec = FlightRecorder(tmp_path / "f.mcap", queue_size=2)
    rng = np.random.default_rng(2)
    for i in range(2000):
        _tick(rec, i, rng)
    rec.close()
    st = rec.stats
    assert st["written"] + st["dropped"] == 2000 and st["written"] == len(_read(tmp_path / "f.mcap")["tick"])
    rec.record_tick(after="close")  # neither raises nor reopens the file
    rec.close()
    assert rec.stats["ticks"] == 2001


def test_record_tick_is_cheap(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    obs, action, targets = rng.normal(size=96), rng.normal(size=NJ), rng.normal(size=NJ)
    timings = {"wake": 1e-4, "observe": 3e-4, "infer": 2e-3, "send": 5e-5}
    costs = []
    with FlightRecorder(tmp_path / "f.mcap", queue_size=4096) as rec:
        for i in range(2000):
            t0 = time.perf_counter()
            rec.record_tick(t=i * 0.02, state="WALK", obs=obs, action=action, targets=targets,
                            timings=timings, faults=[])
            costs.append(time.perf_counter() - t0)
            if i % 50 == 0:
                time.sleep(0.001)  # let the writer thread run, as between real 50 Hz ticks
    median_us = float(np.median(costs)) * 1e6
    print(f"record_tick median {median_us:.1f} us, p99 {np.percentile(costs, 99) * 1e6:.1f} us")
    assert median_us < 300.0  # target < 100 us; generous for 2 shared cores


def test_a_sigkilled_runtime_leaves_a_recording_the_standard_reader_reads_after_recovery(tmp_path):
    """SIGKILL ``guidewalk-run`` and its recorder's process mid-run (a killed runtime alone leaves a finished
    file: its recorder finishes it, tests/runtime/test_recorder_process.py): the torn flight.mcap is
    unreadable to the standard reader; the next start in the same run folder recovers it, and it holds the
    ticks up to within a second of the kill."""
    import os
    import signal
    import subprocess
    import sys

    from mcap.reader import make_reader

    from drivers.zenoh_link import free_port, loopback_endpoint
    from runtime.recorder import is_finished

    out = tmp_path / "run"

    def start(duration: float) -> subprocess.Popen:
        return subprocess.Popen([sys.executable, "-m", "runtime.cli", "--sim", "--rig", "desktop", "--stand-only",
                                 "--duration", str(duration), "--no-status", "--out", str(out),
                                 "--teleop-endpoint", loopback_endpoint(free_port())],
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)

    run = start(60)
    flight = out / "flight.mcap"
    deadline = time.monotonic() + 60
    while not (flight.exists() and flight.stat().st_size > 300_000):  # a few seconds of ticks (about 2 KB each)
        assert time.monotonic() < deadline and run.poll() is None, "the run did not record"
        time.sleep(0.2)
    from pathlib import Path

    recorder = [int(c) for t in Path(f"/proc/{run.pid}/task").iterdir() for c in (t / "children").read_text().split()
                if b"runtime.recorder_process" in Path(f"/proc/{c}/cmdline").read_bytes()]
    assert len(recorder) == 1
    os.kill(recorder[0], signal.SIGKILL)  # first: once the runtime is gone, it would finish the file
    run.send_signal(signal.SIGKILL)
    t_kill = time.time()
    run.wait(timeout=10)
    assert not is_finished(flight)
    again = start(0.5)
    again.wait(timeout=120)
    recovered = sorted(out.glob("flight-recovered-*.mcap"))
    assert len(recovered) == 1 and is_finished(recovered[0]) and is_finished(flight)
    with open(recovered[0], "rb") as f:
        msgs = [m for _, _, m in make_reader(f).iter_messages(topics=["tick"])]
    assert len(msgs) > 50
    assert t_kill - msgs[-1].log_time * 1e-9 < 1.2, t_kill - msgs[-1].log_time * 1e-9
