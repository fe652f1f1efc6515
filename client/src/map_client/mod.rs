//! [`MapClient`]: a typed async client for Canopy's `canopy.v1.MapService` and
//! `canopy.v1.PlannerService` (one connection for both).
//!
//! Coordinates are world-frame metres as `[f64; 3]`; a box is `(min_world_m, max_world_m)`
//! and covers the voxels that overlap its interior. Each call takes `&self` and may run
//! concurrently with others on the same (cloned) client: they share one HTTP/2 connection.
//!
//! Arguments go to the server as given: it validates them (a NaN coordinate, an inverted box)
//! and its `InvalidArgument` message, naming the field, comes back as [`ClientError::Rpc`].
//! Answers are checked against the API's contract (counts, enum values, required fields) and
//! a violation is a [`ClientError::BadResponse`].
//!
//! # Several servers: failover
//!
//! [`MapClient::connect_any`] takes the URLs of several servers of one map (replicas fed by
//! one log). The client talks to one at a time, the *current* server ([`MapClient::url`]),
//! starting with the first in the list that accepts a connection. A call that fails with
//! `Unavailable` (connection refused, a server shutting down, a replica that cannot reach
//! its log), or whose connection breaks under it (a status the transport made, whatever its
//! code, other than `Cancelled` and `DeadlineExceeded`), is sent again to the next server in
//! the list, wrapping round. The server that answers becomes the current one, for this
//! client and its clones. When every server of a pass fails, the client pauses and goes
//! round again, until [`ConnectOptions::retry_for`] (default [`DEFAULT_RETRY_FOR`]) has
//! passed since the call's first failure; then the call returns the last server's error
//! (module `failover`). So a writer rides through replicas that restart or recover one
//! after another, as long as one comes back within the deadline. Writes are safe to
//! resend: a server deduplicates frames by their idempotency keys (SPEC §8.4), and a
//! repeated import or reset leaves the same map.
//! [`MapClient::ingest`] fails over in mid-stream: it reconnects to the next server and
//! resends the frames not yet acknowledged (see there). A leaf stream fails over only
//! before it starts ([`MapClient::stream_leaves_each`]); an export is retried whole. Calls
//! on [`MapClient::raw`] do not fail over. [`MapClient::connect`] makes a client of one
//! server, which never fails over.
//!
//! A broken connection fails over whatever its code because that is how a killed server
//! shows: tonic reports `Unknown: h2 protocol error: error reading a body from connection`
//! (test `ingest_goes_on_at_the_next_server_when_the_connection_breaks`).
//!
//! # Read your writes: the read floor
//!
//! A replica may not yet have applied a frame that another one acknowledged. So a client
//! keeps a *read floor*: the highest map version acknowledged for its own writes (each
//! frame's [`Ack::map_version`], the version [`MapClient::import`], [`MapClient::reset`] and
//! [`MapClient::clear_box`] return), shared by its clones. Every read
//! ([`MapClient::query_boxes`], [`MapClient::query_points`], [`MapClient::cast_rays`],
//! [`MapClient::stream_leaves`], [`MapClient::export`], [`MapClient::info`],
//! [`MapClient::plan`], [`MapClient::project`] and their variants) sends it as
//! `min_map_version`: the server answers from a map at that version or later, waiting for
//! it if need be, or fails with `DeadlineExceeded` naming both versions. A new client's
//! floor is 0 (no wait). [`MapClient::read_floor`] tells it; [`MapClient::raise_read_floor`]
//! raises it to a version learnt elsewhere, e.g. by a planner process from the writer
//! process whose frames it must see. The floor never goes down; a client that must read a
//! map that started over at a lower version (a server with a wiped data folder) needs a new
//! client.

mod auth;
mod convert;
mod edits;
mod error;
mod failover;
mod files;
mod ingest;
mod plan;
mod reads;
mod types;

use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::Duration;

