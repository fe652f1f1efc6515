//! Shared helpers for Canopy's end-to-end tests: where the real recordings are, and how to
//! run OctoMap's own tools for parity checks.

use std::path::{Path, PathBuf};
use std::process::Command;

/// The shared recordings folder (`../shared/data` beside the checkout).
pub fn data_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared/data")
}

/// The recordings every parity test runs on.
pub const RECORDINGS: [&str; 3] = ["velodyne_vlp16", "octomap_scan", "ouster_os1_128"];

/// Runs OctoMap's `graph2tree -i <graph> -o <dir>/ref.bt -res <res>`, which writes `ref.bt`
/// (max-likelihood) and `ref.bt.ot` (full log-odds) into `dir`.
///
/// Panics with an install hint when `graph2tree` (Debian `octomap-tools`) is missing.
pub fn graph2tree(graph: &Path, dir: &Path, resolution: f64) -> (PathBuf, PathBuf) {
    let bt = dir.join("ref.bt");
    let out = Command::new("graph2tree")
        .arg("-i")
        .arg(graph)
        .arg("-o")
        .arg(&bt)
        .arg("-res")
        .arg(resolution.to_string())
        .output()
        .expect("graph2tree not found: apt-get install -y octomap-tools");
    assert!(
        out.status.success(),
        "graph2tree failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let ot = dir.join("ref.bt.ot");
    assert!(ot.exists(), "graph2tree wrote no {}", ot.display());
    (bt, ot)
}

/// A workspace binary built beside the running test executable (`target/<profile>/<name>`).
/// Cargo gives a test only its own crate's binaries; `cargo test --workspace` builds the
/// others (for their crates' own tests) before any test runs.
///
/// Panics, saying how to build it, when it is missing.
pub fn workspace_binary(name: &str, package: &str) -> PathBuf {
    let exe = std::env::current_exe().expect("test executable");
    // target/<profile>/deps/<test>-<hash> -> target/<profile>/<name>
    let dir = exe
        .parent()
        .and_then(Path::parent)
        .expect("target directory");
    let bin = dir.join(format!("{name}{}", std::env::consts::EXE_SUFFIX));
    assert!(
        bin.exists(),
        "{} is missing: run the tests with `cargo test --workspace` (or build it with \
         `cargo build -p {package} --bin {name}` in the same profile)",
        bin.display()
    );
    bin
}
