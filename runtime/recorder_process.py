"""The flight recorder and the Foxglove live view in their own process, fed through shared memory.

Why a process: the JSON and Foxglove encoding of every tick, the MCAP compression, the disk writes and
the live view's logging held the GIL for about a third of the time any thread of the runtime held it
(``py-spy record --gil``, docs/realtime.md), each piece a C call that does not yield at the switch
interval. A SCHED_FIFO control thread waking on time then waited for it. Here the control thread only
pickles its tick (one C call, arrays by value) into ``runtime.shm_ring``; no thread of the runtime's
process wakes to record. The recorder's process runs at the runtime's own priority: at nice 10, a busy
process at nice 0 on the same CPU left it a tenth of the core, and it dropped 7 % of the ticks
(docs/realtime.md); ``runtime_cpus`` keeps it off the control thread's CPU.

``RecorderProcess`` keeps ``FlightRecorder``'s interface (``record_tick``, ``record_event``, ``dump``,
``stats``, ``close``). Commands (dump, stats, close) go over the child's stdin and are answered on its
stdout as JSON lines; a child that dies costs the recording, never the run (``stats`` says so), and a
parent that dies closes the child's stdin, so the child finishes the file and exits.
Run as ``python -m runtime.recorder_process --ring R --out F [--foxglove PORT]`` (by the parent only).
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import pickle
import select
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path
from typing import Any

import numpy as np

from runtime.recorder import SPLIT_S, checked_split_s, thinned_images
from runtime.shm_ring import ShmRing, ring_dir

log = logging.getLogger(__name__)
_PUMP_S = 0.02  # the child reads the ring at 50 Hz: a tick's worth each time
_NICE = 0
_LOSSLESS_WAIT_S = 10.0  # a lossless writer waits this long for a stuck reader, then drops


class RecorderError(RuntimeError):
    """The recorder's process did not start (its message says why: a Foxglove port in use, say)."""


def _picklable(fields: dict) -> dict:
    """The fields with each value pickle refuses replaced by a note, so one odd value costs only itself."""
    out = {}
    for k, v in fields.items():
        try:
            pickle.dumps(v, protocol=pickle.HIGHEST_PROTOCOL)
            out[k] = v
        except Exception:  # noqa: BLE001 - anything pickle refuses
            out[k] = f"<unserialisable {type(v).__name__}>"
    return out


