//! `canopy`: the command-line client of a Canopy mapping server.
//!
//! ```text
//! canopy [--server URL] ingest <RECORDING> [--rate HZ] [--sensor-id ID] [--max-range M] [--window N]
//! canopy [--server URL] query box X0 Y0 Z0 X1 Y1 Z1     # prints occupied, free or unknown
//! canopy [--server URL] query point X Y Z               # prints the state and log-odds
//! canopy [--server URL] info
//! canopy [--server URL] export --out map.bt|map.ot
//! canopy [--server URL] import map.bt|map.ot
//! canopy [--server URL] reset [--resolution R]
//! canopy [--server URL] render --out map.png [--slice-z Z] [--pixel M] [--free] [--max-px N]
//! canopy [--server URL] plan --from X Y Z --to X Y Z [--radius R] [--vmax V] [--amax A]
//!        [--cell C] [--allow-unknown] [--deadline-ms MS] [--json] [--out plan.png]
//! ```
//!
//! Global options: `--server URL`, `--token-file FILE` (a bearer token sent with every
//! call), `--ca-cert PEM` (TLS: trust these authorities for an `https://` server) and
//! `--tls-domain NAME`.
//!
//! Errors are printed as `error: ...` on stderr, with exit code 1 (2 for bad arguments); a
//! plan that does not succeed (blocked, no path, ..) is an error with the server's message.

use std::io::{IsTerminal as _, Write as _};
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::{Duration, Instant};

use anyhow::{bail, Context as _};
use canopy_client::load::{self, LoadOptions};
use canopy_client::map_client::{DEFAULT_SENSOR_ID, DEFAULT_SERVER_URL, DEFAULT_WINDOW};
use canopy_client::render::plan::{render_plan, PlanOverlay};
use canopy_client::render::{self, RenderOptions};
use canopy_client::{
    recording, Ack, BearerToken, ConnectOptions, IngestOptions, IngestSummary, MapClient,
    MapFormat, MapInfo, PlanReply, PlanRequest,
};
use clap::{Parser, Subcommand};

/// Command-line client of a Canopy mapping server (OctoMap-exact occupancy maps over gRPC).
#[derive(Debug, Parser)]
#[command(name = "canopy", version)]
struct Cli {
    /// The server's URL (https://host:port for TLS, with --ca-cert).
    #[arg(long, global = true, value_name = "URL", default_value = DEFAULT_SERVER_URL)]
    server: String,

    /// Send the bearer token in this file with every call (trailing whitespace dropped).
    #[arg(long, global = true, value_name = "FILE")]
    token_file: Option<PathBuf>,

    /// Trust the certificate authorities in this PEM file for an https:// server (a
    /// server URL without a scheme then gets https://).
    #[arg(long, global = true, value_name = "PEM")]
    ca_cert: Option<PathBuf>,

    /// The name the server's TLS certificate must carry (default: the URL's host).
    #[arg(long, global = true, value_name = "NAME", requires = "ca_cert")]
    tls_domain: Option<String>,

    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Replay a recording (.graph file, KITTI folder or PCD folder) into the map.
    Ingest(IngestArgs),
    /// Ask the map about a box or a point.
    #[command(subcommand)]
    Query(Query),
    /// Print the map's resolution, bounds, sizes and version.
    Info,
    /// Download the map as an OctoMap file (.bt or .ot, from the extension).
    Export {
        /// Where to write the map: a path ending in .bt or .ot.
        #[arg(long, value_name = "PATH")]
        out: PathBuf,
    },
    /// Replace the map with an OctoMap file (.bt or .ot, from the extension).
    Import {
        /// The map file: a path ending in .bt or .ot.
        #[arg(value_name = "PATH")]
        path: PathBuf,
    },
    /// Draw the map from above as a PNG: occupied voxels coloured by height, or a slice.
    Render(RenderArgs),
    /// Load test: writers replay a recording while readers send box-query batches; prints
    /// throughput, ack and query latencies, and whether the server kept up.
    Load(LoadArgs),
    /// Plan a trajectory from one point to another through the map's free space; prints a
    /// summary (or the whole reply as JSON) and draws it over the map (top and side view).
    Plan(PlanArgs),
    /// Empty the map.
    Reset {
        /// New voxel size, metres (default: keep the current one).
        #[arg(long, value_name = "R", value_parser = positive_f64)]
        resolution: Option<f64>,
    },
}

