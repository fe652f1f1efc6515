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
mod ingest;
mod plan;

use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::Duration;

use canopy_proto::v1 as pb;
use canopy_proto::v1::map_service_client::MapServiceClient;
use canopy_proto::v1::map_service_server::SERVICE_NAME as MAP_SERVICE;
use canopy_proto::v1::planner_service_client::PlannerServiceClient;
use tokio_stream::StreamExt as _;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::{Certificate, Channel, ClientTlsConfig, Endpoint};
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::health_client::HealthClient;
use tonic_health::pb::HealthCheckRequest;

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

/// The server URL used when none is given.
pub const DEFAULT_SERVER_URL: &str = "http://127.0.0.1:50051";

/// Largest message sent or accepted, bytes (64 MiB). tonic's default of 4 MiB is smaller
/// than one 300,000-point frame (3.6 MB of points alone, plus a margin).
pub const MAX_MESSAGE_BYTES: usize = 64 * 1024 * 1024;

/// Size of the chunks [`MapClient::import`] sends, bytes (1 MiB).
pub const IMPORT_CHUNK_BYTES: usize = 1024 * 1024;

/// How long [`MapClient::connect`] waits for the TCP connection.
pub const CONNECT_TIMEOUT: Duration = Duration::from_secs(10);

/// A value together with the map version it was read at.
#[derive(Debug, Clone, PartialEq)]
pub struct Versioned<T> {
    /// The answer.
    pub value: T,
    /// The map version the whole answer was read at (one consistent snapshot).
    pub map_version: u64,
}

/// The state and log-odds of one voxel ([`MapClient::query_points`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VoxelState {
    /// Free, occupied or unknown.
    pub state: Occupancy,
    /// The voxel's log-odds (0 when unknown).
    pub logodds: f32,
}

/// One ray for [`MapClient::cast_rays`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Ray {
    /// Start of the ray, world frame, metres.
    pub origin_world_m: [f64; 3],
    /// Direction, world frame; any non-zero length.
    pub direction_world: [f64; 3],
    /// How far to look, metres; must be positive and finite.
    pub max_range_m: f64,
    /// Whether the ray stops at the first unknown voxel ([`UnknownSpace::Blocked`]) or
    /// walks through unknown voxels ([`UnknownSpace::Traversable`]).
    pub unknown_space: UnknownSpace,
}

/// What a ray found ([`MapClient::cast_rays`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum RayResult {
    /// Nothing occupied (and, with [`UnknownSpace::Blocked`], nothing unknown) within range.
    Clear,
    /// The first occupied voxel on the ray.
    Occupied {
        /// Centre of the voxel, world frame, metres.
        voxel_centre_world_m: [f64; 3],
        /// Distance from the origin to the centre, metres.
        distance_m: f64,
    },
    /// An unknown voxel came first.
    Unknown {
        /// Centre of the voxel, world frame, metres.
        voxel_centre_world_m: [f64; 3],
        /// Distance from the origin to the centre, metres.
        distance_m: f64,
    },
}

/// Whether a replica holds its map's snapshot lease ([`Replication::snapshot_lease`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SnapshotLease {
    /// This replica writes the map's snapshots.
    Held,
    /// Another replica (or none) writes them.
    NotHeld,
}

/// A replica's place in its map's log ([`MapInfo::replication`]).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Replication {
    /// The map's name (the server's `--map`).
    pub map: String,
    /// The JetStream stream that holds the map's log.
    pub stream: String,
    /// The last sequence this replica knows to be in the stream (its map version when it is
    /// caught up).
    pub log_last_sequence: u64,
    /// Records in the stream this replica has not applied yet.
    pub lag: u64,
    /// Whether this replica writes the map's snapshots.
    pub snapshot_lease: SnapshotLease,
}

impl From<pb::Replication> for Replication {
    fn from(r: pb::Replication) -> Self {
        let pb::Replication {
            map,
            stream,
            log_last_sequence,
            lag,
            snapshot_lease,
        } = r;
        Replication {
            map,
            stream,
            log_last_sequence,
            lag,
            snapshot_lease: if snapshot_lease {
                SnapshotLease::Held
            } else {
                SnapshotLease::NotHeld
            },
        }
    }
}

