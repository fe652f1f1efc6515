//! The typed `canopy.v1.PlannerService` messages: [`PlanRequest`] (what to plan) and
//! [`PlanReply`] (the answer), with their conversions, Bézier evaluation and JSON.
//!
//! Positions are world-frame metres, boxes `(min_world_m, max_world_m)`. Options the server
//! defaults are `Option`s here; `None` goes on the wire as the API's 0.

use std::fmt;
use std::time::Duration;

use canopy_proto::v1 as pb;
use serde_json::{json, Value};

use super::convert::{
    box_from_proto, box_to_proto, vec3_from_proto, vec3_to_proto, ConvertError, UnknownSpace,
};
use super::error::{ClientError, Result};

/// A box `(min_world_m, max_world_m)`, metres.
pub type BoxM = ([f64; 3], [f64; 3]);

/// Where the robot is and how it moves, world frame.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct KinematicState {
    /// Metres.
    pub position_m: [f64; 3],
    /// Metres per second.
    pub velocity_mps: [f64; 3],
    /// Metres per second squared.
    pub acceleration_mps2: [f64; 3],
}

impl KinematicState {
    /// At rest at `position_m`.
    #[must_use]
    pub fn at_rest(position_m: [f64; 3]) -> Self {
        KinematicState {
            position_m,
            ..KinematicState::default()
        }
    }

    fn to_proto(self) -> pb::KinematicState {
        pb::KinematicState {
            position_m: Some(vec3_to_proto(self.position_m)),
            velocity_mps: Some(vec3_to_proto(self.velocity_mps)),
            acceleration_mps2: Some(vec3_to_proto(self.acceleration_mps2)),
        }
    }
}

/// What the trajectory minimises.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub enum Objective {
    /// The integral of squared jerk. The default.
    #[default]
    MinimumJerk,
    /// The integral of squared snap.
    MinimumSnap,
}

impl Objective {
    /// The wire value.
    #[must_use]
    pub fn to_proto(self) -> pb::Objective {
        match self {
            Objective::MinimumJerk => pb::Objective::MinimumJerk,
            Objective::MinimumSnap => pb::Objective::MinimumSnap,
        }
    }
}

/// What [`MapClient::plan`](super::MapClient::plan) asks for. [`PlanRequest::new`] gives
/// the defaults; values go to the server as given (it rejects non-finite numbers, negative
/// radii, non-positive limits, inverted bounds, naming the field).
#[derive(Debug, Clone, PartialEq)]
pub struct PlanRequest {
    /// The state the trajectory starts in.
    pub start: KinematicState,
    /// The state it must end in.
    pub goal: KinematicState,
    /// Half edge of the robot's axis-aligned cube, metres (0: a point). Default 0.3.
    pub robot_radius_m: f64,
    /// Speed limit, m/s. Default 2.
    pub v_max_mps: f64,
    /// Acceleration limit, m/s². Default 2.
    pub a_max_mps2: f64,
    /// A* cell edge, metres; `None`: the server's (two voxels).
    pub cell_size_m: Option<f64>,
    /// Whether the robot may move through unknown space. Default [`UnknownSpace::Blocked`]
    /// (known free space only).
    pub unknown_space: UnknownSpace,
    /// The region the plan stays in; `None`: the server's (start and goal's box, grown).
    pub bounds_world_m: Option<BoxM>,
    /// Most A* cells expanded; `None`: the server's (500,000).
    pub node_budget: Option<u64>,
    /// Time allowed for the plan (rounded up to whole milliseconds); `None`: no limit.
    pub deadline: Option<Duration>,
    /// Bézier degree, 5 to 7; `None`: the server's (5).
    pub degree: Option<u32>,
    /// Default minimum jerk.
    pub objective: Objective,
    /// Largest corridor box edge, metres; `None`: the server's (6).
    pub max_box_m: Option<f64>,
    /// Time between the returned samples, seconds; `None`: the server's (0.05).
    pub sample_interval_s: Option<f64>,
    /// Replanning: the [`PlanReply::plan_id`] of an earlier plan, whose corridor the server
    /// reuses where it is still free; `None`: plan from scratch.
    pub previous_plan_id: Option<u64>,
    /// What to compute. Default [`PlanOutput::Trajectory`].
    pub output: PlanOutput,
}

/// What a plan computes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub enum PlanOutput {
    /// Path, corridor and the checked trajectory. The default.
    #[default]
    Trajectory,
    /// Path and corridor only (no QP, no check): for clients that fit their own
    /// trajectory.
    Corridor,
}

