//! The planner's benchmark: seeded random forests and the map built from a real
//! recording.
//!
//! `cargo bench -p canopy-server --bench plan` (about a minute on 2 cores). Options after
//! `--`: `--worlds N` (forests, default 100), `--dense N` (dense forests, default 100),
//! `--pairs N` (start/goal pairs on the real map, default 40), `--repeat K` (plan each K times and keep the median run, default 1),
//! `--verbose` (each plan's statistics on stderr).
//!
//! 1. **Random forests.** Worlds of 120 cylinders and 40 blocks in 40 m × 40 m × 5 m at
//!    0.1 m (`plan::worlds::forest`), start and goal near opposite corners, about 50 m
//!    apart. Seeds are taken in order, keeping those a naive breadth-first search over robot
//!    positions calls solvable, until N are kept. Each is planned with the defaults (robot
//!    half edge 0.3 m, v_max 2 m/s, a_max 2 m/s², 0.2 m cells, degree 5, minimum jerk).
//!    Then dense forests, the same with 165 cylinders and 55 blocks (220 obstacles).
//! 2. **The real map.** The Ouster OS1-128 recording (`../shared/data/ouster_os1_128`, 3
//!    scans) built at 0.1 m; seeded pairs of positions 10–30 m apart within 2 m of the
//!    sensor's height, each with 0.4 m of known free space around it on every axis (the
//!    robot's 0.3 m plus half a 0.2 m search cell, what the planner needs at its ends), are
//!    planned with the same defaults.
//!
//! 3. **Replanning** on the Ouster recording as it streams in (see `replanning`).
//!
//! Reported: success, median and p95 of the total and of each phase, the mean cost of a
//! box query inside A* and inside inflation, query counts, trajectory lengths and
//! durations. Raw results with a note on the machine go to `benches/results/plan.md`.

mod common;

use std::fmt::Write as _;
use std::path::Path;
use std::time::Duration;

use canopy_recording::{self as recording, Frame};
use canopy_server::map::{InsertMode, OccupancyMap, Scan};
use canopy_server::plan::worlds::{forest, forest_is_solvable, free_points};
use canopy_server::plan::{plan, Aabb, PathSearch, PlanRequest, PlanStats};
use common::{machine, median};

fn p95(v: &[f64]) -> f64 {
    let mut v = v.to_vec();
    v.sort_by(f64::total_cmp);
    if v.is_empty() {
        return f64::NAN;
    }
    v[((v.len() as f64 * 0.95).ceil() as usize).clamp(1, v.len()) - 1]
}

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

#[derive(Default)]
struct Tally {
    attempts: usize,
    failures: Vec<String>,
    stats: Vec<PlanStats>,
    lengths: Vec<f64>,
    durations: Vec<f64>,
    boxes: Vec<f64>,
    straight: Vec<f64>,
}

impl Tally {
    /// Plans `req` on `map`; `what` names the plan in the failure list.
    fn run(&mut self, map: &OccupancyMap, req: &PlanRequest, what: &str) {
        self.attempts += 1;
        // Repeated runs (`--repeat K`) are identical but for time: keep the median one.
        let mut runs: Vec<_> = (0..arg("--repeat", 1).max(1))
            .map(|_| plan(map, req))
            .collect();
        runs.sort_by_key(|r| match r {
            Ok(p) => p.stats.total_time,
            Err(f) => f.stats.total_time,
        });
        let r = runs.swap_remove(runs.len() / 2);
        if std::env::args().any(|a| a == "--verbose") {
            match &r {
                Ok(p) => eprintln!("{:?}", p.stats),
                Err(f) => eprintln!("{}: {:?}", f.error, f.stats),
            }
        }
        match r {
            Ok(p) => {
                self.stats.push(p.stats);
                self.lengths.push(p.length_m);
                self.durations.push(p.duration_s);
                self.boxes.push(p.corridor.len() as f64);
                let (s, g) = (req.start.position_m, req.goal.position_m);
                self.straight
                    .push((0..3).map(|i| (s[i] - g[i]).powi(2)).sum::<f64>().sqrt());
            }
            Err(f) => self.failures.push(format!("{what}: {}", f.error)),
        }
    }

