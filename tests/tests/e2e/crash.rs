//! Durability: the real `canopy-server serve --durability wal` process is killed with
//! SIGKILL at a random point of an ingest stream, restarted on the same data directory, and
//! its map compared with the engine fed exactly the frames it recovered, which must include
//! every frame acknowledged before the kill.
//!
//! Cargo gives a test only its own crate's binaries, so `canopy-server` is found next to
//! this test's executable: `cargo test --workspace` builds it (for the server crate's own
//! tests) before any test runs.

use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use canopy_client::recording::{self, Frame, Pose, RecordingError};
use canopy_client::{IngestOptions, MapClient, MapFormat};
use canopy_server::map::OccupancyMap;
use canopy_server::plan::worlds::SplitMix64;
use canopy_tests::{
    connect, data_dir, engine_map, engine_ot_of, parts, stream_frame, Process, POINTS_PER_FRAME,
};

use crate::service::bounded;

/// Kill-and-recover cycles.
const CYCLES: u64 = 20;
/// The engine fed frames `0..k`, as `.ot` bytes.
fn engine_ot(parts: &[Frame], k: u64) -> Vec<u8> {
    engine_ot_of(parts, 0..k)
}

/// Ingests `frames` and checks that every one was acknowledged.
async fn ingest_all(client: &MapClient, frames: impl Iterator<Item = Frame>) {
    let frames: Vec<Result<Frame, RecordingError>> = frames.map(Ok).collect();
    let n = frames.len() as u64;
    let summary = client
        .ingest(frames, &IngestOptions::default(), |_| {})
        .await
        .unwrap();
    assert_eq!(summary.frames, n);
}

/// The recovered frame count and map of a restarted server on `dir`.
pub(crate) async fn recovered(dir: &Path, extra: &[&str]) -> (u64, Vec<u8>, Process) {
    let p = Process::start(dir, extra);
    let client = connect(&p.url).await;
    let info = client.info().await.unwrap();
    let ot = client.export(MapFormat::Ot).await.unwrap();
    (info.frames_ingested, ot, p)
}

/// When a cycle SIGKILLs its server.
#[derive(Debug, Clone, Copy)]
enum Kill {
    /// From the acknowledgement callback when this many frames are acknowledged, so that
    /// more are in flight.
    AtAck(u64),
    /// This long after the stream starts, perhaps before the first acknowledgement.
    After(Duration),
}

