//! The canonical OctoMap tree ([the tree and pruning](crate::map#the-tree-and-pruning)),
//! walked in one pass.
//!
//! Above brick level the stored tree already is the canonical one: every inner node holds its
//! summary. Below it, a brick's canonical sub-tree (its 4³ and 2³ sub-cubes and its voxels)
//! is implicit in the brick's masks and values. The naive way to walk it
//! ([`Octree::node_children`] and [`Octree::node_summary`]) summarises each sub-cube from its
//! voxels again at every level it is looked at, and once more per child test: a voxel is read
//! about a dozen times over a full walk.
//!
//! Here a brick is derived once per walk, bottom-up ([`BrickCanon`]): its known voxels are
//! scattered into Morton order (so that the eight voxels of each 2³ cube, and the eight 2³
//! cubes of each 4³ cube, are neighbours), the 64 2³ summaries are folded from the voxels and
//! the eight 4³ ones from those. Every question the canonical tree asks (does a child exist,
//! is a node a leaf, what is its value, min, max, fullness) is then one array read.
//!
//! [`Octree::walk_canonical`] walks the whole canonical tree in OctoMap's depth-first child
//! order and hands each node to a [`CanonVisit`], which chooses whether to enter it. A
//! visitor that only needs totals (node counts, the `.bt` cutoff) can take a brick whole
//! from its derivation ([`CanonVisit::brick`]) instead of node by node. The statistics, the
//! `.ot` and `.bt` writers and the leaf walk all go through it; the naive versions stay in
//! `map::reference::naive` as the reference the tests compare against.
//!
//! # One survey, bricks on every thread
//!
//! The statistics, the `.ot` header's node count and the `.bt` cutoff all come from one
//! walk, [`Octree::survey`] (public as [`crate::map::OccupancyMap::survey`], which hands the
//! writers what they need first, so that writing a file after the statistics walks the
//! tree once more, not twice). A survey also notes, per brick, which of its 4³ cubes are
//! uniform: with that and the brick's bit masks, a brick's part of the `.bt` body at any
//! cutoff is shifts and masks ([`BrickCanon::write_bt_masks`]), and no value is read again.
//!
//! Every brick is derived on its own, from its own memory, so the bricks are shared out
//! ([`Octree::take_bricks`]): the walk above brick level runs on the calling thread and
//! puts each brick off ([`PutOff`]); the list is cut into runs of consecutive bricks, one
//! per thread (the map's [`crate::map::OccupancyMap::set_threads`]), each with a
//! [`BrickCanon`] of its own. Totals add up and the cutoff's depths are or-ed, in any
//! order. A file body must come out in pre-order, so the writers ([`Spliced`]) note where
//! the walk met each brick in its own output, write the bricks of each window apart, and
//! splice them back in at those places: the bytes are those of the one-thread walk. A run
//! shorter than [`MIN_SHARE_BRICKS`] is not worth a thread, so small maps stay on one.

use std::ops::ControlFlow;

#[cfg(test)]
use super::io::bt_leaf;
use super::io::ml_uniform;
use super::key::half_span;
use super::model::SensorModel;
use super::query::child_offset;
use super::tree::{Brick, Octree, Slot, Summary, BRICK_VOXELS};

/// Morton index inside a brick of each raster index `x | y << 3 | z << 6`: bits `3l`, `3l + 1`,
/// `3l + 2` hold bit `l` of x, y and z, so bits 0-2 are the child index inside a 2³ cube,
/// bits 3-5 that of the 2³ cube inside its 4³ cube and bits 6-8 that of the 4³ cube.
static MORTON: [u16; BRICK_VOXELS] = morton_table();

const fn morton_table() -> [u16; BRICK_VOXELS] {
    let mut t = [0u16; BRICK_VOXELS];
    let mut i = 0;
    while i < BRICK_VOXELS {
        let (x, y, z) = (i & 7, i >> 3 & 7, i >> 6);
        let mut m = 0;
        let mut l = 0;
        while l < 3 {
            m |=
                (x >> l & 1) << (3 * l) | (y >> l & 1) << (3 * l + 1) | (z >> l & 1) << (3 * l + 2);
            l += 1;
        }
        t[i] = m as u16;
        i += 1;
    }
    t
}

/// Whether a summary is that of a canonical leaf: all known, one value.
#[inline]
fn uniform(s: Summary) -> bool {
    s.full && s.min == s.max
}

/// Whether a summary covers any known voxel.
#[inline]
fn known(s: Summary) -> bool {
    s.min <= s.max
}

/// One brick's canonical sub-tree, derived bottom-up in one pass (see the module docs).
pub(crate) struct BrickCanon {
    /// Per 2³ cube (Morton index `>> 3`): its known voxels, bit `i` the child `i`.
    known2: [u8; 64],
    /// Per 2³ cube: its occupied voxels (the brick's `occ` mask), likewise.
    occ2: [u8; 64],
    /// Summaries of the 2³ cubes (Morton index `>> 3`).
    s2: [Summary; 64],
    /// Summaries of the 4³ cubes (Morton index `>> 6`).
    s4: [Summary; 8],
    /// The brick's own (as it stores it).
    pub(crate) s8: Summary,
    /// Log-odds in Morton order (stale where not known), filled only for walks that read
    /// values ([`Self::make_exact`]).
    vals: [f32; BRICK_VOXELS],
}

/// Morton index of a 2³ cube from its coordinates (0 to 3) inside the brick.
#[inline]
const fn morton2(cx: usize, cy: usize, cz: usize) -> usize {
    (cx & 1) | (cy & 1) << 1 | (cz & 1) << 2 | (cx >> 1) << 3 | (cy >> 1) << 4 | (cz >> 1) << 5
}

/// Bit `i` of `b` at bit `2 i`.
#[inline]
fn spread8(b: u8) -> u16 {
    let mut x = u16::from(b);
    x = (x | x << 4) & 0x0f0f;
    x = (x | x << 2) & 0x3333;
    (x | x << 1) & 0x5555
}

/// Morton index of each 2³ cube of a brick from its raster index `cx | cy << 2 | cz << 4`.
static MORTON2: [u8; 64] = morton2_table();

