"""Livox MID-360 (SDK2 UDP protocol): packet codec and a threaded point/IMU receiver."""
from drivers.livox.codec import (
    POINTS_PER_PACKET,
    DataType,
    ImuPacket,
    LivoxDecodeError,
    PacketHeader,
    PointPacket,
    decode,
    encode_imu,
    encode_points,
)
from drivers.livox.receiver import LidarFrame, LidarImuSample, LivoxReceiver

__all__ = [
    "POINTS_PER_PACKET",
    "DataType",
    "ImuPacket",
    "LidarFrame",
    "LidarImuSample",
    "LivoxDecodeError",
    "LivoxReceiver",
    "PacketHeader",
    "PointPacket",
    "decode",
    "encode_imu",
    "encode_points",
]
