"""Point clouds and their poses from ROS 2 bags (needs the `bags` extra: `rosbags`).

    from canopy.bags import read_clouds
    for cloud in read_clouds("recording/"):            # a rosbag2 folder (MCAP or SQLite3)
        client.ingest(cloud.points, pose=cloud.pose)

Each `sensor_msgs/msg/PointCloud2` message of the points topic (by default the bag's only
PointCloud2 topic) becomes a `Cloud`: its x, y, z fields decoded by name, offset, datatype
and byte order, with any `point_step` and `row_step`, NaN and infinite points dropped and
counted; and its sensor-to-fixed-frame pose, chained through `/tf_static` and `/tf` from
the cloud's `frame_id` up to `fixed_frame` (default: the root of the tf tree) at the
cloud's stamp, each dynamic transform interpolated between its two nearest samples
(linear translation, slerp rotation). A cloud that cannot be decoded or placed is skipped
with its reason in `BagReader.skipped`; it never stops the replay.
"""

from __future__ import annotations

import bisect
import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .client import Frame
from .errors import ArgumentError, CanopyError
from .records import Pose

POINT_CLOUD2 = "sensor_msgs/msg/PointCloud2"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"

# sensor_msgs/msg/PointField datatypes.
_DATATYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}


class BagError(CanopyError):
    """The bag cannot be read (not a bag, no points topic, several to choose from)."""


class TfError(CanopyError):
    """No transform chains a frame to the fixed frame at a time (a missing link, a stamp
    outside the recorded transforms, a loop)."""


@dataclass(frozen=True)
class Cloud:
    """One PointCloud2 message: `points` (N, 3) float32 in the sensor's frame `frame_id`,
    `pose` its sensor-to-fixed-frame transform at `stamp_ns`, and how many points were
    dropped as NaN or infinite."""

    points: np.ndarray
    pose: Pose
    stamp_ns: int
    frame_id: str
    topic: str
    index: int
    non_finite_points: int

    @property
    def stamp_s(self) -> float:
        return self.stamp_ns * 1e-9

    def frame(self, *, max_range_m: float | None = None) -> Frame:
        """This cloud as a `canopy.Frame` for `Client.ingest_frames`."""
        return Frame(self.points, pose=self.pose, timestamp_s=self.stamp_s, max_range_m=max_range_m)


@dataclass(frozen=True)
class Skipped:
    """A message that gave no cloud, and why."""

    topic: str
    index: int
    stamp_ns: int
    reason: str


def _stamp_ns(stamp) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def _frame_id(name: str) -> str:
    # tf2 ignores a leading slash.
    return name.removeprefix("/")


def slerp(q0, q1, f: float) -> np.ndarray:
    """The rotation a fraction `f` of the way from unit quaternion `q0` to `q1` (w, x, y,
    z), along the shorter arc."""
    q0 = np.asarray(q0, dtype=np.float64)
    q1 = np.asarray(q1, dtype=np.float64)
    d = float(np.dot(q0, q1))
    if d < 0.0:
        q1, d = -q1, -d
    if d > 0.9995:  # nearly equal: the linear blend is exact to rounding
        q = q0 + f * (q1 - q0)
        return q / np.linalg.norm(q)
    theta = np.arccos(min(d, 1.0))
    s = np.sin(theta)
    return (np.sin((1.0 - f) * theta) * q0 + np.sin(f * theta) * q1) / s


