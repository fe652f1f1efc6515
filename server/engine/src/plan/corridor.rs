//! Corridor inflation, the planner's second phase: each kept path cell grows, face by face,
//! into the largest free axis-aligned box within a size limit, by binary search over the
//! face offset with box queries.
//!
//! Corridor boxes are free space: the robot, an axis-aligned cube of half edge `r`, may be
//! anywhere inside one, so its centre may be anywhere in the box shrunk by `r`. A new box
//! is seeded with the block of the previous path cell and the new one (free, since A* only
//! makes moves whose block is free), so the centre regions of consecutive boxes share at
//! least a whole cell. The seed then takes in as many later path cells as one box query of
//! their hull (grown by `r`) allows, so that each box covers a longer run of the path:
//! fewer boxes to grow, fewer queries.

use std::time::Instant;

use super::astar::{Cell, CellGrid};
use super::probe::Probe;
use super::types::Aabb;

/// Limits of the inflation.
#[derive(Debug, Clone, Copy)]
pub(crate) struct CorridorLimits {
    /// Largest edge of a box, metres.
    pub max_box_m: f64,
    /// Boxes stay inside this box.
    pub bounds: Aabb,
    /// Binary searches stop at this resolution, metres (the map's voxel edge).
    pub step_m: f64,
    /// A box is dropped when the centre regions of the boxes before and after it share a
    /// cube of this edge, metres (the fine search cell).
    pub min_overlap_m: f64,
    pub deadline: Option<Instant>,
}

/// The deadline passed during inflation.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct DeadlinePassed;

/// Grows the corridor along a cell path (see the module docs). Boxes contained in a
/// neighbour are dropped.
pub(crate) fn inflate(
    grid: &CellGrid,
    cells: &[Cell],
    robot_radius_m: f64,
    limits: &CorridorLimits,
    probe: &mut Probe<'_>,
) -> Result<Vec<Aabb>, DeadlinePassed> {
    let r = robot_radius_m;
    let mut boxes: Vec<Aabb> = Vec::new();
    let mut prev: Option<usize> = None;
    let mut k = 0;
    while k < cells.len() {
        if let Some(last) = boxes.last() {
            if last.inflated(-r).contains(&grid.cell_box(cells[k])) {
                prev = Some(k);
                k += 1;
                continue;
            }
        }
        if limits.deadline.is_some_and(|d| Instant::now() >= d) {
            return Err(DeadlinePassed);
        }
        let from = prev.unwrap_or(k);
        let to = longest_run(grid, cells, from, k, r, limits, probe);
        let seed = run_hull(grid, &cells[from..=to]).inflated(r);
        boxes.push(grow(seed, limits, probe));
        prev = Some(to);
        k = to + 1;
    }
    drop_contained(&mut boxes);
    Ok(settle(drop_bridged(
        boxes,
        robot_radius_m,
        limits.min_overlap_m,
    )))
}

/// Path cells a seed may reach ahead of the first cell it must hold.
const MAX_RUN: usize = 48;

/// The largest share of the edge limit a stretched seed may take on any axis: the rest is
/// left to the faces, so that a box can still grow backwards (a start flying at a near
/// wall needs room behind it to brake in).
const MAX_SEED_SHARE: f64 = 0.5;

/// The smallest box holding every cell of a (non-empty) run.
fn run_hull(grid: &CellGrid, run: &[Cell]) -> Aabb {
    let mut lo = run[0];
    let mut hi = run[0];
    for c in run {
        for i in 0..3 {
            lo[i] = lo[i].min(c[i]);
            hi[i] = hi[i].max(c[i]);
        }
    }
    grid.hull(lo, hi)
}

