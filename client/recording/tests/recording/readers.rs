//! Recording readers: real recordings, synthetic PCD/KITTI folders, corruption, round trips.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::fs;
use std::path::{Path, PathBuf};

use canopy_recording as recording;
use canopy_recording::{
    graph::GraphReader, kitti, pcd, write_graph, Frame, KittiReader, PcdFolderReader, Pose,
    RecordingError, RecordingKind,
};
use proptest::prelude::*;

fn data(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../../shared/data")
        .join(name)
}

fn collect(path: &Path) -> Vec<Frame> {
    recording::open(path)
        .unwrap_or_else(|e| panic!("open {}: {e}", path.display()))
        .collect::<Result<Vec<_>, _>>()
        .unwrap_or_else(|e| panic!("read {}: {e}", path.display()))
}

// ---------------------------------------------------------------------------------------
// Real recordings
// ---------------------------------------------------------------------------------------

#[test]
fn real_graphs_have_the_documented_point_counts() {
    for (name, scans, points) in [
        ("velodyne_vlp16", 1usize, 22_591usize),
        ("octomap_scan", 1, 88_206),
        ("ouster_os1_128", 3, 322_536),
    ] {
        let path = data(name).join("scans.graph");
        let rec = recording::open(&path).unwrap();
        assert_eq!(rec.kind(), RecordingKind::Graph);
        assert_eq!(rec.len_hint(), Some(scans), "{name}");
        let frames = collect(&path);
        assert_eq!(frames.len(), scans, "{name}");
        let total: usize = frames.iter().map(|f| f.points_sensor.len()).sum();
        assert_eq!(total, points, "{name}");
        for (i, f) in frames.iter().enumerate() {
            assert_eq!(f.seq, i as u64, "{name}");
            assert_eq!(f.pose.rotation_wxyz, [1.0, 0.0, 0.0, 0.0], "{name}");
        }
    }
}

#[test]
fn real_graph_and_kitti_layouts_describe_the_same_rays() {
    for name in ["velodyne_vlp16", "octomap_scan", "ouster_os1_128"] {
        let dir = data(name);
        let kitti = recording::open(&dir).unwrap();
        assert_eq!(kitti.kind(), RecordingKind::Kitti, "{name}");
        let kitti_len = kitti.len_hint();
        let kitti: Vec<Frame> = kitti.collect::<Result<_, _>>().unwrap();
        let graph = collect(&dir.join("scans.graph"));
        assert_eq!(kitti_len, Some(graph.len()), "{name}");
        assert_eq!(kitti.len(), graph.len(), "{name}");
        let mut worst = 0f32;
        for (k, g) in kitti.iter().zip(&graph) {
            assert_eq!(k.seq, g.seq, "{name}");
            assert_eq!(k.points_sensor.len(), g.points_sensor.len(), "{name}");
            for (a, b) in k.origin_world().iter().zip(g.origin_world()) {
                assert!((a - b).abs() < 1e-6, "{name}: origin {a} vs {b}");
            }
            // The graph's points are world-aligned with an identity rotation: world = p + t.
            let t = g.origin_world();
            let gw = g.points_world();
            for (p, w) in g.points_sensor.iter().zip(&gw) {
                assert_eq!(*w, [p[0] + t[0], p[1] + t[1], p[2] + t[2]]);
            }
            for (a, b) in k.points_world().iter().zip(&gw) {
                for c in 0..3 {
                    worst = worst.max((a[c] - b[c]).abs());
                }
            }
        }
        eprintln!("{name}: max |kitti - graph| world = {worst:e} m");
        assert!(worst < 1e-3, "{name}: worst difference {worst} m");
    }
}

#[test]
fn spherical_scan_graph_has_a_translated_pose() {
    let path = data("octomap_scan").join("spherical_scan.graph");
    let frames = collect(&path);
    assert_eq!(frames.len(), 1);
    let f = &frames[0];
    assert_eq!(f.pose.translation_m, [1.0, 0.0, -0.5]);
    assert_eq!(f.pose.rotation_wxyz, [1.0, 0.0, 0.0, 0.0]);
    assert_eq!(f.points_sensor.len(), 10_201);
    // The file holds exactly this node and an empty edge list.
    let len = fs::metadata(&path).unwrap().len();
    assert_eq!(len, 4 + 4 + 10_201 * 28 + 64 + 4 + 4);
    let world = f.points_world();
    assert_eq!(
        world[0],
        [
            f.points_sensor[0][0] + 1.0,
            f.points_sensor[0][1],
            f.points_sensor[0][2] - 0.5
        ]
    );
    assert_eq!(f.pose.octomap_scan_origin(), [1.0, 0.0, -0.5]);
}

