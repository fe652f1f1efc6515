//! Queries ([map docs](crate::map#per-node-summaries-and-box-queries)): box state by divide and
//! conquer, node lookup at any depth, ray casts, leaf iteration and statistics.
//!
//! Boxes are given by their min and max corners in world metres. A voxel takes part when its
//! cube overlaps the box's interior (touching a face is not enough); on an axis where
//! `min == max` the box selects the voxels containing that coordinate.

use std::num::NonZeroUsize;
use std::ops::ControlFlow;

use super::canon::{CanonNode, CanonVisit, Survey};
use super::insert::Walk;
use super::key::{child_offset, half_span, in_tree, Key, MAX_DEPTH};
use super::tree::{Octree, Slot, Summary};
use super::{MapError, OccupancyMap};

/// The answer of a box query.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum BoxState {
    /// Some voxel in the box is occupied.
    Occupied,
    /// No voxel is occupied, and some is unknown.
    Unknown,
    /// Every voxel in the box is known and free.
    Free,
}

/// One node of the canonical (OctoMap) tree.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NodeInfo {
    /// Depth: 0 is the root, [`OccupancyMap::depth`] a single voxel.
    pub depth: u32,
    /// Lowest voxel key inside the node.
    pub key_min: Key,
    /// Edge length in voxels (`2^(tree depth - depth)`).
    pub edge_voxels: u64,
    /// Log-odds: a leaf's own value, an inner node's max over its children.
    pub logodds: f32,
    /// Whether the node has no children (a voxel or a pruned block).
    pub is_leaf: bool,
}

/// A leaf reported by [`OccupancyMap::visit_leaves`] and [`OccupancyMap::visit_leaves_from`].
pub type LeafInfo = NodeInfo;

/// What a ray cast found.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum RayHit {
    /// The first occupied voxel on the ray; `distance_m` to its centre from the origin.
    Occupied {
        key: Key,
        centre_m: [f64; 3],
        distance_m: f64,
    },
    /// An unknown voxel came first (only when unknown space is not ignored).
    Unknown {
        key: Key,
        centre_m: [f64; 3],
        distance_m: f64,
    },
    /// Nothing occupied within the range.
    Clear,
}

/// Size and shape of a map.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MapStats {
    pub resolution_m: f64,
    /// Tree levels (16 = OctoMap's).
    pub depth: u32,
    /// Nodes of the canonical OctoMap tree (as OctoMap's `size()`).
    pub nodes: u64,
    /// Leaves of the canonical tree (as OctoMap's `getNumLeafNodes()`).
    pub leaves: u64,
    /// Leaves that are occupied.
    pub occupied_leaves: u64,
    /// Bytes Canopy holds for the map.
    pub memory_bytes: u64,
    /// Inner nodes above brick level, and bricks, actually stored.
    pub stored_inner_nodes: u64,
    pub stored_bricks: u64,
    /// Bounds of the known space, metres (`None` for an empty map).
    pub bounds_m: Option<([f64; 3], [f64; 3])>,
}

/// A node of the canonical tree, as stored: a slot, or a sub-cube of a brick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum NodeRef {
    Slot(Slot),
    /// `edge` voxels wide (4, 2 or 1) at local offset `lo` of brick `brick`.
    Sub {
        brick: u32,
        lo: [u8; 3],
        edge: u8,
    },
}

impl Octree {
    /// Summary of a brick sub-cube, from the masks: per z-slice, the sub-cube's bits, and
    /// each known voxel's value found by its rank.
    pub(crate) fn sub_summary(&self, brick: u32, lo: [u8; 3], edge: u8) -> Summary {
        let b = self.brick(brick);
        if edge == 8 {
            return b.summary;
        }
        if edge == 1 {
            let i = usize::from(lo[0]) | usize::from(lo[1]) << 3 | usize::from(lo[2]) << 6;
            return match b.value(i) {
                Some(v) => Summary {
                    min: v,
                    max: v,
                    full: true,
                },
                None => Summary::NONE,
            };
        }
        let e = u32::from(edge);
        let row = ((1u64 << e) - 1) << lo[0];
        let mut mask = 0u64;
        for y in u32::from(lo[1])..u32::from(lo[1]) + e {
            mask |= row << (8 * y);
        }
        let mut s = Summary {
            full: true,
            ..Summary::NONE
        };
        let z0 = usize::from(lo[2]);
        let mut base: usize = b.known[..z0].iter().map(|k| k.count_ones() as usize).sum();
        for z in z0..z0 + usize::from(edge) {
            let known = b.known[z];
            let mut bits = known & mask;
            s.full &= bits == mask;
            while bits != 0 {
                let bit = bits.trailing_zeros();
                bits &= bits - 1;
                let v = b.values[base + (known & ((1u64 << bit) - 1)).count_ones() as usize];
                s.min = s.min.min(v);
                s.max = s.max.max(v);
            }
            base += known.count_ones() as usize;
        }
        s
    }

