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

mod brick;
mod build;
mod summary;

use brick::spread;
pub(crate) use brick::{brick_coord, local_index, pack, Brick, BrickUpdate, Hot, Marks, NO_BRICK};
use summary::Folded;
pub(crate) use summary::{extremes, Summary};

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

#[derive(Debug, Clone)]
pub(crate) struct Inner {
    pub children: [Slot; 8],
    pub summary: Summary,
    pub parent: u32,
    pub pos: u8,
    pub depth: u8,
    pub dirty: bool,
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