/// Streams `frames` to a fresh server on `dir` (flags `extra`) and SIGKILLs it as `kill`
/// says. Returns how many frames were acknowledged: all of them where the stream ended
/// before the kill came.
async fn stream_until_killed(
    dir: &Path,
    extra: &[&str],
    frames: Vec<Frame>,
    options: &IngestOptions,
    kill: Kill,
) -> u64 {
    let n = frames.len() as u64;
    let process = Arc::new(Mutex::new(Process::start(dir, extra)));
    let url = process.lock().unwrap().url.clone();
    let client = connect(&url).await;
    let acked = Arc::new(AtomicU64::new(0));
    let (a, p) = (Arc::clone(&acked), Arc::clone(&process));
    let (at_ack, killer) = match kill {
        Kill::AtAck(count) => (Some(count), None),
        Kill::After(delay) => {
            let p = Arc::clone(&process);
            let killer = tokio::spawn(async move {
                tokio::time::sleep(delay).await;
                p.lock().unwrap().kill();
            });
            (None, Some(killer))
        }
    };
    let frames: Vec<Result<Frame, RecordingError>> = frames.into_iter().map(Ok).collect();
    let result = client
        .ingest(frames, options, move |_ack| {
            let count = a.fetch_add(1, Ordering::SeqCst) + 1;
            if Some(count) == at_ack {
                p.lock().unwrap().kill();
            }
        })
        .await;
    if let Some(k) = killer {
        k.await.unwrap();
    }
    // The stream was cut by the kill (or ended first when the kill came late).
    process.lock().unwrap().kill();
    let acked = acked.load(Ordering::SeqCst);
    if result.is_ok() {
        assert_eq!(acked, n);
    }
    acked
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn acknowledged_frames_survive_sigkill_at_random_points() {
    bounded(async {
        let parts = Arc::new(parts());
        let start = Instant::now();
        let (mut total_acked, mut total_recovered, mut lost) = (0u64, 0u64, 0u64);
        for cycle in 0..CYCLES {
            let mut rng = SplitMix64::new(0xC0FFEE ^ (cycle * 0x1234_5678_9ABC));
            let mut below = |n: u64| rng.next_u64() % n;
            let n = 6 + below(25);
            // Some cycles kill while the client waits for the first acknowledgement.
            let kill_after = below(n);
            // Some cycles snapshot (and rotate the log) while frames stream.
            let every = [0, 3, 5, 1000][below(4) as usize].to_string();
            let window = 1 + below(6) as usize;
            let dir = tempfile::tempdir().unwrap();
            let extra = ["--snapshot-every-frames", every.as_str()];
            let frames = (0..n).map(|j| stream_frame(&parts, j)).collect();
            let options = IngestOptions {
                window,
                ..IngestOptions::default()
            };
            // Kill when the `kill_after`-th acknowledgement arrives, or after a random delay
            // when it is 0.
            let delay = Duration::from_millis(below(40));
            let kill = match kill_after {
                0 => Kill::After(delay),
                k => Kill::AtAck(k),
            };
            let acked = stream_until_killed(dir.path(), &extra, frames, &options, kill).await;
            let (k, ot, mut p) = recovered(dir.path(), &extra).await;
            assert!(
                k >= acked,
                "cycle {cycle}: {acked} frames acknowledged, {k} recovered (n {n}, kill after \
                 {kill_after} acks, window {window}, snapshot every {every}); output:\n{}",
                p.output()
            );
            assert!(k <= n, "cycle {cycle}: {k} frames recovered of {n} sent");
            assert!(
                ot == engine_ot(&parts, k),
                "cycle {cycle}: the recovered map differs from the engine fed {k} frames"
            );
            lost += acked.saturating_sub(k);
            total_acked += acked;
            total_recovered += k;
            p.kill();
        }
        println!(
            "{CYCLES} cycles, {total_acked} acknowledged frames, {total_recovered} recovered, \
             {lost} lost ({:.1} s)",
            start.elapsed().as_secs_f64()
        );
        assert_eq!(lost, 0);
    })
    .await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_torn_log_tail_is_reported_and_cut_off() {
    bounded(async {
        let parts = parts();
        let dir = tempfile::tempdir().unwrap();
        let no_snapshots = ["--snapshot-every-frames", "0", "--snapshot-every-s", "0"];
        let n = 5;
        {
            let p = Process::start(dir.path(), &no_snapshots);
            let client = connect(&p.url).await;
            ingest_all(&client, (0..n).map(|j| stream_frame(&parts, j))).await;
        }
        let segment = std::fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().path())
            .find(|p| p.extension().is_some_and(|e| e == "log"))
            .expect("a log segment");
        let full = std::fs::metadata(&segment).unwrap().len();

        // Garbage after the last record: cut off, reported with its offset, all frames kept.
        let mut bytes = std::fs::read(&segment).unwrap();
        bytes.extend_from_slice(&[0x5A; 123]);
        std::fs::write(&segment, &bytes).unwrap();
        let (k, ot, p) = recovered(dir.path(), &no_snapshots).await;
        assert_eq!(k, n);
        assert!(ot == engine_ot(&parts, n));
        let out = p.output();
        assert!(
            out.contains("torn record") && out.contains(&format!("offset={full}")),
            "no report of the torn tail at byte {full}:\n{out}"
        );
        drop(p);
        assert_eq!(std::fs::metadata(&segment).unwrap().len(), full);

        // The last record cut short: it is dropped, the frames before it are kept.
        let f = std::fs::OpenOptions::new()
            .write(true)
            .open(&segment)
            .unwrap();
        f.set_len(full - 100).unwrap();
        drop(f);
        let (k, ot, p) = recovered(dir.path(), &no_snapshots).await;
        assert_eq!(k, n - 1);
        assert!(ot == engine_ot(&parts, n - 1));
        assert!(p.output().contains("torn record"), "{}", p.output());
        println!("torn tail: garbage cut at byte {full}; a cut-short last record dropped");
    })
    .await;
}

/// Health while the map is recovered: the restarted process answers gRPC health at once,
/// `NOT_SERVING` (overall and for both services) while it replays a long log, refuses map
/// and planner calls with `Unavailable` meanwhile, and turns `SERVING` with every frame.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn health_is_not_serving_while_the_log_is_replayed() {
    use tonic_health::pb::health_check_response::ServingStatus;
    use tonic_health::pb::health_client::HealthClient;
    use tonic_health::pb::HealthCheckRequest;

    bounded(async {
        // Whole VLP-16 rotations at shifted poses: a replay of some 30 ms a frame.
        let rotation = recording::open(&data_dir().join("velodyne_vlp16/scans.graph"))
            .unwrap()
            .next()
            .unwrap()
            .unwrap();
        let n = 40u64;
        let dir = tempfile::tempdir().unwrap();
        let no_snapshots = ["--snapshot-every-frames", "0", "--snapshot-every-s", "0"];
        {
            let mut p = Process::start(dir.path(), &no_snapshots);
            let client = connect(&p.url).await;
            let frames: Vec<_> = (0..n)
                .map(|j| {
                    let [x, y, z] = rotation.pose.translation_m;
                    let s = j as f32;
                    Ok::<_, RecordingError>(Frame {
                        seq: j,
                        pose: Pose {
                            translation_m: [x + 0.3 * s, y - 0.2 * s, z],
                            rotation_wxyz: rotation.pose.rotation_wxyz,
                        },
                        points_sensor: rotation.points_sensor.clone(),
                    })
                })
                .collect();
            let summary = client
                .ingest(frames, &IngestOptions::default(), |_| {})
                .await
                .unwrap();
            assert_eq!(summary.frames, n);
            // No snapshot at shutdown: the restart must replay all `n` records.
            p.kill();
        }

        let started = Instant::now();
        let p = Process::start(dir.path(), &no_snapshots);
        let channel = tonic::transport::Endpoint::from_shared(p.url.clone())
            .unwrap()
            .connect()
            .await
            .unwrap();
        let mut health = HealthClient::new(channel.clone());
        let status = |service: &str| HealthCheckRequest {
            service: service.to_owned(),
        };
        for service in ["", "canopy.v1.MapService", "canopy.v1.PlannerService"] {
            let answer = health.check(status(service)).await.unwrap().into_inner();
            assert_eq!(
                answer.status,
                ServingStatus::NotServing as i32,
                "health of {service:?} {:.0} ms after the port opened, during recovery",
                started.elapsed().as_secs_f64() * 1e3
            );
        }
        let client = MapClient::from_channel(channel, p.url.clone());
        assert!(!client.serving().await.unwrap());
        let refused = client.info().await.unwrap_err();
        assert_eq!(refused.code(), Some(tonic::Code::Unavailable), "{refused}");
        assert!(refused.to_string().contains("being recovered"), "{refused}");
        let planned = client
            .plan(&canopy_client::PlanRequest::new([0.0; 3], [1.0, 0.0, 0.0]))
            .await
            .unwrap_err();
        assert_eq!(planned.code(), Some(tonic::Code::Unavailable), "{planned}");

        client
            .wait_until_serving(Duration::from_secs(120))
            .await
            .unwrap();
        let ready_after = started.elapsed();
        for service in ["", "canopy.v1.MapService", "canopy.v1.PlannerService"] {
            let answer = health.check(status(service)).await.unwrap().into_inner();
            assert_eq!(answer.status, ServingStatus::Serving as i32, "{service:?}");
        }
        let info = client.info().await.unwrap();
        assert_eq!(info.frames_ingested, n, "output:\n{}", p.output());
        println!(
            "recovery: {n} records replayed, NOT_SERVING until {:.2} s after the port opened",
            ready_after.as_secs_f64()
        );
    })
    .await;
}