// ---------------------------------------------------------------------------------------
// Synthetic folders
// ---------------------------------------------------------------------------------------

const IDENTITY_LINE: &str = "1 0 0 0 0 1 0 0 0 0 1 0";
/// Rotation by 90° about z, translation (10, 20, 30).
const ROT_Z_LINE: &str = "0 -1 0 10 1 0 0 20 0 0 1 30";

fn pcd_header(fields: &str, size: &str, ty: &str, count: &str, n: usize, data: &str) -> String {
    format!(
        "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS {fields}\nSIZE {size}\n\
         TYPE {ty}\nCOUNT {count}\nWIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\n\
         DATA {data}\n"
    )
}

/// Points used in the synthetic PCD files.
const PTS: [[f32; 3]; 3] = [[1.0, 2.0, 3.0], [-0.5, 0.25, 7.125], [100.0, -3.75, 0.0]];

/// Fields x(F4) y(F4) z(F8) intensity(F4) ring(U2), record 22 bytes.
fn binary_fields() -> (&'static str, &'static str, &'static str, &'static str) {
    (
        "x y z intensity ring",
        "4 4 8 4 2",
        "F F F F U",
        "1 1 1 1 1",
    )
}

fn record(p: [f32; 3], i: usize) -> Vec<u8> {
    let mut r = Vec::new();
    r.extend_from_slice(&p[0].to_le_bytes());
    r.extend_from_slice(&p[1].to_le_bytes());
    r.extend_from_slice(&f64::from(p[2]).to_le_bytes());
    r.extend_from_slice(&(i as f32 * 10.0).to_le_bytes());
    r.extend_from_slice(&(i as u16).to_le_bytes());
    r
}

fn binary_pcd(points: &[[f32; 3]]) -> Vec<u8> {
    let (f, s, t, c) = binary_fields();
    let mut bytes = pcd_header(f, s, t, c, points.len(), "binary").into_bytes();
    for (i, p) in points.iter().enumerate() {
        bytes.extend(record(*p, i));
    }
    bytes
}

/// Field-by-field layout of `binary_fields()`.
fn soa(points: &[[f32; 3]]) -> Vec<u8> {
    let recs: Vec<Vec<u8>> = points
        .iter()
        .enumerate()
        .map(|(i, p)| record(*p, i))
        .collect();
    let mut out = Vec::new();
    for (start, len) in [(0, 4), (4, 4), (8, 8), (16, 4), (20, 2)] {
        for r in &recs {
            out.extend_from_slice(&r[start..start + len]);
        }
    }
    out
}

/// An LZF stream of literal runs only.
fn lzf_literals(raw: &[u8]) -> Vec<u8> {
    let mut out = Vec::new();
    for chunk in raw.chunks(32) {
        out.push((chunk.len() - 1) as u8);
        out.extend_from_slice(chunk);
    }
    out
}

fn compressed_pcd(header: String, raw_len: usize, lzf: &[u8]) -> Vec<u8> {
    let mut bytes = header.into_bytes();
    bytes.extend_from_slice(&(lzf.len() as u32).to_le_bytes());
    bytes.extend_from_slice(&(raw_len as u32).to_le_bytes());
    bytes.extend_from_slice(lzf);
    bytes
}

fn ascii_pcd(points: &[[f32; 3]]) -> Vec<u8> {
    let mut text = pcd_header(
        "x y z rgb",
        "4 4 4 4",
        "F F F U",
        "1 1 1 1",
        points.len(),
        "ascii",
    );
    for p in points {
        text.push_str(&format!("{} {} {} 4278190080\n", p[0], p[1], p[2]));
    }
    text.into_bytes()
}