/// The last index `j >= k` (at most [`MAX_RUN`] cells on) such that the hull of
/// `cells[from..=j]` grown by the robot radius is free and within [`MAX_SEED_SHARE`] of
/// the edge limit: the seed of the next box. `j = k` needs no query: `cells[from]` and
/// `cells[k]` are the same or consecutive path cells, whose block A* certified. The hulls grow with `j`, so freedom
/// is monotone in it: a galloping search (1, 2, 4, ... cells on), then bisection.
fn longest_run(
    grid: &CellGrid,
    cells: &[Cell],
    from: usize,
    k: usize,
    r: f64,
    limits: &CorridorLimits,
    probe: &mut Probe<'_>,
) -> usize {
    let end = (cells.len() - 1).min(k + MAX_RUN);
    let fits = |j: usize, probe: &mut Probe<'_>| {
        let seed = run_hull(grid, &cells[from..=j]).inflated(r);
        seed.size()
            .iter()
            .all(|&e| e <= MAX_SEED_SHARE * limits.max_box_m)
            && probe.is_free(&seed)
    };
    let mut lo = k;
    let mut hi = None;
    let mut step = 1;
    while lo < end {
        let j = (k + step).min(end);
        if fits(j, probe) {
            lo = j;
            step *= 2;
        } else {
            hi = Some(j);
            break;
        }
    }
    if let Some(mut hi) = hi {
        while hi - lo > 1 {
            let mid = lo + (hi - lo) / 2;
            if fits(mid, probe) {
                lo = mid;
            } else {
                hi = mid;
            }
        }
    }
    lo
}

/// How far [`settle`] moves every face of a corridor box inward, metres.
pub(crate) const SETTLE_M: f64 = 1e-9;

/// The boxes moved [`SETTLE_M`] inward on every face. A box is grown from a seed that the
/// search certified inside a larger free box, and face by face from slabs; where a face lies
/// on a voxel boundary, the f64 sum that made it may round to just below the boundary, and
/// a client asking for that box again would get the voxel beyond the face as well (say
/// `UNKNOWN`). Moved inward by far more than that rounding and far less than anything a
/// robot can tell, every returned box is free by the map's own `query_box` of its corners.
fn settle(boxes: Vec<Aabb>) -> Vec<Aabb> {
    boxes
        .into_iter()
        .map(|b| Aabb::new(b.min_m.map(|v| v + SETTLE_M), b.max_m.map(|v| v - SETTLE_M)))
        .collect()
}

/// Removes boxes that lie inside the box before or after them. Overlaps of what remains
/// still chain: a box inside its successor passes its overlap with its predecessor on.
fn drop_contained(boxes: &mut Vec<Aabb>) {
    let mut i = 0;
    while i < boxes.len() {
        let inside_prev = i > 0 && boxes[i - 1].contains(&boxes[i]);
        let inside_next = i + 1 < boxes.len() && boxes[i + 1].contains(&boxes[i]);
        if boxes.len() > 1 && (inside_prev || inside_next) {
            boxes.remove(i);
            i = i.saturating_sub(1);
        } else {
            i += 1;
        }
    }
}

/// [`drop_contained`], then [`drop_bridged`]: for a corridor joined from pieces.
pub(crate) fn simplify(mut boxes: Vec<Aabb>, r: f64, min_overlap_m: f64) -> Vec<Aabb> {
    drop_contained(&mut boxes);
    settle(drop_bridged(boxes, r, min_overlap_m))
}

/// Drops every box whose neighbours' centre regions (the boxes shrunk by the radius) share
/// a cube of edge `min_overlap_m`: the trajectory can go from one neighbour straight into the
/// other. Greedy from the start; the first and last boxes stay.
fn drop_bridged(boxes: Vec<Aabb>, r: f64, min_overlap_m: f64) -> Vec<Aabb> {
    let bridged = |a: &Aabb, b: &Aabb| {
        a.inflated(-r)
            .intersection(&b.inflated(-r))
            .is_some_and(|o| o.size().iter().all(|&e| e >= min_overlap_m))
    };
    let mut kept: Vec<Aabb> = Vec::with_capacity(boxes.len());
    for b in boxes {
        while kept.len() >= 2 && bridged(&kept[kept.len() - 2], &b) {
            kept.pop();
        }
        kept.push(b);
    }
    kept
}

