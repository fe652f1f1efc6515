//! The typed `canopy.v1.PlannerService` messages: [`PlanRequest`] (what to plan, here) and
//! [`PlanReply`] (the answer, in `reply`), with their conversions, Bézier evaluation and JSON.
//!
//! Positions are world-frame metres, boxes `(min_world_m, max_world_m)`. Options the server
//! defaults are `Option`s here; `None` goes on the wire as the API's 0.

use std::fmt;
use std::time::Duration;

use canopy_proto::v1 as pb;

use super::convert::{box_to_proto, vec3_to_proto, ConvertError, UnknownSpace};
use super::error::{ClientError, Result};

mod reply;

pub use reply::{BezierSegment, PlanReply, PlanStatistics, PlanStatus, TrajectorySample};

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

#[cfg(test)]
mod tests;
