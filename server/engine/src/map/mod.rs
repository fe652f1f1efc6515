//! The map engine: an OctoMap-exact probabilistic occupancy octree.
//!
//! [`OccupancyMap`] gives, voxel for voxel, the map OctoMap 1.9's
//! `insertPointCloud(scan, origin, maxrange, lazy=false, discretize=false)` builds, and writes
//! it byte for byte as OctoMap's `.bt`/`.ot` files. It does much less work to get there: rays
//! skip saturated space ([early termination](#early-termination)), scans can be walked apart
//! from the map, several rays at a time ([insert modes](#insert-modes-and-the-update-path)),
//! and box queries answer from per-node summaries
//! ([box queries](#per-node-summaries-and-box-queries)).
//!
//! The engine does no I/O of its own: scans come in as slices, files go through
//! `impl Read` / `impl Write`.
//!
//! ```
//! use canopy_engine::map::{BoxState, InsertMode, OccupancyMap, Scan};
//! let mut map = OccupancyMap::new(0.1).unwrap();
//! // One ray from the origin to a wall 2 m ahead.
//! let scan = Scan::world(vec![[2.0, 0.05, 0.05]], [0.0, 0.05, 0.05]);
//! map.insert_scan(&scan, InsertMode::fastest()).unwrap();
//! assert_eq!(map.query_box([0.5, 0.0, 0.0], [1.0, 0.1, 0.1]).unwrap(), BoxState::Free);
//! assert_eq!(map.query_box([1.9, 0.0, 0.0], [2.1, 0.1, 0.1]).unwrap(), BoxState::Occupied);
//! assert_eq!(map.query_box([0.0, 1.0, 0.0], [1.0, 2.0, 1.0]).unwrap(), BoxState::Unknown);
//! ```
//!
//! The sections below state what every operation computes; the code cites them by name.
//! "Exact" means bit-identical f32 log-odds and the same known/unknown voxels as OctoMap;
//! the parity tests check it against OctoMap's own `graph2tree` on real recordings.
//!
//! # Keys and extent
//!
//! - A map has one resolution `res` in metres (the voxel edge). `inv = 1 / res` is computed
//!   once in f64, and the voxel key of a coordinate `c` on one axis is
//!   `k = floor(inv * c)` in f64, as an `i32`: multiply by the reciprocal, never divide by
//!   `res`, or keys differ from OctoMap's at voxel borders. A point's coordinates are f32,
//!   widened to f64 first. The voxel's centre is `(k + 0.5) * res` in f64. See [`Grid`].
//! - OctoMap stores `k + 32768` as a `u16` in a tree of [`OCTOMAP_DEPTH`] = 16 levels, so its
//!   keys run from -32768 to 32767 per axis: a cube of ±3,276.8 m at 0.1 m. Canopy keeps the
//!   signed key ([`Key`]), so that the tree can grow without changing any key (see
//!   [growth](#growth-past-the-16-level-cube)).
//! - Child index. In a tree of `D` levels (root at depth 0, voxels at depth `D`), a node at
//!   depth `t` picks the child for key `k` from bit `b = D - 1 - t` of the offset key
//!   `u = k + 2^(D-1)` on each axis: `index = x_b | y_b << 1 | z_b << 2`. With `D = 16` this is
//!   OctoMap's order, which the files and every iteration follow.
//!
//! # Sensor model
//!
//! Occupancy is stored as log-odds `l(p) = ln(p / (1 - p))`, computed in f64 and stored as
//! f32. [`SensorModel`] holds five parameters, all configurable; OctoMap's defaults are:
//!
//! | parameter | probability | log-odds (f32) | f32 bits |
//! |---|---|---|---|
//! | hit | 0.7 | 0.84729785 | `0x3F58E883` |
//! | miss | 0.4 | -0.40546510 | `0xBECF991F` |
//! | clamp min | 0.1192 | -2.0000279 | `0xC0000075` |
//! | clamp max | 0.971 | 3.5110307 | `0x4060B4BA` |
//! | occupied threshold | 0.5 | 0.0 | `0` |
//!
//! A voxel never touched is **unknown**: it has no node. A known voxel is **occupied** when
//! `l >= threshold` (so a voxel at exactly 0.0 is occupied, as in OctoMap), else **free**.
//!
//! # Scan insertion
//!
//! One [`Scan`] is a set of points (f32) seen from one sensor origin `o`, and an optional
//! maximum range. Its points are given in the world frame, or in the sensor frame with the
//! sensor-to-world pose ([`ScanPose`]; moved into the world frame in f32, as OctoMap does,
//! with the translation as `o`). [`OccupancyMap::insert_scan`] applies it in three steps, so
//! that the order of the points does not matter:
//!
//! 1. **Marks.** For each point `p` (points with a NaN or infinite coordinate are skipped and
//!    counted in [`InsertStats`]):
//!    - with no maximum range, or `|p - o| <= max_range` (in f32): every voxel of the
//!      [exact walk](#the-exact-walk) from `o` to `p` is marked *free*, and the voxel of
//!      `p` *occupied* (if its key is in the key range, even when the walk was dropped);
//!    - beyond the range: the ray is cut at `e = o + normalize(p - o) * max_range` (f32), the
//!      walk from `o` to `e` is marked free, and nothing is marked occupied (not even `e`'s
//!      voxel).
//! 2. **A hit wins.** A voxel marked both free and occupied in the same scan is only occupied.
//! 3. **One update per voxel.** Every free voxel gets the miss update once, then every
//!    occupied voxel the hit update once (see [voxel update](#voxel-update)). However many rays
//!    cross a voxel, it is updated at most once per scan.
//!
//! ## Voxel update
//!
//! Updating a voxel of value `l` by `u` (the hit or the miss log-odds) is `l = l + u`, then
//! `if l < min { l = min } else if l > max { l = max }`, all in f32, with `min`/`max` the
//! clamping log-odds. A voxel seen for the first time starts at 0.0. So a voxel at clamp max
//! receiving `u >= 0`, or at clamp min receiving `u <= 0`, keeps its value: it is
//! *saturated*. See [`SensorModel::update`].
//!
//! ## The tree and pruning
//!
//! The tree is OctoMap's canonical tree, a function of the voxel values alone:
//! - an inner node holds the maximum of its children's values (what [`OccupancyMap::search`]
//!   answers at a coarse depth);
//! - a node exists if and only if some voxel below it is known;
//! - **pruning**: a node whose 8 children all exist, are all leaves and hold bit-identical
//!   values becomes a leaf of that value. Updating a voxel inside a pruned leaf first expands
//!   it into 8 children carrying its value; a path into unknown space creates only the
//!   children it needs, each at 0.0 before its update.
//!
//! Canopy does not store that tree node by node: below a small arena of inner nodes it keeps
//! dense bricks of 8×8×8 voxels (values and bit masks), and it reads, writes, counts and
//! iterates as if it were the canonical tree. A uniform brick or subtree is stored as one
//! pruned leaf.
//!
//! # The exact walk
//!
//! The free voxels of a ray from `o` to `e` are OctoMap's `computeRayKeys`, an
//! Amanatides–Woo walk whose f32/f64 mix must be reproduced exactly:
//!
//! - If the key of `o` or of `e` is outside the key range, the whole ray is dropped (no
//!   free voxels). For OctoMap that range is its 16-level cube; Canopy grows the tree to
//!   hold the scan first ([growth](#growth-past-the-16-level-cube)), so only keys past
//!   [`MAX_DEPTH`] levels are out of range. If both keys are equal, the ray is empty.
//! - The walk emits the key of `o` first and never the key of `e`.
//! - Setup: `dir = e - o` in f32, `len = |dir|` rounded to f32, `dir = dir / len` in f32. On
//!   each axis `i`, `step_i` is the sign of `dir_i` (0 when `dir_i` is 0). For a non-zero
//!   step, the border the ray crosses first is `centre(k_i) + (step_i * res * 0.5)`, with the
//!   half-voxel offset rounded to f32 and widened back to f64; then
//!   `tMax_i = (border - o_i) / dir_i` and `tDelta_i = res / |dir_i|`, in f64. For a zero
//!   step both are `f64::MAX`.
//! - Loop: take the axis of the smallest `tMax` with strict comparisons, so that ties go to
//!   z, then y, then x
//!   (`if t0 < t1 { if t0 < t2 { x } else { z } } else if t1 < t2 { y } else { z }`); step
//!   that axis's key by `step` and add `tDelta` to its `tMax` (repeated addition, never a
//!   multiplication). Stop if the key is now the key of `e`; else stop if every `tMax`
//!   exceeds `len`; else emit the key and go on.
//! - A quirk this reproduces: from (0, 0, 0) to (0, 2, 0) at 0.1 m the walk emits 19 keys
//!   (0 to 18 on y), not 20.
//!
//! The lane walks (eight or four rays at a time, see
//! [insert modes](#insert-modes-and-the-update-path)) perform exactly these sums and
//! comparisons in SIMD lanes, so their keys are this walk's, bit for bit.
//!
//! # Early termination
//!
//! The reference paper's Algorithm 2, made exact: work is skipped only where it cannot change
//! the result.
//! - A miss into a voxel at clamp min changes nothing, so it is not marked.
//! - A hit is always marked, because it must cancel the same voxel's misses (step 2 of
//!   [scan insertion](#scan-insertion)); on a voxel at clamp max it changes nothing and costs
//!   no summary update.
//! - A region whose voxels are all known and at clamp min is, by the pruning rule, one pruned
//!   leaf. A ray that enters such a leaf jumps to where it leaves it, without emitting the
//!   voxels in between. The jump advances the walk's keys and `tMax` sums exactly as the
//!   voxel-by-voxel loop would (the same repeated additions, the same tie rule), so the rest
//!   of the ray follows the same key sequence.
//!
//! # Insert modes and the update path
//!
//! Every mode gives the same map ([`InsertMode`]):
//! - [`InsertMode::EarlyTermination`]: marks into the map's bricks, skipping as
//!   [above](#early-termination).
//! - [`InsertMode::PerVoxel`]: marks and updates every voxel of every ray; the plain reference
//!   path.
//! - [`InsertMode::Update`]: computes the scan's [`ScanUpdate`] apart from the map with a
//!   given [`RayWalk`], sets aside the bricks it would not change, and applies the rest.
//!   [`InsertStats::walk`] says which walk ran.
//!
//! A [`ScanUpdate`] holds, brick by brick, the voxels the scan marks free and occupied
//! (steps 1–2 of [scan insertion](#scan-insertion)). It reads only the key grid, never the
//! map, so it is computed without a lock, and applying it with
//! [`OccupancyMap::apply_update`] gives exactly the map that inserting the same scan at that
//! moment would give. Without the map there is no early termination, so every voxel of every
//! ray is marked; applying leaves saturated voxels unchanged.
//!
//! Re-observed space would cost the apply step a visit to every brick the scan crosses for
//! nothing. So before the apply, under a read lock, the update finds the bricks it would not
//! change (every miss on a voxel at clamp min, every hit on one at clamp max) and sets them
//! aside. The map keeps a change log: which bricks each batch of changes (a scan applied, a
//! fill, a clear) altered, under stamps unique in the process. The apply step still applies
//! a brick that was set aside if the log says it changed since the check (or cannot say),
//! so the result stays exact whatever happened in between.
//!
//! A [`ScanWalker`] computes updates with one [`RayWalk`] and keeps its tables from scan to
//! scan: one ray at a time, eight rays at a time in AVX-512 lanes (x86-64 with AVX-512 F and
//! VL) or four in AVX2 lanes. A walker is made only for a walk the CPU runs (checked at run
//! time); a scan too wide for the lanes' packed offsets is walked one ray at a time, and
//! [`ScanUpdate::walk`] says which walk ran. Each lane
//! steps one ray with the exact walk's own f64 sums and tie rule, so the axis of a step is a
//! lane mask rather than a mispredicted branch, and a lane whose ray ends takes the next ray
//! at once. [`InsertMode::fastest`] is `Update` where the CPU has lanes and
//! `EarlyTermination` elsewhere.
//!
//! # Per-node summaries and box queries
//!
//! Every node keeps a summary of its subtree: the minimum and maximum log-odds of its known
//! voxels and whether every voxel below it is known (the paper's Table I, `lo_min` and
//! `lo_max`, plus a "fully known" bit).
//!
//! [`OccupancyMap::query_box`]`(min, max)` answers [`BoxState`] over the voxels whose cubes
//! overlap the box's interior (a voxel that only touches a face does not count; on an axis
//! where `min == max`, the voxels containing that coordinate): `Occupied` if any is
//! occupied, else `Unknown` if any is unknown, else `Free`. Parts of the box outside the tree
//! are unknown. It divides and conquers from the root (the paper's Algorithm 1, extended):
//! - a node the box does not overlap is skipped;
//! - a node whose summary decides every part of it answers without descending: fully known
//!   with max below the threshold is `Free`; fully known with min at or above it is
//!   `Occupied`; a missing node is `Unknown`;
//! - a node entirely inside the box answers from its summary: max at or above the threshold
//!   is `Occupied`, else not fully known is `Unknown`, else `Free`;
//! - otherwise the children the box reaches are visited, stopping at the first `Occupied`.
//!   Once an unknown voxel was found, only an occupied one can change the answer, so
//!   subtrees whose max is below the threshold are skipped. (A partly known node whose known
//!   voxels are all occupied may overlap the box only where it is unknown: its summary alone
//!   cannot answer.)
//!
//! The paper bounds the cost by a power 2/3 of the box's size in voxels (its surface rather
//! than its volume); a box in open space takes a handful of node visits.
//!
//! ## Other queries
//!
//! - [`OccupancyMap::search`]: the node at a depth holding a point, with OctoMap's `search`
//!   semantics: a pruned leaf answers for the whole cube below it, a missing child is
//!   unknown.
//! - [`OccupancyMap::cast_ray`]: the first occupied voxel along a ray within a range
//!   (OctoMap's `castRay`), the origin's voxel checked first; unknown space stops the ray
//!   unless it is ignored.
//! - [`OccupancyMap::visit_leaves`]: the leaves overlapping a box, in depth-first child order,
//!   optionally cut at a depth; [`OccupancyMap::visit_leaves_from`] walks them in parts, each
//!   resumed from a [`LeafCursor`] that stays valid while the map changes.
//!
//! ## Edits: clearing a box, projecting a band
//!
//! - [`OccupancyMap::clear_box`]: every voxel of a box made free (at clamp min) or unknown,
//!   octomap_server's `clear_bbx`; the tree stays canonical ([`clear`]).
//! - [`OccupancyMap::project`]: the 2-D occupancy grid of a height band, octomap_server's
//!   `projected_map` ([`project`]).
//!
//! # File formats
//!
//! Canopy's own map file, [`native`] (`.cmap`), holds any map the engine holds (any depth)
//! laid out like the engine's bricks, with per-block checksums; the service keeps its
//! snapshots in it. For interchange with OctoMap there are `.ot` and `.bt`.
//!
//! Both OctoMap formats are OctoMap's, byte for byte; readers take `impl Read`, writers
//! `impl Write`, and a truncated or corrupt file gives a [`FileError`] naming the byte offset.
//! - Both start with a first line that names the format, a free comment line, `#`, then
//!   `id OcTree`, `size N` (the nodes in the body, the root included), `res R` (printed like
//!   C's `%g`) and `data`, each on its own line.
//! - **`.ot`** (lossless, first line `# Octomap OcTree file`): the body is pre-order over every
//!   node: its f32 little-endian log-odds, a one-byte child mask (bit `i`: child `i` exists),
//!   then its children in index order.
//! - **`.bt`** (max-likelihood, first line `# Octomap OcTree binary file`): writing first turns
//!   every leaf into clamp min or clamp max by its side of the threshold and prunes. The body
//!   is pre-order over the nodes that have children, root first: each gives two bytes with
//!   two bits per child (child `i` in bits `2(i mod 4)` and `2(i mod 4) + 1` of byte `i / 4`:
//!   00 absent, 01 free leaf, 10 occupied leaf, 11 has children), followed by its children
//!   that have children, in index order. OctoMap's pruning after the max-likelihood
//!   conversion stops at the first level (from the deepest up) where it pruned nothing;
//!   Canopy reproduces that quirk, so its `.bt` files match OctoMap's.
//! - A map that has grown past 16 levels cannot be written in either format:
//!   [`FileError::TooDeep`], never a silent truncation. A [`window`] of it can.
//!
//! # Growth past the 16-level cube
//!
//! The reference paper's automatic boundary expansion. When a scan reaches outside the tree,
//! the root grows one level at a time: each child of the old root moves one level down, into
//! the inner corner of a new node, so every key keeps its voxel and the tree keeps the same
//! voxel grid. The deepest tree is [`MAX_DEPTH`] levels (keys in [-2^23, 2^23), about ±838 km
//! at 0.1 m); points beyond it are skipped and counted, an origin beyond it is an error. While
//! all data lies inside OctoMap's cube the tree stays at 16 levels and every result is
//! OctoMap's. [`OccupancyMap::depth`] says how deep a map is.

