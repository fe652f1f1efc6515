//! The path phase: which cell grids are searched, and how (see [the planner's design](super),
//! section *Path*).
//!
//! With the default cell size the search is hierarchical, on two grids laid out so that the
//! start is the centre of cell `[0, 0, 0]` of both: fine cells of edge `c` and coarse cells
//! of edge `3c`, each coarse cell the 3×3×3 block of fine cells around its centre.
//!
//! 1. **The relaxed coarse graph.** A coarse cell is [`Pass::Free`] when the coarse cell
//!    grown by the robot radius is free (one box query, which certifies its 27 fine cells
//!    at once) and every fine centre in it is inside the bounds; [`Pass::Mixed`] when it is
//!    not, but its centre fine cell is traversable; [`Pass::Weak`] when only another of its
//!    fine cells is; else [`Pass::Blocked`]. Moves go to any traversable neighbour (no
//!    swept-block rule), a step into a mixed cell costing twice its length, into a weak one
//!    six times. Every fine path projects onto a path of this graph, so when the coarse
//!    search exhausts it there is no fine path either: `NoPath` without searching the fine
//!    grid.
//! 2. **Kept as it is** when every cell of the coarse path is free and every move's swept
//!    block too: the path is then a path of the strict coarse grid, as safe as a fine one.
//! 3. **Refined** otherwise: the fine grid is searched inside a tube, the coarse path's
//!    cells and their neighbours; a fine cell whose coarse cell is free needs no query of
//!    its own. If the tube holds no fine path (a gap wide enough for a fine cell's centre
//!    but not for the robot), the mixed and weak cells within two coarse cells of where the
//!    fine search stopped, and not reached by it, are banned from the coarse graph and
//!    steps 1–3 repeat, up to [`MAX_REPAIRS`] times; then the whole fine grid (inside the
//!    bounds) is searched, which alone decides `NoPath` once cells are banned.
//!
//! Every search is weighted A* ([`PATH_WEIGHT`]): the path costs at most that many times
//! the cheapest path on its graph. The node budget and the deadline cover all searches
//! together.

use std::time::Instant;

use rustc_hash::{FxHashMap, FxHashSet};

use super::astar::{self, Cell, CellGrid, Moves, Pass, SearchFailure, SearchLimits};
use super::probe::Probe;
use super::types::Aabb;

/// The weight of the A* heuristic in every path search.
pub(crate) const PATH_WEIGHT: f64 = 2.0;

/// Coarse cells banned (and coarse searches redone) before the whole fine grid is searched.
const MAX_REPAIRS: usize = 8;

/// Coarse cells are this many fine cells on an edge.
pub(crate) const COARSE_FACTOR: i32 = 3;

/// What to search.
#[derive(Debug, Clone, Copy)]
pub(crate) struct PathSpec {
    pub start_m: [f64; 3],
    /// The fine cell holding the goal (validated as traversable by the caller).
    pub goal_cell: Cell,
    /// Edge of the fine cells.
    pub cell_m: f64,
    /// Search a coarse grid first (the default cell size).
    pub hierarchical: bool,
    /// Cells whose centre lies outside are never entered.
    pub bounds: Aabb,
    pub robot_radius_m: f64,
    pub node_budget: usize,
    pub deadline: Option<Instant>,
}

/// How the path was found (see [the planner's design](super), section *Path*).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum PathSearch {
    /// No path search ran (the plan failed before it).
    #[default]
    None,
    /// One grid, the request's cell size.
    Single,
    /// The coarse path, kept as it is.
    Coarse,
    /// The fine grid, inside a tube around the coarse path.
    Tube,
    /// The whole fine grid, after the tubes held no path.
    Whole,
    /// None: the previous plan's corridor was reused whole.
    Reused,
}

/// A path of cells of `grid`, from the start's to the goal's.
#[derive(Debug, Clone)]
pub(crate) struct FoundPath {
    pub grid: CellGrid,
    pub cells: Vec<Cell>,
    pub expanded: usize,
    pub found: PathSearch,
}

/// Why no path came back, with the cells expanded by all searches.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct PathFailure {
    pub failure: SearchFailure,
    pub expanded: usize,
}

