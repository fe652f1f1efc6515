//! Faults: the write-ahead log cannot grow. The real `canopy-server serve --durability wal`
//! gets a small soft `RLIMIT_FSIZE` (util-linux `prlimit --pid`, on the running process,
//! so [`Process::start`] serves unchanged); it handles SIGXFSZ, so an append past the limit
//! fails with EFBIG. The frame whose record failed is refused with `Unavailable` naming the
//! segment and never acknowledged, queries are still served, and once files can grow again
//! the next frame's repair snapshot starts a new segment and ingest resumes. After SIGKILL
//! the restarted server holds every acknowledged frame, in the order the server applied
//! them (the refused frame included when a repair snapshot took it in).

use std::path::Path;
use std::process::Command;

use canopy_client::recording::{Frame, RecordingError};
use canopy_client::{ClientError, IngestOptions, MapClient, MapInfo};
use tonic::Code;

use canopy_tests::{connect, engine_ot_of, parts, stream_frame, Process};

use crate::crash::recovered;
use crate::service::bounded;

/// The soft file-size limit, bytes: a segment holds 6 of the ~30 KB records under it, and
/// the map after 7 frames is larger (so a repair snapshot fails while the limit stands).
const LIMIT_BYTES: u64 = 200_000;
/// Frames offered before the limit must have refused one.
const MAX_FRAMES: u64 = 40;
/// No periodic snapshot: only the repair may write one.
const NO_SNAPSHOTS: [&str; 4] = ["--snapshot-every-frames", "0", "--snapshot-every-s", "0"];

/// Sets the soft `RLIMIT_FSIZE` of process `pid` (`None`: unlimited), leaving the hard one.
fn set_file_size_limit(pid: u32, soft: Option<u64>) {
    let soft = soft.map_or_else(|| "unlimited".to_owned(), |b| b.to_string());
    let status = Command::new("prlimit")
        .arg(format!("--pid={pid}"))
        .arg(format!("--fsize={soft}:"))
        .status()
        .expect("run prlimit (util-linux)");
    assert!(
        status.success(),
        "prlimit --pid={pid} --fsize={soft}: {status}"
    );
}

/// The names in `dir` that start with `prefix` and end with `suffix`, sorted.
fn names(dir: &Path, prefix: &str, suffix: &str) -> Vec<String> {
    let mut out: Vec<String> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with(prefix) && n.ends_with(suffix))
        .collect();
    out.sort();
    out
}

/// Streams stream frames `js` over one `IngestScans` call, one unacknowledged at a time;
/// returns the acknowledged sequence numbers and how the call ended.
async fn ingest(
    client: &MapClient,
    parts: &[Frame],
    js: impl IntoIterator<Item = u64>,
) -> (Vec<u64>, Result<(), ClientError>) {
    let frames: Vec<Result<Frame, RecordingError>> =
        js.into_iter().map(|j| Ok(stream_frame(parts, j))).collect();
    let options = IngestOptions {
        window: 1,
        ..IngestOptions::default()
    };
    let mut acked = Vec::new();
    let result = client
        .ingest(frames, &options, |ack| acked.push(ack.sequence))
        .await
        .map(|_| ());
    (acked, result)
}

/// The `Unavailable` status of a refused call, as its message; panics naming `what`
/// otherwise.
fn unavailable(result: Result<(), ClientError>, what: &str) -> String {
    let e = result.expect_err(what);
    let status = e
        .status()
        .unwrap_or_else(|| panic!("{what}: not a status: {e}"));
    assert_eq!(status.code(), Code::Unavailable, "{what}: {e}");
    status.message().to_owned()
}

/// The map is still served: its info and a box query answer.
async fn serves(client: &MapClient) -> MapInfo {
    let info = client.info().await.unwrap();
    client
        .query_box([-2.0, -2.0, -1.0], [2.0, 2.0, 1.0])
        .await
        .unwrap();
    info
}

