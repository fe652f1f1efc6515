//! A* over grid cells: the planner's path search (see [the planner's design](super)).
//!
//! The search knows cells only by index; what a cell is (traversable, traversable at a
//! higher cost, or blocked) the caller answers, once per cell. Moves go to the 26
//! neighbours. With [`Moves::Swept`] a diagonal move also needs every cell of the 2×2(×2)
//! block it cuts through, so the robot's swept box of every move is free and neighbouring
//! corridor boxes can share volume; with [`Moves::Any`] it needs the target cell alone
//! (the relaxed coarse graph of [`super::path`]). Step costs are Euclidean (times
//! [`MIXED_COST`] into a [`Pass::Mixed`] cell); the heuristic is the 3-D octile distance,
//! exact on an empty grid and so admissible and consistent. With a weight `w > 1` on the
//! heuristic the search is weighted A* without reopening: the path it returns costs at
//! most `w` times the cheapest one on the same graph.
use std::cmp::Ordering;
use std::collections::BinaryHeap;
use std::time::Instant;

use rustc_hash::FxHashMap;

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

/// What a cell is to the search (the caller's answer, asked once per cell).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Pass {
    /// Traversable.
    Free,
    /// Traversable, each step into it costing [`MIXED_COST`] times its length.
    Mixed,
    /// Traversable, each step into it costing [`WEAK_COST`] times its length.
    Weak,
    Blocked,
}

/// The cost factor of a step into a [`Pass::Mixed`] cell.
pub(crate) const MIXED_COST: f64 = 2.0;
/// The cost factor of a step into a [`Pass::Weak`] cell.
pub(crate) const WEAK_COST: f64 = 6.0;

/// Which moves the search makes between traversable cells.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Moves {
    /// A move needs every cell of the block it cuts through (the swept box is free).
    Swept,
    /// A move needs its target cell only.
    Any,
}

/// Limits and settings of one search.
#[derive(Debug, Clone, Copy)]
pub(crate) struct SearchLimits {
    /// Most cells expanded.
    pub node_budget: usize,
    pub deadline: Option<Instant>,
    /// Weight of the heuristic, >= 1 (1: plain A*, the cheapest path).
    pub weight: f64,
    pub moves: Moves,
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

/// An open-list entry. `f` and `g` are the bits of non-negative finite costs, whose
/// unsigned order is their numeric order (and `f64::total_cmp`'s), so the heap compares
/// integers; `id` is the cell's slot in [`Nodes`]. Packed to 20 bytes (from 32 with
/// f64 costs and the cell): the heap's sifting moves entries around and the heap
/// dominates the search's own time. Fields are only ever read by value. Comparisons
/// agree exactly with comparing the f64 costs, so the heap (and the search) pops the
/// same entries in the same order, ties included.
#[derive(Debug, Clone, Copy)]
#[repr(C, packed(4))]
struct Open {
    f: u64,
    g: u64,
    id: u32,
}

impl Open {
    fn new(f: f64, g: f64, id: u32) -> Open {
        Open {
            f: f.to_bits(),
            g: g.to_bits(),
            id,
        }
    }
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
        let (f, g, of, og) = (self.f, self.g, o.f, o.g);
        of.cmp(&f).then(g.cmp(&og))
    }
}

/// What the search knows of a cell: whether it is traversable (asked once), and its
/// A* record once reached.
#[derive(Debug, Clone, Copy)]
struct Node {
    /// Cost from the start, in cell edges; infinite until reached.
    g: f64,
    /// `UNASKED`, `PASSABLE`, `MIXED`, `WEAK` or `BLOCKED`.
    passable: u8,
    /// Index (see [`OFFSET`]) of the step that reached this cell from its parent.
    step: u8,
    closed: bool,
}

const UNASKED: u8 = 0;
const PASSABLE: u8 = 1;
const BLOCKED: u8 = 2;
const MIXED: u8 = 3;
const WEAK: u8 = 4;
/// The index of `[0, 0, 0]` in [`OFFSET`]: no step (the start).
const NO_STEP: u8 = 13;

const UNSEEN: Node = Node {
    g: f64::INFINITY,
    passable: UNASKED,
    step: NO_STEP,
    closed: false,
};

