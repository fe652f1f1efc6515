//! The map engine's benchmark, side by side with OctoMap on the same recordings.
//!
//! `cargo bench -p canopy-server --bench map` runs everything (a few minutes on 2 cores).
//! Options after `--`: `--quick` (fewer repetitions), `--no-octomap`, `--no-peers`, `--only
//! insert|saturate|cores|query|memory|walk|files`; `CANOPY_BENCH_RECORDING=name` limits the
//! recordings.
//!
//! OctoMap's figures come from `octomap_bench.cpp` beside this file, compiled against
//! Debian's `liboctomap-dev` and run in the same bench run, on the same data. The peers'
//! figures (Bonxai and DUFOMap, in the insertion and saturation tables) come from their
//! harnesses in `../shared/peers`, built there into `target/` and never copied into the
//! project (`peers.rs`). Every figure is a median over repetitions, the engines taking turns
//! repetition by repetition, and ratios compare medians. Beside them is the walk's floor:
//! the voxel steps of the recording's rays times the best nanoseconds per step any walk
//! reached in the same run. The report is printed as markdown and kept, with a note on the
//! machine, in `benches/results/latest.md`.

mod common;

mod octomap;
mod peers;

use common::median;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

use canopy_recording::{self as recording, Frame};
use canopy_server::map::reference::{self, read_native_naive};
use canopy_server::map::{
    BoxState, InsertMode, NativeMeta, OccupancyMap, RayWalk, Scan, ScanWalker,
};
use canopy_server::plan::worlds::SplitMix64;
use canopy_server::store::{Durability, Store, StoreConfig};

struct Args {
    quick: bool,
    octomap: bool,
    peers: bool,
    only: Option<String>,
}

fn args() -> Args {
    let a: Vec<String> = std::env::args().collect();
    let only = a
        .iter()
        .position(|s| s == "--only")
        .and_then(|i| a.get(i + 1).cloned());
    Args {
        quick: a.iter().any(|s| s == "--quick"),
        octomap: !a.iter().any(|s| s == "--no-octomap"),
        peers: !a.iter().any(|s| s == "--no-peers"),
        only,
    }
}

fn data_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared/data")
}

/// A recording loaded into memory: (origin, world points) per frame.
struct Scans {
    name: &'static str,
    graph: PathBuf,
    frames: Vec<Scan>,
    points: usize,
}

fn load(name: &'static str) -> Scans {
    let graph = data_dir().join(name).join("scans.graph");
    let frames: Vec<Frame> = recording::open(&graph)
        .expect("open recording")
        .collect::<Result<_, _>>()
        .expect("read recording");
    let frames: Vec<_> = frames
        .iter()
        .map(|f| Scan::world(f.points_world(), f.origin_world()))
        .collect();
    let points = frames.iter().map(|f| f.points.len()).sum();
    Scans {
        name,
        graph,
        frames,
        points,
    }
}

fn insert_all(map: &mut OccupancyMap, scans: &Scans) {
    for scan in &scans.frames {
        map.insert_scan(scan, InsertMode::fastest())
            .expect("insert");
    }
}

fn build(scans: &Scans) -> OccupancyMap {
    let mut map = OccupancyMap::new(0.1).expect("map");
    insert_all(&mut map, scans);
    map
}

/// Seconds to build the map of a recording from empty, one figure per repetition, each
/// scan's rays walked on up to `threads` threads.
fn time_insert(scans: &Scans, reps: usize, threads: usize) -> Vec<f64> {
    (0..reps)
        .map(|_| {
            let mut map = OccupancyMap::new(0.1).expect("map");
            map.set_threads(threads);
            let s = Instant::now();
            insert_all(&mut map, scans);
            s.elapsed().as_secs_f64()
        })
        .collect()
}

/// The cores here (the threads an all-core insertion uses).
fn cores() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

/// Medians of building the map on one thread and on `threads`, the two interleaved
/// repetition by repetition so that a loaded machine slows both alike.
fn time_insert_both(scans: &Scans, reps: usize, threads: usize) -> (f64, f64) {
    let (mut one, mut all) = (Vec::new(), Vec::new());
    for _ in 0..reps {
        one.extend(time_insert(scans, 1, 1));
        all.extend(time_insert(scans, 1, threads));
    }
    (median(&one), median(&all))
}

/// (first pass, sixth pass) seconds inserting the same scans six times over.
fn time_saturate(scans: &Scans, reps: usize, threads: usize) -> (Vec<f64>, Vec<f64>) {
    let (mut first, mut sixth) = (Vec::new(), Vec::new());
    for _ in 0..reps {
        let mut map = OccupancyMap::new(0.1).expect("map");
        map.set_threads(threads);
        for pass in 0..6 {
            let s = Instant::now();
            insert_all(&mut map, scans);
            let e = s.elapsed().as_secs_f64();
            match pass {
                0 => first.push(e),
                5 => sixth.push(e),
                _ => {}
            }
        }
    }
    (first, sixth)
}

