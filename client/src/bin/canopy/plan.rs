//! `canopy plan`: a trajectory through the map's free space, printed and drawn.

use std::io::Write;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{bail, Context as _};
use canopy_client::map_client::PlanOutput;
use canopy_client::render::plan::{render_plan, PlanOverlay};
use canopy_client::render::{self, RenderOptions};
use canopy_client::{MapClient, PlanReply, PlanRequest, UnknownSpace};

use crate::args::{finite_f64, non_negative_f64, positive_f64};
use crate::ms;

#[derive(Debug, clap::Args)]
#[command(allow_negative_numbers = true)]
pub(crate) struct PlanArgs {
    /// Start position X Y Z, metres (world frame); the robot starts at rest.
    #[arg(long, num_args = 3, value_names = ["X", "Y", "Z"], required = true, value_parser = finite_f64, allow_hyphen_values = true)]
    pub(crate) from: Vec<f64>,
    /// Goal position X Y Z, metres; the robot ends at rest.
    #[arg(long, num_args = 3, value_names = ["X", "Y", "Z"], required = true, value_parser = finite_f64, allow_hyphen_values = true)]
    pub(crate) to: Vec<f64>,
    /// Half edge of the robot's cube, metres.
    #[arg(long, value_name = "R", default_value_t = 0.3, value_parser = non_negative_f64)]
    pub(crate) radius: f64,
    /// Speed limit, m/s.
    #[arg(long, value_name = "V", default_value_t = 2.0, value_parser = positive_f64)]
    pub(crate) vmax: f64,
    /// Acceleration limit, m/s².
    #[arg(long, value_name = "A", default_value_t = 2.0, value_parser = positive_f64)]
    pub(crate) amax: f64,
    /// A* cell edge, metres (default: the server's, two voxels).
    #[arg(long, value_name = "C", value_parser = positive_f64)]
    pub(crate) cell: Option<f64>,
    /// Let the robot fly through unknown space.
    #[arg(long)]
    pub(crate) allow_unknown: bool,
    /// Time allowed for the plan, milliseconds (default: no limit).
    #[arg(long, value_name = "MS", value_parser = clap::value_parser!(u64).range(1..=u64::from(u32::MAX)))]
    pub(crate) deadline_ms: Option<u64>,
    /// Print the whole reply as JSON instead of the summary.
    #[arg(long)]
    pub(crate) json: bool,
    /// Ask for the path and the corridor only (no trajectory), and print the corridor's
    /// boxes.
    #[arg(long)]
    pub(crate) corridor_only: bool,
    /// Where to draw the plan (PNG).
    #[arg(long, value_name = "PATH", default_value = "plan.png")]
    pub(crate) out: PathBuf,
    /// Draw the two views alone, side by side: no title, axes, legend or scale bar.
    #[arg(long)]
    pub(crate) plain: bool,
}

/// Longest side of each view of `canopy plan`'s picture, pixels.
const PLAN_MAX_PX: u32 = 2048;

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
pub(crate) async fn run(
    client: &MapClient,
    args: &PlanArgs,
    out: &mut impl Write,
) -> anyhow::Result<()> {
    let mut request = PlanRequest::new(point(&args.from, "from")?, point(&args.to, "to")?);
    request.robot_radius_m = args.radius;
    request.v_max_mps = args.vmax;
    request.a_max_mps2 = args.amax;
    request.cell_size_m = args.cell;
    request.unknown_space = match args.allow_unknown {
        false => UnknownSpace::Blocked,
        true => UnknownSpace::Traversable,
    };
    request.deadline = args.deadline_ms.map(Duration::from_millis);
    request.output = match args.corridor_only {
        false => PlanOutput::Trajectory,
        true => PlanOutput::Corridor,
    };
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
    let image = if args.plain {
        rendered.picture.side_by_side()
    } else {
        let (s, g) = (request.start.position_m, request.goal.position_m);
        let summary = if reply.is_success() {
            format!(
                "{:.2} m in {:.2} s, {} corridor boxes",
                reply.length_m,
                reply.duration_s,
                reply.corridor.len()
            )
        } else {
            format!("{}: {}", reply.status, reply.message)
        };
        let title = [
            format!("Canopy plan on {}", client.url()),
            format!(
                "[{:.2}, {:.2}, {:.2}] -> [{:.2}, {:.2}, {:.2}]: {summary}",
                s[0], s[1], s[2], g[0], g[1], g[2]
            ),
            format!(
                "{} m voxels, map version {}; robot a {} m cube; {:.3} m per pixel",
                rendered.info.resolution_m,
                rendered.info.map_version,
                2.0 * request.robot_radius_m,
                rendered.picture.top.pixel_m
            ),
        ];
        rendered.picture.figure(&title).image
    };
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
        "wrote {} ({} x {} px, views at {:.3} m/px, {} bytes): top view x-y, side view {axis}-z",
        args.out.display(),
        image.width,
        image.height,
        rendered.picture.top.pixel_m,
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

fn print_plan(out: &mut impl Write, r: &PlanReply, rpc_time: Duration) -> std::io::Result<()> {
    let s = &r.stats;
    writeln!(out, "status        {}", r.status)?;
    writeln!(out, "message       {}", r.message)?;
    if r.is_success() && r.output != Some(PlanOutput::Corridor) {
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
    if r.output == Some(PlanOutput::Corridor) {
        writeln!(
            out,
            "corridor      {} boxes (min x y z .. max x y z, m):",
            r.corridor.len()
        )?;
        for (i, (lo, hi)) in r.corridor.iter().enumerate() {
            writeln!(
                out,
                "  {i:>4}  {:.3} {:.3} {:.3} .. {:.3} {:.3} {:.3}",
                lo[0], lo[1], lo[2], hi[0], hi[1], hi[2]
            )?;
        }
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{parse, Command};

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
        assert!(!args.json && !args.allow_unknown && !args.plain && !args.corridor_only);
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
            "--corridor-only",
            "--out",
            "p.png",
            "--plain",
        ])
        .expect("parses");
        let Command::Plan(args) = cli.command else {
            panic!("not plan");
        };
        assert_eq!((args.radius, args.vmax, args.amax), (0.0, 1.5, 3.0));
        assert_eq!((args.cell, args.deadline_ms), (Some(0.2), Some(50)));
        assert!(args.json && args.allow_unknown && args.plain && args.corridor_only);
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
}
