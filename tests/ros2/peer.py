"""A second DDS implementation on the other side of canopy-ros2: Eclipse Cyclone DDS's
Python binding, speaking ROS 2's topic and type names.

    peer.py play BAG.db3 [--cloud-topic /cloud_in] [--rate HZ] [--loops N] [--restamp]
    peer.py bad [--cloud-topic /cloud_in]
    peer.py listen OUT_DIR --seconds S [--namespace /]
    peer.py call clear_bbx X Y Z X Y Z [--node /octomap_server]
    peer.py call reset [--node /octomap_server]

`play` publishes a ROS 2 bag's /tf_static, /tf and point clouds as a robot would: each
cloud after the tf messages stamped up to 0.05 s past it, at the bag's pace or --rate.
With --restamp every stamp is moved so that the first cloud is stamped now (the latency
benchmark). `listen` writes the latest message of each map topic into OUT_DIR
(`octomap_binary.bin`, `octomap_full.bin`, `projected_map.json` + `.bin`,
`occupied_cells_vis_array.json`). `call` calls a service over ROS 2's request and reply
topics, with rmw_cyclonedds's request header, and prints `reply` when the reply came.
"""

import argparse
import json
import os
import sqlite3
import struct
import sys
import time
from dataclasses import dataclass

from cyclonedds.core import Qos, Policy
from cyclonedds.domain import DomainParticipant
from cyclonedds.idl import IdlStruct
from cyclonedds.idl.types import float32, float64, int8, int32, int64, uint8, uint32, uint64, sequence
import cyclonedds.idl.annotations as annotate
from cyclonedds.pub import DataWriter
from cyclonedds.sub import DataReader
from cyclonedds.topic import Topic
from cyclonedds.util import duration


def ros_type(name):
    pkg, kind, msg = name.split("/")
    return f"{pkg}::{kind}::dds_::{msg}_"


@dataclass
@annotate.final
class Time(IdlStruct, typename=ros_type("builtin_interfaces/msg/Time")):
    sec: int32
    nanosec: uint32


@dataclass
@annotate.final
class Header(IdlStruct, typename=ros_type("std_msgs/msg/Header")):
    stamp: Time
    frame_id: str


@dataclass
@annotate.final
class PointField(IdlStruct, typename=ros_type("sensor_msgs/msg/PointField")):
    name: str
    offset: uint32
    datatype: uint8
    count: uint32


@dataclass
@annotate.final
class PointCloud2(IdlStruct, typename=ros_type("sensor_msgs/msg/PointCloud2")):
    header: Header
    height: uint32
    width: uint32
    fields: sequence[PointField]
    is_bigendian: bool
    point_step: uint32
    row_step: uint32
    data: sequence[uint8]
    is_dense: bool


@dataclass
@annotate.final
class Vector3(IdlStruct, typename=ros_type("geometry_msgs/msg/Vector3")):
    x: float64
    y: float64
    z: float64


@dataclass
@annotate.final
class Point(IdlStruct, typename=ros_type("geometry_msgs/msg/Point")):
    x: float64
    y: float64
    z: float64


@dataclass
@annotate.final
class Quaternion(IdlStruct, typename=ros_type("geometry_msgs/msg/Quaternion")):
    x: float64
    y: float64
    z: float64
    w: float64


@dataclass
@annotate.final
class Transform(IdlStruct, typename=ros_type("geometry_msgs/msg/Transform")):
    translation: Vector3
    rotation: Quaternion


@dataclass
@annotate.final
class TransformStamped(IdlStruct, typename=ros_type("geometry_msgs/msg/TransformStamped")):
    header: Header
    child_frame_id: str
    transform: Transform


@dataclass
@annotate.final
class TFMessage(IdlStruct, typename=ros_type("tf2_msgs/msg/TFMessage")):
    transforms: sequence[TransformStamped]


@dataclass
@annotate.final
class Octomap(IdlStruct, typename=ros_type("octomap_msgs/msg/Octomap")):
    header: Header
    binary: bool
    id: str
    resolution: float64
    data: sequence[int8]


@dataclass
@annotate.final
class Pose(IdlStruct, typename=ros_type("geometry_msgs/msg/Pose")):
    position: Point
    orientation: Quaternion


@dataclass
@annotate.final
class MapMetaData(IdlStruct, typename=ros_type("nav_msgs/msg/MapMetaData")):
    map_load_time: Time
    resolution: float32
    width: uint32
    height: uint32
    origin: Pose


@dataclass
@annotate.final
class OccupancyGrid(IdlStruct, typename=ros_type("nav_msgs/msg/OccupancyGrid")):
    header: Header
    info: MapMetaData
    data: sequence[int8]


