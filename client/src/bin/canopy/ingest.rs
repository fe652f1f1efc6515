//! `canopy ingest`: replays a recording into the map, with a progress bar.

use std::io::{IsTerminal as _, Write};
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{bail, Context as _};
use canopy_client::map_client::{DEFAULT_SENSOR_ID, DEFAULT_WINDOW};
use canopy_client::recording::{BagOptions, SkipSummary};
use canopy_client::{recording, Ack, IngestOptions, IngestSummary, MapClient};

use crate::args::positive_f64;
use crate::ms;

#[derive(Debug, clap::Args)]
pub(crate) struct IngestArgs {
    /// The recording: an OctoMap .graph file, a KITTI odometry folder, a folder of PCD
    /// files with poses.txt, or a ROS 2 bag (a rosbag2 folder, or a .mcap or .db3 file).
    #[arg(value_name = "RECORDING")]
    pub(crate) recording: PathBuf,
    #[command(flatten)]
    pub(crate) bag: BagArgs,
    /// Send frames at this rate, frames per second (default: as fast as the server acks).
    #[arg(long, value_name = "HZ", value_parser = positive_f64)]
    pub(crate) rate: Option<f64>,
    /// Sensor id put in every frame.
    #[arg(long, value_name = "ID", default_value = DEFAULT_SENSOR_ID)]
    pub(crate) sensor_id: String,
    /// Cut rays at this range, metres (default: the server's).
    #[arg(long, value_name = "M", value_parser = positive_f64)]
    pub(crate) max_range: Option<f64>,
    /// Frames in flight (sent, not yet acknowledged), at least 1.
    #[arg(long, value_name = "N", default_value_t = DEFAULT_WINDOW as u64, value_parser = clap::value_parser!(u64).range(1..=1024))]
    pub(crate) window: u64,
}

/// How a ROS 2 bag is read (ignored for the other layouts).
#[derive(Debug, Clone, Default, clap::Args)]
pub(crate) struct BagArgs {
    /// ROS 2 bags: the sensor_msgs/msg/PointCloud2 topic (default: the bag's only one).
    #[arg(long, value_name = "TOPIC")]
    pub(crate) points_topic: Option<String>,
    /// ROS 2 bags: the frame poses are given in (default: the root of the tf tree).
    #[arg(long, value_name = "FRAME")]
    pub(crate) fixed_frame: Option<String>,
    /// ROS 2 bags: take the moving transform from this nav_msgs/msg/Odometry topic instead
    /// of /tf (/tf_static still links it to the clouds' frame).
    #[arg(long, value_name = "TOPIC")]
    pub(crate) odom_topic: Option<String>,
}

impl BagArgs {
    pub(crate) fn options(&self) -> BagOptions {
        BagOptions {
            points_topic: self.points_topic.clone(),
            fixed_frame: self.fixed_frame.clone(),
            odom_topic: self.odom_topic.clone(),
        }
    }
}

/// Replays the recording and prints the summary.
pub(crate) async fn run(
    client: &MapClient,
    args: &IngestArgs,
    out: &mut impl Write,
) -> anyhow::Result<()> {
    let (summary, skips) = ingest(client, args).await?;
    print_summary(out, &summary)?;
    if !skips.is_empty() {
        writeln!(out, "{skips}")?;
    }
    Ok(())
}

/// Replays the recording with a progress bar (a line every second when stderr is not a
/// terminal).
async fn ingest(
    client: &MapClient,
    args: &IngestArgs,
) -> anyhow::Result<(IngestSummary, SkipSummary)> {
    let frames = recording::open_with(&args.recording, &args.bag.options())?;
    let skips = frames.skips();
    let total = frames.len_hint();
    let options = IngestOptions {
        rate_hz: args.rate,
        sensor_id: args.sensor_id.clone(),
        max_range_m: args.max_range,
        window: usize::try_from(args.window).context("--window is too large")?,
        // One new ingest session per run: its frames' idempotency keys are this run's own.
        session: None,
    };
    let mut progress = Progress::new(total);
    let result = client
        .ingest(frames, &options, |ack| progress.on_ack(ack))
        .await;
    progress.finish();
    let summary = result?;
    let skips = skips.summary();
    if summary.frames == 0 {
        if skips.is_empty() {
            bail!("{}: the recording has no frames", args.recording.display());
        }
        bail!(
            "{}: the recording has no frames that could be read: {skips}",
            args.recording.display()
        );
    }
    Ok((summary, skips))
}

/// Ingest progress: frames, points/s and ack latency.
struct Progress {
    bar: Option<indicatif::ProgressBar>,
    total: Option<usize>,
    start: Instant,
    last_line: Instant,
    frames: u64,
    points: u64,
    latency_sum: Duration,
    last_latency: Duration,
}

impl Progress {
    /// How often a progress line is printed when stderr is not a terminal.
    const LINE_EVERY: Duration = Duration::from_secs(1);

    fn new(total: Option<usize>) -> Self {
        let bar = std::io::stderr().is_terminal().then(|| {
            let bar = match total {
                Some(n) => indicatif::ProgressBar::new(n as u64),
                None => indicatif::ProgressBar::no_length(),
            };
            let template = if total.is_some() {
                "{elapsed_precise} [{bar:30}] {pos}/{len} frames  {msg}"
            } else {
                "{elapsed_precise} {pos} frames  {msg}"
            };
            if let Ok(style) = indicatif::ProgressStyle::with_template(template) {
                bar.set_style(style.progress_chars("=> "));
            }
            bar.set_draw_target(indicatif::ProgressDrawTarget::stderr_with_hz(10));
            bar
        });
        let now = Instant::now();
        Progress {
            bar,
            total,
            start: now,
            last_line: now,
            frames: 0,
            points: 0,
            latency_sum: Duration::ZERO,
            last_latency: Duration::ZERO,
        }
    }