/// Grows a free box face by face: two rounds over the six faces; in the first round a
/// face may take only half of the room left on its axis, so that the opposite face gets
/// its share.
fn grow(seed: Aabb, limits: &CorridorLimits, probe: &mut Probe<'_>) -> Aabb {
    let mut b = seed;
    // A face stopped by the map in the first round (its bit set) stays stopped: the box only widens on
    // the other axes, so the slab beyond the face only grows.
    let mut blocked = 0u8;
    for round in 0..2 {
        for face in 0..6 {
            if round == 1 && blocked & (1 << face) != 0 {
                continue;
            }
            let axis = face / 2;
            let upper = face % 2 == 1;
            let edge = b.max_m[axis] - b.min_m[axis];
            let mut room = (limits.max_box_m - edge).max(0.0);
            if round == 0 && !upper {
                room *= 0.5;
            }
            let to_bound = if upper {
                limits.bounds.max_m[axis] - b.max_m[axis]
            } else {
                b.min_m[axis] - limits.bounds.min_m[axis]
            };
            room = room.min(to_bound);
            if room < limits.step_m {
                continue;
            }
            let extended = |d: f64| {
                let mut e = b;
                if upper {
                    e.max_m[axis] += d;
                } else {
                    e.min_m[axis] -= d;
                }
                e
            };
            // Only the slab the face sweeps needs asking: the box itself is free.
            let slab = |d: f64| {
                let mut s = extended(d);
                if upper {
                    s.min_m[axis] = b.max_m[axis];
                } else {
                    s.max_m[axis] = b.min_m[axis];
                }
                s
            };
            let d = if probe.is_free(&slab(room)) {
                room
            } else {
                blocked |= 1 << face;
                let (mut lo, mut hi) = (0.0, room);
                while hi - lo > limits.step_m {
                    let mid = 0.5 * (lo + hi);
                    if probe.is_free(&slab(mid)) {
                        lo = mid;
                    } else {
                        hi = mid;
                    }
                }
                lo
            };
            if d > 0.0 {
                b = extended(d);
            }
        }
    }
    b
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::map::{BoxState, OccupancyMap};
    use crate::plan::worlds::{forest, SplitMix64};
    use crate::plan::UnknownSpace;

    fn limits(w: &crate::plan::worlds::World) -> CorridorLimits {
        CorridorLimits {
            max_box_m: 6.0,
            bounds: w.volume,
            step_m: 0.1,
            min_overlap_m: 0.2,
            deadline: None,
        }
    }

    fn free(map: &OccupancyMap, b: &Aabb) -> bool {
        map.query_box(b.min_m, b.max_m) == Ok(BoxState::Free)
    }

    /// The grown box is free, holds its seed, and every face is stopped by the map (one
    /// more voxel edge beyond it is not free), the edge limit or the bounds: skipping the
    /// second round for faces stopped in the first loses nothing.
    #[test]
    fn grown_boxes_are_free_and_stopped_on_every_face() {
        let mut grown = 0;
        for seed in 0..4 {
            let w = forest(seed, 0.1, 120, 40).expect("world");
            let lim = limits(&w);
            let mut rng = SplitMix64::new(seed);
            let mut probe = Probe::new(&w.map, UnknownSpace::Blocked);
            for _ in 0..200 {
                let c: [f64; 3] = std::array::from_fn(|i| {
                    rng.uniform(w.volume.min_m[i] + 1.0, w.volume.max_m[i] - 1.0)
                });
                let seed_box = Aabb::around(c, 0.4);
                if !free(&w.map, &seed_box) {
                    continue;
                }
                let b = grow(seed_box, &lim, &mut probe);
                grown += 1;
                assert!(free(&w.map, &b), "{b:?} from {seed_box:?}");
                assert!(b.contains(&seed_box));
                for face in 0..6 {
                    let (axis, upper) = (face / 2, face % 2 == 1);
                    let edge = b.max_m[axis] - b.min_m[axis];
                    let to_bound = if upper {
                        lim.bounds.max_m[axis] - b.max_m[axis]
                    } else {
                        b.min_m[axis] - lim.bounds.min_m[axis]
                    };
                    let mut slab = b;
                    if upper {
                        slab.min_m[axis] = b.max_m[axis];
                        slab.max_m[axis] = b.max_m[axis] + lim.step_m;
                    } else {
                        slab.max_m[axis] = b.min_m[axis];
                        slab.min_m[axis] = b.min_m[axis] - lim.step_m;
                    }
                    let stopped = !free(&w.map, &slab)
                        || edge > lim.max_box_m - lim.step_m
                        || to_bound < lim.step_m;
                    assert!(stopped, "face {face} of {b:?} could grow");
                }
            }
        }
        assert!(grown > 100, "{grown} boxes grown");
    }

    /// The galloping search for a seed's run finds what a scan of every run length finds.
    #[test]
    fn the_longest_run_matches_a_linear_scan() {
        let w = forest(7, 0.1, 120, 40).expect("world");
        let lim = limits(&w);
        let grid = CellGrid::centred_on(w.start_m, 0.2);
        let mut rng = SplitMix64::new(3);
        let mut probe = Probe::new(&w.map, UnknownSpace::Blocked);
        let r = 0.3;
        let mut lengths = Vec::new();
        for _ in 0..100 {
            // A random walk of neighbouring cells, drifting along x.
            let mut c = grid.cell_of(w.start_m).expect("cell");
            let mut cells = vec![c];
            for _ in 0..80 {
                let d: [i32; 3] = std::array::from_fn(|i| {
                    let u = rng.uniform(0.0, 1.0);
                    if i == 0 {
                        i32::from(u < 0.8)
                    } else {
                        (u * 3.0) as i32 - 1
                    }
                });
                c = std::array::from_fn(|i| c[i] + d[i]);
                cells.push(c);
            }
            for k in [1, 5, 20] {
                let from = k - 1;
                let got = longest_run(&grid, &cells, from, k, r, &lim, &mut probe);
                let fits = |j: usize| {
                    let s = run_hull(&grid, &cells[from..=j]).inflated(r);
                    s.size()
                        .iter()
                        .all(|&e| e <= MAX_SEED_SHARE * lim.max_box_m)
                        && free(&w.map, &s)
                };
                let end = (cells.len() - 1).min(k + MAX_RUN);
                let mut want = k;
                while want < end && fits(want + 1) {
                    want += 1;
                }
                assert_eq!(got, want, "walk from cell {k}");
                lengths.push(got - k);
            }
        }
        assert!(lengths.iter().any(|&l| l > 3), "no long runs: {lengths:?}");
        assert!(lengths.contains(&0), "no short runs: {lengths:?}");
    }

    fn cube(lo: f64, hi: f64) -> Aabb {
        Aabb::new([lo; 3], [hi; 3])
    }

    #[test]
    fn contained_boxes_are_dropped_and_the_rest_kept_in_order() {
        let mut boxes = vec![
            cube(0.0, 4.0),
            cube(1.0, 2.0),
            cube(3.0, 6.0),
            cube(5.0, 9.0),
        ];
        drop_contained(&mut boxes);
        assert_eq!(boxes, vec![cube(0.0, 4.0), cube(3.0, 6.0), cube(5.0, 9.0)]);
        let mut one = vec![cube(0.0, 1.0), cube(0.0, 1.0)];
        drop_contained(&mut one);
        assert_eq!(one.len(), 1);
    }

    #[test]
    fn a_box_is_dropped_when_its_neighbours_overlap_enough() {
        // Centre regions (shrunk by 0.5): [0.5, 3.5], [2.5, 5.5], [3.0, 7.5]: the first and
        // third share [3.0, 3.5], a 0.5 m cube.
        let boxes = vec![
            cube(0.0, 4.0),
            cube(2.0, 6.0),
            cube(2.5, 8.0),
            cube(7.0, 9.0),
        ];
        let kept = drop_bridged(boxes.clone(), 0.5, 0.5);
        assert_eq!(kept, vec![cube(0.0, 4.0), cube(2.5, 8.0), cube(7.0, 9.0)]);
        // With a larger overlap asked, all stay.
        assert_eq!(drop_bridged(boxes.clone(), 0.5, 0.6), boxes);
        // Consecutive kept boxes still overlap by the amount asked (or as before).
        for w in kept.windows(2) {
            assert!(w[0]
                .inflated(-0.5)
                .intersection(&w[1].inflated(-0.5))
                .is_some());
        }
    }
}