    fn table(&self, title: &str, out: &mut String) {
        let ok = self.stats.len();
        let _ = writeln!(
            out,
            "\n### {title}\n\nplanned {ok} of {} ({:.1} %)\n",
            self.attempts,
            100.0 * ok as f64 / self.attempts.max(1) as f64
        );
        let _ = writeln!(out, "| figure | median | p95 | max |\n|---|---:|---:|---:|");
        let col =
            |f: &dyn Fn(&PlanStats) -> f64| -> Vec<f64> { self.stats.iter().map(f).collect() };
        let rows: Vec<(&str, Vec<f64>)> = vec![
            ("total, ms", col(&|s| ms(s.total_time))),
            ("path (A*), ms", col(&|s| ms(s.path_time))),
            ("corridor, ms", col(&|s| ms(s.corridor_time))),
            ("QP, ms", col(&|s| ms(s.qp_time))),
            ("check, ms", col(&|s| ms(s.check_time))),
            ("A* box queries", col(&|s| s.path_queries as f64)),
            ("A* cells expanded", col(&|s| s.cells_expanded as f64)),
            ("corridor box queries", col(&|s| s.corridor_queries as f64)),
            ("check box queries", col(&|s| s.check_queries as f64)),
            ("corridor boxes (QP segments)", self.boxes.clone()),
            (
                "QP solves (3 per attempt: one per axis)",
                col(&|s| f64::from(s.qp_solves)),
            ),
            ("trajectory length, m", self.lengths.clone()),
            ("straight-line distance, m", self.straight.clone()),
            ("trajectory duration, s", self.durations.clone()),
        ];
        for (name, v) in rows {
            let max = v.iter().copied().fold(f64::NAN, f64::max);
            let _ = writeln!(
                out,
                "| {name} | {:.2} | {:.2} | {max:.2} |",
                median(&v),
                p95(&v)
            );
        }
        let mean_cost = |q: &dyn Fn(&PlanStats) -> (u64, Duration)| {
            let (n, t) = self
                .stats
                .iter()
                .map(q)
                .fold((0u64, Duration::ZERO), |a, b| (a.0 + b.0, a.1 + b.1));
            t.as_secs_f64() * 1e9 / n.max(1) as f64
        };
        let count = |k: PathSearch| self.stats.iter().filter(|s| s.path_search == k).count();
        // Plans whose two-voxel search found no way, found on one-voxel cells.
        let voxel = self.stats.iter().filter(|s| s.path_cell_m < 0.15).count();
        let _ = writeln!(
            out,
            "\npaths found by: the coarse grid {}, a fine tube {}, the whole fine grid {}, \
             one grid (cell size given) {}; {voxel} of them on one-voxel cells",
            count(PathSearch::Coarse),
            count(PathSearch::Tube),
            count(PathSearch::Whole),
            count(PathSearch::Single),
        );
        let _ = writeln!(
            out,
            "\nmean box-query cost: inside A* {:.0} ns, inside inflation {:.0} ns",
            mean_cost(&|s| (s.path_queries, s.path_query_time)),
            mean_cost(&|s| (s.corridor_queries, s.corridor_query_time)),
        );
        if !self.failures.is_empty() {
            let _ = writeln!(out, "\nfailures:");
            for f in &self.failures {
                let _ = writeln!(out, "- {f}");
            }
        }
    }
}

/// A row of a table: its name and the figure of one plan's statistics.
type Figure<'a> = (&'a str, &'a dyn Fn(&PlanStats) -> f64);

fn quantile(v: &[f64], q: f64) -> f64 {
    let mut v = v.to_vec();
    v.sort_by(f64::total_cmp);
    if v.is_empty() {
        return f64::NAN;
    }
    v[((v.len() as f64 * q).ceil() as usize).clamp(1, v.len()) - 1]
}

