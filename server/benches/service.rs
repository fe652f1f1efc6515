//! The service's benchmark over loopback gRPC, against an in-process server on 127.0.0.1:0.
//!
//! `cargo bench -p canopy-server --bench service` runs both parts (about half a minute on
//! 2 cores). Options after `--`: `--quick` (fewer repetitions, a 5 s load),
//! `--duration S` (the mixed load's length), `--only ingest|load`, and for diagnosis
//! `--writers N --rate HZ --readers M` or `--walk-threads N` (the server's
//! `ServiceConfig::walk_threads`, and the threads of the engine's insertion it is compared
//! with; then the results file is not written).
//!
//! 1. **Ingest throughput.** The VLP-16 rotation (`../shared/data/velodyne_vlp16`) is sent
//!    over `IngestScans` into a freshly reset map, and inserted by the engine in-process
//!    into a fresh `OccupancyMap`, the same number of times, alternating. The figure is the
//!    median points/s of each, and gRPC / engine (target ≥ 80%).
//! 2. **Mixed load** (`canopy_client::load::run`): 4 writers stream the rotation at 10 Hz
//!    each while 4 readers send batches of 100 box queries back to back; targets: query
//!    batch p99 ≤ 10 ms, ack p99 ≤ 100 ms, the server kept up.
//!
//! The server runs on its own tokio runtime (the default, one worker per core), the clients
//! on another, both in this process and on the same cores. Tables are printed as markdown
//! and kept, with a note on the machine, in `benches/results/service.md`.

mod common;

use common::{args, median, Args, Server};
use std::fmt::Write as _;
use std::num::NonZeroUsize;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use canopy_client::load::{self, LoadOptions, LoadReport};
use canopy_client::{IngestOptions, MapClient};
use canopy_recording::{self as recording, Frame};
use canopy_server::map::{InsertMode, OccupancyMap, Scan};
use canopy_server::service::ServiceConfig;

/// gRPC / engine ingest throughput target.
const INGEST_TARGET: f64 = 0.8;
/// Query batch p99 target.
const QUERY_P99_TARGET: Duration = Duration::from_millis(10);
/// Ack p99 target.
const ACK_P99_TARGET: Duration = Duration::from_millis(100);

/// `--walk-threads N`, if given.
fn walk_threads() -> Option<NonZeroUsize> {
    let a: Vec<String> = std::env::args().collect();
    let i = a.iter().position(|s| s == "--walk-threads")?;
    let n = a.get(i + 1).and_then(|v| v.parse().ok());
    Some(
        n.and_then(NonZeroUsize::new)
            .expect("--walk-threads: a count of at least 1"),
    )
}

/// The server's configuration: the default, with `--walk-threads` if given.
fn config() -> ServiceConfig {
    ServiceConfig {
        walk_threads: walk_threads(),
        ..ServiceConfig::default()
    }
}

/// The walk threads the server uses.
fn server_walk_threads() -> NonZeroUsize {
    walk_threads().unwrap_or_else(canopy_server::service::default_walk_threads)
}

fn recording_path() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared/data/velodyne_vlp16/scans.graph")
}

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

fn pass(ok: bool) -> &'static str {
    if ok {
        "met"
    } else {
        "**missed**"
    }
}

struct IngestResult {
    reps: usize,
    points: usize,
    grpc_pps: f64,
    grpc_ms: f64,
    grpc_apply_ms: f64,
    engine_pps: f64,
    engine_ms: f64,
}

impl IngestResult {
    fn ratio(&self) -> f64 {
        self.grpc_pps / self.engine_pps
    }
}

