//! The map brick by brick: reading the exact values of 8×8×8-voxel bricks, listing the
//! bricks a change altered, and setting a brick's values, for a copy of a map kept
//! current from outside (a mirror fed by a change stream).
//!
//! A brick is the cube of voxels whose keys have the same `key >> 3` on every axis (its
//! [`BrickCoord`]). [`OccupancyMap::brick_content`] reads one, whatever the tree stores
//! there (a dense brick, a pruned node above it, nothing); [`OccupancyMap::set_brick`]
//! writes one and re-prunes, so a map whose bricks were all set to another map's contents
//! holds the same voxel values, hence the same canonical tree and the same `.ot` file.
//! [`OccupancyMap::change_stamp`] and [`OccupancyMap::bricks_changed_since`] read the
//! map's change log (see `changes.rs`): which bricks changed since a stamp, or that
//! anything may have.

use super::key::{in_tree, Key, MAX_DEPTH};
use super::tree::{pack, Found, Slot, BRICK_SHIFT, BRICK_VOXELS};
use super::OccupancyMap;

/// A brick coordinate: voxel key `>> 3` per axis.
pub type BrickCoord = [i32; 3];

/// The exact values of one brick's 512 voxels (local index `x | y << 3 | z << 6`).
#[derive(Debug, Clone, PartialEq)]
pub enum BrickContent {
    /// Every voxel unknown.
    Unknown,
    /// Every voxel known, with this log-odds.
    Uniform(f32),
    /// Some voxels known: bit `x + 8 y` of `known[z]` marks voxel `(x, y, z)`, and
    /// `values` holds the log-odds of the known ones in local index order.
    Voxels { known: [u64; 8], values: Vec<f32> },
}

/// A part of a box's known content, as [`OccupancyMap::visit_bricks`] reports it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum BrickRegion<'a> {
    /// A stored brick: its known mask and values, as in [`BrickContent::Voxels`].
    Voxels {
        coord: BrickCoord,
        known: &'a [u64; 8],
        values: &'a [f32],
    },
    /// Every voxel of the bricks `min..=max` known with one log-odds (a pruned node,
    /// cut to the visited range).
    Uniform {
        min: BrickCoord,
        max: BrickCoord,
        logodds: f32,
    },
}

/// A state of a map in its change log.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ChangeStamp(u64);

/// Why [`OccupancyMap::set_brick`] refused a brick.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum BrickError {
    /// The brick lies outside the deepest tree.
    #[error("brick {coord:?} lies outside the largest map Canopy can hold")]
    OutOfBounds { coord: BrickCoord },
    /// As many values as known voxels are needed.
    #[error("brick {coord:?}: {known} voxels known but {values} values given")]
    ValueCount {
        coord: BrickCoord,
        known: usize,
        values: usize,
    },
    /// A log-odds that is NaN or infinite.
    #[error("brick {coord:?}: log-odds {index} is not finite ({value})")]
    NonFinite {
        coord: BrickCoord,
        index: usize,
        value: f32,
    },
    /// Setting known voxels back to unknown is not supported: start from an empty map.
    #[error("brick {coord:?}: known voxels cannot be made unknown")]
    Forget { coord: BrickCoord },
}

/// Brick coordinates are voxel keys of a [`MAX_DEPTH`]-level tree shifted by 3.
fn brick_in_range(c: BrickCoord) -> bool {
    let half = 1i64 << (MAX_DEPTH - 1 - BRICK_SHIFT);
    c.iter()
        .all(|&v| i64::from(v) >= -half && i64::from(v) < half)
}

fn first_key(c: BrickCoord) -> Key {
    c.map(|v| v << BRICK_SHIFT)
}

/// Inverse of the hash index's packing (21 bits per axis, sign-extended).
fn unpack(p: u64) -> BrickCoord {
    std::array::from_fn(|i| (((p >> (21 * i)) << 43) as i64 >> 43) as i32)
}

impl OccupancyMap {
    /// The exact values of the brick at `coord` (unknown outside the tree).
    pub fn brick_content(&self, coord: BrickCoord) -> BrickContent {
        if !brick_in_range(coord) || !in_tree(first_key(coord), self.store.depth) {
            return BrickContent::Unknown;
        }
        match self.store.find(first_key(coord)) {
            Found::Brick(b) => {
                let brick = self.store.brick(b);
                BrickContent::Voxels {
                    known: brick.known,
                    values: brick.values.clone(),
                }
            }
            Found::Leaf { value, .. } => BrickContent::Uniform(value),
            Found::Empty { .. } => BrickContent::Unknown,
        }
    }