/// The map's description ([`MapClient::info`]).
#[derive(Debug, Clone, PartialEq)]
pub struct MapInfo {
    /// Voxel edge length, metres.
    pub resolution_m: f64,
    /// Depth of the octree (16 for an OctoMap-sized tree).
    pub tree_depth: u32,
    /// `(min, max)` corners of the known space, world frame, metres; `None` when empty.
    pub bounds_world_m: Option<([f64; 3], [f64; 3])>,
    /// Nodes in the tree.
    pub nodes: u64,
    /// Leaves in the tree.
    pub leaves: u64,
    /// Occupied leaves.
    pub occupied_leaves: u64,
    /// Memory the map uses, bytes.
    pub memory_bytes: u64,
    /// Frames applied since the map was created, imported or reset.
    pub frames_ingested: u64,
    /// The map version.
    pub map_version: u64,
    /// The replica's place in the map's log, from a server fed by a JetStream log (`serve
    /// --nats`); `None` from a server with its own local log.
    pub replication: Option<Replication>,
    /// The map version `bounds_world_m`, `nodes`, `leaves`, `occupied_leaves` and
    /// `memory_bytes` were counted at: `map_version` from [`MapClient::info`], perhaps
    /// earlier from [`MapClient::info_counted`].
    pub statistics_map_version: u64,
}

impl TryFrom<pb::MapInfo> for MapInfo {
    type Error = ConvertError;

    fn try_from(info: pb::MapInfo) -> Result<Self, ConvertError> {
        let pb::MapInfo {
            resolution_m,
            tree_depth,
            bounds_world,
            nodes,
            leaves,
            occupied_leaves,
            memory_bytes,
            frames_ingested,
            map_version,
            replication,
            statistics_map_version,
        } = info;
        Ok(MapInfo {
            resolution_m,
            tree_depth,
            bounds_world_m: bounds_world.as_ref().map(box_from_proto).transpose()?,
            nodes,
            leaves,
            occupied_leaves,
            memory_bytes,
            frames_ingested,
            map_version,
            replication: replication.map(Replication::from),
            statistics_map_version,
        })
    }
}

/// A window export ([`MapClient::export_window`]): the file and how it relates to the map.
#[derive(Debug, Clone, PartialEq)]
pub struct WindowExport {
    /// The `.bt` or `.ot` file.
    pub bytes: Vec<u8>,
    /// Voxels added to every key, per axis: window key = map key + shift.
    pub shift_voxels: [i64; 3],
    /// The same shift in metres: window point = map point + `shift_m`.
    pub shift_m: [f64; 3],
    /// Known voxels of the map outside the window, not in the file (at the map's
    /// resolution: a pruned leaf counts as every voxel it covers).
    pub left_out_voxels: u64,
}

/// Which leaves [`MapClient::stream_leaves`] returns.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LeafFilter {
    /// Free leaves, occupied leaves or both (default [`LeafStates::Occupied`]).
    pub states: LeafStates,
    /// Report nodes at this depth as leaves (coarser output, fewer leaves); `None` (the
    /// default): voxel level.
    pub coarsest_depth: Option<u32>,
}

impl Default for LeafFilter {
    fn default() -> Self {
        LeafFilter {
            states: LeafStates::Occupied,
            coarsest_depth: None,
        }
    }
}

