//! The ROS 2 node's tests' support: `canopy-ros2` as a child process, and the other side
//! of DDS, Eclipse Cyclone DDS's Python binding (`cyclonedds` from PyPI in
//! `target/ros-venv`, made here when missing), running `tests/ros2/peer.py`.

// Test support: a failure panics, naming the step.
#![allow(clippy::unwrap_used, clippy::missing_panics_doc)]

use std::io::{Read as _, Write as _};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::OnceLock;

use crate::{workspace_binary, Process};

/// The `cyclonedds` release the tests use.
pub const CYCLONEDDS: &str = "cyclonedds==11.0.1";

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// `target/ros-venv/bin/python`, with `cyclonedds` installed (made once per test run).
pub fn ros_python() -> PathBuf {
    static PYTHON: OnceLock<PathBuf> = OnceLock::new();
    PYTHON
        .get_or_init(|| {
            let venv = root().join("target").join("ros-venv");
            let python = venv.join("bin").join("python");
            let has = |python: &Path| {
                Command::new(python)
                    .args(["-c", "import cyclonedds"])
                    .output()
                    .is_ok_and(|o| o.status.success())
            };
            if !has(&python) {
                let run = |what: &str, c: &mut Command| {
                    let out = c.output().unwrap_or_else(|e| panic!("{what}: {e}"));
                    assert!(
                        out.status.success(),
                        "{what}: {}",
                        String::from_utf8_lossy(&out.stderr)
                    );
                };
                run(
                    "python3 -m venv target/ros-venv",
                    Command::new("python3").args(["-m", "venv"]).arg(&venv),
                );
                run(
                    "pip install cyclonedds",
                    Command::new(&python).args(["-m", "pip", "install", "--quiet", CYCLONEDDS]),
                );
            }
            python
        })
        .clone()
}

/// `tests/ros2/peer.py` with `args`, in ROS domain `domain` with rmw_cyclonedds's service
/// mapping; waits for it and returns its output.
pub fn peer(domain: u16, args: &[&str]) -> Output {
    Command::new(ros_python())
        .arg(root().join("tests").join("ros2").join("peer.py"))
        .args(args)
        .env("ROS_DOMAIN_ID", domain.to_string())
        .output()
        .expect("run peer.py")
}

/// [`peer`] started, not waited for (a listener beside a player); killed when dropped.
pub fn peer_spawn(domain: u16, args: &[&str]) -> Peer {
    let child = Command::new(ros_python())
        .arg(root().join("tests").join("ros2").join("peer.py"))
        .args(args)
        .env("ROS_DOMAIN_ID", domain.to_string())
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .expect("start peer.py");
    Peer(child)
}

/// A running `peer.py`; dropping it kills it.
#[derive(Debug)]
pub struct Peer(pub std::process::Child);

impl Drop for Peer {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// A running `canopy-ros2` (killed when dropped, as [`Process`] is).
#[derive(Debug)]
pub struct RosNode {
    /// The process and its output; `url` is the in-process server's (none with `--server`).
    pub process: Process,
    /// `ADDR` of its metrics.
    pub metrics: String,
}

impl RosNode {
    /// Starts `canopy-ros2 --metrics-listen 127.0.0.1:0 <args>` in ROS domain `domain`
    /// (rmw_cyclonedds's service mapping) and waits until its DDS entities exist.
    pub fn start(domain: u16, args: &[&str]) -> RosNode {
        RosNode::start_with_rmw(domain, "rmw_cyclonedds_cpp", args)
    }

    /// [`RosNode::start`] with `RMW_IMPLEMENTATION=rmw` (`rmw_fastrtps_cpp`: the "enhanced"
    /// service mapping).
    pub fn start_with_rmw(domain: u16, rmw: &str, args: &[&str]) -> RosNode {
        let mut command = Command::new(workspace_binary("canopy-ros2", "canopy-ros2"));
        command
            .args(["--metrics-listen", "127.0.0.1:0"])
            .args(args)
            .env("ROS_DOMAIN_ID", domain.to_string())
            .env("RMW_IMPLEMENTATION", rmw);
        let (mut process, metrics) = Process::spawn(command, "metrics on ");
        if let Some(addr) = process
            .output()
            .lines()
            .find_map(|l| l.strip_prefix("listening on "))
        {
            process.url = format!("http://{}", addr.trim());
        }
        RosNode { process, metrics }
    }

    /// The metrics page.
    pub fn scrape(&self) -> String {
        let mut s = std::net::TcpStream::connect(&self.metrics).unwrap();
        s.write_all(b"GET /metrics HTTP/1.1\r\nHost: x\r\n\r\n")
            .unwrap();
        let mut text = String::new();
        s.read_to_string(&mut text).unwrap();
        text
    }

    /// A counter's value on the metrics page (0 when absent); `name` with its labels.
    pub fn counter(&self, name: &str) -> u64 {
        let page = self.scrape();
        page.lines()
            .find_map(|l| l.strip_prefix(name)?.strip_prefix(' ')?.trim().parse().ok())
            .unwrap_or(0)
    }

    /// SIGINT, then waits (up to 20 s) for it to exit; returns its `summary:` line.
    pub fn stop(&mut self) -> String {
        crate::signal(self.process.child.id(), "INT");
        for _ in 0..200 {
            if self.process.child.try_wait().unwrap().is_some() {
                break;
            }
            std::thread::sleep(std::time::Duration::from_millis(100));
        }
        // Give the reader threads a moment to take the last lines.
        std::thread::sleep(std::time::Duration::from_millis(200));
        let out = self.process.output();
        out.lines()
            .find_map(|l| l.strip_prefix("summary: "))
            .unwrap_or_else(|| panic!("canopy-ros2 printed no summary; output:\n{out}"))
            .to_owned()
    }
}

/// The number after `key` in a node's summary line (`clouds received 80, ingested 78, ..`).
pub fn summary_count(summary: &str, key: &str) -> u64 {
    let at = summary
        .find(key)
        .unwrap_or_else(|| panic!("no {key:?} in the summary: {summary}"));
    summary[at + key.len()..]
        .chars()
        .take_while(char::is_ascii_digit)
        .collect::<String>()
        .parse()
        .unwrap_or_else(|_| panic!("no number after {key:?} in the summary: {summary}"))
}