impl PlanOutput {
    /// The wire value.
    #[must_use]
    pub fn to_proto(self) -> pb::PlanOutput {
        match self {
            PlanOutput::Trajectory => pb::PlanOutput::Trajectory,
            PlanOutput::Corridor => pb::PlanOutput::Corridor,
        }
    }

    /// `TRAJECTORY` or `CORRIDOR`.
    #[must_use]
    pub fn as_str(self) -> &'static str {
        match self {
            PlanOutput::Trajectory => "TRAJECTORY",
            PlanOutput::Corridor => "CORRIDOR",
        }
    }
}

/// What became of the previous plan's corridor ([`PlanRequest::previous_plan_id`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ReuseOutcome {
    /// The server no longer keeps that plan: planned from scratch.
    UnknownPlan,
    /// The start lies in none of its boxes: planned from scratch.
    StartOutside,
    /// The box holding the start is no longer free: planned from scratch.
    Blocked,
    /// Its first boxes were kept and the rest planned from the last of them.
    Partial,
    /// Reused up to the box holding the goal, with no path search.
    Whole,
    /// Boxes were kept but no path went on from them: planned from scratch.
    Abandoned,
}

impl ReuseOutcome {
    /// `UNKNOWN_PLAN`, `START_OUTSIDE`, `BLOCKED`, `PARTIAL`, `WHOLE` or `ABANDONED`.
    #[must_use]
    pub fn as_str(self) -> &'static str {
        match self {
            ReuseOutcome::UnknownPlan => "UNKNOWN_PLAN",
            ReuseOutcome::StartOutside => "START_OUTSIDE",
            ReuseOutcome::Blocked => "BLOCKED",
            ReuseOutcome::Partial => "PARTIAL",
            ReuseOutcome::Whole => "WHOLE",
            ReuseOutcome::Abandoned => "ABANDONED",
        }
    }
}

/// What a plan reused of the previous one's corridor.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CorridorReuse {
    /// What became of it.
    pub outcome: ReuseOutcome,
    /// Its boxes reused (the first ones of the new corridor).
    pub boxes_reused: u32,
    /// Its boxes from the one holding the start on.
    pub boxes_offered: u32,
    /// Box queries spent re-checking them.
    pub queries: u64,
}

impl TryFrom<pb::CorridorReuse> for CorridorReuse {
    type Error = ConvertError;

    /// # Errors
    /// [`ConvertError::UnknownEnum`] for an unspecified or unknown outcome.
    fn try_from(r: pb::CorridorReuse) -> Result<Self, ConvertError> {
        let pb::CorridorReuse {
            outcome,
            boxes_reused,
            boxes_offered,
            queries,
        } = r;
        let outcome = match pb::ReuseOutcome::try_from(outcome) {
            Ok(pb::ReuseOutcome::UnknownPlan) => ReuseOutcome::UnknownPlan,
            Ok(pb::ReuseOutcome::StartOutside) => ReuseOutcome::StartOutside,
            Ok(pb::ReuseOutcome::Blocked) => ReuseOutcome::Blocked,
            Ok(pb::ReuseOutcome::Partial) => ReuseOutcome::Partial,
            Ok(pb::ReuseOutcome::Whole) => ReuseOutcome::Whole,
            Ok(pb::ReuseOutcome::Abandoned) => ReuseOutcome::Abandoned,
            Ok(pb::ReuseOutcome::Unspecified) | Err(_) => {
                return Err(ConvertError::UnknownEnum {
                    field: "reuse.outcome",
                    value: outcome,
                })
            }
        };
        Ok(CorridorReuse {
            outcome,
            boxes_reused,
            boxes_offered,
            queries,
        })
    }
}

impl PlanRequest {
    /// From rest at `start_m` to rest at `goal_m`, with the defaults.
    #[must_use]
    pub fn new(start_m: [f64; 3], goal_m: [f64; 3]) -> Self {
        PlanRequest {
            start: KinematicState::at_rest(start_m),
            goal: KinematicState::at_rest(goal_m),
            robot_radius_m: 0.3,
            v_max_mps: 2.0,
            a_max_mps2: 2.0,
            cell_size_m: None,
            unknown_space: UnknownSpace::Blocked,
            bounds_world_m: None,
            node_budget: None,
            deadline: None,
            degree: None,
            objective: Objective::MinimumJerk,
            max_box_m: None,
            sample_interval_s: None,
            previous_plan_id: None,
            output: PlanOutput::Trajectory,
        }
    }

