//! `canopy`: the command-line client of a Canopy mapping server.
//!
//! ```text
//! canopy [--server URL] ingest <RECORDING> [--rate HZ] [--sensor-id ID] [--max-range M]
//!        [--window N] [--points-topic TOPIC] [--fixed-frame FRAME] [--odom-topic TOPIC]
//! canopy [--server URL] query box X0 Y0 Z0 X1 Y1 Z1     # prints occupied, free or unknown
//! canopy [--server URL] query point X Y Z               # prints the state and log-odds
//! canopy [--server URL] info
//! canopy [--server URL] export --out map.bt|map.ot|map.cmap [--window-centre X,Y,Z]
//! canopy [--server URL] import map.bt|map.ot|map.cmap
//! canopy [--server URL] reset [--resolution R]
//! canopy [--server URL] clear-box --min X Y Z --max X Y Z [--to free|unknown]
//! canopy [--server URL] project --min-z Z --max-z Z --out map.yaml  # map.yaml + map.pgm
//! canopy [--server URL] render --out map.png [--slice-z Z] [--pixel M] [--free] [--max-px N]
//! canopy [--server URL] plan --from X Y Z --to X Y Z [--radius R] [--vmax V] [--amax A]
//!        [--cell C] [--allow-unknown] [--deadline-ms MS] [--json] [--out plan.png]
//! ```
//!
//! Global options: `--server URL` (or several servers of one map, comma-separated:
//! `--server http://a:50051,http://b:50051`), `--token-file FILE` (a bearer token sent with every
//! call), `--ca-cert PEM` (TLS: trust these authorities for an `https://` server) and
//! `--tls-domain NAME`.
//!
//! Errors are printed as `error: ...` on stderr, with exit code 1 (2 for bad arguments); a
//! plan that does not succeed (blocked, no path, ..) is an error with the server's message.

mod args;
mod edits;
mod ingest;
mod load;
mod map;
mod plan;
mod query;
mod render;

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use anyhow::Context as _;
use canopy_client::map_client::DEFAULT_SERVER_URL;
use canopy_client::{BearerToken, ConnectOptions, MapClient};
use clap::{Parser, Subcommand};

/// Command-line client of a Canopy mapping server (OctoMap-exact occupancy maps over gRPC).
#[derive(Debug, Parser)]
#[command(name = "canopy", version)]
struct Cli {
    /// The server's URL (https://host:port for TLS, with --ca-cert); several servers of one
    /// map (replicas) comma-separated: calls go to the first that answers and fail over to
    /// the next.
    #[arg(
        long,
        global = true,
        value_name = "URL[,URL..]",
        value_delimiter = ',',
        default_value = DEFAULT_SERVER_URL
    )]
    server: Vec<String>,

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

    /// With several servers: how long a call goes on trying them round, with pauses, once
    /// every one has failed (a replica restarting or recovering); 0: each server once.
    #[arg(long, global = true, value_name = "MS", default_value_t = 30_000)]
    retry_for_ms: u64,

    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Replay a recording (.graph file, KITTI folder, PCD folder or ROS 2 bag) into the map.
    Ingest(ingest::IngestArgs),
    /// Ask the map about a box or a point.
    #[command(subcommand)]
    Query(query::Query),
    /// Print the map's resolution, bounds, sizes and version.
    Info,
    /// Download the map as an OctoMap file (.bt, .ot) or Canopy's own (.cmap: any size), by
    /// the extension; or, with --window-centre, the OctoMap window of a map of any size.
    Export(map::ExportArgs),
    /// Replace the map with an OctoMap file (.bt, .ot) or Canopy's own (.cmap), by the
    /// extension.
    Import {
        /// The map file: a path ending in .bt, .ot or .cmap.
        #[arg(value_name = "PATH")]
        path: PathBuf,
    },
    /// Draw the map from above as a PNG: occupied voxels coloured by height, or a slice.
    Render(render::RenderArgs),
    /// Load test: writers replay a recording while readers send box-query batches; prints
    /// throughput, ack and query latencies, and whether the server kept up.
    Load(load::LoadArgs),
    /// Plan a trajectory from one point to another through the map's free space; prints a
    /// summary (or the whole reply as JSON) and draws it over the map (top and side view).
    Plan(plan::PlanArgs),
    /// Make every voxel of a box free (known, also where it was unknown) or unknown
    /// (octomap_server's clear_bbx).
    ClearBox(edits::ClearBoxArgs),
    /// Write the 2-D occupancy grid of a height band as a ROS map_server / nav2 map: the
    /// YAML at --out and its PGM image beside it (octomap_server's projected_map).
    Project(edits::ProjectArgs),
    /// Empty the map.
    Reset {
        /// New voxel size, metres (default: keep the current one).
        #[arg(long, value_name = "R", value_parser = args::positive_f64)]
        resolution: Option<f64>,
    },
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
        retry_for: std::time::Duration::from_millis(cli.retry_for_ms),
    })
}

