//! `canopy-server serve`: its flags turned into a [`ServiceConfig`], and the service run
//! until SIGINT or SIGTERM.

use std::fs::File;
use std::io::BufReader;
use std::net::SocketAddr;
use std::num::NonZeroUsize;
use std::path::PathBuf;
use std::time::Duration;

use anyhow::{bail, Context, Result};
use canopy_server::map::{OccupancyMap, RayWalk, SensorModel, NATIVE_EXTENSION};
use canopy_server::replica::ReplicaConfig;
use canopy_server::service::{
    self, BearerToken, IngestYield, ServiceConfig, TlsIdentity, TlsIdentityError,
};
use canopy_server::store::{Durability, StoreConfig};

use super::{format_of, Format};

// No doc comment: clap would take it for the subcommand's, which `Command::Serve` gives.
#[derive(clap::Args, Debug)]
pub(crate) struct Args {
    /// Address to listen on.
    #[arg(long, default_value = "127.0.0.1:50051")]
    listen: SocketAddr,
    /// Voxel edge in metres of the initial map (unused with --load).
    #[arg(long, default_value_t = 0.1, allow_negative_numbers = true)]
    resolution: f64,
    /// Cut rays at this range in metres for frames that give none (default: unlimited).
    #[arg(long, allow_negative_numbers = true)]
    max_range: Option<f64>,
    /// Start from this map (.ot, .bt or .cmap).
    #[arg(long)]
    load: Option<PathBuf>,
    /// Refuse frames with more points than this.
    #[arg(long, default_value_t = 1_000_000)]
    max_points_per_frame: usize,
    /// Sensor model: hit probability.
    #[arg(long, default_value_t = 0.7)]
    prob_hit: f64,
    /// Sensor model: miss probability.
    #[arg(long, default_value_t = 0.4)]
    prob_miss: f64,
    /// Sensor model: lower clamping probability.
    #[arg(long, default_value_t = 0.1192)]
    clamp_min: f64,
    /// Sensor model: upper clamping probability.
    #[arg(long, default_value_t = 0.971)]
    clamp_max: f64,
    /// Sensor model: occupancy threshold probability.
    #[arg(long, default_value_t = 0.5)]
    occupancy_threshold: f64,
    /// After SIGINT/SIGTERM, wait at most this long (seconds) for open streams to end.
    #[arg(long, default_value_t = 10.0)]
    grace: f64,
    /// Keep the map in this directory (snapshots and the write-ahead log) and recover it
    /// from there at start.
    #[arg(long)]
    data_dir: Option<PathBuf>,
    /// none: keep nothing; snapshot: periodic snapshots only; wal: log every frame and
    /// acknowledge it once synced (default with --data-dir).
    #[arg(long)]
    durability: Option<Durability>,
    /// Snapshot after this many frames since the last snapshot (0: not by count).
    #[arg(long, default_value_t = 1000)]
    snapshot_every_frames: u64,
    /// Snapshot when a frame arrives this many seconds after the last snapshot (0: not
    /// by time).
    #[arg(long, default_value_t = 300.0)]
    snapshot_every_s: f64,
    /// Require `authorization: Bearer <token>` on every call (except gRPC health), the
    /// token read from this file (trailing whitespace dropped).
    #[arg(long, value_name = "FILE")]
    auth_token_file: Option<PathBuf>,
    /// Serve TLS with this PEM certificate chain (needs --tls-key).
    #[arg(long, value_name = "PEM", requires = "tls_key")]
    tls_cert: Option<PathBuf>,
    /// The PEM private key of --tls-cert.
    #[arg(long, value_name = "PEM", requires = "tls_cert")]
    tls_key: Option<PathBuf>,
    /// Serve Prometheus metrics (plain HTTP, GET /metrics) on this address (default: off).
    #[arg(long, value_name = "ADDR")]
    metrics_listen: Option<SocketAddr>,
    /// Serve the web viewer at / and Prometheus metrics at /metrics (plain HTTP) on this
    /// address (default: off); with --auth-token-file the viewer's data needs the token
    /// (open /?token=TOKEN).
    #[arg(long, value_name = "ADDR")]
    http_listen: Option<SocketAddr>,
    /// Refuse QueryBoxes, QueryPoints and CastRays calls with more items than this.
    #[arg(long, default_value_t = 100_000)]
    max_batch: usize,
    /// Refuse an ingest stream while this many are open.
    #[arg(long, default_value_t = 64)]
    max_ingest_streams: usize,
    /// Refuse a StreamLeaves or ExportMap call while this many of them are open.
    #[arg(long, default_value_t = 16)]
    max_streams: usize,
    /// Answer at most this many QueryBoxes, QueryPoints and CastRays calls at once; later
    /// ones wait their turn (0: half the CPU cores, at least one).
    #[arg(long, default_value_t = 0)]
    max_concurrent_queries: usize,
    /// Do not let frames being walked yield their core to batched queries in flight
    /// (about once a millisecond of walking, by default).
    #[arg(long)]
    no_ingest_yield: bool,
    /// How frames' rays are walked: `auto` (the widest lanes the CPU has), `lanes8`
    /// (AVX-512), `lanes4` (AVX2) or `scalar`. Every walk gives the same map; asking for
    /// one the CPU lacks is an error.
    #[arg(long, value_enum, default_value_t = WalkArg::Auto)]
    ray_walk: WalkArg,
    /// Walk each frame's rays on up to this many threads (0: the default, see
    /// `ServiceConfig::walk_threads`). Every count gives the same map.
    #[arg(long, value_name = "N", default_value_t = 0)]
    walk_threads: usize,
    /// Refuse plans asking for a longer deadline; plans that give none get this one.
    #[arg(long, value_name = "MS", default_value_t = 30_000)]
    max_plan_deadline_ms: u64,
    /// Be a replica of a map whose log is a NATS JetStream stream, on these servers
    /// (comma-separated nats:// URLs); excludes --data-dir.
    #[arg(
        long,
        value_name = "URLS",
        value_delimiter = ',',
        conflicts_with = "data_dir"
    )]
    nats: Vec<String>,
    /// The replicated map's name (names its stream and buckets); with --nats.
    #[arg(
        long,
        value_name = "NAME",
        default_value = "default",
        requires = "nats"
    )]
    map: String,
    /// JetStream replicas of the map's stream and buckets when they are made (default: one
    /// per server of the NATS cluster, up to 3; the choice is logged at start).
    #[arg(long, value_name = "N", requires = "nats")]
    nats_replicas: Option<usize>,
    /// How long a write to the log is tried, through NATS leader elections and lost nodes,
    /// before the frame (or clear, reset, import) is refused with Unavailable; also how
    /// long this replica may take to apply it.
    #[arg(
        long,
        value_name = "MS",
        default_value_t = 30_000,
        requires = "nats",
        alias = "nats-ack-timeout-ms"
    )]
    nats_write_timeout_ms: u64,
    /// How much older than the oldest message kept, beyond the write timeout, a large
    /// record's blob must be before it is swept (clock skew and network delays); for tests.
    #[arg(
        long,
        value_name = "MS",
        default_value_t = 120_000,
        requires = "nats",
        hide = true
    )]
    nats_blob_slack_ms: u64,
    /// Keep every message of the map's stream: snapshots are still written for replicas to
    /// start from, but the stream is never purged below them (an audit trail, or a replay
    /// from the start); the stream and its buckets then grow without bound.
    #[arg(long, requires = "nats")]
    nats_keep_log: bool,
}

