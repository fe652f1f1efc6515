//! Bernstein/Bézier math for the trajectory QP ([`traj`](super::traj)): evaluation with
//! time derivatives, derivative control points, and the Bernstein-form Hessian of the
//! squared-derivative energy; plus evaluation of whole [`Trajectory`]s.
//!
//! A segment of degree `n` has `n + 1` control points `p[0..=n]` in metres and lives on local
//! time `t ∈ [0, T]` (`T = duration_s`), with `u = t / T`:
//! `p(t) = Σ_i p[i] B_{n,i}(u)`, `B_{n,i}(u) = C(n,i) u^i (1-u)^(n-i)`.
//! Its `k`-th time derivative is again a Bézier curve, of degree `n - k`, whose control points
//! are `n!/(n-k)! / T^k · Δ^k p` (`Δ` the forward difference, `Δp[i] = p[i+1] - p[i]`).
//!
//! Every function here is total: empty inputs, `k > n` and other edge cases give documented
//! values instead of panics.

use nalgebra::DMatrix;

use super::types::{Sample, Segment, Trajectory};

/// The most samples [`Trajectory::samples`] returns, the endpoints included.
pub const MAX_SAMPLES: usize = 1_000_001;

/// The binomial coefficient `C(n, k)` as `f64` (0 when `k > n`). Exact for the small degrees
/// used here.
pub fn binomial(n: usize, k: usize) -> f64 {
    if k > n {
        return 0.0;
    }
    let k = k.min(n - k);
    (0..k).fold(1.0, |acc, i| acc * (n - i) as f64 / (i + 1) as f64)
}

/// The falling factorial `n! / (n - k)!` as `f64` (0 when `k > n`): the factor a `k`-th
/// derivative brings out of a degree-`n` Bézier curve on `[0, 1]`.
pub fn falling_factorial(n: usize, k: usize) -> f64 {
    if k > n {
        return 0.0;
    }
    ((n - k + 1)..=n).fold(1.0, |acc, i| acc * i as f64)
}

/// The `k`-th forward differences `Δ^k p` (length `len - k`; empty when `k >= len`).
pub fn forward_differences(points: &[[f64; 3]], k: usize) -> Vec<[f64; 3]> {
    let mut d = points.to_vec();
    for _ in 0..k {
        if d.is_empty() {
            break;
        }
        d = d
            .windows(2)
            .map(|w| std::array::from_fn(|a| w[1][a] - w[0][a]))
            .collect();
    }
    d
}

/// The control points of the `k`-th time derivative of the Bézier curve with control points
/// `control_points_m` over `[0, duration_s]`: `n!/(n-k)! / T^k · Δ^k p`, in m/s^k.
///
/// The result has `n + 1 - k` points; it is empty when `k > n` (the derivative is zero).
/// `k = 0` returns the control points themselves. `duration_s` should be positive and finite;
/// otherwise the values are non-finite (no panic).
pub fn derivative_control_points(
    control_points_m: &[[f64; 3]],
    duration_s: f64,
    k: usize,
) -> Vec<[f64; 3]> {
    let Some(n) = control_points_m.len().checked_sub(1) else {
        return Vec::new();
    };
    if k > n {
        return Vec::new();
    }
    let scale = falling_factorial(n, k) / duration_s.powi(k as i32);
    let mut d = forward_differences(control_points_m, k);
    for p in &mut d {
        for v in p.iter_mut() {
            *v *= scale;
        }
    }
    d
}

/// The value at `u ∈ [0, 1]` of the Bézier curve on `[0, 1]` with control points `points`
/// (Bernstein form; zero for an empty slice).
pub fn bernstein_value(points: &[[f64; 3]], u: f64) -> [f64; 3] {
    let Some(n) = points.len().checked_sub(1) else {
        return [0.0; 3];
    };
    let v = 1.0 - u;
    let mut out = [0.0; 3];
    // B_{n,i}(u) = C(n,i) u^i v^(n-i), accumulated with running powers.
    let mut u_pow = 1.0;
    for (i, p) in points.iter().enumerate() {
        let b = binomial(n, i) * u_pow * v.powi((n - i) as i32);
        for a in 0..3 {
            out[a] += b * p[a];
        }
        u_pow *= u;
    }
    out
}

