"""The Rust e2e tests' bad-input list (tests/tests/e2e/service.rs, limits.rs), from Python:
each refusal is the typed exception for its status code carrying the server's message,
which names the field or byte offset; and after each the server keeps serving and has
lost nothing it acknowledged.

Values the client does not check (NaN, infinities, empty frames, inverted boxes, limits)
go through the public API; what the API cannot express (13 bytes of points, a frame
without a frame of reference, unknown enum values) goes through `Client.raw`."""

from __future__ import annotations

import numpy as np
import pytest

import canopy
from canopy.v1 import map_pb2 as pb
from canopy.v1 import planner_pb2 as plan_pb

MAX_POINTS = 1000
MAX_BATCH = 50
OK_POINTS = np.array([[1.0 + i * 0.01, 0.5, 0.5] for i in range(100)], dtype=np.float32)


@pytest.fixture(scope="module")
def bad():
    from conftest import Server

    server = Server("--max-points-per-frame", str(MAX_POINTS), "--max-batch", str(MAX_BATCH))
    client = server.client()
    client.wait_until_serving(timeout_s=10)
    # Something to lose: a wall, acknowledged.
    wall = np.array(
        [[5.0, -1 + 0.1 * i, 0.1 * j] for i in range(20) for j in range(20)], np.float32
    )
    client.ingest(wall, origin=(0.0, 0.0, 0.5))
    yield server, client
    client.close()
    server.stop()


def snapshot(client: canopy.Client):
    """What must survive a refused call: the map's version and frames, and its answer to
    a fixed set of queries."""
    info = client.info()
    probes = np.array([[4.95, 0.05, 0.55], [2.0, 0.0, 0.5], [-3.0, 0.0, 0.5], [5.0, -0.5, 1.0]])
    return info.map_version, info.frames_ingested, client.query_points(probes).states.tolist()


def expect(error: pytest.ExceptionInfo, cls: type, *needles: str) -> None:
    e = error.value
    assert type(e) is cls, f"{type(e).__name__}: {e}"
    assert e.code == cls.code
    for n in needles:
        assert n in e.message, f"{e.message!r} lacks {n!r}"
        assert n in str(e)


def ok(sequence: int) -> canopy.Frame:
    return canopy.Frame(OK_POINTS, origin=(0.0, 0.0, 0.0), sequence=sequence, sensor_id="bad")


def pose(w: float, x: float) -> canopy.Pose:
    return canopy.Pose((0.0, 0.0, 0.0), (w, x, 0.0, 0.0))


def raw_frame(**fields) -> pb.Frame:
    base = dict(sensor_id="bad", sequence=1, points_xyz_f32=canopy.pack_points(OK_POINTS))
    base.update(fields)
    return pb.Frame(**base)


FRAME_CASES = [
    (
        "NaN point",
        canopy.Frame(
            np.array([[0.0, np.nan, 0.0]], np.float32),
            origin=(0, 0, 0),
            sequence=1,
            sensor_id="bad",
        ),
        canopy.InvalidArgument,
        "frame.points_xyz_f32: point 0 has a non-finite coordinate (y = NaN)",
    ),
    (
        "infinite point",
        canopy.Frame(
            np.array([[1, 1, 1], [np.inf, 0, 0]], np.float32),
            origin=(0, 0, 0),
            sequence=1,
            sensor_id="bad",
        ),
        canopy.InvalidArgument,
        "frame.points_xyz_f32: point 1 has a non-finite coordinate (x = inf)",
    ),
    (
        "empty frame",
        canopy.Frame(np.zeros((0, 3), np.float32), origin=(0, 0, 0), sequence=1, sensor_id="bad"),
        canopy.InvalidArgument,
        "frame.points_xyz_f32: empty frame",
    ),
    (
        "13 bytes",
        raw_frame(points_xyz_f32=bytes(13), origin_world_m=pb.Vec3()),
        canopy.InvalidArgument,
        "frame.points_xyz_f32: length 13 is not a multiple of 12",
    ),
    (
        "long quaternion",
        canopy.Frame(OK_POINTS, pose=pose(1.01, 0.0), sequence=1, sensor_id="bad"),
        canopy.InvalidArgument,
        "frame.sensor_to_world.rotation: not a unit quaternion",
    ),
    (
        "NaN quaternion",
        canopy.Frame(OK_POINTS, pose=pose(1.0, np.nan), sequence=1, sensor_id="bad"),
        canopy.InvalidArgument,
        "frame.sensor_to_world.rotation.x: must be finite",
    ),
    (
        "over the point cap",
        canopy.Frame(
            np.ones((MAX_POINTS + 1, 3), np.float32), origin=(0, 0, 0), sequence=1, sensor_id="bad"
        ),
        canopy.ResourceExhausted,
        f"frame.points_xyz_f32: {MAX_POINTS + 1} points exceed the limit of {MAX_POINTS}",
    ),
    (
        "negative max range",
        canopy.Frame(OK_POINTS, origin=(0, 0, 0), sequence=1, sensor_id="bad", max_range_m=-1.0),
        canopy.InvalidArgument,
        "frame.max_range_m",
    ),
    ("no frame of reference", raw_frame(), canopy.InvalidArgument, "frame.frame: missing"),
    (
        "NaN origin",
        canopy.Frame(OK_POINTS, origin=(0.0, 0.0, np.nan), sequence=1, sensor_id="bad"),
        canopy.InvalidArgument,
        "frame.origin_world_m.z",
    ),
]