fn ms(s: f64) -> String {
    if s < 0.01 {
        format!("{:.2} ms", s * 1e3)
    } else {
        format!("{:.1} ms", s * 1e3)
    }
}

fn ns(v: f64) -> String {
    if v < 10_000.0 {
        format!("{v:.0} ns")
    } else {
        format!("{:.1} µs", v / 1e3)
    }
}

/// Box state by checking every finest voxel with a point lookup (the naive reference).
fn query_by_points(map: &OccupancyMap, min: [f64; 3], max: [f64; 3]) -> BoxState {
    let (lo, hi) = map.box_keys(min, max).expect("box");
    let mut unknown = false;
    for x in lo[0]..=hi[0] {
        for y in lo[1]..=hi[1] {
            for z in lo[2]..=hi[2] {
                match map.voxel_logodds([x as i32, y as i32, z as i32]) {
                    Some(v) if map.model().is_occupied(v) => return BoxState::Occupied,
                    Some(_) => {}
                    None => unknown = true,
                }
            }
        }
    }
    if unknown {
        BoxState::Unknown
    } else {
        BoxState::Free
    }
}

/// Box state by iterating the leaves that overlap the box.
fn query_by_leaves(map: &OccupancyMap, min: [f64; 3], max: [f64; 3]) -> BoxState {
    let (lo, hi) = map.box_keys(min, max).expect("box");
    let want: u64 = (0..3).map(|i| (hi[i] - lo[i] + 1) as u64).product();
    let mut occupied = false;
    let mut covered = 0u64;
    map.visit_leaves(min, max, None, |l| {
        occupied |= map.model().is_occupied(l.logodds);
        let mut vol = 1u64;
        for i in 0..3 {
            let a = i64::from(l.key_min[i]).max(lo[i]);
            let b = (i64::from(l.key_min[i]) + l.edge_voxels as i64 - 1).min(hi[i]);
            vol *= (b - a + 1).max(0) as u64;
        }
        covered += vol;
    })
    .expect("box");
    if occupied {
        BoxState::Occupied
    } else if covered < want {
        BoxState::Unknown
    } else {
        BoxState::Free
    }
}

/// Median nanoseconds of `f` over `reps` calls, with its answer.
fn time_ns(reps: usize, mut f: impl FnMut() -> BoxState) -> (f64, BoxState) {
    let mut t = Vec::with_capacity(reps);
    let mut answer = BoxState::Free;
    for _ in 0..reps {
        let s = Instant::now();
        answer = std::hint::black_box(f());
        t.push(s.elapsed().as_nanos() as f64);
    }
    (median(&t), answer)
}

fn machine_note() -> String {
    format!(
        "{}; Canopy built with cargo's bench profile; OctoMap 1.9 from Debian (liboctomap-dev), compiled -O2",
        common::machine()
    )
}

