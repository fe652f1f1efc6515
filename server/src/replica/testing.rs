//! Test support, not public API: real `nats-server` processes with JetStream (one node or a
//! cluster on 127.0.0.1), for the replication tests and benches. Needs Debian's
//! `nats-server` on the PATH.

use std::net::TcpListener;
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// One NATS node: its process (while running), client port and cluster port.
#[derive(Debug)]
pub struct NatsNode {
    child: Option<Child>,
    name: String,
    port: u16,
    cluster_port: u16,
    store_dir: PathBuf,
    routes: Vec<u16>,
}

impl NatsNode {
    /// Starts the node (again, after [`NatsNode::kill`]: same ports, same store) and
    /// waits until it accepts connections.
    ///
    /// # Panics
    /// When `nats-server` cannot be started or does not listen within 10 s.
    pub fn start(&mut self) {
        let mut cmd = Command::new("nats-server");
        cmd.args(["-js", "-a", "127.0.0.1", "-n", &self.name])
            .args(["-p", &self.port.to_string(), "-sd"])
            .arg(&self.store_dir)
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::null());
        if !self.routes.is_empty() {
            let routes: Vec<String> = self
                .routes
                .iter()
                .map(|p| format!("nats://127.0.0.1:{p}"))
                .collect();
            cmd.args(["--cluster_name", "canopy-test", "--cluster"])
                .arg(format!("nats://127.0.0.1:{}", self.cluster_port))
                .args(["--routes", &routes.join(",")]);
        }
        let child = cmd
            .spawn()
            .unwrap_or_else(|e| panic!("start nats-server (apt-get install nats-server): {e}"));
        self.child = Some(child);
        let deadline = Instant::now() + Duration::from_secs(10);
        while std::net::TcpStream::connect(("127.0.0.1", self.port)).is_err() {
            assert!(
                Instant::now() < deadline,
                "nats-server {} did not listen",
                self.name
            );
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    /// SIGKILL, then reap.
    pub fn kill(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }

    /// `nats://127.0.0.1:PORT`.
    pub fn url(&self) -> String {
        format!("nats://127.0.0.1:{}", self.port)
    }
}

impl Drop for NatsNode {
    fn drop(&mut self) {
        self.kill();
    }
}

/// One NATS node or a cluster, with JetStream, its stores in a temporary directory.
#[derive(Debug)]
pub struct Nats {
    pub nodes: Vec<NatsNode>,
    _dir: tempfile::TempDir,
}

impl Nats {
    /// Starts `n` nodes (`n > 1`: a cluster, every node routed to the others).
    ///
    /// # Panics
    /// As [`NatsNode::start`], or when no temporary directory or free port is to be had.
    pub fn start(n: usize) -> Nats {
        let dir = tempfile::tempdir().expect("a temporary directory");
        let ports: Vec<(u16, u16)> = (0..n).map(|_| (free_port(), free_port())).collect();
        let mut nodes: Vec<NatsNode> = (0..n)
            .map(|i| NatsNode {
                child: None,
                name: format!("n{i}"),
                port: ports[i].0,
                cluster_port: ports[i].1,
                store_dir: dir.path().join(format!("n{i}")),
                routes: (0..n).filter(|&j| j != i).map(|j| ports[j].1).collect(),
            })
            .collect();
        for node in &mut nodes {
            node.start();
        }
        Nats { nodes, _dir: dir }
    }

    /// Every node's URL.
    pub fn urls(&self) -> Vec<String> {
        self.nodes.iter().map(NatsNode::url).collect()
    }
}

fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .expect("a free port")
}
