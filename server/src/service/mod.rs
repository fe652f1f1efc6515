//! The gRPC services (`canopy.v1.MapService` and `canopy.v1.PlannerService`): one shared map
//! for many clients, a planner over that map, plus gRPC health and server reflection.
//!
//! Handlers are thin: they validate and convert proto messages at the edge (`convert`),
//! run the engine on tokio's blocking pool under the map's reader-writer lock, and map
//! engine errors to statuses in one place (`status`). Readers never see a partly applied
//! frame: a frame is applied under the write lock, and every answer carries the
//! `map_version` it saw. Plans are made under the read lock, alongside other readers.
//!
//! # Layers
//!
//! Each layer imports only those below it:
//!
//! 1. **Leaves:** `metrics`, `status` (engine errors to statuses), `convert` (proto to
//!    engine and back), `retries` (idempotency keys), `recent_plans`, `walkers` (ray
//!    walkers kept with their tables), `change_hub` (the change streams' subscribers).
//! 2. **State:** `state`, the map under its lock, which feeds the change hub on every
//!    write; `snapshots` (the data directory's snapshot thread) and `replica` (a replica's
//!    place in the JetStream log) beside it.
//! 3. **Writer:** `writer`, local log or JetStream: the one type that knows which mode
//!    runs.
//! 4. **Core:** `server`, the `MapServer` every operation is a method of.
//! 5. **Operations:** `apply` (the write-lock step of every change), `local` and
//!    `replication` (the two writers' paths), `writes` (the one place that picks between
//!    them), `ingest`, `reads`, `edits`, `changes`, `streams`, and the planner's.
//! 6. **Handlers:** `map_service` and `planner` (gRPC), `http` and `viewer` (HTTP): each
//!    converts a request and calls one operation.
//!
//! ```no_run
//! # async fn run() -> Result<(), Box<dyn std::error::Error>> {
//! use canopy_server::service::{serve, ServiceConfig};
//! let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await?;
//! println!("serving on {}", listener.local_addr()?);
//! serve(listener, ServiceConfig::default(), std::future::pending()).await?;
//! # Ok(()) }
//! ```

mod apply;
mod auth;
mod change_hub;
mod changes;
mod convert;
mod edits;
mod http;
mod ingest;
mod local;
mod map_service;
mod metrics;
mod planner;
mod reads;
mod ready;
mod recent_plans;
mod replica;
mod replication;
mod retries;
mod server;
mod snapshots;
mod state;
mod status;
mod streams;
mod viewer;
mod walkers;
mod writer;
mod writes;

use std::future::Future;
use std::num::NonZeroUsize;
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::Duration;

use canopy_proto::error_chain;
use canopy_proto::v1::map_service_server::MapServiceServer;
use canopy_proto::v1::planner_service_server::PlannerServiceServer;
use tonic::server::NamedService;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::server::TcpIncoming;
use tonic::transport::{Server, ServerTlsConfig};
use tonic_health::server::HealthReporter;
use tonic_health::ServingStatus;

pub use auth::{TlsIdentity, TlsIdentityError};
pub use canopy_proto::auth::BearerToken;

use crate::map::{MapError, OccupancyMap, RayWalk, SensorModel};
use crate::replica::{Log, LogError, ReplicaConfig};
use crate::store::{Store, StoreConfig, StoreError};

