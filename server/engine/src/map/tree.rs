//! Storage: a pointer-free octree over dense 8×8×8 bricks.
//!
//! The canonical OctoMap tree ([the tree and pruning](crate::map#the-tree-and-pruning)) is a
//! function of the voxel values alone: a node exists iff a voxel below it is known, it is a leaf
//! iff every voxel below it is known with the same value, and an inner node holds the max of its
//! children. Canonical storage therefore need not copy OctoMap's layout. Canopy keeps:
//! - inner nodes in an arena (`Vec<Inner>`, u32 indices), down to depth `D - 3`;
//! - at depth `D - 3`, a child is a *brick*: 512 voxels, values plus bit masks, one u64 per
//!   z-slice (bit `x + 8y` of word `z`);
//! - a pruned node above brick level is a [`Slot::Leaf`] with its value; a uniform brick is
//!   pruned into one too;
//! - a hash index from brick coordinate (`key >> 3`) to brick, for the ray walk.
//!
//! Every node carries a [`Summary`] (min and max log-odds of its known voxels, and whether
//! all of them are known: the paper's Table I) that the box query reads.

use rustc_hash::FxHashMap;

use super::key::{half_span, Key};
use super::model::SensorModel;

/// log2 of a brick's edge in voxels.
pub(crate) const BRICK_SHIFT: u32 = 3;
/// Voxels per brick.
pub(crate) const BRICK_VOXELS: usize = 512;
/// "No parent": the slot is the root.
pub(crate) const ROOT: u32 = u32::MAX;

/// One child position of a node.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) enum Slot {
    /// Nothing known below.
    Empty,
    /// A pruned node: every voxel below is known and holds this value.
    Leaf(f32),
    /// An inner node above brick level (index into the node arena).
    Inner(u32),
    /// A brick (only at depth `D - 3`).
    Brick(u32),
}

/// What a subtree holds (over its known voxels).
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct Summary {
    pub min: f32,
    pub max: f32,
    /// Every voxel below is known.
    pub full: bool,
}

impl Summary {
    pub const NONE: Summary = Summary {
        min: f32::INFINITY,
        max: f32::NEG_INFINITY,
        full: false,
    };

    /// The summary of a pruned leaf of value `v`.
    pub fn leaf(v: f32) -> Summary {
        Summary {
            min: v,
            max: v,
            full: true,
        }
    }
}

/// The summaries of a node's children folded in child order, as [`Octree::refresh_inner`]
/// folds them, with how many are full.
#[derive(Clone, Copy)]
struct Folded {
    summary: Summary,
    full: u8,
}

impl Default for Folded {
    fn default() -> Folded {
        Folded {
            summary: Summary::NONE,
            full: 0,
        }
    }
}

impl Folded {
    fn add(&mut self, s: Summary) {
        self.summary.min = self.summary.min.min(s.min);
        self.summary.max = self.summary.max.max(s.max);
        self.full += u8::from(s.full);
    }
}

#[derive(Debug, Clone)]
pub(crate) struct Inner {
    pub children: [Slot; 8],
    pub summary: Summary,
    pub parent: u32,
    pub pos: u8,
    pub depth: u8,
    pub dirty: bool,
}

/// 8×8×8 voxels. Index `x | y << 3 | z << 6` (local coordinates). Only known voxels
/// hold a value: voxel `i` is at `values[rank(i)]`, so a sparsely seen brick stays small.
#[derive(Debug, Clone)]
pub(crate) struct Brick {
    /// Log-odds of the known voxels, in index order.
    pub values: Vec<f32>,
    pub known: [u64; 8],
    /// Known and occupied.
    pub occ: [u64; 8],
    pub summary: Summary,
    /// Brick coordinate: voxel key >> 3.
    pub coord: Key,
    pub parent: u32,
    pub pos: u8,
}

/// What one scan does to a brick's voxels.
#[derive(Clone, Copy)]
pub(crate) struct BrickUpdate<'a> {
    /// Voxels to miss (already without the hits).
    pub free: &'a [u64; 8],
    /// Voxels to hit.
    pub occ: &'a [u64; 8],
}

impl Brick {
    pub(super) fn new(coord: Key, parent: u32, pos: u8) -> Brick {
        Brick {
            values: Vec::new(),
            known: [0; 8],
            occ: [0; 8],
            summary: Summary::NONE,
            coord,
            parent,
            pos,
        }
    }

    /// Position of voxel `i` in `values` (whether or not it is known).
    #[inline]
    pub fn rank(&self, i: usize) -> usize {
        let w = i >> 6;
        let below = self.known[..w]
            .iter()
            .map(|k| k.count_ones() as usize)
            .sum::<usize>();
        below + (self.known[w] & ((1u64 << (i & 63)) - 1)).count_ones() as usize
    }

    /// Log-odds of voxel `i`, if known.
    #[inline]
    pub fn value(&self, i: usize) -> Option<f32> {
        self.is_known(i).then(|| self.values[self.rank(i)])
    }

    /// Sets voxel `i` (known from now on).
    pub fn set(&mut self, i: usize, v: f32) {
        let r = self.rank(i);
        if self.is_known(i) {
            self.values[r] = v;
        } else {
            self.values.insert(r, v);
            self.known[i >> 6] |= 1 << (i & 63);
        }
    }