fn main() {
    let args = args();
    let want = |what: &str| args.only.as_deref().is_none_or(|o| o == what);
    let reps = if args.quick { 3 } else { 7 };
    let rec = std::env::var("CANOPY_BENCH_RECORDING").ok();
    let names = ["velodyne_vlp16", "octomap_scan", "ouster_os1_128"];
    let all: Vec<Scans> = names
        .iter()
        .filter(|n| rec.as_deref().is_none_or(|r| r == **n))
        .map(|n| load(n))
        .collect();
    let bin = if args.octomap && args.only.as_deref() != Some("walk") {
        match octomap::build() {
            Ok(b) => Some(b),
            Err(e) => {
                eprintln!("OctoMap comparison skipped: {e}");
                None
            }
        }
    } else {
        None
    };
    let mut report = String::new();
    let mut out = |s: String| {
        println!("{s}");
        report.push_str(&s);
        report.push('\n');
    };
    out(format!("Machine: {}.\n", machine_note()));
    let mut octo_memory: Vec<(&str, u64, u64)> = Vec::new();
    let peers = if args.peers && (want("insert") || want("saturate")) {
        peers::Peers::prepare()
    } else {
        peers::Peers::off()
    };
    let floors = if want("insert") || want("saturate") {
        walk_floors(&all, reps)
    } else {
        Vec::new()
    };
    let best_ns = floors
        .iter()
        .min_by(|a, b| a.ns_per_step.total_cmp(&b.ns_per_step));
    let floor_s = |name: &str| {
        let best = best_ns?;
        let f = floors.iter().find(|f| f.name == name)?;
        Some(f.steps as f64 * best.ns_per_step * 1e-9)
    };
    let med = |t: &[f64]| (!t.is_empty()).then(|| median(t));
    let peer_notes = |out: &mut dyn FnMut(String)| {
        for why in peers.skipped() {
            out(format!("{why}.\n"));
        }
    };

    if want("insert") {
        let n = cores();
        out(format!(
            "### Insertion at 0.1 m, map built from empty: one core, and all {n} (each scan's rays and apply step split across threads)\n"
        ));
        let best = best_ns.map_or("the best ns per step".into(), |b| {
            format!(
                "{:.2} ns per step (the {} walk on {}, the best per step in this run)",
                b.ns_per_step, b.walk, b.name
            )
        });
        out(format!(
            "The engines take turns, repetition by repetition; OctoMap and the peers run as \
             processes of their own. Bonxai and DUFOMap: their harnesses from \
             `../shared/peers`, timing only their insertion call (`insert_s`). Walk floor: \
             the recording's voxel steps times {best}.\n"
        ));
        let mut head = format!(
            "| recording | points | Canopy, 1 core | Canopy, {n} cores | {n} cores / 1 | OctoMap | OctoMap / Canopy {n} cores |"
        );
        let mut rule = String::from("|---|---|---|---|---|---|---|");
        for p in peers::ALL {
            head.push_str(&format!(" {0} | {0} / Canopy |", p.name()));
            rule.push_str("---|---|");
        }
        head.push_str(" walk floor | Canopy / floor |");
        rule.push_str("---|---|");
        out(head);
        out(rule);
        for scans in &all {
            let big = scans.name == "ouster_os1_128";
            let r = if big { reps.min(3) } else { reps };
            let octo_r = if bin.is_none() {
                0
            } else if big {
                1
            } else {
                reps.min(5)
            };
            let kitti = data_dir().join(scans.name);
            let (mut one, mut ours, mut octo) = (Vec::new(), Vec::new(), Vec::new());
            let mut theirs = vec![Vec::new(); peers::ALL.len()];
            for i in 0..r.max(octo_r) {
                if i < r {
                    one.extend(time_insert(scans, 1, 1));
                    ours.extend(time_insert(scans, 1, n));
                }
                if let (true, Some(b)) = (i < octo_r, &bin) {
                    match octomap::insert(b, &scans.graph, 0.1, 1, 1) {
                        Ok(res) => {
                            if i == 0 {
                                octo_memory.push((scans.name, res.memory_bytes, res.nodes));
                            }
                            octo.extend(res.pass_seconds.first().and_then(|p| p.first()));
                        }
                        Err(e) => eprintln!("OctoMap insert failed: {e}"),
                    }
                }
                if i < r {
                    peers.each(&mut theirs, |p| peers.insert(p, &kitti));
                }
            }
            let (one, ours) = (median(&one), median(&ours));
            let octo = med(&octo);
            let mut row = format!(
                "| {} | {} | {} | {} | {:.2}x | {} | {} |",
                scans.name,
                scans.points,
                ms(one),
                ms(ours),
                one / ours,
                octo.map_or("-".into(), ms),
                octo.map_or("-".into(), |o| format!("{:.1}x", o / ours)),
            );
            for t in &theirs {
                let m = med(t);
                row.push_str(&format!(
                    " {} | {} |",
                    m.map_or("-".into(), ms),
                    m.map_or("-".into(), |m| format!("{:.2}x", m / ours))
                ));
            }
            let floor = floor_s(scans.name);
            row.push_str(&format!(
                " {} | {} |",
                floor.map_or("-".into(), ms),
                floor.map_or("-".into(), |f| format!("{:.1}x", ours / f))
            ));
            out(row);
        }
        out(String::new());
        peer_notes(&mut out);
        out(
            "Voxel steps: the voxels each ray's exact walk steps into (`reference::ray_keys`, \
             OctoMap's DDA), summed over the recording's rays. ns per step: the fastest walk's \
             best repetition computing the recording's scan updates apart from the map \
             (nothing applied), over its steps.\n"
                .into(),
        );
        out("| recording | scans | voxel steps | steps per scan | fastest walk | its ns per step | floor (steps x best ns per step) |".into());
        out("|---|---|---|---|---|---|---|".into());
        for f in &floors {
            out(format!(
                "| {} | {} | {} | {} | {} | {:.2} | {} |",
                f.name,
                f.scans,
                f.steps,
                f.steps / f.scans.max(1) as u64,
                f.walk,
                f.ns_per_step,
                floor_s(f.name).map_or("-".into(), ms),
            ));
        }
        out(String::new());
    }

    if want("saturate") {
        out(format!(
            "### Re-inserting saturated space (each recording, six passes into one map; Canopy on all {} cores)\n",
            cores()
        ));
        out(
            "Canopy and OctoMap time each pass. The peers' harnesses time a whole run, so each \
             inserts the recording 1, 5 and 10 times over into one map (KITTI folders listing \
             the same scans again) and its sixth pass is (10 passes - 5 passes) / 5, the mean \
             of passes 6-10, all in saturated space. OctoMap skips the Ouster recording (six \
             passes take minutes).\n"
                .into(),
        );
        out("| recording | engine | first pass | sixth pass | first / sixth | sixth / Canopy's sixth | walk floor | sixth / floor |".into());
        out("|---|---|---|---|---|---|---|---|".into());
        for scans in &all {
            let big = scans.name == "ouster_os1_128";
            let kitti = data_dir().join(scans.name);
            let folders: Option<[peers::Repeated; 2]> = if !peers::ALL.iter().any(|p| peers.has(*p))
            {
                None
            } else {
                match (
                    peers::Repeated::new(&kitti, scans.name, 5),
                    peers::Repeated::new(&kitti, scans.name, 10),
                ) {
                    (Ok(a), Ok(b)) => Some([a, b]),
                    (Err(e), _) | (_, Err(e)) => {
                        eprintln!("peers' saturation skipped: {e}");
                        None
                    }
                }
            };
            let (r, octo_r) = (
                reps.min(5),
                if big || bin.is_none() { 0 } else { reps.min(3) },
            );
            let peer_r = if folders.is_some() { reps.min(3) } else { 0 };
            let (mut first, mut sixth) = (Vec::new(), Vec::new());
            let (mut octo_first, mut octo_sixth) = (Vec::new(), Vec::new());
            let n = peers::ALL.len();
            let (mut p1, mut p6) = (vec![Vec::new(); n], vec![Vec::new(); n]);
            for i in 0..r.max(octo_r).max(peer_r) {
                if i < r {
                    let (f, s) = time_saturate(scans, 1, cores());
                    first.extend(f);
                    sixth.extend(s);
                }
                if let (true, Some(b)) = (i < octo_r, &bin) {
                    match octomap::insert(b, &scans.graph, 0.1, 6, 1) {
                        Ok(res) => {
                            if let Some(p) = res.pass_seconds.first() {
                                octo_first.extend(p.first());
                                octo_sixth.extend(p.get(5));
                            }
                        }
                        Err(e) => eprintln!("OctoMap saturation run failed: {e}"),
                    }
                }
                if let (true, Some([x5, x10])) = (i < peer_r, &folders) {
                    peers.each(&mut p1, |p| peers.insert(p, &kitti));
                    peers.each(&mut p6, |p| peers.sixth_pass(p, x5, x10));
                }
            }
            let ours = median(&sixth);
            let floor = floor_s(scans.name);
            let mut row = |engine: &str, f: Option<f64>, s: Option<f64>| {
                let cell = |v: Option<f64>| v.map_or("-".to_owned(), ms);
                let ratio = |a: Option<f64>, b: Option<f64>, digits: usize| match (a, b) {
                    (Some(a), Some(b)) => format!("{:.*}x", digits, a / b),
                    _ => "-".to_owned(),
                };
                out(format!(
                    "| {} | {engine} | {} | {} | {} | {} | {} | {} |",
                    scans.name,
                    cell(f),
                    cell(s),
                    ratio(f, s, 2),
                    ratio(s, Some(ours), 2),
                    cell(floor),
                    ratio(s, floor, 1),
                ));
            };
            row("Canopy", med(&first), Some(ours));
            if octo_r > 0 {
                row("OctoMap", med(&octo_first), med(&octo_sixth));
            }
            for (i, p) in peers::ALL.iter().enumerate() {
                if peers.has(*p) && peer_r > 0 {
                    row(&p.name(), med(&p1[i]), med(&p6[i]));
                }
            }
        }
        out(String::new());
        peer_notes(&mut out);
    }

    if want("cores") {
        let n = cores();
        out(format!("### All {n} cores: one map with each scan split across threads, or one map per thread\n"));
        out(format!(
            "| recording | one map, one thread | one map, {n} threads per scan | gain | two maps, two threads (wall) | throughput gain |"
        ));
        out("|---|---|---|---|---|---|".into());
        for scans in &all {
            let r = if scans.name == "ouster_os1_128" {
                1
            } else {
                reps.min(5)
            };
            let (one, split) = time_insert_both(scans, r, n);
            let two: Vec<f64> = (0..r)
                .map(|_| {
                    let s = Instant::now();
                    std::thread::scope(|sc| {
                        for _ in 0..2 {
                            sc.spawn(|| {
                                std::hint::black_box(build(scans));
                            });
                        }
                    });
                    s.elapsed().as_secs_f64()
                })
                .collect();
            let two = median(&two);
            out(format!(
                "| {} | {} | {} | {:.2}x | {} | {:.2}x |",
                scans.name,
                ms(one),
                ms(split),
                one / split,
                ms(two),
                2.0 * one / two
            ));
        }
        out(String::new());
    }

    if want("memory") {
        out("### Memory of the built map\n".into());
        out("| recording | nodes | Canopy bytes | bytes / node | OctoMap bytes (memoryUsage) | Canopy / OctoMap |".into());
        out("|---|---|---|---|---|---|".into());
        for scans in &all {
            let map = build(scans);
            let st = map.stats();
            let octo = octo_memory
                .iter()
                .find(|m| m.0 == scans.name)
                .copied()
                .or_else(|| {
                    let b = bin.as_ref()?;
                    let r = octomap::insert(b, &scans.graph, 0.1, 1, 1).ok()?;
                    Some((scans.name, r.memory_bytes, r.nodes))
                });
            if let Some((_, _, nodes)) = octo {
                assert_eq!(
                    nodes, st.nodes,
                    "{}: node counts differ from OctoMap",
                    scans.name
                );
            }
            out(format!(
                "| {} | {} | {:.1} MB | {:.1} | {} | {} |",
                scans.name,
                st.nodes,
                st.memory_bytes as f64 / 1e6,
                st.memory_bytes as f64 / st.nodes as f64,
                octo.map_or("-".into(), |o| format!("{:.1} MB", o.1 as f64 / 1e6)),
                octo.map_or("-".into(), |o| format!(
                    "{:.2}",
                    st.memory_bytes as f64 / o.1 as f64
                )),
            ));
        }
        out(String::new());
    }

    if want("walk") {
        walk_bench(&all, reps, &mut out);
    }

    if want("files") {
        files_bench(&all, reps, &mut out);
    }

    if want("query") {
        if let Some(scans) = all.iter().find(|s| s.name == "ouster_os1_128") {
            query_bench(scans, &bin, args.quick, &mut out);
        }
    }

    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("benches/results");
    // A full run is kept in latest.md, a run of the walk or the files alone in walk.md or
    // files.md.
    let kept = match args.only.as_deref() {
        None => Some("latest.md"),
        Some("walk") => Some("walk.md"),
        Some("files") => Some("files.md"),
        Some(_) => None,
    };
    if let (Some(file), None, Ok(())) = (kept, &rec, std::fs::create_dir_all(&dir)) {
        let path = dir.join(file);
        let mut text = String::from("# Canopy map engine benchmark (raw output)\n\n");
        let mut flags: Vec<&str> = Vec::new();
        if args.quick {
            flags.push("--quick");
        }
        if let Some(only) = &args.only {
            flags.extend(["--only", only]);
        }
        let flags = if flags.is_empty() {
            String::new()
        } else {
            format!(" -- {}", flags.join(" "))
        };
        let _ = writeln!(text, "`cargo bench -p canopy-server --bench map{flags}`\n");
        text.push_str(&report);
        if std::fs::write(&path, text).is_ok() {
            println!("(kept in {})", path.display());
        }
    }
}