/// The service's settings. [`Default`] gives a 0.1 m map with OctoMap's sensor model,
/// plaintext and open to every caller. `Debug` shows neither the token nor the TLS key.
#[derive(Debug, Clone)]
pub struct ServiceConfig {
    /// Voxel edge of the initial (and each reset) map, metres; unused when `initial_map`
    /// is given. Default 0.1.
    pub resolution_m: f64,
    /// The sensor model of new, reset and imported maps. Default: OctoMap's.
    pub model: SensorModel,
    /// Ray cut for frames that give no max range, metres; `None` (the default): unlimited.
    pub default_max_range_m: Option<f64>,
    /// A frame with more points is refused with `ResourceExhausted`. Default 1,000,000.
    pub max_points_per_frame: usize,
    /// An import larger than this is refused with `ResourceExhausted`. Default 1 GiB.
    pub max_import_bytes: usize,
    /// Largest gRPC message decoded or encoded, bytes. Default 64 MiB (a 300,000-point
    /// frame is 3.6 MB).
    pub max_message_bytes: usize,
    /// The map to serve at start (e.g. loaded from a file); `None`: an empty map. With a
    /// `store` whose directory already holds a map, that map is served instead.
    pub initial_map: Option<OccupancyMap>,
    /// The data directory and what is kept there ([`crate::store`]); `None` (the default):
    /// nothing is kept, a restart starts from `initial_map`.
    pub store: Option<StoreConfig>,
    /// Be a replica of a map whose log is a NATS JetStream stream ([`crate::replica`]):
    /// its snapshots are in JetStream too, so `store` must be `None`. `None` (the default):
    /// the map is this process's alone.
    pub replication: Option<ReplicaConfig>,
    /// Calls to every Canopy service (map, planner, reflection) must carry
    /// `authorization: Bearer <token>`, else they fail with `Unauthenticated`; gRPC health
    /// stays open for load balancers and probes. `None` (the default): no check.
    pub auth_token: Option<BearerToken>,
    /// Serve TLS (HTTP/2 over rustls) with this certificate and key; `None` (the default):
    /// plaintext.
    pub tls: Option<TlsIdentity>,
    /// A QueryBoxes, QueryPoints or CastRays call with more items is refused with
    /// `ResourceExhausted`. Default 100,000.
    pub max_batch: usize,
    /// Ingest streams open at once; the next is refused with `ResourceExhausted`. Default 64.
    pub max_ingest_streams: usize,
    /// StreamLeaves and ExportMap calls open at once, both kinds together; the next is
    /// refused with `ResourceExhausted`. Each holds a few megabytes at most (a few batches
    /// or chunks queued for its client). Default 16.
    pub max_streams: usize,
    /// QueryBoxes, QueryPoints and CastRays calls answered at once; later ones wait their
    /// turn in arrival order. `None` (the default): half the CPU cores, at least one, so
    /// that the other half stays with the frames being walked. More would only make the
    /// queries and the frames preempt one another.
    pub max_concurrent_queries: Option<NonZeroUsize>,
    /// Whether frames being walked yield their core to batched queries in flight. Default
    /// [`IngestYield::ToQueries`].
    pub ingest_yield: IngestYield,
    /// How frames' rays are walked. Default [`RayWalk::best`]; every walk gives the same
    /// map. A walk the CPU lacks makes [`serve`] fail with [`ServeError::Config`].
    pub ray_walk: RayWalk,
    /// Threads one frame's rays are walked on (its shares merged exactly: the map is the
    /// same for any count). With [`IngestYield::ToQueries`], a frame is walked on one
    /// thread while a batched query is in flight, so that frames never take the query
    /// cores from queries (the mixed-load bench measured query p99 worse with two threads
    /// per frame under queries). `None` (the default): [`default_walk_threads`].
    pub walk_threads: Option<NonZeroUsize>,
    /// Longest plan deadline: a request asking for more is `InvalidArgument`, one that gives
    /// none gets this. Default 30 s.
    pub max_plan_deadline: Duration,
    /// Serve Prometheus metrics (`GET /metrics`, plain HTTP/1.1) on this listener, from
    /// before the map is recovered (`canopy_ready` 0 until it is); `None` (the default): no
    /// metrics endpoint. An `Arc` so that the configuration stays `Clone`; [`serve`] uses
    /// a duplicate of the socket.
    pub metrics_listener: Option<Arc<std::net::TcpListener>>,
    /// Serve the web viewer (`/`, its script and its data) and `/metrics` on
    /// this listener, plain HTTP/1.1; the data needs `auth_token` when one is set. `None`
    /// (the default): no viewer. Independent of `metrics_listener`: either, both or
    /// neither may be given.
    pub http_listener: Option<Arc<std::net::TcpListener>>,
}

impl Default for ServiceConfig {
    fn default() -> Self {
        Self {
            resolution_m: 0.1,
            model: SensorModel::default(),
            default_max_range_m: None,
            max_points_per_frame: 1_000_000,
            max_import_bytes: 1 << 30,
            max_message_bytes: 64 << 20,
            initial_map: None,
            store: None,
            replication: None,
            auth_token: None,
            tls: None,
            max_batch: 100_000,
            max_ingest_streams: 64,
            max_streams: 16,
            max_concurrent_queries: None,
            ingest_yield: IngestYield::ToQueries,
            ray_walk: RayWalk::best(),
            walk_threads: None,
            max_plan_deadline: Duration::from_secs(30),
            metrics_listener: None,
            http_listener: None,
        }
    }
}

