//! [Scan insertion](crate::map#scan-insertion): the exact voxel walk, with exact early termination.
//!
//! A scan is applied in three steps, as OctoMap does: mark the free voxels of every ray and
//! the occupied end voxels, drop the free marks that are also occupied, then update each
//! marked voxel once. Marks are bits in the bricks' scratch words, so no hash set is built.
//!
//! Early termination (the paper's Algorithm 2, made exact): a miss into a voxel at clamp min
//! changes nothing, so it is not marked, and a ray that enters a pruned leaf at clamp min jumps to
//! where it leaves that leaf. (Hits are always marked, because a hit must cancel the same voxel's
//! misses; a hit that changes nothing costs no summary update.) The jump evolves the walk's state
//! exactly as the voxel-by-voxel loop would (same keys, same `tMax` sums), so the rest of the ray
//! is unchanged.

#[cfg(target_arch = "x86_64")]
mod lanes;
pub(super) mod update;

use super::key::{half_span, in_tree, Grid, Key, MAX_DEPTH};
use super::tree::{brick_coord, local_index, BrickUpdate, Found, Hot, BRICK_VOXELS, NO_BRICK};
use super::{MapError, OccupancyMap, Scan};
use update::{RayWalk, ScanWalker};

/// How to insert a scan. Every mode gives the same map. The default is early termination,
/// which every CPU runs; [`InsertMode::fastest`] is the fastest this CPU runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum InsertMode {
    /// Skip saturated voxels and jump across saturated pruned leaves (same result).
    #[default]
    EarlyTermination,
    /// Mark and update every voxel of every ray: the plain reference path.
    PerVoxel,
    /// Compute the scan's [`ScanUpdate`](super::ScanUpdate) apart from the map with this
    /// walk, set aside the bricks it would not change and apply the rest (same result).
    /// [`InsertStats::walk`] says which walk ran.
    Update(RayWalk),
}

impl InsertMode {
    /// The fastest mode here: [`InsertMode::Update`] with [`RayWalk::best`] where the CPU
    /// has a lane walk, else [`InsertMode::EarlyTermination`].
    pub fn fastest() -> InsertMode {
        match RayWalk::best() {
            RayWalk::Scalar => InsertMode::EarlyTermination,
            lanes => InsertMode::Update(lanes),
        }
    }
}

/// What one scan insertion did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct InsertStats {
    /// Points whose ray was walked.
    pub points_used: usize,
    /// Points with a NaN or infinite coordinate, skipped.
    pub points_nonfinite: usize,
    /// Points beyond the largest map Canopy can hold, skipped.
    pub points_out_of_bounds: usize,
    /// Points beyond `max_range`: their ray was cut there, with no occupied update.
    pub rays_truncated: usize,
    /// Voxels updated (free and occupied); saturated ones are not counted.
    pub voxels_updated: usize,
    /// Levels the root grew by to hold this scan.
    pub levels_grown: u32,
    /// Times a ray jumped across a saturated-free pruned leaf (only
    /// [`InsertMode::EarlyTermination`] jumps).
    pub saturated_leaves_crossed: usize,
    /// The walk that marked the rays, for a scan inserted by update
    /// ([`InsertMode::Update`], or [`OccupancyMap::apply_update`]): the one asked for, or
    /// the scalar walk for a scan too wide for its lanes. `None` in the other modes.
    pub walk: Option<RayWalk>,
}

/// Buffers reused from scan to scan.
#[derive(Debug, Clone, Default)]
pub(crate) struct Scratch {
    /// End point of each usable ray, its key, and whether it is a hit.
    ends: Vec<([f32; 3], Key, bool)>,
    /// A sensor-frame scan's points in the world frame.
    world: Vec<[f32; 3]>,
    pub(crate) touched: Vec<u32>,
    /// Touched bricks where some value changed.
    changed: Vec<u32>,
    /// A brick's new values while it is rewritten.
    values: Vec<f32>,
    /// The touched bricks in id order, for an apply step on several threads.
    order: Vec<u32>,
    jumps: usize,
}

/// One axis-aligned cube of keys, inclusive.
#[derive(Debug, Clone, Copy)]
struct Cube {
    lo: Key,
    hi: Key,
}

