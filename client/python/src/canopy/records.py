"""The values `canopy.Client` takes and returns: enums, poses and result records.

Positions are world-frame metres; arrays are numpy. Enum values are the wire values of
`proto/canopy/v1/*.proto`, so an array of states compares with the enums directly
(`states == Occupancy.OCCUPIED`).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

import numpy as np


class Occupancy(enum.IntEnum):
    """The state of a voxel or a box (`canopy.v1.Occupancy`)."""

    FREE = 1
    OCCUPIED = 2
    UNKNOWN = 3


class RayKind(enum.IntEnum):
    """What a ray found (`canopy.v1.RayResult.Kind`)."""

    CLEAR = 1
    OCCUPIED = 2
    UNKNOWN = 3


class MapFormat(enum.IntEnum):
    """A map file's format (`canopy.v1.MapFormat`)."""

    BT = 1
    OT = 2
    NATIVE = 3

    @classmethod
    def from_path(cls, path: str) -> MapFormat:
        """The format a file name's extension says: `.bt`, `.ot` or `.cmap`."""
        from .errors import ArgumentError

        lower = str(path).lower()
        for ext, fmt in ((".bt", cls.BT), (".ot", cls.OT), (".cmap", cls.NATIVE)):
            if lower.endswith(ext):
                return fmt
        raise ArgumentError(
            "path", f"{path}: extension must be .bt, .ot or .cmap (or pass format=)"
        )


class UnknownSpace(enum.Enum):
    """Whether unknown voxels stop a ray or a plan (`BLOCKED`) or not (`TRAVERSABLE`)."""

    BLOCKED = "blocked"
    TRAVERSABLE = "traversable"


class Objective(enum.IntEnum):
    """What the planner's trajectory minimises (`canopy.v1.Objective`)."""

    MINIMUM_JERK = 1
    MINIMUM_SNAP = 2


class PlanOutput(enum.IntEnum):
    """What `Client.plan` computes (`canopy.v1.PlanOutput`): the checked trajectory, or
    the path and corridor only, for clients that fit their own trajectory (no QP, no
    check; the plan's samples and segments are empty)."""

    TRAJECTORY = 1
    CORRIDOR = 2


class ReuseOutcome(enum.IntEnum):
    """What became of the corridor of the plan named as `previous_plan_id`
    (`canopy.v1.ReuseOutcome`)."""

    # The server no longer keeps that plan (or never made it): planned from scratch.
    UNKNOWN_PLAN = 1
    # The start lies in none of its boxes (shrunk by the robot radius): from scratch.
    START_OUTSIDE = 2
    # The box holding the start is no longer free: from scratch.
    BLOCKED = 3
    # Its boxes from the start on were free up to one that is not: those were kept and
    # the rest planned from the last of them.
    PARTIAL = 4
    # Its boxes from the start up to the one holding the goal are all free: reused whole,
    # with no path search.
    WHOLE = 5
    # Boxes were kept, but no path went on from the last of them: from scratch.
    ABANDONED = 6


@dataclass(frozen=True)
class CorridorReuse:
    """What a replan reused of its previous plan's corridor (`Plan.reuse`):
    `boxes_reused` boxes (the first ones of the new corridor) of the `boxes_offered` from
    the one holding the start on, re-checked with `queries` box queries."""

    outcome: ReuseOutcome
    boxes_reused: int = 0
    boxes_offered: int = 0
    queries: int = 0

    @property
    def reused(self) -> bool:
        """Whether any of the previous corridor was kept (`PARTIAL` or `WHOLE`)."""
        return self.outcome in (ReuseOutcome.PARTIAL, ReuseOutcome.WHOLE)


class PlanStatus(enum.IntEnum):
    """How a plan ended (`canopy.v1.PlanStatus`); only `SUCCESS` carries a trajectory."""

    SUCCESS = 1
    START_BLOCKED = 2
    GOAL_BLOCKED = 3
    NO_PATH = 4
    BUDGET_EXHAUSTED = 5
    DEADLINE_EXCEEDED = 6
    TRAJECTORY_INFEASIBLE = 7
    CHECK_FAILED = 8