    /// Recomputes the masks and the summary from values and `known`; writes the
    /// saturated-free mask (known and at clamp min: a miss changes nothing) into `hot`.
    pub fn refresh(&mut self, model: &SensorModel, hot: &mut Hot) {
        self.apply(
            BrickUpdate {
                free: &[0; 8],
                occ: &[0; 8],
            },
            model,
            hot,
            &mut Vec::with_capacity(self.values.len()),
        );
    }

    /// Whether [`Self::apply`] of `up` would change nothing: every miss falls on a voxel
    /// at clamp min (`hot`'s saturated mask) and every hit on a known voxel at clamp max.
    /// Costs a few word operations, plus one rank per hit, instead of a pass over every
    /// known voxel.
    pub fn unchanged_by(&self, up: BrickUpdate<'_>, model: &SensorModel, hot: &Hot) -> bool {
        if (0..8).any(|z| up.free[z] & !hot.words[z][0] != 0) {
            return false;
        }
        let mut below = 0usize;
        for z in 0..8 {
            let (occ, known) = (up.occ[z], self.known[z]);
            if occ & !known != 0 {
                return false;
            }
            let mut bits = occ;
            while bits != 0 {
                let b = bits.trailing_zeros();
                bits &= bits - 1;
                let r = below + (known & ((1u64 << b) - 1)).count_ones() as usize;
                if self.values[r] < model.clamp_max {
                    return false;
                }
            }
            below += known.count_ones() as usize;
        }
        true
    }

    /// Applies one scan's misses and hits (each voxel at most once; [scan
    /// insertion](crate::map#scan-insertion) step 3) and recomputes masks and summary in the same
    /// pass. Returns how many voxels changed value or became known.
    pub fn apply(
        &mut self,
        up: BrickUpdate<'_>,
        model: &SensorModel,
        hot: &mut Hot,
        out: &mut Vec<f32>,
    ) -> usize {
        out.clear();
        let mut j = 0;
        let mut changed = 0;
        let mut min = f32::INFINITY;
        let mut max = f32::NEG_INFINITY;
        let mut full = true;
        // A voxel seen for the first time starts at 0.0 (map docs, "Voxel update"), so its new
        // value is one of two constants.
        let fresh_hit = model.update(0.0, model.hit);
        let fresh_miss = model.update(0.0, model.miss);
        for z in 0..8 {
            let old = self.known[z];
            let (free, occ) = (up.free[z], up.occ[z]);
            let known = old | free | occ;
            full &= known == u64::MAX;
            if old == 0 {
                // Fast path: every voxel of this slice is new.
                let mut bits = known;
                while bits != 0 {
                    let b = bits.trailing_zeros();
                    bits &= bits - 1;
                    out.push(if occ >> b & 1 == 1 {
                        fresh_hit
                    } else {
                        fresh_miss
                    });
                }
                changed += known.count_ones() as usize;
                let (h, m) = (occ, known & !occ);
                let mut sat = 0;
                let mut occupied = 0;
                for (mask, v) in [(h, fresh_hit), (m, fresh_miss)] {
                    if mask != 0 {
                        min = min.min(v);
                        max = max.max(v);
                        if v <= model.clamp_min {
                            sat |= mask;
                        }
                        if model.is_occupied(v) {
                            occupied |= mask;
                        }
                    }
                }
                self.known[z] = known;
                hot.words[z][0] = sat;
                self.occ[z] = occupied;
                continue;
            }
            let mut sat = 0u64;
            let mut occupied = 0u64;
            let mut bits = known;
            while bits != 0 {
                let b = bits.trailing_zeros();
                bits &= bits - 1;
                let m = 1u64 << b;
                let v = if old & m != 0 {
                    j += 1;
                    self.values[j - 1]
                } else {
                    0.0
                };
                let w = if occ & m != 0 {
                    model.update(v, model.hit)
                } else if free & m != 0 {
                    model.update(v, model.miss)
                } else {
                    v
                };
                changed += usize::from(w != v || old & m == 0);
                out.push(w);
                min = min.min(w);
                max = max.max(w);
                sat |= u64::from(w <= model.clamp_min) << b;
                occupied |= u64::from(model.is_occupied(w)) << b;
            }
            self.known[z] = known;
            hot.words[z][0] = sat;
            self.occ[z] = occupied;
        }
        if out.len() == self.values.len() {
            self.values.copy_from_slice(out);
        } else {
            self.values.clear();
            self.values.reserve_exact(out.len());
            self.values.extend_from_slice(out);
        }
        self.summary = Summary { min, max, full };
        changed
    }