impl Cube {
    #[inline]
    fn contains(&self, k: Key) -> bool {
        (0..3).all(|i| k[i] >= self.lo[i] && k[i] <= self.hi[i])
    }
}

/// Where the walk currently is.
#[derive(Debug, Clone, Copy)]
enum Region {
    /// Inside a brick: mark voxels there.
    Dense { brick: u32, coord: Key },
    /// Inside a saturated-free pruned leaf: nothing to mark, may jump.
    Saturated(Cube),
}

/// The DDA state of one ray ([the exact walk](crate::map#the-exact-walk)).
#[derive(Debug, Clone, Copy)]
pub(crate) struct Walk {
    pub k: Key,
    pub end: Key,
    pub step: [i32; 3],
    pub t_max: [f64; 3],
    pub t_delta: [f64; 3],
    pub len: f64,
}

impl Walk {
    /// Sets up the walk from `o` to `e` exactly as OctoMap's `computeRayKeys`.
    pub fn new(res: f64, o: [f32; 3], e: [f32; 3], ko: Key, ke: Key) -> Walk {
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
                let border = (f64::from(ko[i]) + 0.5) * res
                    + f64::from((f64::from(step[i]) * res * 0.5) as f32);
                t_max[i] = (border - f64::from(o[i])) / f64::from(dir[i]);
                t_delta[i] = res / f64::from(dir[i]).abs();
            }
        }
        Walk {
            k: ko,
            end: ke,
            step,
            t_max,
            t_delta,
            len: f64::from(len),
        }
    }

    /// One step. Returns false when the ray is over (end key reached, or past its length).
    #[inline]
    pub fn advance(&mut self) -> bool {
        self.step_dim();
        self.proceed()
    }

    /// Takes one step (ties go to z, then y) and returns its axis. Constant indices keep
    /// the state in registers.
    #[inline(always)]
    fn step_dim(&mut self) -> usize {
        let [t0, t1, t2] = self.t_max;
        if t0 < t1 {
            if t0 < t2 {
                self.k[0] += self.step[0];
                self.t_max[0] = t0 + self.t_delta[0];
                0
            } else {
                self.k[2] += self.step[2];
                self.t_max[2] = t2 + self.t_delta[2];
                2
            }
        } else if t1 < t2 {
            self.k[1] += self.step[1];
            self.t_max[1] = t1 + self.t_delta[1];
            1
        } else {
            self.k[2] += self.step[2];
            self.t_max[2] = t2 + self.t_delta[2];
            2
        }
    }

    /// Whether the ray goes on after the step just taken: not at the end key, and
    /// `min(tMax) <= len`.
    #[inline(always)]
    fn proceed(&self) -> bool {
        let [t0, t1, t2] = self.t_max;
        self.k != self.end && !(t0 > self.len && t1 > self.len && t2 > self.len)
    }

    /// Leaves `cube` (which holds the current key but not the end key) in one go: the state
    /// afterwards is the one the step-by-step loop has right after its first step out of the
    /// cube. Returns false when the ray is over by then.
    ///
    /// Each axis's `tMax` runs through its own sequence of repeated additions, and the loop
    /// takes steps in order of (tMax, higher axis first on ties). So the step that leaves
    /// the cube is the earliest of the per-axis exit steps, and every other axis has taken
    /// exactly its steps ordered before that one.
    fn jump(&mut self, cube: &Cube) -> bool {
        let mut exit_t = [f64::INFINITY; 3];
        let mut exit_n = [0i32; 3];
        let mut ax = usize::MAX;
        let mut best = f64::INFINITY;
        for i in 0..3 {
            let s = self.step[i];
            if s == 0 {
                continue;
            }
            let n = if s > 0 {
                cube.hi[i] - self.k[i] + 1
            } else {
                self.k[i] - cube.lo[i] + 1
            };
            let mut t = self.t_max[i];
            let mut cut = false;
            for _ in 1..n {
                if t > self.len {
                    cut = true;
                    break;
                }
                t += self.t_delta[i];
            }
            if !cut {
                exit_t[i] = t;
                exit_n[i] = n;
                // Iterating 0, 1, 2 with `<=` lets the higher axis win a tie.
                if t <= best {
                    best = t;
                    ax = i;
                }
            }
        }
        if ax == usize::MAX || best > self.len {
            // The ray ends inside the cube, or with its step out of it.
            return false;
        }
        for j in 0..3 {
            if j == ax || self.step[j] == 0 {
                continue;
            }
            while self.t_max[j] < best || (self.t_max[j] == best && j > ax) {
                self.k[j] += self.step[j];
                self.t_max[j] += self.t_delta[j];
            }
        }
        self.k[ax] += self.step[ax] * exit_n[ax];
        self.t_max[ax] = exit_t[ax] + self.t_delta[ax];
        self.proceed()
    }
}

