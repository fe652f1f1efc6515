//! Writing voxel values directly: for synthetic worlds (tests, benchmarks, simulators) and
//! for tools that paint known space, without casting rays.

use super::key::{in_tree, Key, MAX_DEPTH};
use super::tree::{brick_coord, local_index, BRICK_SHIFT};
use super::{MapError, OccupancyMap};

/// What [`OccupancyMap::clear_box`] makes of the voxels of its box.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ClearMode {
    /// Known and free, at the clamping minimum log-odds.
    Free,
    /// Unknown (deleted).
    Unknown,
}

impl OccupancyMap {
    /// Sets every voxel of the inclusive key range `[lo, hi]` to `logodds`, clamped to the
    /// sensor model's `[clamp_min, clamp_max]`, and re-prunes, so the tree stays the
    /// canonical one. Returns the number of voxels written. The root grows as needed.
    ///
    /// Errors: a non-finite `logodds`, `lo > hi` on an axis, or a key outside the deepest
    /// tree.
    pub fn fill_keys(&mut self, lo: Key, hi: Key, logodds: f32) -> Result<u64, MapError> {
        if !logodds.is_finite() {
            return Err(MapError::NonFinite {
                field: "logodds",
                value: f64::from(logodds),
            });
        }
        for (i, axis) in ['x', 'y', 'z'].into_iter().enumerate() {
            if lo[i] > hi[i] {
                return Err(MapError::InvertedBox {
                    axis,
                    min: f64::from(lo[i]),
                    max: f64::from(hi[i]),
                });
            }
        }
        let limit = 1i64 << (MAX_DEPTH - 1);
        for (field, k) in [("lo", lo), ("hi", hi)] {
            if k.iter()
                .any(|&c| i64::from(c) < -limit || i64::from(c) >= limit)
            {
                return Err(MapError::OutOfBounds {
                    field,
                    limit_m: limit as f64 * self.resolution_m(),
                });
            }
        }
        while !(in_tree(lo, self.store.depth) && in_tree(hi, self.store.depth)) {
            self.store.grow();
        }
        let v = logodds.clamp(self.model.clamp_min, self.model.clamp_max);
        let model = self.model;
        let (blo, bhi) = (brick_coord(lo), brick_coord(hi));
        let mut touched = Vec::new();
        for bz in blo[2]..=bhi[2] {
            for by in blo[1]..=bhi[1] {
                for bx in blo[0]..=bhi[0] {
                    let base = [bx << BRICK_SHIFT, by << BRICK_SHIFT, bz << BRICK_SHIFT];
                    let first: Key = std::array::from_fn(|i| base[i].max(lo[i]));
                    let last: Key = std::array::from_fn(|i| (base[i] + 7).min(hi[i]));
                    let b = self.store.materialize(first, &model);
                    let brick = self.store.brick_mut(b);
                    // z, y, x order visits local indices in increasing order, so a new
                    // brick's values are appended, not inserted.
                    for z in first[2]..=last[2] {
                        for y in first[1]..=last[1] {
                            for x in first[0]..=last[0] {
                                brick.set(local_index([x, y, z]), v);
                            }
                        }
                    }
                    self.store.refresh_brick(b, &model);
                    touched.push(b);
                }
            }
        }
        self.store.finish_update(&touched);
        self.changes.record_all();
        Ok((0..3)
            .map(|i| (i64::from(hi[i]) - i64::from(lo[i]) + 1) as u64)
            .product())
    }

    /// [`Self::fill_keys`] over the voxels a metric box selects (as in
    /// [`Self::query_box`]).
    pub fn fill_box(
        &mut self,
        min_m: [f64; 3],
        max_m: [f64; 3],
        logodds: f32,
    ) -> Result<u64, MapError> {
        let (lo, hi) = self.box_keys(min_m, max_m)?;
        let limit = 1i64 << (MAX_DEPTH - 1);
        let mut k = [[0i32; 3]; 2];
        for (j, (field, src)) in [("min_m", lo), ("max_m", hi)].into_iter().enumerate() {
            for i in 0..3 {
                if src[i] < -limit || src[i] >= limit {
                    return Err(MapError::OutOfBounds {
                        field,
                        limit_m: limit as f64 * self.resolution_m(),
                    });
                }
                k[j][i] = src[i] as i32;
            }
        }
        self.fill_keys(k[0], k[1], logodds)
    }
}
