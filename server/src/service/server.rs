//! The service's core: the one shared map, under its lock ([`super::state`]), with the way
//! its changes go ([`super::writer`]) and the limits and slots every call shares. The
//! map's operations are methods of [`MapServer`] in the modules above it: frames
//! ([`super::ingest`]), changes of either kind ([`super::writes`]), clears and projections
//! ([`super::edits`]), change streams ([`super::changes`]), leaves and files
//! ([`super::streams`]) and plans ([`super::planner`]); the gRPC and HTTP handlers on top
//! convert and call one each.

use std::num::NonZeroUsize;
use std::sync::Arc;
use std::time::Duration;

use tokio::sync::Semaphore;

use super::metrics::Metrics;
use super::recent_plans::RecentPlans;
use super::state::{MapLock, QuerySlots};
use super::streams::StreamSlots;
use super::walkers::Walkers;
use super::writer::Writer;
use super::IngestYield;
use crate::map::{RayWalk, SensorModel};

/// What the handlers need from the configuration.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Limits {
    pub model: SensorModel,
    pub default_max_range_m: Option<f64>,
    pub max_points_per_frame: usize,
    pub max_import_bytes: usize,
    /// Most boxes, points or rays in one QueryBoxes, QueryPoints or CastRays call.
    pub max_batch: usize,
    /// Longest plan deadline; also the deadline of plans that give none.
    pub max_plan_deadline: Duration,
    /// QueryBoxes, QueryPoints and CastRays calls answered at once.
    pub max_concurrent_queries: NonZeroUsize,
    /// Whether a frame's walk gives its core away at its pause points while a batched
    /// query is in flight.
    pub ingest_yield: IngestYield,
    /// How frames' rays are walked.
    pub ray_walk: RayWalk,
    /// StreamLeaves and ExportMap calls open at once; the next is refused.
    pub max_streams: usize,
    /// Largest gRPC message encoded (a ProjectMap grid larger is refused).
    pub max_message_bytes: usize,
}

/// The service: one shared map (also read by [`super::planner::PlannerServer`]).
#[derive(Debug, Clone)]
pub(crate) struct MapServer {
    pub(super) lock: MapLock,
    pub(super) limits: Limits,
    /// Where changes go: this server's own log, or the replicated one ([`super::writer`]).
    pub(super) writer: Writer,
    pub(super) metrics: Arc<Metrics>,
    /// One permit per open ingest stream; none left: the next stream is refused.
    pub(super) ingest_streams: Arc<Semaphore>,
    pub(super) max_ingest_streams: usize,
    /// Turns of the batched queries (by default half the cores): more CPU-bound reads at
    /// once only slow each other and the frames being walked, so the rest wait, in order.
    pub(super) queries: QuerySlots,
    /// The ray walkers of frames, with their tables.
    pub(super) walkers: Arc<Walkers>,
    /// One permit per open StreamLeaves or ExportMap call.
    pub(super) streams: StreamSlots,
    /// The last plans made, for the viewer.
    pub(super) plans: Arc<RecentPlans>,
}

impl MapServer {
    /// A server of the map under `lock` (the recovered map, with the frame count and version
    /// its numbering continues from), whose changes go through `writer`.
    pub(crate) fn new(
        lock: MapLock,
        writer: Writer,
        limits: Limits,
        metrics: Arc<Metrics>,
        max_ingest_streams: usize,
    ) -> Self {
        Self {
            lock,
            writer,
            limits,
            metrics,
            ingest_streams: Arc::new(Semaphore::new(
                max_ingest_streams.min(Semaphore::MAX_PERMITS),
            )),
            max_ingest_streams,
            queries: QuerySlots::new(limits.max_concurrent_queries),
            walkers: Arc::new(Walkers::new(limits.ray_walk)),
            streams: StreamSlots::new(limits.max_streams),
            plans: Arc::new(RecentPlans::default()),
        }
    }
}