/// The third scenario, replanning: the Ouster recording's scans, four frames each, inserted
/// one frame per 100 ms of simulated time (the first scan before, then the rest and two
/// whole replays); after each frame the robot replans toward a fixed goal from the state on
/// its last trajectory at that time, once with its last corridor (`previous_corridor`) and
/// once from scratch, on the same map and state. The e2e test `replan.rs` does the same over
/// gRPC with the frames streaming in concurrently.
fn replanning(out: &mut String) {
    const PARTS: usize = 4;
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared/data/ouster_os1_128");
    let scans: Vec<Frame> = recording::open(&dir)
        .expect("open recording")
        .collect::<Result<_, _>>()
        .expect("read recording");
    let mut frames = Vec::new();
    for s in &scans {
        let n = s.points_sensor.len().div_ceil(PARTS);
        for chunk in s.points_sensor.chunks(n) {
            frames.push(Scan::sensor(
                chunk.to_vec(),
                s.pose.translation_m,
                s.pose.rotation_wxyz,
            ));
        }
    }
    let mut map = OccupancyMap::new(0.1).expect("map");
    for f in &frames[..PARTS] {
        map.insert_scan(f, InsertMode::fastest()).expect("insert");
    }
    let o = scans[0].origin_world().map(f64::from);
    let region = Aabb::new(
        [o[0] - 20.0, o[1] - 20.0, o[2] - 1.5],
        [o[0] + 20.0, o[1] + 20.0, o[2] + 1.5],
    );
    let points = free_points(&map, &region, 0.4, 200, 3);
    let mut pair = None;
    'find: for s in &points {
        for g in &points {
            let d = (0..3).map(|k| (s[k] - g[k]).powi(2)).sum::<f64>().sqrt();
            if (10.0..=20.0).contains(&d) && plan(&map, &PlanRequest::new(*s, *g)).is_ok() {
                pair = Some((*s, *g));
                break 'find;
            }
        }
    }
    let Some((start, goal)) = pair else {
        let _ = writeln!(out, "\n### Replanning\n\nno plannable start/goal pair");
        return;
    };
    let mut replay: Vec<&Scan> = frames[PARTS..].iter().collect();
    for _ in 0..2 {
        replay.extend(frames.iter());
    }
    let mut req = PlanRequest::new(start, goal);
    req.deadline = Some(Duration::from_millis(100));
    let mut last: Option<(canopy_server::plan::Plan, f64)> = None;
    let (mut with, mut scratch) = (Vec::new(), Vec::new());
    let mut outcomes: Vec<String> = Vec::new();
    let mut failures = 0;
    for (step, frame) in replay.iter().enumerate() {
        map.insert_scan(frame, InsertMode::fastest())
            .expect("insert");
        let now = 0.1 * (step + 1) as f64;
        if let Some((p, at)) = &last {
            let t = (now - at).min(p.duration_s);
            if let Some(s) = p.trajectory.eval(t) {
                let within = |v: [f64; 3], l: f64| {
                    let n = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
                    if n > l {
                        v.map(|c| c * l / n)
                    } else {
                        v
                    }
                };
                req.start.position_m = s.position_m;
                req.start.velocity_mps = within(s.velocity_mps, req.v_max_mps);
                req.start.acceleration_mps2 = within(s.acceleration_mps2, req.a_max_mps2);
            }
            let mut c = p.corridor.clone();
            c.dedup();
            req.previous_corridor = Some(c);
        }
        let scratch_req = PlanRequest {
            previous_corridor: None,
            ..req.clone()
        };
        match plan(&map, &scratch_req) {
            Ok(p) => scratch.push(p.stats),
            Err(f) => scratch.push(*f.stats),
        }
        match plan(&map, &req) {
            Ok(p) => {
                with.push(p.stats);
                if let Some(u) = p.reuse {
                    outcomes.push(format!("{:?}", u.outcome));
                }
                last = Some((p, now));
            }
            Err(f) => {
                failures += 1;
                with.push(*f.stats);
            }
        }
    }
    let reused = outcomes
        .iter()
        .filter(|o| *o == "Whole" || *o == "Partial")
        .count();
    let whole = outcomes.iter().filter(|o| *o == "Whole").count();
    let _ = writeln!(
        out,
        "\n### Replanning: ouster_os1_128, a frame (a quarter scan) inserted every 100 ms, \
         a replan after each\n\n{} replans toward a goal {:.1} m away, {failures} failed; \
         corridor reused in {reused} of {} (whole {whole})\n",
        replay.len(),
        (0..3)
            .map(|k| (start[k] - goal[k]).powi(2))
            .sum::<f64>()
            .sqrt(),
        outcomes.len()
    );
    let _ = writeln!(
        out,
        "| figure | with the last corridor: p50 | p99 | from scratch: p50 | p99 |\n\
         |---|---:|---:|---:|---:|"
    );
    let rows: [Figure<'_>; 9] = [
        ("total, ms", &|s| ms(s.total_time)),
        ("path (A*), ms", &|s| ms(s.path_time)),
        ("corridor, ms", &|s| ms(s.corridor_time)),
        ("QP, ms", &|s| ms(s.qp_time)),
        ("check, ms", &|s| ms(s.check_time)),
        ("A* cells expanded", &|s| s.cells_expanded as f64),
        ("path + corridor box queries", &|s| {
            (s.path_queries + s.corridor_queries) as f64
        }),
        ("QP solves", &|s| f64::from(s.qp_solves)),
        ("QP time scale", &|s| s.time_scale),
    ];
    for (name, f) in rows {
        let a: Vec<f64> = with.iter().map(f).collect();
        let b: Vec<f64> = scratch.iter().map(f).collect();
        let _ = writeln!(
            out,
            "| {name} | {:.2} | {:.2} | {:.2} | {:.2} |",
            quantile(&a, 0.5),
            quantile(&a, 0.99),
            quantile(&b, 0.5),
            quantile(&b, 0.99)
        );
    }
}

