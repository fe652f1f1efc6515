//! The whole pipeline: validate, A*, corridor, QP, check.

use std::time::{Duration, Instant};

use crate::map::{BoxState, OccupancyMap};

use super::astar::{self, CellGrid, SearchFailure};
use super::check::{self, CheckSpec};
use super::corridor::{self, CorridorLimits};
use super::path::{self, PathFailure, PathSearch};
use super::probe::Probe;
use super::reuse::{self, Kept, Reuse, ReuseOutcome};
use super::traj::{self, TrajectoryError, TrajectoryRequest};
use super::types::{Aabb, Objective, Sample, State, Trajectory};
use crate::map::UnknownSpace;

/// What to plan. [`PlanRequest::new`] fills in the documented defaults.
#[derive(Debug, Clone, PartialEq)]
pub struct PlanRequest {
    /// Where the robot is, and how it moves now (world frame). The search cell around it
    /// must be free too: the start and the goal need known free space of the robot radius
    /// plus half a cell (0.4 m with the defaults at 0.1 m) on every side.
    pub start: State,
    /// Where it must arrive, and how it must move there.
    pub goal: State,
    /// The robot is an axis-aligned cube of this half edge, metres. Default 0.3.
    pub robot_radius_m: f64,
    /// Limit on the speed (Euclidean norm), m/s. Default 2.
    pub v_max_mps: f64,
    /// Limit on the acceleration (Euclidean norm), m/s². Default 2.
    pub a_max_mps2: f64,
    /// A* cell edge, metres; `None`: two voxels, with a first pass on cells three times
    /// as large (the fine grid is searched only where the coarse one finds no way).
    pub cell_size_m: Option<f64>,
    /// Whether the robot may move through unknown space. Default
    /// [`UnknownSpace::Blocked`].
    pub unknown_space: UnknownSpace,
    /// Region the search, the corridor and the trajectory stay in; `None`: the box around
    /// start and goal grown by half their distance (at least 5 m) on every side.
    pub bounds: Option<Aabb>,
    /// Most A* cells expanded. Default 500,000.
    pub node_budget: usize,
    /// Time allowed for the whole plan; `None`: no limit.
    pub deadline: Option<Duration>,
    /// Bézier degree of each segment, 5..=7. Default 5.
    pub degree: usize,
    /// Default minimum jerk.
    pub objective: Objective,
    /// Largest corridor box edge, metres. Default 6.
    pub max_box_m: f64,
    /// Time between the samples returned with the plan, seconds. Default 0.05.
    pub sample_interval_s: f64,
    /// Duration stretches (x1.3) tried when the QP is infeasible or its solution fails
    /// verification. Default 8.
    pub max_qp_attempts: u32,
    /// What to compute. Default [`PlanOutput::Trajectory`].
    pub output: PlanOutput,
    /// Replanning: the corridor of an earlier plan, whose part from the start on that is
    /// still free is reused (see [the design](crate::plan), section *Replanning*).
    pub previous_corridor: Option<Vec<Aabb>>,
}

/// What a plan computes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum PlanOutput {
    /// Path, corridor, trajectory and check.
    #[default]
    Trajectory,
    /// Path and corridor only: no QP and no check; the plan's trajectory and samples are
    /// empty, its length and duration 0.
    Corridor,
}

impl PlanRequest {
    /// From rest at `start` to rest at `goal`, with the defaults.
    pub fn new(start_m: [f64; 3], goal_m: [f64; 3]) -> PlanRequest {
        PlanRequest {
            start: State::at_rest(start_m),
            goal: State::at_rest(goal_m),
            robot_radius_m: 0.3,
            v_max_mps: 2.0,
            a_max_mps2: 2.0,
            cell_size_m: None,
            unknown_space: UnknownSpace::Blocked,
            bounds: None,
            node_budget: 500_000,
            deadline: None,
            degree: 5,
            objective: Objective::MinimumJerk,
            max_box_m: 6.0,
            sample_interval_s: 0.05,
            max_qp_attempts: 8,
            output: PlanOutput::Trajectory,
            previous_corridor: None,
        }
    }
}

