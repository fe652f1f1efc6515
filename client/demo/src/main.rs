//! `canopy-demo`: the whole product in one command (`cargo run --release -p canopy-demo`).
//!
//! It starts the service in-process (the `canopy-server` library) on `127.0.0.1:0`, drives
//! it through the client library ([`canopy_client::MapClient`]) over real gRPC, streams a
//! recording (by default the bundled VLP-16 rotation) as fast as the server acknowledges,
//! runs a few box, point and ray queries, plans a trajectory through known free space
//! (`PlannerService.Plan`, between two points that box queries show joined through free
//! space), and writes `map.bt` (OctoMap's format, from `ExportMap`), `map.png` (a top view
//! drawn from `StreamLeaves`) and `plan.png` (the corridor and trajectory from above and
//! from the side), both figures with a title, axes in metres, a legend and a scale bar,
//! printing what it did with timings. Then it stops the server gracefully.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{bail, Context as _, Result};
use canopy_client::render::plan::{render_plan, PlanOverlay};
use canopy_client::render::{self, FreeSpace, Image, RenderOptions};
use canopy_client::{
    recording, IngestOptions, MapClient, MapFormat, Occupancy, PlanRequest, Ray, RayResult,
    UnknownSpace,
};

use canopy_server::service::{self, ServiceConfig};

/// The bundled demo recording: one real VLP-16 rotation (an OctoMap `.graph`, in
/// `server/data/`).
const BUNDLED_RECORDING: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/../../server/data/velodyne_vlp16/scans.graph"
);

/// How long the demo waits for the server to stop after the shutdown signal.
const SHUTDOWN_GRACE: Duration = Duration::from_secs(10);

/// Rays cast from the sensor, each towards a measured point of the first frame.
const RAY_TARGETS: usize = 4;

