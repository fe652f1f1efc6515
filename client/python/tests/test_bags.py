"""canopy.bags on the shared ROS 2 bags (MCAP and SQLite3), against the KITTI layout of the
same scans: the same points, and the poses of poses.txt; and its decoding and tf chaining
against plain references on made-up messages."""

from __future__ import annotations

import shutil
import struct
from types import SimpleNamespace

import numpy as np
import pytest
from conftest import DATA, kitti_frames

import canopy
from canopy.bags import BagError, BagReader, TfBuffer, TfError, decode_points, read_clouds, slerp

BAGS = [
    (name, store)
    for name in ("velodyne_vlp16", "ouster_os1_128")
    for store in ("bag_mcap", "bag_sqlite3")
]


@pytest.mark.parametrize("name, store", BAGS, ids=[f"{n}-{s}" for n, s in BAGS])
def test_bag_clouds_are_the_kitti_scans_with_their_poses(name, store):
    reader = BagReader(DATA / name / "ros2" / store)
    clouds = list(reader)
    kitti = kitti_frames(name)
    assert len(clouds) == len(kitti)
    assert reader.skipped == [] and reader.tf.rejected == []
    poses = np.loadtxt(DATA / name / "poses.txt").reshape(-1, 3, 4)
    for i, (cloud, frame, matrix) in enumerate(zip(clouds, kitti, poses)):
        assert cloud.index == i and cloud.topic == "/points"
        assert cloud.points.dtype == np.float32 and cloud.points.shape == frame.points.shape
        np.testing.assert_array_equal(cloud.points, frame.points)
        assert cloud.non_finite_points == 0
        # odom -> base_link (interpolated at the stamp) -> sensor mount: poses.txt up to
        # f64 rounding of the recorded quaternions.
        np.testing.assert_allclose(cloud.pose.matrix()[:3], matrix, atol=1e-9, rtol=0)
        assert cloud.stamp_ns == 1_700_000_000_100_000_000 + i * 100_000_000
    # The tree's root is the default fixed frame; naming it gives the same poses.
    assert reader.tf.root(clouds[0].frame_id) == "odom"
    named = list(read_clouds(DATA / name / "ros2" / store, fixed_frame="odom"))
    for a, b in zip(clouds, named):
        np.testing.assert_array_equal(a.pose.matrix(), b.pose.matrix())
    # Up to base_link instead: only the fixed mount (0.2 m forward, 0.5 m up, 30° yaw).
    mount = list(read_clouds(DATA / name / "ros2" / store, fixed_frame="base_link"))[0].pose
    np.testing.assert_allclose(mount.translation_m, [0.2, 0.0, 0.5], atol=1e-12)
    yaw = np.radians(30)
    np.testing.assert_allclose(
        mount.rotation_wxyz, [np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)], atol=1e-12
    )


def test_a_cloud_without_a_transform_is_skipped_with_its_reason():
    reader = BagReader(DATA / "ouster_os1_128" / "ros2" / "bag_mcap", fixed_frame="map")
    assert list(reader) == []
    assert len(reader.skipped) == 3
    for s in reader.skipped:
        assert s.topic == "/points" and "tf: no transform from os_sensor to map" in s.reason
    with pytest.raises(BagError, match="no sensor_msgs/msg/PointCloud2 topic /scan"):
        BagReader(DATA / "ouster_os1_128" / "ros2" / "bag_mcap", topic="/scan")