    /// A brick read from a file: `values` are the log-odds of the voxels set in `known`, in
    /// index order (as many as `known` has ones), and `(min, max)` their [`extremes`].
    /// Computes the masks and the summary as [`Self::refresh`] does, without changing a
    /// value; returns the brick, unplaced (`parent` [`ROOT`]), and its walk masks (the
    /// saturated-free mask per slice) unless they are all zero.
    pub fn loaded(
        coord: Key,
        known: [u64; 8],
        values: Vec<f32>,
        (min, max): (f32, f32),
        model: &SensorModel,
    ) -> (Brick, Option<Hot>) {
        let mut hot = Hot::default();
        let mut occ = [0u64; 8];
        // Most voxels are neither occupied nor at clamp min: the masks need a pass over the
        // bits only in slices that hold one that is.
        let marked = |w: f32| w <= model.clamp_min || model.is_occupied(w);
        let mut rest = if min <= model.clamp_min || model.is_occupied(max) {
            values.as_slice()
        } else {
            &[]
        };
        for z in 0..8 {
            let (here, next) = rest.split_at(rest.len().min(known[z].count_ones() as usize));
            rest = next;
            if !here.iter().any(|&w| marked(w)) {
                continue;
            }
            let mut bits = known[z];
            let (mut sat, mut occupied) = (0u64, 0u64);
            for &w in here {
                let b = bits.trailing_zeros();
                bits &= bits.wrapping_sub(1);
                sat |= u64::from(w <= model.clamp_min) << b;
                occupied |= u64::from(model.is_occupied(w)) << b;
            }
            hot.words[z][0] = sat;
            occ[z] = occupied;
        }
        let brick = Brick {
            values,
            known,
            occ,
            summary: Summary {
                min,
                max,
                full: known == [u64::MAX; 8],
            },
            coord,
            parent: ROOT,
            pos: 0,
        };
        let saturated = min <= model.clamp_min;
        (brick, saturated.then_some(hot))
    }

    #[inline]
    pub fn is_known(&self, i: usize) -> bool {
        self.known[i >> 6] >> (i & 63) & 1 == 1
    }
}

/// The least and greatest of `values` (infinities for none), or `None` if one is not
/// finite: one pass in eight lanes, and bit for bit what the sequential `f32::min` and
/// `f32::max` fold of [`Brick::apply`] gives. (Equal values other than zeros have equal
/// bits, so only a zero extreme, +0 or -0 by the order of the fold, needs the fold itself.)
pub(crate) fn extremes(values: &[f32]) -> Option<(f32, f32)> {
    let mut lo = [f32::INFINITY; 8];
    let mut hi = [f32::NEG_INFINITY; 8];
    // Bit 31 set once an exponent is all ones (an infinity or a NaN).
    let mut odd = [0u32; 8];
    let chunks = values.chunks_exact(8);
    let rest = chunks.remainder();
    for c in chunks {
        for i in 0..8 {
            lo[i] = lo[i].min(c[i]);
            hi[i] = hi[i].max(c[i]);
            odd[i] |= (c[i].to_bits() & 0x7f80_0000) + 0x0080_0000;
        }
    }
    for (i, &v) in rest.iter().enumerate() {
        lo[i] = lo[i].min(v);
        hi[i] = hi[i].max(v);
        odd[i] |= (v.to_bits() & 0x7f80_0000) + 0x0080_0000;
    }
    if odd.iter().fold(0, |a, &o| a | o) >> 31 != 0 {
        return None;
    }
    let min = lo.iter().fold(f32::INFINITY, |a, &v| a.min(v));
    let max = hi.iter().fold(f32::NEG_INFINITY, |a, &v| a.max(v));
    if min == 0.0 || max == 0.0 {
        return Some(
            values
                .iter()
                .fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), &v| {
                    (a.min(v), b.max(v))
                }),
        );
    }
    Some((min, max))
}

/// What the ray walk touches of a brick, kept apart from its values so that it is dense
/// in memory (two cache lines): per z-slice the saturated-free mask and the scan's free
/// marks side by side.
#[derive(Debug, Clone, Copy, Default)]
#[repr(align(64))]
pub(crate) struct Hot {
    /// `[z][0]`: known and at clamp min; `[z][1]`: marked free in this scan.
    pub words: [[u64; 2]; 8],
}

/// Per brick: the scan's occupied marks and whether it is on the touched list.
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct Marks {
    pub occ: [u64; 8],
    pub touched: bool,
}

/// "No neighbour known" in [`Octree::nbr`].
pub(crate) const NO_BRICK: u32 = u32::MAX;

/// A brick coordinate packed into a u64 for the hash index (21 bits per axis, which holds
/// every brick of a [`super::key::MAX_DEPTH`]-level tree).
#[inline]
pub(crate) fn pack(c: Key) -> u64 {
    const M: u64 = (1 << 21) - 1;
    (c[0] as u64 & M) | (c[1] as u64 & M) << 21 | (c[2] as u64 & M) << 42
}

/// Bit `i` of `v` (below 2^21) at bit `3 i`.
#[inline]
fn spread(v: u64) -> u64 {
    let mut v = v & 0x1f_ffff;
    v = (v | v << 32) & 0x001f_0000_0000_ffff;
    v = (v | v << 16) & 0x001f_0000_ff00_00ff;
    v = (v | v << 8) & 0x100f_00f0_0f00_f00f;
    v = (v | v << 4) & 0x10c3_0c30_c30c_30c3;
    v = (v | v << 2) & 0x1249_2492_4924_9249;
    v
}