/// Seconds to compute the scan updates of every frame of a recording with `walk`.
fn time_updates(scans: &Scans, walk: RayWalk) -> f64 {
    let grid = *OccupancyMap::new(0.1).expect("map").grid();
    let mut walker = ScanWalker::new(walk).expect("walker");
    let s = Instant::now();
    for scan in &scans.frames {
        let update = walker.compute(&grid, scan, &mut || {}).expect("update");
        assert_eq!(update.walk(), walk, "the {walk} walk did not run");
        walker.recycle(std::hint::black_box(update));
    }
    s.elapsed().as_secs_f64()
}

/// The service's walk (scan updates computed apart from the map): one ray at a time
/// against the lane walks this CPU has (eight rays in AVX-512, four in AVX2), runs
/// alternating.
fn walk_bench(all: &[Scans], reps: usize, out: &mut impl FnMut(String)) {
    out("### Scan updates computed apart from the map (the service's walk), 0.1 m\n".into());
    let walks: Vec<(RayWalk, &str)> = [
        (RayWalk::Lanes8, "8 lanes (AVX-512)"),
        (RayWalk::Lanes4, "4 lanes (AVX2)"),
    ]
    .into_iter()
    .filter(|(w, _)| w.available())
    .collect();
    if walks.is_empty() {
        out("This CPU has no lanes: only the scalar walk runs.\n".into());
        return;
    }
    let mut head = String::from("| recording | scalar walk |");
    let mut rule = String::from("|---|---|");
    for (_, name) in &walks {
        head.push_str(&format!(" {name} | scalar / {name} |"));
        rule.push_str("---|---|");
    }
    out(head);
    out(rule);
    for scans in all {
        let r = if scans.name == "ouster_os1_128" {
            reps.min(3)
        } else {
            reps * 3
        };
        let mut times = vec![Vec::new(); walks.len() + 1];
        for _ in 0..r {
            times[0].push(time_updates(scans, RayWalk::Scalar));
            for (i, (w, _)) in walks.iter().enumerate() {
                times[i + 1].push(time_updates(scans, *w));
            }
        }
        let scalar = median(&times[0]);
        let mut row = format!("| {} | {} |", scans.name, ms(scalar));
        for t in &times[1..] {
            let m = median(t);
            row.push_str(&format!(" {} | {:.2}x |", ms(m), scalar / m));
        }
        out(row);
    }
    out(String::new());
}