const fn morton2_table() -> [u8; 64] {
    let mut t = [0u8; 64];
    let mut r = 0;
    while r < 64 {
        let (cx, cy, cz) = (r & 3, r >> 2 & 3, r >> 4);
        t[r] = morton2(cx, cy, cz) as u8;
        r += 1;
    }
    t
}

/// Per 2x2 block of an 8x8 layer of voxels (`w`: bit `x | y << 3`), its four bits
/// gathered into a nibble (bits: `(x, y)`, `(x + 1, y)`, `(x, y + 1)`, `(x + 1, y + 1)`),
/// nibble `cx | cy << 2` of the result for the block at `(2 cx, 2 cy)`.
#[inline]
fn block_nibbles(w: u64) -> u64 {
    const EVEN_ROWS: u64 = 0x00ff_00ff_00ff_00ff;
    // Each 16-bit lane holds one pair of rows: bit pairs of the low row to nibble bits 0-1,
    // those of the high row to nibble bits 2-3.
    let spread = |b: u64| -> u64 {
        let t = (b | b << 4) & 0x0f0f_0f0f_0f0f_0f0f;
        (t | t << 2) & 0x3333_3333_3333_3333
    };
    spread(w & EVEN_ROWS) | spread(w >> 8 & EVEN_ROWS) << 2
}

/// The eight nibbles of `x`'s low half, each in the low half of a byte.
#[inline]
fn nibbles_to_bytes(x: u64) -> u64 {
    let t = x & 0xffff_ffff;
    let t = (t | t << 16) & 0x0000_ffff_0000_ffff;
    let t = (t | t << 8) & 0x00ff_00ff_00ff_00ff;
    (t | t << 4) & 0x0f0f_0f0f_0f0f_0f0f
}

/// Per 2³ cube of a pair of layers (`w0` below `w1`), raster index `cx | cy << 2`: its
/// eight bits as a byte, child `i` (x bit 0, y bit 1, z bit 2) in bit `i`.
#[inline]
fn cube_bytes(w0: u64, w1: u64) -> [u8; 16] {
    let (a, b) = (block_nibbles(w0), block_nibbles(w1));
    let lo = nibbles_to_bytes(a) | nibbles_to_bytes(b) << 4;
    let hi = nibbles_to_bytes(a >> 32) | nibbles_to_bytes(b >> 32) << 4;
    let mut out = [0u8; 16];
    out[..8].copy_from_slice(&lo.to_le_bytes());
    out[8..].copy_from_slice(&hi.to_le_bytes());
    out
}

impl BrickCanon {
    fn new() -> Box<BrickCanon> {
        Box::new(BrickCanon {
            known2: [0; 64],
            occ2: [0; 64],
            s2: [Summary::NONE; 64],
            s4: [Summary::NONE; 8],
            s8: Summary::NONE,
            vals: [0.0; BRICK_VOXELS],
        })
    }

    /// Derives `brick`'s sub-tree, replacing the previous one, for walks that count: the
    /// masks from the brick's bit masks by shifts, and exact summaries of the full 2³ cubes
    /// only (each one's eight values are four adjacent pairs, found by rank). A partly known
    /// cube gets min -inf and max +inf: known, not full, so never a leaf and never one side
    /// of a threshold, which is all that counting asks of it. [`Self::make_exact`] completes
    /// them for walks that read values.
    pub(crate) fn fill(&mut self, brick: &Brick) {
        let mut base = [0usize; 9];
        for z in 0..8 {
            base[z + 1] = base[z] + brick.known[z].count_ones() as usize;
        }
        let rank = |z: usize, bit: u32| -> usize {
            base[z] + (brick.known[z] & ((1u64 << bit) - 1)).count_ones() as usize
        };
        let pair = |r: usize| -> [f32; 2] {
            match brick.values.get(r..r + 2) {
                Some(&[a, b]) => [a, b],
                // A brick holds one value per known voxel; a short one reads as 0.
                _ => [0.0; 2],
            }
        };
        self.fill_masks(brick);
        for cz in 0..4 {
            let (z0, z1) = (2 * cz, 2 * cz + 1);
            for cy in 0..4 {
                for cx in 0..4 {
                    let p = (2 * cx + 16 * cy) as u32;
                    let k = morton2(cx, cy, cz);
                    self.s2[k] = match self.known2[k] {
                        0 => Summary::NONE,
                        0xff => {
                            let v = [
                                pair(rank(z0, p)),
                                pair(rank(z0, p + 8)),
                                pair(rank(z1, p)),
                                pair(rank(z1, p + 8)),
                            ];
                            let (mut min, mut max) = (v[0][0], v[0][0]);
                            for x in v.iter().flatten() {
                                min = min.min(*x);
                                max = max.max(*x);
                            }
                            Summary {
                                min,
                                max,
                                full: true,
                            }
                        }
                        _ => Summary {
                            min: f32::NEG_INFINITY,
                            max: f32::INFINITY,
                            full: false,
                        },
                    };
                }
            }
        }
        self.fold_s4();
    }

    /// Only the 2³ cubes' known and occupied masks, from the brick's bit masks: what the
    /// `.bt` body needs when its cutoff is above the 4³ cubes' depth
    /// ([`Self::write_bt_masks`]). No value is read.
    pub(crate) fn fill_masks(&mut self, brick: &Brick) {
        for cz in 0..4 {
            let (z0, z1) = (2 * cz, 2 * cz + 1);
            let known = cube_bytes(brick.known[z0], brick.known[z1]);
            let occ = cube_bytes(brick.occ[z0], brick.occ[z1]);
            for (r, (&k, &o)) in known.iter().zip(&occ).enumerate() {
                let m = usize::from(MORTON2[16 * cz + r]);
                self.known2[m] = k;
                self.occ2[m] = o & k;
            }
        }
        self.s8 = brick.summary;
    }