    /// The request message.
    ///
    /// # Errors
    /// [`ClientError::InvalidArgument`] for a `Some` that the wire cannot carry: 0 (which
    /// means "the server's default" there) for a size, budget, degree or interval, a zero
    /// deadline, or a deadline over `u32::MAX` milliseconds.
    pub fn to_proto(&self) -> Result<pb::PlanRequest> {
        let PlanRequest {
            start,
            goal,
            robot_radius_m,
            v_max_mps,
            a_max_mps2,
            cell_size_m,
            unknown_space,
            bounds_world_m,
            node_budget,
            deadline,
            degree,
            objective,
            max_box_m,
            sample_interval_s,
            previous_plan_id,
            output,
        } = self;
        fn not_zero<T: PartialEq + Default + fmt::Display + Copy>(
            v: Option<T>,
            field: &'static str,
        ) -> Result<T> {
            match v {
                None => Ok(T::default()),
                Some(x) if x == T::default() => Err(ClientError::InvalidArgument {
                    field,
                    reason: format!(
                        "{x} is 0, which the API reads as the server's default; use None for that"
                    ),
                }),
                Some(x) => Ok(x),
            }
        }
        let deadline_ms = match deadline {
            None => 0,
            Some(d) if d.is_zero() => {
                return Err(ClientError::InvalidArgument {
                    field: "deadline",
                    reason: "is zero (use None for no deadline)".into(),
                })
            }
            Some(d) => {
                // Rounded up: a sub-millisecond deadline is still a deadline.
                let ms = d.as_nanos().div_ceil(1_000_000);
                u32::try_from(ms).map_err(|_| ClientError::InvalidArgument {
                    field: "deadline",
                    reason: format!("{ms} ms exceeds the API's limit of {} ms", u32::MAX),
                })?
            }
        };
        Ok(pb::PlanRequest {
            min_map_version: 0,
            start: Some(start.to_proto()),
            goal: Some(goal.to_proto()),
            robot_radius_m: *robot_radius_m,
            v_max_mps: *v_max_mps,
            a_max_mps2: *a_max_mps2,
            cell_size_m: not_zero(*cell_size_m, "cell_size_m")?,
            allow_unknown: unknown_space.to_proto(),
            bounds_world: bounds_world_m.map(|(lo, hi)| box_to_proto(lo, hi)),
            node_budget: not_zero(*node_budget, "node_budget")?,
            deadline_ms,
            degree: not_zero(*degree, "degree")?,
            objective: objective.to_proto().into(),
            max_box_m: not_zero(*max_box_m, "max_box_m")?,
            sample_interval_s: not_zero(*sample_interval_s, "sample_interval_s")?,
            previous_plan_id: *previous_plan_id,
            output: output.to_proto().into(),
        })
    }
}

/// How a plan ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum PlanStatus {
    /// A trajectory that passed the server's final check.
    Success,
    /// The robot's box at the start (or the start's search cell) is occupied or unknown.
    StartBlocked,
    /// The same at the goal.
    GoalBlocked,
    /// No path inside the search bounds.
    NoPath,
    /// The node budget ran out first.
    BudgetExhausted,
    /// The deadline passed first.
    DeadlineExceeded,
    /// No trajectory fits the corridor within the limits.
    TrajectoryInfeasible,
    /// The server's final check rejected the trajectory.
    CheckFailed,
}