class RecorderProcess:
    """The parent's side: records go into the ring, commands to the child."""

    def __init__(self, path: str | Path, rate_hz: float = 50.0, foxglove_port: int | None = None,
                 perception_every: int = 5, slots: int = 512, slot_bytes: int = 16384,
                 lossless: bool = False, start_timeout_s: float = 30.0, split_s: float = SPLIT_S) -> None:
        if not isinstance(perception_every, int) or perception_every < 1:
            raise ValueError(f"perception_every must be a positive int, got {perception_every!r}")
        split_s = checked_split_s(split_s)
        self.path = Path(path)
        self.perception_every = perception_every
        # lossless (a lockstep rig, where waiting only slows simulated time): a full ring waits for the
        # reader; otherwise the record is dropped and counted
        self.lossless = lossless
        self._ring = ShmRing.create(ring_dir() / f"guidewalk-recorder-{os.getpid()}-{uuid.uuid4().hex[:8]}.ring",
                                    slots, slot_bytes)
        self._write_lock = threading.Lock()  # one writer at a time: the control, teleop and supervisor threads
        self._ctl_lock = threading.Lock()  # one command at a time
        self._counts = dict(ticks=0, events=0, dropped=0, oversize=0, unserialisable=0, errors=0, command_errors=0)
        self._final: dict | None = None  # the child's last stats, once it has closed
        self._final_view: dict | None = None
        self._closed = False
        cmd = [sys.executable, "-m", "runtime.recorder_process", "--ring", str(self._ring.path), "--out", str(self.path),
               "--rate-hz", repr(float(rate_hz)), "--split-s", repr(float(split_s)), "--nice", str(_NICE)] + ([] if foxglove_port is None else ["--foxglove", str(int(foxglove_port))])
        self._proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, bufsize=1)
        ready = self._read_reply(start_timeout_s)
        if ready is None or not ready.get("ready"):
            why = (ready or {}).get("error") or f"no answer within {start_timeout_s:g} s"
            self._kill()
            raise RecorderError(why)
        self.view_url: str | None = ready.get("foxglove")

    # --- the records: called from the control loop and the slow side -------------------------------
    def record_tick(self, perception: dict[str, np.ndarray] | None = None, **fields: Any) -> None:
        """Like ``FlightRecorder.record_tick``: cheap, never raises; the policy's height scan and depth
        ride along every ``perception_every``-th tick."""
        # no copy: the pickle below takes the arrays by value
        images, bad = thinned_images(perception, self._counts["ticks"], self.perception_every, copy=False)
        self._counts["unserialisable"] += bad
        self._counts["ticks"] += 1
        self._put("tick", fields, images)

    def record_event(self, kind: str, **fields: Any) -> None:
        self._counts["events"] += 1
        self._put("event", {"kind": kind, **fields}, None)

    def _put(self, channel: str, fields: dict, images: dict | None) -> None:
        try:
            stamp = (channel, time.monotonic(), time.time_ns())
            try:
                data = pickle.dumps((*stamp, fields, images), protocol=pickle.HIGHEST_PROTOCOL)
            except Exception:  # noqa: BLE001 - a value pickle refuses: record the rest
                self._counts["unserialisable"] += 1
                data = pickle.dumps((*stamp, _picklable(fields), images), protocol=pickle.HIGHEST_PROTOCOL)
            with self._write_lock:
                ok = self._ring.write(data)
                give_up = time.monotonic() + _LOSSLESS_WAIT_S
                while not ok and self.lossless and len(data) <= self._ring.capacity and time.monotonic() < give_up \
                        and self._proc.poll() is None:
                    time.sleep(0.001)
                    ok = self._ring.write(data)
            if not ok:
                self._counts["oversize" if len(data) > self._ring.capacity else "dropped"] += 1
        except Exception:  # noqa: BLE001 - the control loop must never see recorder trouble
            self._counts["errors"] += 1

    # --- commands ------------------------------------------------------------------------------------
    def _read_reply(self, timeout_s: float) -> dict | None:
        out = self._proc.stdout
        ready, _, _ = select.select([out], [], [], timeout_s)
        if not ready:
            return None
        line = out.readline()
        try:
            return json.loads(line) if line else None
        except json.JSONDecodeError:
            return None

    def _command(self, op: str, timeout_s: float, **args: Any) -> dict | None:
        with self._ctl_lock:
            if self._proc.poll() is not None:
                return None
            try:
                self._proc.stdin.write(json.dumps({"op": op, **args}) + "\n")
                self._proc.stdin.flush()
                reply = self._read_reply(timeout_s)
            except (OSError, ValueError):
                reply = None
            if reply is None:
                self._counts["command_errors"] += 1
            return reply

    def dump(self, reason: str) -> Path | None:
        """The last ``ring_seconds`` to a new MCAP (``FlightRecorder.dump``), the ticks up to now included;
        None on failure. Blocks for the dump: call it from a thread of its own."""
        reply = self._command("dump", 30.0, reason=str(reason))
        return Path(reply["path"]) if reply and reply.get("path") else None

    @property
    def alive(self) -> bool:
        return self._proc.poll() is None

    @property
    def stats(self) -> dict:
        """The recorder's counters: the child's (written, view_errors, dumps...) and the parent's (ticks,
        dropped: the ring was full, oversize, unserialisable); ``process`` says whether the child runs."""
        child = self._final
        if child is None and not self._closed:
            reply = self._command("stats", 5.0)
            child = reply.get("stats") if reply else None
        child = child or {}
        merged = {**child, **self._counts}
        for k in ("dropped", "unserialisable", "errors"):  # counted on both sides: the parent's and the child's
            merged[k] = self._counts[k] + child.get(k, 0)
        merged["process"] = "alive" if self.alive else ("closed" if self._final is not None else "died")
        return merged

    @property
    def view_stats(self) -> dict | None:
        """The Foxglove view's counters (``LiveView.stats``), or None without a view."""
        if self.view_url is None:
            return None
        view = self._final_view if self._final is not None else (self._command("stats", 5.0) or {}).get("view")
        return view or {"url": self.view_url, "published": None, "errors": None}

    def close(self, timeout_s: float = 60.0) -> None:
        """Let the child read what is left, finish the MCAP and exit; idempotent."""
        if self._closed:
            return
        reply = self._command("close", timeout_s)
        self._closed = True
        if reply is not None:
            self._final, self._final_view = reply.get("stats", {}), reply.get("view")
        try:
            self._proc.wait(timeout=10.0)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self._proc.wait()
        for f in (self._proc.stdin, self._proc.stdout):
            try:
                f.close()
            except OSError:
                pass
        self._release_ring()

    def _kill(self) -> None:
        self._proc.kill()
        self._proc.wait()
        self._release_ring()

    def _release_ring(self) -> None:
        self._ring.close()
        self._ring.unlink()  # the child unlinks it once attached; this covers a child that never did

    def __enter__(self) -> "RecorderProcess":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# --- the child -----------------------------------------------------------------------------------------