@pytest.mark.parametrize(
    "store, file", [("bag_mcap", "bag_mcap.mcap"), ("bag_sqlite3", "bag_sqlite3.db3")]
)
def test_a_truncated_or_foreign_bag_is_a_bag_error(tmp_path, store, file):
    bag = tmp_path / store
    shutil.copytree(DATA / "ouster_os1_128" / "ros2" / store, bag)
    (bag / file).chmod(0o644)
    data = (bag / file).read_bytes()
    (bag / file).write_bytes(data[: len(data) // 2])
    with pytest.raises(BagError, match=f"{store}: cannot open as a ROS 2 bag: "):
        BagReader(bag)
    (bag / file).write_bytes(b"not a bag at all")
    with pytest.raises(BagError, match="cannot open as a ROS 2 bag"):
        list(read_clouds(bag))


def test_dynamic_transforms_are_interpolated_linearly_and_by_slerp():
    tf = TfBuffer()
    yaw = lambda a: (0.0, 0.0, np.sin(a / 2), np.cos(a / 2))  # ROS order x, y, z, w
    tf.add("odom", "base", 1_000, (0.0, 0.0, 0.0), yaw(0.0), static=False)
    tf.add("odom", "base", 3_000, (2.0, -4.0, 1.0), yaw(np.pi / 2), static=False)
    tf.add("base", "lidar", 0, (1.0, 0.0, 0.0), yaw(0.0), static=True)
    for stamp, f in [(1_000, 0.0), (1_500, 0.25), (2_000, 0.5), (3_000, 1.0)]:
        base = tf.lookup("base", None, stamp)
        np.testing.assert_allclose(base.translation_m, f * np.array([2.0, -4.0, 1.0]), atol=1e-12)
        # Slerp about one axis turns at a constant rate: the yaw is f of the way.
        a = f * np.pi / 2
        np.testing.assert_allclose(
            base.rotation_wxyz, [np.cos(a / 2), 0, 0, np.sin(a / 2)], atol=1e-12
        )
        # The chain: the lidar sits 1 m ahead of the base, along the base's heading.
        lidar = tf.lookup("/lidar", "odom", stamp)
        np.testing.assert_allclose(
            lidar.translation_m, base.translation_m + [np.cos(a), np.sin(a), 0], atol=1e-12
        )
    with pytest.raises(TfError, match="outside the recorded transforms"):
        tf.lookup("lidar", None, 3_001)
    with pytest.raises(TfError, match="no transform from lidar to map"):
        tf.lookup("lidar", "map", 2_000)
    # Slerp takes the shorter arc: q and -q are the same rotation.
    q0, q1 = np.array([1.0, 0, 0, 0]), -np.array([np.cos(0.3), 0, 0, np.sin(0.3)])
    np.testing.assert_allclose(slerp(q0, q1, 0.5), [np.cos(0.15), 0, 0, np.sin(0.15)], atol=1e-12)


def test_bad_transforms_are_left_out_and_loops_found():
    tf = TfBuffer()
    tf.add("a", "b", 0, (0, 0, 0), (np.nan, 0, 0, 1), static=True)
    tf.add("a", "c", 0, (0, 0, 0), (0, 0, 0, 0), static=True)
    assert len(tf.rejected) == 2
    assert "a -> b" in tf.rejected[0] and "non-finite" in tf.rejected[0]
    assert "zero quaternion" in tf.rejected[1]
    assert tf.parent("b") is None
    tf.add("x", "y", 0, (0, 0, 0), (0, 0, 0, 1), static=True)
    tf.add("y", "x", 0, (0, 0, 0), (0, 0, 0, 1), static=True)
    with pytest.raises(TfError, match="tf loop"):
        tf.lookup("x", None, 0)
    with pytest.raises(TfError, match="tf loop"):
        tf.lookup("x", "z", 0)


def cloud_msg(points, *, big_endian, point_step, row_padding, datatype=7, height=1):
    """A PointCloud2-like message holding `points` (and a filler field), packed by hand."""
    code = {7: "f", 8: "d"}[datatype]
    size = struct.calcsize(code)
    order = ">" if big_endian else "<"
    width = len(points) // height
    row_step = width * point_step + row_padding
    data = bytearray()
    for r in range(height):
        row = bytearray()
        for p in points[r * width : (r + 1) * width]:
            item = bytearray(point_step)
            # z first, then x, y: offsets need not follow the names' order.
            struct.pack_into(order + code, item, 0, p[2])
            struct.pack_into(order + code, item, size + 2, p[0])
            struct.pack_into(order + code, item, 2 * size + 2, p[1])
            row += item
        data += row + bytes(row_padding)
    field = lambda name, offset: SimpleNamespace(
        name=name, offset=offset, datatype=datatype, count=1
    )
    return SimpleNamespace(
        fields=[
            field("z", 0),
            field("intensity", size),
            field("x", size + 2),
            field("y", 2 * size + 2),
        ],
        height=height,
        width=width,
        is_bigendian=big_endian,
        point_step=point_step,
        row_step=row_step,
        data=np.frombuffer(bytes(data), np.uint8),
    )


@pytest.mark.parametrize("big_endian", [False, True])
@pytest.mark.parametrize("datatype, point_step", [(7, 20), (8, 32)])
def test_point_fields_are_decoded_by_name_offset_type_and_byte_order(
    big_endian, datatype, point_step
):
    rng = np.random.default_rng(3)
    points = rng.uniform(-50, 50, size=(24, 3)).astype(np.float32)
    points[5] = [np.nan, 0, 0]
    points[17] = [0, 0, np.inf]
    msg = cloud_msg(
        points.tolist(),
        big_endian=big_endian,
        point_step=point_step,
        row_padding=6,
        datatype=datatype,
        height=2,
    )
    xyz, dropped = decode_points(msg)
    keep = np.isfinite(points).all(axis=1)
    assert dropped == 2 and xyz.dtype == np.float32
    np.testing.assert_array_equal(xyz, points[keep])


def test_point_fields_that_disagree_with_the_data_are_refused():
    points = [[1.0, 2.0, 3.0]] * 4
    msg = cloud_msg(points, big_endian=False, point_step=20, row_padding=0)
    short = SimpleNamespace(**{**vars(msg), "data": msg.data[:-1]})
    with pytest.raises(ValueError, match="data has 79 bytes, height 1 x row_step 80 needs 80"):
        decode_points(short)
    with pytest.raises(ValueError, match="exceeds row_step"):
        decode_points(SimpleNamespace(**{**vars(msg), "row_step": 60}))
    with pytest.raises(ValueError, match="field y: offset 10 \\+ 4 bytes exceeds point_step 12"):
        decode_points(SimpleNamespace(**{**vars(msg), "point_step": 12, "row_step": 48}))
    no_y = SimpleNamespace(**{**vars(msg), "fields": [f for f in msg.fields if f.name != "y"]})
    with pytest.raises(ValueError, match="no field y"):
        decode_points(no_y)
    odd = SimpleNamespace(
        **{
            **vars(msg),
            "fields": [SimpleNamespace(**{**vars(f), "datatype": 9}) for f in msg.fields],
        }
    )
    with pytest.raises(ValueError, match="unknown datatype 9"):
        decode_points(odd)


def test_a_bag_builds_the_same_map_as_its_kitti_folder(start_server):
    server = start_server()
    from_bag, from_kitti = server.client(), start_server().client()
    acks = from_bag.ingest_frames(
        c.frame() for c in read_clouds(DATA / "ouster_os1_128" / "ros2" / "bag_sqlite3")
    )
    assert len(acks) == 3
    from_kitti.ingest_frames(kitti_frames("ouster_os1_128"))
    # Poses equal to 1e-11 m; the maps' voxels may differ only where a ray end sits on a
    # voxel boundary, which these scans do not do.
    assert from_bag.export(canopy.MapFormat.OT) == from_kitti.export(canopy.MapFormat.OT)
