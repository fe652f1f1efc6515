"""Canopy's Python client: a numpy-first API over Canopy's gRPC occupancy-map service.

    import canopy
    client = canopy.Client("127.0.0.1:50051")
    client.wait_until_serving(timeout_s=10)
    ack = client.ingest(points_n_by_3, origin=(0, 0, 1))
    states = client.query_boxes(boxes_n_by_6)          # uint8 array of canopy.Occupancy
    plan = client.plan((0, 0, 1), (5, 0, 1))           # plan.positions_m: (N, 3)

`canopy.bags` (extra `bags`) reads PointCloud2 clouds and their tf poses from ROS 2 bags.
`canopy.MapMirror` keeps a local copy of a box of the map, fed by `SubscribeChanges`.
The generated gRPC code is `canopy.v1`.
"""

from .client import (
    DEFAULT_ADDRESS,
    DEFAULT_SENSOR_ID,
    DEFAULT_WINDOW,
    IMPORT_CHUNK_BYTES,
    MAP_SERVICE,
    MAX_MESSAGE_BYTES,
    Client,
    Frame,
    pack_points,
    read_token,
)
from .errors import (
    Aborted,
    AlreadyExists,
    ArgumentError,
    BadResponse,
    CanopyError,
    Cancelled,
    DataLoss,
    DeadlineExceeded,
    FailedPrecondition,
    Internal,
    InvalidArgument,
    NotFound,
    NotServing,
    OutOfRange,
    PermissionDenied,
    ResourceExhausted,
    RpcError,
    Unauthenticated,
    Unavailable,
    Unimplemented,
    Unknown,
)
from .mirror import MapMirror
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
)

__version__ = "0.1.0"
