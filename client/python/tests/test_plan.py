"""`Client.plan`'s replanning and corridor-only options against a real server holding the
OS1-128 recording: a replan names its last plan and gets back what it reused of that
plan's corridor, checked against the corridor it was given; a corridor-only plan is checked
against the map's own box queries."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import Server, kitti_frames

import canopy

START, GOAL, RADIUS = (2.0, -4.0, 0.5), (8.0, 4.0, 0.5), 0.2


@pytest.fixture(scope="module")
def client():
    server = Server()
    c = server.client()
    c.wait_until_serving(timeout_s=10)
    c.ingest_frames(kitti_frames("ouster_os1_128"))
    yield c
    c.close()
    server.stop()


def plan(c: canopy.Client, start=START, **kwargs) -> canopy.Plan:
    return c.plan(start, GOAL, robot_radius_m=RADIUS, deadline_s=10, **kwargs)


def inside(p, boxes, tol=1e-6) -> bool:
    return bool(((boxes[:, :3] - tol <= p) & (p <= boxes[:, 3:] + tol)).all(axis=1).any())


def test_a_plan_has_an_id_and_no_reuse(client):
    p = plan(client)
    assert p.succeeded, p.message
    assert p.plan_id is not None and p.plan_id > 0
    assert p.reuse is None
    assert p.output == canopy.PlanOutput.TRAJECTORY
    q = plan(client)
    assert q.plan_id is not None and q.plan_id != p.plan_id


def test_a_replan_from_its_trajectory_reuses_the_corridor(client):
    first = plan(client)
    assert first.succeeded, first.message
    # The state a quarter of the way along the first trajectory, as a robot flying it
    # would report it (held within the limits, which the samples meet to the solver's
    # tolerance).
    k = len(first.t_s) // 4
    v = first.velocities_mps[k]
    v = v * min(1.0, 2.0 / max(np.linalg.norm(v), 1e-12))
    a = first.accelerations_mps2[k]
    a = a * min(1.0, 2.0 / max(np.linalg.norm(a), 1e-12))
    again = plan(
        client,
        start=first.positions_m[k],
        start_velocity_mps=v,
        start_acceleration_mps2=a,
        previous_plan_id=first.plan_id,
    )
    assert again.succeeded, again.message
    assert again.plan_id is not None and again.plan_id != first.plan_id
    u = again.reuse
    assert isinstance(u, canopy.CorridorReuse)
    # The map did not change: every box from the start on is still free, up to the goal.
    assert u.outcome == canopy.ReuseOutcome.WHOLE, u
    assert u.reused
    assert 0 < u.boxes_reused <= u.boxes_offered <= len(first.corridor)
    assert u.queries >= u.boxes_reused
    # A whole reuse is made of the old boxes only, as they were.
    for b in again.corridor:
        assert np.isclose(first.corridor, b, rtol=0, atol=1e-12).all(axis=1).any(), b
    assert inside(first.positions_m[k], again.corridor[:1])
    assert client.query_boxes(again.corridor).tolist() == [canopy.Occupancy.FREE] * len(
        again.corridor
    )
    np.testing.assert_allclose(again.positions_m[0], first.positions_m[k], atol=1e-6)
    np.testing.assert_allclose(again.positions_m[-1], GOAL, atol=1e-6)


def test_an_unknown_previous_plan_is_said_and_planned_from_scratch(client):
    p = plan(client, previous_plan_id=10**15)
    assert p.succeeded, p.message
    assert p.reuse is not None and p.reuse.outcome == canopy.ReuseOutcome.UNKNOWN_PLAN
    assert not p.reuse.reused and p.reuse.boxes_reused == 0


def test_a_corridor_only_plan_has_free_boxes_and_no_trajectory(client):
    p = plan(client, output=canopy.PlanOutput.CORRIDOR)
    assert p.succeeded, p.message
    assert p.output == canopy.PlanOutput.CORRIDOR
    assert p.plan_id is not None
    assert p.segments == [] and len(p.t_s) == 0 and p.positions_m.shape == (0, 3)
    assert p.duration_s == 0 and p.length_m == 0
    assert len(p.corridor) > 0 and len(p.path_cells) > 0
    assert client.query_boxes(p.corridor).tolist() == [canopy.Occupancy.FREE] * len(p.corridor)
    # The robot's centre may be anywhere in a box shrunk by its radius: start and goal are.
    shrunk = np.hstack([p.corridor[:, :3] + RADIUS, p.corridor[:, 3:] - RADIUS])
    assert inside(np.array(START), shrunk[:1]) and inside(np.array(GOAL), shrunk[-1:])
    # Consecutive centre regions overlap, so a trajectory can pass from one to the next.
    lo = np.maximum(shrunk[:-1, :3], shrunk[1:, :3])
    hi = np.minimum(shrunk[:-1, 3:], shrunk[1:, 3:])
    assert (lo <= hi).all()
    # The corridor of a corridor-only plan can be replanned from, like any other.
    again = plan(client, previous_plan_id=p.plan_id)
    assert again.succeeded and again.reuse is not None and again.reuse.reused, again.reuse


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"output": "corridor"}, "output"),
        ({"output": 2}, "output"),
        ({"previous_plan_id": -1}, "previous_plan_id"),
        ({"previous_plan_id": True}, "previous_plan_id"),
        ({"previous_plan_id": 1.5}, "previous_plan_id"),
        ({"previous_plan_id": 2**64}, "previous_plan_id"),
    ],
)
def test_bad_plan_options_are_refused_naming_the_field(client, kwargs, field):
    with pytest.raises(canopy.ArgumentError) as e:
        plan(client, **kwargs)
    assert field in str(e.value)
