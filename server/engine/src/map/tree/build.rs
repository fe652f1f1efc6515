//! Growing and building the tree: the root raised one level, regions set at once, bricks
//! added whole, a tree built from sorted bricks, and every summary rebuilt.

use super::*;

impl Octree {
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

    pub(in crate::map) fn drop_subtree(&mut self, slot: Slot) {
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