class TfBuffer:
    """Transforms by child frame: static ones, and dynamic ones as samples sorted by stamp.
    A transform with a non-finite value or a zero quaternion is left out and counted in
    `rejected` (with its reason)."""

    def __init__(self) -> None:
        self.static: dict[str, tuple[str, Pose]] = {}
        self.dynamic: dict[str, tuple[str, list[int], list[Pose]]] = {}
        self.rejected: list[str] = []

    def add(
        self, parent: str, child: str, stamp_ns: int, translation, rotation_xyzw, *, static: bool
    ) -> None:
        """Adds the pose of `child` in `parent` (ROS order: quaternion x, y, z, w)."""
        parent, child = _frame_id(parent), _frame_id(child)
        t = np.asarray(translation, dtype=np.float64)
        x, y, z, w = (float(v) for v in rotation_xyzw)
        q = np.array([w, x, y, z])
        where = f"{parent} -> {child} at {stamp_ns} ns"
        if not (np.isfinite(t).all() and np.isfinite(q).all()):
            self.rejected.append(f"{where}: non-finite translation or rotation")
            return
        n = np.linalg.norm(q)
        if not n > 1e-9:
            self.rejected.append(f"{where}: zero quaternion")
            return
        pose = Pose(t, q / n)
        if static:
            self.static[child] = (parent, pose)
            return
        p, stamps, poses = self.dynamic.setdefault(child, (parent, [], []))
        if p != parent:
            self.rejected.append(f"{where}: {child} already has parent {p}")
            return
        i = bisect.bisect_right(stamps, stamp_ns)
        stamps.insert(i, stamp_ns)
        poses.insert(i, pose)

    def parent(self, child: str) -> str | None:
        if child in self.static:
            return self.static[child][0]
        if child in self.dynamic:
            return self.dynamic[child][0]
        return None

    def link(self, child: str, stamp_ns: int) -> tuple[str, Pose]:
        """The pose of `child` in its parent at `stamp_ns`."""
        if child in self.static:
            return self.static[child]
        parent, stamps, poses = self.dynamic[child]
        i = bisect.bisect_left(stamps, stamp_ns)
        if i < len(stamps) and stamps[i] == stamp_ns:
            return parent, poses[i]
        if i == 0 or i == len(stamps):
            raise TfError(
                f"{parent} -> {child}: stamp {stamp_ns} ns is outside the recorded transforms "
                f"({stamps[0]} to {stamps[-1]} ns)"
            )
        t0, t1 = stamps[i - 1], stamps[i]
        f = (stamp_ns - t0) / (t1 - t0)
        a, b = poses[i - 1], poses[i]
        translation = a.translation_m + f * (b.translation_m - a.translation_m)
        return parent, Pose(translation, slerp(a.rotation_wxyz, b.rotation_wxyz, f))

    def root(self, frame: str) -> str:
        """The root of `frame`'s tree (the frame itself if it has no parent)."""
        seen = [frame]
        while (p := self.parent(frame)) is not None:
            if p in seen:
                raise TfError(f"tf loop: {' -> '.join(seen + [p])}")
            seen.append(p)
            frame = p
        return frame

    def lookup(self, frame: str, fixed_frame: str | None, stamp_ns: int) -> Pose:
        """The pose of `frame` in `fixed_frame` (None: the root of `frame`'s tree) at
        `stamp_ns`."""
        frame = _frame_id(frame)
        target = self.root(frame) if fixed_frame is None else _frame_id(fixed_frame)
        pose = Pose()
        seen = [frame]
        while frame != target:
            if self.parent(frame) is None:
                raise TfError(f"no transform from {seen[0]} to {target}: {frame} has no parent")
            parent, link = self.link(frame, stamp_ns)
            pose = link @ pose
            if parent in seen:
                raise TfError(f"tf loop: {' -> '.join(seen + [parent])}")
            seen.append(parent)
            frame = parent
        return pose


def decode_points(msg) -> tuple[np.ndarray, int]:
    """The x, y, z of a PointCloud2 message as (N, 3) float32, non-finite points dropped,
    and how many were dropped. Raises `ValueError` naming what disagrees."""
    fields = {f.name: f for f in msg.fields}
    missing = [n for n in "xyz" if n not in fields]
    if missing:
        raise ValueError(f"no field {', '.join(missing)} (fields: {', '.join(fields) or 'none'})")
    height, width = int(msg.height), int(msg.width)
    point_step, row_step = int(msg.point_step), int(msg.row_step)
    order = ">" if msg.is_bigendian else "<"
    formats, offsets = [], []
    for n in "xyz":
        f = fields[n]
        code = _DATATYPES.get(int(f.datatype))
        if code is None:
            raise ValueError(f"field {n}: unknown datatype {f.datatype}")
        size = np.dtype(code).itemsize
        if int(f.count) < 1:
            raise ValueError(f"field {n}: count {f.count}")
        if int(f.offset) + size > point_step:
            raise ValueError(
                f"field {n}: offset {f.offset} + {size} bytes exceeds point_step {point_step}"
            )
        formats.append(order + code)
        offsets.append(int(f.offset))
    if width * point_step > row_step:
        raise ValueError(f"width {width} x point_step {point_step} exceeds row_step {row_step}")
    data = np.asarray(msg.data, dtype=np.uint8)
    if len(data) < height * row_step:
        raise ValueError(
            f"data has {len(data)} bytes, height {height} x row_step {row_step}"
            f" needs {height * row_step}"
        )
    if height * width == 0:
        return np.zeros((0, 3), np.float32), 0
    rows = data[: height * row_step].reshape(height, row_step)[:, : width * point_step]
    dtype = np.dtype(
        {"names": list("xyz"), "formats": formats, "offsets": offsets, "itemsize": point_step}
    )
    records = np.ascontiguousarray(rows).reshape(-1).view(dtype)
    xyz = np.stack([records[n].astype(np.float32) for n in "xyz"], axis=1)
    finite = np.isfinite(xyz).all(axis=1)
    return xyz[finite], int((~finite).sum())