mod bricks;
mod canon;
mod changes;
pub mod clear;
mod compare;
mod edit;
mod insert;
mod key;
mod model;
pub mod native;
mod octomap_file;
pub mod project;
mod query;
#[cfg(any(test, feature = "test-support"))]
#[doc(hidden)]
pub mod reference;
mod scan;
mod tree;
pub mod window;

pub use bricks::{BrickContent, BrickCoord, BrickError, BrickRegion, ChangeStamp};
pub use clear::MAX_CLEAR_VOXELS;
pub use edit::ClearMode;
pub use insert::update::{RayWalk, ScanUpdate, ScanWalker, MIN_SHARE_RAYS, PAUSE_RAYS};
pub use insert::{InsertMode, InsertStats};
pub use key::{Grid, Key, MAX_DEPTH, OCTOMAP_DEPTH};
pub use model::{logodds, probability, SensorModel};
pub use native::{
    set_native_meta, NativeMeta, NATIVE_EXTENSION, NATIVE_HEADER_BYTES, NATIVE_MAGIC,
    NATIVE_VERSION,
};
pub use octomap_file::FileError;
pub use project::{Projection, CELL_FREE, CELL_OCCUPIED, CELL_UNKNOWN, MAX_PROJECTION_CELLS};
pub use query::{
    BoxState, LeafCursor, LeafInfo, MapStats, MapSurvey, NodeInfo, RayHit, UnknownSpace,
};
pub use scan::{Scan, ScanPose};
pub use window::{MapWindow, WINDOW_SHIFT_STEP};