/// log2 of a page's edge in cells.
const PAGE_SHIFT: i32 = 3;
/// The mask of a cell's coordinate within its page (the page's edge, less one).
const PAGE_MASK: i32 = (1 << PAGE_SHIFT) - 1;
/// Cells in a page.
const PAGE_CELLS: usize = 1 << (3 * PAGE_SHIFT);
/// A neighbour page not looked up yet.
const NO_PAGE: u32 = u32::MAX;

/// Cells in pages of 8×8×8, stored one after another in one array, so a cell is named by
/// its slot there (page × 512 + place in the page). Pages are found through a hash map by
/// their page coordinates, but each page also remembers its 26 neighbour pages once
/// looked up: gathering a cell's 3×3×3 neighbourhood, which spans up to 8 pages, then
/// costs array reads only, with no hashing in the search's inner loop.
#[derive(Debug)]
struct Nodes {
    /// Page coordinates (cell coordinates `>> PAGE_SHIFT`, packed) to page number.
    index: FxHashMap<u64, u32>,
    /// Page number to page coordinates.
    corner: Vec<Cell>,
    /// Page number to its neighbour pages, by [`OFFSET`] of the page offset (13: itself).
    adj: Vec<[u32; 27]>,
    /// Page `p`'s cells at `p * PAGE_CELLS..`, x fastest.
    slots: Vec<Node>,
}

impl Nodes {
    /// An empty store with room for `pages` pages before it must grow (and copy).
    fn with_capacity(pages: usize) -> Nodes {
        Nodes {
            index: FxHashMap::default(),
            corner: Vec::with_capacity(pages),
            adj: Vec::with_capacity(pages),
            slots: Vec::with_capacity(pages * PAGE_CELLS),
        }
    }

    /// The number of the page at page coordinates `pc`, made (all `UNSEEN`) if new.
    fn page(&mut self, pc: Cell) -> u32 {
        const M: u64 = (1 << 21) - 1;
        let key = (pc[0] as u64 & M) | (pc[1] as u64 & M) << 21 | (pc[2] as u64 & M) << 42;
        let next = self.corner.len() as u32;
        let p = *self.index.entry(key).or_insert(next);
        if p == next {
            // Slots are u32; 2^23 pages would be 64 GiB of nodes, past any node budget.
            assert!(next < 1 << (32 - 3 * PAGE_SHIFT), "A* node store is full");
            let next = next as usize;
            self.corner.push(pc);
            self.adj.push([NO_PAGE; 27]);
            self.adj[next][13] = p;
            self.slots.extend(std::iter::repeat_n(UNSEEN, PAGE_CELLS));
        }
        p
    }

    /// The slot of cell `c`, its page made if new.
    fn id(&mut self, c: Cell) -> u32 {
        let p = self.page(c.map(|v| v >> PAGE_SHIFT));
        let local = c[0] & PAGE_MASK
            | (c[1] & PAGE_MASK) << PAGE_SHIFT
            | (c[2] & PAGE_MASK) << (2 * PAGE_SHIFT);
        p << (3 * PAGE_SHIFT) | local as u32
    }

    /// The cell in slot `id`.
    fn cell(&self, id: u32) -> Cell {
        let pc = self.corner[(id >> (3 * PAGE_SHIFT)) as usize];
        let l = id as i32 & (PAGE_CELLS as i32 - 1);
        std::array::from_fn(|i| pc[i] << PAGE_SHIFT | (l >> (i as i32 * PAGE_SHIFT)) & PAGE_MASK)
    }

    /// The slots of the 3×3×3 cells around the cell in slot `id`, by [`OFFSET`] of the offset;
    /// pages are made as needed.
    fn neighbourhood(&mut self, id: u32, out: &mut [u32; 27]) {
        let p = id >> (3 * PAGE_SHIFT);
        let l = id as i32 & (PAGE_CELLS as i32 - 1);
        // Per axis and offset -1, 0, 1: the page offset (0..=2, i.e. -1..=1 shifted) and
        // the coordinate within that page.
        let mut page_off = [[0u32; 3]; 3];
        let mut within = [[0u32; 3]; 3];
        for (i, (po, w)) in page_off.iter_mut().zip(&mut within).enumerate() {
            let c = (l >> (i as i32 * PAGE_SHIFT)) & PAGE_MASK;
            for d in 0..3 {
                let v = c + d as i32 - 1;
                po[d] = ((v >> PAGE_SHIFT) + 1) as u32;
                w[d] = ((v & PAGE_MASK) << (i as i32 * PAGE_SHIFT)) as u32;
            }
        }
        let mut k = 0;
        for dz in 0..3 {
            for dy in 0..3 {
                for dx in 0..3 {
                    let pk = (page_off[0][dx] + 3 * page_off[1][dy] + 9 * page_off[2][dz]) as usize;
                    let mut q = self.adj[p as usize][pk];
                    if q == NO_PAGE {
                        q = self.neighbour_page(p, pk);
                    }
                    out[k] = q << (3 * PAGE_SHIFT) | within[0][dx] | within[1][dy] | within[2][dz];
                    k += 1;
                }
            }
        }
    }

