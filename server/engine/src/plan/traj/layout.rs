//! The segments of one attempt: extra start and goal segments where the boundary states
//! need them, the QP's shrunk position bounds, and the per-axis boxes that bound the
//! derivative control points inside the Euclidean limits.

use super::TrajectoryRequest;
use crate::plan::{Aabb, State};

/// The initial amount (m) by which the QP's boxes are shrunk inside the request's boxes.
pub(super) const QP_SHRINK_M: f64 = 1e-6;
/// The shortest duration (s) of an inserted start or goal segment.
pub const MIN_EXTRA_SEGMENT_S: f64 = 1e-3;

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
pub(super) struct Layout {
    /// The request's box each segment must stay in (verification).
    pub(super) boxes: Vec<Aabb>,
    pub(super) durations_s: Vec<f64>,
    /// The QP's (shrunk) position bounds per segment, world metres.
    pub(super) lo_m: Vec<[f64; 3]>,
    pub(super) hi_m: Vec<[f64; 3]>,
    /// Per-axis bounds on the velocity and acceleration control points per segment.
    pub(super) v_bound: Vec<[f64; 3]>,
    pub(super) a_bound: Vec<[f64; 3]>,
    pub(super) added_start: bool,
    pub(super) added_goal: bool,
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
    pub(super) fn new(
        req: &TrajectoryRequest<'_>,
        base_s: &[f64],
        scale: f64,
        shrink_m: f64,
    ) -> Layout {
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::plan::traj::norm;

    #[test]
    fn inscribed_bounds_stay_on_the_sphere() {
        let b = inscribed_bounds(2.0, &[]).unwrap_or_default();
        assert!((norm(b) - 2.0).abs() < 1e-12 && (b[0] - b[1]).abs() < 1e-15);
        let b = inscribed_bounds(2.0, &[[1.8, 0.0, -0.3]]).unwrap_or_default();
        assert!((norm(b) - 2.0).abs() < 1e-12 && b[0] >= 1.8 && b[2] >= 0.3);
        assert!(inscribed_bounds(2.0, &[[1.9, 0.0, 0.0], [0.0, 1.9, 0.0]]).is_none());
    }
}