use tree::Octree;

/// Errors of the map engine. Each names the offending argument.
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
    /// A box selecting more voxels than the operation allows ([`MAX_CLEAR_VOXELS`]).
    #[error("the box selects {voxels} voxels, more than the limit of {limit}")]
    BoxTooLarge { voxels: u128, limit: u64 },
    /// A 2-D projection of more cells than allowed ([`MAX_PROJECTION_CELLS`]).
    #[error("the projection would have {cells} cells, more than the limit of {limit}")]
    ProjectionTooLarge { cells: u64, limit: u64 },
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
    /// Threads an [`InsertMode::Update`] insertion may walk a scan's rays on, and the
    /// whole-tree walks may share bricks out on ([`Self::set_threads`]).
    threads: usize,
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
            threads: 1,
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

    /// Lets [`InsertMode::Update`] insertions walk each scan's rays on up to `threads`
    /// threads (0 counts as 1; see [`ScanWalker::set_threads`]), and every insertion or
    /// applied update of a scan touching many bricks apply them on as many (each thread
    /// rewrites the touched bricks of one range of brick ids; summaries and pruning stay
    /// on the calling thread). The walks of the whole tree ([`Self::survey`],
    /// [`Self::stats`] and the `.ot` and `.bt` writers) share its bricks out on as many,
    /// each thread deriving one run of them. The map and the files are the same, only
    /// sooner on several cores. The default is 1, so that a library user's threads are its
    /// own to give; the other insertion modes read the map as they walk, so their walk uses
    /// one thread.
    pub fn set_threads(&mut self, threads: usize) {
        self.threads = threads.max(1);
    }

    /// The threads set by [`Self::set_threads`].
    pub fn threads(&self) -> usize {
        self.threads
    }

    /// Forgets everything (keeps resolution and model).
    pub fn clear(&mut self) {
        self.store = Octree::new(OCTOMAP_DEPTH);
        self.changes.record_all();
    }
}