#[test]
fn pcd_folder_ascii_binary_and_compressed() {
    let dir = tempfile::tempdir().unwrap();
    let (f, s, t, c) = binary_fields();
    let raw = soa(&PTS);
    fs::write(dir.path().join("a_ascii.pcd"), ascii_pcd(&PTS)).unwrap();
    fs::write(dir.path().join("b_binary.pcd"), binary_pcd(&PTS)).unwrap();
    fs::write(
        dir.path().join("c_compressed.pcd"),
        compressed_pcd(
            pcd_header(f, s, t, c, PTS.len(), "binary_compressed"),
            raw.len(),
            &lzf_literals(&raw),
        ),
    )
    .unwrap();
    // Four copies of (1, 2, 3) with x, y, z F4: each 16-byte block is one value repeated,
    // encoded with literals and long/short back-references.
    let backref: Vec<u8> = [
        vec![3, 0x00, 0x00, 0x80, 0x3f, 0xe0, 3, 3], // x: literal 1.0, copy 12 from 4 back
        vec![3, 0x00, 0x00, 0x00, 0x40, 0x40, 3, 0xc0, 7], // y: literal 2.0, copy 4 (4 back), copy 8 (8 back)
        vec![3, 0x00, 0x00, 0x40, 0x40, 0xe0, 3, 3],       // z: literal 3.0, copy 12 from 4 back
    ]
    .concat();
    fs::write(
        dir.path().join("d_backref.pcd"),
        compressed_pcd(
            pcd_header("x y z", "4 4 4", "F F F", "1 1 1", 4, "binary_compressed"),
            48,
            &backref,
        ),
    )
    .unwrap();
    fs::write(dir.path().join("notes.txt"), "not a scan").unwrap();
    fs::write(
        dir.path().join("poses.txt"),
        format!("{IDENTITY_LINE}\n{ROT_Z_LINE}\n{IDENTITY_LINE}\n{ROT_Z_LINE}\n"),
    )
    .unwrap();

    let rec = recording::open(dir.path()).unwrap();
    assert_eq!(rec.kind(), RecordingKind::PcdFolder);
    assert_eq!(rec.len_hint(), Some(4));
    let frames: Vec<Frame> = rec.collect::<Result<_, _>>().unwrap();
    assert_eq!(frames.len(), 4);
    for f in &frames[..3] {
        assert_eq!(f.points_sensor, PTS.to_vec(), "frame {}", f.seq);
    }
    assert_eq!(frames[3].points_sensor, vec![[1.0, 2.0, 3.0]; 4]);
    assert_eq!(
        frames.iter().map(|f| f.seq).collect::<Vec<_>>(),
        vec![0, 1, 2, 3]
    );
    // Frame 1 is rotated 90° about z: (x, y, z) -> (10 - y, 20 + x, 30 + z).
    for (p, w) in frames[1].points_sensor.iter().zip(frames[1].points_world()) {
        let expected = [10.0 - p[1], 20.0 + p[0], 30.0 + p[2]];
        for k in 0..3 {
            assert!((w[k] - expected[k]).abs() < 1e-4, "{w:?} vs {expected:?}");
        }
    }
    assert_eq!(frames[0].points_world(), PTS.to_vec());

    let reader = PcdFolderReader::open(dir.path()).unwrap();
    assert_eq!(reader.len(), 4);
    assert_eq!(reader.frame(3).unwrap().unwrap().points_sensor.len(), 4);
    assert!(reader.frame(4).is_none());
}

#[test]
fn kitti_folder_sorted_by_name_with_poses() {
    let dir = tempfile::tempdir().unwrap();
    let velodyne = dir.path().join("velodyne");
    fs::create_dir(&velodyne).unwrap();
    for (name, x) in [
        ("000002.bin", 2.0f32),
        ("000000.bin", 0.0),
        ("000001.bin", 1.0),
    ] {
        let mut bytes = Vec::new();
        for v in [x, 0.5, -0.25, 0.9, x, 1.5, 2.5, 0.1] {
            bytes.extend_from_slice(&v.to_le_bytes());
        }
        fs::write(velodyne.join(name), bytes).unwrap();
    }
    fs::write(
        dir.path().join("poses.txt"),
        format!("{IDENTITY_LINE}\n{ROT_Z_LINE}\n{IDENTITY_LINE}\n{IDENTITY_LINE}\n"),
    )
    .unwrap();
    let reader = KittiReader::open(dir.path()).unwrap();
    assert_eq!(reader.len_hint(), Some(3));
    assert_eq!(reader.poses().len(), 3);
    let frames: Vec<Frame> = reader.collect::<Result<_, _>>().unwrap();
    for (i, f) in frames.iter().enumerate() {
        assert_eq!(f.seq, i as u64);
        assert_eq!(
            f.points_sensor,
            vec![[i as f32, 0.5, -0.25], [i as f32, 1.5, 2.5]]
        );
    }
    assert_eq!(frames[1].origin_world(), [10.0, 20.0, 30.0]);
    let w = frames[1].points_world()[0];
    assert!((w[0] - 9.5).abs() < 1e-5 && (w[1] - 21.0).abs() < 1e-5 && (w[2] - 29.75).abs() < 1e-5);
}