/// A recording's voxel steps and its fastest walk's time per step.
struct Floor {
    name: &'static str,
    scans: usize,
    steps: u64,
    walk: RayWalk,
    ns_per_step: f64,
}

/// The voxel steps of the recording's rays: each ray's exact walk steps from voxel to voxel,
/// from the origin's to the end's. `reference::ray_keys` (the naive walk) lists the
/// origin's voxel and each one stepped into before the end's: as many keys as steps.
fn voxel_steps(scans: &Scans) -> u64 {
    let grid = *OccupancyMap::new(0.1).expect("map").grid();
    scans
        .frames
        .iter()
        .map(|f| {
            let o = f.origin_world();
            f.points
                .iter()
                .map(|p| reference::ray_keys(&grid, o, *p).len() as u64)
                .sum::<u64>()
        })
        .sum()
}

/// Per recording, its voxel steps and the best nanoseconds per step measured: the fastest
/// repetition of the fastest walk, the walks this CPU has alternating, repetition by
/// repetition (as in the walk section). The best, not the median: a floor is what the walk
/// can reach, and this machine's noise only ever adds time.
fn walk_floors(all: &[Scans], reps: usize) -> Vec<Floor> {
    let walks: Vec<RayWalk> = RayWalk::ALL.into_iter().filter(|w| w.available()).collect();
    all.iter()
        .map(|scans| {
            let steps = voxel_steps(scans);
            let r = if scans.name == "ouster_os1_128" {
                reps.min(3)
            } else {
                reps
            };
            let mut times = vec![Vec::new(); walks.len()];
            for _ in 0..r {
                for (t, w) in times.iter_mut().zip(&walks) {
                    t.push(time_updates(scans, *w));
                }
            }
            let (walk, secs) = walks
                .iter()
                .zip(&times)
                .map(|(w, t)| (*w, t.iter().copied().fold(f64::INFINITY, f64::min)))
                .min_by(|a, b| a.1.total_cmp(&b.1))
                .unwrap_or((RayWalk::Scalar, f64::NAN));
            Floor {
                name: scans.name,
                scans: scans.frames.len(),
                steps,
                walk,
                ns_per_step: secs * 1e9 / steps.max(1) as f64,
            }
        })
        .collect()
}