@dataclass
@annotate.final
class ColorRGBA(IdlStruct, typename=ros_type("std_msgs/msg/ColorRGBA")):
    r: float32
    g: float32
    b: float32
    a: float32


@dataclass
@annotate.final
class Duration(IdlStruct, typename=ros_type("builtin_interfaces/msg/Duration")):
    sec: int32
    nanosec: uint32


@dataclass
@annotate.final
class CompressedImage(IdlStruct, typename=ros_type("sensor_msgs/msg/CompressedImage")):
    header: Header
    format: str
    data: sequence[uint8]


@dataclass
@annotate.final
class UVCoordinate(IdlStruct, typename=ros_type("visualization_msgs/msg/UVCoordinate")):
    u: float32
    v: float32


@dataclass
@annotate.final
class MeshFile(IdlStruct, typename=ros_type("visualization_msgs/msg/MeshFile")):
    filename: str
    data: sequence[uint8]


@dataclass
@annotate.final
class Marker(IdlStruct, typename=ros_type("visualization_msgs/msg/Marker")):
    header: Header
    ns: str
    id: int32
    type: int32
    action: int32
    pose: Pose
    scale: Vector3
    color: ColorRGBA
    lifetime: Duration
    frame_locked: bool
    points: sequence[Point]
    colors: sequence[ColorRGBA]
    texture_resource: str
    texture: CompressedImage
    uv_coordinates: sequence[UVCoordinate]
    text: str
    mesh_resource: str
    mesh_file: MeshFile
    mesh_use_embedded_materials: bool


@dataclass
@annotate.final
class MarkerArray(IdlStruct, typename=ros_type("visualization_msgs/msg/MarkerArray")):
    markers: sequence[Marker]


# Service requests and replies with rmw_cyclonedds's header (the client's GUID, lower
# half, and the request's sequence number, high and low words).
@dataclass
@annotate.final
class BoundingBoxQueryRequest(IdlStruct, typename=ros_type("octomap_msgs/srv/BoundingBoxQuery_Request")):
    guid: uint64
    seq_high: int32
    seq_low: uint32
    min: Point
    max: Point


@dataclass
@annotate.final
class BoundingBoxQueryResponse(IdlStruct, typename=ros_type("octomap_msgs/srv/BoundingBoxQuery_Response")):
    guid: uint64
    seq_high: int32
    seq_low: uint32
    structure_needs_at_least_one_member: uint8


@dataclass
@annotate.final
class EmptyRequest(IdlStruct, typename=ros_type("std_srvs/srv/Empty_Request")):
    guid: uint64
    seq_high: int32
    seq_low: uint32
    structure_needs_at_least_one_member: uint8


@dataclass
@annotate.final
class EmptyResponse(IdlStruct, typename=ros_type("std_srvs/srv/Empty_Response")):
    guid: uint64
    seq_high: int32
    seq_low: uint32
    structure_needs_at_least_one_member: uint8


RELIABLE = Policy.Reliability.Reliable(duration(seconds=1))
LATCHED = Qos(RELIABLE, Policy.Durability.TransientLocal, Policy.History.KeepLast(1))
TF_QOS = Qos(RELIABLE, Policy.Durability.Volatile, Policy.History.KeepLast(100))
STATIC_QOS = Qos(RELIABLE, Policy.Durability.TransientLocal, Policy.History.KeepLast(1))
CLOUD_QOS = Qos(RELIABLE, Policy.Durability.Volatile, Policy.History.KeepLast(5))
SERVICE_QOS = Qos(RELIABLE, Policy.Durability.Volatile, Policy.History.KeepLast(10))


def participant():
    return DomainParticipant(int(os.environ.get("ROS_DOMAIN_ID", "0") or 0))


def dds_topic(name):
    return "rt" + name


def bag_messages(path):
    """The bag's messages (topic, timestamp, raw CDR) in storage order."""
    db = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
    rows = db.execute(
        "select t.name, m.timestamp, m.data from messages m join topics t on m.topic_id = t.id "
        "order by m.timestamp, m.id"
    ).fetchall()
    return [(name, ts, bytes(data)) for name, ts, data in rows]


def stamp_ns(t):
    return t.sec * 1_000_000_000 + t.nanosec


def set_stamp(t, ns):
    t.sec, t.nanosec = divmod(ns, 1_000_000_000)


class Raw:
    """Publishes pre-serialized bytes through a typed writer (Python's own serializer is
    slow for 1.7 MB clouds)."""

    def __init__(self, cls, data):
        self.sample = cls.deserialize(data)
        self.data = data

    def with_stamp(self, ns):
        # The cloud's header stamp is the first field: bytes 4..12 after the CDR header.
        sec, nanosec = divmod(ns, 1_000_000_000)
        data = self.data[:4] + struct.pack("<iI", sec, nanosec) + self.data[12:]
        sample = self.sample
        sample.serialize = lambda *a, **k: data
        return sample


