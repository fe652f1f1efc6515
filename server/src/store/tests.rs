//! The store against the engine: logs cut at every byte, bit flips, snapshots and resets.

#![allow(clippy::unwrap_used)]

use std::path::Path;

use super::files::segment_name;
use super::record::{FrameRecord, SEGMENT_HEADER_BYTES};
use super::*;
use crate::map::{Scan, ScanUpdate, ScanWalker};

/// A small frame: a fan of rays from an origin that moves with `i`.
fn frame(i: u64) -> FrameRecord {
    let o = [0.05 + 0.13 * i as f32, 0.05, 0.05 + 0.02 * i as f32];
    let points = (0..12)
        .map(|k| {
            let a = k as f32 * 0.157;
            [
                o[0] + 3.0 * (3.0 * a).cos(),
                o[1] + 3.0 * (3.0 * a).sin(),
                o[2] + 0.2 * k as f32,
            ]
        })
        .collect();
    let points = points_rel(points, o, i);
    let scan = if i.is_multiple_of(2) {
        Scan::world(points, o)
    } else {
        Scan::sensor(points, o, [0.9238795, 0.0, 0.0, 0.38268343])
    };
    FrameRecord {
        sensor_id: "test".into(),
        sequence: i,
        key: (i % 2 == 1).then_some(super::FrameKey {
            session: [3; 16],
            sequence: i,
        }),
        scan: scan.with_max_range_m((i.is_multiple_of(3)).then_some(2.5)),
    }
}

/// A frame's update, as the service computes it.
fn compute(f: &FrameRecord, map: &OccupancyMap) -> ScanUpdate {
    ScanWalker::best()
        .compute(map.grid(), &f.scan, &mut || {})
        .unwrap()
}

/// Sensor frames get their points relative to the origin.
fn points_rel(points: Vec<[f32; 3]>, o: [f32; 3], i: u64) -> Vec<[f32; 3]> {
    if i.is_multiple_of(2) {
        points
    } else {
        points
            .into_iter()
            .map(|p| [p[0] - o[0], p[1] - o[1], p[2] - o[2]])
            .collect()
    }
}

fn config(dir: &Path, durability: Durability, every: Option<u64>) -> StoreConfig {
    StoreConfig {
        dir: dir.to_owned(),
        durability,
        snapshot_every_frames: every,
        snapshot_every: None,
    }
}

fn empty() -> Result<OccupancyMap, MapError> {
    OccupancyMap::new(0.1)
}

fn open(dir: &Path) -> Result<(Store, Recovered), StoreError> {
    Store::open(
        config(dir, Durability::Wal, None),
        SensorModel::default(),
        empty,
    )
}

/// The engine fed the frames, the way the service applies them.
fn engine(frames: impl IntoIterator<Item = u64>) -> OccupancyMap {
    let mut map = OccupancyMap::new(0.1).unwrap();
    for i in frames {
        let u = compute(&frame(i), &map);
        map.apply_update(&u).unwrap();
    }
    map
}

fn ot(map: &OccupancyMap) -> Vec<u8> {
    let mut b = Vec::new();
    map.write_ot(&mut b).unwrap();
    b
}

/// Applies and logs frames `range` through `store` as the service does.
fn ingest(store: &Store, map: &mut OccupancyMap, version: &mut u64, range: std::ops::Range<u64>) {
    for i in range {
        let f = frame(i);
        let u = compute(&f, map);
        map.apply_update(&u).unwrap();
        *version += 1;
        let t = store.append(f.encode(), *version).unwrap().unwrap();
        store.sync(t).unwrap();
    }
}

/// A data directory holding an empty snapshot and a log of `n` frames; the segment's path
/// and the byte offsets where each record ends.
fn logged(dir: &Path, n: u64) -> (PathBuf, Vec<u64>) {
    let (store, mut r) = open(dir).unwrap();
    let mut ends = vec![SEGMENT_HEADER_BYTES as u64];
    for i in 0..n {
        ingest(&store, &mut r.map, &mut r.version, i..i + 1);
        let seg = dir.join(segment_name(0));
        ends.push(fs::metadata(&seg).unwrap().len());
    }
    (dir.join(segment_name(0)), ends)
}

fn copy_dir(from: &Path, to: &Path) {
    for e in fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        fs::copy(e.path(), to.join(e.file_name())).unwrap();
    }
}