/// One leaf (a voxel or a pruned or coarsened cube) from [`MapClient::stream_leaves`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Leaf {
    /// Minimum corner, world frame, metres.
    pub min_world_m: [f64; 3],
    /// Edge length, metres.
    pub size_m: f64,
    /// Depth in the tree (the tree depth at voxel level).
    pub depth: u32,
    /// Log-odds.
    pub logodds: f32,
    /// Occupied (else free).
    pub occupied: bool,
}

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

    /// The state of each box `(min_world_m, max_world_m)`, in order.
    ///
    /// # Errors
    /// [`ClientError::Rpc`] (e.g. `InvalidArgument` for an inverted or non-finite box);
    /// [`ClientError::BadResponse`] if the answer does not have one known state per box.
    pub async fn query_boxes(&self, boxes: &[([f64; 3], [f64; 3])]) -> Result<Vec<Occupancy>> {
        Ok(self.query_boxes_versioned(boxes).await?.value)
    }

    /// [`MapClient::query_boxes`], with the map version the answer was read at.
    ///
    /// # Errors
    /// As [`MapClient::query_boxes`].
    pub async fn query_boxes_versioned(
        &self,
        boxes: &[([f64; 3], [f64; 3])],
    ) -> Result<Versioned<Vec<Occupancy>>> {
        const RPC: &str = "QueryBoxes";
        let request = pb::QueryBoxesRequest {
            min_map_version: self.read_floor(),
            boxes: boxes.iter().map(|&(lo, hi)| box_to_proto(lo, hi)).collect(),
        };
        let response = self
            .failover(RPC, |server| {
                let mut map = server.map.clone();
                let request = request.clone();
                async move { map.query_boxes(request).await }
            })
            .await?
            .into_inner();
        check_count(RPC, "states", response.states.len(), boxes.len())?;
        let value = response
            .states
            .iter()
            .map(|&s| Occupancy::from_proto(s, "states"))
            .collect::<Result<_, _>>()
            .map_err(|e| bad(RPC, &e))?;
        Ok(Versioned {
            value,
            map_version: response.map_version,
        })
    }

    /// The state of one box `[min_world_m, max_world_m]`.
    ///
    /// # Errors
    /// As [`MapClient::query_boxes`].
    pub async fn query_box(
        &self,
        min_world_m: [f64; 3],
        max_world_m: [f64; 3],
    ) -> Result<Occupancy> {
        let states = self.query_boxes(&[(min_world_m, max_world_m)]).await?;
        first(states, "QueryBoxes")
    }

    /// The state and log-odds of the voxel holding each point (world frame, metres).
    ///
    /// # Errors
    /// [`ClientError::Rpc`]; [`ClientError::BadResponse`] if the answer does not have one
    /// known state per point.
    pub async fn query_points(&self, points_world_m: &[[f64; 3]]) -> Result<Vec<VoxelState>> {
        Ok(self.query_points_versioned(points_world_m).await?.value)
    }

    /// [`MapClient::query_points`], with the map version the answer was read at.
    ///
    /// # Errors
    /// As [`MapClient::query_points`].
    pub async fn query_points_versioned(
        &self,
        points_world_m: &[[f64; 3]],
    ) -> Result<Versioned<Vec<VoxelState>>> {
        const RPC: &str = "QueryPoints";
        let request = pb::QueryPointsRequest {
            min_map_version: self.read_floor(),
            points_world_m: points_world_m.iter().copied().map(vec3_to_proto).collect(),
        };
        let response = self
            .failover(RPC, |server| {
                let mut map = server.map.clone();
                let request = request.clone();
                async move { map.query_points(request).await }
            })
            .await?
            .into_inner();
        check_count(RPC, "points", response.points.len(), points_world_m.len())?;
        let value = response
            .points
            .iter()
            .map(|p| {
                Ok(VoxelState {
                    state: Occupancy::from_proto(p.state, "points.state")?,
                    logodds: p.logodds,
                })
            })
            .collect::<Result<_, ConvertError>>()
            .map_err(|e| bad(RPC, &e))?;
        Ok(Versioned {
            value,
            map_version: response.map_version,
        })
    }

    /// The state and log-odds of the voxel holding one point.
    ///
    /// # Errors
    /// As [`MapClient::query_points`].
    pub async fn query_point(&self, point_world_m: [f64; 3]) -> Result<VoxelState> {
        let states = self.query_points(&[point_world_m]).await?;
        first(states, "QueryPoints")
    }

    /// What each ray finds, in order.
    ///
    /// # Errors
    /// [`ClientError::Rpc`] (e.g. `InvalidArgument` for a zero direction or a
    /// non-positive range); [`ClientError::BadResponse`] if the answer does not have one
    /// result per ray, or a hit without its voxel.
    pub async fn cast_rays(&self, rays: &[Ray]) -> Result<Vec<RayResult>> {
        const RPC: &str = "CastRays";
        let request = pb::CastRaysRequest {
            min_map_version: self.read_floor(),
            rays: rays
                .iter()
                .map(|r| pb::Ray {
                    origin_world_m: Some(vec3_to_proto(r.origin_world_m)),
                    direction_world: Some(vec3_to_proto(r.direction_world)),
                    max_range_m: r.max_range_m,
                    ignore_unknown: r.unknown_space.to_proto(),
                })
                .collect(),
        };
        let response = self
            .failover(RPC, |server| {
                let mut map = server.map.clone();
                let request = request.clone();
                async move { map.cast_rays(request).await }
            })
            .await?
            .into_inner();
        check_count(RPC, "results", response.results.len(), rays.len())?;
        response
            .results
            .iter()
            .map(ray_result_from_proto)
            .collect::<Result<_, _>>()
            .map_err(|e| bad(RPC, &e))
    }

    /// The map's resolution, bounds, sizes, frames ingested and version, the sizes counted
    /// at the version answered: when the server's background count is behind the map, it
    /// walks the whole tree for this call ([`MapClient::info_counted`] never does).
    ///
    /// # Errors
    /// [`ClientError::Rpc`]; [`ClientError::BadResponse`] for bounds without a corner.
    pub async fn info(&self) -> Result<MapInfo> {
        self.get_info(true).await
    }

    /// As [`MapClient::info`], in constant time on the server whatever the map's size: the
    /// bounds and sizes are those of the server's last background count, about a second
    /// behind a changing map ([`MapInfo::statistics_map_version`] says at which version).
    /// For monitoring.
    ///
    /// # Errors
    /// As [`MapClient::info`].
    pub async fn info_counted(&self) -> Result<MapInfo> {
        self.get_info(false).await
    }

    async fn get_info(&self, exact_statistics: bool) -> Result<MapInfo> {
        const RPC: &str = "GetMapInfo";
        let request = pb::GetMapInfoRequest {
            min_map_version: self.read_floor(),
            exact_statistics,
        };
        let response = self
            .failover(RPC, |server| {
                let mut map = server.map.clone();
                async move { map.get_map_info(request).await }
            })
            .await?
            .into_inner();
        MapInfo::try_from(response).map_err(|e| bad(RPC, &e))
    }

    /// Whether `canopy.v1.MapService` is ready (gRPC health `SERVING`). It is not while
    /// the server recovers its map at start, and from the start of a shutdown; map calls
    /// then fail with `Unavailable`. Asks the current server (failing over, like any call,
    /// when it cannot be reached).
    ///
    /// # Errors
    /// [`ClientError::Rpc`] for a failed health call (e.g. `Unavailable` when the server
    /// cannot be reached, `NotFound` from a server without the service).
    pub async fn serving(&self) -> Result<bool> {
        const RPC: &str = "grpc.health.v1.Health/Check";
        let request = HealthCheckRequest {
            service: MAP_SERVICE.to_owned(),
        };
        let response = self
            .failover(RPC, |server| {
                let mut health = server.health.clone();
                let request = request.clone();
                async move { health.check(request).await }
            })
            .await?
            .into_inner();
        Ok(response.status == ServingStatus::Serving as i32)
    }

    /// Waits until [`MapClient::serving`] says yes (the map is recovered), asking every
    /// 50 ms for at most `timeout`. Transient health-call failures are retried too.
    ///
    /// # Errors
    /// [`ClientError::NotReady`] when the map is not ready in time (carrying the last
    /// answer or health-call error).
    pub async fn wait_until_serving(&self, timeout: Duration) -> Result<()> {
        let deadline = tokio::time::Instant::now() + timeout;
        loop {
            let last = match self.serving().await {
                Ok(true) => return Ok(()),
                Ok(false) => "NOT_SERVING".to_owned(),
                Err(e) => e.to_string(),
            };
            if tokio::time::Instant::now() >= deadline {
                return Err(ClientError::NotReady {
                    service: MAP_SERVICE,
                    waited: timeout,
                    last,
                });
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    }

    /// The whole map as a file in `format` (the bytes of a `.bt`, `.ot` or `.cmap` file).
    /// An export that fails over in mid-stream starts again on the next server.
    ///
    /// # Errors
    /// [`ClientError::Rpc`] (e.g. `FailedPrecondition` for a map grown past OctoMap's
    /// bounds, in `.bt`/`.ot`).
    pub async fn export(&self, format: MapFormat) -> Result<Vec<u8>> {
        self.export_file(format, None).await.map(|(bytes, _)| bytes)
    }

    /// OctoMap's 16-level cube around `centre_world_m`, shifted near the origin by a whole
    /// number of voxels, as a `.bt` or `.ot` file (`format`): a map of any depth can be
    /// exported this way. The server picks the shift (a multiple of 1024 voxels per axis,
    /// see `ExportMapRequest.window_centre_m` in the proto) and says it, and how many known
    /// voxels lie outside the cube, in the reply and in the file's second (comment) line.
    ///
    /// # Errors
    /// [`ClientError::Rpc`] (`InvalidArgument` for a non-finite centre, naming the axis, or
    /// for [`MapFormat::Native`]); [`ClientError::BadResponse`] for a reply without the
    /// window's description.
    pub async fn export_window(
        &self,
        format: MapFormat,
        centre_world_m: [f64; 3],
    ) -> Result<WindowExport> {
        let (bytes, window) = self.export_file(format, Some(centre_world_m)).await?;
        let missing = |what: &str| {
            ClientError::bad_response(
                "ExportMap",
                format!("the first chunk of a window export has no {what}"),
            )
        };
        let pb::ExportWindow {
            shift_voxels,
            shift_m,
            left_out_voxels,
        } = window.ok_or_else(|| missing("window"))?;
        let pb::VoxelOffset { x, y, z } =
            shift_voxels.ok_or_else(|| missing("window.shift_voxels"))?;
        let shift_m = shift_m.ok_or_else(|| missing("window.shift_m"))?;
        Ok(WindowExport {
            bytes,
            shift_voxels: [x, y, z],
            shift_m: vec3_from_proto(&shift_m),
            left_out_voxels,
        })
    }

    /// The file of one `ExportMap` call, and the window its first chunk describes.
    async fn export_file(
        &self,
        format: MapFormat,
        centre_world_m: Option<[f64; 3]>,
    ) -> Result<(Vec<u8>, Option<pb::ExportWindow>)> {
        const RPC: &str = "ExportMap";
        let request = pb::ExportMapRequest {
            min_map_version: self.read_floor(),
            format: format.to_proto().into(),
            window_centre_m: centre_world_m.map(vec3_to_proto),
        };
        self.failover(RPC, |server| {
            let mut map = server.map.clone();
            async move {
                let mut chunks = map.export_map(request).await?.into_inner();
                let mut out = Vec::new();
                let mut window = None;
                let mut first = true;
                while let Some(chunk) = chunks.next().await {
                    let chunk = chunk?;
                    if std::mem::take(&mut first) {
                        window = chunk.window;
                    }
                    out.extend_from_slice(&chunk.data);
                }
                Ok((out, window))
            }
        })
        .await
    }

    /// Replaces the map with the OctoMap file `bytes` (`.bt` or `.ot` per `format`), sent
    /// in [`IMPORT_CHUNK_BYTES`] chunks. Returns the new map's description; its version
    /// raises the read floor.
    ///
    /// # Errors
    /// [`ClientError::Rpc`] (e.g. `InvalidArgument` for a corrupt file, naming the byte
    /// offset); [`ClientError::BadResponse`] as for [`MapClient::info`].
    pub async fn import(&self, format: MapFormat, bytes: &[u8]) -> Result<MapInfo> {
        const RPC: &str = "ImportMap";
        let mut chunks: Vec<pb::FileChunk> = bytes
            .chunks(IMPORT_CHUNK_BYTES)
            .map(|data| pb::FileChunk {
                format: pb::MapFormat::Unspecified.into(),
                data: data.to_vec(),
                window: None,
            })
            .collect();
        match chunks.first_mut() {
            Some(chunk) => chunk.format = format.to_proto().into(),
            // An empty file still says its format (the server rejects it as truncated).
            None => chunks.push(pb::FileChunk {
                format: format.to_proto().into(),
                data: Vec::new(),
                window: None,
            }),
        }
        let response = self
            .failover(RPC, |server| {
                let mut map = server.map.clone();
                let chunks = chunks.clone();
                async move { map.import_map(tokio_stream::iter(chunks)).await }
            })
            .await?
            .into_inner();
        self.raise_read_floor(response.map_version);
        MapInfo::try_from(response).map_err(|e| bad(RPC, &e))
    }

    /// Empties the map, at a new resolution (metres) if given, else at the current one.
    /// Returns the new map's description; its version raises the read floor.
    ///
    /// # Errors
    /// [`ClientError::InvalidArgument`] for a resolution that is not positive and finite
    /// (nothing is sent); [`ClientError::Rpc`]; [`ClientError::BadResponse`] as for
    /// [`MapClient::info`].
    pub async fn reset(&self, resolution_m: Option<f64>) -> Result<MapInfo> {
        const RPC: &str = "ResetMap";
        if let Some(r) = resolution_m {
            if !(r.is_finite() && r > 0.0) {
                return Err(ClientError::InvalidArgument {
                    field: "resolution_m",
                    reason: format!("{r} is not a positive finite resolution"),
                });
            }
        }
        // 0 on the wire means "keep the current resolution".
        let request = pb::ResetMapRequest {
            resolution_m: resolution_m.unwrap_or(0.0),
        };
        let response = self
            .failover(RPC, |server| {
                let mut map = server.map.clone();
                async move { map.reset_map(request).await }
            })
            .await?
            .into_inner();
        self.raise_read_floor(response.map_version);
        MapInfo::try_from(response).map_err(|e| bad(RPC, &e))
    }

    /// The leaves overlapping the box `(min_world_m, max_world_m)` that pass `filter`, in the
    /// server's order, collected from all batches. The server reads the map in parts, so
    /// with frames arriving meanwhile the batches may see different map versions
    /// ([`MapClient::stream_leaves_each`] gives each batch's).
    ///
    /// # Errors
    /// As [`MapClient::stream_leaves_each`].
    pub async fn stream_leaves(
        &self,
        box_world_m: ([f64; 3], [f64; 3]),
        filter: LeafFilter,
    ) -> Result<Vec<Leaf>> {
        let mut out = Vec::new();
        self.stream_leaves_each(box_world_m, filter, |batch| out.extend(batch.value))
            .await?;
        Ok(out)
    }

    /// [`MapClient::stream_leaves`], handing each batch to `on_batch` as it arrives (for maps
    /// too large to hold as one list), with the map version it was read at: the server
    /// reads each batch under its own short read lock, so versions never decrease from one
    /// batch to the next, and later batches may see frames applied since the earlier ones.
    /// Returns the number of leaves. The call fails over to another server only before the
    /// stream starts: a failure after batches were handed out ends it.
    ///
    /// # Errors
    /// [`ClientError::Rpc`] (e.g. `InvalidArgument` for an inverted box or a depth beyond
    /// the tree's); [`ClientError::BadResponse`] for a leaf without its corner.
    pub async fn stream_leaves_each(
        &self,
        box_world_m: ([f64; 3], [f64; 3]),
        filter: LeafFilter,
        mut on_batch: impl FnMut(Versioned<Vec<Leaf>>),
    ) -> Result<u64> {
        const RPC: &str = "StreamLeaves";
        let LeafFilter {
            states,
            coarsest_depth,
        } = filter;
        let (include_free, include_occupied) = states.to_proto();
        let request = pb::StreamLeavesRequest {
            min_map_version: self.read_floor(),
            r#box: Some(box_to_proto(box_world_m.0, box_world_m.1)),
            include_free,
            include_occupied,
            // 0 on the wire means voxel level.
            max_depth: coarsest_depth.unwrap_or(0),
            batch_size: 0,
        };
        let mut batches = self
            .failover(RPC, |server| {
                let mut map = server.map.clone();
                async move { map.stream_leaves(request).await }
            })
            .await?
            .into_inner();
        let mut count = 0u64;
        while let Some(batch) = batches.next().await {
            let batch = batch.map_err(ClientError::rpc(RPC))?;
            let leaves = batch
                .leaves
                .iter()
                .map(|l| {
                    let min = l.min_world_m.as_ref().ok_or_else(|| {
                        ClientError::bad_response(RPC, "leaves.min_world_m: missing")
                    })?;
                    Ok(Leaf {
                        min_world_m: vec3_from_proto(min),
                        size_m: l.size_m,
                        depth: l.depth,
                        logodds: l.logodds,
                        occupied: l.occupied,
                    })
                })
                .collect::<Result<Vec<_>>>()?;
            count += leaves.len() as u64;
            on_batch(Versioned {
                value: leaves,
                map_version: batch.map_version,
            });
        }
        Ok(count)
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

fn ray_result_from_proto(r: &pb::RayResult) -> Result<RayResult, ConvertError> {
    use pb::ray_result::Kind;
    let hit = || -> Result<([f64; 3], f64), ConvertError> {
        let centre = r
            .voxel_centre_world_m
            .as_ref()
            .ok_or(ConvertError::Missing {
                field: "results.voxel_centre_world_m",
            })?;
        Ok((vec3_from_proto(centre), r.distance_m))
    };
    match Kind::try_from(r.kind) {
        Ok(Kind::Clear) => Ok(RayResult::Clear),
        Ok(Kind::Occupied) => {
            let (voxel_centre_world_m, distance_m) = hit()?;
            Ok(RayResult::Occupied {
                voxel_centre_world_m,
                distance_m,
            })
        }
        Ok(Kind::Unknown) => {
            let (voxel_centre_world_m, distance_m) = hit()?;
            Ok(RayResult::Unknown {
                voxel_centre_world_m,
                distance_m,
            })
        }
        Ok(Kind::Unspecified) | Err(_) => Err(ConvertError::UnknownEnum {
            field: "results.kind",
            value: r.kind,
        }),
    }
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
