//! A scan's update computed apart from the map, for applying under a short write lock.
//!
//! [`ScanWalker::compute`] walks the rays of a scan against nothing but the key grid and records,
//! brick by brick, the voxels [scan insertion](crate::map#scan-insertion) marks free and occupied.
//! It does not look at the map, so it needs no lock, and it stays valid whatever happens to the map
//! before it is applied: [`OccupancyMap::apply_update`] then gives exactly the map that
//! [`OccupancyMap::insert_scan`] of the same scan would give at that point. (The price: without the
//! map there is no early termination, so every voxel of every ray is marked; applying leaves
//! saturated voxels unchanged.) Three walks give the same marks: one ray at a time, or four or
//! eight at a time in AVX2 or AVX-512 lanes (`lanes.rs`) where the CPU has them; see [`RayWalk`].
//! Each update says which walk made it ([`ScanUpdate::walk`]), so that tests can prove the lanes
//! ran.
//!
//! Re-observed space costs the apply step a visit to every brick the scan crosses, only to
//! find that nothing changes. [`ScanUpdate::set_aside_unchanged`] finds those bricks
//! beforehand, under a read lock in the service, and the apply step then only looks up in
//! the map's change log which bricks changed since that check: those few are applied
//! after all, so the result stays exact.
//!
//! # One scan on several threads
//!
//! Since the walk reads nothing but the key grid, a scan's rays can be walked on several
//! threads at once ([`ScanWalker::set_threads`]). Pass 1 (`scan_ends`: end points, keys,
//! counts and key bounds) runs once on the calling thread; its rays are then cut into
//! contiguous shares, one per thread, the calling thread walking the first and scoped
//! threads the others, each into brick tables of its own with the same walk. The shares
//! are then merged into the first one's tables by OR, brick by brick.
//!
//! The merge is exact because an update is nothing but two sets per brick, the voxels some
//! ray marks free and the voxels some ray ends in, and which ray marks a voxel does not
//! matter: the one-thread walk ORs each ray's marks into the same bits, so the union of the
//! shares' sets is the one-thread update's, bit for bit. "Hit wins" is not decided while
//! walking but when the update is applied (free marks are `free & !occupied` there), so a
//! hit in one share cancels a miss of the same voxel in another. The set of bricks with an
//! entry is the union too (a brick gets one when some ray marks it), so applying the merged
//! update materializes the bricks the one-thread update would, and the set-aside check sees
//! each brick's complete marks. (Applying the shares one after the other instead would not
//! be exact: each apply would let only its own hits win, and a brick set aside in one share
//! might still hold the hit that must cancel another share's miss.) Key bounds and counts
//! come from pass 1, which is not split. So the merged update is `==` the one-thread update
//! and makes the same map; the engine tests check both for 1 to 8 threads.
//!
//! A thread is started only for a share of at least [`MIN_SHARE_RAYS`] rays, so a small
//! scan is walked on the calling thread alone and never pays for a thread start.
//! [`ScanWalker::compute_shared`] takes a pause hook every walking thread calls after each
//! [`PAUSE_RAYS`] rays of its share, so that all of them give their cores to waiting
//! queries; [`ScanWalker::compute`]'s hook, which need not be `Sync`, is called by the
//! calling thread alone.

use rustc_hash::FxHashMap;

#[cfg(target_arch = "x86_64")]
use super::lanes;
use super::{scan_ends, walk_in_brick, InsertStats, Slices, Walk};
use crate::map::key::{in_tree, Grid, Key};
use crate::map::tree::{brick_coord, local_index, pack, BrickUpdate, Found, NO_BRICK};
use crate::map::{MapError, OccupancyMap, Scan};

/// The voxels one scan marks, grouped by brick (see the module docs). Made by
/// [`ScanWalker::compute`].
#[derive(Debug, Clone)]
pub struct ScanUpdate {
    resolution_m: f64,
    /// Key bounds of everything marked, so that the tree can grow first.
    lo: Key,
    hi: Key,
    /// The bricks marked, in the order the walk first marked them.
    bricks: Bricks,
    /// What [`Self::set_aside_unchanged`] found.
    aside: Option<Aside>,
    /// `stats.walk` is the walk that ran.
    stats: InsertStats,
}

