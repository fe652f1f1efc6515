//! Shared helpers for Canopy's end-to-end tests, the one home of test support: where the
//! real recordings are, how to run OctoMap's own tools for parity checks, servers that stop
//! on drop, in the test's process ([`Server`]) or as child processes ([`Process`]), NATS
//! clusters that stop on drop ([`Nats`]), frames split from a recording and the engine fed them
//! ([`parts`], [`stream_frame`], [`engine_ot_of`]), and, for the fault-injection test, TCP
//! proxies and the history checker; the ROS 2 node and its DDS peer in Python ([`ros2`]).

use std::ffi::OsStr;
use std::path::{Path, PathBuf};
use std::process::Command;

mod embedded;
mod frames;
mod process;
pub mod ros2;

pub use canopy_server::replica::testing::{Nats, NatsBinary};
pub use embedded::{bounded, on_server, Server};
pub use frames::{
    apply_frame, apply_scan, connect, engine_map, engine_ot_of, parts, stream_frame,
    POINTS_PER_FRAME,
};
pub use process::Process;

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
/// others before any test runs, but only those of crates with integration tests of their
/// own (which is why `client/ros2` has `tests/cli.rs`).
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

/// Sends `signal` (`STOP`, `CONT`, `KILL`, ..) to process `pid` with `kill(1)` (the
/// workspace forbids `unsafe`, so no libc).
///
/// # Panics
/// When `kill` cannot be run or fails (e.g. no such process).
pub fn signal(pid: u32, signal: &str) {
    let status = Command::new("kill")
        .arg(format!("-{signal}"))
        .arg(pid.to_string())
        .status()
        .expect("run kill");
    assert!(status.success(), "kill -{signal} {pid}: {status}");
}

pub use history::{check, FrameLabel, Outcome, Read, StoredFrame, Verdict, Write};
pub use proxy::{Proxy, ProxyMode};

/// A TCP proxy on 127.0.0.1 that passes, cuts or delays what goes through it: the network
/// faults of the fault-injection tests.
pub mod proxy {
    use std::net::SocketAddr;
    use std::sync::{Arc, Mutex};
    use std::time::Duration;

    use tokio::io::{AsyncReadExt as _, AsyncWriteExt as _};
    use tokio::net::tcp::{OwnedReadHalf, OwnedWriteHalf};
    use tokio::net::{TcpListener, TcpStream};
    use tokio::sync::watch;

    /// What a [`Proxy`] does with its connections.
    #[derive(Debug, Clone, Copy, PartialEq, Eq)]
    pub enum ProxyMode {
        /// Forwards bytes both ways as they come.
        Pass,
        /// Closes every connection and every new one as soon as it is accepted.
        Cut,
        /// Holds each chunk read this long before forwarding it.
        Delay(Duration),
    }

    /// Forwards every connection made to [`Proxy::addr`] to its target, in the mode set.
    /// Runs on the Tokio runtime it was started on; dropping it closes its listener and
    /// every connection through it.
    #[derive(Debug)]
    pub struct Proxy {
        addr: SocketAddr,
        mode: watch::Sender<ProxyMode>,
        target: Arc<Mutex<SocketAddr>>,
        accept: tokio::task::JoinHandle<()>,
    }

    /// How long a connection to the target may take before the client's is closed.
    const CONNECT_TIMEOUT: Duration = Duration::from_secs(2);
    /// The largest chunk read and forwarded at once.
    const CHUNK_BYTES: usize = 64 * 1024;

    impl Proxy {
        /// Listens on `127.0.0.1:0` and forwards to `target`, in [`ProxyMode::Pass`].
        ///
        /// # Errors
        /// When no port can be bound.
        pub async fn start(target: SocketAddr) -> std::io::Result<Proxy> {
            let listener = TcpListener::bind("127.0.0.1:0").await?;
            let addr = listener.local_addr()?;
            let (mode, rx) = watch::channel(ProxyMode::Pass);
            let target = Arc::new(Mutex::new(target));
            let accept = tokio::spawn(accept_loop(listener, rx, Arc::clone(&target)));
            Ok(Proxy {
                addr,
                mode,
                target,
                accept,
            })
        }