/// Seconds `f` takes; what it returns is dropped after the clock stops.
fn timed<T>(f: impl FnOnce() -> T) -> f64 {
    let s = Instant::now();
    let out = std::hint::black_box(f());
    let e = s.elapsed().as_secs_f64();
    drop(out);
    e
}

/// A map's row of the files table and of the recovery table.
struct FileRow {
    name: String,
    depth: u32,
    native_len: usize,
    ot_len: Option<usize>,
    /// Per repetition, seconds: native write, .ot write, native read, the first native
    /// reader's read, .ot read, recovery from a native snapshot, from an .ot one.
    times: [Vec<f64>; 7],
}

/// Write and read times and sizes of a map as a native `.cmap` file and as OctoMap's `.ot`
/// (where it fits), in memory, and recovery times of a data directory whose snapshot is
/// either file; the things compared alternate, repetition by repetition.
fn file_row(name: &str, map: &OccupancyMap, reps: usize) -> FileRow {
    let meta = NativeMeta::default();
    let mut native = Vec::new();
    map.write_native(&mut native, meta).expect("write native");
    let fits = map.depth() == 16;
    let mut ot = Vec::new();
    if fits {
        map.write_ot(&mut ot).expect("write ot");
    }
    // Two data directories holding the same map, as a native snapshot and as an older
    // build's .ot one (which recovery still reads).
    let dirs = [(&native, "cmap"), (&ot, "ot")].map(|(file, ext)| {
        let dir = tempfile::tempdir().expect("temporary data directory");
        let path = dir
            .path()
            .join(format!("snapshot-{:020}-{:020}.{ext}", 1, 1));
        std::fs::write(path, file).expect("write the snapshot");
        dir
    });
    let recover = |dir: &tempfile::TempDir| {
        let config = StoreConfig {
            dir: dir.path().to_owned(),
            durability: Durability::Snapshot,
            snapshot_every_frames: None,
            snapshot_every: None,
        };
        Store::open(config, *map.model(), || OccupancyMap::new(0.1)).expect("recover")
    };
    let mut times: [Vec<f64>; 7] = Default::default();
    for _ in 0..reps {
        times[0].push(timed(|| {
            let mut b = Vec::with_capacity(native.len());
            map.write_native(&mut b, meta).expect("write native");
            b
        }));
        if fits {
            times[1].push(timed(|| {
                let mut b = Vec::with_capacity(ot.len());
                map.write_ot(&mut b).expect("write ot");
                b
            }));
        }
        times[2].push(timed(|| {
            OccupancyMap::read_native(native.as_slice()).expect("read native")
        }));
        times[3].push(timed(|| {
            read_native_naive(native.as_slice()).expect("read native (first reader)")
        }));
        times[5].push(timed(|| recover(&dirs[0])));
        if fits {
            times[4].push(timed(|| {
                OccupancyMap::read_ot(ot.as_slice()).expect("read ot")
            }));
            times[6].push(timed(|| recover(&dirs[1])));
        }
    }
    FileRow {
        name: name.to_owned(),
        depth: map.depth(),
        native_len: native.len(),
        ot_len: fits.then_some(ot.len()),
        times,
    }
}