/// Local index of a voxel key inside its brick.
#[inline]
pub(crate) fn local_index(k: Key) -> usize {
    ((k[0] & 7) | (k[1] & 7) << 3 | (k[2] & 7) << 6) as usize
}

/// Brick coordinate of a voxel key.
#[inline]
pub(crate) fn brick_coord(k: Key) -> Key {
    [
        k[0] >> BRICK_SHIFT,
        k[1] >> BRICK_SHIFT,
        k[2] >> BRICK_SHIFT,
    ]
}

/// Where a voxel key leads.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum Found {
    Brick(u32),
    /// A pruned node at this depth.
    Leaf {
        value: f32,
        depth: u32,
    },
    /// Nothing known: the deepest existing ancestor's child at this depth is absent.
    Empty {
        depth: u32,
    },
}

/// The octree: inner nodes over 8×8×8 bricks. See the module docs.
#[derive(Debug, Clone)]
pub(crate) struct Octree {
    /// Number of levels: keys lie in `[-2^(depth-1), 2^(depth-1))`; voxels at `depth`.
    pub depth: u32,
    pub root: Slot,
    pub nodes: Vec<Inner>,
    free_nodes: Vec<u32>,
    pub bricks: Vec<Option<Box<Brick>>>,
    free_bricks: Vec<u32>,
    pub index: FxHashMap<u64, u32>,
    /// Per brick id (live or not): the walk's masks and marks.
    pub hot: Vec<Hot>,
    pub marks: Vec<Marks>,
    /// Per brick id: the face neighbours found so far (face `2 * axis + (step > 0)`),
    /// kept symmetric so that freeing a brick can unlink it.
    pub nbr: Vec<[u32; 6]>,
    live_nodes: usize,
    live_bricks: usize,
}

impl Octree {
    pub fn new(depth: u32) -> Octree {
        Octree {
            depth,
            root: Slot::Empty,
            nodes: Vec::new(),
            free_nodes: Vec::new(),
            bricks: Vec::new(),
            free_bricks: Vec::new(),
            index: FxHashMap::default(),
            hot: Vec::new(),
            marks: Vec::new(),
            nbr: Vec::new(),
            live_nodes: 0,
            live_bricks: 0,
        }
    }

    /// Depth of the brick level.
    #[inline]
    pub fn brick_depth(&self) -> u32 {
        self.depth - BRICK_SHIFT
    }

    #[inline]
    pub fn brick(&self, b: u32) -> &Brick {
        self.bricks[b as usize].as_deref().expect("live brick")
    }

    #[inline]
    pub fn brick_mut(&mut self, b: u32) -> &mut Brick {
        self.bricks[b as usize].as_deref_mut().expect("live brick")
    }

    pub fn live_bricks(&self) -> usize {
        self.live_bricks
    }

    pub fn live_nodes(&self) -> usize {
        self.live_nodes
    }

    /// Bytes held by the store (arena capacities, bricks, index). The statistics add the
    /// value arrays up in their own walk; this whole sum is the reference's.
    #[cfg(any(test, feature = "test-support"))]
    pub fn memory_bytes(&self) -> usize {
        self.memory_bytes_but_values()
            + self
                .bricks
                .iter()
                .flatten()
                .map(|b| b.values.capacity() * 4)
                .sum::<usize>()
    }

    /// The store's bytes (`memory_bytes`) without the bricks' value arrays (which a walk that reads
    /// every brick adds up on its way, instead of a second pass over cold bricks).
    pub fn memory_bytes_but_values(&self) -> usize {
        use std::mem::size_of;
        self.nodes.capacity() * size_of::<Inner>()
            + self.free_nodes.capacity() * 4
            + self.bricks.capacity() * size_of::<Option<Box<Brick>>>()
            + self.live_bricks * size_of::<Brick>()
            + self.free_bricks.capacity() * 4
            + self.index.capacity() * (8 + 4 + 1)
            + self.hot.capacity() * size_of::<Hot>()
            + self.marks.capacity() * size_of::<Marks>()
            + self.nbr.capacity() * size_of::<[u32; 6]>()
    }

    /// Child index of key `k` below a node at depth `t` ([keys and
    /// extent](crate::map#keys-and-extent), on the offset key).
    #[inline]
    pub fn child_index(&self, k: Key, t: u32) -> usize {
        let h = half_span(self.depth);
        let bit = self.depth - 1 - t;
        let mut idx = 0;
        for (axis, &c) in k.iter().enumerate() {
            let u = (i64::from(c) + h) as u64;
            idx |= ((u >> bit) & 1) << axis;
        }
        idx as usize
    }

    pub fn slot(&self, parent: u32, pos: u8) -> Slot {
        if parent == ROOT {
            self.root
        } else {
            self.nodes[parent as usize].children[pos as usize]
        }
    }

    pub(super) fn set_slot(&mut self, parent: u32, pos: u8, slot: Slot) {
        if parent == ROOT {
            self.root = slot;
        } else {
            self.nodes[parent as usize].children[pos as usize] = slot;
        }
        match slot {
            Slot::Inner(n) => {
                let node = &mut self.nodes[n as usize];
                node.parent = parent;
                node.pos = pos;
            }
            Slot::Brick(b) => {
                let brick = self.brick_mut(b);
                brick.parent = parent;
                brick.pos = pos;
            }
            Slot::Empty | Slot::Leaf(_) => {}
        }
    }

