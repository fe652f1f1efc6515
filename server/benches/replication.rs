//! Replication's benchmark: replicas fed by a NATS JetStream log (`replica`), against the
//! embedded server with its local write-ahead log, over loopback gRPC. Real `nats-server`
//! processes (Debian's 2.9, on the PATH) are started by [`Nats`]; the Canopy servers run in
//! this process, each on its own tokio runtime.
//!
//! `cargo bench -p canopy-server --bench replication` runs all three parts. Options after
//! `--`: `--quick` (fewer repetitions, a 10 s load), `--duration S` (the load's length),
//! `--only ingest|lag|bootstrap`, and for diagnosis `--writers N --rate HZ --readers M`
//! (the lag part's load; with any of these the results file is not written).
//!
//! 1. **Ingest.** The VLP-16 rotation (`../shared/data/velodyne_vlp16`), sent
//!    [`FRAMES_PER_STREAM`] times in one `IngestScans` stream into a freshly reset map, in
//!    three setups: the embedded server with its write-ahead log (`Durability::Wal`), a
//!    replica on one NATS node, a replica on a 3-node NATS cluster (stream replicated R3).
//!    Repetitions alternate between the setups (the order rotates), each with a window of
//!    1 (each frame sent after the previous one's ack: the ack latency of a lone frame) and
//!    the client's default window (throughput). Every frame of a stream has its own
//!    sequence number and every stream its own sensor id: a replica stores a repeated
//!    (sensor id, sequence) once, as a retry, within JetStream's duplicate window.
//! 2. **Replica lag.** Two replicas on one NATS node; the service bench's mixed load (4
//!    writers, 4 readers of 100-box batches), its frame rate scaled down to a quarter (2.5
//!    Hz per writer) so that two replicas, NATS and the clients keep up on 2 cores,
//!    through replica A; replica B's lag is sampled every [`LAG_EVERY`]: the stream's last
//!    sequence minus B's map version, read from a one-box query (B asked first, so an
//!    upper bound). Not `GetMapInfo`: it walks the whole map for its statistics whenever
//!    the version has moved, which, polled this often, holds B's applies off.
//! 3. **Bootstrap.** The Ouster OS1-128 map (its three scans, built by the engine) is
//!    imported as a `.cmap` into a replica whose lease writes a snapshot after every
//!    message; once the snapshot is in the object store, a fresh replica is started, and
//!    timed until it serves (gRPC health `SERVING`) at the snapshot's version.
//!
//! Tables are printed as markdown and kept, with a note on the machine, in
//! `benches/results/replication.md`.

mod common;

use common::{args, median, Server};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use canopy_client::load::{self, Latencies, LoadOptions, LoadReport};
use canopy_client::{IngestOptions, IngestSummary, MapClient, MapFormat};
use canopy_recording::{self as recording, Frame};
use canopy_server::map::{InsertMode, NativeMeta, OccupancyMap, Scan};
use canopy_server::replica::testing::Nats;
use canopy_server::replica::{Log, ReplicaConfig};
use canopy_server::service::ServiceConfig;
use canopy_server::store::{Durability, StoreConfig};

/// Frames (copies of the VLP-16 rotation) in each ingest stream.
const FRAMES_PER_STREAM: usize = 20;
/// The target: a 3-node cluster adds at most this to the ack p50 (window 1).
const CLUSTER_ADDS_P50_TARGET: Duration = Duration::from_millis(5);
/// How often replica B's lag is sampled.
const LAG_EVERY: Duration = Duration::from_millis(20);
/// The lag part's load: writers, each at this rate, and readers.
/// The service bench's 4 writers and 4 readers, at a quarter of its 10 Hz per writer: two
/// replicas, NATS and the clients on 2 cores kept up with 10 frames/s, not with 20.
const LAG_WRITERS: usize = 4;
const LAG_RATE_HZ: f64 = 2.5;
const LAG_READERS: usize = 4;
/// Snapshots in parts 1 and 2: none within the run (they are timed in part 3).
const NO_SNAPSHOT_WITHIN_RUN: u64 = 1_000_000;

