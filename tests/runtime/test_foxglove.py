"""The Foxglove view: a WebSocket client subscribes to the live server and decodes a message of every
schema; the flight MCAP carries the same topics with the same schemas."""
from __future__ import annotations

import asyncio
import base64
import json
import math
import re
import struct
from pathlib import Path

import numpy as np
import pytest
import websockets
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from mcap.reader import make_reader

from drivers.robot import ROBOT
from perception.height_scan import HeightScanGrid
from runtime import foxglove_topics as ft
from runtime.arguments import check_foxglove_port
from runtime.live_view import LiveView
from runtime.recorder import FlightRecorder

SUBPROTOCOL = "foxglove.sdk.v1"


def proto_class(schema_name: str, data: bytes):
    """The message class of a protobuf schema from its FileDescriptorSet (dependencies in any order)."""
    pool = descriptor_pool.DescriptorPool()
    pending = list(descriptor_pb2.FileDescriptorSet.FromString(data).file)
    while pending:
        left = []
        for f in pending:
            try:
                pool.AddSerializedFile(f.SerializeToString())
            except TypeError:
                left.append(f)
        assert len(left) < len(pending), "unresolvable schema dependencies"
        pending = left
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema_name))


def decode(encoding: str, schema_name: str, schema: bytes, payload: bytes):
    if encoding == "json":
        return json.loads(payload)
    return proto_class(schema_name, schema).FromString(payload)


def a_tick(q: np.ndarray) -> dict:
    yaw = 0.7
    return dict(t=1.0, state="WALK", q=q.tolist(), base=[1.0, 2.0, 0.86, math.cos(yaw / 2), 0, 0, math.sin(yaw / 2)],
                goal=[3.0, 4.0, 0.5], goal_distance=2.83, lateness_ms=0.05, observe_ms=0.1, infer_ms=1.3,
                send_ms=0.08, faults=[])


def perception() -> dict:
    grid = HeightScanGrid()
    heights = np.linspace(-0.1, 0.2, grid.n_points)  # terrain heights under the scan points
    scan = grid.encode(np.array([0.86]), heights[None])[0]
    return {"height_scan": scan.astype(np.float32), "depth": (DEPTH_M - 0.2) / 2.8 - 0.5}  # the policy's normalisation


DEPTH_M = np.linspace(0.2, 3.0, 18 * 32, dtype=np.float32).reshape(18, 32)  # what the camera saw, metres


def check_messages(got: dict[str, object], q: np.ndarray) -> None:
    """The decoded messages say what the tick said."""
    tf = {t.child_frame_id: t for t in got[ft.TOPIC_TF].transforms}
    assert tf["base_link"].parent_frame_id == "world"
    assert (tf["base_link"].translation.x, tf["base_link"].translation.y) == (1.0, 2.0)
    i = ROBOT.joint_names.index("leg_l4_joint")
    knee = ROBOT.joints[i]
    assert tf[knee.child].parent_frame_id == knee.parent
    assert tf[knee.child].translation.z == pytest.approx(knee.origin[2])
    rot = tf[knee.child].rotation  # about the knee's y axis by q
    assert (rot.w, rot.y) == (pytest.approx(math.cos(q[i] / 2)), pytest.approx(math.sin(q[i] / 2)))
    assert {"depth_camera", "lidar", "base_yaw"} <= set(tf)
    assert len(tf) == ROBOT.num_joints + 4
    joints = got[ft.TOPIC_JOINTS].joints
    assert [j.name for j in joints] == list(ROBOT.joint_names)
    assert np.allclose([j.position for j in joints], q)
    assert got[ft.TOPIC_GOAL].pose.position.x == 3.0
    assert got[ft.TOPIC_BASE].pose.orientation.z == pytest.approx(math.sin(0.35))
    grid = HeightScanGrid()
    g = got[ft.TOPIC_SCAN]
    cells = np.frombuffer(g.data, dtype=np.float32).reshape(grid.ny, grid.nx)  # rows along y
    assert g.column_count == grid.nx and g.frame_id == "base_yaw"
    assert g.pose.position.z == pytest.approx(-0.86)  # the base_yaw frame is at the base: the grid sits on z = 0
    assert np.allclose(cells.T.ravel(), np.linspace(-0.1, 0.2, grid.n_points), atol=1e-5)
    img = got[ft.TOPIC_DEPTH]
    assert (img.width, img.height, img.encoding) == (32, 18, "32FC1")
    assert np.allclose(np.frombuffer(img.data, dtype=np.float32).reshape(18, 32), DEPTH_M, atol=1e-5)  # metres
    assert got[ft.TOPIC_STATE]["state"] == "WALK"
    assert got[ft.TOPIC_TIMINGS]["infer_ms"] == 1.3
    assert "fault" in got[ft.TOPIC_LOG].message


async def live_session(view: LiveView, recorder: FlightRecorder, q: np.ndarray) -> tuple[dict, dict]:
    async with websockets.connect(view.url, subprotocols=[SUBPROTOCOL]) as ws:
        channels: dict[int, dict] = {}
        while set(ft.topic_table()) - {c["topic"] for c in channels.values()}:
            msg = json.loads(await asyncio.wait_for(ws.recv(), 5))
            if msg.get("op") == "advertise":
                channels.update({c["id"]: c for c in msg["channels"]})
        subs = {i + 1: c for i, c in enumerate(channels.values())}
        await ws.send(json.dumps({"op": "subscribe",
                                  "subscriptions": [{"id": s, "channelId": c["id"]} for s, c in subs.items()]}))
        await asyncio.sleep(0.3)  # the server takes the subscription before the first message
        recorder.record_tick(perception=perception(), **a_tick(q))
        recorder.record_event("fault", reason="e-stop")
        got: dict[str, object] = {}
        while set(ft.topic_table()) - set(got):
            data = await asyncio.wait_for(ws.recv(), 5)
            if isinstance(data, str):
                continue
            assert data[0] == 0x01  # MessageData
            sub_id, _log_ns = struct.unpack_from("<IQ", data, 1)
            c = subs[sub_id]
            schema = base64.b64decode(c["schema"]) if c["schemaEncoding"] == "protobuf" else c["schema"].encode()
            got[c["topic"]] = decode(c["encoding"], c["schemaName"], schema, data[13:])
        return got, {c["topic"]: c for c in channels.values()}


