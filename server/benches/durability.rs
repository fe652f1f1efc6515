//! Ingest throughput per durability mode, against `none`, over loopback gRPC.
//!
//! `cargo bench -p canopy-server --bench durability` (about half a minute on 2 cores;
//! `-- --quick` for fewer repetitions). For each mode an in-process server on 127.0.0.1:0
//! with a fresh temporary data directory takes one `IngestScans` stream of the VLP-16
//! rotation (`../shared/data/velodyne_vlp16`) sent `FRAMES` times; the modes alternate,
//! repetition by repetition. The figures are the medians of frames/s and points/s (from the
//! call to the last acknowledgement) and their ratio to `none`. The table is printed as
//! markdown and kept, with a note on the machine, in `benches/results/durability.md`.

mod common;

use common::{median, Server};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Duration;

use canopy_client::{IngestOptions, MapClient};
use canopy_recording::{self as recording, Frame};
use canopy_server::service::ServiceConfig;
use canopy_server::store::{Durability, StoreConfig};

/// Frames per stream (the rotation, repeated).
const FRAMES: usize = 20;

fn recording_path() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared/data/velodyne_vlp16/scans.graph")
}

/// A mode as benchmarked: its name and the store (if any).
struct Mode {
    name: &'static str,
    durability: Durability,
    snapshot_every_frames: Option<u64>,
}

const MODES: [Mode; 4] = [
    Mode {
        name: "none",
        durability: Durability::None,
        snapshot_every_frames: None,
    },
    Mode {
        name: "snapshot (every 10 frames)",
        durability: Durability::Snapshot,
        snapshot_every_frames: Some(10),
    },
    Mode {
        name: "wal (no snapshot)",
        durability: Durability::Wal,
        snapshot_every_frames: None,
    },
    Mode {
        name: "wal + snapshot every 10 frames",
        durability: Durability::Wal,
        snapshot_every_frames: Some(10),
    },
];

/// Streams the frames into a fresh server in `mode`; (frames/s, points/s).
fn run_once(rt: &tokio::runtime::Runtime, mode: &Mode, frames: &[Frame]) -> (f64, f64) {
    let dir = tempfile::tempdir().expect("temporary data directory");
    let store = (mode.durability != Durability::None).then(|| StoreConfig {
        dir: dir.path().to_owned(),
        durability: mode.durability,
        snapshot_every_frames: mode.snapshot_every_frames,
        snapshot_every: None,
    });
    // The server on its own runtime (one worker per core), as in production.
    let server = Server::start(ServiceConfig {
        store,
        ..ServiceConfig::default()
    });
    let url = server.url.clone();
    let frames = frames.to_vec();
    let summary = rt.block_on(async move {
        let client = MapClient::connect(&url).await.expect("connect");
        client
            .ingest(
                frames.into_iter().map(Ok),
                &IngestOptions::default(),
                |_| {},
            )
            .await
            .expect("ingest")
    });
    drop(server);
    let s = summary.wall.as_secs_f64().max(1e-9);
    (summary.frames as f64 / s, summary.points as f64 / s)
}

fn main() {
    let quick = std::env::args().any(|a| a == "--quick");
    let reps = if quick { 2 } else { 5 };
    let rotation: Vec<Frame> = recording::open(&recording_path())
        .expect("the VLP-16 recording")
        .collect::<Result<_, _>>()
        .expect("read the recording");
    let frames: Vec<Frame> = rotation.iter().cycle().take(FRAMES).cloned().collect();
    let points: usize = frames.iter().map(|f| f.points_sensor.len()).sum();
    let rt = tokio::runtime::Runtime::new().expect("client runtime");
    // Warm up (page cache, allocator).
    run_once(&rt, &MODES[0], &frames[..2]);
    let mut fps = vec![Vec::new(); MODES.len()];
    let mut pps = vec![Vec::new(); MODES.len()];
    for _ in 0..reps {
        for (i, mode) in MODES.iter().enumerate() {
            let (f, p) = run_once(&rt, mode, &frames);
            fps[i].push(f);
            pps[i].push(p);
            std::thread::sleep(Duration::from_millis(50));
        }
    }
    let base = median(&fps[0]);
    let mut out = String::new();
    let _ = writeln!(out, "# Ingest throughput per durability mode\n");
    let _ = writeln!(
        out,
        "One `IngestScans` stream of the VLP-16 rotation × {FRAMES} ({points} points, window \
         4) into a fresh in-process server on 127.0.0.1:0 with a fresh data directory on this \
         machine's disk; median of {reps} runs per mode, modes alternating.\n"
    );
    let _ = writeln!(out, "Machine: {}.\n", common::machine());
    let _ = writeln!(out, "| mode | frames/s | points/s | vs none |");
    let _ = writeln!(out, "|---|---|---|---|");
    for (i, mode) in MODES.iter().enumerate() {
        let f = median(&fps[i]);
        let _ = writeln!(
            out,
            "| {} | {:.1} | {:.0} | {:.0} % |",
            mode.name,
            f,
            median(&pps[i]),
            100.0 * f / base
        );
    }
    let _ = writeln!(out, "\nRaw frames/s per run:\n");
    for (i, mode) in MODES.iter().enumerate() {
        let runs: Vec<String> = fps[i].iter().map(|f| format!("{f:.1}")).collect();
        let _ = writeln!(out, "- {}: {}", mode.name, runs.join(", "));
    }
    print!("{out}");
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("benches/results/durability.md");
    std::fs::write(&path, &out).expect("write the results file");
    println!("\nwrote {}", path.display());
}
