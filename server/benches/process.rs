//! The whole build-map process against OctoMap's graph2tree, on every shared recording.
//!
//! `cargo bench -p canopy-server --bench process` (options after `--`: `--reps N`
//! alternations, default 7; `--ot` to write `.ot` instead of `.bt`; `--only NAME` for one
//! recording). Extra build-map arguments (say `--threads 2`) come from the environment
//! variable `CANOPY_BUILD_ARGS`, split at spaces.
//!
//! For each recording's `scans.graph`, the two processes run alternately, one after the
//! other, `N` times: `canopy-server build-map --input X --output out.bt` (the release binary
//! cargo builds for this bench) and `graph2tree -i X -o ref.bt -res 0.1` (found on `PATH`;
//! Debian's octomap-tools). Each run is timed from spawn to exit (wall time of the whole
//! process: start-up, reading, insertion, statistics, writing, exit). The table gives the
//! medians, the ratio of the medians, and the medians of build-map's own phase times (the
//! `phases:` line it prints); "other" is the wall time less the phases: process start-up,
//! opening files, printing and exit.
//!
//! Alternating keeps both sides under the same load; the machine's load average is printed
//! before and after.

mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Instant;

use common::{machine, median};

const RECORDINGS: [&str; 3] = ["velodyne_vlp16", "octomap_scan", "ouster_os1_128"];

fn load_average() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .map(|s| s.split_whitespace().take(3).collect::<Vec<_>>().join(" "))
        .unwrap_or_else(|_| "unknown".into())
}

/// Whether `graph2tree` can be started.
fn graph2tree_available() -> bool {
    Command::new("graph2tree")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_ok()
}

/// build-map's phases in ms (read, insert, stats, write), from its `phases:` line.
fn phases(stdout: &str) -> Option<[f64; 4]> {
    let line = stdout.lines().find(|l| l.starts_with("phases:"))?;
    let mut out = [0.0; 4];
    for (i, name) in ["read", "insert", "stats", "write"].iter().enumerate() {
        let rest = line.split(&format!("{name} ")).nth(1)?;
        out[i] = rest.split_whitespace().next()?.parse().ok()?;
    }
    Some(out)
}

struct Runs {
    canopy_s: Vec<f64>,
    graph2tree_s: Vec<f64>,
    phases_ms: Vec<[f64; 4]>,
}

fn run_recording(
    bin: &Path,
    input: &Path,
    out_dir: &Path,
    reps: usize,
    ext: &str,
    extra: &[String],
    with_graph2tree: bool,
) -> Runs {
    let mut runs = Runs {
        canopy_s: Vec::new(),
        graph2tree_s: Vec::new(),
        phases_ms: Vec::new(),
    };
    let out = out_dir.join(format!("out.{ext}"));
    let reference = out_dir.join("ref.bt");
    for _ in 0..reps {
        let t = Instant::now();
        let o = Command::new(bin)
            .arg("build-map")
            .arg("--input")
            .arg(input)
            .arg("--output")
            .arg(&out)
            .args(extra)
            .stderr(Stdio::inherit())
            .output()
            .expect("run canopy-server build-map");
        runs.canopy_s.push(t.elapsed().as_secs_f64());
        assert!(
            o.status.success(),
            "build-map failed on {}",
            input.display()
        );
        let text = String::from_utf8_lossy(&o.stdout);
        runs.phases_ms
            .push(phases(&text).expect("build-map prints a `phases:` line"));
        if with_graph2tree {
            let t = Instant::now();
            let status = Command::new("graph2tree")
                .arg("-i")
                .arg(input)
                .arg("-o")
                .arg(&reference)
                .args(["-res", "0.1"])
                .stdout(Stdio::null())
                .stderr(Stdio::null())
                .status()
                .expect("run graph2tree");
            runs.graph2tree_s.push(t.elapsed().as_secs_f64());
            assert!(status.success(), "graph2tree failed on {}", input.display());
        }
    }
    runs
}

fn main() {
    let a: Vec<String> = std::env::args().collect();
    let value = |name: &str| {
        a.iter()
            .position(|s| s == name)
            .and_then(|i| a.get(i + 1).cloned())
    };
    let reps: usize = value("--reps").map_or(7, |s| s.parse().expect("--reps takes a count"));
    let ext = if a.iter().any(|s| s == "--ot") {
        "ot"
    } else {
        "bt"
    };
    let only = value("--only");
    let extra: Vec<String> = std::env::var("CANOPY_BUILD_ARGS")
        .map(|s| s.split_whitespace().map(str::to_owned).collect())
        .unwrap_or_default();
    let bin = PathBuf::from(env!("CARGO_BIN_EXE_canopy-server"));
    let data = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared/data");
    let with_graph2tree = graph2tree_available();
    let dir = tempfile::tempdir().expect("temporary directory");

    println!("`cargo bench -p canopy-server --bench process` (--reps {reps}, .{ext} output)\n");
    println!(
        "{}; load average before: {}; build-map extra args: {:?}",
        machine(),
        load_average(),
        extra
    );
    if !with_graph2tree {
        println!("graph2tree not found on PATH: build-map alone");
    }
    println!();
    println!(
        "| recording | build-map (ms) | graph2tree (ms) | ratio | read | insert | stats | write | other |"
    );
    println!("|---|---|---|---|---|---|---|---|---|");
    for name in RECORDINGS {
        if only.as_deref().is_some_and(|o| o != name) {
            continue;
        }
        let input = data.join(name).join("scans.graph");
        if !input.exists() {
            println!("| {name} | (missing {}) | | | | | | | |", input.display());
            continue;
        }
        let runs = run_recording(&bin, &input, dir.path(), reps, ext, &extra, with_graph2tree);
        let canopy = median(&runs.canopy_s) * 1e3;
        let g2t = median(&runs.graph2tree_s) * 1e3;
        let phase = |i: usize| median(&runs.phases_ms.iter().map(|p| p[i]).collect::<Vec<_>>());
        let sum: f64 = (0..4).map(phase).sum();
        let (g2t_text, ratio) = if with_graph2tree {
            (format!("{g2t:.0}"), format!("{:.1}x", g2t / canopy))
        } else {
            ("-".into(), "-".into())
        };
        println!(
            "| {name} | {canopy:.1} | {g2t_text} | {ratio} | {:.1} | {:.1} | {:.1} | {:.1} | {:.1} |",
            phase(0),
            phase(1),
            phase(2),
            phase(3),
            canopy - sum
        );
    }
    println!(
        "\nMedians of {reps} alternations, wall time of each process; phases in ms (build-map's \
         own); load average after: {}",
        load_average()
    );
}
