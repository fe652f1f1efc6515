//! The bag reader on the real bags (against their KITTI folders) and on small bags written
//! here with the same crates (every skip and error path).

#![allow(clippy::unwrap_used, clippy::cast_possible_truncation)]

use std::path::{Path, PathBuf};

use super::*;
use crate::kitti::read_scan_file;
use crate::read_poses;

fn data(rec: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../../shared/data")
        .join(rec)
}

/// Every real bag gives its KITTI folder's points exactly and its poses up to f32 rounding.
#[test]
fn real_bags_match_their_kitti_folders() {
    for rec in ["velodyne_vlp16", "ouster_os1_128"] {
        let dir = data(rec);
        let poses = read_poses(std::fs::File::open(dir.join("poses.txt")).unwrap(), &dir).unwrap();
        let scans = crate::folder::list_files(&dir.join("velodyne"), "bin").unwrap();
        assert_eq!(scans.len(), poses.len());
        for storage in ["bag_mcap", "bag_sqlite3"] {
            let bag = dir.join("ros2").join(storage);
            let reader = BagReader::open(&bag, &BagOptions::default()).unwrap();
            assert_eq!(reader.points_topic(), "/points");
            assert_eq!(reader.fixed_frame(), "odom");
            assert_eq!(reader.len_hint(), Some(poses.len()));
            let skips = reader.skips();
            let frames: Vec<Frame> = reader.map(Result::unwrap).collect();
            assert_eq!(frames.len(), poses.len(), "{rec} {storage}");
            let mut worst = 0f32;
            for (i, f) in frames.iter().enumerate() {
                assert_eq!(f.seq, i as u64);
                let kitti = read_scan_file(&scans[i]).unwrap();
                assert_eq!(f.points_sensor, kitti, "{rec} {storage} scan {i}");
                let (a, b) = (f.pose, poses[i]);
                for k in 0..3 {
                    worst = worst.max((a.translation_m[k] - b.translation_m[k]).abs());
                }
                for k in 0..4 {
                    worst = worst.max((a.rotation_wxyz[k] - b.rotation_wxyz[k]).abs());
                }
            }
            println!("{rec} {storage}: largest pose difference to poses.txt {worst:e}");
            assert!(worst < 1e-6, "{rec} {storage}: {worst}");
            assert!(skips.summary().is_empty(), "{}", skips.summary());
        }
    }
}

/// A message to write: topic, its type, log time, CDR bytes.
struct Msg {
    topic: &'static str,
    type_name: &'static str,
    time_ns: u64,
    data: Vec<u8>,
}

fn stamp(ns: i64) -> msg::Time {
    msg::Time {
        sec: (ns / 1_000_000_000) as i32,
        nanosec: (ns % 1_000_000_000) as u32,
    }
}

/// A PointCloud2 of f32 x, y, z (point_step 12), in either byte order.
pub(super) fn cloud_msg(frame: &str, ns: i64, points: &[[f32; 3]], big: bool) -> Vec<u8> {
    let mut data = Vec::new();
    for p in points {
        for c in p {
            data.extend(if big {
                c.to_be_bytes()
            } else {
                c.to_le_bytes()
            });
        }
    }
    let field = |name: &str, offset| msg::PointField {
        name: name.to_owned(),
        offset,
        datatype: 7,
        count: 1,
    };
    let cloud = msg::PointCloud2 {
        header: msg::Header {
            stamp: stamp(ns),
            frame_id: frame.to_owned(),
        },
        height: 1,
        width: points.len() as u32,
        fields: vec![field("x", 0), field("y", 4), field("z", 8)],
        is_bigendian: big,
        point_step: 12,
        row_step: 12 * points.len() as u32,
        data: &data,
        is_dense: true,
    };
    msg::encode(&cloud, big)
}

fn transform(t: [f64; 3], q_wxyz: [f64; 4]) -> msg::Transform {
    msg::Transform {
        translation: msg::Vector3 {
            x: t[0],
            y: t[1],
            z: t[2],
        },
        rotation: msg::Quaternion {
            x: q_wxyz[1],
            y: q_wxyz[2],
            z: q_wxyz[3],
            w: q_wxyz[0],
        },
    }
}

/// One transform: parent, child, stamp (ns), translation, rotation (w, x, y, z).
type Link<'a> = (&'a str, &'a str, i64, [f64; 3], [f64; 4]);