    /// Appends the brick's `.bt` body (the brick at depth `t` has children in the
    /// max-likelihood tree) to `out` and counts its child entries, from the masks alone
    /// ([`Self::fill_masks`]), for a cutoff of at most `t + 2` (every cutoff: it is at most
    /// the tree's depth - 1). Below `t + 2` all nodes are judged by
    /// the max-likelihood reduction, and for a cube with all voxels known that is whether
    /// its occupied mask is empty or full: a uniform cube (a leaf) gives the same two bits.
    /// With a cutoff of `t + 2` (`uniform4` given: which 4³ cubes are uniform, as
    /// [`Survey::uniform4`] holds them) the 4³ cubes are leaves only when uniform, and a
    /// uniform cube's voxels are all occupied or all free.
    pub(crate) fn write_bt_masks(&self, uniform4: Option<u8>, out: &mut Vec<u8>) -> u64 {
        let state = |known: &[u8], occ: &[u8]| -> u16 {
            if known.iter().all(|&k| k == 0) {
                0
            } else if known.iter().any(|&k| k != 0xff) {
                0b11
            } else if occ.iter().all(|&o| o == 0) {
                0b01
            } else if occ.iter().all(|&o| o == 0xff) {
                0b10
            } else {
                0b11
            }
        };
        let mut count = 0u64;
        let mut bits = 0u16;
        let states: [u16; 8] = std::array::from_fn(|c| {
            let r = 8 * c..8 * c + 8;
            let ml = state(&self.known2[r.clone()], &self.occ2[r]);
            match uniform4 {
                Some(u) if ml != 0 && u >> c & 1 == 0 => 0b11,
                _ => ml,
            }
        });
        for (c, &st) in states.iter().enumerate() {
            bits |= st << (2 * c);
            count += u64::from(st != 0);
        }
        out.extend_from_slice(&bits.to_le_bytes());
        for (c, &st) in states.iter().enumerate() {
            if st != 0b11 {
                continue;
            }
            let mut bits = 0u16;
            let mut inner = 0u8;
            for k in 0..8 {
                let i = 8 * c + k;
                let st = state(&self.known2[i..=i], &self.occ2[i..=i]);
                bits |= st << (2 * k);
                count += u64::from(st != 0);
                inner |= u8::from(st == 0b11) << k;
            }
            out.extend_from_slice(&bits.to_le_bytes());
            for k in 0..8 {
                if inner >> k & 1 == 0 {
                    continue;
                }
                let i = 8 * c + k;
                let (kb, ob) = (self.known2[i], self.occ2[i]);
                count += u64::from(kb.count_ones());
                out.extend_from_slice(&(spread8(kb & !ob) | spread8(ob) << 1).to_le_bytes());
            }
        }
        count
    }

    /// The 4³ summaries from the 2³ ones.
    fn fold_s4(&mut self) {
        for c in 0..8 {
            let mut s4 = Summary {
                full: true,
                ..Summary::NONE
            };
            for s in &self.s2[8 * c..8 * c + 8] {
                s4.min = s4.min.min(s.min);
                s4.max = s4.max.max(s.max);
                s4.full &= s.full;
            }
            self.s4[c] = s4;
        }
    }

    /// After [`Self::fill`], for walks that read values: lays the brick's values out in
    /// Morton order and makes every summary exact (the partly known 2³ cubes' too).
    pub(crate) fn make_exact(&mut self, brick: &Brick) {
        let mut j = 0usize;
        for (z, &word) in brick.known.iter().enumerate() {
            let mut bits = word;
            while bits != 0 {
                let b = bits.trailing_zeros() as usize;
                bits &= bits - 1;
                let m = usize::from(MORTON[z << 6 | b]);
                self.vals[m] = brick.values.get(j).copied().unwrap_or(0.0);
                j += 1;
            }
        }
        for k in 0..64 {
            let kb = self.known2[k];
            if kb == 0 || kb == 0xff {
                continue;
            }
            let mut s = Summary::NONE;
            let mut bits = kb;
            while bits != 0 {
                let b = bits.trailing_zeros() as usize;
                bits &= bits - 1;
                let v = self.vals[8 * k + b];
                s.min = s.min.min(v);
                s.max = s.max.max(v);
            }
            self.s2[k] = s;
        }
        self.fold_s4();
    }

    /// Summary of the node `idx` at `level` below the brick (0: the brick, 1: a 4³ cube,
    /// 2: a 2³ cube, 3: a voxel; `idx` the Morton index shifted to that level). Voxels
    /// need [`Self::make_exact`].
    #[inline]
    fn summary(&self, level: u8, idx: usize) -> Summary {
        match level {
            0 => self.s8,
            1 => self.s4[idx & 7],
            2 => self.s2[idx & 63],
            _ => {
                let m = idx & (BRICK_VOXELS - 1);
                if self.known2[m >> 3] >> (m & 7) & 1 == 1 {
                    Summary::leaf(self.vals[m])
                } else {
                    Summary::NONE
                }
            }
        }
    }

    /// Which children of node `idx` at `level` exist (bit `i`: child `i`).
    #[inline]
    fn child_mask(&self, level: u8, idx: usize) -> u8 {
        match level {
            0 => (0..8).fold(0, |m, c| m | u8::from(known(self.s4[c])) << c),
            1 => {
                let c = idx & 7;
                (0..8).fold(0, |m, k| m | u8::from(self.known2[8 * c + k] != 0) << k)
            }
            2 => self.known2[idx & 63],
            _ => 0,
        }
    }

    /// Whether node `idx` at `level` is a leaf of the canonical tree. The brick itself
    /// never is: a stored brick is not uniform (those are pruned into leaves).
    #[inline]
    fn is_leaf(&self, level: u8, idx: usize) -> bool {
        match level {
            0 => false,
            1 | 2 => uniform(self.summary(level, idx)),
            _ => true,
        }
    }

    /// Appends the brick's `.ot` records (pre-order: log-odds and child mask) to `out`.
    /// Needs [`Self::make_exact`].
    pub(crate) fn write_ot(&self, out: &mut Vec<u8>) {
        let mut put = |v: f32, mask: u8| {
            let b = v.to_le_bytes();
            out.extend_from_slice(&[b[0], b[1], b[2], b[3], mask]);
        };
        put(self.s8.max, self.child_mask(0, 0));
        for c in 0..8 {
            let s = self.s4[c];
            if !known(s) {
                continue;
            }
            if uniform(s) {
                put(s.max, 0);
                continue;
            }
            put(s.max, self.child_mask(1, c));
            for k in 8 * c..8 * c + 8 {
                let s = self.s2[k];
                if !known(s) {
                    continue;
                }
                if uniform(s) {
                    put(s.max, 0);
                    continue;
                }
                let byte = self.known2[k];
                put(s.max, byte);
                for i in 0..8 {
                    if byte >> i & 1 == 1 {
                        put(self.vals[8 * k + i], 0);
                    }
                }
            }
        }
    }