impl PlanStatus {
    /// `SUCCESS`, `START_BLOCKED`, `GOAL_BLOCKED`, `NO_PATH`, `BUDGET_EXHAUSTED`,
    /// `DEADLINE_EXCEEDED`, `TRAJECTORY_INFEASIBLE` or `CHECK_FAILED`.
    #[must_use]
    pub fn as_str(self) -> &'static str {
        match self {
            PlanStatus::Success => "SUCCESS",
            PlanStatus::StartBlocked => "START_BLOCKED",
            PlanStatus::GoalBlocked => "GOAL_BLOCKED",
            PlanStatus::NoPath => "NO_PATH",
            PlanStatus::BudgetExhausted => "BUDGET_EXHAUSTED",
            PlanStatus::DeadlineExceeded => "DEADLINE_EXCEEDED",
            PlanStatus::TrajectoryInfeasible => "TRAJECTORY_INFEASIBLE",
            PlanStatus::CheckFailed => "CHECK_FAILED",
        }
    }

    /// The wire value.
    #[must_use]
    pub fn to_proto(self) -> pb::PlanStatus {
        match self {
            PlanStatus::Success => pb::PlanStatus::Success,
            PlanStatus::StartBlocked => pb::PlanStatus::StartBlocked,
            PlanStatus::GoalBlocked => pb::PlanStatus::GoalBlocked,
            PlanStatus::NoPath => pb::PlanStatus::NoPath,
            PlanStatus::BudgetExhausted => pb::PlanStatus::BudgetExhausted,
            PlanStatus::DeadlineExceeded => pb::PlanStatus::DeadlineExceeded,
            PlanStatus::TrajectoryInfeasible => pb::PlanStatus::TrajectoryInfeasible,
            PlanStatus::CheckFailed => pb::PlanStatus::CheckFailed,
        }
    }

    /// From the wire value.
    ///
    /// # Errors
    /// [`ConvertError::UnknownEnum`] for `PLAN_STATUS_UNSPECIFIED` or an unknown value.
    pub fn from_proto(value: i32, field: &'static str) -> Result<Self, ConvertError> {
        match pb::PlanStatus::try_from(value) {
            Ok(pb::PlanStatus::Success) => Ok(PlanStatus::Success),
            Ok(pb::PlanStatus::StartBlocked) => Ok(PlanStatus::StartBlocked),
            Ok(pb::PlanStatus::GoalBlocked) => Ok(PlanStatus::GoalBlocked),
            Ok(pb::PlanStatus::NoPath) => Ok(PlanStatus::NoPath),
            Ok(pb::PlanStatus::BudgetExhausted) => Ok(PlanStatus::BudgetExhausted),
            Ok(pb::PlanStatus::DeadlineExceeded) => Ok(PlanStatus::DeadlineExceeded),
            Ok(pb::PlanStatus::TrajectoryInfeasible) => Ok(PlanStatus::TrajectoryInfeasible),
            Ok(pb::PlanStatus::CheckFailed) => Ok(PlanStatus::CheckFailed),
            Ok(pb::PlanStatus::Unspecified) | Err(_) => {
                Err(ConvertError::UnknownEnum { field, value })
            }
        }
    }
}

impl fmt::Display for PlanStatus {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// One Bézier segment over local time `[0, duration_s]`: `p(t) = Σ_i p_i B_{n,i}(t / T)`.
#[derive(Debug, Clone, PartialEq)]
pub struct BezierSegment {
    /// Seconds.
    pub duration_s: f64,
    /// `degree + 1` control points, world frame, metres.
    pub control_points_m: Vec<[f64; 3]>,
}

impl BezierSegment {
    /// The control points of the `k`-th time derivative (`n!/(n-k)! / T^k · Δ^k p`, in
    /// m/s^k); empty when `k` exceeds the degree.
    #[must_use]
    pub fn derivative_control_points(&self, k: usize) -> Vec<[f64; 3]> {
        let n = self.control_points_m.len();
        if k >= n {
            return Vec::new();
        }
        let mut d = self.control_points_m.clone();
        for order in 0..k {
            // Degree of the curve being differentiated.
            let degree = (n - 1 - order) as f64;
            d = d
                .windows(2)
                .map(|w| std::array::from_fn(|a| degree * (w[1][a] - w[0][a]) / self.duration_s))
                .collect();
        }
        d
    }

    /// The `k`-th time derivative at local time `t_s` (clamped to `[0, duration_s]`):
    /// position for 0, velocity for 1, acceleration for 2. Zero beyond the degree.
    #[must_use]
    pub fn eval(&self, t_s: f64, k: usize) -> [f64; 3] {
        let u = if self.duration_s > 0.0 {
            (t_s / self.duration_s).clamp(0.0, 1.0)
        } else {
            0.0
        };
        de_casteljau(&self.derivative_control_points(k), u)
    }
}

/// The Bézier curve with control points `points` at `u ∈ [0, 1]` (zero for no points).
fn de_casteljau(points: &[[f64; 3]], u: f64) -> [f64; 3] {
    let mut p = points.to_vec();
    while p.len() > 1 {
        p = p
            .windows(2)
            .map(|w| std::array::from_fn(|a| (1.0 - u) * w[0][a] + u * w[1][a]))
            .collect();
    }
    p.first().copied().unwrap_or([0.0; 3])
}

/// The trajectory's state at one time.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrajectorySample {
    /// Seconds from the trajectory's start.
    pub t_s: f64,
    /// Metres.
    pub position_m: [f64; 3],
    /// Metres per second.
    pub velocity_mps: [f64; 3],
    /// Metres per second squared.
    pub acceleration_mps2: [f64; 3],
}