#[derive(Debug, clap::Args)]
struct LoadArgs {
    /// The recording the writers replay (cycled).
    #[arg(value_name = "RECORDING")]
    recording: PathBuf,
    /// Concurrent writers, each its own sensor and stream.
    #[arg(long, value_name = "N", default_value_t = 1)]
    writers: usize,
    /// Frames per second each writer offers.
    #[arg(long, value_name = "HZ", default_value_t = 10.0, value_parser = positive_f64)]
    rate: f64,
    /// Concurrent readers sending box-query batches back to back.
    #[arg(long, value_name = "M", default_value_t = 1)]
    readers: usize,
    /// How long to offer load, seconds.
    #[arg(long, value_name = "S", default_value_t = 10.0, value_parser = positive_f64)]
    duration: f64,
    /// Boxes per query batch.
    #[arg(long, value_name = "N", default_value_t = 100)]
    boxes: usize,
}

#[derive(Debug, clap::Args)]
struct IngestArgs {
    /// The recording: an OctoMap .graph file, a KITTI odometry folder or a folder of PCD
    /// files with poses.txt.
    #[arg(value_name = "RECORDING")]
    recording: PathBuf,
    /// Send frames at this rate, frames per second (default: as fast as the server acks).
    #[arg(long, value_name = "HZ", value_parser = positive_f64)]
    rate: Option<f64>,
    /// Sensor id put in every frame.
    #[arg(long, value_name = "ID", default_value = DEFAULT_SENSOR_ID)]
    sensor_id: String,
    /// Cut rays at this range, metres (default: the server's).
    #[arg(long, value_name = "M", value_parser = positive_f64)]
    max_range: Option<f64>,
    /// Frames in flight (sent, not yet acknowledged), at least 1.
    #[arg(long, value_name = "N", default_value_t = DEFAULT_WINDOW as u64, value_parser = clap::value_parser!(u64).range(1..=1024))]
    window: u64,
}

#[derive(Debug, clap::Args)]
#[command(allow_negative_numbers = true)]
struct RenderArgs {
    /// Where to write the picture (PNG).
    #[arg(long, value_name = "PATH")]
    out: PathBuf,
    /// Draw a horizontal slice at this height (metres) instead of the top view: occupied
    /// dark, free light grey (free space is always fetched for a slice).
    #[arg(long, value_name = "Z", value_parser = finite_f64, allow_hyphen_values = true)]
    slice_z: Option<f64>,
    /// Pixel edge, metres (default: the map resolution, enlarged to fit --max-px).
    #[arg(long, value_name = "M", value_parser = positive_f64)]
    pixel: Option<f64>,
    /// Draw free space in light grey (top view).
    #[arg(long)]
    free: bool,
    /// Longest side of the picture, pixels.
    #[arg(long, value_name = "N", default_value_t = render::DEFAULT_MAX_PX, value_parser = clap::value_parser!(u32).range(1..=32768))]
    max_px: u32,
}

