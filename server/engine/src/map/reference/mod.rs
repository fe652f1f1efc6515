//! A plain reference model, for tests and benchmarks only: voxel values in a hash map, filled by a
//! direct transcription of the [scan insertion](crate::map#scan-insertion) rules (ray keys into
//! sets, then one update per voxel) and queried by brute force. It shares no code with the engine's
//! fast paths except the key grid and the sensor model.
//!
//! Also the native file reader's first version ([`read_native_naive`]), the reference for its
//! bottom-up build: it parses and checks the file with the reader's own code and differs only
//! in how it places the records.

use std::collections::{HashMap, HashSet};
use std::io::Read;

use super::edit::ClearMode;
use super::key::{half_span, Grid, Key};
use super::model::SensorModel;
use super::native::{read_with, BrickRecord, LeafRecord, Place};
use super::query::BoxState;
use super::tree::{pack, Found, Octree, BRICK_SHIFT};
use super::{FileError, MapError, NativeMeta, OccupancyMap};

/// Voxel log-odds in a hash map; see the module docs.
#[derive(Debug, Clone)]
pub struct ReferenceMap {
    pub grid: Grid,
    pub model: SensorModel,
    pub voxels: HashMap<Key, f32>,
}

/// [`ReferenceMap::project_keys`]'s grid: row-major from the cell of `key_min`, with the cell
/// values of `nav_msgs/OccupancyGrid` restated here, so that the reference shares nothing
/// with `map::project`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct NaiveProjection {
    pub width: usize,
    pub height: usize,
    pub key_min: [i64; 2],
    pub cells: Vec<i8>,
}

impl NaiveProjection {
    pub const UNKNOWN: i8 = -1;
    pub const FREE: i8 = 0;
    pub const OCCUPIED: i8 = 100;

    /// The lower-left corner of cell (0, 0), world metres, at `resolution_m` (voxel key `k`
    /// spans `[k, k + 1)` voxels from the origin).
    pub fn origin_m(&self, resolution_m: f64) -> [f64; 2] {
        self.key_min.map(|k| k as f64 * resolution_m)
    }
}

/// A small deterministic generator (SplitMix64), so that generated worlds and samples
/// depend on the seed alone.
#[derive(Debug, Clone)]
pub struct SplitMix64(u64);

impl SplitMix64 {
    pub fn new(seed: u64) -> SplitMix64 {
        SplitMix64(seed)
    }

    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }

    /// Uniform in `[lo, hi)`.
    pub fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * ((self.next_u64() >> 11) as f64 / (1u64 << 53) as f64)
    }
}

/// The voxels of the ray from `o` to `e` ([the exact walk](crate::map#the-exact-walk)): key(o)
/// first, key(e) never; empty when both share a voxel.
pub fn ray_keys(grid: &Grid, o: [f32; 3], e: [f32; 3]) -> Vec<Key> {
    let (Some(ko), Some(ke)) = (grid.key(o), grid.key(e)) else {
        return Vec::new();
    };
    if ko == ke {
        return Vec::new();
    }
    let res = grid.resolution_m();
    let mut out = vec![ko];
    let mut dir = [e[0] - o[0], e[1] - o[1], e[2] - o[2]];
    let len = (f64::from(dir[0] * dir[0] + dir[1] * dir[1] + dir[2] * dir[2])).sqrt() as f32;
    for d in dir.iter_mut() {
        *d /= len;
    }
    let mut step = [0i32; 3];
    let mut t_max = [f64::MAX; 3];
    let mut t_delta = [f64::MAX; 3];
    for i in 0..3 {
        step[i] = if dir[i] > 0.0 {
            1
        } else if dir[i] < 0.0 {
            -1
        } else {
            0
        };
        if step[i] != 0 {
            let mut border = grid.centre_axis(ko[i]);
            border += f64::from((f64::from(step[i]) * res * 0.5) as f32);
            t_max[i] = (border - f64::from(o[i])) / f64::from(dir[i]);
            t_delta[i] = res / f64::from(dir[i]).abs();
        }
    }
    let mut k = ko;
    loop {
        let dim = if t_max[0] < t_max[1] {
            if t_max[0] < t_max[2] {
                0
            } else {
                2
            }
        } else if t_max[1] < t_max[2] {
            1
        } else {
            2
        };
        k[dim] += step[dim];
        t_max[dim] += t_delta[dim];
        if k == ke {
            break;
        }
        let dist = t_max[0].min(t_max[1]).min(t_max[2]);
        if dist > f64::from(len) {
            break;
        }
        out.push(k);
    }
    out
}