use canopy_proto::v1 as pb;
use canopy_proto::v1::map_service_client::MapServiceClient;
use canopy_proto::v1::planner_service_client::PlannerServiceClient;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::{Certificate, Channel, ClientTlsConfig, Endpoint};
use tonic_health::pb::health_client::HealthClient;

pub use auth::{AttachToken, BearerToken, ConnectOptions, TokenError, AUTHORIZATION};

pub use convert::{
    box_from_proto, box_to_proto, frame_from_proto, frame_to_proto, pack_points, pose_from_proto,
    pose_to_proto, unpack_points, vec3_from_proto, vec3_to_proto, ConvertError, LeafStates,
    MapFormat, Occupancy, UnknownSpace, BYTES_PER_POINT,
};
pub use edits::{ClearTo, OccupancyGrid, GRID_FREE, GRID_OCCUPIED, GRID_UNKNOWN};
pub use error::{error_chain, ClientError, Result};
pub use failover::DEFAULT_RETRY_FOR;
pub use ingest::{
    quantile_sorted, Ack, IngestOptions, IngestSession, IngestSummary, DEFAULT_SENSOR_ID,
    DEFAULT_WINDOW,
};
pub use plan::{
    BezierSegment, BoxM, CorridorReuse, KinematicState, Objective, PlanOutput, PlanReply,
    PlanRequest, PlanStatistics, PlanStatus, ReuseOutcome, TrajectorySample,
};
pub use types::{
    Leaf, LeafFilter, MapInfo, Ray, RayResult, Replication, SnapshotLease, Versioned, VoxelState,
    WindowExport,
};

/// The server URL used when none is given.
pub const DEFAULT_SERVER_URL: &str = "http://127.0.0.1:50051";

/// Largest message sent or accepted, bytes (64 MiB). tonic's default of 4 MiB is smaller
/// than one 300,000-point frame (3.6 MB of points alone, plus a margin).
pub const MAX_MESSAGE_BYTES: usize = 64 * 1024 * 1024;

/// Size of the chunks [`MapClient::import`] sends, bytes (1 MiB).
pub const IMPORT_CHUNK_BYTES: usize = 1024 * 1024;

/// How long [`MapClient::connect`] waits for the TCP connection.
pub const CONNECT_TIMEOUT: Duration = Duration::from_secs(10);

/// The transport under [`MapClient`]'s generated clients: the channel, with the bearer
/// token (if any) attached to every request.
pub type AuthChannel = InterceptedService<Channel, AttachToken>;

/// A typed client for a Canopy server (or several servers of one map, see the module docs):
/// its map and its planner. Cheap to clone; clones share the connections, the current
/// server and the read floor.
#[derive(Debug, Clone)]
pub struct MapClient {
    shared: Arc<Shared>,
}

/// What the clones of one [`MapClient`] share.
#[derive(Debug)]
struct Shared {
    /// At least one.
    servers: Vec<Server>,
    /// Index of the current server.
    current: AtomicUsize,
    /// The highest map version acknowledged for this client's writes (or raised to).
    read_floor: AtomicU64,
    /// [`ConnectOptions::retry_for`]; zero with one server.
    retry_for: Duration,
}

/// One server's generated clients, on one connection.
#[derive(Debug, Clone)]
struct Server {
    url: String,
    map: MapServiceClient<AuthChannel>,
    planner: PlannerServiceClient<AuthChannel>,
    health: HealthClient<AuthChannel>,
}

impl Server {
    fn new(channel: Channel, url: String, attach: &AttachToken) -> Self {
        Server {
            map: MapServiceClient::with_interceptor(channel.clone(), attach.clone())
                .max_decoding_message_size(MAX_MESSAGE_BYTES)
                .max_encoding_message_size(MAX_MESSAGE_BYTES),
            planner: PlannerServiceClient::with_interceptor(channel.clone(), attach.clone())
                .max_decoding_message_size(MAX_MESSAGE_BYTES)
                .max_encoding_message_size(MAX_MESSAGE_BYTES),
            health: HealthClient::with_interceptor(channel, attach.clone()),
            url,
        }
    }
}

