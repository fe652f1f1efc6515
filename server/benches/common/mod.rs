//! What the benches share: medians, the note on the machine that ran them, and an
//! in-process server.

// Each bench compiles this module on its own and uses only part of it.
#![allow(dead_code)]

use canopy_server::service::{serve, ServiceConfig};

/// The options of the benches that drive a load: `--quick`, `--duration S`, `--only PART`,
/// and for diagnosis `--writers N --rate HZ --readers M` (overrides of the load; the
/// results file is then not written).
pub struct Args {
    pub quick: bool,
    pub duration: Option<f64>,
    pub only: Option<String>,
    pub writers: Option<usize>,
    pub rate_hz: Option<f64>,
    pub readers: Option<usize>,
}

/// [`Args`] from the command line.
pub fn args() -> Args {
    let a: Vec<String> = std::env::args().collect();
    let value = |name: &str| {
        a.iter()
            .position(|s| s == name)
            .and_then(|i| a.get(i + 1).cloned())
    };
    Args {
        quick: a.iter().any(|s| s == "--quick"),
        duration: value("--duration").map(|s| s.parse().expect("--duration takes seconds")),
        only: value("--only"),
        writers: value("--writers").map(|s| s.parse().expect("--writers takes a count")),
        rate_hz: value("--rate").map(|s| s.parse().expect("--rate takes Hz")),
        readers: value("--readers").map(|s| s.parse().expect("--readers takes a count")),
    }
}

/// Median of the figures (NaN for none).
pub fn median(v: &[f64]) -> f64 {
    let mut v = v.to_vec();
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n == 0 {
        f64::NAN
    } else if n % 2 == 1 {
        v[n / 2]
    } else {
        (v[n / 2 - 1] + v[n / 2]) / 2.0
    }
}

/// "N cores (CPU model)" of this machine.
pub fn machine() -> String {
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split(':').nth(1))
                .map(|m| m.trim().to_owned())
        })
        .unwrap_or_else(|| "unknown CPU".into());
    let cores = std::thread::available_parallelism().map_or(0, std::num::NonZero::get);
    format!("{cores} cores ({cpu})")
}

/// An in-process server on 127.0.0.1:0, on its own runtime; stops when dropped.
pub struct Server {
    pub url: String,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Server {
    pub fn start(config: ServiceConfig) -> Server {
        let (addr_tx, addr_rx) = std::sync::mpsc::channel();
        let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
        let thread = std::thread::spawn(move || {
            let rt = tokio::runtime::Runtime::new().expect("server runtime");
            rt.block_on(async move {
                let listener = tokio::net::TcpListener::bind("127.0.0.1:0")
                    .await
                    .expect("bind 127.0.0.1:0");
                addr_tx
                    .send(listener.local_addr().expect("local address"))
                    .expect("send address");
                serve(listener, config, async {
                    let _ = stopped.await;
                })
                .await
                .expect("serve");
            });
        });
        let addr = addr_rx.recv().expect("server address");
        let url = format!("http://{addr}");
        // The map is recovered after the port opens (at once without a data directory).
        tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .expect("client runtime")
            .block_on(async {
                let client = canopy_client::MapClient::connect(&url)
                    .await
                    .expect("connect");
                client
                    .wait_until_serving(std::time::Duration::from_secs(60))
                    .await
                    .expect("server ready");
            });
        Server {
            url,
            stop: Some(stop),
            thread: Some(thread),
        }
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
        if let Some(thread) = self.thread.take() {
            let _ = thread.join();
        }
    }
}