/// The coarse cell holding fine cell `f`.
fn parent(f: Cell) -> Cell {
    f.map(|v| (v + 1).div_euclid(COARSE_FACTOR))
}

/// The 27 fine-cell offsets of a coarse cell, its centre first, then by distance.
fn fine_offsets() -> [Cell; 27] {
    let mut o: [Cell; 27] = std::array::from_fn(|k| {
        let k = k as i32;
        [k % 3 - 1, k / 3 % 3 - 1, k / 9 - 1]
    });
    o.sort_by_key(|d| d[0].abs() + d[1].abs() + d[2].abs());
    o
}

/// The cells' answers, cached, on both grids.
struct Space<'p, 'm> {
    probe: &'p mut Probe<'m>,
    r: f64,
    bounds: Aabb,
    fine: CellGrid,
    coarse: CellGrid,
    /// Coarse cell grown by the radius is free.
    coarse_free: FxHashMap<Cell, bool>,
    coarse_pass: FxHashMap<Cell, Pass>,
    fine_free: FxHashMap<Cell, bool>,
    offsets: [Cell; 27],
}

impl Space<'_, '_> {
    fn coarse_inflated_free(&mut self, c: Cell) -> bool {
        if let Some(&b) = self.coarse_free.get(&c) {
            return b;
        }
        let b = self
            .probe
            .is_free(&self.coarse.cell_box(c).inflated(self.r));
        self.coarse_free.insert(c, b);
        b
    }

    /// Whether fine cell `f` is traversable: its centre in the bounds and the cell grown by
    /// the radius free. With `via_coarse` the coarse cell is asked first (one query that
    /// may answer for 27 fine cells).
    fn fine(&mut self, f: Cell, via_coarse: bool) -> bool {
        if let Some(&b) = self.fine_free.get(&f) {
            return b;
        }
        let b = self.bounds.contains_point(self.fine.centre(f), 0.0) && {
            let p = parent(f);
            let certified = match self.coarse_free.get(&p) {
                Some(&b) => b,
                None if via_coarse => self.coarse_inflated_free(p),
                None => false,
            };
            certified || self.probe.is_free(&self.fine.cell_box(f).inflated(self.r))
        };
        self.fine_free.insert(f, b);
        b
    }

    /// The coarse cell's place in the relaxed coarse graph (see the module docs).
    fn coarse(&mut self, c: Cell) -> Pass {
        if let Some(&p) = self.coarse_pass.get(&c) {
            return p;
        }
        let centre = self.coarse.centre(c);
        let fine_centres = Aabb::around(centre, self.fine.cell_m);
        let inside = self.bounds.contains(&fine_centres);
        let free = self.coarse_inflated_free(c);
        let pass = if free && inside {
            Pass::Free
        } else if self.bounds.intersection(&fine_centres).is_none() {
            Pass::Blocked
        } else {
            // Every fine cell grown by the radius holds the box of half edge
            // `r - c / 2` around the coarse centre: if that is not free, none is.
            let core = self.r - 0.5 * self.fine.cell_m;
            let hopeless = !free && core > 1e-9 && !self.probe.is_free(&Aabb::around(centre, core));
            let mut pass = Pass::Blocked;
            if !hopeless {
                let base = c.map(|v| v * COARSE_FACTOR);
                for (k, d) in self.offsets.into_iter().enumerate() {
                    if self.fine(std::array::from_fn(|i| base[i] + d[i]), false) {
                        // Through the centre, the fine path most likely crosses the cell.
                        pass = if k == 0 { Pass::Mixed } else { Pass::Weak };
                        break;
                    }
                }
            }
            pass
        };
        self.coarse_pass.insert(c, pass);
        pass
    }

    /// Whether the coarse path is a path of the strict coarse grid: every cell free and
    /// every move's swept block free.
    fn strict(&mut self, cells: &[Cell]) -> bool {
        cells.windows(2).all(|w| {
            let d: Cell = std::array::from_fn(|i| w[1][i] - w[0][i]);
            (0..8).all(|b: i32| {
                let c: Cell = std::array::from_fn(|i| w[0][i] + d[i] * (b >> i & 1));
                self.coarse(c) == Pass::Free
            })
        }) && cells.first().is_none_or(|&c| self.coarse(c) == Pass::Free)
    }
}

