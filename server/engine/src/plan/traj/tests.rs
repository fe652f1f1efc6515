//! [`fit`] against its contract on random corridors, against a naive feasible curve and a
//! closed form, and on the boundary cases that need an extra segment.

use std::fmt;
use std::time::Instant;

use super::verify::{CONTINUITY_TOL, CONTROL_POINT_TOL_M, LIMIT_REL_TOL};
use super::*;
use crate::plan::worlds::SplitMix64;
use crate::plan::{bezier, Aabb, Objective, Sample, Segment, State};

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

/// At `position_m`, moving at `velocity_mps` without acceleration.
fn coasting(position_m: [f64; 3], velocity_mps: [f64; 3]) -> State {
    State {
        velocity_mps,
        ..State::at_rest(position_m)
    }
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

fn state_of(x: &Sample) -> State {
    State {
        position_m: x.position_m,
        velocity_mps: x.velocity_mps,
        acceleration_mps2: x.acceleration_mps2,
    }
}

/// `a` and `b` agree: positions within [`CONTINUITY_TOL`], velocities within `tol_v` and
/// accelerations within `tol_a`.
fn assert_close_states(a: State, b: State, (tol_v, tol_a): (f64, f64), what: fmt::Arguments) {
    let pairs = [
        (a.position_m, b.position_m, CONTINUITY_TOL),
        (a.velocity_mps, b.velocity_mps, tol_v),
        (a.acceleration_mps2, b.acceleration_mps2, tol_a),
    ];
    for (x, y, tol) in pairs {
        assert!(close(x, y, tol), "{what}: {a:?} vs {b:?}");
    }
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
        assert_close_states(
            state_of(&a),
            state_of(&b),
            (tol_v, tol_a),
            format_args!("{label}: joint {s}"),
        );
    }
    let at = |t: f64| {
        traj.eval(t)
            .unwrap_or_else(|| panic!("{label}: empty trajectory"))
    };
    let (first, last) = (at(0.0), at(traj.duration_s()));
    for (x, st, what) in [(first, req.start, "start"), (last, req.goal, "goal")] {
        assert_close_states(
            state_of(&x),
            st,
            (tol_v, tol_a),
            format_args!("{label}: {what}"),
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
            for c in bezier::derivative_control_points(&seg.control_points_m, seg.duration_s, k) {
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

/// Case `case` of a random corridor, fitted and [`check`]ed: the degree (5–7) and the
/// objective cycle with the case number; `(v_max, a_max)` are the limits. Returns the
/// request, the stats and the label that names the case.
fn fit_random_case<'a>(
    case: usize,
    boxes: &'a [Aabb],
    start: State,
    goal: State,
    (v_max, a_max): (f64, f64),
) -> (TrajectoryRequest<'a>, TrajectoryStats, String) {
    let mut req = request(boxes, start, goal);
    req.degree = 5 + case % 3;
    req.objective = if (case / 3).is_multiple_of(2) {
        Objective::MinimumJerk
    } else {
        Objective::MinimumSnap
    };
    req.v_max_mps = v_max;
    req.a_max_mps2 = a_max;
    let label = format!("case {case}: {req:?}");
    let (traj, stats) = fit(&req).unwrap_or_else(|e| panic!("{label}: {e}"));
    check(&req, &traj, &stats, &label);
    (req, stats, label)
}

#[test]
fn random_corridors_rest_to_rest() {
    let mut rng = Rng(SplitMix64::new(7));
    for case in 0..72 {
        let count = 2 + rng.below(29);
        let boxes = random_chain(&mut rng, count);
        let start = State::at_rest(point_in(&mut rng, &boxes[0]));
        let goal = State::at_rest(point_in(&mut rng, &boxes[count - 1]));
        let limits = (rng.uniform(1.0, 4.0), rng.uniform(1.0, 5.0));
        let (req, stats, label) = fit_random_case(case, &boxes, start, goal, limits);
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
        let (_, stats, _) = fit_random_case(case, &boxes, start, goal, (v_max, a_max));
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
    let start = coasting([0.1, 0.0, 0.0], [0.5, 0.0, 0.0]);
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
    let start = coasting([0.0; 3], [1.8, 0.0, 0.0]);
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
    let start = coasting([0.0, 0.99, 0.0], [0.0, 1.0, 0.0]);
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
