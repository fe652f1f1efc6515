//! A* over grid cells (SPEC §7.1).
//!
//! Cells are cubes of edge `cell_m`, laid out so that the start lies at the centre of cell
//! `[0, 0, 0]`. A cell is traversable when the cell grown by the robot radius is free (one
//! box query, cached). Moves go to the 26 neighbours; a diagonal move also needs every
//! cell of the 2×2(×2) block it cuts through, so the robot's swept box of every move is
//! free and neighbouring corridor boxes can share volume. Step costs are Euclidean; the
//! heuristic is the 3-D octile distance, exact on an empty grid and so admissible and
//! consistent.

use std::cmp::Ordering;
use std::collections::BinaryHeap;
use std::time::Instant;

use rustc_hash::FxHashMap;

use super::probe::Probe;
use super::types::Aabb;

/// A cell index, relative to the start's cell.
pub(crate) type Cell = [i32; 3];

/// The cell layout of one search.
#[derive(Debug, Clone, Copy)]
pub(crate) struct CellGrid {
    /// Lower corner of cell `[0, 0, 0]`.
    pub origin_m: [f64; 3],
    pub cell_m: f64,
}

impl CellGrid {
    /// Cells of edge `cell_m` with `start` at the centre of cell `[0, 0, 0]`.
    pub fn centred_on(start: [f64; 3], cell_m: f64) -> CellGrid {
        CellGrid {
            origin_m: start.map(|c| c - 0.5 * cell_m),
            cell_m,
        }
    }

    /// The cell holding `p` (`None` when far beyond any realistic search).
    pub fn cell_of(&self, p: [f64; 3]) -> Option<Cell> {
        let mut c = [0; 3];
        for i in 0..3 {
            let f = ((p[i] - self.origin_m[i]) / self.cell_m).floor();
            if f.is_nan() || f.abs() >= f64::from(1 << 20) {
                return None;
            }
            c[i] = f as i32;
        }
        Some(c)
    }

    /// The cell's cube.
    pub fn cell_box(&self, c: Cell) -> Aabb {
        let min: [f64; 3] =
            std::array::from_fn(|i| self.origin_m[i] + f64::from(c[i]) * self.cell_m);
        Aabb::new(min, min.map(|v| v + self.cell_m))
    }

    /// The smallest box holding both cells.
    pub fn hull(&self, a: Cell, b: Cell) -> Aabb {
        let lo: Cell = std::array::from_fn(|i| a[i].min(b[i]));
        let hi: Cell = std::array::from_fn(|i| a[i].max(b[i]));
        let l = self.cell_box(lo);
        let h = self.cell_box(hi);
        Aabb::new(l.min_m, h.max_m)
    }

    /// Centre of a cell.
    pub fn centre(&self, c: Cell) -> [f64; 3] {
        self.cell_box(c).centre()
    }
}

/// Limits of one search.
#[derive(Debug, Clone, Copy)]
pub(crate) struct SearchLimits {
    /// Cells whose centre lies outside are never entered.
    pub bounds: Aabb,
    /// Most cells expanded.
    pub node_budget: usize,
    pub deadline: Option<Instant>,
}

/// Why a search found no path.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum SearchFailure {
    /// Every reachable cell inside the bounds was expanded.
    Exhausted {
        expanded: usize,
    },
    /// The node budget ran out first.
    Budget {
        expanded: usize,
    },
    Deadline {
        expanded: usize,
    },
}

/// A path of cells from the start's to the goal's, and the search's size.
#[derive(Debug, Clone)]
pub(crate) struct CellPath {
    pub cells: Vec<Cell>,
    pub expanded: usize,
}

#[derive(Debug, Clone, Copy)]
struct Open {
    f: f64,
    g: f64,
    cell: Cell,
}

impl PartialEq for Open {
    fn eq(&self, o: &Self) -> bool {
        self.cmp(o) == Ordering::Equal
    }
}
impl Eq for Open {}
impl PartialOrd for Open {
    fn partial_cmp(&self, o: &Self) -> Option<Ordering> {
        Some(self.cmp(o))
    }
}
impl Ord for Open {
    // BinaryHeap is a max-heap: the smallest f comes first; among equal f the larger g
    // (the node nearer the goal), which keeps open-space searches close to the line.
    fn cmp(&self, o: &Self) -> Ordering {
        o.f.total_cmp(&self.f).then(self.g.total_cmp(&o.g))
    }
}

