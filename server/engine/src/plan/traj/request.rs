//! What [`fit`](super::fit) takes, reports and fails with, and the check of its request.

use std::time::Instant;

use super::norm;
use crate::plan::{Aabb, Objective, State};

/// The largest accepted [`TrajectoryRequest::max_attempts`] (`1.3^64 ≈ 2e7`).
pub const MAX_ATTEMPTS_LIMIT: u32 = 64;
/// How far (m) the start and goal may lie outside their boxes.
pub(super) const ENDPOINT_TOL_M: f64 = 1e-8;

/// What [`fit`](super::fit) fits: a corridor, boundary states, limits and options.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrajectoryRequest<'a> {
    /// Boxes the trajectory must stay in, in order (already shrunk by the robot radius by the
    /// caller); consecutive boxes overlap. The start position is in `boxes[0]`, the goal in
    /// the last one (each within `1e-8` m).
    pub boxes: &'a [Aabb],
    /// The state at `t = 0` (world frame).
    pub start: State,
    /// The state at the end (world frame).
    pub goal: State,
    /// Limit on the Euclidean norm of velocity, m/s; positive and finite.
    pub v_max_mps: f64,
    /// Limit on the Euclidean norm of acceleration, m/s²; positive and finite.
    pub a_max_mps2: f64,
    /// Bézier degree per segment, 5..=7.
    pub degree: usize,
    /// What the QP minimises.
    pub objective: Objective,
    /// How many times durations are stretched (x[`STRETCH_FACTOR`](super::STRETCH_FACTOR))
    /// and the QP re-solved before giving up: at most `1 + max_attempts` attempts in all. At
    /// most [`MAX_ATTEMPTS_LIMIT`].
    pub max_attempts: u32,
    /// When to give up with [`TrajectoryError::DeadlineExceeded`]; checked before every QP
    /// solve and passed to the solver as its time limit.
    pub deadline: Option<Instant>,
}

/// How a [`fit`](super::fit) went.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct TrajectoryStats {
    /// Single-axis QP solves run (three per complete attempt, more when an attempt is
    /// re-solved with iterative refinement).
    pub qp_solves: u32,
    /// Attempts made, the successful one included.
    pub attempts: u32,
    /// The factor the allocated durations were multiplied by: `1.3^(attempts - 1)`.
    pub time_scale: f64,
    /// Whether a short extra first segment (in a copy of `boxes[0]`) was inserted.
    pub added_start_segment: bool,
    /// Whether a short extra last segment (in a copy of the last box) was inserted.
    pub added_goal_segment: bool,
    /// The objective of the returned trajectory, `Σ_axes ∫ |d^k p/dt^k|² dt` (k = 3 for
    /// jerk, m²/s⁵; 4 for snap, m²/s⁷), without the regulariser.
    pub cost: f64,
}

/// Why [`fit`](super::fit) returned no trajectory.
#[non_exhaustive]
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TrajectoryError {
    /// A field of the request is out of its domain.
    #[error("invalid trajectory request: {field}: {reason}")]
    InvalidRequest {
        /// The offending field, e.g. `"start.velocity_mps"`.
        field: &'static str,
        /// What is wrong with it.
        reason: String,
    },
    /// Every attempt's QP was infeasible (or the solver did not converge), the durations
    /// stretched between attempts.
    #[error("no feasible trajectory in the corridor after {attempts} attempts")]
    Infeasible {
        /// Attempts made.
        attempts: u32,
    },
    /// The last attempt's QP solution failed verification (numerical trouble).
    #[error("trajectory failed verification after {attempts} attempts: {reason}")]
    Unverified {
        /// Attempts made.
        attempts: u32,
        /// The first check that failed on the last attempt.
        reason: String,
    },
    /// The request's deadline passed.
    #[error("trajectory deadline exceeded")]
    DeadlineExceeded,
    /// The QP solver rejected the problem's setup (a bug here, not an input error).
    #[error("QP solver setup failed: {reason}")]
    Solver {
        /// The solver's message.
        reason: String,
    },
}

