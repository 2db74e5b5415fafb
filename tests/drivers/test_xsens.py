"""Xsens MTi over a real pseudo-terminal: framing, resynchronisation, item decoding and refusals."""
from __future__ import annotations

import os
import struct
import time

import numpy as np
import pytest

from drivers import xsens


def _sample(k: int) -> bytes:
    ang = 0.01 * k
    quat = (np.cos(ang / 2), 0.0, 0.0, np.sin(ang / 2))
    return xsens.frame(xsens.MID_MTDATA2, xsens.mtdata2(quat=quat, gyro=(0.1, -0.2, 0.5 + k), acc=(0.0, 0.1, 9.81),
                                                        sample_time_fine=1000 * k, counter=k))


def test_frame_bytes_by_hand():
    # MTData2 with one packet counter item 0x1020, size 2, value 0x0102
    f = xsens.frame(0x36, bytes([0x10, 0x20, 0x02, 0x01, 0x02]))
    assert f[:4] == bytes([0xFA, 0xFF, 0x36, 0x05])
    assert (0xFF + 0x36 + 0x05 + 0x10 + 0x20 + 0x02 + 0x01 + 0x02 + f[-1]) % 256 == 0
    assert f[-1] == 0x91  # 0xFF+0x36+0x05+0x10+0x20+0x02+0x01+0x02 = 367 = 0x16F; 0x100 - 0x6F = 0x91


def test_parser_resyncs_after_noise_bad_checksums_and_split_writes():
    p = xsens.XbusParser()
    good = [_sample(k) for k in range(4)]
    corrupt = bytearray(good[1])
    corrupt[10] ^= 0x40
    stream = b"\x00\xfa\x12" + good[0] + bytes(corrupt) + good[2] + b"\xfa" + good[3]
    msgs = []
    for i in range(0, len(stream), 7):  # arbitrary split points
        msgs += p.feed(stream[i:i + 7])
    counters = [xsens.parse_mtdata2(m[1]).counter for m in msgs]
    assert counters == [0, 2, 3]
    assert p.counters["bad_checksum"] == 1 and p.counters["skipped_bytes"] > 0


def test_extended_length_and_unsupported_encodings():
    payload = xsens.mtdata2(counter=7) + struct.pack(">HB", 0x7777, 250) + bytes(250)  # unknown item, > 254 bytes
    p = xsens.XbusParser()
    ((mid, body),) = p.feed(xsens.frame(0x36, payload))
    assert mid == 0x36 and len(body) == len(payload) and xsens.parse_mtdata2(body).counter == 7
    fp16 = struct.pack(">HB", xsens.XDI_QUATERNION | 0x2, 16) + bytes(16)  # fixed-point encoding: not read
    counters = __import__("collections").Counter()
    assert xsens.parse_mtdata2(fp16, counters).quat is None and counters["unsupported_format"] == 1
    with pytest.raises(ValueError, match="runs past"):
        xsens.parse_mtdata2(struct.pack(">HB", xsens.XDI_RATE_OF_TURN, 12) + bytes(4))


def test_driver_reads_a_pty_and_rejects_implausible_samples():
    master, slave = os.openpty()
    imu = xsens.XsensImu(os.ttyname(slave), baud=115200)
    imu.start()
    try:
        os.write(master, b"".join(_sample(k) for k in range(5)))
        deadline = time.monotonic() + 3.0
        while imu.counters["samples"] < 5 and time.monotonic() < deadline:
            time.sleep(0.01)
        stamp, _, msg = imu.latest()
        assert imu.counters["samples"] == 5
        np.testing.assert_allclose(msg.gyro, [0.1, -0.2, 4.5], rtol=1e-6)
        np.testing.assert_allclose(msg.acc, [0.0, 0.1, 9.81], rtol=1e-6)
        assert abs(np.linalg.norm(msg.quat) - 1) < 1e-6
        os.write(master, xsens.frame(0x36, xsens.mtdata2(quat=(float("nan"), 0, 0, 0), gyro=(0, 0, 0), acc=(0, 0, 9.8))))
        deadline = time.monotonic() + 3.0
        while not imu.counters["implausible"] and time.monotonic() < deadline:
            time.sleep(0.01)
        assert imu.counters["implausible"] == 1 and imu.latest()[0] == stamp  # the last good sample stays
    finally:
        imu.stop()
        os.close(master)
        os.close(slave)


def test_missing_device_and_bad_baud_are_clear_errors():
    with pytest.raises(OSError, match="cannot open the IMU serial port /dev/nonexistent_imu"):
        xsens.XsensImu("/dev/nonexistent_imu").start()
    with pytest.raises(ValueError, match="baud 12345 not supported"):
        xsens.open_serial("/dev/null", 12345)
