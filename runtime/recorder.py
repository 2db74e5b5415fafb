"""Flight recorder: every control tick to an MCAP file, plus an in-memory ring dumped on faults.

Encoding: JSON messages (``message_encoding="json"``) with a JSON schema, channels ``tick`` and
``event``; ``log_time`` is wall-clock ns. JSON is ample at 50 Hz and readable by any MCAP tool. Beside
them, the Foxglove topics of ``runtime.foxglove_topics`` (transforms, joint states, base pose, goal,
height scan, depth, state, timings, log), the same that ``guidewalk-run --foxglove`` serves live:
the writer thread encodes each tick once and hands the messages to the live view too.

The control loop pays only for a snapshot of its fields (numpy arrays -> lists, non-finite floats ->
null, the perception arrays copied every ``perception_every``-th tick, unserialisable values -> a ``"<unserialisable TYPE>"`` string, arrays or lists above
``max_array_len`` items -> a size stub; each counted). JSON encoding, compression and disk I/O run on
a background writer thread fed by a bounded queue: when it is full the tick is dropped and counted,
so a slow disk never blocks the loop. Chunks are small (128 KiB, about half a second of ticks) and
the file is flushed twice a second, so a SIGKILL loses about a second at most.

A recording is split into parts of ``split_s`` seconds (10 minutes by default): ``flight.mcap``, then
``flight.001.mcap``, ``flight.002.mcap``... Why: the MCAP writer keeps every chunk's index in memory
until it writes the summary, so one file of a service's day would grow the recorder by megabytes an
hour; a finished part also survives whatever happens to the one being written. Opening a recording
removes the parts an earlier recording left beside the same first file (its first file is overwritten).

A killed process leaves no summary or footer, and the ``mcap`` library's standard reader then reads
nothing. ``recover_torn`` streams what a torn file holds into a finished one; ``guidewalk-run`` runs
it on the run folder's ``flight.mcap`` before it starts a new recording there.
"""
from __future__ import annotations

import collections
import datetime
import json
import math
import queue
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Channel, Message, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import Writer

from runtime.foxglove_topics import event_messages, tick_messages, topic_table

TICK_SCHEMA = {
    "title": "guidewalk.Tick",
    "type": "object",
    "description": "One control tick. Fields are free-form; these are the ones the runtime writes.",
    "properties": {
        "t": {"type": "number", "description": "runtime clock, s"},
        "state": {"type": "string"},
        "obs": {"description": "the proprio vector the policy saw this tick (WALK), else null"},
        "action": {"type": "array", "items": {"type": ["number", "null"]}},
        "targets": {"type": "array", "items": {"type": ["number", "null"]}},
        "timings": {"type": "object", "description": "wake, observe, infer, send lateness, s",
                    "properties": {k: {"type": ["number", "null"]}
                                   for k in ("wake", "observe", "infer", "send")}},
        "faults": {"type": "array"},
    },
    "additionalProperties": True,
}
EVENT_SCHEMA = {
    "title": "guidewalk.Event",
    "type": "object",
    "description": "State change, fault, teleop request or recorder note.",
    "properties": {"t": {"type": "number"}, "kind": {"type": "string"}},
    "required": ["kind"],
    "additionalProperties": True,
}
_MAX_DEPTH = 8
_CHUNK_BYTES = 128 * 1024
_FLUSH_S = 0.5
SPLIT_S = 600.0
_STOP = object()