/// The demo: serve in-process on 127.0.0.1:0, stream a recording into it over gRPC, run a
/// few queries with timings, plan a trajectory, and write map.bt, map.png and plan.png.
#[derive(clap::Parser, Debug)]
#[command(name = "canopy-demo", version)]
struct Args {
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

fn main() -> std::process::ExitCode {
    let args = <Args as clap::Parser>::parse();
    match run_command(args) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

/// Runs the demo, printing its progress to stdout.
fn run_command(args: Args) -> Result<()> {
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
struct DemoOptions {
    /// The recording to stream (a `.graph` file, a KITTI folder or a PCD folder).
    input: PathBuf,
    /// Folder that receives `map.bt` and `map.png` (created if missing).
    out_dir: PathBuf,
    /// Voxel edge of the server's map, metres.
    resolution_m: f64,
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
struct DemoReport {
    /// Frames streamed and acknowledged.
    frames: u64,
    /// Points sent.
    points: u64,
    /// The exported map (`<out_dir>/map.bt`).
    bt_path: PathBuf,
    /// Its size, bytes.
    bt_bytes: usize,
    /// The picture (`<out_dir>/map.png`).
    png_path: PathBuf,
    /// Its size, bytes.
    png_bytes: usize,
    /// The picture as written to `map.png`.
    map_image: Image,
    /// The planned trajectory's length, metres (`None`: no plan succeeded).
    plan_length_m: Option<f64>,
    /// How the plan drawn treated unknown space (`None`: no plan succeeded).
    plan_unknown_space: Option<UnknownSpace>,
    /// The plan picture (`<out_dir>/plan.png`), when a plan succeeded.
    plan_png_path: Option<PathBuf>,
    /// The picture as written to `plan.png`, when a plan succeeded.
    plan_image: Option<Image>,
}

/// Runs the demo on a fresh two-thread tokio runtime, printing its progress to `out`.
///
/// # Errors
/// An unreadable recording, an unwritable `out_dir`, a server that fails to start, any
/// failed RPC, or a failed write to `out`.
fn run(options: &DemoOptions, out: &mut impl Write) -> Result<DemoReport> {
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
async fn run_async(options: &DemoOptions, out: &mut impl Write) -> Result<DemoReport> {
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
        pixel_m: info
            .bounds_world_m
            .map(|b| render::figure_pixel_m(b, info.resolution_m)),
        ..RenderOptions::default()
    };
    let rendered = render::render_map(&client, &render_options).await?;
    let title = format!("Canopy map of {}", file_name(&options.input));
    let figure = render::map_figure(&rendered, &render_options, &title);
    let mut png = Vec::new();
    render::encode_png(&figure.image, &mut png).context("encoding map.png")?;
    write_file(&png_path, &png)?;
    let image = &rendered.image;
    let colours = image.z_range_m.map_or_else(String::new, |(lo, hi)| {
        format!(", colour = height {lo:.2} m (purple) .. {hi:.2} m (yellow)")
    });
    writeln!(
        out,
        "render     {} ({} bytes, {} x {} px: top view {} x {} px at {:.3} m/px from {} leaves, axes, legend, {:.1} ms{colours})",
        png_path.display(),
        png.len(),
        figure.image.width,
        figure.image.height,
        image.width,
        image.height,
        image.pixel_m,
        rendered.leaves,
        ms(t.elapsed())
    )?;

    let planned = plan(&client, options, origin, targets, out).await?;

    Ok(DemoReport {
        frames: summary.frames,
        points: summary.points,
        bt_path,
        bt_bytes: bt.len(),
        png_path,
        png_bytes: png.len(),
        map_image: figure.image,
        plan_length_m: planned.length_m,
        plan_unknown_space: planned.unknown_space,
        plan_png_path: planned.png_path,
        plan_image: planned.image,
    })
}

/// The polar grid the demo's start and goal are chosen on, round the sensor at its height:
/// radii from `.0` to `.1` metres every `.2` metres.
const GRID_RADII_M: (f64, f64, f64) = (1.0, 4.0, 0.125);
/// Its angular step, degrees (a divisor of 360).
const GRID_STEP_DEG: u32 = 2;
/// The robot's half edge in the demo's plan through known free space, metres (a 0.5 m
/// cube: one rotation of a VLP-16 shows little free space that a larger robot fits in).
const PLAN_ROBOT_RADIUS_M: f64 = 0.25;
/// The A* cell edge of the demo's plan through known free space, in voxels: one, so that
/// the search cells grown by the robot radius fit the free space a single rotation shows.
const PLAN_CELL_VOXELS: f64 = 1.0;

/// The demo plan's start and goal, and how they were found.
#[derive(Debug, Clone, PartialEq)]
struct Ends {
    start_m: [f64; 3],
    goal_m: [f64; 3],
    /// Grid points whose robot box is known free.
    free_points: usize,
    /// Of them, those joined to the start through known free space.
    group: usize,
    /// Box queries asked.
    queries: usize,
}

/// A start and a goal the robot can reach through known free space, found with box
/// queries alone: the points of a polar grid round the sensor at its height
/// ([`GRID_RADII_M`], every [`GRID_STEP_DEG`] degrees) whose box of half edge `half_m` is
/// known free, joined to their radial and angular neighbours where the box
/// spanning both boxes is known free too (so the straight move between them is
/// free); of the largest group so joined, the two points furthest apart (the first pair
/// found, so the choice is the same every run). `None` if no two points are joined.
async fn free_ends(client: &MapClient, origin: [f64; 3], half_m: f64) -> Result<Option<Ends>> {
    let (r0, r1, dr) = GRID_RADII_M;
    let rings = ((r1 - r0) / dr).round() as usize + 1;
    let spokes = (360 / GRID_STEP_DEG) as usize;
    let point = |ring: usize, spoke: usize| {
        let r = r0 + dr * ring as f64;
        let a = f64::from(GRID_STEP_DEG) * spoke as f64;
        let (sin, cos) = a.to_radians().sin_cos();
        [origin[0] + r * cos, origin[1] + r * sin, origin[2]]
    };
    let points: Vec<[f64; 3]> = (0..rings)
        .flat_map(|ring| (0..spokes).map(move |spoke| (ring, spoke)))
        .map(|(ring, spoke)| point(ring, spoke))
        .collect();
    let robot = |p: [f64; 3]| (p.map(|v| v - half_m), p.map(|v| v + half_m));
    let boxes: Vec<_> = points.iter().map(|&p| robot(p)).collect();
    let free: Vec<bool> = client
        .query_boxes(&boxes)
        .await?
        .into_iter()
        .map(|s| s == Occupancy::Free)
        .collect();
    let mut queries = boxes.len();
    // Neighbour pairs of free points; a pair is joined if the box spanning both robot
    // boxes is free.
    let id = |ring: usize, spoke: usize| ring * spokes + spoke % spokes;
    let pairs: Vec<(usize, usize)> = (0..rings)
        .flat_map(|ring| (0..spokes).map(move |spoke| (ring, spoke)))
        .flat_map(|(ring, spoke)| {
            let a = id(ring, spoke);
            let outward = (ring + 1 < rings).then(|| (a, id(ring + 1, spoke)));
            [outward, Some((a, id(ring, spoke + 1)))]
        })
        .flatten()
        .filter(|&(a, b)| free[a] && free[b])
        .collect();
    let spans: Vec<_> = pairs
        .iter()
        .map(|&(a, b)| {
            let (lo_a, hi_a) = boxes[a];
            let (lo_b, hi_b) = boxes[b];
            (
                std::array::from_fn(|i| lo_a[i].min(lo_b[i])),
                std::array::from_fn(|i| hi_a[i].max(hi_b[i])),
            )
        })
        .collect();
    let joined = client.query_boxes(&spans).await?;
    queries += spans.len();
    let mut neighbours = vec![Vec::new(); points.len()];
    for (&(a, b), state) in pairs.iter().zip(&joined) {
        if *state == Occupancy::Free {
            neighbours[a].push(b);
            neighbours[b].push(a);
        }
    }
    // The groups, by breadth-first search; the largest (the first of equals) wins.
    let mut group_of = vec![usize::MAX; points.len()];
    let mut best: Vec<usize> = Vec::new();
    for seed in (0..points.len()).filter(|&i| free[i]) {
        if group_of[seed] != usize::MAX {
            continue;
        }
        let mut members = vec![seed];
        group_of[seed] = seed;
        let mut k = 0;
        while let Some(&p) = members.get(k) {
            k += 1;
            for &q in &neighbours[p] {
                if group_of[q] == usize::MAX {
                    group_of[q] = seed;
                    members.push(q);
                }
            }
        }
        if members.len() > best.len() {
            best = members;
        }
    }
    let dist = |a: usize, b: usize| {
        let (p, q) = (points[a], points[b]);
        (p[0] - q[0]).hypot(p[1] - q[1])
    };
    let mut far: Option<(usize, usize, f64)> = None;
    let mut sorted = best.clone();
    sorted.sort_unstable();
    for (i, &a) in sorted.iter().enumerate() {
        for &b in &sorted[i + 1..] {
            let d = dist(a, b);
            if far.is_none_or(|f| d > f.2 + 1e-9) {
                far = Some((a, b, d));
            }
        }
    }
    Ok(far.map(|(a, b, _)| Ends {
        start_m: points[a],
        goal_m: points[b],
        free_points: free.iter().filter(|f| **f).count(),
        group: best.len(),
        queries,
    }))
}

/// Plans through known free space between two points chosen by [`free_ends`]; if there
/// are none, or that plan fails, says why and plans from the sensor towards measured
/// points (at its height, at most 8 m away), letting the robot use unknown space (one
/// rotation leaves unknown gaps between its rings). Draws the first success.
async fn plan(
    client: &MapClient,
    options: &DemoOptions,
    origin: [f64; 3],
    targets: &[[f64; 3]],
    out: &mut impl Write,
) -> Result<PlanOutcome> {
    let radius_m = PLAN_ROBOT_RADIUS_M;
    let cell_m = PLAN_CELL_VOXELS * options.resolution_m;
    // The planner checks the search cell holding each end grown by the robot radius; an
    // end may lie anywhere in its cell, so the boxes checked here are one cell larger.
    let half_m = radius_m + cell_m;
    let t = Instant::now();
    let ends = free_ends(client, origin, half_m).await?;
    let mut requests = Vec::new();
    match &ends {
        Some(e) => {
            writeln!(
                out,
                "plan       start and goal: of {} grid points round the sensor at its height, {} have a known free {:.1} m cube round them (the robot's {:.1} m and a {cell_m} m search cell), {} are joined through known free space; the two furthest apart ({} box queries, {:.1} ms)",
                (((GRID_RADII_M.1 - GRID_RADII_M.0) / GRID_RADII_M.2).round() as u32 + 1)
                    * (360 / GRID_STEP_DEG),
                e.free_points,
                2.0 * half_m,
                2.0 * radius_m,
                e.group,
                e.queries,
                ms(t.elapsed())
            )?;
            requests.push(PlanRequest {
                deadline: Some(Duration::from_secs(2)),
                cell_size_m: Some(cell_m),
                robot_radius_m: radius_m,
                ..PlanRequest::new(e.start_m, e.goal_m)
            });
        }
        None => writeln!(
            out,
            "plan       no two points round the sensor are joined through known free space ({:.1} ms)",
            ms(t.elapsed())
        )?,
    }
    // The fallback: from the sensor through unknown space.
    requests.extend(targets.iter().filter_map(|p| {
        let d = [p[0] - origin[0], p[1] - origin[1]];
        let range = d[0].hypot(d[1]);
        let s = (8.0f64).min(0.6 * range) / range;
        (range > 3.0).then(|| PlanRequest {
            unknown_space: UnknownSpace::Traversable,
            deadline: Some(Duration::from_secs(2)),
            ..PlanRequest::new(
                origin,
                [origin[0] + d[0] * s, origin[1] + d[1] * s, origin[2]],
            )
        })
    }));
    for (k, req) in requests.iter().enumerate() {
        let t = Instant::now();
        let reply = client.plan(req).await?;
        let rpc_ms = ms(t.elapsed());
        let space = match req.unknown_space {
            UnknownSpace::Blocked => "known free space",
            UnknownSpace::Traversable => "known and unknown space",
        };
        let (start, goal) = (req.start.position_m, req.goal.position_m);
        if !reply.is_success() {
            // Say why the first plan of each kind failed; skip the rest quietly.
            let first_of_kind = requests[..k]
                .iter()
                .all(|r| r.unknown_space != req.unknown_space);
            if first_of_kind {
                writeln!(
                    out,
                    "plan       {} -> {} through {space}: failed: {} ({rpc_ms:.1} ms)",
                    v3(start),
                    v3(goal),
                    reply.message
                )?;
            }
            continue;
        }
        let s = &reply.stats;
        writeln!(
            out,
            "plan       {} -> {} through {space}: {:.2} m in {:.2} s, {} corridor boxes, {} segments",
            v3(start),
            v3(goal),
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
        let render_options = RenderOptions {
            free_space: FreeSpace::Shown,
            ..RenderOptions::default()
        };
        let rendered = render_plan(client, &PlanOverlay::new(req, &reply), &render_options).await?;
        let info = &rendered.info;
        let title = [
            format!("Canopy plan through {space}"),
            format!(
                "{} -> {}: {:.2} m in {:.2} s, {} corridor boxes; robot a {:.1} m cube",
                v3(start),
                v3(goal),
                reply.length_m,
                reply.duration_s,
                reply.corridor.len(),
                2.0 * req.robot_radius_m
            ),
            format!(
                "Map of {}: {} m voxels, version {}; {:.3} m per pixel",
                file_name(&options.input),
                info.resolution_m,
                info.map_version,
                rendered.picture.top.pixel_m
            ),
        ];
        let figure = rendered.picture.figure(&title);
        let mut png = Vec::new();
        render::encode_png(&figure.image, &mut png).context("encoding plan.png")?;
        let path = options.out_dir.join("plan.png");
        write_file(&path, &png)?;
        writeln!(
            out,
            "render     {} ({} bytes, {} x {} px: top and side views at {:.3} m/px, {:.1} ms)",
            path.display(),
            png.len(),
            figure.image.width,
            figure.image.height,
            rendered.picture.top.pixel_m,
            ms(t.elapsed())
        )?;
        return Ok(PlanOutcome {
            length_m: Some(reply.length_m),
            unknown_space: Some(req.unknown_space),
            png_path: Some(path),
            image: Some(figure.image),
        });
    }
    writeln!(out, "plan       no trajectory found; no plan.png")?;
    Ok(PlanOutcome {
        length_m: None,
        unknown_space: None,
        png_path: None,
        image: None,
    })
}

/// What [`plan`] did.
struct PlanOutcome {
    length_m: Option<f64>,
    unknown_space: Option<UnknownSpace>,
    png_path: Option<PathBuf>,
    image: Option<Image>,
}

/// The last component of `path`, or the whole path.
fn file_name(path: &Path) -> String {
    path.file_name().map_or_else(
        || path.display().to_string(),
        |n| n.to_string_lossy().into_owned(),
    )
}

fn write_file(path: &Path, bytes: &[u8]) -> Result<()> {
    std::fs::write(path, bytes).with_context(|| format!("writing {}", path.display()))
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    /// The width and height a PNG's header gives.
    fn png_size(png: &[u8]) -> (u32, u32) {
        assert!(png.starts_with(b"\x89PNG\r\n\x1a\n") && &png[12..16] == b"IHDR");
        let be = |i: usize| u32::from_be_bytes([png[i], png[i + 1], png[i + 2], png[i + 3]]);
        (be(16), be(20))
    }

    /// Pixels of colour `rgb` in `image`.
    fn count(image: &Image, rgb: [u8; 3]) -> usize {
        (0..image.height)
            .flat_map(|r| (0..image.width).map(move |c| (c, r)))
            .filter(|&(c, r)| image.rgb(c, r) == Some(rgb))
            .count()
    }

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
        assert!(log.contains("stopped gracefully"), "{log}");

        // map.png: a readable figure of the map, not blank.
        let png = std::fs::read(&report.png_path).unwrap();
        assert_eq!(png.len(), report.png_bytes);
        let map = &report.map_image;
        assert_eq!(png_size(&png), (map.width, map.height), "{log}");
        assert!(map.width >= 1000 && map.height >= 1000, "{log}");
        assert!(count(map, render::FREE_RGB) > 50_000, "free space drawn");
        assert!(count(map, render::INK_RGB) > 5_000, "text and axes drawn");
        let ramp_ends = [render::ramp_colour(0.0), render::ramp_colour(1.0)];
        assert!(
            ramp_ends.iter().all(|&c| count(map, c) > 0),
            "heights drawn"
        );

        // The first plan goes through known free space and succeeds.
        let plans: Vec<&str> = log
            .lines()
            .filter(|l| l.starts_with("plan ") && l.contains(" -> "))
            .collect();
        assert!(
            plans
                .first()
                .is_some_and(|l| l.contains("through known free space: ") && !l.contains("failed")),
            "{log}"
        );
        assert_eq!(
            report.plan_unknown_space,
            Some(UnknownSpace::Blocked),
            "{log}"
        );
        let length = report.plan_length_m.expect("the demo plans a trajectory");
        assert!(length > 2.0, "{log}");

        // plan.png: both views, readable, with the corridor, the trajectory and its ends.
        let plan_png = std::fs::read(report.plan_png_path.unwrap()).unwrap();
        let plan = report.plan_image.unwrap();
        assert_eq!(png_size(&plan_png), (plan.width, plan.height), "{log}");
        assert!(plan.width >= 1000 && plan.height >= 500, "{log}");
        for (rgb, least) in [
            (render::TRAJECTORY_RGB, 500),
            (render::CORRIDOR_RGB, 500),
            (render::START_RGB, 50),
            (render::GOAL_RGB, 50),
            (render::FREE_RGB, 10_000),
            (render::INK_RGB, 5_000),
        ] {
            assert!(count(&plan, rgb) >= least, "{rgb:?}: {log}");
        }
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
