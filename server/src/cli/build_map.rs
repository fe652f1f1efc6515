//! `canopy-server build-map`: a map built offline from a recording, like OctoMap's
//! graph2tree.

use std::fs::File;
use std::io::BufWriter;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use canopy_recording::{self as recording, BagOptions};
use canopy_server::map::{InsertMode, InsertStats, NativeMeta, OccupancyMap, Scan};

use super::{format_of, Format};

// No doc comment: clap would take it for the subcommand's, which `Command::BuildMap` gives.
#[derive(clap::Args, Debug)]
pub(crate) struct Args {
    /// A `.graph` file, a KITTI folder (velodyne/ + poses.txt), a PCD folder, or a ROS 2
    /// bag (a rosbag2 folder with metadata.yaml, or a .mcap or .db3 file).
    #[arg(long)]
    input: PathBuf,
    /// ROS 2 bags: the sensor_msgs/msg/PointCloud2 topic (default: the bag's only one).
    #[arg(long, value_name = "TOPIC")]
    points_topic: Option<String>,
    /// ROS 2 bags: the frame poses are given in (default: the root of the tf tree).
    #[arg(long, value_name = "FRAME")]
    fixed_frame: Option<String>,
    /// ROS 2 bags: take the moving transform from this nav_msgs/msg/Odometry topic instead
    /// of /tf (/tf_static still links it to the clouds' frame).
    #[arg(long, value_name = "TOPIC")]
    odom_topic: Option<String>,
    /// Output map; the format follows the extension (.ot, .bt or .cmap: Canopy's native
    /// file, which holds maps of any size).
    #[arg(long)]
    output: PathBuf,
    /// Voxel edge in metres.
    #[arg(long, default_value_t = 0.1, allow_negative_numbers = true)]
    resolution: f64,
    /// Cut rays at this range in metres (default: unlimited).
    #[arg(long, allow_negative_numbers = true)]
    max_range: Option<f64>,
    /// Threads each frame's rays are walked on, and the finished map's bricks derived on
    /// for the statistics and the file (default: every core; the map and the file are the
    /// same for any count).
    #[arg(long, value_name = "N")]
    threads: Option<usize>,
}

/// Inserts every frame of the recording into a new map and writes it.
pub(crate) fn run(args: Args) -> Result<()> {
    let Args {
        input,
        points_topic,
        fixed_frame,
        odom_topic,
        output,
        resolution,
        max_range,
        threads,
    } = args;
    let bag = BagOptions {
        points_topic,
        fixed_frame,
        odom_topic,
    };
    let (input, output) = (input.as_path(), output.as_path());
    let format = format_of(output)?;
    let mut map = OccupancyMap::new(resolution).context("--resolution")?;
    let threads = match threads {
        Some(0) => bail!("--threads: must be at least 1"),
        Some(n) => n,
        None => std::thread::available_parallelism().map_or(1, |n| n.get()),
    };
    map.set_threads(threads);
    if let Some(r) = max_range {
        if r.is_nan() || r <= 0.0 {
            bail!("--max-range: max_range must be > 0, got {r}");
        }
    }
    let t_read = Instant::now();
    let frames = recording::open_with(input, &bag)
        .with_context(|| format!("--input {}", input.display()))?;
    let skips = frames.skips();
    let mut total = InsertStats::default();
    let mut insert_s = 0.0;
    let mut count = 0usize;
    for frame in frames {
        let frame = frame?;
        let scan = Scan::world(frame.points_world(), frame.origin_world());
        let scan = scan.with_max_range_m(max_range);
        let t = Instant::now();
        let s = map
            .insert_scan(&scan, InsertMode::fastest())
            .with_context(|| format!("frame {}", frame.seq))?;
        insert_s += t.elapsed().as_secs_f64();
        count += 1;
        total.points_used += s.points_used;
        total.points_nonfinite += s.points_nonfinite;
        total.points_out_of_bounds += s.points_out_of_bounds;
        total.rays_truncated += s.rays_truncated;
        total.voxels_updated += s.voxels_updated;
    }
    // Reading the recording (and turning frames into scans) is what the loop did besides
    // inserting.
    let read_s = t_read.elapsed().as_secs_f64() - insert_s;
    println!(
        "inserted {count} frames, {} points in {:.3} s ({:.0} points/s); skipped {} non-finite, {} out of bounds; {} rays cut at max range",
        total.points_used,
        insert_s,
        total.points_used as f64 / insert_s.max(1e-9),
        total.points_nonfinite,
        total.points_out_of_bounds,
        total.rays_truncated
    );
    let skips = skips.summary();
    if !skips.is_empty() {
        println!("{skips}");
    }
    if count == 0 && !skips.is_empty() {
        bail!("--input {}: no frame could be read", input.display());
    }
    // One walk of the whole tree gives the statistics and what the writers need first.
    let t_stats = Instant::now();
    let survey = match format {
        Format::Ot => map.survey_for_ot(),
        _ => map.survey(),
    };
    let st = survey.stats();
    let stats_s = t_stats.elapsed().as_secs_f64();
    println!(
        "map: {} nodes ({} leaves, {} occupied), depth {}, {:.1} MB in memory ({} bricks, {} inner nodes stored)",
        st.nodes,
        st.leaves,
        st.occupied_leaves,
        st.depth,
        st.memory_bytes as f64 / 1e6,
        st.stored_bricks,
        st.stored_inner_nodes
    );
    if let Some((lo, hi)) = st.bounds_m {
        println!(
            "bounds: [{:.1}, {:.1}, {:.1}] .. [{:.1}, {:.1}, {:.1}] m ({:.1} x {:.1} x {:.1} m^3)",
            lo[0],
            lo[1],
            lo[2],
            hi[0],
            hi[1],
            hi[2],
            hi[0] - lo[0],
            hi[1] - lo[1],
            hi[2] - lo[2]
        );
    }
    let t_write = Instant::now();
    let file = File::create(output).with_context(|| format!("creating {}", output.display()))?;
    let w = BufWriter::new(file);
    match format {
        Format::Ot => survey.write_ot(w),
        Format::Bt => survey.write_bt(w),
        // Each frame is one change, as the service numbers its map versions.
        Format::Native => map.write_native(
            w,
            NativeMeta {
                map_version: count as u64,
                frames: count as u64,
            },
        ),
    }
    .with_context(|| format!("writing {}", output.display()))?;
    let write_s = t_write.elapsed().as_secs_f64();
    println!("wrote {}", output.display());
    println!(
        "phases: read {:.1} ms, insert {:.1} ms, stats {:.1} ms, write {:.1} ms",
        read_s * 1e3,
        insert_s * 1e3,
        stats_s * 1e3,
        write_s * 1e3
    );
    // The process ends here: the OS takes the map back at once, where freeing its bricks
    // one by one would cost milliseconds.
    std::mem::forget(map);
    Ok(())
}
