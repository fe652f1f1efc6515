//! The planner against the map and against its own promises: every returned trajectory is
//! checked here independently (control points, dense samples by brute-force voxel lookup,
//! continuity, limits, end states), and every failure is the right one.

use canopy_engine::map::{BoxState, InsertMode, OccupancyMap, Scan};
use canopy_engine::plan::bezier::evaluate;
use canopy_engine::plan::worlds::{forest, forest_is_solvable, walls_with_doors, World};
use canopy_engine::plan::{
    plan, Aabb, Objective, Plan, PlanError, PlanRequest, State, UnknownSpace,
};

const RES: f64 = 0.1;

/// Brute force: is every voxel overlapping the box's interior known free?
fn box_free_brute(map: &OccupancyMap, b: &Aabb) -> bool {
    let (lo, hi) = map.box_keys(b.min_m, b.max_m).unwrap();
    let thr = map.model().occupancy_threshold;
    for x in lo[0]..=hi[0] {
        for y in lo[1]..=hi[1] {
            for z in lo[2]..=hi[2] {
                match map.voxel_logodds([x as i32, y as i32, z as i32]) {
                    Some(v) if v < thr => {}
                    _ => return false,
                }
            }
        }
    }
    true
}

fn dist(a: [f64; 3], b: [f64; 3]) -> f64 {
    (0..3).map(|i| (a[i] - b[i]).powi(2)).sum::<f64>().sqrt()
}

fn norm(v: [f64; 3]) -> f64 {
    dist(v, [0.0; 3])
}

/// Everything `plan::plan` promises of a returned plan, checked from the plan and the map.
fn assert_valid(map: &OccupancyMap, req: &PlanRequest, p: &Plan, context: &str) {
    let r = req.robot_radius_m;
    let segs = &p.trajectory.segments;
    assert_eq!(
        segs.len(),
        p.corridor.len(),
        "{context}: one segment per box"
    );
    assert!(!segs.is_empty(), "{context}: empty trajectory");
    let tol = 1e-6;
    // Corridor boxes are free (brute force), consecutive centre regions overlap.
    for (i, b) in p.corridor.iter().enumerate() {
        assert!(
            box_free_brute(map, b),
            "{context}: corridor box {i} {b:?} not free"
        );
        // And free as a client asking for the same corners gets it.
        assert_eq!(
            map.query_box(b.min_m, b.max_m),
            Ok(BoxState::Free),
            "{context}: query_box of corridor box {i} {b:?}"
        );
        if i > 0 {
            let o = p.corridor[i - 1].inflated(-r).intersection(&b.inflated(-r));
            assert!(
                o.is_some(),
                "{context}: boxes {} and {i} do not overlap",
                i - 1
            );
        }
    }
    // Control points inside their shrunk boxes; continuity at joints.
    for (i, s) in segs.iter().enumerate() {
        assert!(
            s.duration_s > 0.0,
            "{context}: segment {i} has duration {}",
            s.duration_s
        );
        assert_eq!(s.control_points_m.len(), req.degree + 1);
        let region = p.corridor[i].inflated(-r);
        for c in &s.control_points_m {
            assert!(
                region.contains_point(*c, tol),
                "{context}: control point {c:?} of segment {i} outside {region:?}"
            );
        }
        if i > 0 {
            let prev = &segs[i - 1];
            let a = evaluate(&prev.control_points_m, prev.duration_s, prev.duration_s);
            let b = evaluate(&s.control_points_m, s.duration_s, 0.0);
            for (what, x, y, t) in [
                ("position", a.position_m, b.position_m, 1e-6),
                ("velocity", a.velocity_mps, b.velocity_mps, 1e-5),
                (
                    "acceleration",
                    a.acceleration_mps2,
                    b.acceleration_mps2,
                    1e-4,
                ),
            ] {
                assert!(
                    dist(x, y) <= t,
                    "{context}: {what} jumps at joint {i}: {x:?} vs {y:?}"
                );
            }
        }
    }
    // End states.
    let first = evaluate(&segs[0].control_points_m, segs[0].duration_s, 0.0);
    let last_seg = &segs[segs.len() - 1];
    let last = evaluate(
        &last_seg.control_points_m,
        last_seg.duration_s,
        last_seg.duration_s,
    );
    for (what, x, y) in [
        ("start position", first.position_m, req.start.position_m),
        ("start velocity", first.velocity_mps, req.start.velocity_mps),
        (
            "start acceleration",
            first.acceleration_mps2,
            req.start.acceleration_mps2,
        ),
        ("goal position", last.position_m, req.goal.position_m),
        ("goal velocity", last.velocity_mps, req.goal.velocity_mps),
        (
            "goal acceleration",
            last.acceleration_mps2,
            req.goal.acceleration_mps2,
        ),
    ] {
        assert!(dist(x, y) <= 1e-4, "{context}: {what} {x:?}, wanted {y:?}");
    }
    // Dense samples: inside the segment's box, robot box free by brute force (every
    // few samples, it is slow) and by query, limits.
    let mut n = 0usize;
    for (i, s) in segs.iter().enumerate() {
        let region = p.corridor[i].inflated(-r);
        let steps = ((s.duration_s / 0.01).ceil() as usize).max(1);
        for j in 0..=steps {
            let t = s.duration_s * j as f64 / steps as f64;
            let e = evaluate(&s.control_points_m, s.duration_s, t);
            assert!(
                region.contains_point(e.position_m, tol),
                "{context}: sample leaves box {i}"
            );
            let robot = Aabb::around(e.position_m, r);
            assert_eq!(
                map.query_box(robot.min_m, robot.max_m).unwrap(),
                BoxState::Free
            );
            if n.is_multiple_of(25) {
                assert!(
                    box_free_brute(map, &robot),
                    "{context}: robot box at {:?}",
                    e.position_m
                );
            }
            n += 1;
            assert!(
                norm(e.velocity_mps) <= req.v_max_mps * (1.0 + 1e-6),
                "{context}: speed"
            );
            assert!(
                norm(e.acceleration_mps2) <= req.a_max_mps2 * (1.0 + 1e-6),
                "{context}: acceleration {}",
                norm(e.acceleration_mps2)
            );
        }
    }
    // Returned samples agree with the segments.
    assert!(p.samples.len() >= 2);
    assert!((p.samples[p.samples.len() - 1].t_s - p.duration_s).abs() < 1e-9);
    assert!(p.length_m >= dist(req.start.position_m, req.goal.position_m) - 1e-6);
}