/// Whether a frame's walk gives its core away to batched queries (QueryBoxes, QueryPoints,
/// CastRays) in flight.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum IngestYield {
    /// While a batched query is in flight, each frame's walk yields its core about once a
    /// millisecond (every [`crate::map::PAUSE_RAYS`] rays), so that the query runs then
    /// instead of after the scheduler's time slice, and a frame that starts then is walked
    /// on one thread only ([`ServiceConfig::walk_threads`]). With no query in flight,
    /// frames do not yield.
    #[default]
    ToQueries,
    /// Frames never yield: a query woken behind a frame being walked may wait for the
    /// scheduler's time slice to end.
    Never,
}

/// Why [`serve`] stopped.
#[non_exhaustive]
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    /// The configuration is unusable (resolution, model, default max range or ray walk).
    #[error("invalid service configuration: {0}")]
    Config(MapError),
    /// The compiled-in descriptor sets could not be read for reflection (a build defect).
    #[error("server reflection: {0}")]
    Reflection(tonic_reflection::server::Error),
    /// The data directory could not be opened or recovered, or the map could not be made
    /// durable at shutdown.
    #[error("data directory: {0}")]
    Store(StoreError),
    /// The blocking task that opens or closes the data directory failed (a defect).
    #[error("data directory worker failed: {0}")]
    Worker(tokio::task::JoinError),
    /// The TLS certificate and key could not be used (e.g. the key does not fit the
    /// certificate). The message holds the error's causes: tonic's own is only "transport
    /// error".
    #[error("TLS certificate and key: {}", error_chain(.0))]
    Tls(tonic::transport::Error),
    /// The metrics or HTTP (viewer) listener could not be used.
    #[error("metrics or HTTP listener: {0}")]
    Metrics(std::io::Error),
    /// The replicated log could not be opened or bootstrapped from.
    #[error("replicated log: {0}")]
    Replication(LogError),
    /// The gRPC server failed.
    #[error(transparent)]
    Transport(#[from] tonic::transport::Error),
}

// Not `#[from]`: the messages already hold their causes, so they are not also `source`s
// (printed as a chain, each cause would appear twice).
impl From<MapError> for ServeError {
    fn from(e: MapError) -> Self {
        ServeError::Config(e)
    }
}

impl From<StoreError> for ServeError {
    fn from(e: StoreError) -> Self {
        ServeError::Store(e)
    }
}

impl From<LogError> for ServeError {
    fn from(e: LogError) -> Self {
        ServeError::Replication(e)
    }
}

impl From<tonic_reflection::server::Error> for ServeError {
    fn from(e: tonic_reflection::server::Error) -> Self {
        ServeError::Reflection(e)
    }
}