/// The bricks found unchanged by [`ScanUpdate::set_aside_unchanged`].
#[derive(Debug, Clone)]
struct Aside {
    /// The map state they were checked against (the first chunk's).
    stamp: u64,
    /// Per entry: set aside (the others are applied in any case).
    set: Vec<bool>,
}

/// How [`ScanWalker`] walks a scan's rays. Every walk gives the same update, bit for bit.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum RayWalk {
    /// One ray at a time; every CPU.
    Scalar,
    /// Four rays at a time in AVX2 lanes, on x86-64 CPUs with AVX2, for scans whose keys
    /// lie within 1,048,560 voxels of the origin's brick on each axis (104 km at 0.1 m).
    Lanes4,
    /// Eight rays at a time in AVX-512 lanes, on x86-64 CPUs with AVX-512 F and VL, for
    /// scans whose bricks lie within 524,286 bricks of the origin's on each axis (419 km
    /// at 0.1 m).
    Lanes8,
}

impl RayWalk {
    /// Every walk, scalar first.
    pub const ALL: [RayWalk; 3] = [RayWalk::Scalar, RayWalk::Lanes4, RayWalk::Lanes8];

    /// The fastest walk here: the widest lanes the CPU has, else the scalar walk.
    pub fn best() -> RayWalk {
        [RayWalk::Lanes8, RayWalk::Lanes4]
            .into_iter()
            .find(|w| w.available())
            .unwrap_or(RayWalk::Scalar)
    }

    /// Whether this CPU runs this walk.
    pub fn available(self) -> bool {
        #[cfg(target_arch = "x86_64")]
        return match self {
            RayWalk::Scalar => true,
            RayWalk::Lanes4 => lanes::available4(),
            RayWalk::Lanes8 => lanes::available8(),
        };
        #[cfg(not(target_arch = "x86_64"))]
        return self == RayWalk::Scalar;
    }

    /// The walk's name, as the CLI spells it: `scalar`, `lanes4` or `lanes8`.
    pub fn name(self) -> &'static str {
        match self {
            RayWalk::Scalar => "scalar",
            RayWalk::Lanes4 => "lanes4",
            RayWalk::Lanes8 => "lanes8",
        }
    }
}

impl std::fmt::Display for RayWalk {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// Rays walked between two calls of the pause hook of [`ScanWalker::compute`]: about a
/// millisecond on one core (a VLP-16 rotation is 22,591 rays).
pub const PAUSE_RAYS: usize = 1024;

/// The fewest rays a [`ScanWalker`] starts a thread for (by default): about 4 ms of walking
/// on one core, against tens of microseconds to start a scoped thread and merge its tables.
/// A scan of a few hundred points is walked on the calling thread alone.
pub const MIN_SHARE_RAYS: usize = 4096;

/// Bricks checked per loan of the map in [`ScanUpdate::set_aside_unchanged`]: about half
/// a millisecond of read-lock hold.
const CHECK_CHUNK: usize = 4096;

/// Computes scans' [`ScanUpdate`]s with one [`RayWalk`], keeping its tables from one scan
/// to the next: a scan's tables are megabytes (3 MB of bricks for a VLP-16 rotation), and
/// allocating them for every frame made the allocator's resident memory creep up on a
/// server's many threads. Hand each update back with [`Self::recycle`] once applied.
///
/// ```
/// use canopy_engine::map::{OccupancyMap, RayWalk, Scan, ScanWalker};
/// let mut map = OccupancyMap::new(0.1).unwrap();
/// let mut walker = ScanWalker::new(RayWalk::Scalar).unwrap();
/// let scan = Scan::world(vec![[2.0, 0.05, 0.05]], [0.0, 0.05, 0.05]);
/// let update = walker.compute(map.grid(), &scan, &mut || {}).unwrap();
/// assert_eq!(update.walk(), RayWalk::Scalar);
/// map.apply_update(&update).unwrap();
/// walker.recycle(update);
/// ```
#[derive(Debug)]
pub struct ScanWalker {
    walk: RayWalk,
    /// Threads a scan's rays may be split across (at least 1).
    threads: usize,
    /// The fewest rays worth a thread of their own.
    min_share: usize,
    work: Work,
    /// The tables of the helper threads' shares, kept from scan to scan.
    helpers: Vec<Helper>,
    /// Emptied brick tables of recycled updates, at most [`SPARE_SETS`].
    spare: Vec<Bricks>,
}

/// Brick tables a [`ScanWalker`] keeps, and the largest it keeps (entries).
const SPARE_SETS: usize = 2;
const SPARE_MAX_ENTRIES: usize = 1 << 17;

impl Clone for ScanWalker {
    /// A walker with the same walk and fresh tables.
    fn clone(&self) -> Self {
        ScanWalker {
            walk: self.walk,
            threads: self.threads,
            min_share: self.min_share,
            work: Work::default(),
            helpers: Vec::new(),
            spare: Vec::new(),
        }
    }
}

impl ScanWalker {
    /// A walker with `walk`. Errors: a walk this CPU lacks ([`MapError::WalkUnavailable`]).
    pub fn new(walk: RayWalk) -> Result<ScanWalker, MapError> {
        if !walk.available() {
            return Err(MapError::WalkUnavailable(walk));
        }
        Ok(ScanWalker {
            walk,
            threads: 1,
            min_share: MIN_SHARE_RAYS,
            work: Work::default(),
            helpers: Vec::new(),
            spare: Vec::new(),
        })
    }