    pub(super) fn alloc_node(&mut self, children: [Slot; 8], summary: Summary, depth: u32) -> u32 {
        let node = Inner {
            children,
            summary,
            parent: ROOT,
            pos: 0,
            depth: depth as u8,
            dirty: false,
        };
        self.live_nodes += 1;
        if let Some(n) = self.free_nodes.pop() {
            self.nodes[n as usize] = node;
            n
        } else {
            self.nodes.push(node);
            (self.nodes.len() - 1) as u32
        }
    }

    pub(super) fn free_node(&mut self, n: u32) {
        self.live_nodes -= 1;
        self.nodes[n as usize].children = [Slot::Empty; 8];
        self.free_nodes.push(n);
    }

    /// Room for `n` more bricks in the brick tables and the index, so that an update that
    /// creates many grows each of them once instead of doubling them step by step (and
    /// copying them each time).
    pub fn reserve_bricks(&mut self, n: usize) {
        let n = n.saturating_sub(self.free_bricks.len());
        self.bricks.reserve(n);
        self.hot.reserve(n);
        self.marks.reserve(n);
        self.nbr.reserve(n);
        self.index.reserve(n);
    }

    pub(super) fn alloc_brick(&mut self, brick: Brick) -> u32 {
        self.live_bricks += 1;
        let coord = brick.coord;
        let b = if let Some(b) = self.free_bricks.pop() {
            self.bricks[b as usize] = Some(Box::new(brick));
            b
        } else {
            self.bricks.push(Some(Box::new(brick)));
            (self.bricks.len() - 1) as u32
        };
        self.index.insert(pack(coord), b);
        if self.hot.len() <= b as usize {
            self.hot.resize(b as usize + 1, Hot::default());
            self.marks.resize(b as usize + 1, Marks::default());
            self.nbr.resize(b as usize + 1, [NO_BRICK; 6]);
        }
        self.hot[b as usize] = Hot::default();
        self.marks[b as usize] = Marks::default();
        self.nbr[b as usize] = [NO_BRICK; 6];
        b
    }

    /// Records that `b` and `n` share face `face` of `b`.
    #[inline]
    pub fn link(&mut self, b: u32, face: usize, n: u32) {
        self.nbr[b as usize][face] = n;
        self.nbr[n as usize][face ^ 1] = b;
    }

    /// Refreshes a brick's masks and summary (see [`Brick::refresh`]).
    pub fn refresh_brick(&mut self, b: u32, model: &SensorModel) {
        let brick = self.bricks[b as usize].as_deref_mut().expect("live brick");
        brick.refresh(model, &mut self.hot[b as usize]);
    }

    pub(super) fn free_brick(&mut self, b: u32) {
        if let Some(brick) = self.bricks[b as usize].take() {
            for (face, n) in self.nbr[b as usize].into_iter().enumerate() {
                if n != NO_BRICK {
                    self.nbr[n as usize][face ^ 1] = NO_BRICK;
                }
            }
            self.nbr[b as usize] = [NO_BRICK; 6];
            self.index.remove(&pack(brick.coord));
            self.live_bricks -= 1;
            self.free_bricks.push(b);
        }
    }

    /// Finds what holds voxel `k` (which must lie inside the tree).
    #[inline]
    pub fn find(&self, k: Key) -> Found {
        if let Some(&b) = self.index.get(&pack(brick_coord(k))) {
            return Found::Brick(b);
        }
        self.descend(k)
    }

    /// Like [`Self::find`], walking from the root without the hash index.
    pub fn descend(&self, k: Key) -> Found {
        let mut slot = self.root;
        let mut t = 0;
        loop {
            match slot {
                Slot::Empty => return Found::Empty { depth: t },
                Slot::Leaf(value) => return Found::Leaf { value, depth: t },
                Slot::Brick(b) => return Found::Brick(b),
                Slot::Inner(n) => {
                    slot = self.nodes[n as usize].children[self.child_index(k, t)];
                    t += 1;
                }
            }
        }
    }

    /// Returns the brick holding voxel `k`, creating it (and the inner nodes above it) when
    /// absent. A pruned leaf on the way is expanded: its other children keep its value.
    pub fn materialize(&mut self, k: Key, model: &SensorModel) -> u32 {
        if let Some(&b) = self.index.get(&pack(brick_coord(k))) {
            return b;
        }
        self.materialize_absent(k, model)
    }

