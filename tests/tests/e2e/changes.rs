//! `SubscribeChanges` and `MapMirror` over real gRPC, with the VLP-16 recording: the mirror
//! is exact at every version it reports (against the engine fed the same frames in version
//! order), follows resets and imports, converges again after a server restart, and a
//! stalled subscriber is dropped with `ABORTED` without holding ingest back.

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use canopy_client::mirror::MapMirror;
use canopy_client::recording::{Frame, RecordingError};
use canopy_client::{IngestOptions, MapClient, MapFormat};
use canopy_proto::v1 as pb;
use canopy_server::map::OccupancyMap;
use canopy_server::service::ServiceConfig;
use tonic::Code;

use crate::service::{bounded, ot, v3, Server};
use canopy_tests::{apply_frame, connect, parts, stream_frame, Process};

/// A box holding everything the stream frames reach.
const ALL_MIN: [f64; 3] = [-400.0, -400.0, -60.0];
const ALL_MAX: [f64; 3] = [400.0, 400.0, 60.0];
const WAIT: Duration = Duration::from_secs(60);

fn mirror_ot(mirror: &MapMirror) -> (u64, Vec<u8>) {
    mirror.with_map(|map, version| (version, ot(map)))
}

/// Ingests stream frame `j` as `sensor`; its acknowledged map version.
async fn ingest_one(client: &MapClient, parts: &[Frame], sensor: &str, j: u64) -> u64 {
    let options = IngestOptions {
        sensor_id: sensor.to_owned(),
        ..IngestOptions::default()
    };
    let frames: Vec<Result<Frame, RecordingError>> = vec![Ok(stream_frame(parts, j))];
    let version = Mutex::new(0);
    client
        .ingest(frames, &options, |ack| {
            *version.lock().unwrap() = ack.map_version
        })
        .await
        .unwrap();
    let v = *version.lock().unwrap();
    assert!(v > 0, "frame {j} acknowledged");
    v
}