    /// Sets the brick at `coord` to `content` and re-prunes (the tree stays the canonical
    /// one; the root grows as needed). The change is logged as one changing that brick.
    ///
    /// Errors: a brick outside the deepest tree, a value count that is not the known
    /// count, a non-finite value, or making known voxels unknown ([`BrickError::Forget`];
    /// [`BrickContent::Unknown`] where nothing is known is accepted and changes nothing).
    pub fn set_brick(
        &mut self,
        coord: BrickCoord,
        content: &BrickContent,
    ) -> Result<(), BrickError> {
        if !brick_in_range(coord) {
            return Err(BrickError::OutOfBounds { coord });
        }
        let (known, values) = match content {
            BrickContent::Unknown => {
                return match self.brick_content(coord) {
                    BrickContent::Unknown => Ok(()),
                    _ => Err(BrickError::Forget { coord }),
                };
            }
            BrickContent::Uniform(v) => ([u64::MAX; 8], vec![*v; BRICK_VOXELS]),
            BrickContent::Voxels { known, values } => (*known, values.clone()),
        };
        let count = known.iter().map(|w| w.count_ones() as usize).sum::<usize>();
        if count != values.len() {
            return Err(BrickError::ValueCount {
                coord,
                known: count,
                values: values.len(),
            });
        }
        if let Some((index, &value)) = values.iter().enumerate().find(|(_, v)| !v.is_finite()) {
            return Err(BrickError::NonFinite {
                coord,
                index,
                value,
            });
        }
        if count == 0 {
            return self.set_brick(coord, &BrickContent::Unknown);
        }
        let k = first_key(coord);
        while !in_tree(k, self.store.depth) {
            self.store.grow();
        }
        let model = self.model;
        let b = self.store.materialize(k, &model);
        let brick = self.store.brick_mut(b);
        brick.known = known;
        brick.values = values;
        self.store.refresh_brick(b, &model);
        self.store.finish_update(&[b]);
        self.changes.record(vec![pack(coord)]);
        Ok(())
    }