/// Native map files against `.ot`: every recording's map, and a 45-scan map (the VLP-16
/// rotation at 45 poses 2 m apart), also 5 km out (grown past 16 levels).
fn files_bench(all: &[Scans], reps: usize, out: &mut impl FnMut(String)) {
    let mut rows: Vec<FileRow> = all
        .iter()
        .map(|scans| file_row(scans.name, &build(scans), reps))
        .collect();
    if let Some(vlp) = all.iter().find(|s| s.name == "velodyne_vlp16") {
        for (name, base) in [
            ("vlp16 at 45 poses", 0.0f32),
            ("the same, 5 km out", 5000.0),
        ] {
            let mut map = OccupancyMap::new(0.1).expect("map");
            for i in 0..45 {
                let shift = [base + 2.0 * i as f32, 0.3 * i as f32, 0.0];
                let moved = |p: [f32; 3]| [p[0] + shift[0], p[1] + shift[1], p[2] + shift[2]];
                for scan in &vlp.frames {
                    let points = scan.points.iter().map(|&p| moved(p)).collect();
                    let scan = Scan::world(points, moved(scan.origin_world()));
                    map.insert_scan(&scan, InsertMode::fastest())
                        .expect("insert");
                }
            }
            rows.push(file_row(name, &map, reps.min(5)));
        }
    }
    let ratio = |a: &[f64], b: &[f64]| {
        if a.is_empty() || b.is_empty() {
            "-".to_owned()
        } else {
            format!("{:.1}x", median(a) / median(b))
        }
    };
    let med = |t: &[f64]| {
        if t.is_empty() {
            "-".to_owned()
        } else {
            ms(median(t))
        }
    };
    out(
        "### Map files: native `.cmap` against OctoMap's `.ot`, in memory
"
        .into(),
    );
    out("Medians; the things compared alternate, repetition by repetition. Read times stop when the map is read (freeing it is not counted). \"first reader\": the native reader's first version, placing records one at a time (`reference::read_native_naive`).\n".into());
    out("| map | depth | native size | .ot size | native write | .ot write | .ot / native | native read | first reader | first / native | .ot read | .ot / native |".into());
    out("|---|---|---|---|---|---|---|---|---|---|---|---|".into());
    for r in &rows {
        let t = &r.times;
        out(format!(
            "| {} | {} | {:.1} MB | {} | {} | {} | {} | {} | {} | {} | {} | {} |",
            r.name,
            r.depth,
            r.native_len as f64 / 1e6,
            r.ot_len.map_or("too deep".to_owned(), |l| format!(
                "{:.1} MB",
                l as f64 / 1e6
            )),
            med(&t[0]),
            med(&t[1]),
            ratio(&t[1], &t[0]),
            med(&t[2]),
            med(&t[3]),
            ratio(&t[3], &t[2]),
            med(&t[4]),
            ratio(&t[4], &t[2]),
        ));
    }
    out(String::new());
    out(
        "### Recovery: `Store::open` of a data directory whose snapshot is native or `.ot`\n"
            .into(),
    );
    out("The same map as `snapshot-1-1.cmap` or as `snapshot-1-1.ot` (an older build's, which recovery still reads), no log; the file in the page cache. Medians, the two alternating.\n".into());
    out("| map | native snapshot | .ot snapshot | .ot / native |".into());
    out("|---|---|---|---|".into());
    for r in &rows {
        let t = &r.times;
        out(format!(
            "| {} | {} | {} | {} |",
            r.name,
            med(&t[5]),
            med(&t[6]),
            ratio(&t[6], &t[5]),
        ));
    }
    out(String::new());
}

