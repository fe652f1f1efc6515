//! `canopy-ros2`: a ROS 2 node that puts Canopy where `octomap_server` was.
//!
//! It is a thin client of a Canopy server (an in-process one by default, as the `canopy`
//! CLI's demo starts, or the replicas of `--server URLS`), and speaks DDS through
//! `ros2-client` (RustDDS, pure Rust): no ROS installation is needed, and the node meets
//! ROS 2 nodes of any DDS vendor on the same domain (`ROS_DOMAIN_ID`).
//!
//! - **In:** `sensor_msgs/PointCloud2` on `cloud_in` (any layout with x, y and z: organised
//!   or not, any `point_step`, either byte order, NaN points left out), posed through
//!   `/tf` and `/tf_static` into `frame_id` at the cloud's stamp ([`intake`]).
//! - **Out:** `octomap_binary`, `octomap_full`, `projected_map` and
//!   `occupied_cells_vis_array`, latched ([`publish`]).
//! - **Services:** `~/clear_bbx` and `~/reset` ([`node`]).
//! - **Parameters:** octomap_server's names ([`params`]), given as ROS 2 gives them
//!   ([`args`]).
//!
//! Input problems (a cloud without float x, y, z, a truncated buffer, a missing transform,
//! a NaN pose) are warnings naming the problem, counted in the metrics ([`metrics`]); the
//! node never stops on input. SIGINT or SIGTERM stops it: the clouds already posed are
//! acknowledged first, and it prints a summary line.

mod args;
mod intake;
mod metrics;
mod msgs;
mod node;
mod params;
mod publish;

use std::process::ExitCode;

use clap::Parser as _;

fn main() -> ExitCode {
    let (own, ros) = args::split(std::env::args().collect());
    let cli = args::Cli::parse_from(own);
    let ros = match args::RosArgs::parse(&ros, node::DEFAULT_NODE_NAME) {
        Ok(r) => r,
        Err(e) => {
            eprintln!("error: {e:#}");
            return ExitCode::FAILURE;
        }
    };
    let filter = std::env::var("RUST_LOG").ok().unwrap_or_else(|| {
        let level = ros.log_level.clone().unwrap_or_else(|| "info".to_owned());
        // RustDDS is chatty at info.
        format!("{level},rustdds=warn,ros2_client=warn")
    });
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::new(filter))
        .with_ansi(std::env::var_os("NO_COLOR").is_none())
        .with_writer(std::io::stderr)
        .init();
    let runtime = match tokio::runtime::Runtime::new() {
        Ok(r) => r,
        Err(e) => {
            eprintln!("error: the async runtime: {e}");
            return ExitCode::FAILURE;
        }
    };
    match runtime.block_on(node::run(cli, ros)) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
