//! A bounded load test for a Canopy server: writers replay a recording while readers send
//! batches of box queries, then a [`LoadReport`] says what the server achieved and whether
//! it kept up.
//!
//! - **Writers.** The recording is read once into memory. Each writer opens its own
//!   connection and its own `IngestScans` stream, and replays the frames in a cycle as
//!   sensor `load-writer-<i>` at [`LoadOptions::rate_hz`], renumbering them 0, 1, 2, ..
//!   It offers `ceil(duration × rate_hz)` frames and stops offering when the duration
//!   ends, whichever comes first; the frames already in its window (at most
//!   [`DEFAULT_WINDOW`](crate::map_client::DEFAULT_WINDOW) sent plus as many packed) are
//!   still sent and acknowledged.
//! - **Readers.** Each reader opens its own connection and sends batches of
//!   [`LoadOptions::boxes_per_batch`] cubes of edge [`LoadOptions::box_edge_m`] back to
//!   back until the duration ends. Each cube's centre is a random point on the ray from
//!   a recording frame's sensor origin to one of its points (both picked by a seeded
//!   generator), moved by up to half an edge on each axis: the boxes fall inside the map's
//!   bounds, in the free space the rays crossed, on the surfaces they hit and beside them.
//! - **Bounds.** Every worker stops offering work when [`LoadOptions::duration`] ends and
//!   must finish within the duration plus [`GRACE`]; worker counts, durations and batch
//!   sizes are capped ([`MAX_WORKERS`], [`MAX_DURATION`], [`MAX_BOXES_PER_BATCH`]).
//!
//! The server *kept up* when the achieved frame rate is at least [`KEPT_UP_RATE`] of the
//! offered rate and the acknowledgement latency did not grow over the run: the median
//! latency of the last quarter of acknowledgements (in arrival order) is at most
//! [`LATENCY_GROWTH`] times that of the first quarter plus [`LATENCY_SLACK`].
//!
//! ```no_run
//! use std::time::Duration;
//! use canopy_client::load::{self, LoadOptions};
//!
//! # async fn demo() -> Result<(), canopy_client::load::LoadError> {
//! let options = LoadOptions {
//!     writers: 4,
//!     rate_hz: 10.0,
//!     readers: 4,
//!     duration: Duration::from_secs(20),
//!     ..LoadOptions::new("scans.graph")
//! };
//! let report = load::run("http://127.0.0.1:50051", &options).await?;
//! println!("{report}");
//! println!("kept up: {}", report.kept_up());
//! # Ok(())
//! # }
//! ```

use std::fmt;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

use crate::map_client::{
    error_chain, quantile_sorted, ClientError, ConnectOptions, IngestOptions, MapClient, Occupancy,
};
use crate::recording::{self, BagOptions, Frame, RecordingError};

/// Most writers, and most readers, one run may have.
pub const MAX_WORKERS: usize = 256;

/// Longest run allowed.
pub const MAX_DURATION: Duration = Duration::from_secs(24 * 3600);

/// Most boxes in one query batch.
pub const MAX_BOXES_PER_BATCH: usize = 100_000;

/// How long after the duration a worker may take to finish (its frames in flight, its last
/// batch) before the run fails with [`LoadError::Timeout`].
pub const GRACE: Duration = Duration::from_secs(30);

/// Achieved / offered frame rate at or above which the rate is kept up.
pub const KEPT_UP_RATE: f64 = 0.95;

/// The last quarter's median ack latency may be at most this many times the first's ..
pub const LATENCY_GROWTH: f64 = 1.5;

/// .. plus this much (sub-millisecond latencies jitter by more than 50%).
pub const LATENCY_SLACK: Duration = Duration::from_millis(2);

/// Rays (sensor origin, point) kept for box centres (an even sample of all points).
const MAX_CENTRES: usize = 100_000;

/// Most query batches one reader records (a bound on memory; reached only by runs of
/// hours against a very fast server).
const MAX_BATCHES_PER_READER: usize = 10_000_000;