impl OccupancyMap {
    /// Inserts one scan exactly as OctoMap's
    /// `insertPointCloud(scan, origin, max_range, lazy=false, discretize=false)`, in any
    /// [`InsertMode`] (every mode gives the same map; [`InsertMode::fastest`] is the fastest
    /// this CPU runs).
    ///
    /// - Rays longer than the scan's max range are cut there and give no occupied update.
    /// - Points with a NaN or infinite coordinate are skipped and counted.
    /// - The root grows to hold every point (up to ±2^29 voxels; farther points are skipped
    ///   and counted).
    ///
    /// Errors: a non-finite origin or one outside the largest map, a max range that is not
    /// > 0, or an [`InsertMode::Update`] walk this CPU lacks ([`MapError::WalkUnavailable`]).
    pub fn insert_scan(&mut self, scan: &Scan, mode: InsertMode) -> Result<InsertStats, MapError> {
        if let InsertMode::Update(walk) = mode {
            let mut walker = match self.walker.take() {
                Some(w) if w.walk() == walk => w,
                _ => ScanWalker::new(walk)?,
            };
            walker.set_threads(self.threads);
            let inserted = self.insert_by_update(&mut walker, scan);
            self.walker = Some(walker);
            return inserted;
        }
        let mut stats = InsertStats::default();
        let mut scratch = std::mem::take(&mut self.scratch);
        let origin_world = scan.origin_world();
        let mut world = std::mem::take(&mut scratch.world);
        let points_world = scan.points_world(&mut world);
        let ends = scan_ends(
            &self.grid,
            (points_world, origin_world, scan.max_range_m),
            &mut scratch.ends,
            &mut stats,
        );
        scratch.world = world;
        let (ko, lo, hi) = match ends {
            Ok(r) => r,
            Err(e) => {
                self.scratch = scratch;
                return Err(e);
            }
        };
        while !(in_tree(lo, self.store.depth) && in_tree(hi, self.store.depth)) {
            self.store.grow();
            stats.levels_grown += 1;
        }

        // Pass 2: mark.
        let early = mode == InsertMode::EarlyTermination;
        let ends = std::mem::take(&mut scratch.ends);
        for &(end, ke, hit) in &ends {
            if ke != ko {
                if early {
                    self.walk_free::<true>(&mut scratch, origin_world, end, ko, ke);
                } else {
                    self.walk_free::<false>(&mut scratch, origin_world, end, ko, ke);
                }
            }
            if hit {
                self.mark_hit(&mut scratch, ke);
            }
        }
        scratch.ends = ends;

        self.apply_marks(&mut scratch, &mut stats);
        stats.saturated_leaves_crossed = std::mem::take(&mut scratch.jumps);
        self.scratch = scratch;
        Ok(stats)
    }

    /// [`InsertMode::Update`] with `walker`: the update computed apart from the map, the
    /// bricks it would not change set aside (none on an empty map), the rest applied.
    fn insert_by_update(
        &mut self,
        walker: &mut ScanWalker,
        scan: &Scan,
    ) -> Result<InsertStats, MapError> {
        let mut update = walker.compute(&self.grid, scan, &mut || {})?;
        if !self.is_empty() {
            update.set_aside_unchanged(|check| check(self));
        }
        let applied = self.apply_update(&update);
        walker.recycle(update);
        applied
    }

