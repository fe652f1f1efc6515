//! Idempotency keys name an ingest session, never a sensor (SPEC §8.4), in both modes:
//! the embedded server (`--data-dir`) and replicas on NATS JetStream (the release pinned in
//! `deploy/nats-server.version` as a 3-node cluster, and Debian's 2.9 as a one-node smoke
//! test). Real `canopy-server` and `canopy` processes, real recordings.

use std::collections::BTreeMap;
use std::process::Command;

use canopy_client::recording::{self, write_graph, Frame};
use canopy_client::{IngestOptions, IngestSession};
use canopy_tests::{data_dir, graph2tree, workspace_binary};
use canopy_tests::{Nats, NatsBinary};

use crate::replication::{ingest_with, ot_at, replica};
use crate::service::bounded;
use canopy_tests::{connect, engine_ot_of, parts, Process};

/// Where the frames go: one embedded server, or three replicas of one map on NATS.
enum Mode {
    Embedded,
    Nats(NatsBinary, usize),
}

/// The servers of one mode (at least one) and what keeps them running.
struct Servers {
    processes: Vec<Process>,
    _nats: Option<Nats>,
    _dir: tempfile::TempDir,
}

impl Servers {
    fn start(mode: &Mode, map: &str) -> Servers {
        let dir = tempfile::tempdir().unwrap();
        match mode {
            Mode::Embedded => Servers {
                processes: vec![Process::start(dir.path(), &[])],
                _nats: None,
                _dir: dir,
            },
            Mode::Nats(binary, nodes) => {
                let nats = Nats::start_with(*binary, *nodes);
                let processes = (0..2).map(|_| replica(&nats, map, &[])).collect();
                Servers {
                    processes,
                    _nats: Some(nats),
                    _dir: dir,
                }
            }
        }
    }

    fn url(&self, i: usize) -> &str {
        &self.processes[i % self.processes.len()].url
    }
}

/// The frames of a recording's scan graph.
fn frames_of(name: &str) -> Vec<Frame> {
    recording::open(&data_dir().join(name).join("scans.graph"))
        .unwrap()
        .map(Result::unwrap)
        .collect()
}