/// `--ray-walk`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum WalkArg {
    Auto,
    Lanes8,
    Lanes4,
    Scalar,
}

impl WalkArg {
    fn walk(self) -> RayWalk {
        match self {
            WalkArg::Auto => RayWalk::best(),
            WalkArg::Lanes8 => RayWalk::Lanes8,
            WalkArg::Lanes4 => RayWalk::Lanes4,
            WalkArg::Scalar => RayWalk::Scalar,
        }
    }
}

/// Serves with the configuration `args` give.
pub(crate) fn run(args: Args) -> Result<()> {
    let (listen, config, grace) = config(args)?;
    serve(listen, config, grace)
}

/// The address to listen on, the service's configuration and the grace period at shutdown.
fn config(args: Args) -> Result<(SocketAddr, ServiceConfig, Duration)> {
    let Args {
        listen,
        resolution,
        max_range,
        load,
        max_points_per_frame,
        prob_hit,
        prob_miss,
        clamp_min,
        clamp_max,
        occupancy_threshold,
        grace,
        data_dir,
        durability,
        snapshot_every_frames,
        snapshot_every_s,
        auth_token_file,
        tls_cert,
        tls_key,
        metrics_listen,
        http_listen,
        max_batch,
        max_ingest_streams,
        max_streams,
        max_concurrent_queries,
        no_ingest_yield,
        ray_walk,
        walk_threads,
        max_plan_deadline_ms,
        nats,
        map,
        nats_replicas,
        nats_write_timeout_ms,
        nats_blob_slack_ms,
        nats_keep_log,
    } = args;
    let model = SensorModel::from_probabilities(
        prob_hit,
        prob_miss,
        clamp_min,
        clamp_max,
        occupancy_threshold,
    )
    .context(
        "sensor model (--prob-hit, --prob-miss, --clamp-min, --clamp-max, --occupancy-threshold)",
    )?;
    let initial_map = load.map(|path| load_map(&path, model)).transpose()?;
    if !(grace.is_finite() && grace >= 0.0) {
        bail!("--grace: must be a finite number of seconds >= 0, got {grace}");
    }
    if !(snapshot_every_s.is_finite() && snapshot_every_s >= 0.0) {
        bail!(
            "--snapshot-every-s: must be a finite number of seconds >= 0, got {snapshot_every_s}"
        );
    }
    let store = match (data_dir, durability) {
        (None, None | Some(Durability::None)) => None,
        (None, Some(d)) => bail!("--durability {d:?} needs --data-dir"),
        (Some(dir), Some(Durability::None)) => {
            eprintln!(
                "warning: --durability none: {} is neither read nor written",
                dir.display()
            );
            None
        }
        (Some(dir), d) => Some(StoreConfig {
            dir,
            durability: d.unwrap_or_default(),
            snapshot_every_frames: (snapshot_every_frames > 0).then_some(snapshot_every_frames),
            snapshot_every: (snapshot_every_s > 0.0)
                .then(|| Duration::from_secs_f64(snapshot_every_s)),
        }),
    };
    let replication = (!nats.is_empty()).then(|| ReplicaConfig {
        urls: nats,
        map,
        stream_replicas: nats_replicas,
        write_timeout: Duration::from_millis(nats_write_timeout_ms),
        blob_slack: Duration::from_millis(nats_blob_slack_ms),
        snapshot_every: snapshot_every_frames.max(1),
        keep_log: nats_keep_log,
    });
    if let Some(r) = &replication {
        r.validate().context("--nats, --map, --nats-replicas")?;
    }
    let auth_token = auth_token_file
        .as_deref()
        .map(BearerToken::from_file)
        .transpose()
        .context("--auth-token-file")?;
    let tls = match (tls_cert, tls_key) {
        (Some(cert), Some(key)) => Some(load_tls(&cert, &key)?),
        (None, None) => None,
        _ => bail!("--tls-cert and --tls-key go together"),
    };
    let bind = |flag: &str, what: &str, addr: Option<SocketAddr>| {
        addr.map(|addr| {
            let l = std::net::TcpListener::bind(addr).with_context(|| format!("{flag} {addr}"))?;
            let bound = l
                .local_addr()
                .with_context(|| format!("the bound {what} address"))?;
            // For scripts and tests that listen on port 0.
            println!("{what} on {bound}");
            anyhow::Ok(std::sync::Arc::new(l))
        })
        .transpose()
    };
    let metrics_listener = bind("--metrics-listen", "metrics", metrics_listen)?;
    let http_listener = bind("--http-listen", "viewer", http_listen)?;
    let config = ServiceConfig {
        resolution_m: resolution,
        model,
        default_max_range_m: max_range,
        max_points_per_frame,
        initial_map,
        store,
        replication,
        auth_token,
        tls,
        max_batch,
        max_ingest_streams,
        max_streams,
        max_concurrent_queries: NonZeroUsize::new(max_concurrent_queries),
        ingest_yield: if no_ingest_yield {
            IngestYield::Never
        } else {
            IngestYield::ToQueries
        },
        ray_walk: ray_walk.walk(),
        walk_threads: NonZeroUsize::new(walk_threads),
        max_plan_deadline: Duration::from_millis(max_plan_deadline_ms),
        metrics_listener,
        http_listener,
        ..ServiceConfig::default()
    };

    Ok((listen, config, Duration::from_secs_f64(grace)))
}

