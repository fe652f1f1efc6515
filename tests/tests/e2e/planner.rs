//! The planner over gRPC: synthetic worlds (`canopy_server::plan::worlds`) imported into a
//! real server as `.ot`, plans asked with the typed client, and every returned trajectory
//! checked from the reply alone (the Bézier segments evaluated here, client-side) and
//! against the server's own `QueryBoxes`. Failures come back as statuses, malformed
//! requests as `InvalidArgument` naming the field.

use std::time::{Duration, Instant};

use canopy_client::map_client::{PlanOutput, ReuseOutcome};
use canopy_client::recording::{Frame, Pose};
use canopy_client::render::plan::{render_plan, PlanOverlay};
use canopy_client::render::{self, RenderOptions};
use canopy_client::{
    ClientError, IngestOptions, MapClient, MapFormat, Occupancy, PlanReply, PlanRequest, PlanStatus,
};
use canopy_server::plan::worlds::{forest, forest_is_solvable, walls_with_doors, Obstacle, World};
use canopy_server::service::ServiceConfig;
use tonic::Code;

use crate::service::{bounded, Server};

const RES: f64 = 0.1;
/// Slack for the solver's tolerance: boxes (metres) and limits (relative).
const BOX_TOL_M: f64 = 1e-6;
const LIMIT_TOL: f64 = 1e-6;

