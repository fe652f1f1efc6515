"""The client against a real server, on the real recordings: ingest, queries, rays, leaves,
plans, files and health, each checked against an independent source (the engine's own
offline map, the recording's points, the map's voxels)."""

from __future__ import annotations

import subprocess

import numpy as np
import pytest
from conftest import DATA, SERVER, kitti_frames

import canopy


@pytest.fixture(scope="module")
def ouster(tmp_path_factory):
    """A server holding the OS1-128 recording ingested from Python, its acks, and the
    engine's map of the same KITTI folder (`canopy-server build-map`) as .ot bytes."""
    from conftest import Server

    server = Server()
    client = server.client()
    client.wait_until_serving(timeout_s=10)
    frames = kitti_frames("ouster_os1_128")
    acks = client.ingest_frames(frames)
    ref = tmp_path_factory.mktemp("ref") / "ref.ot"
    subprocess.run(
        [str(SERVER), "build-map", "--input", str(DATA / "ouster_os1_128"), "--output", str(ref)],
        check=True,
        capture_output=True,
    )
    yield server, client, frames, acks, ref.read_bytes()
    client.close()
    server.stop()


def test_ingested_recording_is_the_engines_map(ouster):
    server, client, frames, acks, ref_ot = ouster
    assert [a.sequence for a in acks] == list(range(len(frames)))
    assert [a.map_version for a in acks] == [1, 2, 3]
    for frame, ack in zip(frames, acks):
        assert ack.points_used + ack.points_skipped == len(frame.points)
        assert ack.sensor_id == canopy.DEFAULT_SENSOR_ID
    info = client.info()
    assert info.frames_ingested == 3 and info.map_version == 3
    assert info.resolution_m == 0.1 and info.tree_depth == 16
    assert info.occupied_leaves > 0 and info.leaves >= info.occupied_leaves
    # The map the service built from the Python frames is, byte for byte, the map the
    # engine builds offline from the same folder.
    assert client.export(canopy.MapFormat.OT) == ref_ot


def test_box_and_point_queries_agree_with_the_voxels(ouster):
    _, client, frames, _, _ = ouster
    rng = np.random.default_rng(7)
    # Voxel centres around the sensor: a box strictly inside one voxel has its state.
    centres = (np.floor(rng.uniform(-20, 20, size=(2000, 3)) / 0.1) + 0.5) * 0.1
    centres[:, 2] = np.clip(centres[:, 2], -2.95, 5.95)
    points = client.query_points(centres)
    assert points.states.dtype == np.uint8 and points.states.shape == (2000,)
    boxes = np.hstack([centres - 0.04, centres + 0.04])
    states = client.query_boxes(boxes)
    np.testing.assert_array_equal(states, points.states)
    # All three states occur, and log-odds say the same as the states.
    assert set(np.unique(states)) == {
        canopy.Occupancy.FREE,
        canopy.Occupancy.OCCUPIED,
        canopy.Occupancy.UNKNOWN,
    }
    assert (points.logodds[states == canopy.Occupancy.OCCUPIED] > 0).all()
    assert (points.logodds[states == canopy.Occupancy.FREE] < 0).all()
    assert (points.logodds[states == canopy.Occupancy.UNKNOWN] == 0).all()
    # A box over many voxels: occupied if any is, else unknown if any is, else free.
    big = np.array([[-20, -20, -3, 20, 20, 6]])
    assert client.query_boxes(big)[0] == canopy.Occupancy.OCCUPIED
    # (N, 2, 3) boxes are accepted too.
    np.testing.assert_array_equal(client.query_boxes(boxes.reshape(-1, 2, 3)), states)
    # The last scan's measured endpoints: mostly occupied (later rays may clear a few).
    last = frames[-1]
    world = last.pose.transform(last.points[::50])
    hit = client.query_points(world).states
    assert (hit == canopy.Occupancy.OCCUPIED).mean() > 0.9


def test_rays_stop_at_the_first_occupied_voxel(ouster):
    _, client, _, _, _ = ouster
    angles = np.linspace(0, 2 * np.pi, 90, endpoint=False)
    directions = np.stack([np.cos(angles), np.sin(angles), np.full_like(angles, -0.05)], axis=1)
    origin = np.array([4.0, 6.0, 0.5])
    rays = client.cast_rays(origin, directions, 60.0, unknown=canopy.UnknownSpace.TRAVERSABLE)
    occupied = rays.kind == canopy.RayKind.OCCUPIED
    assert occupied.sum() > 45
    assert set(np.unique(rays.kind)) <= {canopy.RayKind.OCCUPIED, canopy.RayKind.CLEAR}
    assert np.isnan(rays.voxel_centre_m[~occupied]).all()
    # Each hit is an occupied voxel, at the distance given, and the ray's voxels before
    # it are not occupied (sampled at a tenth of a voxel).
    hits = rays.voxel_centre_m[occupied]
    assert (client.query_points(hits).states == canopy.Occupancy.OCCUPIED).all()
    np.testing.assert_allclose(
        np.linalg.norm(hits - origin, axis=1), rays.distance_m[occupied], rtol=1e-9
    )
    unit = directions / np.linalg.norm(directions, axis=1, keepdims=True)
    for d, dist in zip(unit[occupied][::9], rays.distance_m[occupied][::9]):
        steps = np.arange(0.0, dist - 0.1, 0.01)
        before = client.query_points(origin + steps[:, None] * d).states
        assert (before != canopy.Occupancy.OCCUPIED).all()
    # Blocked by unknown space: a ray from the same origin then stops earlier or as early.
    blocked = client.cast_rays(origin, directions, 60.0)
    assert set(np.unique(blocked.kind)) <= {
        canopy.RayKind.OCCUPIED,
        canopy.RayKind.UNKNOWN,
        canopy.RayKind.CLEAR,
    }
    stopped = ~np.isnan(blocked.distance_m) & occupied
    assert (blocked.distance_m[stopped] <= rays.distance_m[stopped] + 1e-9).all()


