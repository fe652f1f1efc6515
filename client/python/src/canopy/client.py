"""`Client`: Canopy's map and planner services over one gRPC channel, numpy in and out."""

from __future__ import annotations

import collections
import itertools
import os
import re
import threading
import time
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import grpc
import numpy as np
from grpc_health.v1 import health_pb2, health_pb2_grpc

from . import errors
from .errors import ArgumentError, BadResponse, NotServing
from .records import (
    Ack,
    ClearMode,
    CorridorReuse,
    Leaves,
    MapFormat,
    MapInfo,
    Objective,
    Occupancy,
    OccupancyGrid,
    Plan,
    PlanOutput,
    PlanStatus,
    PointStates,
    Pose,
    RayHits,
    RayKind,
    Replication,
    ReuseOutcome,
    UnknownSpace,
    WindowExport,
    _vector,
)
from .v1 import map_pb2 as pb
from .v1 import map_pb2_grpc, planner_pb2_grpc
from .v1 import planner_pb2 as plan_pb

#: The address used when none is given.
DEFAULT_ADDRESS = "127.0.0.1:50051"
#: Largest message sent or accepted, bytes (64 MiB, as the Rust client and the server).
MAX_MESSAGE_BYTES = 64 * 1024 * 1024
#: Size of the chunks `Client.import_map` sends, bytes.
IMPORT_CHUNK_BYTES = 1024 * 1024
#: Frames sent and not yet acknowledged, by default (`Client.ingest_frames`).
DEFAULT_WINDOW = 4
#: Sensor id sent by default.
DEFAULT_SENSOR_ID = "canopy"
#: The service whose health `Client.serving` asks for.
MAP_SERVICE = "canopy.v1.MapService"

_TOKEN = re.compile(r"[!-~]+")


@dataclass
class Frame:
    """One LiDAR frame for `Client.ingest_frames`: `points` (N, 3) and exactly one of
    `origin` (points already in the world frame, seen from this sensor origin) or `pose`
    (points in the sensor frame; the sensor-to-world `Pose`).

    `sequence` None: the client numbers frames itself (per client, from 0). `max_range_m`
    None: the server's default. `timestamp_s`: capture time, seconds since the Unix epoch.
    """

    points: np.ndarray
    origin: Sequence[float] | np.ndarray | None = None
    pose: Pose | None = None
    sequence: int | None = None
    timestamp_s: float = 0.0
    max_range_m: float | None = None
    sensor_id: str | None = None


def read_token(path: str | os.PathLike) -> str:
    """A bearer token from a file, trailing whitespace dropped (what `serve
    --auth-token-file` reads)."""
    return Path(path).read_text(encoding="utf-8").rstrip()


def pack_points(points, argument: str = "points") -> bytes:
    """(N, 3) numbers as packed little-endian float32 x, y, z triples (the wire format).
    Values are not checked: the server refuses NaN and infinite coordinates, naming the
    point."""
    a = np.asarray(points)
    if a.dtype.kind not in "fiu":
        raise ArgumentError(argument, f"dtype {a.dtype} is not a real number type")
    if a.ndim != 2 or a.shape[1] != 3:
        raise ArgumentError(argument, f"shape {a.shape}, expected (N, 3)")
    return np.ascontiguousarray(a, dtype="<f4").tobytes()


def _array(value, columns: int, argument: str, what: str) -> np.ndarray:
    """`value` as an (N, columns) float64 array (a single row is accepted as (columns,))."""
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise ArgumentError(argument, f"not an array of numbers: {e}") from None
    if a.ndim == 1 and a.shape == (columns,):
        a = a[None, :]
    if a.ndim == 3 and a.shape[1:] == (2, 3) and columns == 6:
        a = a.reshape(-1, 6)
    if a.ndim != 2 or a.shape[1] != columns:
        raise ArgumentError(argument, f"shape {a.shape}, expected (N, {columns}) {what}")
    return a


def _v3(p) -> pb.Vec3:
    return pb.Vec3(x=float(p[0]), y=float(p[1]), z=float(p[2]))


def _box(row) -> pb.Box:
    return pb.Box(min_m=_v3(row[:3]), max_m=_v3(row[3:]))


def _unbox(b: pb.Box) -> list[float]:
    return [b.min_m.x, b.min_m.y, b.min_m.z, b.max_m.x, b.max_m.y, b.max_m.z]


def _boxes_array(boxes) -> np.ndarray:
    return np.array([_unbox(b) for b in boxes], dtype=np.float64).reshape(-1, 6)


def _xyz(vectors) -> np.ndarray:
    return np.array([[v.x, v.y, v.z] for v in vectors], dtype=np.float64).reshape(-1, 3)


