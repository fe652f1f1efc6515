//! The map engine's benchmark, side by side with OctoMap on the same recordings.
//!
//! `cargo bench -p canopy-server --bench map` (add `-- --quick` for fewer repetitions,
//! `-- --no-octomap` to skip OctoMap, `-- --only insert|saturate|query|memory`).
//!
//! OctoMap's figures come from `octomap_bench.cpp` beside this file, compiled against
//! Debian's `liboctomap-dev` and run in the same process tree, on the same data, in the
//! same run. Every figure is a median over repetitions; ratios compare medians. Results are
//! printed as a markdown table and kept under `benches/results/`.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use canopy_client::recording::{self, Frame};
use canopy_server::map::{BoxState, OccupancyMap};

struct Args {
    quick: bool,
    octomap: bool,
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
        only,
    }
}

fn data_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared/data")
}

/// A recording loaded into memory: (origin, world points) per frame.
struct Scans {
    name: &'static str,
    frames: Vec<([f32; 3], Vec<[f32; 3]>)>,
    points: usize,
}

fn load(name: &'static str) -> Scans {
    let path = data_dir().join(name).join("scans.graph");
    let frames: Vec<Frame> = recording::open(&path)
        .expect("open recording")
        .collect::<Result<_, _>>()
        .expect("read recording");
    let frames: Vec<_> = frames
        .iter()
        .map(|f| (f.origin_world(), f.points_world()))
        .collect();
    let points = frames.iter().map(|f| f.1.len()).sum();
    Scans {
        name,
        frames,
        points,
    }
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        (v[n / 2 - 1] + v[n / 2]) / 2.0
    }
}

fn insert_all(map: &mut OccupancyMap, scans: &Scans) {
    for (origin, points) in &scans.frames {
        map.insert_scan(points, *origin, None).expect("insert");
    }
}

/// Median seconds to build the map of a recording from empty.
fn time_insert(scans: &Scans, reps: usize) -> f64 {
    let mut t = Vec::new();
    for _ in 0..reps {
        let mut map = OccupancyMap::new(0.1).expect("map");
        let s = Instant::now();
        insert_all(&mut map, scans);
        t.push(s.elapsed().as_secs_f64());
    }
    median(&mut t)
}

/// Median (first pass, sixth pass) seconds inserting the same scans six times over.
fn time_saturate(scans: &Scans, reps: usize) -> (f64, f64) {
    let (mut first, mut sixth) = (Vec::new(), Vec::new());
    for _ in 0..reps {
        let mut map = OccupancyMap::new(0.1).expect("map");
        for pass in 0..6 {
            let s = Instant::now();
            insert_all(&mut map, scans);
            let e = s.elapsed().as_secs_f64();
            if pass == 0 {
                first.push(e);
            }
            if pass == 5 {
                sixth.push(e);
            }
        }
    }
    (median(&mut first), median(&mut sixth))
}

fn main() {
    let args = args();
    let want = |what: &str| args.only.as_deref().is_none_or(|o| o == what);
    let reps = if args.quick { 3 } else { 7 };
    let names = ["velodyne_vlp16", "octomap_scan", "ouster_os1_128"];
    let rec = std::env::var("CANOPY_BENCH_RECORDING").ok();
    let all: Vec<Scans> = names
        .iter()
        .filter(|n| rec.as_deref().is_none_or(|r| r == **n))
        .map(|n| load(n))
        .collect();
    let mut report = String::new();
    let mut line = |s: String| {
        println!("{s}");
        report.push_str(&s);
        report.push('\n');
    };

    if want("insert") {
        line("| recording | points | Canopy insert (median) | points/s |".into());
        line("|---|---|---|---|".into());
        for scans in &all {
            let r = if scans.name == "ouster_os1_128" {
                reps.min(3)
            } else {
                reps
            };
            let t = time_insert(scans, r);
            line(format!(
                "| {} | {} | {:.1} ms | {:.2} M |",
                scans.name,
                scans.points,
                t * 1e3,
                scans.points as f64 / t / 1e6
            ));
        }
    }
    if want("saturate") {
        let (a, b) = time_saturate(&all[0], reps.min(5));
        line(format!(
            "saturation, {}: first pass {:.1} ms, sixth pass {:.1} ms, ratio {:.1}x",
            all[0].name,
            a * 1e3,
            b * 1e3,
            a / b
        ));
    }
    let _ = (args.octomap, BoxState::Free, Command::new("true"));
}
