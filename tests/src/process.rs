//! `canopy-server serve` (or another binary) as a child process of a test: started on a free
//! port, its output kept, killed when dropped.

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
        let mut command = Command::new(server_binary());
        command.args(["serve", "--listen", listen]).args(args);
        let (mut process, addr) = Process::spawn(command, "listening on ");
        process.url = format!("http://{addr}");
        process
    }

    /// Starts `command` (with `RUST_LOG=info`, `NO_COLOR=1`, output kept) and waits up to
    /// 30 s for a line starting with `ready`; returns the process (its `url` empty) and the
    /// rest of that line.
    pub fn spawn(mut command: Command, ready: &'static str) -> (Process, String) {
        let mut child = command
            .env("RUST_LOG", "info")
            .env("NO_COLOR", "1")
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap_or_else(|e| panic!("start {command:?}: {e}"));
        let output = Arc::new(Mutex::new(Vec::new()));
        let (ready_tx, ready_rx) = std::sync::mpsc::channel();
        let stdout = child.stdout.take().unwrap();
        let stderr = child.stderr.take().unwrap();
        for (pipe, tx) in [
            (
                Box::new(stdout) as Box<dyn std::io::Read + Send>,
                Some(ready_tx),
            ),
            (Box::new(stderr), None),
        ] {
            let output = Arc::clone(&output);
            std::thread::spawn(move || {
                for line in BufReader::new(pipe).lines() {
                    let Ok(line) = line else { break };
                    if let (Some(tx), Some(rest)) = (&tx, line.strip_prefix(ready)) {
                        let _ = tx.send(rest.trim().to_owned());
                    }
                    output.lock().unwrap().push(line);
                }
            });
        }
        let rest = match ready_rx.recv_timeout(Duration::from_secs(30)) {
            Ok(rest) => rest,
            Err(_) => {
                let _ = child.kill();
                let status = child.wait();
                panic!(
                    "{command:?} printed no `{ready}` line ({status:?}); output:\n{}",
                    output.lock().unwrap().join("\n")
                );
            }
        };
        let process = Process {
            child,
            url: String::new(),
            output,
        };
        (process, rest)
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
