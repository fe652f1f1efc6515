//! Fitting one piecewise-Bézier trajectory through a corridor of boxes (SPEC §7.3–7.4).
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
//! * **Objective.** `Σ_i T_i^(1-2k) cᵀ H c` ([`bezier::derivative_energy_hessian`]), `k = 3`
//!   (jerk) or `k = 4` (snap), scaled by a constant for conditioning (the minimiser is
//!   unchanged). For snap, C² joints leave the third derivative free to jump, so the
//!   objective is flat along some directions; a regulariser of `1e-6` times the (equally
//!   normalised) jerk energy makes the minimiser unique. Minimum jerk needs none.
//! * **Times.** A trapezoidal speed profile with the per-axis-safe speed `v_max/√3` and
//!   acceleration `a_max/√3`, starting at `min(|v0|, v_max/√3)` and ending at the same for
//!   the goal speed, runs along the polyline start → centre of `boxes[0] ∩ boxes[1]` → … →
//!   goal; segment `i`'s duration is the time its piece of the polyline takes, at least
//!   [`MIN_SEGMENT_S`].
//! * **Repair.** When a QP is infeasible or its solution fails verification, all durations
//!   are multiplied by [`STRETCH_FACTOR`] and the QP solved again, up to `max_attempts`
//!   times. Each attempt first solves without clarabel's iterative refinement (about half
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
//! * **Epsilon shrink.** The QP's boxes are shrunk by [`QP_SHRINK_M`] (at most a quarter of
//!   the box's or its overlaps' width, and never past the start or goal point), so solver
//!   round-off cannot put a returned control point outside its box. Nothing is clamped after
//!   solving: every solution is verified (control points in their boxes within
//!   [`CONTROL_POINT_TOL_M`], derivative control points within the Euclidean limits, which
//!   bounds the continuous curve, continuity and boundary states within [`CONTINUITY_TOL`]);
//!   a failed verification counts as a failed attempt (and grows the shrink tenfold when a
//!   box was the problem).

use std::time::Instant;

use clarabel::algebra::CscMatrix;
use clarabel::solver::{
    DefaultSettingsBuilder, DefaultSolver, IPSolver, SolverStatus, SupportedConeT,
};

use super::bezier;
use super::types::{Aabb, Objective, Segment, State, Trajectory};

/// Factor by which all segment durations grow after a failed attempt.
pub const STRETCH_FACTOR: f64 = 1.3;
/// The largest accepted [`TrajectoryRequest::max_attempts`] (`1.3^64 ≈ 2e7`).
pub const MAX_ATTEMPTS_LIMIT: u32 = 64;
/// How far (m) the start and goal may lie outside their boxes.
pub const ENDPOINT_TOL_M: f64 = 1e-8;
/// How far (m) a returned control point may lie outside its box.
pub const CONTROL_POINT_TOL_M: f64 = 1e-7;
/// The initial amount (m) by which the QP's boxes are shrunk inside the request's boxes.
pub const QP_SHRINK_M: f64 = 1e-6;
/// Relative tolerance on the velocity and acceleration limits in verification.
pub const LIMIT_REL_TOL: f64 = 1e-6;
/// Tolerance on continuity and boundary states: metres for position, and
/// `CONTINUITY_TOL * (1 + limit)` for velocity and acceleration.
pub const CONTINUITY_TOL: f64 = 1e-6;
/// The shortest duration (s) the time allocation gives a segment.
pub const MIN_SEGMENT_S: f64 = 0.02;
/// The shortest duration (s) of an inserted start or goal segment.
pub const MIN_EXTRA_SEGMENT_S: f64 = 1e-3;

/// Relative weight of the jerk regulariser added to the minimum-snap objective.
const SNAP_REGULARISER: f64 = 1e-6;

/// What [`fit`] fits: a corridor, boundary states, limits and options.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrajectoryRequest<'a> {
    /// Boxes the trajectory must stay in, in order (already shrunk by the robot radius by the
    /// caller); consecutive boxes overlap. The start position is in `boxes[0]`, the goal in
    /// the last one.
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
    /// How many times durations are stretched (x[`STRETCH_FACTOR`]) and the QP re-solved
    /// before giving up: at most `1 + max_attempts` attempts in all. At most
    /// [`MAX_ATTEMPTS_LIMIT`].
    pub max_attempts: u32,
    /// When to give up with [`TrajectoryError::DeadlineExceeded`]; checked before every QP
    /// solve and passed to the solver as its time limit.
    pub deadline: Option<Instant>,
}

/// How a [`fit`] went.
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

/// Why [`fit`] returned no trajectory.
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

/// Fits a trajectory through `req.boxes` from `req.start` to `req.goal` (see the module docs
/// for the formulation), returning it with statistics.
///
/// The returned trajectory has one segment per box (plus an inserted start and/or goal
/// segment, see [`TrajectoryStats`]); every control point lies in its box within
/// [`CONTROL_POINT_TOL_M`], velocity and acceleration norms stay within the limits (relative
/// [`LIMIT_REL_TOL`]) on the whole continuous curve, and it is continuous to acceleration.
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

/// The derivative order the objective integrates.
fn order(objective: Objective) -> usize {
    match objective {
        Objective::MinimumJerk => 3,
        Objective::MinimumSnap => 4,
    }
}

