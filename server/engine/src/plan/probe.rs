//! Box queries as the planner asks them: "may the robot be anywhere in this box?", counted
//! and timed per phase.

use std::time::{Duration, Instant};

use crate::map::{BoxState, OccupancyMap};

use super::types::Aabb;
use crate::map::UnknownSpace;

/// Answers "is this box free?" from the map and keeps the count and time of the queries.
#[derive(Debug)]
pub(crate) struct Probe<'a> {
    map: &'a OccupancyMap,
    unknown_space: UnknownSpace,
    pub queries: u64,
    pub query_time: Duration,
}

impl<'a> Probe<'a> {
    pub fn new(map: &'a OccupancyMap, unknown_space: UnknownSpace) -> Probe<'a> {
        Probe {
            map,
            unknown_space,
            queries: 0,
            query_time: Duration::ZERO,
        }
    }

    /// The map's answer for a box (finite and not inverted, else `Occupied`).
    pub fn state(&mut self, b: &Aabb) -> BoxState {
        let t = Instant::now();
        let s = self
            .map
            .query_box(b.min_m, b.max_m)
            .unwrap_or(BoxState::Occupied);
        self.query_time += t.elapsed();
        self.queries += 1;
        s
    }

    /// Whether the box may be flown through: free, or unknown when unknown space is allowed.
    pub fn is_free(&mut self, b: &Aabb) -> bool {
        match (self.state(b), self.unknown_space) {
            (BoxState::Free, _) | (BoxState::Unknown, UnknownSpace::Traversable) => true,
            (BoxState::Unknown, UnknownSpace::Blocked) | (BoxState::Occupied, _) => false,
        }
    }

    /// Takes the counters, leaving zeros.
    pub fn take(&mut self) -> (u64, Duration) {
        let out = (self.queries, self.query_time);
        self.queries = 0;
        self.query_time = Duration::ZERO;
        out
    }
}
