//! ROS 2 bags as recordings: the real bags (MCAP and SQLite3 storage) give the maps of the
//! KITTI folders beside them, through the library, `canopy-server build-map` and
//! `canopy ingest` / `canopy load`; damaged copies give clear errors or counted skips.

use std::path::{Path, PathBuf};
use std::process::Command;

use canopy_client::recording::{self, BagOptions, RecordingError, SkipReason};
use canopy_client::MapClient;
use canopy_server::map::{InsertMode, OccupancyMap, Scan};
use canopy_server::service::ServiceConfig;
use canopy_tests::{data_dir, workspace_binary};

use crate::service::{bounded, Server};

/// The recordings with bags, and the bag folders of each.
const BAGGED: [&str; 2] = ["velodyne_vlp16", "ouster_os1_128"];
const STORAGES: [&str; 2] = ["bag_mcap", "bag_sqlite3"];

fn bag(rec: &str, storage: &str) -> PathBuf {
    data_dir().join(rec).join("ros2").join(storage)
}

/// What `canopy-server build-map` does: every frame of the recording into a 0.1 m map.
fn build(input: &Path) -> OccupancyMap {
    let mut map = OccupancyMap::new(0.1).unwrap();
    let frames = recording::open(input).unwrap();
    let skips = frames.skips();
    for frame in frames {
        let frame = frame.unwrap();
        let scan = Scan::world(frame.points_world(), frame.origin_world());
        map.insert_scan(&scan, InsertMode::fastest()).unwrap();
    }
    assert!(skips.summary().is_empty(), "{}", skips.summary());
    map
}

/// The bags hold the KITTI folders' scans (float32 x, y, z as in the .bin files) and their
/// poses as tf (odom <- base_link at each stamp, base_link <- sensor static). Chained at a
/// scan's stamp in f64, the f32 pose equals poses.txt's up to 1.4e-17 (the rotation's
/// components that poses.txt has as exact zeros): the maps agree to the voxel.
#[test]
fn bags_give_the_maps_of_their_kitti_folders() {
    for rec in BAGGED {
        let from_kitti = build(&data_dir().join(rec));
        let known = from_kitti.stats().leaves;
        for storage in STORAGES {
            let from_bag = build(&bag(rec, storage));
            let differing = from_kitti.count_differing_voxels(&from_bag).unwrap();
            println!("{rec} {storage}: {differing} of {known} voxels differ from the KITTI map");
            assert_eq!(differing, 0, "{rec} {storage}");
        }
    }
}

/// `canopy-server build-map --input <bag folder>` writes the KITTI folder's map, byte for
/// byte; a single `.db3` file reads as its folder does.
#[test]
fn build_map_reads_a_bag_folder_and_a_bag_file() {
    let dir = tempfile::tempdir().unwrap();
    let server = workspace_binary("canopy-server", "canopy-server");
    let build_map = |input: &Path, out: &Path, extra: &[&str]| {
        let run = Command::new(&server)
            .arg("build-map")
            .arg("--input")
            .arg(input)
            .arg("--output")
            .arg(out)
            .args(extra)
            .output()
            .unwrap();
        let stdout = String::from_utf8_lossy(&run.stdout).into_owned();
        let stderr = String::from_utf8_lossy(&run.stderr).into_owned();
        (run.status.success(), stdout, stderr)
    };
    let rec = "velodyne_vlp16";
    let kitti = dir.path().join("kitti.ot");
    let (ok, out, err) = build_map(&data_dir().join(rec), &kitti, &[]);
    assert!(ok, "{out}{err}");
    let from_folder = dir.path().join("bag.ot");
    let (ok, out, err) = build_map(&bag(rec, "bag_mcap"), &from_folder, &[]);
    assert!(ok, "{out}{err}");
    assert!(out.contains("inserted 1 frames, 22591 points"), "{out}");
    assert!(!out.contains("skipped 1 frames"), "{out}");
    assert!(std::fs::read(&kitti).unwrap() == std::fs::read(&from_folder).unwrap());
    let from_file = dir.path().join("db3.ot");
    let db3 = bag(rec, "bag_sqlite3").join("bag_sqlite3.db3");
    let (ok, out, err) = build_map(&db3, &from_file, &["--fixed-frame", "odom"]);
    assert!(ok, "{out}{err}");
    assert!(std::fs::read(&kitti).unwrap() == std::fs::read(&from_file).unwrap());

    // A fixed frame the tf tree lacks, a points topic of another type: errors that say so.
    let (ok, _, err) = build_map(&db3, &from_file, &["--fixed-frame", "map"]);
    assert!(
        !ok && err.contains("fixed frame \"map\" is not in the tf tree"),
        "{err}"
    );
    let (ok, _, err) = build_map(&db3, &from_file, &["--points-topic", "/tf"]);
    assert!(
        !ok && err.contains("topic /tf has type \"tf2_msgs/msg/TFMessage\""),
        "{err}"
    );
}