fn request(w: &World) -> PlanRequest {
    PlanRequest::new(w.start_m, w.goal_m)
}

#[test]
fn forests_are_solved_whenever_solvable() {
    let mut solvable = 0;
    for seed in 0..6 {
        let w = forest(seed, RES, 120, 40).unwrap();
        let req = request(&w);
        let ok = forest_is_solvable(&w, req.robot_radius_m, 0.1);
        match plan(&w.map, &req) {
            Ok(p) => {
                assert_valid(&w.map, &req, &p, &format!("forest {seed}"));
                solvable += 1;
            }
            Err(f) => assert!(!ok, "forest {seed} is solvable but: {}", f.error),
        }
    }
    assert!(solvable >= 4, "only {solvable} of 6 forests solved");
}

/// Dense forests (220 obstacles) where the two-voxel grid has no way through but the
/// robot fits (seeds the bench found): planned on one-voxel cells, each plan valid.
#[test]
fn dense_forests_whose_gaps_only_one_voxel_cells_pass_are_solved() {
    for seed in [15, 95] {
        let w = forest(seed, RES, 165, 55).unwrap();
        let req = request(&w);
        assert!(
            forest_is_solvable(&w, req.robot_radius_m, 0.1),
            "dense forest {seed}"
        );
        // Two-voxel cells alone find no way.
        let two = PlanRequest {
            cell_size_m: Some(2.0 * RES),
            ..req.clone()
        };
        let f = plan(&w.map, &two).expect_err("two-voxel cells pass");
        assert!(
            matches!(f.error, PlanError::NoPath { .. }),
            "dense forest {seed}, two-voxel cells: {}",
            f.error
        );
        let p = plan(&w.map, &req)
            .unwrap_or_else(|f| panic!("dense forest {seed} is solvable but: {}", f.error));
        assert!(
            (p.stats.path_cell_m - RES).abs() < 1e-9,
            "dense forest {seed}: found on {} m cells",
            p.stats.path_cell_m
        );
        assert_valid(&w.map, &req, &p, &format!("dense forest {seed}"));
    }
}