/// Counts and times of one planning call (also filled, as far as it got, on failure).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PlanStats {
    /// Box queries made by A* (one per distinct cell asked).
    pub path_queries: u64,
    /// Time inside those queries.
    pub path_query_time: Duration,
    pub cells_expanded: u64,
    /// Edge of the A* cells that found the path (or were searched last), metres.
    pub path_cell_m: f64,
    /// Which searches found the path.
    pub path_search: PathSearch,
    /// Time re-checking the previous corridor (its queries are in [`Plan::reuse`]).
    pub reuse_time: Duration,
    pub corridor_queries: u64,
    pub corridor_query_time: Duration,
    pub check_queries: u64,
    pub qp_solves: u32,
    /// Factor the initial durations were stretched by.
    pub time_scale: f64,
    pub path_time: Duration,
    pub corridor_time: Duration,
    pub qp_time: Duration,
    pub check_time: Duration,
    pub total_time: Duration,
}

/// A checked plan.
#[derive(Debug, Clone, PartialEq)]
pub struct Plan {
    /// The A* cells, start's first (from where the reused boxes end, when some were
    /// reused; none when the corridor was reused whole).
    pub path_cells: Vec<Aabb>,
    /// The corridor: free boxes, one per trajectory segment (the first or the last box
    /// repeats when an extra start or goal segment was needed).
    pub corridor: Vec<Aabb>,
    pub trajectory: Trajectory,
    /// States every `sample_interval_s`, both ends included.
    pub samples: Vec<Sample>,
    /// Length of the sampled trajectory, metres.
    pub length_m: f64,
    pub duration_s: f64,
    /// What was computed (the request's output).
    pub output: PlanOutput,
    /// What was reused of the previous corridor; `None` when the request gave none.
    pub reuse: Option<Reuse>,
    pub stats: PlanStats,
}

/// Why no plan came back.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PlanError {
    #[error("{field} {reason}")]
    InvalidRequest { field: &'static str, reason: String },
    /// The robot's box at the start is occupied or unknown, or so is the start's cell.
    #[error("start is blocked: {}", .0.describe("start"))]
    StartBlocked(Blocked),
    /// Likewise at the goal.
    #[error("goal is blocked: {}", .0.describe("goal"))]
    GoalBlocked(Blocked),
    /// A* expanded every reachable cell inside the bounds.
    #[error("no path inside the search bounds ({expanded} cells expanded)")]
    NoPath { expanded: u64 },
    #[error("no path within the node budget of {budget} cells")]
    BudgetExhausted { budget: u64 },
    #[error("deadline exceeded during {phase}")]
    DeadlineExceeded { phase: &'static str },
    /// The trajectory QP found no trajectory (any failure of [`traj::fit`] but its deadline).
    #[error("no trajectory fits the corridor: {0}")]
    TrajectoryInfeasible(TrajectoryError),
    /// The final check rejected the trajectory (a bug guard: the QP's constraints imply
    /// the check).
    #[error("trajectory failed the check at t = {t_s:.3} s: {what}")]
    CheckFailed { t_s: f64, what: String },
}

/// Why the start or the goal is blocked: which box around it the map did not give as free.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Blocked {
    pub region: BlockedRegion,
    pub by: Obstruction,
}

/// The box around the start or the goal that must be free.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum BlockedRegion {
    /// The robot's own box.
    Robot,
    /// The A* search cell holding the point, of edge `cell_m`, grown by the robot radius.
    SearchCell { cell_m: f64 },
}

/// What the map holds in a box that must be free.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Obstruction {
    /// Some of it is occupied.
    Occupied,
    /// Some of it is unknown (or outside the map), and unknown space is not allowed.
    Unknown,
}

impl Obstruction {
    /// What blocks a box in state `state`; `None` when the robot may be there.
    fn of(state: BoxState, unknown_space: UnknownSpace) -> Option<Obstruction> {
        match (state, unknown_space) {
            (BoxState::Free, _) | (BoxState::Unknown, UnknownSpace::Traversable) => None,
            (BoxState::Unknown, UnknownSpace::Blocked) => Some(Obstruction::Unknown),
            (BoxState::Occupied, _) => Some(Obstruction::Occupied),
        }
    }
}

impl Blocked {
    /// The reason in words, for the start or the goal (`end`).
    fn describe(&self, end: &str) -> String {
        let what = match self.region {
            BlockedRegion::Robot => format!("the robot's box at the {end}"),
            BlockedRegion::SearchCell { cell_m } => {
                format!("the {end}'s {cell_m} m search cell grown by the robot radius")
            }
        };
        let why = match self.by {
            Obstruction::Occupied => "overlaps an obstacle",
            Obstruction::Unknown => "reaches into unknown space (or outside the map)",
        };
        let hint = match self.region {
            BlockedRegion::Robot => "",
            BlockedRegion::SearchCell { .. } => " (try a smaller cell_size_m)",
        };
        format!("{what} {why}{hint}")
    }
}

