"""Livox SDK2 point/IMU UDP packet codec (``LivoxLidarEthernetPacket``, sensors_protocols.md §3).

Layout (little-endian, packed): a 36-byte header — version u8, length u16, time_interval u16
(0.1 µs, last point time minus first), dot_num u16, udp_cnt u16, frame_cnt u8, data_type u8,
time_type u8, 12 reserved bytes, crc32 u32 over timestamp + data, timestamp u64 (ns, first
point) — followed by ``dot_num`` records of the data type. The CRC is zlib's CRC-32.

Decoding is strict: anything that is not exactly a well-formed packet raises
``LivoxDecodeError`` whose ``reason`` is one of ``REASONS`` (so a receiver can count by reason).
Point records are decoded with ``np.frombuffer`` on structured dtypes, never point by point.
"""
from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass
from enum import IntEnum
from typing import NamedTuple

import numpy as np

HEADER_SIZE = 36
CRC_OFFSET = 24
TIMESTAMP_OFFSET = 28
POINTS_PER_PACKET = 96  # what a MID-360 puts in every point packet
PROTOCOL_VERSION = 0
TIME_INTERVAL_UNIT_S = 1e-7  # time_interval counts 0.1 µs
G = 9.80665  # the IMU reports acceleration in g

REASONS = ("short", "bad_length", "bad_version", "bad_type", "dot_count", "bad_crc", "bad_value")

# version, length, time_interval, dot_num, udp_cnt, frame_cnt, data_type, time_type, reserved, crc32
_HEADER = struct.Struct("<BHHHHBBB12sI")
_TIMESTAMP = struct.Struct("<Q")


class DataType(IntEnum):
    IMU = 0
    CARTESIAN_HIGH = 1  # int32 mm
    CARTESIAN_LOW = 2  # int16 cm
    SPHERICAL = 3  # uint32 depth mm, uint16 zenith / azimuth in 0.01 deg


RECORD_DTYPES: dict[DataType, np.dtype] = {
    DataType.CARTESIAN_HIGH: np.dtype([("xyz", "<i4", (3,)), ("refl", "u1"), ("tag", "u1")]),
    DataType.CARTESIAN_LOW: np.dtype([("xyz", "<i2", (3,)), ("refl", "u1"), ("tag", "u1")]),
    DataType.SPHERICAL: np.dtype(
        [("depth", "<u4"), ("theta", "<u2"), ("phi", "<u2"), ("refl", "u1"), ("tag", "u1")]
    ),
    DataType.IMU: np.dtype([("gyro", "<f4", (3,)), ("acc", "<f4", (3,))]),
}
_TYPES = {int(t): t for t in DataType}
_CART_SCALE_M = {DataType.CARTESIAN_HIGH: 1e-3, DataType.CARTESIAN_LOW: 1e-2}
_CART_LIMITS = {t: (np.iinfo(RECORD_DTYPES[t]["xyz"].base).min, np.iinfo(RECORD_DTYPES[t]["xyz"].base).max)
                for t in _CART_SCALE_M}
_CENTIDEG = np.deg2rad(0.01)


class LivoxDecodeError(ValueError):
    """A datagram that is not a valid Livox point/IMU packet; ``reason`` is one of ``REASONS``."""

    def __init__(self, reason: str, detail: str = "") -> None:
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason


class PacketHeader(NamedTuple):
    version: int
    length: int
    time_interval: int  # 0.1 µs units
    dot_num: int
    udp_cnt: int
    frame_cnt: int
    data_type: DataType
    time_type: int
    crc32: int
    timestamp_ns: int


@dataclass(frozen=True)
class PointPacket:
    header: PacketHeader
    xyz: np.ndarray  # (N, 3) float64, metres, sensor frame
    reflectivity: np.ndarray  # (N,) uint8
    tag: np.ndarray  # (N,) uint8

    def point_times(self) -> np.ndarray:
        """Per-point times in seconds: timestamp + i * time_interval / (dot_num - 1)."""
        return point_times(self.header)


@dataclass(frozen=True)
class ImuPacket:
    header: PacketHeader
    gyro: np.ndarray  # (3,) float64, rad/s
    acc_g: np.ndarray  # (3,) float64, g


def point_times(header: PacketHeader) -> np.ndarray:
    """Points are equally spaced from the first-point timestamp over ``time_interval``."""
    n = header.dot_num
    step_s = header.time_interval * TIME_INTERVAL_UNIT_S / (n - 1) if n > 1 else 0.0
    return header.timestamp_ns * 1e-9 + np.arange(n) * step_s


def xyz_to_spherical(xyz: np.ndarray) -> np.ndarray:
    """(N, 3) metres -> (N, 3) of depth [m], zenith theta [rad, 0..pi], azimuth phi [rad, 0..2pi)."""
    depth = np.linalg.norm(xyz, axis=1)
    safe = np.where(depth > 0.0, depth, 1.0)
    theta = np.arccos(np.clip(xyz[:, 2] / safe, -1.0, 1.0))
    phi = np.mod(np.arctan2(xyz[:, 1], xyz[:, 0]), 2.0 * np.pi)
    return np.stack([depth, theta, phi], axis=1)