/// Reads and checks the TLS certificate chain and key; errors name the file at fault.
fn load_tls(cert: &std::path::Path, key: &std::path::Path) -> Result<TlsIdentity> {
    let cert_pem = std::fs::read(cert).with_context(|| format!("--tls-cert {}", cert.display()))?;
    let key_pem = std::fs::read(key).with_context(|| format!("--tls-key {}", key.display()))?;
    TlsIdentity::from_pem(cert_pem, key_pem).map_err(|e| match e {
        TlsIdentityError::PrivateKey(_) => anyhow::anyhow!("--tls-key {}: {e}", key.display()),
        TlsIdentityError::Mismatch(_) => anyhow::anyhow!(
            "--tls-key {} and --tls-cert {}: {e}",
            key.display(),
            cert.display()
        ),
        _ => anyhow::anyhow!("--tls-cert {}: {e}", cert.display()),
    })
}

/// Reads a `.ot` or `.bt` map.
fn load_map(path: &std::path::Path, model: SensorModel) -> Result<OccupancyMap> {
    let format = format_of(path).map_err(|_| {
        anyhow::anyhow!(
            "--load {}: extension must be .ot, .bt or .{NATIVE_EXTENSION}",
            path.display()
        )
    })?;
    let r = BufReader::new(File::open(path).with_context(|| format!("--load {}", path.display()))?);
    match format {
        Format::Ot => OccupancyMap::read_ot_with_model(r, model),
        Format::Bt => OccupancyMap::read_bt_with_model(r, model),
        // A native file holds its own sensor model.
        Format::Native => OccupancyMap::read_native(r).map(|(map, _)| map),
    }
    .with_context(|| format!("--load {}", path.display()))
}