@pytest.mark.parametrize("name, frame, cls, needle", FRAME_CASES, ids=[c[0] for c in FRAME_CASES])
def test_a_bad_frame_ends_the_stream_and_keeps_what_was_acknowledged(bad, name, frame, cls, needle):
    _, client = bad
    version, frames, states = snapshot(client)
    with pytest.raises(canopy.RpcError) as e:
        client.ingest_frames([ok(0), frame, ok(2)], window=1)
    expect(e, cls, needle, "frame sequence 1")
    assert e.value.rpc == "IngestScans"
    # The frame before the bad one was acknowledged and stays applied; the one after was
    # never applied.
    assert [a.sequence for a in e.value.acks] == [0]
    assert e.value.acks[0].map_version == version + 1
    after = snapshot(client)
    assert after[:2] == (version + 1, frames + 1)
    assert after[2] == states
    # And a new stream is accepted.
    assert client.ingest(OK_POINTS, origin=(0, 0, 0)).map_version == version + 2


def test_a_failing_frame_source_ends_the_stream_after_its_frames(bad):
    from canopy.bags import BagError

    _, client = bad
    version, frames, states = snapshot(client)

    def source():
        yield ok(0)
        yield ok(1)
        raise BagError("recording.mcap: reading /points failed after 2 messages")

    with pytest.raises(BagError, match="after 2 messages") as e:
        client.ingest_frames(source())
    assert [a.sequence for a in e.value.acks] == [0, 1]
    assert snapshot(client) == (version + 2, frames + 2, states)
    # A bad item in the middle: refused by the client, the frames before it applied.
    with pytest.raises(canopy.ArgumentError, match="str is not a canopy.Frame") as e:
        client.ingest_frames([ok(0), "frame", ok(2)])
    assert len(e.value.acks) == 1
    assert snapshot(client)[:2] == (version + 3, frames + 3)