/// A failure with the statistics gathered until then.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{error}")]
pub struct PlanFailure {
    pub error: PlanError,
    pub stats: Box<PlanStats>,
}

fn finite3(field: &'static str, v: [f64; 3]) -> Result<(), PlanError> {
    if v.iter().all(|c| c.is_finite()) {
        Ok(())
    } else {
        Err(PlanError::InvalidRequest {
            field,
            reason: format!("must be finite, got {v:?}"),
        })
    }
}

fn positive(field: &'static str, v: f64) -> Result<(), PlanError> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        Err(PlanError::InvalidRequest {
            field,
            reason: format!("must be finite and > 0, got {v}"),
        })
    }
}

/// Checks the request; returns the cell size and the bounds it resolves to.
fn validate(map: &OccupancyMap, req: &PlanRequest) -> Result<(f64, Aabb), PlanError> {
    for (name, s) in [("start", &req.start), ("goal", &req.goal)] {
        let field = |f: &'static str| -> &'static str {
            match (name, f) {
                ("start", "p") => "start.position_m",
                ("start", "v") => "start.velocity_mps",
                ("start", _) => "start.acceleration_mps2",
                (_, "p") => "goal.position_m",
                (_, "v") => "goal.velocity_mps",
                _ => "goal.acceleration_mps2",
            }
        };
        finite3(field("p"), s.position_m)?;
        finite3(field("v"), s.velocity_mps)?;
        finite3(field("a"), s.acceleration_mps2)?;
    }
    if !(req.robot_radius_m.is_finite() && req.robot_radius_m >= 0.0) {
        return Err(PlanError::InvalidRequest {
            field: "robot_radius_m",
            reason: format!("must be finite and >= 0, got {}", req.robot_radius_m),
        });
    }
    positive("v_max_mps", req.v_max_mps)?;
    positive("a_max_mps2", req.a_max_mps2)?;
    positive("sample_interval_s", req.sample_interval_s)?;
    let res = map.resolution_m();
    let cell = req.cell_size_m.unwrap_or(2.0 * res);
    positive("cell_size_m", cell)?;
    if cell < 0.5 * res {
        return Err(PlanError::InvalidRequest {
            field: "cell_size_m",
            reason: format!(
                "must be at least half a voxel ({} m), got {cell}",
                0.5 * res
            ),
        });
    }
    positive("max_box_m", req.max_box_m)?;
    if req.max_box_m < cell + 2.0 * req.robot_radius_m {
        return Err(PlanError::InvalidRequest {
            field: "max_box_m",
            reason: format!(
                "must hold a cell grown by the robot radius ({} m), got {}",
                cell + 2.0 * req.robot_radius_m,
                req.max_box_m
            ),
        });
    }
    if !(5..=7).contains(&req.degree) {
        return Err(PlanError::InvalidRequest {
            field: "degree",
            reason: format!("must be 5, 6 or 7, got {}", req.degree),
        });
    }
    if req.node_budget == 0 {
        return Err(PlanError::InvalidRequest {
            field: "node_budget",
            reason: "must be > 0".into(),
        });
    }
    let (s, g) = (req.start.position_m, req.goal.position_m);
    let bounds = match req.bounds {
        Some(b) => {
            if !b.is_valid() {
                return Err(PlanError::InvalidRequest {
                    field: "bounds",
                    reason: format!("must be finite with min <= max, got {b:?}"),
                });
            }
            b
        }
        None => {
            let d = (0..3).map(|i| (s[i] - g[i]).powi(2)).sum::<f64>().sqrt();
            Aabb::new(
                std::array::from_fn(|i| s[i].min(g[i])),
                std::array::from_fn(|i| s[i].max(g[i])),
            )
            .inflated((0.5 * d).max(5.0))
        }
    };
    for (field, p) in [("start.position_m", s), ("goal.position_m", g)] {
        if !bounds.contains_point(p, 0.0) {
            return Err(PlanError::InvalidRequest {
                field,
                reason: format!("{p:?} lies outside the search bounds {bounds:?}"),
            });
        }
    }
    Ok((cell, bounds))
}

fn blocked(is_start: bool, b: Blocked) -> PlanError {
    if is_start {
        PlanError::StartBlocked(b)
    } else {
        PlanError::GoalBlocked(b)
    }
}