    /// Appends the brick's `.bt` body (the brick at depth `t` has children in the
    /// max-likelihood tree) to `out` and counts its child entries, from its summaries: the
    /// reference the tests hold [`Self::write_bt_masks`] to.
    #[cfg(test)]
    pub(crate) fn write_bt(
        &self,
        t: u32,
        cutoff: u32,
        model: &SensorModel,
        out: &mut Vec<u8>,
    ) -> u64 {
        let state = |s: Summary, depth: u32| -> u16 {
            if !known(s) {
                0
            } else {
                match bt_leaf(s, uniform(s), depth, cutoff, model) {
                    Some(false) => 0b01,
                    Some(true) => 0b10,
                    None => 0b11,
                }
            }
        };
        let mut count = 0u64;
        let mut bits = 0u16;
        for c in 0..8 {
            bits |= state(self.s4[c], t + 1) << (2 * c);
        }
        count += u64::from(self.child_mask(0, 0).count_ones());
        out.extend_from_slice(&bits.to_le_bytes());
        for c in 0..8 {
            if state(self.s4[c], t + 1) != 0b11 {
                continue;
            }
            let mut bits = 0u16;
            for k in 0..8 {
                bits |= state(self.s2[8 * c + k], t + 2) << (2 * k);
            }
            count += u64::from(self.child_mask(1, c).count_ones());
            out.extend_from_slice(&bits.to_le_bytes());
            for k in 8 * c..8 * c + 8 {
                if state(self.s2[k], t + 2) != 0b11 {
                    continue;
                }
                // Voxels are leaves: free 01, occupied 10.
                let (kb, ob) = (self.known2[k], self.occ2[k]);
                let bits = spread8(kb & !ob) | spread8(ob) << 1;
                count += u64::from(kb.count_ones());
                out.extend_from_slice(&bits.to_le_bytes());
            }
        }
        count
    }

    /// Node, leaf and occupied-leaf counts of the brick's canonical sub-tree (the brick
    /// included), from the summaries alone.
    fn counts(&self, model: &SensorModel) -> (u64, u64, u64) {
        let (mut nodes, mut leaves, mut occupied) = (1u64, 0u64, 0u64);
        for c in 0..8 {
            let s = self.s4[c];
            if !known(s) {
                continue;
            }
            nodes += 1;
            if uniform(s) {
                leaves += 1;
                occupied += u64::from(model.is_occupied(s.max));
                continue;
            }
            for k in 8 * c..8 * c + 8 {
                let s = self.s2[k];
                if !known(s) {
                    continue;
                }
                nodes += 1;
                if uniform(s) {
                    leaves += 1;
                    occupied += u64::from(model.is_occupied(s.max));
                    continue;
                }
                let n = u64::from(self.known2[k].count_ones());
                nodes += n;
                leaves += n;
                occupied += u64::from(self.occ2[k].count_ones());
            }
        }
        (nodes, leaves, occupied)
    }

    /// Whether some non-leaf node at each level of the brick (0: the brick, 1: 4³ cubes,
    /// 2: 2³ cubes) passes `test`.
    fn inner_levels(&self, test: impl Fn(Summary) -> bool) -> [bool; 3] {
        let mut has = [test(self.s8), false, false];
        for c in 0..8 {
            let s = self.s4[c];
            if !known(s) || uniform(s) {
                continue;
            }
            has[1] |= test(s);
            for &s in &self.s2[8 * c..8 * c + 8] {
                if known(s) && !uniform(s) {
                    has[2] |= test(s);
                }
            }
        }
        has
    }

    /// Walks the brick's sub-tree in pre-order from the brick (at depth `t`, lowest key
    /// `lo`), as [`Octree::walk_canonical`] does.
    fn walk<V: CanonVisit>(
        &self,
        level: u8,
        idx: usize,
        t: u32,
        lo: [i64; 3],
        edge: i64,
        v: &mut V,
    ) -> ControlFlow<()> {
        let leaf = self.is_leaf(level, idx);
        let children = if leaf { 0 } else { self.child_mask(level, idx) };
        let node = CanonNode {
            t,
            lo,
            edge,
            summary: self.summary(level, idx),
            children,
            leaf,
            kids: Kids::Canon {
                canon: self,
                level: level + 1,
                first: idx << 3,
            },
        };
        if !v.node(&node)? || children == 0 {
            return ControlFlow::Continue(());
        }
        let half = edge / 2;
        for i in 0..8 {
            if children >> i & 1 == 1 {
                let off = child_offset(i);
                let clo = [0, 1, 2].map(|a| lo[a] + off[a] * half);
                self.walk(level + 1, idx << 3 | i, t + 1, clo, half, v)?;
            }
        }
        ControlFlow::Continue(())
    }
}

/// Where a node's children are read from.
#[derive(Clone, Copy)]
enum Kids<'a> {
    None,
    Slots(&'a Octree, &'a [Slot; 8]),
    Canon {
        canon: &'a BrickCanon,
        /// The children's level below the brick, and the first one's index there.
        level: u8,
        first: usize,
    },
}

/// One node of the canonical tree, as [`Octree::walk_canonical`] hands it over.
pub(crate) struct CanonNode<'a> {
    /// Depth (0: the root).
    pub t: u32,
    /// Lowest voxel key inside, and edge in voxels.
    pub lo: [i64; 3],
    pub edge: i64,
    /// Min and max log-odds of the known voxels below, and whether all are known. A leaf's
    /// value, or an inner node's (the max of its children), is `summary.max`.
    pub summary: Summary,
    /// The children that exist (bit `i`: child `i`); 0 for a leaf.
    pub children: u8,
    /// Whether the node has no children in the canonical tree.
    pub leaf: bool,
    kids: Kids<'a>,
}