/// Finds the path (see the module docs).
pub(crate) fn find(spec: &PathSpec, probe: &mut Probe<'_>) -> Result<FoundPath, PathFailure> {
    let fine = CellGrid::centred_on(spec.start_m, spec.cell_m);
    let coarse = CellGrid::centred_on(spec.start_m, f64::from(COARSE_FACTOR) * spec.cell_m);
    let mut space = Space {
        probe,
        r: spec.robot_radius_m,
        bounds: spec.bounds,
        fine,
        coarse,
        coarse_free: FxHashMap::default(),
        coarse_pass: FxHashMap::default(),
        fine_free: FxHashMap::default(),
        offsets: fine_offsets(),
    };
    let mut expanded = 0usize;
    let limits = |expanded: usize, moves| SearchLimits {
        node_budget: spec.node_budget.saturating_sub(expanded),
        deadline: spec.deadline,
        weight: PATH_WEIGHT,
        moves,
    };
    let fail = |failure: SearchFailure, before: usize| {
        let n = match failure {
            SearchFailure::Exhausted { expanded }
            | SearchFailure::Budget { expanded }
            | SearchFailure::Deadline { expanded } => expanded,
        };
        PathFailure {
            failure,
            expanded: before + n,
        }
    };
    let goal = spec.goal_cell;
    let fine_search = |space: &mut Space<'_, '_>,
                       from: Cell,
                       to: Cell,
                       tube: &FxHashSet<Cell>,
                       touched: &mut FxHashSet<Cell>,
                       before: usize| {
        let mut ask = |f: Cell| {
            let p = parent(f);
            let ok = tube.contains(&p) && space.fine(f, true);
            if ok {
                touched.insert(p);
            }
            if ok {
                Pass::Free
            } else {
                Pass::Blocked
            }
        };
        astar::search(from, to, &limits(before, Moves::Swept), &mut ask)
    };
    if !spec.hierarchical {
        let mut ask = |f: Cell| {
            if space.fine(f, false) {
                Pass::Free
            } else {
                Pass::Blocked
            }
        };
        let p = astar::search([0; 3], goal, &limits(0, Moves::Swept), &mut ask)
            .map_err(|f| fail(f, 0))?;
        return Ok(FoundPath {
            grid: fine,
            cells: p.cells,
            expanded: p.expanded,
            found: PathSearch::Single,
        });
    }

    // 1. The relaxed coarse graph, less the cells found not to let the fine path through.
    let coarse_goal = parent(goal);
    let mut banned: FxHashSet<Cell> = FxHashSet::default();
    for _ in 0..=MAX_REPAIRS {
        let mut ask = |c: Cell| {
            if banned.contains(&c) {
                Pass::Blocked
            } else {
                space.coarse(c)
            }
        };
        let cp = match astar::search([0; 3], coarse_goal, &limits(expanded, Moves::Any), &mut ask) {
            Ok(p) => p,
            // Exact only for the whole relaxed graph; with cells banned, the fine grid decides.
            Err(SearchFailure::Exhausted { expanded: n }) if !banned.is_empty() => {
                expanded += n;
                break;
            }
            Err(f) => return Err(fail(f, expanded)),
        };
        expanded += cp.expanded;

        // 2. Kept as it is.
        if space.strict(&cp.cells) {
            return Ok(FoundPath {
                grid: coarse,
                cells: cp.cells,
                expanded,
                found: PathSearch::Coarse,
            });
        }

        // 3. Refined where it is not safe: each run of moves that are not strict is searched
        // on the fine grid, in a tube around the run, between the fine cells at its ends;
        // strict moves become three fine steps each.
        let cells = &cp.cells;
        let n = cells.len();
        let strict: Vec<bool> = (0..n.saturating_sub(1))
            .map(|i| space.strict(&cells[i..i + 2]))
            .collect();
        let centre = |c: Cell| c.map(|v| v * COARSE_FACTOR);
        let mut path: Vec<Cell> = vec![[0; 3]];
        let mut stuck = None;
        let mut i = 0;
        while i + 1 < n || (n == 1 && path.len() == 1 && path[0] != goal) {
            if i + 1 < n && strict[i] {
                let (a, b) = (centre(cells[i]), centre(cells[i + 1]));
                let d: Cell = std::array::from_fn(|k| (b[k] - a[k]) / COARSE_FACTOR);
                for step in 1..=COARSE_FACTOR {
                    path.push(std::array::from_fn(|k| a[k] + step * d[k]));
                }
                i += 1;
                continue;
            }
            let mut j = i + 1;
            while j + 1 < n && !strict[j] {
                j += 1;
            }
            let j = j.min(n - 1);
            let to = if j == n - 1 { goal } else { centre(cells[j]) };
            let from = path[path.len() - 1];
            let mut tube = FxHashSet::default();
            for c in &cells[i..=j] {
                for dz in -1..=1 {
                    for dy in -1..=1 {
                        for dx in -1..=1 {
                            tube.insert([c[0] + dx, c[1] + dy, c[2] + dz]);
                        }
                    }
                }
            }
            let mut touched: FxHashSet<Cell> = FxHashSet::default();
            match fine_search(&mut space, from, to, &tube, &mut touched, expanded) {
                Ok(p) => {
                    expanded += p.expanded;
                    path.extend_from_slice(&p.cells[1..]);
                }
                Err(SearchFailure::Exhausted { expanded: m }) => {
                    expanded += m;
                    let k = (i..=j).find(|&k| !touched.contains(&cells[k])).unwrap_or(j);
                    stuck = Some((k, touched));
                    break;
                }
                Err(f) => return Err(fail(f, expanded)),
            }
            i = j;
        }
        let Some((i, touched)) = stuck else {
            // The goal's fine cell, in steps inside the goal's coarse cell (free, when the
            // last move was strict; a searched run ends at the goal itself).
            let mut cur = path[path.len() - 1];
            while cur != goal {
                cur = std::array::from_fn(|k| cur[k] + (goal[k] - cur[k]).signum());
                path.push(cur);
            }
            return Ok(FoundPath {
                grid: fine,
                cells: path,
                expanded,
                found: PathSearch::Tube,
            });
        };
        // Every mixed or weak cell near there that the fine search did not reach.
        let (first, last) = (cp.cells[0], coarse_goal);
        let mut more = 0;
        for k in [i.saturating_sub(1), i] {
            let c = cp.cells[k];
            for dz in -2..=2 {
                for dy in -2..=2 {
                    for dx in -2..=2 {
                        let n = [c[0] + dx, c[1] + dy, c[2] + dz];
                        if n != first
                            && n != last
                            && !touched.contains(&n)
                            && matches!(space.coarse_pass.get(&n), Some(Pass::Mixed | Pass::Weak))
                            && banned.insert(n)
                        {
                            more += 1;
                        }
                    }
                }
            }
        }
        if more == 0 {
            break;
        }
    }
    // 4. The whole fine grid.
    let mut ask = |f: Cell| {
        if space.fine(f, true) {
            Pass::Free
        } else {
            Pass::Blocked
        }
    };
    match astar::search([0; 3], goal, &limits(expanded, Moves::Swept), &mut ask) {
        Ok(p) => Ok(FoundPath {
            grid: fine,
            cells: p.cells,
            expanded: expanded + p.expanded,
            found: PathSearch::Whole,
        }),
        Err(f) => Err(fail(f, expanded)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fine_cells_belong_to_the_coarse_cell_around_them() {
        assert_eq!(parent([0, 1, -1]), [0, 0, 0]);
        assert_eq!(parent([2, -2, 4]), [1, -1, 1]);
        assert_eq!(parent([-4, 5, 3]), [-1, 2, 1]);
        let o = fine_offsets();
        assert_eq!(o[0], [0, 0, 0]);
        let fine = CellGrid::centred_on([0.3, -1.0, 2.0], 0.2);
        let coarse = CellGrid::centred_on([0.3, -1.0, 2.0], 0.6);
        for f in [[0, 0, 0], [1, -1, 2], [-4, 7, 3]] {
            let b = coarse.cell_box(parent(f));
            assert!(b.inflated(1e-9).contains(&fine.cell_box(f)), "{f:?}");
        }
    }
}