        /// Where clients connect.
        pub fn addr(&self) -> SocketAddr {
            self.addr
        }

        /// The mode now.
        pub fn mode(&self) -> ProxyMode {
            *self.mode.borrow()
        }

        /// Sets the mode: [`ProxyMode::Cut`] closes every open connection at once; a delay
        /// applies to the next chunk of every connection.
        pub fn set_mode(&self, mode: ProxyMode) {
            self.mode.send_replace(mode);
        }

        /// New connections go to `target` (open ones stay where they are).
        pub fn set_target(&self, target: SocketAddr) {
            *self
                .target
                .lock()
                .unwrap_or_else(std::sync::PoisonError::into_inner) = target;
        }
    }

    impl Drop for Proxy {
        fn drop(&mut self) {
            // The connections end when the mode's sender goes (with this proxy).
            self.accept.abort();
        }
    }

    async fn accept_loop(
        listener: TcpListener,
        mode: watch::Receiver<ProxyMode>,
        target: Arc<Mutex<SocketAddr>>,
    ) {
        loop {
            let client = match listener.accept().await {
                Ok((client, _)) => client,
                Err(_) => {
                    tokio::time::sleep(Duration::from_millis(10)).await;
                    continue;
                }
            };
            if *mode.borrow() == ProxyMode::Cut {
                continue; // dropped: closed
            }
            let to = *target
                .lock()
                .unwrap_or_else(std::sync::PoisonError::into_inner);
            let mut mode = mode.clone();
            tokio::spawn(async move {
                let connect = tokio::time::timeout(CONNECT_TIMEOUT, TcpStream::connect(to));
                let Some(Ok(Ok(upstream))) = unless_cut(&mut mode, connect).await else {
                    return;
                };
                let _ = client.set_nodelay(true);
                let _ = upstream.set_nodelay(true);
                let (client_read, client_write) = client.into_split();
                let (upstream_read, upstream_write) = upstream.into_split();
                tokio::join!(
                    pump(client_read, upstream_write, mode.clone()),
                    pump(upstream_read, client_write, mode)
                );
            });
        }
    }

    /// Copies `from` to `to` chunk by chunk in the current mode, until either end closes
    /// or the proxy cuts or goes away.
    async fn pump(
        mut from: OwnedReadHalf,
        mut to: OwnedWriteHalf,
        mut mode: watch::Receiver<ProxyMode>,
    ) {
        let mut buf = vec![0u8; CHUNK_BYTES];
        loop {
            let n = match unless_cut(&mut mode, from.read(&mut buf)).await {
                Some(Ok(n)) if n > 0 => n,
                // End of stream: pass it on, and let the other direction finish.
                Some(_) => {
                    let _ = to.shutdown().await;
                    return;
                }
                None => return,
            };
            let current = *mode.borrow();
            if let ProxyMode::Delay(d) = current {
                if unless_cut(&mut mode, tokio::time::sleep(d)).await.is_none() {
                    return;
                }
            }
            match unless_cut(&mut mode, to.write_all(&buf[..n])).await {
                Some(Ok(())) => {}
                _ => return,
            }
        }
    }

    /// `f`'s output, or `None` once the mode turns to [`ProxyMode::Cut`] (or the proxy is
    /// dropped) first.
    async fn unless_cut<F: std::future::Future>(
        mode: &mut watch::Receiver<ProxyMode>,
        f: F,
    ) -> Option<F::Output> {
        if *mode.borrow_and_update() == ProxyMode::Cut {
            return None;
        }
        let mut f = std::pin::pin!(f);
        loop {
            tokio::select! {
                out = &mut f => return Some(out),
                changed = mode.changed() => {
                    if changed.is_err() || *mode.borrow_and_update() == ProxyMode::Cut {
                        return None;
                    }
                }
            }
        }
    }
}