impl CanonNode<'_> {
    /// Whether child `i` is a stored inner node or brick: a node with children in the
    /// canonical tree (uniform ones are pruned into leaves), known without reading it.
    #[inline]
    pub fn kid_is_stored(&self, i: usize) -> bool {
        match self.kids {
            Kids::Slots(_, slots) => matches!(slots[i & 7], Slot::Inner(_) | Slot::Brick(_)),
            Kids::None | Kids::Canon { .. } => false,
        }
    }

    /// Summary of child `i` and whether it is a leaf; `None` when it does not exist.
    #[inline]
    pub fn kid(&self, i: usize) -> Option<(Summary, bool)> {
        if self.children >> i & 1 == 0 {
            return None;
        }
        match self.kids {
            Kids::None => None,
            Kids::Slots(store, slots) => match slots[i & 7] {
                Slot::Empty => None,
                Slot::Leaf(v) => Some((Summary::leaf(v), true)),
                Slot::Inner(n) => Some((store.nodes[n as usize].summary, false)),
                Slot::Brick(b) => Some((store.brick(b).summary, false)),
            },
            Kids::Canon {
                canon,
                level,
                first,
            } => {
                let idx = first | i;
                Some((canon.summary(level, idx), canon.is_leaf(level, idx)))
            }
        }
    }
}

/// What a walk of the canonical tree does at each node.
pub(crate) trait CanonVisit {
    /// A node, in depth-first child order; `Continue(true)` enters its children,
    /// `Continue(false)` skips them, `Break` ends the walk.
    fn node(&mut self, n: &CanonNode<'_>) -> ControlFlow<(), bool>;

    /// A stored brick (at depth `t`, lowest key `lo`), before its nodes: `Some` when the
    /// visitor took it whole, deriving in `canon` what it needs ([`BrickCanon::fill`],
    /// [`BrickCanon::fill_masks`]), so that none of its nodes is passed to [`Self::node`].
    /// The brick's memory is not touched before the visitor reads it.
    fn brick(
        &mut self,
        _id: u32,
        _brick: &Brick,
        _canon: &mut BrickCanon,
        _t: u32,
        _lo: [i64; 3],
    ) -> Option<ControlFlow<()>> {
        None
    }
}

impl Octree {
    /// Walks the canonical tree from the root (see the module docs).
    pub(crate) fn walk_canonical<V: CanonVisit>(&self, v: &mut V) -> ControlFlow<()> {
        let h = half_span(self.depth);
        let mut canon = BrickCanon::new();
        self.walk_slot(self.root, 0, [-h; 3], v, &mut canon)
    }

    fn walk_slot<V: CanonVisit>(
        &self,
        slot: Slot,
        t: u32,
        lo: [i64; 3],
        v: &mut V,
        canon: &mut BrickCanon,
    ) -> ControlFlow<()> {
        let edge = 1i64 << (self.depth - t);
        match slot {
            Slot::Empty => ControlFlow::Continue(()),
            Slot::Leaf(x) => {
                v.node(&CanonNode {
                    t,
                    lo,
                    edge,
                    summary: Summary::leaf(x),
                    children: 0,
                    leaf: true,
                    kids: Kids::None,
                })?;
                ControlFlow::Continue(())
            }
            Slot::Inner(n) => {
                let node = &self.nodes[n as usize];
                let children = (0..8).fold(0u8, |m, i| {
                    m | u8::from(node.children[i] != Slot::Empty) << i
                });
                let enter = v.node(&CanonNode {
                    t,
                    lo,
                    edge,
                    summary: node.summary,
                    children,
                    leaf: false,
                    kids: Kids::Slots(self, &node.children),
                })?;
                if enter {
                    let half = edge / 2;
                    for (i, &c) in node.children.iter().enumerate() {
                        if c != Slot::Empty {
                            let off = child_offset(i);
                            let clo = [0, 1, 2].map(|a| lo[a] + off[a] * half);
                            self.walk_slot(c, t + 1, clo, v, canon)?;
                        }
                    }
                }
                ControlFlow::Continue(())
            }
            Slot::Brick(b) => {
                let brick = self.brick(b);
                if let Some(r) = v.brick(b, brick, canon, t, lo) {
                    return r;
                }
                canon.fill(brick);
                canon.make_exact(brick);
                canon.walk(0, 0, t, lo, edge, v)
            }
        }
    }
}

/// A stored brick that a walk of the tree above brick level put off, to be taken whole
/// afterwards, maybe on another thread ([`Octree::take_bricks`]): its id, depth and lowest
/// key, and `at`, the length of the walk's own output when it reached the brick (where the
/// brick's output goes).
#[derive(Clone, Copy, Debug)]
pub(crate) struct PutOff {
    pub id: u32,
    pub t: u32,
    pub lo: [i64; 3],
    pub at: usize,
}

/// Bricks a thread of [`Octree::take_bricks`] is started for, at least: about a
/// millisecond of deriving, against tens of microseconds to start a scoped thread. One in
/// the unit tests, so that small maps take the threaded path too.
const MIN_SHARE_BRICKS: usize = if cfg!(test) { 1 } else { 1024 };

/// Bricks a writing walk puts off before it writes them ([`Spliced`]): the window of
/// output held at once.
const WINDOW_BRICKS: usize = if cfg!(test) { 5 } else { 8192 };

impl Octree {
    /// Runs `work` on each brick of `bricks`, in order, on up to `threads` threads: each
    /// takes one run of consecutive bricks, with a [`BrickCanon`] and a state (made by
    /// `init`) of its own; this thread takes the first. Returns the states in the runs'
    /// order, one when the list is too short to share.
    pub(crate) fn take_bricks<S: Send>(
        &self,
        bricks: &[PutOff],
        threads: usize,
        init: impl Fn() -> S,
        work: impl Fn(&mut S, &Brick, &mut BrickCanon, &PutOff) + Sync,
    ) -> Vec<S> {
        let threads = threads.min(bricks.len() / MIN_SHARE_BRICKS).max(1);
        let per = bricks.len().div_ceil(threads).max(1);
        let run = |part: &[PutOff], state: &mut S| {
            let mut canon = BrickCanon::new();
            for p in part {
                work(state, self.brick(p.id), &mut canon, p);
            }
        };
        let mut states: Vec<S> = (0..threads).map(|_| init()).collect();
        let mut jobs = bricks.chunks(per).zip(states.iter_mut());
        let first = jobs.next();
        if threads == 1 {
            if let Some((part, state)) = first {
                run(part, state);
            }
            return states;
        }
        std::thread::scope(|sc| {
            for (part, state) in jobs {
                let run = &run;
                sc.spawn(move || run(part, state));
            }
            if let Some((part, state)) = first {
                run(part, state);
            }
        });
        states
    }

