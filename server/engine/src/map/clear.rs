//! Clearing a box: octomap_server's `clear_bbx` service, as a change of the map.
//!
//! [`OccupancyMap::clear_box`]`(min, max, mode)` selects the voxels of the box exactly as
//! [`OccupancyMap::query_box`] does (those whose cubes overlap the box's interior; on an axis
//! where `min == max`, the voxels containing that coordinate), and then:
//! - [`ClearMode::Free`] sets every one of them to the clamping minimum log-odds
//!   ([`SensorModel::clamp_min`](super::SensorModel)), whether it was known or unknown, so
//!   that `query_box` of the same box answers [`BoxState::Free`](super::BoxState) afterwards.
//!   octomap_server's `clear_bbx` differs here: it walks only the leaves that already exist,
//!   so unknown voxels in the box stay unknown. Canopy makes the whole box free because a
//!   planner clears a box to fly through it, and a planner treats unknown space as
//!   blocked.
//! - [`ClearMode::Unknown`] deletes them: they become unknown, as if never observed.
//!
//! Every other voxel keeps its value. Afterwards the tree is again OctoMap's canonical tree
//! for the new voxel values ([the tree and pruning](super#the-tree-and-pruning)): a node
//! whose voxels all became known with one value is pruned into a leaf, a node with no known
//! voxel left is removed, and a pruned leaf the box cuts through is expanded first. So
//! `.ot`/`.bt` output is what OctoMap writes for the same voxel values.
//!
//! Cost: the box is walked from the root; a node entirely inside it is replaced whole (a
//! free leaf, or nothing), so the work grows with the box's surface, not its volume. To
//! bound memory and time a box may select at most [`MAX_CLEAR_VOXELS`] voxels; a larger
//! one is [`MapError::BoxTooLarge`]. A free box grows the tree to hold it (as a scan does);
//! an unknown box is cut to the tree, since nothing outside it is known.

use super::edit::ClearMode;
use super::key::{half_span, Key, MAX_DEPTH};
use super::tree::{Brick, Octree, Slot, Summary, BRICK_VOXELS, ROOT};
use super::{MapError, OccupancyMap, SensorModel};

/// Most voxels one [`OccupancyMap::clear_box`] may select (2^30: e.g. a cube of 102.4 m at
/// 0.1 m).
pub const MAX_CLEAR_VOXELS: u64 = 1 << 30;

impl OccupancyMap {
    /// Clears the box `[min, max]` (world metres) to `mode`; see the [module docs](self).
    /// Returns the number of voxels the box selects.
    ///
    /// Errors: a non-finite coordinate or an inverted box (naming `min.x` ... `max.z` or the
    /// axis); a box selecting more than [`MAX_CLEAR_VOXELS`] voxels; for
    /// [`ClearMode::Free`], a box reaching past the deepest tree Canopy builds.
    pub fn clear_box(
        &mut self,
        min_m: [f64; 3],
        max_m: [f64; 3],
        mode: ClearMode,
    ) -> Result<u64, MapError> {
        let voxels = self.check_clear_box(min_m, max_m, mode)?;
        let (lo, hi) = self.box_keys(min_m, max_m)?;
        let (lo, hi) = match mode {
            ClearMode::Free => {
                while !(fits(lo, self.store.depth) && fits(hi, self.store.depth)) {
                    self.store.grow();
                }
                (lo, hi)
            }
            ClearMode::Unknown => {
                let h = half_span(self.store.depth);
                if (0..3).any(|i| hi[i] < -h || lo[i] >= h) {
                    return Ok(voxels);
                }
                (lo.map(|c| c.max(-h)), hi.map(|c| c.min(h - 1)))
            }
        };
        let fill = match mode {
            ClearMode::Free => Some(self.model.clamp_min),
            ClearMode::Unknown => None,
        };
        let h = half_span(self.store.depth);
        let mut edit = Edit {
            store: &mut self.store,
            model: &self.model,
            lo,
            hi,
            fill,
        };
        edit.slot(ROOT, 0, 0, [-h; 3]);
        self.changes.record_all();
        Ok(voxels)
    }
}

