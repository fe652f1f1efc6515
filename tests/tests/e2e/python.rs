//! The Python package (`client/python`) as a user installs it: a virtual environment under
//! `target/py-venv`, `pip install './client/python[test,bags,dev]'` from PyPI, then its
//! generated gRPC code checked against `proto/` and its pytest suite run against this build's
//! `canopy-server`. So `cargo test --workspace --release` runs the Python tests too.
//!
//! Needs `python3` with `venv` and `pip`, and PyPI (or a mirror pip is configured for).

use std::path::{Path, PathBuf};
use std::process::Command;

use canopy_tests::workspace_binary;

fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("repository root")
        .to_path_buf()
}

/// Runs `cmd`, failing the test with its output when it does not succeed.
fn run(what: &str, cmd: &mut Command) {
    let out = cmd
        .output()
        .unwrap_or_else(|e| panic!("{what}: cannot start: {e}"));
    assert!(
        out.status.success(),
        "{what} failed ({}):\n{}\n{}",
        out.status,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    println!("{what}:\n{}", String::from_utf8_lossy(&out.stdout));
}

#[test]
fn python_package_installs_matches_the_protos_and_passes_its_tests() {
    let root = repo_root();
    let server = workspace_binary("canopy-server", "canopy-server");
    let venv = root.join("target").join("py-venv");
    let python = venv.join("bin").join("python");
    if !python.exists() {
        run(
            "python3 -m venv",
            Command::new("python3").arg("-m").arg("venv").arg(&venv),
        );
    }
    run(
        "pip install client/python",
        Command::new(&python)
            .args(["-m", "pip", "install", "-q", "--disable-pip-version-check"])
            .arg(format!(
                "{}[test,bags,dev]",
                root.join("client/python").display()
            ))
            .current_dir(&root),
    );
    run(
        "generated code is current",
        Command::new(&python)
            .arg(root.join("client/python/scripts/generate.py"))
            .arg("--check")
            .current_dir(&root),
    );
    run(
        "pytest client/python/tests",
        Command::new(&python)
            .args(["-m", "pytest", "-q", "-p", "no:cacheprovider"])
            .arg(root.join("client/python/tests"))
            .env("CANOPY_SERVER", &server)
            .current_dir(&root),
    );
}