impl ReferenceMap {
    /// An empty map with the default sensor model.
    pub fn new(resolution_m: f64) -> Option<Self> {
        Some(Self {
            grid: Grid::new(resolution_m)?,
            model: SensorModel::default(),
            voxels: HashMap::new(),
        })
    }

    /// Every known voxel of `map`, each leaf expanded voxel by voxel (keep it small: a
    /// pruned leaf of edge `e` gives `e^3` entries). Errors: none for a valid map (the
    /// leaf walk's own).
    pub fn from_map(map: &OccupancyMap) -> Result<Self, MapError> {
        let reach = half_span(map.depth()) as f64 * map.resolution_m();
        let mut voxels = HashMap::new();
        map.visit_leaves([-reach; 3], [reach; 3], None, |leaf| {
            let e = leaf.edge_voxels as i32;
            let [x0, y0, z0] = leaf.key_min;
            for z in z0..z0 + e {
                for y in y0..y0 + e {
                    for x in x0..x0 + e {
                        voxels.insert([x, y, z], leaf.logodds);
                    }
                }
            }
        })?;
        Ok(Self {
            grid: *map.grid(),
            model: *map.model(),
            voxels,
        })
    }

    /// [Scan insertion](crate::map#scan-insertion), step by step. Non-finite points are skipped.
    pub fn insert_scan(&mut self, points: &[[f32; 3]], origin: [f32; 3], max_range: Option<f64>) {
        let mut free: HashSet<Key> = HashSet::new();
        let mut occ: HashSet<Key> = HashSet::new();
        for p in points {
            if !p.iter().all(|c| c.is_finite()) {
                continue;
            }
            let d = [p[0] - origin[0], p[1] - origin[1], p[2] - origin[2]];
            let dist = f64::from(d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
            match max_range {
                Some(r) if dist > r => {
                    let l = dist as f32;
                    let e = [0, 1, 2].map(|i| origin[i] + d[i] / l * r as f32);
                    free.extend(ray_keys(&self.grid, origin, e));
                }
                _ => {
                    free.extend(ray_keys(&self.grid, origin, *p));
                    if let Some(k) = self.grid.key(*p) {
                        occ.insert(k);
                    }
                }
            }
        }
        for k in free.difference(&occ) {
            let v = self.voxels.get(k).copied().unwrap_or(0.0);
            self.voxels
                .insert(*k, self.model.update(v, self.model.miss));
        }
        for k in &occ {
            let v = self.voxels.get(k).copied().unwrap_or(0.0);
            self.voxels.insert(*k, self.model.update(v, self.model.hit));
        }
    }

    /// Brute force over every voxel of an inclusive key range.
    pub fn query_keys(&self, lo: [i64; 3], hi: [i64; 3]) -> BoxState {
        let mut unknown = false;
        for x in lo[0]..=hi[0] {
            for y in lo[1]..=hi[1] {
                for z in lo[2]..=hi[2] {
                    match self.voxels.get(&[x as i32, y as i32, z as i32]) {
                        Some(&v) if self.model.is_occupied(v) => return BoxState::Occupied,
                        Some(_) => {}
                        None => unknown = true,
                    }
                }
            }
        }
        if unknown {
            BoxState::Unknown
        } else {
            BoxState::Free
        }
    }
}

impl ReferenceMap {
    /// [`OccupancyMap::clear_box`] over the inclusive key range `[lo, hi]`, voxel by voxel:
    /// each voxel of the range set to clamp min ([`ClearMode::Free`]), or each known voxel
    /// in it removed ([`ClearMode::Unknown`]).
    pub fn clear_keys(&mut self, lo: [i64; 3], hi: [i64; 3], mode: ClearMode) {
        let inside = |k: &Key| (0..3).all(|i| (lo[i]..=hi[i]).contains(&i64::from(k[i])));
        match mode {
            ClearMode::Unknown => self.voxels.retain(|k, _| !inside(k)),
            ClearMode::Free => {
                for x in lo[0]..=hi[0] {
                    for y in lo[1]..=hi[1] {
                        for z in lo[2]..=hi[2] {
                            let k = [x as i32, y as i32, z as i32];
                            self.voxels.insert(k, self.model.clamp_min);
                        }
                    }
                }
            }
        }
    }