/// Counts and times of one planning call, as the server measured them.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PlanStatistics {
    /// Box (range) queries asked by the A* search.
    pub path_queries: u64,
    /// By the corridor inflation.
    pub corridor_queries: u64,
    /// By the final check.
    pub check_queries: u64,
    /// A* cells expanded.
    pub cells_expanded: u64,
    /// Edge of the A* cells that found the path, metres.
    pub path_cell_m: f64,
    /// QP solves (more than 1 when durations were stretched).
    pub qp_solves: u32,
    /// Factor the initial durations were stretched by (0: no QP was solved).
    pub time_scale: f64,
    /// Wall time of the path search, seconds.
    pub path_time_s: f64,
    /// Of the corridor inflation.
    pub corridor_time_s: f64,
    /// Of the QP.
    pub qp_time_s: f64,
    /// Of the final check.
    pub check_time_s: f64,
    /// Of the whole call.
    pub total_time_s: f64,
    /// Time inside the path search's queries, seconds.
    pub path_query_time_s: f64,
    /// Time inside the corridor's queries, seconds.
    pub corridor_query_time_s: f64,
    /// Mean path query, nanoseconds (0 without queries).
    pub mean_path_query_ns: f64,
    /// Mean corridor query, nanoseconds (0 without queries).
    pub mean_corridor_query_ns: f64,
}

impl From<pb::PlanStatistics> for PlanStatistics {
    fn from(s: pb::PlanStatistics) -> Self {
        let pb::PlanStatistics {
            path_queries,
            corridor_queries,
            check_queries,
            cells_expanded,
            path_cell_m,
            qp_solves,
            time_scale,
            path_time_s,
            corridor_time_s,
            qp_time_s,
            check_time_s,
            total_time_s,
            path_query_time_s,
            corridor_query_time_s,
            mean_path_query_ns,
            mean_corridor_query_ns,
        } = s;
        PlanStatistics {
            path_queries,
            corridor_queries,
            check_queries,
            cells_expanded,
            path_cell_m,
            qp_solves,
            time_scale,
            path_time_s,
            corridor_time_s,
            qp_time_s,
            check_time_s,
            total_time_s,
            path_query_time_s,
            corridor_query_time_s,
            mean_path_query_ns,
            mean_corridor_query_ns,
        }
    }
}

impl PlanStatistics {
    /// All range queries: path, corridor and check.
    #[must_use]
    pub fn range_queries(&self) -> u64 {
        self.path_queries + self.corridor_queries + self.check_queries
    }
}

/// The server's answer to a plan ([`MapClient::plan`](super::MapClient::plan)). A planning
/// failure is an answer too: its [`PlanReply::status`] and message say why; the path,
/// corridor and trajectory are then empty.
#[derive(Debug, Clone, PartialEq)]
pub struct PlanReply {
    /// How it ended.
    pub status: PlanStatus,
    /// What happened, for people.
    pub message: String,
    /// The A* cells, the start's first.
    pub path_cells: Vec<BoxM>,
    /// The free boxes; `corridor[i]` holds `segments[i]` with the robot around it.
    pub corridor: Vec<BoxM>,
    /// The trajectory; segment `i` starts when segment `i - 1` ends.
    pub segments: Vec<BezierSegment>,
    /// Dense samples of the trajectory, both ends included.
    pub samples: Vec<TrajectorySample>,
    /// Length of the sampled trajectory, metres.
    pub length_m: f64,
    /// Seconds.
    pub duration_s: f64,
    /// The map version the plan was made on.
    pub map_version: u64,
    /// Counts and times.
    pub stats: PlanStatistics,
    /// The id to pass as [`PlanRequest::previous_plan_id`] when replanning (success only).
    pub plan_id: Option<u64>,
    /// What was reused of the previous plan; `None` when the request named none, and on a
    /// failure (except [`ReuseOutcome::UnknownPlan`], which is said either way).
    pub reuse: Option<CorridorReuse>,
    /// What was computed (success only): with [`PlanOutput::Corridor`] the segments and
    /// samples are empty.
    pub output: Option<PlanOutput>,
}

fn required_vec3(v: Option<&pb::Vec3>, field: &'static str) -> Result<[f64; 3], ConvertError> {
    v.map(vec3_from_proto)
        .ok_or(ConvertError::Missing { field })
}

impl TryFrom<pb::PlanResponse> for PlanReply {
    type Error = ConvertError;