def test_leaves_are_the_maps_voxels(ouster):
    _, client, frames, _, _ = ouster
    # A 2 m box around a measured endpoint of the last scan, 5 to 15 m from the sensor.
    last = frames[-1]
    near = last.points[
        (np.linalg.norm(last.points, axis=1) > 5) & (np.linalg.norm(last.points, axis=1) < 15)
    ]
    p = last.pose.transform(near[:1])[0]
    box = np.concatenate([p - 1.0, p + 1.0])
    leaves = client.leaves(box)
    assert len(leaves) > 0 and leaves.occupied.all()
    centres = leaves.min_m + leaves.size_m[:, None] / 2
    assert (client.query_points(centres).states == canopy.Occupancy.OCCUPIED).all()
    both = client.leaves(box, states=(canopy.Occupancy.FREE, canopy.Occupancy.OCCUPIED))
    assert both.occupied.sum() == len(leaves) and (~both.occupied).sum() > 0
    free_centres = both.min_m[~both.occupied] + both.size_m[~both.occupied, None] / 2
    assert (client.query_points(free_centres).states == canopy.Occupancy.FREE).all()


def test_a_plan_through_the_recording_stays_in_free_space(ouster):
    _, client, _, _, _ = ouster
    start, goal, radius = (2.0, -4.0, 0.5), (8.0, 4.0, 0.5), 0.2
    plan = client.plan(
        start, goal, robot_radius_m=radius, v_max_mps=2.0, a_max_mps2=2.0, deadline_s=10
    )
    assert plan.succeeded, plan.message
    assert plan.status == canopy.PlanStatus.SUCCESS
    n = len(plan.t_s)
    assert n > 10
    assert (
        plan.positions_m.shape
        == plan.velocities_mps.shape
        == plan.accelerations_mps2.shape
        == (n, 3)
    )
    np.testing.assert_allclose(plan.positions_m[0], start, atol=1e-6)
    np.testing.assert_allclose(plan.positions_m[-1], goal, atol=1e-6)
    np.testing.assert_allclose(np.diff(plan.t_s)[:-1], 0.05, atol=1e-9)
    assert plan.t_s[-1] == pytest.approx(plan.duration_s)
    assert np.linalg.norm(plan.velocities_mps, axis=1).max() <= 2.0 * (1 + 1e-6)
    step = np.linalg.norm(np.diff(plan.positions_m, axis=0), axis=1).sum()
    assert step == pytest.approx(plan.length_m, rel=0.02)
    assert len(plan.segments) == len(plan.corridor) > 0
    assert plan.corridor.shape[1] == 6 and (plan.corridor[:, 3:] > plan.corridor[:, :3]).all()
    # Every sample's robot box is free in the map, and inside the corridor.
    boxes = np.hstack([plan.positions_m - radius, plan.positions_m + radius])
    assert (client.query_boxes(boxes) == canopy.Occupancy.FREE).all()
    inside = [
        ((plan.corridor[:, :3] - 1e-6 <= p) & (p <= plan.corridor[:, 3:] + 1e-6)).all(axis=1).any()
        for p in plan.positions_m
    ]
    assert all(inside)
    assert client.query_boxes(plan.corridor).tolist() == [canopy.Occupancy.FREE] * len(
        plan.corridor
    )
    assert plan.map_version == client.info().map_version
    assert plan.stats["total_time_s"] > 0
    # A goal in space the scans never saw: a failed plan is an answer, not an error.
    blocked = client.plan(start, (150.0, 150.0, 50.0), robot_radius_m=radius)
    assert blocked.status == canopy.PlanStatus.GOAL_BLOCKED, blocked.message
    assert (
        "goal" in blocked.message and len(blocked.t_s) == 0 and blocked.positions_m.shape == (0, 3)
    )