/// Runs the command: a load test with its own connections, any other over one client.
async fn run(cli: Cli) -> anyhow::Result<()> {
    let connect = connect_options(&cli)?;
    if let Command::Load(args) = &cli.command {
        let [server] = cli.server.as_slice() else {
            anyhow::bail!(
                "canopy load: --server takes one URL (got {}): the load test measures one server",
                cli.server.len()
            );
        };
        return load::run(server, connect, args).await;
    }
    // Check what can be checked before connecting.
    match &cli.command {
        Command::Export(args) => {
            map::format_of(&args.out)?;
        }
        Command::Import { path } => {
            map::format_of(path)?;
        }
        _ => {}
    }
    let client = MapClient::connect_any(&cli.server, &connect).await?;
    let mut stdout = std::io::stdout().lock();
    let out = &mut stdout;
    match cli.command {
        // Run above.
        Command::Load(_) => Ok(()),
        Command::Ingest(args) => ingest::run(&client, &args, out).await,
        Command::Query(query) => query::run(&client, query, out).await,
        Command::Info => map::info(&client, out).await,
        Command::Export(args) => map::export(&client, &args, out).await,
        Command::Import { path } => map::import(&client, &path, out).await,
        Command::Render(args) => render::run(&client, &args, out).await,
        Command::Plan(args) => plan::run(&client, &args, out).await,
        Command::Reset { resolution } => map::reset(&client, resolution, out).await,
        Command::ClearBox(args) => edits::clear_box(&client, &args, out).await,
        Command::Project(args) => edits::project(&client, &args, out).await,
    }
}

/// Milliseconds.
fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

/// Parses `canopy ARGS..` (for the commands' tests).
#[cfg(test)]
fn parse(args: &[&str]) -> Result<Cli, clap::Error> {
    Cli::try_parse_from(std::iter::once("canopy").chain(args.iter().copied()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::CommandFactory as _;

    #[test]
    fn command_definition_is_consistent() {
        Cli::command().debug_assert();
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
    fn server_takes_one_url_or_several_comma_separated() {
        let cli = parse(&["info"]).expect("parses");
        assert_eq!(cli.server, [DEFAULT_SERVER_URL]);
        let cli = parse(&["--server", "http://a:1", "info"]).expect("parses");
        assert_eq!(cli.server, ["http://a:1"]);
        let cli = parse(&["info", "--server", "http://a:1,b:2,http://c:3"]).expect("parses");
        assert_eq!(cli.server, ["http://a:1", "b:2", "http://c:3"]);
        // The load test measures one server.
        let cli = parse(&["--server", "a:1,b:2", "load", "x.graph"]).expect("parses");
        let runtime = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .expect("runtime");
        let e = format!("{:#}", runtime.block_on(run(cli)).expect_err("two servers"));
        assert!(e.contains("--server takes one URL (got 2)"), "{e}");
    }

    #[test]
    fn load_takes_the_bag_flags() {
        let cli = parse(&[
            "load",
            "bag_mcap",
            "--points-topic",
            "/points",
            "--fixed-frame",
            "odom",
            "--odom-topic",
            "/odom",
        ])
        .expect("parses");
        let Command::Load(args) = cli.command else {
            panic!("not load");
        };
        let o = args.bag.options();
        assert_eq!(o.points_topic.as_deref(), Some("/points"));
        assert_eq!(o.fixed_frame.as_deref(), Some("odom"));
        assert_eq!(o.odom_topic.as_deref(), Some("/odom"));
    }
}
