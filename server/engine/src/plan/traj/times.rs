//! Time allocation: a trapezoidal speed profile along the corridor's polyline, cut into one
//! duration per box.

use super::{distance, norm, TrajectoryRequest};

/// The shortest duration (s) the time allocation gives a segment.
pub const MIN_SEGMENT_S: f64 = 0.02;

/// The share of the per-axis-safe speed `v_max/√3` the profile cruises at. A Bézier
/// curve's velocity control points must stay within the bound, so its speed cannot follow
/// the profile's corners: at the full speed and acceleration the first QP was infeasible in
/// most forests, and the re-solve after a ×1.3 stretch cost more time and gave a slower
/// trajectory than these margins do (see `server/benches/README.md`, the planner).
pub(super) const SPEED_MARGIN: f64 = 0.9;
/// The share of the per-axis-safe acceleration `a_max/√3` the profile speeds up and
/// brakes at (the curve's acceleration starts from the start state's and is continuous).
pub(super) const ACCEL_MARGIN: f64 = 0.5;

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
/// goal (see the [formulation](super)).
pub(super) fn allocate_durations(req: &TrajectoryRequest<'_>) -> Vec<f64> {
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
    let v = SPEED_MARGIN * req.v_max_mps / 3f64.sqrt();
    let a = ACCEL_MARGIN * req.a_max_mps2 / 3f64.sqrt();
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

#[cfg(test)]
mod tests {
    use super::*;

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
}
