//! ROS 2 bags on arbitrary bytes. The first byte picks the entry point:
//! - 0: one serialized `sensor_msgs/msg/PointCloud2` message (CDR with its encapsulation
//!   header) through `rosbag::decode_point_cloud`; the points it returns are finite and no
//!   more than the bytes hold;
//! - 1: an MCAP file, `BagReader::from_mcap_bytes`, every frame iterated (fused after an
//!   error);
//! - 2: a SQLite3 `.db3` file (written to a temporary file: SQLite reads files),
//!   `BagReader::open`, every frame iterated.
#![no_main]

use std::path::Path;

use canopy_recording::rosbag::decode_point_cloud;
use canopy_recording::{BagOptions, BagReader};
use libfuzzer_sys::fuzz_target;

fn iterate(reader: BagReader, len: usize) {
    let mut reader = reader;
    let mut n = 0usize;
    let mut failed = false;
    for frame in reader.by_ref() {
        match frame {
            Ok(f) => assert!(f.points_sensor.iter().flatten().all(|c| c.is_finite())),
            Err(_) => {
                failed = true;
                break;
            }
        }
        n += 1;
    }
    if failed {
        assert!(reader.next().is_none(), "reader not fused after an error");
    }
    assert!(n <= len, "more frames than bytes");
}

fuzz_target!(|data: &[u8]| {
    let Some((&selector, rest)) = data.split_first() else {
        return;
    };
    match selector % 3 {
        0 => {
            if let Ok(cloud) = decode_point_cloud(rest) {
                let points = &cloud.points.points_sensor;
                assert!(points.len() <= rest.len());
                assert!(points.iter().flatten().all(|c| c.is_finite()));
            }
        }
        1 => {
            let name = Path::new("fuzz.mcap");
            if let Ok(r) = BagReader::from_mcap_bytes(name, rest.to_vec(), &BagOptions::default()) {
                iterate(r, rest.len());
            }
        }
        _ => {
            let path = std::env::temp_dir().join(format!("canopy-fuzz-{}.db3", std::process::id()));
            if std::fs::write(&path, rest).is_ok() {
                if let Ok(r) = BagReader::open(&path, &BagOptions::default()) {
                    iterate(r, rest.len());
                }
                let _ = std::fs::remove_file(&path);
            }
        }
    }
});
