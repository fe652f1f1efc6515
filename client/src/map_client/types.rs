//! The values [`MapClient`](super::MapClient)'s calls take and return, beside the proto's:
//! answers with their map version, voxel states, rays, the map's info and its leaves.

use canopy_proto::v1 as pb;

use super::{box_from_proto, ConvertError, LeafStates, Occupancy, UnknownSpace};

/// A value together with the map version it was read at.
#[derive(Debug, Clone, PartialEq)]
pub struct Versioned<T> {
    /// The answer.
    pub value: T,
    /// The map version the whole answer was read at (one consistent snapshot).
    pub map_version: u64,
}

/// The state and log-odds of one voxel
/// ([`MapClient::query_points`](super::MapClient::query_points)).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VoxelState {
    /// Free, occupied or unknown.
    pub state: Occupancy,
    /// The voxel's log-odds (0 when unknown).
    pub logodds: f32,
}

/// One ray for [`MapClient::cast_rays`](super::MapClient::cast_rays).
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

/// What a ray found ([`MapClient::cast_rays`](super::MapClient::cast_rays)).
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

/// The map's description ([`MapClient::info`](super::MapClient::info)).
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
    /// The map version `bounds_world_m`, `nodes`, `leaves`, `occupied_leaves` and `memory_bytes`
    /// were counted at: `map_version` from [`MapClient::info`](super::MapClient::info), perhaps
    /// earlier from [`MapClient::info_counted`](super::MapClient::info_counted).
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

/// A window export ([`MapClient::export_window`](super::MapClient::export_window)): the file and
/// how it relates to the map.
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

/// Which leaves [`MapClient::stream_leaves`](super::MapClient::stream_leaves) returns.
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

/// One leaf (a voxel or a pruned or coarsened cube) from
/// [`MapClient::stream_leaves`](super::MapClient::stream_leaves).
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