def test_export_import_and_reset_round_trip(start_server, tmp_path):
    server = start_server()
    client = server.client()
    frames = kitti_frames("velodyne_vlp16")
    ack = client.ingest(frames[0].points, pose=frames[0].pose)
    assert ack.map_version == 1 and ack.points_used == len(frames[0].points)
    bt, ot, native = (
        client.export(f)
        for f in (canopy.MapFormat.BT, canopy.MapFormat.OT, canopy.MapFormat.NATIVE)
    )
    assert ot.startswith(b"# Octomap OcTree file") and bt.startswith(
        b"# Octomap OcTree binary file"
    )
    assert len(ot) > canopy.IMPORT_CHUNK_BYTES  # the import spans several chunks
    before = client.info()

    empty = client.reset()
    assert (empty.nodes, empty.frames_ingested, empty.bounds_m) == (0, 0, None)
    assert empty.map_version > before.map_version
    assert client.read_floor == empty.map_version
    assert client.query_boxes([0, 0, 0, 1, 1, 1])[0] == canopy.Occupancy.UNKNOWN

    info = client.import_map(ot, canopy.MapFormat.OT)
    assert info.map_version == empty.map_version + 1
    assert (info.nodes, info.leaves, info.occupied_leaves) == (
        before.nodes,
        before.leaves,
        before.occupied_leaves,
    )
    np.testing.assert_array_equal(info.bounds_m, before.bounds_m)
    assert client.export(canopy.MapFormat.OT) == ot

    # Files by path: the format from the extension.
    path = tmp_path / "map.bt"
    assert client.save(path) == len(bt)
    assert path.read_bytes() == bt
    client.reset(resolution_m=0.2)
    assert client.info().resolution_m == 0.2
    client.import_map(path)
    assert client.export(canopy.MapFormat.BT) == bt
    assert client.info().resolution_m == 0.1
    # The native file gives the same map (its header holds the map version, which moves on).
    info = client.import_map(native, canopy.MapFormat.NATIVE)
    assert (info.nodes, info.leaves, info.occupied_leaves) == (
        before.nodes,
        before.leaves,
        before.occupied_leaves,
    )
    assert client.export(canopy.MapFormat.OT) == ot


def test_health_and_waiting_for_a_server(start_server):
    server = start_server()
    client = server.client()
    client.wait_until_serving(timeout_s=10)
    assert client.serving() is True
    server.stop()
    with pytest.raises(canopy.NotServing) as e:
        client.wait_until_serving(timeout_s=0.5)
    assert e.value.waited_s == 0.5 and server.addr in str(e.value)
    with pytest.raises(canopy.Unavailable) as e:
        client.info()
    assert e.value.rpc == "GetMapInfo"


def test_bad_response_is_detected_not_passed_on():
    # A reply whose state count does not match the request breaks the contract.
    from canopy.client import _enum_array

    with pytest.raises(canopy.BadResponse, match="2 entries for 3 requested"):
        _enum_array("QueryBoxes", "states", [1, 2], canopy.Occupancy, 3)
    with pytest.raises(canopy.BadResponse, match=r"states\[1\]: unknown Occupancy value 9"):
        _enum_array("QueryBoxes", "states", [1, 9], canopy.Occupancy, 2)


def test_a_window_export_is_shifted_by_whole_bricks(start_server):
    server = start_server()
    client = server.client()
    frame = kitti_frames("velodyne_vlp16")[0]
    client.ingest(frame.points, pose=frame.pose)
    whole = client.info()
    # Around the origin: no shift, nothing left out, the same map.
    near = client.export_window((1.0, -2.0, 0.0))
    assert near.shift_voxels.tolist() == [0, 0, 0] and near.left_out_voxels == 0
    assert near.data.splitlines()[1].startswith(b"# canopy window: shift_voxels 0 0 0")
    # Far away: a multiple of 1024 voxels that brings the centre within 512 of the origin.
    centre = np.array([3000.0, -1234.5, 20.0])
    far = client.export_window(centre, canopy.MapFormat.BT)
    assert (far.shift_voxels % 1024 == 0).all() and far.shift_voxels[0] < 0
    assert (np.abs(np.floor(centre / 0.1) + far.shift_voxels) <= 512).all()
    np.testing.assert_allclose(far.shift_m, far.shift_voxels * 0.1)
    assert far.data.startswith(b"# Octomap OcTree binary file")
    imported = client.import_map(near.data, canopy.MapFormat.OT)
    assert (imported.nodes, imported.occupied_leaves) == (whole.nodes, whole.occupied_leaves)
    with pytest.raises(canopy.InvalidArgument, match="window_centre_m"):
        client.export_window((0.0, np.nan, 0.0))
    with pytest.raises(canopy.InvalidArgument):
        client.export_window((0.0, 0.0, 0.0), canopy.MapFormat.NATIVE)


def test_a_400k_point_frame_goes_past_grpcs_default_4_mib(start_server):
    client = start_server().client()
    i = np.arange(400_000, dtype=np.float32)
    a = i * 0.001
    # Short rays: the test is about the message size (4.8 MB of points), not insertion.
    points = np.stack([0.3 * np.cos(a), 0.3 * np.sin(a), (i % 7) * 0.05], axis=1)
    ack = client.ingest(points, origin=(0.0, 0.0, 0.0))
    assert ack.points_used == 400_000
