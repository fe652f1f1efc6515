//! `canopy load`: writers replay a recording while readers send box-query batches.

use std::path::PathBuf;
use std::time::Duration;

use canopy_client::load::{self, LoadOptions};
use canopy_client::ConnectOptions;

use crate::args::positive_f64;

#[derive(Debug, clap::Args)]
pub(crate) struct LoadArgs {
    /// The recording the writers replay (cycled).
    #[arg(value_name = "RECORDING")]
    pub(crate) recording: PathBuf,
    #[command(flatten)]
    pub(crate) bag: crate::ingest::BagArgs,
    /// Concurrent writers, each its own sensor and stream.
    #[arg(long, value_name = "N", default_value_t = 1)]
    pub(crate) writers: usize,
    /// Frames per second each writer offers.
    #[arg(long, value_name = "HZ", default_value_t = 10.0, value_parser = positive_f64)]
    pub(crate) rate: f64,
    /// Concurrent readers sending box-query batches back to back.
    #[arg(long, value_name = "M", default_value_t = 1)]
    pub(crate) readers: usize,
    /// How long to offer load, seconds.
    #[arg(long, value_name = "S", default_value_t = 10.0, value_parser = positive_f64)]
    pub(crate) duration: f64,
    /// Boxes per query batch.
    #[arg(long, value_name = "N", default_value_t = 100)]
    pub(crate) boxes: usize,
}

/// Runs the load test against `server` and prints its report.
pub(crate) async fn run(
    server: &str,
    connect: ConnectOptions,
    args: &LoadArgs,
) -> anyhow::Result<()> {
    let mut options = LoadOptions::new(&args.recording);
    options.writers = args.writers;
    options.rate_hz = args.rate;
    options.readers = args.readers;
    options.duration = Duration::from_secs_f64(args.duration);
    options.boxes_per_batch = args.boxes;
    options.bag = args.bag.options();
    options.connect = connect;
    let report = load::run(server, &options).await?;
    println!("{report}");
    Ok(())
}