    /// A walker with [`RayWalk::best`].
    pub fn best() -> ScanWalker {
        ScanWalker {
            walk: RayWalk::best(),
            threads: 1,
            min_share: MIN_SHARE_RAYS,
            work: Work::default(),
            helpers: Vec::new(),
            spare: Vec::new(),
        }
    }

    /// The walk it was made with (a scan too wide for the lanes is walked by the scalar
    /// walk; [`ScanUpdate::walk`] says which ran).
    pub fn walk(&self) -> RayWalk {
        self.walk
    }

    /// The walker with up to `threads` threads per scan (0 counts as 1; see
    /// [`Self::set_threads`]).
    pub fn with_threads(mut self, threads: usize) -> ScanWalker {
        self.set_threads(threads);
        self
    }

    /// Lets each scan's rays be split across up to `threads` threads (0 counts as 1): the
    /// calling thread walks the first share, scoped threads the others, each into tables of
    /// its own, which are then merged (see the module docs). A scan gets no more threads
    /// than it has shares of [`MIN_SHARE_RAYS`] rays, so a small scan is walked on the
    /// calling thread alone. The update is the same whatever the thread count.
    pub fn set_threads(&mut self, threads: usize) {
        self.threads = threads.max(1);
    }

    /// The most threads a scan is split across.
    pub fn threads(&self) -> usize {
        self.threads
    }

    /// Sets the fewest rays a thread is started for (default [`MIN_SHARE_RAYS`]; 0 counts
    /// as 1). Tests set 1, to split scans of a handful of rays.
    pub fn set_min_share(&mut self, rays: usize) {
        self.min_share = rays.max(1);
    }

    /// Threads a scan of `rays` usable rays is walked on.
    pub fn threads_for(&self, rays: usize) -> usize {
        shares(self.threads, self.min_share, rays)
    }

    /// Computes the update of `scan` for a map on `grid` (the same errors as
    /// [`OccupancyMap::insert_scan`], but none for the walk), calling `pause` after every
    /// [`PAUSE_RAYS`] rays the calling thread walks: a point where the caller may give the
    /// core away. With [`Self::set_threads`] above 1 the helper threads do not pause; use
    /// [`Self::compute_shared`] for a hook every thread calls.
    pub fn compute(
        &mut self,
        grid: &Grid,
        scan: &Scan,
        pause: &mut dyn FnMut(),
    ) -> Result<ScanUpdate, MapError> {
        self.compute_in(grid, scan, pause, &|| {})
    }

    /// [`Self::compute`] with a pause hook that every thread walking a share calls, after
    /// every [`PAUSE_RAYS`] rays of its share (the service yields to waiting queries there).
    pub fn compute_shared(
        &mut self,
        grid: &Grid,
        scan: &Scan,
        pause: &(dyn Fn() + Sync),
    ) -> Result<ScanUpdate, MapError> {
        self.compute_in(grid, scan, &mut || pause(), pause)
    }

