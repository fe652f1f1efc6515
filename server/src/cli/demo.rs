//! `canopy-server demo`: the whole product in one command.
//!
//! It starts the service in-process on `127.0.0.1:0`, drives it through the client library
//! ([`canopy_client::MapClient`]) over real gRPC, streams a recording (by default the
//! bundled VLP-16 rotation) as fast as the server acknowledges, runs a few box, point and
//! ray queries, plans a trajectory through the map (`PlannerService.Plan`), and writes
//! `map.bt` (OctoMap's format, from `ExportMap`), `map.png` (a top view drawn from
//! `StreamLeaves`) and `plan.png` (the corridor and trajectory from above and from the
//! side), printing what it did with timings. Then it stops the server gracefully.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{bail, Context as _, Result};
use canopy_client::render::plan::{render_plan, PlanOverlay};
use canopy_client::render::{self, FreeSpace, RenderOptions};
use canopy_client::{
    recording, IngestOptions, MapClient, MapFormat, PlanRequest, Ray, RayResult, UnknownSpace,
};

use canopy_server::service::{self, ServiceConfig};

/// The bundled demo recording: one real VLP-16 rotation (an OctoMap `.graph`).
pub const BUNDLED_RECORDING: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/data/velodyne_vlp16/scans.graph"
);

/// How long the demo waits for the server to stop after the shutdown signal.
const SHUTDOWN_GRACE: Duration = Duration::from_secs(10);

/// Rays cast from the sensor, each towards a measured point of the first frame.
const RAY_TARGETS: usize = 4;

// No doc comment: clap would take it for the subcommand's, which `Command::Demo` gives.
#[derive(clap::Args, Debug)]
pub(crate) struct Args {
    /// The recording to stream (default: the bundled VLP-16 rotation).
    #[arg(long, default_value = BUNDLED_RECORDING)]
    input: PathBuf,
    /// Folder for map.bt and map.png.
    #[arg(long, default_value = ".")]
    out_dir: PathBuf,
    /// Voxel edge in metres.
    #[arg(long, default_value_t = 0.1)]
    resolution: f64,
}

/// `canopy-server demo`: runs the demo, printing its progress to stdout.
pub(crate) fn run_command(args: Args) -> Result<()> {
    let Args {
        input,
        out_dir,
        resolution,
    } = args;
    let options = DemoOptions {
        input,
        out_dir,
        resolution_m: resolution,
    };
    run(&options, &mut std::io::stdout().lock()).map(|_| ())
}

/// What the demo reads and where it writes.
#[derive(Debug, Clone, PartialEq)]
pub struct DemoOptions {
    /// The recording to stream (a `.graph` file, a KITTI folder or a PCD folder).
    pub input: PathBuf,
    /// Folder that receives `map.bt` and `map.png` (created if missing).
    pub out_dir: PathBuf,
    /// Voxel edge of the server's map, metres.
    pub resolution_m: f64,
}

impl Default for DemoOptions {
    /// The bundled recording, the current folder, 0.1 m.
    fn default() -> Self {
        DemoOptions {
            input: PathBuf::from(BUNDLED_RECORDING),
            out_dir: PathBuf::from("."),
            resolution_m: 0.1,
        }
    }
}

/// What the demo produced.
#[derive(Debug, Clone, PartialEq)]
pub struct DemoReport {
    /// Frames streamed and acknowledged.
    pub frames: u64,
    /// Points sent.
    pub points: u64,
    /// The exported map (`<out_dir>/map.bt`).
    pub bt_path: PathBuf,
    /// Its size, bytes.
    pub bt_bytes: usize,
    /// The picture (`<out_dir>/map.png`).
    pub png_path: PathBuf,
    /// Its size, bytes.
    pub png_bytes: usize,
    /// The planned trajectory's length, metres (`None`: no plan succeeded).
    pub plan_length_m: Option<f64>,
    /// The plan picture (`<out_dir>/plan.png`), when a plan succeeded.
    pub plan_png_path: Option<PathBuf>,
}