fn arg(name: &str, default: usize) -> usize {
    let args: Vec<String> = std::env::args().collect();
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1))
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

/// The first `worlds` solvable forests of `cylinders` cylinders and `blocks` blocks
/// (seeds in order, the unsolvable ones skipped), each planned with the defaults.
fn forests(worlds: usize, cylinders: usize, blocks: usize, title: &str, out: &mut String) {
    let mut tally = Tally::default();
    let mut seed = 0u64;
    let mut skipped = 0;
    while tally.attempts < worlds && seed < 100 * worlds as u64 + 100 {
        let w = forest(seed, 0.1, cylinders, blocks).expect("world");
        seed += 1;
        let req = PlanRequest::new(w.start_m, w.goal_m);
        if !forest_is_solvable(&w, req.robot_radius_m, 0.1) {
            skipped += 1;
            continue;
        }
        tally.run(&w.map, &req, &format!("seed {}", seed - 1));
    }
    tally.table(
        &format!(
            "{title}: {} solvable worlds (seeds 0..{seed}, {skipped} unsolvable skipped)",
            tally.attempts
        ),
        out,
    );
}

fn main() {
    let worlds = arg("--worlds", 100);
    let pairs = arg("--pairs", 40);
    let dense = arg("--dense", 100);
    let mut out = String::new();
    let _ = writeln!(out, "## Planner benchmark\n\nmachine: {}", machine());

    // 1. Forests, then dense ones.
    forests(worlds, 120, 40, "Random forests", &mut out);
    forests(
        dense,
        165,
        55,
        "Dense forests (165 cylinders, 55 blocks)",
        &mut out,
    );

    // 2. The real map.
    let graph =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared/data/ouster_os1_128/scans.graph");
    let frames: Vec<Frame> = recording::open(&graph)
        .expect("open recording")
        .collect::<Result<_, _>>()
        .expect("read recording");
    let mut map = OccupancyMap::new(0.1).expect("map");
    for f in &frames {
        let scan = Scan::world(f.points_world(), f.origin_world());
        map.insert_scan(&scan, InsertMode::fastest())
            .expect("insert");
    }
    let o = frames[0].origin_world().map(f64::from);
    let region = Aabb::new(
        [o[0] - 30.0, o[1] - 30.0, o[2] - 2.0],
        [o[0] + 30.0, o[1] + 30.0, o[2] + 2.0],
    );
    // Free for the robot's cube grown by half a fine search cell: the clearance the
    // planner needs at its ends (`PlanRequest::start`).
    let points = free_points(&map, &region, 0.4, 8 * pairs, 7);
    let mut real = Tally::default();
    let mut i = 0;
    while real.attempts < pairs && i + 1 < points.len() {
        let (s, g) = (points[i], points[i + 1]);
        i += 2;
        let d = (0..3).map(|k| (s[k] - g[k]).powi(2)).sum::<f64>().sqrt();
        if !(10.0..=30.0).contains(&d) {
            continue;
        }
        real.run(
            &map,
            &PlanRequest::new(s, g),
            &format!("pair {}", real.attempts),
        );
    }
    real.table(
        &format!(
            "Real map: ouster_os1_128 at 0.1 m, {} seeded free start/goal pairs 10–30 m apart",
            real.attempts
        ),
        &mut out,
    );
    replanning(&mut out);
    print!("{out}");
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("benches/results/plan.md");
    if let Err(e) = std::fs::write(&path, &out) {
        eprintln!("could not write {}: {e}", path.display());
    }
}
