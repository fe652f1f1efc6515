//! Building and solving one attempt's QP with clarabel: three single-axis problems that share
//! the objective, the constraint matrix and the cones, and differ in the right-hand side.

use std::time::Instant;

use clarabel::algebra::CscMatrix;
use clarabel::solver::{
    DefaultSettings, DefaultSettingsBuilder, DefaultSolver, IPSolver, SolverStatus, SupportedConeT,
};

use super::objective::{objective_matrix, order};
use super::{Layout, TrajectoryError, TrajectoryRequest, TrajectoryStats};
use crate::plan::bezier;
use crate::plan::{Segment, Trajectory};

/// The solver's tolerance on the duality gap, absolute and relative (see [`Qp::solve`]).
const GAP_TOL: f64 = 1e-6;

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
pub(super) enum Solve {
    /// All three solved (possibly to reduced accuracy); not yet verified.
    Solved(Trajectory),
    /// An axis QP is primal infeasible: the durations must change.
    Infeasible,
    /// The solver stopped without a solution or a certificate (iterations, numerics).
    Failed,
}

/// The forward-difference coefficients of order `k` starting at `first`.
fn difference(first: usize, k: usize, scale: f64) -> Vec<(usize, f64)> {
    (0..=k)
        .map(|j| (first + j, scale * bezier::forward_difference_weight(k, j)))
        .collect()
}

/// One attempt's three single-axis QPs: they share `P`, `A` and the cones and differ in `b`.
#[derive(Debug)]
pub(super) struct Qp {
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
    /// Builds the QPs of `layout` (the [formulation](super); `A x + s = b`, equalities first).
    pub(super) fn new(req: &TrajectoryRequest<'_>, layout: &Layout) -> Qp {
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
    pub(super) fn solve(
        &self,
        req: &TrajectoryRequest<'_>,
        refine: bool,
        stats: &mut TrajectoryStats,
    ) -> Result<Solve, TrajectoryError> {
        let mut builder = DefaultSettingsBuilder::default();
        builder
            .verbose(false)
            // Presolve would forbid updating `b`; nothing here is presolvable anyway.
            .presolve_enable(false)
            .iterative_refinement_enable(refine);
        // The duality gap only bounds how far the cost is from the optimum (1e-6 relative
        // is far below anything a robot notices; the default 1e-8 costs about 3 more
        // iterations of 10-12). Feasibility keeps its default: verification depends on it.
        builder.tol_gap_abs(GAP_TOL).tol_gap_rel(GAP_TOL);
        if let Some(deadline) = req.deadline {
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return Err(TrajectoryError::DeadlineExceeded);
            }
            builder.time_limit(left.as_secs_f64());
        }
        let settings = builder.build().map_err(|e| solver_error(&e))?;
        let mut coords: [Vec<f64>; 3] = Default::default();
        // The axes are independent problems with the same matrices: with a second core, y
        // is solved there by a solver of its own while this thread solves x, then z (the
        // outcome is read in axis order, as the one-thread sequence gives it).
        let outcomes = if two_cores() {
            let (mut first, mut second) = (Vec::new(), Vec::new());
            std::thread::scope(|scope| {
                let other = scope.spawn(|| self.solve_axes(req, &settings, &[1]));
                first = self.solve_axes(req, &settings, &[0, 2]);
                second = other
                    .join()
                    .unwrap_or_else(|_| vec![(1, Err(solver_error(&"the y solve panicked")))]);
            });
            first.extend(second);
            first.sort_by_key(|(axis, _)| *axis);
            first
        } else {
            self.solve_axes(req, &settings, &[0, 1, 2])
        };
        for (axis, outcome) in outcomes {
            stats.qp_solves += 1;
            match outcome? {
                AxisOutcome::Solved(x) => coords[axis] = x,
                AxisOutcome::Stopped(solve) => return Ok(solve),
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

    /// Solves `axes` in order with one solver (its `b` updated between them), stopping at
    /// the first axis that is not solved. One outcome per axis solved.
    fn solve_axes(
        &self,
        req: &TrajectoryRequest<'_>,
        settings: &DefaultSettings<f64>,
        axes: &[usize],
    ) -> Vec<(usize, Result<AxisOutcome, TrajectoryError>)> {
        let q = vec![0.0; self.p.n];
        let cones = [
            SupportedConeT::ZeroConeT(self.equalities),
            SupportedConeT::NonnegativeConeT(self.inequalities),
        ];
        let Some(&first) = axes.first() else {
            return Vec::new();
        };
        let mut solver = match DefaultSolver::new(
            &self.p,
            &q,
            &self.a,
            &self.b[first],
            &cones,
            settings.clone(),
        ) {
            Ok(s) => s,
            Err(e) => return vec![(first, Err(solver_error(&e)))],
        };
        let mut out = Vec::with_capacity(axes.len());
        for (i, &axis) in axes.iter().enumerate() {
            if i > 0 {
                if deadline_passed(req) {
                    out.push((axis, Err(TrajectoryError::DeadlineExceeded)));
                    break;
                }
                if let Err(e) = solver.update_b(&self.b[axis]) {
                    out.push((axis, Err(solver_error(&e))));
                    break;
                }
            }
            solver.solve();
            let outcome = match solver.solution.status {
                SolverStatus::Solved | SolverStatus::AlmostSolved => {
                    Ok(AxisOutcome::Solved(solver.solution.x.clone()))
                }
                SolverStatus::PrimalInfeasible | SolverStatus::AlmostPrimalInfeasible => {
                    Ok(AxisOutcome::Stopped(Solve::Infeasible))
                }
                SolverStatus::MaxTime if deadline_passed(req) => {
                    Err(TrajectoryError::DeadlineExceeded)
                }
                _ => Ok(AxisOutcome::Stopped(Solve::Failed)),
            };
            let stop = !matches!(outcome, Ok(AxisOutcome::Solved(_)));
            out.push((axis, outcome));
            if stop {
                break;
            }
        }
        out
    }
}

/// One axis's QP: its solution, or what the whole solve then answers.
enum AxisOutcome {
    Solved(Vec<f64>),
    Stopped(Solve),
}

/// Whether a second core is there to solve an axis on (asked once).
fn two_cores() -> bool {
    static TWO: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *TWO.get_or_init(|| std::thread::available_parallelism().is_ok_and(|n| n.get() > 1))
}

/// A failure of clarabel itself (setup, settings, an update), with its message.
fn solver_error(e: &dyn std::fmt::Display) -> TrajectoryError {
    TrajectoryError::Solver {
        reason: e.to_string(),
    }
}

fn deadline_passed(req: &TrajectoryRequest<'_>) -> bool {
    req.deadline.is_some_and(|d| Instant::now() >= d)
}