/// Runs the demo on a fresh two-thread tokio runtime, printing its progress to `out`.
///
/// # Errors
/// An unreadable recording, an unwritable `out_dir`, a server that fails to start, any
/// failed RPC, or a failed write to `out`.
pub fn run(options: &DemoOptions, out: &mut impl Write) -> Result<DemoReport> {
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .context("starting the async runtime")?;
    runtime.block_on(run_async(options, out))
}

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

fn v3(v: [f64; 3]) -> String {
    format!("[{:.2}, {:.2}, {:.2}]", v[0], v[1], v[2])
}

fn add(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}

/// The demo itself, on the caller's runtime.
///
/// # Errors
/// As [`run`].
pub async fn run_async(options: &DemoOptions, out: &mut impl Write) -> Result<DemoReport> {
    let total = Instant::now();
    std::fs::create_dir_all(&options.out_dir)
        .with_context(|| format!("--out-dir {}", options.out_dir.display()))?;
    let input = &options.input;
    let frames: Vec<_> = recording::open(input)
        .with_context(|| format!("--input {}", input.display()))?
        .collect::<std::result::Result<_, _>>()
        .with_context(|| format!("--input {}", input.display()))?;
    let Some(first) = frames.first() else {
        bail!("--input {}: the recording has no frames", input.display());
    };
    let origin = first.origin_world().map(f64::from);
    // A few measured points of the first frame, spread over the rotation, as ray targets.
    let world = first.points_world();
    let targets: Vec<[f64; 3]> = (0..RAY_TARGETS)
        .filter_map(|k| world.get(k * world.len() / RAY_TARGETS))
        .map(|p| p.map(f64::from))
        .collect();

    // The server, in-process.
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0")
        .await
        .context("binding 127.0.0.1:0")?;
    let addr = listener.local_addr().context("the listener's address")?;
    let config = ServiceConfig {
        resolution_m: options.resolution_m,
        ..ServiceConfig::default()
    };
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let server = tokio::spawn(service::serve(listener, config, async {
        // A dropped sender also means stop.
        let _ = stop_rx.await;
    }));
    let url = format!("http://{addr}");
    writeln!(
        out,
        "server     listening on {url} (in-process, resolution {} m)",
        options.resolution_m
    )?;

    let result = drive(&url, options, frames, origin, &targets, out).await;

    // Stop the server gracefully, whether or not the demo succeeded.
    let t = Instant::now();
    let _ = stop_tx.send(());
    let stopped = tokio::time::timeout(SHUTDOWN_GRACE, server).await;
    let report = result?;
    match stopped {
        Ok(joined) => joined.context("server task")?.context("server")?,
        Err(_) => bail!(
            "the server did not stop within {} s",
            SHUTDOWN_GRACE.as_secs()
        ),
    }
    writeln!(
        out,
        "server     stopped gracefully in {:.1} ms",
        ms(t.elapsed())
    )?;
    writeln!(out, "total      {:.3} s", total.elapsed().as_secs_f64())?;
    Ok(report)
}