    /// # Errors
    /// [`ConvertError::UnknownEnum`] for an unknown status; [`ConvertError::Missing`] for a
    /// box corner, control point, sample vector or the statistics absent;
    /// [`ConvertError::Inconsistent`] for a success without segments or with a segment
    /// count unlike the corridor's.
    fn try_from(r: pb::PlanResponse) -> Result<Self, ConvertError> {
        let pb::PlanResponse {
            status,
            message,
            path_cells,
            corridor,
            segments,
            samples,
            length_m,
            duration_s,
            map_version,
            stats,
            plan_id,
            reuse,
            output,
        } = r;
        let status = PlanStatus::from_proto(status, "status")?;
        let output = match pb::PlanOutput::try_from(output) {
            Ok(pb::PlanOutput::Trajectory) => Some(PlanOutput::Trajectory),
            Ok(pb::PlanOutput::Corridor) => Some(PlanOutput::Corridor),
            Ok(pb::PlanOutput::Unspecified) if status != PlanStatus::Success => None,
            Ok(pb::PlanOutput::Unspecified) | Err(_) => {
                return Err(ConvertError::UnknownEnum {
                    field: "output",
                    value: output,
                })
            }
        };
        let boxes = |b: &[pb::Box]| b.iter().map(box_from_proto).collect::<Result<Vec<_>, _>>();
        let segments = segments
            .into_iter()
            .map(|s| {
                let pb::BezierSegment {
                    duration_s,
                    control_points_m,
                } = s;
                Ok(BezierSegment {
                    duration_s,
                    control_points_m: control_points_m.iter().map(vec3_from_proto).collect(),
                })
            })
            .collect::<Result<Vec<_>, ConvertError>>()?;
        let samples = samples
            .iter()
            .map(|s| {
                Ok(TrajectorySample {
                    t_s: s.t_s,
                    position_m: required_vec3(s.position_m.as_ref(), "samples.position_m")?,
                    velocity_mps: required_vec3(s.velocity_mps.as_ref(), "samples.velocity_mps")?,
                    acceleration_mps2: required_vec3(
                        s.acceleration_mps2.as_ref(),
                        "samples.acceleration_mps2",
                    )?,
                })
            })
            .collect::<Result<Vec<_>, ConvertError>>()?;
        let reply = PlanReply {
            status,
            message,
            path_cells: boxes(&path_cells)?,
            corridor: boxes(&corridor)?,
            segments,
            samples,
            length_m,
            duration_s,
            map_version,
            stats: stats
                .ok_or(ConvertError::Missing { field: "stats" })?
                .into(),
            plan_id,
            reuse: reuse.map(CorridorReuse::try_from).transpose()?,
            output,
        };
        if reply.output == Some(PlanOutput::Corridor) {
            if reply.corridor.is_empty() || !reply.segments.is_empty() {
                return Err(ConvertError::Inconsistent {
                    field: "corridor",
                    reason: format!(
                        "a corridor-only plan with {} boxes and {} segments",
                        reply.corridor.len(),
                        reply.segments.len()
                    ),
                });
            }
        } else if reply.status == PlanStatus::Success {
            if reply.segments.is_empty() {
                return Err(ConvertError::Inconsistent {
                    field: "segments",
                    reason: "a successful plan without segments".into(),
                });
            }
            if reply.segments.len() != reply.corridor.len() {
                return Err(ConvertError::Inconsistent {
                    field: "corridor",
                    reason: format!(
                        "{} boxes for {} segments",
                        reply.corridor.len(),
                        reply.segments.len()
                    ),
                });
            }
        }
        Ok(reply)
    }
}

fn box_json(b: &BoxM) -> Value {
    json!({ "min_m": b.0, "max_m": b.1 })
}

impl PlanReply {
    /// Whether the plan succeeded.
    #[must_use]
    pub fn is_success(&self) -> bool {
        self.status == PlanStatus::Success
    }

    /// The trajectory at time `t_s` from its start (clamped to the trajectory): the `k`-th
    /// derivative of the segment holding `t_s`, as [`BezierSegment::eval`]; `None` without
    /// segments.
    #[must_use]
    pub fn eval(&self, t_s: f64, k: usize) -> Option<[f64; 3]> {
        let mut t0 = 0.0;
        for (i, s) in self.segments.iter().enumerate() {
            if t_s <= t0 + s.duration_s || i + 1 == self.segments.len() {
                return Some(s.eval(t_s - t0, k));
            }
            t0 += s.duration_s;
        }
        None
    }