impl MapClient {
    /// Connects to the server at `url` (`http://host:port`; a URL without a scheme gets
    /// `http://`), with [`MAX_MESSAGE_BYTES`] limits both ways and a [`CONNECT_TIMEOUT`];
    /// no token, no TLS. See [`MapClient::connect_with`].
    ///
    /// # Errors
    /// [`ClientError::InvalidUrl`] if `url` is not a URI; [`ClientError::Connect`] if no
    /// connection can be made (the message carries the cause, e.g. connection refused).
    pub async fn connect(url: &str) -> Result<Self> {
        Self::connect_with(url, &ConnectOptions::default()).await
    }

    /// [`MapClient::connect`] with a bearer token attached to every call and, for an
    /// `https://` URL, TLS that trusts `options.ca_cert_pem` (a URL without a scheme gets
    /// `https://` when a CA is given, else `http://`).
    ///
    /// # Errors
    /// As [`MapClient::connect`]; [`ClientError::InvalidArgument`] for a CA that holds no
    /// PEM certificate, or a CA or domain given with an `http://` URL (nothing would be
    /// encrypted); [`ClientError::Connect`] for a failed TLS handshake (e.g. a server
    /// certificate not signed by the CA, or not for the domain).
    pub async fn connect_with(url: &str, options: &ConnectOptions) -> Result<Self> {
        Self::connect_any(&[url], options).await
    }

    /// A client of several servers of one map, failing over from one to the next (see the
    /// module docs). Each URL is read as by [`MapClient::connect_with`], with the same
    /// `options`. Connects to the first server that accepts a connection, trying them in
    /// order, and makes it current; the others are connected when a call first needs them.
    /// With one URL this is [`MapClient::connect_with`].
    ///
    /// # Errors
    /// [`ClientError::InvalidArgument`] (field `urls`) for an empty list, or as
    /// [`MapClient::connect_with`] for a bad URL or TLS setting (nothing is connected);
    /// [`ClientError::NoServerReachable`] when none of several servers accepts a connection
    /// (with one URL, its [`ClientError::Connect`]).
    pub async fn connect_any(urls: &[impl AsRef<str>], options: &ConnectOptions) -> Result<Self> {
        if urls.is_empty() {
            return Err(ClientError::InvalidArgument {
                field: "urls",
                reason: "no server URL given".to_owned(),
            });
        }
        let endpoints = urls
            .iter()
            .map(|url| endpoint(url.as_ref(), options))
            .collect::<Result<Vec<_>>>()?;
        let mut failures = Vec::new();
        let mut first = None;
        for (i, (endpoint, url)) in endpoints.iter().enumerate() {
            match endpoint.connect().await {
                Ok(channel) => {
                    first = Some((i, channel));
                    break;
                }
                Err(e) => failures.push(ClientError::Connect {
                    url: url.clone(),
                    reason: error::error_chain(&e),
                    transport: e,
                }),
            }
        }
        let Some((current, channel)) = first else {
            return Err(if failures.len() == 1 {
                failures.remove(0)
            } else {
                ClientError::NoServerReachable { failures }
            });
        };
        let mut channel = Some(channel);
        let channels = endpoints
            .into_iter()
            .enumerate()
            .map(|(i, (endpoint, url))| {
                let ch = match channel.take_if(|_| i == current) {
                    Some(ch) => ch,
                    None => endpoint.connect_lazy(),
                };
                (ch, url)
            });
        let attach = AttachToken::new(options.token.as_ref());
        let servers = channels
            .map(|(channel, url)| Server::new(channel, url, &attach))
            .collect();
        let client = Self::with_servers(servers, options.retry_for);
        client.shared.current.store(current, Ordering::Relaxed);
        Ok(client)
    }

    /// A client on an existing channel (for example a lazily connecting one); `url` is used
    /// only in [`MapClient::url`]. Sets the [`MAX_MESSAGE_BYTES`] limits; sends no token.
    #[must_use]
    pub fn from_channel(channel: Channel, url: impl Into<String>) -> Self {
        Self::from_channel_with(channel, url, None)
    }