#[test]
fn open_rejects_what_it_does_not_recognise() {
    let dir = tempfile::tempdir().unwrap();
    let err = recording::open(dir.path()).unwrap_err();
    assert!(matches!(err, RecordingError::NotARecording { .. }), "{err}");
    fs::write(dir.path().join("x.pcd"), ascii_pcd(&PTS)).unwrap();
    let err = recording::open(dir.path()).unwrap_err();
    assert!(err.to_string().contains("no poses.txt"), "{err}");
    let txt = dir.path().join("poses.csv");
    fs::write(&txt, "").unwrap();
    let err = recording::open(&txt).unwrap_err();
    assert!(err.to_string().contains(".graph"), "{err}");
    let err = recording::open(&dir.path().join("missing.graph")).unwrap_err();
    assert!(matches!(err, RecordingError::Io { .. }) && err.to_string().contains("missing.graph"));
    fs::create_dir(dir.path().join("velodyne")).unwrap();
    let err = recording::open(dir.path()).unwrap_err();
    assert!(
        err.to_string().contains("velodyne/ but no poses.txt"),
        "{err}"
    );
}

// ---------------------------------------------------------------------------------------
// Corruption
// ---------------------------------------------------------------------------------------

fn small_frames() -> Vec<Frame> {
    vec![
        Frame {
            seq: 0,
            pose: Pose {
                translation_m: [1.0, 2.0, 3.0],
                rotation_wxyz: [1.0, 0.0, 0.0, 0.0],
            },
            points_sensor: vec![[0.5, 0.25, -1.0], [3.0, 4.0, 5.0], [-7.0, 0.0, 1e-3]],
        },
        Frame {
            seq: 1,
            pose: Pose {
                translation_m: [-1.0, 0.0, 0.5],
                rotation_wxyz: [0.5, 0.5, 0.5, 0.5],
            },
            points_sensor: vec![[9.0, 8.0, 7.0]],
        },
    ]
}

fn graph_bytes(frames: &[Frame]) -> Vec<u8> {
    let mut bytes = Vec::new();
    write_graph(&mut bytes, frames).unwrap();
    bytes
}

/// Reads everything, returning the first error.
fn first_error<I: Iterator<Item = Result<Frame, RecordingError>>>(
    reader: Result<I, RecordingError>,
) -> Option<RecordingError> {
    match reader {
        Err(e) => Some(e),
        Ok(it) => it.filter_map(Result::err).next(),
    }
}

#[test]
fn truncated_graph_at_every_cut_is_an_error_naming_the_offset() {
    let bytes = graph_bytes(&small_frames());
    let nodes_end = bytes.len() - 4; // the edge count is not needed
    for cut in 0..bytes.len() {
        let prefix = &bytes[..cut];
        let err = first_error(GraphReader::new(prefix));
        if cut < nodes_end {
            let err = err.unwrap_or_else(|| panic!("cut {cut}: no error"));
            match &err {
                RecordingError::Truncated { offset, .. } => assert_eq!(*offset, cut as u64),
                other => panic!("cut {cut}: {other}"),
            }
            let msg = err.to_string();
            assert!(msg.contains(&format!("byte offset {cut}")), "{msg}");
            assert!(msg.contains("<stream>"), "{msg}");
        } else {
            assert!(err.is_none(), "cut {cut}: {err:?}");
        }
        // With the length known, counts are checked up front: still an error, never a panic.
        let sized = first_error(GraphReader::with_source(
            prefix,
            "cut.graph",
            Some(cut as u64),
        ));
        assert_eq!(sized.is_some(), cut < nodes_end, "cut {cut}: {sized:?}");
        if let Some(e) = sized {
            assert!(e.to_string().contains("cut.graph"), "{e}");
        }
    }
}