    /// Page `p`'s neighbour `pk` (see [`OFFSET`]), looked up (or made) and remembered on both.
    #[cold]
    fn neighbour_page(&mut self, p: u32, pk: usize) -> u32 {
        let d = OFFSET[pk];
        let pc = self.corner[p as usize];
        let q = self.page(std::array::from_fn(|i| pc[i] + d[i]));
        self.adj[p as usize][pk] = q;
        self.adj[q as usize][26 - pk] = p;
        q
    }
}

/// Octile distance in cells between two cells (exact shortest 26-connected path length
/// with Euclidean step costs when nothing is in the way).
pub(crate) fn octile(a: Cell, b: Cell) -> f64 {
    let d: [i64; 3] = std::array::from_fn(|i| (i64::from(a[i]) - i64::from(b[i])).abs());
    // Sorted without a sort: smallest, middle, largest.
    let lo = d[0].min(d[1]).min(d[2]);
    let hi = d[0].max(d[1]).max(d[2]);
    let mid = d[0] + d[1] + d[2] - lo - hi;
    let (d3, d2, d1) = (lo as f64, mid as f64, hi as f64);
    3f64.sqrt() * d3 + 2f64.sqrt() * (d2 - d3) + (d1 - d2)
}

/// The offsets of a 3×3×3 neighbourhood, x fastest: offset `d` (each -1..=1) is at
/// `(d[0] + 1) + 3 * (d[1] + 1) + 9 * (d[2] + 1)`, so 13 is `[0, 0, 0]` and `26 - k` is
/// the opposite of `k`. Moves, neighbour pages and neighbourhoods are indexed so.
const OFFSET: [Cell; 27] = {
    let mut o = [[0; 3]; 27];
    let mut k = 0;
    while k < 27 {
        o[k] = [k as i32 % 3 - 1, k as i32 / 3 % 3 - 1, k as i32 / 9 - 1];
        k += 1;
    }
    o
};

/// For each move (by [`OFFSET`]), the bits (by [`OFFSET`]) of the cells of the block it cuts
/// through, itself included: the move is allowed iff all of them are traversable.
const BLOCK: [u32; 27] = {
    let mut m = [0u32; 27];
    let mut k = 0;
    while k < 27 {
        let d = OFFSET[k];
        let mut b = 0;
        while b < 8 {
            // Corner `b` of the block: each axis either 0 or the move's offset.
            let c = [d[0] * (b & 1), d[1] * (b >> 1 & 1), d[2] * (b >> 2 & 1)];
            m[k] |= 1 << ((c[0] + 1) + 3 * (c[1] + 1) + 9 * (c[2] + 1));
            b += 1;
        }
        k += 1;
    }
    m
};

