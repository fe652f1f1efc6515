//! The map engine: an OctoMap-exact probabilistic occupancy octree.
//!
//! [`OccupancyMap`] gives, voxel for voxel, the map OctoMap's
//! `insertPointCloud(scan, origin, maxrange, lazy=false, discretize=false)` builds, and writes
//! it byte for byte as OctoMap's `.bt`/`.ot` files. It does much less work to get there:
//! rays skip saturated space (SPEC §3, "exact early termination") and box queries answer
//! from per-node summaries (SPEC §4).
//!
//! The engine does no I/O of its own: scans come in as slices, files go through
//! `impl Read` / `impl Write`.
//!
//! ```
//! use canopy_server::map::{BoxState, InsertMode, OccupancyMap, Scan};
//! let mut map = OccupancyMap::new(0.1).unwrap();
//! // One ray from the origin to a wall 2 m ahead.
//! let scan = Scan::world(vec![[2.0, 0.05, 0.05]], [0.0, 0.05, 0.05]);
//! map.insert_scan(&scan, InsertMode::fastest()).unwrap();
//! assert_eq!(map.query_box([0.5, 0.0, 0.0], [1.0, 0.1, 0.1]).unwrap(), BoxState::Free);
//! assert_eq!(map.query_box([1.9, 0.0, 0.0], [2.1, 0.1, 0.1]).unwrap(), BoxState::Occupied);
//! assert_eq!(map.query_box([0.0, 1.0, 0.0], [1.0, 2.0, 1.0]).unwrap(), BoxState::Unknown);
//! ```

mod changes;
mod compare;
mod edit;
mod insert;
mod io;
mod key;
#[cfg(target_arch = "x86_64")]
mod lanes;
mod model;
mod query;
#[cfg(any(test, feature = "test-support"))]
#[doc(hidden)]
pub mod reference;
mod scan;
mod tree;
mod update;

pub use insert::{InsertMode, InsertStats};
pub use io::FileError;
pub use key::{Grid, Key, MAX_DEPTH, OCTOMAP_DEPTH};
pub use model::{logodds, probability, SensorModel};
pub use query::{BoxState, LeafInfo, MapStats, NodeInfo, RayHit};
pub use scan::{Scan, ScanPose};
pub use update::{RayWalk, ScanUpdate, ScanWalker, PAUSE_RAYS};

use tree::Octree;

/// Errors of the map engine. Each names the offending argument.
#[non_exhaustive]
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MapError {
    /// The resolution is not a finite positive number.
    #[error("resolution_m must be finite and > 0, got {0}")]
    InvalidResolution(f64),
    /// A sensor-model parameter is out of range.
    #[error("sensor model: {field} {reason}")]
    InvalidModel {
        field: &'static str,
        reason: &'static str,
    },
    /// A value that must be finite is not.
    #[error("{field} must be finite, got {value}")]
    NonFinite { field: &'static str, value: f64 },
    /// A box whose min exceeds its max on some axis.
    #[error("box is inverted on axis {axis}: min {min} > max {max}")]
    InvertedBox { axis: char, min: f64, max: f64 },
    /// A maximum range that is not a positive number.
    #[error("max_range_m must be > 0, got {0}")]
    InvalidMaxRange(f64),
    /// A point or origin outside the deepest tree Canopy can build.
    #[error("{field} lies outside the largest map Canopy can hold (±{limit_m} m)")]
    OutOfBounds { field: &'static str, limit_m: f64 },
    /// A ray-cast direction of zero length.
    #[error("direction must be non-zero")]
    ZeroDirection,
    /// An update computed for a map of another resolution.
    #[error("update computed at {update_m} m cannot be applied to a map at {map_m} m")]
    GridMismatch { update_m: f64, map_m: f64 },
    /// A depth beyond the tree's.
    #[error("depth {depth} exceeds the tree depth {tree_depth}")]
    InvalidDepth { depth: u32, tree_depth: u32 },
    /// A ray walk this CPU cannot run.
    #[error("the {0} ray walk needs CPU features this machine lacks (see RayWalk::available)")]
    WalkUnavailable(RayWalk),
}

/// A probabilistic occupancy map (see the module docs).
#[derive(Debug, Clone)]
pub struct OccupancyMap {
    grid: Grid,
    model: SensorModel,
    store: Octree,
    scratch: insert::Scratch,
    /// Which bricks each batch of changes touched, for [`ScanUpdate::set_aside_unchanged`].
    changes: changes::Changes,
    /// The tables of the last [`InsertMode::Update`] insertion, for the next.
    walker: Option<ScanWalker>,
}

impl OccupancyMap {
    /// An empty map with OctoMap's default sensor model.
    pub fn new(resolution_m: f64) -> Result<Self, MapError> {
        Self::with_model(resolution_m, SensorModel::default())
    }

    /// An empty map with the given sensor model.
    pub fn with_model(resolution_m: f64, model: SensorModel) -> Result<Self, MapError> {
        let grid = Grid::new(resolution_m).ok_or(MapError::InvalidResolution(resolution_m))?;
        Ok(Self {
            grid,
            model,
            store: Octree::new(OCTOMAP_DEPTH),
            scratch: insert::Scratch::default(),
            changes: changes::Changes::default(),
            walker: None,
        })
    }

    /// Voxel edge length in metres.
    pub fn resolution_m(&self) -> f64 {
        self.grid.resolution_m()
    }

    /// The key grid.
    pub fn grid(&self) -> &Grid {
        &self.grid
    }

    /// The sensor model.
    pub fn model(&self) -> &SensorModel {
        &self.model
    }

    /// Number of tree levels: 16 (OctoMap's) until data beyond ±2^15 voxels grew the root.
    pub fn depth(&self) -> u32 {
        self.store.depth
    }

    /// Whether nothing is known.
    pub fn is_empty(&self) -> bool {
        self.store.root == tree::Slot::Empty
    }

    /// Forgets everything (keeps resolution and model).
    pub fn clear(&mut self) {
        self.store = Octree::new(OCTOMAP_DEPTH);
        self.changes.record_all();
    }
}