#[derive(Debug, clap::Args)]
#[command(allow_negative_numbers = true)]
struct PlanArgs {
    /// Start position X Y Z, metres (world frame); the robot starts at rest.
    #[arg(long, num_args = 3, value_names = ["X", "Y", "Z"], required = true, value_parser = finite_f64, allow_hyphen_values = true)]
    from: Vec<f64>,
    /// Goal position X Y Z, metres; the robot ends at rest.
    #[arg(long, num_args = 3, value_names = ["X", "Y", "Z"], required = true, value_parser = finite_f64, allow_hyphen_values = true)]
    to: Vec<f64>,
    /// Half edge of the robot's cube, metres.
    #[arg(long, value_name = "R", default_value_t = 0.3, value_parser = non_negative_f64)]
    radius: f64,
    /// Speed limit, m/s.
    #[arg(long, value_name = "V", default_value_t = 2.0, value_parser = positive_f64)]
    vmax: f64,
    /// Acceleration limit, m/s².
    #[arg(long, value_name = "A", default_value_t = 2.0, value_parser = positive_f64)]
    amax: f64,
    /// A* cell edge, metres (default: the server's, two voxels).
    #[arg(long, value_name = "C", value_parser = positive_f64)]
    cell: Option<f64>,
    /// Let the robot fly through unknown space.
    #[arg(long)]
    allow_unknown: bool,
    /// Time allowed for the plan, milliseconds (default: no limit).
    #[arg(long, value_name = "MS", value_parser = clap::value_parser!(u64).range(1..=u64::from(u32::MAX)))]
    deadline_ms: Option<u64>,
    /// Print the whole reply as JSON instead of the summary.
    #[arg(long)]
    json: bool,
    /// Where to draw the plan (PNG).
    #[arg(long, value_name = "PATH", default_value = "plan.png")]
    out: PathBuf,
}

/// Longest side of each view of `canopy plan`'s picture, pixels.
const PLAN_MAX_PX: u32 = 2048;

// Coordinates take `allow_hyphen_values` as well as the command's `allow_negative_numbers`:
// clap's negative-number test does not know exponents (`-1e-3`).
#[derive(Debug, Subcommand)]
enum Query {
    /// Print `occupied`, `free` or `unknown` for the box [X0 Y0 Z0] - [X1 Y1 Z1] (metres).
    #[command(allow_negative_numbers = true)]
    Box {
        /// Min corner x, metres.
        #[arg(value_name = "X0", value_parser = finite_f64, allow_hyphen_values = true)]
        x0: f64,
        /// Min corner y, metres.
        #[arg(value_name = "Y0", value_parser = finite_f64, allow_hyphen_values = true)]
        y0: f64,
        /// Min corner z, metres.
        #[arg(value_name = "Z0", value_parser = finite_f64, allow_hyphen_values = true)]
        z0: f64,
        /// Max corner x, metres.
        #[arg(value_name = "X1", value_parser = finite_f64, allow_hyphen_values = true)]
        x1: f64,
        /// Max corner y, metres.
        #[arg(value_name = "Y1", value_parser = finite_f64, allow_hyphen_values = true)]
        y1: f64,
        /// Max corner z, metres.
        #[arg(value_name = "Z1", value_parser = finite_f64, allow_hyphen_values = true)]
        z1: f64,
    },
    /// Print the state and log-odds of the voxel holding the point X Y Z (metres), as
    /// `<state> logodds=<value>`.
    #[command(allow_negative_numbers = true)]
    Point {
        /// x, metres.
        #[arg(value_name = "X", value_parser = finite_f64, allow_hyphen_values = true)]
        x: f64,
        /// y, metres.
        #[arg(value_name = "Y", value_parser = finite_f64, allow_hyphen_values = true)]
        y: f64,
        /// z, metres.
        #[arg(value_name = "Z", value_parser = finite_f64, allow_hyphen_values = true)]
        z: f64,
    },
}

fn finite_f64(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(v) if v.is_finite() => Ok(v),
        Ok(_) => Err(format!("{s:?} is not a finite number")),
        Err(e) => Err(format!("{s:?} is not a number: {e}")),
    }
}

fn non_negative_f64(s: &str) -> Result<f64, String> {
    let v = finite_f64(s)?;
    if v >= 0.0 {
        Ok(v)
    } else {
        Err(format!("{s} is negative"))
    }
}