    /// [`MapClient::from_channel`], attaching `token` (if any) to every call.
    #[must_use]
    pub fn from_channel_with(
        channel: Channel,
        url: impl Into<String>,
        token: Option<&BearerToken>,
    ) -> Self {
        let attach = AttachToken::new(token);
        Self::with_servers(
            vec![Server::new(channel, url.into(), &attach)],
            Duration::ZERO,
        )
    }

    /// A client of several servers on existing channels (for example lazily connecting
    /// ones), each with its URL for [`MapClient::url`], failing over in the order given; the
    /// first is current. Attaches `token` (if any) to every call, and retries for
    /// [`DEFAULT_RETRY_FOR`].
    ///
    /// # Errors
    /// [`ClientError::InvalidArgument`] (field `urls`) when `channels` is empty.
    pub fn from_channels(
        channels: impl IntoIterator<Item = (Channel, String)>,
        token: Option<&BearerToken>,
    ) -> Result<Self> {
        let attach = AttachToken::new(token);
        let servers: Vec<Server> = channels
            .into_iter()
            .map(|(channel, url)| Server::new(channel, url, &attach))
            .collect();
        if servers.is_empty() {
            return Err(ClientError::InvalidArgument {
                field: "urls",
                reason: "no server given".to_owned(),
            });
        }
        Ok(Self::with_servers(servers, DEFAULT_RETRY_FOR))
    }

    fn with_servers(servers: Vec<Server>, retry_for: Duration) -> Self {
        let retry_for = if servers.len() > 1 {
            retry_for
        } else {
            Duration::ZERO
        };
        MapClient {
            shared: Arc::new(Shared {
                servers,
                current: AtomicUsize::new(0),
                read_floor: AtomicU64::new(0),
                retry_for,
            }),
        }
    }

    /// The current server's URL: the one the next call goes to first.
    #[must_use]
    pub fn url(&self) -> &str {
        &self.current().url
    }

    /// Every server's URL, in failover order.
    #[must_use]
    pub fn urls(&self) -> Vec<&str> {
        self.shared.servers.iter().map(|s| s.url.as_str()).collect()
    }

    /// The read floor: the highest map version acknowledged for this client's writes (and
    /// its clones'), or raised to with [`MapClient::raise_read_floor`]; every read sends it
    /// as `min_map_version`. 0 for a new client.
    #[must_use]
    pub fn read_floor(&self) -> u64 {
        self.shared.read_floor.load(Ordering::Acquire)
    }

    /// Raises the read floor to `map_version` (a version that holds writes made elsewhere,
    /// e.g. [`Ack::map_version`] passed on by a writer process), so that later reads wait
    /// for them. A lower version than the floor changes nothing. Returns the new floor.
    pub fn raise_read_floor(&self, map_version: u64) -> u64 {
        let old = self
            .shared
            .read_floor
            .fetch_max(map_version, Ordering::AcqRel);
        old.max(map_version)
    }

    fn current_index(&self) -> usize {
        self.shared.current.load(Ordering::Relaxed) % self.shared.servers.len()
    }

    fn current(&self) -> &Server {
        &self.shared.servers[self.current_index()]
    }

    /// How many servers this client fails over between.
    fn server_count(&self) -> usize {
        self.shared.servers.len()
    }

    /// How long a call goes on trying the servers round (zero with one server).
    fn retry_for(&self) -> Duration {
        self.shared.retry_for
    }

    /// The server at `index` (modulo the count), and its index.
    fn server(&self, index: usize) -> (usize, &Server) {
        let index = index % self.shared.servers.len();
        (index, &self.shared.servers[index])
    }

    /// Makes the server at `index` current.
    fn set_current(&self, index: usize) {
        self.shared.current.store(index, Ordering::Relaxed);
    }

    /// The generated tonic client of the current server, for calls with hand-made messages
    /// (e.g. deliberately invalid ones). Calls on it do not fail over.
    #[must_use]
    pub fn raw(&self) -> MapServiceClient<AuthChannel> {
        self.current().map.clone()
    }

