//! Fitting one piecewise-Bézier trajectory through a corridor of boxes: the planner's third
//! phase (see [the planner's design](super)).
//!
//! # Formulation
//! * One Bézier segment of degree `n` (5..=7) per box; the QP variables are the control
//!   points. Every control point of segment `i` lies in `boxes[i]`, so by the convex-hull
//!   property the whole continuous segment does.
//! * Position, velocity and acceleration are continuous at joints, and the start and goal
//!   states (position, velocity, acceleration) are met: all linear equalities.
//! * **Limits.** The request bounds the Euclidean norms `|v| <= v_max`, `|a| <= a_max`, which
//!   is not linear. Each segment instead bounds every axis component of its velocity
//!   (acceleration) control points by a box inscribed in the ball of radius `L = v_max`
//!   (`a_max`): the derivative is a Bézier curve inside the convex hull of its control
//!   points, hence inside the box, hence inside the ball, for the whole continuous curve.
//!   The box is the cube `L/√3` on each axis, except for the first (last) segment, whose
//!   box is stretched just enough to contain the start (goal) velocity or acceleration `w`:
//!   half-edges `β_a = sqrt(w_a² + (L² − |w|²)/3)`, which keeps `Σ β_a² = L²` (corners on
//!   the sphere). Without this a valid start such as `v = (0.9 v_max, 0, 0)` would be
//!   infeasible.
//! * The axes are decoupled (box bounds, per-axis limits, per-axis objective), so each attempt
//!   solves three small QPs with the same matrices and different right-hand sides (one
//!   clarabel solver, `b` updated between axes). Where the equalities make two control
//!   points equal (a joint), only one carries the inequality rows, with both bounds.
//! * **Objective.** `Σ_i T_i^(1-2k) cᵀ H c`
//!   ([`derivative_energy_hessian`](super::bezier::derivative_energy_hessian)), `k = 3`
//!   (jerk) or `k = 4` (snap), scaled by a constant for conditioning (the minimiser is
//!   unchanged). For snap, C² joints leave the third derivative free to jump, so the
//!   objective is flat along some directions; a regulariser of `1e-6` times the (equally
//!   normalised) jerk energy makes the minimiser unique. Minimum jerk needs none.
//! * **Times.** A trapezoidal speed profile with a margin inside the per-axis-safe speed
//!   and acceleration: `0.9 v_max/√3` and `0.5 a_max/√3` (`times.rs`: `SPEED_MARGIN`,
//!   `ACCEL_MARGIN`), starting at `min(|v0|, 0.9 v_max/√3)` and ending at the same for
//!   the goal speed, runs along the polyline start → centre of `boxes[0] ∩ boxes[1]` → … →
//!   goal; segment `i`'s duration is the time its piece of the polyline takes, at least
//!   [`MIN_SEGMENT_S`].
//! * **Repair.** When a QP is infeasible or its solution fails verification, all durations
//!   are multiplied by [`STRETCH_FACTOR`] and the QP solved again, up to `max_attempts`
//!   times. The solver stops at a duality gap of `1e-6` (absolute and relative; its
//!   feasibility tolerances keep their defaults). Each attempt first solves without clarabel's iterative refinement (about half
//!   its time) and re-solves with it before stretching when the solver stalls or the
//!   solution fails verification.
//! * **Start (goal) segment.** A Bézier start fixes its second and third control points:
//!   `p0 + v0 T/n` and `p0 + 2 v0 T/n + a0 T²/(n(n-1))`. When either leaves `boxes[0]` for the
//!   allocated `T0` (the start velocity points at a near wall), a short extra first segment
//!   in a copy of `boxes[0]` is inserted, with the longest duration (≤ `T0`, by bisection)
//!   that keeps both points within 60 % of the way from `p0` to the walls (at least
//!   [`MIN_EXTRA_SEGMENT_S`]); the short segment can brake while the original one follows the
//!   corridor. The extra duration does not grow with the stretch. The goal is treated
//!   symmetrically (an extra last segment in a copy of the last box). A single box whose
//!   start and goal velocities (or accelerations) cannot share one inscribed box also gets a
//!   start segment.
//! * **Epsilon shrink.** The QP's boxes are shrunk by `1e-6` m (at most a quarter of the
//!   box's or its overlaps' width, and never past the start or goal point), so solver
//!   round-off cannot put a returned control point outside its box. Nothing is clamped after
//!   solving: every solution is verified (control points in their boxes within `1e-7` m,
//!   derivative control points within the Euclidean limits, which bounds the continuous
//!   curve, continuity and boundary states within `1e-6`: metres for position, and
//!   `1e-6 * (1 + limit)` for velocity and acceleration);
//!   a failed verification counts as a failed attempt (and grows the shrink tenfold when a
//!   box was the problem).

