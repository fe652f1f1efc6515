"""`Client.clear_box` and `Client.project_map` against a real server on the VLP-16 recording:
a cleared box answers free (or unknown) at the version the clear returned; the projection
equals a grid built leaf by leaf from the server's own leaves in the band; bad arguments are
refused by name and change nothing."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import kitti_frames

import canopy
from canopy.v1 import map_pb2 as pb

WORLD = (-100.0, -100.0, -100.0, 100.0, 100.0, 100.0)
# A clear with a mode the API does not have (past the client's own check).
UNKNOWN_MODE = pb.ClearBoxRequest(
    box=pb.Box(min_m=pb.Vec3(x=0, y=0, z=0), max_m=pb.Vec3(x=1, y=1, z=1)), mode=7
)


@pytest.fixture(scope="module")
def client(server):
    with canopy.Client(server.addr) as c:
        c.wait_until_serving(timeout_s=10)
        c.reset()
        c.ingest_frames(kitti_frames("velodyne_vlp16"))
        yield c


def test_clear_box_free_then_unknown(client):
    box = (1.03, -2.04, -0.51, 3.02, 0.07, 0.98)
    assert client.query_boxes(box)[0] != canopy.Occupancy.FREE
    before = client.info().map_version
    version = client.clear_box(box)
    assert version > before
    assert client.query_boxes(box)[0] == canopy.Occupancy.FREE
    assert client.info().map_version == version
    version2 = client.clear_box(box, canopy.ClearMode.UNKNOWN)
    assert version2 > version
    assert client.query_boxes(box)[0] == canopy.Occupancy.UNKNOWN
    # Outside the box the map still holds what the scan saw.
    assert client.query_boxes((5.0, 5.0, -3.0, 15.0, 15.0, 3.0))[0] != canopy.Occupancy.UNKNOWN


def reference_grid(client, grid: canopy.OccupancyGrid, lo_z: float, hi_z: float) -> np.ndarray:
    """The grid octomap_server's projection gives, from the leaves whose cubes overlap the
    band (the band's ends lie inside voxels, so no leaf merely touches it)."""
    leaves = client.leaves(WORLD, states=(canopy.Occupancy.FREE, canopy.Occupancy.OCCUPIED))
    ref = np.full(grid.cells.shape, -1, dtype=np.int8)
    res = grid.resolution_m
    ox, oy = grid.origin_m
    order = np.argsort(leaves.occupied, kind="stable")  # free first, occupied win
    for i in order:
        x, y, z = leaves.min_m[i]
        size = leaves.size_m[i]
        if z + size <= lo_z or z >= hi_z:
            continue
        c0 = int(round((x - ox) / res))
        r0 = int(round((y - oy) / res))
        n = int(round(size / res))
        assert 0 <= c0 and c0 + n <= ref.shape[1], "a leaf outside the grid's columns"
        assert 0 <= r0 and r0 + n <= ref.shape[0], "a leaf outside the grid's rows"
        block = ref[r0 : r0 + n, c0 : c0 + n]
        if leaves.occupied[i]:
            block[:] = 100
        else:
            block[block == -1] = 0
    return ref


def test_project_map_equals_the_leaf_by_leaf_grid(client):
    lo_z, hi_z = -0.35, 1.25
    grid = client.project_map(lo_z, hi_z)
    assert grid.cells.dtype == np.int8 and grid.cells.ndim == 2
    assert grid.resolution_m == pytest.approx(0.1)
    values, counts = np.unique(grid.cells, return_counts=True)
    assert set(values.tolist()) == {-1, 0, 100}, values
    assert counts.min() > 100
    np.testing.assert_array_equal(grid.cells, reference_grid(client, grid, lo_z, hi_z))


@pytest.mark.parametrize(
    "call, field",
    [
        (lambda c: c.clear_box((1.0, 0.0, 0.0, 0.0, 1.0, 1.0)), "box"),
        (lambda c: c.clear_box((float("nan"), 0.0, 0.0, 1.0, 1.0, 1.0)), "box"),
        (lambda c: c.raw("ClearBox", UNKNOWN_MODE), "mode"),
        (lambda c: c.project_map(1.0, -1.0), "min_z_m"),
        (lambda c: c.project_map(float("inf"), 1.0), "min_z_m"),
    ],
)
def test_bad_arguments_are_refused_by_name(client, call, field):
    before = client.info()
    with pytest.raises(canopy.InvalidArgument) as e:
        call(client)
    assert field in e.value.message, e.value.message
    after = client.info()
    assert after.map_version == before.map_version
    assert client.serving()
