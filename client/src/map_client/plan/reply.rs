//! [`PlanReply`]: a plan's status, corridor, Bézier segments, samples and statistics, read
//! from the proto (every field checked) and written as JSON.

use std::fmt;

use canopy_proto::v1 as pb;
use serde_json::{json, Value};

use super::{BoxM, CorridorReuse, PlanOutput};
use crate::map_client::convert::{box_from_proto, vec3_from_proto, ConvertError};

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

/// The server's answer to a plan ([`MapClient::plan`](crate::MapClient::plan)). A planning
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
    /// The id to pass as [`PlanRequest::previous_plan_id`](super::PlanRequest::previous_plan_id)
    /// when replanning (success only).
    pub plan_id: Option<u64>,
    /// What was reused of the previous plan; `None` when the request named none, and on a
    /// failure (except
    /// [`ReuseOutcome::UnknownPlan`](super::ReuseOutcome::UnknownPlan), which is said
    /// either way).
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
