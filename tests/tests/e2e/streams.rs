//! Bounded streams (issue 15): many slow whole-map leaf streams on the Ouster map hold a few
//! megabytes each, while a writer and a reader keep being served; streams over
//! `max_streams` are refused.
//!
//! The memory is measured in a process of its own (this test binary run again for one
//! test), so that the other tests running beside it do not count.

use std::process::Command;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use canopy_client::recording;
use canopy_proto::v1 as pb;
use canopy_server::map::{InsertMode, OccupancyMap, Scan};
use canopy_server::service::ServiceConfig;
use canopy_tests::data_dir;

use crate::limits::expect_streams_refused;
use crate::service::{
    bounded, first_if_accepted, open_ingest, query_boxes, recording_frames, until_accepted, v3,
    Server,
};

/// Set in the environment of the process that runs the measured test.
const CHILD: &str = "CANOPY_STREAMS_MEASURE";
/// The measured test, run in its own process.
const MEASURED: &str = "streams::slow_leaf_streams_measured_alone";
const STREAMS: usize = 16;
/// How long the streams are read in all.
const READ_FOR: Duration = Duration::from_secs(8);
/// How long the streams are read alone, before the writer and the reader start.
const STREAMS_ALONE: Duration = Duration::from_secs(2);
/// Sleep between two batches of a slow reader.
const READ_PAUSE: Duration = Duration::from_millis(200);
/// The most a query may wait.
const QUERY_LIMIT: Duration = Duration::from_secs(1);
/// Memory a stream may hold (its queued batches, the HTTP/2 windows of both ends and the
/// client's batch: about 4 MB measured).
const PER_STREAM: u64 = 8 << 20;
/// What the writer and the reader may add: frames in the server's 8 MiB receive window and
/// in the ingest pipeline, updates being applied, the allocator's per-thread arenas (about
/// 100 MB measured).
const SLACK: u64 = 160 << 20;

/// Runs [`slow_leaf_streams_measured_alone`] in a process of its own and shows its report.
#[test]
fn sixteen_slow_leaf_streams_hold_a_few_megabytes_each() {
    let exe = std::env::current_exe().unwrap();
    let out = Command::new(exe)
        .args([
            MEASURED,
            "--exact",
            "--ignored",
            "--nocapture",
            "--test-threads=1",
        ])
        .env(CHILD, "1")
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    println!("{stdout}");
    eprintln!("{}", String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "the measured test failed");
    assert!(stdout.contains("1 passed"), "the measured test did not run");
}

/// Resident and peak resident memory of this process, bytes (`VmRSS`, `VmHWM`).
fn memory() -> (u64, u64) {
    let status = std::fs::read_to_string("/proc/self/status").unwrap();
    let field = |name: &str| -> u64 {
        let line = status.lines().find(|l| l.starts_with(name)).unwrap();
        let kb: u64 = line[name.len()..]
            .trim()
            .trim_end_matches("kB")
            .trim()
            .parse()
            .unwrap();
        kb * 1024
    };
    (field("VmRSS:"), field("VmHWM:"))
}