/// What a load test does. [`LoadOptions::new`] gives the defaults.
#[derive(Debug, Clone, PartialEq)]
pub struct LoadOptions {
    /// The recording the writers replay (any layout [`recording::open`] reads; a ROS 2 bag
    /// as [`LoadOptions::bag`] says).
    pub recording: PathBuf,
    /// Concurrent writers, each its own sensor and `IngestScans` stream (default 1).
    pub writers: usize,
    /// Frames per second each writer offers; positive and finite (default 10).
    pub rate_hz: f64,
    /// Concurrent readers (default 1).
    pub readers: usize,
    /// How long writers and readers offer work (default 10 s).
    pub duration: Duration,
    /// Boxes per `QueryBoxes` call (default 100).
    pub boxes_per_batch: usize,
    /// Edge of each query cube, metres (default 2.0).
    pub box_edge_m: f64,
    /// Seed of the box generator; reader `i` uses `seed + i` (default `0x5eed`).
    pub seed: u64,
    /// How every connection is made: token, TLS (default: neither).
    pub connect: ConnectOptions,
    /// How a ROS 2 bag recording is read (default: its only point-cloud topic, posed in the
    /// root of its tf tree); clouds it skips are not replayed.
    pub bag: BagOptions,
}

impl LoadOptions {
    /// The defaults, replaying `recording`.
    #[must_use]
    pub fn new(recording: impl Into<PathBuf>) -> Self {
        LoadOptions {
            recording: recording.into(),
            writers: 1,
            rate_hz: 10.0,
            readers: 1,
            duration: Duration::from_secs(10),
            boxes_per_batch: 100,
            box_edge_m: 2.0,
            seed: 0x5eed,
            connect: ConnectOptions::default(),
            bag: BagOptions::default(),
        }
    }

    fn validate(&self) -> Result<(), LoadError> {
        let invalid = |field, reason: String| Err(LoadError::InvalidOption { field, reason });
        if self.writers > MAX_WORKERS {
            return invalid(
                "writers",
                format!("{} is more than {MAX_WORKERS}", self.writers),
            );
        }
        if self.readers > MAX_WORKERS {
            return invalid(
                "readers",
                format!("{} is more than {MAX_WORKERS}", self.readers),
            );
        }
        if self.writers + self.readers == 0 {
            return invalid("writers", "no writers and no readers".to_owned());
        }
        if !(self.rate_hz.is_finite() && self.rate_hz > 0.0) {
            return invalid(
                "rate_hz",
                format!("{} is not a positive finite rate", self.rate_hz),
            );
        }
        if self.duration.is_zero() || self.duration > MAX_DURATION {
            return invalid(
                "duration",
                format!(
                    "{:?} is not between 0 and {} s",
                    self.duration,
                    MAX_DURATION.as_secs()
                ),
            );
        }
        if self.boxes_per_batch == 0 || self.boxes_per_batch > MAX_BOXES_PER_BATCH {
            return invalid(
                "boxes_per_batch",
                format!(
                    "{} is not between 1 and {MAX_BOXES_PER_BATCH}",
                    self.boxes_per_batch
                ),
            );
        }
        if !(self.box_edge_m.is_finite() && self.box_edge_m > 0.0) {
            return invalid(
                "box_edge_m",
                format!("{} is not a positive finite length", self.box_edge_m),
            );
        }
        Ok(())
    }

    /// Frames each writer offers: `ceil(duration × rate_hz)`, at least 1.
    #[must_use]
    pub fn frames_per_writer(&self) -> u64 {
        #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
        // validated: at most 24 h × a finite rate; saturates on absurd rates
        let n = (self.duration.as_secs_f64() * self.rate_hz).ceil() as u64;
        n.max(1)
    }
}

/// Why a load test failed.
#[non_exhaustive]
#[derive(Debug, thiserror::Error)]
pub enum LoadError {
    /// An option is out of range; nothing was sent.
    #[error("invalid load option {field}: {reason}")]
    InvalidOption {
        /// The field of [`LoadOptions`].
        field: &'static str,
        /// What is wrong with it.
        reason: String,
    },
    /// The recording could not be read.
    #[error("reading the recording: {}", error_chain(.0))]
    Recording(RecordingError),
    /// The recording has no points to replay or to put boxes around.
    #[error("{}: the recording has no points", .0.display())]
    EmptyRecording(PathBuf),
    /// A client call failed (connecting, ingesting, querying).
    #[error("{role}: {error}")]
    Client {
        /// `writer <i>`, `reader <i>` or `info`.
        role: String,
        /// The client's error (its message includes its causes).
        error: ClientError,
    },
    /// A worker did not finish within the duration plus [`GRACE`].
    #[error("{role} did not finish within the duration plus {} s", GRACE.as_secs())]
    Timeout {
        /// `writer <i>` or `reader <i>`.
        role: String,
    },
    /// A worker task panicked or was cancelled (a defect).
    #[error("{role} failed: {reason}")]
    Worker {
        /// `writer <i>` or `reader <i>`.
        role: String,
        /// The task's failure.
        reason: String,
    },
}