#[test]
fn truncated_graph_file_reports_file_offsets() {
    let dir = tempfile::tempdir().unwrap();
    let frames = &small_frames()[..1];
    let bytes = graph_bytes(frames);
    assert_eq!(bytes.len(), 4 + (4 + 3 * 28 + 64 + 4) + 4);
    let path = dir.path().join("cut.graph");
    // The file's length is known, so the point count is checked against what remains.
    fs::write(&path, &bytes[..100]).unwrap();
    let err = first_error(recording::open(&path)).unwrap();
    let msg = err.to_string();
    assert!(
        matches!(
            err,
            RecordingError::BadCount {
                offset: 4,
                count: 3,
                ..
            }
        ),
        "{msg}"
    );
    assert!(
        msg.contains("cut.graph") && msg.contains("byte offset 4"),
        "{msg}"
    );
    assert!(msg.contains("point count of node 0"), "{msg}");
    // Only the (unread) edge count missing: fine.
    fs::write(&path, &bytes[..bytes.len() - 4]).unwrap();
    assert_eq!(collect(&path), frames.to_vec());
    // Node count larger than the file can hold.
    fs::write(&path, &bytes[..10]).unwrap();
    let err = first_error(recording::open(&path)).unwrap();
    assert!(
        matches!(err, RecordingError::BadCount { offset: 0, .. }),
        "{err}"
    );
    assert!(err.to_string().contains("node count"), "{err}");
}

#[test]
fn bad_tuple_sizes_are_reported_with_offsets() {
    let good = graph_bytes(&small_frames());
    // node 0: count at 4, points at 8.., translation tuple at 8 + 3*28 = 92, rotation at 120.
    for (at, needle) in [
        (8usize, "node 0 point 0 tuple size"),
        (8 + 28 * 2, "node 0 point 2 tuple size"),
        (92, "node 0 pose translation tuple size"),
        (120, "node 0 pose rotation tuple size"),
    ] {
        let mut bytes = good.clone();
        bytes[at..at + 4].copy_from_slice(&7i32.to_le_bytes());
        let err = first_error(GraphReader::new(bytes.as_slice())).unwrap();
        match &err {
            RecordingError::BadTupleSize { offset, found, .. } => {
                assert_eq!((*offset, *found), (at as u64, 7));
            }
            other => panic!("{other}"),
        }
        let msg = err.to_string();
        assert!(
            msg.contains(needle) && msg.contains(&format!("byte offset {at}")),
            "{msg}"
        );
    }
}

#[test]
fn corrupt_counts_do_not_allocate() {
    let mut bytes = graph_bytes(&small_frames());
    bytes[4..8].copy_from_slice(&u32::MAX.to_le_bytes());
    let len = bytes.len() as u64;
    let err = first_error(GraphReader::with_source(
        bytes.as_slice(),
        "g.graph",
        Some(len),
    ))
    .unwrap();
    assert!(
        matches!(
            err,
            RecordingError::BadCount {
                offset: 4,
                count: 4_294_967_295,
                ..
            }
        ),
        "{err}"
    );
    // Without the length the reader runs on into the pose (reserving at most 64 Ki points)
    // and fails there: the rotation's tuple size 4 read as point 4's.
    let err = first_error(GraphReader::new(bytes.as_slice())).unwrap();
    assert!(
        matches!(
            err,
            RecordingError::BadTupleSize {
                offset: 120,
                found: 4,
                ..
            }
        ),
        "{err}"
    );
    // A stream that really ends is a truncation.
    let err = first_error(GraphReader::new(&bytes[..8])).unwrap();
    assert!(
        matches!(err, RecordingError::Truncated { offset: 8, .. }),
        "{err}"
    );
}

fn kitti_dir(bins: &[(&str, usize)], poses: &str) -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    let velodyne = dir.path().join("velodyne");
    fs::create_dir(&velodyne).unwrap();
    for (name, len) in bins {
        fs::write(velodyne.join(name), vec![0u8; *len]).unwrap();
    }
    fs::write(dir.path().join("poses.txt"), poses).unwrap();
    dir
}

#[test]
fn kitti_bin_length_not_a_multiple_of_16() {
    let dir = kitti_dir(
        &[("000000.bin", 32), ("000001.bin", 17)],
        &format!("{IDENTITY_LINE}\n{IDENTITY_LINE}\n"),
    );
    let mut rec = recording::open(dir.path()).unwrap();
    assert_eq!(rec.next().unwrap().unwrap().points_sensor.len(), 2);
    let err = rec.next().unwrap().unwrap_err();
    let msg = err.to_string();
    assert!(msg.contains("000001.bin") && msg.contains("17"), "{msg}");
    assert!(matches!(err, RecordingError::BadScanLength { len: 17, .. }));
    assert!(rec.next().is_none());
    let err = kitti::read_scan_file(&dir.path().join("velodyne/000001.bin")).unwrap_err();
    assert!(matches!(err, RecordingError::BadScanLength { len: 17, .. }));
}