fn tf_msg(links: &[Link<'_>]) -> Vec<u8> {
    let m = msg::TfMessage {
        transforms: links
            .iter()
            .map(|&(parent, child, ns, t, q)| msg::TransformStamped {
                header: msg::Header {
                    stamp: stamp(ns),
                    frame_id: parent.to_owned(),
                },
                child_frame_id: child.to_owned(),
                transform: transform(t, q),
            })
            .collect(),
    };
    msg::encode(&m, false)
}

fn odom_msg(parent: &str, child: &str, ns: i64, t: [f64; 3], q: [f64; 4]) -> Vec<u8> {
    let mut bytes = msg::encode(
        &msg::Odometry {
            header: msg::Header {
                stamp: stamp(ns),
                frame_id: parent.to_owned(),
            },
            child_frame_id: child.to_owned(),
            pose: transform(t, q),
        },
        false,
    );
    // The covariance and twist that follow (unread): 36 + 6 + 36 f64.
    bytes.extend(std::iter::repeat_n(0u8, 78 * 8));
    bytes
}

fn write_mcap(path: &Path, msgs: &[Msg]) {
    let file = std::fs::File::create(path).unwrap();
    let mut w = mcap::Writer::new(std::io::BufWriter::new(file)).unwrap();
    let mut channels: Vec<(&str, u16)> = Vec::new();
    for (i, m) in msgs.iter().enumerate() {
        let id = match channels.iter().find(|(t, _)| *t == m.topic) {
            Some(&(_, id)) => id,
            None => {
                let schema = w.add_schema(m.type_name, "ros2msg", b"").unwrap();
                let id = w
                    .add_channel(schema, m.topic, "cdr", &Default::default())
                    .unwrap();
                channels.push((m.topic, id));
                id
            }
        };
        let header = mcap::records::MessageHeader {
            channel_id: id,
            sequence: i as u32,
            log_time: m.time_ns,
            publish_time: m.time_ns,
        };
        w.write_to_known_channel(&header, &m.data).unwrap();
    }
    w.finish().unwrap();
}

fn write_sqlite(path: &Path, msgs: &[Msg]) {
    let conn = rusqlite::Connection::open(path).unwrap();
    conn.execute_batch(
        "CREATE TABLE topics(id INTEGER PRIMARY KEY, name TEXT NOT NULL, type TEXT NOT NULL, \
         serialization_format TEXT NOT NULL, offered_qos_profiles TEXT NOT NULL);
         CREATE TABLE messages(id INTEGER PRIMARY KEY, topic_id INTEGER NOT NULL, \
         timestamp INTEGER NOT NULL, data BLOB NOT NULL);",
    )
    .unwrap();
    let mut topics: Vec<&str> = Vec::new();
    for m in msgs {
        let id = match topics.iter().position(|t| *t == m.topic) {
            Some(i) => i + 1,
            None => {
                topics.push(m.topic);
                conn.execute(
                    "INSERT INTO topics VALUES (?1, ?2, ?3, 'cdr', '')",
                    rusqlite::params![topics.len() as i64, m.topic, m.type_name],
                )
                .unwrap();
                topics.len()
            }
        };
        conn.execute(
            "INSERT INTO messages (topic_id, timestamp, data) VALUES (?1, ?2, ?3)",
            rusqlite::params![id as i64, m.time_ns as i64, m.data],
        )
        .unwrap();
    }
}

/// The bag in both storages: (mcap file, db3 file).
fn write_both(dir: &Path, name: &str, msgs: &[Msg]) -> [PathBuf; 2] {
    let mcap = dir.join(format!("{name}.mcap"));
    let db3 = dir.join(format!("{name}.db3"));
    write_mcap(&mcap, msgs);
    write_sqlite(&db3, msgs);
    [mcap, db3]
}

fn yaw(deg: f64) -> [f64; 4] {
    let h = deg.to_radians() / 2.0;
    [h.cos(), 0.0, 0.0, h.sin()]
}

const PC2: &str = msg::POINT_CLOUD2;
const TFM: &str = msg::TF_MESSAGE;
const S: i64 = 1_000_000_000;

fn m(topic: &'static str, type_name: &'static str, time_ns: i64, data: Vec<u8>) -> Msg {
    Msg {
        topic,
        type_name,
        time_ns: time_ns as u64,
        data,
    }
}

/// Clouds first, tf after them; a cloud between two tf samples gets the interpolated pose
/// (odom <- base_link moving 1 m and turning 90° in 1 s, base_link <- lidar fixed).
fn moving_robot(big_endian_cloud: bool) -> Vec<Msg> {
    let pts = [[1.0f32, 0.0, 0.0], [0.0, 2.0, 0.5]];
    vec![
        m(
            "/points",
            PC2,
            10 * S,
            cloud_msg("lidar", 10 * S + S / 4, &pts, big_endian_cloud),
        ),
        m(
            "/points",
            PC2,
            11 * S,
            cloud_msg("lidar", 10 * S + S / 2, &pts, false),
        ),
        m(
            "/tf_static",
            TFM,
            10 * S,
            tf_msg(&[("base_link", "lidar", 0, [0.0, 0.0, 1.0], yaw(0.0))]),
        ),
        m(
            "/tf",
            TFM,
            12 * S,
            tf_msg(&[("odom", "base_link", 11 * S, [1.0, 0.0, 0.0], yaw(90.0))]),
        ),
        m(
            "/tf",
            TFM,
            12 * S,
            tf_msg(&[("odom", "base_link", 10 * S, [0.0, 0.0, 0.0], yaw(0.0))]),
        ),
    ]
}

fn frames(path: &Path, options: &BagOptions) -> (Vec<Frame>, crate::SkipSummary) {
    let reader = BagReader::open(path, options).unwrap();
    let skips = reader.skips();
    let frames = reader.map(Result::unwrap).collect();
    (frames, skips.summary())
}

#[test]
fn tf_after_the_clouds_is_interpolated_in_both_storages() {
    let dir = tempfile::tempdir().unwrap();
    for big in [false, true] {
        let [mcap, db3] = write_both(dir.path(), &format!("robot{big}"), &moving_robot(big));
        let (a, sa) = frames(&mcap, &BagOptions::default());
        let (b, sb) = frames(&db3, &BagOptions::default());
        assert_eq!(a, b);
        assert!(sa.is_empty() && sb.is_empty(), "{sa} {sb}");
        assert_eq!(a.len(), 2);
        // A quarter of the way: x 0.25, yaw 22.5°; the lidar 1 m above base_link.
        let q = yaw(22.5);
        let want = Pose {
            translation_m: [0.25, 0.0, 1.0],
            rotation_wxyz: q.map(|c| c as f32),
        };
        assert_eq!(a[0].pose, want, "big-endian cloud: {big}");
        assert_eq!(a[0].points_sensor, [[1.0, 0.0, 0.0], [0.0, 2.0, 0.5]]);
        let half = a[1].pose;
        assert_eq!(half.translation_m, [0.5, 0.0, 1.0]);
        assert!((f64::from(half.rotation_wxyz[3]) - yaw(45.0)[3]).abs() < 1e-7);
        assert_eq!((a[0].seq, a[1].seq), (0, 1));

        // The same bag from memory.
        let bytes = std::fs::read(&mcap).unwrap();
        let r = BagReader::from_mcap_bytes(&mcap, bytes, &BagOptions::default()).unwrap();
        assert_eq!(r.map(Result::unwrap).collect::<Vec<_>>(), a);
    }
}

#[test]
fn odometry_topic_poses_the_clouds() {
    let dir = tempfile::tempdir().unwrap();
    let pts = [[1.0f32, 2.0, 3.0]];
    let msgs = vec![
        m(
            "/points",
            PC2,
            5 * S,
            cloud_msg("lidar", 5 * S, &pts, false),
        ),
        m(
            "/tf_static",
            TFM,
            5 * S,
            tf_msg(&[("base_link", "lidar", 0, [0.0, 0.5, 0.0], yaw(0.0))]),
        ),
        m(
            "/odom",
            msg::ODOMETRY,
            4 * S,
            odom_msg("odom", "base_link", 4 * S, [0.0; 3], yaw(0.0)),
        ),
        m(
            "/odom",
            msg::ODOMETRY,
            6 * S,
            odom_msg("odom", "base_link", 6 * S, [2.0, 0.0, 0.0], yaw(0.0)),
        ),
        // A /tf that would pose it elsewhere: not read with an odometry topic.
        m(
            "/tf",
            TFM,
            5 * S,
            tf_msg(&[("map", "odom", 5 * S, [100.0, 0.0, 0.0], yaw(0.0))]),
        ),
    ];
    let options = BagOptions {
        odom_topic: Some("/odom".into()),
        ..BagOptions::default()
    };
    for path in write_both(dir.path(), "odom", &msgs) {
        let reader = BagReader::open(&path, &options).unwrap();
        assert_eq!(reader.fixed_frame(), "odom");
        let f: Vec<Frame> = reader.map(Result::unwrap).collect();
        assert_eq!(f.len(), 1);
        assert_eq!(f[0].pose.translation_m, [1.0, 0.5, 0.0]);
        // With /tf instead, the tree's root is "map".
        let r = BagReader::open(&path, &BagOptions::default());
        let e = r.unwrap_err().to_string();
        assert!(e.contains("several roots [\"base_link\", \"map\"]"), "{e}");
    }
}

/// Every per-message problem is a counted skip naming the message and topic, and the good
/// clouds around them are still read.
#[test]
fn bad_messages_are_counted_skips() {
    let dir = tempfile::tempdir().unwrap();
    let pts = [[1.0f32, 2.0, 3.0], [f32::NAN, 0.0, 0.0]];
    let good = |ns| cloud_msg("lidar", ns, &pts, false);
    let mut short = good(10 * S);
    short.truncate(short.len() - 7); // data shorter than its length prefix
    let mut wide = good(10 * S);
    // Body offsets: stamp 0, "lidar" 8..18, height 20, width 24.
    wide[4 + 24..4 + 28].copy_from_slice(&3u32.to_le_bytes());
    let msgs = vec![
        m("/points", PC2, 10 * S, good(10 * S)),
        m("/points", PC2, 10 * S, b"\x00\x01\x00\x00garbage".to_vec()),
        m("/points", PC2, 10 * S, short),
        m("/points", PC2, 10 * S, wide),
        m("/points", PC2, 10 * S, good(30 * S)), // outside the dynamic tf
        m(
            "/points",
            PC2,
            10 * S,
            cloud_msg("camera", 10 * S, &pts, false),
        ), // no such frame
        m(
            "/points",
            PC2,
            10 * S,
            cloud_msg("loop_a", 10 * S, &pts, false),
        ), // a tf loop
        m("/points", PC2, 10 * S, good(15 * S)),
        m("/tf", TFM, 10 * S, b"\x00\x01".to_vec()),
        m("/tf", TFM, 10 * S, b"\x02\x00\x00\x00".to_vec()),
        m(
            "/tf",
            TFM,
            10 * S,
            tf_msg(&[
                ("odom", "base_link", 10 * S, [0.0; 3], yaw(0.0)),
                ("odom", "base_link", 20 * S, [10.0, 0.0, 0.0], yaw(0.0)),
                ("loop_b", "loop_a", 0, [0.0; 3], yaw(0.0)),
                ("loop_a", "loop_b", 0, [0.0; 3], yaw(0.0)),
                ("elsewhere", "base_link", 10 * S, [0.0; 3], yaw(0.0)),
            ]),
        ),
        m(
            "/tf_static",
            TFM,
            10 * S,
            tf_msg(&[("base_link", "lidar", 0, [0.0; 3], yaw(0.0))]),
        ),
    ];
    for path in write_both(dir.path(), "bad", &msgs) {
        let (f, s) = frames(&path, &BagOptions::default());
        println!("{}: {s}", path.display());
        assert_eq!(f.len(), 2, "{s}");
        assert_eq!((f[0].seq, f[1].seq), (0, 7));
        assert_eq!(f[1].pose.translation_m, [5.0, 0.0, 0.0]);
        assert_eq!(f[0].points_sensor, [[1.0, 2.0, 3.0]]);
        assert_eq!(s.nonfinite_points, 2);
        let count = |r: SkipReason| s.counts.iter().find(|c| c.reason == r).map(|c| c.count);
        let first = |r: SkipReason| {
            s.counts
                .iter()
                .find(|c| c.reason == r)
                .map(|c| c.first.clone())
                .unwrap_or_default()
        };
        assert_eq!(count(SkipReason::CloudUndecodable), Some(2));
        assert!(first(SkipReason::CloudUndecodable).starts_with("message 1 on /points: CDR"));
        assert_eq!(count(SkipReason::CloudLayout), Some(1));
        assert!(first(SkipReason::CloudLayout).starts_with("message 3 on /points: width 3"));
        assert_eq!(count(SkipReason::CloudNoTransform), Some(3));
        let no_tf = first(SkipReason::CloudNoTransform);
        assert!(no_tf.starts_with("message 4 on /points") && no_tf.contains("outside"));
        assert_eq!(count(SkipReason::TfUndecodable), Some(2));
        assert!(first(SkipReason::TfUndecodable).starts_with("message 0 on /tf:"));
        assert_eq!(count(SkipReason::TfRefused), Some(1));
        assert!(first(SkipReason::TfRefused).contains("\"base_link\" already has parent \"odom\""));
        assert_eq!(s.frames_skipped(), 6);
    }
    // The missing frame and the loop, each the first of its bag.
    for (cloud, want) in [
        (5, "frame \"camera\" is not in the tf tree"),
        (6, "tf loop: \"loop_a\""),
    ] {
        let mut one: Vec<Msg> = msgs
            .iter()
            .skip(8)
            .map(|x| m(x.topic, x.type_name, x.time_ns as i64, x.data.clone()))
            .collect();
        let c = &msgs[cloud];
        one.push(m(c.topic, c.type_name, c.time_ns as i64, c.data.clone()));
        for path in write_both(dir.path(), &format!("one{cloud}"), &one) {
            let (f, s) = frames(&path, &BagOptions::default());
            assert!(f.is_empty());
            assert_eq!(s.counts[0].reason, SkipReason::CloudNoTransform);
            assert!(s.counts[0].first.contains(want), "{s}");
        }
    }
}

#[test]
fn bags_without_a_usable_topic_or_tree_are_errors() {
    let dir = tempfile::tempdir().unwrap();
    let pts = [[1.0f32, 0.0, 0.0]];
    let tf = || {
        m(
            "/tf_static",
            TFM,
            0,
            tf_msg(&[("base_link", "lidar", 0, [0.0; 3], yaw(0.0))]),
        )
    };
    let cloud = |topic| m(topic, PC2, 0, cloud_msg("lidar", 0, &pts, false));
    let cases: Vec<(Vec<Msg>, BagOptions, &str)> = vec![
        (
            vec![tf()],
            BagOptions::default(),
            "no sensor_msgs/msg/PointCloud2 topic",
        ),
        (
            vec![cloud("/a"), cloud("/b"), tf()],
            BagOptions::default(),
            "several sensor_msgs/msg/PointCloud2 topics [\"/a\", \"/b\"]",
        ),
        (
            vec![
                cloud("/a"),
                m("/scan", "sensor_msgs/msg/LaserScan", 0, vec![0, 1, 0, 0]),
                tf(),
            ],
            BagOptions {
                points_topic: Some("/scan".into()),
                ..BagOptions::default()
            },
            "topic /scan has type \"sensor_msgs/msg/LaserScan\"",
        ),
        (
            vec![cloud("/a"), tf()],
            BagOptions {
                points_topic: Some("/b".into()),
                ..BagOptions::default()
            },
            "no topic /b (PointCloud2 topics: [\"/a\"])",
        ),
        (
            vec![cloud("/a")],
            BagOptions::default(),
            "no transforms on /tf or /tf_static",
        ),
        (
            vec![
                cloud("/a"),
                m("/tf", "std_msgs/msg/String", 0, vec![0, 1, 0, 0]),
            ],
            BagOptions::default(),
            "topic /tf has type \"std_msgs/msg/String\", not tf2_msgs/msg/TFMessage",
        ),
        (
            vec![
                cloud("/a"),
                m(
                    "/tf_static",
                    TFM,
                    0,
                    tf_msg(&[
                        ("a", "b", 0, [0.0; 3], yaw(0.0)),
                        ("b", "a", 0, [0.0; 3], yaw(0.0)),
                    ]),
                ),
            ],
            BagOptions::default(),
            "the tf tree has no root",
        ),
    ];
    for (i, (msgs, options, want)) in cases.into_iter().enumerate() {
        for path in write_both(dir.path(), &format!("case{i}"), &msgs) {
            let e = BagReader::open(&path, &options).unwrap_err();
            assert!(matches!(e, RecordingError::Bag { .. }), "{e}");
            assert!(e.to_string().contains(want), "case {i}: {e}");
        }
    }
}

/// A record inside an uncompressed chunk that claims more bytes than the chunk holds (found
/// by the `rosbag` fuzz target): an error. mcap 0.26's reader subtracts the record length
/// from the chunk's remaining bytes unchecked (`sans_io/linear_reader.rs`, line 745), so with
/// overflow checks on (debug builds, `cargo fuzz -a`) that subtraction panics inside the
/// crate; release builds wrap and end in an error, as this test checks.
#[test]
#[cfg_attr(
    debug_assertions,
    ignore = "mcap 0.26 overflows a subtraction on this input when overflow checks are on"
)]
fn a_record_overrunning_its_chunk_is_an_error() {
    let mut bytes = std::fs::read(data("velodyne_vlp16/ros2/bag_mcap/bag_mcap.mcap")).unwrap();
    // Magic, Header record (9 + 26), chunk at 43: its first record at 43 + 49.
    assert_eq!(bytes[43], 0x06);
    let first = 43 + 49;
    let len = u64::from_le_bytes(bytes[first + 1..first + 9].try_into().unwrap());
    let longer = len + 400_000;
    bytes[first + 1..first + 9].copy_from_slice(&longer.to_le_bytes());
    let e =
        BagReader::from_mcap_bytes(Path::new("x.mcap"), bytes, &BagOptions::default()).unwrap_err();
    assert!(matches!(e, RecordingError::Mcap { .. }), "{e}");
}