def _pose_msg(pose: Pose) -> pb.Pose:
    w, x, y, z = (float(v) for v in pose.rotation_wxyz)
    return pb.Pose(
        translation_m=_v3(pose.translation_m), rotation=pb.Quaternion(w=w, x=x, y=y, z=z)
    )


def _map_info(rpc: str, m: pb.MapInfo) -> MapInfo:
    bounds = None
    if m.HasField("bounds_world"):
        bounds = np.array(_unbox(m.bounds_world)).reshape(2, 3)
    replication = None
    if m.HasField("replication"):
        r = m.replication
        replication = Replication(r.map, r.stream, r.log_last_sequence, r.lag, r.snapshot_lease)
    return MapInfo(
        resolution_m=m.resolution_m,
        tree_depth=m.tree_depth,
        bounds_m=bounds,
        nodes=m.nodes,
        leaves=m.leaves,
        occupied_leaves=m.occupied_leaves,
        memory_bytes=m.memory_bytes,
        frames_ingested=m.frames_ingested,
        map_version=m.map_version,
        replication=replication,
        statistics_map_version=m.statistics_map_version,
    )


def _enum_array(rpc: str, field: str, values, allowed: type, count: int) -> np.ndarray:
    a = np.fromiter(values, dtype=np.int64, count=len(values))
    if len(a) != count:
        raise BadResponse(rpc, f"{field}: {len(a)} entries for {count} requested")
    bad = ~np.isin(a, [int(v) for v in allowed])
    if bad.any():
        i = int(np.argmax(bad))
        raise BadResponse(rpc, f"{field}[{i}]: unknown {allowed.__name__} value {a[i]}")
    return a.astype(np.uint8)


class _Details(
    collections.namedtuple(
        "_Details",
        ("method", "timeout", "metadata", "credentials", "wait_for_ready", "compression"),
    ),
    grpc.ClientCallDetails,
):
    pass


class _AttachToken(
    grpc.UnaryUnaryClientInterceptor,
    grpc.UnaryStreamClientInterceptor,
    grpc.StreamUnaryClientInterceptor,
    grpc.StreamStreamClientInterceptor,
):
    """Adds `authorization: Bearer <token>` to every call on the channel."""

    def __init__(self, token: str) -> None:
        self._header = ("authorization", f"Bearer {token}")

    def _details(self, d):
        metadata = list(d.metadata or []) + [self._header]
        return _Details(
            d.method, d.timeout, metadata, d.credentials, d.wait_for_ready, d.compression
        )

    def intercept_unary_unary(self, continuation, details, request):
        return continuation(self._details(details), request)

    def intercept_unary_stream(self, continuation, details, request):
        return continuation(self._details(details), request)

    def intercept_stream_unary(self, continuation, details, requests):
        return continuation(self._details(details), requests)

    def intercept_stream_stream(self, continuation, details, requests):
        return continuation(self._details(details), requests)

    def __repr__(self) -> str:
        return "_AttachToken(<redacted>)"