/// The client side of the demo: ingest, queries, info, export, render.
async fn drive(
    url: &str,
    options: &DemoOptions,
    frames: Vec<recording::Frame>,
    origin: [f64; 3],
    targets: &[[f64; 3]],
    out: &mut impl Write,
) -> Result<DemoReport> {
    let t = Instant::now();
    let client = MapClient::connect(url).await?;
    writeln!(out, "client     connected in {:.1} ms", ms(t.elapsed()))?;

    // Ingest.
    let n_frames = frames.len();
    let summary = client
        .ingest(
            frames.into_iter().map(Ok),
            &IngestOptions::default(),
            |_| {},
        )
        .await?;
    let q = |x| summary.latency_quantile(x).map_or(0.0, ms);
    writeln!(
        out,
        "ingest     {} frames ({} read), {} points ({} used, {} skipped) from {}",
        summary.frames,
        n_frames,
        summary.points,
        summary.points_used,
        summary.points_skipped,
        options.input.display()
    )?;
    writeln!(
        out,
        "ingest     {:.1} ms, {:.0} points/s; ack latency p50 {:.1} ms, max {:.1} ms",
        ms(summary.wall),
        summary.points_per_s(),
        q(0.5),
        q(1.0)
    )?;
    let apply_s: f64 = summary.acks.iter().map(|a| a.apply_time_s).sum();
    writeln!(
        out,
        "ingest     server apply time {:.1} ms in all",
        apply_s * 1e3
    )?;

    let info = client.info().await?;
    let bounds = info.bounds_world_m;

    // Box queries, one RPC each so that each has its own latency.
    writeln!(out, "sensor     first frame's origin {}", v3(origin))?;
    let mut boxes = vec![
        (
            "1 m cube at the sensor",
            (add(origin, [-0.5; 3]), add(origin, [0.5; 3])),
        ),
        (
            "2 m cube 5 m ahead (+x)",
            (add(origin, [4.0, -1.0, -1.0]), add(origin, [6.0, 1.0, 1.0])),
        ),
        (
            "0.2 m cube 1 km away",
            (
                add(origin, [1000.0, 1000.0, 0.0]),
                add(origin, [1000.2, 1000.2, 0.2]),
            ),
        ),
    ];
    if let Some((lo, hi)) = bounds {
        boxes.insert(
            1,
            (
                "1 m column under the sensor, down to the map floor",
                (
                    [origin[0] - 0.5, origin[1] - 0.5, lo[2]],
                    [origin[0] + 0.5, origin[1] + 0.5, origin[2] - 0.5],
                ),
            ),
        );
        boxes.push(("the whole map", (lo, hi)));
    }
    for (name, (lo, hi)) in &boxes {
        if lo[2] >= hi[2] {
            continue;
        }
        let t = Instant::now();
        let state = client.query_box(*lo, *hi).await?;
        writeln!(
            out,
            "query box  {name}: {} .. {} -> {state} ({:.2} ms)",
            v3(*lo),
            v3(*hi),
            ms(t.elapsed())
        )?;
    }
    let batch: Vec<_> = boxes
        .iter()
        .map(|(_, b)| *b)
        .filter(|b| b.0[2] < b.1[2])
        .collect();
    let t = Instant::now();
    let states = client.query_boxes(&batch).await?;
    writeln!(
        out,
        "query box  the {} boxes in one QueryBoxes batch: {:.2} ms",
        states.len(),
        ms(t.elapsed())
    )?;

    // The origin, a measured point and a few rays.
    let measured = targets.first().map(|&p| (p, " (a measured point)"));
    for (p, what) in std::iter::once((origin, "")).chain(measured) {
        let t = Instant::now();
        let voxel = client.query_point(p).await?;
        writeln!(
            out,
            "query pt   {}{what} -> {} logodds {:.3} ({:.2} ms)",
            v3(p),
            voxel.state,
            voxel.logodds,
            ms(t.elapsed())
        )?;
    }
    let rays: Vec<Ray> = targets
        .iter()
        .map(|p| {
            let d = [p[0] - origin[0], p[1] - origin[1], p[2] - origin[2]];
            let range = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
            Ray {
                origin_world_m: origin,
                direction_world: d,
                max_range_m: range + 1.0,
                unknown_space: UnknownSpace::Blocked,
            }
        })
        .filter(|r| r.max_range_m > 1.0 + options.resolution_m)
        .collect();
    let t = Instant::now();
    let hits = client.cast_rays(&rays).await?;
    let ray_ms = ms(t.elapsed());
    for (ray, hit) in rays.iter().zip(&hits) {
        let what = match hit {
            RayResult::Clear => format!("clear for {:.1} m", ray.max_range_m),
            RayResult::Occupied {
                voxel_centre_world_m,
                distance_m,
            } => format!(
                "occupied voxel at {} ({distance_m:.2} m)",
                v3(*voxel_centre_world_m)
            ),
            RayResult::Unknown {
                voxel_centre_world_m,
                distance_m,
            } => format!(
                "unknown voxel at {} ({distance_m:.2} m)",
                v3(*voxel_centre_world_m)
            ),
        };
        let d = ray.direction_world;
        writeln!(
            out,
            "cast ray   from the sensor towards {} (a measured point): {what}",
            v3(add(origin, d))
        )?;
    }
    writeln!(
        out,
        "cast ray   the {} rays in one CastRays batch: {ray_ms:.2} ms",
        hits.len()
    )?;

    // Map info.
    let info = client.info().await?;
    writeln!(
        out,
        "map        {} nodes, {} leaves ({} occupied), {:.1} MB, version {}, {} frames",
        info.nodes,
        info.leaves,
        info.occupied_leaves,
        info.memory_bytes as f64 / 1e6,
        info.map_version,
        info.frames_ingested
    )?;
    if let Some((lo, hi)) = info.bounds_world_m {
        writeln!(out, "map        bounds {} .. {} m", v3(lo), v3(hi))?;
    }

    // Export and render.
    let bt_path = options.out_dir.join("map.bt");
    let t = Instant::now();
    let bt = client.export(MapFormat::Bt).await?;
    write_file(&bt_path, &bt)?;
    writeln!(
        out,
        "export     {} ({} bytes, ExportMap {:.1} ms)",
        bt_path.display(),
        bt.len(),
        ms(t.elapsed())
    )?;

    let png_path = options.out_dir.join("map.png");
    let t = Instant::now();
    let render_options = RenderOptions {
        free_space: FreeSpace::Shown,
        ..RenderOptions::default()
    };
    let rendered = render::render_map(&client, &render_options).await?;
    let mut png = Vec::new();
    render::encode_png(&rendered.image, &mut png).context("encoding map.png")?;
    write_file(&png_path, &png)?;
    let image = &rendered.image;
    let colours = image.z_range_m.map_or_else(String::new, |(lo, hi)| {
        format!(", colour = height {lo:.2} m (purple) .. {hi:.2} m (yellow)")
    });
    writeln!(
        out,
        "render     {} ({} bytes, {} x {} px at {:.2} m/px from {} leaves, {:.1} ms{colours})",
        png_path.display(),
        png.len(),
        image.width,
        image.height,
        image.pixel_m,
        rendered.leaves,
        ms(t.elapsed())
    )?;

    let (plan_length_m, plan_png_path) = plan(&client, options, origin, targets, out).await?;

    Ok(DemoReport {
        frames: summary.frames,
        points: summary.points,
        bt_path,
        bt_bytes: bt.len(),
        png_path,
        png_bytes: png.len(),
        plan_length_m,
        plan_png_path,
    })
}

