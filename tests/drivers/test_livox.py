"""Livox SDK2 codec and receiver: wire format, strict decoding, loopback UDP fuzzing and full-rate loss."""
from __future__ import annotations

import socket
import struct
import threading
import time
import zlib

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers.livox import DataType, LidarFrame, LivoxDecodeError, LivoxReceiver, decode, encode_imu, encode_points
from drivers.livox.codec import G, HEADER_SIZE, REASONS, xyz_to_spherical
from drivers.livox.receiver import FrameAssembler

RNG = np.random.default_rng(7)


def _points(n: int, r_max: float) -> np.ndarray:
    dirs = RNG.normal(size=(n, 3))
    return dirs / np.linalg.norm(dirs, axis=1, keepdims=True) * RNG.uniform(0.1, r_max, (n, 1))


def _recrc(pkt: bytes) -> bytes:
    """Rewrite the CRC of a hand-patched packet so only the patched field is wrong."""
    return pkt[:24] + struct.pack("<I", zlib.crc32(pkt[28:])) + pkt[28:]


def _crc32_bitwise(data: bytes) -> int:
    """CRC-32 from its definition (poly 0x04C11DB7 reflected = 0xEDB88320, init/xorout 0xFFFFFFFF)."""
    crc = 0xFFFFFFFF
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = (crc >> 1) ^ (0xEDB88320 if crc & 1 else 0)
    return crc ^ 0xFFFFFFFF


def _wait_for(predicate, timeout: float = 3.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.002)
    return predicate()


def _accounted(c: dict[str, int]) -> int:
    return c["packets"] + c["imu_packets"] + c["bad_crc"] + c["short"] + c["bad_other"]


# --- codec ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("data_type, unit_m, r_max", [(DataType.CARTESIAN_HIGH, 1e-3, 60.0),
                                                      (DataType.CARTESIAN_LOW, 1e-2, 60.0)])
def test_cartesian_round_trip_within_one_unit(data_type: DataType, unit_m: float, r_max: float) -> None:
    xyz = _points(96, r_max)
    refl, tag = RNG.integers(0, 256, 96, dtype=np.uint8), RNG.integers(0, 64, 96, dtype=np.uint8)
    pkt = decode(encode_points(xyz, 123_456_789_000, 4750, reflectivity=refl, tag=tag, data_type=data_type,
                               udp_cnt=65535, frame_cnt=3, time_type=1))
    assert np.abs(pkt.xyz - xyz).max() <= unit_m / 2 + 1e-12
    np.testing.assert_array_equal(pkt.reflectivity, refl)
    np.testing.assert_array_equal(pkt.tag, tag)
    h = pkt.header
    assert (h.data_type, h.dot_num, h.udp_cnt, h.frame_cnt, h.time_type, h.timestamp_ns) == \
        (data_type, 96, 65535, 3, 1, 123_456_789_000)


def test_spherical_round_trip_within_one_unit() -> None:
    xyz = _points(96, 60.0)
    pkt = decode(encode_points(xyz, 0, 4750, data_type=DataType.SPHERICAL))
    r = np.linalg.norm(xyz, axis=1)
    # one unit of depth (1 mm) plus one unit (0.01 deg) of each angle at range r
    bound = 1e-3 + r * np.deg2rad(0.01) * np.sqrt(2)
    assert (np.linalg.norm(pkt.xyz - xyz, axis=1) <= bound).all()
    sph_in, sph_out = xyz_to_spherical(xyz), xyz_to_spherical(pkt.xyz)
    assert np.abs(sph_in[:, 0] - sph_out[:, 0]).max() <= 0.5e-3 + 1e-9


def test_imu_round_trip_converts_nothing_but_float32() -> None:
    gyro, acc_g = np.array([0.1, -2.5, 30.0]), np.array([0.01, -0.2, 1.0])
    pkt = decode(encode_imu(gyro, acc_g, 5_000_000_000, udp_cnt=9))
    assert pkt.header.data_type == DataType.IMU and pkt.header.length == 60
    np.testing.assert_allclose(pkt.gyro, gyro, rtol=1e-6)
    np.testing.assert_allclose(pkt.acc_g, acc_g, rtol=1e-6)