/// Serves `MapService`, `PlannerService` (planning over the same map), gRPC health and
/// reflection (v1 and v1alpha) on `listener` until `shutdown` completes; then stops accepting
/// connections and returns once the open ones have finished (frames in flight are applied
/// and acknowledged). With `config.auth_token`, every service but health requires the
/// token; with `config.tls`, connections are TLS only.
///
/// Readiness: gRPC is served at once, while the map is recovered from `config.store` (the
/// newest snapshot loaded, the log replayed) or made. Meanwhile health reports
/// `NOT_SERVING` for `canopy.v1.MapService`, `canopy.v1.PlannerService` and the server as a
/// whole (`""`), their calls fail with `Unavailable`, and `canopy_ready` is 0. Once the map
/// is ready all three turn `SERVING` and `canopy_ready` 1. At shutdown the two services turn
/// `NOT_SERVING` again. The metrics endpoint (`config.metrics_listener`) answers throughout,
/// as does the viewer's (`config.http_listener`), whose map data answers 503 until then.
///
/// Errors: an invalid `config` ([`ServeError::Tls`] for a key that does not fit its
/// certificate, before serving; resolution, model or a data directory that cannot be
/// recovered, after health has started answering) or a transport failure.
pub async fn serve(
    listener: tokio::net::TcpListener,
    config: ServiceConfig,
    shutdown: impl Future<Output = ()>,
) -> Result<(), ServeError> {
    let ServiceConfig {
        resolution_m,
        model,
        default_max_range_m,
        max_points_per_frame,
        max_import_bytes,
        max_message_bytes,
        initial_map,
        store,
        replication,
        auth_token,
        tls,
        max_batch,
        max_ingest_streams,
        max_streams,
        max_concurrent_queries,
        ingest_yield,
        ray_walk,
        walk_threads,
        max_plan_deadline,
        metrics_listener,
        http_listener,
    } = config;
    if let Some(r) = default_max_range_m {
        if !(r.is_finite() && r > 0.0) {
            return Err(MapError::InvalidMaxRange(r).into());
        }
    }
    if !ray_walk.available() {
        return Err(MapError::WalkUnavailable(ray_walk).into());
    }
    let metrics = Arc::new(metrics::Metrics::default());
    // Started first, so that a scrape during recovery sees `canopy_ready 0`.
    let (metrics_stop, metrics_stopped) = tokio::sync::watch::channel(());
    let viewer = viewer::Viewer::new(auth_token.clone());
    for (listener, viewer) in [
        (metrics_listener, None),
        (http_listener, Some(viewer.clone())),
    ] {
        let Some(listener) = listener else { continue };
        let listener = listener
            .try_clone()
            .and_then(|l| {
                l.set_nonblocking(true)?;
                tokio::net::TcpListener::from_std(l)
            })
            .map_err(ServeError::Metrics)?;
        let what = if viewer.is_some() {
            "the viewer on / and metrics"
        } else {
            "metrics"
        };
        tracing::info!(addr = ?listener.local_addr().ok(), "serving {what} on /metrics");
        let mut stopped = metrics_stopped.clone();
        tokio::spawn(http::serve_http(
            listener,
            Arc::clone(&metrics),
            viewer,
            async move {
                let _ = stopped.changed().await;
            },
        ));
    }
    let check_enabled = auth_token.is_some();
    let check = auth::CheckToken::new(auth_token);
    // Routed from the start, installed once the map is recovered: until then calls get
    // `Unavailable` and health says NOT_SERVING.
    let map_slot = ready::Deferred::<MapServiceServer<server::MapServer>>::new(RECOVERING);
    let planner_slot =
        ready::Deferred::<PlannerServiceServer<planner::PlannerServer>>::new(RECOVERING);
    let service = InterceptedService::new(map_slot.clone(), check.clone());
    let planner = InterceptedService::new(planner_slot.clone(), check.clone());

    let (health_reporter, health) = tonic_health::server::health_reporter();
    set_health(&health_reporter, ServingStatus::NotServing, true).await;
    // Reflection in both versions, v1 and v1alpha (Python's reflection client, older
    // grpcurl, grpc_cli, Evans and Postman speak only v1alpha), each listing the same
    // services: both reflection services included.
    let reflection_builder = || {
        tonic_reflection::server::Builder::configure()
            .register_encoded_file_descriptor_set(canopy_proto::FILE_DESCRIPTOR_SET)
            .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
            .register_encoded_file_descriptor_set(tonic_reflection::pb::v1::FILE_DESCRIPTOR_SET)
            .register_encoded_file_descriptor_set(
                tonic_reflection::pb::v1alpha::FILE_DESCRIPTOR_SET,
            )
            .include_reflection_service(false)
    };
    let reflection = InterceptedService::new(reflection_builder().build_v1()?, check.clone());
    let reflection_alpha = InterceptedService::new(reflection_builder().build_v1alpha()?, check);

    let local = listener.local_addr().ok();
    // Nagle's algorithm would hold small acknowledgements back for a delayed ACK.
    let incoming = TcpIncoming::from(listener).with_nodelay(Some(true));
    tracing::info!(
        addr = ?local,
        tls = tls.is_some(),
        token_required = check_enabled,
        ray_walk = %ray_walk,
        "serving canopy.v1.MapService and canopy.v1.PlannerService"
    );
    let mut builder = Server::builder()
        // Large frames: windows well above h2's 64 KiB default keep a 3.6 MB frame flowing.
        .initial_stream_window_size(8 << 20)
        .initial_connection_window_size(16 << 20);
    if let Some(identity) = &tls {
        builder = builder
            .tls_config(ServerTlsConfig::new().identity(identity.to_tonic()))
            .map_err(ServeError::Tls)?;
    }
    let router = builder
        .add_service(health)
        .add_service(reflection)
        .add_service(reflection_alpha)
        .add_service(service)
        .add_service(planner);
    let ready = Arc::clone(&metrics);
    let shutdown_health = health_reporter.clone();
    // Change streams never end by themselves: ended at shutdown, so that serving can stop.
    let hub_slot = Arc::new(std::sync::OnceLock::<Arc<change_hub::ChangeHub>>::new());
    let hub_at_shutdown = Arc::clone(&hub_slot);
    let shutdown = async move {
        shutdown.await;
        if let Some(hub) = hub_at_shutdown.get() {
            hub.close();
        }
        ready.ready.store(0, Ordering::Relaxed);
        tracing::info!("shutting down: no new connections; open streams finish");
        set_health(&shutdown_health, ServingStatus::NotServing, false).await;
    };
    let serving = router.serve_with_incoming_shutdown(incoming, shutdown);
    tokio::pin!(serving);
    let recovery = async {
        let initial = move || match initial_map {
            Some(map) => Ok(map),
            None => OccupancyMap::with_model(resolution_m, model),
        };
        let mut recovered_keys = Vec::new();
        let (map, frames, version, store, replica) = match (store, replication) {
            (Some(_), Some(_)) => {
                return Err(ServeError::Replication(LogError::Config(
                    "a replica keeps its log and snapshots in JetStream: give no data \
                     directory"
                        .into(),
                )))
            }
            (None, None) => (initial()?, 0, 0, None, None),
            (None, Some(config)) => {
                tracing::info!(urls = ?config.urls, map = %config.map, "opening the replicated log; health NOT_SERVING until caught up");
                let log = Log::open(&config).await?;
                let (map, frames, version) = replica::bootstrap(&log, initial).await?;
                let last =
                    crate::replica::patiently("read the stream's state", || log.last_sequence())
                        .await?;
                let r = replica::Replication::new(log, config, last);
                (map, frames, version, None, Some((Arc::new(r), last)))
            }
            (Some(config), None) => {
                tracing::info!(dir = %config.dir.display(), "recovering the map; health NOT_SERVING until done");
                let opened =
                    tokio::task::spawn_blocking(move || Store::open(config, model, initial))
                        .await
                        .map_err(ServeError::Worker)?;
                let (store, r) = opened?;
                tracing::info!(
                    dir = %store.dir().display(),
                    frames = r.frames,
                    version = r.version,
                    replayed = r.replayed,
                    existed = r.existed,
                    "data directory opened"
                );
                recovered_keys = r.keys;
                (
                    r.map,
                    r.frames,
                    r.version,
                    Some(std::sync::Arc::new(store)),
                    None,
                )
            }
        };
        let limits = server::Limits {
            model,
            default_max_range_m,
            max_points_per_frame,
            max_import_bytes,
            max_batch,
            max_plan_deadline,
            max_concurrent_queries: max_concurrent_queries.unwrap_or_else(half_the_cores),
            ingest_yield,
            ray_walk,
            max_streams,
            max_message_bytes,
        };
        let lock = state::MapLock::new(
            state::Shared::new(map, frames, version),
            Arc::clone(&metrics),
        );
        let writer = match &replica {
            Some((r, _)) => writer::Writer::Replica(Arc::clone(r)),
            None => {
                writer::Writer::Local(writer::Local::new(store, recovered_keys, &lock, &metrics))
            }
        };
        let map_server = server::MapServer::new(
            lock,
            writer,
            limits,
            Arc::clone(&metrics),
            max_ingest_streams,
        );
        map_server
            .walkers
            .set_threads(walk_threads.unwrap_or_else(default_walk_threads).get());
        tokio::spawn(state::count_statistics(map_server.lock.clone()));
        let _ = hub_slot.set(map_server.lock.changes());
        if let Some((r, last)) = replica {
            tokio::spawn(replication::follow(map_server.clone(), Arc::clone(&r)));
            tokio::spawn(replication::snapshots(map_server.clone(), Arc::clone(&r)));
            // Caught up with the log as it was at start before serving (health says
            // NOT_SERVING meanwhile).
            let lock = &map_server.lock;
            while lock.reach(last, Duration::from_secs(5)).await.is_err() {
                tracing::info!(version = lock.version(), last, "catching up with the log");
            }
        }
        planner_slot.install(
            PlannerServiceServer::new(planner::PlannerServer::new(map_server.clone()))
                .max_decoding_message_size(max_message_bytes)
                .max_encoding_message_size(max_message_bytes),
        );
        map_slot.install(
            MapServiceServer::new(map_server.clone())
                .max_decoding_message_size(max_message_bytes)
                .max_encoding_message_size(max_message_bytes),
        );
        viewer.install(map_server.clone());
        set_health(&health_reporter, ServingStatus::Serving, true).await;
        metrics.ready.store(1, Ordering::Relaxed);
        tracing::info!("map ready: health SERVING");
        if let Some(r) = map_server.writer.replica() {
            tokio::spawn(watch_lag(
                map_server.lock.clone(),
                Arc::clone(r),
                health_reporter.clone(),
                Arc::clone(&metrics),
            ));
        }
        Ok::<_, ServeError>(map_server)
    };
    let closer = tokio::select! {
        // Recovery first: without a data directory it is done in its first poll, so no call
        // ever sees the placeholder.
        biased;
        r = recovery => r?,
        // Stopped (or failed) before the map was ready: nothing was accepted to make durable.
        r = &mut serving => {
            r?;
            let _ = metrics_stop.send(());
            tracing::info!("stopped before the map was ready");
            return Ok(());
        }
    };
    serving.await?;
    // Every stream has ended: make what was applied durable.
    tokio::task::spawn_blocking(move || closer.writer.close())
        .await
        .map_err(ServeError::Worker)??;
    let _ = metrics_stop.send(());
    tracing::info!("stopped");
    Ok(())
}

