from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class Occupancy(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    OCCUPANCY_UNSPECIFIED: _ClassVar[Occupancy]
    OCCUPANCY_FREE: _ClassVar[Occupancy]
    OCCUPANCY_OCCUPIED: _ClassVar[Occupancy]
    OCCUPANCY_UNKNOWN: _ClassVar[Occupancy]

class MapFormat(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    MAP_FORMAT_UNSPECIFIED: _ClassVar[MapFormat]
    MAP_FORMAT_BT: _ClassVar[MapFormat]
    MAP_FORMAT_OT: _ClassVar[MapFormat]
    MAP_FORMAT_NATIVE: _ClassVar[MapFormat]

class ClearMode(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    CLEAR_MODE_UNSPECIFIED: _ClassVar[ClearMode]
    CLEAR_MODE_FREE: _ClassVar[ClearMode]
    CLEAR_MODE_UNKNOWN: _ClassVar[ClearMode]
OCCUPANCY_UNSPECIFIED: Occupancy
OCCUPANCY_FREE: Occupancy
OCCUPANCY_OCCUPIED: Occupancy
OCCUPANCY_UNKNOWN: Occupancy
MAP_FORMAT_UNSPECIFIED: MapFormat
MAP_FORMAT_BT: MapFormat
MAP_FORMAT_OT: MapFormat
MAP_FORMAT_NATIVE: MapFormat
CLEAR_MODE_UNSPECIFIED: ClearMode
CLEAR_MODE_FREE: ClearMode
CLEAR_MODE_UNKNOWN: ClearMode

class Vec3(_message.Message):
    __slots__ = ("x", "y", "z")
    X_FIELD_NUMBER: _ClassVar[int]
    Y_FIELD_NUMBER: _ClassVar[int]
    Z_FIELD_NUMBER: _ClassVar[int]
    x: float
    y: float
    z: float
    def __init__(self, x: _Optional[float] = ..., y: _Optional[float] = ..., z: _Optional[float] = ...) -> None: ...

class Quaternion(_message.Message):
    __slots__ = ("w", "x", "y", "z")
    W_FIELD_NUMBER: _ClassVar[int]
    X_FIELD_NUMBER: _ClassVar[int]
    Y_FIELD_NUMBER: _ClassVar[int]
    Z_FIELD_NUMBER: _ClassVar[int]
    w: float
    x: float
    y: float
    z: float
    def __init__(self, w: _Optional[float] = ..., x: _Optional[float] = ..., y: _Optional[float] = ..., z: _Optional[float] = ...) -> None: ...

class Pose(_message.Message):
    __slots__ = ("translation_m", "rotation")
    TRANSLATION_M_FIELD_NUMBER: _ClassVar[int]
    ROTATION_FIELD_NUMBER: _ClassVar[int]
    translation_m: Vec3
    rotation: Quaternion
    def __init__(self, translation_m: _Optional[_Union[Vec3, _Mapping]] = ..., rotation: _Optional[_Union[Quaternion, _Mapping]] = ...) -> None: ...

class Box(_message.Message):
    __slots__ = ("min_m", "max_m")
    MIN_M_FIELD_NUMBER: _ClassVar[int]
    MAX_M_FIELD_NUMBER: _ClassVar[int]
    min_m: Vec3
    max_m: Vec3
    def __init__(self, min_m: _Optional[_Union[Vec3, _Mapping]] = ..., max_m: _Optional[_Union[Vec3, _Mapping]] = ...) -> None: ...

class Frame(_message.Message):
    __slots__ = ("sensor_id", "sequence", "timestamp_s", "sensor_to_world", "origin_world_m", "points_xyz_f32", "max_range_m", "idempotency_key")
    SENSOR_ID_FIELD_NUMBER: _ClassVar[int]
    SEQUENCE_FIELD_NUMBER: _ClassVar[int]
    TIMESTAMP_S_FIELD_NUMBER: _ClassVar[int]
    SENSOR_TO_WORLD_FIELD_NUMBER: _ClassVar[int]
    ORIGIN_WORLD_M_FIELD_NUMBER: _ClassVar[int]
    POINTS_XYZ_F32_FIELD_NUMBER: _ClassVar[int]
    MAX_RANGE_M_FIELD_NUMBER: _ClassVar[int]
    IDEMPOTENCY_KEY_FIELD_NUMBER: _ClassVar[int]
    sensor_id: str
    sequence: int
    timestamp_s: float
    sensor_to_world: Pose
    origin_world_m: Vec3
    points_xyz_f32: bytes
    max_range_m: float
    idempotency_key: IdempotencyKey
    def __init__(self, sensor_id: _Optional[str] = ..., sequence: _Optional[int] = ..., timestamp_s: _Optional[float] = ..., sensor_to_world: _Optional[_Union[Pose, _Mapping]] = ..., origin_world_m: _Optional[_Union[Vec3, _Mapping]] = ..., points_xyz_f32: _Optional[bytes] = ..., max_range_m: _Optional[float] = ..., idempotency_key: _Optional[_Union[IdempotencyKey, _Mapping]] = ...) -> None: ...

class IdempotencyKey(_message.Message):
    __slots__ = ("session_id", "sequence")
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    SEQUENCE_FIELD_NUMBER: _ClassVar[int]
    session_id: bytes
    sequence: int
    def __init__(self, session_id: _Optional[bytes] = ..., sequence: _Optional[int] = ...) -> None: ...

class FrameAck(_message.Message):
    __slots__ = ("sensor_id", "sequence", "points_used", "points_skipped", "apply_time_s", "map_version", "duplicate")
    SENSOR_ID_FIELD_NUMBER: _ClassVar[int]
    SEQUENCE_FIELD_NUMBER: _ClassVar[int]
    POINTS_USED_FIELD_NUMBER: _ClassVar[int]
    POINTS_SKIPPED_FIELD_NUMBER: _ClassVar[int]
    APPLY_TIME_S_FIELD_NUMBER: _ClassVar[int]
    MAP_VERSION_FIELD_NUMBER: _ClassVar[int]
    DUPLICATE_FIELD_NUMBER: _ClassVar[int]
    sensor_id: str
    sequence: int
    points_used: int
    points_skipped: int
    apply_time_s: float
    map_version: int
    duplicate: bool
    def __init__(self, sensor_id: _Optional[str] = ..., sequence: _Optional[int] = ..., points_used: _Optional[int] = ..., points_skipped: _Optional[int] = ..., apply_time_s: _Optional[float] = ..., map_version: _Optional[int] = ..., duplicate: _Optional[bool] = ...) -> None: ...

class QueryBoxesRequest(_message.Message):
    __slots__ = ("boxes", "min_map_version")
    BOXES_FIELD_NUMBER: _ClassVar[int]
    MIN_MAP_VERSION_FIELD_NUMBER: _ClassVar[int]
    boxes: _containers.RepeatedCompositeFieldContainer[Box]
    min_map_version: int
    def __init__(self, boxes: _Optional[_Iterable[_Union[Box, _Mapping]]] = ..., min_map_version: _Optional[int] = ...) -> None: ...

class QueryBoxesResponse(_message.Message):
    __slots__ = ("states", "map_version")
    STATES_FIELD_NUMBER: _ClassVar[int]
    MAP_VERSION_FIELD_NUMBER: _ClassVar[int]
    states: _containers.RepeatedScalarFieldContainer[Occupancy]
    map_version: int
    def __init__(self, states: _Optional[_Iterable[_Union[Occupancy, str]]] = ..., map_version: _Optional[int] = ...) -> None: ...

class QueryPointsRequest(_message.Message):
    __slots__ = ("points_world_m", "min_map_version")
    POINTS_WORLD_M_FIELD_NUMBER: _ClassVar[int]
    MIN_MAP_VERSION_FIELD_NUMBER: _ClassVar[int]
    points_world_m: _containers.RepeatedCompositeFieldContainer[Vec3]
    min_map_version: int
    def __init__(self, points_world_m: _Optional[_Iterable[_Union[Vec3, _Mapping]]] = ..., min_map_version: _Optional[int] = ...) -> None: ...

class PointState(_message.Message):
    __slots__ = ("state", "logodds")
    STATE_FIELD_NUMBER: _ClassVar[int]
    LOGODDS_FIELD_NUMBER: _ClassVar[int]
    state: Occupancy
    logodds: float
    def __init__(self, state: _Optional[_Union[Occupancy, str]] = ..., logodds: _Optional[float] = ...) -> None: ...

class QueryPointsResponse(_message.Message):
    __slots__ = ("points", "map_version")
    POINTS_FIELD_NUMBER: _ClassVar[int]
    MAP_VERSION_FIELD_NUMBER: _ClassVar[int]
    points: _containers.RepeatedCompositeFieldContainer[PointState]
    map_version: int
    def __init__(self, points: _Optional[_Iterable[_Union[PointState, _Mapping]]] = ..., map_version: _Optional[int] = ...) -> None: ...

class Ray(_message.Message):
    __slots__ = ("origin_world_m", "direction_world", "max_range_m", "ignore_unknown")
    ORIGIN_WORLD_M_FIELD_NUMBER: _ClassVar[int]
    DIRECTION_WORLD_FIELD_NUMBER: _ClassVar[int]
    MAX_RANGE_M_FIELD_NUMBER: _ClassVar[int]
    IGNORE_UNKNOWN_FIELD_NUMBER: _ClassVar[int]
    origin_world_m: Vec3
    direction_world: Vec3
    max_range_m: float
    ignore_unknown: bool
    def __init__(self, origin_world_m: _Optional[_Union[Vec3, _Mapping]] = ..., direction_world: _Optional[_Union[Vec3, _Mapping]] = ..., max_range_m: _Optional[float] = ..., ignore_unknown: _Optional[bool] = ...) -> None: ...

class RayResult(_message.Message):
    __slots__ = ("kind", "voxel_centre_world_m", "distance_m")
    class Kind(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
        __slots__ = ()
        KIND_UNSPECIFIED: _ClassVar[RayResult.Kind]
        KIND_CLEAR: _ClassVar[RayResult.Kind]
        KIND_OCCUPIED: _ClassVar[RayResult.Kind]
        KIND_UNKNOWN: _ClassVar[RayResult.Kind]
    KIND_UNSPECIFIED: RayResult.Kind
    KIND_CLEAR: RayResult.Kind
    KIND_OCCUPIED: RayResult.Kind
    KIND_UNKNOWN: RayResult.Kind
    KIND_FIELD_NUMBER: _ClassVar[int]
    VOXEL_CENTRE_WORLD_M_FIELD_NUMBER: _ClassVar[int]
    DISTANCE_M_FIELD_NUMBER: _ClassVar[int]
    kind: RayResult.Kind
    voxel_centre_world_m: Vec3
    distance_m: float
    def __init__(self, kind: _Optional[_Union[RayResult.Kind, str]] = ..., voxel_centre_world_m: _Optional[_Union[Vec3, _Mapping]] = ..., distance_m: _Optional[float] = ...) -> None: ...

class CastRaysRequest(_message.Message):
    __slots__ = ("rays", "min_map_version")
    RAYS_FIELD_NUMBER: _ClassVar[int]
    MIN_MAP_VERSION_FIELD_NUMBER: _ClassVar[int]
    rays: _containers.RepeatedCompositeFieldContainer[Ray]
    min_map_version: int
    def __init__(self, rays: _Optional[_Iterable[_Union[Ray, _Mapping]]] = ..., min_map_version: _Optional[int] = ...) -> None: ...

class CastRaysResponse(_message.Message):
    __slots__ = ("results", "map_version")
    RESULTS_FIELD_NUMBER: _ClassVar[int]
    MAP_VERSION_FIELD_NUMBER: _ClassVar[int]
    results: _containers.RepeatedCompositeFieldContainer[RayResult]
    map_version: int
    def __init__(self, results: _Optional[_Iterable[_Union[RayResult, _Mapping]]] = ..., map_version: _Optional[int] = ...) -> None: ...

class GetMapInfoRequest(_message.Message):
    __slots__ = ("min_map_version", "exact_statistics")
    MIN_MAP_VERSION_FIELD_NUMBER: _ClassVar[int]
    EXACT_STATISTICS_FIELD_NUMBER: _ClassVar[int]
    min_map_version: int
    exact_statistics: bool
    def __init__(self, min_map_version: _Optional[int] = ..., exact_statistics: _Optional[bool] = ...) -> None: ...

class MapInfo(_message.Message):
    __slots__ = ("resolution_m", "tree_depth", "bounds_world", "nodes", "leaves", "occupied_leaves", "memory_bytes", "frames_ingested", "map_version", "replication", "statistics_map_version")
    RESOLUTION_M_FIELD_NUMBER: _ClassVar[int]
    TREE_DEPTH_FIELD_NUMBER: _ClassVar[int]
    BOUNDS_WORLD_FIELD_NUMBER: _ClassVar[int]
    NODES_FIELD_NUMBER: _ClassVar[int]
    LEAVES_FIELD_NUMBER: _ClassVar[int]
    OCCUPIED_LEAVES_FIELD_NUMBER: _ClassVar[int]
    MEMORY_BYTES_FIELD_NUMBER: _ClassVar[int]
    FRAMES_INGESTED_FIELD_NUMBER: _ClassVar[int]
    MAP_VERSION_FIELD_NUMBER: _ClassVar[int]
    REPLICATION_FIELD_NUMBER: _ClassVar[int]
    STATISTICS_MAP_VERSION_FIELD_NUMBER: _ClassVar[int]
    resolution_m: float
    tree_depth: int
    bounds_world: Box
    nodes: int
    leaves: int
    occupied_leaves: int
    memory_bytes: int
    frames_ingested: int
    map_version: int
    replication: Replication
    statistics_map_version: int
    def __init__(self, resolution_m: _Optional[float] = ..., tree_depth: _Optional[int] = ..., bounds_world: _Optional[_Union[Box, _Mapping]] = ..., nodes: _Optional[int] = ..., leaves: _Optional[int] = ..., occupied_leaves: _Optional[int] = ..., memory_bytes: _Optional[int] = ..., frames_ingested: _Optional[int] = ..., map_version: _Optional[int] = ..., replication: _Optional[_Union[Replication, _Mapping]] = ..., statistics_map_version: _Optional[int] = ...) -> None: ...

class Replication(_message.Message):
    __slots__ = ("map", "stream", "log_last_sequence", "lag", "snapshot_lease")
    MAP_FIELD_NUMBER: _ClassVar[int]
    STREAM_FIELD_NUMBER: _ClassVar[int]
    LOG_LAST_SEQUENCE_FIELD_NUMBER: _ClassVar[int]
    LAG_FIELD_NUMBER: _ClassVar[int]
    SNAPSHOT_LEASE_FIELD_NUMBER: _ClassVar[int]
    map: str
    stream: str
    log_last_sequence: int
    lag: int
    snapshot_lease: bool
    def __init__(self, map: _Optional[str] = ..., stream: _Optional[str] = ..., log_last_sequence: _Optional[int] = ..., lag: _Optional[int] = ..., snapshot_lease: _Optional[bool] = ...) -> None: ...

class StreamLeavesRequest(_message.Message):
    __slots__ = ("box", "include_free", "include_occupied", "max_depth", "batch_size", "min_map_version")
    BOX_FIELD_NUMBER: _ClassVar[int]
    INCLUDE_FREE_FIELD_NUMBER: _ClassVar[int]
    INCLUDE_OCCUPIED_FIELD_NUMBER: _ClassVar[int]
    MAX_DEPTH_FIELD_NUMBER: _ClassVar[int]
    BATCH_SIZE_FIELD_NUMBER: _ClassVar[int]
    MIN_MAP_VERSION_FIELD_NUMBER: _ClassVar[int]
    box: Box
    include_free: bool
    include_occupied: bool
    max_depth: int
    batch_size: int
    min_map_version: int
    def __init__(self, box: _Optional[_Union[Box, _Mapping]] = ..., include_free: _Optional[bool] = ..., include_occupied: _Optional[bool] = ..., max_depth: _Optional[int] = ..., batch_size: _Optional[int] = ..., min_map_version: _Optional[int] = ...) -> None: ...

class Leaf(_message.Message):
    __slots__ = ("min_world_m", "size_m", "depth", "logodds", "occupied")
    MIN_WORLD_M_FIELD_NUMBER: _ClassVar[int]
    SIZE_M_FIELD_NUMBER: _ClassVar[int]
    DEPTH_FIELD_NUMBER: _ClassVar[int]
    LOGODDS_FIELD_NUMBER: _ClassVar[int]
    OCCUPIED_FIELD_NUMBER: _ClassVar[int]
    min_world_m: Vec3
    size_m: float
    depth: int
    logodds: float
    occupied: bool
    def __init__(self, min_world_m: _Optional[_Union[Vec3, _Mapping]] = ..., size_m: _Optional[float] = ..., depth: _Optional[int] = ..., logodds: _Optional[float] = ..., occupied: _Optional[bool] = ...) -> None: ...

class LeafBatch(_message.Message):
    __slots__ = ("leaves", "map_version")
    LEAVES_FIELD_NUMBER: _ClassVar[int]
    MAP_VERSION_FIELD_NUMBER: _ClassVar[int]
    leaves: _containers.RepeatedCompositeFieldContainer[Leaf]
    map_version: int
    def __init__(self, leaves: _Optional[_Iterable[_Union[Leaf, _Mapping]]] = ..., map_version: _Optional[int] = ...) -> None: ...

class ExportMapRequest(_message.Message):
    __slots__ = ("format", "window_centre_m", "min_map_version")
    FORMAT_FIELD_NUMBER: _ClassVar[int]
    WINDOW_CENTRE_M_FIELD_NUMBER: _ClassVar[int]
    MIN_MAP_VERSION_FIELD_NUMBER: _ClassVar[int]
    format: MapFormat
    window_centre_m: Vec3
    min_map_version: int
    def __init__(self, format: _Optional[_Union[MapFormat, str]] = ..., window_centre_m: _Optional[_Union[Vec3, _Mapping]] = ..., min_map_version: _Optional[int] = ...) -> None: ...

class VoxelOffset(_message.Message):
    __slots__ = ("x", "y", "z")
    X_FIELD_NUMBER: _ClassVar[int]
    Y_FIELD_NUMBER: _ClassVar[int]
    Z_FIELD_NUMBER: _ClassVar[int]
    x: int
    y: int
    z: int
    def __init__(self, x: _Optional[int] = ..., y: _Optional[int] = ..., z: _Optional[int] = ...) -> None: ...

class ExportWindow(_message.Message):
    __slots__ = ("shift_voxels", "shift_m", "left_out_voxels")
    SHIFT_VOXELS_FIELD_NUMBER: _ClassVar[int]
    SHIFT_M_FIELD_NUMBER: _ClassVar[int]
    LEFT_OUT_VOXELS_FIELD_NUMBER: _ClassVar[int]
    shift_voxels: VoxelOffset
    shift_m: Vec3
    left_out_voxels: int
    def __init__(self, shift_voxels: _Optional[_Union[VoxelOffset, _Mapping]] = ..., shift_m: _Optional[_Union[Vec3, _Mapping]] = ..., left_out_voxels: _Optional[int] = ...) -> None: ...

class FileChunk(_message.Message):
    __slots__ = ("format", "data", "window")
    FORMAT_FIELD_NUMBER: _ClassVar[int]
    DATA_FIELD_NUMBER: _ClassVar[int]
    WINDOW_FIELD_NUMBER: _ClassVar[int]
    format: MapFormat
    data: bytes
    window: ExportWindow
    def __init__(self, format: _Optional[_Union[MapFormat, str]] = ..., data: _Optional[bytes] = ..., window: _Optional[_Union[ExportWindow, _Mapping]] = ...) -> None: ...

class ResetMapRequest(_message.Message):
    __slots__ = ("resolution_m",)
    RESOLUTION_M_FIELD_NUMBER: _ClassVar[int]
    resolution_m: float
    def __init__(self, resolution_m: _Optional[float] = ...) -> None: ...

class ClearBoxRequest(_message.Message):
    __slots__ = ("box", "mode")
    BOX_FIELD_NUMBER: _ClassVar[int]
    MODE_FIELD_NUMBER: _ClassVar[int]
    box: Box
    mode: ClearMode
    def __init__(self, box: _Optional[_Union[Box, _Mapping]] = ..., mode: _Optional[_Union[ClearMode, str]] = ...) -> None: ...

class ClearBoxResponse(_message.Message):
    __slots__ = ("map_version", "voxels")
    MAP_VERSION_FIELD_NUMBER: _ClassVar[int]
    VOXELS_FIELD_NUMBER: _ClassVar[int]
    map_version: int
    voxels: int
    def __init__(self, map_version: _Optional[int] = ..., voxels: _Optional[int] = ...) -> None: ...

class ProjectMapRequest(_message.Message):
    __slots__ = ("min_z_m", "max_z_m", "min_map_version")
    MIN_Z_M_FIELD_NUMBER: _ClassVar[int]
    MAX_Z_M_FIELD_NUMBER: _ClassVar[int]
    MIN_MAP_VERSION_FIELD_NUMBER: _ClassVar[int]
    min_z_m: float
    max_z_m: float
    min_map_version: int
    def __init__(self, min_z_m: _Optional[float] = ..., max_z_m: _Optional[float] = ..., min_map_version: _Optional[int] = ...) -> None: ...

class ProjectMapResponse(_message.Message):
    __slots__ = ("width", "height", "resolution_m", "origin_x_m", "origin_y_m", "cells", "map_version")
    WIDTH_FIELD_NUMBER: _ClassVar[int]
    HEIGHT_FIELD_NUMBER: _ClassVar[int]
    RESOLUTION_M_FIELD_NUMBER: _ClassVar[int]
    ORIGIN_X_M_FIELD_NUMBER: _ClassVar[int]
    ORIGIN_Y_M_FIELD_NUMBER: _ClassVar[int]
    CELLS_FIELD_NUMBER: _ClassVar[int]
    MAP_VERSION_FIELD_NUMBER: _ClassVar[int]
    width: int
    height: int
    resolution_m: float
    origin_x_m: float
    origin_y_m: float
    cells: bytes
    map_version: int
    def __init__(self, width: _Optional[int] = ..., height: _Optional[int] = ..., resolution_m: _Optional[float] = ..., origin_x_m: _Optional[float] = ..., origin_y_m: _Optional[float] = ..., cells: _Optional[bytes] = ..., map_version: _Optional[int] = ...) -> None: ...

class FullState(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class SubscribeChangesRequest(_message.Message):
    __slots__ = ("box", "full_state", "after_version", "max_bricks_per_message")
    BOX_FIELD_NUMBER: _ClassVar[int]
    FULL_STATE_FIELD_NUMBER: _ClassVar[int]
    AFTER_VERSION_FIELD_NUMBER: _ClassVar[int]
    MAX_BRICKS_PER_MESSAGE_FIELD_NUMBER: _ClassVar[int]
    box: Box
    full_state: FullState
    after_version: int
    max_bricks_per_message: int
    def __init__(self, box: _Optional[_Union[Box, _Mapping]] = ..., full_state: _Optional[_Union[FullState, _Mapping]] = ..., after_version: _Optional[int] = ..., max_bricks_per_message: _Optional[int] = ...) -> None: ...

class BrickCoord(_message.Message):
    __slots__ = ("x", "y", "z")
    X_FIELD_NUMBER: _ClassVar[int]
    Y_FIELD_NUMBER: _ClassVar[int]
    Z_FIELD_NUMBER: _ClassVar[int]
    x: int
    y: int
    z: int
    def __init__(self, x: _Optional[int] = ..., y: _Optional[int] = ..., z: _Optional[int] = ...) -> None: ...

class BrickVoxels(_message.Message):
    __slots__ = ("known_mask", "logodds_f32")
    KNOWN_MASK_FIELD_NUMBER: _ClassVar[int]
    LOGODDS_F32_FIELD_NUMBER: _ClassVar[int]
    known_mask: bytes
    logodds_f32: bytes
    def __init__(self, known_mask: _Optional[bytes] = ..., logodds_f32: _Optional[bytes] = ...) -> None: ...

class VoxelBrick(_message.Message):
    __slots__ = ("coord", "uniform_logodds", "voxels")
    COORD_FIELD_NUMBER: _ClassVar[int]
    UNIFORM_LOGODDS_FIELD_NUMBER: _ClassVar[int]
    VOXELS_FIELD_NUMBER: _ClassVar[int]
    coord: BrickCoord
    uniform_logodds: float
    voxels: BrickVoxels
    def __init__(self, coord: _Optional[_Union[BrickCoord, _Mapping]] = ..., uniform_logodds: _Optional[float] = ..., voxels: _Optional[_Union[BrickVoxels, _Mapping]] = ...) -> None: ...

class UniformBlock(_message.Message):
    __slots__ = ("min", "max", "logodds")
    MIN_FIELD_NUMBER: _ClassVar[int]
    MAX_FIELD_NUMBER: _ClassVar[int]
    LOGODDS_FIELD_NUMBER: _ClassVar[int]
    min: BrickCoord
    max: BrickCoord
    logodds: float
    def __init__(self, min: _Optional[_Union[BrickCoord, _Mapping]] = ..., max: _Optional[_Union[BrickCoord, _Mapping]] = ..., logodds: _Optional[float] = ...) -> None: ...

class FullStateStart(_message.Message):
    __slots__ = ("resolution_m", "tree_depth", "hit_logodds", "miss_logodds", "clamp_min_logodds", "clamp_max_logodds", "occupancy_threshold_logodds", "min_brick", "max_brick")
    RESOLUTION_M_FIELD_NUMBER: _ClassVar[int]
    TREE_DEPTH_FIELD_NUMBER: _ClassVar[int]
    HIT_LOGODDS_FIELD_NUMBER: _ClassVar[int]
    MISS_LOGODDS_FIELD_NUMBER: _ClassVar[int]
    CLAMP_MIN_LOGODDS_FIELD_NUMBER: _ClassVar[int]
    CLAMP_MAX_LOGODDS_FIELD_NUMBER: _ClassVar[int]
    OCCUPANCY_THRESHOLD_LOGODDS_FIELD_NUMBER: _ClassVar[int]
    MIN_BRICK_FIELD_NUMBER: _ClassVar[int]
    MAX_BRICK_FIELD_NUMBER: _ClassVar[int]
    resolution_m: float
    tree_depth: int
    hit_logodds: float
    miss_logodds: float
    clamp_min_logodds: float
    clamp_max_logodds: float
    occupancy_threshold_logodds: float
    min_brick: BrickCoord
    max_brick: BrickCoord
    def __init__(self, resolution_m: _Optional[float] = ..., tree_depth: _Optional[int] = ..., hit_logodds: _Optional[float] = ..., miss_logodds: _Optional[float] = ..., clamp_min_logodds: _Optional[float] = ..., clamp_max_logodds: _Optional[float] = ..., occupancy_threshold_logodds: _Optional[float] = ..., min_brick: _Optional[_Union[BrickCoord, _Mapping]] = ..., max_brick: _Optional[_Union[BrickCoord, _Mapping]] = ...) -> None: ...

class MapChange(_message.Message):
    __slots__ = ("map_version", "full_state", "bricks", "blocks", "more")
    MAP_VERSION_FIELD_NUMBER: _ClassVar[int]
    FULL_STATE_FIELD_NUMBER: _ClassVar[int]
    BRICKS_FIELD_NUMBER: _ClassVar[int]
    BLOCKS_FIELD_NUMBER: _ClassVar[int]
    MORE_FIELD_NUMBER: _ClassVar[int]
    map_version: int
    full_state: FullStateStart
    bricks: _containers.RepeatedCompositeFieldContainer[VoxelBrick]
    blocks: _containers.RepeatedCompositeFieldContainer[UniformBlock]
    more: bool
    def __init__(self, map_version: _Optional[int] = ..., full_state: _Optional[_Union[FullStateStart, _Mapping]] = ..., bricks: _Optional[_Iterable[_Union[VoxelBrick, _Mapping]]] = ..., blocks: _Optional[_Iterable[_Union[UniformBlock, _Mapping]]] = ..., more: _Optional[bool] = ...) -> None: ...