fn data(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../shared/data")
        .join(name)
        .join("scans.graph")
}

fn read_frames(name: &str) -> Vec<Frame> {
    recording::open(&data(name))
        .unwrap_or_else(|e| panic!("open {name}: {e}"))
        .collect::<Result<_, _>>()
        .unwrap_or_else(|e| panic!("read {name}: {e}"))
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

/// A replica's configuration on `nats` (stream replicated on every node).
fn replica_config(nats: &Nats, map: &str, snapshot_every: u64) -> ReplicaConfig {
    ReplicaConfig {
        stream_replicas: Some(nats.nodes.len()),
        snapshot_every,
        ..ReplicaConfig::new(nats.urls(), map)
    }
}

fn replica(config: &ReplicaConfig) -> Server {
    Server::start(ServiceConfig {
        replication: Some(config.clone()),
        ..ServiceConfig::default()
    })
}

// ---------------------------------------------------------------------------------------
// 1. Ingest

/// One setup of part 1, with what its repetitions measured.
struct Setup {
    name: &'static str,
    client: MapClient,
    /// Per repetition, window 1: the p50 and p99 of its acks.
    lone_p50: Vec<f64>,
    lone_p99: Vec<f64>,
    /// Every ack latency of the window-1 streams, all repetitions.
    lone_all: Vec<Duration>,
    /// Server-side apply time of every window-1 frame, seconds.
    apply_s: Vec<f64>,
    /// Per repetition, default window: frames/s, points/s, ack p50.
    fps: Vec<f64>,
    pps: Vec<f64>,
    windowed_p50: Vec<f64>,
    /// After the last stream: points the acks say were inserted, and the map's leaves.
    points_used: u64,
    leaves: u64,
}

impl Setup {
    fn new(name: &'static str, client: MapClient) -> Self {
        Setup {
            name,
            client,
            lone_p50: Vec::new(),
            lone_p99: Vec::new(),
            lone_all: Vec::new(),
            apply_s: Vec::new(),
            fps: Vec::new(),
            pps: Vec::new(),
            windowed_p50: Vec::new(),
            points_used: 0,
            leaves: 0,
        }
    }
}

async fn stream_once(
    client: &MapClient,
    frames: &[Frame],
    sensor_id: String,
    window: usize,
) -> IngestSummary {
    client.reset(None).await.expect("reset");
    // Each frame its own sequence number: a replica stores a repeated (sensor id,
    // sequence) once, as a retry.
    let owned: Vec<Frame> = (0..FRAMES_PER_STREAM)
        .flat_map(|_| frames.iter().cloned())
        .zip(0u64..)
        .map(|(mut f, seq)| {
            f.seq = seq;
            f
        })
        .collect();
    let options = IngestOptions {
        sensor_id,
        window,
        ..IngestOptions::default()
    };
    let summary = client
        .ingest(owned.into_iter().map(Ok), &options, |_| {})
        .await
        .expect("ingest");
    assert_eq!(summary.frames as usize, FRAMES_PER_STREAM * frames.len());
    summary
}

fn q_ms(summary: &IngestSummary, q: f64) -> f64 {
    summary.latency_quantile(q).map_or(f64::NAN, ms)
}

fn bench_ingest(rt: &tokio::runtime::Runtime, frames: &[Frame], reps: usize) -> Vec<Setup> {
    let wal_dir = tempfile::tempdir().expect("temporary data directory");
    let embedded = Server::start(ServiceConfig {
        store: Some(StoreConfig {
            dir: wal_dir.path().to_owned(),
            durability: Durability::Wal,
            snapshot_every_frames: None,
            snapshot_every: None,
        }),
        ..ServiceConfig::default()
    });
    let one = Nats::start(1);
    let on_one = replica(&replica_config(&one, "bench1", NO_SNAPSHOT_WITHIN_RUN));
    let three = Nats::start(3);
    let on_three = replica(&replica_config(&three, "bench3", NO_SNAPSHOT_WITHIN_RUN));

    let mut setups = rt.block_on(async {
        let connect = |url: String| async move { MapClient::connect(&url).await.expect("connect") };
        vec![
            Setup::new(
                "embedded, local write-ahead log",
                connect(embedded.url.clone()).await,
            ),
            Setup::new("replica, 1 NATS node", connect(on_one.url.clone()).await),
            Setup::new(
                "replica, 3-node NATS cluster (R3)",
                connect(on_three.url.clone()).await,
            ),
        ]
    });
    let n = setups.len();
    rt.block_on(async {
        for rep in 0..=reps {
            for k in 0..n {
                let idx = (rep + k) % n;
                let s = &mut setups[idx];
                let lone = stream_once(&s.client, frames, format!("s{idx}-r{rep}-w1"), 1).await;
                let windowed = stream_once(
                    &s.client,
                    frames,
                    format!("s{idx}-r{rep}-wd"),
                    IngestOptions::default().window,
                )
                .await;
                if rep == 0 {
                    continue; // warm-up
                }
                s.lone_p50.push(q_ms(&lone, 0.5));
                s.lone_p99.push(q_ms(&lone, 0.99));
                s.lone_all.extend(lone.acks.iter().map(|a| a.latency));
                s.apply_s.extend(lone.acks.iter().map(|a| a.apply_time_s));
                let wall = windowed.wall.as_secs_f64();
                #[allow(clippy::cast_precision_loss)]
                s.fps.push(windowed.frames as f64 / wall);
                s.pps.push(windowed.points_per_s());
                s.windowed_p50.push(q_ms(&windowed, 0.5));
                s.points_used = windowed.points_used;
                s.leaves = s.client.info().await.expect("map info").leaves;
            }
        }
    });
    drop((on_three, three, on_one, one, embedded, wal_dir));
    setups
}

// ---------------------------------------------------------------------------------------
// 2. Replica lag

struct LagResult {
    report: LoadReport,
    /// Stream last sequence minus B's map version, per sample.
    behind_stream: Vec<u64>,
    /// From the load's end until B was at the stream's last sequence.
    catch_up: Duration,
}

fn quantile(v: &[u64], q: f64) -> u64 {
    let mut v = v.to_vec();
    v.sort_unstable();
    if v.is_empty() {
        return 0;
    }
    #[allow(
        clippy::cast_possible_truncation,
        clippy::cast_sign_loss,
        clippy::cast_precision_loss
    )]
    let rank = ((q * v.len() as f64).ceil() as usize).clamp(1, v.len());
    v[rank - 1]
}