/// Quantiles of a set of durations (nearest rank).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Latencies {
    /// How many samples.
    pub count: u64,
    /// Median.
    pub p50: Duration,
    /// 99th percentile.
    pub p99: Duration,
    /// Largest.
    pub max: Duration,
}

impl Latencies {
    /// The quantiles of `samples` (all zero when empty).
    #[must_use]
    pub fn of(samples: &[Duration]) -> Self {
        let mut sorted = samples.to_vec();
        sorted.sort_unstable();
        let q = |q| quantile_sorted(&sorted, q).unwrap_or_default();
        Latencies {
            count: sorted.len() as u64,
            p50: q(0.5),
            p99: q(0.99),
            max: q(1.0),
        }
    }
}

/// What a load test measured.
#[derive(Debug, Clone, PartialEq)]
pub struct LoadReport {
    /// The options it ran with.
    pub options: LoadOptions,
    /// From the first connection to the last worker finishing.
    pub wall: Duration,
    /// Frames acknowledged, all writers.
    pub frames: u64,
    /// Points sent in those frames.
    pub points: u64,
    /// Points the server inserted.
    pub points_used: u64,
    /// Frames offered per second, all writers: `writers × rate_hz`.
    pub offered_frame_rate_hz: f64,
    /// Frames acknowledged per second: `frames / max(duration, writers' wall time)`.
    pub achieved_frame_rate_hz: f64,
    /// Points sent per second over the same time.
    pub points_per_s: f64,
    /// Acknowledgement latency (frame handed to the transport to its ack), all writers.
    pub ack_latency: Latencies,
    /// Median ack latency over the first quarter of acks, in arrival order.
    pub ack_latency_first_quarter_p50: Duration,
    /// Median ack latency over the last quarter of acks.
    pub ack_latency_last_quarter_p50: Duration,
    /// Latency of each `QueryBoxes` batch, all readers.
    pub query_batch_latency: Latencies,
    /// Boxes answered, all readers.
    pub boxes: u64,
    /// Boxes per second, all readers.
    pub boxes_per_s: f64,
    /// Answers: occupied, free, unknown.
    pub answers: [u64; 3],
    /// The map version at the end.
    pub final_map_version: u64,
}

impl LoadReport {
    /// The achieved frame rate is at least [`KEPT_UP_RATE`] of the offered one (true
    /// without writers).
    #[must_use]
    pub fn rate_kept_up(&self) -> bool {
        self.options.writers == 0
            || self.achieved_frame_rate_hz >= KEPT_UP_RATE * self.offered_frame_rate_hz
    }

    /// The last quarter's median ack latency is at most [`LATENCY_GROWTH`] × the first
    /// quarter's + [`LATENCY_SLACK`] (true without writers).
    #[must_use]
    pub fn latency_stable(&self) -> bool {
        self.ack_latency_last_quarter_p50
            <= self
                .ack_latency_first_quarter_p50
                .mul_f64(LATENCY_GROWTH)
                .saturating_add(LATENCY_SLACK)
    }

    /// The server kept up: [`LoadReport::rate_kept_up`] and [`LoadReport::latency_stable`].
    #[must_use]
    pub fn kept_up(&self) -> bool {
        self.rate_kept_up() && self.latency_stable()
    }
}

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