def play(args):
    dp = participant()
    cloud_w = DataWriter(dp, Topic(dp, dds_topic(args.cloud_topic), PointCloud2), qos=CLOUD_QOS)
    tf_w = DataWriter(dp, Topic(dp, dds_topic("/tf"), TFMessage), qos=TF_QOS)
    static_w = DataWriter(dp, Topic(dp, dds_topic("/tf_static"), TFMessage), qos=STATIC_QOS)
    messages = bag_messages(args.bag)
    clouds = [(ts, Raw(PointCloud2, d)) for n, ts, d in messages if n == "/points"]
    tfs = [TFMessage.deserialize(d) for n, _, d in messages if n == "/tf"]
    statics = [TFMessage.deserialize(d) for n, _, d in messages if n == "/tf_static"]
    first = stamp_ns(clouds[0][1].sample.header.stamp)
    last = stamp_ns(clouds[-1][1].sample.header.stamp)
    period = 1.0 / args.rate if args.rate else None
    # One loop's span: the recording's clouds plus one period.
    span = last - first + int((period or 0.1) * 1e9)
    # Wait for the node to match the cloud writer (discovery).
    deadline = time.time() + 20
    while cloud_w.get_matched_subscriptions() == [] and time.time() < deadline:
        time.sleep(0.05)
    time.sleep(args.settle)
    for m in statics:
        static_w.write(m)
    start = time.time()
    offset = (time.time_ns() - first) if args.restamp else 0
    sent = 0
    late = 0.0
    for loop in range(args.loops):
        shift = offset + loop * span
        tf_i = 0
        for ts, cloud in clouds:
            c_ns = stamp_ns(cloud.sample.header.stamp)
            if period is not None:
                due = start + sent * period
            else:
                due = start + (c_ns - first + loop * span) / 1e9
            pause = due - time.time()
            if pause > 0:
                time.sleep(pause)
            else:
                late = max(late, -pause)
            # The tf up to 0.05 s past the cloud, then the cloud.
            while tf_i < len(tfs) and stamp_ns(tfs[tf_i].transforms[0].header.stamp) <= c_ns + 50_000_000:
                m = tfs[tf_i]
                if shift:
                    m = TFMessage.deserialize(m.serialize())
                    for t in m.transforms:
                        set_stamp(t.header.stamp, stamp_ns(t.header.stamp) + shift)
                tf_w.write(m)
                tf_i += 1
            cloud_w.write(cloud.with_stamp(c_ns + shift))
            sent += 1
    print(f"published {sent} clouds in {time.time() - start:.2f} s, at most {late * 1e3:.1f} ms late",
          flush=True)
    time.sleep(args.linger)


def bad(args):
    """Clouds the node must warn about, count and survive: no x field, a truncated buffer,
    a frame with no transform, a NaN pose, five points (run the node with max_points 4);
    then a good one."""
    dp = participant()
    cloud_w = DataWriter(dp, Topic(dp, dds_topic(args.cloud_topic), PointCloud2), qos=CLOUD_QOS)
    static_w = DataWriter(dp, Topic(dp, dds_topic("/tf_static"), TFMessage), qos=STATIC_QOS)
    deadline = time.time() + 20
    while cloud_w.get_matched_subscriptions() == [] and time.time() < deadline:
        time.sleep(0.05)
    time.sleep(args.settle)
    now = time.time_ns()

    def stamp():
        return Time(*divmod(now, 1_000_000_000))

    def link(child, q):
        return TransformStamped(Header(stamp(), "map"), child, Transform(Vector3(0, 0, 0), Quaternion(*q)))

    static_w.write(TFMessage([link("good", (0, 0, 0, 1)), link("nan", (float("nan"), 0, 0, 1))]))
    time.sleep(0.5)
    xyz = [PointField("x", 0, 7, 1), PointField("y", 4, 7, 1), PointField("z", 8, 7, 1)]
    data = list(struct.pack("<3f", 1.0, 2.0, 3.0) * 4)

    def cloud(frame, fields, payload, width=4):
        return PointCloud2(Header(stamp(), frame), 1, width, fields, False, 12, 12 * width, payload, True)

    cloud_w.write(cloud("good", [PointField("a", 0, 7, 1)] + xyz[1:], data))  # no x
    cloud_w.write(cloud("good", xyz, data[:30]))  # truncated
    cloud_w.write(cloud("nowhere", xyz, data))  # no transform
    cloud_w.write(cloud("nan", xyz, data))  # NaN pose
    cloud_w.write(cloud("good", xyz, data + data[:12], width=5))  # over the node's max_points, 4
    cloud_w.write(cloud("good", xyz, data))  # a good one
    print("published 6 clouds", flush=True)
    time.sleep(args.linger)