/// The highest resident size sampled every 20 ms for `period`, at least `floor`.
async fn sample_peak(floor: u64, period: Duration) -> u64 {
    let t0 = Instant::now();
    let mut peak = floor;
    while t0.elapsed() < period {
        peak = peak.max(memory().0);
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    peak
}

fn mb(bytes: u64) -> f64 {
    bytes as f64 / f64::from(1 << 20)
}

/// The Ouster recording's map at 0.1 m, built by the engine.
fn ouster_map() -> OccupancyMap {
    let graph = data_dir().join("ouster_os1_128").join("scans.graph");
    let mut map = OccupancyMap::new(0.1).unwrap();
    for frame in recording::open(&graph).unwrap() {
        let frame = frame.unwrap();
        let scan = Scan::world(frame.points_world(), frame.origin_world());
        map.insert_scan(&scan, InsertMode::fastest()).unwrap();
    }
    map
}

fn whole_map_request(bounds: pb::Box) -> pb::StreamLeavesRequest {
    pb::StreamLeavesRequest {
        min_map_version: 0,
        r#box: Some(bounds),
        include_free: true,
        include_occupied: true,
        max_depth: 0,
        batch_size: 0,
    }
}

/// Reads a leaf stream slowly until `stop`; the batches and leaves read, and whether the
/// map versions never went back.
async fn read_slowly(
    mut batches: tonic::Streaming<pb::LeafBatch>,
    stop: Arc<AtomicBool>,
) -> (usize, usize, bool) {
    let (mut n, mut leaves, mut last, mut ordered) = (0, 0, 0, true);
    while !stop.load(Ordering::Relaxed) {
        match batches.message().await.unwrap() {
            Some(b) => {
                ordered &= b.map_version >= last;
                last = b.map_version;
                n += 1;
                leaves += b.leaves.len();
            }
            None => break,
        }
        tokio::time::sleep(READ_PAUSE).await;
    }
    (n, leaves, ordered)
}

/// Sixteen whole-map leaf streams on the Ouster map, each reading a batch every 200 ms,
/// while a writer ingests frames and a reader queries boxes: both are served throughout,
/// the 17th stream and an export are refused, and the process's memory grows by at most
/// 8 MB a stream (plus 160 MB once the writer and the reader run).
#[test]
#[ignore = "run by sixteen_slow_leaf_streams_hold_a_few_megabytes_each, in its own process"]
fn slow_leaf_streams_measured_alone() {
    if std::env::var_os(CHILD).is_none() {
        eprintln!(
            "{MEASURED}: SKIPPED: run by sixteen_slow_leaf_streams_hold_a_few_megabytes_each"
        );
        return;
    }
    let started = Instant::now();
    let map = ouster_map();
    let leaves = map.stats().leaves;
    println!(
        "Ouster map: {leaves} leaves, built in {:.1} s",
        started.elapsed().as_secs_f64()
    );
    let frames = recording_frames("ouster_os1_128", "os1", 4);
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap()
        .block_on(bounded(measure(map, frames)));
}

async fn measure(map: OccupancyMap, frames: Vec<pb::Frame>) {
    let server = Server::start(ServiceConfig {
        initial_map: Some(map),
        ..ServiceConfig::default()
    })
    .await;
    let mut control = server.client().await;
    let info = control
        .get_map_info(pb::GetMapInfoRequest {
            min_map_version: 0,
            exact_statistics: true,
        })
        .await
        .unwrap()
        .into_inner();
    let bounds = info.bounds_world.unwrap();
    let mut clients = Vec::new();
    for _ in 0..STREAMS {
        clients.push(server.client().await);
    }
    let (before, _) = memory();
    // Resets VmHWM to the current resident size (Linux 4.0 and later).
    let hwm_reset = std::fs::write("/proc/self/clear_refs", "5").is_ok();

    let stop = Arc::new(AtomicBool::new(false));
    let mut readers = Vec::new();
    for client in &mut clients {
        let batches = client
            .stream_leaves(whole_map_request(bounds))
            .await
            .unwrap()
            .into_inner();
        readers.push(tokio::spawn(read_slowly(batches, Arc::clone(&stop))));
    }

    // The streams alone first, then with the writer and the reader.
    let streams_alone = sample_peak(before, STREAMS_ALONE).await;

    // Over the limit: refused, naming the flag.
    expect_streams_refused(&mut control, whole_map_request(bounds)).await;

    // A writer ingesting the recording's frames again, one stream, acknowledgements timed.
    let mut writer_client = server.client().await;
    let writer_stop = Arc::clone(&stop);
    let writer = tokio::spawn(async move {
        let (tx, mut acks) = open_ingest(&mut writer_client, 2).await;
        let feed = tokio::spawn(async move {
            for (seq, mut f) in frames.into_iter().cycle().enumerate() {
                f.sequence = seq as u64;
                if tx.send(f).await.is_err() {
                    return;
                }
            }
        });
        let (mut n, mut gap, mut last) = (0u64, Duration::ZERO, Instant::now());
        while !writer_stop.load(Ordering::Relaxed) {
            acks.message().await.unwrap().unwrap();
            n += 1;
            gap = gap.max(last.elapsed());
            last = Instant::now();
        }
        feed.abort();
        (n, gap)
    });

    // A reader querying boxes, each call timed.
    let mut reader_client = server.client().await;
    let reader_stop = Arc::clone(&stop);
    let reader = tokio::spawn(async move {
        let boxes: Vec<pb::Box> = (0..8)
            .map(|i| pb::Box {
                min_m: Some(v3([f64::from(i) - 4.0, -1.0, -1.0])),
                max_m: Some(v3([f64::from(i) - 3.0, 1.0, 1.0])),
            })
            .collect();
        let (mut n, mut worst) = (0u64, Duration::ZERO);
        while !reader_stop.load(Ordering::Relaxed) {
            let t = Instant::now();
            let r = query_boxes(&mut reader_client, boxes.clone()).await;
            worst = worst.max(t.elapsed());
            assert_eq!(r.states.len(), boxes.len());
            n += 1;
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        (n, worst)
    });

    let peak_sampled = sample_peak(streams_alone, READ_FOR - STREAMS_ALONE).await;
    let (_, hwm) = memory();
    stop.store(true, Ordering::Relaxed);
    let (written, ack_gap) = writer.await.unwrap();
    let (queries, worst_query) = reader.await.unwrap();
    let mut batches = 0;
    let mut streamed = 0;
    for r in readers {
        let (n, leaves, ordered) = r.await.unwrap();
        assert!(ordered, "a stream's map versions went back");
        assert!(n >= 5, "a stream read only {n} batches");
        batches += n;
        streamed += leaves;
    }
    let peak = if hwm_reset {
        hwm.max(peak_sampled)
    } else {
        peak_sampled
    };
    let growth = peak.saturating_sub(before);
    println!(
        "RSS before the streams {:.1} MB; peak with the streams alone ({:.0} s) {:.1} MB = \
         {:.2} MB per stream",
        mb(before),
        STREAMS_ALONE.as_secs_f64(),
        mb(streams_alone),
        mb(streams_alone.saturating_sub(before)) / STREAMS as f64,
    );
    println!(
        "RSS peak with the writer and the reader too {:.1} MB (VmHWM {}), growth {:.1} MB = \
         {:.2} MB per stream over {STREAMS} streams",
        mb(peak),
        if hwm_reset {
            "reset"
        } else {
            "not resettable: sampled"
        },
        mb(growth),
        mb(growth) / STREAMS as f64,
    );
    println!(
        "{batches} batches ({streamed} leaves) read in {:.0} s; writer: {written} frames \
         acknowledged, longest wait {:.0} ms; reader: {queries} queries, slowest {:.0} ms",
        READ_FOR.as_secs_f64(),
        ack_gap.as_secs_f64() * 1e3,
        worst_query.as_secs_f64() * 1e3
    );
    assert!(
        streams_alone.saturating_sub(before) < STREAMS as u64 * PER_STREAM,
        "the streams alone took {:.1} MB",
        mb(streams_alone.saturating_sub(before))
    );
    assert!(
        growth < STREAMS as u64 * PER_STREAM + SLACK,
        "memory grew by {:.1} MB",
        mb(growth)
    );
    assert!(written >= 4, "only {written} frames acknowledged");
    assert!(queries >= 20, "only {queries} queries answered");
    assert!(
        worst_query < QUERY_LIMIT,
        "a query waited {worst_query:?} for an answer"
    );

    // Once the streams have ended, their slots are free again.
    drop(clients);
    let first = until_accepted(
        Duration::from_millis(20),
        "the stream slots were not returned",
        async || first_if_accepted(control.stream_leaves(whole_map_request(bounds)).await).await,
    )
    .await;
    assert!(first.map_version >= info.map_version);
    server.stop().await;
}