def test_header_bytes_by_hand() -> None:
    xyz = np.array([[1.0, -0.002, 0.5], [0.0, 0.0, 0.0]])
    pkt = encode_points(xyz, 0x0102030405060708, 1000, reflectivity=np.array([200, 0]), tag=np.array([0x30, 0]),
                        udp_cnt=0x1234, frame_cnt=7)
    assert len(pkt) == 64  # 36 + 2 * 14
    assert pkt[0] == 0  # version
    assert pkt[1:3] == b"\x40\x00"  # length 64
    assert pkt[3:5] == b"\xe8\x03"  # time_interval 1000 (= 100 us)
    assert pkt[5:7] == b"\x02\x00"  # dot_num
    assert pkt[7:9] == b"\x34\x12"  # udp_cnt
    assert pkt[9:12] == b"\x07\x01\x00"  # frame_cnt, data_type 1, time_type 0
    assert pkt[12:24] == bytes(12)
    assert pkt[28:36] == b"\x08\x07\x06\x05\x04\x03\x02\x01"  # timestamp, little-endian
    assert pkt[36:50] == b"\xe8\x03\x00\x00" + b"\xfe\xff\xff\xff" + b"\xf4\x01\x00\x00" + b"\xc8\x30"
    assert _crc32_bitwise(b"123456789") == 0xCBF43926  # the CRC-32 check value
    assert pkt[24:28] == struct.pack("<I", _crc32_bitwise(pkt[28:]))


def test_point_times_spread_over_time_interval() -> None:
    pkt = decode(encode_points(np.ones((96, 3)), 2_000_000_000, 4750))  # 475 us over 95 steps
    t = pkt.point_times()
    assert t[0] == pytest.approx(2.0, abs=1e-12)
    np.testing.assert_allclose(np.diff(t), 5e-6, rtol=1e-6)
    assert t[-1] - t[0] == pytest.approx(475e-6, rel=1e-9)


GOOD = encode_points(_points(96, 10.0), 10**9, 4750)
SPHERICAL = encode_points(np.ones((96, 3)), 0, 0, data_type=DataType.SPHERICAL)


@pytest.mark.parametrize("datagram, reason", [
    (b"", "short"),
    (GOOD[:35], "short"),
    (GOOD[:700], "short"),
    (GOOD + b"\x00", "bad_length"),
    (b"\x01" + GOOD[1:], "bad_version"),
    (GOOD[:10] + b"\x09" + GOOD[11:], "bad_type"),
    (GOOD[:5] + struct.pack("<H", 95) + GOOD[7:], "dot_count"),
    (GOOD[:10] + b"\x03" + GOOD[11:], "dot_count"),  # 14-byte records read as 10-byte ones
    (GOOD[:100] + bytes([GOOD[100] ^ 0x10]) + GOOD[101:], "bad_crc"),
    (_recrc(SPHERICAL[:40] + struct.pack("<H", 18001) + SPHERICAL[42:]), "bad_value"),  # zenith > 180 deg
])
def test_strict_decode_reasons(datagram: bytes, reason: str) -> None:
    with pytest.raises(LivoxDecodeError) as err:
        decode(datagram)
    assert err.value.reason == reason and reason in REASONS


def test_every_checked_bit_flip_is_rejected() -> None:
    """Flips in version/length/dot_num/data_type or anywhere the CRC covers never decode."""
    # not covered by anything: time_interval, udp_cnt, frame_cnt, time_type, reserved
    unchecked = set(range(3, 5)) | set(range(7, 10)) | set(range(11, 24))
    for byte in [b for b in range(HEADER_SIZE) if b not in unchecked] + list(range(36, len(GOOD), 37)):
        for bit in range(8):
            flipped = bytearray(GOOD)
            flipped[byte] ^= 1 << bit
            with pytest.raises(LivoxDecodeError) as err:
                decode(bytes(flipped))
            if byte >= 24:
                assert err.value.reason == "bad_crc"