/// `canopy --server URL ingest GRAPH`, as a user runs it (its defaults: sensor id `canopy`,
/// a new ingest session); panics unless it succeeds.
async fn canopy_ingest(url: &str, graph: &std::path::Path) {
    let mut command = Command::new(workspace_binary("canopy", "canopy-client"));
    command.arg("--server").arg(url).arg("ingest").arg(graph);
    let out = tokio::task::spawn_blocking(move || command.output().unwrap())
        .await
        .unwrap();
    assert!(
        out.status.success(),
        "canopy ingest {}: {}{}",
        graph.display(),
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
}

/// Two recordings ingested one after the other by `canopy ingest` with default sensor ids
/// (the VLP-16 rotation, then OctoMap's scan, whose frame is over 1 MB and goes through the
/// object store on NATS): both are applied, the map is at version 2, and every server holds
/// OctoMap's map of both, byte for byte.
async fn two_recordings_in_a_row(mode: Mode) {
    let servers = Servers::start(&mode, "two-recordings");
    for p in &servers.processes {
        connect(&p.url).await;
    }
    let dir = tempfile::tempdir().unwrap();
    let mut both = Vec::new();
    for name in ["velodyne_vlp16", "octomap_scan"] {
        canopy_ingest(servers.url(0), &data_dir().join(name).join("scans.graph")).await;
        both.extend(frames_of(name));
    }
    let graph = dir.path().join("both.graph");
    write_graph(std::fs::File::create(&graph).unwrap(), &both).unwrap();
    let (_, ref_ot) = graph2tree(&graph, dir.path(), 0.1);
    let want = std::fs::read(&ref_ot).unwrap();
    for p in &servers.processes {
        let info = connect(&p.url).await.info().await.unwrap();
        assert_eq!(
            (info.map_version, info.frames_ingested),
            (2, 2),
            "{}: the second recording was not applied",
            p.url
        );
        assert!(
            ot_at(&p.url, 2).await == want,
            "{} differs from OctoMap's map of both recordings",
            p.url
        );
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn two_recordings_in_a_row_make_octomaps_map_of_both_embedded() {
    bounded(two_recordings_in_a_row(Mode::Embedded)).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn two_recordings_in_a_row_make_octomaps_map_of_both_on_a_nats_cluster() {
    bounded(two_recordings_in_a_row(Mode::Nats(NatsBinary::Current, 3))).await;
}

/// The smoke test on Debian's `nats-server` 2.9: the same, on one node.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn two_recordings_in_a_row_make_octomaps_map_of_both_on_debian_nats() {
    bounded(two_recordings_in_a_row(Mode::Nats(NatsBinary::Debian, 1))).await;
}

/// Two clients that leave the sensor id alone write at once, with the same frame
/// sequences, through different servers: every frame of both is applied once, and every
/// server holds the engine's map of the versions' order.
async fn two_clients_with_one_sensor_id(mode: Mode) {
    let servers = Servers::start(&mode, "one-sensor-id");
    let (a, b) = (connect(servers.url(0)).await, connect(servers.url(1)).await);
    let options = IngestOptions::default();
    // Both number their frames 0..10 (`Frame::seq`): only the frames' poses differ.
    let js_a: Vec<u64> = (0..10).collect();
    let js_b: Vec<u64> = (0..10).collect();
    let (acked_a, acked_b) = tokio::join!(
        ingest_with(&a, &options, js_a.clone()),
        ingest_with(&b, &options, js_b.clone())
    );
    let mut order = BTreeMap::new();
    for (version, j, duplicate) in acked_a.iter().chain(&acked_b) {
        assert!(!duplicate, "frame {j} at {version} was taken for a retry");
        assert!(
            order.insert(*version, *j).is_none(),
            "two frames acknowledged at version {version}"
        );
    }
    assert_eq!(
        order.keys().copied().collect::<Vec<_>>(),
        (1..=20).collect::<Vec<_>>(),
        "all 20 frames applied, at versions 1..=20"
    );
    let want = engine_ot_of(&parts(), order.values().copied());
    for p in &servers.processes {
        assert!(
            ot_at(&p.url, 20).await == want,
            "{} differs from the engine",
            p.url
        );
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn two_clients_with_one_sensor_id_both_get_every_frame_applied_embedded() {
    bounded(two_clients_with_one_sensor_id(Mode::Embedded)).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn two_clients_with_one_sensor_id_both_get_every_frame_applied_on_a_nats_cluster() {
    bounded(two_clients_with_one_sensor_id(Mode::Nats(
        NatsBinary::Current,
        3,
    )))
    .await;
}

/// A whole ingest call sent again with the same session (as after acknowledgements lost
/// with the connection), through the same server and through another: every frame is
/// acknowledged as a duplicate at the version it was first applied at, nothing is applied
/// twice, and a new session with the very same frames is applied as new frames.
async fn a_retried_session(mode: Mode) {
    let servers = Servers::start(&mode, "retried-session");
    let (a, b) = (connect(servers.url(0)).await, connect(servers.url(1)).await);
    let options = IngestOptions {
        session: Some(IngestSession::random()),
        ..IngestOptions::default()
    };
    let js: Vec<u64> = (0..6).collect();
    let first = ingest_with(&a, &options, js.clone()).await;
    assert!(first.iter().all(|&(_, _, d)| !d), "{first:?}");
    for client in [&a, &b] {
        let again = ingest_with(client, &options, js.clone()).await;
        let want: Vec<_> = first.iter().map(|&(v, j, _)| (v, j, true)).collect();
        assert_eq!(
            again, want,
            "a retry was not acknowledged at its first version"
        );
    }
    let fresh = ingest_with(&b, &IngestOptions::default(), js.clone()).await;
    assert_eq!(
        fresh.iter().map(|&(v, _, d)| (v, d)).collect::<Vec<_>>(),
        (7..=12).map(|v| (v, false)).collect::<Vec<_>>(),
        "the same frames in a new session are new frames"
    );
    let order: BTreeMap<u64, u64> = first
        .iter()
        .chain(&fresh)
        .map(|&(v, j, _)| (v, j))
        .collect();
    let want = engine_ot_of(&parts(), order.values().copied());
    for p in &servers.processes {
        let info = connect(&p.url).await.info().await.unwrap();
        assert!(ot_at(&p.url, 12).await == want, "{} differs", p.url);
        assert_eq!((info.map_version, info.frames_ingested), (12, 12));
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_retried_session_is_applied_once_and_acked_at_its_first_version_embedded() {
    bounded(a_retried_session(Mode::Embedded)).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_retried_session_is_applied_once_and_acked_at_its_first_version_on_a_nats_cluster() {
    bounded(a_retried_session(Mode::Nats(NatsBinary::Current, 3))).await;
}

/// `GetMapInfo` answers from the statistics counted in the background (constant time):
/// right after a frame is applied they are still those of an earlier version, and they
/// catch up within seconds to exactly what an exact count gives.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn map_info_answers_from_the_background_count_which_catches_up() {
    bounded(async {
        let dir = tempfile::tempdir().unwrap();
        let server = Process::start(dir.path(), &[]);
        let client = connect(&server.url).await;
        let all = parts();
        let mut stale = 0;
        for j in 0..3 {
            ingest_with(&client, &IngestOptions::default(), vec![j]).await;
            let counted = client.info_counted().await.unwrap();
            assert!(counted.statistics_map_version <= counted.map_version);
            stale += u32::from(counted.statistics_map_version < counted.map_version);
        }
        assert!(stale > 0, "every answer walked the map");
        let exact = client.info().await.unwrap();
        assert_eq!(exact.statistics_map_version, exact.map_version);
        let deadline = std::time::Instant::now() + std::time::Duration::from_secs(20);
        let caught_up = loop {
            let counted = client.info_counted().await.unwrap();
            if counted.statistics_map_version == exact.map_version {
                break counted;
            }
            assert!(std::time::Instant::now() < deadline, "{counted:?}");
            tokio::time::sleep(std::time::Duration::from_millis(100)).await;
        };
        assert_eq!(caught_up, exact);
        // The engine's own count of the same frames.
        let engine = canopy_server::map::OccupancyMap::read_ot(engine_ot_of(&all, 0..3).as_slice())
            .unwrap()
            .stats();
        assert_eq!(
            (exact.leaves, exact.occupied_leaves),
            (engine.leaves, engine.occupied_leaves)
        );
    })
    .await;
}