#[test]
fn every_prefix_of_a_log_recovers_its_longest_valid_prefix() {
    let src = tempfile::tempdir().unwrap();
    let n = 4;
    let (seg, ends) = logged(src.path(), n);
    let full = fs::read(&seg).unwrap();
    assert_eq!(full.len() as u64, ends[n as usize]);
    let maps: Vec<Vec<u8>> = (0..=n).map(|k| ot(&engine(0..k))).collect();
    for len in 0..=full.len() {
        let dir = tempfile::tempdir().unwrap();
        copy_dir(src.path(), dir.path());
        let cut = dir.path().join(segment_name(0));
        fs::write(&cut, &full[..len]).unwrap();
        let (_, r) = open(dir.path()).unwrap_or_else(|e| panic!("prefix {len}: {e}"));
        let k = ends.iter().rposition(|&e| e <= len as u64).unwrap_or(0) as u64;
        assert_eq!(r.version, k, "prefix of {len} bytes");
        assert_eq!(r.frames, k, "prefix of {len} bytes");
        assert!(
            ot(&r.map) == maps[k as usize],
            "prefix of {len} bytes: map differs"
        );
        // The torn tail is cut off (a torn header is written again).
        let expected = ends[k as usize].max(SEGMENT_HEADER_BYTES as u64);
        assert_eq!(fs::metadata(&cut).unwrap().len(), expected, "prefix {len}");
    }
}

#[test]
fn a_flipped_bit_is_cut_off_at_the_tail_and_refused_before_it() {
    let src = tempfile::tempdir().unwrap();
    let n = 3;
    let (seg, ends) = logged(src.path(), n);
    let full = fs::read(&seg).unwrap();
    let last_start = ends[n as usize - 1];
    let maps: Vec<Vec<u8>> = (0..=n).map(|k| ot(&engine(0..k))).collect();
    for bit in 0..full.len() * 8 {
        let dir = tempfile::tempdir().unwrap();
        copy_dir(src.path(), dir.path());
        let mut bytes = full.clone();
        bytes[bit / 8] ^= 1 << (bit % 8);
        fs::write(dir.path().join(segment_name(0)), &bytes).unwrap();
        let byte = (bit / 8) as u64;
        match open(dir.path()) {
            Ok((_, r)) => {
                assert!(
                    byte >= last_start,
                    "bit {bit} (byte {byte}) flipped before the last record, yet recovered"
                );
                assert_eq!(r.version, n - 1, "bit {bit}");
                assert!(ot(&r.map) == maps[n as usize - 1], "bit {bit}");
            }
            Err(e) => {
                assert!(
                    byte < last_start,
                    "bit {bit} (byte {byte}) in the last record: {e}"
                );
                let msg = e.to_string();
                assert!(msg.contains(&segment_name(0)), "bit {bit}: {msg}");
                if byte >= SEGMENT_HEADER_BYTES as u64 {
                    assert!(msg.contains("at byte"), "bit {bit}: {msg}");
                }
            }
        }
    }
}

#[test]
fn snapshots_resets_and_the_log_recover_the_engines_map() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path();
    let cfg = config(path, Durability::Wal, Some(3));
    let (store, mut r) = Store::open(cfg.clone(), SensorModel::default(), empty).unwrap();
    let mut v = r.version;
    // Frames 0..7 with periodic snapshots as the service takes them.
    for i in 0..7 {
        ingest(&store, &mut r.map, &mut v, i..i + 1);
        if store.snapshot_due(v) {
            store.rotate(v).unwrap();
            store.write_snapshot(&r.map, v, v).unwrap();
            store.snapshot_done();
        }
    }
    drop(store);
    let (store, r2) = Store::open(cfg.clone(), SensorModel::default(), empty).unwrap();
    assert_eq!((r2.version, r2.frames), (7, 7));
    assert!(ot(&r2.map) == ot(&engine(0..7)));
    assert!(r2.replayed < 7, "a snapshot was used");
    // Only the newest snapshot and the segments after it are left.
    let (snaps, segs) = list(path).unwrap();
    assert_eq!(snaps.len(), 1, "{snaps:?}");
    assert!(segs.iter().all(|(s, _)| *s >= snaps[0].0), "{segs:?}");

    // A reset (an empty map at version 8), then frames 20..23.
    let mut map = OccupancyMap::new(0.1).unwrap();
    let tmp = store.prepare_snapshot(&map).unwrap();
    store.install_snapshot(tmp, 8, 0).unwrap();
    let mut v = 8;
    for i in 20..23 {
        let f = frame(i);
        let u = compute(&f, &map);
        map.apply_update(&u).unwrap();
        v += 1;
        let t = store.append(f.encode(), v).unwrap().unwrap();
        store.sync(t).unwrap();
    }
    drop(store);
    let (_, r3) = Store::open(cfg, SensorModel::default(), empty).unwrap();
    assert_eq!((r3.version, r3.frames), (11, 3));
    assert!(ot(&r3.map) == ot(&engine(20..23)));

    // `snapshot` mode folds the log into a snapshot and keeps no segments.
    let (_, r4) = Store::open(
        config(path, Durability::Snapshot, None),
        SensorModel::default(),
        empty,
    )
    .unwrap();
    assert_eq!((r4.version, r4.frames), (11, 3));
    assert!(list(path).unwrap().1.is_empty());
    assert!(ot(&r4.map) == ot(&engine(20..23)));
}