impl fmt::Display for LoadReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let o = &self.options;
        let yes_no = |b: bool| if b { "yes" } else { "NO" };
        writeln!(
            f,
            "load: {} writer(s) at {} Hz, {} reader(s) with {} boxes of {} m per batch, {:.1} s (wall {:.1} s)",
            o.writers,
            o.rate_hz,
            o.readers,
            o.boxes_per_batch,
            o.box_edge_m,
            o.duration.as_secs_f64(),
            self.wall.as_secs_f64()
        )?;
        writeln!(
            f,
            "  ingest:  {} frames, {} points ({} used), {:.0} points/s",
            self.frames, self.points, self.points_used, self.points_per_s
        )?;
        writeln!(
            f,
            "  rate:    offered {:.2} frames/s, achieved {:.2} frames/s ({:.1}%)",
            self.offered_frame_rate_hz,
            self.achieved_frame_rate_hz,
            if self.offered_frame_rate_hz > 0.0 {
                100.0 * self.achieved_frame_rate_hz / self.offered_frame_rate_hz
            } else {
                0.0
            }
        )?;
        let a = &self.ack_latency;
        writeln!(
            f,
            "  ack latency:   p50 {:.1} ms, p99 {:.1} ms, max {:.1} ms ({} acks); median first quarter {:.1} ms, last quarter {:.1} ms",
            ms(a.p50),
            ms(a.p99),
            ms(a.max),
            a.count,
            ms(self.ack_latency_first_quarter_p50),
            ms(self.ack_latency_last_quarter_p50)
        )?;
        let q = &self.query_batch_latency;
        writeln!(
            f,
            "  query batch:   p50 {:.2} ms, p99 {:.2} ms, max {:.2} ms ({} batches, {} boxes, {:.0} boxes/s; occupied {}, free {}, unknown {})",
            ms(q.p50),
            ms(q.p99),
            ms(q.max),
            q.count,
            self.boxes,
            self.boxes_per_s,
            self.answers[0],
            self.answers[1],
            self.answers[2]
        )?;
        write!(
            f,
            "  kept up: {} (rate ≥ {:.0}% of offered: {}; latency not growing: {}); final map version {}",
            yes_no(self.kept_up()),
            KEPT_UP_RATE * 100.0,
            yes_no(self.rate_kept_up()),
            yes_no(self.latency_stable()),
            self.final_map_version
        )
    }
}

/// SplitMix64: a small, seeded, reproducible generator (quality is ample for box centres).
#[derive(Debug, Clone)]
struct Rng(u64);

impl Rng {
    fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }

    /// Uniform in [0, 1).
    fn unit(&mut self) -> f64 {
        #[allow(clippy::cast_precision_loss)] // 53 bits, exact
        let v = (self.next_u64() >> 11) as f64;
        v / (1u64 << 53) as f64
    }

    /// Uniform in 0..n (n > 0).
    fn below(&mut self, n: usize) -> usize {
        #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
        let i = (self.unit() * n as f64) as usize;
        i.min(n - 1)
    }
}

/// One writer's result.
struct WriterResult {
    frames: u64,
    points: u64,
    points_used: u64,
    wall: Duration,
    /// (ack arrival since the run's start, latency), in arrival order.
    acks: Vec<(Duration, Duration)>,
}

/// One reader's result.
#[derive(Default)]
struct ReaderResult {
    batches: Vec<Duration>,
    boxes: u64,
    answers: [u64; 3],
}