/// `canopy ingest` and `canopy load` replay a bag into a real server.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn canopy_ingest_and_load_replay_a_bag() {
    bounded(async {
        let server = Server::start(ServiceConfig::default()).await;
        let url = format!("http://{}", server.addr);
        let canopy = workspace_binary("canopy", "canopy-client");
        let run = |args: Vec<String>| {
            let mut command = Command::new(&canopy);
            command.arg("--server").arg(&url).args(args);
            tokio::task::spawn_blocking(move || command.output().unwrap())
        };
        let path = bag("velodyne_vlp16", "bag_sqlite3");
        let args = vec![
            "ingest".to_owned(),
            path.display().to_string(),
            "--points-topic".to_owned(),
            "/points".to_owned(),
        ];
        let out = run(args).await.unwrap();
        let stdout = String::from_utf8_lossy(&out.stdout);
        assert!(
            out.status.success(),
            "{stdout}{}",
            String::from_utf8_lossy(&out.stderr)
        );
        assert!(stdout.contains("frames        1"), "{stdout}");
        assert!(stdout.contains("points        22591"), "{stdout}");
        // The server holds the map the engine builds from the KITTI folder.
        let client = MapClient::connect(&url).await.unwrap();
        let info = client.info().await.unwrap();
        let engine = build(&data_dir().join("velodyne_vlp16"));
        assert_eq!(info.leaves, engine.stats().leaves as u64);

        let args = [
            "load",
            &path.display().to_string(),
            "--duration",
            "0.5",
            "--rate",
            "4",
        ]
        .map(str::to_owned)
        .to_vec();
        let out = run(args).await.unwrap();
        let stdout = String::from_utf8_lossy(&out.stdout);
        assert!(
            out.status.success(),
            "{stdout}{}",
            String::from_utf8_lossy(&out.stderr)
        );
    })
    .await;
}

/// A copy of a real bag's storage file in `dir`, for damaging.
fn copy(dir: &Path, rec: &str, storage: &str, file: &str) -> PathBuf {
    let to = dir.join(file);
    std::fs::copy(bag(rec, storage).join(file), &to).unwrap();
    let mut perms = std::fs::metadata(&to).unwrap().permissions();
    #[allow(clippy::permissions_set_readonly_false)]
    perms.set_readonly(false);
    std::fs::set_permissions(&to, perms).unwrap();
    to
}

/// Every frame, or the first error.
fn read_all(path: &Path) -> Result<(usize, recording::SkipSummary), RecordingError> {
    let frames = recording::open_with(path, &BagOptions::default())?;
    let skips = frames.skips();
    let mut n = 0;
    for f in frames {
        f?;
        n += 1;
    }
    Ok((n, skips.summary()))
}

/// Where `needle` first occurs in `hay`.
fn find(hay: &[u8], needle: &[u8]) -> usize {
    hay.windows(needle.len())
        .position(|w| w == needle)
        .expect("pattern in the bag")
}