    /// Pass 3 of a scan: applies the marks of every touched brick, once per voxel, hits winning
    /// over misses ([scan insertion](crate::map#scan-insertion) steps 2–3), then refreshes
    /// summaries and pruning.
    pub(crate) fn apply_marks(&mut self, scratch: &mut Scratch, stats: &mut InsertStats) {
        // Pass 3: apply, once per voxel; hits win over misses. Only bricks where a value
        // changed need their summaries (and their ancestors') recomputed.
        let model = self.model;
        let mut changed = std::mem::take(&mut scratch.changed);
        let mut values = std::mem::take(&mut scratch.values);
        let mut logged = Vec::new();
        let threads = self
            .threads
            .min(scratch.touched.len() / MIN_APPLY_SHARE)
            .max(1);
        if threads == 1 {
            for &b in &scratch.touched {
                let b = b as usize;
                let brick = self.store.bricks[b]
                    .as_deref_mut()
                    .expect("touched bricks are live");
                let hot = &mut self.store.hot[b];
                let marks = &mut self.store.marks[b];
                let (n, prune) = apply_brick(brick, hot, marks, &model, &mut values);
                stats.voxels_updated += n;
                if n > 0 {
                    logged.push(super::tree::pack(brick.coord));
                }
                if prune {
                    changed.push(b as u32);
                }
            }
        } else {
            // The bricks in id order, cut into contiguous id ranges, one per thread, so
            // that each thread owns its part of the brick tables; the results are then
            // read in the touched order, as the one-thread loop gives them.
            let mut order = std::mem::take(&mut scratch.order);
            order.clear();
            order.extend_from_slice(&scratch.touched);
            order.sort_unstable();
            let mut results = vec![(0usize, false, [0i32; 3]); order.len()];
            let share = order.len().div_ceil(threads);
            let store = &mut self.store;
            let (mut bricks, mut hot, mut marks) = (
                &mut store.bricks[..],
                &mut store.hot[..],
                &mut store.marks[..],
            );
            let mut parts = Vec::with_capacity(threads);
            let mut base = 0usize;
            for (ids, res) in order.chunks(share).zip(results.chunks_mut(share)) {
                let cut = *ids.last().expect("chunks are not empty") as usize + 1 - base;
                let (b, rest) = std::mem::take(&mut bricks).split_at_mut(cut);
                bricks = rest;
                let (h, rest) = std::mem::take(&mut hot).split_at_mut(cut);
                hot = rest;
                let (m, rest) = std::mem::take(&mut marks).split_at_mut(cut);
                marks = rest;
                parts.push((ids, res, b, h, m, base));
                base += cut;
            }
            let run = |(ids, res, bricks, hot, marks, base): ApplyPart<'_>,
                       values: &mut Vec<f32>| {
                for (&b, r) in ids.iter().zip(res) {
                    let i = b as usize - base;
                    let brick = bricks[i].as_deref_mut().expect("touched bricks are live");
                    let (n, prune) = apply_brick(brick, &mut hot[i], &mut marks[i], &model, values);
                    *r = (n, prune, brick.coord);
                }
            };
            let mut parts = parts.into_iter();
            let first = parts.next();
            std::thread::scope(|sc| {
                for part in parts {
                    sc.spawn(move || run(part, &mut Vec::new()));
                }
                if let Some(part) = first {
                    run(part, &mut values);
                }
            });
            for &b in &scratch.touched {
                let Ok(j) = order.binary_search(&b) else {
                    continue;
                };
                let (n, prune, coord) = results[j];
                stats.voxels_updated += n;
                if n > 0 {
                    logged.push(super::tree::pack(coord));
                }
                if prune {
                    changed.push(b);
                }
            }
            scratch.order = order;
        }
        scratch.values = values;
        scratch.touched.clear();
        // A batch that changed no value leaves the map in the state its stamp names.
        if !logged.is_empty() {
            self.changes.record(logged);
        }
        self.store.finish_update(&changed);
        changed.clear();
        scratch.changed = changed;
    }

    /// Where the walk stands at key `k`: in a brick (created if needed) or, with early
    /// termination, inside a saturated-free pruned leaf.
    #[inline]
    fn region_at(&mut self, k: Key, early: bool) -> Region {
        match self.store.find(k) {
            Found::Brick(b) => Region::Dense {
                brick: b,
                coord: brick_coord(k),
            },
            Found::Leaf { value, depth } if early && value <= self.model.clamp_min => {
                Region::Saturated(self.cube_of(k, depth))
            }
            _ => {
                let b = self.store.materialize_absent(k, &self.model);
                Region::Dense {
                    brick: b,
                    coord: brick_coord(k),
                }
            }
        }
    }