class FlightRecorder:
    """Records ticks/events to ``path`` (None: ring only) and dumps the last ``ring_seconds`` on demand.

    ``record_tick``/``record_event`` never raise; problems show up in :attr:`stats`.
    """

    def __init__(self, path: str | Path | None, ring_seconds: float = 10.0, rate_hz: float = 50.0,
                 dump_dir: str | Path | None = None, queue_size: int = 512,
                 max_array_len: int = 4096, view: Any | None = None, perception_every: int = 5,
                 split_s: float = SPLIT_S) -> None:
        if not isinstance(perception_every, int) or perception_every < 1:
            raise ValueError(f"perception_every must be a positive int, got {perception_every!r}")
        self.path = None if path is None else Path(path)
        self.split_s = checked_split_s(split_s)
        self.parts: list[Path] = []  # the recording's files, in order
        self.view = view  # a runtime.live_view.LiveView, fed from the writer thread
        self.perception_every = perception_every  # height scan and depth every Nth tick: 10 Hz at 50 Hz
        self.ring_seconds = float(ring_seconds)
        self.max_array_len = max_array_len
        base = self.path.parent if self.path is not None else Path(tempfile.gettempdir())
        self.dump_dir = Path(dump_dir) if dump_dir is not None else base
        cap = max(1, math.ceil(ring_seconds * rate_hz)) + 1  # bounds memory if ticks come too fast
        self._ring: collections.deque = collections.deque(maxlen=cap)
        self._events: collections.deque = collections.deque(maxlen=256)
        self._lock = threading.Lock()
        self._stats = dict(ticks=0, events=0, written=0, dropped=0, errors=0, write_errors=0, view_errors=0,
                           unserialisable=0, truncated=0, dumps=0, dump_errors=0, parts=0)
        self._queue: queue.Queue = queue.Queue(maxsize=queue_size)
        self._closed = False
        self._thread: threading.Thread | None = None
        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            for stale in part_paths(self.path)[1:]:
                stale.unlink()
            self._open_part()
            self._thread = threading.Thread(target=self._write_loop, name="flight-recorder", daemon=True)
            self._thread.start()

    @property
    def stats(self) -> dict[str, int]:
        return dict(self._stats)

    def record_tick(self, perception: dict[str, np.ndarray] | None = None, **fields: Any) -> None:
        """Snapshot one tick (``t`` defaults to monotonic seconds); cheap, never raises.

        ``perception`` (the policy's ``height_scan`` and ``depth`` arrays) is copied as arrays, not
        JSON, and goes only to the Foxglove topics, every ``perception_every``-th tick.
        """
        images, bad = thinned_images(perception, self._stats["ticks"], self.perception_every)
        self._stats["unserialisable"] += bad
        self._record("tick", fields, images)

    def record_event(self, kind: str, **fields: Any) -> None:
        """A state change, fault, teleop request...; kept in the ring too; never raises."""
        self._record("event", {"kind": kind, **fields})

    def record(self, channel: str, fields: dict, images: dict | None, mono: float, log_ns: int) -> None:
        """A record stamped by another process (``runtime.recorder_process``): ``mono`` is its
        monotonic clock (the ring's age), ``log_ns`` its wall clock; never raises."""
        self._record(channel, fields, images, (mono, log_ns))

    def _record(self, channel: str, fields: dict, images: dict | None = None,
                stamps: tuple[float, int] | None = None) -> None:
        try:
            mono, log_ns = stamps if stamps is not None else (time.monotonic(), time.time_ns())
            fields.setdefault("t", mono)
            snap = self._snapshot(fields, 0)
            item = (channel, log_ns, snap, images)
            with self._lock:
                self._stats["ticks" if channel == "tick" else "events"] += 1
                if channel == "tick":
                    ring = self._ring
                    ring.append((mono, item))
                    while ring[0][0] < mono - self.ring_seconds:
                        ring.popleft()
                else:
                    self._events.append((mono, item))
            if self._thread is not None and not self._closed:
                try:
                    self._queue.put_nowait(item)
                except queue.Full:
                    self._stats["dropped"] += 1
        except Exception:  # noqa: BLE001 - the control loop must never see recorder trouble
            self._stats["errors"] += 1

    def _snapshot(self, value: Any, depth: int) -> Any:
        """A JSON-ready deep copy: the caller may mutate its arrays/dicts right after the call."""
        if value is None or isinstance(value, (bool, int, str)):
            return value
        if isinstance(value, float):
            return value if math.isfinite(value) else None
        if isinstance(value, np.ndarray):
            return self._array(value)
        if isinstance(value, np.generic):
            return self._snapshot(value.item(), depth)
        if depth < _MAX_DEPTH:
            if isinstance(value, dict):
                return {str(k): self._snapshot(v, depth + 1) for k, v in value.items()}
            if isinstance(value, (list, tuple)):
                if len(value) > self.max_array_len:
                    self._stats["truncated"] += 1
                    return {"truncated": True, "len": len(value)}
                return [self._snapshot(v, depth + 1) for v in value]
        self._stats["unserialisable"] += 1
        return f"<unserialisable {type(value).__name__}>"

    def _array(self, a: np.ndarray) -> Any:
        if a.size > self.max_array_len:
            self._stats["truncated"] += 1
            return {"truncated": True, "shape": list(a.shape), "dtype": str(a.dtype)}
        if a.dtype.kind in "biu":
            return a.tolist()
        if a.dtype.kind == "f":
            finite = np.isfinite(a)
            if finite.all():
                return a.tolist()
            out = a.astype(object)
            out[~finite] = None
            return out.tolist()
        return self._snapshot(a.tolist(), 1)

    def _open_part(self) -> None:
        path = self.path if not self.parts else part_path(self.path, len(self.parts))
        self._file = open(path, "wb")
        self._writer, self._channels = _open_mcap(self._file)
        self._writer.add_metadata("part", {"index": str(len(self.parts)), "first": self.path.name})
        self.parts.append(path)
        self._stats["parts"] = len(self.parts)
        self._part_started = time.monotonic()

    def _finish_part(self) -> None:
        try:
            self._writer.finish()
        finally:
            self._file.close()

    def _next_part(self) -> None:
        self._part_started = time.monotonic()  # a failing disk is tried again a part later, not every tick
        try:
            self._finish_part()
        finally:
            self._open_part()

    def _write_loop(self) -> None:
        last_flush = time.monotonic()
        while True:
            try:
                item = self._queue.get(timeout=_FLUSH_S)
            except queue.Empty:
                item = None
            if item is _STOP:
                return
            try:
                if item is not None:
                    _add(self._writer, self._channels, item)
                    self._stats["written"] += 1
                    self._add_view(item)
                if time.monotonic() - last_flush >= _FLUSH_S:
                    self._file.flush()
                    last_flush = time.monotonic()
                if time.monotonic() - self._part_started >= self.split_s:
                    self._next_part()
            except Exception:  # noqa: BLE001 - keep recording the next ticks
                self._stats["write_errors"] += 1

    def _add_view(self, item: tuple) -> None:
        """The item's Foxglove topics, to the file and the live view; a failure costs only them."""
        try:
            messages = _view_messages(item)
            for topic, _, payload in messages:
                self._writer.add_message(self._channels[topic], log_time=item[1], data=payload, publish_time=item[1])
        except Exception:  # noqa: BLE001 - the JSON record is written: keep recording
            self._stats["view_errors"] += 1
            return
        if self.view is not None:
            self.view.publish(messages, item[1])

    def dump(self, reason: str) -> Path | None:
        """Write the ring (last ``ring_seconds`` of ticks, recent events) to a new MCAP; None on failure.

        Synchronous (a few ms per second of ring at 50 Hz): call it from the fault handler or slow loop.
        The JSON records only: a fault's dump must not spend the GIL on Foxglove encoding while the
        loop damps (the flight file carries the Foxglove topics of the same ticks).
        """
        self.record_event("dump", reason=reason)
        with self._lock:
            ticks = list(self._ring)
            events = list(self._events)
        if ticks:
            events = [e for e in events if e[0] >= ticks[0][0]]
        items = [it for _, it in sorted(ticks + events, key=lambda e: e[0])]
        stem = self.path.stem if self.path is not None else "flight"
        stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
        out = self.dump_dir / f"{stem}-fault-{stamp}-{self._stats['dumps']:03d}.mcap"
        try:
            self.dump_dir.mkdir(parents=True, exist_ok=True)
            with open(out, "wb") as f:
                writer, channels = _open_mcap(f)
                writer.add_metadata("dump", {"reason": str(reason), "ring_seconds": str(self.ring_seconds)})
                for item in items:
                    _add(writer, channels, item)
                writer.finish()
        except Exception:  # noqa: BLE001 - a failed dump must not break fault handling
            self._stats["dump_errors"] += 1
            return None
        self._stats["dumps"] += 1
        return out

    def close(self) -> None:
        """Drain the queue and finish the MCAP (summary + footer); idempotent."""
        if self._closed:
            return
        self._closed = True
        if self._thread is None:
            return
        self._queue.put(_STOP)
        self._thread.join()
        self._finish_part()

    def __enter__(self) -> FlightRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def thinned_images(perception: dict[str, np.ndarray] | None, tick: int, every: int,
                   copy: bool = True) -> tuple[dict | None, bool]:
    """The tick's perception arrays as float32 (copies unless ``copy`` is False) on every ``every``-th
    tick, else None; and whether they could not be converted (counted as unserialisable by the caller)."""
    if not perception or tick % every:
        return None, False
    try:
        return {k: np.array(v, dtype=np.float32, copy=copy or None) for k, v in perception.items() if v is not None}, False
    except (TypeError, ValueError):
        return None, True