/// Plans from the sensor towards measured points, at the sensor's height and at most
/// 8 m away, first through known free space only, then (one rotation leaves unknown gaps
/// between its rings) letting the robot use unknown space. Draws the first success.
async fn plan(
    client: &MapClient,
    options: &DemoOptions,
    origin: [f64; 3],
    targets: &[[f64; 3]],
    out: &mut impl Write,
) -> Result<(Option<f64>, Option<PathBuf>)> {
    let goals: Vec<[f64; 3]> = targets
        .iter()
        .filter_map(|p| {
            let d = [p[0] - origin[0], p[1] - origin[1]];
            let range = d[0].hypot(d[1]);
            let s = (8.0f64).min(0.6 * range) / range;
            (range > 3.0).then(|| [origin[0] + d[0] * s, origin[1] + d[1] * s, origin[2]])
        })
        .collect();
    for unknown_space in [UnknownSpace::Blocked, UnknownSpace::Traversable] {
        for goal in &goals {
            let req = PlanRequest {
                unknown_space,
                deadline: Some(Duration::from_secs(2)),
                ..PlanRequest::new(origin, *goal)
            };
            let t = Instant::now();
            let reply = client.plan(&req).await?;
            let rpc_ms = ms(t.elapsed());
            let space = match unknown_space {
                UnknownSpace::Blocked => "known free space",
                UnknownSpace::Traversable => "known and unknown space",
            };
            if !reply.is_success() {
                if goal != &goals[0] {
                    continue;
                }
                writeln!(
                    out,
                    "plan       {} -> {} through {space}: {} ({rpc_ms:.1} ms)",
                    v3(origin),
                    v3(*goal),
                    reply.message
                )?;
                continue;
            }
            let s = &reply.stats;
            writeln!(
                out,
                "plan       {} -> {} through {space}: {:.2} m in {:.2} s, {} corridor boxes, {} segments",
                v3(origin),
                v3(*goal),
                reply.length_m,
                reply.duration_s,
                reply.corridor.len(),
                reply.segments.len()
            )?;
            writeln!(
                out,
                "plan       {:.1} ms (A* {:.1}, corridor {:.1}, QP {:.1}, check {:.1}; RPC {rpc_ms:.1}), {} box queries (A* {}, corridor {}, check {})",
                s.total_time_s * 1e3,
                s.path_time_s * 1e3,
                s.corridor_time_s * 1e3,
                s.qp_time_s * 1e3,
                s.check_time_s * 1e3,
                s.range_queries(),
                s.path_queries,
                s.corridor_queries,
                s.check_queries
            )?;
            let t = Instant::now();
            let rendered = render_plan(
                client,
                &PlanOverlay::new(&req, &reply),
                &RenderOptions::default(),
            )
            .await?;
            let image = rendered.picture.side_by_side();
            let mut png = Vec::new();
            render::encode_png(&image, &mut png).context("encoding plan.png")?;
            let path = options.out_dir.join("plan.png");
            write_file(&path, &png)?;
            writeln!(
                out,
                "render     {} ({} bytes, top and side views, {:.1} ms)",
                path.display(),
                png.len(),
                ms(t.elapsed())
            )?;
            return Ok((Some(reply.length_m), Some(path)));
        }
    }
    writeln!(
        out,
        "plan       no trajectory found towards the measured points"
    )?;
    Ok((None, None))
}