    /// Summary of a canonical node (`min > max` when nothing is known).
    pub(crate) fn node_summary(&self, n: NodeRef) -> Summary {
        match n {
            NodeRef::Slot(s) => self.slot_summary(s),
            NodeRef::Sub { brick, lo, edge } => self.sub_summary(brick, lo, edge),
        }
    }

    /// Children of a canonical node, `None` where absent. A leaf has none.
    pub(crate) fn node_children(&self, n: NodeRef) -> Option<[Option<NodeRef>; 8]> {
        let sub = |brick: u32, lo: [u8; 3], edge: u8| -> Option<[Option<NodeRef>; 8]> {
            let half = edge / 2;
            let mut out = [None; 8];
            for (i, o) in out.iter_mut().enumerate() {
                let off = child_offset(i);
                let clo = [
                    lo[0] + off[0] as u8 * half,
                    lo[1] + off[1] as u8 * half,
                    lo[2] + off[2] as u8 * half,
                ];
                let s = self.sub_summary(brick, clo, half);
                if s.min <= s.max {
                    *o = Some(NodeRef::Sub {
                        brick,
                        lo: clo,
                        edge: half,
                    });
                }
            }
            Some(out)
        };
        match n {
            NodeRef::Slot(Slot::Empty | Slot::Leaf(_)) => None,
            NodeRef::Slot(Slot::Inner(i)) => {
                let c = self.nodes[i as usize].children;
                Some(c.map(|s| (s != Slot::Empty).then_some(NodeRef::Slot(s))))
            }
            // Stored bricks are never uniform (those are pruned into leaves).
            NodeRef::Slot(Slot::Brick(b)) => sub(b, [0; 3], 8),
            NodeRef::Sub { edge: 1, .. } => None,
            NodeRef::Sub { brick, lo, edge } => {
                let s = self.sub_summary(brick, lo, edge);
                if s.full && s.min == s.max {
                    None
                } else {
                    sub(brick, lo, edge)
                }
            }
        }
    }
}

fn check_box(min: [f64; 3], max: [f64; 3]) -> Result<(), MapError> {
    const MIN: [&str; 3] = ["min.x", "min.y", "min.z"];
    const MAX: [&str; 3] = ["max.x", "max.y", "max.z"];
    for i in 0..3 {
        if !min[i].is_finite() {
            return Err(MapError::NonFinite {
                field: MIN[i],
                value: min[i],
            });
        }
        if !max[i].is_finite() {
            return Err(MapError::NonFinite {
                field: MAX[i],
                value: max[i],
            });
        }
        if min[i] > max[i] {
            return Err(MapError::InvertedBox {
                axis: ['x', 'y', 'z'][i],
                min: min[i],
                max: max[i],
            });
        }
    }
    Ok(())
}

/// How a ray or a plan treats space the map has never observed (and space outside the map).
///
/// Moving through unknown space is optimistic: an obstacle no scan has seen may be there. The
/// default is the conservative choice.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum UnknownSpace {
    /// Unknown space blocks like an obstacle: a ray stops there, a plan uses only known free
    /// space. The default.
    #[default]
    Blocked,
    /// Unknown space is passed through: only occupied space stops a ray or blocks a plan.
    Traversable,
}

impl OccupancyMap {
    /// Inclusive key range of the voxels a metric box selects (see the module docs).
    ///
    /// Errors: a non-finite coordinate or an inverted box.
    pub fn box_keys(&self, min: [f64; 3], max: [f64; 3]) -> Result<([i64; 3], [i64; 3]), MapError> {
        check_box(min, max)?;
        let mut lo = [0i64; 3];
        let mut hi = [0i64; 3];
        for i in 0..3 {
            lo[i] = self.grid.box_lo(min[i]);
            hi[i] = if min[i] == max[i] {
                lo[i]
            } else {
                self.grid.box_hi(max[i]).max(lo[i])
            };
        }
        Ok((lo, hi))
    }

