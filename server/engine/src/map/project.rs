//! The 2-D occupancy grid of a height band: octomap_server's `projected_map`.
//!
//! [`OccupancyMap::project`]`(min_z, max_z)` looks at the leaves whose cubes overlap the band
//! `[min_z, max_z]` on z, with [`OccupancyMap::query_box`]'s convention (a leaf that only
//! touches the band's top or bottom face does not count; with `min_z == max_z`, the leaves
//! containing that height count). One cell per voxel column, at the map's resolution:
//! - a cell covered by an occupied leaf in the band is [`CELL_OCCUPIED`] (100);
//! - else a cell covered by a free leaf in the band is [`CELL_FREE`] (0);
//! - else it is [`CELL_UNKNOWN`] (-1).
//!
//! A leaf coarser than a voxel covers every cell of its footprint. As in octomap_server the
//! occupied mark always wins and a free mark only fills a cell still unknown, so the order
//! of the leaves does not matter, and the grid spans the x-y bounds of the whole map's known
//! space (octomap_server's map bounds), not just of the band; an empty map gives an empty
//! grid. Cells are row-major from the bottom row (lowest y), each row from the lowest x: ROS
//! `nav_msgs/OccupancyGrid`'s layout, with `origin_m` the lower-left corner of cell (0, 0).
//!
//! Cost: two leaf walks (the map's bounds, then the band) plus one write per covered cell.
//! A grid of more than [`MAX_PROJECTION_CELLS`] cells is [`MapError::ProjectionTooLarge`].

use super::key::half_span;
use super::{MapError, OccupancyMap};

/// A cell no leaf in the band covers.
pub const CELL_UNKNOWN: i8 = -1;
/// A cell only free leaves in the band cover.
pub const CELL_FREE: i8 = 0;
/// A cell an occupied leaf in the band covers.
pub const CELL_OCCUPIED: i8 = 100;
/// Most cells of one projection (2^28: e.g. 1.6 km by 1.6 km at 0.1 m).
pub const MAX_PROJECTION_CELLS: u64 = 1 << 28;

/// A 2-D occupancy grid ([module docs](self)).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Projection {
    /// Cells per row (along x) and rows (along y).
    pub width: usize,
    pub height: usize,
    /// The lowest voxel key on x and y: cell `(i, j)` is voxel column
    /// `(key_min[0] + i, key_min[1] + j)`.
    pub key_min: [i64; 2],
    /// [`CELL_OCCUPIED`], [`CELL_FREE`] or [`CELL_UNKNOWN`], row-major from the bottom row.
    pub cells: Vec<i8>,
}

impl Projection {
    /// The lower-left corner of cell (0, 0), world metres, at `resolution_m`.
    pub fn origin_m(&self, resolution_m: f64) -> [f64; 2] {
        self.key_min.map(|k| k as f64 * resolution_m)
    }
}

impl OccupancyMap {
    /// The band `[min_z, max_z]` (world metres) projected to a 2-D grid; see the
    /// [module docs](self).
    ///
    /// Errors: a non-finite `min_z` or `max_z`, `min_z > max_z`, or a grid of more than
    /// [`MAX_PROJECTION_CELLS`] cells.
    pub fn project(&self, min_z: f64, max_z: f64) -> Result<Projection, MapError> {
        for (field, value) in [("min_z", min_z), ("max_z", max_z)] {
            if !value.is_finite() {
                return Err(MapError::NonFinite { field, value });
            }
        }
        if min_z > max_z {
            return Err(MapError::InvertedBox {
                axis: 'z',
                min: min_z,
                max: max_z,
            });
        }
        // The whole tree on x and y (and on z for the bounds).
        let reach = half_span(self.depth()) as f64 * self.resolution_m();
        let mut lo = [i64::MAX; 2];
        let mut hi = [i64::MIN; 2];
        self.visit_leaves([-reach; 3], [reach; 3], None, |leaf| {
            for i in 0..2 {
                let k = i64::from(leaf.key_min[i]);
                lo[i] = lo[i].min(k);
                hi[i] = hi[i].max(k + leaf.edge_voxels as i64);
            }
        })?;
        if lo[0] > hi[0] {
            return Ok(Projection {
                width: 0,
                height: 0,
                key_min: [0; 2],
                cells: Vec::new(),
            });
        }
        let (width, height) = ((hi[0] - lo[0]) as u64, (hi[1] - lo[1]) as u64);
        let cells = width.saturating_mul(height);
        if cells > MAX_PROJECTION_CELLS {
            return Err(MapError::ProjectionTooLarge {
                cells,
                limit: MAX_PROJECTION_CELLS,
            });
        }
        let (width, height) = (width as usize, height as usize);
        let mut grid = vec![CELL_UNKNOWN; width * height];
        let model = self.model;
        self.visit_leaves(
            [-reach, -reach, min_z],
            [reach, reach, max_z],
            None,
            |leaf| {
                let e = leaf.edge_voxels as usize;
                let x0 = (i64::from(leaf.key_min[0]) - lo[0]) as usize;
                let y0 = (i64::from(leaf.key_min[1]) - lo[1]) as usize;
                let occupied = model.is_occupied(leaf.logodds);
                for y in y0..y0 + e {
                    let row = &mut grid[y * width + x0..y * width + x0 + e];
                    if occupied {
                        row.fill(CELL_OCCUPIED);
                    } else {
                        for c in row.iter_mut().filter(|c| **c == CELL_UNKNOWN) {
                            *c = CELL_FREE;
                        }
                    }
                }
            },
        )?;
        Ok(Projection {
            width,
            height,
            key_min: lo,
            cells: grid,
        })
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]