    /// [`OccupancyMap::project`] by brute force over the voxels: the x-y bounds of every
    /// known voxel; each voxel with its z key in `[z_lo, z_hi]` marks its cell occupied, or
    /// free where the cell is not occupied. The cells hold `nav_msgs/OccupancyGrid`'s values
    /// ([`NaiveProjection`]).
    pub fn project_keys(&self, z_lo: i64, z_hi: i64) -> NaiveProjection {
        let mut lo = [i64::MAX; 2];
        let mut hi = [i64::MIN; 2];
        for k in self.voxels.keys() {
            for i in 0..2 {
                lo[i] = lo[i].min(i64::from(k[i]));
                hi[i] = hi[i].max(i64::from(k[i]) + 1);
            }
        }
        if self.voxels.is_empty() {
            return NaiveProjection {
                width: 0,
                height: 0,
                key_min: [0; 2],
                cells: Vec::new(),
            };
        }
        let (width, height) = ((hi[0] - lo[0]) as usize, (hi[1] - lo[1]) as usize);
        let mut cells = vec![NaiveProjection::UNKNOWN; width * height];
        for (k, &v) in &self.voxels {
            if !(z_lo..=z_hi).contains(&i64::from(k[2])) {
                continue;
            }
            let at =
                (i64::from(k[1]) - lo[1]) as usize * width + (i64::from(k[0]) - lo[0]) as usize;
            if self.model.is_occupied(v) {
                cells[at] = NaiveProjection::OCCUPIED;
            } else if cells[at] == NaiveProjection::UNKNOWN {
                cells[at] = NaiveProjection::FREE;
            }
        }
        NaiveProjection {
            width,
            height,
            key_min: lo,
            cells,
        }
    }

    /// An engine map holding exactly these voxels, written one by one
    /// ([`OccupancyMap::fill_keys`], which keeps the tree canonical after each).
    pub fn to_map(&self) -> Result<OccupancyMap, MapError> {
        let mut map = OccupancyMap::with_model(self.grid.resolution_m(), self.model)?;
        for (k, &v) in &self.voxels {
            map.fill_keys(*k, *k, v)?;
        }
        Ok(map)
    }
}

/// [`OccupancyMap::read_native`] the first way it was written, as the reference for the
/// reader's bottom-up build: each record is placed through the engine's generic tree
/// building (walking down from the root; overlaps found by looking up what is already
/// there), then every summary is recomputed (`Octree::rebuild_summaries`). It does not
/// need the records in depth-first order: where the reader refuses a file for its order,
/// this reads the map the records describe.
///
/// Errors: as [`OccupancyMap::read_native`]'s, except for records out of order.
pub fn read_native_naive(r: impl Read) -> Result<(OccupancyMap, NativeMeta), FileError> {
    read_with::<OneByOne>(r)
}

/// [`read_native_naive`]'s placement.
struct OneByOne {
    store: Octree,
    model: SensorModel,
}

impl Place for OneByOne {
    fn new(store: Octree, model: SensorModel) -> OneByOne {
        OneByOne { store, model }
    }

    fn brick(&mut self, rec: BrickRecord) -> Result<(), FileError> {
        if self.store.index.contains_key(&pack(rec.coord)) {
            return Err(FileError::Corrupt {
                offset: rec.at,
                reason: format!("brick {:?} appears twice", rec.coord),
            });
        }
        let key = rec.coord.map(|c| c << BRICK_SHIFT);
        let b = self.store.materialize_absent(key, &self.model);
        let brick = self.store.brick_mut(b);
        brick.values = rec.values;
        brick.known = rec.known;
        Ok(())
    }

    fn leaf(&mut self, rec: LeafRecord) -> Result<(), FileError> {
        let t = rec.depth;
        if !matches!(self.store.descend(rec.key), Found::Empty { depth } if depth <= t) {
            return Err(FileError::Corrupt {
                offset: rec.at,
                reason: format!(
                    "the depth-{t} leaf at {:?} overlaps another leaf or a brick",
                    rec.key
                ),
            });
        }
        self.store.set_region(rec.key, t, rec.value, &self.model);
        Ok(())
    }

    fn finish(mut self) -> Octree {
        self.store.rebuild_summaries(&self.model);
        self.store
    }
}

#[cfg(test)]
mod canon;
#[cfg(test)]
pub(crate) mod fixtures;
pub mod naive;