    fn status(&self) -> String {
        let secs = self.start.elapsed().as_secs_f64();
        #[allow(clippy::cast_precision_loss)]
        let rate = if secs > 0.0 {
            self.points as f64 / secs
        } else {
            0.0
        };
        let mean = self
            .latency_sum
            .checked_div(u32::try_from(self.frames).unwrap_or(u32::MAX).max(1))
            .unwrap_or_default();
        format!(
            "{} points/s  ack {:.1} ms (mean {:.1} ms)",
            si(rate),
            ms(self.last_latency),
            ms(mean)
        )
    }

    fn on_ack(&mut self, ack: &Ack) {
        self.frames += 1;
        self.points += ack.points_sent;
        self.latency_sum += ack.latency;
        self.last_latency = ack.latency;
        if let Some(bar) = &self.bar {
            bar.set_message(self.status());
            bar.inc(1);
        } else if self.last_line.elapsed() >= Self::LINE_EVERY {
            self.last_line = Instant::now();
            let of = self.total.map(|n| format!("/{n}")).unwrap_or_default();
            eprintln!("{}{of} frames  {}", self.frames, self.status());
        }
    }

    fn finish(&self) {
        if let Some(bar) = &self.bar {
            bar.finish_and_clear();
        }
    }
}

/// A rate with a k/M/G suffix.
fn si(v: f64) -> String {
    if v >= 1e9 {
        format!("{:.2}G", v / 1e9)
    } else if v >= 1e6 {
        format!("{:.2}M", v / 1e6)
    } else if v >= 1e3 {
        format!("{:.1}k", v / 1e3)
    } else {
        format!("{v:.0}")
    }
}

fn print_summary(out: &mut impl Write, s: &IngestSummary) -> std::io::Result<()> {
    let quantile = |q| s.latency_quantile(q).map_or(0.0, ms);
    writeln!(out, "frames        {}", s.frames)?;
    writeln!(
        out,
        "points        {} (used {}, skipped {})",
        s.points, s.points_used, s.points_skipped
    )?;
    writeln!(out, "seconds       {:.3}", s.wall.as_secs_f64())?;
    writeln!(out, "points/s      {:.0}", s.points_per_s())?;
    writeln!(
        out,
        "ack latency   p50 {:.2} ms, p99 {:.2} ms, max {:.2} ms",
        quantile(0.5),
        quantile(0.99),
        quantile(1.0)
    )?;
    if let Some(last) = s.acks.last() {
        writeln!(out, "map version   {}", last.map_version)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{parse, Command};

    #[test]
    fn ingest_options() {
        let cli = parse(&["ingest", "scans.graph"]).expect("parses");
        let Command::Ingest(args) = cli.command else {
            panic!("not ingest");
        };
        assert_eq!(args.recording, PathBuf::from("scans.graph"));
        assert_eq!(args.rate, None);
        assert_eq!(args.sensor_id, DEFAULT_SENSOR_ID);
        assert_eq!(args.max_range, None);
        assert_eq!(args.window, DEFAULT_WINDOW as u64);

        let cli = parse(&[
            "ingest",
            "kitti/",
            "--rate",
            "10",
            "--sensor-id",
            "vlp16",
            "--max-range",
            "30.5",
            "--window",
            "8",
        ])
        .expect("parses");
        let Command::Ingest(args) = cli.command else {
            panic!("not ingest");
        };
        assert_eq!(args.rate, Some(10.0));
        assert_eq!(args.sensor_id, "vlp16");
        assert_eq!(args.max_range, Some(30.5));
        assert_eq!(args.window, 8);
        assert_eq!(args.bag.options(), BagOptions::default());

        let cli = parse(&[
            "ingest",
            "bag/",
            "--points-topic",
            "/lidar",
            "--fixed-frame",
            "map",
            "--odom-topic",
            "/odom",
        ])
        .expect("parses");
        let Command::Ingest(args) = cli.command else {
            panic!("not ingest");
        };
        assert_eq!(
            args.bag.options(),
            BagOptions {
                points_topic: Some("/lidar".into()),
                fixed_frame: Some("map".into()),
                odom_topic: Some("/odom".into()),
            }
        );

        for bad in [
            &["ingest"][..],
            &["ingest", "a.graph", "--rate", "0"],
            &["ingest", "a.graph", "--rate", "-5"],
            &["ingest", "a.graph", "--max-range", "nan"],
            &["ingest", "a.graph", "--window", "0"],
        ] {
            assert!(parse(bad).is_err(), "{bad:?} should not parse");
        }
    }

    #[test]
    fn summary_prints_quantiles() {
        let ack = |ms: u64| Ack {
            duplicate: false,
            sensor_id: "s".into(),
            sequence: ms,
            points_sent: 10,
            points_used: 9,
            points_skipped: 1,
            apply_time_s: 0.001,
            map_version: ms,
            latency: Duration::from_millis(ms),
        };
        let summary = IngestSummary {
            frames: 100,
            points: 1000,
            points_used: 900,
            points_skipped: 100,
            wall: Duration::from_secs(2),
            acks: (1..=100).map(ack).collect(),
        };
        let mut out = Vec::new();
        print_summary(&mut out, &summary).expect("in memory");
        let text = String::from_utf8(out).expect("utf-8");
        assert!(text.contains("frames        100"), "{text}");
        assert!(text.contains("points/s      500"), "{text}");
        assert!(
            text.contains("p50 50.00 ms, p99 99.00 ms, max 100.00 ms"),
            "{text}"
        );
        assert!(text.contains("map version   100"), "{text}");
    }
}
