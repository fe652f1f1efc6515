//! The planner: a trajectory from a start state to a goal state through the map's free
//! space, guaranteed to stay in it. It follows the reference paper's Section III (a path, a
//! corridor of free boxes, a Bézier trajectory inside them) and makes each step checkable:
//! A* over grid cells validated by box queries, a corridor grown by binary search over box
//! queries, one QP whose constraints keep the whole continuous curve inside the corridor, and
//! a final check against the map.
//!
//! Pure engine code: no async, no sockets, no files.
//!
//! ```
//! use canopy_engine::map::OccupancyMap;
//! use canopy_engine::plan::{plan, PlanRequest};
//! let mut map = OccupancyMap::new(0.1).unwrap();
//! // A known, free 10 m x 4 m x 3 m room with a 1 m thick wall that has a door.
//! map.fill_box([0.0, 0.0, 0.0], [10.0, 4.0, 3.0], -2.0).unwrap();
//! map.fill_box([5.0, 0.0, 0.0], [6.0, 4.0, 3.0], 3.5).unwrap();
//! map.fill_box([5.0, 1.5, 0.5], [6.0, 2.5, 2.5], -2.0).unwrap();
//! let p = plan(&map, &PlanRequest::new([1.0, 2.0, 1.5], [9.0, 2.0, 1.5])).unwrap();
//! assert!(p.duration_s > 0.0 && p.length_m >= 8.0);
//! ```
//!
//! The sections below state the design; the code cites them by name. Every test of a plan
//! checks what they promise, from the plan and the map alone.
//!
//! # The robot and free space
//!
//! The robot is an axis-aligned cube of half edge `robot_radius_m` (default 0.3 m). A region
//! is safe when [`crate::map::OccupancyMap::query_box`] calls it `Free`; unknown space counts
//! as blocked unless the request allows it. A corridor box is free space, so the robot may be
//! anywhere inside it: its centre stays in the box shrunk by the radius. Start and goal need
//! free space of the radius plus half a search cell around them (0.4 m with the defaults at
//! 0.1 m); otherwise the plan fails with `StartBlocked` or `GoalBlocked`.
//!
//! # Path
//!
//! A* over grid cells, cubes of edge `cell_size_m`, laid out so that the start is the centre
//! of cell `[0, 0, 0]`.
//! - A cell is traversable when the cell grown by the robot radius is free: one box query,
//!   cached.
//! - Moves go to the 26 neighbours. A diagonal move also needs every cell of the 2×2 (or
//!   2×2×2) block it cuts through, so the robot's swept box of every move is free, and
//!   consecutive corridor boxes can share volume.
//! - Step costs are Euclidean; the heuristic is the 3-D octile distance, exact on an empty
//!   grid, hence admissible and consistent. The search weighs it by 2: it is **weighted A\***,
//!   bounded-suboptimal, not optimal. A path it returns costs at most twice the cheapest on
//!   its grid (and the hierarchy's coarse pass and tubes add their own detours), in exchange
//!   for far fewer cells expanded; do not read a plan's length as the shortest way.
//! - The default cell is two voxels. With it, a relaxed grid of cells three times larger
//!   (about 27 times fewer cells in open space) is searched first, and the fine grid only
//!   in a tube around the coarse path where that path is not itself safe (a door narrower
//!   than a coarse cell and the robot): see `path.rs` for the steps, the repairs and why a
//!   coarse `NoPath` is exact.
//! - A two-voxel grid misses gaps the robot fits through only off its lattice, or only
//!   without the half cell of margin such a cell adds on each side. So with the default
//!   cell, a search that ends in `NoPath` is run again, hierarchically as well, on
//!   one-voxel cells; only when that one ends in `NoPath` too is it the answer. (In the
//!   bench's dense forests, 220 obstacles in 40 × 40 × 5 m, 5 of 100 solvable worlds had no
//!   way on two-voxel cells; every one had on one-voxel cells.) A given `cell_size_m` is
//!   searched alone.
//! - The search is bounded: a region (by default the box around start and goal grown by
//!   half their distance, at least 5 m, on every side), a node budget (default 500,000
//!   cells expanded) and an optional deadline. Running out of them is `NoPath`,
//!   `BudgetExhausted` or `DeadlineExceeded`, never a partial path.
//!
//! # Corridor
//!
//! Each path cell not already inside the last box's centre region grows into the largest
//! free axis-aligned box it can, within the search region and an edge limit (`max_box_m`,
//! default 6 m):
//! - the seed is the block of the previous path cell and the new one, grown by the robot
//!   radius (free, since A* moved through it), so the centre regions of consecutive boxes
//!   share at least a whole cell; it is stretched along the path to the furthest later cell
//!   (at most 48 on, and at most half the edge limit on any axis) whose run's hull, grown
//!   by the robot radius, one box query calls free (galloping, then bisection: the hulls
//!   nest, so freedom is monotone), so one box covers a longer run of the path and fewer
//!   boxes are grown;
//! - the box grows face by face, each face's offset found by binary search with box queries,
//!   down to the map's voxel edge, in two rounds; a face the map stopped in the first round
//!   is not asked again in the second (the box only widened on the other axes since, so the
//!   slab beyond it can only be less free);
//! - boxes inside the box before or after them are dropped; the overlaps of what remains
//!   still chain;
//! - then, from the start on, a box is dropped when the centre regions of the boxes before
//!   and after it share a cube of a fine cell's edge (fewer boxes, a smaller QP).
//!
//! # Trajectory
//!
//! One Bézier segment of degree `n` (5 to 7, default 5) per corridor box; the QP's variables
//! are the control points, and the objective is the integral of the squared jerk (default) or
//! snap.
//! - **In the box.** Every control point of a segment lies in its box shrunk by the robot
//!   radius. A Bézier curve lies in the convex hull of its control points, so the whole
//!   continuous segment does, not only samples of it.
//! - **Continuity.** Position, velocity and acceleration are continuous at the joints, and the
//!   start and goal position, velocity and acceleration are met: linear equalities.
//! - **Limits.** The request bounds the Euclidean norms of velocity and acceleration
//!   (`v_max_mps`, `a_max_mps2`, default 2 m/s and 2 m/s²). A derivative of a Bézier curve is a
//!   Bézier curve whose control points are differences of the original ones, so bounding
//!   those bounds the derivative everywhere. Each axis component is bounded by `limit / √3`
//!   (a box inside the ball), stretched for the first and last segment just enough to hold
//!   the start and goal velocity and acceleration. All constraints are linear.
//! - **Objective.** In Bernstein form, per axis and segment, `T^(1 - 2k) cᵀ H c` with
//!   `H = (n! / (n - k)!)² Δᵏᵀ G Δᵏ`, `G` the Gram matrix of the Bernstein basis of degree
//!   `n - k`, `Δ` the forward difference and `k` 3 (jerk) or 4 (snap).
//! - The axes are independent (box bounds, per-axis limits, per-axis objective), so the QP
//!   is block-diagonal and clarabel solves it as three small QPs with the same matrices.
//!
//! # Times
//!
//! Segment durations come from a trapezoidal speed profile along the polyline from the start
//! through the centres of consecutive boxes' overlaps to the goal, cruising at 0.9 times the
//! per-axis-safe speed and speeding up at half the per-axis-safe acceleration (a Bézier curve
//! cannot follow a trapezoid's corners; with these margins the first QP is feasible in most
//! plans, which saves the re-solve a stretch costs). When the QP is infeasible, or its solution fails verification, every duration is
//! stretched by ×1.3 and the QP solved again, up to a number of attempts (default 8). A start
//! velocity pointing at a near box wall gets a short extra first segment (in a copy of the
//! first box) to brake in; the goal likewise. Nothing is clamped after solving: each solution
//! is verified against its boxes, limits and boundary states, within the solver's tolerance.
//!
//! # Check
//!
//! Before a plan is returned, the trajectory is sampled at most half a voxel apart in space
//! and 0.05 s apart in time, both ends of every segment included. Every sample must have its
//! robot box `Free` in the map (or unknown, where allowed), its centre inside its segment's
//! shrunk box, and speed and acceleration within the limits. A trajectory that fails is
//! `CheckFailed`, never a success: the QP's constraints imply the check, so a failure is a
//! bug guard.
//!
//! # Replanning
//!
//! A robot replanning in flight passes its current state as the start, a deadline as its
//! time budget, and the corridor of its last plan as `previous_corridor` (the service keeps
//! the corridors of its last plans by id: `previous_plan_id`). From the last box whose
//! centre region holds the start, the boxes are asked again, in order, with box queries;
//! the free ones up to the first that is not (and up to the one whose centre region holds
//! the goal) are kept ([`Reuse`], `reuse.rs`):
//! - **whole**: the kept boxes reach the goal: no path search, no inflation, only the
//!   trajectory and the check;
//! - **partial**: the path search and the corridor start from a point inside the last kept
//!   box (nearest the goal, a cell inside its centre region's walls where it is wide
//!   enough), and the new boxes follow the kept ones; bridged boxes are dropped again;
//! - **from scratch** when the start lies in no box, the box holding it is no longer free,
//!   or no path goes on from the kept boxes.
//!
//! Kept boxes are free in the current map, chain as when they were grown, and the start is
//! in the first: everything the trajectory and the check need. The check runs as always.
//!
//! # Corridor output
//!
//! With [`PlanOutput::Corridor`] the plan stops after the corridor: path cells and boxes
//! (free by their box queries, chained as above), no QP and no check, an empty trajectory.
//! For clients that fit their own trajectory.
//!
//! # Outcomes
//!
//! [`plan`] returns a [`Plan`] (path cells, corridor boxes, the trajectory, samples and
//! [`PlanStats`] per phase) or a [`PlanFailure`] holding a [`PlanError`] and the statistics so
//! far. The service maps each error to a `PlanStatus` of its reply, not an RPC error, except
//! an invalid request (NaN, a negative radius, inverted bounds, a degree outside 5–7, a start
//! outside the bounds, a cell under half a voxel):
//!
//! | [`PlanError`] | `PlanStatus` | when |
//! |---|---|---|
//! | `InvalidRequest` | none: `InvalidArgument` | a field out of range, named |
//! | `StartBlocked` | `START_BLOCKED` | the robot's box or cell at the start is not free |
//! | `GoalBlocked` | `GOAL_BLOCKED` | the same at the goal |
//! | `NoPath` | `NO_PATH` | A* expanded every reachable cell inside the bounds |
//! | `BudgetExhausted` | `BUDGET_EXHAUSTED` | the node budget ran out first |
//! | `DeadlineExceeded` | `DEADLINE_EXCEEDED` | the deadline passed (the phase is named) |
//! | `TrajectoryInfeasible` | `TRAJECTORY_INFEASIBLE` | no QP attempt gave a verified trajectory |
//! | `CheckFailed` | `CHECK_FAILED` | the final check rejected the trajectory |

mod astar;
pub mod bezier;
mod check;
mod corridor;
mod path;
mod planner;
mod probe;
mod reuse;
pub mod traj;
mod types;
#[cfg(any(test, feature = "test-support"))]
#[doc(hidden)]
pub mod worlds;

pub use crate::map::UnknownSpace;
pub use path::PathSearch;
pub use planner::{
    plan, Blocked, BlockedRegion, Obstruction, Plan, PlanError, PlanFailure, PlanOutput,
    PlanRequest, PlanStats,
};
pub use reuse::{Reuse, ReuseOutcome};
pub use types::{Aabb, Objective, Sample, Segment, State, Trajectory};
