//! Shared helpers for Canopy's end-to-end tests: where the real recordings are, and how to
//! run OctoMap's own tools for parity checks.

use std::ffi::OsStr;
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
    let res = resolution.to_string();
    octomap_tool(
        "graph2tree",
        &[
            "-i".as_ref(),
            graph.as_ref(),
            "-o".as_ref(),
            bt.as_ref(),
            "-res".as_ref(),
            res.as_ref(),
        ],
    );
    let ot = dir.join("ref.bt.ot");
    assert!(ot.exists(), "graph2tree wrote no {}", ot.display());
    (bt, ot)
}

/// Runs one of OctoMap's tools (Debian `octomap-tools`) with `args` and returns what it
/// printed on stdout.
///
/// Panics with an install hint when the tool is missing, and with its stderr when it fails.
pub fn octomap_tool(tool: &str, args: &[&OsStr]) -> String {
    let out = Command::new(tool)
        .args(args)
        .output()
        .unwrap_or_else(|e| panic!("{tool}: {e} (apt-get install -y octomap-tools)"));
    assert!(
        out.status.success(),
        "{tool} {args:?} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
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