/// Position, velocity and acceleration of the Bézier curve with control points
/// `control_points_m` (degree `len - 1`) at local time `t_s`, over the local interval
/// `[0, duration_s]`. `t_s` is used as given (values outside `[0, duration_s]` extrapolate the
/// polynomial); the returned [`Sample::t_s`] is `t_s`.
///
/// An empty slice gives zeros. `duration_s` should be positive and finite; otherwise the
/// derivatives are non-finite (no panic).
pub fn evaluate(control_points_m: &[[f64; 3]], duration_s: f64, t_s: f64) -> Sample {
    let u = t_s / duration_s;
    let vel = derivative_control_points(control_points_m, duration_s, 1);
    let acc = derivative_control_points(control_points_m, duration_s, 2);
    Sample {
        t_s,
        position_m: bernstein_value(control_points_m, u),
        velocity_mps: bernstein_value(&vel, u),
        acceleration_mps2: bernstein_value(&acc, u),
    }
}

/// The Gram matrix of the Bernstein polynomials of degree `m` on `[0, 1]`:
/// `G_ij = ∫_0^1 B_{m,i} B_{m,j} du = C(m,i) C(m,j) / ((2m+1) C(2m, i+j))`.
pub fn bernstein_gram(m: usize) -> DMatrix<f64> {
    DMatrix::from_fn(m + 1, m + 1, |i, j| {
        binomial(m, i) * binomial(m, j) / ((2 * m + 1) as f64 * binomial(2 * m, i + j))
    })
}

/// The weight of `p[i + j]` in the `k`-th forward difference `(Δ^k p)[i]`:
/// `(-1)^(k-j) C(k, j)` (0 when `j > k`).
pub fn forward_difference_weight(k: usize, j: usize) -> f64 {
    if j > k {
        return 0.0;
    }
    let sign = if (k - j).is_multiple_of(2) { 1.0 } else { -1.0 };
    sign * binomial(k, j)
}

/// The `k`-th forward-difference matrix `Δ_k` for `n + 1` points: `(n + 1 - k) × (n + 1)`,
/// row `i` holding `(-1)^(k-j) C(k, j)` in column `i + j`. Empty (0 rows) when `k > n`.
pub fn forward_difference_matrix(n: usize, k: usize) -> DMatrix<f64> {
    let rows = (n + 1).saturating_sub(k);
    DMatrix::from_fn(rows, n + 1, |i, c| {
        if c < i {
            return 0.0;
        }
        forward_difference_weight(k, c - i)
    })
}

/// The Bernstein-form Hessian `H` of the `k`-th derivative energy of one axis of a degree-`n`
/// segment: for control coordinates `c` (length `n + 1`) and duration `T`,
/// `∫_0^T (d^k p/dt^k)^2 dt = T^(1-2k) · cᵀ H c`, with
/// `H = (n!/(n-k)!)^2 Δ_kᵀ G Δ_k` and `G` the [`bernstein_gram`] matrix of degree `n - k`.
///
/// `H` is symmetric positive semi-definite, `(n + 1) × (n + 1)`; it is zero when `k > n`.
pub fn derivative_energy_hessian(n: usize, k: usize) -> DMatrix<f64> {
    if k > n {
        return DMatrix::zeros(n + 1, n + 1);
    }
    let d = forward_difference_matrix(n, k);
    let g = bernstein_gram(n - k);
    let f = falling_factorial(n, k);
    let mut h = d.transpose() * g * d * (f * f);
    // Symmetrise exactly so callers can read either triangle.
    for i in 0..=n {
        for j in (i + 1)..=n {
            let s = 0.5 * (h[(i, j)] + h[(j, i)]);
            h[(i, j)] = s;
            h[(j, i)] = s;
        }
    }
    h
}