    use proptest::prelude::*;

    use super::*;
    use crate::map::reference::fixtures::{random_map, vlp16_map};
    use crate::map::reference::ReferenceMap;

    /// The engine's projection of `[min_z, max_z]` against the brute-force reference over
    /// the voxels, with the band's keys chosen as `query_box` chooses them.
    fn check(map: &OccupancyMap, reference: &ReferenceMap, min_z: f64, max_z: f64, what: &str) {
        let got = map.project(min_z, max_z).unwrap();
        let (lo, hi) = map.box_keys([0.0, 0.0, min_z], [0.0, 0.0, max_z]).unwrap();
        let want = reference.project_keys(lo[2], hi[2]);
        assert_eq!(
            (got.width, got.height, got.key_min),
            (want.width, want.height, want.key_min),
            "{what}: band [{min_z}, {max_z}]"
        );
        if let Some(i) = (0..got.cells.len()).find(|&i| got.cells[i] != want.cells[i]) {
            panic!(
                "{what}: band [{min_z}, {max_z}]: cell {} of row {} is {}, the reference's {}",
                i % got.width,
                i / got.width,
                got.cells[i],
                want.cells[i]
            );
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 96, ..ProptestConfig::default() })]

        #[test]
        fn projection_matches_the_voxel_by_voxel_reference(
            seed in any::<u64>(),
            a in -40i32..40,
            b in -40i32..40,
        ) {
            let map = random_map(seed);
            let reference = ReferenceMap::from_map(&map).unwrap();
            let (lo, hi) = (f64::from(a.min(b)) * 0.08, f64::from(a.max(b)) * 0.08);
            check(&map, &reference, lo, hi, &format!("seed {seed}"));
        }
    }

    #[test]
    fn an_empty_map_projects_to_an_empty_grid_and_bad_bands_are_refused() {
        let map = OccupancyMap::new(0.1).unwrap();
        let p = map.project(0.0, 1.0).unwrap();
        assert_eq!((p.width, p.height, p.cells.len()), (0, 0, 0));
        let e = map.project(f64::NAN, 1.0).unwrap_err();
        assert!(e.to_string().contains("min_z"), "{e}");
        let e = map.project(0.0, f64::INFINITY).unwrap_err();
        assert!(e.to_string().contains("max_z"), "{e}");
        let e = map.project(2.0, 1.0).unwrap_err();
        assert!(matches!(e, MapError::InvertedBox { axis: 'z', .. }), "{e}");
    }

    /// The VLP-16 map, projected in bands at and around the sensor's height (coarse free
    /// leaves included), against the reference.
    #[test]
    fn projection_matches_the_reference_on_a_recording() {
        let map = vlp16_map();
        let reference = ReferenceMap::from_map(&map).unwrap();
        let occupied = |p: &Projection| p.cells.iter().filter(|&&c| c == CELL_OCCUPIED).count();
        for (lo, hi) in [(-0.3, 0.5), (0.05, 0.05), (-2.0, 3.0), (10.0, 11.0)] {
            check(&map, &reference, lo, hi, "velodyne_vlp16");
        }
        let band = map.project(-0.3, 0.5).unwrap();
        assert!(occupied(&band) > 100, "{} occupied cells", occupied(&band));
    }
}