    /// State of the box `[min, max]` (world metres): occupied if any voxel overlapping its
    /// interior is occupied, else unknown if any is unknown, else free.
    ///
    /// Errors: a non-finite coordinate or an inverted box (`min > max` on an axis).
    pub fn query_box(&self, min: [f64; 3], max: [f64; 3]) -> Result<BoxState, MapError> {
        let (lo, hi) = self.box_keys(min, max)?;
        Ok(self.query_keys(lo, hi))
    }

    /// [`Self::query_box`] over an inclusive key range.
    pub fn query_keys(&self, lo: [i64; 3], hi: [i64; 3]) -> BoxState {
        let h = half_span(self.store.depth);
        let mut outside = false;
        let mut clo = lo;
        let mut chi = hi;
        for i in 0..3 {
            if hi[i] < -h || lo[i] >= h {
                return BoxState::Unknown;
            }
            outside |= lo[i] < -h || hi[i] >= h;
            clo[i] = lo[i].max(-h);
            chi[i] = hi[i].min(h - 1);
        }
        let r = self.query_slot(self.store.root, 0, [-h; 3], clo, chi, !outside);
        if outside && r == BoxState::Free {
            BoxState::Unknown
        } else {
            r
        }
    }

    /// `need_unknown`: whether finding an unknown voxel still matters (it stops mattering
    /// once one was found: then only an occupied voxel can change the answer, so subtrees
    /// whose max is below the threshold are skipped without a look).
    fn query_slot(
        &self,
        slot: Slot,
        t: u32,
        node_lo: [i64; 3],
        lo: [i64; 3],
        hi: [i64; 3],
        need_unknown: bool,
    ) -> BoxState {
        let thr = self.model.occupancy_threshold;
        match slot {
            Slot::Empty => BoxState::Unknown,
            Slot::Leaf(v) => {
                if v >= thr {
                    BoxState::Occupied
                } else {
                    BoxState::Free
                }
            }
            Slot::Brick(b) => {
                let s = self.store.brick(b).summary;
                if !need_unknown && s.max < thr {
                    return BoxState::Free;
                }
                self.query_brick(b, node_lo, lo, hi)
            }
            Slot::Inner(n) => {
                let node = &self.store.nodes[n as usize];
                let s = node.summary;
                if s.max < thr && (s.full || !need_unknown) {
                    return BoxState::Free;
                }
                if s.full && s.min >= thr {
                    return BoxState::Occupied;
                }
                let shift = self.store.depth - t;
                let edge = 1i64 << shift;
                let inside = (0..3).all(|i| lo[i] <= node_lo[i] && node_lo[i] + edge - 1 <= hi[i]);
                if inside {
                    return if s.max >= thr {
                        BoxState::Occupied
                    } else if !s.full {
                        BoxState::Unknown
                    } else {
                        BoxState::Free
                    };
                }
                // Only the children the box reaches: per axis, the halves from the one
                // holding the box's low end to the one holding its high end.
                let half = edge / 2;
                let range = |i: usize| -> (usize, usize) {
                    let mid = node_lo[i] + half;
                    (usize::from(lo[i] >= mid), usize::from(hi[i] >= mid))
                };
                let (rx, ry, rz) = (range(0), range(1), range(2));
                let mut result = BoxState::Free;
                for z in rz.0..=rz.1 {
                    for y in ry.0..=ry.1 {
                        for x in rx.0..=rx.1 {
                            let c = x | y << 1 | z << 2;
                            let clo = [
                                node_lo[0] + x as i64 * half,
                                node_lo[1] + y as i64 * half,
                                node_lo[2] + z as i64 * half,
                            ];
                            let need = need_unknown && result == BoxState::Free;
                            match self.query_slot(node.children[c], t + 1, clo, lo, hi, need) {
                                BoxState::Occupied => return BoxState::Occupied,
                                BoxState::Unknown => result = BoxState::Unknown,
                                BoxState::Free => {}
                            }
                        }
                    }
                }
                result
            }
        }
    }