impl Segment {
    /// Position, velocity and acceleration at local time `t_s` (see [`evaluate`]).
    pub fn eval_local(&self, t_s: f64) -> Sample {
        evaluate(&self.control_points_m, self.duration_s, t_s)
    }
}

impl Trajectory {
    /// Total duration in seconds: the sum of the segments' durations (0 when empty).
    pub fn duration_s(&self) -> f64 {
        self.segments.iter().map(|s| s.duration_s).sum()
    }

    /// The state at `t_s` seconds from the start. `t_s` is clamped into
    /// `[0, duration_s()]` (NaN counts as 0); at a joint the later segment is used. `None`
    /// for an empty trajectory.
    pub fn eval(&self, t_s: f64) -> Option<Sample> {
        let total = self.duration_s();
        let t = if t_s.is_nan() {
            0.0
        } else {
            t_s.clamp(0.0, total.max(0.0))
        };
        let mut start = 0.0;
        let last = self.segments.len().saturating_sub(1);
        for (i, seg) in self.segments.iter().enumerate() {
            if t < start + seg.duration_s || i == last {
                let local = (t - start).clamp(0.0, seg.duration_s.max(0.0));
                let mut s = seg.eval_local(local);
                s.t_s = t;
                return Some(s);
            }
            start += seg.duration_s;
        }
        None
    }