impl OccupancyMap {
    /// What [`Self::clear_box`] checks before changing anything: the number of voxels the
    /// box selects, or the error `clear_box` would give. It depends on the resolution
    /// alone, so a clear checked here is applied by every map of that resolution.
    pub fn check_clear_box(
        &self,
        min_m: [f64; 3],
        max_m: [f64; 3],
        mode: ClearMode,
    ) -> Result<u64, MapError> {
        let (lo, hi) = self.box_keys(min_m, max_m)?;
        let voxels = (0..3)
            .map(|i| (hi[i] - lo[i] + 1) as u128)
            .product::<u128>();
        if voxels > u128::from(MAX_CLEAR_VOXELS) {
            return Err(MapError::BoxTooLarge {
                voxels,
                limit: MAX_CLEAR_VOXELS,
            });
        }
        if mode == ClearMode::Free {
            let limit = half_span(MAX_DEPTH);
            for (field, k) in [("min", lo), ("max", hi)] {
                if k.iter().any(|&c| c < -limit || c >= limit) {
                    return Err(MapError::OutOfBounds {
                        field,
                        limit_m: limit as f64 * self.resolution_m(),
                    });
                }
            }
        }
        Ok(voxels as u64)
    }
}

/// Whether every coordinate of `k` lies in a tree of `depth` levels.
fn fits(k: [i64; 3], depth: u32) -> bool {
    let h = half_span(depth);
    k.iter().all(|&c| (-h..h).contains(&c))
}

/// One clear in progress: the inclusive key range `[lo, hi]` (inside the tree) and what its
/// voxels become (`None`: unknown).
struct Edit<'a> {
    store: &'a mut Octree,
    model: &'a SensorModel,
    lo: [i64; 3],
    hi: [i64; 3],
    fill: Option<f32>,
}

