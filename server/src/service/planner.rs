//! The `PlannerService` handler: validate ([`super::convert::plan_request`]), plan on the
//! blocking pool under the map's read lock, convert back.
//!
//! Planning holds the read lock, so it runs alongside queries and other plans and sees one
//! map version throughout; a frame waiting to be applied waits for it (at most the
//! request's deadline, or its node budget's worth of search). Every plan has a deadline:
//! at most the configured cap, which is also the deadline of a request that gives none.
//!
//! Replanning: every successful plan gets an id (counting up from 1 in this process) and
//! its corridor is kept, the last [`CORRIDORS_KEPT`] plans' only (older ones are dropped
//! first). A request naming one as `previous_plan_id` hands its corridor to the engine,
//! which reuses what is still free at the version it plans on; an id not kept is
//! `REUSE_OUTCOME_UNKNOWN_PLAN`, and the plan is made from scratch.

use std::collections::VecDeque;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Instant;

use canopy_proto::v1 as pb;
use pb::planner_service_server::PlannerService;
use tonic::{Request, Response, Status};

use super::convert;
use super::server::MapServer;
use super::state::blocking;
use crate::plan;

/// Plans whose corridors are kept for replanning.
pub(crate) const CORRIDORS_KEPT: usize = 64;

/// The corridors of the last [`CORRIDORS_KEPT`] plans, by id, oldest first.
#[derive(Debug, Default)]
struct Corridors {
    next_id: AtomicU64,
    kept: Mutex<VecDeque<(u64, Arc<Vec<plan::Aabb>>)>>,
}

impl Corridors {
    fn get(&self, id: u64) -> Option<Arc<Vec<plan::Aabb>>> {
        let kept = self.kept.lock().unwrap_or_else(|e| e.into_inner());
        kept.iter()
            .find(|(i, _)| *i == id)
            .map(|(_, c)| Arc::clone(c))
    }

    /// A new id for a plan with this corridor (a box repeated for an extra segment kept
    /// once).
    fn keep(&self, corridor: &[plan::Aabb]) -> u64 {
        let id = self.next_id.fetch_add(1, Ordering::Relaxed) + 1;
        let mut boxes = corridor.to_vec();
        boxes.dedup();
        let mut kept = self.kept.lock().unwrap_or_else(|e| e.into_inner());
        if kept.len() >= CORRIDORS_KEPT {
            kept.pop_front();
        }
        kept.push_back((id, Arc::new(boxes)));
        id
    }
}

/// The planner over the map of a [`MapServer`] (the same map, shared).
#[derive(Debug, Clone)]
pub(crate) struct PlannerServer {
    map: MapServer,
    corridors: Arc<Corridors>,
}

impl PlannerServer {
    pub(crate) fn new(map: MapServer) -> Self {
        Self {
            map,
            corridors: Arc::default(),
        }
    }
}

#[tonic::async_trait]
impl PlannerService for PlannerServer {
    /// Planning failures are OK answers with their status; a malformed request is
    /// `InvalidArgument` naming the field.
    #[tracing::instrument(
        skip_all,
        fields(
            start = ?request.get_ref().start.and_then(|s| s.position_m),
            goal = ?request.get_ref().goal.and_then(|s| s.position_m),
            radius_m = request.get_ref().robot_radius_m,
            deadline_ms = request.get_ref().deadline_ms,
            status = tracing::field::Empty,
            map_version = tracing::field::Empty,
        )
    )]
    async fn plan(
        &self,
        request: Request<pb::PlanRequest>,
    ) -> Result<Response<pb::PlanResponse>, Status> {
        let start = Instant::now();
        let request = self.map.lock.at_version(request).await?;
        let previous_id = request.previous_plan_id;
        let mut req = convert::plan_request(request)?;
        let previous = previous_id.map(|id| self.corridors.get(id));
        if let Some(Some(c)) = &previous {
            req.previous_corridor = Some(c.to_vec());
        }
        let cap = self.map.limits.max_plan_deadline;
        req.deadline = match req.deadline {
            None => Some(cap),
            Some(d) if d <= cap => Some(d),
            Some(d) => {
                return Err(Status::invalid_argument(format!(
                    "deadline_ms: {} exceeds the limit of {} ms (--max-plan-deadline-ms)",
                    d.as_millis(),
                    cap.as_millis()
                )))
            }
        };
        let server = self.map.clone();
        let corridors = Arc::clone(&self.corridors);
        let response = blocking(move || {
            let shared = server.lock.read();
            let result = plan::plan(&shared.map, &req);
            let version = shared.version;
            drop(shared);
            let id = match &result {
                Ok(p) => corridors.keep(&p.corridor),
                Err(_) => 0,
            };
            let mut response = convert::plan_response(result, version, id)?;
            if let Some(None) = previous {
                response.reuse = Some(pb::CorridorReuse {
                    outcome: pb::ReuseOutcome::UnknownPlan.into(),
                    ..Default::default()
                });
            }
            Ok(response)
        })
        .await;
        self.map.metrics.plan.observe(start.elapsed());
        let response = response?;
        // The viewer shows the last few plans (`super::viewer`).
        self.map.plans.record(&response);
        let status = pb::PlanStatus::try_from(response.status)
            .map_or("PLAN_STATUS_UNSPECIFIED", |s| s.as_str_name());
        let span = tracing::Span::current();
        span.record("status", status);
        span.record("map_version", response.map_version);
        tracing::debug!(
            segments = response.segments.len(),
            length_m = response.length_m,
            total_s = response.stats.map_or(0.0, |s| s.total_time_s),
            "planned"
        );
        Ok(Response::new(response))
    }
}