    /// The key cube of the node at depth `t` holding `k`.
    fn cube_of(&self, k: Key, t: u32) -> Cube {
        let h = half_span(self.store.depth);
        let shift = self.store.depth - t;
        let mut lo = [0; 3];
        let mut hi = [0; 3];
        for i in 0..3 {
            let base = ((i64::from(k[i]) + h) >> shift << shift) - h;
            lo[i] = base as i32;
            hi[i] = (base + (1i64 << shift) - 1) as i32;
        }
        Cube { lo, hi }
    }

    fn walk_free<const EARLY: bool>(
        &mut self,
        scratch: &mut Scratch,
        o: [f32; 3],
        e: [f32; 3],
        ko: Key,
        ke: Key,
    ) {
        let mut walk = Walk::new(self.grid.resolution_m(), o, e, ko, ke);
        let mut region = self.region_at(ko, EARLY);
        loop {
            match region {
                Region::Dense { brick, coord } => {
                    let hot = &mut self.store.hot[brick as usize];
                    // Without saturated voxels in the brick the check can be left out; and
                    // the ray can only end near its end voxel (see `walk_in_brick`).
                    let sat = EARLY && hot.words.iter().any(|w| w[0] != 0);
                    let eb = brick_coord(walk.end);
                    let near = (0..3).all(|i| (eb[i] - coord[i]).abs() <= 1);
                    let (exit, marked) = match (sat, near) {
                        (true, true) => walk_in_brick::<true, true>(&mut walk, hot, coord),
                        (true, false) => walk_in_brick::<true, false>(&mut walk, hot, coord),
                        (false, true) => walk_in_brick::<false, true>(&mut walk, hot, coord),
                        (false, false) => walk_in_brick::<false, false>(&mut walk, hot, coord),
                    };
                    let marks = &mut self.store.marks[brick as usize];
                    if marked && !marks.touched {
                        marks.touched = true;
                        scratch.touched.push(brick);
                    }
                    let Some(face) = exit else {
                        return;
                    };
                    // Next brick: through the face link when known, else look it up.
                    let n = self.store.nbr[brick as usize][face];
                    let next = brick_coord(walk.k);
                    if n != NO_BRICK {
                        region = Region::Dense {
                            brick: n,
                            coord: next,
                        };
                        continue;
                    }
                    region = self.region_at(walk.k, EARLY);
                    if let Region::Dense { brick: n, .. } = region {
                        self.store.link(brick, face, n);
                    }
                    continue;
                }
                Region::Saturated(cube) => {
                    if !cube.contains(ke) {
                        scratch.jumps += 1;
                        if !walk.jump(&cube) {
                            return;
                        }
                    } else {
                        // The ray ends in here: step through, marking nothing.
                        loop {
                            if !walk.advance() {
                                return;
                            }
                            if !cube.contains(walk.k) {
                                break;
                            }
                        }
                    }
                }
            }
            region = self.region_at(walk.k, EARLY);
        }
    }

    /// Marks the end voxel of a ray. A hit is marked even where it cannot change the voxel
    /// (at clamp max): it must still cancel the same voxel's miss from other rays.
    fn mark_hit(&mut self, scratch: &mut Scratch, k: Key) {
        let brick = match self.store.find(k) {
            Found::Brick(b) => b,
            _ => {
                // Even a leaf at clamp max is expanded: a later ray's miss may land
                // in this voxel and must be cancelled by the hit mark.
                self.store.materialize_absent(k, &self.model)
            }
        };
        let i = local_index(k);
        let marks = &mut self.store.marks[brick as usize];
        if !marks.touched {
            marks.touched = true;
            scratch.touched.push(brick);
        }
        marks.occ[i >> 6] |= 1 << (i & 63);
    }
}

/// Touched bricks a thread of the apply step is started for, at least (with
/// [`OccupancyMap::set_threads`]): about a millisecond of applying.
const MIN_APPLY_SHARE: usize = 4096;