impl Edit<'_> {
    /// Clears the part of the box inside the node in slot `pos` of `parent` (depth `t`,
    /// lowest key `base`), leaving that slot canonical.
    fn slot(&mut self, parent: u32, pos: u8, t: u32, base: [i64; 3]) {
        let edge = 1i64 << (self.store.depth - t);
        let top = base.map(|b| b + edge - 1);
        if (0..3).any(|i| self.hi[i] < base[i] || self.lo[i] > top[i]) {
            return;
        }
        let slot = self.store.slot(parent, pos);
        if (0..3).all(|i| self.lo[i] <= base[i] && top[i] <= self.hi[i]) {
            // Inside the box: replaced whole.
            self.store.drop_subtree(slot);
            let new = self.fill.map_or(Slot::Empty, Slot::Leaf);
            self.store.set_slot(parent, pos, new);
            return;
        }
        if t == self.store.brick_depth() {
            self.brick(parent, pos, slot, base);
            return;
        }
        let n = match slot {
            Slot::Inner(n) => n,
            Slot::Empty if self.fill.is_none() => return,
            Slot::Empty => self.store.alloc_node([Slot::Empty; 8], Summary::NONE, t),
            Slot::Leaf(v) => self
                .store
                .alloc_node([Slot::Leaf(v); 8], Summary::leaf(v), t),
            // Bricks stand only at brick depth.
            Slot::Brick(_) => return,
        };
        self.store.set_slot(parent, pos, Slot::Inner(n));
        let half = edge / 2;
        for c in 0..8u8 {
            let child = [0, 1, 2].map(|a| base[a] + i64::from(c >> a & 1) * half);
            self.slot(n, c, t + 1, child);
        }
        if self.store.nodes[n as usize].children == [Slot::Empty; 8] {
            self.store.free_node(n);
            self.store.set_slot(parent, pos, Slot::Empty);
        } else if let Some(v) = self.store.refresh_inner(n) {
            self.store.free_node(n);
            self.store.set_slot(parent, pos, Slot::Leaf(v));
        }
    }

    /// [`Self::slot`] for a brick's slot that the box cuts through.
    fn brick(&mut self, parent: u32, pos: u8, slot: Slot, base: [i64; 3]) {
        let b = match slot {
            Slot::Brick(b) => b,
            Slot::Empty if self.fill.is_none() => return,
            Slot::Empty | Slot::Leaf(_) => {
                let coord: Key = base.map(|c| (c >> 3) as i32);
                let mut brick = Brick::new(coord, parent, pos);
                if let Slot::Leaf(v) = slot {
                    brick.values = vec![v; BRICK_VOXELS];
                    brick.known = [u64::MAX; 8];
                }
                let b = self.store.alloc_brick(brick);
                self.store.set_slot(parent, pos, Slot::Brick(b));
                b
            }
            Slot::Inner(_) => return,
        };
        // The box's voxels in this brick, per z-slice (bit x + 8y of word z).
        let local = |i: usize| {
            let lo = (self.lo[i] - base[i]).max(0);
            let hi = (self.hi[i] - base[i]).min(7);
            (lo, hi)
        };
        let ((x0, x1), (y0, y1), (z0, z1)) = (local(0), local(1), local(2));
        let mut row = 0u64;
        for y in y0..=y1 {
            for x in x0..=x1 {
                row |= 1 << (x + 8 * y);
            }
        }
        let mut boxed = [0u64; 8];
        for word in &mut boxed[z0 as usize..=z1 as usize] {
            *word = row;
        }
        let brick = self.store.brick_mut(b);
        let mut dense = [None; BRICK_VOXELS];
        for (i, v) in dense.iter_mut().enumerate() {
            *v = brick.value(i);
        }
        for (i, v) in dense.iter_mut().enumerate() {
            if boxed[i >> 6] >> (i & 63) & 1 == 1 {
                *v = self.fill;
            }
        }
        brick.values.clear();
        brick.known = [0; 8];
        for (i, v) in dense.iter().enumerate() {
            if let Some(v) = v {
                brick.values.push(*v);
                brick.known[i >> 6] |= 1 << (i & 63);
            }
        }
        self.store.refresh_brick(b, self.model);
        let brick = self.store.brick(b);
        let s = brick.summary;
        if brick.known == [0; 8] {
            self.store.free_brick(b);
            self.store.set_slot(parent, pos, Slot::Empty);
        } else if s.full && s.min == s.max {
            self.store.free_brick(b);
            self.store.set_slot(parent, pos, Slot::Leaf(s.min));
        }
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]

    use proptest::prelude::*;

    use super::*;
    use crate::map::reference::fixtures::{random_map, vlp16_map};
    use crate::map::reference::ReferenceMap;
    use crate::map::BoxState;

    fn ot(map: &OccupancyMap) -> Vec<u8> {
        let mut b = Vec::new();
        map.write_ot(&mut b).unwrap();
        b
    }

    fn bt(map: &OccupancyMap) -> Vec<u8> {
        let mut b = Vec::new();
        map.write_bt(&mut b).unwrap();
        b
    }

    /// Clears `[min, max]` to `mode` in the engine and in the reference (voxel by voxel)
    /// and checks the voxels, the canonical tree (the engine's files equal those of a map
    /// written voxel by voxel from the reference's voxels) and the box's new state.
    fn check(map: &OccupancyMap, min: [f64; 3], max: [f64; 3], mode: ClearMode, what: &str) {
        let mut cleared = map.clone();
        cleared.clear_box(min, max, mode).unwrap();
        let (lo, hi) = map.box_keys(min, max).unwrap();
        let mut reference = ReferenceMap::from_map(map).unwrap();
        reference.clear_keys(lo, hi, mode);
        let got = ReferenceMap::from_map(&cleared).unwrap();
        assert!(
            got.voxels == reference.voxels,
            "{what}: {mode:?} [{min:?}, {max:?}]: {} voxels, the reference {}",
            got.voxels.len(),
            reference.voxels.len()
        );
        let canonical = reference.to_map().unwrap();
        assert!(ot(&cleared) == ot(&canonical), "{what}: .ot differs");
        assert!(bt(&cleared) == bt(&canonical), "{what}: .bt differs");
        let shape = |m: &OccupancyMap| {
            let s = m.stats();
            (s.nodes, s.leaves, s.occupied_leaves, s.bounds_m)
        };
        assert_eq!(shape(&cleared), shape(&canonical), "{what}");
        let want = match mode {
            ClearMode::Free => BoxState::Free,
            ClearMode::Unknown => BoxState::Unknown,
        };
        assert_eq!(cleared.query_box(min, max).unwrap(), want, "{what}");
    }

    fn corner() -> impl Strategy<Value = [f64; 3]> {
        prop::array::uniform3(-40i32..40).prop_map(|k| k.map(|c| f64::from(c) * 0.08))
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 96, ..ProptestConfig::default() })]

        /// On random maps, random boxes (aligned or not, thin, flat, reaching past the
        /// known space) clear to the reference's voxels and to OctoMap's canonical tree.
        #[test]
        fn clear_box_matches_the_voxel_by_voxel_reference(
            seed in any::<u64>(),
            a in corner(),
            b in corner(),
            free in any::<bool>(),
        ) {
            let map = random_map(seed);
            let min = [0, 1, 2].map(|i| a[i].min(b[i]));
            let max = [0, 1, 2].map(|i| a[i].max(b[i]));
            let mode = if free { ClearMode::Free } else { ClearMode::Unknown };
            check(&map, min, max, mode, &format!("seed {seed}"));
        }
    }

    /// Boxes that cover whole pruned leaves, the whole map, or nothing known.
    #[test]
    fn clear_box_handles_whole_leaves_and_the_whole_map() {
        let mut map = OccupancyMap::new(0.1).unwrap();
        map.fill_keys([0; 3], [63; 3], map.model().clamp_max)
            .unwrap();
        for mode in [ClearMode::Free, ClearMode::Unknown] {
            check(&map, [0.0; 3], [6.4; 3], mode, "the whole block");
            check(&map, [0.0; 3], [3.2; 3], mode, "one octant");
            check(&map, [0.05; 3], [6.35; 3], mode, "all but a shell");
            check(&map, [10.0; 3], [11.0; 3], mode, "nothing known");
            check(&map, [-1.0; 3], [7.0; 3], mode, "past every side");
            check(&map, [1.0, 1.0, 1.0], [1.0, 1.0, 1.0], mode, "a point");
        }
        let mut empty = map.clone();
        empty
            .clear_box([-1.0; 3], [7.0; 3], ClearMode::Unknown)
            .unwrap();
        assert!(empty.is_empty());
        assert_eq!(ot(&empty), ot(&OccupancyMap::new(0.1).unwrap()));
    }

    #[test]
    fn bad_boxes_are_refused_naming_the_field() {
        let mut map = random_map(7);
        let before = ot(&map);
        let e = map
            .clear_box([0.0, f64::NAN, 0.0], [1.0; 3], ClearMode::Free)
            .unwrap_err();
        assert!(e.to_string().contains("min.y"), "{e}");
        let e = map
            .clear_box([0.0, 0.0, 2.0], [1.0; 3], ClearMode::Unknown)
            .unwrap_err();
        assert!(matches!(e, MapError::InvertedBox { axis: 'z', .. }), "{e}");
        let e = map
            .clear_box([-100.0; 3], [100.0; 3], ClearMode::Free)
            .unwrap_err();
        assert!(matches!(e, MapError::BoxTooLarge { .. }), "{e}");
        let e = map
            .clear_box([1e9, 0.0, 0.0], [1e9, 0.0, 0.0], ClearMode::Free)
            .unwrap_err();
        assert!(matches!(e, MapError::OutOfBounds { .. }), "{e}");
        // Unknown space far away is already unknown.
        map.clear_box([1e9, 0.0, 0.0], [1e9, 0.0, 0.0], ClearMode::Unknown)
            .unwrap();
        assert_eq!(ot(&map), before, "a refused clear changed the map");
    }

    /// On the VLP-16 map, boxes around the sensor (free and occupied space, unaligned to
    /// the bricks) clear to the reference's voxels and the canonical tree.
    #[test]
    fn clear_box_matches_the_reference_on_a_recording() {
        let map = vlp16_map();
        let boxes = [
            ([-1.23, -0.77, -0.51], [1.31, 0.94, 0.62]),
            ([2.0, -3.05, -1.5], [4.45, -0.5, 1.0]),
            ([-6.4, -6.4, -3.2], [0.0, 0.0, 0.0]),
        ];
        for (min, max) in boxes {
            for mode in [ClearMode::Free, ClearMode::Unknown] {
                check(&map, min, max, mode, "velodyne_vlp16");
            }
        }
    }
}
