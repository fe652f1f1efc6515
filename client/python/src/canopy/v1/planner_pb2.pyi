from canopy.v1 import map_pb2 as _map_pb2
from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class Objective(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    OBJECTIVE_UNSPECIFIED: _ClassVar[Objective]
    OBJECTIVE_MINIMUM_JERK: _ClassVar[Objective]
    OBJECTIVE_MINIMUM_SNAP: _ClassVar[Objective]

class PlanOutput(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    PLAN_OUTPUT_UNSPECIFIED: _ClassVar[PlanOutput]
    PLAN_OUTPUT_TRAJECTORY: _ClassVar[PlanOutput]
    PLAN_OUTPUT_CORRIDOR: _ClassVar[PlanOutput]

class ReuseOutcome(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    REUSE_OUTCOME_UNSPECIFIED: _ClassVar[ReuseOutcome]
    REUSE_OUTCOME_UNKNOWN_PLAN: _ClassVar[ReuseOutcome]
    REUSE_OUTCOME_START_OUTSIDE: _ClassVar[ReuseOutcome]
    REUSE_OUTCOME_BLOCKED: _ClassVar[ReuseOutcome]
    REUSE_OUTCOME_PARTIAL: _ClassVar[ReuseOutcome]
    REUSE_OUTCOME_WHOLE: _ClassVar[ReuseOutcome]
    REUSE_OUTCOME_ABANDONED: _ClassVar[ReuseOutcome]

class PlanStatus(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    PLAN_STATUS_UNSPECIFIED: _ClassVar[PlanStatus]
    PLAN_STATUS_SUCCESS: _ClassVar[PlanStatus]
    PLAN_STATUS_START_BLOCKED: _ClassVar[PlanStatus]
    PLAN_STATUS_GOAL_BLOCKED: _ClassVar[PlanStatus]
    PLAN_STATUS_NO_PATH: _ClassVar[PlanStatus]
    PLAN_STATUS_BUDGET_EXHAUSTED: _ClassVar[PlanStatus]
    PLAN_STATUS_DEADLINE_EXCEEDED: _ClassVar[PlanStatus]
    PLAN_STATUS_TRAJECTORY_INFEASIBLE: _ClassVar[PlanStatus]
    PLAN_STATUS_CHECK_FAILED: _ClassVar[PlanStatus]
OBJECTIVE_UNSPECIFIED: Objective
OBJECTIVE_MINIMUM_JERK: Objective
OBJECTIVE_MINIMUM_SNAP: Objective
PLAN_OUTPUT_UNSPECIFIED: PlanOutput
PLAN_OUTPUT_TRAJECTORY: PlanOutput
PLAN_OUTPUT_CORRIDOR: PlanOutput
REUSE_OUTCOME_UNSPECIFIED: ReuseOutcome
REUSE_OUTCOME_UNKNOWN_PLAN: ReuseOutcome
REUSE_OUTCOME_START_OUTSIDE: ReuseOutcome
REUSE_OUTCOME_BLOCKED: ReuseOutcome
REUSE_OUTCOME_PARTIAL: ReuseOutcome
REUSE_OUTCOME_WHOLE: ReuseOutcome
REUSE_OUTCOME_ABANDONED: ReuseOutcome
PLAN_STATUS_UNSPECIFIED: PlanStatus
PLAN_STATUS_SUCCESS: PlanStatus
PLAN_STATUS_START_BLOCKED: PlanStatus
PLAN_STATUS_GOAL_BLOCKED: PlanStatus
PLAN_STATUS_NO_PATH: PlanStatus
PLAN_STATUS_BUDGET_EXHAUSTED: PlanStatus
PLAN_STATUS_DEADLINE_EXCEEDED: PlanStatus
PLAN_STATUS_TRAJECTORY_INFEASIBLE: PlanStatus
PLAN_STATUS_CHECK_FAILED: PlanStatus

class KinematicState(_message.Message):
    __slots__ = ("position_m", "velocity_mps", "acceleration_mps2")
    POSITION_M_FIELD_NUMBER: _ClassVar[int]
    VELOCITY_MPS_FIELD_NUMBER: _ClassVar[int]
    ACCELERATION_MPS2_FIELD_NUMBER: _ClassVar[int]
    position_m: _map_pb2.Vec3
    velocity_mps: _map_pb2.Vec3
    acceleration_mps2: _map_pb2.Vec3
    def __init__(self, position_m: _Optional[_Union[_map_pb2.Vec3, _Mapping]] = ..., velocity_mps: _Optional[_Union[_map_pb2.Vec3, _Mapping]] = ..., acceleration_mps2: _Optional[_Union[_map_pb2.Vec3, _Mapping]] = ...) -> None: ...

class PlanRequest(_message.Message):
    __slots__ = ("start", "goal", "robot_radius_m", "v_max_mps", "a_max_mps2", "cell_size_m", "allow_unknown", "bounds_world", "node_budget", "deadline_ms", "degree", "objective", "max_box_m", "sample_interval_s", "min_map_version", "previous_plan_id", "output")
    START_FIELD_NUMBER: _ClassVar[int]
    GOAL_FIELD_NUMBER: _ClassVar[int]
    ROBOT_RADIUS_M_FIELD_NUMBER: _ClassVar[int]
    V_MAX_MPS_FIELD_NUMBER: _ClassVar[int]
    A_MAX_MPS2_FIELD_NUMBER: _ClassVar[int]
    CELL_SIZE_M_FIELD_NUMBER: _ClassVar[int]
    ALLOW_UNKNOWN_FIELD_NUMBER: _ClassVar[int]
    BOUNDS_WORLD_FIELD_NUMBER: _ClassVar[int]
    NODE_BUDGET_FIELD_NUMBER: _ClassVar[int]
    DEADLINE_MS_FIELD_NUMBER: _ClassVar[int]
    DEGREE_FIELD_NUMBER: _ClassVar[int]
    OBJECTIVE_FIELD_NUMBER: _ClassVar[int]
    MAX_BOX_M_FIELD_NUMBER: _ClassVar[int]
    SAMPLE_INTERVAL_S_FIELD_NUMBER: _ClassVar[int]
    MIN_MAP_VERSION_FIELD_NUMBER: _ClassVar[int]
    PREVIOUS_PLAN_ID_FIELD_NUMBER: _ClassVar[int]
    OUTPUT_FIELD_NUMBER: _ClassVar[int]
    start: KinematicState
    goal: KinematicState
    robot_radius_m: float
    v_max_mps: float
    a_max_mps2: float
    cell_size_m: float
    allow_unknown: bool
    bounds_world: _map_pb2.Box
    node_budget: int
    deadline_ms: int
    degree: int
    objective: Objective
    max_box_m: float
    sample_interval_s: float
    min_map_version: int
    previous_plan_id: int
    output: PlanOutput
    def __init__(self, start: _Optional[_Union[KinematicState, _Mapping]] = ..., goal: _Optional[_Union[KinematicState, _Mapping]] = ..., robot_radius_m: _Optional[float] = ..., v_max_mps: _Optional[float] = ..., a_max_mps2: _Optional[float] = ..., cell_size_m: _Optional[float] = ..., allow_unknown: _Optional[bool] = ..., bounds_world: _Optional[_Union[_map_pb2.Box, _Mapping]] = ..., node_budget: _Optional[int] = ..., deadline_ms: _Optional[int] = ..., degree: _Optional[int] = ..., objective: _Optional[_Union[Objective, str]] = ..., max_box_m: _Optional[float] = ..., sample_interval_s: _Optional[float] = ..., min_map_version: _Optional[int] = ..., previous_plan_id: _Optional[int] = ..., output: _Optional[_Union[PlanOutput, str]] = ...) -> None: ...

class CorridorReuse(_message.Message):
    __slots__ = ("outcome", "boxes_reused", "boxes_offered", "queries")
    OUTCOME_FIELD_NUMBER: _ClassVar[int]
    BOXES_REUSED_FIELD_NUMBER: _ClassVar[int]
    BOXES_OFFERED_FIELD_NUMBER: _ClassVar[int]
    QUERIES_FIELD_NUMBER: _ClassVar[int]
    outcome: ReuseOutcome
    boxes_reused: int
    boxes_offered: int
    queries: int
    def __init__(self, outcome: _Optional[_Union[ReuseOutcome, str]] = ..., boxes_reused: _Optional[int] = ..., boxes_offered: _Optional[int] = ..., queries: _Optional[int] = ...) -> None: ...

class BezierSegment(_message.Message):
    __slots__ = ("duration_s", "control_points_m")
    DURATION_S_FIELD_NUMBER: _ClassVar[int]
    CONTROL_POINTS_M_FIELD_NUMBER: _ClassVar[int]
    duration_s: float
    control_points_m: _containers.RepeatedCompositeFieldContainer[_map_pb2.Vec3]
    def __init__(self, duration_s: _Optional[float] = ..., control_points_m: _Optional[_Iterable[_Union[_map_pb2.Vec3, _Mapping]]] = ...) -> None: ...

class TrajectorySample(_message.Message):
    __slots__ = ("t_s", "position_m", "velocity_mps", "acceleration_mps2")
    T_S_FIELD_NUMBER: _ClassVar[int]
    POSITION_M_FIELD_NUMBER: _ClassVar[int]
    VELOCITY_MPS_FIELD_NUMBER: _ClassVar[int]
    ACCELERATION_MPS2_FIELD_NUMBER: _ClassVar[int]
    t_s: float
    position_m: _map_pb2.Vec3
    velocity_mps: _map_pb2.Vec3
    acceleration_mps2: _map_pb2.Vec3
    def __init__(self, t_s: _Optional[float] = ..., position_m: _Optional[_Union[_map_pb2.Vec3, _Mapping]] = ..., velocity_mps: _Optional[_Union[_map_pb2.Vec3, _Mapping]] = ..., acceleration_mps2: _Optional[_Union[_map_pb2.Vec3, _Mapping]] = ...) -> None: ...

class PlanStatistics(_message.Message):
    __slots__ = ("path_queries", "corridor_queries", "check_queries", "cells_expanded", "qp_solves", "time_scale", "path_time_s", "corridor_time_s", "qp_time_s", "check_time_s", "total_time_s", "path_query_time_s", "corridor_query_time_s", "mean_path_query_ns", "mean_corridor_query_ns", "path_cell_m")
    PATH_QUERIES_FIELD_NUMBER: _ClassVar[int]
    CORRIDOR_QUERIES_FIELD_NUMBER: _ClassVar[int]
    CHECK_QUERIES_FIELD_NUMBER: _ClassVar[int]
    CELLS_EXPANDED_FIELD_NUMBER: _ClassVar[int]
    QP_SOLVES_FIELD_NUMBER: _ClassVar[int]
    TIME_SCALE_FIELD_NUMBER: _ClassVar[int]
    PATH_TIME_S_FIELD_NUMBER: _ClassVar[int]
    CORRIDOR_TIME_S_FIELD_NUMBER: _ClassVar[int]
    QP_TIME_S_FIELD_NUMBER: _ClassVar[int]
    CHECK_TIME_S_FIELD_NUMBER: _ClassVar[int]
    TOTAL_TIME_S_FIELD_NUMBER: _ClassVar[int]
    PATH_QUERY_TIME_S_FIELD_NUMBER: _ClassVar[int]
    CORRIDOR_QUERY_TIME_S_FIELD_NUMBER: _ClassVar[int]
    MEAN_PATH_QUERY_NS_FIELD_NUMBER: _ClassVar[int]
    MEAN_CORRIDOR_QUERY_NS_FIELD_NUMBER: _ClassVar[int]
    PATH_CELL_M_FIELD_NUMBER: _ClassVar[int]
    path_queries: int
    corridor_queries: int
    check_queries: int
    cells_expanded: int
    qp_solves: int
    time_scale: float
    path_time_s: float
    corridor_time_s: float
    qp_time_s: float
    check_time_s: float
    total_time_s: float
    path_query_time_s: float
    corridor_query_time_s: float
    mean_path_query_ns: float
    mean_corridor_query_ns: float
    path_cell_m: float
    def __init__(self, path_queries: _Optional[int] = ..., corridor_queries: _Optional[int] = ..., check_queries: _Optional[int] = ..., cells_expanded: _Optional[int] = ..., qp_solves: _Optional[int] = ..., time_scale: _Optional[float] = ..., path_time_s: _Optional[float] = ..., corridor_time_s: _Optional[float] = ..., qp_time_s: _Optional[float] = ..., check_time_s: _Optional[float] = ..., total_time_s: _Optional[float] = ..., path_query_time_s: _Optional[float] = ..., corridor_query_time_s: _Optional[float] = ..., mean_path_query_ns: _Optional[float] = ..., mean_corridor_query_ns: _Optional[float] = ..., path_cell_m: _Optional[float] = ...) -> None: ...

class PlanResponse(_message.Message):
    __slots__ = ("status", "message", "path_cells", "corridor", "segments", "samples", "length_m", "duration_s", "map_version", "stats", "plan_id", "reuse", "output")
    STATUS_FIELD_NUMBER: _ClassVar[int]
    MESSAGE_FIELD_NUMBER: _ClassVar[int]
    PATH_CELLS_FIELD_NUMBER: _ClassVar[int]
    CORRIDOR_FIELD_NUMBER: _ClassVar[int]
    SEGMENTS_FIELD_NUMBER: _ClassVar[int]
    SAMPLES_FIELD_NUMBER: _ClassVar[int]
    LENGTH_M_FIELD_NUMBER: _ClassVar[int]
    DURATION_S_FIELD_NUMBER: _ClassVar[int]
    MAP_VERSION_FIELD_NUMBER: _ClassVar[int]
    STATS_FIELD_NUMBER: _ClassVar[int]
    PLAN_ID_FIELD_NUMBER: _ClassVar[int]
    REUSE_FIELD_NUMBER: _ClassVar[int]
    OUTPUT_FIELD_NUMBER: _ClassVar[int]
    status: PlanStatus
    message: str
    path_cells: _containers.RepeatedCompositeFieldContainer[_map_pb2.Box]
    corridor: _containers.RepeatedCompositeFieldContainer[_map_pb2.Box]
    segments: _containers.RepeatedCompositeFieldContainer[BezierSegment]
    samples: _containers.RepeatedCompositeFieldContainer[TrajectorySample]
    length_m: float
    duration_s: float
    map_version: int
    stats: PlanStatistics
    plan_id: int
    reuse: CorridorReuse
    output: PlanOutput
    def __init__(self, status: _Optional[_Union[PlanStatus, str]] = ..., message: _Optional[str] = ..., path_cells: _Optional[_Iterable[_Union[_map_pb2.Box, _Mapping]]] = ..., corridor: _Optional[_Iterable[_Union[_map_pb2.Box, _Mapping]]] = ..., segments: _Optional[_Iterable[_Union[BezierSegment, _Mapping]]] = ..., samples: _Optional[_Iterable[_Union[TrajectorySample, _Mapping]]] = ..., length_m: _Optional[float] = ..., duration_s: _Optional[float] = ..., map_version: _Optional[int] = ..., stats: _Optional[_Union[PlanStatistics, _Mapping]] = ..., plan_id: _Optional[int] = ..., reuse: _Optional[_Union[CorridorReuse, _Mapping]] = ..., output: _Optional[_Union[PlanOutput, str]] = ...) -> None: ...
