//! Writes the seed corpora for the fuzz targets under `tests/fuzz/corpus/<target>/`: tiny
//! `.bt`/`.ot` maps made with the engine, tiny `.graph` streams, PCD files in each data
//! layout, KITTI scans and poses, encoded `canopy.v1` messages, and the VLP-16 ROS 2 bags of
//! `shared/data` (MCAP, SQLite3, and the PointCloud2 message alone).
//!
//! Run from the repository root:
//! `cargo +nightly run --manifest-path tests/fuzz/Cargo.toml --example make_seeds`
//! (an optional argument names another output folder).

#![allow(clippy::unwrap_used)]

use std::f32::consts::FRAC_1_SQRT_2;
use std::fs;
use std::path::{Path, PathBuf};

use canopy_client::map_client::{box_to_proto, frame_to_proto, vec3_to_proto};
use canopy_recording::pcd::read_pcd;
use canopy_recording::rosbag::decode_point_cloud;
use canopy_recording::{write_graph, Frame, GraphReader, Pose};
use canopy_proto::v1 as pb;
use canopy_server::map::{InsertMode, OccupancyMap, Scan};
use prost::Message;

/// Checks that every PCD seed parses, with the expected number of finite points.
fn check_pcds(dir: &Path) {
    for (name, n) in [
        ("ascii.pcd", 2),
        ("binary.pcd", 2),
        ("binary_f64.pcd", 2),
        ("compressed.pcd", 2),
        ("compressed_backref.pcd", 4),
    ] {
        let bytes = fs::read(dir.join(name)).unwrap();
        let pts = read_pcd(&bytes[..]).unwrap_or_else(|e| panic!("seed {name}: {e}"));
        assert_eq!(pts.len(), n, "seed {name}");
    }
}

fn put(dir: &Path, name: &str, bytes: &[u8]) {
    fs::create_dir_all(dir).unwrap();
    fs::write(dir.join(name), bytes).unwrap();
}

fn insert(map: &mut OccupancyMap, points: &[[f32; 3]], origin: [f32; 3]) {
    let scan = Scan::world(points.to_vec(), origin);
    map.insert_scan(&scan, InsertMode::fastest()).unwrap();
}

/// Maps: empty, one ray, a small fan of rays (some pruning), and one at another resolution.
fn maps() -> Vec<(&'static str, OccupancyMap)> {
    let empty = OccupancyMap::new(0.1).unwrap();
    let mut one = OccupancyMap::new(0.1).unwrap();
    insert(&mut one, &[[0.45, 0.05, 0.05]], [0.0; 3]);
    let mut fan = OccupancyMap::new(0.1).unwrap();
    let pts: Vec<[f32; 3]> = (0..24)
        .map(|i| {
            let a = i as f32 * 0.26;
            [0.6 * a.cos(), 0.6 * a.sin(), 0.1 * (i % 3) as f32]
        })
        .collect();
    for _ in 0..4 {
        insert(&mut fan, &pts, [0.0; 3]);
    }
    let mut coarse = OccupancyMap::new(0.25).unwrap();
    insert(&mut coarse, &[[1.0, -1.0, 0.5], [-0.7, 0.3, 0.2]], [0.1, 0.1, 0.1]);
    vec![("empty", empty), ("one_ray", one), ("fan", fan), ("coarse", coarse)]
}