def listen(args):
    dp = participant()
    ns = args.namespace.rstrip("/")
    readers = {
        name: DataReader(dp, Topic(dp, dds_topic(f"{ns}/{name}"), cls), qos=LATCHED)
        for name, cls in [
            ("octomap_binary", Octomap),
            ("octomap_full", Octomap),
            ("projected_map", OccupancyGrid),
            ("occupied_cells_vis_array", MarkerArray),
        ]
    }
    os.makedirs(args.out, exist_ok=True)
    end = time.time() + args.seconds
    counts = {name: 0 for name in readers}
    while time.time() < end:
        for name, r in readers.items():
            for m in r.take(N=10):
                counts[name] += 1
                path = os.path.join(args.out, name)
                if name.startswith("octomap"):
                    with open(path + ".bin", "wb") as f:
                        f.write(struct.pack(f"{len(m.data)}b", *m.data))
                    meta = {"binary": m.binary, "id": m.id, "resolution": m.resolution,
                            "frame_id": m.header.frame_id}
                elif name == "projected_map":
                    with open(path + ".bin", "wb") as f:
                        f.write(struct.pack(f"{len(m.data)}b", *m.data))
                    i = m.info
                    meta = {"width": i.width, "height": i.height, "resolution": i.resolution,
                            "origin": [i.origin.position.x, i.origin.position.y],
                            "frame_id": m.header.frame_id}
                else:
                    meta = {"markers": [
                        {"id": k.id, "type": k.type, "action": k.action, "scale": k.scale.x,
                         "points": len(k.points)} for k in m.markers]}
                meta["received"] = counts[name]
                with open(path + ".json", "w") as f:
                    json.dump(meta, f)
        time.sleep(0.05)
    print(json.dumps(counts), flush=True)


def call(args):
    dp = participant()
    node = args.node.rstrip("/")
    if args.service == "clear_bbx":
        req_cls, rep_cls, srv = BoundingBoxQueryRequest, BoundingBoxQueryResponse, "clear_bbx"
    else:
        req_cls, rep_cls, srv = EmptyRequest, EmptyResponse, "reset"
    req_w = DataWriter(dp, Topic(dp, f"rq{node}/{srv}Request", req_cls), qos=SERVICE_QOS)
    rep_r = DataReader(dp, Topic(dp, f"rr{node}/{srv}Reply", rep_cls), qos=SERVICE_QOS)
    deadline = time.time() + 20
    while (req_w.get_matched_subscriptions() == [] or rep_r.get_matched_publications() == []) \
            and time.time() < deadline:
        time.sleep(0.05)
    time.sleep(0.5)
    guid = int.from_bytes(os.urandom(8), "little")
    if srv == "clear_bbx":
        b = [float(v) for v in args.box]
        req = req_cls(guid, 0, 1, Point(*b[:3]), Point(*b[3:]))
    else:
        req = req_cls(guid, 0, 1, 0)
    req_w.write(req)
    end = time.time() + args.timeout
    while time.time() < end:
        for rep in rep_r.take(N=10):
            if rep.guid == guid and rep.seq_low == 1:
                print("reply", flush=True)
                return
        time.sleep(0.02)
    print("no reply", flush=True)
    sys.exit(1)


def main():
    p = argparse.ArgumentParser()
    sub = p.add_subparsers(dest="command", required=True)
    a = sub.add_parser("play")
    a.add_argument("bag")
    a.add_argument("--cloud-topic", default="/cloud_in")
    a.add_argument("--rate", type=float)
    a.add_argument("--loops", type=int, default=1)
    a.add_argument("--restamp", action="store_true")
    a.add_argument("--settle", type=float, default=1.0)
    a.add_argument("--linger", type=float, default=1.0)
    a = sub.add_parser("bad")
    a.add_argument("--cloud-topic", default="/cloud_in")
    a.add_argument("--settle", type=float, default=1.0)
    a.add_argument("--linger", type=float, default=1.0)
    a = sub.add_parser("listen")
    a.add_argument("out")
    a.add_argument("--seconds", type=float, required=True)
    a.add_argument("--namespace", default="/")
    a = sub.add_parser("call")
    a.add_argument("service", choices=["clear_bbx", "reset"])
    a.add_argument("box", nargs="*")
    a.add_argument("--node", default="/octomap_server")
    a.add_argument("--timeout", type=float, default=10.0)
    args = p.parse_args()
    {"play": play, "bad": bad, "listen": listen, "call": call}[args.command](args)


if __name__ == "__main__":
    main()