/// One thread's part of the apply step: its touched brick ids (sorted), their results,
/// and the brick tables from id `base` on that hold them.
type ApplyPart<'a> = (
    &'a [u32],
    &'a mut [(usize, bool, Key)],
    &'a mut [Option<Box<super::tree::Brick>>],
    &'a mut [Hot],
    &'a mut [super::tree::Marks],
    usize,
);

/// Applies one touched brick's marks (hits winning over misses) and clears them. Returns
/// the voxels updated and whether the brick must go to `finish_update` (a value changed,
/// or it is uniform and must be pruned again).
fn apply_brick(
    brick: &mut super::tree::Brick,
    hot: &mut Hot,
    marks: &mut super::tree::Marks,
    model: &super::SensorModel,
    values: &mut Vec<f32>,
) -> (usize, bool) {
    let occ = marks.occ;
    let free: [u64; 8] = std::array::from_fn(|z| hot.words[z][1] & !occ[z]);
    for w in hot.words.iter_mut() {
        w[1] = 0;
    }
    *marks = Default::default();
    let up = BrickUpdate {
        free: &free,
        occ: &occ,
    };
    // Saturated voxels only (a re-scan of mapped space): nothing to rewrite.
    let n = if brick.unchanged_by(up, model, hot) {
        0
    } else {
        brick.apply(up, model, hot, values)
    };
    // A brick expanded from a pruned leaf and left unchanged is still uniform: it (and the
    // nodes expanded above it) must be pruned again.
    let s = brick.summary;
    (n, n > 0 || (s.full && s.min == s.max))
}

/// A scan's world-frame points, origin and max range, as pass 1 takes them.
pub(crate) type WorldScan<'a> = (&'a [[f32; 3]], [f32; 3], Option<f64>);