class Client:
    """A client of one Canopy server: its map (`canopy.v1.MapService`), its planner
    (`canopy.v1.PlannerService`) and its health, on one channel.

    `address`: `host:port`, `http://host:port` (plaintext) or `https://host:port` (TLS).
    `token`: sent as `authorization: Bearer <token>` on every call. `ca_cert`: PEM bytes,
    or the path of a PEM file, of the authorities to trust; it turns TLS on (a bare
    `host:port` then means https). `server_name`: the name the server's certificate must
    carry, when it is not the address's host. `timeout_s`: the deadline of every call
    (None: none).

    Read your writes: the client keeps a read floor, the highest map version acknowledged
    for its own writes (`Ack.map_version`, and the versions `import_map` and `reset`
    return), and every read asks the server to answer from that version or later.

    Arguments are checked for shape and type here (`ArgumentError`, nothing sent); values
    (NaN, inverted boxes, limits) go to the server as given, and its refusal comes back as
    the typed `RpcError` for its status code with the server's message, naming the field.
    """

    def __init__(
        self,
        address: str = DEFAULT_ADDRESS,
        *,
        token: str | None = None,
        ca_cert: bytes | str | os.PathLike | None = None,
        server_name: str | None = None,
        timeout_s: float | None = None,
        sensor_id: str = DEFAULT_SENSOR_ID,
    ) -> None:
        if not isinstance(address, str) or not address:
            raise ArgumentError("address", f"{address!r} is not a host:port string")
        if token is not None and not (isinstance(token, str) and _TOKEN.fullmatch(token)):
            raise ArgumentError("token", "must be non-empty visible ASCII ('!' to '~')")
        scheme, _, target = address.rpartition("://")
        if scheme not in ("", "http", "https"):
            raise ArgumentError("address", f"{address}: scheme must be http:// or https://")
        tls = scheme == "https" or (scheme == "" and ca_cert is not None)
        if not tls and (ca_cert is not None or server_name is not None):
            raise ArgumentError("ca_cert", f"TLS settings with a plaintext address {address}")
        options = [
            ("grpc.max_send_message_length", MAX_MESSAGE_BYTES),
            ("grpc.max_receive_message_length", MAX_MESSAGE_BYTES),
        ]
        if tls:
            pem = None
            if ca_cert is not None:
                pem = ca_cert if isinstance(ca_cert, bytes) else Path(ca_cert).read_bytes()
                if b"-----BEGIN CERTIFICATE-----" not in pem:
                    raise ArgumentError("ca_cert", "no PEM certificate found")
            if server_name is not None:
                options.append(("grpc.ssl_target_name_override", server_name))
            channel = grpc.secure_channel(
                target, grpc.ssl_channel_credentials(root_certificates=pem), options
            )
        else:
            channel = grpc.insecure_channel(target, options)
        self._raw_channel = channel
        if token is not None:
            channel = grpc.intercept_channel(channel, _AttachToken(token))
        self._channel = channel
        self.address = address
        self.timeout_s = timeout_s
        self.sensor_id = sensor_id
        self._map = map_pb2_grpc.MapServiceStub(channel)
        self._planner = planner_pb2_grpc.PlannerServiceStub(channel)
        self._health = health_pb2_grpc.HealthStub(channel)
        self._lock = threading.Lock()
        self._floor = 0
        self._sequences = itertools.count()

    # -- plumbing --------------------------------------------------------------------

    @property
    def map_stub(self) -> map_pb2_grpc.MapServiceStub:
        """The generated `MapService` stub on this client's channel (token included), for
        requests built by hand."""
        return self._map

    @property
    def planner_stub(self) -> planner_pb2_grpc.PlannerServiceStub:
        """The generated `PlannerService` stub on this client's channel."""
        return self._planner

    def raw(self, rpc: str, request, *, timeout_s: float | None = None):
        """Calls `rpc` (a `MapService` or `PlannerService` method name, e.g. "QueryBoxes")
        with a request message built by hand (an iterator of messages for a client
        stream), past this client's checks; a failure is raised as the typed `RpcError`
        with the server's message. Returns the response (a list for a server stream)."""
        stub = self._planner if rpc == "Plan" else self._map
        method = getattr(stub, rpc, None)
        if method is None:
            raise ArgumentError("rpc", f"{rpc!r} is not a canopy.v1 method")
        try:
            r = method(request, timeout=timeout_s if timeout_s is not None else self.timeout_s)
            return list(r) if rpc in ("IngestScans", "StreamLeaves", "ExportMap") else r
        except grpc.RpcError as e:
            raise errors.from_grpc(rpc, e) from None

    @property
    def read_floor(self) -> int:
        """The map version every read asks for at least (see the class docs)."""
        return self._floor

    def raise_read_floor(self, version: int) -> None:
        """Raises the read floor to `version` (learnt elsewhere, e.g. from a writer
        process); it never goes down."""
        with self._lock:
            self._floor = max(self._floor, int(version))

    def close(self) -> None:
        self._raw_channel.close()

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"Client({self.address!r})"

    def _call(self, rpc: str, method, request, timeout_s=None):
        try:
            return method(request, timeout=timeout_s if timeout_s is not None else self.timeout_s)
        except grpc.RpcError as e:
            raise errors.from_grpc(rpc, e) from None

    def _next_sequence(self) -> int:
        with self._lock:
            return next(self._sequences)

    # -- ingest ----------------------------------------------------------------------

    def _frame_msg(self, f: Frame) -> pb.Frame:
        if (f.origin is None) == (f.pose is None):
            raise ArgumentError("origin/pose", "give exactly one of origin= or pose=")
        msg = pb.Frame(
            sensor_id=f.sensor_id if f.sensor_id is not None else self.sensor_id,
            sequence=f.sequence if f.sequence is not None else self._next_sequence(),
            timestamp_s=float(f.timestamp_s),
            points_xyz_f32=pack_points(f.points),
        )
        if f.pose is not None:
            if not isinstance(f.pose, Pose):
                raise ArgumentError("pose", f"{type(f.pose).__name__} is not a canopy.Pose")
            msg.sensor_to_world.CopyFrom(_pose_msg(f.pose))
        else:
            msg.origin_world_m.CopyFrom(_v3(_vector(f.origin, 3, "origin")))
        if f.max_range_m is not None:
            msg.max_range_m = float(f.max_range_m)
        return msg

    def ingest(
        self,
        points,
        *,
        origin=None,
        pose: Pose | None = None,
        sequence: int | None = None,
        timestamp_s: float = 0.0,
        max_range_m: float | None = None,
    ) -> Ack:
        """Inserts one frame of (N, 3) points (see `Frame`) and returns its
        acknowledgement, once it is applied."""
        # Converted here, so that a bad argument is raised before anything is sent.
        msg = self._frame_msg(Frame(points, origin, pose, sequence, timestamp_s, max_range_m))
        (ack,) = self.ingest_frames([msg], window=1)
        return ack

    def ingest_frames(self, frames: Iterable[Frame], *, window: int = DEFAULT_WINDOW) -> list[Ack]:
        """Streams `frames` (each a `Frame`, or a `canopy.v1.map_pb2.Frame` sent as it is)
        over one `IngestScans` call, keeping at most `window` of them unacknowledged, and
        returns every acknowledgement in order. When the server refuses a frame, or `frames`
        itself raises (a reader's error, a bad `Frame`), the stream ends there and the error
        is raised, after the acknowledgements of the frames sent before it; a `CanopyError`
        then holds them in `acks`: those frames stay applied."""
        acks: list[Ack] = []
        try:
            acks.extend(self.iter_ingest(frames, window=window))
        except errors.CanopyError as e:
            e.acks = acks
            raise
        return acks

    def iter_ingest(
        self, frames: Iterable[Frame], *, window: int = DEFAULT_WINDOW
    ) -> Iterator[Ack]:
        """`ingest_frames`, yielding each acknowledgement as it arrives."""
        rpc = "IngestScans"
        if not (isinstance(window, int) and window >= 1):
            raise ArgumentError("window", f"{window!r}: must be an integer >= 1")
        room = threading.Semaphore(window)
        done = threading.Event()
        in_flight: collections.deque[int] = collections.deque()
        failure: list[BaseException] = []
        # One ingest session per call (SPEC 8.4): frame n's idempotency key is (session, n),
        # so the server never takes two frames of different calls for one, whatever their
        # sensor ids and sequences.
        session = os.urandom(16)
        sent = itertools.count()

        def requests():
            # Runs in gRPC's sending thread: whatever fails here (the frame source, a frame's
            # conversion) ends the stream and is raised in the caller's thread.
            source = iter(frames)
            while True:
                while not room.acquire(timeout=0.05):
                    if done.is_set():
                        return
                if done.is_set():
                    return
                try:
                    f = next(source)
                    if isinstance(f, pb.Frame):  # built by hand: sent as it is (a copy)
                        msg = pb.Frame()
                        msg.CopyFrom(f)
                    elif isinstance(f, Frame):
                        msg = self._frame_msg(f)
                    else:
                        raise ArgumentError("frames", f"{type(f).__name__} is not a canopy.Frame")
                except StopIteration:
                    return
                except BaseException as e:  # noqa: BLE001 - handed to the caller's thread
                    failure.append(e)
                    return
                if not msg.HasField("idempotency_key"):
                    msg.idempotency_key.session_id = session
                    msg.idempotency_key.sequence = next(sent)
                in_flight.append(msg.sequence)
                yield msg

        responses = self._map.IngestScans(requests(), timeout=None)
        try:
            for msg in responses:
                if not in_flight:
                    raise BadResponse(
                        rpc, f"acknowledgement for sequence {msg.sequence} with no frame in flight"
                    )
                want = in_flight.popleft()
                if msg.sequence != want:
                    raise BadResponse(
                        rpc,
                        f"acknowledgement for sequence {msg.sequence} while the oldest frame"
                        f" in flight is {want}",
                    )
                room.release()
                self.raise_read_floor(msg.map_version)
                yield Ack(
                    msg.sensor_id,
                    msg.sequence,
                    msg.points_used,
                    msg.points_skipped,
                    msg.apply_time_s,
                    msg.map_version,
                    msg.duplicate,
                )
        except grpc.RpcError as e:
            raise errors.from_grpc(rpc, e) from None
        finally:
            done.set()
            responses.cancel()
        if failure:
            raise failure[0]
        if in_flight:
            raise BadResponse(rpc, f"the stream ended with {len(in_flight)} frames unacknowledged")

    # -- queries ---------------------------------------------------------------------

    def query_boxes(self, boxes) -> np.ndarray:
        """The state of each box of the (N, 6) array [min_x, min_y, min_z, max_x, max_y,
        max_z] (or (N, 2, 3), or one box of 6): a uint8 array of `Occupancy` values (a box
        is occupied if any voxel overlapping its interior is, else unknown if any is, else
        free)."""
        rpc = "QueryBoxes"
        b = _array(boxes, 6, "boxes", "[min_x, min_y, min_z, max_x, max_y, max_z]")
        request = pb.QueryBoxesRequest(
            boxes=[_box(row) for row in b], min_map_version=self.read_floor
        )
        r = self._call(rpc, self._map.QueryBoxes, request)
        return _enum_array(rpc, "states", r.states, Occupancy, len(b))

    def query_points(self, points) -> PointStates:
        """The state and log-odds of the voxel holding each of the (N, 3) points."""
        rpc = "QueryPoints"
        p = _array(points, 3, "points", "x, y, z")
        request = pb.QueryPointsRequest(
            points_world_m=[_v3(row) for row in p], min_map_version=self.read_floor
        )
        r = self._call(rpc, self._map.QueryPoints, request)
        states = _enum_array(rpc, "points.state", [s.state for s in r.points], Occupancy, len(p))
        logodds = np.array([s.logodds for s in r.points], dtype=np.float32)
        return PointStates(states, logodds, r.map_version)

    def cast_rays(
        self,
        origins,
        directions,
        max_range_m,
        *,
        unknown: UnknownSpace = UnknownSpace.BLOCKED,
    ) -> RayHits:
        """The first occupied voxel (or, with `UnknownSpace.BLOCKED`, the first unknown
        one) along each ray: `origins` and `directions` (N, 3) (or one (3,) row, repeated),
        `max_range_m` a number or (N,)."""
        rpc = "CastRays"
        o = _array(origins, 3, "origins", "x, y, z")
        d = _array(directions, 3, "directions", "x, y, z")
        n = max(len(o), len(d))
        if len(o) == 1:
            o = np.repeat(o, n, axis=0)
        if len(d) == 1:
            d = np.repeat(d, n, axis=0)
        if len(o) != len(d):
            raise ArgumentError("directions", f"{len(d)} directions for {len(o)} origins")
        r = np.broadcast_to(np.asarray(max_range_m, dtype=np.float64), (n,))
        if not isinstance(unknown, UnknownSpace):
            raise ArgumentError("unknown", f"{unknown!r} is not a canopy.UnknownSpace")
        ignore = unknown == UnknownSpace.TRAVERSABLE
        request = pb.CastRaysRequest(
            rays=[
                pb.Ray(
                    origin_world_m=_v3(o[i]),
                    direction_world=_v3(d[i]),
                    max_range_m=float(r[i]),
                    ignore_unknown=ignore,
                )
                for i in range(n)
            ],
            min_map_version=self.read_floor,
        )
        resp = self._call(rpc, self._map.CastRays, request)
        kind = _enum_array(rpc, "results.kind", [x.kind for x in resp.results], RayKind, n)
        centre = np.full((n, 3), np.nan)
        dist = np.full(n, np.nan)
        for i, x in enumerate(resp.results):
            if kind[i] != RayKind.CLEAR:
                if not x.HasField("voxel_centre_world_m"):
                    raise BadResponse(rpc, f"results[{i}].voxel_centre_world_m: missing")
                c = x.voxel_centre_world_m
                centre[i] = (c.x, c.y, c.z)
                dist[i] = x.distance_m
        return RayHits(kind, centre, dist, resp.map_version)

    def info(self, *, exact: bool = True) -> MapInfo:
        """The map's resolution, bounds, sizes, frames ingested and version. The sizes are
        counted at the version answered (a walk of the tree on the server when its
        background count is behind); with `exact=False`, in constant time, from the
        server's last background count (`statistics_map_version`), for monitoring."""
        rpc = "GetMapInfo"
        request = pb.GetMapInfoRequest(min_map_version=self.read_floor, exact_statistics=exact)
        r = self._call(rpc, self._map.GetMapInfo, request)
        return _map_info(rpc, r)

    def leaves(
        self,
        box,
        *,
        states: Iterable[Occupancy] = (Occupancy.OCCUPIED,),
        coarsest_depth: int | None = None,
    ) -> Leaves:
        """The leaves overlapping `box` (6 numbers) whose state is in `states` (`FREE`,
        `OCCUPIED`), nodes at `coarsest_depth` reported as leaves (None: voxel level)."""
        rpc = "StreamLeaves"
        b = _array(box, 6, "box", "[min_x, min_y, min_z, max_x, max_y, max_z]")
        if len(b) != 1:
            raise ArgumentError("box", f"{len(b)} boxes, expected one")
        wanted = set(states)
        if not wanted <= {Occupancy.FREE, Occupancy.OCCUPIED}:
            raise ArgumentError("states", "only Occupancy.FREE and Occupancy.OCCUPIED leaves exist")
        if coarsest_depth == 0:
            raise ArgumentError("coarsest_depth", "0 means voxel level on the wire; use None")
        request = pb.StreamLeavesRequest(
            box=_box(b[0]),
            include_free=Occupancy.FREE in wanted,
            include_occupied=Occupancy.OCCUPIED in wanted,
            max_depth=coarsest_depth or 0,
            min_map_version=self.read_floor,
        )
        rows = []
        try:
            for batch in self._map.StreamLeaves(request, timeout=self.timeout_s):
                for leaf in batch.leaves:
                    m = leaf.min_world_m
                    rows.append(
                        (m.x, m.y, m.z, leaf.size_m, leaf.depth, leaf.logodds, leaf.occupied)
                    )
        except grpc.RpcError as e:
            raise errors.from_grpc(rpc, e) from None
        a = np.array(rows, dtype=np.float64).reshape(-1, 7)
        return Leaves(
            a[:, :3].copy(),
            a[:, 3].copy(),
            a[:, 4].astype(np.uint32),
            a[:, 5].astype(np.float32),
            a[:, 6].astype(bool),
        )

    # -- files -----------------------------------------------------------------------

    def export(self, format: MapFormat = MapFormat.OT) -> bytes:
        """The whole map as the bytes of a `.bt`, `.ot` or native `.cmap` file."""
        rpc = "ExportMap"
        if not isinstance(format, MapFormat):
            raise ArgumentError("format", f"{format!r} is not a canopy.MapFormat")
        request = pb.ExportMapRequest(format=int(format), min_map_version=self.read_floor)
        try:
            return b"".join(c.data for c in self._map.ExportMap(request, timeout=self.timeout_s))
        except grpc.RpcError as e:
            raise errors.from_grpc(rpc, e) from None

    def export_window(self, centre_m, format: MapFormat = MapFormat.OT) -> WindowExport:
        """OctoMap's 16-level cube around `centre_m` (world metres), shifted near the origin
        by a whole number of voxels, as a `.bt` or `.ot` file: how a map grown past
        OctoMap's cube is written for OctoMap's tools (see `ExportMapRequest` in
        map.proto)."""
        rpc = "ExportMap"
        if not isinstance(format, MapFormat):
            raise ArgumentError("format", f"{format!r} is not a canopy.MapFormat")
        request = pb.ExportMapRequest(
            format=int(format),
            window_centre_m=_v3(_vector(centre_m, 3, "centre_m")),
            min_map_version=self.read_floor,
        )
        try:
            chunks = list(self._map.ExportMap(request, timeout=self.timeout_s))
        except grpc.RpcError as e:
            raise errors.from_grpc(rpc, e) from None
        if not chunks or not chunks[0].HasField("window"):
            raise BadResponse(rpc, "the first chunk of a window export has no window")
        w = chunks[0].window
        return WindowExport(
            data=b"".join(c.data for c in chunks),
            shift_voxels=np.array([w.shift_voxels.x, w.shift_voxels.y, w.shift_voxels.z]),
            shift_m=np.array([w.shift_m.x, w.shift_m.y, w.shift_m.z]),
            left_out_voxels=w.left_out_voxels,
        )

    def save(self, path: str | os.PathLike, format: MapFormat | None = None) -> int:
        """Exports the map into the file `path` (format from its extension unless given);
        returns the number of bytes written."""
        data = self.export(format if format is not None else MapFormat.from_path(os.fspath(path)))
        with open(path, "wb") as f:
            f.write(data)
        return len(data)

    def import_map(
        self,
        source: bytes | bytearray | memoryview | str | os.PathLike,
        format: MapFormat | None = None,
    ) -> MapInfo:
        """Replaces the map with an OctoMap `.bt`/`.ot` file (bytes, or a path whose
        extension gives the format unless `format` does). Returns the new map's
        description; its version raises the read floor."""
        rpc = "ImportMap"
        if isinstance(source, (bytes, bytearray, memoryview)):
            if format is None:
                raise ArgumentError("format", "required when importing bytes")
            data = bytes(source)
        else:
            path = os.fspath(source)
            format = format if format is not None else MapFormat.from_path(path)
            data = Path(path).read_bytes()
        if not isinstance(format, MapFormat):
            raise ArgumentError("format", f"{format!r} is not a canopy.MapFormat")
        chunks = [
            pb.FileChunk(data=data[i : i + IMPORT_CHUNK_BYTES])
            for i in range(0, len(data), IMPORT_CHUNK_BYTES)
        ] or [pb.FileChunk()]
        chunks[0].format = int(format)
        r = self._call(rpc, self._map.ImportMap, iter(chunks))
        self.raise_read_floor(r.map_version)
        return _map_info(rpc, r)

    def reset(self, resolution_m: float | None = None) -> MapInfo:
        """Empties the map, at a new resolution if given. Its version raises the read
        floor."""
        rpc = "ResetMap"
        if resolution_m is not None and resolution_m == 0:
            raise ArgumentError(
                "resolution_m", "0 means 'keep the current one' on the wire; use None"
            )
        request = pb.ResetMapRequest(resolution_m=float(resolution_m or 0.0))
        r = self._call(rpc, self._map.ResetMap, request)
        self.raise_read_floor(r.map_version)
        return _map_info(rpc, r)

    def clear_box(self, box, mode: ClearMode = ClearMode.FREE) -> int:
        """Makes every voxel of `box` (6 numbers, the voxels `query_boxes` takes) free (at
        the clamping minimum, known or not before) or unknown, as one logged change of the
        map (octomap_server's `clear_bbx`). Returns its map version, which raises the read
        floor."""
        rpc = "ClearBox"
        b = _array(box, 6, "box", "[min_x, min_y, min_z, max_x, max_y, max_z]")
        if len(b) != 1:
            raise ArgumentError("box", f"{len(b)} boxes, expected one")
        request = pb.ClearBoxRequest(box=_box(b[0]), mode=int(ClearMode(mode)))
        r = self._call(rpc, self._map.ClearBox, request)
        self.raise_read_floor(r.map_version)
        return r.map_version

    def project_map(self, min_z_m: float, max_z_m: float) -> OccupancyGrid:
        """The 2-D occupancy grid of the height band [min_z_m, max_z_m]
        (octomap_server's `projected_map`): occupied where an occupied leaf in the band
        covers the cell, else free where a free one does, else unknown."""
        rpc = "ProjectMap"
        request = pb.ProjectMapRequest(
            min_z_m=float(min_z_m), max_z_m=float(max_z_m), min_map_version=self.read_floor
        )
        r = self._call(rpc, self._map.ProjectMap, request)
        if len(r.cells) != r.width * r.height:
            raise BadResponse(
                rpc, f"cells: {len(r.cells)} bytes for a {r.width} x {r.height} grid"
            )
        cells = np.frombuffer(r.cells, dtype=np.int8).reshape(r.height, r.width).copy()
        return OccupancyGrid(
            cells, r.resolution_m, (r.origin_x_m, r.origin_y_m), r.map_version
        )

    # -- planner ---------------------------------------------------------------------

    def plan(
        self,
        start,
        goal,
        *,
        start_velocity_mps=None,
        start_acceleration_mps2=None,
        goal_velocity_mps=None,
        goal_acceleration_mps2=None,
        robot_radius_m: float = 0.3,
        v_max_mps: float = 2.0,
        a_max_mps2: float = 2.0,
        unknown: UnknownSpace = UnknownSpace.BLOCKED,
        bounds=None,
        cell_size_m: float | None = None,
        node_budget: int | None = None,
        deadline_s: float | None = None,
        degree: int | None = None,
        objective: Objective = Objective.MINIMUM_JERK,
        max_box_m: float | None = None,
        sample_interval_s: float | None = None,
        previous_plan_id: int | None = None,
        output: PlanOutput = PlanOutput.TRAJECTORY,
    ) -> Plan:
        """A checked trajectory from `start` to `goal` (positions; at rest unless the
        velocities and accelerations say otherwise) for a cube of half edge
        `robot_radius_m`. None: the server's default (bounds: start and goal's box grown;
        cell: two voxels; budget 500,000 cells; degree 5; largest box 6 m; samples every
        0.05 s; deadline: the server's cap, `serve --max-plan-deadline-ms`, 30 s by
        default). Planning failures are answers (`Plan.status`).

        Replanning: `previous_plan_id` names an earlier answer's `plan_id`; the server
        reuses what of its corridor is still free from the start on (`Plan.reuse` says
        what). `output=PlanOutput.CORRIDOR` asks for the path and corridor only."""
        rpc = "Plan"

        def state(position, velocity, acceleration, name):
            s = plan_pb.KinematicState(position_m=_v3(_vector(position, 3, name)))
            if velocity is not None:
                s.velocity_mps.CopyFrom(_v3(_vector(velocity, 3, f"{name}_velocity_mps")))
            if acceleration is not None:
                s.acceleration_mps2.CopyFrom(
                    _v3(_vector(acceleration, 3, f"{name}_acceleration_mps2"))
                )
            return s

        def not_zero(value, name):
            if value is not None and value == 0:
                raise ArgumentError(name, "0 means the server's default on the wire; use None")
            return value or 0

        if not isinstance(unknown, UnknownSpace):
            raise ArgumentError("unknown", f"{unknown!r} is not a canopy.UnknownSpace")
        if not isinstance(objective, Objective):
            raise ArgumentError("objective", f"{objective!r} is not a canopy.Objective")
        if not isinstance(output, PlanOutput):
            raise ArgumentError("output", f"{output!r} is not a canopy.PlanOutput")
        if previous_plan_id is not None and (
            isinstance(previous_plan_id, bool)
            or not isinstance(previous_plan_id, (int, np.integer))
            or not 0 <= int(previous_plan_id) < 2**64
        ):
            raise ArgumentError(
                "previous_plan_id", f"{previous_plan_id!r}: must be a plan_id (an int >= 0)"
            )
        deadline_ms = 0
        if deadline_s is not None:
            if not deadline_s > 0:
                raise ArgumentError("deadline_s", f"{deadline_s}: must be > 0 (None: no deadline)")
            deadline_ms = int(np.ceil(deadline_s * 1000))
        request = plan_pb.PlanRequest(
            start=state(start, start_velocity_mps, start_acceleration_mps2, "start"),
            goal=state(goal, goal_velocity_mps, goal_acceleration_mps2, "goal"),
            robot_radius_m=float(robot_radius_m),
            v_max_mps=float(v_max_mps),
            a_max_mps2=float(a_max_mps2),
            cell_size_m=float(not_zero(cell_size_m, "cell_size_m")),
            allow_unknown=unknown == UnknownSpace.TRAVERSABLE,
            node_budget=int(not_zero(node_budget, "node_budget")),
            deadline_ms=deadline_ms,
            degree=int(not_zero(degree, "degree")),
            objective=int(objective),
            max_box_m=float(not_zero(max_box_m, "max_box_m")),
            sample_interval_s=float(not_zero(sample_interval_s, "sample_interval_s")),
            min_map_version=self.read_floor,
            output=int(output),
        )
        if previous_plan_id is not None:
            request.previous_plan_id = int(previous_plan_id)
        if bounds is not None:
            b = _array(bounds, 6, "bounds", "[min_x, min_y, min_z, max_x, max_y, max_z]")
            if len(b) != 1:
                raise ArgumentError("bounds", f"{len(b)} boxes, expected one")
            request.bounds_world.CopyFrom(_box(b[0]))
        r = self._call(rpc, self._planner.Plan, request)
        return plan_from_proto(r)

    # -- health ----------------------------------------------------------------------

    def serving(self) -> bool:
        """Whether the server's health service says the map service is SERVING (its map
        recovered). Health needs no token."""
        rpc = "grpc.health.v1.Health/Check"
        r = self._call(rpc, self._health.Check, health_pb2.HealthCheckRequest(service=MAP_SERVICE))
        return r.status == health_pb2.HealthCheckResponse.SERVING

    def wait_until_serving(self, timeout_s: float = 10.0) -> None:
        """Waits until `serving()` says yes, asking every 50 ms (failed health calls are
        retried too); raises `NotServing` after `timeout_s`."""
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                if (
                    self._health.Check(
                        health_pb2.HealthCheckRequest(service=MAP_SERVICE),
                        timeout=max(0.05, min(1.0, deadline - time.monotonic())),
                        wait_for_ready=True,
                    ).status
                    == health_pb2.HealthCheckResponse.SERVING
                ):
                    return
                last = "NOT_SERVING"
            except grpc.RpcError as e:
                last = str(errors.from_grpc("Health/Check", e))
            if time.monotonic() >= deadline:
                raise NotServing(self.address, timeout_s, last)
            time.sleep(0.05)


