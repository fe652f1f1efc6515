//! Prometheus metrics: a registry of atomics shared by the handlers, rendered in the text
//! exposition format 0.0.4 for `GET /metrics` ([`super::http`]). A leaf of the service:
//! every layer may count into it, and it calls none of them.
//!
//! Counters and histograms are lock-free atomics updated on the request paths. Latency
//! histograms keep fixed buckets (seconds), a sum (nanoseconds, exposed as seconds) and a
//! count. The map gauges (`canopy_map_nodes`, `canopy_map_memory_bytes`) are set whenever the
//! service counts the map's statistics anyway (the background count about a second after
//! changes, an exact `GetMapInfo`, import, reset), so a scrape never walks the tree; they
//! may lag frames applied since. `canopy_map_version` is
//! set after every change.

use std::fmt::Write as _;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

use crate::map::{MapStats, RayWalk};

/// Upper bounds of the latency buckets, seconds (`+Inf` is implied).
const BUCKETS_S: [f64; 12] = [
    0.000_1, 0.000_5, 0.001, 0.002_5, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 1.0, 5.0,
];

/// A latency histogram: per-bucket counts (not cumulative; summed when rendered), the
/// total in nanoseconds and the number of observations.
#[derive(Debug, Default)]
pub(crate) struct Histogram {
    buckets: [AtomicU64; BUCKETS_S.len()],
    sum_ns: AtomicU64,
    count: AtomicU64,
}

impl Histogram {
    pub(crate) fn observe(&self, d: Duration) {
        let s = d.as_secs_f64();
        if let Some(i) = BUCKETS_S.iter().position(|&b| s <= b) {
            self.buckets[i].fetch_add(1, Ordering::Relaxed);
        }
        let ns = u64::try_from(d.as_nanos()).unwrap_or(u64::MAX);
        self.sum_ns.fetch_add(ns, Ordering::Relaxed);
        self.count.fetch_add(1, Ordering::Relaxed);
    }

    fn render(&self, out: &mut String, name: &str, label: Option<(&str, &str)>) {
        let (sep, label) = match label {
            Some((k, v)) => (",", format!("{k}=\"{v}\"")),
            None => ("", String::new()),
        };
        let mut cumulative = 0u64;
        for (b, n) in BUCKETS_S.iter().zip(&self.buckets) {
            cumulative += n.load(Ordering::Relaxed);
            let _ = writeln!(out, "{name}_bucket{{{label}{sep}le=\"{b}\"}} {cumulative}");
        }
        let count = self.count.load(Ordering::Relaxed);
        let sum_s = self.sum_ns.load(Ordering::Relaxed) as f64 * 1e-9;
        let _ = writeln!(out, "{name}_bucket{{{label}{sep}le=\"+Inf\"}} {count}");
        let braces = if label.is_empty() {
            String::new()
        } else {
            format!("{{{label}}}")
        };
        let _ = writeln!(out, "{name}_sum{braces} {sum_s}");
        let _ = writeln!(out, "{name}_count{braces} {count}");
    }
}

/// The service's metrics, one registry per [`super::serve`].
#[derive(Debug, Default)]
pub(crate) struct Metrics {
    pub(crate) frames_ingested: AtomicU64,
    /// Frames acknowledged as retries of a frame applied before (same idempotency key).
    pub(crate) frames_deduplicated: AtomicU64,
    /// Publishes to the replicated log tried again (a leader election, a node lost).
    pub(crate) log_publish_retries: AtomicU64,
    pub(crate) points_ingested: AtomicU64,
    pub(crate) points_skipped: AtomicU64,
    /// Bricks in the updates of applied frames, and those of them set aside beforehand as
    /// unchanged (so the apply step skipped them).
    pub(crate) update_bricks: AtomicU64,
    pub(crate) update_bricks_set_aside: AtomicU64,
    /// Frames walked by each walk, in [`RayWalk::ALL`]'s order: the one configured, or the
    /// scalar walk for a frame too wide for its lanes.
    pub(crate) frames_walked: [AtomicU64; 3],
    /// Frames a replica applied with the walk made by the replica that published them
    /// (while JetStream stored them), not walking them again.
    pub(crate) frames_walked_by_publisher: AtomicU64,
    /// Walking a frame's rays and building its update (no lock held).
    pub(crate) insert: Histogram,
    /// Applying an update to the map (under the write lock).
    pub(crate) apply: Histogram,
    pub(crate) write_lock_wait: Histogram,
    pub(crate) write_lock_hold: Histogram,
    pub(crate) read_lock_wait: Histogram,
    pub(crate) query_boxes: Histogram,
    pub(crate) query_points: Histogram,
    pub(crate) cast_rays: Histogram,
    pub(crate) plan: Histogram,
    pub(crate) wal_append: Histogram,
    pub(crate) wal_sync: Histogram,
    pub(crate) snapshot_write: Histogram,
    pub(crate) map_nodes: AtomicU64,
    pub(crate) map_memory_bytes: AtomicU64,
    pub(crate) map_version: AtomicU64,
    /// 1 once the map is recovered and the services report `SERVING`; 0 before and while
    /// shutting down.
    pub(crate) ready: AtomicU64,
}