class _Pump:
    """Reads the ring into the ``FlightRecorder`` on a thread of the child's (the child's GIL is its own)."""

    def __init__(self, ring: ShmRing, recorder: Any):
        self.ring, self.recorder = ring, recorder
        self.undecodable = 0
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="ring-pump", daemon=True)
        self._thread.start()

    def drain(self) -> None:
        with self._lock:
            for data in self.ring.read():
                try:
                    channel, mono, log_ns, fields, images = pickle.loads(data)
                except Exception:  # noqa: BLE001 - a bad record costs only itself
                    self.undecodable += 1
                    continue
                self.recorder.record(channel, fields, images, mono, log_ns)

    def _run(self) -> None:
        while not self._stop.wait(_PUMP_S):
            self.drain()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)
        self.drain()


def _reply(obj: dict) -> None:
    try:
        sys.stdout.write(json.dumps(obj, default=str) + "\n")
        sys.stdout.flush()
    except (OSError, ValueError):  # the parent is gone: nobody to answer
        pass


def serve(argv: list[str] | None = None) -> int:
    from runtime.recorder import FlightRecorder

    p = argparse.ArgumentParser(prog="python -m runtime.recorder_process")
    p.add_argument("--ring", type=Path, required=True)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--rate-hz", type=float, default=50.0)
    p.add_argument("--foxglove", type=int, default=None)
    p.add_argument("--split-s", type=float, default=SPLIT_S)
    p.add_argument("--nice", type=int, default=_NICE)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        os.nice(args.nice)
    except OSError:
        pass
    view = None
    try:
        ring = ShmRing.attach(args.ring)
        ring.unlink()  # both sides hold the mapping now: nothing is left in /dev/shm however either ends
        if args.foxglove is not None:
            from runtime.live_view import LiveView

            view = LiveView(args.foxglove)
        # the parent thins the perception images already: every one that arrives is recorded
        recorder = FlightRecorder(args.out, rate_hz=args.rate_hz, view=view, perception_every=1,
                                  split_s=args.split_s)
    except Exception as e:  # noqa: BLE001 - told to the parent, which refuses the run
        _reply({"ready": False, "error": f"{type(e).__name__}: {e}"})
        return 2
    pump = _Pump(ring, recorder)
    _reply({"ready": True, "foxglove": None if view is None else view.url})

    def stats() -> dict:
        return {"stats": {**recorder.stats, "undecodable": pump.undecodable, "ring_corrupt": ring.corrupt},
                "view": None if view is None else view.stats}

    for line in sys.stdin:  # EOF: the parent is gone; finish the file all the same
        try:
            cmd = json.loads(line)
            op = cmd["op"]
        except (json.JSONDecodeError, KeyError, TypeError):
            _reply({"error": "bad command"})
            continue
        if op == "close":
            break
        if op == "dump":
            pump.drain()  # the ticks up to the fault are in the dump
            path = recorder.dump(str(cmd.get("reason", "")))
            _reply({"path": None if path is None else str(path)})
        elif op == "stats":
            _reply(stats())
        else:
            _reply({"error": f"unknown op {op!r}"})
    pump.stop()
    recorder.close()
    if view is not None:
        view.close()
    _reply(stats())
    ring.close()
    return 0


if __name__ == "__main__":
    sys.exit(serve())