    /// Visits the known content of the bricks `min..=max` (inclusive), in tree order:
    /// stored bricks whole, pruned nodes as uniform ranges cut to `min..=max`.
    pub fn visit_bricks(
        &self,
        min: BrickCoord,
        max: BrickCoord,
        mut f: impl FnMut(BrickRegion<'_>),
    ) {
        let bd = self.store.brick_depth();
        // Bricks per axis of a node at depth t: 2^(bd - t); the root's first brick is
        // -2^(bd - 1).
        let root_lo = -(1i64 << (bd - 1));
        let mut stack: Vec<(Slot, u32, [i64; 3])> = vec![(self.store.root, 0, [root_lo; 3])];
        while let Some((slot, t, lo)) = stack.pop() {
            let edge = 1i64 << (bd - t.min(bd));
            let hi = lo.map(|v| v + edge - 1);
            if (0..3).any(|i| hi[i] < i64::from(min[i]) || lo[i] > i64::from(max[i])) {
                continue;
            }
            match slot {
                Slot::Empty => {}
                Slot::Leaf(logodds) => f(BrickRegion::Uniform {
                    min: std::array::from_fn(|i| lo[i].max(i64::from(min[i])) as i32),
                    max: std::array::from_fn(|i| hi[i].min(i64::from(max[i])) as i32),
                    logodds,
                }),
                Slot::Brick(b) => {
                    let brick = self.store.brick(b);
                    f(BrickRegion::Voxels {
                        coord: brick.coord,
                        known: &brick.known,
                        values: &brick.values,
                    });
                }
                Slot::Inner(n) => {
                    let half = edge / 2;
                    let children = self.store.nodes[n as usize].children;
                    // Pushed in reverse, so children are visited in index order.
                    for (c, child) in children.into_iter().enumerate().rev() {
                        if child == Slot::Empty {
                            continue;
                        }
                        let off = [c & 1, c >> 1 & 1, c >> 2 & 1].map(|b| b as i64 * half);
                        stack.push((child, t + 1, std::array::from_fn(|i| lo[i] + off[i])));
                    }
                }
            }
        }
    }

    /// The stamp of the map's current state in its change log.
    pub fn change_stamp(&self) -> ChangeStamp {
        ChangeStamp(self.changes.stamp())
    }

    /// The bricks changed since the state `stamp` (sorted, each once), or `None` when the
    /// log cannot say: `stamp` is not a state of this map (another map's, one that fell off
    /// the bounded log), or a change since may have changed anything (a clear, a fill).
    pub fn bricks_changed_since(&self, stamp: ChangeStamp) -> Option<Vec<BrickCoord>> {
        let mut coords: Vec<u64> = self.changes.since(stamp.0)?.collect();
        coords.sort_unstable();
        coords.dedup();
        Some(coords.into_iter().map(unpack).collect())
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::map::{InsertMode, Scan};

    /// A map with some real structure: rays in a fan, a wall, saturated free space.
    fn scanned() -> OccupancyMap {
        let mut map = OccupancyMap::new(0.1).unwrap();
        for round in 0..4 {
            let mut pts = Vec::new();
            for i in 0..400 {
                let a = i as f32 * 0.0157;
                let r = 3.0 + 0.5 * (i % 7) as f32;
                pts.push([r * a.cos(), r * a.sin(), -0.4 + 0.1 * (i % 9) as f32]);
            }
            let origin = [0.05 + round as f32 * 0.3, -0.2, 0.1];
            map.insert_scan(&Scan::world(pts, origin), InsertMode::fastest())
                .unwrap();
        }
        map
    }

    fn ot(map: &OccupancyMap) -> Vec<u8> {
        let mut out = Vec::new();
        map.write_ot(&mut out).unwrap();
        out
    }

    /// Copies `src`'s bricks in `min..=max` into a fresh map through the public API.
    fn copy(src: &OccupancyMap, min: BrickCoord, max: BrickCoord) -> OccupancyMap {
        let mut dst = OccupancyMap::with_model(src.resolution_m(), *src.model()).unwrap();
        src.visit_bricks(min, max, |r| match r {
            BrickRegion::Voxels {
                coord,
                known,
                values,
            } => {
                let content = BrickContent::Voxels {
                    known: *known,
                    values: values.to_vec(),
                };
                dst.set_brick(coord, &content).unwrap();
            }
            BrickRegion::Uniform { min, max, logodds } => {
                for z in min[2]..=max[2] {
                    for y in min[1]..=max[1] {
                        for x in min[0]..=max[0] {
                            dst.set_brick([x, y, z], &BrickContent::Uniform(logodds))
                                .unwrap();
                        }
                    }
                }
            }
        });
        dst
    }

    #[test]
    fn a_copy_brick_by_brick_writes_the_same_ot() {
        let src = scanned();
        let all = [-1 << 12; 3];
        let dst = copy(&src, all, [(1 << 12) - 1; 3]);
        assert_eq!(ot(&dst), ot(&src));
        // The same tree; only the tables' spare capacity (memory) follows how each grew.
        let content = |m: &OccupancyMap| crate::map::MapStats {
            memory_bytes: 0,
            ..m.stats()
        };
        assert_eq!(content(&dst), content(&src));
    }

    #[test]
    fn pruned_nodes_come_as_uniform_ranges_cut_to_the_range() {
        let mut src = OccupancyMap::new(0.1).unwrap();
        // 32 voxels a side: 4 × 4 × 4 bricks, pruned into one node.
        src.fill_keys([0; 3], [31; 3], 1.0).unwrap();
        let mut regions = Vec::new();
        src.visit_bricks([1, 0, 0], [9, 9, 2], |r| regions.push(format!("{r:?}")));
        assert_eq!(
            regions,
            ["Uniform { min: [1, 0, 0], max: [3, 3, 2], logodds: 1.0 }"]
        );
        assert_eq!(src.brick_content([2, 2, 2]), BrickContent::Uniform(1.0));
        assert_eq!(src.brick_content([4, 0, 0]), BrickContent::Unknown);
        let dst = copy(&src, [-8; 3], [8; 3]);
        assert_eq!(ot(&dst), ot(&src));
    }

    #[test]
    fn changed_bricks_are_listed_until_a_wholesale_change() {
        let mut map = scanned();
        let before = map.change_stamp();
        let probe = [5, -3, 1];
        map.set_brick(probe, &BrickContent::Uniform(-1.5)).unwrap();
        map.set_brick([-7, 2, 0], &BrickContent::Uniform(2.0))
            .unwrap();
        let listed = map.bricks_changed_since(before).unwrap();
        assert_eq!(listed.len(), 2);
        assert!(listed.contains(&probe) && listed.contains(&[-7, 2, 0]));
        assert_eq!(map.brick_content(probe), BrickContent::Uniform(-1.5));
        map.fill_keys([0; 3], [3; 3], 0.5).unwrap();
        assert!(map.bricks_changed_since(before).is_none());
    }

    #[test]
    fn bad_bricks_are_refused_by_name() {
        let mut map = scanned();
        let c = [1, 1, 0];
        let bad = BrickContent::Voxels {
            known: [1, 0, 0, 0, 0, 0, 0, 0],
            values: vec![],
        };
        assert!(matches!(
            map.set_brick(c, &bad),
            Err(BrickError::ValueCount {
                known: 1,
                values: 0,
                ..
            })
        ));
        let nan = BrickContent::Voxels {
            known: [3, 0, 0, 0, 0, 0, 0, 0],
            values: vec![0.5, f32::NAN],
        };
        assert!(matches!(
            map.set_brick(c, &nan),
            Err(BrickError::NonFinite { index: 1, .. })
        ));
        assert!(matches!(
            map.set_brick([1 << 22, 0, 0], &BrickContent::Uniform(1.0)),
            Err(BrickError::OutOfBounds { .. })
        ));
        let known = map
            .visit_first()
            .expect("the scanned map has a stored brick");
        assert_eq!(
            map.set_brick(known, &BrickContent::Unknown),
            Err(BrickError::Forget { coord: known })
        );
    }

    impl OccupancyMap {
        fn visit_first(&self) -> Option<BrickCoord> {
            let mut first = None;
            self.visit_bricks([-1 << 12; 3], [(1 << 12) - 1; 3], |r| {
                if let (None, BrickRegion::Voxels { coord, .. }) = (first, r) {
                    first = Some(coord);
                }
            });
            first
        }
    }

    #[test]
    fn packed_coordinates_unpack_with_their_sign() {
        for c in [[0, 0, 0], [-1, 5, -(1 << 20)], [(1 << 20) - 1, -7, 3]] {
            assert_eq!(unpack(pack(c)), c);
        }
    }
}