def test_bad_unary_calls_are_refused_naming_the_field(bad):
    _, client = bad
    before = snapshot(client)

    with pytest.raises(canopy.RpcError) as e:
        client.query_boxes([[0, 0, 0, 1, 1, 1], [0, 1, 0, 1, 0, 1]])
    expect(e, canopy.InvalidArgument, "boxes[1]: inverted on axis y")
    with pytest.raises(canopy.RpcError) as e:
        client.raw("QueryBoxes", pb.QueryBoxesRequest(boxes=[pb.Box(max_m=pb.Vec3(x=1, y=1, z=1))]))
    expect(e, canopy.InvalidArgument, "boxes[0].min_m: missing")
    with pytest.raises(canopy.RpcError) as e:
        client.query_boxes(np.zeros((MAX_BATCH + 1, 6)) + [0, 0, 0, 1, 1, 1])
    expect(e, canopy.ResourceExhausted, "boxes", str(MAX_BATCH + 1), str(MAX_BATCH))

    probes = np.full((6, 3), 0.5)
    probes[3, 0] = np.nan
    with pytest.raises(canopy.RpcError) as e:
        client.query_points(probes)
    expect(e, canopy.InvalidArgument, "points_world_m[3].x: must be finite")
    with pytest.raises(canopy.RpcError) as e:
        client.query_points(np.zeros((MAX_BATCH + 1, 3)))
    expect(e, canopy.ResourceExhausted, "points_world_m", f"limit of {MAX_BATCH}")

    with pytest.raises(canopy.RpcError) as e:
        client.cast_rays([0, 0, 0], [0, 0, 0], 5.0)
    expect(e, canopy.InvalidArgument, "rays[0].direction_world: must be non-zero")
    with pytest.raises(canopy.RpcError) as e:
        client.cast_rays([0, 0, 0], np.tile([1.0, 0, 0], (MAX_BATCH + 1, 1)), 5.0)
    expect(e, canopy.ResourceExhausted, "rays", f"limit of {MAX_BATCH}")

    for value, needle in [
        (7, "format: unknown MapFormat value 7"),
        (0, "format: MAP_FORMAT_UNSPECIFIED"),
    ]:
        with pytest.raises(canopy.RpcError) as e:
            client.raw("ExportMap", pb.ExportMapRequest(format=value))
        expect(e, canopy.InvalidArgument, needle)
    with pytest.raises(canopy.RpcError) as e:
        client.raw("ImportMap", iter([pb.FileChunk(format=9, data=b"\x01\x02\x03")]))
    expect(e, canopy.InvalidArgument, "chunks[0].format: unknown MapFormat value 9")

    with pytest.raises(canopy.RpcError) as e:
        client.leaves([0, 0, 0, 1, 1, 1], states=())
    expect(e, canopy.InvalidArgument, "include_free")
    with pytest.raises(canopy.RpcError) as e:
        client.leaves([0, 0, 0, 1, 1, 1], coarsest_depth=17)
    expect(e, canopy.InvalidArgument, "max_depth: 17 exceeds the tree depth 16")

    with pytest.raises(canopy.RpcError) as e:
        client.reset(resolution_m=-0.1)
    expect(e, canopy.InvalidArgument, "resolution_m: must be finite and > 0")

    assert snapshot(client) == before


def test_bad_plans_are_refused_naming_the_field(bad):
    _, client = bad
    before = snapshot(client)
    start, goal = (0.0, 0.0, 0.5), (3.0, 0.0, 0.5)
    for kwargs, field in [
        (dict(start=(0.0, np.nan, 0.5)), "start.position_m.y"),
        (dict(goal_velocity_mps=(0.0, 0.0, np.inf)), "goal.velocity_mps.z"),
        (dict(robot_radius_m=-1.0), "robot_radius_m"),
        (dict(v_max_mps=0.0), "v_max_mps"),
        (dict(bounds=[0, 0, 0, -1, 1, 1]), "bounds_world"),
        (dict(degree=9), "degree"),
    ]:
        args = dict(start=start, goal=goal) | kwargs
        with pytest.raises(canopy.RpcError) as e:
            client.plan(args.pop("start"), args.pop("goal"), **args)
        expect(e, canopy.InvalidArgument, field)
        assert e.value.message.startswith(field), e.value.message
    good = plan_pb.PlanRequest(
        start=plan_pb.KinematicState(position_m=pb.Vec3(x=0, y=0, z=0.5)),
        goal=plan_pb.KinematicState(position_m=pb.Vec3(x=3, y=0, z=0.5)),
        v_max_mps=1.0,
        a_max_mps2=1.0,
    )
    unknown_objective = plan_pb.PlanRequest()
    unknown_objective.CopyFrom(good)
    unknown_objective.objective = 9
    with pytest.raises(canopy.RpcError) as e:
        client.raw("Plan", unknown_objective)
    expect(e, canopy.InvalidArgument, "objective")
    no_start = plan_pb.PlanRequest()
    no_start.CopyFrom(good)
    no_start.ClearField("start")
    with pytest.raises(canopy.RpcError) as e:
        client.raw("Plan", no_start)
    assert e.value.message == "start: missing"
    # The well-formed request is answered (a plan through unknown space is a failed plan,
    # an OK answer).
    answer = client.raw("Plan", good)
    assert answer.status != plan_pb.PLAN_STATUS_UNSPECIFIED
    assert snapshot(client) == before