/// The A* search (see the module docs) from cell `start` to cell `goal`. `space` says what
/// each cell is; it is asked at most once per cell, and never for `start` (traversable).
pub(crate) fn search(
    start: Cell,
    goal: Cell,
    limits: &SearchLimits,
    space: &mut impl FnMut(Cell) -> Pass,
) -> Result<CellPath, SearchFailure> {
    let w = limits.weight;
    let step_cost: [f64; 27] = std::array::from_fn(|k| {
        let d = OFFSET[k];
        f64::from(d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt()
    });
    // Room for 128 pages (1 MiB; a typical search makes ~100) up front: growing copies all
    // pages.
    let mut nodes = Nodes::with_capacity(128);
    let start_id = nodes.id(start);
    nodes.slots[start_id as usize] = Node {
        g: 0.0,
        passable: PASSABLE,
        step: NO_STEP,
        closed: false,
    };
    let mut open = BinaryHeap::new();
    open.push(Open::new(w * octile(start, goal), 0.0, start_id));
    let mut expanded = 0usize;
    let mut around = [0u32; 27];
    while let Some(Open { g, id, .. }) = open.pop() {
        let g = f64::from_bits(g);
        let node = &mut nodes.slots[id as usize];
        if node.closed || g > node.g {
            continue;
        }
        node.closed = true;
        let cell = nodes.cell(id);
        if cell == goal {
            let mut cells = vec![goal];
            let mut c = goal;
            while c != start {
                let id = nodes.id(c);
                let d = nodes.slots[id as usize].step;
                if d == NO_STEP {
                    break;
                }
                let d = OFFSET[usize::from(d)];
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
        // Traversability of the whole neighbourhood, once, as bits by `OFFSET` index.
        nodes.neighbourhood(id, &mut around);
        let mut free = 1u32 << NO_STEP;
        let mut mixed = 0u32;
        let mut weak = 0u32;
        for (k, &slot) in around.iter().enumerate() {
            let n = &mut nodes.slots[slot as usize];
            if n.passable == UNASKED {
                let d = OFFSET[k];
                let c: Cell = std::array::from_fn(|i| cell[i] + d[i]);
                n.passable = match space(c) {
                    Pass::Free => PASSABLE,
                    Pass::Mixed => MIXED,
                    Pass::Weak => WEAK,
                    Pass::Blocked => BLOCKED,
                };
            }
            match n.passable {
                PASSABLE => free |= 1 << k,
                MIXED => {
                    free |= 1 << k;
                    mixed |= 1 << k;
                }
                WEAK => {
                    free |= 1 << k;
                    weak |= 1 << k;
                }
                _ => {}
            }
        }
        // The moves in `OFFSET` order (the order they are pushed in decides ties in the heap).
        for (k, &slot) in around.iter().enumerate() {
            let needs = match limits.moves {
                Moves::Swept => BLOCK[k],
                Moves::Any => 1 << k,
            };
            if needs & !free != 0 || k == usize::from(NO_STEP) {
                continue;
            }
            let rec = &mut nodes.slots[slot as usize];
            let factor = if mixed & 1 << k != 0 {
                MIXED_COST
            } else if weak & 1 << k != 0 {
                WEAK_COST
            } else {
                1.0
            };
            let ng = g + step_cost[k] * factor;
            if !rec.closed && ng < rec.g {
                rec.g = ng;
                rec.step = k as u8;
                let d = OFFSET[k];
                let n: Cell = std::array::from_fn(|i| cell[i] + d[i]);
                open.push(Open::new(ng + w * octile(n, goal), ng, slot));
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
    use crate::plan::probe::Probe;
    use crate::plan::worlds::SplitMix64;
    use crate::plan::UnknownSpace;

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
                node_budget: 1_000_000,
                deadline: None,
                weight: 1.0,
                moves: Moves::Swept,
            };
            let mut probe = Probe::new(&map, UnknownSpace::Blocked);
            let mut space = |c: Cell| {
                let ok = volume.contains_point(grid.centre(c), 0.0)
                    && probe.is_free(&grid.cell_box(c).inflated(0.1));
                if ok {
                    Pass::Free
                } else {
                    Pass::Blocked
                }
            };
            let found = search(s, g, &limits, &mut space);
            let weighted = search(
                s,
                g,
                &SearchLimits {
                    weight: 2.0,
                    ..limits
                },
                &mut space,
            );
            let reference = dijkstra(&grid, s, g, &volume, 0.1, &mut probe);
            let cost = |p: &CellPath| -> f64 {
                p.cells
                    .windows(2)
                    .map(|w| {
                        let d: [i32; 3] = std::array::from_fn(|i| w[1][i] - w[0][i]);
                        f64::from(d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt()
                    })
                    .sum()
            };
            match (&weighted, reference) {
                (Ok(p), Some(best)) => {
                    let c = cost(p);
                    assert!(
                        c <= 2.0 * best + 1e-9,
                        "seed {seed}: weighted {c} vs {best}"
                    );
                }
                (Err(SearchFailure::Exhausted { .. }), None) => {}
                (a, b) => panic!("seed {seed}: weighted A* {a:?}, Dijkstra {b:?}"),
            }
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