def _vector(value, n: int, name: str) -> np.ndarray:
    from .errors import ArgumentError

    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise ArgumentError(name, f"not {n} numbers: {e}") from None
    if a.shape != (n,):
        raise ArgumentError(name, f"shape {a.shape}, expected ({n},)")
    return a


@dataclass(frozen=True)
class Pose:
    """A sensor-to-world pose: `world = R(rotation_wxyz) @ sensor + translation_m`.

    `rotation_wxyz` is a unit quaternion (w, x, y, z); the server checks it is one.
    """

    translation_m: np.ndarray
    rotation_wxyz: np.ndarray

    def __init__(self, translation_m=(0.0, 0.0, 0.0), rotation_wxyz=(1.0, 0.0, 0.0, 0.0)):
        object.__setattr__(self, "translation_m", _vector(translation_m, 3, "translation_m"))
        object.__setattr__(self, "rotation_wxyz", _vector(rotation_wxyz, 4, "rotation_wxyz"))

    @classmethod
    def from_matrix(cls, matrix) -> Pose:
        """From a 3x4 or 4x4 rigid transform (a KITTI `poses.txt` row reshaped to 3x4)."""
        from .errors import ArgumentError

        m = np.asarray(matrix, dtype=np.float64)
        if m.shape not in ((3, 4), (4, 4)):
            raise ArgumentError("matrix", f"shape {m.shape}, expected (3, 4) or (4, 4)")
        return cls(m[:3, 3], quaternion_from_matrix(m[:3, :3]))

    def rotation_matrix(self) -> np.ndarray:
        """The 3x3 rotation."""
        return matrix_from_quaternion(self.rotation_wxyz)

    def matrix(self) -> np.ndarray:
        """The 4x4 homogeneous transform."""
        m = np.eye(4)
        m[:3, :3] = self.rotation_matrix()
        m[:3, 3] = self.translation_m
        return m

    def __matmul__(self, other: Pose) -> Pose:
        """`a @ b`: the transform that applies `b`, then `a`."""
        q = quaternion_multiply(self.rotation_wxyz, other.rotation_wxyz)
        t = self.rotation_matrix() @ other.translation_m + self.translation_m
        return Pose(t, q)

    def transform(self, points) -> np.ndarray:
        """The (N, 3) `points` moved by this pose (float64)."""
        p = np.asarray(points, dtype=np.float64)
        return p @ self.rotation_matrix().T + self.translation_m


