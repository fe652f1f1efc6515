//! The `PlannerService` handler: validate ([`super::convert::plan_request`]), plan on the
//! blocking pool under the map's read lock, convert back.
//!
//! Planning holds the read lock, so it runs alongside queries and other plans and sees one
//! map version throughout; a frame waiting to be applied waits for it (at most the
//! request's deadline, or its node budget's worth of search). Every plan has a deadline:
//! at most the configured cap, which is also the deadline of a request that gives none.

use std::time::Instant;

use canopy_proto::v1 as pb;
use pb::planner_service_server::PlannerService;
use tonic::{Request, Response, Status};

use super::convert;
use super::map_service::MapServer;
use super::state::blocking;
use crate::plan;

/// The planner over the map of a [`MapServer`] (the same map, shared).
#[derive(Debug, Clone)]
pub(crate) struct PlannerServer {
    map: MapServer,
}

impl PlannerServer {
    pub(crate) fn new(map: MapServer) -> Self {
        Self { map }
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
        let mut req = convert::plan_request(request)?;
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
        let response = blocking(move || {
            let shared = server.lock.read();
            let result = plan::plan(&shared.map, &req);
            let version = shared.version;
            drop(shared);
            convert::plan_response(result, version)
        })
        .await;
        self.map.metrics.plan.observe(start.elapsed());
        let response = response?;
        // The viewer shows the last few plans (`super::viewer`).
        self.map.metrics.plans.record(&response);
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