    /// One walk of the whole canonical tree ([`Survey`]): the tree above brick level on
    /// this thread, the bricks on up to `threads`.
    pub(crate) fn survey<'a>(&self, model: &'a SensorModel, threads: usize) -> Survey<'a> {
        let mut top = SurveyTop {
            survey: Survey::new(model, self.depth),
            bricks: Vec::new(),
        };
        let _ = self.walk_canonical(&mut top);
        let mut survey = top.survey;
        survey.uniform4 = vec![0; self.bricks.len()];
        let parts = self.take_bricks(
            &top.bricks,
            threads,
            || Survey::new(model, self.depth),
            |s, brick, canon, p| s.brick(brick, canon, p),
        );
        for part in parts {
            survey.merge(part);
        }
        survey
    }
}

/// What one walk of the whole canonical tree learns ([`Octree::survey`]): the totals that
/// [`crate::map::OccupancyMap::stats`] reports and the `.ot` header counts, and for the
/// `.bt` cutoff (`cutoff_from` in `map::io`) at which depths some non-leaf node
/// reduces to one side of the threshold.
#[derive(Debug)]
pub(crate) struct Survey<'a> {
    pub model: &'a SensorModel,
    pub nodes: u64,
    pub leaves: u64,
    pub occupied: u64,
    /// Bounds of the leaves, in keys (max exclusive).
    pub bmin: [i64; 3],
    pub bmax: [i64; 3],
    /// Bytes of the bricks' value arrays (capacity).
    pub values_bytes: usize,
    /// Per depth: some non-leaf node there is all known and on one side of the threshold.
    pub ml_depths: Vec<bool>,
    /// Per brick id: which of its 4³ cubes are uniform (all known, one value; bit `c`:
    /// cube `c`). With the brick's masks, that is all a `.bt` body at any cutoff needs of
    /// a brick ([`BrickCanon::write_bt_masks`]), so writing one reads no value.
    pub uniform4: Vec<u8>,
    /// While taking bricks: each brick's `uniform4` byte.
    taken: Vec<(u32, u8)>,
}

impl<'a> Survey<'a> {
    fn new(model: &'a SensorModel, depth: u32) -> Survey<'a> {
        Survey {
            model,
            nodes: 0,
            leaves: 0,
            occupied: 0,
            bmin: [i64::MAX; 3],
            bmax: [i64::MIN; 3],
            values_bytes: 0,
            ml_depths: vec![false; depth as usize + 1],
            uniform4: Vec::new(),
            taken: Vec::new(),
        }
    }

    fn extend(&mut self, lo: [i64; 3], hi: [i64; 3]) {
        for i in 0..3 {
            self.bmin[i] = self.bmin[i].min(lo[i]);
            self.bmax[i] = self.bmax[i].max(hi[i]);
        }
    }

    fn ml_depth(&mut self, t: usize, s: Summary) {
        if let Some(h) = self.ml_depths.get_mut(t) {
            *h |= ml_uniform(s, self.model).is_some();
        }
    }

    /// A node above brick level.
    fn node(&mut self, n: &CanonNode<'_>) {
        self.nodes += 1;
        if n.leaf {
            self.leaves += 1;
            self.occupied += u64::from(self.model.is_occupied(n.summary.max));
            self.extend(n.lo, n.lo.map(|c| c + n.edge));
        } else {
            self.ml_depth(n.t as usize, n.summary);
        }
    }

    /// A stored brick, whole.
    fn brick(&mut self, brick: &Brick, canon: &mut BrickCanon, p: &PutOff) {
        canon.fill(brick);
        self.values_bytes += brick.values.capacity() * 4;
        let (nodes, leaves, occupied) = canon.counts(self.model);
        self.nodes += nodes;
        self.leaves += leaves;
        self.occupied += occupied;
        let model = self.model;
        let uniform4 = (0..8).fold(0u8, |m, c| m | u8::from(uniform(canon.s4[c])) << c);
        self.taken.push((p.id, uniform4));
        let levels = canon.inner_levels(|s| ml_uniform(s, model).is_some());
        for (l, has) in levels.into_iter().enumerate() {
            if let Some(h) = self.ml_depths.get_mut(p.t as usize + l) {
                *h |= has;
            }
        }
        // The leaves below a brick cover exactly its known voxels.
        let any = brick.known.iter().fold(0u64, |a, &w| a | w);
        if any != 0 {
            let lo = p.lo;
            let z0 = brick.known.iter().position(|&w| w != 0).unwrap_or(0) as i64;
            let z1 = brick.known.iter().rposition(|&w| w != 0).unwrap_or(7) as i64;
            let (mut ys, mut xs) = (0u8, 0u8);
            for y in 0..8 {
                let row = (any >> (8 * y)) as u8;
                if row != 0 {
                    ys |= 1 << y;
                    xs |= row;
                }
            }
            let first = |m: u8| i64::from(m.trailing_zeros());
            let last = |m: u8| 7 - i64::from(m.leading_zeros());
            self.extend(
                [lo[0] + first(xs), lo[1] + first(ys), lo[2] + z0],
                [lo[0] + last(xs) + 1, lo[1] + last(ys) + 1, lo[2] + z1 + 1],
            );
        }
    }

    /// Adds another part's survey.
    fn merge(&mut self, o: Survey<'_>) {
        self.nodes += o.nodes;
        self.leaves += o.leaves;
        self.occupied += o.occupied;
        self.values_bytes += o.values_bytes;
        self.extend(o.bmin, o.bmax);
        for (h, x) in self.ml_depths.iter_mut().zip(o.ml_depths) {
            *h |= x;
        }
        for (id, u) in o.taken {
            if let Some(x) = self.uniform4.get_mut(id as usize) {
                *x = u;
            }
        }
    }
}

/// The walk above brick level of [`Octree::survey`]: nodes surveyed, bricks put off.
struct SurveyTop<'a> {
    survey: Survey<'a>,
    bricks: Vec<PutOff>,
}

impl CanonVisit for SurveyTop<'_> {
    fn node(&mut self, n: &CanonNode<'_>) -> ControlFlow<(), bool> {
        self.survey.node(n);
        ControlFlow::Continue(!n.leaf)
    }

    fn brick(
        &mut self,
        id: u32,
        _brick: &Brick,
        _canon: &mut BrickCanon,
        t: u32,
        lo: [i64; 3],
    ) -> Option<ControlFlow<()>> {
        self.bricks.push(PutOff { id, t, lo, at: 0 });
        Some(ControlFlow::Continue(()))
    }
}