    /// A brick against a key range, with one mask per z-slice.
    fn query_brick(&self, b: u32, node_lo: [i64; 3], lo: [i64; 3], hi: [i64; 3]) -> BoxState {
        let brick = self.store.brick(b);
        let thr = self.model.occupancy_threshold;
        let s = brick.summary;
        if s.full && s.max < thr {
            return BoxState::Free;
        }
        let l = |i: usize| (lo[i] - node_lo[i]).clamp(0, 7) as u32;
        let u = |i: usize| (hi[i] - node_lo[i]).clamp(0, 7) as u32;
        let (x0, x1, y0, y1, z0, z1) = (l(0), u(0), l(1), u(1), l(2), u(2));
        let row = ((1u64 << (x1 + 1)) - 1) & !((1u64 << x0) - 1);
        let rows = if y1 == 7 {
            u64::MAX
        } else {
            (1u64 << (8 * (y1 + 1))) - 1
        } & !((1u64 << (8 * y0)) - 1);
        let mask = row.wrapping_mul(0x0101_0101_0101_0101) & rows;
        let mut unknown = false;
        for z in z0 as usize..=z1 as usize {
            if brick.occ[z] & mask != 0 {
                return BoxState::Occupied;
            }
            unknown |= !brick.known[z] & mask != 0;
        }
        if unknown {
            BoxState::Unknown
        } else {
            BoxState::Free
        }
    }

    /// The node at `depth` holding the point (OctoMap `search`): a pruned leaf above that
    /// depth answers for it; `None` where nothing is known. `depth` 0 means voxel level.
    pub fn search(&self, point_m: [f64; 3], depth: u32) -> Result<Option<NodeInfo>, MapError> {
        let d = self.store.depth;
        if depth > d {
            return Err(MapError::InvalidDepth {
                depth,
                tree_depth: d,
            });
        }
        let depth = if depth == 0 { d } else { depth };
        for (i, &c) in point_m.iter().enumerate() {
            if !c.is_finite() {
                return Err(MapError::NonFinite {
                    field: ["point.x", "point.y", "point.z"][i],
                    value: c,
                });
            }
        }
        let Some(k) = (|| {
            Some([
                self.grid.key_axis(point_m[0])?,
                self.grid.key_axis(point_m[1])?,
                self.grid.key_axis(point_m[2])?,
            ])
        })() else {
            return Ok(None);
        };
        if !in_tree(k, d) {
            return Ok(None);
        }
        Ok(self.search_key(k, depth))
    }

    /// [`Self::search`] by key (inside the tree).
    pub fn search_key(&self, k: Key, depth: u32) -> Option<NodeInfo> {
        let d = self.store.depth;
        let mut node = NodeRef::Slot(self.store.root);
        let h = half_span(d);
        let mut t = 0;
        loop {
            let s = self.store.node_summary(node);
            if s.min > s.max {
                return None;
            }
            let children = self.store.node_children(node);
            let edge = 1u64 << (d - t);
            if t == depth || children.is_none() {
                let key_min =
                    k.map(|c| (((i64::from(c) + h) as u64 / edge * edge) as i64 - h) as i32);
                return Some(NodeInfo {
                    depth: t,
                    key_min,
                    edge_voxels: edge,
                    logodds: s.max,
                    is_leaf: children.is_none(),
                });
            }
            let idx = self.store.child_index(k, t);
            node = children.and_then(|c| c[idx])?;
            t += 1;
        }
    }

    /// Log-odds of the voxel holding the point, `None` if unknown or outside the map.
    pub fn logodds_at(&self, point_m: [f64; 3]) -> Result<Option<f32>, MapError> {
        for (i, &c) in point_m.iter().enumerate() {
            if !c.is_finite() {
                return Err(MapError::NonFinite {
                    field: ["point.x", "point.y", "point.z"][i],
                    value: c,
                });
            }
        }
        let k = [0, 1, 2].map(|i| self.grid.key_axis(point_m[i]));
        Ok(match k {
            [Some(x), Some(y), Some(z)] => self.voxel_logodds([x, y, z]),
            _ => None,
        })
    }

    /// Log-odds of one voxel by key, `None` if unknown or outside the tree. The fast point
    /// lookup: one walk down the stored nodes, no canonical-tree bookkeeping.
    pub fn voxel_logodds(&self, k: Key) -> Option<f32> {
        if !in_tree(k, self.store.depth) {
            return None;
        }
        match self.store.find(k) {
            super::tree::Found::Brick(b) => self.store.brick(b).value(super::tree::local_index(k)),
            super::tree::Found::Leaf { value, .. } => Some(value),
            super::tree::Found::Empty { .. } => None,
        }
    }