def _open_mcap(stream: Any) -> tuple[Writer, dict[str, int]]:
    writer = Writer(stream, chunk_size=_CHUNK_BYTES)
    writer.start(profile="", library="guidewalk-kuavo")
    channels = {}
    for topic, schema in (("tick", TICK_SCHEMA), ("event", EVENT_SCHEMA)):
        sid = writer.register_schema(schema["title"], "jsonschema", json.dumps(schema).encode())
        channels[topic] = writer.register_channel(topic, "json", sid)
    for topic, fs in topic_table().items():
        sid = writer.register_schema(fs.name, fs.encoding, fs.data)
        channels[topic] = writer.register_channel(topic, fs.message_encoding, sid)
    return writer, channels


def _add(writer: Writer, channels: dict[str, int], item: tuple) -> None:
    """Write one tick or event's JSON record."""
    channel, log_ns, snap, _ = item
    data = json.dumps(snap, separators=(",", ":"), allow_nan=False).encode()
    writer.add_message(channels[channel], log_time=log_ns, data=data, publish_time=log_ns)


def _view_messages(item: tuple) -> list:
    """The Foxglove messages of one tick or event (``runtime.foxglove_topics``)."""
    channel, log_ns, snap, images = item
    return tick_messages(snap, log_ns, images) if channel == "tick" else event_messages(snap, log_ns)