fn write_file(path: &Path, bytes: &[u8]) -> Result<()> {
    std::fs::write(path, bytes).with_context(|| format!("writing {}", path.display()))
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn demo_writes_the_map_and_the_picture() {
        let dir = tempfile::tempdir().unwrap();
        let options = DemoOptions {
            out_dir: dir.path().join("out"),
            ..DemoOptions::default()
        };
        let mut log = Vec::new();
        let report = run(&options, &mut log).unwrap();
        let log = String::from_utf8(log).unwrap();
        assert!(report.frames > 0 && report.points > 0, "{log}");
        let bt = std::fs::read(&report.bt_path).unwrap();
        assert_eq!(bt.len(), report.bt_bytes);
        assert!(bt.starts_with(b"# Octomap OcTree binary file"), "{log}");
        let png = std::fs::read(&report.png_path).unwrap();
        assert_eq!(png.len(), report.png_bytes);
        assert!(png.starts_with(b"\x89PNG\r\n\x1a\n"), "{log}");
        let length = report.plan_length_m.expect("the demo plans a trajectory");
        assert!(length > 2.0, "{log}");
        let plan_png = std::fs::read(report.plan_png_path.unwrap()).unwrap();
        assert!(plan_png.starts_with(b"\x89PNG\r\n\x1a\n"), "{log}");
        assert!(log.contains("stopped gracefully"), "{log}");
    }

    #[test]
    fn demo_names_a_missing_input() {
        let dir = tempfile::tempdir().unwrap();
        let options = DemoOptions {
            input: dir.path().join("nothing.graph"),
            out_dir: dir.path().to_path_buf(),
            ..DemoOptions::default()
        };
        let err = run(&options, &mut Vec::new()).unwrap_err();
        assert!(format!("{err:#}").contains("nothing.graph"), "{err:#}");
    }
}