    fn compute_in(
        &mut self,
        grid: &Grid,
        scan: &Scan,
        pause: &mut dyn FnMut(),
        helper_pause: &(dyn Fn() + Sync),
    ) -> Result<ScanUpdate, MapError> {
        let mut stats = InsertStats::default();
        let mut bricks = self.spare.pop().unwrap_or_default();
        let origin_world = scan.origin_world();
        let work = &mut self.work;
        let mut world = std::mem::take(&mut work.world);
        let ends = scan_ends(
            grid,
            (
                scan.points_world(&mut world),
                origin_world,
                scan.max_range_m,
            ),
            &mut work.ends,
            &mut stats,
        );
        work.world = world;
        let (ko, lo, hi) = ends?;
        let from = (grid.resolution_m(), origin_world, ko);
        let lanes = lanes_for(self.walk, ko, lo, hi);
        let walk = lanes.map_or(RayWalk::Scalar, |(walk, _)| walk);
        // One share's walk into its own tables (sized up front: a LiDAR scan touches about
        // one brick per point, 21,637 for the 22,591 returns of the VLP-16 rotation, and
        // regrowing copies every entry).
        let run = |ends: &[End], part: &mut Part, bricks: &mut Bricks, pause: &mut dyn FnMut()| {
            let guess = ends.len().clamp(64, 1 << 20);
            bricks.reserve(guess);
            part.links.reserve(guess);
            match lanes {
                Some((_, lanes)) => walk_in_lanes(ends, part, from, bricks, lanes, pause),
                None => walk_one_by_one(ends, part, from, bricks, pause),
            }
            part.clear();
        };
        let n = work.ends.len();
        let threads = shares(self.threads, self.min_share, n);
        if threads == 1 {
            run(&work.ends, &mut work.main, &mut bricks, pause);
        } else {
            // Contiguous shares: a LiDAR scan's rays come in azimuth order, so each share
            // is a sector and the shares have few bricks in common to merge.
            let share = n.div_ceil(threads);
            self.helpers.resize_with(threads - 1, Helper::default);
            let (mine, rest) = work.ends.split_at(share);
            let (run, main) = (&run, &mut work.main);
            std::thread::scope(|sc| {
                for (ends, h) in rest.chunks(share).zip(self.helpers.iter_mut()) {
                    sc.spawn(move || run(ends, &mut h.part, &mut h.bricks, &mut || helper_pause()));
                }
                run(mine, main, &mut bricks, pause);
            });
            for h in &mut self.helpers {
                merge(&mut bricks, &h.bricks);
                if h.bricks.coords.capacity() > SPARE_MAX_ENTRIES {
                    h.bricks = Bricks::default();
                } else {
                    h.bricks.clear();
                }
            }
        }
        stats.walk = Some(walk);
        work.ends.clear();
        Ok(ScanUpdate {
            resolution_m: grid.resolution_m(),
            lo,
            hi,
            bricks,
            aside: None,
            stats,
        })
    }

    /// Keeps `update`'s tables for a later [`Self::compute`] (unless this walker keeps
    /// enough already or they are too large to keep).
    pub fn recycle(&mut self, update: ScanUpdate) {
        let mut bricks = update.bricks;
        if self.spare.len() < SPARE_SETS && bricks.coords.capacity() <= SPARE_MAX_ENTRIES {
            bricks.clear();
            self.spare.push(bricks);
        }
    }
}

impl ScanUpdate {
    /// The walk that marked the rays.
    pub fn walk(&self) -> RayWalk {
        self.stats.walk.unwrap_or(RayWalk::Scalar)
    }

    /// Bricks the update touches.
    pub fn bricks(&self) -> usize {
        self.bricks.coords.len()
    }

    /// Bricks [`Self::set_aside_unchanged`] set aside.
    pub fn set_aside(&self) -> usize {
        self.aside
            .as_ref()
            .map_or(0, |a| a.set.iter().filter(|&&s| s).count())
    }

