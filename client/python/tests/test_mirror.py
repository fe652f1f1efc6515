"""`canopy.MapMirror` against a real server on the VLP-16 recording: its voxels are the
server's (states and log-odds bits of points, box states) at the version it holds, through
ingest, a reset and an import; bad boxes are refused by name."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import DATA

import canopy

LO = (-20.0, -20.0, -3.0)
HI = (20.0, 20.0, 3.0)


def shifted_frames(n: int) -> list[canopy.Frame]:
    """The recording's rotation `n` times, each pose shifted so that frames differ."""
    folder = DATA / "velodyne_vlp16"
    m = np.loadtxt(folder / "poses.txt").reshape(3, 4)
    points = np.fromfile(folder / "velodyne" / "000000.bin", dtype="<f4").reshape(-1, 4)[:, :3]
    frames = []
    for i in range(n):
        p = m.copy()
        p[:, 3] += (0.37 * i, -0.21 * i, 0.0)
        frames.append(canopy.Frame(points, pose=canopy.Pose.from_matrix(p)))
    return frames


def assert_same_answers(client: canopy.Client, mirror: canopy.MapMirror) -> None:
    rng = np.random.default_rng(11)
    # Inside the mirrored bricks, away from the box's edges.
    points = rng.uniform(np.add(LO, 0.5), np.subtract(HI, 0.5), (3000, 3))
    remote = client.query_points(points)
    local = mirror.query_points(points)
    assert local.map_version == remote.map_version
    np.testing.assert_array_equal(local.states, remote.states)
    assert local.logodds.tobytes() == remote.logodds.tobytes()
    lo = rng.uniform(np.add(LO, 0.5), np.subtract(HI, 3.0), (400, 3))
    boxes = np.hstack([lo, lo + rng.uniform(0.0, 2.5, (400, 3))])
    np.testing.assert_array_equal(mirror.query_boxes(boxes), client.query_boxes(boxes))
    states = set(np.unique(local.states).tolist())
    assert {canopy.Occupancy.FREE, canopy.Occupancy.UNKNOWN} <= states, states


def test_the_mirror_answers_as_the_server_at_its_version(start_server):
    server = start_server()
    client = server.client()
    client.wait_until_serving(timeout_s=10)
    frames = shifted_frames(4)
    first = client.ingest_frames(frames[:2])
    with canopy.MapMirror(client, LO, HI) as mirror:
        assert mirror.version == first[-1].map_version
        assert mirror.resolution_m == 0.1
        assert_same_answers(client, mirror)
        acks = client.ingest_frames(frames[2:])
        assert mirror.wait_for_version(acks[-1].map_version, timeout_s=20) == acks[-1].map_version
        assert_same_answers(client, mirror)
        ot = client.export()
        info = client.reset(0.2)
        mirror.wait_for_version(info.map_version, timeout_s=20)
        assert mirror.resolution_m == 0.2
        assert (mirror.query_points([[1.0, 1.0, 0.0]]).states == canopy.Occupancy.UNKNOWN).all()
        info = client.import_map(ot, canopy.MapFormat.OT)
        mirror.wait_for_version(info.map_version, timeout_s=20)
        assert mirror.resolution_m == 0.1
        assert_same_answers(client, mirror)
        assert mirror.resyncs == 0


def test_bad_boxes_are_refused_by_name(server):
    client = server.client()
    client.wait_until_serving(timeout_s=10)
    with pytest.raises(canopy.InvalidArgument, match="box.min_m"):
        canopy.MapMirror(client, (float("nan"), 0, 0), (1, 1, 1))
    with pytest.raises(canopy.InvalidArgument, match="inverted on axis y"):
        canopy.MapMirror(client, (0, 2, 0), (1, 1, 1))
    with canopy.MapMirror(client, LO, HI) as mirror:
        with pytest.raises(canopy.ArgumentError, match="boxes"):
            mirror.query_boxes([[0, 0, 0, -1, 1, 1]])
        with pytest.raises(canopy.ArgumentError, match="points"):
            mirror.query_points([[np.nan, 0, 0]])
