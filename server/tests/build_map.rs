//! `canopy-server build-map`, the real binary, against OctoMap's own `graph2tree` output.

#![allow(clippy::unwrap_used)]

use std::path::{Path, PathBuf};
use std::process::Command;

fn data(rec: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../shared/data")
        .join(rec)
}

/// `canopy-server build-map --input INPUT --output OUTPUT EXTRA…`.
fn build_map(input: &Path, output: &Path, extra: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_canopy-server"))
        .arg("build-map")
        .arg("--input")
        .arg(input)
        .arg("--output")
        .arg(output)
        .args(extra)
        .output()
        .expect("run canopy-server")
}

#[test]
fn build_map_writes_octomaps_files_byte_for_byte() {
    let dir = tempfile::tempdir().unwrap();
    let graph = data("octomap_scan").join("scans.graph");
    // OctoMap's own tool; CI installs octomap-tools.
    let reference = dir.path().join("ref.bt");
    let status = Command::new("graph2tree")
        .arg("-i")
        .arg(&graph)
        .arg("-o")
        .arg(&reference)
        .args(["-res", "0.1"])
        .output()
        .expect("graph2tree is missing: apt-get install -y octomap-tools");
    assert!(status.status.success(), "graph2tree failed");
    for (ours, theirs) in [("map.ot", "ref.bt.ot"), ("map.bt", "ref.bt")] {
        let out = dir.path().join(ours);
        let run = build_map(&graph, &out, &[]);
        let stdout = String::from_utf8_lossy(&run.stdout);
        assert!(
            run.status.success(),
            "build-map failed: {stdout} {}",
            String::from_utf8_lossy(&run.stderr)
        );
        assert!(stdout.contains("88206 points"), "{stdout}");
        assert!(stdout.contains("407411 nodes"), "{stdout}");
        let a = std::fs::read(&out).unwrap();
        let b = std::fs::read(dir.path().join(theirs)).unwrap();
        assert!(a == b, "{ours} differs from OctoMap's {theirs}");
    }
    // The KITTI layout of the same recording gives the same map.
    let out = dir.path().join("kitti.ot");
    let run = build_map(&data("octomap_scan"), &out, &[]);
    assert!(run.status.success());
    assert!(std::fs::read(&out).unwrap() == std::fs::read(dir.path().join("ref.bt.ot")).unwrap());

    // Canopy's native file holds the same map, with the frames in its header.
    let out = dir.path().join("map.cmap");
    let run = build_map(&graph, &out, &[]);
    assert!(run.status.success());
    let bytes = std::fs::read(&out).unwrap();
    let (native, meta) = canopy_server::map::OccupancyMap::read_native(bytes.as_slice()).unwrap();
    assert_eq!(meta.frames, 1);
    let reference = std::fs::read(dir.path().join("ref.bt.ot")).unwrap();
    let theirs = canopy_server::map::OccupancyMap::read_ot(reference.as_slice()).unwrap();
    assert_eq!(native.count_differing_voxels(&theirs), Some(0));
}

#[test]
fn build_map_refuses_bad_arguments_clearly() {
    let dir = tempfile::tempdir().unwrap();
    let graph = data("velodyne_vlp16").join("scans.graph");
    let run = build_map(&graph, Path::new("map.png"), &[]);
    assert!(!run.status.success());
    assert!(String::from_utf8_lossy(&run.stderr).contains(".ot, .bt or .cmap"));

    let missing = dir.path().join("nothing.graph");
    let out = dir.path().join("m.ot");
    let run = build_map(&missing, &out, &[]);
    assert!(!run.status.success());
    assert!(String::from_utf8_lossy(&run.stderr).contains("nothing.graph"));

    // A truncated graph: the error names the byte offset.
    let bytes = std::fs::read(&graph).unwrap();
    let cut = dir.path().join("cut.graph");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let run = build_map(&cut, &out, &[]);
    assert!(!run.status.success());
    let err = String::from_utf8_lossy(&run.stderr);
    assert!(err.contains("offset") || err.contains("byte"), "{err}");

    let run = build_map(&graph, &out, &["--resolution", "-1"]);
    assert!(!run.status.success());
    assert!(String::from_utf8_lossy(&run.stderr).contains("resolution"));
    let run = build_map(&graph, &out, &["--max-range", "0"]);
    assert!(!run.status.success());
    assert!(String::from_utf8_lossy(&run.stderr).contains("max_range"));
}