/// Pass 1 of a scan ([scan insertion](crate::map#scan-insertion) step 1): checks the origin and the
/// range, computes each usable ray's end point (cut at `max_range_m`), its key and whether it is a
/// hit, counts the points skipped, and returns the origin's key with the key bounds the tree must
/// hold.
pub(crate) fn scan_ends(
    grid: &Grid,
    scan: WorldScan<'_>,
    ends: &mut Vec<([f32; 3], Key, bool)>,
    stats: &mut InsertStats,
) -> Result<(Key, Key, Key), MapError> {
    let (points_world, origin_world, max_range_m) = scan;
    for (axis, &c) in origin_world.iter().enumerate() {
        if !c.is_finite() {
            return Err(MapError::NonFinite {
                field: ["origin.x", "origin.y", "origin.z"][axis],
                value: f64::from(c),
            });
        }
    }
    if let Some(r) = max_range_m {
        if r.is_nan() || r <= 0.0 {
            return Err(MapError::InvalidMaxRange(r));
        }
    }
    let limit_m = grid.resolution_m() * half_span(MAX_DEPTH) as f64;
    let ko = grid.key(origin_world).ok_or(MapError::OutOfBounds {
        field: "origin",
        limit_m,
    })?;
    ends.clear();

    let mut lo = ko;
    let mut hi = ko;
    for p in points_world {
        if !p.iter().all(|c| c.is_finite()) {
            stats.points_nonfinite += 1;
            continue;
        }
        let d = [
            p[0] - origin_world[0],
            p[1] - origin_world[1],
            p[2] - origin_world[2],
        ];
        let dist = f64::from(d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
        let (end, hit) = match max_range_m {
            Some(r) if dist > r => {
                // OctoMap: (p - o).normalized() divides by (float) norm, then
                // o + dir * (float) max_range, all in f32.
                let len = dist as f32;
                let rf = r as f32;
                let e = [
                    origin_world[0] + d[0] / len * rf,
                    origin_world[1] + d[1] / len * rf,
                    origin_world[2] + d[2] / len * rf,
                ];
                (e, false)
            }
            _ => (*p, true),
        };
        let Some(ke) = grid.key(end) else {
            stats.points_out_of_bounds += 1;
            continue;
        };
        if !hit {
            stats.rays_truncated += 1;
        }
        for i in 0..3 {
            lo[i] = lo[i].min(ke[i]);
            hi[i] = hi[i].max(ke[i]);
        }
        ends.push((end, ke, hit));
    }
    stats.points_used = ends.len();
    Ok((ko, lo, hi))
}

/// A brick's per-z-slice words as [`walk_in_brick`] uses them: the saturated-free mask it
/// skips (read only with `SKIP_SATURATED`) and the free marks it sets.
pub(crate) trait Slices {
    fn saturated(&self, z: usize) -> u64;
    fn mark(&mut self, z: usize, bits: u64);
}

impl Slices for Hot {
    #[inline(always)]
    fn saturated(&self, z: usize) -> u64 {
        self.words[z][0]
    }
    #[inline(always)]
    fn mark(&mut self, z: usize, bits: u64) {
        self.words[z][1] |= bits;
    }
}

/// Walks the ray inside one brick until it ends or leaves the brick, marking the voxels it passes
/// (with `SKIP_SATURATED`, not those at clamp min), with the DDA state in scalars ([the exact
/// walk](crate::map#the-exact-walk), ties to z then y). Returns the face it leaves by (`None`: the
/// ray ended) and whether it marked anything. `walk.k` must lie in the brick at `coord`.
///
/// `NEAR`: whether the brick is the end voxel's brick or one of its 26 neighbours. Elsewhere the
/// two ways a ray ends cannot happen and are not tested: the end key is not in the brick, and
/// `min(tMax) > len` means the voxel just entered holds the point at distance `len`, the end point
/// up to f32 rounding (micrometres), so it lies in or next to the end voxel.
#[inline(always)]
pub(crate) fn walk_in_brick<const SKIP_SATURATED: bool, const NEAR: bool>(
    walk: &mut Walk,
    hot: &mut impl Slices,
    coord: Key,
) -> (Option<usize>, bool) {
    // Walk inside this brick until the ray ends or leaves it, with the DDA
    // state in scalars (the exact walk of the map docs, ties to z then y).
    let [mut kx, mut ky, mut kz] = walk.k;
    let [mut tx, mut ty, mut tz] = walk.t_max;
    let [dx, dy, dz] = walk.t_delta;
    let [sx, sy, sz] = walk.step;
    let [ex, ey, ez] = walk.end;
    let len = walk.len;
    let mut lx = kx - (coord[0] << 3);
    let mut ly = ky - (coord[1] << 3);
    let mut lz = kz - (coord[2] << 3);
    let mut marked = false;
    // The marks of the current z-slice build up in a register and are stored when the ray
    // changes slice or leaves: no read-modify-write of memory per voxel.
    let mut acc = 0u64;
    let mut sat = if SKIP_SATURATED {
        hot.saturated(lz as usize)
    } else {
        0
    };
    macro_rules! flush {
        () => {{
            if acc != 0 {
                hot.mark(lz as usize, acc);
                marked = true;
                acc = 0;
            }
        }};
    }
    macro_rules! step {
        ($k:ident, $t:ident, $d:ident, $s:ident, $l:ident, $face:expr) => {{
            $k += $s;
            $t += $d;
            $l += $s;
            if NEAR && ((kx == ex && ky == ey && kz == ez) || (tx > len && ty > len && tz > len)) {
                break None;
            }
            if $l as u32 >= 8 {
                break Some($face + usize::from($s > 0));
            }
        }};
    }
    let exit = loop {
        let bit = 1u64 << (lx | ly << 3);
        acc |= if SKIP_SATURATED { bit & !sat } else { bit };
        if tx < ty {
            if tx < tz {
                step!(kx, tx, dx, sx, lx, 0)
            } else {
                flush!();
                step!(kz, tz, dz, sz, lz, 4);
                if SKIP_SATURATED {
                    sat = hot.saturated(lz as usize);
                }
            }
        } else if ty < tz {
            step!(ky, ty, dy, sy, ly, 2)
        } else {
            flush!();
            step!(kz, tz, dz, sz, lz, 4);
            if SKIP_SATURATED {
                sat = hot.saturated(lz as usize);
            }
        }
    };
    // Left by x or y, or ended: the slice's marks are still in the register (after a z
    // step they were stored already).
    if acc != 0 {
        hot.mark(lz as usize, acc);
        marked = true;
    }
    walk.k = [kx, ky, kz];
    walk.t_max = [tx, ty, tz];
    (exit, marked)
}

const _: () = assert!(BRICK_VOXELS == 512);