    /// [`Self::materialize`] when the brick is known not to exist.
    pub fn materialize_absent(&mut self, k: Key, model: &SensorModel) -> u32 {
        let bd = self.brick_depth();
        let mut parent = ROOT;
        let mut pos = 0u8;
        let mut t = 0;
        loop {
            let slot = self.slot(parent, pos);
            if t == bd {
                let mut brick = Brick::new(brick_coord(k), parent, pos);
                let leaf = matches!(slot, Slot::Leaf(_));
                if let Slot::Leaf(v) = slot {
                    brick.values = vec![v; BRICK_VOXELS];
                    brick.known = [u64::MAX; 8];
                }
                let b = self.alloc_brick(brick);
                if leaf {
                    self.refresh_brick(b, model);
                }
                self.set_slot(parent, pos, Slot::Brick(b));
                return b;
            }
            let n = match slot {
                Slot::Inner(n) => n,
                Slot::Empty => {
                    let n = self.alloc_node([Slot::Empty; 8], Summary::NONE, t);
                    self.set_slot(parent, pos, Slot::Inner(n));
                    n
                }
                Slot::Leaf(v) => {
                    let n = self.alloc_node([Slot::Leaf(v); 8], Summary::leaf(v), t);
                    self.set_slot(parent, pos, Slot::Inner(n));
                    n
                }
                Slot::Brick(b) => return b,
            };
            pos = self.child_index(k, t) as u8;
            parent = n;
            t += 1;
        }
    }

    /// Summary of a child slot.
    #[inline]
    pub fn slot_summary(&self, slot: Slot) -> Summary {
        match slot {
            Slot::Empty => Summary::NONE,
            Slot::Leaf(v) => Summary::leaf(v),
            Slot::Inner(n) => self.nodes[n as usize].summary,
            Slot::Brick(b) => self.brick(b).summary,
        }
    }

    /// After the voxels of `bricks` changed and each was refreshed
    /// ([`Self::refresh_brick`]): prunes uniform ones and recomputes summaries and pruning
    /// on every ancestor, deepest first.
    pub fn finish_update(&mut self, bricks: &[u32]) {
        let mut dirty: Vec<Vec<u32>> = vec![Vec::new(); self.depth as usize];
        for &b in bricks {
            let brick = self.brick(b);
            let (parent, pos, s) = (brick.parent, brick.pos, brick.summary);
            if s.full && s.min == s.max {
                self.free_brick(b);
                self.set_slot(parent, pos, Slot::Leaf(s.min));
            }
            self.mark_dirty(parent, &mut dirty);
        }
        for t in (0..dirty.len()).rev() {
            let level = std::mem::take(&mut dirty[t]);
            for n in level {
                self.nodes[n as usize].dirty = false;
                let (parent, pos) = {
                    let node = &self.nodes[n as usize];
                    (node.parent, node.pos)
                };
                if let Some(v) = self.refresh_inner(n) {
                    self.free_node(n);
                    self.set_slot(parent, pos, Slot::Leaf(v));
                }
                self.mark_dirty(parent, &mut dirty);
            }
        }
    }

    fn mark_dirty(&mut self, parent: u32, dirty: &mut [Vec<u32>]) {
        if parent == ROOT {
            return;
        }
        let node = &mut self.nodes[parent as usize];
        if !node.dirty {
            node.dirty = true;
            dirty[node.depth as usize].push(parent);
        }
    }

    /// Recomputes an inner node's summary; returns the value when it must be pruned.
    pub(super) fn refresh_inner(&mut self, n: u32) -> Option<f32> {
        let children = self.nodes[n as usize].children;
        let mut s = Summary {
            full: true,
            ..Summary::NONE
        };
        let mut uniform = match children[0] {
            Slot::Leaf(v) => Some(v),
            _ => None,
        };
        for c in children {
            let cs = self.slot_summary(c);
            s.min = s.min.min(cs.min);
            s.max = s.max.max(cs.max);
            s.full &= cs.full;
            match (c, uniform) {
                (Slot::Leaf(v), Some(u)) if v == u => {}
                _ => uniform = None,
            }
        }
        self.nodes[n as usize].summary = s;
        uniform
    }

    /// Adds one level above the root (the paper's automatic boundary expansion): the old
    /// root's children move one level down, into the inner corner of new depth-1 nodes, so
    /// every key keeps its voxel.
    pub fn grow(&mut self) {
        let old = self.root;
        for node in self.nodes.iter_mut() {
            node.depth += 1;
        }
        let children: [Slot; 8] = match old {
            Slot::Empty => {
                self.depth += 1;
                return;
            }
            Slot::Leaf(v) => [Slot::Leaf(v); 8],
            Slot::Inner(n) => self.nodes[n as usize].children,
            Slot::Brick(_) => unreachable!("a tree is at least 16 levels deep"),
        };
        if let Slot::Inner(n) = old {
            self.free_node(n);
        }
        self.depth += 1;
        let root = self.alloc_node([Slot::Empty; 8], Summary::NONE, 0);
        self.root = Slot::Inner(root);
        for (c, child) in children.into_iter().enumerate() {
            if child == Slot::Empty {
                continue;
            }
            let mid = self.alloc_node([Slot::Empty; 8], Summary::NONE, 1);
            self.set_slot(root, c as u8, Slot::Inner(mid));
            self.set_slot(mid, (c ^ 7) as u8, child);
            self.refresh_inner(mid);
        }
        self.refresh_inner(root);
    }