fn query_bench(scans: &Scans, bin: &Option<PathBuf>, quick: bool, out: &mut impl FnMut(String)) {
    let map = build(scans);
    // Box centres: random known leaves of the map, so the boxes sit in observed space.
    let mut centres = Vec::new();
    map.visit_leaves([-1e4; 3], [1e4; 3], None, |l| {
        if l.edge_voxels == 1 {
            centres.push(map.grid().centre(l.key_min));
        }
    })
    .expect("leaves");
    let mut rng = SplitMix64::new(42);
    let n = if quick { 60 } else { 200 };
    let picks: Vec<[f64; 3]> = (0..n)
        .map(|_| centres[(rng.next_u64() % centres.len() as u64) as usize])
        .collect();
    let ot = std::env::temp_dir().join(format!("canopy-bench-{}.ot", std::process::id()));
    let wrote = std::fs::File::create(&ot)
        .ok()
        .and_then(|f| map.write_ot(std::io::BufWriter::new(f)).ok())
        .is_some();

    out("### Box queries on the Ouster map (median per box)\n".into());
    out(format!(
        "{n} boxes per size, centred on random known voxels. Point lookups and leaf iteration are the naive methods on Canopy's own map; OctoMap's columns run the same two methods in OctoMap on the same map (read from the .ot Canopy wrote, which is byte-identical to OctoMap's).\n"
    ));
    out("| cube | Canopy query_box | every voxel by point lookup | ratio | leaves in the box | ratio | OctoMap per-voxel search | ratio | OctoMap leaf iterator | ratio | answers occ/unk/free |".into());
    out("|---|---|---|---|---|---|---|---|---|---|---|".into());
    for edge in [0.5f64, 2.0, 8.0] {
        let boxes: Vec<([f64; 3], [f64; 3])> = picks
            .iter()
            .map(|c| (c.map(|v| v - edge / 2.0), c.map(|v| v + edge / 2.0)))
            .collect();
        let (mut fast, mut points, mut leaves) = (Vec::new(), Vec::new(), Vec::new());
        let mut counts = [0usize; 3];
        let slow_reps = if edge > 4.0 { 1 } else { 3 };
        for (min, max) in &boxes {
            let (t, a) = time_ns(101, || map.query_box(*min, *max).expect("box"));
            let (tp, ap) = time_ns(slow_reps, || query_by_points(&map, *min, *max));
            let (tl, al) = time_ns(slow_reps.max(3), || query_by_leaves(&map, *min, *max));
            assert_eq!(a, ap, "box {min:?}..{max:?}: query_box vs point lookups");
            assert_eq!(a, al, "box {min:?}..{max:?}: query_box vs leaves");
            counts[match a {
                BoxState::Occupied => 0,
                BoxState::Unknown => 1,
                BoxState::Free => 2,
            }] += 1;
            fast.push(t);
            points.push(tp);
            leaves.push(tl);
        }
        let (f, p, l) = (median(&fast), median(&points), median(&leaves));
        let octo = if wrote {
            bin.as_ref()
                .and_then(|b| match octomap::query(b, &ot, &boxes, 3) {
                    Ok(r) => Some(r),
                    Err(e) => {
                        eprintln!("OctoMap query failed: {e}");
                        None
                    }
                })
        } else {
            None
        };
        if let Some(r) = &octo {
            for (i, (min, max)) in boxes.iter().enumerate() {
                let a = map.query_box(*min, *max).expect("box");
                let code = match a {
                    BoxState::Free => 0,
                    BoxState::Unknown => 1,
                    BoxState::Occupied => 2,
                };
                assert_eq!(
                    r.answers[i], code,
                    "OctoMap disagrees on box {min:?}..{max:?}"
                );
            }
        }
        let om = octo.as_ref().map(|r| median(&r.ns_median));
        let ol = octo.as_ref().map(|r| median(&r.leaf_ns_median));
        out(format!(
            "| {edge} m | {} | {} | {:.0}x | {} | {:.0}x | {} | {} | {} | {} | {}/{}/{} |",
            ns(f),
            ns(p),
            p / f,
            ns(l),
            l / f,
            om.map_or("-".into(), ns),
            om.map_or("-".into(), |o| format!("{:.0}x", o / f)),
            ol.map_or("-".into(), ns),
            ol.map_or("-".into(), |o| format!("{:.0}x", o / f)),
            counts[0],
            counts[1],
            counts[2],
        ));
    }
    let _ = std::fs::remove_file(&ot);
    out(String::new());
}