fn norm(v: [f64; 3]) -> f64 {
    (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt()
}

fn dist(a: [f64; 3], b: [f64; 3]) -> f64 {
    norm([a[0] - b[0], a[1] - b[1], a[2] - b[2]])
}

fn inside(p: [f64; 3], b: &([f64; 3], [f64; 3]), shrink_m: f64) -> bool {
    (0..3).all(|i| p[i] >= b.0[i] + shrink_m - BOX_TOL_M && p[i] <= b.1[i] - shrink_m + BOX_TOL_M)
}

fn robot_box(p: [f64; 3], r: f64) -> ([f64; 3], [f64; 3]) {
    (p.map(|c| c - r), p.map(|c| c + r))
}

/// A server holding the world's map (imported as `.ot`), and a client.
async fn serve_world(world: &World) -> (Server, MapClient) {
    let server = Server::start(ServiceConfig::default()).await;
    let client = MapClient::connect(&format!("http://{}", server.addr))
        .await
        .unwrap();
    let mut ot = Vec::new();
    world.map.write_ot(&mut ot).unwrap();
    client.import(MapFormat::Ot, &ot).await.unwrap();
    (server, client)
}

/// Everything the planner docs (`canopy_server::plan`) promise of a plan, checked from the reply
/// and `QueryBoxes`.
async fn assert_valid_plan(client: &MapClient, req: &PlanRequest, p: &PlanReply, what: &str) {
    assert_eq!(p.status, PlanStatus::Success, "{what}: {}", p.message);
    let r = req.robot_radius_m;
    let degree = req.degree.unwrap_or(5) as usize;
    let segs = &p.segments;
    assert!(!segs.is_empty(), "{what}: no segments");
    assert_eq!(segs.len(), p.corridor.len(), "{what}: one box per segment");
    // A corridor reused whole needs no path search.
    let searched = p.reuse.is_none_or(|u| u.outcome != ReuseOutcome::Whole);
    assert!(
        !searched || !p.path_cells.is_empty(),
        "{what}: no path cells"
    );

    // Control points inside their boxes shrunk by the radius (the convex hull property then
    // keeps the curve inside); the corridor boxes are free in the server's map.
    for (i, (s, b)) in segs.iter().zip(&p.corridor).enumerate() {
        assert!(
            s.duration_s > 0.0,
            "{what}: segment {i} lasts {}",
            s.duration_s
        );
        assert_eq!(s.control_points_m.len(), degree + 1, "{what}: segment {i}");
        for c in &s.control_points_m {
            assert!(
                inside(*c, b, r),
                "{what}: control point {c:?} of segment {i} outside {b:?} shrunk by {r}"
            );
        }
    }
    let states = client.query_boxes(&p.corridor).await.unwrap();
    assert!(
        states.iter().all(|s| *s == Occupancy::Free),
        "{what}: corridor {states:?}"
    );

    // Continuity of position, velocity and acceleration at every joint.
    for i in 1..segs.len() {
        let (a, b) = (&segs[i - 1], &segs[i]);
        for (k, tol) in [(0, 1e-6), (1, 1e-5), (2, 1e-4)] {
            let (x, y) = (a.eval(a.duration_s, k), b.eval(0.0, k));
            assert!(
                dist(x, y) <= tol,
                "{what}: derivative {k} jumps at joint {i}: {x:?} vs {y:?}"
            );
        }
    }

    // Start and goal states met.
    let (first, last) = (&segs[0], &segs[segs.len() - 1]);
    for (name, got, want) in [
        ("start position", first.eval(0.0, 0), req.start.position_m),
        ("start velocity", first.eval(0.0, 1), req.start.velocity_mps),
        (
            "start acceleration",
            first.eval(0.0, 2),
            req.start.acceleration_mps2,
        ),
        (
            "goal position",
            last.eval(last.duration_s, 0),
            req.goal.position_m,
        ),
        (
            "goal velocity",
            last.eval(last.duration_s, 1),
            req.goal.velocity_mps,
        ),
        (
            "goal acceleration",
            last.eval(last.duration_s, 2),
            req.goal.acceleration_mps2,
        ),
    ] {
        assert!(
            dist(got, want) <= 1e-4,
            "{what}: {name} {got:?}, wanted {want:?}"
        );
    }

    // The samples: ordered, both ends, inside their segment's shrunk box, agreeing with the
    // segments, within the limits, and the robot's box around each free in the map.
    let total: f64 = segs.iter().map(|s| s.duration_s).sum();
    assert!((p.duration_s - total).abs() < 1e-9, "{what}: duration");
    assert!(p.samples.len() >= 2, "{what}: samples");
    assert!(p.samples[0].t_s.abs() < 1e-12);
    assert!((p.samples[p.samples.len() - 1].t_s - total).abs() < 1e-9);
    let mut robot_boxes = Vec::new();
    let mut length = 0.0;
    for (j, s) in p.samples.iter().enumerate() {
        if j > 0 {
            assert!(s.t_s > p.samples[j - 1].t_s, "{what}: samples out of order");
            length += dist(s.position_m, p.samples[j - 1].position_m);
        }
        // The segments active at t (both at a joint).
        let mut t0 = 0.0;
        let mut holders = Vec::new();
        for (i, seg) in segs.iter().enumerate() {
            if s.t_s >= t0 - 1e-9 && s.t_s <= t0 + seg.duration_s + 1e-9 {
                holders.push(i);
            }
            t0 += seg.duration_s;
        }
        assert!(
            !holders.is_empty(),
            "{what}: sample at {} s in no segment",
            s.t_s
        );
        assert!(
            holders
                .iter()
                .any(|&i| inside(s.position_m, &p.corridor[i], r)),
            "{what}: sample {:?} at {} s outside its boxes",
            s.position_m,
            s.t_s
        );
        let eval = p.eval(s.t_s, 0).unwrap();
        assert!(
            dist(eval, s.position_m) < 1e-6,
            "{what}: sample at {} s vs segments",
            s.t_s
        );
        assert!(
            norm(s.velocity_mps) <= req.v_max_mps * (1.0 + LIMIT_TOL),
            "{what}: speed {:?}",
            s.velocity_mps
        );
        assert!(
            norm(s.acceleration_mps2) <= req.a_max_mps2 * (1.0 + LIMIT_TOL),
            "{what}: acceleration {:?}",
            s.acceleration_mps2
        );
        robot_boxes.push(robot_box(s.position_m, r));
    }
    assert!(
        (length - p.length_m).abs() < 1e-6 * length.max(1.0),
        "{what}: length"
    );
    let answer = client.query_boxes_versioned(&robot_boxes).await.unwrap();
    for (s, state) in p.samples.iter().zip(&answer.value) {
        assert_eq!(
            *state,
            Occupancy::Free,
            "{what}: the robot's box at {:?}",
            s.position_m
        );
    }
    let stats = &p.stats;
    assert!(!searched || (stats.path_queries > 0 && stats.corridor_queries > 0));
    assert!(stats.check_queries > 0, "{what}: {stats:?}");
    assert!(
        stats.qp_solves >= 1 && stats.time_scale >= 1.0,
        "{what}: {stats:?}"
    );
    assert!(stats.total_time_s >= stats.path_time_s + stats.corridor_time_s);
}

fn solvable_forest(cylinders: usize, blocks: usize) -> World {
    (0..20)
        .map(|seed| forest(seed, RES, cylinders, blocks).unwrap())
        .find(|w| forest_is_solvable(w, 0.3, 0.1))
        .expect("a solvable forest among 20 seeds")
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn forest_plans_are_valid_over_grpc() {
    bounded(async {
        let world = solvable_forest(120, 40);
        let (server, client) = serve_world(&world).await;
        let version = client.info().await.unwrap().map_version;
        let req = PlanRequest::new(world.start_m, world.goal_m);
        let reply = client.plan(&req).await.unwrap();
        assert_valid_plan(&client, &req, &reply, "forest").await;
        assert_eq!(reply.map_version, version);
        assert!(reply.length_m >= dist(world.start_m, world.goal_m));

        // Degree 7, minimum snap, lower limits, a moving start: still valid.
        let mut req = PlanRequest::new(world.start_m, world.goal_m);
        req.degree = Some(7);
        req.objective = canopy_client::Objective::MinimumSnap;
        req.v_max_mps = 1.5;
        req.a_max_mps2 = 1.0;
        req.start.velocity_mps = [0.3, 0.3, 0.0];
        let reply = client.plan(&req).await.unwrap();
        assert_valid_plan(&client, &req, &reply, "forest, degree 7, snap").await;
        server.stop().await;
    })
    .await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn walls_with_doors_plans_are_valid_over_grpc() {
    bounded(async {
        for (seed, walls) in [(1, 2), (7, 4)] {
            let world = walls_with_doors(seed, RES, walls).unwrap();
            let (server, client) = serve_world(&world).await;
            let req = PlanRequest::new(world.start_m, world.goal_m);
            let reply = client.plan(&req).await.unwrap();
            assert_valid_plan(
                &client,
                &req,
                &reply,
                &format!("{walls} walls, seed {seed}"),
            )
            .await;
            // Through every wall: the trajectory crosses each wall's x.
            for o in &world.obstacles {
                if let Obstacle::Block { min_m, .. } = o {
                    let x = min_m[0] + 0.2;
                    assert!(reply.samples.iter().any(|s| s.position_m[0] < x));
                    assert!(reply.samples.iter().any(|s| s.position_m[0] > x));
                }
            }
            server.stop().await;
        }
    })
    .await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn planning_failures_are_statuses_with_messages() {
    bounded(async {
        let world = solvable_forest(120, 40);
        let (server, client) = serve_world(&world).await;

        // Start inside an obstacle.
        let pillar = world
            .obstacles
            .iter()
            .find_map(|o| match o {
                Obstacle::Cylinder { centre_m, .. } => Some(*centre_m),
                Obstacle::Block { .. } => None,
            })
            .unwrap();
        let req = PlanRequest::new([pillar[0], pillar[1], 2.0], world.goal_m);
        let reply = client.plan(&req).await.unwrap();
        assert_eq!(reply.status, PlanStatus::StartBlocked, "{}", reply.message);
        assert!(reply.message.contains("obstacle"), "{}", reply.message);
        assert!(reply.segments.is_empty() && reply.corridor.is_empty() && reply.samples.is_empty());
        assert!(reply.path_cells.is_empty(), "not a path");

        // Goal above the known volume (z 0..5): unknown.
        let req = PlanRequest::new(world.start_m, [world.goal_m[0], world.goal_m[1], 7.0]);
        let reply = client.plan(&req).await.unwrap();
        assert_eq!(reply.status, PlanStatus::GoalBlocked, "{}", reply.message);
        assert!(reply.message.contains("unknown"), "{}", reply.message);

        // A tiny node budget.
        let mut req = PlanRequest::new(world.start_m, world.goal_m);
        req.node_budget = Some(10);
        let reply = client.plan(&req).await.unwrap();
        assert_eq!(
            reply.status,
            PlanStatus::BudgetExhausted,
            "{}",
            reply.message
        );
        assert!(reply.stats.cells_expanded >= 10 && reply.stats.path_queries > 0);
        assert!(reply.to_json()["status"] == "BUDGET_EXHAUSTED");
        server.stop().await;

        // A wall without a door: no path.
        let mut world = walls_with_doors(3, RES, 1).unwrap();
        for o in world.obstacles.clone() {
            if let Obstacle::Block { min_m, max_m } = o {
                world
                    .map
                    .fill_box([min_m[0], min_m[1], 0.0], [max_m[0], max_m[1], 4.0], 3.5)
                    .unwrap();
            }
        }
        let (server, client) = serve_world(&world).await;
        let req = PlanRequest::new(world.start_m, world.goal_m);
        let reply = client.plan(&req).await.unwrap();
        assert_eq!(reply.status, PlanStatus::NoPath, "{}", reply.message);
        assert!(reply.stats.cells_expanded > 1000, "{:?}", reply.stats);
        server.stop().await;
    })
    .await;
}

/// `InvalidArgument` whose message starts with `field`.
fn assert_invalid(result: Result<PlanReply, ClientError>, field: &str) {
    match result {
        Err(e) => {
            assert_eq!(e.code(), Some(Code::InvalidArgument), "{e}");
            let message = e
                .status()
                .map(|s| s.message().to_owned())
                .unwrap_or_default();
            assert!(message.starts_with(field), "{field}: {message}");
        }
        Ok(r) => panic!("{field}: accepted, {}: {}", r.status, r.message),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn malformed_plan_requests_are_invalid_arguments_naming_the_field() {
    bounded(async {
        let world = walls_with_doors(1, RES, 2).unwrap();
        let (server, client) = serve_world(&world).await;
        let good = PlanRequest::new(world.start_m, world.goal_m);

        let mut req = good.clone();
        req.start.position_m[1] = f64::NAN;
        assert_invalid(client.plan(&req).await, "start.position_m.y");
        let mut req = good.clone();
        req.goal.velocity_mps[2] = f64::INFINITY;
        assert_invalid(client.plan(&req).await, "goal.velocity_mps.z");
        let mut req = good.clone();
        req.bounds_world_m = Some(([10.0, 0.0, 0.0], [0.0, 10.0, 4.0]));
        assert_invalid(client.plan(&req).await, "bounds_world");
        let mut req = good.clone();
        req.degree = Some(9);
        assert_invalid(client.plan(&req).await, "degree");
        let mut req = good.clone();
        req.robot_radius_m = -0.1;
        assert_invalid(client.plan(&req).await, "robot_radius_m");
        let mut req = good.clone();
        req.v_max_mps = 0.0;
        assert_invalid(client.plan(&req).await, "v_max_mps");
        let mut req = good.clone();
        req.a_max_mps2 = f64::NAN;
        assert_invalid(client.plan(&req).await, "a_max_mps2");
        let mut req = good.clone();
        req.cell_size_m = Some(-1.0);
        assert_invalid(client.plan(&req).await, "cell_size_m");
        // The engine's own checks: a start outside the given bounds, a cell under half a
        // voxel.
        let mut req = good.clone();
        req.bounds_world_m = Some(([5.0, 0.0, 0.0], [30.0, 10.0, 4.0]));
        assert_invalid(client.plan(&req).await, "start.position_m");
        let mut req = good.clone();
        req.cell_size_m = Some(0.01);
        assert_invalid(client.plan(&req).await, "cell_size_m");

        // Hand-made messages: an unknown objective value, a missing start.
        let mut raw = client.raw_planner();
        let mut msg = good.to_proto().unwrap();
        msg.objective = 9;
        let e = raw.plan(msg).await.unwrap_err();
        assert_eq!(e.code(), Code::InvalidArgument);
        assert!(e.message().starts_with("objective"), "{}", e.message());
        let mut msg = good.to_proto().unwrap();
        msg.start = None;
        let e = raw.plan(msg).await.unwrap_err();
        assert_eq!(
            (e.code(), e.message()),
            (Code::InvalidArgument, "start: missing")
        );
        let mut msg = good.to_proto().unwrap();
        msg.degree = 9;
        let e = raw.plan(msg).await.unwrap_err();
        assert!(e.message().starts_with("degree"), "{}", e.message());

        // And the well-formed request still plans.
        let reply = client.plan(&good).await.unwrap();
        assert!(reply.is_success(), "{}", reply.message);
        server.stop().await;
    })
    .await;
}

/// Frames far from the world (a ring of points around a sensor at (80, 80, 2)), so that
/// they change the map version but not the free space the plans use.
fn far_frames(n: u64) -> Vec<Frame> {
    (0..n)
        .map(|seq| Frame {
            seq,
            pose: Pose {
                translation_m: [80.0, 80.0, 2.0],
                rotation_wxyz: [1.0, 0.0, 0.0, 0.0],
            },
            points_sensor: (0..2000)
                .map(|i| {
                    let a = i as f32 * 0.0031 + seq as f32 * 0.01;
                    [4.0 * a.cos(), 4.0 * a.sin(), (i % 7) as f32 * 0.1]
                })
                .collect(),
        })
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn plans_run_while_another_client_ingests() {
    bounded(async {
        let world = walls_with_doors(1, RES, 2).unwrap();
        let (server, client) = serve_world(&world).await;
        let v0 = client.info().await.unwrap().map_version;
        let writer = MapClient::connect(&format!("http://{}", server.addr))
            .await
            .unwrap();
        let frames = 60;
        let ingest = tokio::spawn(async move {
            let options = IngestOptions {
                rate_hz: Some(30.0),
                ..IngestOptions::default()
            };
            writer
                .ingest(far_frames(frames).into_iter().map(Ok), &options, |_| {})
                .await
        });
        let req = PlanRequest::new(world.start_m, world.goal_m);
        let started = Instant::now();
        let mut plans = Vec::new();
        while !ingest.is_finished() || plans.is_empty() {
            let reply = client.plan(&req).await.unwrap();
            assert_valid_plan(&client, &req, &reply, "during ingest").await;
            plans.push(reply.map_version);
        }
        let summary = ingest.await.unwrap().unwrap();
        assert_eq!(summary.frames, frames);
        let last = summary.acks.last().unwrap().map_version;
        assert_eq!(last, v0 + frames);
        assert!(plans.iter().all(|v| (v0..=last).contains(v)), "{plans:?}");
        // The ingest took about 2 s; plans were answered all along, on the versions then.
        assert!(
            plans.iter().any(|v| *v > v0 && *v < last),
            "no plan saw the map mid-ingest: {plans:?} after {:?}",
            started.elapsed()
        );
        server.stop().await;
    })
    .await;
}

/// What `canopy plan --json` prints and draws, from a real server: the JSON reply and the
/// picture of the plan over the map. (The binary itself: `client/tests/client/cli.rs`.)
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn plan_json_and_picture_from_a_served_world() {
    bounded(async {
        let world = walls_with_doors(1, RES, 2).unwrap();
        let (server, client) = serve_world(&world).await;
        let req = PlanRequest::new(world.start_m, world.goal_m);
        let reply = client.plan(&req).await.unwrap();
        let json = reply.to_json();
        assert_eq!(json["status"], "SUCCESS");
        assert_eq!(
            json["segments"].as_array().map(Vec::len),
            Some(reply.segments.len())
        );
        assert_eq!(
            json["corridor"].as_array().map(Vec::len),
            Some(reply.corridor.len())
        );
        let text = json.to_string();
        let back: serde_json::Value = serde_json::from_str(&text).unwrap();
        // Numbers survive the text exactly.
        assert_eq!(back, json);
        assert_eq!(
            back["samples"][0]["position_m"][0],
            reply.samples[0].position_m[0]
        );

        let rendered = render_plan(
            &client,
            &PlanOverlay::new(&req, &reply),
            &RenderOptions::default(),
        )
        .await
        .unwrap();
        assert!(rendered.leaves > 0);
        let image = rendered.picture.side_by_side();
        // The hall is 30 m long at 0.1 m pixels, plus margins.
        assert!(image.width > 2 * 300, "{} px", image.width);
        let trajectory = image
            .pixels
            .iter()
            .filter(|&&p| image.palette[usize::from(p)] == render::TRAJECTORY_RGB)
            .count();
        assert!(trajectory > 300, "{trajectory} trajectory pixels");
        let mut png = Vec::new();
        render::encode_png(&image, &mut png).unwrap();
        assert!(png.len() > 1000);
        server.stop().await;
    })
    .await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_plan_with_a_deadline_answers_in_time() {
    bounded(async {
        let world = solvable_forest(120, 40);
        let (server, client) = serve_world(&world).await;
        let mut req = PlanRequest::new(world.start_m, world.goal_m);
        req.deadline = Some(Duration::from_millis(1));
        let started = Instant::now();
        let reply = client.plan(&req).await.unwrap();
        // Either it finished within the millisecond or it says which phase ran out.
        match reply.status {
            PlanStatus::Success => assert_valid_plan(&client, &req, &reply, "1 ms").await,
            PlanStatus::DeadlineExceeded => {
                assert!(reply.message.contains("deadline"), "{}", reply.message)
            }
            other => panic!("{other}: {}", reply.message),
        }
        assert!(started.elapsed() < Duration::from_secs(5));
        server.stop().await;
    })
    .await;
}

/// Corridor-only output: path and free boxes, no trajectory; a replan naming that plan
/// reuses its corridor; an id the server never gave is `UnknownPlan`, planned from scratch.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn corridor_only_plans_and_replans_by_id() {
    bounded(async {
        let world = walls_with_doors(1, RES, 2).unwrap();
        let (server, client) = serve_world(&world).await;
        let mut req = PlanRequest::new(world.start_m, world.goal_m);
        req.output = PlanOutput::Corridor;
        let reply = client.plan(&req).await.unwrap();
        assert_eq!(reply.status, PlanStatus::Success, "{}", reply.message);
        assert_eq!(reply.output, Some(PlanOutput::Corridor));
        assert!(reply.segments.is_empty() && reply.samples.is_empty());
        assert!(!reply.corridor.is_empty() && !reply.path_cells.is_empty());
        assert_eq!((reply.stats.qp_solves, reply.stats.check_queries), (0, 0));
        let states = client.query_boxes(&reply.corridor).await.unwrap();
        assert!(states.iter().all(|s| *s == Occupancy::Free), "{states:?}");
        // The robot fits at both ends of the chain, and consecutive boxes' centre regions
        // overlap.
        let r = req.robot_radius_m;
        assert!(inside(world.start_m, &reply.corridor[0], r));
        assert!(inside(
            world.goal_m,
            &reply.corridor[reply.corridor.len() - 1],
            r
        ));
        for w in reply.corridor.windows(2) {
            assert!(
                (0..3).all(|i| w[0].0[i].max(w[1].0[i]) + r <= w[0].1[i].min(w[1].1[i]) - r),
                "{w:?}"
            );
        }
        assert!(reply.to_json()["output"] == "CORRIDOR");

        // Replanning from the same start with that plan's id: the corridor is reused whole
        // (the map has not changed), and the trajectory is valid.
        let mut again = PlanRequest::new(world.start_m, world.goal_m);
        again.previous_plan_id = reply.plan_id;
        let replan = client.plan(&again).await.unwrap();
        assert_valid_plan(&client, &again, &replan, "replan").await;
        let reuse = replan.reuse.expect("a replan says what it reused");
        assert_eq!(reuse.outcome, ReuseOutcome::Whole, "{reuse:?}");
        assert_eq!(reuse.boxes_reused as usize, reply.corridor.len());
        assert_eq!(replan.stats.cells_expanded, 0, "no path search");
        assert_ne!(replan.plan_id, reply.plan_id);

        // An id never given.
        again.previous_plan_id = Some(u64::MAX);
        let fresh = client.plan(&again).await.unwrap();
        assert_valid_plan(&client, &again, &fresh, "unknown id").await;
        assert_eq!(
            fresh.reuse.map(|u| u.outcome),
            Some(ReuseOutcome::UnknownPlan)
        );
        assert!(fresh.stats.cells_expanded > 0);
        server.stop().await;
    })
    .await;
}