    /// Sets every voxel of the node at depth `t` containing `k` to `value`, known (used by
    /// the file readers). Summaries are left stale: call [`Self::rebuild_summaries`] after.
    pub fn set_region(&mut self, k: Key, t: u32, value: f32, model: &SensorModel) {
        let bd = self.brick_depth();
        if t >= bd {
            let b = self.materialize(k, model);
            let edge = 1i32 << (self.depth - t);
            let lo = [
                k[0] & 7 & !(edge - 1),
                k[1] & 7 & !(edge - 1),
                k[2] & 7 & !(edge - 1),
            ];
            let brick = self.brick_mut(b);
            for z in lo[2]..lo[2] + edge {
                for y in lo[1]..lo[1] + edge {
                    for x in lo[0]..lo[0] + edge {
                        brick.set((x | y << 3 | z << 6) as usize, value);
                    }
                }
            }
            return;
        }
        // Walk down to depth t, creating inner nodes, then place the leaf.
        let mut parent = ROOT;
        let mut pos = 0u8;
        for d in 0..t {
            let n = match self.slot(parent, pos) {
                Slot::Inner(n) => n,
                Slot::Empty => {
                    let n = self.alloc_node([Slot::Empty; 8], Summary::NONE, d);
                    self.set_slot(parent, pos, Slot::Inner(n));
                    n
                }
                Slot::Leaf(v) => {
                    let n = self.alloc_node([Slot::Leaf(v); 8], Summary::leaf(v), d);
                    self.set_slot(parent, pos, Slot::Inner(n));
                    n
                }
                Slot::Brick(_) => unreachable!("bricks only at brick depth"),
            };
            parent = n;
            pos = self.child_index(k, d) as u8;
        }
        self.drop_subtree(self.slot(parent, pos));
        self.set_slot(parent, pos, Slot::Leaf(value));
    }

    pub(super) fn drop_subtree(&mut self, slot: Slot) {
        match slot {
            Slot::Inner(n) => {
                let children = self.nodes[n as usize].children;
                for c in children {
                    self.drop_subtree(c);
                }
                self.free_node(n);
            }
            Slot::Brick(b) => self.free_brick(b),
            Slot::Empty | Slot::Leaf(_) => {}
        }
    }

    /// Adds a brick made by [`Brick::loaded`] to the arena and the hash index, not yet in
    /// the tree ([`Self::build_sorted`] places it) and without its per-id walk state:
    /// [`Self::add_walk_state`] adds that for every such brick at once.
    pub fn add_unplaced_brick(&mut self, brick: Brick) -> u32 {
        let b = self.bricks.len() as u32;
        self.index.insert(pack(brick.coord), b);
        self.bricks.push(Some(Box::new(brick)));
        self.live_bricks += 1;
        b
    }

    /// After [`Self::add_unplaced_brick`]: sizes the per-id walk state (masks, marks,
    /// neighbours) to every brick, in one allocation each, and sets the walk masks of the
    /// bricks in `masks` (those of the others are zero).
    pub fn add_walk_state(&mut self, masks: impl IntoIterator<Item = (u32, Hot)>) {
        let n = self.bricks.len();
        if self.hot.len() < n {
            self.hot.resize(n, Hot::default());
            self.marks.resize(n, Marks::default());
            self.nbr.resize(n, [NO_BRICK; 6]);
        }
        for (b, hot) in masks {
            if let Some(h) = self.hot.get_mut(b as usize) {
                *h = hot;
            }
        }
    }

    /// Morton code of a brick coordinate (which must lie inside the tree): three bits per
    /// level below the root, the child index at depth `t` in bits `3 (B - 1 - t)` to
    /// `3 (B - 1 - t) + 2`, `B` the brick depth ([`Self::child_index`]'s order). Codes
    /// increase in the tree's depth-first child order.
    pub fn brick_morton(&self, c: Key) -> u64 {
        let lim = 1i64 << (self.brick_depth() - 1);
        let [x, y, z] = c.map(|v| spread((i64::from(v) + lim) as u64));
        x | y << 1 | z << 2
    }

    /// Builds the tree bottom-up from `items` in depth-first child order: each is a node's
    /// Morton code (of its lowest brick, [`Self::brick_morton`]), its depth (1 to the brick
    /// depth, or 0 for a root alone), what goes in its slot (a [`Slot::Leaf`], or at brick
    /// depth a [`Slot::Brick`] from [`Self::add_unplaced_brick`]) and that slot's summary.
    /// Inner nodes are made along the path to each item and summarized when the walk leaves
    /// them, from their children's summaries in child order; one whose children are eight
    /// equal leaves is pruned. The tree ends as [`Self::rebuild_summaries`] would leave it,
    /// and no brick is read (they are cold in the cache by now).
    ///
    /// The tree must be empty, and the items' regions disjoint and increasing (the caller
    /// checks): a violation gives a wrong tree, never a panic.
    pub fn build_sorted(&mut self, items: impl IntoIterator<Item = (u64, u32, Slot, Summary)>) {
        let bd = self.brick_depth();
        let child = |m: u64, t: u32| (m >> (3 * (bd - 1 - t)) & 7) as u8;
        // path[t]: the open node at depth t, and its children's summaries so far.
        let mut path: Vec<(u32, Folded)> = Vec::with_capacity(bd as usize);
        let mut prev: Option<u64> = None;
        for (m, t, slot, summary) in items {
            let t = t.min(bd);
            // The nodes above the first level where this path leaves the previous one stay.
            let keep = match prev.map(|p| p ^ m) {
                None => 0,
                Some(0) => path.len(),
                Some(x) => bd.saturating_sub((63 - x.leading_zeros()) / 3) as usize,
            };
            while path.len() > keep.min(t as usize) {
                self.close_last(&mut path);
            }
            while path.len() < t as usize {
                let d = path.len() as u32;
                let n = self.alloc_node([Slot::Empty; 8], Summary::NONE, d);
                match path.last() {
                    None => self.set_slot(ROOT, 0, Slot::Inner(n)),
                    Some(&(p, _)) => self.set_slot(p, child(m, d - 1), Slot::Inner(n)),
                }
                path.push((n, Folded::default()));
            }
            match path.last_mut() {
                Some((p, folded)) if t > 0 => {
                    folded.add(summary);
                    let p = *p;
                    self.set_slot(p, child(m, t - 1), slot);
                }
                _ => self.set_slot(ROOT, 0, slot),
            }
            prev = Some(m);
        }
        while !path.is_empty() {
            self.close_last(&mut path);
        }
    }