def _pack(data_type: DataType, records: np.ndarray, dot_num: int, timestamp_ns: int, time_interval: int,
          udp_cnt: int, frame_cnt: int, time_type: int) -> bytes:
    body = _TIMESTAMP.pack(timestamp_ns) + records.tobytes()
    head = _HEADER.pack(PROTOCOL_VERSION, HEADER_SIZE + records.nbytes, time_interval, dot_num,
                        udp_cnt & 0xFFFF, frame_cnt & 0xFF, int(data_type), time_type, bytes(12), zlib.crc32(body))
    return head + body


def encode_points(xyz: np.ndarray, timestamp_ns: int, time_interval: int, *, reflectivity: np.ndarray | None = None,
                  tag: np.ndarray | None = None, data_type: DataType = DataType.CARTESIAN_HIGH, udp_cnt: int = 0,
                  frame_cnt: int = 0, time_type: int = 0) -> bytes:
    """One point packet. ``xyz`` (N, 3) metres in the sensor frame; ``time_interval`` in 0.1 µs."""
    xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    n = len(xyz)
    dtype = RECORD_DTYPES[DataType(data_type)]
    records = np.zeros(n, dtype=dtype)
    if data_type == DataType.SPHERICAL:
        sph = xyz_to_spherical(xyz)
        records["depth"] = np.rint(sph[:, 0] * 1e3)
        records["theta"] = np.rint(sph[:, 1] / _CENTIDEG)
        records["phi"] = np.rint(sph[:, 2] / _CENTIDEG) % 36000
    elif data_type in _CART_SCALE_M:
        lo, hi = _CART_LIMITS[data_type]
        records["xyz"] = np.rint(xyz / _CART_SCALE_M[data_type]).clip(lo, hi)
    else:
        raise ValueError(f"not a point data type: {data_type!r}")
    records["refl"] = 0 if reflectivity is None else reflectivity
    records["tag"] = 0 if tag is None else tag
    return _pack(DataType(data_type), records, n, timestamp_ns, time_interval, udp_cnt, frame_cnt, time_type)


def encode_imu(gyro: np.ndarray, acc_g: np.ndarray, timestamp_ns: int, *, udp_cnt: int = 0,
               time_type: int = 0) -> bytes:
    """One IMU packet: gyro in rad/s, acceleration in g (sensor frame)."""
    record = np.zeros(1, dtype=RECORD_DTYPES[DataType.IMU])
    record["gyro"], record["acc"] = gyro, acc_g
    return _pack(DataType.IMU, record, 1, timestamp_ns, 0, udp_cnt, 0, time_type)


def decode_header(buf: bytes | memoryview) -> PacketHeader:
    """Validate everything but the payload values; raises ``LivoxDecodeError``."""
    size = len(buf)
    if size < HEADER_SIZE:
        raise LivoxDecodeError("short", f"{size} bytes")
    version, length, interval, dot_num, udp_cnt, frame_cnt, dtype, time_type, _, crc = _HEADER.unpack_from(buf)
    if version != PROTOCOL_VERSION:
        raise LivoxDecodeError("bad_version", str(version))
    if length > size:
        raise LivoxDecodeError("short", f"length {length} > {size} received")
    if length != size or length < HEADER_SIZE:
        raise LivoxDecodeError("bad_length", f"length {length} != {size} received")
    data_type = _TYPES.get(dtype)
    if data_type is None:
        raise LivoxDecodeError("bad_type", str(dtype))
    if dot_num == 0 or (data_type == DataType.IMU and dot_num != 1) or \
            HEADER_SIZE + dot_num * RECORD_DTYPES[data_type].itemsize != length:
        raise LivoxDecodeError("dot_count", f"{dot_num} records of type {dtype} in {length} bytes")
    if zlib.crc32(memoryview(buf)[TIMESTAMP_OFFSET:length]) != crc:
        raise LivoxDecodeError("bad_crc")
    (timestamp_ns,) = _TIMESTAMP.unpack_from(buf, TIMESTAMP_OFFSET)
    return PacketHeader(version, length, interval, dot_num, udp_cnt, frame_cnt, data_type, time_type, crc,
                        timestamp_ns)


def decode(buf: bytes | memoryview) -> PointPacket | ImuPacket:
    """Decode one datagram; raises ``LivoxDecodeError`` with a machine-readable reason."""
    header = decode_header(buf)
    records = np.frombuffer(buf, dtype=RECORD_DTYPES[header.data_type], count=header.dot_num, offset=HEADER_SIZE)
    if header.data_type == DataType.IMU:
        gyro, acc = records["gyro"][0].astype(np.float64), records["acc"][0].astype(np.float64)
        if not (np.isfinite(gyro).all() and np.isfinite(acc).all()):
            raise LivoxDecodeError("bad_value", "non-finite IMU sample")
        return ImuPacket(header, gyro, acc)
    if header.data_type == DataType.SPHERICAL:
        if (records["theta"] > 18000).any() or (records["phi"] > 36000).any():
            raise LivoxDecodeError("bad_value", "spherical angle out of range")
        depth = records["depth"] * 1e-3
        theta = records["theta"] * _CENTIDEG
        phi = records["phi"] * _CENTIDEG
        sin_t = np.sin(theta)
        xyz = np.stack([depth * sin_t * np.cos(phi), depth * sin_t * np.sin(phi), depth * np.cos(theta)], axis=1)
    else:
        xyz = records["xyz"] * _CART_SCALE_M[header.data_type]
    return PointPacket(header, xyz, records["refl"].copy(), records["tag"].copy())