    /// The whole reply as JSON: the fields by their API names, vectors as `[x, y, z]`,
    /// boxes as `{"min_m": .., "max_m": ..}`, the status by its short name (`"SUCCESS"`);
    /// non-finite numbers become `null`.
    #[must_use]
    pub fn to_json(&self) -> Value {
        let PlanStatistics {
            path_queries,
            corridor_queries,
            check_queries,
            cells_expanded,
            path_cell_m,
            qp_solves,
            time_scale,
            path_time_s,
            corridor_time_s,
            qp_time_s,
            check_time_s,
            total_time_s,
            path_query_time_s,
            corridor_query_time_s,
            mean_path_query_ns,
            mean_corridor_query_ns,
        } = self.stats;
        json!({
            "status": self.status.as_str(),
            "message": self.message,
            "map_version": self.map_version,
            "plan_id": self.plan_id,
            "output": self.output.map(PlanOutput::as_str),
            "reuse": self.reuse.map(|u| json!({
                "outcome": u.outcome.as_str(),
                "boxes_reused": u.boxes_reused,
                "boxes_offered": u.boxes_offered,
                "queries": u.queries,
            })),
            "length_m": self.length_m,
            "duration_s": self.duration_s,
            "path_cells": self.path_cells.iter().map(box_json).collect::<Vec<_>>(),
            "corridor": self.corridor.iter().map(box_json).collect::<Vec<_>>(),
            "segments": self.segments.iter().map(|s| json!({
                "duration_s": s.duration_s,
                "control_points_m": s.control_points_m,
            })).collect::<Vec<_>>(),
            "samples": self.samples.iter().map(|s| json!({
                "t_s": s.t_s,
                "position_m": s.position_m,
                "velocity_mps": s.velocity_mps,
                "acceleration_mps2": s.acceleration_mps2,
            })).collect::<Vec<_>>(),
            "stats": {
                "path_queries": path_queries,
                "corridor_queries": corridor_queries,
                "check_queries": check_queries,
                "cells_expanded": cells_expanded,
                "path_cell_m": path_cell_m,
                "qp_solves": qp_solves,
                "time_scale": time_scale,
                "path_time_s": path_time_s,
                "corridor_time_s": corridor_time_s,
                "qp_time_s": qp_time_s,
                "check_time_s": check_time_s,
                "total_time_s": total_time_s,
                "path_query_time_s": path_query_time_s,
                "corridor_query_time_s": corridor_query_time_s,
                "mean_path_query_ns": mean_path_query_ns,
                "mean_corridor_query_ns": mean_corridor_query_ns,
            },
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: [f64; 3], b: [f64; 3], tol: f64) -> bool {
        (0..3).all(|i| (a[i] - b[i]).abs() <= tol)
    }

    #[test]
    fn bezier_eval_matches_the_polynomial_and_its_derivatives() {
        // x(t) = t^3 on [0, 2] as a cubic Bézier: control points 0, 0, 0, 8 in x.
        let s = BezierSegment {
            duration_s: 2.0,
            control_points_m: vec![
                [0.0, 1.0, 0.0],
                [0.0, 1.0, 0.0],
                [0.0, 1.0, 0.0],
                [8.0, 1.0, 0.0],
            ],
        };
        for t in [0.0, 0.3, 1.0, 1.7, 2.0] {
            assert!(
                close(s.eval(t, 0), [t * t * t, 1.0, 0.0], 1e-12),
                "x at {t}"
            );
            assert!(
                close(s.eval(t, 1), [3.0 * t * t, 0.0, 0.0], 1e-12),
                "v at {t}"
            );
            assert!(close(s.eval(t, 2), [6.0 * t, 0.0, 0.0], 1e-12), "a at {t}");
            assert!(close(s.eval(t, 3), [6.0, 0.0, 0.0], 1e-12), "j at {t}");
        }
        assert_eq!(s.eval(1.0, 4), [0.0; 3]);
        assert_eq!(s.eval(-1.0, 0), s.eval(0.0, 0), "clamped");
        let reply = PlanReply {
            status: PlanStatus::Success,
            message: String::new(),
            path_cells: vec![],
            corridor: vec![([0.0; 3], [1.0; 3]); 2],
            segments: vec![s.clone(), s],
            samples: vec![],
            length_m: 0.0,
            duration_s: 4.0,
            map_version: 0,
            stats: PlanStatistics::default(),
            plan_id: None,
            reuse: None,
            output: Some(PlanOutput::Trajectory),
        };
        assert!(close(
            reply.eval(3.0, 0).unwrap_or_default(),
            [1.0, 1.0, 0.0],
            1e-12
        ));
        assert!(close(
            reply.eval(9.0, 0).unwrap_or_default(),
            [8.0, 1.0, 0.0],
            1e-12
        ));
    }

    #[test]
    fn request_defaults_go_as_zero_and_zero_somes_are_refused() {
        let mut r = PlanRequest::new([0.0; 3], [1.0, 2.0, 3.0]);
        let m = r.to_proto().expect("valid");
        assert_eq!(
            (m.cell_size_m, m.node_budget, m.degree, m.deadline_ms),
            (0.0, 0, 0, 0)
        );
        assert_eq!(m.objective, pb::Objective::MinimumJerk as i32);
        assert_eq!(m.goal.and_then(|g| g.position_m).map(|p| p.z), Some(3.0));
        r.deadline = Some(Duration::from_micros(1500));
        assert_eq!(r.to_proto().map(|m| m.deadline_ms).ok(), Some(2));
        r.degree = Some(0);
        assert!(matches!(
            r.to_proto(),
            Err(ClientError::InvalidArgument {
                field: "degree",
                ..
            })
        ));
        r.degree = Some(9);
        assert_eq!(
            r.to_proto().map(|m| m.degree).ok(),
            Some(9),
            "sent as given"
        );
        r.deadline = Some(Duration::ZERO);
        assert!(r.to_proto().is_err());
    }

    #[test]
    fn replies_convert_and_bad_ones_are_refused() {
        let v = |x: f64| Some(vec3_to_proto([x, 0.0, 0.0]));
        let ok = pb::PlanResponse {
            status: pb::PlanStatus::Success.into(),
            message: "ok".into(),
            path_cells: vec![box_to_proto([0.0; 3], [1.0; 3])],
            corridor: vec![box_to_proto([0.0; 3], [2.0; 3])],
            segments: vec![pb::BezierSegment {
                duration_s: 1.0,
                control_points_m: vec![vec3_to_proto([0.0; 3]), vec3_to_proto([1.0; 3])],
            }],
            samples: vec![pb::TrajectorySample {
                t_s: 0.0,
                position_m: v(0.0),
                velocity_mps: v(1.0),
                acceleration_mps2: v(0.0),
            }],
            length_m: 1.7,
            duration_s: 1.0,
            map_version: 7,
            stats: Some(pb::PlanStatistics {
                path_queries: 3,
                ..Default::default()
            }),
            plan_id: Some(4),
            reuse: Some(pb::CorridorReuse {
                outcome: pb::ReuseOutcome::Partial.into(),
                boxes_reused: 2,
                boxes_offered: 5,
                queries: 3,
            }),
            output: pb::PlanOutput::Trajectory.into(),
        };
        let reply = PlanReply::try_from(ok.clone()).expect("valid");
        assert!(reply.is_success());
        assert_eq!(reply.corridor, vec![([0.0; 3], [2.0; 3])]);
        assert_eq!(reply.samples[0].velocity_mps, [1.0, 0.0, 0.0]);
        let j = reply.to_json();
        assert_eq!(j["status"], "SUCCESS");
        assert_eq!(j["map_version"], 7);
        assert_eq!(j["corridor"][0]["max_m"], json!([2.0, 2.0, 2.0]));
        assert_eq!(
            j["segments"][0]["control_points_m"][1],
            json!([1.0, 1.0, 1.0])
        );
        assert_eq!(j["stats"]["path_queries"], 3);
        assert_eq!(
            (j["plan_id"].as_u64(), j["output"].as_str()),
            (Some(4), Some("TRAJECTORY"))
        );
        assert_eq!(j["reuse"]["outcome"], "PARTIAL");
        assert_eq!(reply.reuse.map(|u| u.boxes_reused), Some(2));

        // A corridor-only plan has boxes and no segments; one with segments is refused.
        let mut corridor = ok.clone();
        corridor.output = pb::PlanOutput::Corridor.into();
        corridor.segments.clear();
        corridor.samples.clear();
        let reply = PlanReply::try_from(corridor.clone()).expect("valid");
        assert_eq!(reply.output, Some(PlanOutput::Corridor));
        let mut bad = corridor.clone();
        bad.segments = ok.segments.clone();
        assert!(PlanReply::try_from(bad).is_err());
        let mut bad = ok.clone();
        bad.output = 0;
        assert!(
            PlanReply::try_from(bad).is_err(),
            "a success says what it computed"
        );
        let mut bad = ok.clone();
        if let Some(r) = bad.reuse.as_mut() {
            r.outcome = 0;
        }
        assert!(PlanReply::try_from(bad).is_err());

        let mut bad = ok.clone();
        bad.corridor.push(box_to_proto([0.0; 3], [1.0; 3]));
        assert!(matches!(
            PlanReply::try_from(bad),
            Err(ConvertError::Inconsistent {
                field: "corridor",
                ..
            })
        ));
        let mut bad = ok.clone();
        bad.status = 0;
        assert!(PlanReply::try_from(bad).is_err());
        let mut bad = ok.clone();
        bad.stats = None;
        assert!(PlanReply::try_from(bad).is_err());
        // A failure carries no trajectory.
        let failed = pb::PlanResponse {
            status: pb::PlanStatus::NoPath.into(),
            message: "no path".into(),
            stats: Some(pb::PlanStatistics::default()),
            ..Default::default()
        };
        let reply = PlanReply::try_from(failed).expect("valid");
        assert_eq!(reply.status, PlanStatus::NoPath);
        assert_eq!(reply.to_json()["status"], "NO_PATH");
    }
}