/// Runs the service until SIGINT or SIGTERM, then lets open streams finish for up to
/// `grace` (a second signal stops at once).
fn serve(listen: SocketAddr, config: ServiceConfig, grace: Duration) -> Result<()> {
    tracing_subscriber::fmt()
        // Colour only on a terminal: logs read by programs stay plain `key=value`.
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stdout()))
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .init();
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("starting the async runtime")?;
    runtime.block_on(async move {
        // Past RLIMIT_FSIZE a write must fail (EFBIG), not SIGXFSZ kill the server.
        #[cfg(unix)]
        warn_on_file_size_limit()?;
        let listener = tokio::net::TcpListener::bind(listen)
            .await
            .with_context(|| format!("--listen {listen}"))?;
        // For scripts and tests that listen on port 0: the address actually bound.
        let bound = listener.local_addr().context("the bound address")?;
        {
            use std::io::Write as _;
            let mut out = std::io::stdout().lock();
            let _ = writeln!(out, "listening on {bound}");
            let _ = out.flush();
        }
        let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
        let mut server = tokio::spawn(service::serve(listener, config, async {
            // A dropped sender also means stop.
            let _ = stop_rx.await;
        }));
        tokio::select! {
            r = &mut server => return Ok(r.context("server task")??),
            s = stop_signal() => tracing::info!(signal = s?, "stopping: finishing frames in flight"),
        }
        let _ = stop_tx.send(());
        tokio::select! {
            r = &mut server => Ok(r.context("server task")??),
            s = stop_signal() => {
                tracing::warn!(signal = s?, "stopping now");
                Ok(())
            }
            () = tokio::time::sleep(grace) => {
                tracing::warn!(grace_s = grace.as_secs_f64(), "open streams did not end in time; stopping");
                Ok(())
            }
        }
    })
}

/// Handles SIGXFSZ, logging the first one: a write past `RLIMIT_FSIZE` then fails with
/// EFBIG, which the store reports (refusing frames until it can snapshot), instead of the
/// signal's default action killing the process. Call inside the runtime.
#[cfg(unix)]
fn warn_on_file_size_limit() -> Result<()> {
    use tokio::signal::unix::{signal, SignalKind};
    // SIGXFSZ: 25 on Linux (x86_64, aarch64 and most others) and the BSDs.
    const SIGXFSZ: std::os::raw::c_int = 25;
    let mut xfsz =
        signal(SignalKind::from_raw(SIGXFSZ)).context("installing the SIGXFSZ handler")?;
    // The task holds the handler for the life of the server.
    tokio::spawn(async move {
        if xfsz.recv().await.is_some() {
            tracing::warn!("file size limit reached (SIGXFSZ): writes past it fail");
        }
        while xfsz.recv().await.is_some() {}
    });
    Ok(())
}

/// Waits for SIGINT or SIGTERM and names it.
async fn stop_signal() -> Result<&'static str> {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{signal, SignalKind};
        let mut term = signal(SignalKind::terminate()).context("installing the SIGTERM handler")?;
        tokio::select! {
            r = tokio::signal::ctrl_c() => r.map(|()| "SIGINT").context("waiting for SIGINT"),
            _ = term.recv() => Ok("SIGTERM"),
        }
    }
    #[cfg(not(unix))]
    {
        tokio::signal::ctrl_c()
            .await
            .context("waiting for Ctrl-C")?;
        Ok("Ctrl-C")
    }
}