/// A recorded history of writes and reads against a replicated log, and the checker of what
/// the log must hold afterwards (in the manner of Jepsen: operations with their outcomes,
/// checked against the final state).
pub mod history {
    use std::collections::{BTreeMap, HashMap};
    use std::fmt;

    /// A frame as its writer labelled it: sensor id and sequence, unique per frame sent.
    #[derive(Debug, Clone, PartialEq, Eq, Hash, PartialOrd, Ord)]
    pub struct FrameLabel {
        pub sensor: String,
        pub sequence: u64,
    }

    impl fmt::Display for FrameLabel {
        fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
            write!(f, "{}#{}", self.sensor, self.sequence)
        }
    }

    /// How a write ended, as its client saw it.
    #[derive(Debug, Clone, PartialEq)]
    pub enum Outcome {
        /// Acknowledged at this map version.
        Acked { version: u64 },
        /// The server answered the call with an error status: not acknowledged (the frame
        /// may still have been stored, e.g. when the publish ack was lost).
        Refused { status: String },
        /// No answer either way (a connection broke with the frame in flight, or it was
        /// never sent).
        Unknown { why: String },
    }

    /// One frame written, from the call that sent it to its outcome.
    #[derive(Debug, Clone)]
    pub struct Write {
        pub writer: usize,
        pub frame: FrameLabel,
        /// Seconds since the history's start.
        pub invoked_s: f64,
        pub completed_s: f64,
        pub outcome: Outcome,
        /// A quorum of the log's servers was up and connected from the call's start to
        /// its end (as the fault injector knows it).
        pub quorum_up: bool,
    }

    /// One read with a floor on the map version.
    #[derive(Debug, Clone)]
    pub struct Read {
        pub reader: usize,
        /// The replica asked.
        pub replica: usize,
        /// The floor sent (`min_map_version`): a version acknowledged before the read.
        pub min_version: u64,
        pub invoked_s: f64,
        pub completed_s: f64,
        /// The version the answer came from, or the error.
        pub outcome: Result<u64, String>,
    }

    /// A frame found in the log.
    #[derive(Debug, Clone, PartialEq, Eq)]
    pub struct StoredFrame {
        /// Its position (the map version after it).
        pub version: u64,
        pub frame: FrameLabel,
        /// Its idempotency key, as text, if it has one.
        pub key: Option<String>,
    }

    /// What [`check`] found. [`Verdict::is_valid`] when every list of violations is empty.
    #[derive(Debug, Clone, Default)]
    pub struct Verdict {
        /// Acknowledged frames not in the log: (frame, acknowledged version).
        pub lost: Vec<(FrameLabel, u64)>,
        /// Frames in the log more than once: (frame, versions).
        pub duplicated: Vec<(FrameLabel, Vec<u64>)>,
        /// Keys in the log more than once: (key, versions).
        pub duplicate_keys: Vec<(String, Vec<u64>)>,
        /// Acknowledged frames stored at another version than the one acknowledged:
        /// (frame, acknowledged, stored).
        pub misplaced: Vec<(FrameLabel, u64, u64)>,
        /// Frames in the log that no writer sent.
        pub foreign: Vec<StoredFrame>,
        /// Reads answered from a state older than their floor.
        pub stale_reads: Vec<Read>,
        pub writes: usize,
        pub acked: usize,
        pub refused: usize,
        /// Refused while a quorum was up.
        pub refused_with_quorum: usize,
        pub unknown: usize,
        /// Refused or unknown frames that are in the log nonetheless.
        pub unacked_but_stored: usize,
        pub stored: usize,
        pub reads: usize,
        pub reads_failed: usize,
        /// The first few refusal statuses with a quorum up, for the report.
        pub refusals_with_quorum: Vec<String>,
    }

    impl Verdict {
        /// No acknowledged frame lost or misplaced, none stored twice, no foreign frame,
        /// no stale read.
        pub fn is_valid(&self) -> bool {
            self.lost.is_empty()
                && self.duplicated.is_empty()
                && self.duplicate_keys.is_empty()
                && self.misplaced.is_empty()
                && self.foreign.is_empty()
                && self.stale_reads.is_empty()
        }
    }

    impl fmt::Display for Verdict {
        fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
            writeln!(
                f,
                "writes {}: acked {}, refused {} ({} with a quorum up), unknown {}; \
                 stored {} ({} of them unacknowledged)",
                self.writes,
                self.acked,
                self.refused,
                self.refused_with_quorum,
                self.unknown,
                self.stored,
                self.unacked_but_stored
            )?;
            writeln!(f, "reads {}: failed {}", self.reads, self.reads_failed)?;
            writeln!(
                f,
                "violations: lost {}, duplicated {}, duplicate keys {}, misplaced {}, \
                 foreign {}, stale reads {}",
                self.lost.len(),
                self.duplicated.len(),
                self.duplicate_keys.len(),
                self.misplaced.len(),
                self.foreign.len(),
                self.stale_reads.len()
            )?;
            let few = |n: usize| n.min(10);
            for (frame, v) in &self.lost[..few(self.lost.len())] {
                writeln!(f, "  lost: {frame} acknowledged at {v}")?;
            }
            for (frame, vs) in &self.duplicated[..few(self.duplicated.len())] {
                writeln!(f, "  duplicated: {frame} at {vs:?}")?;
            }
            for (key, vs) in &self.duplicate_keys[..few(self.duplicate_keys.len())] {
                writeln!(f, "  duplicate key: {key} at {vs:?}")?;
            }
            for (frame, acked, stored) in &self.misplaced[..few(self.misplaced.len())] {
                writeln!(
                    f,
                    "  misplaced: {frame} acknowledged at {acked}, stored at {stored}"
                )?;
            }
            for s in &self.foreign[..few(self.foreign.len())] {
                writeln!(f, "  foreign: {} at {}", s.frame, s.version)?;
            }
            for r in &self.stale_reads[..few(self.stale_reads.len())] {
                writeln!(f, "  stale read: {r:?}")?;
            }
            for s in &self.refusals_with_quorum {
                writeln!(f, "  refused with a quorum up: {s}")?;
            }
            Ok(())
        }
    }

    /// Checks a history against the log it left (`stored`, every frame in the log):
    /// every acknowledged frame is in it exactly once, at the version acknowledged; no
    /// frame (and no key) is in it twice; every frame in it was sent by a writer; every
    /// read with a floor `v` was answered at a version ≥ v.
    pub fn check(writes: &[Write], reads: &[Read], stored: &[StoredFrame]) -> Verdict {
        let mut v = Verdict {
            writes: writes.len(),
            stored: stored.len(),
            reads: reads.len(),
            ..Verdict::default()
        };
        let mut at: BTreeMap<&FrameLabel, Vec<u64>> = BTreeMap::new();
        let mut keys: BTreeMap<&str, Vec<u64>> = BTreeMap::new();
        for s in stored {
            at.entry(&s.frame).or_default().push(s.version);
            if let Some(k) = &s.key {
                keys.entry(k).or_default().push(s.version);
            }
        }
        let sent: HashMap<&FrameLabel, &Write> = writes.iter().map(|w| (&w.frame, w)).collect();
        for w in writes {
            let versions = at.get(&w.frame).map_or(&[][..], Vec::as_slice);
            match &w.outcome {
                Outcome::Acked { version } => {
                    v.acked += 1;
                    match versions {
                        [] => v.lost.push((w.frame.clone(), *version)),
                        [stored] if stored != version => {
                            v.misplaced.push((w.frame.clone(), *version, *stored));
                        }
                        _ => {}
                    }
                }
                Outcome::Refused { status } => {
                    v.refused += 1;
                    if w.quorum_up {
                        v.refused_with_quorum += 1;
                        if v.refusals_with_quorum.len() < 5 {
                            v.refusals_with_quorum
                                .push(format!("{} at {:.1} s: {status}", w.frame, w.completed_s));
                        }
                    }
                }
                Outcome::Unknown { .. } => v.unknown += 1,
            }
            if !matches!(w.outcome, Outcome::Acked { .. }) && !versions.is_empty() {
                v.unacked_but_stored += 1;
            }
        }
        for (frame, versions) in &at {
            if versions.len() > 1 {
                v.duplicated.push(((*frame).clone(), versions.clone()));
            }
        }
        for (key, versions) in keys {
            if versions.len() > 1 {
                v.duplicate_keys.push((key.to_owned(), versions));
            }
        }
        v.foreign = stored
            .iter()
            .filter(|s| !sent.contains_key(&s.frame))
            .cloned()
            .collect();
        for r in reads {
            match r.outcome {
                Ok(seen) if seen < r.min_version => v.stale_reads.push(r.clone()),
                Ok(_) => {}
                Err(_) => v.reads_failed += 1,
            }
        }
        v
    }

    #[cfg(test)]
    mod tests {
        use super::*;

        fn label(s: &str, n: u64) -> FrameLabel {
            FrameLabel {
                sensor: s.into(),
                sequence: n,
            }
        }

        fn write(n: u64, outcome: Outcome) -> Write {
            Write {
                writer: 0,
                frame: label("w", n),
                invoked_s: 0.0,
                completed_s: 0.0,
                outcome,
                quorum_up: true,
            }
        }

        fn stored(version: u64, n: u64, key: &str) -> StoredFrame {
            StoredFrame {
                version,
                frame: label("w", n),
                key: Some(key.into()),
            }
        }

        /// The checker can fail: each violation it looks for is found.
        #[test]
        fn the_checker_finds_every_kind_of_violation() {
            let acked = |v| Outcome::Acked { version: v };
            let ok = check(
                &[write(0, acked(1)), write(1, acked(2))],
                &[],
                &[stored(1, 0, "a"), stored(2, 1, "b")],
            );
            assert!(ok.is_valid(), "{ok}");
            let lost = check(&[write(0, acked(1))], &[], &[]);
            assert_eq!(lost.lost.len(), 1, "{lost}");
            let twice = check(
                &[write(0, acked(1))],
                &[],
                &[stored(1, 0, "a"), stored(2, 0, "b")],
            );
            assert_eq!(twice.duplicated.len(), 1, "{twice}");
            let key = check(
                &[write(0, acked(1)), write(1, acked(2))],
                &[],
                &[stored(1, 0, "a"), stored(2, 1, "a")],
            );
            assert_eq!(key.duplicate_keys.len(), 1, "{key}");
            let moved = check(&[write(0, acked(2))], &[], &[stored(1, 0, "a")]);
            assert_eq!(moved.misplaced.len(), 1, "{moved}");
            let foreign = check(&[], &[], &[stored(1, 7, "a")]);
            assert_eq!(foreign.foreign.len(), 1, "{foreign}");
            let read = Read {
                reader: 0,
                replica: 0,
                min_version: 5,
                invoked_s: 0.0,
                completed_s: 0.0,
                outcome: Ok(4),
            };
            let stale = check(&[], &[read], &[]);
            assert_eq!(stale.stale_reads.len(), 1, "{stale}");
            let refused = check(
                &[write(0, Outcome::Refused { status: "x".into() })],
                &[],
                &[stored(1, 0, "a")],
            );
            assert!(refused.is_valid(), "{refused}");
            assert_eq!(
                (refused.refused_with_quorum, refused.unacked_but_stored),
                (1, 1)
            );
        }
    }
}
