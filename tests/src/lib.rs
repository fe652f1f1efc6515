//! Shared helpers for Canopy's end-to-end tests: where the real recordings are, and how to
//! run OctoMap's own tools for parity checks.

use std::path::PathBuf;

/// The shared recordings folder (`../shared/data` beside the checkout).
pub fn data_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared/data")
}

/// The recordings every parity test runs on.
pub const RECORDINGS: [&str; 3] = ["velodyne_vlp16", "octomap_scan", "ouster_os1_128"];