#[test]
fn degrees_objectives_and_moving_ends() {
    let w = forest(42, RES, 80, 20).unwrap();
    for degree in [5, 6, 7] {
        for objective in [Objective::MinimumJerk, Objective::MinimumSnap] {
            let mut req = request(&w);
            req.degree = degree;
            req.objective = objective;
            req.start.velocity_mps = [0.6, 0.5, 0.0];
            req.goal.velocity_mps = [0.3, 0.0, 0.0];
            let p = plan(&w.map, &req).unwrap_or_else(|f| panic!("{degree} {objective:?}: {f}"));
            assert_valid(&w.map, &req, &p, &format!("degree {degree} {objective:?}"));
        }
    }
}

#[test]
fn doors_are_found() {
    for seed in 0..4 {
        let w = walls_with_doors(seed, RES, 3).unwrap();
        let req = request(&w);
        let p = plan(&w.map, &req).unwrap_or_else(|f| panic!("walls {seed}: {f}"));
        assert_valid(&w.map, &req, &p, &format!("walls {seed}"));
    }
}

#[test]
fn start_towards_a_wall_gets_a_short_first_segment() {
    let w = walls_with_doors(7, RES, 1).unwrap();
    let mut req = request(&w);
    // 1.2 m from the end wall of the hall (x = 0), flying at it at 1 m/s.
    req.start = State {
        position_m: [1.5, 5.0, 2.0],
        velocity_mps: [-1.0, 0.0, 0.0],
        acceleration_mps2: [0.0; 3],
    };
    let p = plan(&w.map, &req).unwrap_or_else(|f| panic!("{f}"));
    assert_valid(&w.map, &req, &p, "towards the wall");
}

#[test]
fn failures_are_the_right_ones() {
    let w = walls_with_doors(3, RES, 2).unwrap();
    // Start inside the first wall.
    let mut req = request(&w);
    req.start = State::at_rest([10.0, 5.0, 1.0]);
    let e = plan(&w.map, &req).unwrap_err().error;
    assert!(matches!(e, PlanError::StartBlocked(_)), "{e}");
    // Goal outside the known volume.
    let mut req = request(&w);
    req.goal = State::at_rest([28.5, 5.0, 6.0]);
    let e = plan(&w.map, &req).unwrap_err().error;
    assert!(matches!(e, PlanError::GoalBlocked(_)), "{e}");
    // Seal the doors: no path.
    let mut sealed = w.map.clone();
    sealed
        .fill_box([9.5, 0.0, 0.0], [10.5, 10.0, 4.0], 3.5)
        .unwrap();
    let req = request(&w);
    let e = plan(&sealed, &req).unwrap_err().error;
    assert!(matches!(e, PlanError::NoPath { .. }), "{e}");
    // Allowing unknown space does not open a way through a wall, only around through
    // unknown space outside the hall.
    let mut req = request(&w);
    req.unknown_space = UnknownSpace::Traversable;
    match plan(&sealed, &req) {
        Ok(p) => {
            for s in &p.samples {
                let robot = Aabb::around(s.position_m, req.robot_radius_m);
                assert_ne!(
                    sealed.query_box(robot.min_m, robot.max_m).unwrap(),
                    BoxState::Occupied
                );
            }
        }
        Err(f) => panic!("unknown space allowed, yet: {f}"),
    }
    // A tiny node budget.
    let mut req = request(&w);
    req.node_budget = 10;
    let e = plan(&w.map, &req).unwrap_err().error;
    assert!(
        matches!(e, PlanError::BudgetExhausted { budget: 10 }),
        "{e}"
    );
    // No time at all.
    let mut req = request(&w);
    req.deadline = Some(std::time::Duration::ZERO);
    let e = plan(&w.map, &req).unwrap_err().error;
    assert!(matches!(e, PlanError::DeadlineExceeded { .. }), "{e}");
    // A request that cannot be met: faster than allowed at the start.
    let mut req = request(&w);
    req.start.velocity_mps = [5.0, 0.0, 0.0];
    assert!(plan(&w.map, &req).is_err());
}