/// The output of a walk that writes the canonical tree in pre-order, its bricks written
/// apart, maybe on other threads: the walk appends its own nodes' bytes to `top` and puts
/// each brick off where it reaches it ([`Self::put_off`]). Every [`WINDOW_BRICKS`] bricks,
/// and at the end ([`Self::flush`]), the bricks put off are written by `write` (on up to
/// `threads` threads, [`Octree::take_bricks`]) and everything so far goes to `sink` in
/// pre-order, each brick's bytes where the walk reached it. `write` returns a count that
/// [`Self::count`] sums.
pub(crate) struct Spliced<'a, B, K> {
    store: &'a Octree,
    threads: usize,
    write: B,
    sink: K,
    pub top: Vec<u8>,
    bricks: Vec<PutOff>,
    pub count: u64,
}

impl<'a, B, K> Spliced<'a, B, K>
where
    B: Fn(&Brick, &mut BrickCanon, &PutOff, &mut Vec<u8>) -> u64 + Sync,
    K: FnMut(&[u8]) -> ControlFlow<()>,
{
    pub fn new(store: &'a Octree, threads: usize, write: B, sink: K) -> Self {
        Spliced {
            store,
            threads,
            write,
            sink,
            top: Vec::new(),
            bricks: Vec::new(),
            count: 0,
        }
    }

    /// Puts brick `id` (at depth `t`, lowest key `lo`) off, to be written where `top`
    /// ends now.
    pub fn put_off(&mut self, id: u32, t: u32, lo: [i64; 3]) -> ControlFlow<()> {
        self.bricks.push(PutOff {
            id,
            t,
            lo,
            at: self.top.len(),
        });
        if self.bricks.len() >= WINDOW_BRICKS {
            self.flush()?;
        }
        ControlFlow::Continue(())
    }

    /// Writes the bricks put off and hands everything so far to the sink, in order.
    pub fn flush(&mut self) -> ControlFlow<()> {
        let write = &self.write;
        let parts = self.store.take_bricks(
            &self.bricks,
            self.threads,
            || (Vec::new(), Vec::new(), 0u64),
            |(out, ends, count): &mut (Vec<u8>, Vec<usize>, u64), brick, canon, p| {
                *count += write(brick, canon, p, out);
                ends.push(out.len());
            },
        );
        let (mut at, mut bricks) = (0, self.bricks.iter());
        for (out, ends, count) in &parts {
            self.count += count;
            let mut start = 0;
            for (&end, p) in ends.iter().zip(&mut bricks) {
                (self.sink)(&self.top[at..p.at])?;
                (self.sink)(&out[start..end])?;
                (at, start) = (p.at, end);
            }
        }
        (self.sink)(&self.top[at..])?;
        self.top.clear();
        self.bricks.clear();
        ControlFlow::Continue(())
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]

    use std::num::NonZeroUsize;

    use proptest::prelude::*;

    use super::*;
    use crate::map::clear::tests::{random_map, vlp16_map};
    use crate::map::reference::naive;
    use crate::map::{InsertMode, Key, LeafCursor, OccupancyMap, Scan};

    fn files(map: &OccupancyMap) -> [Vec<u8>; 4] {
        let (mut ot, mut bt, mut naive_ot, mut naive_bt) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        map.write_ot(&mut ot).unwrap();
        map.write_bt(&mut bt).unwrap();
        naive::write_ot(map, &mut naive_ot).unwrap();
        naive::write_bt(map, &mut naive_bt).unwrap();
        [ot, bt, naive_ot, naive_bt]
    }

    /// Every leaf (or node at the cut depth) of the box, in parts of `budget` leaves.
    fn leaves(
        map: &OccupancyMap,
        min: [f64; 3],
        max: [f64; 3],
        max_depth: Option<u32>,
        budget: usize,
        fast: bool,
    ) -> Vec<(u32, Key, u64, u32)> {
        let mut out = Vec::new();
        let mut at: Option<LeafCursor> = None;
        let budget = NonZeroUsize::new(budget).unwrap_or(NonZeroUsize::MIN);
        loop {
            let f = |l: &crate::map::LeafInfo| {
                out.push((l.depth, l.key_min, l.edge_voxels, l.logodds.to_bits()))
            };
            let next = if fast {
                map.visit_leaves_from(min, max, max_depth, at, budget, f)
            } else {
                naive::visit_leaves_from(map, min, max, max_depth, at, budget, f)
            }
            .unwrap();
            match next {
                Some(c) => at = Some(c),
                None => return out,
            }
        }
    }

    /// The one-pass derivation against the naive walk: statistics, the `.bt` cutoff, both
    /// files byte for byte (on one to three threads, with windows of a few bricks, so that
    /// bricks are spliced across windows and threads), each brick's `.bt` part from its
    /// masks against the one from its summaries, and leaf walks (whole, in a box,
    /// cut at depths, in parts).
    fn check(map: &mut OccupancyMap, what: &str) {
        let naive_stats = naive::stats(map);
        let naive_cutoff = naive::ml_cutoff(map);
        // The bricks are shared out as asked: one run per thread, each brick taken once.
        let bricks: Vec<PutOff> = (0..map.store.bricks.len() as u32)
            .filter(|&id| map.store.bricks[id as usize].is_some())
            .map(|id| PutOff {
                id,
                t: 0,
                lo: [0; 3],
                at: 0,
            })
            .collect();
        for threads in 1..=3 {
            let runs = map
                .store
                .take_bricks(&bricks, threads, || 0usize, |n, _, _, _| *n += 1);
            assert_eq!(runs.len(), threads.min(bricks.len()).max(1), "{what}: runs");
            assert_eq!(
                runs.iter().sum::<usize>(),
                bricks.len(),
                "{what}: bricks taken"
            );
        }
        for threads in 1..=3 {
            map.set_threads(threads);
            let what = format!("{what}, {threads} threads");
            assert_eq!(map.stats(), naive_stats, "{what}: stats");
            let depths = map.store.survey(&map.model, threads).ml_depths;
            assert_eq!(
                crate::map::io::cutoff_from(&depths, map.store.depth),
                naive_cutoff,
                "{what}: .bt cutoff"
            );
            let [ot, bt, naive_ot, naive_bt] = files(map);
            assert!(ot == naive_ot, "{what}: .ot differs");
            assert!(bt == naive_bt, "{what}: .bt differs");
        }
        // Each brick's .bt part from its masks (and its uniform 4³ cubes) against the one
        // from its summaries, for both cutoffs a brick's part depends on.
        let mut canon = BrickCanon::new();
        let t = map.store.brick_depth();
        for brick in map.store.bricks.iter().flatten() {
            canon.fill(brick);
            let uniform4 = (0..8).fold(0u8, |m, c| m | u8::from(uniform(canon.s4[c])) << c);
            for (cutoff, u) in [(t + 1, None), (t + 2, Some(uniform4))] {
                let (mut masks, mut summaries) = (Vec::new(), Vec::new());
                let n = canon.write_bt_masks(u, &mut masks);
                assert_eq!(n, canon.write_bt(t, cutoff, &map.model, &mut summaries));
                assert!(
                    masks == summaries,
                    "{what}: brick {:?}, cutoff {cutoff}",
                    brick.coord
                );
            }
        }
        let map = &*map;
        let reach = half_span(map.depth()) as f64 * map.resolution_m();
        let boxes = [
            ([-reach; 3], [reach; 3]),
            ([-0.75, -1.05, -0.33], [1.23, 0.71, 0.9]),
            ([0.35, -2.0, 0.1], [0.35, 3.0, 0.1]),
        ];
        for (min, max) in boxes {
            for max_depth in [None, Some(16), Some(15), Some(13), Some(11), Some(3)] {
                let want = leaves(map, min, max, max_depth, usize::MAX, false);
                let got = leaves(map, min, max, max_depth, usize::MAX, true);
                assert!(
                    got == want,
                    "{what}: leaves of {min:?}..{max:?} to {max_depth:?}"
                );
            }
        }
        let want = leaves(map, [-reach; 3], [reach; 3], None, 997, false);
        assert!(
            leaves(map, [-reach; 3], [reach; 3], None, 997, true) == want,
            "{what}: leaves in parts"
        );
    }

    /// A map of single voxels with values from a small set, so that 2³ and 4³ cubes come
    /// out uniform, mixed, full and partly known.
    fn voxel_map(seed: u64, values: u64, density: u64) -> OccupancyMap {
        let mut s = seed | 1;
        let mut next = move |n: u64| {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (s >> 33) % n.max(1)
        };
        let mut map = OccupancyMap::new(0.1).unwrap();
        let model = *map.model();
        let set = [model.clamp_min, model.clamp_max, 0.0, -0.4, 0.85];
        for z in -8..8 {
            for y in -8..8 {
                for x in -8..8 {
                    if next(100) < density {
                        let v = set[next(values.clamp(1, 5)) as usize];
                        map.fill_keys([x, y, z], [x, y, z], v).unwrap();
                    }
                }
            }
        }
        map
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 64, ..ProptestConfig::default() })]

        /// Random maps (filled blocks of every size, then scans) and random voxel scenes
        /// (dense or sparse, one to five values) walk the same one pass as naively.
        #[test]
        fn one_pass_matches_the_naive_walk(
            seed in any::<u64>(),
            values in 1u64..6,
            density in prop::sample::select(vec![3u64, 40, 90, 100]),
        ) {
            check(&mut random_map(seed), &format!("random map {seed}"));
            check(&mut voxel_map(seed, values, density), &format!("voxels {seed} {values} {density}"));
        }
    }

    #[test]
    fn empty_and_single_leaf_maps_match_the_naive_walk() {
        let mut map = OccupancyMap::new(0.1).unwrap();
        check(&mut map, "empty");
        map.fill_keys([0; 3], [63; 3], map.model().clamp_max)
            .unwrap();
        check(&mut map, "one block");
        map.fill_keys([5, 9, 60], [5, 9, 60], 0.5).unwrap();
        check(&mut map, "one block and a voxel");
    }

    /// The shared recordings, every frame at 0.1 m.
    #[test]
    fn recordings_match_the_naive_walk() {
        check(&mut vlp16_map(), "velodyne_vlp16");
        for name in ["octomap_scan", "ouster_os1_128"] {
            let graph = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
                .join("../../../shared/data")
                .join(name)
                .join("scans.graph");
            let mut map = OccupancyMap::new(0.1).unwrap();
            for frame in canopy_recording::open(&graph).unwrap() {
                let frame = frame.unwrap();
                let scan = Scan::world(frame.points_world(), frame.origin_world());
                map.insert_scan(&scan, InsertMode::fastest()).unwrap();
            }
            check(&mut map, name);
        }
    }

    /// The 2³ cubes' bytes from shifts of whole layers against the voxels' own bits.
    #[test]
    fn cube_bytes_hold_each_cubes_voxels() {
        let mut x = 0x9e37_79b9_7f4a_7c15u64;
        for _ in 0..200 {
            let mut next = || {
                x ^= x << 13;
                x ^= x >> 7;
                x ^= x << 17;
                x
            };
            let (w0, w1) = (next(), next() & next());
            let bytes = cube_bytes(w0, w1);
            for (r, &byte) in bytes.iter().enumerate() {
                let (cx, cy) = (r & 3, r >> 2);
                for i in 0..8 {
                    let (vx, vy) = (2 * cx + (i & 1), 2 * cy + (i >> 1 & 1));
                    let w = if i >> 2 == 0 { w0 } else { w1 };
                    assert_eq!(
                        byte >> i & 1,
                        (w >> (vx | vy << 3) & 1) as u8,
                        "cube {r}, child {i}"
                    );
                }
            }
        }
    }

    #[test]
    fn morton_table_is_a_permutation_with_the_child_order() {
        let mut seen = [false; BRICK_VOXELS];
        for (i, &m) in MORTON.iter().enumerate() {
            let m = usize::from(m);
            assert!(!seen[m]);
            seen[m] = true;
            let (x, y, z) = (i & 7, i >> 3 & 7, i >> 6);
            for l in 0..3 {
                let child = (m >> (3 * l)) & 7;
                assert_eq!(child, (x >> l & 1) | (y >> l & 1) << 1 | (z >> l & 1) << 2);
            }
        }
    }
}
