//! Box queries as the planner asks them: "may the robot be anywhere in this box?", counted
//! and timed per phase.

use std::time::{Duration, Instant};

use crate::map::{BoxState, OccupancyMap};

use super::types::Aabb;

/// Answers "is this box free?" from the map and keeps the count and time of the queries.
#[derive(Debug)]
pub(crate) struct Probe<'a> {
    map: &'a OccupancyMap,
    allow_unknown: bool,
    pub queries: u64,
    pub query_time: Duration,
}

impl<'a> Probe<'a> {
    pub fn new(map: &'a OccupancyMap, allow_unknown: bool) -> Probe<'a> {
        Probe {
            map,
            allow_unknown,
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
        match self.state(b) {
            BoxState::Free => true,
            BoxState::Unknown => self.allow_unknown,
            BoxState::Occupied => false,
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