    /// Finds the bricks this update would not change in the map as it is now (every miss
    /// on a voxel at clamp min, every hit on a voxel at clamp max: space seen before), so
    /// that [`OccupancyMap::apply_update`] skips them unless the map's change log says
    /// they changed since. The result of applying stays exactly that of `insert_scan`,
    /// whatever happens to the map in between (a reset or import included).
    ///
    /// `with_map` lends the map for one step of the check (in the service, one read-lock
    /// hold); it is called once per 4,096 bricks. The check stops after the
    /// first step when less than half of its bricks were unchanged: new space, where it
    /// would only cost time.
    pub fn set_aside_unchanged(&mut self, mut with_map: impl FnMut(&mut dyn FnMut(&OccupancyMap))) {
        let n = self.bricks.coords.len();
        let mut set = vec![false; n];
        let mut stamp = None;
        let mut start = 0;
        while start < n {
            let end = (start + CHECK_CHUNK).min(n);
            let mut lent = false;
            let (bricks, res) = (&self.bricks, self.resolution_m);
            with_map(&mut |map| {
                if map.resolution_m() != res {
                    return;
                }
                lent = true;
                stamp.get_or_insert(map.changes.stamp());
                map.unchanged_by_bricks(bricks, start, &mut set[start..end]);
            });
            if !lent {
                return;
            }
            if start == 0 && 2 * set[..end].iter().filter(|&&s| s).count() < end {
                return;
            }
            start = end;
        }
        let Some(stamp) = stamp else {
            return;
        };
        self.aside = Some(Aside { stamp, set });
    }
}

/// Two updates are equal when they mark the same voxels of the same scan bounds with the
/// same statistics, whatever walk made them and whatever order their bricks were reached in.
impl PartialEq for ScanUpdate {
    fn eq(&self, other: &ScanUpdate) -> bool {
        let marked = |u: &ScanUpdate| -> FxHashMap<Key, ([u64; 8], [u64; 8])> {
            let b = &u.bricks;
            (0..b.coords.len())
                .filter(|&i| b.free[i].0 != [0; 8] || b.occupied[i].0 != [0; 8])
                .map(|i| (b.coords[i], (b.free[i].0, b.occupied[i].0)))
                .collect()
        };
        self.resolution_m == other.resolution_m
            && (self.lo, self.hi) == (other.lo, other.hi)
            && InsertStats {
                walk: None,
                ..self.stats
            } == InsertStats {
                walk: None,
                ..other.stats
            }
            && marked(self) == marked(other)
    }
}

/// A usable ray: its end point, its key and whether it is a hit.
type End = ([f32; 3], Key, bool);

/// The tables only `compute` uses.
#[derive(Debug, Default)]
struct Work {
    ends: Vec<End>,
    /// A sensor-frame scan's points in the world frame.
    world: Vec<[f32; 3]>,
    /// The calling thread's walk tables.
    main: Part,
}

/// The tables of one thread's walk of its share of the rays.
#[derive(Debug, Default)]
struct Part {
    /// Per brick entry: the entries of its six face neighbours, where known.
    links: Vec<[u32; 6]>,
    #[cfg(target_arch = "x86_64")]
    lanes: LaneWork,
}

/// A helper thread's walk tables and the bricks it marked, kept from scan to scan.
#[derive(Debug, Default)]
struct Helper {
    part: Part,
    bricks: Bricks,
}

/// The tables only the lane walk uses.
#[cfg(target_arch = "x86_64")]
#[derive(Debug, Default)]
struct LaneWork {
    rays: Vec<Walk>,
    log: lanes::Log,
    /// Packed brick offset → the update's entry.
    cache: Vec<(u64, u32)>,
}

impl Part {
    fn clear(&mut self) {
        self.links.clear();
        #[cfg(target_arch = "x86_64")]
        self.lanes.rays.clear();
    }
}

/// A brick's 512 marks, one word per z-slice (bit `x + 8y`), on one cache line of its own:
/// the walk goes from brick to brick in no order memory likes, so entering a brick should
/// cost one line, not the several of a wider entry.
#[derive(Debug, Clone, Copy, Default)]
#[repr(align(64))]
struct Slab([u64; 8]);

impl Slices for Slab {
    #[inline(always)]
    fn saturated(&self, _: usize) -> u64 {
        0
    }
    #[inline(always)]
    fn mark(&mut self, z: usize, bits: u64) {
        self.0[z] |= bits;
    }
}

/// The update's bricks: coordinate, free marks and occupied marks, in parallel tables,
/// and the entry of each packed coordinate.
#[derive(Debug, Clone, Default)]
struct Bricks {
    coords: Vec<Key>,
    free: Vec<Slab>,
    occupied: Vec<Slab>,
    index: FxHashMap<u64, u32>,
}

impl Bricks {
    fn reserve(&mut self, n: usize) {
        self.index.reserve(n);
        self.coords.reserve(n);
        self.free.reserve(n);
        self.occupied.reserve(n);
    }