    /// Casts a ray from `origin_m` along `direction` and reports the first occupied voxel
    /// within `max_range_m` (OctoMap `castRay`). Unknown voxels stop the ray
    /// ([`UnknownSpace::Blocked`]) or are walked through ([`UnknownSpace::Traversable`],
    /// OctoMap's `ignoreUnknownCells`). The origin's own voxel is checked first.
    pub fn cast_ray(
        &self,
        origin_m: [f32; 3],
        direction: [f32; 3],
        max_range_m: f64,
        unknown: UnknownSpace,
    ) -> Result<RayHit, MapError> {
        for i in 0..3 {
            for (field, v) in [
                (["origin.x", "origin.y", "origin.z"][i], origin_m[i]),
                (
                    ["direction.x", "direction.y", "direction.z"][i],
                    direction[i],
                ),
            ] {
                if !v.is_finite() {
                    return Err(MapError::NonFinite {
                        field,
                        value: f64::from(v),
                    });
                }
            }
        }
        if !(max_range_m > 0.0 && max_range_m.is_finite()) {
            return Err(MapError::InvalidMaxRange(max_range_m));
        }
        let n = f64::from(direction[0])
            .hypot(f64::from(direction[1]))
            .hypot(f64::from(direction[2]));
        if n == 0.0 {
            return Err(MapError::ZeroDirection);
        }
        let end = [0, 1, 2]
            .map(|i| (f64::from(origin_m[i]) + f64::from(direction[i]) / n * max_range_m) as f32);
        let d = self.store.depth;
        let limit_m = self.resolution_m() * half_span(super::key::MAX_DEPTH) as f64;
        let ko = self.grid.key(origin_m).ok_or(MapError::OutOfBounds {
            field: "origin",
            limit_m,
        })?;
        let ke = self.grid.key(end).unwrap_or(ko);
        let origin64 = origin_m.map(f64::from);
        let report = |k: Key| -> Option<RayHit> {
            let centre_m = self.grid.centre(k);
            let distance_m = ((centre_m[0] - origin64[0]).powi(2)
                + (centre_m[1] - origin64[1]).powi(2)
                + (centre_m[2] - origin64[2]).powi(2))
            .sqrt();
            let known = if in_tree(k, d) {
                self.search_key(k, d)
            } else {
                None
            };
            match known {
                Some(n) if self.model.is_occupied(n.logodds) => Some(RayHit::Occupied {
                    key: k,
                    centre_m,
                    distance_m,
                }),
                None if unknown == UnknownSpace::Blocked => Some(RayHit::Unknown {
                    key: k,
                    centre_m,
                    distance_m,
                }),
                _ => None,
            }
        };
        if let Some(hit) = report(ko) {
            return Ok(hit);
        }
        if ko == ke {
            return Ok(RayHit::Clear);
        }
        let mut walk = Walk::new(self.resolution_m(), origin_m, end, ko, ke);
        loop {
            let more = walk.advance();
            if walk.k == ke || more {
                if let Some(hit) = report(walk.k) {
                    return Ok(hit);
                }
            }
            if !more || !in_tree(walk.k, d) {
                return Ok(RayHit::Clear);
            }
        }
    }

    /// Calls `f` for every leaf overlapping the box (see the module docs), in depth-first
    /// child order. Nodes at `max_depth` (if given) are reported as leaves, with the max of
    /// their children as value.
    ///
    /// Errors: a non-finite coordinate or an inverted box.
    pub fn visit_leaves(
        &self,
        min: [f64; 3],
        max: [f64; 3],
        max_depth: Option<u32>,
        f: impl FnMut(&LeafInfo),
    ) -> Result<(), MapError> {
        self.visit_leaves_from(min, max, max_depth, None, NonZeroUsize::MAX, f)
            .map(|_| ())
    }