impl Metrics {
    /// The counter of frames walked by `walk`.
    pub(crate) fn frames_walked(&self, walk: RayWalk) -> &AtomicU64 {
        &self.frames_walked[match walk {
            RayWalk::Scalar => 0,
            RayWalk::Lanes4 => 1,
            RayWalk::Lanes8 => 2,
        }]
    }

    /// Sets the node and memory gauges from statistics computed anyway.
    pub(crate) fn set_stats(&self, stats: &MapStats) {
        self.map_nodes.store(stats.nodes, Ordering::Relaxed);
        self.map_memory_bytes
            .store(stats.memory_bytes, Ordering::Relaxed);
    }

    /// The text exposition format (0.0.4).
    pub(crate) fn render(&self) -> String {
        let mut out = String::with_capacity(8 << 10);
        let counter = |out: &mut String, name: &str, help: &str, v: &AtomicU64| {
            let _ = writeln!(out, "# HELP {name} {help}\n# TYPE {name} counter");
            let _ = writeln!(out, "{name} {}", v.load(Ordering::Relaxed));
        };
        let gauge = |out: &mut String, name: &str, help: &str, v: &AtomicU64| {
            let _ = writeln!(out, "# HELP {name} {help}\n# TYPE {name} gauge");
            let _ = writeln!(out, "{name} {}", v.load(Ordering::Relaxed));
        };
        let histogram = |out: &mut String, name: &str, help: &str, h: &Histogram| {
            let _ = writeln!(out, "# HELP {name} {help}\n# TYPE {name} histogram");
            h.render(out, name, None);
        };
        counter(
            &mut out,
            "canopy_frames_ingested_total",
            "Frames applied to the map.",
            &self.frames_ingested,
        );
        counter(
            &mut out,
            "canopy_frames_deduplicated_total",
            "Frames acknowledged as retries of a frame applied before (same idempotency key), not applied again.",
            &self.frames_deduplicated,
        );
        counter(
            &mut out,
            "canopy_log_publish_retries_total",
            "Publishes to the replicated log tried again after a JetStream error (a leader election, a node lost).",
            &self.log_publish_retries,
        );
        counter(
            &mut out,
            "canopy_points_ingested_total",
            "Points of applied frames that were inserted.",
            &self.points_ingested,
        );
        counter(
            &mut out,
            "canopy_points_skipped_total",
            "Points of applied frames skipped (non-finite or out of the map's bounds).",
            &self.points_skipped,
        );
        counter(
            &mut out,
            "canopy_update_bricks_total",
            "Bricks (8x8x8 voxels) in the updates of applied frames.",
            &self.update_bricks,
        );
        counter(
            &mut out,
            "canopy_update_bricks_set_aside_total",
            "Bricks of those found unchanged before the write lock (the apply step skips them unless they changed since).",
            &self.update_bricks_set_aside,
        );
        let _ = writeln!(
            out,
            "# HELP canopy_frames_walked_total Frames whose rays were walked, by walk (scalar, lanes4, lanes8).\n\
             # TYPE canopy_frames_walked_total counter"
        );
        for (walk, n) in RayWalk::ALL.iter().zip(&self.frames_walked) {
            let n = n.load(Ordering::Relaxed);
            let _ = writeln!(out, "canopy_frames_walked_total{{walk=\"{walk}\"}} {n}");
        }
        counter(
            &mut out,
            "canopy_frames_walked_by_publisher_total",
            "Frames a replica applied with the walk of the replica that published them.",
            &self.frames_walked_by_publisher,
        );
        histogram(
            &mut out,
            "canopy_insert_seconds",
            "Ray walk and update build per frame, outside any lock.",
            &self.insert,
        );
        histogram(
            &mut out,
            "canopy_apply_seconds",
            "Applying a frame's update to the map, under the write lock.",
            &self.apply,
        );
        histogram(
            &mut out,
            "canopy_write_lock_wait_seconds",
            "Waiting for the writers' turn and the map's write lock.",
            &self.write_lock_wait,
        );
        histogram(
            &mut out,
            "canopy_write_lock_hold_seconds",
            "Holding the map's write lock.",
            &self.write_lock_hold,
        );
        histogram(
            &mut out,
            "canopy_read_lock_wait_seconds",
            "Waiting for the map's read lock.",
            &self.read_lock_wait,
        );
        let _ = writeln!(
            out,
            "# HELP canopy_query_seconds Query latency by method, validation included.\n\
             # TYPE canopy_query_seconds histogram"
        );
        for (method, h) in [
            ("QueryBoxes", &self.query_boxes),
            ("QueryPoints", &self.query_points),
            ("CastRays", &self.cast_rays),
        ] {
            h.render(&mut out, "canopy_query_seconds", Some(("method", method)));
        }
        histogram(
            &mut out,
            "canopy_plan_seconds",
            "Plan latency, validation included.",
            &self.plan,
        );
        histogram(
            &mut out,
            "canopy_wal_append_seconds",
            "Appending a frame's record to the write-ahead log.",
            &self.wal_append,
        );
        histogram(
            &mut out,
            "canopy_wal_sync_seconds",
            "Waiting for a frame's log record to be synced.",
            &self.wal_sync,
        );
        histogram(
            &mut out,
            "canopy_snapshot_write_seconds",
            "Writing a snapshot of the map.",
            &self.snapshot_write,
        );
        gauge(
            &mut out,
            "canopy_map_nodes",
            "Nodes of the map's tree, as of the last statistics computed.",
            &self.map_nodes,
        );
        gauge(
            &mut out,
            "canopy_map_memory_bytes",
            "Bytes held for the map, as of the last statistics computed.",
            &self.map_memory_bytes,
        );
        gauge(
            &mut out,
            "canopy_map_version",
            "The map's version (incremented by every change).",
            &self.map_version,
        );
        gauge(
            &mut out,
            "canopy_ready",
            "1 while the map is loaded and the services are SERVING.",
            &self.ready,
        );
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn histogram_buckets_are_cumulative_and_sum_in_seconds() {
        let m = Metrics::default();
        m.apply.observe(Duration::from_micros(50));
        m.apply.observe(Duration::from_millis(3));
        m.apply.observe(Duration::from_secs(10));
        m.query_boxes.observe(Duration::from_millis(1));
        let text = m.render();
        let value = |series: &str| -> f64 {
            text.lines()
                .find_map(|l| l.strip_prefix(series)?.strip_prefix(' ')?.parse().ok())
                .unwrap_or_else(|| panic!("{series} missing from\n{text}"))
        };
        assert_eq!(value("canopy_apply_seconds_bucket{le=\"0.0001\"}"), 1.0);
        assert_eq!(value("canopy_apply_seconds_bucket{le=\"0.005\"}"), 2.0);
        assert_eq!(value("canopy_apply_seconds_bucket{le=\"5\"}"), 2.0);
        assert_eq!(value("canopy_apply_seconds_bucket{le=\"+Inf\"}"), 3.0);
        assert_eq!(value("canopy_apply_seconds_count"), 3.0);
        assert!((value("canopy_apply_seconds_sum") - 10.00305).abs() < 1e-9);
        assert_eq!(
            value("canopy_query_seconds_count{method=\"QueryBoxes\"}"),
            1.0
        );
        assert_eq!(
            value("canopy_query_seconds_bucket{method=\"CastRays\",le=\"+Inf\"}"),
            0.0
        );
    }
}
