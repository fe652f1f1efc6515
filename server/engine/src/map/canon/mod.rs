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

mod brick;
mod survey;

#[cfg(test)]
pub(crate) use brick::uniform;
pub(crate) use brick::{ot_record, BrickCanon};
pub(crate) use survey::{cutoff_from, KeptOt, PutOff, Spliced, Survey};

use super::key::{child_offset, half_span};
use super::tree::{Brick, Octree, Slot, Summary};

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
                canon.fill_exact(brick);
                canon.walk(0, 0, t, lo, edge, v)
            }
        }
    }
}
