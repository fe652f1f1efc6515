//! Replanning at 10 Hz over gRPC while the map changes: one client replays the Ouster
//! OS1-128 recording (KITTI layout, each scan sent as four frames) into a real server at
//! 10 Hz, while a second client replans toward a fixed goal every 100 ms from the state
//! sampled on its last trajectory at that time, naming its last plan as
//! `previous_plan_id`. Afterwards the same frames are inserted, one by one, into an engine
//! map in this process (the server applies exactly the engine's insertion), and every
//! returned plan is checked against the map at the version it was planned on.
//!
//! Prints the replanning latency p50 / p99, how much of it the planner itself took (the
//! rest is waiting for the lock and a core, and the call), and how often the corridor was
//! reused; timings are not asserted (they belong to `server/benches/plan.rs`).

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use canopy_client::map_client::ReuseOutcome;
use canopy_client::recording::{self, Frame};
use canopy_client::{IngestOptions, KinematicState, MapClient, PlanReply, PlanRequest};
use canopy_server::map::{BoxState, InsertMode, OccupancyMap, Scan};
use canopy_server::plan::worlds::free_points;
use canopy_server::plan::{self, Aabb};
use canopy_server::service::ServiceConfig;
use canopy_tests::data_dir;

use crate::service::{bounded, Server};

const RES: f64 = 0.1;
/// Each scan goes to the server as this many frames (about 27,000 points each).
const PARTS: usize = 4;
/// Times the whole recording is replayed after the first scan.
const REPLAYS: usize = 2;
const PERIOD: Duration = Duration::from_millis(100);
const TOL: f64 = 1e-6;

/// The recording's scans, each split into [`PARTS`] frames, numbered in order.
fn part_frames() -> Vec<Frame> {
    let scans: Vec<Frame> = recording::open(&data_dir().join("ouster_os1_128"))
        .unwrap()
        .collect::<Result<_, _>>()
        .unwrap();
    assert_eq!(
        scans.len(),
        3,
        "the Ouster recording's KITTI folder has 3 scans"
    );
    let mut out = Vec::new();
    for s in &scans {
        let n = s.points_sensor.len().div_ceil(PARTS);
        for chunk in s.points_sensor.chunks(n) {
            out.push(Frame {
                seq: out.len() as u64,
                pose: s.pose,
                points_sensor: chunk.to_vec(),
            });
        }
    }
    out
}

/// What the server does with a frame sent in the sensor frame.
fn insert(map: &mut OccupancyMap, f: &Frame) {
    let scan = Scan::sensor(
        f.points_sensor.clone(),
        f.pose.translation_m,
        f.pose.rotation_wxyz,
    );
    map.insert_scan(&scan, InsertMode::fastest()).unwrap();
}

fn norm(v: [f64; 3]) -> f64 {
    (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt()
}

fn scaled_within(v: [f64; 3], limit: f64) -> [f64; 3] {
    let n = norm(v);
    if n > limit {
        v.map(|c| c * limit / n)
    } else {
        v
    }
}

/// The state on `reply`'s trajectory `t_s` after it starts (at rest at its end once it
/// is over). Velocity and acceleration are held within the limits, which the trajectory
/// meets only to the solver's tolerance.
fn state_at(reply: &PlanReply, t_s: f64, req: &PlanRequest) -> KinematicState {
    let t = t_s.min(reply.duration_s);
    let (Some(p), Some(v), Some(a)) = (reply.eval(t, 0), reply.eval(t, 1), reply.eval(t, 2)) else {
        panic!("a successful plan without segments");
    };
    KinematicState {
        position_m: p,
        velocity_mps: scaled_within(v, req.v_max_mps),
        acceleration_mps2: scaled_within(a, req.a_max_mps2),
    }
}

/// Everything the plan promises, against the engine's map at the plan's version.
fn assert_valid_on(map: &OccupancyMap, req: &PlanRequest, p: &PlanReply, what: &str) {
    let r = req.robot_radius_m;
    let free = |lo: [f64; 3], hi: [f64; 3]| map.query_box(lo, hi).unwrap() == BoxState::Free;
    assert!(!p.segments.is_empty(), "{what}: no segments");
    assert_eq!(
        p.segments.len(),
        p.corridor.len(),
        "{what}: one box per segment"
    );
    for (i, (s, b)) in p.segments.iter().zip(&p.corridor).enumerate() {
        assert!(free(b.0, b.1), "{what}: corridor box {i} {b:?} not free");
        for c in &s.control_points_m {
            assert!(
                (0..3).all(|k| c[k] >= b.0[k] + r - TOL && c[k] <= b.1[k] - r + TOL),
                "{what}: control point {c:?} of segment {i} outside {b:?} shrunk by {r}"
            );
        }
    }
    let first = &p.segments[0];
    let last = &p.segments[p.segments.len() - 1];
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
    ] {
        let d = norm(std::array::from_fn(|k| got[k] - want[k]));
        assert!(d <= 1e-4, "{what}: {name} {got:?}, wanted {want:?}");
    }
    assert!(p.samples.len() >= 2, "{what}: samples");
    for s in &p.samples {
        let q = s.position_m;
        assert!(
            free(q.map(|c| c - r), q.map(|c| c + r)),
            "{what}: the robot's box at {q:?} (t = {} s) is not free",
            s.t_s
        );
        assert!(
            norm(s.velocity_mps) <= req.v_max_mps * (1.0 + TOL),
            "{what}: speed"
        );
        assert!(
            norm(s.acceleration_mps2) <= req.a_max_mps2 * (1.0 + TOL),
            "{what}: acc"
        );
    }
}

