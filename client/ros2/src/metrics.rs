//! What the node counts: clouds in, ingested and dropped (by reason), transforms, map
//! publications, and the latency from a cloud's publication to its acknowledgement, in
//! Prometheus's text format at `--metrics-listen`, and as one summary line when the node
//! stops.

use std::collections::VecDeque;
use std::fmt::Write as _;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use tokio::io::{AsyncReadExt as _, AsyncWriteExt as _};

/// Latencies kept for the quantiles (the most recent ones).
const KEPT_LATENCIES: usize = 100_000;

/// Why a cloud was dropped.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Dropped {
    /// Its CDR does not decode as a `PointCloud2`.
    Undecodable,
    /// Its fields and steps disagree with its data (no float x, y, z; a truncated buffer).
    Layout,
    /// More points than `max_points`.
    TooBig,
    /// No transform into the fixed frame within the timeout.
    NoTransform,
    /// A transform that cannot be a pose (a NaN or zero quaternion, a NaN translation, a tf
    /// loop).
    BadTransform,
    /// The server was slower than the sensor and the queue to it was full.
    QueueFull,
    /// The server failed the call the cloud was in, before acknowledging it.
    NotAcknowledged,
}

impl Dropped {
    const ALL: [Dropped; 7] = [
        Dropped::Undecodable,
        Dropped::Layout,
        Dropped::TooBig,
        Dropped::NoTransform,
        Dropped::BadTransform,
        Dropped::QueueFull,
        Dropped::NotAcknowledged,
    ];

    pub(crate) fn label(self) -> &'static str {
        match self {
            Dropped::Undecodable => "undecodable",
            Dropped::Layout => "layout",
            Dropped::TooBig => "too_big",
            Dropped::NoTransform => "no_transform",
            Dropped::BadTransform => "bad_transform",
            Dropped::QueueFull => "queue_full",
            Dropped::NotAcknowledged => "not_acknowledged",
        }
    }
}

/// The node's counters.
#[derive(Debug, Default)]
pub(crate) struct Metrics {
    pub(crate) clouds_received: AtomicU64,
    pub(crate) clouds_ingested: AtomicU64,
    dropped: [AtomicU64; Dropped::ALL.len()],
    pub(crate) points_nonfinite: AtomicU64,
    pub(crate) transforms_received: AtomicU64,
    pub(crate) transforms_refused: AtomicU64,
    pub(crate) tf_undecodable: AtomicU64,
    pub(crate) maps_published: AtomicU64,
    pub(crate) maps_not_published: AtomicU64,
    pub(crate) service_calls: AtomicU64,
    pub(crate) service_errors: AtomicU64,
    latencies: Mutex<VecDeque<Duration>>,
    latency_count: AtomicU64,
}

/// Nearest-rank quantile of sorted values.
fn quantile(sorted: &[Duration], q: f64) -> Option<Duration> {
    #[allow(
        clippy::cast_possible_truncation,
        clippy::cast_sign_loss,
        clippy::cast_precision_loss
    )]
    let rank = ((q * sorted.len() as f64).ceil() as usize).max(1);
    sorted.get(rank - 1).copied()
}

impl Metrics {
    pub(crate) fn count_drop(&self, why: Dropped) {
        if let Some(i) = Dropped::ALL.iter().position(|d| *d == why) {
            self.dropped[i].fetch_add(1, Ordering::Relaxed);
        }
    }

    pub(crate) fn dropped(&self, why: Dropped) -> u64 {
        Dropped::ALL
            .iter()
            .position(|d| *d == why)
            .map_or(0, |i| self.dropped[i].load(Ordering::Relaxed))
    }

    pub(crate) fn observe_latency(&self, d: Duration) {
        self.latency_count.fetch_add(1, Ordering::Relaxed);
        if let Ok(mut kept) = self.latencies.lock() {
            if kept.len() == KEPT_LATENCIES {
                kept.pop_front();
            }
            kept.push_back(d);
        }
    }

    /// p50 and p99 of the kept latencies.
    pub(crate) fn latency_quantiles(&self) -> Option<(Duration, Duration)> {
        let mut v: Vec<Duration> = self.latencies.lock().ok()?.iter().copied().collect();
        v.sort_unstable();
        Some((quantile(&v, 0.5)?, quantile(&v, 0.99)?))
    }