    /// Samples at `t = 0, dt, 2 dt, …` and at `t = duration_s()` (always both ends; a
    /// zero-length trajectory gives the single sample at 0, an empty one none). When `dt_s`
    /// is not positive and finite, or would give more than [`MAX_SAMPLES`] samples, the step
    /// is enlarged to `duration / (MAX_SAMPLES - 1)`.
    pub fn samples(&self, dt_s: f64) -> Vec<Sample> {
        let total = self.duration_s();
        if total.is_nan() || total <= 0.0 {
            return self.eval(0.0).into_iter().collect();
        }
        let min_dt = total / (MAX_SAMPLES - 1) as f64;
        let dt = if dt_s.is_finite() && dt_s >= min_dt {
            dt_s
        } else {
            min_dt
        };
        let steps = (total / dt).ceil();
        let count = if steps.is_finite() && steps >= 1.0 {
            (steps as usize).min(MAX_SAMPLES - 1)
        } else {
            1
        };
        let mut out = Vec::with_capacity(count + 1);
        // Walk the segments alongside the times instead of searching per sample.
        let mut seg_i = 0;
        let mut seg_start = 0.0;
        for j in 0..=count {
            let t = if j == count {
                total
            } else {
                (j as f64 * dt).min(total)
            };
            while seg_i + 1 < self.segments.len()
                && t >= seg_start + self.segments[seg_i].duration_s
            {
                seg_start += self.segments[seg_i].duration_s;
                seg_i += 1;
            }
            let seg = &self.segments[seg_i];
            let local = (t - seg_start).clamp(0.0, seg.duration_s.max(0.0));
            let mut s = seg.eval_local(local);
            s.t_s = t;
            out.push(s);
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    use crate::plan::worlds::SplitMix64;

    /// The worlds' seeded generator, with the draws these tests need.
    struct Rng(SplitMix64);
    impl Rng {
        fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
            self.0.uniform(lo, hi)
        }
        fn points(&mut self, count: usize) -> Vec<[f64; 3]> {
            (0..count)
                .map(|_| std::array::from_fn(|_| self.uniform(-3.0, 3.0)))
                .collect()
        }
    }

    /// The textbook de Casteljau evaluation, used as the naive reference.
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

    fn close(a: [f64; 3], b: [f64; 3], tol: f64) -> bool {
        (0..3).all(|i| (a[i] - b[i]).abs() <= tol * (1.0 + b[i].abs()))
    }

    #[test]
    fn evaluation_matches_de_casteljau() {
        let mut rng = Rng(SplitMix64::new(1));
        for case in 0..300 {
            let n = 1 + case % 9;
            let cp = rng.points(n + 1);
            let t_total = rng.uniform(0.05, 5.0);
            let t = rng.uniform(0.0, t_total);
            let s = evaluate(&cp, t_total, t);
            let r = de_casteljau(&cp, t / t_total);
            assert!(close(s.position_m, r, 1e-12), "case {case}: {s:?} vs {r:?}");
        }
    }

    #[test]
    fn derivatives_match_numeric_differentiation() {
        let mut rng = Rng(SplitMix64::new(2));
        for case in 0..200 {
            let n = 2 + case % 6;
            let cp = rng.points(n + 1);
            let t_total = rng.uniform(0.5, 4.0);
            let t = rng.uniform(0.1 * t_total, 0.9 * t_total);
            let h = 1e-4 * t_total;
            let pos = |t: f64| de_casteljau(&cp, t / t_total);
            let (pm, p0, pp) = (pos(t - h), pos(t), pos(t + h));
            let v_num: [f64; 3] = std::array::from_fn(|a| (pp[a] - pm[a]) / (2.0 * h));
            let a_num: [f64; 3] = std::array::from_fn(|a| (pp[a] - 2.0 * p0[a] + pm[a]) / (h * h));
            let s = evaluate(&cp, t_total, t);
            let scale_v = 1.0 / t_total;
            let scale_a = scale_v * scale_v;
            assert!(
                close(s.velocity_mps, v_num, 1e-6 * (1.0 + scale_v)),
                "case {case}: v {:?} vs {v_num:?}",
                s.velocity_mps
            );
            assert!(
                close(s.acceleration_mps2, a_num, 1e-3 * (1.0 + scale_a)),
                "case {case}: a {:?} vs {a_num:?}",
                s.acceleration_mps2
            );
        }
    }

    #[test]
    fn derivative_control_points_edge_cases() {
        let cp = [[1.0, 2.0, 3.0], [2.0, 2.0, 5.0]];
        assert_eq!(derivative_control_points(&cp, 2.0, 0), cp.to_vec());
        assert_eq!(
            derivative_control_points(&cp, 2.0, 1),
            vec![[0.5, 0.0, 1.0]]
        );
        assert!(derivative_control_points(&cp, 2.0, 2).is_empty());
        assert!(derivative_control_points(&[], 2.0, 1).is_empty());
        let s = evaluate(&[], 1.0, 0.5);
        assert_eq!(s.position_m, [0.0; 3]);
    }

    /// Composite Gauss-Legendre (5 nodes) quadrature of `f` over `[0, t]`.
    fn quadrature(f: impl Fn(f64) -> f64, t: f64, pieces: usize) -> f64 {
        const X: [f64; 5] = [
            -0.906_179_845_938_664,
            -0.538_469_310_105_683,
            0.0,
            0.538_469_310_105_683,
            0.906_179_845_938_664,
        ];
        const W: [f64; 5] = [
            0.236_926_885_056_189,
            0.478_628_670_499_366,
            0.568_888_888_888_889,
            0.478_628_670_499_366,
            0.236_926_885_056_189,
        ];
        let h = t / pieces as f64;
        (0..pieces)
            .map(|p| {
                let mid = (p as f64 + 0.5) * h;
                X.iter()
                    .zip(W)
                    .map(|(x, w)| w * f(mid + 0.5 * h * x))
                    .sum::<f64>()
                    * 0.5
                    * h
            })
            .sum()
    }

    #[test]
    fn hessian_matches_quadrature_of_squared_derivative() {
        let mut rng = Rng(SplitMix64::new(3));
        for case in 0..120 {
            let n = 5 + case % 3;
            let k = 3 + (case / 3) % 2;
            let t_total = rng.uniform(0.2, 4.0);
            let cp = rng.points(n + 1);
            let dk = derivative_control_points(&cp, t_total, k);
            let h = derivative_energy_hessian(n, k);
            for axis in 0..3 {
                let c = nalgebra::DVector::from_iterator(n + 1, cp.iter().map(|p| p[axis]));
                let qp = t_total.powi(1 - 2 * k as i32) * (c.transpose() * &h * &c)[(0, 0)];
                let f = |t: f64| {
                    let v = bernstein_value(&dk, t / t_total)[axis];
                    v * v
                };
                let num = quadrature(f, t_total, 8);
                assert!(
                    (qp - num).abs() <= 1e-9 * (1.0 + num.abs()),
                    "case {case} n={n} k={k} T={t_total} axis {axis}: {qp} vs {num}"
                );
            }
        }
    }

    #[test]
    fn hessian_is_symmetric_and_kills_low_degree_polynomials() {
        for n in 5..=7 {
            for k in 3..=4 {
                let h = derivative_energy_hessian(n, k);
                assert_eq!(h, h.transpose());
                // Control coordinates of u^j (j < k) give zero energy: use the linear curve.
                let c = nalgebra::DVector::from_fn(n + 1, |i, _| i as f64);
                assert!((h * c).norm() < 1e-6);
            }
        }
        assert_eq!(derivative_energy_hessian(2, 3), DMatrix::zeros(3, 3));
    }

    fn two_segment_trajectory() -> Trajectory {
        Trajectory {
            segments: vec![
                Segment {
                    duration_s: 1.0,
                    control_points_m: vec![[0.0; 3], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0]],
                },
                Segment {
                    duration_s: 2.0,
                    control_points_m: vec![[2.0, 0.0, 0.0], [2.0, 4.0, 0.0], [2.0, 8.0, 0.0]],
                },
            ],
        }
    }