# --- frame assembly --------------------------------------------------------------------------------
def _assemble(asm: FrameAssembler, t: np.ndarray) -> list[LidarFrame]:
    n = len(t)
    return asm.add(np.ones((n, 3)), t, np.zeros(n, np.uint8), np.zeros(n, np.uint8))


def test_assembler_cuts_by_time_sorts_and_counts_late() -> None:
    asm = FrameAssembler(0.1)
    assert _assemble(asm, np.array([10.02, 10.05])) == []
    assert _assemble(asm, np.array([10.04, 10.09])) == []  # reordered but same window
    frames = _assemble(asm, np.array([10.099, 10.101, 10.35]))  # completes 10.0 and 10.1 windows
    assert [round(f.t_start, 6) for f in frames] == [10.0, 10.1]
    np.testing.assert_allclose(frames[0].times, [10.02, 10.04, 10.05, 10.09, 10.099])
    np.testing.assert_allclose(frames[1].times, [10.101])
    assert _assemble(asm, np.array([10.2, 10.31])) == [] and asm.late_points == 1
    assert asm.flush().t_start == pytest.approx(10.3)
    assert _assemble(asm, np.array([3.0])) == [] and asm.resets == 1  # sensor clock restarted


# --- receiver over loopback UDP -----------------------------------------------------------------------
@pytest.fixture(scope="module")
def receiver():
    rx = LivoxReceiver(point_port=0, imu_port=0, frame_queue=2).start()
    yield rx
    rx.stop()


@pytest.fixture(scope="module")
def tx():
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    yield sock
    sock.close()


def _send_and_count(rx: LivoxReceiver, sock: socket.socket, datagrams: list[bytes], port: str = "point") -> dict:
    before = rx.counters["datagrams"]
    address = rx.point_address if port == "point" else rx.imu_address
    for d in datagrams:
        sock.sendto(d, address)
    assert _wait_for(lambda: rx.counters["datagrams"] == before + len(datagrams))
    return rx.counters