/// The fine cells of the start and the goal, which must be traversable.
fn end_cells(
    req: &PlanRequest,
    from: [f64; 3],
    grid: &CellGrid,
    probe: &mut Probe<'_>,
) -> Result<[astar::Cell; 2], PlanError> {
    let r = req.robot_radius_m;
    let mut cells = [[0; 3]; 2];
    for (k, (is_start, p)) in [(true, from), (false, req.goal.position_m)]
        .into_iter()
        .enumerate()
    {
        let field = if is_start {
            "start.position_m"
        } else {
            "goal.position_m"
        };
        let c = grid.cell_of(p).ok_or_else(|| PlanError::InvalidRequest {
            field,
            reason: "is too far from the start for the cell grid".to_owned(),
        })?;
        let cs = probe.state(&grid.cell_box(c).inflated(r));
        if let Some(by) = Obstruction::of(cs, req.unknown_space) {
            let region = BlockedRegion::SearchCell {
                cell_m: grid.cell_m,
            };
            return Err(blocked(is_start, Blocked { region, by }));
        }
        cells[k] = c;
    }
    Ok(cells)
}

/// The path and corridor phases from `from` to the goal: the corridor boxes and the path
/// cells. Adds to `stats`.
///
/// With the default cell size (two voxels), a search that exhausts its grids without a
/// path is run again on one-voxel cells (a coarse grid of three voxels first, as before):
/// a gap that the robot fits through only off the two-voxel lattice, or only without the
/// half cell of margin that a two-voxel cell adds around the robot, is found there. Only
/// when that search is exhausted too is the answer `NoPath`. The node budget and the
/// deadline cover both searches.
#[allow(clippy::too_many_arguments)]
fn route(
    map: &OccupancyMap,
    req: &PlanRequest,
    from: [f64; 3],
    cell_m: f64,
    bounds: Aabb,
    deadline: Option<Instant>,
    probe: &mut Probe<'_>,
    stats: &mut PlanStats,
) -> Result<(Vec<Aabb>, Vec<Aabb>), PlanError> {
    let first = route_on(map, req, from, cell_m, bounds, deadline, probe, stats);
    let voxel_m = map.resolution_m();
    match first {
        Err(PlanError::NoPath { .. }) if req.cell_size_m.is_none() && voxel_m < cell_m => {
            match route_on(map, req, from, voxel_m, bounds, deadline, probe, stats) {
                Ok(found) => Ok(found),
                Err(
                    e @ (PlanError::BudgetExhausted { .. } | PlanError::DeadlineExceeded { .. }),
                ) => Err(e),
                // The first search's answer, over the cells both expanded.
                Err(_) => Err(PlanError::NoPath {
                    expanded: stats.cells_expanded,
                }),
            }
        }
        other => other,
    }
}

/// [`route`] on one grid of fine cells of edge `cell_m`.
#[allow(clippy::too_many_arguments)]
fn route_on(
    map: &OccupancyMap,
    req: &PlanRequest,
    from: [f64; 3],
    cell_m: f64,
    bounds: Aabb,
    deadline: Option<Instant>,
    probe: &mut Probe<'_>,
    stats: &mut PlanStats,
) -> Result<(Vec<Aabb>, Vec<Aabb>), PlanError> {
    let r = req.robot_radius_m;
    // 1. Path (see `path`: with the default cell size, a relaxed coarse grid first, the
    // fine grid only around the coarse path's blocked parts).
    let t = Instant::now();
    let fine = CellGrid::centred_on(from, cell_m);
    let taken = |probe: &mut Probe<'_>, stats: &mut PlanStats| {
        let (q, qt) = probe.take();
        stats.path_queries += q;
        stats.path_query_time += qt;
        stats.path_time += t.elapsed();
    };
    let spec = match end_cells(req, from, &fine, probe) {
        Ok([_, goal_cell]) => path::PathSpec {
            start_m: from,
            goal_cell,
            cell_m,
            hierarchical: req.cell_size_m.is_none(),
            bounds,
            robot_radius_m: r,
            node_budget: req
                .node_budget
                .saturating_sub(stats.cells_expanded as usize)
                .max(1),
            deadline,
        },
        Err(e) => {
            stats.path_cell_m = cell_m;
            taken(probe, stats);
            return Err(e);
        }
    };
    let found = path::find(&spec, probe);
    taken(probe, stats);
    let path = match found {
        Ok(p) => p,
        Err(PathFailure { failure, expanded }) => {
            stats.cells_expanded += expanded as u64;
            stats.path_cell_m = cell_m;
            return Err(match failure {
                SearchFailure::Exhausted { .. } => PlanError::NoPath {
                    expanded: stats.cells_expanded,
                },
                SearchFailure::Budget { .. } => PlanError::BudgetExhausted {
                    budget: req.node_budget as u64,
                },
                SearchFailure::Deadline { .. } => PlanError::DeadlineExceeded { phase: "path" },
            });
        }
    };
    stats.cells_expanded += path.expanded as u64;
    stats.path_cell_m = path.grid.cell_m;
    stats.path_search = path.found;
    let grid = path.grid;

    // 2. Corridor.
    let t = Instant::now();
    let climits = CorridorLimits {
        max_box_m: req.max_box_m,
        bounds: bounds.inflated(r),
        step_m: map.resolution_m(),
        min_overlap_m: cell_m,
        deadline,
    };
    let grown = corridor::inflate(&grid, &path.cells, r, &climits, probe);
    let (q, qt) = probe.take();
    stats.corridor_queries += q;
    stats.corridor_query_time += qt;
    stats.corridor_time += t.elapsed();
    let boxes = grown.map_err(|_| PlanError::DeadlineExceeded { phase: "corridor" })?;
    let cells = path.cells.iter().map(|&c| grid.cell_box(c)).collect();
    Ok((boxes, cells))
}