fn invalid(field: &'static str, reason: impl Into<String>) -> TrajectoryError {
    TrajectoryError::InvalidRequest {
        field,
        reason: reason.into(),
    }
}

fn check_vector(v: [f64; 3], field: &'static str) -> Result<(), TrajectoryError> {
    if v.iter().all(|x| x.is_finite()) {
        Ok(())
    } else {
        Err(invalid(field, format!("not finite: {v:?}")))
    }
}

fn check_state(
    s: &State,
    fields: [&'static str; 3],
    v_max: f64,
    a_max: f64,
) -> Result<(), TrajectoryError> {
    check_vector(s.position_m, fields[0])?;
    check_vector(s.velocity_mps, fields[1])?;
    check_vector(s.acceleration_mps2, fields[2])?;
    let v = norm(s.velocity_mps);
    if v > v_max {
        return Err(invalid(
            fields[1],
            format!("speed {v} m/s exceeds v_max_mps = {v_max}"),
        ));
    }
    let a = norm(s.acceleration_mps2);
    if a > a_max {
        return Err(invalid(
            fields[2],
            format!("acceleration norm {a} m/s² exceeds a_max_mps2 = {a_max}"),
        ));
    }
    Ok(())
}

/// Checks every field of `req`; the error names the first bad one.
pub(super) fn validate(req: &TrajectoryRequest<'_>) -> Result<(), TrajectoryError> {
    let (Some(first), Some(last)) = (req.boxes.first(), req.boxes.last()) else {
        return Err(invalid("boxes", "empty"));
    };
    for (i, b) in req.boxes.iter().enumerate() {
        if !b.is_valid() {
            return Err(invalid(
                "boxes",
                format!("boxes[{i}] is not finite with min <= max: {b:?}"),
            ));
        }
    }
    for (i, w) in req.boxes.windows(2).enumerate() {
        if w[0].intersection(&w[1]).is_none() {
            return Err(invalid(
                "boxes",
                format!("boxes[{i}] and boxes[{}] do not overlap", i + 1),
            ));
        }
    }
    if !(5..=7).contains(&req.degree) {
        return Err(invalid(
            "degree",
            format!("must be 5..=7, got {}", req.degree),
        ));
    }
    if !(req.v_max_mps.is_finite() && req.v_max_mps > 0.0) {
        return Err(invalid(
            "v_max_mps",
            format!("must be positive and finite, got {}", req.v_max_mps),
        ));
    }
    if !(req.a_max_mps2.is_finite() && req.a_max_mps2 > 0.0) {
        return Err(invalid(
            "a_max_mps2",
            format!("must be positive and finite, got {}", req.a_max_mps2),
        ));
    }
    if req.max_attempts > MAX_ATTEMPTS_LIMIT {
        return Err(invalid(
            "max_attempts",
            format!(
                "must be at most {MAX_ATTEMPTS_LIMIT}, got {}",
                req.max_attempts
            ),
        ));
    }
    check_state(
        &req.start,
        [
            "start.position_m",
            "start.velocity_mps",
            "start.acceleration_mps2",
        ],
        req.v_max_mps,
        req.a_max_mps2,
    )?;
    check_state(
        &req.goal,
        [
            "goal.position_m",
            "goal.velocity_mps",
            "goal.acceleration_mps2",
        ],
        req.v_max_mps,
        req.a_max_mps2,
    )?;
    if !first.contains_point(req.start.position_m, ENDPOINT_TOL_M) {
        return Err(invalid(
            "start.position_m",
            format!("{:?} is outside boxes[0] = {first:?}", req.start.position_m),
        ));
    }
    if !last.contains_point(req.goal.position_m, ENDPOINT_TOL_M) {
        return Err(invalid(
            "goal.position_m",
            format!("{:?} is outside the last box {last:?}", req.goal.position_m),
        ));
    }
    Ok(())
}