    /// [`Self::visit_leaves`] in parts: calls `f` for at most `budget` leaves, from `cursor`
    /// on (`None`: from the first leaf), and returns where the next part starts, or `None`
    /// when no leaf is left. Parts walked one after another on an unchanged map report
    /// exactly the leaves of one [`Self::visit_leaves`] call, in its order.
    ///
    /// The cursor is a position in the depth-first child order, not a reference into the
    /// tree, so it stays valid while the map changes (frames, pruning, growth past 16
    /// levels, even a reset or import): a part walked after changes reports the leaves of
    /// the map as it is then, from that position on. A leaf that now straddles the position
    /// (say, pruned from voxels that were partly reported) is reported whole.
    ///
    /// Errors: a non-finite coordinate or an inverted box.
    pub fn visit_leaves_from(
        &self,
        min: [f64; 3],
        max: [f64; 3],
        max_depth: Option<u32>,
        cursor: Option<LeafCursor>,
        budget: NonZeroUsize,
        f: impl FnMut(&LeafInfo),
    ) -> Result<Option<LeafCursor>, MapError> {
        let (lo, hi) = self.box_keys(min, max)?;
        let d = self.store.depth;
        let mut walk = LeafWalk {
            lo,
            hi,
            max_depth: max_depth.unwrap_or(d).min(d),
            resume: cursor.map(|c| c.0),
            left: budget.get(),
            last_max: None,
            f,
        };
        Ok(match self.store.walk_canonical(&mut walk) {
            ControlFlow::Continue(()) => None,
            // Stopped at a leaf past the budget, so at least one leaf was reported.
            ControlFlow::Break(()) => walk.last_max.map(|k| LeafCursor(position(k) + 1)),
        })
    }

    /// Node and leaf counts of the canonical tree, memory and bounds: [`Self::survey`]'s.
    pub fn stats(&self) -> MapStats {
        self.survey().stats()
    }

    /// Walks the whole canonical tree once, for [`MapSurvey::stats`] and for writing the
    /// map as an OctoMap file without another walk to count ([`MapSurvey::write_ot`],
    /// [`MapSurvey::write_bt`]). The tree above brick level is walked on this thread, each
    /// brick taken whole from its one-pass derivation (`map::canon`), the bricks shared
    /// out on the map's threads ([`Self::set_threads`]).
    pub fn survey(&self) -> MapSurvey<'_> {
        MapSurvey {
            map: self,
            survey: self.store.survey(&self.model, self.threads, false),
        }
    }

    /// [`Self::survey`] for a caller that writes one `.ot` file next: the same walk also
    /// derives each brick's `.ot` records and keeps them (about the body's size in
    /// memory), so that [`MapSurvey::write_ot`] only copies them out instead of deriving
    /// every brick again. `build-map` writing `.ot` takes this; a server's export, which
    /// must not hold a body whole, takes [`Self::survey`].
    pub fn survey_for_ot(&self) -> MapSurvey<'_> {
        MapSurvey {
            map: self,
            survey: self.store.survey(&self.model, self.threads, true),
        }
    }
}

/// A map's canonical tree walked once ([`OccupancyMap::survey`]): its statistics, and what
/// writing it as a file needs to know first (the `.ot` node count, the `.bt` cutoff). It
/// holds the map borrowed, so the map cannot change before it is written.
#[derive(Debug)]
pub struct MapSurvey<'a> {
    pub(crate) map: &'a OccupancyMap,
    pub(crate) survey: Survey<'a>,
}

impl MapSurvey<'_> {
    /// The map's statistics, as [`OccupancyMap::stats`] gives them.
    pub fn stats(&self) -> MapStats {
        let (map, t) = (self.map, &self.survey);
        let res = map.resolution_m();
        MapStats {
            resolution_m: res,
            depth: map.store.depth,
            nodes: t.nodes,
            leaves: t.leaves,
            occupied_leaves: t.occupied,
            memory_bytes: (map.store.memory_bytes_but_values()
                + t.values_bytes
                + std::mem::size_of::<OccupancyMap>()) as u64,
            stored_inner_nodes: map.store.live_nodes() as u64,
            stored_bricks: map.store.live_bricks() as u64,
            bounds_m: (t.leaves > 0).then(|| {
                (
                    t.bmin.map(|k| k as f64 * res),
                    t.bmax.map(|k| k as f64 * res),
                )
            }),
        }
    }
}

/// Where a leaf walk in parts ([`OccupancyMap::visit_leaves_from`]) goes on.
///
/// A position in the depth-first child order of the deepest tree Canopy builds (the Morton
/// order of keys), which orders the leaves of a tree of any depth as that tree's own walk
/// does: a tree grown by a level keeps its old nodes in the same order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct LeafCursor(u128);

#[cfg(any(test, feature = "test-support"))]
impl LeafCursor {
    /// The position in the depth-first child order.
    pub(crate) fn position(self) -> u128 {
        self.0
    }

