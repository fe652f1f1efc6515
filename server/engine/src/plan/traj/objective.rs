//! The objective: the integral of the squared jerk or snap, as the QP's Hessian and as the
//! cost of a trajectory.

use clarabel::algebra::CscMatrix;

use crate::plan::{bezier, Objective, Trajectory};

/// Relative weight of the jerk regulariser added to the minimum-snap objective.
const SNAP_REGULARISER: f64 = 1e-6;

/// The derivative order the objective integrates.
pub(super) fn order(objective: Objective) -> usize {
    match objective {
        Objective::MinimumJerk => 3,
        Objective::MinimumSnap => 4,
    }
}

/// The upper triangle of the (normalised) objective Hessian over all segments.
pub(super) fn objective_matrix(n: usize, k: usize, durations_s: &[f64]) -> CscMatrix<f64> {
    let width = n + 1;
    let h = bezier::derivative_energy_hessian(n, k);
    let weights: Vec<f64> = durations_s
        .iter()
        .map(|t| t.powi(1 - 2 * k as i32))
        .collect();
    let max_diag = (0..width).fold(0.0f64, |m, i| m.max(h[(i, i)]));
    let w_max = weights.iter().fold(0.0f64, |m, w| m.max(*w));
    let norm_main = 1.0 / (max_diag * w_max).max(f64::MIN_POSITIVE);
    // Snap only: a faint jerk term makes the minimiser unique (see `traj`'s docs).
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
pub(super) fn cost(traj: &Trajectory, k: usize) -> f64 {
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