/// Runs the load test described by `options` against the server at `url` and reports what
/// it measured. Writers and readers run concurrently, each on its own connection.
///
/// # Errors
/// [`LoadError::InvalidOption`] (nothing sent); [`LoadError::Recording`] or
/// [`LoadError::EmptyRecording`]; [`LoadError::Client`] for the first failed call of any
/// worker (e.g. a rejected frame); [`LoadError::Timeout`] for a worker still running
/// [`GRACE`] after the duration.
pub async fn run(url: &str, options: &LoadOptions) -> Result<LoadReport, LoadError> {
    options.validate()?;
    let frames: Vec<Frame> = recording::open_with(&options.recording, &options.bag)
        .map_err(LoadError::Recording)?
        .collect::<Result<_, _>>()
        .map_err(LoadError::Recording)?;
    let total_points: usize = frames.iter().map(|f| f.points_sensor.len()).sum();
    if total_points == 0 {
        return Err(LoadError::EmptyRecording(options.recording.clone()));
    }
    let rays = Arc::new(box_centres(&frames, total_points));
    let frames = Arc::new(frames);

    let client_err = |role: String| move |error| LoadError::Client { role, error };
    let info_client = MapClient::connect_with(url, &options.connect)
        .await
        .map_err(client_err("info".into()))?;

    let start = Instant::now();
    let deadline = start + options.duration;
    let hard_deadline = deadline + GRACE;

    let mut writers = Vec::with_capacity(options.writers);
    for i in 0..options.writers {
        let role = format!("writer {i}");
        let client = MapClient::connect_with(url, &options.connect)
            .await
            .map_err(client_err(role.clone()))?;
        let frames = Arc::clone(&frames);
        let n = options.frames_per_writer();
        let ingest = IngestOptions {
            rate_hz: Some(options.rate_hz),
            sensor_id: format!("load-writer-{i}"),
            ..IngestOptions::default()
        };
        let task = tokio::spawn(async move {
            let stream = (0..n).map_while(move |seq| {
                (Instant::now() < deadline).then(|| {
                    #[allow(clippy::cast_possible_truncation)] // index modulo a Vec's length
                    let mut frame = frames[(seq % frames.len() as u64) as usize].clone();
                    frame.seq = seq;
                    Ok(frame)
                })
            });
            let mut acks = Vec::new();
            let summary = client
                .ingest(stream, &ingest, |ack| {
                    acks.push((start.elapsed(), ack.latency));
                })
                .await?;
            Ok::<_, ClientError>(WriterResult {
                frames: summary.frames,
                points: summary.points,
                points_used: summary.points_used,
                wall: summary.wall,
                acks,
            })
        });
        writers.push((role, task));
    }

    let mut readers = Vec::with_capacity(options.readers);
    for i in 0..options.readers {
        let role = format!("reader {i}");
        let client = MapClient::connect_with(url, &options.connect)
            .await
            .map_err(client_err(role.clone()))?;
        let rays = Arc::clone(&rays);
        let (per_batch, edge) = (options.boxes_per_batch, options.box_edge_m);
        let mut rng = Rng(options.seed.wrapping_add(i as u64));
        let task = tokio::spawn(async move {
            let mut result = ReaderResult::default();
            let mut boxes = Vec::with_capacity(per_batch);
            while Instant::now() < deadline && result.batches.len() < MAX_BATCHES_PER_READER {
                boxes.clear();
                boxes.extend((0..per_batch).map(|_| random_box(&mut rng, &rays, edge)));
                let sent = Instant::now();
                let states = client.query_boxes(&boxes).await?;
                result.batches.push(sent.elapsed());
                result.boxes += states.len() as u64;
                for s in states {
                    let slot = match s {
                        Occupancy::Occupied => 0,
                        Occupancy::Free => 1,
                        Occupancy::Unknown => 2,
                    };
                    result.answers[slot] += 1;
                }
            }
            Ok::<_, ClientError>(result)
        });
        readers.push((role, task));
    }

    let mut writer_results = Vec::with_capacity(writers.len());
    for (role, task) in writers {
        writer_results.push(join(role, task, hard_deadline).await?);
    }
    let mut reader_results = Vec::with_capacity(readers.len());
    for (role, task) in readers {
        reader_results.push(join(role, task, hard_deadline).await?);
    }
    let wall = start.elapsed();
    let final_map_version = info_client
        .info()
        .await
        .map_err(client_err("info".into()))?
        .map_version;

    Ok(report(
        options,
        wall,
        &writer_results,
        &reader_results,
        final_map_version,
    ))
}

/// Awaits a worker until `hard_deadline`.
async fn join<T>(
    role: String,
    task: tokio::task::JoinHandle<Result<T, ClientError>>,
    hard_deadline: Instant,
) -> Result<T, LoadError> {
    let abort = task.abort_handle();
    match tokio::time::timeout_at(hard_deadline.into(), task).await {
        Err(_) => {
            abort.abort();
            Err(LoadError::Timeout { role })
        }
        Ok(Err(e)) => Err(LoadError::Worker {
            role,
            reason: e.to_string(),
        }),
        Ok(Ok(Err(error))) => Err(LoadError::Client { role, error }),
        Ok(Ok(Ok(v))) => Ok(v),
    }
}