/// Plans a trajectory from `req.start` to `req.goal` through the free space of `map` (see
/// [the planner's design](crate::plan)). Only a plan that passed the final check is returned.
pub fn plan(map: &OccupancyMap, req: &PlanRequest) -> Result<Plan, PlanFailure> {
    let t_start = Instant::now();
    let mut stats = PlanStats::default();
    let fail = |error: PlanError, mut stats: PlanStats| {
        stats.total_time = t_start.elapsed();
        PlanFailure {
            error,
            stats: Box::new(stats),
        }
    };
    let (cell_m, bounds) = validate(map, req).map_err(|e| fail(e, stats))?;
    let deadline = req.deadline.map(|d| t_start + d);
    let r = req.robot_radius_m;
    let mut probe = Probe::new(map, req.unknown_space);

    // Start and goal: the robot's own box must be free.
    for (is_start, p) in [(true, req.start.position_m), (false, req.goal.position_m)] {
        let robot = probe.state(&Aabb::around(p, r));
        if let Some(by) = Obstruction::of(robot, req.unknown_space) {
            let region = BlockedRegion::Robot;
            return Err(fail(blocked(is_start, Blocked { region, by }), stats));
        }
    }

    // Replanning: what of the previous corridor is still free (see `reuse`).
    let mut reuse = None;
    let mut kept = None;
    if let Some(previous) = &req.previous_corridor {
        let t = Instant::now();
        let (u, k) = reuse::reuse(
            previous,
            req.start.position_m,
            req.goal.position_m,
            r,
            cell_m,
            &bounds.inflated(r),
            &mut probe,
        );
        probe.take();
        stats.reuse_time = t.elapsed();
        reuse = Some(u);
        kept = Some(k);
    }

    // 1. Path and 2. corridor, from the start or from where the kept boxes end.
    let (boxes, path_cells) = match (reuse.as_mut(), kept) {
        (Some(u), Some(k)) if u.outcome == ReuseOutcome::Whole => {
            stats.path_search = PathSearch::Reused;
            (k.boxes, Vec::new())
        }
        (
            Some(u),
            Some(Kept {
                boxes: kept,
                junction: Some(from),
            }),
        ) => {
            let mut partial = stats;
            match route(
                map,
                req,
                from,
                cell_m,
                bounds,
                deadline,
                &mut probe,
                &mut partial,
            ) {
                Ok((grown, cells)) => {
                    stats = partial;
                    let mut boxes = kept;
                    boxes.extend(grown);
                    (corridor::simplify(boxes, r, cell_m), cells)
                }
                Err(e @ PlanError::DeadlineExceeded { .. }) => return Err(fail(e, partial)),
                // The kept boxes lead nowhere (the way on from them is blocked): from scratch.
                Err(_) => {
                    stats = partial;
                    u.outcome = ReuseOutcome::Abandoned;
                    u.boxes_reused = 0;
                    let start = req.start.position_m;
                    route(
                        map, req, start, cell_m, bounds, deadline, &mut probe, &mut stats,
                    )
                    .map_err(|e| fail(e, stats))?
                }
            }
        }
        _ => {
            let start = req.start.position_m;
            route(
                map, req, start, cell_m, bounds, deadline, &mut probe, &mut stats,
            )
            .map_err(|e| fail(e, stats))?
        }
    };
    if req.output == PlanOutput::Corridor {
        stats.total_time = t_start.elapsed();
        return Ok(Plan {
            path_cells,
            corridor: boxes,
            trajectory: Trajectory::default(),
            samples: Vec::new(),
            length_m: 0.0,
            duration_s: 0.0,
            output: PlanOutput::Corridor,
            reuse,
            stats,
        });
    }

    // 3. Trajectory. The QP keeps the centre a hair inside each shrunk box, so that the
    // solver's tolerance cannot push the robot's box onto an occupied voxel.
    let t = Instant::now();
    let regions: Vec<Aabb> = boxes.iter().map(|b| b.inflated(-r)).collect();
    let fitted = traj::fit(&TrajectoryRequest {
        boxes: &regions,
        start: req.start,
        goal: req.goal,
        v_max_mps: req.v_max_mps,
        a_max_mps2: req.a_max_mps2,
        degree: req.degree,
        objective: req.objective,
        max_attempts: req.max_qp_attempts,
        deadline,
    });
    stats.qp_time = t.elapsed();
    let (trajectory, tstats) = match fitted {
        Ok(x) => x,
        Err(e) => {
            let pe = match e {
                TrajectoryError::DeadlineExceeded => PlanError::DeadlineExceeded { phase: "qp" },
                other => PlanError::TrajectoryInfeasible(other),
            };
            return Err(fail(pe, stats));
        }
    };
    stats.qp_solves = tstats.qp_solves;
    stats.time_scale = tstats.time_scale;
    // The trajectory may have an extra first segment in the first box (a start velocity
    // towards a wall) and an extra last one in the last box (likewise at the goal).
    let mut seg_boxes = boxes.clone();
    if tstats.added_start_segment {
        seg_boxes.insert(0, boxes[0]);
    }
    if tstats.added_goal_segment {
        seg_boxes.push(boxes[boxes.len() - 1]);
    }
    let seg_regions: Vec<Aabb> = seg_boxes.iter().map(|b| b.inflated(-r)).collect();

    // 4. Check.
    let t = Instant::now();
    let checked = check::check(
        &trajectory,
        &CheckSpec {
            regions: &seg_regions,
            robot_radius_m: r,
            v_max_mps: req.v_max_mps,
            a_max_mps2: req.a_max_mps2,
            spacing_m: 0.5 * map.resolution_m(),
            max_dt_s: 0.05,
        },
        &mut probe,
    );
    stats.check_queries = probe.take().0;
    stats.check_time = t.elapsed();
    if let Err(v) = checked {
        return Err(fail(
            PlanError::CheckFailed {
                t_s: v.t_s,
                what: v.what,
            },
            stats,
        ));
    }
    let samples = trajectory.samples(req.sample_interval_s);
    let length_m = samples
        .windows(2)
        .map(|w| {
            (0..3)
                .map(|i| (w[1].position_m[i] - w[0].position_m[i]).powi(2))
                .sum::<f64>()
                .sqrt()
        })
        .sum();
    stats.total_time = t_start.elapsed();
    Ok(Plan {
        path_cells,
        corridor: seg_boxes,
        output: PlanOutput::Trajectory,
        reuse,
        duration_s: trajectory.duration_s(),
        trajectory,
        samples,
        length_m,
        stats,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn blocked_errors_say_which_box_and_why() {
        let robot = Blocked {
            region: BlockedRegion::Robot,
            by: Obstruction::Occupied,
        };
        assert_eq!(
            PlanError::StartBlocked(robot).to_string(),
            "start is blocked: the robot's box at the start overlaps an obstacle"
        );
        let cell = Blocked {
            region: BlockedRegion::SearchCell { cell_m: 0.2 },
            by: Obstruction::Unknown,
        };
        assert_eq!(
            PlanError::GoalBlocked(cell).to_string(),
            "goal is blocked: the goal's 0.2 m search cell grown by the robot radius reaches \
             into unknown space (or outside the map) (try a smaller cell_size_m)"
        );
        assert_eq!(
            Obstruction::of(BoxState::Unknown, UnknownSpace::Traversable),
            None
        );
        assert_eq!(Obstruction::of(BoxState::Free, UnknownSpace::Blocked), None);
    }
}