    /// Closes the deepest open node of [`Self::build_sorted`]'s path: sets its summary as
    /// [`Self::refresh_inner`] would, or prunes it into a leaf when its children are eight
    /// equal leaves, and adds what stands in its slot to its parent's summary.
    fn close_last(&mut self, path: &mut Vec<(u32, Folded)>) {
        let Some((n, folded)) = path.pop() else {
            return;
        };
        let node = &mut self.nodes[n as usize];
        let mut s = folded.summary;
        s.full = folded.full == 8;
        let uniform = match node.children[0] {
            Slot::Leaf(u)
                if node
                    .children
                    .iter()
                    .all(|&c| matches!(c, Slot::Leaf(v) if v == u)) =>
            {
                Some(u)
            }
            _ => None,
        };
        let (parent, pos) = (node.parent, node.pos);
        if let Some(v) = uniform {
            self.free_node(n);
            self.set_slot(parent, pos, Slot::Leaf(v));
            s = Summary::leaf(v);
        } else {
            node.summary = s;
        }
        if let Some((_, up)) = path.last_mut() {
            up.add(s);
        }
    }

    /// Recomputes every summary and prunes everything prunable (after bulk loading).
    pub fn rebuild_summaries(&mut self, model: &SensorModel) {
        let root = self.rebuild(self.root, model);
        self.set_slot(ROOT, 0, root);
    }

    /// Post-order rebuild of one subtree; returns what should stand in its slot.
    fn rebuild(&mut self, slot: Slot, model: &SensorModel) -> Slot {
        match slot {
            Slot::Empty | Slot::Leaf(_) => slot,
            Slot::Brick(b) => {
                self.refresh_brick(b, model);
                let brick = self.brick(b);
                let s = brick.summary;
                if brick.known == [0; 8] {
                    self.free_brick(b);
                    Slot::Empty
                } else if s.full && s.min == s.max {
                    self.free_brick(b);
                    Slot::Leaf(s.min)
                } else {
                    slot
                }
            }
            Slot::Inner(n) => {
                for pos in 0..8u8 {
                    let c = self.nodes[n as usize].children[pos as usize];
                    let c2 = self.rebuild(c, model);
                    self.set_slot(n, pos, c2);
                }
                if self.nodes[n as usize].children == [Slot::Empty; 8] {
                    self.free_node(n);
                    return Slot::Empty;
                }
                match self.refresh_inner(n) {
                    Some(v) => {
                        self.free_node(n);
                        Slot::Leaf(v)
                    }
                    None => slot,
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The Morton code's child indices are those of [`Octree::child_index`] at every depth,
    /// at the tree's corners and at random brick coordinates, for 16 to 24 levels.
    #[test]
    fn brick_codes_hold_the_child_indices() {
        let mut s = 0x9e37_79b9_7f4a_7c15u64;
        for depth in 16..=24 {
            let tree = Octree::new(depth);
            let bd = tree.brick_depth();
            let lim = 1i64 << (bd - 1);
            let mut coords = vec![[-lim as i32; 3], [(lim - 1) as i32; 3], [0; 3], [-1; 3]];
            for _ in 0..200 {
                coords.push(std::array::from_fn(|_| {
                    s = s
                        .wrapping_mul(6364136223846793005)
                        .wrapping_add(1442695040888963407);
                    ((s >> 11) % (2 * lim as u64)) as i64 as i32 - lim as i32
                }));
            }
            for c in coords {
                let m = tree.brick_morton(c);
                let key = c.map(|v| v << BRICK_SHIFT);
                for t in 0..bd {
                    let child = (m >> (3 * (bd - 1 - t)) & 7) as usize;
                    assert_eq!(
                        child,
                        tree.child_index(key, t),
                        "{depth} levels, {c:?}, depth {t}"
                    );
                }
                assert!(m >> (3 * bd) == 0, "{depth} levels, {c:?}: code {m:#x}");
            }
        }
    }
}