/// A replica this many log messages behind says `NOT_SERVING`, until it is within a tenth
/// of that again.
pub const FAR_BEHIND: u64 = 1000;

/// Keeps a replica's health in step with its lag behind the log (see [`FAR_BEHIND`]),
/// until shutdown.
async fn watch_lag(
    lock: state::MapLock,
    r: Arc<replica::Replication>,
    health: HealthReporter,
    metrics: Arc<metrics::Metrics>,
) {
    let mut serving = true;
    loop {
        tokio::time::sleep(Duration::from_millis(500)).await;
        if metrics.ready.load(Ordering::Relaxed) == 0 {
            return;
        }
        // The follower learns the stream's end only from the messages it takes; ask.
        if let Ok(last) = r.log.last_sequence().await {
            r.saw_last(last);
        }
        let lag = r.info(lock.version()).lag;
        let now = if serving {
            lag <= FAR_BEHIND
        } else {
            lag <= FAR_BEHIND / 10
        };
        if now != serving {
            serving = now;
            let status = if now {
                ServingStatus::Serving
            } else {
                ServingStatus::NotServing
            };
            tracing::info!(lag, ?status, "replica lag: health changed");
            set_health(&health, status, false).await;
        }
    }
}

/// The default of [`ServiceConfig::walk_threads`]: every core, so that a frame that
/// arrives while no query is in flight is acknowledged sooner (frames of several streams
/// still walk side by side, and under queries a frame takes one thread).
pub fn default_walk_threads() -> NonZeroUsize {
    std::thread::available_parallelism().unwrap_or(NonZeroUsize::MIN)
}

/// Half the CPU cores, at least one: the default number of batched queries answered at once.
fn half_the_cores() -> NonZeroUsize {
    std::thread::available_parallelism()
        .ok()
        .and_then(|n| NonZeroUsize::new(n.get() / 2))
        .unwrap_or(NonZeroUsize::MIN)
}

/// What map and planner calls get while the map is being recovered.
const RECOVERING: &str = "the map is being recovered (from the data directory, or a replica's \
    snapshot and log): retry once grpc.health.v1 reports canopy.v1.MapService SERVING";

/// Sets the health of both Canopy services, and with `overall` also of the server as a
/// whole (the empty service name). At shutdown the server as a whole stays SERVING: it is
/// alive and finishing streams.
async fn set_health(health: &HealthReporter, status: ServingStatus, overall: bool) {
    let map = <MapServiceServer<server::MapServer> as NamedService>::NAME;
    let planner = <PlannerServiceServer<planner::PlannerServer> as NamedService>::NAME;
    for name in [map, planner] {
        health.set_service_status(name, status).await;
    }
    if overall {
        health.set_service_status("", status).await;
    }
}
