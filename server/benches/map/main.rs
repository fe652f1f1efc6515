//! The map engine's benchmark, side by side with OctoMap on the same recordings.
//!
//! `cargo bench -p canopy-server --bench map` runs everything (a few minutes on 2 cores).
//! Options after `--`: `--quick` (fewer repetitions), `--no-octomap`, `--no-peers`, `--only
//! insert|saturate|revisit|cores|query|memory|walk|files`; `CANOPY_BENCH_RECORDING=name` limits the
//! recordings.
//!
//! OctoMap's figures come from `octomap_bench.cpp` in `benches/`, compiled against
//! Debian's `liboctomap-dev` and run in the same bench run, on the same data. The peers'
//! figures (Bonxai and DUFOMap, in the insertion and saturation tables) come from their
//! harnesses in `../shared/peers`, built there into `target/` and never copied into the
//! project (`../peers.rs`). Every figure is a median over repetitions, the engines taking turns
//! repetition by repetition, and ratios compare medians. Beside them is the walk's floor:
//! the voxel steps of the recording's rays times the best nanoseconds per step any walk
//! reached in the same run. The report is printed as markdown and kept, with a note on the
//! machine, in `benches/results/latest.md`.

#[path = "../common/mod.rs"]
mod common;

mod files;
#[path = "../octomap.rs"]
mod octomap;
#[path = "../peers.rs"]
mod peers;
mod query;
mod revisit;
mod walk;

use common::median;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

use canopy_recording::{self as recording, Frame};
use canopy_server::map::{InsertMode, OccupancyMap, Scan};

use files::files_bench;
use query::query_bench;
use revisit::{load_revisit, time_revisit, CUT_M};
use walk::{voxel_steps, walk_bench, walk_floors};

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
    let peers = if args.peers && (want("insert") || want("saturate") || want("revisit")) {
        peers::Peers::prepare()
    } else {
        peers::Peers::off()
    };
    let floors = if want("insert") || want("saturate") || want("revisit") {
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

    if want("revisit") {
        match load_revisit() {
            Err(e) => eprintln!("revisit section skipped: {e}"),
            Ok(r) => {
                let n = cores();
                out(format!(
                    "### Scans of space already seen: the Ouster recording within {CUT_M} m, {} frames of a walking sensor into one map (Canopy on all {n} cores)\n",
                    r.scans.frames.len()
                ));
                out(format!(
                    "{} points in all; each frame one of the recording's scans in turn, its points beyond {CUT_M} m dropped, at its pose moved by the frame's small steps (`benches/map/revisit.rs`). Each engine inserts every frame into one map from empty, taking turns repetition by repetition; the peers' figures are their harnesses' insertion time of the same frames (a KITTI folder). OctoMap sits this one out (minutes a run).\n",
                    r.scans.points
                ));
                let times = time_revisit(&r, &peers, reps.min(5), n);
                let floor = best_ns.map(|b| voxel_steps(&r.scans) as f64 * b.ns_per_step * 1e-9);
                out(
                    "| engine | whole replay | per frame | / Canopy | walk floor | / floor |"
                        .into(),
                );
                out("|---|---|---|---|---|---|".into());
                let ours = med(&times[0]);
                let names = [
                    format!("Canopy ({:?} walk)", canopy_server::map::RayWalk::best()),
                    "Canopy, AVX2 lanes (Lanes4)".to_owned(),
                    "Canopy, early termination, 1 thread".to_owned(),
                ]
                .into_iter()
                .chain(peers::ALL.map(|p| p.name()));
                for (name, t) in names.zip(&times) {
                    let Some(m) = med(t) else {
                        out(format!("| {name} | - | - | - | - | - |"));
                        continue;
                    };
                    let ratio =
                        |b: Option<f64>| b.map_or("-".to_owned(), |b| format!("{:.2}x", m / b));
                    out(format!(
                        "| {name} | {} | {} | {} | {} | {} |",
                        ms(m),
                        ms(m / r.scans.frames.len() as f64),
                        ratio(ours),
                        floor.map_or("-".to_owned(), ms),
                        ratio(floor)
                    ));
                }
                out(String::new());
            }
        }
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