/// The replica's map version, from a one-box query (it holds the read lock briefly;
/// `GetMapInfo` walks the whole map for its statistics whenever the version has moved).
async fn version_of(client: &MapClient) -> u64 {
    client
        .query_boxes_versioned(&[([0.0; 3], [0.1; 3])])
        .await
        .expect("query replica B")
        .map_version
}

fn bench_lag(rt: &tokio::runtime::Runtime, options: LoadOptions) -> LagResult {
    let nats = Nats::start(1);
    let config = replica_config(&nats, "lag", NO_SNAPSHOT_WITHIN_RUN);
    let a = replica(&config);
    let b = replica(&config);
    let result = rt.block_on(async {
        let log = Log::open(&config).await.expect("open the log");
        let b_client = MapClient::connect(&b.url).await.expect("connect to B");
        let stop = Arc::new(AtomicBool::new(false));
        let sampler = {
            let (stop, log, b_client) = (Arc::clone(&stop), log.clone(), b_client.clone());
            tokio::spawn(async move {
                let mut behind = Vec::new();
                let mut tick = tokio::time::interval(LAG_EVERY);
                tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
                while !stop.load(Ordering::Relaxed) {
                    tick.tick().await;
                    let version = version_of(&b_client).await;
                    let last = log.last_sequence().await.expect("stream state");
                    behind.push(last.saturating_sub(version));
                }
                behind
            })
        };
        let report = load::run(&a.url, &options).await.expect("load run");
        stop.store(true, Ordering::Relaxed);
        let behind_stream = sampler.await.expect("sampler");
        let end = Instant::now();
        let last = log.last_sequence().await.expect("stream state");
        loop {
            let v = version_of(&b_client).await;
            if v >= last {
                break;
            }
            assert!(
                end.elapsed() < Duration::from_secs(60),
                "replica B stuck at {v} of {last}"
            );
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
        LagResult {
            report,
            behind_stream,
            catch_up: end.elapsed(),
        }
    });
    drop((b, a, nats));
    result
}

// ---------------------------------------------------------------------------------------
// 3. Bootstrap

struct BootstrapResult {
    snapshot_sequence: u64,
    snapshot_bytes: u64,
    leaves: u64,
    waited_for_snapshot: Duration,
    times: Vec<f64>,
}

fn ouster_map() -> Vec<u8> {
    let mut map = OccupancyMap::new(0.1).expect("map");
    let frames = read_frames("ouster_os1_128");
    for f in &frames {
        let scan = Scan::world(f.points_world(), f.origin_world());
        map.insert_scan(&scan, InsertMode::fastest())
            .expect("insert");
    }
    let mut bytes = Vec::new();
    let meta = NativeMeta {
        map_version: 0,
        frames: frames.len() as u64,
    };
    map.write_native(&mut bytes, meta).expect("write .cmap");
    bytes
}

fn bench_bootstrap(rt: &tokio::runtime::Runtime, reps: usize) -> BootstrapResult {
    let cmap = ouster_map();
    let nats = Nats::start(1);
    let config = replica_config(&nats, "boot", 1);
    let holder = replica(&config);
    let (snapshot_sequence, snapshot_bytes, leaves, waited_for_snapshot) = rt.block_on(async {
        let client = MapClient::connect(&holder.url).await.expect("connect");
        let info = client
            .import(MapFormat::Native, &cmap)
            .await
            .expect("import");
        let log = Log::open(&config).await.expect("open the log");
        let start = Instant::now();
        loop {
            let seqs = log.snapshot_sequences().await.expect("list snapshots");
            if seqs.last().is_some_and(|&s| s >= info.map_version) {
                break;
            }
            assert!(
                start.elapsed() < Duration::from_secs(120),
                "no snapshot of version {} written",
                info.map_version
            );
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
        let waited = start.elapsed();
        let snapshot = log
            .newest_snapshot()
            .await
            .expect("read the snapshot")
            .expect("a snapshot");
        (snapshot.sequence, snapshot.bytes, info.leaves, waited)
    });
    let mut times = Vec::new();
    for _ in 0..reps {
        let start = Instant::now();
        // Returns once the new replica's health says SERVING.
        let fresh = replica(&config);
        rt.block_on(async {
            let client = MapClient::connect(&fresh.url).await.expect("connect");
            loop {
                let info = client.info().await.expect("map info");
                if info.map_version >= snapshot_sequence {
                    assert_eq!(info.leaves, leaves, "bootstrapped map differs");
                    break;
                }
                tokio::time::sleep(Duration::from_millis(2)).await;
            }
        });
        times.push(start.elapsed().as_secs_f64());
        drop(fresh);
    }
    drop((holder, nats));
    BootstrapResult {
        snapshot_sequence,
        snapshot_bytes,
        leaves,
        waited_for_snapshot,
        times,
    }
}

// ---------------------------------------------------------------------------------------

fn machine_note() -> String {
    format!(
        "{}; NATS nodes (`nats-server` 2.9, JetStream, file store in a temporary directory), \
         the Canopy servers and the clients all on these cores, loopback TCP; cargo's bench \
         profile",
        common::machine()
    )
}

fn latency_row(l: &Latencies) -> String {
    format!("{:.1} / {:.1} / {:.1} ms", ms(l.p50), ms(l.p99), ms(l.max))
}

#[allow(clippy::too_many_lines)]
fn main() {
    let args = args();
    let want = |what: &str| args.only.as_deref().is_none_or(|o| o == what);
    let reps = if args.quick { 3 } else { 7 };
    let duration =
        Duration::from_secs_f64(
            args.duration
                .unwrap_or(if args.quick { 10.0 } else { 20.0 }),
        );
    let vlp = read_frames("velodyne_vlp16");
    let rt = tokio::runtime::Runtime::new().expect("client runtime");

    let mut md = String::new();
    let mut out = |s: String| {
        println!("{s}");
        md.push_str(&s);
        md.push('\n');
    };
    out("# Canopy replication benchmark\n".into());
    out(format!("Machine: {}.\n", machine_note()));

    if want("ingest") {
        let setups = bench_ingest(&rt, &vlp, reps);
        let points: usize = vlp.iter().map(|f| f.points_sensor.len()).sum();
        out(format!(
            "## Ingest: VLP-16 rotation ({points} points) × {FRAMES_PER_STREAM} frames per \
             stream into a reset map, medians of {reps} alternating repetitions\n"
        ));
        out(
            "| setup | ack p50, window 1 | ack p99, window 1 | frames/s, window {w} | \
             points/s, window {w} | ack p50, window {w} | apply p50 | map after a stream |"
                .replace("{w}", &IngestOptions::default().window.to_string()),
        );
        out("|---|---|---|---|---|---|---|---|".into());
        for s in &setups {
            let pooled = Latencies::of(&s.lone_all);
            out(format!(
                "| {} | {:.1} ms | {:.1} ms (all {} acks: {:.1} ms) | {:.1} | {:.0} | {:.1} ms | \
                 {:.2} ms | {} leaves, {} points used |",
                s.name,
                median(&s.lone_p50),
                median(&s.lone_p99),
                pooled.count,
                ms(pooled.p99),
                median(&s.fps),
                median(&s.pps),
                median(&s.windowed_p50),
                median(&s.apply_s) * 1e3,
                s.leaves,
                s.points_used,
            ));
        }
        let added = median(&setups[2].lone_p50) - median(&setups[0].lone_p50);
        let added_one = median(&setups[1].lone_p50) - median(&setups[0].lone_p50);
        out(format!(
            "\nAck p50 (window 1) added over the embedded write-ahead log: 1 NATS node \
             {added_one:+.1} ms, 3-node cluster {added:+.1} ms; target ≤ {} ms for the \
             cluster: {}.\n",
            CLUSTER_ADDS_P50_TARGET.as_millis(),
            pass(added <= ms(CLUSTER_ADDS_P50_TARGET))
        ));
        out(
            "Window 1 sends each frame after the previous one's ack, so its latency is a lone \
             frame's: validate, publish, JetStream ack (a quorum of the cluster), apply, ack. \
             With the default window, frames queue behind each other and the latency includes \
             the wait; it is the throughput figure. p99 is the median of each repetition's \
             p99 (of its frames), and in brackets the p99 of all window-1 acks together. \
             Apply p50 is the server's own apply time per frame (from the acks, window 1): \
             the same rotation at the same pose saturates its voxels within a few frames, so \
             most frames apply in microseconds and the ack latency is mostly the path, not \
             the engine. The last column (the map after the last stream) must be equal in \
             every setup.\n"
                .into(),
        );
    }

    if want("lag") {
        let options = LoadOptions {
            writers: args.writers.unwrap_or(LAG_WRITERS),
            rate_hz: args.rate_hz.unwrap_or(LAG_RATE_HZ),
            readers: args.readers.unwrap_or(LAG_READERS),
            duration,
            boxes_per_batch: 100,
            box_edge_m: 2.0,
            ..LoadOptions::new(data("velodyne_vlp16"))
        };
        let r = bench_lag(&rt, options);
        let o = &r.report.options;
        out(format!(
            "## Replica lag: two replicas on one NATS node; {} writers × {} Hz (VLP-16 \
             rotation) and {} readers × batches of 100 boxes (2 m) through replica A, {:.0} s; \
             replica B sampled every {} ms ({} samples)\n",
            o.writers,
            o.rate_hz,
            o.readers,
            duration.as_secs_f64(),
            LAG_EVERY.as_millis(),
            r.behind_stream.len()
        ));
        out("| measure | value |".into());
        out("|---|---|".into());
        out(format!(
            "| B behind the stream (last sequence − B's map version), p50 / p99 / max | {} / \
             {} / {} messages |",
            quantile(&r.behind_stream, 0.5),
            quantile(&r.behind_stream, 0.99),
            r.behind_stream.iter().max().copied().unwrap_or(0)
        ));
        out(format!(
            "| B at the stream's end after the load stopped | {:.1} ms |",
            ms(r.catch_up)
        ));
        out(format!(
            "| frame rate, achieved / offered | {:.2} / {:.2} Hz |",
            r.report.achieved_frame_rate_hz, r.report.offered_frame_rate_hz
        ));
        out(format!(
            "| ack latency p50 / p99 / max (through A) | {} |",
            latency_row(&r.report.ack_latency)
        ));
        out(format!(
            "| query batch p50 / p99 / max (on A) | {} ({} batches) |",
            latency_row(&r.report.query_batch_latency),
            r.report.query_batch_latency.count
        ));
        out(format!(
            "| A kept up | {} |\n",
            if r.report.kept_up() { "yes" } else { "no" }
        ));
        let rate = r.report.offered_frame_rate_hz;
        let per = 1e3 / rate;
        out(format!(
            "B's map version is read from a one-box `QueryBoxes` answer, the stream's last \
             sequence from JetStream's stream info (B is asked first, so the lag is an upper \
             bound); a message is one frame here (the load sends no resets or imports), and at \
             {rate:.0} frames/s one message is {per:.0} ms of the stream. Not \
             `GetMapInfo`: it recomputes the map's statistics (a walk of every leaf, under the \
             read lock) whenever the version has moved, so polling it every 20 ms holds off \
             B's applies and makes the lag it measures; and its `replication.lag` counts only \
             the messages NATS had not yet sent when B took its latest one from the consumer, \
             not those already in the client's buffer.\n"
        ));
    }

    if want("bootstrap") {
        let reps = if args.quick { 3 } else { 5 };
        let r = bench_bootstrap(&rt, reps);
        out(format!(
            "## Bootstrap: a fresh replica from the snapshot of the Ouster OS1-128 map (3 \
             scans at 0.1 m, {} leaves; snapshot at sequence {}, {:.1} MB `.cmap`), one NATS \
             node, median of {reps}\n",
            r.leaves,
            r.snapshot_sequence,
            r.snapshot_bytes as f64 / 1e6
        ));
        out("| measure | value |".into());
        out("|---|---|".into());
        out(format!(
            "| start to SERVING at the snapshot's version | {:.0} ms (min {:.0}, max {:.0}) |",
            median(&r.times) * 1e3,
            r.times.iter().copied().fold(f64::INFINITY, f64::min) * 1e3,
            r.times.iter().copied().fold(0.0, f64::max) * 1e3
        ));
        out(format!(
            "| import acked to snapshot in the object store (lease holder, `snapshot_every` 1) \
             | {:.1} s |\n",
            r.waited_for_snapshot.as_secs_f64()
        ));
        out(
            "The time runs from starting the server (connect to NATS, read the newest \
             snapshot from the object store, decode it, follow the stream from the next \
             sequence, health SERVING) to its `GetMapInfo` showing the snapshot's version. \
             The wait for the snapshot is the lease holder's tick (a third of the lease's \
             10 s), not the write.\n"
                .into(),
        );
    }

    if args.only.is_some()
        || args.writers.is_some()
        || args.rate_hz.is_some()
        || args.readers.is_some()
    {
        println!("(--only or a load override: results file not written)");
        return;
    }
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("benches/results/replication.md");
    match std::fs::write(&path, &md) {
        Ok(()) => println!("written to {}", path.display()),
        Err(e) => eprintln!("could not write {}: {e}", path.display()),
    }
}