#[test]
fn bad_requests_name_the_field() {
    let w = walls_with_doors(1, RES, 1).unwrap();
    type Edit = Box<dyn Fn(&mut PlanRequest)>;
    let cases: Vec<(&str, Edit)> = vec![
        (
            "start.position_m",
            Box::new(|r| r.start.position_m[1] = f64::NAN),
        ),
        (
            "goal.velocity_mps",
            Box::new(|r| r.goal.velocity_mps[0] = f64::INFINITY),
        ),
        ("robot_radius_m", Box::new(|r| r.robot_radius_m = -0.1)),
        ("v_max_mps", Box::new(|r| r.v_max_mps = 0.0)),
        ("a_max_mps2", Box::new(|r| r.a_max_mps2 = f64::NAN)),
        ("cell_size_m", Box::new(|r| r.cell_size_m = Some(0.0))),
        ("degree", Box::new(|r| r.degree = 9)),
        ("node_budget", Box::new(|r| r.node_budget = 0)),
        (
            "bounds",
            Box::new(|r| r.bounds = Some(Aabb::new([0.0, 5.0, 0.0], [30.0, 4.0, 4.0]))),
        ),
        (
            "goal.position_m",
            Box::new(|r| r.bounds = Some(Aabb::new([0.0, 0.0, 0.0], [20.0, 10.0, 4.0]))),
        ),
    ];
    for (field, edit) in cases {
        let mut req = request(&w);
        edit(&mut req);
        match plan(&w.map, &req).map_err(|f| f.error) {
            Err(PlanError::InvalidRequest { field: f, .. }) => assert_eq!(f, field),
            other => panic!("{field}: {other:?}"),
        }
    }
}

#[test]
fn plans_on_a_map_built_from_a_real_recording() {
    use canopy_engine::plan::worlds::free_points;
    use canopy_recording::{self as recording, Frame};
    let graph = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../../shared/data/ouster_os1_128/scans.graph");
    let frames: Vec<Frame> = recording::open(&graph)
        .unwrap()
        .collect::<Result<_, _>>()
        .unwrap();
    let mut map = OccupancyMap::new(RES).unwrap();
    for f in &frames {
        let scan = Scan::world(f.points_world(), f.origin_world());
        map.insert_scan(&scan, InsertMode::fastest()).unwrap();
    }
    let o = frames[0].origin_world().map(f64::from);
    let region = Aabb::new(
        [o[0] - 30.0, o[1] - 30.0, o[2] - 2.0],
        [o[0] + 30.0, o[1] + 30.0, o[2] + 2.0],
    );
    // Clearance of the robot plus half a search cell, as the planner needs at its ends.
    let points = free_points(&map, &region, 0.4, 200, 7);
    let (mut planned, mut tried) = (0, 0);
    for pair in points.chunks_exact(2) {
        let d = dist(pair[0], pair[1]);
        if !(10.0..=30.0).contains(&d) {
            continue;
        }
        tried += 1;
        if tried > 10 {
            break;
        }
        let req = PlanRequest::new(pair[0], pair[1]);
        match plan(&map, &req) {
            Ok(p) => {
                assert_valid(&map, &req, &p, &format!("ouster {pair:?}"));
                planned += 1;
            }
            // Failures on a real map must be about the map, never about the trajectory.
            Err(f) => assert!(
                matches!(
                    f.error,
                    PlanError::NoPath { .. }
                        | PlanError::StartBlocked(_)
                        | PlanError::GoalBlocked(_)
                ),
                "{pair:?}: {}",
                f.error
            ),
        }
    }
    assert!(planned >= 4, "planned {planned} of {tried} pairs");
}