    /// The generated `PlannerService` client of the current server.
    #[must_use]
    pub fn raw_planner(&self) -> PlannerServiceClient<AuthChannel> {
        self.current().planner.clone()
    }

    /// Plans a trajectory through the map's free space. A planning failure (start or goal
    /// blocked, no path, budget or deadline spent, no feasible trajectory) is an `Ok`
    /// reply whose [`PlanReply::status`] and message say why.
    ///
    /// # Errors
    /// [`ClientError::InvalidArgument`] for a request the wire cannot carry (see
    /// [`PlanRequest::to_proto`]; nothing is sent); [`ClientError::Rpc`] with
    /// `InvalidArgument` naming the field for a malformed request (a NaN coordinate, a
    /// negative radius, inverted bounds, a degree outside 5 to 7, a start outside the
    /// bounds); [`ClientError::BadResponse`] for an answer that breaks the API's contract.
    pub async fn plan(&self, request: &PlanRequest) -> Result<PlanReply> {
        const RPC: &str = "Plan";
        let message = pb::PlanRequest {
            min_map_version: self.read_floor(),
            ..request.to_proto()?
        };
        let response = self
            .failover(RPC, |server| {
                let mut planner = server.planner.clone();
                async move { planner.plan(message).await }
            })
            .await?
            .into_inner();
        PlanReply::try_from(response).map_err(|e| bad(RPC, &e))
    }
}

fn bad(rpc: &'static str, e: &ConvertError) -> ClientError {
    ClientError::bad_response(rpc, e.to_string())
}

fn check_count(rpc: &'static str, field: &str, got: usize, want: usize) -> Result<()> {
    if got == want {
        Ok(())
    } else {
        Err(ClientError::bad_response(
            rpc,
            format!("{field}: {got} entries for {want} requested"),
        ))
    }
}

fn first<T>(values: Vec<T>, rpc: &'static str) -> Result<T> {
    values
        .into_iter()
        .next()
        .ok_or_else(|| ClientError::bad_response(rpc, "empty answer"))
}

/// The endpoint for `url` (a scheme added if it has none) with the limits and TLS of
/// `options`, and the URL as completed.
fn endpoint(url: &str, options: &ConnectOptions) -> Result<(Endpoint, String)> {
    let ConnectOptions {
        token: _,
        ca_cert_pem,
        domain,
        retry_for: _,
    } = options;
    let url = if url.contains("://") {
        url.to_owned()
    } else if ca_cert_pem.is_some() {
        format!("https://{url}")
    } else {
        format!("http://{url}")
    };
    let mut endpoint = Endpoint::from_shared(url.clone())
        .map_err(|e| ClientError::InvalidUrl {
            url: url.clone(),
            reason: error::error_chain(&e),
        })?
        .connect_timeout(CONNECT_TIMEOUT);
    let https = endpoint.uri().scheme_str() == Some("https");
    if https {
        let mut tls = ClientTlsConfig::new();
        if let Some(pem) = ca_cert_pem {
            auth::check_certificates_pem(pem).map_err(|reason| ClientError::InvalidArgument {
                field: "ca_cert_pem",
                reason,
            })?;
            tls = tls.ca_certificate(Certificate::from_pem(pem));
        }
        if let Some(domain) = domain {
            tls = tls.domain_name(domain.clone());
        }
        endpoint = endpoint
            .tls_config(tls)
            .map_err(|e| ClientError::InvalidArgument {
                field: "ca_cert_pem",
                reason: error::error_chain(&e),
            })?;
    } else {
        let field = match (ca_cert_pem, domain) {
            (Some(_), _) => Some("ca_cert_pem"),
            (None, Some(_)) => Some("domain"),
            (None, None) => None,
        };
        if let Some(field) = field {
            return Err(ClientError::InvalidArgument {
                field,
                reason: format!("TLS settings with a plaintext URL {url}: use https://"),
            });
        }
    }
    Ok((endpoint, url))
}