/// An even sample of at most [`MAX_CENTRES`] rays (sensor origin, point), world frame,
/// with finite ends.
fn box_centres(frames: &[Frame], total_points: usize) -> Vec<Ray> {
    let step = total_points.div_ceil(MAX_CENTRES).max(1);
    let mut out = Vec::with_capacity(total_points / step + 1);
    let mut i = 0usize;
    for frame in frames {
        for p in &frame.points_sensor {
            if i.is_multiple_of(step) {
                let w = frame.pose.transform_point(*p).map(f64::from);
                let o = frame.origin_world().map(f64::from);
                if w.iter().chain(&o).all(|c| c.is_finite()) {
                    out.push((o, w));
                }
            }
            i += 1;
        }
    }
    if out.is_empty() {
        // Only non-finite points: boxes around the sensor origins instead.
        out.extend(
            frames
                .iter()
                .map(|f| f.origin_world().map(f64::from))
                .filter(|o| o.iter().all(|c| c.is_finite()))
                .map(|o| (o, o)),
        );
    }
    if out.is_empty() {
        out.push(([0.0; 3], [0.0; 3]));
    }
    out
}

/// A ray from a sensor origin to a recording point, world frame, metres.
type Ray = ([f64; 3], [f64; 3]);

/// A cube of edge `edge` around a random point of a random ray, moved by up to `edge / 2`
/// per axis.
fn random_box(rng: &mut Rng, rays: &[Ray], edge: f64) -> ([f64; 3], [f64; 3]) {
    let (o, p) = rays[rng.below(rays.len())];
    let t = rng.unit();
    let half = edge / 2.0;
    let c: [f64; 3] = std::array::from_fn(|k| o[k] + t * (p[k] - o[k]) + (rng.unit() - 0.5) * edge);
    (c.map(|v| v - half), c.map(|v| v + half))
}

/// The median latency of the acks in `range` of arrival order.
fn median_of(acks: &[(Duration, Duration)], range: std::ops::Range<usize>) -> Duration {
    let mut v: Vec<Duration> = acks[range].iter().map(|a| a.1).collect();
    v.sort_unstable();
    quantile_sorted(&v, 0.5).unwrap_or_default()
}