/// gRPC ingest of the recording into a reset map vs the engine into a fresh map,
/// alternating, `reps` times each after one warm-up of each.
fn bench_ingest(rt: &tokio::runtime::Runtime, frames: &[Frame], reps: usize) -> IngestResult {
    let server = Server::start(config());
    let points: usize = frames.iter().map(|f| f.points_sensor.len()).sum();
    #[allow(clippy::cast_precision_loss)]
    let pts = points as f64;
    let (mut grpc_s, mut apply_s, mut engine_s) = (Vec::new(), Vec::new(), Vec::new());
    rt.block_on(async {
        let client = MapClient::connect(&server.url).await.expect("connect");
        for rep in 0..=reps {
            client.reset(None).await.expect("reset");
            // The frame source must own its frames (it runs on a blocking thread).
            let owned: Vec<Frame> = frames.to_vec();
            let start = Instant::now();
            let summary = client
                .ingest(owned.into_iter().map(Ok), &IngestOptions::default(), |_| {})
                .await
                .expect("ingest");
            let wall = start.elapsed().as_secs_f64();
            assert_eq!(summary.points as usize, points);

            let mut map = OccupancyMap::new(0.1).expect("map");
            map.set_threads(server_walk_threads().get());
            let scans: Vec<Scan> = frames
                .iter()
                .map(|f| {
                    let pose = &f.pose;
                    Scan::sensor(
                        f.points_sensor.clone(),
                        pose.translation_m,
                        pose.rotation_wxyz,
                    )
                })
                .collect();
            let start = Instant::now();
            for scan in &scans {
                map.insert_scan(scan, InsertMode::fastest())
                    .expect("insert");
            }
            let engine = start.elapsed().as_secs_f64();
            drop(map);
            if rep > 0 {
                grpc_s.push(wall);
                apply_s.push(summary.acks.iter().map(|a| a.apply_time_s).sum::<f64>());
                engine_s.push(engine);
            }
        }
    });
    drop(server);
    let (g, e) = (median(&grpc_s), median(&engine_s));
    IngestResult {
        reps,
        points,
        grpc_pps: pts / g,
        grpc_ms: g * 1e3,
        grpc_apply_ms: median(&apply_s) * 1e3,
        engine_pps: pts / e,
        engine_ms: e * 1e3,
    }
}

fn bench_load(rt: &tokio::runtime::Runtime, args: &Args, duration: Duration) -> LoadReport {
    let server = Server::start(config());
    let options = LoadOptions {
        writers: args.writers.unwrap_or(4),
        rate_hz: args.rate_hz.unwrap_or(10.0),
        readers: args.readers.unwrap_or(4),
        duration,
        boxes_per_batch: 100,
        box_edge_m: 2.0,
        ..LoadOptions::new(recording_path())
    };
    let report = rt
        .block_on(load::run(&server.url, &options))
        .expect("load run");
    drop(server);
    report
}

fn machine_note() -> String {
    format!(
        "{}; server and load clients in one process on the same cores, loopback TCP; \
         cargo's bench profile",
        common::machine()
    )
}

