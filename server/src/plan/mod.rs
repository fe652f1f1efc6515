//! The planner (SPEC §7): A* over grid cells validated by box queries, a corridor of free
//! boxes grown by binary search over box queries, and a Bézier trajectory fitted by one QP
//! that provably stays inside the corridor, then checked against the map.
//!
//! Pure engine code: no async, no sockets, no files. The robot is an axis-aligned cube of
//! half edge `robot_radius_m`; a corridor box is free space, and the robot's centre stays
//! in the box shrunk by the radius, so the robot stays in free space.
//!
//! ```
//! use canopy_server::map::OccupancyMap;
//! use canopy_server::plan::{plan, PlanRequest};
//! let mut map = OccupancyMap::new(0.1).unwrap();
//! // A known, free 10 m x 4 m x 3 m room with a 1 m thick wall that has a door.
//! map.fill_box([0.0, 0.0, 0.0], [10.0, 4.0, 3.0], -2.0).unwrap();
//! map.fill_box([5.0, 0.0, 0.0], [6.0, 4.0, 3.0], 3.5).unwrap();
//! map.fill_box([5.0, 1.5, 0.5], [6.0, 2.5, 2.5], -2.0).unwrap();
//! let p = plan(&map, &PlanRequest::new([1.0, 2.0, 1.5], [9.0, 2.0, 1.5])).unwrap();
//! assert!(p.duration_s > 0.0 && p.length_m >= 8.0);
//! ```

mod astar;
pub mod bezier;
mod check;
mod corridor;
mod planner;
mod probe;
pub mod traj;
mod types;
#[cfg(any(test, feature = "test-support"))]
#[doc(hidden)]
pub mod worlds;

pub use planner::{
    plan, Blocked, BlockedRegion, Obstruction, Plan, PlanError, PlanFailure, PlanRequest, PlanStats,
};
pub use types::{Aabb, Objective, Sample, Segment, State, Trajectory};
