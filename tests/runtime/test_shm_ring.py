"""The shared-memory ring that feeds the flight recorder's process: records cross a real process
boundary whole and in order, a full ring refuses instead of overwriting, and a torn or corrupt slot
is never handed out as a record."""
from __future__ import annotations

import struct
import subprocess
import sys

import pytest

from runtime.shm_ring import RingError, ShmRing


def test_records_cross_to_another_process_whole_and_in_order(tmp_path):
    ring = ShmRing.create(tmp_path / "r.ring", slots=8, slot_bytes=256)
    sent = [bytes([i]) * (10 + i) for i in range(20)]
    reader = subprocess.Popen([sys.executable, "-c", (
        "import sys, time\n"
        "from runtime.shm_ring import ShmRing\n"
        f"r = ShmRing.attach({str(tmp_path / 'r.ring')!r}); got = []\n"
        "deadline = time.monotonic() + 20\n"
        "while len(got) < 20 and time.monotonic() < deadline:\n"
        "    got += r.read(); time.sleep(0.001)\n"
        "print(','.join(g.hex() for g in got))\n")], stdout=subprocess.PIPE, text=True)
    i = 0
    while i < len(sent):  # 20 records through 8 slots: the writer waits whenever the reader lags
        if ring.write(sent[i]):
            i += 1
    out, _ = reader.communicate(timeout=30)
    assert [bytes.fromhex(h) for h in out.strip().split(",")] == sent
    assert ring.pending == 0


def test_a_full_ring_refuses_and_an_oversized_record_is_refused(tmp_path):
    ring = ShmRing.create(tmp_path / "r.ring", slots=4, slot_bytes=64)
    assert [ring.write(b"x%d" % i) for i in range(5)] == [True, True, True, True, False]
    assert not ring.write(b"y" * (ring.capacity + 1))
    reader = ShmRing.attach(ring.path)
    assert reader.read(limit=2) == [b"x0", b"x1"] and ring.write(b"x4")  # read slots are the writer's again
    assert reader.read() == [b"x2", b"x3", b"x4"]


def test_a_torn_slot_waits_and_a_corrupt_one_is_skipped_and_counted(tmp_path, monkeypatch):
    ring = ShmRing.create(tmp_path / "r.ring", slots=4, slot_bytes=64)
    ring.write(b"first")
    ring.write(b"second")
    reader = ShmRing.attach(ring.path)
    ring._mm[64 + 8] ^= 0xFF  # the first slot's payload no longer matches its crc: not visible whole yet
    assert reader.read() == [] and reader.corrupt == 0  # within the grace: read again later
    import runtime.shm_ring as shm

    monkeypatch.setattr(shm, "_TORN_GRACE_S", 0.0)
    assert reader.read() == [b"second"] and reader.corrupt == 1


@pytest.mark.parametrize("content", [b"", b"\0" * 10, struct.pack("<QQQQ", 0, 0, 3, 999) + b"\0" * 32])
def test_attaching_to_what_is_not_a_ring_is_refused(tmp_path, content):
    path = tmp_path / "bad.ring"
    path.write_bytes(content)
    with pytest.raises(RingError):
        ShmRing.attach(path)
    with pytest.raises(RingError, match="No such file"):
        ShmRing.attach(tmp_path / "missing.ring")