fn main() {
    let args = args();
    let want = |what: &str| args.only.as_deref().is_none_or(|o| o == what);
    let reps = if args.quick { 5 } else { 20 };
    let duration =
        Duration::from_secs_f64(args.duration.unwrap_or(if args.quick { 5.0 } else { 20.0 }));
    let frames: Vec<Frame> = recording::open(&recording_path())
        .expect("open the VLP-16 recording")
        .collect::<Result<_, _>>()
        .expect("read the VLP-16 recording");
    let rt = tokio::runtime::Runtime::new().expect("client runtime");

    let mut md = String::new();
    let mut out = |s: String| {
        println!("{s}");
        md.push_str(&s);
        md.push('\n');
    };
    out("# Canopy service benchmark\n".into());
    out(format!("Machine: {}.\n", machine_note()));
    out(format!(
        "Frames walked on {} thread(s) each (`ServiceConfig::walk_threads`).\n",
        server_walk_threads()
    ));

    if want("ingest") {
        let r = bench_ingest(&rt, &frames, reps);
        out(format!(
            "## Ingest throughput, VLP-16 rotation ({} points, {} frame(s)), median of {} repetitions into a fresh map\n",
            r.points,
            frames.len(),
            r.reps
        ));
        out("| path | time per rotation | points/s | of engine |".into());
        out("|---|---|---|---|".into());
        out(format!(
            "| engine in-process (`insert_scan`) | {:.1} ms | {:.0} | 100% |",
            r.engine_ms, r.engine_pps
        ));
        out(format!(
            "| gRPC `IngestScans` over loopback (call to last ack) | {:.1} ms | {:.0} | {:.1}% |",
            r.grpc_ms,
            r.grpc_pps,
            100.0 * r.ratio()
        ));
        out(format!(
            "\nServer-side apply time per rotation (from the acks): {:.1} ms. Target gRPC ≥ {:.0}% of the engine: {}.\n",
            r.grpc_apply_ms,
            INGEST_TARGET * 100.0,
            pass(r.ratio() >= INGEST_TARGET)
        ));
    }

    if want("load") {
        let r = bench_load(&rt, &args, duration);
        let o = &r.options;
        out(format!(
            "## Mixed load: {} writers × {} Hz (VLP-16 rotation), {} readers × batches of 100 boxes (2 m), {:.0} s\n",
            o.writers,
            o.rate_hz,
            o.readers,
            duration.as_secs_f64()
        ));
        out(format!("```\n{r}\n```\n"));
        let mut t = String::new();
        let _ = writeln!(t, "| measure | value | target | |");
        let _ = writeln!(t, "|---|---|---|---|");
        let _ = writeln!(
            t,
            "| frames ingested | {} ({} points) | | |",
            r.frames, r.points
        );
        let _ = writeln!(t, "| throughput | {:.0} points/s | | |", r.points_per_s);
        let _ = writeln!(
            t,
            "| frame rate, achieved / offered | {:.2} / {:.2} Hz | ≥ {:.0}% | {} |",
            r.achieved_frame_rate_hz,
            r.offered_frame_rate_hz,
            load::KEPT_UP_RATE * 100.0,
            pass(r.rate_kept_up())
        );
        let _ = writeln!(
            t,
            "| ack latency p50 / p99 / max | {:.1} / {:.1} / {:.1} ms | p99 ≤ {} ms | {} |",
            ms(r.ack_latency.p50),
            ms(r.ack_latency.p99),
            ms(r.ack_latency.max),
            ACK_P99_TARGET.as_millis(),
            pass(r.ack_latency.p99 <= ACK_P99_TARGET)
        );
        let _ = writeln!(
            t,
            "| ack latency median, first / last quarter | {:.1} / {:.1} ms | not growing | {} |",
            ms(r.ack_latency_first_quarter_p50),
            ms(r.ack_latency_last_quarter_p50),
            pass(r.latency_stable())
        );
        let _ = writeln!(
            t,
            "| query batch p50 / p99 / max | {:.2} / {:.2} / {:.2} ms ({} batches) | p99 ≤ {} ms | {} |",
            ms(r.query_batch_latency.p50),
            ms(r.query_batch_latency.p99),
            ms(r.query_batch_latency.max),
            r.query_batch_latency.count,
            QUERY_P99_TARGET.as_millis(),
            pass(r.query_batch_latency.p99 <= QUERY_P99_TARGET)
        );
        let _ = writeln!(
            t,
            "| server kept up | {} | yes | {} |",
            if r.kept_up() { "yes" } else { "no" },
            pass(r.kept_up())
        );
        out(t);
    }

    if args.writers.is_some()
        || args.rate_hz.is_some()
        || args.readers.is_some()
        || walk_threads().is_some()
    {
        println!("(load overridden: results file not written)");
        return;
    }
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("benches/results/service.md");
    match std::fs::write(&path, &md) {
        Ok(()) => println!("written to {}", path.display()),
        Err(e) => eprintln!("could not write {}: {e}", path.display()),
    }
}
