"""The perception service's zenoh outputs as the runtime reads them: strict decoding, bad messages
counted and dropped, and the service process starting on free ports and publishing its status."""
from __future__ import annotations

from perception.depth import DepthTransform

import time

import numpy as np

from drivers import wire
from drivers.depth_source import ZenohDepthSource
from drivers.zenoh_link import Keys, free_port, loopback_endpoint, open_session
from runtime.exteroception import RemoteExteroception
from runtime.perception_service import start_perception_service


def test_remote_exteroception_reads_valid_messages_and_drops_bad_ones(wait_for):
    ep = loopback_endpoint(free_port())
    keys = Keys("t_perception")
    pub_session, sub_session = open_session(listen=[ep]), open_session(connect=[ep])
    try:
        ext = RemoteExteroception(sub_session, keys, ZenohDepthSource(sub_session, keys, DepthTransform()))
        ext.start()
        pose_pub = pub_session.declare_publisher(keys.odometry_pose)
        scan_pub = pub_session.declare_publisher(keys.height_scan)
        time.sleep(0.3)
        pose_pub.put(b"\x00" * 40)  # garbage
        bad = wire.encode(wire.PoseMsg(np.zeros(3), np.array([1.0, 0, 0, 0])), 1)
        pose_pub.put(bad[:-8])  # truncated
        wait_for(lambda: ext.health()["rejected"].get("perception pose"), 5.0, "the rejects to be counted")
        assert ext.latest() is None and ext.height_scan(np.zeros(3), 0.0) is None
        pos, quat = np.array([1.0, 2.0, 0.9]), np.array([1.0, 0.0, 0.0, 0.0])
        pose_pub.put(wire.encode(wire.PoseMsg(pos, quat), 2, stamp_ns=123))
        scan = np.linspace(-1, 1, 187).astype(np.float32)
        scan_pub.put(wire.encode(wire.HeightScanMsg(pos, 0.0, scan), 3, stamp_ns=456))
        wait_for(lambda: ext.latest() is not None and ext.height_scan(pos, 0.0) is not None, 5.0, "pose and scan")
        stamp, p, q = ext.latest()
        assert stamp == 123 and np.allclose(p, pos) and np.allclose(q, quat)
        s_stamp, s = ext.height_scan(pos, 0.0)
        assert s_stamp == 456 and np.allclose(s, scan)
        assert ext.health()["ok"] is False  # no status from a service yet: not healthy
        ext.stop()
    finally:
        sub_session.close()
        pub_session.close()


def test_service_process_reports_ports_and_status(wait_for):
    proc = start_perception_service("t_service")
    try:
        assert all(p > 0 for p in proc.ports) and proc.endpoint.startswith("tcp/127.0.0.1:")
        decoder = wire.Decoder("status", wire.MsgType.STATUS)
        got = []
        sub = proc.session.declare_subscriber(proc.keys.perception_status,
                                              lambda s: got.append(decoder(s.payload.to_bytes())))
        wait_for(lambda: any(g is not None for g in got), 10.0, "a status message")
        body = next(g for g in got if g is not None)[1].body
        assert body["ok"] is False and body["odometry"]["scans"] == 0  # no LiDAR packets: honest health
        sub.undeclare()
    finally:
        proc.close()
    assert proc.child.poll() is not None