class BagReader:
    """A rosbag2 recording (a folder with `metadata.yaml`, or an `.mcap`/`.db3` file):
    its clouds with their poses. `skipped` lists the messages that gave none;
    `tf.rejected` the transforms left out."""

    def __init__(
        self,
        path: str | os.PathLike,
        *,
        topic: str | None = None,
        fixed_frame: str | None = None,
        tf_topics: tuple[str, ...] = ("/tf", "/tf_static"),
    ) -> None:
        try:
            from rosbags.highlevel import AnyReader
            from rosbags.typesys import Stores, get_typestore
        except ImportError as e:  # pragma: no cover - depends on the install
            raise BagError(
                f"canopy.bags needs rosbags: pip install 'canopy-client[bags]' ({e})"
            ) from None
        self.path = Path(path)
        self.fixed_frame = fixed_frame
        self.skipped: list[Skipped] = []
        self.tf = TfBuffer()
        self._tf_topics = tf_topics
        self._reader_type = AnyReader
        self._typestore = get_typestore(Stores.ROS2_HUMBLE)
        reader = self._open()
        try:
            clouds = sorted({c.topic for c in reader.connections if c.msgtype == POINT_CLOUD2})
            if topic is None:
                if len(clouds) != 1:
                    raise BagError(
                        f"{self.path}: {len(clouds)} {POINT_CLOUD2} topics"
                        f" ({', '.join(clouds) or 'none'}); pass topic="
                    )
                topic = clouds[0]
            elif topic not in clouds:
                raise BagError(
                    f"{self.path}: no {POINT_CLOUD2} topic {topic}"
                    f" (has: {', '.join(clouds) or 'none'})"
                )
            self.topic = topic
            self._read_tf(reader)
        finally:
            reader.close()

    def _open(self):
        try:
            reader = self._reader_type([self.path], default_typestore=self._typestore)
            reader.open()
        except Exception as e:
            raise BagError(f"{self.path}: cannot open as a ROS 2 bag: {e}") from None
        return reader

    def _messages(self, reader, connections):
        """`reader.messages`, its failures (a damaged chunk, a cut file) as `BagError`."""
        messages = reader.messages(connections=connections)
        count = 0
        while True:
            try:
                item = next(messages)
            except StopIteration:
                return
            except Exception as e:
                topics = ", ".join(sorted({c.topic for c in connections}))
                raise BagError(
                    f"{self.path}: reading {topics} failed after {count} messages: {e}"
                ) from None
            count += 1
            yield item

    def _read_tf(self, reader) -> None:
        connections = [
            c for c in reader.connections if c.topic in self._tf_topics and c.msgtype == TF_MESSAGE
        ]
        for i, (conn, _, raw) in enumerate(self._messages(reader, connections)):
            try:
                msg = reader.deserialize(raw, conn.msgtype)
            except Exception as e:
                self.skipped.append(Skipped(conn.topic, i, 0, f"cannot decode {conn.msgtype}: {e}"))
                continue
            for t in msg.transforms:
                tr, rot = t.transform.translation, t.transform.rotation
                self.tf.add(
                    t.header.frame_id,
                    t.child_frame_id,
                    _stamp_ns(t.header.stamp),
                    (tr.x, tr.y, tr.z),
                    (rot.x, rot.y, rot.z, rot.w),
                    static=conn.topic.endswith("tf_static"),
                )

    def __iter__(self) -> Iterator[Cloud]:
        return self.clouds()

    def clouds(self) -> Iterator[Cloud]:
        """Every cloud of the points topic that decodes and has a pose, in bag order."""
        reader = self._open()
        try:
            connections = [c for c in reader.connections if c.topic == self.topic]
            for i, (conn, log_ns, raw) in enumerate(self._messages(reader, connections)):
                try:
                    msg = reader.deserialize(raw, conn.msgtype)
                except Exception as e:
                    self.skipped.append(
                        Skipped(self.topic, i, log_ns, f"cannot decode {conn.msgtype}: {e}")
                    )
                    continue
                stamp = _stamp_ns(msg.header.stamp)
                try:
                    points, dropped = decode_points(msg)
                except ValueError as e:
                    self.skipped.append(Skipped(self.topic, i, stamp, f"PointCloud2: {e}"))
                    continue
                try:
                    pose = self.tf.lookup(msg.header.frame_id, self.fixed_frame, stamp)
                except TfError as e:
                    self.skipped.append(Skipped(self.topic, i, stamp, f"tf: {e}"))
                    continue
                yield Cloud(
                    points, pose, stamp, _frame_id(msg.header.frame_id), self.topic, i, dropped
                )
        finally:
            reader.close()


def read_clouds(
    path: str | os.PathLike, *, topic: str | None = None, fixed_frame: str | None = None
) -> Iterator[Cloud]:
    """The clouds of a ROS 2 bag with their poses (see `BagReader`; skipped messages are
    left out)."""
    if not isinstance(path, (str, os.PathLike)):
        raise ArgumentError("path", f"{path!r} is not a path")
    return BagReader(path, topic=topic, fixed_frame=fixed_frame).clouds()