fn quantile(sorted: &[f64], q: f64) -> f64 {
    let i = ((sorted.len() as f64 * q).ceil() as usize).clamp(1, sorted.len()) - 1;
    sorted[i]
}

/// A start and a goal 10–20 m apart in the map's free space that the engine plans between.
fn start_and_goal(map: &OccupancyMap, origin: [f64; 3]) -> ([f64; 3], [f64; 3]) {
    let region = Aabb::new(
        [origin[0] - 20.0, origin[1] - 20.0, origin[2] - 1.5],
        [origin[0] + 20.0, origin[1] + 20.0, origin[2] + 1.5],
    );
    let points = free_points(map, &region, 0.4, 200, 3);
    for s in &points {
        for g in &points {
            let d = norm(std::array::from_fn(|k| g[k] - s[k]));
            if (10.0..=20.0).contains(&d)
                && plan::plan(map, &plan::PlanRequest::new(*s, *g)).is_ok()
            {
                return (*s, *g);
            }
        }
    }
    panic!("no plannable pair among {} free points", points.len());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn replanning_at_10_hz_while_the_ouster_recording_streams_in() {
    bounded(async {
        let frames = part_frames();
        let server = Server::start(ServiceConfig::default()).await;
        let url = format!("http://{}", server.addr);
        let writer = MapClient::connect(&url).await.unwrap();
        let planner = MapClient::connect(&url).await.unwrap();

        // The first scan, before the plans start: there is free space to plan in.
        let first: Vec<Frame> = frames[..PARTS].to_vec();
        let summary = writer
            .ingest(
                first.clone().into_iter().map(Ok),
                &IngestOptions::default(),
                |_| {},
            )
            .await
            .unwrap();
        let v0 = summary.acks.last().unwrap().map_version;
        let mut map = OccupancyMap::new(RES).unwrap();
        for f in &first {
            insert(&mut map, f);
        }
        let origin = first[0].origin_world().map(f64::from);
        let (start, goal) = start_and_goal(&map, origin);

        // The rest of the first pass, then whole replays, at 10 Hz.
        let mut replay: Vec<Frame> = frames[PARTS..].to_vec();
        for _ in 0..REPLAYS {
            replay.extend(frames.iter().cloned());
        }
        for (i, f) in replay.iter_mut().enumerate() {
            f.seq = (PARTS + i) as u64;
        }
        let sent = replay.clone();
        let ingest = tokio::spawn(async move {
            let options = IngestOptions {
                rate_hz: Some(10.0),
                ..IngestOptions::default()
            };
            writer
                .ingest(replay.into_iter().map(Ok), &options, |_| {})
                .await
        });

        let mut req = PlanRequest::new(start, goal);
        req.deadline = Some(PERIOD);
        let mut last: Option<(PlanReply, Instant)> = None;
        let mut plans: Vec<(PlanRequest, PlanReply)> = Vec::new();
        let mut latencies = Vec::new();
        let (mut planning, mut waiting) = (Vec::new(), Vec::new());
        let mut statuses: BTreeMap<String, usize> = BTreeMap::new();
        let mut next = tokio::time::Instant::now();
        while !ingest.is_finished() {
            tokio::time::sleep_until(next).await;
            next += PERIOD;
            let sent_at = Instant::now();
            if let Some((reply, at)) = &last {
                req.start = state_at(reply, at.elapsed().as_secs_f64(), &req);
                req.previous_plan_id = reply.plan_id;
            }
            let reply = planner.plan(&req).await.unwrap();
            let latency_ms = sent_at.elapsed().as_secs_f64() * 1e3;
            latencies.push(latency_ms);
            // The planner's own time, from the reply; the rest is waiting (for the read
            // lock behind a frame being applied, for a core, for the blocking pool) and
            // the call itself.
            let planning_ms = reply.stats.total_time_s * 1e3;
            planning.push(planning_ms);
            waiting.push((latency_ms - planning_ms).max(0.0));
            *statuses.entry(reply.status.to_string()).or_default() += 1;
            if reply.is_success() {
                assert_eq!(
                    reply.reuse.is_some(),
                    req.previous_plan_id.is_some(),
                    "a replan says what it reused"
                );
                assert!(reply.plan_id.is_some(), "a success has an id");
                plans.push((req.clone(), reply.clone()));
                last = Some((reply, sent_at));
            }
        }
        let summary = ingest.await.unwrap().unwrap();
        assert_eq!(summary.acks.len(), sent.len());

        // Every plan against the engine's map at its version.
        let mut by_version: BTreeMap<u64, Vec<&(PlanRequest, PlanReply)>> = BTreeMap::new();
        for p in &plans {
            by_version.entry(p.1.map_version).or_default().push(p);
        }
        let versions: Vec<u64> = std::iter::once(v0)
            .chain(summary.acks.iter().map(|a| a.map_version))
            .collect();
        for v in by_version.keys() {
            assert!(
                versions.contains(v),
                "plan at version {v}, not one of {versions:?}"
            );
        }
        let mut checked = 0;
        let mut version = v0;
        let mut frames_in = sent.iter().zip(&summary.acks);
        loop {
            for (req, reply) in by_version.get(&version).into_iter().flatten() {
                assert_valid_on(&map, req, reply, &format!("plan at version {version}"));
                checked += 1;
            }
            match frames_in.next() {
                Some((f, ack)) => {
                    insert(&mut map, f);
                    version = ack.map_version;
                }
                None => break,
            }
        }
        assert_eq!(checked, plans.len());

        let replans: Vec<_> = plans.iter().filter_map(|(_, r)| r.reuse).collect();
        let reused = replans
            .iter()
            .filter(|u| matches!(u.outcome, ReuseOutcome::Whole | ReuseOutcome::Partial))
            .count();
        let whole = replans
            .iter()
            .filter(|u| u.outcome == ReuseOutcome::Whole)
            .count();
        latencies.sort_by(f64::total_cmp);
        planning.sort_by(f64::total_cmp);
        waiting.sort_by(f64::total_cmp);
        println!(
            "where the time went: planning p50 {:.2} ms, p99 {:.2} ms (the server's plan \
             statistics); the rest (lock, scheduling, the call) p50 {:.2} ms, p99 {:.2} ms",
            quantile(&planning, 0.5),
            quantile(&planning, 0.99),
            quantile(&waiting, 0.5),
            quantile(&waiting, 0.99),
        );
        println!(
            "replanning over gRPC at 10 Hz with the Ouster recording streaming in at 10 Hz: \
             {} plans, {} successes ({statuses:?}), latency p50 {:.2} ms, p99 {:.2} ms, \
             max {:.2} ms; corridor reused in {reused} of {} replans ({whole} whole); \
             map versions {v0}..{version}",
            latencies.len(),
            plans.len(),
            quantile(&latencies, 0.5),
            quantile(&latencies, 0.99),
            latencies[latencies.len() - 1],
            replans.len(),
        );
        assert!(latencies.len() >= 20, "{} plans", latencies.len());
        assert!(
            2 * plans.len() >= latencies.len(),
            "only {} of {} plans succeeded: {statuses:?}",
            plans.len(),
            latencies.len()
        );
        assert!(reused > 0, "no replan reused its corridor: {replans:?}");
        assert!(
            by_version.len() > 1,
            "every plan saw the same map version: the map did not change under them"
        );
        server.stop().await;
    })
    .await;
}
