//! The last plans `PlannerService.Plan` made, for the viewer's `/api/plans` and `/api/info`:
//! a leaf that the planner records into and the viewer reads.

use std::collections::VecDeque;
use std::sync::{Arc, Mutex, PoisonError};

use canopy_proto::v1 as pb;

/// Plans kept for the viewer.
pub(crate) const PLANS_SHOWN: usize = 8;

/// The last [`PLANS_SHOWN`] plans made, and how many were made; for `/api/plans`.
#[derive(Debug, Default)]
pub(crate) struct RecentPlans {
    inner: Mutex<Plans>,
}

#[derive(Debug, Default)]
struct Plans {
    made: u64,
    /// Newest last, each with its number (1 for the first plan made).
    last: VecDeque<(u64, Arc<pb::PlanResponse>)>,
}

impl RecentPlans {
    /// Keeps `plan` (a copy), dropping the oldest beyond [`PLANS_SHOWN`].
    pub(crate) fn record(&self, plan: &pb::PlanResponse) {
        let plan = Arc::new(plan.clone());
        let mut p = self.inner.lock().unwrap_or_else(PoisonError::into_inner);
        p.made += 1;
        let n = p.made;
        p.last.push_back((n, plan));
        while p.last.len() > PLANS_SHOWN {
            p.last.pop_front();
        }
    }

    /// Plans made since start.
    pub(crate) fn made(&self) -> u64 {
        self.inner
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .made
    }

    /// How many plans were made, and the ones kept with their numbers, newest first.
    pub(crate) fn newest_first(&self) -> (u64, Vec<(u64, Arc<pb::PlanResponse>)>) {
        let p = self.inner.lock().unwrap_or_else(PoisonError::into_inner);
        (p.made, p.last.iter().rev().cloned().collect())
    }
}