def quaternion_multiply(a, b) -> np.ndarray:
    """The Hamilton product `a * b` of two (w, x, y, z) quaternions."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return np.array(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ]
    )


def matrix_from_quaternion(q) -> np.ndarray:
    """The rotation matrix of the (w, x, y, z) quaternion `q` (normalised first)."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def quaternion_from_matrix(r) -> np.ndarray:
    """The unit (w, x, y, z) quaternion, w >= 0, of the rotation matrix `r` (Shepperd's
    method: the largest of w, x, y, z is found first, for accuracy)."""
    r = np.asarray(r, dtype=np.float64)
    trace = r[0, 0] + r[1, 1] + r[2, 2]
    candidates = [trace, r[0, 0], r[1, 1], r[2, 2]]
    i = int(np.argmax(candidates))
    if i == 0:
        s = 2.0 * np.sqrt(1.0 + trace)
        q = [0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s]
    elif i == 1:
        s = 2.0 * np.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2])
        q = [(r[2, 1] - r[1, 2]) / s, 0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s]
    elif i == 2:
        s = 2.0 * np.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2])
        q = [(r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1])
        q = [(r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s]
    q = np.array(q)
    q /= np.linalg.norm(q)
    return -q if q[0] < 0 else q


@dataclass(frozen=True)
class Ack:
    """One frame's acknowledgement: it is applied, and the map is at `map_version`."""

    sensor_id: str
    sequence: int
    points_used: int
    points_skipped: int
    apply_time_s: float
    map_version: int
    #: A retry of a frame applied before (its idempotency key was seen): not applied again,
    #: and `map_version` is the first apply's.
    duplicate: bool = False


@dataclass(frozen=True)
class Replication:
    """A replica's place in its map's log (`MapInfo.replication`)."""

    map: str
    stream: str
    log_last_sequence: int
    lag: int
    snapshot_lease: bool


@dataclass(frozen=True)
class MapInfo:
    """The map's description. `bounds_m` is the (2, 3) array [min, max] of the known
    space, or None for an empty map."""

    resolution_m: float
    tree_depth: int
    bounds_m: np.ndarray | None
    nodes: int
    leaves: int
    occupied_leaves: int
    memory_bytes: int
    frames_ingested: int
    map_version: int
    replication: Replication | None
    #: The version the bounds and sizes were counted at (`Client.info(exact=False)` may
    #: give an earlier one than `map_version`).
    statistics_map_version: int = 0


@dataclass(frozen=True)
class PointStates:
    """`Client.query_points`: per point, its voxel's state (uint8, `Occupancy` values) and
    log-odds (float32, 0 when unknown)."""

    states: np.ndarray
    logodds: np.ndarray
    map_version: int


@dataclass(frozen=True)
class RayHits:
    """`Client.cast_rays`: per ray, `kind` (uint8, `RayKind` values), the centre of the
    voxel found (N, 3) and its distance (N,); both NaN for a `CLEAR` ray."""

    kind: np.ndarray
    voxel_centre_m: np.ndarray
    distance_m: np.ndarray
    map_version: int


@dataclass(frozen=True)
class Leaves:
    """`Client.leaves`: per leaf, its min corner (N, 3), edge (N,), tree depth (N,),
    log-odds (N,) and whether it is occupied (N, bool)."""

    min_m: np.ndarray
    size_m: np.ndarray
    depth: np.ndarray
    logodds: np.ndarray
    occupied: np.ndarray

    def __len__(self) -> int:
        return len(self.size_m)


class ClearMode(enum.IntEnum):
    """What `Client.clear_box` makes of every voxel of its box (the wire's `ClearMode`)."""

    FREE = 1
    UNKNOWN = 2


@dataclass(frozen=True)
class OccupancyGrid:
    """`Client.project_map`: a ROS `nav_msgs/OccupancyGrid` of a height band. `cells` is an
    int8 (height, width) array, row 0 at the lowest y, column 0 at the lowest x: 100
    occupied, 0 free, -1 unknown. `origin_m` is the world (x, y) of the lower-left corner of
    cell [0, 0]."""

    cells: np.ndarray
    resolution_m: float
    origin_m: tuple[float, float]
    map_version: int


@dataclass(frozen=True)
class WindowExport:
    """`Client.export_window`: a `.bt`/`.ot` file of OctoMap's 16-level cube around a
    point, and how it relates to the map: window key = map key + `shift_voxels` (int64,
    multiples of 1024), window point = map point + `shift_m`; `left_out_voxels` known
    voxels of the map lie outside the cube and are not in the file."""

    data: bytes
    shift_voxels: np.ndarray
    shift_m: np.ndarray
    left_out_voxels: int


@dataclass(frozen=True)
class Plan:
    """`Client.plan`'s answer. A failed plan (`status` other than `SUCCESS`, with
    `message` saying why) is an answer, not an error, and its arrays are empty.

    Samples every `sample_interval_s`: `t_s` (N,), `positions_m`, `velocities_mps`,
    `accelerations_mps2` (N, 3). `corridor` and `path_cells` are (M, 6) boxes
    [min_x, min_y, min_z, max_x, max_y, max_z]; `segments` lists each Bézier segment as
    (duration_s, control points (degree + 1, 3)).

    `plan_id` (success only) names this plan for `Client.plan(previous_plan_id=...)` when
    replanning; `reuse` says what a replan reused of that plan's corridor (None when the
    request named no previous plan); `output` is what was computed (success only).
    """

    status: PlanStatus
    message: str
    t_s: np.ndarray
    positions_m: np.ndarray
    velocities_mps: np.ndarray
    accelerations_mps2: np.ndarray
    corridor: np.ndarray
    path_cells: np.ndarray
    segments: list = field(default_factory=list)
    length_m: float = 0.0
    duration_s: float = 0.0
    map_version: int = 0
    stats: dict = field(default_factory=dict)
    plan_id: int | None = None
    reuse: CorridorReuse | None = None
    output: PlanOutput | None = None

    @property
    def succeeded(self) -> bool:
        return self.status == PlanStatus.SUCCESS