_good_packets = [encode_points(_points(96, 20.0), 10**9 + i * 480_000, 4750, udp_cnt=i) for i in range(8)]
def _flip(packet: bytes, bits: list[int]) -> bytes:
    out = bytearray(packet)
    for b in bits:
        out[b // 8] ^= 1 << (b % 8)
    return bytes(out)


_mangled = st.one_of(
    st.binary(max_size=1500),
    st.tuples(st.sampled_from(_good_packets), st.integers(0, 1379)).map(lambda p: p[0][:p[1]]),
    st.tuples(st.sampled_from(_good_packets), st.lists(st.integers(0, 1380 * 8 - 1), min_size=1, max_size=4)).map(
        lambda p: _flip(*p)),
)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(datagrams=st.lists(_mangled, min_size=1, max_size=5), to_imu=st.booleans())
def test_fuzzed_datagrams_are_counted_never_raised(receiver: LivoxReceiver, tx: socket.socket,
                                                   datagrams: list[bytes], to_imu: bool) -> None:
    c = _send_and_count(receiver, tx, datagrams, "imu" if to_imu else "point")
    assert _accounted(c) == c["datagrams"]
    assert receiver.running


def test_receiver_still_decodes_after_garbage_and_classifies(receiver: LivoxReceiver, tx: socket.socket) -> None:
    before = receiver.counters
    good = _good_packets[0]
    bad_crc = good[:200] + bytes([good[200] ^ 1]) + good[201:]
    c = _send_and_count(receiver, tx, [b"\x00" * 7, good[:500], bad_crc, good, encode_imu(np.zeros(3), np.ones(3), 0)])
    delta = {k: c[k] - before[k] for k in c}
    assert delta["short"] == 2 and delta["bad_crc"] == 1 and delta["packets"] == 1
    assert delta["bad_other"] == 1  # an IMU packet on the point port
    assert _accounted(c) == c["datagrams"]


def test_imu_samples_in_si_units(receiver: LivoxReceiver, tx: socket.socket) -> None:
    while receiver.get_imu(timeout=0) is not None:
        pass
    _send_and_count(receiver, tx, [encode_imu(np.array([0.1, 0.2, 0.3]), np.array([0.0, 0.5, -1.0]), 7 * 10**9)],
                    "imu")
    sample = receiver.get_imu(timeout=1.0)
    assert sample is not None and sample.t == pytest.approx(7.0)
    np.testing.assert_allclose(sample.gyro, [0.1, 0.2, 0.3], rtol=1e-6)
    np.testing.assert_allclose(sample.acc, [0.0, 0.5 * G, -G], rtol=1e-6)


def test_callback_errors_do_not_kill_the_thread(tx: socket.socket) -> None:
    def boom(frame: LidarFrame) -> None:
        raise RuntimeError("user bug")

    with LivoxReceiver(point_port=0, imu_port=None, on_frame=boom, idle_flush_s=0.05) as rx:
        _send_and_count(rx, tx, [_good_packets[0]])
        assert _wait_for(lambda: rx.counters["callback_errors"] == 1)
        _send_and_count(rx, tx, [_good_packets[1]])
        assert rx.counters["packets"] == 2


def test_stop_is_prompt_and_frees_the_port() -> None:
    rx = LivoxReceiver(point_port=0, imu_port=0).start()
    port = rx.point_address[1]
    t = time.monotonic()
    rx.stop()
    assert time.monotonic() - t < 0.5
    assert not rx.running
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", port))
    s.close()


def test_full_rate_loopback_has_no_loss_and_100ms_frames(tx: socket.socket) -> None:
    """2 s of a real MID-360's 2,083 packets/s (200k pts/s), paced in real time."""
    rate_pts, seconds, t0 = 200_000, 2.0, 1000.0
    n_packets = int(rate_pts * seconds) // 96
    xyz = _points(96, 30.0)
    packets = [encode_points(xyz, round((t0 + i * 96 / rate_pts) * 1e9), 4750, udp_cnt=i) for i in range(n_packets)]
    frames: list[LidarFrame] = []
    lock = threading.Lock()

    def on_frame(f: LidarFrame) -> None:
        with lock:
            frames.append(f)

    with LivoxReceiver(point_port=0, imu_port=None, on_frame=on_frame, frame_queue=4) as rx:
        start = time.perf_counter()
        for i, p in enumerate(packets):
            ahead = i * 96 / rate_pts - (time.perf_counter() - start)
            if ahead > 0.001:
                time.sleep(ahead)
            tx.sendto(p, rx.point_address)
        elapsed = time.perf_counter() - start
        assert _wait_for(lambda: rx.counters["frames"] == 20)
        c = rx.counters
    assert elapsed < seconds * 1.25  # really sent at the full rate
    assert c["packets"] == n_packets and c["datagrams"] == n_packets  # zero loss
    assert c["gaps"] == 0 and c["reordered"] == 0 and c["late_points"] == 0
    assert c["dropped_frames"] == 16  # nobody read the 4-deep queue
    assert len(frames) == 20 and sum(len(f.times) for f in frames) == n_packets * 96
    for k, f in enumerate(frames):
        assert f.t_start == pytest.approx(t0 + 0.1 * k) and f.t_end - f.t_start == pytest.approx(0.1)
        assert f.times.min() >= f.t_start and f.times.max() < f.t_end
        assert f.points.shape == (len(f.times), 3) and f.points.dtype == np.float64
    assert all(abs(len(f.times) - 20_000) <= 2 for f in frames[:-1])  # the last holds what 2 s left