/// Truncated bags: an MCAP file cut anywhere is an error naming the file and the byte
/// offset; a SQLite3 file cut short is an error or fewer frames, never a panic.
#[test]
fn truncated_bags_are_clear_errors() {
    let dir = tempfile::tempdir().unwrap();
    let mcap = copy(dir.path(), "velodyne_vlp16", "bag_mcap", "bag_mcap.mcap");
    let bytes = std::fs::read(&mcap).unwrap();
    let cut = dir.path().join("cut.mcap");
    for len in (0..bytes.len())
        .step_by(bytes.len() / 37)
        .chain([bytes.len() - 1])
    {
        std::fs::write(&cut, &bytes[..len]).unwrap();
        let e = read_all(&cut).expect_err("a truncated MCAP file");
        let msg = e.to_string();
        assert!(msg.contains("cut.mcap"), "{len}: {msg}");
        if len > 0 {
            assert!(
                matches!(e, RecordingError::Mcap { offset, .. } if offset as usize <= len),
                "{len}: {msg}"
            );
        }
    }
    println!("e.g. {}", read_all(&cut).unwrap_err());

    let db3 = copy(
        dir.path(),
        "velodyne_vlp16",
        "bag_sqlite3",
        "bag_sqlite3.db3",
    );
    let bytes = std::fs::read(&db3).unwrap();
    let cut = dir.path().join("cut.db3");
    let mut errors = 0;
    for len in (0..bytes.len()).step_by(bytes.len() / 23) {
        std::fs::write(&cut, &bytes[..len]).unwrap();
        match read_all(&cut) {
            Err(e) => {
                assert!(e.to_string().contains("cut.db3"), "{len}: {e}");
                errors += 1;
            }
            Ok((n, _)) => assert!(n <= 1, "{len}"),
        }
    }
    assert!(errors > 0);
}

/// A corrupt chunk: its first record's length runs past the chunk, an error with the
/// offset; bytes flipped across the chunk give errors, skips or frames, never a panic.
#[test]
fn corrupt_mcap_chunks_are_errors_or_skips() {
    let dir = tempfile::tempdir().unwrap();
    let path = copy(dir.path(), "velodyne_vlp16", "bag_mcap", "bag_mcap.mcap");
    let good = std::fs::read(&path).unwrap();
    // Magic (8), Header record at 8 (9 + 26 bytes), then the chunk at 43: opcode, length,
    // start and end time, uncompressed size, CRC, compression "" (4), records length (8).
    assert_eq!(good[43], 0x06, "the chunk");
    let first_record = 43 + 1 + 8 + 8 + 8 + 8 + 4 + 4 + 8;
    let mut bad = good.clone();
    bad[first_record + 1..first_record + 9].copy_from_slice(&u64::MAX.to_le_bytes());
    std::fs::write(&path, &bad).unwrap();
    let e = read_all(&path).unwrap_err();
    println!("corrupt chunk: {e}");
    assert!(matches!(e, RecordingError::Mcap { .. }), "{e}");

    // Half the flips in the chunk's first 4 kB (schemas, channels, tf messages, the cloud's
    // header), half anywhere in it (mostly point data).
    let mut outcomes = [0usize; 3];
    let chunk_len = 364_215;
    for i in 0..300usize {
        let mut bad = good.clone();
        let span = if i % 2 == 0 { 4096 } else { chunk_len - 60 };
        let at = first_record + (i * 7919) % span;
        bad[at] ^= 0x5a;
        std::fs::write(&path, &bad).unwrap();
        match read_all(&path) {
            Err(_) => outcomes[0] += 1,
            Ok((_, s)) if !s.counts.is_empty() => outcomes[1] += 1,
            Ok(_) => outcomes[2] += 1,
        }
    }
    println!("300 flipped bytes: {outcomes:?} (errors, skips, frames)");
    assert!(outcomes[0] > 0);
}