    /// The text exposition format.
    pub(crate) fn render(&self) -> String {
        let mut out = String::new();
        let get = |a: &AtomicU64| a.load(Ordering::Relaxed);
        let mut counter = |name: &str, help: &str, value: u64| {
            let _ = writeln!(
                out,
                "# HELP {name} {help}\n# TYPE {name} counter\n{name} {value}"
            );
        };
        counter(
            "canopy_ros2_clouds_received_total",
            "Point clouds received on cloud_in.",
            get(&self.clouds_received),
        );
        counter(
            "canopy_ros2_clouds_ingested_total",
            "Point clouds the server acknowledged.",
            get(&self.clouds_ingested),
        );
        counter(
            "canopy_ros2_points_nonfinite_total",
            "Points with a NaN or infinite coordinate, left out.",
            get(&self.points_nonfinite),
        );
        counter(
            "canopy_ros2_transforms_received_total",
            "Transforms received on /tf and /tf_static.",
            get(&self.transforms_received),
        );
        counter(
            "canopy_ros2_transforms_refused_total",
            "Transforms the tf tree refused.",
            get(&self.transforms_refused),
        );
        counter(
            "canopy_ros2_tf_undecodable_total",
            "tf messages that do not decode.",
            get(&self.tf_undecodable),
        );
        counter(
            "canopy_ros2_maps_published_total",
            "Map messages published.",
            get(&self.maps_published),
        );
        counter(
            "canopy_ros2_maps_not_published_total",
            "Map messages that could not be made or sent (too big, a failed call).",
            get(&self.maps_not_published),
        );
        counter(
            "canopy_ros2_service_calls_total",
            "clear_bbx and reset calls.",
            get(&self.service_calls),
        );
        counter(
            "canopy_ros2_service_errors_total",
            "clear_bbx and reset calls that failed.",
            get(&self.service_errors),
        );
        let name = "canopy_ros2_clouds_dropped_total";
        let _ = writeln!(
            out,
            "# HELP {name} Point clouds dropped, by reason.\n# TYPE {name} counter"
        );
        for why in Dropped::ALL {
            let _ = writeln!(
                out,
                "{name}{{reason=\"{}\"}} {}",
                why.label(),
                self.dropped(why)
            );
        }
        let name = "canopy_ros2_cloud_to_map_seconds";
        let _ = writeln!(
            out,
            "# HELP {name} From a cloud's publication (its DDS source timestamp) to the \
             server's acknowledgement.\n# TYPE {name} summary"
        );
        if let Some((p50, p99)) = self.latency_quantiles() {
            let _ = writeln!(out, "{name}{{quantile=\"0.5\"}} {}", p50.as_secs_f64());
            let _ = writeln!(out, "{name}{{quantile=\"0.99\"}} {}", p99.as_secs_f64());
        }
        let _ = writeln!(out, "{name}_count {}", get(&self.latency_count));
        out
    }

    /// One line for the log when the node stops.
    pub(crate) fn summary(&self) -> String {
        let get = |a: &AtomicU64| a.load(Ordering::Relaxed);
        let mut line = format!(
            "clouds received {}, ingested {}",
            get(&self.clouds_received),
            get(&self.clouds_ingested)
        );
        for why in Dropped::ALL {
            let _ = write!(line, ", dropped {} {}", why.label(), self.dropped(why));
        }
        if let Some((p50, p99)) = self.latency_quantiles() {
            let _ = write!(
                line,
                "; cloud to map p50 {:.1} ms, p99 {:.1} ms",
                p50.as_secs_f64() * 1e3,
                p99.as_secs_f64() * 1e3
            );
        }
        line
    }
}

/// Answers every HTTP request on `listener` with the metrics (a scrape needs no more).
pub(crate) async fn serve(listener: tokio::net::TcpListener, metrics: Arc<Metrics>) {
    loop {
        let Ok((mut stream, _)) = listener.accept().await else {
            continue;
        };
        let metrics = Arc::clone(&metrics);
        tokio::spawn(async move {
            // The request line and headers: read what came, answer the same for any path.
            let mut buf = [0u8; 4096];
            let _ = stream.read(&mut buf).await;
            let body = metrics.render();
            let head = format!(
                "HTTP/1.1 200 OK\r\nContent-Type: text/plain; version=0.0.4\r\n\
                 Content-Length: {}\r\nConnection: close\r\n\r\n",
                body.len()
            );
            let _ = stream.write_all(head.as_bytes()).await;
            let _ = stream.write_all(body.as_bytes()).await;
            let _ = stream.shutdown().await;
        });
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn drops_and_latencies_are_rendered() {
        let m = Metrics::default();
        m.count_drop(Dropped::Layout);
        m.count_drop(Dropped::Layout);
        for ms in 1..=100 {
            m.observe_latency(Duration::from_millis(ms));
        }
        let text = m.render();
        assert!(
            text.contains("canopy_ros2_clouds_dropped_total{reason=\"layout\"} 2"),
            "{text}"
        );
        assert!(text.contains("quantile=\"0.5\"} 0.05\n"), "{text}");
        assert!(text.contains("quantile=\"0.99\"} 0.099\n"), "{text}");
        assert!(m.summary().contains("dropped layout 2"));
    }
}