#[test]
fn kitti_poses_errors() {
    let dir = kitti_dir(
        &[("000000.bin", 16), ("000001.bin", 16)],
        &format!("{IDENTITY_LINE}\n1 0 0 0 0 1 0 0 0 0 1 0.5x\n"),
    );
    let err = KittiReader::open(dir.path()).unwrap_err();
    let msg = err.to_string();
    assert!(
        msg.contains("poses.txt") && msg.contains("line 2") && msg.contains("field 12"),
        "{msg}"
    );
    assert!(msg.contains("0.5x"), "{msg}");

    let dir = kitti_dir(
        &[("000000.bin", 16), ("000001.bin", 16)],
        &format!("{IDENTITY_LINE}\n"),
    );
    let err = recording::open(dir.path()).unwrap_err();
    let msg = err.to_string();
    assert!(
        matches!(
            err,
            RecordingError::MissingPose {
                index: 1,
                poses: 1,
                ..
            }
        ),
        "{msg}"
    );
    assert!(
        msg.contains("000001.bin") && msg.contains("poses.txt"),
        "{msg}"
    );

    let dir = kitti_dir(&[("000000.bin", 16)], "1 0 0 0 0 1 0 0 0 0 1\n");
    let err = KittiReader::open(dir.path()).unwrap_err();
    assert!(
        err.to_string().contains("line 1") && err.to_string().contains("found 11"),
        "{err}"
    );
}

#[test]
fn pcd_corruption() {
    // Missing field.
    let text = pcd_header("x y intensity", "4 4 4", "F F F", "1 1 1", 1, "ascii") + "1 2 3\n";
    let err = pcd::read_pcd(text.as_bytes()).unwrap_err();
    let msg = err.to_string();
    assert!(
        matches!(err, RecordingError::PcdUnsupported { line: 3, .. }),
        "{msg}"
    );
    assert!(msg.contains("field z") && msg.contains("line 3"), "{msg}");

    // Bad DATA.
    let text = pcd_header("x y z", "4 4 4", "F F F", "1 1 1", 1, "binary_lzma");
    let err = pcd::read_pcd(text.as_bytes()).unwrap_err();
    assert!(
        matches!(err, RecordingError::PcdHeader { line: 11, .. }),
        "{err}"
    );

    // Truncated binary, at every cut inside the data.
    let bytes = binary_pcd(&PTS);
    let header_len = bytes.len() - 3 * 22;
    for cut in header_len..bytes.len() {
        let err = pcd::read_pcd(&bytes[..cut]).unwrap_err();
        assert!(
            matches!(err, RecordingError::Truncated { offset, .. } if offset == cut as u64),
            "{err}"
        );
        assert!(
            err.to_string().contains(&format!("byte offset {cut}")),
            "{err}"
        );
    }
    // Every cut inside the header is an error too.
    for cut in 0..header_len {
        assert!(pcd::read_pcd(&bytes[..cut]).is_err(), "cut {cut}");
    }

    // Compressed: sizes disagree with the header; truncated stream; corrupt LZF.
    let (f, s, t, c) = binary_fields();
    let header = pcd_header(f, s, t, c, PTS.len(), "binary_compressed");
    let raw = soa(&PTS);
    let lzf = lzf_literals(&raw);
    let good = compressed_pcd(header.clone(), raw.len(), &lzf);
    assert_eq!(pcd::read_pcd(good.as_slice()).unwrap(), PTS.to_vec());
    let err =
        pcd::read_pcd(compressed_pcd(header.clone(), raw.len() + 1, &lzf).as_slice()).unwrap_err();
    let at = header.len() + 4;
    assert!(
        matches!(err, RecordingError::BadCount { offset, .. } if offset == at as u64),
        "{err}"
    );
    let err = pcd::read_pcd(&good[..good.len() - 1]).unwrap_err();
    assert!(matches!(err, RecordingError::Truncated { .. }), "{err}");
    let mut bad = good.clone();
    bad[header.len() + 8] = 0xe0; // first control byte: a back-reference into nothing
    let err = pcd::read_pcd(bad.as_slice()).unwrap_err();
    let msg = err.to_string();
    assert!(matches!(err, RecordingError::Lzf { .. }), "{msg}");
    assert!(
        msg.contains(&format!("byte offset {}", header.len() + 8)),
        "{msg}"
    );

    // Ascii: too few points, bad number.
    let text = String::from_utf8(ascii_pcd(&PTS)).unwrap();
    let short = text.rsplit_once("100").unwrap().0;
    let err = pcd::read_pcd(short.as_bytes()).unwrap_err();
    assert!(err.to_string().contains("point 2 of 3"), "{err}");
    let err = pcd::read_pcd(text.replace("7.125", "7..125").as_bytes()).unwrap_err();
    assert!(
        matches!(err, RecordingError::PcdAsciiData { line: 13, .. }),
        "{err}"
    );
}