fn positive_f64(s: &str) -> Result<f64, String> {
    let v = finite_f64(s)?;
    if v > 0.0 {
        Ok(v)
    } else {
        Err(format!("{s} is not positive"))
    }
}

/// The format named by a map file's extension, or an error naming the path.
fn format_of(path: &Path) -> anyhow::Result<MapFormat> {
    MapFormat::from_path(path).with_context(|| {
        format!(
            "{}: cannot tell the map format: the name must end in .bt or .ot",
            path.display()
        )
    })
}

fn main() -> ExitCode {
    let cli = match Cli::try_parse() {
        Ok(cli) => cli,
        Err(e) => e.exit(),
    };
    let runtime = match tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
    {
        Ok(rt) => rt,
        Err(e) => {
            eprintln!("error: cannot start the async runtime: {e}");
            return ExitCode::FAILURE;
        }
    };
    match runtime.block_on(run(cli)) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

/// The token, CA and domain of the global options, read from their files.
fn connect_options(cli: &Cli) -> anyhow::Result<ConnectOptions> {
    let token = cli
        .token_file
        .as_deref()
        .map(BearerToken::from_file)
        .transpose()
        .context("--token-file")?;
    let ca_cert_pem = cli
        .ca_cert
        .as_deref()
        .map(|path| std::fs::read(path).with_context(|| format!("--ca-cert {}", path.display())))
        .transpose()?;
    Ok(ConnectOptions {
        token,
        ca_cert_pem,
        domain: cli.tls_domain.clone(),
    })
}

async fn run(cli: Cli) -> anyhow::Result<()> {
    let connect = connect_options(&cli)?;
    if let Command::Load(args) = &cli.command {
        let mut options = LoadOptions::new(&args.recording);
        options.writers = args.writers;
        options.rate_hz = args.rate;
        options.readers = args.readers;
        options.duration = Duration::from_secs_f64(args.duration);
        options.boxes_per_batch = args.boxes;
        options.connect = connect;
        let report = load::run(&cli.server, &options).await?;
        println!("{report}");
        return Ok(());
    }
    // Check what can be checked before connecting.
    match &cli.command {
        Command::Export { out } => {
            format_of(out)?;
        }
        Command::Import { path } => {
            format_of(path)?;
        }
        _ => {}
    }
    let client = MapClient::connect_with(&cli.server, &connect).await?;
    let mut stdout = std::io::stdout().lock();
    match cli.command {
        // Run above: a load test opens its own connections.
        Command::Load(_) => {}
        Command::Ingest(args) => {
            let summary = ingest(&client, &args).await?;
            print_summary(&mut stdout, &summary)?;
        }
        Command::Query(Query::Box {
            x0,
            y0,
            z0,
            x1,
            y1,
            z1,
        }) => {
            let state = client.query_box([x0, y0, z0], [x1, y1, z1]).await?;
            writeln!(stdout, "{state}")?;
        }
        Command::Query(Query::Point { x, y, z }) => {
            let voxel = client.query_point([x, y, z]).await?;
            writeln!(stdout, "{} logodds={}", voxel.state, voxel.logodds)?;
        }
        Command::Info => {
            let info = client.info().await?;
            print_info(&mut stdout, client.url(), &info)?;
        }
        Command::Export { out } => {
            let format = format_of(&out)?;
            let bytes = client.export(format).await?;
            std::fs::write(&out, &bytes)
                .with_context(|| format!("{}: cannot write the map", out.display()))?;
            writeln!(
                stdout,
                "wrote {} ({} bytes, {format})",
                out.display(),
                bytes.len()
            )?;
        }
        Command::Import { path } => {
            let format = format_of(&path)?;
            let bytes = std::fs::read(&path)
                .with_context(|| format!("{}: cannot read the map", path.display()))?;
            let info = client.import(format, &bytes).await?;
            writeln!(
                stdout,
                "imported {} ({} bytes)",
                path.display(),
                bytes.len()
            )?;
            print_info(&mut stdout, client.url(), &info)?;
        }
        Command::Render(args) => {
            let options = RenderOptions {
                pixel_m: args.pixel,
                slice_z_m: args.slice_z,
                include_free: args.free || args.slice_z.is_some(),
                max_px: args.max_px,
            };
            let start = Instant::now();
            let rendered = render::render_map(&client, &options).await?;
            let mut png = Vec::new();
            render::encode_png(&rendered.image, &mut png).context("encoding the PNG")?;
            std::fs::write(&args.out, &png)
                .with_context(|| format!("{}: cannot write the picture", args.out.display()))?;
            let image = &rendered.image;
            writeln!(
                stdout,
                "wrote {} ({} x {} px at {:.3} m/px, {} bytes) from {} leaves in {:.0} ms",
                args.out.display(),
                image.width,
                image.height,
                image.pixel_m,
                png.len(),
                rendered.leaves,
                ms(start.elapsed())
            )?;
            match (args.slice_z, image.z_range_m) {
                (Some(z), _) => writeln!(stdout, "slice at z = {z} m")?,
                (None, Some((lo, hi))) => writeln!(
                    stdout,
                    "colour: height {lo:.2} m (purple) .. {hi:.2} m (yellow)"
                )?,
                (None, None) => writeln!(stdout, "no occupied voxels")?,
            }
        }
        Command::Plan(args) => plan(&client, &args, &mut stdout).await?,
        Command::Reset { resolution } => {
            let info = client.reset(resolution).await?;
            writeln!(stdout, "map reset: resolution {} m", info.resolution_m)?;
        }
    }
    Ok(())
}

/// `[x, y, z]` from the three values clap collected.
fn point(v: &[f64], what: &str) -> anyhow::Result<[f64; 3]> {
    match v {
        [x, y, z] => Ok([*x, *y, *z]),
        _ => bail!("--{what} takes three coordinates, got {}", v.len()),
    }
}

/// Plans, prints the summary or the JSON reply, draws the picture; a plan that did not
/// succeed is an error with the server's message (after the output and the picture, which
/// shows where start and goal are).
async fn plan(
    client: &MapClient,
    args: &PlanArgs,
    out: &mut impl std::io::Write,
) -> anyhow::Result<()> {
    let mut request = PlanRequest::new(point(&args.from, "from")?, point(&args.to, "to")?);
    request.robot_radius_m = args.radius;
    request.v_max_mps = args.vmax;
    request.a_max_mps2 = args.amax;
    request.cell_size_m = args.cell;
    request.allow_unknown = args.allow_unknown;
    request.deadline = args.deadline_ms.map(Duration::from_millis);
    let start = Instant::now();
    let reply = client.plan(&request).await?;
    let rpc_time = start.elapsed();
    if args.json {
        writeln!(out, "{}", reply.to_json())?;
    } else {
        print_plan(out, &reply, rpc_time)?;
    }
    let options = RenderOptions {
        max_px: PLAN_MAX_PX,
        ..RenderOptions::default()
    };
    let rendered = render_plan(client, &PlanOverlay::new(&request, &reply), &options).await?;
    let image = rendered.picture.side_by_side();
    let mut png = Vec::new();
    render::encode_png(&image, &mut png).context("encoding the PNG")?;
    std::fs::write(&args.out, &png)
        .with_context(|| format!("{}: cannot write the picture", args.out.display()))?;
    let axis = if rendered.picture.side_axis == 1 {
        "y"
    } else {
        "x"
    };
    let note = format!(
        "wrote {} ({} x {} px at {:.3} m/px, {} bytes): top view x-y, side view {axis}-z",
        args.out.display(),
        image.width,
        image.height,
        image.pixel_m,
        png.len()
    );
    // With --json, stdout holds the JSON alone.
    if args.json {
        eprintln!("{note}");
    } else {
        writeln!(out, "{note}")?;
    }
    if !reply.is_success() {
        bail!("plan: {}: {}", reply.status, reply.message);
    }
    Ok(())
}

fn print_plan(
    out: &mut impl std::io::Write,
    r: &PlanReply,
    rpc_time: Duration,
) -> std::io::Result<()> {
    let s = &r.stats;
    writeln!(out, "status        {}", r.status)?;
    writeln!(out, "message       {}", r.message)?;
    if r.is_success() {
        writeln!(out, "length        {:.2} m", r.length_m)?;
        writeln!(out, "duration      {:.2} s", r.duration_s)?;
        writeln!(
            out,
            "trajectory    {} segments, {} corridor boxes, {} path cells, {} samples",
            r.segments.len(),
            r.corridor.len(),
            r.path_cells.len(),
            r.samples.len()
        )?;
    }
    writeln!(
        out,
        "range queries {} (path {}, corridor {}, check {}); {} cells of {} m expanded",
        s.range_queries(),
        s.path_queries,
        s.corridor_queries,
        s.check_queries,
        s.cells_expanded,
        s.path_cell_m
    )?;
    writeln!(
        out,
        "query cost    path {:.0} ns, corridor {:.0} ns (mean)",
        s.mean_path_query_ns, s.mean_corridor_query_ns
    )?;
    writeln!(
        out,
        "times         path {:.1} ms, corridor {:.1} ms, qp {:.1} ms ({} solves, time scale {:.2}), check {:.1} ms, total {:.1} ms (rpc {:.1} ms)",
        s.path_time_s * 1e3,
        s.corridor_time_s * 1e3,
        s.qp_time_s * 1e3,
        s.qp_solves,
        s.time_scale,
        s.check_time_s * 1e3,
        s.total_time_s * 1e3,
        ms(rpc_time)
    )?;
    writeln!(out, "map version   {}", r.map_version)?;
    Ok(())
}

/// Replays the recording with a progress bar (a line every second when stderr is not a
/// terminal).
async fn ingest(client: &MapClient, args: &IngestArgs) -> anyhow::Result<IngestSummary> {
    let frames = recording::open(&args.recording)?;
    let total = frames.len_hint();
    let options = IngestOptions {
        rate_hz: args.rate,
        sensor_id: args.sensor_id.clone(),
        max_range_m: args.max_range,
        window: usize::try_from(args.window).context("--window is too large")?,
    };
    let mut progress = Progress::new(total);
    let result = client
        .ingest(frames, &options, |ack| progress.on_ack(ack))
        .await;
    progress.finish();
    let summary = result?;
    if summary.frames == 0 {
        bail!("{}: the recording has no frames", args.recording.display());
    }
    Ok(summary)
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

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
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

fn print_summary(out: &mut impl std::io::Write, s: &IngestSummary) -> std::io::Result<()> {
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

fn print_info(out: &mut impl std::io::Write, url: &str, info: &MapInfo) -> std::io::Result<()> {
    let v3 = |v: [f64; 3]| format!("[{}, {}, {}]", v[0], v[1], v[2]);
    writeln!(out, "server           {url}")?;
    writeln!(out, "resolution_m     {}", info.resolution_m)?;
    writeln!(out, "tree_depth       {}", info.tree_depth)?;
    match info.bounds_world_m {
        Some((lo, hi)) => writeln!(out, "bounds_world_m   {} .. {}", v3(lo), v3(hi))?,
        None => writeln!(out, "bounds_world_m   (empty map)")?,
    }
    writeln!(out, "nodes            {}", info.nodes)?;
    writeln!(out, "leaves           {}", info.leaves)?;
    writeln!(out, "occupied_leaves  {}", info.occupied_leaves)?;
    writeln!(out, "memory_bytes     {}", info.memory_bytes)?;
    writeln!(out, "frames_ingested  {}", info.frames_ingested)?;
    writeln!(out, "map_version      {}", info.map_version)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::CommandFactory as _;

    fn parse(args: &[&str]) -> Result<Cli, clap::Error> {
        Cli::try_parse_from(std::iter::once("canopy").chain(args.iter().copied()))
    }

    #[test]
    fn command_definition_is_consistent() {
        Cli::command().debug_assert();
    }

    #[test]
    fn query_box_takes_negative_coordinates() {
        let cli =
            parse(&["query", "box", "-1.5", "-2", "-.25", "1", "2e0", "-1e-1"]).expect("parses");
        assert_eq!(cli.server, DEFAULT_SERVER_URL);
        let Command::Query(Query::Box {
            x0,
            y0,
            z0,
            x1,
            y1,
            z1,
        }) = cli.command
        else {
            panic!("not a box query: {:?}", cli.command);
        };
        assert_eq!(
            [x0, y0, z0, x1, y1, z1],
            [-1.5, -2.0, -0.25, 1.0, 2.0, -0.1]
        );
    }

    #[test]
    fn token_and_tls_options_are_global_and_read_from_files() {
        let dir = tempfile::tempdir().expect("temp dir");
        let token = dir.path().join("token");
        std::fs::write(&token, "t0ken\n").expect("write");
        let token_s = token.to_str().expect("utf-8 path");
        let cli = parse(&["info", "--token-file", token_s]).expect("parses");
        let options = connect_options(&cli).expect("reads");
        assert_eq!(
            options.token.as_ref().map(BearerToken::expose),
            Some("t0ken")
        );
        assert_eq!(options.ca_cert_pem, None);
        let missing = dir.path().join("missing.pem");
        let cli = parse(&["--ca-cert", missing.to_str().expect("utf-8"), "info"]).expect("parses");
        let e = format!("{:#}", connect_options(&cli).expect_err("no such file"));
        assert!(e.contains("--ca-cert") && e.contains("missing.pem"), "{e}");
        assert!(
            parse(&["--tls-domain", "x", "info"]).is_err(),
            "--tls-domain needs --ca-cert"
        );
    }

    #[test]
    fn query_point_and_global_server() {
        let cli = parse(&[
            "query",
            "point",
            "-3",
            "0",
            "-1e-3",
            "--server",
            "http://h:1",
        ])
        .expect("parses");
        assert_eq!(cli.server, "http://h:1");
        assert!(matches!(
            cli.command,
            Command::Query(Query::Point { x, y: _, z }) if x == -3.0 && z == -1e-3
        ));
        let cli = parse(&["--server", "10.0.0.2:50051", "info"]).expect("parses");
        assert_eq!(cli.server, "10.0.0.2:50051");
        assert!(matches!(cli.command, Command::Info));
    }

    #[test]
    fn bad_query_arguments_are_rejected() {
        for args in [
            &["query", "box", "0", "0", "0", "1", "1"][..],
            &["query", "box", "0", "0", "0", "1", "1", "1", "1"],
            &["query", "box", "0", "0", "0", "1", "1", "x"],
            &["query", "box", "0", "0", "0", "1", "1", "nan"],
            &["query", "point", "0", "inf", "0"],
            &["query", "point", "0", "0"],
            &["query"],
            &[],
        ] {
            assert!(parse(args).is_err(), "{args:?} should not parse");
        }
    }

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
    fn export_import_reset() {
        let cli = parse(&["export", "--out", "map.ot"]).expect("parses");
        assert!(matches!(&cli.command, Command::Export { out } if out == Path::new("map.ot")));
        assert!(parse(&["export"]).is_err());
        let cli = parse(&["import", "map.bt"]).expect("parses");
        assert!(matches!(&cli.command, Command::Import { path } if path == Path::new("map.bt")));
        let cli = parse(&["reset"]).expect("parses");
        assert!(matches!(cli.command, Command::Reset { resolution: None }));
        let cli = parse(&["reset", "--resolution", "0.05"]).expect("parses");
        assert!(matches!(cli.command, Command::Reset { resolution: Some(r) } if r == 0.05));
        assert!(parse(&["reset", "--resolution", "0"]).is_err());
    }

    #[test]
    fn render_takes_its_options() {
        let cli = parse(&[
            "render",
            "--out",
            "m.png",
            "--slice-z",
            "-1.5",
            "--pixel",
            "0.2",
        ])
        .expect("parses");
        let Command::Render(args) = cli.command else {
            panic!("not render");
        };
        assert_eq!(args.out, PathBuf::from("m.png"));
        assert_eq!(args.slice_z, Some(-1.5));
        assert_eq!(args.pixel, Some(0.2));
        assert!(!args.free);
        assert_eq!(args.max_px, render::DEFAULT_MAX_PX);
        assert!(parse(&["render", "--out", "m.png", "--pixel", "0"]).is_err());
        assert!(parse(&["render"]).is_err());
    }

    #[test]
    fn plan_takes_points_and_limits() {
        let cli =
            parse(&["plan", "--from", "-1", "2.5", "0", "--to", "3", "-4e0", "1"]).expect("parses");
        let Command::Plan(args) = cli.command else {
            panic!("not plan");
        };
        assert_eq!(args.from, vec![-1.0, 2.5, 0.0]);
        assert_eq!(args.to, vec![3.0, -4.0, 1.0]);
        assert_eq!((args.radius, args.vmax, args.amax), (0.3, 2.0, 2.0));
        assert_eq!((args.cell, args.deadline_ms), (None, None));
        assert!(!args.json && !args.allow_unknown);
        assert_eq!(args.out, PathBuf::from("plan.png"));
        let cli = parse(&[
            "plan",
            "--from",
            "0",
            "0",
            "1",
            "--to",
            "5",
            "5",
            "1",
            "--radius",
            "0",
            "--vmax",
            "1.5",
            "--amax",
            "3",
            "--cell",
            "0.2",
            "--allow-unknown",
            "--deadline-ms",
            "50",
            "--json",
            "--out",
            "p.png",
        ])
        .expect("parses");
        let Command::Plan(args) = cli.command else {
            panic!("not plan");
        };
        assert_eq!((args.radius, args.vmax, args.amax), (0.0, 1.5, 3.0));
        assert_eq!((args.cell, args.deadline_ms), (Some(0.2), Some(50)));
        assert!(args.json && args.allow_unknown);
        for bad in [
            &["plan", "--from", "0", "0", "--to", "1", "1", "1"][..],
            &["plan", "--from", "0", "0", "0"],
            &["plan", "--from", "0", "0", "nan", "--to", "1", "1", "1"],
            &[
                "plan", "--from", "0", "0", "0", "--to", "1", "1", "1", "--radius", "-1",
            ],
            &[
                "plan", "--from", "0", "0", "0", "--to", "1", "1", "1", "--vmax", "0",
            ],
            &[
                "plan",
                "--from",
                "0",
                "0",
                "0",
                "--to",
                "1",
                "1",
                "1",
                "--deadline-ms",
                "0",
            ],
        ] {
            assert!(parse(bad).is_err(), "{bad:?} should not parse");
        }
    }

    #[test]
    fn format_from_extension() {
        assert_eq!(format_of(Path::new("out/map.bt")).ok(), Some(MapFormat::Bt));
        assert_eq!(format_of(Path::new("MAP.OT")).ok(), Some(MapFormat::Ot));
        let err = format_of(Path::new("map.png")).expect_err("not a map format");
        assert!(err.to_string().contains("map.png"), "{err}");
        assert!(format_of(Path::new("map")).is_err());
    }

    #[test]
    fn summary_prints_quantiles() {
        let ack = |ms: u64| Ack {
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
