//! KITTI readers on arbitrary bytes: a `velodyne/*.bin` scan and a `poses.txt`.
#![no_main]

use std::path::Path;

use canopy_recording::kitti::read_scan;
use canopy_recording::read_poses;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Ok(points) = read_scan(data, Path::new("fuzz.bin")) {
        assert!(points.len() <= data.len() / 16);
    }
    let _ = read_poses(data, Path::new("poses.txt"));
});
