//! The bag reader on the real bags (against their KITTI folders) and on small bags written
//! here with the same crates (every skip and error path).

#![allow(clippy::unwrap_used, clippy::cast_possible_truncation)]

use std::path::{Path, PathBuf};

use super::*;
use crate::recording::kitti::read_scan_file;
use crate::recording::read_poses;

fn data(rec: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../shared/data")
        .join(rec)
}

/// Every real bag gives its KITTI folder's points exactly and its poses up to f32 rounding.
#[test]
fn real_bags_match_their_kitti_folders() {
    for rec in ["velodyne_vlp16", "ouster_os1_128"] {
        let dir = data(rec);
        let poses = read_poses(std::fs::File::open(dir.join("poses.txt")).unwrap(), &dir).unwrap();
        let scans = crate::recording::folder::list_files(&dir.join("velodyne"), "bin").unwrap();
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