fn frames() -> Vec<Vec<Frame>> {
    let f = |seq: u64, pose: Pose, pts: &[[f32; 3]]| Frame {
        seq,
        pose,
        points_sensor: pts.to_vec(),
    };
    let turned = Pose {
        translation_m: [1.0, -2.0, 0.5],
        rotation_wxyz: [FRAC_1_SQRT_2, 0.0, 0.0, FRAC_1_SQRT_2],
    };
    vec![
        vec![],
        vec![f(0, Pose::IDENTITY, &[[1.0, 2.0, 3.0]])],
        vec![
            f(0, Pose::IDENTITY, &[[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]),
            f(1, turned, &[]),
            f(2, turned, &[[0.5, 0.5, 0.5], [-1.0, 0.0, 2.0], [3.0, 3.0, 3.0]]),
        ],
    ]
}

fn pcd_header(fields: &str, size: &str, ty: &str, count: &str, n: usize, data: &str) -> String {
    format!(
        "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS {fields}\n\
         SIZE {size}\nTYPE {ty}\nCOUNT {count}\nWIDTH {n}\nHEIGHT 1\n\
         VIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {data}\n"
    )
}

/// An LZF stream of literal runs only (at most 32 bytes each): valid liblzf input.
fn lzf_literals(raw: &[u8]) -> Vec<u8> {
    let mut out = Vec::new();
    for chunk in raw.chunks(32) {
        out.push((chunk.len() - 1) as u8);
        out.extend_from_slice(chunk);
    }
    out
}

fn pcds(dir: &Path) {
    let pts = [[1.0f32, 2.0, 3.0], [-0.5, 0.25, 8.0], [f32::NAN, 0.0, 0.0]];
    // ascii, xyz + intensity
    let mut s = pcd_header("x y z intensity", "4 4 4 4", "F F F F", "1 1 1 1", 3, "ascii");
    s.push_str("1 2 3 10\n-0.5 0.25 8 11\nnan 0 0 12\n");
    put(dir, "ascii.pcd", s.as_bytes());
    // binary, xyz f32 + a padding field + rgb u32
    let mut b = pcd_header("x y z _ rgb", "4 4 4 1 4", "F F F U U", "1 1 1 4 1", 3, "binary")
        .into_bytes();
    for p in &pts {
        for c in p {
            b.extend_from_slice(&c.to_le_bytes());
        }
        b.extend_from_slice(&[0; 4]);
        b.extend_from_slice(&0x00ff_00ffu32.to_le_bytes());
    }
    put(dir, "binary.pcd", &b);
    // binary with f64 coordinates
    let mut b = pcd_header("x y z", "8 8 8", "F F F", "1 1 1", 2, "binary").into_bytes();
    for p in &pts[..2] {
        for c in p {
            b.extend_from_slice(&f64::from(*c).to_le_bytes());
        }
    }
    put(dir, "binary_f64.pcd", &b);
    // binary_compressed: field-major blocks x.., y.., z.., intensity.. (padding left out),
    // once as literals only and once with a back-reference.
    let mut raw = Vec::new();
    for axis in 0..3 {
        for p in &pts {
            raw.extend_from_slice(&p[axis].to_le_bytes());
        }
    }
    for i in 0..3u32 {
        raw.extend_from_slice(&i.to_le_bytes());
    }
    let header = pcd_header(
        "x y z _ intensity",
        "4 4 4 4 4",
        "F F F F U",
        "1 1 1 1 1",
        3,
        "binary_compressed",
    );
    let comp = lzf_literals(&raw);
    let mut b = header.clone().into_bytes();
    b.extend_from_slice(&(comp.len() as u32).to_le_bytes());
    b.extend_from_slice(&(raw.len() as u32).to_le_bytes());
    b.extend_from_slice(&comp);
    put(dir, "compressed.pcd", &b);
    // 4 points all equal: 12 literal bytes then a 36-byte copy from 12 back (x, y, z of 4
    // points of value 1.0 with intensity 0 would not repeat; use xyz only).
    let header = pcd_header("x y z", "4 4 4", "F F F", "1 1 1", 4, "binary_compressed");
    let one = 1.0f32.to_le_bytes();
    let mut lit = Vec::new();
    for _ in 0..3 {
        lit.extend_from_slice(&one);
    }
    let mut comp = vec![11u8];
    comp.extend_from_slice(&lit);
    // Back-reference: length 36 = 7 + 27 + 2, distance 12 (low byte 11).
    comp.extend_from_slice(&[7 << 5, 27, 11]);
    let mut b = header.into_bytes();
    b.extend_from_slice(&(comp.len() as u32).to_le_bytes());
    b.extend_from_slice(&48u32.to_le_bytes());
    b.extend_from_slice(&comp);
    put(dir, "compressed_backref.pcd", &b);
}

fn messages(dir: &Path) {
    let seed = |name: &str, which: u8, msg: &dyn Fn(&mut Vec<u8>)| {
        let mut b = vec![which];
        msg(&mut b);
        put(dir, name, &b);
    };
    let bx = box_to_proto([-1.0, -1.0, 0.0], [1.0, 1.0, 2.0]);
    seed("ack", 0, &|b| {
        pb::FrameAck {
            sensor_id: "lidar".into(),
            sequence: 7,
            points_used: 100,
            points_skipped: 3,
            apply_time_s: 0.01,
            map_version: 9,
            duplicate: false,
        }
        .encode(b)
        .unwrap()
    });
    seed("map_info", 1, &|b| {
        pb::MapInfo {
            resolution_m: 0.1,
            tree_depth: 16,
            bounds_world: Some(bx),
            nodes: 10,
            leaves: 8,
            occupied_leaves: 2,
            memory_bytes: 1000,
            frames_ingested: 3,
            map_version: 4,
            replication: None,
            statistics_map_version: 4,
        }
        .encode(b)
        .unwrap()
    });
    seed("boxes", 2, &|b| {
        pb::QueryBoxesResponse {
            states: vec![0, 1, 2, 3, 99],
            map_version: 1,
        }
        .encode(b)
        .unwrap()
    });
    seed("leaves", 3, &|b| {
        pb::LeafBatch {
            leaves: vec![pb::Leaf {
                min_world_m: Some(vec3_to_proto([0.0, 0.1, 0.2])),
                size_m: 0.1,
                depth: 16,
                logodds: 0.85,
                occupied: true,
            }],
            map_version: 1,
        }
        .encode(b)
        .unwrap()
    });
    seed("plan", 4, &|b| {
        b.push(1);
        b.extend_from_slice(&0.5f64.to_le_bytes());
        let v = |x: f64| Some(vec3_to_proto([x, 0.0, 0.0]));
        pb::PlanResponse {
            status: 1,
            message: "ok".into(),
            path_cells: vec![bx],
            corridor: vec![bx],
            segments: vec![pb::BezierSegment {
                duration_s: 1.0,
                control_points_m: vec![
                    vec3_to_proto([0.0; 3]),
                    vec3_to_proto([0.3, 0.0, 0.0]),
                    vec3_to_proto([0.6, 0.2, 0.0]),
                    vec3_to_proto([1.0, 0.2, 0.0]),
                ],
            }],
            samples: vec![pb::TrajectorySample {
                t_s: 0.0,
                position_m: v(0.0),
                velocity_mps: v(0.0),
                acceleration_mps2: v(1.0),
            }],
            length_m: 1.1,
            duration_s: 1.0,
            map_version: 5,
            stats: Some(pb::PlanStatistics::default()),
            plan_id: Some(1),
            reuse: None,
            output: pb::PlanOutput::Trajectory.into(),
        }
        .encode(b)
        .unwrap()
    });
    for (i, frame) in frames().into_iter().flatten().enumerate() {
        let msg = frame_to_proto(&frame, "lidar", Some(30.0));
        seed(&format!("frame_{i}"), 5, &|b| msg.encode(b).unwrap());
        seed(&format!("pose_{i}"), 6, &|b| {
            match msg.frame {
                Some(pb::frame::Frame::SensorToWorld(p)) => p.encode(b).unwrap(),
                Some(pb::frame::Frame::OriginWorldM(v)) => v.encode(b).unwrap(),
                None => {}
            }
        });
    }
    seed("box", 7, &|b| bx.encode(b).unwrap());
    seed("stats", 8, &|b| {
        pb::PlanStatistics {
            path_queries: 3,
            qp_solves: 2,
            total_time_s: 0.5,
            ..Default::default()
        }
        .encode(b)
        .unwrap()
    });
    seed("points", 9, &|b| b.extend_from_slice(&[0; 24]));
    seed("enum", 10, &|b| b.extend_from_slice(&2i32.to_le_bytes()));
    seed("point_states", 11, &|b| {
        pb::QueryPointsResponse {
            points: vec![pb::PointState {
                state: 2,
                logodds: -0.4,
            }],
            map_version: 2,
        }
        .encode(b)
        .unwrap()
    });
}

/// The rosbag target's seeds: selector byte, then the real VLP-16 bag's MCAP file, its
/// SQLite3 file, and its one PointCloud2 message (cut from the MCAP file's uncompressed
/// chunk), each checked to read.
fn rosbag_seeds(dir: &Path) {
    let bags =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data/velodyne_vlp16/ros2");
    let mcap = fs::read(bags.join("bag_mcap/bag_mcap.mcap")).unwrap();
    let db3 = fs::read(bags.join("bag_sqlite3/bag_sqlite3.db3")).unwrap();
    let seed = |selector: u8, bytes: &[u8]| {
        let mut v = vec![selector];
        v.extend_from_slice(bytes);
        v
    };
    put(dir, "mcap.bin", &seed(1, &mcap));
    put(dir, "db3.bin", &seed(2, &db3));
    // The cloud's CDR: encapsulation, stamp 1700000000.1 s, frame "velodyne"; its Message
    // record (opcode 5, length, channel, sequence, two times) starts 31 bytes before.
    let mut pattern = vec![0u8, 1, 0, 0];
    pattern.extend(1_700_000_000u32.to_le_bytes());
    pattern.extend(100_000_000u32.to_le_bytes());
    pattern.extend(9u32.to_le_bytes());
    pattern.extend(b"velodyne\0");
    let at = mcap
        .windows(pattern.len())
        .position(|w| w == pattern)
        .unwrap();
    let record = at - 31;
    assert_eq!(mcap[record], 0x05, "a Message record");
    let len = u64::from_le_bytes(mcap[record + 1..record + 9].try_into().unwrap()) as usize;
    let cloud = &mcap[at..record + 9 + len];
    let decoded = decode_point_cloud(cloud).unwrap();
    let n = decoded.points.points_sensor.len();
    assert_eq!((decoded.frame_id.as_str(), n), ("velodyne", 22_591));
    put(dir, "cloud.bin", &seed(0, cloud));
}

fn main() {
    let root = std::env::args()
        .nth(1)
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("corpus"));
    for (name, map) in maps() {
        let mut ot = Vec::new();
        map.write_ot(&mut ot).unwrap();
        put(&root.join("read_ot"), &format!("{name}.ot"), &ot);
        put(&root.join("ot_roundtrip"), &format!("{name}.ot"), &ot);
        let mut bt = Vec::new();
        map.write_bt(&mut bt).unwrap();
        put(&root.join("read_bt"), &format!("{name}.bt"), &bt);
        let back = OccupancyMap::read_ot(&ot[..]).unwrap();
        assert_eq!(back.count_differing_voxels(&map), Some(0), "seed {name}.ot");
        OccupancyMap::read_bt(&bt[..]).unwrap();
    }
    for (i, fs) in frames().iter().enumerate() {
        let mut g = Vec::new();
        write_graph(&mut g, fs).unwrap();
        put(&root.join("graph"), &format!("frames_{i}.graph"), &g);
        let back: Vec<Frame> = GraphReader::new(&g[..])
            .unwrap()
            .collect::<Result<_, _>>()
            .unwrap();
        assert_eq!(&back, fs, "seed frames_{i}.graph");
    }
    pcds(&root.join("pcd"));
    check_pcds(&root.join("pcd"));
    rosbag_seeds(&root.join("rosbag"));
    let kitti = root.join("kitti");
    let mut scan = Vec::new();
    for p in [[1.0f32, 2.0, 3.0, 0.5], [-4.0, 0.0, 1.5, 0.1]] {
        for c in p {
            scan.extend_from_slice(&c.to_le_bytes());
        }
    }
    put(&kitti, "scan.bin", &scan);
    put(
        &kitti,
        "poses.txt",
        b"1 0 0 0 0 1 0 0 0 0 1 0\n0 -1 0 10 1 0 0 20 0 0 1 30\n",
    );
    messages(&root.join("client_convert"));
    println!("seeds written under {}", root.display());
}