/// A fresh server on `dir` under the limit, fed stream frames 0, 1, .. until one is
/// refused. Returns the process, its client and the refused frame `k`: frames `0..k` were
/// acknowledged in order, frame `k` was applied in memory but not logged.
async fn fill_until_refused(dir: &Path, parts: &[Frame]) -> (Process, MapClient, u64) {
    let p = Process::start(dir, &NO_SNAPSHOTS);
    // Connected once the map is recovered (health SERVING), so the store is open.
    let client = connect(&p.url).await;
    assert_eq!(client.info().await.unwrap().frames_ingested, 0);
    set_file_size_limit(p.child.id(), Some(LIMIT_BYTES));
    let segment = dir.join(&names(dir, "wal-", ".log")[0]);
    let (acked, result) = ingest(&client, parts, 0..MAX_FRAMES).await;
    let k = acked.len() as u64;
    let message = unavailable(result, "a frame past the file size limit");
    assert!(
        acked.iter().copied().eq(0..k),
        "acknowledgements out of order: {acked:?}"
    );
    assert!(
        (2..MAX_FRAMES).contains(&k),
        "{k} frames acknowledged before the refusal; output:\n{}",
        p.output()
    );
    assert!(
        message.contains(&segment.display().to_string())
            && message.contains(&format!("frame sequence {k}")),
        "the refusal names neither the segment {} nor frame {k}: {message}",
        segment.display()
    );
    // The refused frame counts: it was applied before its record failed to sync.
    let info = serves(&client).await;
    assert_eq!((info.frames_ingested, info.map_version), (k + 1, k + 1));
    assert!(
        p.output().contains("file size limit reached"),
        "no SIGXFSZ warning; output:\n{}",
        p.output()
    );
    (p, client, k)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_failed_log_write_is_refused_and_repaired_by_a_snapshot() {
    bounded(async {
        let parts = parts();
        let dir = tempfile::tempdir().unwrap();
        let (mut p, client, k) = fill_until_refused(dir.path(), &parts).await;

        set_file_size_limit(p.child.id(), None);
        // The client retries the refused frame, then goes on.
        let m = 5;
        let (acked, result) = ingest(&client, &parts, k..k + m).await;
        result.unwrap_or_else(|e| panic!("after the limit was raised: {e}\n{}", p.output()));
        assert!(acked.iter().copied().eq(k..k + m), "{acked:?}");
        // The repair snapshot holds the map as the refusal left it (frame k applied), and
        // replaced the old segment with one starting after it.
        let version = k + 1;
        assert_eq!(
            names(dir.path(), "snapshot-", ".cmap"),
            [format!("snapshot-{version:020}-{version:020}.cmap")]
        );
        assert_eq!(
            names(dir.path(), "wal-", ".log"),
            [format!("wal-{version:020}.log")]
        );
        assert!(
            p.output().contains("taking a snapshot to recover"),
            "{}",
            p.output()
        );
        let info = serves(&client).await;
        assert_eq!(info.frames_ingested, k + 1 + m);

        p.kill();
        let (r, ot, p) = recovered(dir.path(), &[]).await;
        // Frames 0..=k (k applied before its refusal, and kept by the repair), then the
        // retried k and the frames after it.
        assert_eq!(r, k + 1 + m, "output:\n{}", p.output());
        assert!(
            ot == engine_ot_of(&parts, (0..=k).chain(k..k + m)),
            "the recovered map differs from the engine fed frames 0..={k}, then {k}..{}",
            k + m
        );
        println!(
            "faults: {k} acked before the fault, refused frame {k}, {m} acked after repair, \
             recovered {r}"
        );
    })
    .await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_log_that_stays_full_refuses_frames_and_loses_nothing_acknowledged() {
    bounded(async {
        let parts = parts();
        let dir = tempfile::tempdir().unwrap();
        let (mut p, client, k) = fill_until_refused(dir.path(), &parts).await;
        // The premise: a repair snapshot cannot fit under the limit either.
        let repair = engine_ot_of(&parts, 0..=k).len() as u64;
        assert!(
            repair > LIMIT_BYTES,
            "a {repair}-byte snapshot fits under the limit"
        );

        let retries = 3;
        for i in 0..retries {
            let (acked, result) = ingest(&client, &parts, k..k + 3).await;
            assert!(acked.is_empty(), "retry {i}: {acked:?} acknowledged");
            let message = unavailable(result, "a frame while the log stays full");
            assert!(
                message.contains(&dir.path().display().to_string()),
                "retry {i}: the refusal names no file in {}: {message}",
                dir.path().display()
            );
            // Refused before it was applied: the failed repair left the map as it was.
            let info = serves(&client).await;
            assert_eq!(info.frames_ingested, k + 1, "retry {i}");
        }
        // The failed repairs left no snapshot behind, finished or not.
        assert_eq!(
            names(dir.path(), "snapshot-", ""),
            [format!("snapshot-{:020}-{:020}.cmap", 0, 0)]
        );

        p.kill();
        let (r, ot, p) = recovered(dir.path(), &[]).await;
        // Exactly the acknowledged frames: the refused one was never logged, and the cut
        // partial write leaves no torn record.
        assert_eq!(r, k, "output:\n{}", p.output());
        assert!(ot == engine_ot_of(&parts, 0..k));
        assert!(!p.output().contains("torn record"), "{}", p.output());
        println!(
            "faults (limit kept): {k} acked before the fault, refused frame {k} and {retries} \
             retries, recovered {r}"
        );
    })
    .await;
}