    #[test]
    fn trajectory_eval_clamps_and_picks_segments() {
        let tr = two_segment_trajectory();
        assert_eq!(tr.duration_s(), 3.0);
        let at = |t: f64| tr.eval(t).unwrap_or_else(|| panic!("no sample at {t}"));
        assert_eq!(at(-1.0).position_m, [0.0; 3]);
        assert_eq!(at(f64::NAN).t_s, 0.0);
        assert_eq!(at(0.5).position_m, [1.0, 0.0, 0.0]);
        assert_eq!(at(0.5).velocity_mps, [2.0, 0.0, 0.0]);
        let end = at(10.0);
        assert_eq!(end.t_s, 3.0);
        assert_eq!(end.position_m, [2.0, 8.0, 0.0]);
        assert_eq!(at(2.0).position_m, [2.0, 4.0, 0.0]);
        let empty = Trajectory::default();
        assert_eq!(empty.eval(1.0), None);
        assert!(empty.samples(0.1).is_empty());
    }

    #[test]
    fn trajectory_samples_cover_both_ends_and_are_capped() {
        let tr = two_segment_trajectory();
        let s = tr.samples(0.7);
        assert_eq!(s.first().map(|s| s.t_s), Some(0.0));
        assert_eq!(s.last().map(|s| s.t_s), Some(3.0));
        assert_eq!(s.len(), 6); // 0, 0.7, 1.4, 2.1, 2.8, 3.0
        for w in s.windows(2) {
            assert!(w[0].t_s < w[1].t_s);
        }
        for x in &s {
            assert_eq!(Some(x.position_m), tr.eval(x.t_s).map(|s| s.position_m));
        }
        assert_eq!(tr.samples(0.0).len(), MAX_SAMPLES);
        assert_eq!(tr.samples(f64::NAN).len(), MAX_SAMPLES);
        assert_eq!(tr.samples(3.0).len(), 2);
        assert_eq!(tr.samples(100.0).len(), 2);
    }
}