#[test]
fn pcd_file_errors_name_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let bytes = binary_pcd(&PTS);
    fs::write(dir.path().join("000.pcd"), &bytes[..bytes.len() - 5]).unwrap();
    fs::write(dir.path().join("poses.txt"), format!("{IDENTITY_LINE}\n")).unwrap();
    let err = first_error(recording::open(dir.path())).unwrap();
    let msg = err.to_string();
    assert!(
        msg.contains("000.pcd") && msg.contains(&format!("byte offset {}", bytes.len() - 5)),
        "{msg}"
    );
}

// ---------------------------------------------------------------------------------------
// Property tests
// ---------------------------------------------------------------------------------------

fn coord() -> impl Strategy<Value = f32> {
    use proptest::num::f32 as f;
    f::POSITIVE | f::NEGATIVE | f::NORMAL | f::SUBNORMAL | f::ZERO | f::INFINITE
}

fn frame() -> impl Strategy<Value = Frame> {
    (
        any::<u32>(),
        [coord(), coord(), coord()],
        [-1.0f32..1.0, -1.0f32..1.0, -1.0f32..1.0, -1.0f32..1.0],
        proptest::collection::vec([coord(), coord(), coord()], 0..40),
    )
        .prop_map(|(seq, t, q, points_sensor)| Frame {
            seq: u64::from(seq),
            pose: Pose {
                translation_m: t,
                rotation_wxyz: q,
            },
            points_sensor,
        })
}

proptest! {
    #![proptest_config(ProptestConfig {
        failure_persistence: Some(Box::new(
            proptest::test_runner::FileFailurePersistence::WithSource("proptest-regressions"),
        )),
        ..ProptestConfig::default()
    })]

    #[test]
    fn graph_round_trips(frames in proptest::collection::vec(frame(), 0..6)) {
        let bytes = graph_bytes(&frames);
        let reader = GraphReader::new(bytes.as_slice()).unwrap();
        prop_assert_eq!(reader.len_hint(), Some(frames.len()));
        let back: Vec<Frame> = reader.collect::<Result<_, _>>().unwrap();
        prop_assert_eq!(back, frames.clone());
        let sized = GraphReader::with_source(bytes.as_slice(), "g", Some(bytes.len() as u64)).unwrap();
        prop_assert_eq!(sized.collect::<Result<Vec<_>, _>>().unwrap(), frames);
    }

    #[test]
    fn arbitrary_bytes_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..400)) {
        let _ = first_error(GraphReader::new(bytes.as_slice()));
        let _ = first_error(GraphReader::with_source(bytes.as_slice(), "g", Some(bytes.len() as u64)));
        let _ = pcd::read_pcd(bytes.as_slice());
        let _ = kitti::read_scan(bytes.as_slice(), Path::new("s.bin"));
        let _ = recording::read_poses(bytes.as_slice(), Path::new("poses.txt"));
        for kind in ["ascii", "binary", "binary_compressed"] {
            let mut input = pcd_header("x y z", "4 4 8", "F F F", "1 1 1", 5, kind).into_bytes();
            input.extend_from_slice(&bytes);
            let _ = pcd::read_pcd(input.as_slice());
        }
        let _ = recording::lzf::decompress(&bytes, 1000);
    }

    #[test]
    fn graph_with_corrupted_byte_never_panics(at in 0usize..300, value in any::<u8>()) {
        let mut bytes = graph_bytes(&small_frames());
        let at = at % bytes.len();
        bytes[at] = value;
        let _ = first_error(GraphReader::new(bytes.as_slice()));
        let _ = first_error(GraphReader::with_source(bytes.as_slice(), "g", Some(bytes.len() as u64)));
    }
}