/// What the search knows of a cell: whether it is traversable (asked once), and its
/// A* record once reached.
#[derive(Debug, Clone, Copy)]
struct Node {
    /// Cost from the start, in cell edges; infinite until reached.
    g: f64,
    /// `UNASKED`, `PASSABLE` or `BLOCKED`.
    passable: u8,
    /// Index (see [`nb`]) of the step that reached this cell from its parent.
    step: u8,
    closed: bool,
}

const UNASKED: u8 = 0;
const PASSABLE: u8 = 1;
const BLOCKED: u8 = 2;
/// `nb([0, 0, 0])`: no step (the start).
const NO_STEP: u8 = 13;

const UNSEEN: Node = Node {
    g: f64::INFINITY,
    passable: UNASKED,
    step: NO_STEP,
    closed: false,
};

/// Cells in pages of 8×8×8 found through a hash map, with the last page remembered:
/// a search touches cells near each other, so most lookups skip the hash.
#[derive(Debug, Default)]
struct Nodes {
    index: FxHashMap<u64, u32>,
    pages: Vec<Box<[Node; 512]>>,
    last: Option<(u64, u32)>,
}

impl Nodes {
    #[inline]
    fn get(&mut self, c: Cell) -> &mut Node {
        const M: u64 = (1 << 21) - 1;
        let key = ((c[0] >> 3) as u64 & M)
            | ((c[1] >> 3) as u64 & M) << 21
            | ((c[2] >> 3) as u64 & M) << 42;
        let page = match self.last {
            Some((k, p)) if k == key => p,
            _ => {
                let next = self.pages.len() as u32;
                let p = *self.index.entry(key).or_insert(next);
                if p == next {
                    self.pages.push(Box::new([UNSEEN; 512]));
                }
                self.last = Some((key, p));
                p
            }
        };
        let local = (c[0] & 7 | (c[1] & 7) << 3 | (c[2] & 7) << 6) as usize;
        &mut self.pages[page as usize][local]
    }
}

/// Octile distance in cells between two cells (exact shortest 26-connected path length
/// with Euclidean step costs when nothing is in the way).
pub(crate) fn octile(a: Cell, b: Cell) -> f64 {
    let mut d = [0i64; 3];
    for i in 0..3 {
        d[i] = (i64::from(a[i]) - i64::from(b[i])).abs();
    }
    d.sort_unstable();
    let (d3, d2, d1) = (d[0] as f64, d[1] as f64, d[2] as f64);
    3f64.sqrt() * d3 + 2f64.sqrt() * (d2 - d3) + (d1 - d2)
}

/// Index of offset `d` (each -1..=1) in a 3×3×3 neighbourhood.
#[inline]
fn nb(d: [i32; 3]) -> usize {
    ((d[0] + 1) + 3 * (d[1] + 1) + 9 * (d[2] + 1)) as usize
}