def checked_split_s(split_s: Any) -> float:
    """A part's length in seconds, or ValueError."""
    if isinstance(split_s, bool) or not isinstance(split_s, (int, float)) or not math.isfinite(split_s) or split_s <= 0:
        raise ValueError(f"split_s must be a positive number of seconds, got {split_s!r}")
    return float(split_s)


def part_path(first: Path, index: int) -> Path:
    """The ``index``-th part (1, 2, ...) of the recording whose first file is ``first``."""
    return first.with_name(f"{first.stem}.{index:03d}{first.suffix}")


def part_paths(first: str | Path) -> list[Path]:
    """The recording's files on disk, in order: ``first`` (when there) and its numbered parts."""
    first = Path(first)
    parts = sorted(p for p in first.parent.glob(f"{first.stem}.[0-9][0-9][0-9]{first.suffix}"))
    return ([first] if first.exists() else []) + parts


def is_finished(path: str | Path) -> bool:
    """True when the standard (seeking) reader finds the file's summary: it was closed properly."""
    try:
        with open(path, "rb") as f:
            return make_reader(f).get_summary() is not None
    except (McapError, OSError, ValueError, EOFError, struct_error()):
        return False


def struct_error() -> type:
    import struct

    return struct.error


def recover_torn(path: str | Path) -> Path | None:
    """Rewrite a torn MCAP (no footer: the writer was killed) as ``<stem>-recovered-<time>.mcap``, every
    whole record it holds, and remove the torn file; None when ``path`` is absent or already finished.

    Hand-written because the ``mcap`` package has no recovery (the Go CLI's ``mcap recover`` does this).
    """
    path = Path(path)
    if not path.exists() or is_finished(path):
        return None
    stamp = datetime.datetime.fromtimestamp(path.stat().st_mtime).strftime("%Y%m%d-%H%M%S")
    out = path.with_name(f"{path.stem}-recovered-{stamp}.mcap")
    schemas: dict[int, int] = {}
    channels: dict[int, int] = {}
    n = 0
    with open(path, "rb") as src, open(out, "wb") as dst:
        writer = Writer(dst, chunk_size=_CHUNK_BYTES)
        writer.start(profile="", library="guidewalk-kuavo (recovered)")
        try:
            for record in StreamReader(src, skip_magic=False).records:
                if isinstance(record, Schema):
                    schemas[record.id] = writer.register_schema(record.name, record.encoding, record.data)
                elif isinstance(record, Channel):
                    channels[record.id] = writer.register_channel(record.topic, record.message_encoding,
                                                                  schemas.get(record.schema_id, 0), record.metadata)
                elif isinstance(record, Message) and record.channel_id in channels:
                    writer.add_message(channels[record.channel_id], record.log_time, record.data,
                                       record.publish_time, record.sequence)
                    n += 1
        except (McapError, EOFError, ValueError, struct_error()):
            pass  # the torn tail: everything before it is kept
        writer.add_metadata("recovered", {"from": path.name, "messages": str(n)})
        writer.finish()
    path.unlink()
    return out