fn norm(v: [f64; 3]) -> f64 {
    (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt()
}

fn distance(a: [f64; 3], b: [f64; 3]) -> f64 {
    norm(std::array::from_fn(|i| a[i] - b[i]))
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

fn validate(req: &TrajectoryRequest<'_>) -> Result<(), TrajectoryError> {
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

/// A trapezoidal speed profile over a path of length `length_m`: accelerate at `a` from `u0`
/// to the peak speed, cruise, decelerate to `u1`.
#[derive(Debug, Clone, Copy)]
struct Trapezoid {
    a: f64,
    u0: f64,
    u1: f64,
    peak: f64,
    d_accel: f64,
    d_cruise: f64,
    t_accel: f64,
    t_cruise: f64,
    t_total: f64,
    length_m: f64,
}

impl Trapezoid {
    fn new(length_m: f64, v: f64, a: f64, u0: f64, u1: f64) -> Trapezoid {
        let peak = ((2.0 * a * length_m + u0 * u0 + u1 * u1) / 2.0)
            .sqrt()
            .min(v);
        if peak < u0.max(u1) {
            // The boundary speeds cannot be reconciled over this length: rest to rest.
            return Trapezoid::new(length_m, v, a, 0.0, 0.0);
        }
        let d_accel = (peak * peak - u0 * u0) / (2.0 * a);
        let d_decel = (peak * peak - u1 * u1) / (2.0 * a);
        let d_cruise = (length_m - d_accel - d_decel).max(0.0);
        let t_accel = (peak - u0) / a;
        let t_cruise = if peak > 0.0 { d_cruise / peak } else { 0.0 };
        let t_total = t_accel + t_cruise + (peak - u1) / a;
        Trapezoid {
            a,
            u0,
            u1,
            peak,
            d_accel,
            d_cruise,
            t_accel,
            t_cruise,
            t_total,
            length_m,
        }
    }

    /// Seconds to reach arc length `x_m` (clamped into the path).
    fn time_at(&self, x_m: f64) -> f64 {
        let x = x_m.clamp(0.0, self.length_m);
        if x <= self.d_accel {
            (-self.u0 + (self.u0 * self.u0 + 2.0 * self.a * x).sqrt()) / self.a
        } else if x <= self.d_accel + self.d_cruise && self.peak > 0.0 {
            self.t_accel + (x - self.d_accel) / self.peak
        } else {
            let rest = (self.length_m - x).max(0.0);
            let back = (-self.u1 + (self.u1 * self.u1 + 2.0 * self.a * rest).sqrt()) / self.a;
            (self.t_total - back).max(self.t_accel + self.t_cruise)
        }
    }
}

/// Durations per box from a trapezoidal profile along the polyline start → overlap centres →
/// goal (module docs).
fn allocate_durations(req: &TrajectoryRequest<'_>) -> Vec<f64> {
    let mut waypoints = Vec::with_capacity(req.boxes.len() + 1);
    waypoints.push(req.start.position_m);
    for w in req.boxes.windows(2) {
        // Validation guarantees consecutive boxes meet.
        let c = w[0]
            .intersection(&w[1])
            .map_or_else(|| w[0].centre(), |b| b.centre());
        waypoints.push(c);
    }
    waypoints.push(req.goal.position_m);
    let mut arc = Vec::with_capacity(waypoints.len());
    let mut s = 0.0;
    arc.push(0.0);
    for w in waypoints.windows(2) {
        s += distance(w[0], w[1]);
        arc.push(s);
    }
    let v = req.v_max_mps / 3f64.sqrt();
    let a = req.a_max_mps2 / 3f64.sqrt();
    let profile = Trapezoid::new(
        s,
        v,
        a,
        norm(req.start.velocity_mps).min(v),
        norm(req.goal.velocity_mps).min(v),
    );
    arc.windows(2)
        .map(|w| (profile.time_at(w[1]) - profile.time_at(w[0])).max(MIN_SEGMENT_S))
        .collect()
}

/// Half-edges of a box inscribed in the ball of radius `limit` (corners on the sphere) that
/// contains every vector in `must_contain`, stretched from the cube as little as needed;
/// `None` when no inscribed box contains them all.
fn inscribed_bounds(limit: f64, must_contain: &[[f64; 3]]) -> Option<[f64; 3]> {
    let m: [f64; 3] = std::array::from_fn(|a| {
        must_contain
            .iter()
            .fold(0.0f64, |acc, w| acc.max(w[a].abs()))
    });
    let rest = limit * limit - (m[0] * m[0] + m[1] * m[1] + m[2] * m[2]);
    if rest < -1e-12 * limit * limit {
        return None;
    }
    let share = rest.max(0.0) / 3.0;
    Some(std::array::from_fn(|a| (m[a] * m[a] + share).sqrt()))
}

/// The segments of one attempt: boxes, durations, QP bounds and per-axis limits.
#[derive(Debug, Clone)]
struct Layout {
    /// The request's box each segment must stay in (verification).
    boxes: Vec<Aabb>,
    durations_s: Vec<f64>,
    /// The QP's (shrunk) position bounds per segment, world metres.
    lo_m: Vec<[f64; 3]>,
    hi_m: Vec<[f64; 3]>,
    /// Per-axis bounds on the velocity and acceleration control points per segment.
    v_bound: Vec<[f64; 3]>,
    a_bound: Vec<[f64; 3]>,
    added_start: bool,
    added_goal: bool,
}

/// The second and third control points from the start (or, with `sign = -1`, the
/// second-to-last and third-to-last from the goal) of a degree-`n` segment of duration `t`.
fn boundary_points(s: &State, n: usize, t: f64, sign: f64) -> [[f64; 3]; 2] {
    let nf = n as f64;
    let c1 = std::array::from_fn(|a| s.position_m[a] + sign * s.velocity_mps[a] * t / nf);
    let c2 = std::array::from_fn(|a| {
        s.position_m[a]
            + sign * 2.0 * s.velocity_mps[a] * t / nf
            + s.acceleration_mps2[a] * t * t / (nf * (nf - 1.0))
    });
    [c1, c2]
}

fn inside(p: [f64; 3], lo: [f64; 3], hi: [f64; 3]) -> bool {
    (0..3).all(|a| p[a] >= lo[a] && p[a] <= hi[a])
}

/// The QP bounds of box `b` (shrunk by at most `shrink_m`), widened to contain `keep`.
fn shrunk_bounds(b: &Aabb, eps: [f64; 3], keep: &[[f64; 3]]) -> ([f64; 3], [f64; 3]) {
    let mut lo: [f64; 3] = std::array::from_fn(|a| b.min_m[a] + eps[a]);
    let mut hi: [f64; 3] = std::array::from_fn(|a| b.max_m[a] - eps[a]);
    for p in keep {
        for a in 0..3 {
            lo[a] = lo[a].min(p[a]);
            hi[a] = hi[a].max(p[a]);
        }
    }
    (lo, hi)
}

/// Fraction of the room between the endpoint and the walls that the inserted segment's
/// boundary control points may use.
const EXTRA_ROOM_FRACTION: f64 = 0.6;

/// The duration of an extra boundary segment: the longest `d <= t` (by bisection) for which
/// the boundary control points stay within [`EXTRA_ROOM_FRACTION`] of the way from the
/// endpoint to the walls, at least [`MIN_EXTRA_SEGMENT_S`].
fn extra_duration(s: &State, n: usize, t: f64, sign: f64, lo: [f64; 3], hi: [f64; 3]) -> f64 {
    let p = s.position_m;
    let room_lo: [f64; 3] = std::array::from_fn(|a| p[a] + EXTRA_ROOM_FRACTION * (lo[a] - p[a]));
    let room_hi: [f64; 3] = std::array::from_fn(|a| p[a] + EXTRA_ROOM_FRACTION * (hi[a] - p[a]));
    let fits = |d: f64| {
        boundary_points(s, n, d, sign)
            .iter()
            .all(|c| inside(*c, room_lo, room_hi))
    };
    let (mut good, mut bad) = (0.0, t);
    for _ in 0..40 {
        let mid = 0.5 * (good + bad);
        if fits(mid) {
            good = mid;
        } else {
            bad = mid;
        }
    }
    good.max(MIN_EXTRA_SEGMENT_S).min(t)
}

impl Layout {
    fn new(req: &TrajectoryRequest<'_>, base_s: &[f64], scale: f64, shrink_m: f64) -> Layout {
        let n = req.degree;
        let mut boxes = req.boxes.to_vec();
        let mut durations_s: Vec<f64> = base_s.iter().map(|t| t * scale).collect();
        let (start, goal) = (&req.start, &req.goal);
        let quarter = |b: &Aabb| -> [f64; 3] {
            let s = b.size();
            std::array::from_fn(|a| shrink_m.min(0.25 * s[a]))
        };

        // Does the start (goal) need a short extra segment?
        let single = boxes.len() == 1;
        let conflict = single
            && (inscribed_bounds(req.v_max_mps, &[start.velocity_mps, goal.velocity_mps])
                .is_none()
                || inscribed_bounds(
                    req.a_max_mps2,
                    &[start.acceleration_mps2, goal.acceleration_mps2],
                )
                .is_none());
        let (lo0, hi0) = shrunk_bounds(&boxes[0], quarter(&boxes[0]), &[start.position_m]);
        let t0 = durations_s[0];
        let added_start = conflict
            || !boundary_points(start, n, t0, 1.0)
                .iter()
                .all(|c| inside(*c, lo0, hi0));
        if added_start {
            boxes.insert(0, boxes[0]);
            durations_s.insert(0, extra_duration(start, n, t0, 1.0, lo0, hi0));
        }
        let last = boxes.len() - 1;
        let (lo_g, hi_g) = shrunk_bounds(&boxes[last], quarter(&boxes[last]), &[goal.position_m]);
        let t_g = durations_s[last];
        let added_goal = !boundary_points(goal, n, t_g, -1.0)
            .iter()
            .all(|c| inside(*c, lo_g, hi_g));
        if added_goal {
            boxes.push(boxes[last]);
            durations_s.push(extra_duration(goal, n, t_g, -1.0, lo_g, hi_g));
        }

        let count = boxes.len();
        let mut lo_m = Vec::with_capacity(count);
        let mut hi_m = Vec::with_capacity(count);
        let mut v_bound = Vec::with_capacity(count);
        let mut a_bound = Vec::with_capacity(count);
        let cube_v = req.v_max_mps / 3f64.sqrt();
        let cube_a = req.a_max_mps2 / 3f64.sqrt();
        for (i, b) in boxes.iter().enumerate() {
            // Shrink by at most a quarter of the box and of its overlaps with its neighbours,
            // so joints keep a non-empty feasible region.
            let mut eps = quarter(b);
            for j in [i.checked_sub(1), Some(i + 1)].into_iter().flatten() {
                if let Some(overlap) = boxes.get(j).and_then(|o| o.intersection(b)) {
                    let q = quarter(&overlap);
                    for a in 0..3 {
                        eps[a] = eps[a].min(q[a]);
                    }
                }
            }
            let mut keep = Vec::with_capacity(2);
            let mut v_keep = Vec::with_capacity(2);
            let mut a_keep = Vec::with_capacity(2);
            if i == 0 {
                keep.push(start.position_m);
                v_keep.push(start.velocity_mps);
                a_keep.push(start.acceleration_mps2);
            }
            if i == count - 1 {
                keep.push(goal.position_m);
                v_keep.push(goal.velocity_mps);
                a_keep.push(goal.acceleration_mps2);
            }
            let (lo, hi) = shrunk_bounds(b, eps, &keep);
            lo_m.push(lo);
            hi_m.push(hi);
            // A conflict (single box) was resolved by the start segment above; should one
            // remain, the tight fallback keeps the Euclidean guarantee and the QP decides.
            v_bound.push(inscribed_bounds(req.v_max_mps, &v_keep).unwrap_or([cube_v; 3]));
            a_bound.push(inscribed_bounds(req.a_max_mps2, &a_keep).unwrap_or([cube_a; 3]));
        }
        Layout {
            boxes,
            durations_s,
            lo_m,
            hi_m,
            v_bound,
            a_bound,
            added_start,
            added_goal,
        }
    }
}

/// Rows of `A x + s = b`: triplets plus one right-hand side per axis.
#[derive(Debug, Default)]
struct Rows {
    row: Vec<usize>,
    col: Vec<usize>,
    val: Vec<f64>,
    rhs: [Vec<f64>; 3],
}

impl Rows {
    fn push(&mut self, coeffs: &[(usize, f64)], rhs: [f64; 3]) {
        let r = self.rhs[0].len();
        for &(c, v) in coeffs {
            self.row.push(r);
            self.col.push(c);
            self.val.push(v);
        }
        for (column, b) in self.rhs.iter_mut().zip(rhs) {
            column.push(b);
        }
    }

    fn len(&self) -> usize {
        self.rhs[0].len()
    }
}

/// The result of solving one attempt's three axis QPs.
enum Solve {
    /// All three solved (possibly to reduced accuracy); not yet verified.
    Solved(Trajectory),
    /// An axis QP is primal infeasible: the durations must change.
    Infeasible,
    /// The solver stopped without a solution or a certificate (iterations, numerics).
    Failed,
}

enum Failure {
    Box(String),
    Other(String),
}

/// The forward-difference coefficients of order `k` starting at `first`.
fn difference(first: usize, k: usize, scale: f64) -> Vec<(usize, f64)> {
    (0..=k)
        .map(|j| (first + j, scale * bezier::forward_difference_weight(k, j)))
        .collect()
}

/// One attempt's three single-axis QPs: they share `P`, `A` and the cones and differ in `b`.
#[derive(Debug)]
struct Qp {
    p: CscMatrix<f64>,
    a: CscMatrix<f64>,
    b: [Vec<f64>; 3],
    equalities: usize,
    inequalities: usize,
    /// Subtracted from positions (world metres) so the right-hand sides stay small.
    origin: [f64; 3],
    degree: usize,
    durations_s: Vec<f64>,
}

impl Qp {
    /// Builds the QPs of `layout` (module docs; `A x + s = b`, equalities first).
    fn new(req: &TrajectoryRequest<'_>, layout: &Layout) -> Qp {
        let n = req.degree;
        let nf = n as f64;
        let k = order(req.objective);
        let seg_count = layout.boxes.len();
        let width = n + 1;
        let vars = seg_count * width;
        let idx = |s: usize, j: usize| s * width + j;
        let last = seg_count - 1;

        let mut lo_all = [f64::INFINITY; 3];
        let mut hi_all = [f64::NEG_INFINITY; 3];
        for b in &layout.boxes {
            for a in 0..3 {
                lo_all[a] = lo_all[a].min(b.min_m[a]);
                hi_all[a] = hi_all[a].max(b.max_m[a]);
            }
        }
        let origin: [f64; 3] = std::array::from_fn(|a| 0.5 * (lo_all[a] + hi_all[a]));
        let rel = |p: [f64; 3]| -> [f64; 3] { std::array::from_fn(|a| p[a] - origin[a]) };

        let mut rows = Rows::default();
        // Equalities. Velocity/acceleration rows are written on control-point differences,
        // multiplied through by T/n and T²/(n(n-1)) so every coefficient is O(1).
        let (s0, g) = (&req.start, &req.goal);
        let t0 = layout.durations_s[0];
        let tl = layout.durations_s[last];
        let acc_f = nf * (nf - 1.0);
        rows.push(&[(idx(0, 0), 1.0)], rel(s0.position_m));
        rows.push(
            &difference(idx(0, 0), 1, 1.0),
            std::array::from_fn(|a| s0.velocity_mps[a] * t0 / nf),
        );
        rows.push(
            &difference(idx(0, 0), 2, 1.0),
            std::array::from_fn(|a| s0.acceleration_mps2[a] * t0 * t0 / acc_f),
        );
        rows.push(&[(idx(last, n), 1.0)], rel(g.position_m));
        rows.push(
            &difference(idx(last, n - 1), 1, 1.0),
            std::array::from_fn(|a| g.velocity_mps[a] * tl / nf),
        );
        rows.push(
            &difference(idx(last, n - 2), 2, 1.0),
            std::array::from_fn(|a| g.acceleration_mps2[a] * tl * tl / acc_f),
        );
        for s in 0..last {
            let (ta, tb) = (layout.durations_s[s], layout.durations_s[s + 1]);
            let tau = ta.min(tb);
            rows.push(&[(idx(s, n), 1.0), (idx(s + 1, 0), -1.0)], [0.0; 3]);
            let mut vel = difference(idx(s, n - 1), 1, tau / ta);
            vel.extend(difference(idx(s + 1, 0), 1, -tau / tb));
            rows.push(&vel, [0.0; 3]);
            let mut acc = difference(idx(s, n - 2), 2, (tau / ta).powi(2));
            acc.extend(difference(idx(s + 1, 0), 2, -(tau / tb).powi(2)));
            rows.push(&acc, [0.0; 3]);
        }
        let equalities = rows.len();

        // Inequalities `row · x <= b`. A segment's first position, velocity and acceleration
        // control points equal the previous segment's last ones (or the start state) by the
        // equalities above, so only the latter carry rows, with both segments' bounds; the
        // start's and goal's are fixed values the bounds contain by construction.
        let both = |x: [f64; 3], y: Option<&[f64; 3]>, f: fn(f64, f64) -> f64| -> [f64; 3] {
            std::array::from_fn(|a| y.map_or(x[a], |y| f(x[a], y[a])))
        };
        for s in 0..seg_count {
            let t = layout.durations_s[s];
            let next = (s < last).then_some(s + 1);
            let at_end = |j: usize, end: usize| j == end && next.is_none();
            let lo = rel(both(
                layout.lo_m[s],
                next.map(|i| &layout.lo_m[i]),
                f64::max,
            ));
            let hi = rel(both(
                layout.hi_m[s],
                next.map(|i| &layout.hi_m[i]),
                f64::min,
            ));
            let (lo_in, hi_in) = (rel(layout.lo_m[s]), rel(layout.hi_m[s]));
            for j in 1..=n {
                if at_end(j, n) {
                    continue;
                }
                let (l, h) = if j == n { (lo, hi) } else { (lo_in, hi_in) };
                rows.push(&[(idx(s, j), 1.0)], h);
                rows.push(&[(idx(s, j), -1.0)], l.map(|x| -x));
            }
            let v_next = next.map(|i| &layout.v_bound[i]);
            let v_end = both(layout.v_bound[s], v_next, f64::min).map(|b| b * t / nf);
            let v_in = layout.v_bound[s].map(|b| b * t / nf);
            for j in 1..n {
                if at_end(j, n - 1) {
                    continue;
                }
                let vb = if j == n - 1 { v_end } else { v_in };
                rows.push(&difference(idx(s, j), 1, 1.0), vb);
                rows.push(&difference(idx(s, j), 1, -1.0), vb);
            }
            let a_next = next.map(|i| &layout.a_bound[i]);
            let a_end = both(layout.a_bound[s], a_next, f64::min).map(|b| b * t * t / acc_f);
            let a_in = layout.a_bound[s].map(|b| b * t * t / acc_f);
            for j in 1..n - 1 {
                if at_end(j, n - 2) {
                    continue;
                }
                let ab = if j == n - 2 { a_end } else { a_in };
                rows.push(&difference(idx(s, j), 2, 1.0), ab);
                rows.push(&difference(idx(s, j), 2, -1.0), ab);
            }
        }
        let inequalities = rows.len() - equalities;
        let a = CscMatrix::new_from_triplets(rows.len(), vars, rows.row, rows.col, rows.val);
        Qp {
            p: objective_matrix(n, k, &layout.durations_s),
            a,
            b: rows.rhs,
            equalities,
            inequalities,
            origin,
            degree: n,
            durations_s: layout.durations_s.clone(),
        }
    }

    /// Solves the three axes (x, then y and z by updating `b` in the same solver), with or
    /// without iterative refinement of the KKT solves.
    fn solve(
        &self,
        req: &TrajectoryRequest<'_>,
        refine: bool,
        stats: &mut TrajectoryStats,
    ) -> Result<Solve, TrajectoryError> {
        let solver_error = |e: &dyn std::fmt::Display| TrajectoryError::Solver {
            reason: e.to_string(),
        };
        let mut builder = DefaultSettingsBuilder::default();
        builder
            .verbose(false)
            // Presolve would forbid updating `b`; nothing here is presolvable anyway.
            .presolve_enable(false)
            .iterative_refinement_enable(refine);
        if let Some(deadline) = req.deadline {
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return Err(TrajectoryError::DeadlineExceeded);
            }
            builder.time_limit(left.as_secs_f64());
        }
        let settings = builder.build().map_err(|e| solver_error(&e))?;
        let q = vec![0.0; self.p.n];
        let cones = [
            SupportedConeT::ZeroConeT(self.equalities),
            SupportedConeT::NonnegativeConeT(self.inequalities),
        ];
        let mut solver = DefaultSolver::new(&self.p, &q, &self.a, &self.b[0], &cones, settings)
            .map_err(|e| solver_error(&e))?;
        let mut coords: [Vec<f64>; 3] = Default::default();
        for (axis, b) in self.b.iter().enumerate() {
            if axis > 0 {
                if deadline_passed(req) {
                    return Err(TrajectoryError::DeadlineExceeded);
                }
                solver.update_b(b).map_err(|e| solver_error(&e))?;
            }
            solver.solve();
            stats.qp_solves += 1;
            match solver.solution.status {
                SolverStatus::Solved | SolverStatus::AlmostSolved => {
                    coords[axis].clone_from(&solver.solution.x);
                }
                SolverStatus::PrimalInfeasible | SolverStatus::AlmostPrimalInfeasible => {
                    return Ok(Solve::Infeasible);
                }
                SolverStatus::MaxTime if deadline_passed(req) => {
                    return Err(TrajectoryError::DeadlineExceeded);
                }
                _ => return Ok(Solve::Failed),
            }
        }
        let width = self.degree + 1;
        let segments = self
            .durations_s
            .iter()
            .enumerate()
            .map(|(s, &duration_s)| Segment {
                duration_s,
                control_points_m: (0..width)
                    .map(|j| std::array::from_fn(|a| coords[a][s * width + j] + self.origin[a]))
                    .collect(),
            })
            .collect();
        Ok(Solve::Solved(Trajectory { segments }))
    }
}

fn deadline_passed(req: &TrajectoryRequest<'_>) -> bool {
    req.deadline.is_some_and(|d| Instant::now() >= d)
}

/// The upper triangle of the (normalised) objective Hessian over all segments.
fn objective_matrix(n: usize, k: usize, durations_s: &[f64]) -> CscMatrix<f64> {
    let width = n + 1;
    let h = bezier::derivative_energy_hessian(n, k);
    let weights: Vec<f64> = durations_s
        .iter()
        .map(|t| t.powi(1 - 2 * k as i32))
        .collect();
    let max_diag = (0..width).fold(0.0f64, |m, i| m.max(h[(i, i)]));
    let w_max = weights.iter().fold(0.0f64, |m, w| m.max(*w));
    let norm_main = 1.0 / (max_diag * w_max).max(f64::MIN_POSITIVE);
    // Snap only: a faint jerk term makes the minimiser unique (module docs).
    let reg = (k == 4).then(|| {
        let h3 = bezier::derivative_energy_hessian(n, 3);
        let w3: Vec<f64> = durations_s.iter().map(|t| t.powi(-5)).collect();
        let d3 = (0..width).fold(0.0f64, |m, i| m.max(h3[(i, i)]));
        let w3_max = w3.iter().fold(0.0f64, |m, w| m.max(*w));
        let scale = SNAP_REGULARISER / (d3 * w3_max).max(f64::MIN_POSITIVE);
        (h3, w3, scale)
    });
    let mut row = Vec::new();
    let mut col = Vec::new();
    let mut val = Vec::new();
    for (s, w) in weights.iter().enumerate() {
        for j in 0..width {
            for i in 0..=j {
                let mut v = h[(i, j)] * w * norm_main;
                if let Some((h3, w3, scale)) = &reg {
                    v += h3[(i, j)] * w3[s] * scale;
                }
                row.push(s * width + i);
                col.push(s * width + j);
                val.push(v);
            }
        }
    }
    let size = durations_s.len() * width;
    CscMatrix::new_from_triplets(size, size, row, col, val)
}

/// `Σ_axes Σ_segments ∫ |d^k p/dt^k|² dt` of `traj`.
fn cost(traj: &Trajectory, k: usize) -> f64 {
    traj.segments
        .iter()
        .map(|seg| {
            let d = bezier::derivative_control_points(&seg.control_points_m, seg.duration_s, k);
            let m = d.len().saturating_sub(1);
            let g = bezier::bernstein_gram(m);
            // ∫_0^T (Σ d_i B_i(t/T))² dt = T dᵀ G d per axis.
            (0..3)
                .map(|a| {
                    let mut acc = 0.0;
                    for (i, di) in d.iter().enumerate() {
                        for (j, dj) in d.iter().enumerate() {
                            acc += di[a] * g[(i, j)] * dj[a];
                        }
                    }
                    acc * seg.duration_s
                })
                .sum::<f64>()
        })
        .sum()
}

fn verify(req: &TrajectoryRequest<'_>, layout: &Layout, traj: &Trajectory) -> Result<(), Failure> {
    let (v_max, a_max) = (req.v_max_mps, req.a_max_mps2);
    for (s, seg) in traj.segments.iter().enumerate() {
        let b = &layout.boxes[s];
        for (j, c) in seg.control_points_m.iter().enumerate() {
            if !b.contains_point(*c, CONTROL_POINT_TOL_M) {
                return Err(Failure::Box(format!(
                    "segment {s} control point {j} {c:?} outside {b:?}"
                )));
            }
        }
        for (k, limit, what) in [(1, v_max, "velocity"), (2, a_max, "acceleration")] {
            for c in bezier::derivative_control_points(&seg.control_points_m, seg.duration_s, k) {
                let size = norm(c);
                if size.is_nan() || size > limit * (1.0 + LIMIT_REL_TOL) {
                    return Err(Failure::Other(format!(
                        "segment {s} {what} control point {c:?} exceeds {limit}"
                    )));
                }
            }
        }
    }
    let ends = |seg: &Segment| (seg.eval_local(0.0), seg.eval_local(seg.duration_s));
    let close = |x: [f64; 3], y: [f64; 3], tol: f64| distance(x, y) <= tol;
    let tol_v = CONTINUITY_TOL * (1.0 + v_max);
    let tol_a = CONTINUITY_TOL * (1.0 + a_max);
    let check = |what: &str, p: &super::types::Sample, s: &State| -> Result<(), Failure> {
        if close(p.position_m, s.position_m, CONTINUITY_TOL)
            && close(p.velocity_mps, s.velocity_mps, tol_v)
            && close(p.acceleration_mps2, s.acceleration_mps2, tol_a)
        {
            Ok(())
        } else {
            Err(Failure::Other(format!(
                "{what} state not met: {p:?} vs {s:?}"
            )))
        }
    };
    let (Some(first), Some(last)) = (traj.segments.first(), traj.segments.last()) else {
        return Err(Failure::Other("no segments".to_owned()));
    };
    check("start", &ends(first).0, &req.start)?;
    check("goal", &ends(last).1, &req.goal)?;
    for (s, w) in traj.segments.windows(2).enumerate() {
        let (a, b) = (ends(&w[0]).1, ends(&w[1]).0);
        let b_state = State {
            position_m: b.position_m,
            velocity_mps: b.velocity_mps,
            acceleration_mps2: b.acceleration_mps2,
        };
        check(&format!("joint {s}"), &a, &b_state)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    use crate::plan::worlds::SplitMix64;

    /// The worlds' seeded generator, with the draws these tests need.
    struct Rng(SplitMix64);
    impl Rng {
        fn next_u64(&mut self) -> u64 {
            self.0.next_u64()
        }
        fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
            self.0.uniform(lo, hi)
        }
        fn below(&mut self, n: usize) -> usize {
            (self.next_u64() % n as u64) as usize
        }
        fn direction(&mut self) -> [f64; 3] {
            loop {
                let v: [f64; 3] = std::array::from_fn(|_| self.uniform(-1.0, 1.0));
                let l = norm(v);
                if l > 0.1 && l <= 1.0 {
                    return v.map(|x| x / l);
                }
            }
        }
    }

    /// A random walk of `count` boxes 0.5–4 m wide, each overlapping the previous one.
    fn random_chain(rng: &mut Rng, count: usize) -> Vec<Aabb> {
        let mut half: [f64; 3] = std::array::from_fn(|_| rng.uniform(0.25, 2.0));
        let mut c = [0.0; 3];
        let mut boxes = vec![Aabb::new(
            std::array::from_fn(|a| c[a] - half[a]),
            std::array::from_fn(|a| c[a] + half[a]),
        )];
        for _ in 1..count {
            let h2: [f64; 3] = std::array::from_fn(|_| rng.uniform(0.25, 2.0));
            let axis = rng.below(3);
            let dir = if rng.below(2) == 0 { 1.0 } else { -1.0 };
            let c2: [f64; 3] = std::array::from_fn(|a| {
                if a == axis {
                    c[a] + dir * 0.7 * (half[a] + h2[a])
                } else {
                    c[a] + rng.uniform(-0.5, 0.5) * half[a].min(h2[a])
                }
            });
            boxes.push(Aabb::new(
                std::array::from_fn(|a| c2[a] - h2[a]),
                std::array::from_fn(|a| c2[a] + h2[a]),
            ));
            c = c2;
            half = h2;
        }
        boxes
    }

    fn point_in(rng: &mut Rng, b: &Aabb) -> [f64; 3] {
        let (c, s) = (b.centre(), b.size());
        std::array::from_fn(|a| c[a] + rng.uniform(-0.25, 0.25) * s[a])
    }

    /// Distance from `p` to the nearest wall of `b`.
    fn wall_distance(p: [f64; 3], b: &Aabb) -> f64 {
        (0..3).fold(f64::INFINITY, |m, a| {
            m.min(p[a] - b.min_m[a]).min(b.max_m[a] - p[a])
        })
    }

    /// A moving state at `p` in `b` that can brake before any wall.
    fn moving_state(rng: &mut Rng, p: [f64; 3], b: &Aabb, v_max: f64, a_max: f64) -> State {
        let d = wall_distance(p, b);
        let speed = (0.6 * v_max).min((0.3 * a_max / 3f64.sqrt() * d).sqrt());
        let v = rng.direction().map(|x| x * speed * rng.uniform(0.3, 1.0));
        let a = rng.direction().map(|x| x * 0.1 * a_max);
        State {
            position_m: p,
            velocity_mps: v,
            acceleration_mps2: a,
        }
    }

    fn request(boxes: &[Aabb], start: State, goal: State) -> TrajectoryRequest<'_> {
        TrajectoryRequest {
            boxes,
            start,
            goal,
            v_max_mps: 2.0,
            a_max_mps2: 3.0,
            degree: 5,
            objective: Objective::MinimumJerk,
            max_attempts: 10,
            deadline: None,
        }
    }

    fn close(x: [f64; 3], y: [f64; 3], tol: f64) -> bool {
        distance(x, y) <= tol
    }

    /// Every property the contract promises, checked on the control points and on dense
    /// samples of every segment.
    fn check(req: &TrajectoryRequest<'_>, traj: &Trajectory, stats: &TrajectoryStats, label: &str) {
        let extra = usize::from(stats.added_start_segment) + usize::from(stats.added_goal_segment);
        assert_eq!(traj.segments.len(), req.boxes.len() + extra, "{label}");
        let offset = usize::from(stats.added_start_segment);
        let (v_max, a_max) = (req.v_max_mps, req.a_max_mps2);
        let v_tol = v_max * (1.0 + LIMIT_REL_TOL);
        let a_tol = a_max * (1.0 + LIMIT_REL_TOL);
        for (s, seg) in traj.segments.iter().enumerate() {
            let b = &req.boxes[s.saturating_sub(offset).min(req.boxes.len() - 1)];
            assert_eq!(seg.control_points_m.len(), req.degree + 1, "{label}");
            assert!(
                seg.duration_s > 0.0 && seg.duration_s.is_finite(),
                "{label}"
            );
            for c in &seg.control_points_m {
                assert!(
                    b.contains_point(*c, CONTROL_POINT_TOL_M),
                    "{label}: segment {s} control point {c:?} outside {b:?}"
                );
            }
            for i in 0..=64 {
                let t = seg.duration_s * i as f64 / 64.0;
                let x = seg.eval_local(t);
                assert!(
                    b.contains_point(x.position_m, CONTROL_POINT_TOL_M),
                    "{label}: segment {s} sample {x:?} outside {b:?}"
                );
                assert!(norm(x.velocity_mps) <= v_tol, "{label}: segment {s} {x:?}");
                assert!(
                    norm(x.acceleration_mps2) <= a_tol,
                    "{label}: segment {s} {x:?}"
                );
            }
        }
        let tol_v = CONTINUITY_TOL * (1.0 + v_max);
        let tol_a = CONTINUITY_TOL * (1.0 + a_max);
        for (s, w) in traj.segments.windows(2).enumerate() {
            let a = w[0].eval_local(w[0].duration_s);
            let b = w[1].eval_local(0.0);
            assert!(
                close(a.position_m, b.position_m, CONTINUITY_TOL),
                "{label}: joint {s}"
            );
            assert!(
                close(a.velocity_mps, b.velocity_mps, tol_v),
                "{label}: joint {s}"
            );
            assert!(
                close(a.acceleration_mps2, b.acceleration_mps2, tol_a),
                "{label}: joint {s} {a:?} {b:?}"
            );
        }
        let first = traj.eval(0.0);
        let last = traj.eval(traj.duration_s());
        for (x, st, what) in [(first, &req.start, "start"), (last, &req.goal, "goal")] {
            assert!(
                close(x.position_m, st.position_m, CONTINUITY_TOL),
                "{label}: {what}"
            );
            assert!(
                close(x.velocity_mps, st.velocity_mps, tol_v),
                "{label}: {what}"
            );
            assert!(
                close(x.acceleration_mps2, st.acceleration_mps2, tol_a),
                "{label}: {what}"
            );
        }
        for x in traj.samples(0.01) {
            assert!(norm(x.velocity_mps) <= v_tol, "{label}: {x:?}");
            assert!(norm(x.acceleration_mps2) <= a_tol, "{label}: {x:?}");
        }
        assert!(
            stats.qp_solves >= 3 && stats.attempts >= 1,
            "{label}: {stats:?}"
        );
        assert!(
            stats.cost.is_finite() && stats.cost >= 0.0,
            "{label}: {stats:?}"
        );
    }

    /// The naive rest-to-rest alternative: stop at every overlap centre, each segment's
    /// control points `w_i, w_i, w_i, w_{i+1} … w_{i+1}` (zero velocity and acceleration at
    /// both ends), on the given durations; `None` unless it satisfies the QP's per-axis
    /// limits (the cube `limit/√3`).
    fn naive_alternative(req: &TrajectoryRequest<'_>, durations_s: &[f64]) -> Option<Trajectory> {
        let n = req.degree;
        let mut w = vec![req.start.position_m];
        for pair in req.boxes.windows(2) {
            w.push(pair[0].intersection(&pair[1])?.centre());
        }
        w.push(req.goal.position_m);
        let segments: Vec<Segment> = durations_s
            .iter()
            .enumerate()
            .map(|(i, &duration_s)| Segment {
                duration_s,
                control_points_m: (0..=n)
                    .map(|j| if j < 3 { w[i] } else { w[i + 1] })
                    .collect(),
            })
            .collect();
        let cube_v = req.v_max_mps / 3f64.sqrt();
        let cube_a = req.a_max_mps2 / 3f64.sqrt();
        for seg in &segments {
            for (k, lim) in [(1, cube_v), (2, cube_a)] {
                for c in bezier::derivative_control_points(&seg.control_points_m, seg.duration_s, k)
                {
                    if c.iter().any(|x| x.abs() > lim) {
                        return None;
                    }
                }
            }
        }
        Some(Trajectory { segments })
    }

    /// The QP's optimum is no worse than the naive feasible alternative on the same
    /// durations (stretched until the naive one is feasible).
    fn compare_with_naive(req: &TrajectoryRequest<'_>, label: &str) {
        let base = allocate_durations(req);
        let mut scale = 1.0;
        let (layout, naive) = loop {
            let layout = Layout::new(req, &base, scale, QP_SHRINK_M);
            if let Some(naive) = naive_alternative(req, &layout.durations_s) {
                break (layout, naive);
            }
            scale *= STRETCH_FACTOR;
            assert!(scale < 1e4, "{label}: naive never feasible");
        };
        let mut stats = TrajectoryStats::default();
        let traj = match Qp::new(req, &layout).solve(req, true, &mut stats) {
            Ok(Solve::Solved(t)) => t,
            Ok(_) => panic!("{label}: QP failed where the naive curve is feasible"),
            Err(e) => panic!("{label}: {e}"),
        };
        assert!(verify(req, &layout, &traj).is_ok(), "{label}");
        let k = order(req.objective);
        let (qp, nv) = (cost(&traj, k), cost(&naive, k));
        assert!(
            qp <= nv * (1.0 + 1e-6) + 1e-12,
            "{label}: cost {qp} > naive {nv}"
        );
    }

    #[test]
    fn random_corridors_rest_to_rest() {
        let mut rng = Rng(SplitMix64::new(7));
        for case in 0..72 {
            let count = 2 + rng.below(29);
            let boxes = random_chain(&mut rng, count);
            let start = State::at_rest(point_in(&mut rng, &boxes[0]));
            let goal = State::at_rest(point_in(&mut rng, &boxes[count - 1]));
            let mut req = request(&boxes, start, goal);
            req.degree = 5 + case % 3;
            req.objective = if (case / 3) % 2 == 0 {
                Objective::MinimumJerk
            } else {
                Objective::MinimumSnap
            };
            req.v_max_mps = rng.uniform(1.0, 4.0);
            req.a_max_mps2 = rng.uniform(1.0, 5.0);
            let label = format!("case {case}: {req:?}");
            let (traj, stats) = fit(&req).unwrap_or_else(|e| panic!("{label}: {e}"));
            check(&req, &traj, &stats, &label);
            assert!(
                !stats.added_start_segment && !stats.added_goal_segment,
                "{label}"
            );
            compare_with_naive(&req, &label);
        }
    }

    #[test]
    fn random_corridors_with_moving_start_and_goal() {
        let mut rng = Rng(SplitMix64::new(11));
        let mut added = 0;
        for case in 0..72 {
            let count = 2 + rng.below(29);
            let boxes = random_chain(&mut rng, count);
            let (v_max, a_max) = (rng.uniform(1.0, 4.0), rng.uniform(1.0, 5.0));
            let p0 = point_in(&mut rng, &boxes[0]);
            let start = moving_state(&mut rng, p0, &boxes[0], v_max, a_max);
            let pg = point_in(&mut rng, &boxes[count - 1]);
            let goal = if case % 2 == 0 {
                moving_state(&mut rng, pg, &boxes[count - 1], v_max, a_max)
            } else {
                State::at_rest(pg)
            };
            let mut req = request(&boxes, start, goal);
            req.degree = 5 + case % 3;
            req.objective = if (case / 3) % 2 == 0 {
                Objective::MinimumJerk
            } else {
                Objective::MinimumSnap
            };
            req.v_max_mps = v_max;
            req.a_max_mps2 = a_max;
            let label = format!("case {case}: {req:?}");
            let (traj, stats) = fit(&req).unwrap_or_else(|e| panic!("{label}: {e}"));
            check(&req, &traj, &stats, &label);
            added += usize::from(stats.added_start_segment || stats.added_goal_segment);
        }
        assert!(added > 0, "no case exercised an extra boundary segment");
    }

    /// A long box along y with the start 20 cm from its +x wall, moving at that wall (the
    /// braking distance at the per-axis deceleration bound is 7 cm).
    fn wall_case() -> (Vec<Aabb>, State) {
        let boxes = vec![
            Aabb::new([-0.2, -0.2, -0.2], [0.3, 5.0, 0.2]),
            Aabb::new([-1.0, 4.5, -1.0], [1.0, 7.0, 1.0]),
        ];
        let start = State {
            position_m: [0.1, 0.0, 0.0],
            velocity_mps: [0.5, 0.0, 0.0],
            acceleration_mps2: [0.0; 3],
        };
        (boxes, start)
    }

    #[test]
    fn start_velocity_at_near_wall_adds_start_segment() {
        let (boxes, start) = wall_case();
        for degree in 5..=7 {
            for objective in [Objective::MinimumJerk, Objective::MinimumSnap] {
                let mut req = request(&boxes, start, State::at_rest([0.0, 6.0, 0.5]));
                req.degree = degree;
                req.objective = objective;
                let label = format!("{req:?}");
                let (traj, stats) = fit(&req).unwrap_or_else(|e| panic!("{label}: {e}"));
                assert!(stats.added_start_segment, "{label}: {stats:?}");
                check(&req, &traj, &stats, &label);
            }
        }
    }

    #[test]
    fn goal_velocity_out_of_last_box_adds_goal_segment() {
        let (boxes, start) = wall_case();
        // Reverse the corridor: arrive at the wall case's start, moving away from the wall
        // (time-reversed, the goal velocity points back at it).
        let rev: Vec<Aabb> = boxes.iter().rev().copied().collect();
        let goal = State {
            velocity_mps: start.velocity_mps.map(|v| -v),
            ..start
        };
        let req = request(&rev, State::at_rest([0.0, 6.0, 0.5]), goal);
        let (traj, stats) = fit(&req).unwrap_or_else(|e| panic!("{req:?}: {e}"));
        assert!(stats.added_goal_segment, "{stats:?}");
        check(&req, &traj, &stats, "goal segment");
    }

    #[test]
    fn fast_start_along_an_axis_beyond_the_cube_bound_is_feasible() {
        // 0.9 v_max along x exceeds v_max/√3 on that axis; the first segment's inscribed box
        // is stretched to contain it.
        let boxes = vec![Aabb::new([-1.0, -1.0, -1.0], [30.0, 1.0, 1.0])];
        let start = State {
            position_m: [0.0; 3],
            velocity_mps: [1.8, 0.0, 0.0],
            acceleration_mps2: [0.0; 3],
        };
        let req = request(&boxes, start, State::at_rest([25.0, 0.0, 0.0]));
        let (traj, stats) = fit(&req).unwrap_or_else(|e| panic!("{e}"));
        check(&req, &traj, &stats, "fast start");
    }

    #[test]
    fn single_box_min_jerk_matches_the_closed_form_quintic() {
        // Rest to rest over distance L in time T, the minimum-jerk curve is the quintic
        // L(10s³ − 15s⁴ + 6s⁵) with cost 720 L²/T⁵; degree 5 can only be that.
        let boxes = vec![Aabb::new([-1.0, -1.0, -1.0], [5.0, 4.0, 3.0])];
        let (p0, p1) = ([0.0, 0.0, 0.0], [4.0, 3.0, 2.0]);
        let l2 = 16.0 + 9.0 + 4.0;
        for degree in 5..=7 {
            let mut req = request(&boxes, State::at_rest(p0), State::at_rest(p1));
            req.degree = degree;
            let (traj, stats) = fit(&req).unwrap_or_else(|e| panic!("{e}"));
            check(&req, &traj, &stats, "single box");
            let t = traj.duration_s();
            let expected = 720.0 * l2 / t.powi(5);
            assert!(
                stats.cost >= expected * (1.0 - 1e-6),
                "{stats:?} vs {expected}"
            );
            if degree == 5 {
                assert!(
                    (stats.cost - expected).abs() <= 1e-6 * expected,
                    "{stats:?}"
                );
            }
        }
    }

    #[test]
    fn start_at_wall_with_tiny_acceleration_is_infeasible() {
        let boxes = vec![
            Aabb::new([-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]),
            Aabb::new([0.5, -1.0, -1.0], [3.0, 1.0, 1.0]),
        ];
        let start = State {
            position_m: [0.0, 0.99, 0.0],
            velocity_mps: [0.0, 1.0, 0.0],
            acceleration_mps2: [0.0; 3],
        };
        let mut req = request(&boxes, start, State::at_rest([2.0, 0.0, 0.0]));
        req.a_max_mps2 = 0.01;
        req.max_attempts = 3;
        assert_eq!(fit(&req), Err(TrajectoryError::Infeasible { attempts: 4 }));
    }

    #[test]
    fn past_deadline_is_reported() {
        let boxes = vec![Aabb::new([-1.0; 3], [1.0; 3])];
        let mut req = request(&boxes, State::at_rest([0.0; 3]), State::at_rest([0.5; 3]));
        req.deadline = Some(Instant::now());
        assert_eq!(fit(&req), Err(TrajectoryError::DeadlineExceeded));
    }

    fn field_of(r: Result<(Trajectory, TrajectoryStats), TrajectoryError>) -> &'static str {
        match r {
            Err(TrajectoryError::InvalidRequest { field, .. }) => field,
            other => panic!("expected InvalidRequest, got {other:?}"),
        }
    }

    #[test]
    fn rejects_invalid_requests_naming_the_field() {
        let boxes = vec![
            Aabb::new([-1.0; 3], [1.0; 3]),
            Aabb::new([0.5, -1.0, -1.0], [3.0, 1.0, 1.0]),
        ];
        let ok = request(
            &boxes,
            State::at_rest([0.0; 3]),
            State::at_rest([2.0, 0.0, 0.0]),
        );
        assert!(fit(&ok).is_ok());

        let mut r = ok;
        r.boxes = &[];
        assert_eq!(field_of(fit(&r)), "boxes");
        let inverted = [Aabb::new([1.0; 3], [-1.0; 3])];
        r.boxes = &inverted;
        assert_eq!(field_of(fit(&r)), "boxes");
        let apart = [
            Aabb::new([-1.0; 3], [1.0; 3]),
            Aabb::new([2.0; 3], [3.0; 3]),
        ];
        r.boxes = &apart;
        assert_eq!(field_of(fit(&r)), "boxes");
        let nan_box = [Aabb::new([f64::NAN, -1.0, -1.0], [1.0; 3])];
        r.boxes = &nan_box;
        assert_eq!(field_of(fit(&r)), "boxes");

        for degree in [0, 4, 8] {
            let mut r = ok;
            r.degree = degree;
            assert_eq!(field_of(fit(&r)), "degree");
        }
        for bad in [0.0, -1.0, f64::NAN, f64::INFINITY] {
            let mut r = ok;
            r.v_max_mps = bad;
            assert_eq!(field_of(fit(&r)), "v_max_mps");
            let mut r = ok;
            r.a_max_mps2 = bad;
            assert_eq!(field_of(fit(&r)), "a_max_mps2");
        }
        let mut r = ok;
        r.max_attempts = MAX_ATTEMPTS_LIMIT + 1;
        assert_eq!(field_of(fit(&r)), "max_attempts");

        let mut r = ok;
        r.start.position_m[1] = f64::NAN;
        assert_eq!(field_of(fit(&r)), "start.position_m");
        let mut r = ok;
        r.start.velocity_mps[2] = f64::NAN;
        assert_eq!(field_of(fit(&r)), "start.velocity_mps");
        let mut r = ok;
        r.goal.acceleration_mps2[0] = f64::INFINITY;
        assert_eq!(field_of(fit(&r)), "goal.acceleration_mps2");

        let mut r = ok;
        r.start.velocity_mps = [2.1, 0.0, 0.0];
        assert_eq!(field_of(fit(&r)), "start.velocity_mps");
        let mut r = ok;
        r.start.velocity_mps = [1.5, 1.5, 0.0]; // each axis below, the norm above v_max
        assert_eq!(field_of(fit(&r)), "start.velocity_mps");
        let mut r = ok;
        r.goal.acceleration_mps2 = [0.0, 0.0, 3.5];
        assert_eq!(field_of(fit(&r)), "goal.acceleration_mps2");
        let mut r = ok;
        r.start.position_m = [1.5, 0.0, 0.0];
        assert_eq!(field_of(fit(&r)), "start.position_m");
        let mut r = ok;
        r.goal.position_m = [0.0, 0.0, 0.0];
        assert_eq!(field_of(fit(&r)), "goal.position_m");
    }

    #[test]
    fn trapezoid_times_are_monotone_and_consistent() {
        for (length, u0, u1) in [
            (10.0, 0.0, 0.0),
            (0.3, 0.0, 0.0),
            (10.0, 0.8, 0.2),
            (0.01, 1.0, 0.0),
        ] {
            let p = Trapezoid::new(length, 1.0, 0.5, u0, u1);
            let mut prev = 0.0;
            for i in 0..=100 {
                let t = p.time_at(length * i as f64 / 100.0);
                assert!(
                    t >= prev - 1e-12 && t.is_finite(),
                    "{p:?} at {i}: {t} < {prev}"
                );
                prev = t;
            }
            assert!((p.time_at(length) - p.t_total).abs() < 1e-9, "{p:?}");
            // Never faster than the cruise speed.
            assert!(p.t_total >= length / 1.0 - 1e-12, "{p:?}");
        }
        let p = Trapezoid::new(10.0, 1.0, 0.5, 0.0, 0.0);
        assert!((p.time_at(5.0) - 0.5 * p.t_total).abs() < 1e-9);
        // 2 s to reach 1 m/s over 1 m, 8 m cruising, 2 s braking over the last metre.
        assert!((p.t_total - 12.0).abs() < 1e-9, "{p:?}");
    }

    #[test]
    fn inscribed_bounds_stay_on_the_sphere() {
        let b = inscribed_bounds(2.0, &[]).unwrap_or_default();
        assert!((norm(b) - 2.0).abs() < 1e-12 && (b[0] - b[1]).abs() < 1e-15);
        let b = inscribed_bounds(2.0, &[[1.8, 0.0, -0.3]]).unwrap_or_default();
        assert!((norm(b) - 2.0).abs() < 1e-12 && b[0] >= 1.8 && b[2] >= 0.3);
        assert!(inscribed_bounds(2.0, &[[1.9, 0.0, 0.0], [0.0, 1.9, 0.0]]).is_none());
    }

    /// `cargo test --release -p canopy-server --lib plan::traj::tests::timing -- --ignored
    /// --nocapture`
    #[test]
    #[ignore = "timing report, not a check"]
    fn timing_30_box_chain() {
        let mut rng = Rng(SplitMix64::new(99));
        let mut times = Vec::new();
        for case in 0..40 {
            let boxes = random_chain(&mut rng, 30);
            let start = State::at_rest(point_in(&mut rng, &boxes[0]));
            let goal = State::at_rest(point_in(&mut rng, &boxes[29]));
            let mut req = request(&boxes, start, goal);
            req.objective = if case % 2 == 0 {
                Objective::MinimumJerk
            } else {
                Objective::MinimumSnap
            };
            let t = Instant::now();
            let r = fit(&req);
            let dt = t.elapsed().as_secs_f64() * 1e3;
            let stats = r.map(|(_, s)| s);
            println!("case {case}: {dt:.2} ms {stats:?}");
            times.push(dt);
        }
        times.sort_by(f64::total_cmp);
        println!(
            "30 boxes, degree 5: median {:.2} ms, p90 {:.2} ms, max {:.2} ms",
            times[times.len() / 2],
            times[times.len() * 9 / 10],
            times[times.len() - 1]
        );
    }
}