/// Where the grown-map test's frames are: 5 km from the origin, as a fleet's city frame puts
/// them, past OctoMap's ±3.2 km cube (a 17-level map at 0.1 m).
const FAR_M: f32 = 5000.0;

/// Stream frame `j` moved [`FAR_M`] along x.
fn far_frame(parts: &[Frame], j: u64) -> Frame {
    let mut f = stream_frame(parts, j);
    f.pose.translation_m[0] += FAR_M;
    f
}

/// The engine fed far frames `0..k` the way the service inserts them.
fn far_engine(parts: &[Frame], k: u64) -> OccupancyMap {
    let frames: Vec<Frame> = (0..k).map(|j| far_frame(parts, j)).collect();
    engine_map(&frames)
}

/// The `.log` bytes and snapshot files in a data directory.
fn log_bytes_and_snapshots(dir: &Path) -> (u64, usize) {
    let (mut log, mut snapshots) = (0, 0);
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        match path.extension().and_then(|e| e.to_str()) {
            Some("log") => log += std::fs::metadata(&path).unwrap().len(),
            Some("cmap") => snapshots += 1,
            _ => {}
        }
    }
    (log, snapshots)
}

/// A map grown past 16 levels (frames 5 km out) is snapshotted like any other, so the log
/// stays bounded; a SIGKILL at a random point loses no acknowledged frame; the map exports
/// as a native file (and refuses `.ot`, which cannot hold it) equal to the engine's.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn grown_maps_are_snapshotted_and_survive_sigkill() {
    bounded(async {
        let parts = Arc::new(parts());
        let extra = ["--snapshot-every-frames", "2"];
        let (mut total_acked, mut lost) = (0u64, 0u64);
        for cycle in 0..4u64 {
            let mut rng = SplitMix64::new(0xFA4 ^ (cycle * 0x9E37_79B9));
            let n = 8 + rng.next_u64() % 8;
            let kill_after = 1 + rng.next_u64() % n;
            let dir = tempfile::tempdir().unwrap();
            let frames = (0..n).map(|j| far_frame(&parts, j)).collect();
            let options = IngestOptions::default();
            let kill = Kill::AtAck(kill_after);
            let acked = stream_until_killed(dir.path(), &extra, frames, &options, kill).await;
            let p = Process::start(dir.path(), &extra);
            let client = connect(&p.url).await;
            let info = client.info().await.unwrap();
            let k = info.frames_ingested;
            assert!(
                k >= acked,
                "cycle {cycle}: {acked} acknowledged, {k} recovered"
            );
            assert!(k <= n);
            let native = client.export(MapFormat::Native).await.unwrap();
            let (served, _) = OccupancyMap::read_native(native.as_slice()).unwrap();
            assert!(
                served.depth() > 16,
                "cycle {cycle}: depth {}",
                served.depth()
            );
            assert_eq!(
                served.count_differing_voxels(&far_engine(&parts, k)),
                Some(0),
                "cycle {cycle}: the recovered map differs from the engine fed {k} frames"
            );
            let ot = client.export(MapFormat::Ot).await;
            assert!(
                ot.as_ref()
                    .is_err_and(|e| e.to_string().contains("16 levels")),
                "cycle {cycle}: .ot export of a 17-level map: {:?}",
                ot.map(|b| b.len())
            );
            lost += acked.saturating_sub(k);
            total_acked += acked;
            drop(p);
        }
        assert_eq!(lost, 0);

        // 40 frames with a snapshot every 2: the log keeps only the frames since the last
        // snapshot (the snapshot thread may lag a few frames behind a fast stream), not all.
        let n = 40;
        let dir = tempfile::tempdir().unwrap();
        let p = Process::start(dir.path(), &extra);
        let client = connect(&p.url).await;
        ingest_all(&client, (0..n).map(|j| far_frame(&parts, j))).await;
        let (log, snapshots) = log_bytes_and_snapshots(dir.path());
        let frame_bytes = POINTS_PER_FRAME as u64 * 12;
        println!(
            "grown maps: {total_acked} acknowledged frames over SIGKILLs, {lost} lost; after \
             {n} frames the log holds {log} bytes ({:.1} frames), {snapshots} snapshot(s)",
            log as f64 / frame_bytes as f64
        );
        // One, or two for the moment between a rename and the deletion of the older one.
        assert!(
            (1..=2).contains(&snapshots),
            "{snapshots} snapshots: older ones are kept"
        );
        assert!(
            log < 20 * frame_bytes,
            "the log grew to {log} bytes after {n} frames"
        );
        drop(p);
    })
    .await;
}