mod layout;
mod objective;
mod qp;
mod request;
mod times;
mod verify;

#[cfg(test)]
mod tests;

pub use layout::MIN_EXTRA_SEGMENT_S;
pub use request::{TrajectoryError, TrajectoryRequest, TrajectoryStats, MAX_ATTEMPTS_LIMIT};
pub use times::MIN_SEGMENT_S;

use super::types::Trajectory;
use layout::{Layout, QP_SHRINK_M};
use objective::{cost, order};
use qp::{Qp, Solve};
use request::validate;
use times::allocate_durations;
use verify::{verify, Failure};

/// Factor by which all segment durations grow after a failed attempt.
pub const STRETCH_FACTOR: f64 = 1.3;

/// Fits a trajectory through `req.boxes` from `req.start` to `req.goal` (see the module docs
/// for the formulation), returning it with statistics.
///
/// The returned trajectory has one segment per box (plus an inserted start and/or goal
/// segment, see [`TrajectoryStats`]); every control point lies in its box within `1e-7` m,
/// velocity and acceleration norms stay within the limits (to a relative `1e-6`) on the
/// whole continuous curve, and it is continuous to acceleration.
///
/// # Errors
/// [`TrajectoryError::InvalidRequest`] naming the field for a malformed request;
/// [`TrajectoryError::Infeasible`] / [`TrajectoryError::Unverified`] when every attempt
/// failed; [`TrajectoryError::DeadlineExceeded`]; [`TrajectoryError::Solver`] if clarabel
/// rejects the setup. Never panics.
pub fn fit(req: &TrajectoryRequest<'_>) -> Result<(Trajectory, TrajectoryStats), TrajectoryError> {
    validate(req)?;
    let base = allocate_durations(req);
    let mut stats = TrajectoryStats {
        time_scale: 1.0,
        ..TrajectoryStats::default()
    };
    let mut shrink_m = QP_SHRINK_M;
    let mut last_failure: Option<String> = None;
    let total_attempts = req.max_attempts.saturating_add(1);
    for attempt in 0..total_attempts {
        let scale = STRETCH_FACTOR.powi(attempt as i32);
        stats.attempts = attempt + 1;
        stats.time_scale = scale;
        let layout = Layout::new(req, &base, scale, shrink_m);
        stats.added_start_segment = layout.added_start;
        stats.added_goal_segment = layout.added_goal;
        let qp = Qp::new(req, &layout);
        let mut box_failed = false;
        // Fast path without iterative refinement of the KKT solves (about half the solver's
        // time); on numerical trouble or a failed verification, the same QP again with it.
        for refine in [false, true] {
            match qp.solve(req, refine, &mut stats)? {
                Solve::Solved(traj) => match verify(req, &layout, &traj) {
                    Ok(()) => {
                        stats.cost = cost(&traj, order(req.objective));
                        return Ok((traj, stats));
                    }
                    Err(Failure::Box(reason)) => {
                        box_failed = true;
                        last_failure = Some(reason);
                    }
                    Err(Failure::Other(reason)) => last_failure = Some(reason),
                },
                Solve::Infeasible => {
                    last_failure = None;
                    break;
                }
                Solve::Failed => last_failure = None,
            }
        }
        if box_failed {
            shrink_m *= 10.0;
        }
    }
    Err(match last_failure {
        Some(reason) => TrajectoryError::Unverified {
            attempts: stats.attempts,
            reason,
        },
        None => TrajectoryError::Infeasible {
            attempts: stats.attempts,
        },
    })
}

fn norm(v: [f64; 3]) -> f64 {
    (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt()
}

fn distance(a: [f64; 3], b: [f64; 3]) -> f64 {
    norm(std::array::from_fn(|i| a[i] - b[i]))
}