/// The A* search (see the module docs). Each cell's traversability (the cell grown by
/// the robot radius is free, and its centre is inside the bounds) is asked at most once.
pub(crate) fn search(
    grid: &CellGrid,
    start: Cell,
    goal: Cell,
    limits: &SearchLimits,
    robot_radius_m: f64,
    probe: &mut Probe<'_>,
) -> Result<CellPath, SearchFailure> {
    let mut nodes = Nodes::default();
    let passable = |nodes: &mut Nodes, c: Cell, probe: &mut Probe<'_>| {
        if nodes.get(c).passable == UNASKED {
            let ok = limits.bounds.contains_point(grid.centre(c), 0.0)
                && probe.is_free(&grid.cell_box(c).inflated(robot_radius_m));
            nodes.get(c).passable = if ok { PASSABLE } else { BLOCKED };
        }
        nodes.get(c).passable == PASSABLE
    };
    let mut open = BinaryHeap::new();
    *nodes.get(start) = Node {
        g: 0.0,
        passable: PASSABLE,
        step: NO_STEP,
        closed: false,
    };
    open.push(Open {
        f: octile(start, goal),
        g: 0.0,
        cell: start,
    });
    let mut expanded = 0usize;
    let mut around = [false; 27];
    while let Some(Open { g, cell, .. }) = open.pop() {
        let node = nodes.get(cell);
        if node.closed || g > node.g {
            continue;
        }
        node.closed = true;
        if cell == goal {
            let mut cells = vec![goal];
            let mut c = goal;
            while c != start {
                let d = i32::from(nodes.get(c).step);
                if d == i32::from(NO_STEP) {
                    break;
                }
                let d = [d % 3 - 1, d / 3 % 3 - 1, d / 9 - 1];
                c = std::array::from_fn(|i| c[i] - d[i]);
                cells.push(c);
            }
            cells.reverse();
            return Ok(CellPath { cells, expanded });
        }
        expanded += 1;
        if expanded > limits.node_budget {
            return Err(SearchFailure::Budget { expanded });
        }
        if expanded.is_multiple_of(256) {
            if let Some(d) = limits.deadline {
                if Instant::now() >= d {
                    return Err(SearchFailure::Deadline { expanded });
                }
            }
        }
        // Traversability of the whole neighbourhood, once.
        for dz in -1..=1 {
            for dy in -1..=1 {
                for dx in -1..=1 {
                    let d = [dx, dy, dz];
                    around[nb(d)] = d == [0, 0, 0]
                        || passable(&mut nodes, std::array::from_fn(|i| cell[i] + d[i]), probe);
                }
            }
        }
        for dz in -1..=1i32 {
            for dy in -1..=1i32 {
                for dx in -1..=1i32 {
                    if (dx, dy, dz) == (0, 0, 0) || !around[nb([dx, dy, dz])] {
                        continue;
                    }
                    // Every cell of the block between `cell` and the neighbour.
                    let block_free = (0..=dz.abs()).all(|bz| {
                        (0..=dy.abs()).all(|by| {
                            (0..=dx.abs()).all(|bx| around[nb([bx * dx, by * dy, bz * dz])])
                        })
                    });
                    if !block_free {
                        continue;
                    }
                    let n: Cell = [cell[0] + dx, cell[1] + dy, cell[2] + dz];
                    let ng = g + f64::from(dx * dx + dy * dy + dz * dz).sqrt();
                    let rec = nodes.get(n);
                    if !rec.closed && ng < rec.g {
                        rec.g = ng;
                        rec.step = nb([dx, dy, dz]) as u8;
                        open.push(Open {
                            f: ng + octile(n, goal),
                            g: ng,
                            cell: n,
                        });
                    }
                }
            }
        }
    }
    Err(SearchFailure::Exhausted { expanded })
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]

    use std::collections::BTreeMap;

    use super::*;
    use crate::map::OccupancyMap;
    use crate::plan::worlds::SplitMix64;

    /// Dijkstra over the same graph (same moves, same passability), no heuristic.
    fn dijkstra(
        grid: &CellGrid,
        start: Cell,
        goal: Cell,
        bounds: &Aabb,
        r: f64,
        probe: &mut Probe<'_>,
    ) -> Option<f64> {
        let mut free: FxHashMap<Cell, bool> = FxHashMap::default();
        let mut pass = |c: Cell, probe: &mut Probe<'_>| {
            *free.entry(c).or_insert_with(|| {
                bounds.contains_point(grid.centre(c), 0.0)
                    && probe.is_free(&grid.cell_box(c).inflated(r))
            })
        };
        let mut dist: FxHashMap<Cell, f64> = FxHashMap::default();
        // Keyed by (cost bits, cell): costs are non-negative, so bit order is numeric order.
        let mut queue: BTreeMap<(u64, Cell), ()> = BTreeMap::new();
        dist.insert(start, 0.0);
        queue.insert((0f64.to_bits(), start), ());
        while let Some(((bits, c), ())) = queue.pop_first() {
            let d = f64::from_bits(bits);
            if d > dist[&c] {
                continue;
            }
            if c == goal {
                return Some(d);
            }
            for dz in -1..=1i32 {
                for dy in -1..=1i32 {
                    for dx in -1..=1i32 {
                        if (dx, dy, dz) == (0, 0, 0) {
                            continue;
                        }
                        let mut ok = true;
                        for bz in 0..=dz.abs() {
                            for by in 0..=dy.abs() {
                                for bx in 0..=dx.abs() {
                                    if (bx, by, bz) != (0, 0, 0) {
                                        let b = [c[0] + bx * dx, c[1] + by * dy, c[2] + bz * dz];
                                        ok &= pass(b, probe);
                                    }
                                }
                            }
                        }
                        if !ok {
                            continue;
                        }
                        let n = [c[0] + dx, c[1] + dy, c[2] + dz];
                        let nd = d + f64::from(dx * dx + dy * dy + dz * dz).sqrt();
                        if dist.get(&n).is_none_or(|&x| nd < x) {
                            dist.insert(n, nd);
                            queue.insert((nd.to_bits(), n), ());
                        }
                    }
                }
            }
        }
        None
    }

    #[test]
    fn a_star_finds_dijkstras_cost_on_random_worlds() {
        let mut paths = 0;
        for seed in 0..20u64 {
            let mut rng = SplitMix64::new(seed);
            let mut map = OccupancyMap::new(0.1).unwrap();
            let volume = Aabb::new([0.0; 3], [6.0, 6.0, 2.0]);
            map.fill_box(volume.min_m, volume.max_m, -2.0).unwrap();
            for _ in 0..25 {
                let c = [
                    rng.uniform(0.0, 6.0),
                    rng.uniform(0.0, 6.0),
                    rng.uniform(0.0, 2.0),
                ];
                let s = [
                    rng.uniform(0.2, 1.2),
                    rng.uniform(0.2, 1.2),
                    rng.uniform(0.2, 2.0),
                ];
                let lo = std::array::from_fn(|i| c[i] - 0.5 * s[i]);
                let hi = std::array::from_fn(|i| c[i] + 0.5 * s[i]);
                map.fill_box(lo, hi, 3.5).unwrap();
            }
            let start = [0.45, 0.45, 1.0];
            let goal = [5.55, 5.55, 1.0];
            map.fill_box([0.0, 0.0, 0.5], [0.9, 0.9, 1.5], -2.0)
                .unwrap();
            map.fill_box([5.1, 5.1, 0.5], [6.0, 6.0, 1.5], -2.0)
                .unwrap();
            let grid = CellGrid::centred_on(start, 0.3);
            let (s, g) = (grid.cell_of(start).unwrap(), grid.cell_of(goal).unwrap());
            let limits = SearchLimits {
                bounds: volume,
                node_budget: 1_000_000,
                deadline: None,
            };
            let mut probe = Probe::new(&map, false);
            let found = search(&grid, s, g, &limits, 0.1, &mut probe);
            let reference = dijkstra(&grid, s, g, &volume, 0.1, &mut probe);
            match (found, reference) {
                (Ok(p), Some(best)) => {
                    let cost: f64 = p
                        .cells
                        .windows(2)
                        .map(|w| {
                            let d: [i32; 3] = std::array::from_fn(|i| w[1][i] - w[0][i]);
                            assert!(d.iter().all(|x| x.abs() <= 1), "seed {seed}: a jump");
                            f64::from(d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt()
                        })
                        .sum();
                    assert!((cost - best).abs() < 1e-9, "seed {seed}: {cost} vs {best}");
                    assert_eq!((p.cells[0], *p.cells.last().unwrap()), (s, g));
                    paths += 1;
                }
                (Err(SearchFailure::Exhausted { .. }), None) => {}
                (a, b) => panic!("seed {seed}: A* {a:?}, Dijkstra {b:?}"),
            }
        }
        assert!(paths >= 10, "only {paths} of 20 worlds had a path");
    }

    #[test]
    fn octile_is_exact_on_an_empty_grid() {
        assert!((octile([0; 3], [3, 1, 0]) - (2.0 + 2f64.sqrt())).abs() < 1e-12);
        assert!((octile([0; 3], [-2, 2, 2]) - 2.0 * 3f64.sqrt()).abs() < 1e-12);
    }
}
