//! `canopy-server serve` as a child process of a test: started on a free port, its output
//! kept, killed when dropped.

// Test support: a failure panics, naming the step.
#![allow(clippy::unwrap_used, clippy::missing_panics_doc)]

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use crate::workspace_binary;

fn server_binary() -> PathBuf {
    workspace_binary("canopy-server", "canopy-server")
}

/// A running `canopy-server serve` and everything it printed so far. Dropping it kills the
/// process (SIGKILL) and reaps it, so a test that fails stops its servers too.
pub struct Process {
    /// The process.
    pub child: Child,
    /// `http://ADDR`, the address it printed.
    pub url: String,
    output: Arc<Mutex<Vec<String>>>,
}

impl std::fmt::Debug for Process {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Process")
            .field("pid", &self.child.id())
            .field("url", &self.url)
            .finish_non_exhaustive()
    }
}

impl Process {
    /// Starts `serve --listen 127.0.0.1:0 --data-dir <dir> --durability wal <extra>` and
    /// waits for its `listening on ADDR` line.
    pub fn start(dir: &Path, extra: &[&str]) -> Process {
        let mut args = vec!["--data-dir".to_owned(), dir.display().to_string()];
        args.extend(["--durability", "wal"].map(String::from));
        args.extend(extra.iter().map(|s| s.to_string()));
        Process::serve(&args)
    }

    /// Starts `serve --listen 127.0.0.1:0 <args>` and waits for its `listening on ADDR`
    /// line.
    pub fn serve(args: &[String]) -> Process {
        Process::serve_on("127.0.0.1:0", args)
    }

    /// Starts `serve --listen <listen> <args>` (e.g. the address of a process it replaces)
    /// and waits for its `listening on ADDR` line.
    pub fn serve_on(listen: &str, args: &[String]) -> Process {
        let mut child = Command::new(server_binary())
            .args(["serve", "--listen", listen])
            .args(args)
            .env("RUST_LOG", "info")
            .env("NO_COLOR", "1")
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .expect("start canopy-server");
        let output = Arc::new(Mutex::new(Vec::new()));
        let (addr_tx, addr_rx) = std::sync::mpsc::channel();
        let stdout = child.stdout.take().unwrap();
        let stderr = child.stderr.take().unwrap();
        for (pipe, tx) in [
            (
                Box::new(stdout) as Box<dyn std::io::Read + Send>,
                Some(addr_tx),
            ),
            (Box::new(stderr), None),
        ] {
            let output = Arc::clone(&output);
            std::thread::spawn(move || {
                for line in BufReader::new(pipe).lines() {
                    let Ok(line) = line else { break };
                    if let (Some(tx), Some(addr)) = (&tx, line.strip_prefix("listening on ")) {
                        let _ = tx.send(addr.trim().to_owned());
                    }
                    output.lock().unwrap().push(line);
                }
            });
        }
        let addr = match addr_rx.recv_timeout(Duration::from_secs(30)) {
            Ok(addr) => addr,
            Err(_) => {
                let _ = child.kill();
                let status = child.wait();
                panic!(
                    "canopy-server printed no `listening on` line ({status:?}); output:\n{}",
                    output.lock().unwrap().join("\n")
                );
            }
        };
        Process {
            child,
            url: format!("http://{addr}"),
            output,
        }
    }

    /// SIGKILL (`Child::kill`), then reap.
    pub fn kill(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }

    /// Everything the process printed so far, stdout and stderr, a line each.
    pub fn output(&self) -> String {
        self.output.lock().unwrap().join("\n")
    }
}

impl Drop for Process {
    fn drop(&mut self) {
        self.kill();
    }
}