/// Patches a real `.db3` copy: SQLite pages carry no checksums, so a byte changed inside a
/// message blob (same length) keeps the database valid.
fn patched_db3(dir: &Path, name: &str, patch: impl FnOnce(&mut Vec<u8>)) -> PathBuf {
    let path = copy(dir, "velodyne_vlp16", "bag_sqlite3", "bag_sqlite3.db3");
    let mut bytes = std::fs::read(&path).unwrap();
    patch(&mut bytes);
    let to = dir.join(name);
    std::fs::write(&to, bytes).unwrap();
    to
}

/// The cloud message's CDR body starts 4 bytes after its encapsulation header; its header
/// is stamp 1700000000.1 s and frame "velodyne".
fn cloud_body(bytes: &[u8]) -> usize {
    let mut pattern = vec![0, 1, 0, 0];
    pattern.extend(1_700_000_000u32.to_le_bytes());
    pattern.extend(100_000_000u32.to_le_bytes());
    pattern.extend(9u32.to_le_bytes());
    pattern.extend(b"velodyne\0");
    find(bytes, &pattern) + 4
}

#[test]
fn unknown_types_and_inconsistent_clouds_are_named() {
    let dir = tempfile::tempdir().unwrap();
    // The points topic's type renamed: no PointCloud2 topic left.
    // (Every occurrence: the topics table, the message definitions, the metadata.)
    let renamed = patched_db3(dir.path(), "renamed.db3", |b| {
        let name = b"sensor_msgs/msg/PointCloud2";
        let mut renamed = 0;
        while let Some(at) = b.windows(name.len()).position(|w| w == name) {
            b[at + name.len() - 1] = b'3';
            renamed += 1;
        }
        assert!(renamed > 0);
    });
    let e = read_all(&renamed).unwrap_err().to_string();
    assert!(e.contains("no sensor_msgs/msg/PointCloud2 topic"), "{e}");
    assert!(e.contains("/points (sensor_msgs/msg/PointCloud3)"), "{e}");
    let options = BagOptions {
        points_topic: Some("/points".into()),
        ..BagOptions::default()
    };
    let e = recording::open_with(&renamed, &options)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("topic /points has type \"sensor_msgs/msg/PointCloud3\""),
        "{e}"
    );

    // height 2 where the data holds one row: the cloud is skipped, named.
    let tall = patched_db3(dir.path(), "tall.db3", |b| {
        let body = cloud_body(b);
        b[body + 24..body + 28].copy_from_slice(&2u32.to_le_bytes());
    });
    let (frames, skips) = read_all(&tall).unwrap();
    assert_eq!(frames, 0);
    let [c] = skips.counts.as_slice() else {
        panic!("{skips}");
    };
    assert_eq!((c.reason, c.count), (SkipReason::CloudLayout, 1));
    assert!(
        c.first
            .starts_with("message 0 on /points: height 2 x row_step"),
        "{skips}"
    );
    println!("{skips}");

    // A NaN rotation in the odom <- base_link transform at the cloud's stamp.
    let nan = patched_db3(dir.path(), "nan.db3", |b| {
        let mut pattern = vec![0, 1, 0, 0, 1, 0, 0, 0];
        pattern.extend(1_700_000_000u32.to_le_bytes());
        pattern.extend(100_000_000u32.to_le_bytes());
        pattern.extend(5u32.to_le_bytes());
        pattern.extend(b"odom\0");
        // Body: count 4, stamp 8, "odom" 9 + 3 padding, "base_link" 14 + 2 padding, then
        // translation (24) and rotation x, y, z, w: w at body offset 88.
        let w = find(b, &pattern) + 4 + 88;
        b[w..w + 8].copy_from_slice(&f64::NAN.to_le_bytes());
    });
    let (frames, skips) = read_all(&nan).unwrap();
    assert_eq!(frames, 0);
    let [c] = skips.counts.as_slice() else {
        panic!("{skips}");
    };
    assert_eq!(c.reason, SkipReason::CloudNoTransform);
    assert!(c.first.contains("message 0 on /points"), "{skips}");
    assert!(
        c.first.contains("message 1 on /tf has a non-finite"),
        "{skips}"
    );
    println!("{skips}");
}