def test_truncated_and_corrupt_imports_keep_the_map(bad):
    _, client = bad
    ot = client.export(canopy.MapFormat.OT)
    native = client.export(canopy.MapFormat.NATIVE)
    before = snapshot(client)

    with pytest.raises(canopy.RpcError) as e:
        client.import_map(ot[: len(ot) // 2], canopy.MapFormat.OT)
    expect(e, canopy.InvalidArgument, "chunks.data", "truncated at byte")
    header_end = ot.index(b"\ndata\n") + 1  # the header without its `data` line
    with pytest.raises(canopy.RpcError) as e:
        client.import_map(ot[:header_end], canopy.MapFormat.OT)
    expect(
        e,
        canopy.InvalidArgument,
        "chunks.data",
        f"truncated at byte {header_end}",
        "no `data` line",
    )
    with pytest.raises(canopy.RpcError) as e:
        client.import_map(b"# not a map\n", canopy.MapFormat.BT)
    expect(e, canopy.InvalidArgument, "not an OctoMap")
    with pytest.raises(canopy.RpcError) as e:
        client.import_map(b"", canopy.MapFormat.OT)
    expect(e, canopy.InvalidArgument, "chunks.data")
    with pytest.raises(canopy.RpcError) as e:
        client.raw("ImportMap", iter([]))
    expect(e, canopy.InvalidArgument, "no chunks")
    # A native file is checksummed: one flipped byte is found, with its offset.
    corrupt = bytearray(native)
    corrupt[len(corrupt) // 2] ^= 0xFF
    with pytest.raises(canopy.RpcError) as e:
        client.import_map(bytes(corrupt), canopy.MapFormat.NATIVE)
    expect(e, canopy.InvalidArgument, "chunks.data", "byte", "checksum")

    assert snapshot(client) == before
    assert client.export(canopy.MapFormat.OT) == ot


def test_client_side_checks_send_nothing(bad):
    _, client = bad
    before = snapshot(client)
    for call, argument in [
        (lambda: client.ingest(np.zeros((5, 4), np.float32), origin=(0, 0, 0)), "points"),
        (lambda: client.ingest(np.array([["a", "b", "c"]]), origin=(0, 0, 0)), "points"),
        (lambda: client.ingest(OK_POINTS), "origin/pose"),
        (lambda: client.ingest(OK_POINTS, origin=(0, 0, 0), pose=canopy.Pose()), "origin/pose"),
        (lambda: client.ingest(OK_POINTS, origin=(0, 0)), "origin"),
        (lambda: client.query_boxes(np.zeros((3, 5))), "boxes"),
        (lambda: client.query_points([[0, 0]]), "points"),
        (lambda: client.cast_rays(np.zeros((2, 3)), np.ones((3, 3)), 1.0), "directions"),
        (lambda: client.plan((0, 0, 0), (1, 1)), "goal"),
        (lambda: client.plan((0, 0, 0), (1, 1, 1), cell_size_m=0), "cell_size_m"),
        (lambda: client.export(2), "format"),
        (lambda: client.import_map(b"abc"), "format"),
        (lambda: client.import_map("map.txt"), "path"),
        (lambda: client.reset(resolution_m=0), "resolution_m"),
        (lambda: client.ingest_frames([ok(0)], window=0), "window"),
    ]:
        with pytest.raises(canopy.ArgumentError) as e:
            call()
        assert e.value.argument == argument, str(e.value)
        assert isinstance(e.value, ValueError)
    with pytest.raises(canopy.ArgumentError, match="token"):
        canopy.Client("127.0.0.1:1", token="has space")
    with pytest.raises(canopy.ArgumentError, match="scheme"):
        canopy.Client("ftp://127.0.0.1:1")
    assert snapshot(client) == before