    /// The cursor at a position.
    pub(crate) fn at_position(p: u128) -> LeafCursor {
        LeafCursor(p)
    }
}

/// Position of a key in the depth-first child order of a [`MAX_DEPTH`]-level tree: the
/// offset key's bits interleaved, x lowest (as child indices are), most significant level
/// first.
pub(crate) fn position(k: Key) -> u128 {
    let h = half_span(MAX_DEPTH);
    let spread = |c: i32| -> u128 {
        // In [0, 2^24): the low 21 bits spread by the usual magic masks, then the top 3.
        let u = (i64::from(c) + h) as u64;
        let mut x = u & 0x1f_ffff;
        x = (x | x << 32) & 0x1f_0000_0000_ffff;
        x = (x | x << 16) & 0x1f_0000_ff00_00ff;
        x = (x | x << 8) & 0x100f_00f0_0f00_f00f;
        x = (x | x << 4) & 0x10c3_0c30_c30c_30c3;
        x = (x | x << 2) & 0x1249_2492_4924_9249;
        let top = u >> 21;
        let top = (top & 1) | (top >> 1 & 1) << 3 | (top >> 2 & 1) << 6;
        u128::from(x) | u128::from(top) << 63
    };
    spread(k[0]) | spread(k[1]) << 1 | spread(k[2]) << 2
}

/// The state of one [`OccupancyMap::visit_leaves_from`] walk.
struct LeafWalk<F> {
    /// The box, an inclusive key range.
    lo: [i64; 3],
    hi: [i64; 3],
    max_depth: u32,
    /// Nodes wholly before this position are skipped; `None` once the walk has passed it
    /// (every later node lies after it).
    resume: Option<u128>,
    /// Leaves still to report.
    left: usize,
    /// Max corner of the last leaf reported.
    last_max: Option<Key>,
    f: F,
}

impl<F: FnMut(&LeafInfo)> CanonVisit for LeafWalk<F> {
    /// Reports the node if it is a leaf (or at the cut depth) overlapping the box and not
    /// before the cursor; enters it otherwise. Breaks at the first leaf past the budget.
    fn node(&mut self, n: &CanonNode<'_>) -> ControlFlow<(), bool> {
        let (node_lo, edge) = (n.lo, n.edge);
        let (lo, hi) = (self.lo, self.hi);
        if !(0..3).all(|i| node_lo[i] <= hi[i] && node_lo[i] + edge > lo[i]) {
            return ControlFlow::Continue(false);
        }
        let node_max = || node_lo.map(|c| (c + edge - 1) as i32);
        if let Some(p) = self.resume {
            // Positions grow with each coordinate, so the corners bound the node's.
            if position(node_max()) < p {
                return ControlFlow::Continue(false);
            }
            if position(node_lo.map(|c| c as i32)) >= p {
                self.resume = None;
            }
        }
        let s = n.summary;
        if s.min > s.max {
            return ControlFlow::Continue(false);
        }
        if !n.leaf && n.t < self.max_depth {
            return ControlFlow::Continue(true);
        }
        if self.left == 0 {
            return ControlFlow::Break(());
        }
        self.left -= 1;
        self.last_max = Some(node_max());
        (self.f)(&LeafInfo {
            depth: n.t,
            key_min: node_lo.map(|c| c as i32),
            edge_voxels: edge as u64,
            logodds: s.max,
            is_leaf: true,
        });
        ControlFlow::Continue(false)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The interleaving by bit, the naive way.
    fn naive_position(k: Key) -> u128 {
        let h = half_span(MAX_DEPTH);
        let mut p = 0u128;
        for bit in 0..MAX_DEPTH {
            for (axis, &c) in k.iter().enumerate() {
                let u = (i64::from(c) + h) as u128;
                p |= (u >> bit & 1) << (3 * bit + axis as u32);
            }
        }
        p
    }

    #[test]
    fn positions_interleave_the_offset_keys() {
        let h = half_span(MAX_DEPTH) as i32;
        let keys = [
            [0, 0, 0],
            [-h, -h, -h],
            [h - 1, h - 1, h - 1],
            [-h, h - 1, 0],
            [123_457, -7_654_321, 1 << 20],
            [-1, 1, -(1 << 22)],
            [(1 << 21) - 1, 1 << 21, -(1 << 21)],
        ];
        for k in keys {
            assert_eq!(position(k), naive_position(k), "key {k:?}");
        }
    }
}