    fn clear(&mut self) {
        self.index.clear();
        self.coords.clear();
        self.free.clear();
        self.occupied.clear();
    }
}

/// The shares a scan of `rays` rays is split into: one per thread, each of at least
/// `min_share` rays, and at least one.
fn shares(threads: usize, min_share: usize, rays: usize) -> usize {
    threads.min(rays / min_share).max(1)
}

/// ORs the marks of `from` into `into`, entry by entry (a brick new to `into` is appended).
/// The marks of a voxel are bits, so the merged tables mark what one walk of both shares'
/// rays marks, in whatever order the shares ran.
fn merge(into: &mut Bricks, from: &Bricks) {
    into.reserve(from.coords.len());
    for (i, &coord) in from.coords.iter().enumerate() {
        let next = into.coords.len() as u32;
        let b = *into.index.entry(pack(coord)).or_insert(next);
        if b == next {
            into.coords.push(coord);
            into.free.push(from.free[i]);
            into.occupied.push(from.occupied[i]);
        } else {
            let b = b as usize;
            for z in 0..8 {
                into.free[b].0[z] |= from.free[i].0[z];
                into.occupied[b].0[z] |= from.occupied[i].0[z];
            }
        }
    }
}

/// The update's entry for a brick, created when new.
fn slot(bricks: &mut Bricks, links: &mut Vec<[u32; 6]>, coord: Key) -> usize {
    let next = bricks.coords.len() as u32;
    let b = *bricks.index.entry(pack(coord)).or_insert(next);
    if b == next {
        bricks.coords.push(coord);
        bricks.free.push(Slab::default());
        bricks.occupied.push(Slab::default());
        links.push([u32::MAX; 6]);
    }
    b as usize
}

/// Where a scan's rays start: the resolution, the origin and its key.
type RayStart = (f64, [f32; 3], Key);

/// The scalar walk: each ray brick by brick, with the marks of a brick's z-slice in a
/// register, and each hit marked as its ray ends.
fn walk_one_by_one(
    ends: &[End],
    part: &mut Part,
    from: RayStart,
    bricks: &mut Bricks,
    pause: &mut dyn FnMut(),
) {
    let (res, origin_world, ko) = from;
    let links = &mut part.links;
    let mut first = None;
    for (n, &(end, ke, hit)) in ends.iter().enumerate() {
        if n % PAUSE_RAYS == PAUSE_RAYS - 1 {
            pause();
        }
        // The brick the ray ended in, which usually holds its end voxel.
        let mut last = None;
        if ke != ko {
            let mut walk = Walk::new(res, origin_world, end, ko, ke);
            let eb = brick_coord(ke);
            // Every ray starts in the origin's brick.
            let mut b = *first.get_or_insert_with(|| slot(bricks, links, brick_coord(ko)));
            loop {
                let coord = brick_coord(walk.k);
                let near = (0..3).all(|i| (eb[i] - coord[i]).abs() <= 1);
                let hot = &mut bricks.free[b];
                let (exit, _) = if near {
                    walk_in_brick::<false, true>(&mut walk, hot, coord)
                } else {
                    walk_in_brick::<false, false>(&mut walk, hot, coord)
                };
                let Some(face) = exit else {
                    last = Some(b);
                    break;
                };
                // The next brick through the face link, else by its coordinate.
                let n = links[b][face];
                b = if n != u32::MAX {
                    n as usize
                } else {
                    let n = slot(bricks, links, brick_coord(walk.k));
                    links[b][face] = n as u32;
                    links[n][face ^ 1] = b as u32;
                    n
                };
            }
        }
        if hit {
            let eb = brick_coord(ke);
            let b = match last {
                Some(b) if bricks.coords[b] == eb => b,
                _ => slot(bricks, links, eb),
            };
            mark_hit(bricks, b, ke);
        }
    }
}

fn mark_hit(bricks: &mut Bricks, b: usize, ke: Key) {
    let i = local_index(ke);
    bricks.occupied[b].0[i >> 6] |= 1 << (i & 63);
}

/// A lane walk of `lanes.rs`.
#[cfg(target_arch = "x86_64")]
type LaneWalk = fn(&[Walk], Key, &mut lanes::Log, &mut dyn FnMut(&lanes::Log));
#[cfg(not(target_arch = "x86_64"))]
type LaneWalk = ();

/// The lane walk that runs `walk` for a scan with these keys (origin, bounds), if `walk`
/// has lanes and the scan fits them (the walker checked that the CPU has them).
#[cfg(target_arch = "x86_64")]
fn lanes_for(walk: RayWalk, ko: Key, lo: Key, hi: Key) -> Option<(RayWalk, LaneWalk)> {
    match walk {
        RayWalk::Lanes8 if lanes::fits8(ko, lo, hi) => Some((walk, lanes::walk8)),
        RayWalk::Lanes4 if lanes::fits4(ko, lo, hi) => Some((walk, lanes::walk4)),
        _ => None,
    }
}

#[cfg(not(target_arch = "x86_64"))]
fn lanes_for(_: RayWalk, _: Key, _: Key, _: Key) -> Option<(RayWalk, LaneWalk)> {
    None
}

/// Bits of the brick cache's index in [`walk_in_lanes`]: its 8,192 entries are more than
/// the bricks a chunk of [`PAUSE_RAYS`] rays of a LiDAR scan passes through.
const CACHE_BITS: u32 = 13;

/// The lane walk (see `lanes.rs`): [`PAUSE_RAYS`] rays at a time into the log, whose
/// slices are OR'd into the bricks through a small direct-mapped cache of packed brick →
/// entry; the hits last.
#[cfg(target_arch = "x86_64")]
fn walk_in_lanes(
    ends: &[End],
    part: &mut Part,
    from: RayStart,
    bricks: &mut Bricks,
    walk: LaneWalk,
    pause: &mut dyn FnMut(),
) {
    let (res, origin_world, ko) = from;
    let Part { links, lanes } = part;
    let LaneWork { rays, log, cache } = lanes;
    cache.clear();
    cache.resize(1 << CACHE_BITS, (u64::MAX, 0));
    let mut take = |log: &lanes::Log| {
        log.for_each(|packed, z, marks| {
            let h = packed.wrapping_mul(0x9E37_79B9_7F4A_7C15) >> (64 - CACHE_BITS);
            let e = &mut cache[h as usize];
            if e.0 != packed {
                let b = slot(bricks, links, log.brick(ko, packed));
                *e = (packed, b as u32);
            }
            bricks.free[e.1 as usize].0[z] |= marks;
        });
    };
    for (c, chunk) in ends.chunks(PAUSE_RAYS).enumerate() {
        if c > 0 {
            pause();
        }
        rays.clear();
        rays.extend(
            chunk
                .iter()
                .filter(|e| e.1 != ko)
                .map(|&(end, ke, _)| Walk::new(res, origin_world, end, ko, ke)),
        );
        walk(rays, ko, log, &mut take);
    }
    if ends.len().is_multiple_of(PAUSE_RAYS) && !ends.is_empty() {
        pause();
    }
    for &(_, ke, hit) in ends.iter() {
        if hit {
            let b = slot(bricks, links, brick_coord(ke));
            mark_hit(bricks, b, ke);
        }
    }
}

#[cfg(not(target_arch = "x86_64"))]
fn walk_in_lanes(
    ends: &[End],
    part: &mut Part,
    from: RayStart,
    bricks: &mut Bricks,
    _: LaneWalk,
    pause: &mut dyn FnMut(),
) {
    walk_one_by_one(ends, part, from, bricks, pause);
}

impl OccupancyMap {
    /// Applies an update computed by [`ScanWalker::compute`]: the map becomes what
    /// `insert_scan` of that scan would make of it now.
    ///
    /// Errors: an update computed for another resolution ([`MapError::GridMismatch`]).
    pub fn apply_update(&mut self, update: &ScanUpdate) -> Result<InsertStats, MapError> {
        if update.resolution_m != self.resolution_m() {
            return Err(MapError::GridMismatch {
                update_m: update.resolution_m,
                map_m: self.resolution_m(),
            });
        }
        let mut stats = update.stats;
        while !(in_tree(update.lo, self.store.depth) && in_tree(update.hi, self.store.depth)) {
            self.store.grow();
            stats.levels_grown += 1;
        }
        let mut scratch = std::mem::take(&mut self.scratch);
        let bricks = &update.bricks;
        // At most this many bricks are new (all of them, into an empty map).
        let live = self.store.live_bricks();
        self.store
            .reserve_bricks(bricks.coords.len().saturating_sub(live));
        // With bricks set aside: the others, and those of the set-aside ones changed since
        // the check. Without (or when the log cannot say what changed): all.
        let mut changed = Vec::new();
        let aside = update.aside.as_ref().and_then(|a| {
            let since = self.changes.since(a.stamp)?;
            changed.extend(
                since
                    .filter_map(|c| bricks.index.get(&c).copied())
                    .filter(|&i| a.set[i as usize]),
            );
            changed.sort_unstable();
            changed.dedup();
            Some(&a.set)
        });
        let mut merge = |i: usize| {
            let (coord, free, occ) = (&bricks.coords[i], &bricks.free[i], &bricks.occupied[i]);
            let k = coord.map(|c| c << 3);
            let b = self.store.materialize(k, &self.model);
            let m = &mut self.store.marks[b as usize];
            if !m.touched {
                m.touched = true;
                scratch.touched.push(b);
            }
            let h = &mut self.store.hot[b as usize];
            for (w, new) in h.words.iter_mut().zip(&free.0) {
                w[1] |= new;
            }
            let m = &mut self.store.marks[b as usize];
            for (w, new) in m.occ.iter_mut().zip(&occ.0) {
                *w |= new;
            }
        };
        match aside {
            Some(set) => (0..set.len())
                .filter(|&i| !set[i])
                .chain(changed.iter().map(|&i| i as usize))
                .for_each(&mut merge),
            None => (0..bricks.coords.len()).for_each(&mut merge),
        }
        self.apply_marks(&mut scratch, &mut stats);
        self.scratch = scratch;
        Ok(stats)
    }