fn report(
    options: &LoadOptions,
    wall: Duration,
    writers: &[WriterResult],
    readers: &[ReaderResult],
    final_map_version: u64,
) -> LoadReport {
    let frames = writers.iter().map(|w| w.frames).sum::<u64>();
    let points = writers.iter().map(|w| w.points).sum::<u64>();
    let points_used = writers.iter().map(|w| w.points_used).sum::<u64>();
    let writers_wall = writers.iter().map(|w| w.wall).max().unwrap_or_default();
    let rate_time = writers_wall.max(options.duration).as_secs_f64();
    #[allow(clippy::cast_precision_loss)] // rates
    let (achieved, pps) = (frames as f64 / rate_time, points as f64 / rate_time);

    let mut acks: Vec<(Duration, Duration)> = writers
        .iter()
        .flat_map(|w| w.acks.iter().copied())
        .collect();
    acks.sort_unstable();
    let latencies: Vec<Duration> = acks.iter().map(|a| a.1).collect();
    let quarter = acks.len().div_ceil(4);
    let first = median_of(&acks, 0..quarter);
    let last = median_of(&acks, acks.len() - quarter..acks.len());

    let batches: Vec<Duration> = readers
        .iter()
        .flat_map(|r| r.batches.iter().copied())
        .collect();
    let boxes = readers.iter().map(|r| r.boxes).sum::<u64>();
    let mut answers = [0u64; 3];
    for r in readers {
        for (a, b) in answers.iter_mut().zip(r.answers) {
            *a += b;
        }
    }
    #[allow(clippy::cast_precision_loss)] // rates
    let boxes_per_s = boxes as f64 / wall.as_secs_f64().max(f64::MIN_POSITIVE);
    #[allow(clippy::cast_precision_loss)] // at most MAX_WORKERS
    let offered = options.writers as f64 * options.rate_hz;

    LoadReport {
        options: options.clone(),
        wall,
        frames,
        points,
        points_used,
        offered_frame_rate_hz: offered,
        achieved_frame_rate_hz: achieved,
        points_per_s: pps,
        ack_latency: Latencies::of(&latencies),
        ack_latency_first_quarter_p50: first,
        ack_latency_last_quarter_p50: last,
        query_batch_latency: Latencies::of(&batches),
        boxes,
        boxes_per_s,
        answers,
        final_map_version,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ms(v: u64) -> Duration {
        Duration::from_millis(v)
    }

    #[test]
    fn options_are_validated() {
        let ok = LoadOptions::new("x.graph");
        assert!(ok.validate().is_ok());
        assert_eq!(ok.frames_per_writer(), 100);
        for bad in [
            LoadOptions {
                rate_hz: 0.0,
                ..ok.clone()
            },
            LoadOptions {
                rate_hz: f64::INFINITY,
                ..ok.clone()
            },
            LoadOptions {
                duration: Duration::ZERO,
                ..ok.clone()
            },
            LoadOptions {
                boxes_per_batch: 0,
                ..ok.clone()
            },
            LoadOptions {
                box_edge_m: f64::NAN,
                ..ok.clone()
            },
            LoadOptions {
                writers: 0,
                readers: 0,
                ..ok.clone()
            },
            LoadOptions {
                writers: MAX_WORKERS + 1,
                ..ok.clone()
            },
        ] {
            assert!(
                matches!(bad.validate(), Err(LoadError::InvalidOption { .. })),
                "{bad:?}"
            );
        }
    }

    #[test]
    fn boxes_are_reproducible_cubes_near_the_rays() {
        // Two axis-aligned rays from the origin, along +x and -y.
        let rays = [([0.0; 3], [10.0, 0.0, 0.0]), ([0.0; 3], [0.0, -4.0, 0.0])];
        let (mut a, mut b) = (Rng(7), Rng(7));
        for _ in 0..1000 {
            let (lo, hi) = random_box(&mut a, &rays, 2.0);
            assert_eq!((lo, hi), random_box(&mut b, &rays, 2.0));
            let c: [f64; 3] = std::array::from_fn(|k| (lo[k] + hi[k]) / 2.0);
            let cube = (0..3).all(|k| (hi[k] - lo[k] - 2.0).abs() < 1e-9);
            let within = |v: f64, lo: f64, hi: f64| v >= lo - 1.0 && v <= hi + 1.0;
            let near = cube
                && ((within(c[0], 0.0, 10.0) && within(c[1], 0.0, 0.0))
                    || (within(c[0], 0.0, 0.0) && within(c[1], -4.0, 0.0)))
                && within(c[2], 0.0, 0.0);
            assert!(near, "{lo:?} {hi:?}");
        }
    }

    fn writer(acks: &[(u64, u64)], frames: u64, wall_ms: u64) -> WriterResult {
        WriterResult {
            frames,
            points: frames * 10,
            points_used: frames * 10,
            wall: ms(wall_ms),
            acks: acks.iter().map(|&(t, l)| (ms(t), ms(l))).collect(),
        }
    }

    #[test]
    fn kept_up_needs_the_rate_and_a_flat_latency() {
        let options = LoadOptions {
            writers: 1,
            rate_hz: 4.0,
            duration: Duration::from_secs(1),
            ..LoadOptions::new("x")
        };
        let flat = writer(&[(10, 5), (260, 6), (510, 5), (760, 6)], 4, 770);
        let r = report(&options, ms(800), &[flat], &[], 4);
        assert!((r.achieved_frame_rate_hz - 4.0).abs() < 1e-9);
        assert!(r.kept_up(), "{r}");

        let growing = writer(&[(10, 5), (260, 20), (510, 40), (760, 80)], 4, 770);
        let r = report(&options, ms(800), &[growing], &[], 4);
        assert!(r.rate_kept_up() && !r.latency_stable() && !r.kept_up());

        let slow = writer(&[(10, 5), (510, 5), (1010, 5)], 3, 1020);
        let r = report(&options, ms(1100), &[slow], &[], 3);
        assert!(!r.rate_kept_up() && !r.kept_up());
        assert!(r.to_string().contains("kept up: NO"));
    }

    #[test]
    fn latencies_use_nearest_rank() {
        let v: Vec<Duration> = (1..=100).map(ms).collect();
        let l = Latencies::of(&v);
        assert_eq!(
            (l.count, l.p50, l.p99, l.max),
            (100, ms(50), ms(99), ms(100))
        );
        assert_eq!(Latencies::of(&[]), Latencies::default());
    }
}
