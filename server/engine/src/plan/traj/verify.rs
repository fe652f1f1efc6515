//! Verification of a solved QP: nothing is clamped after solving, so every solution is
//! checked against its boxes, the limits and the boundary states before it is returned.

use super::{distance, norm, Layout, TrajectoryRequest};
use crate::plan::{bezier, Sample, Segment, State, Trajectory};

/// How far (m) a returned control point may lie outside its box.
pub(super) const CONTROL_POINT_TOL_M: f64 = 1e-7;
/// Relative tolerance on the velocity and acceleration limits in verification.
pub(super) const LIMIT_REL_TOL: f64 = 1e-6;
/// Tolerance on continuity and boundary states: metres for position, and
/// `CONTINUITY_TOL * (1 + limit)` for velocity and acceleration.
pub(super) const CONTINUITY_TOL: f64 = 1e-6;

/// Why a solution failed verification: a control point outside its box (the next attempt
/// shrinks the QP's boxes further) or any other check, with the first check that failed.
pub(super) enum Failure {
    Box(String),
    Other(String),
}

/// Checks `traj` against `layout`'s boxes, the Euclidean limits (on the derivative control
/// points, which bounds the whole curve), the boundary states and continuity at joints.
pub(super) fn verify(
    req: &TrajectoryRequest<'_>,
    layout: &Layout,
    traj: &Trajectory,
) -> Result<(), Failure> {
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
    let check = |what: &str, p: &Sample, s: &State| -> Result<(), Failure> {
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