def plan_from_proto(r: plan_pb.PlanResponse) -> Plan:
    """A `Plan` from the wire's answer."""
    try:
        status = PlanStatus(r.status)
    except ValueError:
        raise BadResponse("Plan", f"status: unknown PlanStatus value {r.status}") from None
    s = r.samples
    stats = {f.name: v for f, v in r.stats.ListFields()} if r.HasField("stats") else {}
    reuse = None
    if r.HasField("reuse"):
        try:
            outcome = ReuseOutcome(r.reuse.outcome)
        except ValueError:
            raise BadResponse(
                "Plan", f"reuse.outcome: unknown ReuseOutcome value {r.reuse.outcome}"
            ) from None
        reuse = CorridorReuse(
            outcome=outcome,
            boxes_reused=r.reuse.boxes_reused,
            boxes_offered=r.reuse.boxes_offered,
            queries=r.reuse.queries,
        )
    output = None
    if r.output:
        try:
            output = PlanOutput(r.output)
        except ValueError:
            raise BadResponse("Plan", f"output: unknown PlanOutput value {r.output}") from None
    return Plan(
        status=status,
        message=r.message,
        t_s=np.array([x.t_s for x in s], dtype=np.float64),
        positions_m=_xyz([x.position_m for x in s]),
        velocities_mps=_xyz([x.velocity_mps for x in s]),
        accelerations_mps2=_xyz([x.acceleration_mps2 for x in s]),
        corridor=_boxes_array(r.corridor),
        path_cells=_boxes_array(r.path_cells),
        segments=[(g.duration_s, _xyz(g.control_points_m)) for g in r.segments],
        length_m=r.length_m,
        duration_s=r.duration_s,
        map_version=r.map_version,
        stats=stats,
        plan_id=r.plan_id if r.HasField("plan_id") else None,
        reuse=reuse,
        output=output,
    )