#[test]
fn a_rotation_before_its_snapshot_is_written_still_recovers() {
    // A crash between rotating the log and renaming the snapshot: the old snapshot and
    // both segments remain.
    let dir = tempfile::tempdir().unwrap();
    let (store, mut r) = open(dir.path()).unwrap();
    let mut v = 0;
    ingest(&store, &mut r.map, &mut v, 0..3);
    store.rotate(v).unwrap();
    ingest(&store, &mut r.map, &mut v, 3..5);
    drop(store);
    let (_, r) = open(dir.path()).unwrap();
    assert_eq!((r.version, r.frames, r.replayed), (5, 5, 5));
    assert!(ot(&r.map) == ot(&engine(0..5)));
}

#[test]
fn garbage_after_the_last_record_is_cut_off() {
    let dir = tempfile::tempdir().unwrap();
    let (seg, ends) = logged(dir.path(), 2);
    let mut f = OpenOptions::new().append(true).open(&seg).unwrap();
    f.write_all(&[0xAB; 37]).unwrap();
    drop(f);
    let (store, mut r) = open(dir.path()).unwrap();
    assert_eq!(r.version, 2);
    assert_eq!(fs::metadata(&seg).unwrap().len(), ends[2]);
    // Appending goes on after the cut.
    let mut v = r.version;
    ingest(&store, &mut r.map, &mut v, 2..3);
    drop(store);
    let (_, r) = open(dir.path()).unwrap();
    assert_eq!(r.version, 3);
    assert!(ot(&r.map) == ot(&engine(0..3)));
}

/// Snapshots are native map files stamped with their version and frames (prepared ones
/// too); a map grown past OctoMap's 16 levels is kept; an `.ot` snapshot of an older build
/// still recovers.
#[test]
fn snapshots_are_native_files_and_older_ot_snapshots_still_recover() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path();
    let (store, mut r) = open(path).unwrap();
    let mut v = 0;
    ingest(&store, &mut r.map, &mut v, 0..4);
    // Points 5 km out grow the map to 17 levels, which .ot cannot hold.
    let far = Scan::world(
        vec![[5000.0, 20.0, 3.0], [5001.0, -4.0, 1.0]],
        [4990.0, 0.0, 1.0],
    );
    r.map
        .insert_scan(&far, crate::map::InsertMode::fastest())
        .unwrap();
    assert!(r.map.depth() > 16);
    let tmp = store.prepare_snapshot(&r.map).unwrap();
    store.install_snapshot(tmp, 9, 4).unwrap();
    let (snaps, _) = list(path).unwrap();
    assert_eq!(snaps.len(), 1);
    let name = snaps[0].2.file_name().unwrap().to_str().unwrap().to_owned();
    assert_eq!(name, format!("snapshot-{:020}-{:020}.cmap", 9, 4));
    let bytes = std::fs::read(&snaps[0].2).unwrap();
    let (read, meta) = OccupancyMap::read_native(&bytes[..]).unwrap();
    assert_eq!((meta.map_version, meta.frames), (9, 4));
    assert_eq!(read.count_differing_voxels(&r.map), Some(0));
    drop(store);
    let (_, back) = open(path).unwrap();
    assert_eq!((back.version, back.frames), (9, 4));
    assert_eq!(back.map.count_differing_voxels(&r.map), Some(0));

    // An older build's directory: an .ot snapshot and a log after it.
    let old = tempfile::tempdir().unwrap();
    let map = engine(0..3);
    let mut ot_bytes = Vec::new();
    map.write_ot(&mut ot_bytes).unwrap();
    let snapshot = old.path().join(format!("snapshot-{:020}-{:020}.ot", 3, 3));
    std::fs::write(snapshot, ot_bytes).unwrap();
    let (store, mut r) = open(old.path()).unwrap();
    assert_eq!((r.version, r.frames, r.replayed), (3, 3, 0));
    let mut v = 3;
    ingest(&store, &mut r.map, &mut v, 3..5);
    drop(store);
    let (_, r) = open(old.path()).unwrap();
    assert_eq!((r.version, r.frames), (5, 5));
    assert!(ot(&r.map) == ot(&engine(0..5)));
}