def test_a_websocket_client_decodes_every_topic_live_and_the_flight_file_holds_the_same(tmp_path):
    q = np.array(ROBOT.default_q) + np.linspace(-0.2, 0.2, ROBOT.num_joints)
    view = LiveView(port=0)
    recorder = FlightRecorder(tmp_path / "flight.mcap", view=view, perception_every=1)
    try:
        got, advertised = asyncio.run(live_session(view, recorder, q))
    finally:
        recorder.close()
        view.close()
    check_messages(got, q)
    assert view.stats["errors"] == 0 and view.stats["published"] >= len(ft.topic_table())
    # the recording: the same topics, schema names and schemas as the live server announced
    with open(tmp_path / "flight.mcap", "rb") as f:
        from_file = {}
        for schema, channel, message in make_reader(f).iter_messages():
            if channel.topic in ft.topic_table():
                live = advertised[channel.topic]
                assert (schema.name, channel.message_encoding) == (live["schemaName"], live["encoding"])
                live_schema = (base64.b64decode(live["schema"]) if live["schemaEncoding"] == "protobuf"
                               else live["schema"].encode())
                assert json.loads(schema.data) == json.loads(live_schema) if schema.encoding == "jsonschema" \
                    else schema.data == live_schema
                from_file[channel.topic] = decode(channel.message_encoding, schema.name, schema.data, message.data)
    check_messages(from_file, q)


def test_perception_is_recorded_every_nth_tick_and_bad_fields_leave_their_topic_out(tmp_path):
    q = np.array(ROBOT.default_q)
    with FlightRecorder(tmp_path / "flight.mcap", perception_every=5) as rec:
        for k in range(10):
            tick = a_tick(q)
            if k == 3:
                tick["base"] = [float("nan")] * 7  # no pose this tick: no base, no goal height, no scan
                tick["q"] = [1.0] * 5  # a wrong length: no transforms from joints
            rec.record_tick(perception=perception(), **tick)
    counts: dict[str, int] = {}
    with open(tmp_path / "flight.mcap", "rb") as f:
        for _, channel, _ in make_reader(f).iter_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
    assert counts[ft.TOPIC_DEPTH] == 2 and counts[ft.TOPIC_SCAN] == 2  # ticks 0 and 5
    assert counts[ft.TOPIC_JOINTS] == 9 and counts[ft.TOPIC_BASE] == 9 and counts[ft.TOPIC_TF] == 9
    assert counts["tick"] == counts[ft.TOPIC_STATE] == 10


@pytest.mark.parametrize("port", [80, 70000, -1, True, 8765.0])
def test_a_bad_port_is_refused(port):
    with pytest.raises(ValueError, match="foxglove port"):
        check_foxglove_port(port)


def listening_addresses(port: int) -> set[str]:
    """The local IPv4/IPv6 addresses of sockets listening on ``port`` (from /proc/net)."""
    found = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            lines = open(table).read().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            local, state = line.split()[1], line.split()[3]
            addr, hex_port = local.split(":")
            if state == "0A" and int(hex_port, 16) == port:  # 0A: LISTEN
                found.add(addr)
    return found


def test_the_server_listens_on_loopback_only():
    view = LiveView(port=0)
    try:
        assert view.url == f"ws://127.0.0.1:{view.port}"
        assert listening_addresses(view.port) == {"0100007F"}  # 127.0.0.1, and nothing else
    finally:
        view.close()


def test_the_shipped_layout_shows_only_topics_the_view_publishes():
    layout = json.loads((Path(__file__).resolve().parents[2] / "docs" / "foxglove_layout.json").read_text())
    named = set(re.findall(r'"(/(?:runtime/)?[a-z_]+)[".]', json.dumps(layout["configById"])))
    assert named and named <= set(ft.topic_table()), named - set(ft.topic_table())
    assert {ft.TOPIC_DEPTH, ft.TOPIC_SCAN, ft.TOPIC_STATE, ft.TOPIC_TIMINGS, ft.TOPIC_LOG} <= named


def test_a_failing_foxglove_encoding_costs_only_its_topics(tmp_path, monkeypatch):
    import runtime.recorder as recorder_module

    def broken(*_a, **_k):
        raise RuntimeError("encoder bug")

    monkeypatch.setattr(recorder_module, "tick_messages", broken)
    with FlightRecorder(tmp_path / "flight.mcap") as rec:
        for _ in range(5):
            rec.record_tick(**a_tick(np.array(ROBOT.default_q)))
        rec.record_event("fault", reason="x")
    assert rec.stats["written"] == 6 and rec.stats["view_errors"] == 5 and rec.stats["write_errors"] == 0
    with open(tmp_path / "flight.mcap", "rb") as f:
        topics = [ch.topic for _, ch, _ in make_reader(f).iter_messages()]
    assert topics.count("tick") == 5 and topics.count(ft.TOPIC_LOG) == 1 and ft.TOPIC_TF not in topics