    /// For the update's entries from `first` on: whether each would change nothing here.
    /// The map's bricks are all looked up first, so that the cache misses of those
    /// lookups overlap instead of queueing behind each check.
    fn unchanged_by_bricks(&self, bricks: &Bricks, first: usize, out: &mut [bool]) {
        let ids: Vec<u32> = (first..first + out.len())
            .map(|i| {
                let k = bricks.coords[i].map(|c| c << 3);
                match in_tree(k, self.store.depth).then(|| self.store.find(k)) {
                    Some(Found::Brick(b)) => b,
                    _ => NO_BRICK,
                }
            })
            .collect();
        for (j, (o, &b)) in out.iter_mut().zip(&ids).enumerate() {
            *o = b != NO_BRICK && self.unchanged_by_brick(bricks, first + j, b);
        }
    }

    /// Whether the update's entry `i` would change nothing in the map's brick `b`: every
    /// miss falls on a voxel at clamp min, every hit on one at clamp max. (A brick the map
    /// does not hold, a pruned leaf say, is left to the apply step.)
    fn unchanged_by_brick(&self, bricks: &Bricks, i: usize, b: u32) -> bool {
        let (free, occ) = (&bricks.free[i].0, &bricks.occupied[i].0);
        let free: [u64; 8] = std::array::from_fn(|z| free[z] & !occ[z]);
        let up = BrickUpdate { free: &free, occ };
        self.store
            .brick(b)
            .unchanged_by(up, &self.model, &self.store.hot[b as usize])
    }
}