async fn mirror_of_all(client: &MapClient) -> MapMirror {
    MapMirror::start(client, ALL_MIN, ALL_MAX).await.unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn after_every_frame_of_two_writers_the_mirror_is_exact_at_its_version() {
    bounded(async {
        let server = Server::start(ServiceConfig::default()).await;
        let url = format!("http://{}", server.addr);
        let client = MapClient::connect(&url).await.unwrap();
        let parts = Arc::new(parts());
        let mirror = Arc::new(mirror_of_all(&client).await);
        assert_eq!(mirror.version(), 0);
        // Each writer: after each acknowledged frame, waits until the mirror holds that
        // version and keeps the mirror's `.ot` with the version it was taken at.
        let per_writer = 10u64;
        let mut writers = Vec::new();
        for w in 0..2u64 {
            let (client, parts, mirror) = (client.clone(), Arc::clone(&parts), Arc::clone(&mirror));
            writers.push(tokio::spawn(async move {
                let mut frames = Vec::new();
                let mut seen = Vec::new();
                for i in 0..per_writer {
                    let j = 2 * i + w;
                    let v = ingest_one(&client, &parts, &format!("writer-{w}"), j).await;
                    frames.push((v, j));
                    mirror.wait_for_version(v, WAIT).await.unwrap();
                    seen.push(mirror_ot(&mirror));
                }
                (frames, seen)
            }));
        }
        let mut by_version = BTreeMap::new();
        let mut seen = Vec::new();
        for w in writers {
            let (frames, s) = w.await.unwrap();
            by_version.extend(frames);
            seen.extend(s);
        }
        assert_eq!(
            by_version.len(),
            2 * per_writer as usize,
            "versions are distinct"
        );
        assert_eq!(
            by_version.keys().copied().collect::<Vec<_>>(),
            (1..=2 * per_writer).collect::<Vec<_>>()
        );
        // The reference: the engine fed the frames in version order.
        let mut reference = BTreeMap::new();
        let mut map = OccupancyMap::new(0.1).unwrap();
        for (&v, &j) in &by_version {
            apply_frame(&mut map, &stream_frame(&parts, j));
            reference.insert(v, ot(&map));
        }
        for (v, bytes) in &seen {
            assert!(
                reference[v] == *bytes,
                "the mirror's .ot at version {v} differs from the engine's"
            );
        }
        // And the server's own export at the end.
        assert_eq!(
            client.export(MapFormat::Ot).await.unwrap(),
            seen_last(&mirror)
        );
        assert_eq!(mirror.resyncs(), 0);
        drop(mirror);
        server.stop().await;
    })
    .await;
}

fn seen_last(mirror: &MapMirror) -> Vec<u8> {
    mirror_ot(mirror).1
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn resets_and_imports_reach_the_mirror() {
    bounded(async {
        let server = Server::start(ServiceConfig::default()).await;
        let client = MapClient::connect(&format!("http://{}", server.addr))
            .await
            .unwrap();
        let parts = parts();
        for j in 0..3 {
            ingest_one(&client, &parts, "a", j).await;
        }
        let file = client.export(MapFormat::Ot).await.unwrap();
        // A mirror of part of the map only: its bricks are the server's there.
        let part = MapMirror::start(&client, [-5.0, -5.0, -2.0], [5.0, 5.0, 2.0])
            .await
            .unwrap();
        let mirror = mirror_of_all(&client).await;
        assert_eq!(seen_last(&mirror), file);
        let probe = ([1.0, 1.0, -0.5], [3.0, 2.0, 0.5]);
        assert_eq!(
            part.query_box(probe.0, probe.1).unwrap(),
            mirror.query_box(probe.0, probe.1).unwrap()
        );
        let reset = client.reset(Some(0.2)).await.unwrap();
        mirror
            .wait_for_version(reset.map_version, WAIT)
            .await
            .unwrap();
        mirror.with_map(|map, _| {
            assert!(map.is_empty());
            assert_eq!(map.resolution_m(), 0.2);
        });
        let v = ingest_one(&client, &parts, "a", 7).await;
        mirror.wait_for_version(v, WAIT).await.unwrap();
        assert_eq!(
            seen_last(&mirror),
            client.export(MapFormat::Ot).await.unwrap()
        );
        let imported = client.import(MapFormat::Ot, &file).await.unwrap();
        mirror
            .wait_for_version(imported.map_version, WAIT)
            .await
            .unwrap();
        assert_eq!(seen_last(&mirror), file);
        part.wait_for_version(imported.map_version, WAIT)
            .await
            .unwrap();
        assert_eq!(
            part.query_box(probe.0, probe.1).unwrap(),
            mirror.query_box(probe.0, probe.1).unwrap()
        );
        assert_eq!(
            mirror.resyncs(),
            0,
            "a full state in the stream is no resync"
        );
        drop((mirror, part));
        server.stop().await;
    })
    .await;
}

/// `canopy-server serve --listen LISTEN --durability wal --data-dir DIR`, once it listens.
fn serve(listen: &str, dir: &Path) -> Process {
    let args = ["--durability", "wal", "--data-dir"]
        .map(String::from)
        .into_iter()
        .chain([dir.display().to_string()])
        .collect::<Vec<_>>();
    Process::serve_on(listen, &args)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_mirror_converges_again_after_the_server_restarts() {
    bounded(async {
        let dir = tempfile::tempdir().unwrap();
        let mut first = serve("127.0.0.1:0", dir.path());
        let url = first.url.clone();
        let addr = url.trim_start_matches("http://").to_owned();
        let client = connect(&url).await;
        let parts = parts();
        for j in 0..3 {
            ingest_one(&client, &parts, "a", j).await;
        }
        let mirror = mirror_of_all(&client).await;
        assert_eq!(
            seen_last(&mirror),
            client.export(MapFormat::Ot).await.unwrap()
        );
        first.kill();
        let second = serve(&addr, dir.path());
        let client = connect(&url).await;
        let mut v = 0;
        for j in 3..5 {
            v = ingest_one(&client, &parts, "a", j).await;
        }
        mirror.wait_for_version(v, WAIT).await.unwrap();
        let deadline = Instant::now() + WAIT;
        // Quiescent now: the mirror's map is the server's.
        while seen_last(&mirror) != client.export(MapFormat::Ot).await.unwrap() {
            assert!(Instant::now() < deadline, "the mirror did not converge");
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        assert!(mirror.resyncs() >= 1, "it subscribed again");
        assert!(mirror.last_error().is_some());
        drop(second);
    })
    .await;
}

fn subscribe_all(start: pb::subscribe_changes_request::Start) -> pb::SubscribeChangesRequest {
    pb::SubscribeChangesRequest {
        r#box: Some(pb::Box {
            min_m: Some(v3(ALL_MIN)),
            max_m: Some(v3(ALL_MAX)),
        }),
        start: Some(start),
        max_bricks_per_message: 0,
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_stalled_subscriber_is_told_to_resynchronise_and_ingest_goes_on() {
    use pb::subscribe_changes_request::Start;
    bounded(async {
        let server = Server::start(ServiceConfig::default()).await;
        let client = MapClient::connect(&format!("http://{}", server.addr))
            .await
            .unwrap();
        let parts = parts();
        // Subscribed, then never read until ingest is done.
        let mut stalled = server
            .client()
            .await
            .subscribe_changes(subscribe_all(Start::FullState(pb::FullState {})))
            .await
            .unwrap()
            .into_inner();
        let frames: Vec<Result<Frame, RecordingError>> =
            (0..400).map(|j| Ok(stream_frame(&parts, j))).collect();
        let start = Instant::now();
        let summary = client
            .ingest(frames, &IngestOptions::default(), |_| {})
            .await
            .unwrap();
        assert_eq!(summary.frames, 400);
        let took = start.elapsed();
        let mut versions = Vec::new();
        let status = loop {
            match stalled.message().await {
                Ok(Some(m)) => versions.push(m.map_version),
                Ok(None) => panic!("the stream ended without a status"),
                Err(s) => break s,
            }
        };
        assert_eq!(status.code(), Code::Aborted, "{status:?}");
        let missed = versions.last().copied().unwrap_or(0) + 1;
        let message = status.message();
        assert!(message.contains("fell behind"), "{message}");
        assert!(
            message.contains(&format!("map version {missed} ")),
            "{message}"
        );
        assert!(message.contains("full_state"), "{message}");
        assert!(missed < 400, "dropped before the end: {missed}");
        // Versions were sent in order, each complete, from the full state on.
        assert!(versions.windows(2).all(|w| w[0] <= w[1]));
        eprintln!("400 frames in {took:?} with a stalled subscriber, dropped at {missed}");
        server.stop().await;
    })
    .await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn bad_subscriptions_are_refused_by_field_and_after_version_skips_the_full_state() {
    use pb::subscribe_changes_request::Start;
    bounded(async {
        let server = Server::start(ServiceConfig::default()).await;
        let mut raw = server.client().await;
        let refused = async |r: pb::SubscribeChangesRequest| {
            server
                .client()
                .await
                .subscribe_changes(r)
                .await
                .map(|_| ())
                .unwrap_err()
        };
        let mut nan = subscribe_all(Start::FullState(pb::FullState {}));
        nan.r#box.as_mut().unwrap().min_m.as_mut().unwrap().y = f64::NAN;
        let s = refused(nan).await;
        assert_eq!(s.code(), Code::InvalidArgument);
        assert!(s.message().contains("box.min_m"), "{}", s.message());
        let mut inverted = subscribe_all(Start::FullState(pb::FullState {}));
        inverted.r#box.as_mut().unwrap().max_m.as_mut().unwrap().z = -100.0;
        let s = refused(inverted).await;
        assert_eq!(s.code(), Code::InvalidArgument);
        assert!(
            s.message().contains("inverted on axis z"),
            "{}",
            s.message()
        );
        let mut no_box = subscribe_all(Start::FullState(pb::FullState {}));
        no_box.r#box = None;
        assert!(refused(no_box).await.message().starts_with("box"));
        let mut no_start = subscribe_all(Start::FullState(pb::FullState {}));
        no_start.start = None;
        assert!(refused(no_start).await.message().starts_with("start"));
        let mut huge = subscribe_all(Start::FullState(pb::FullState {}));
        huge.max_bricks_per_message = 1 << 20;
        assert!(refused(huge)
            .await
            .message()
            .starts_with("max_bricks_per_message"));
        let client = MapClient::connect(&format!("http://{}", server.addr))
            .await
            .unwrap();
        let parts = parts();
        let v = ingest_one(&client, &parts, "a", 0).await;
        // At the current version: no full state, the next change first.
        let mut current = raw
            .subscribe_changes(subscribe_all(Start::AfterVersion(v)))
            .await
            .unwrap()
            .into_inner();
        // An older version: the full state first.
        let mut older = raw
            .subscribe_changes(subscribe_all(Start::AfterVersion(v - 1)))
            .await
            .unwrap()
            .into_inner();
        let w = ingest_one(&client, &parts, "a", 1).await;
        let first = current.message().await.unwrap().unwrap();
        assert!(first.full_state.is_none());
        assert_eq!(first.map_version, w);
        assert!(!first.bricks.is_empty());
        let first = older.message().await.unwrap().unwrap();
        let start = first.full_state.expect("a full state first");
        assert_eq!(first.map_version, v);
        assert_eq!(start.resolution_m, 0.1);
        drop((current, older));
        server.stop().await;
    })
    .await;
}
