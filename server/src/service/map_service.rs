//! The `MapService` handlers: each validates and converts its request ([`super::convert`]),
//! calls the engine under the map's lock on the blocking pool ([`super::state`]), and
//! converts the answer back. Frames go through the ingest pipeline ([`super::ingest`]);
//! imports and resets are made durable by a snapshot ([`super::snapshots`]); boxes cleared
//! are logged like frames ([`super::edits`]); leaves and exported files are streamed in
//! bounded memory ([`super::streams`]).

use std::num::NonZeroUsize;
use std::pin::Pin;
use std::sync::Arc;
use std::time::{Duration, Instant};

use canopy_proto::v1 as pb;
use pb::map_service_server::MapService;
use tokio::sync::Semaphore;
use tokio_stream::wrappers::ReceiverStream;
use tokio_stream::Stream;
use tonic::{Request, Response, Status, Streaming};

use super::convert::{self, Format, Item};
use super::ingest::Walkers;
use super::metrics::{Histogram, Metrics};
use super::recent_plans::RecentPlans;
use super::replication::Replication;
use super::retries::Retries;
use super::snapshots::Snapshots;
use super::state::{blocking, MapLock, QuerySlots, Shared};
use super::status;
use super::streams::{self, LeafWalk, StreamSlots};
use super::IngestYield;
use crate::map::{MapError, OccupancyMap, RayWalk, SensorModel};
use crate::store::Store;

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
    /// The data directory; `None`: nothing is kept.
    pub(super) store: Option<Arc<Store>>,
    /// The periodic snapshots (with a store).
    pub(super) snapshots: Option<Snapshots>,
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
    /// The replicated log, when this server is a replica ([`super::replication`]).
    pub(super) replication: Option<Arc<Replication>>,
    /// Frames' idempotency keys applied recently, without a replicated log (a replica's
    /// are JetStream's: [`super::retries`]).
    pub(super) retries: Arc<Retries>,
    /// The last plans made, for the viewer.
    pub(super) plans: Arc<RecentPlans>,
}

impl MapServer {
    /// `shared`: the recovered map, with the frame count and version its numbering
    /// continues from.
    pub(crate) fn new(
        shared: Shared,
        limits: Limits,
        store: Option<Arc<Store>>,
        replication: Option<Arc<Replication>>,
        metrics: Arc<Metrics>,
        max_ingest_streams: usize,
    ) -> Self {
        metrics.set_stats(&shared.map.stats());
        let queries = QuerySlots::new(limits.max_concurrent_queries);
        metrics
            .map_version
            .store(shared.version, std::sync::atomic::Ordering::Relaxed);
        let lock = MapLock::new(shared, Arc::clone(&metrics));
        let snapshots = store
            .as_ref()
            .map(|store| Snapshots::start(store, &lock, &metrics));
        Self {
            lock,
            limits,
            store,
            snapshots,
            metrics,
            ingest_streams: Arc::new(Semaphore::new(
                max_ingest_streams.min(Semaphore::MAX_PERMITS),
            )),
            max_ingest_streams,
            queries,
            walkers: Arc::new(Walkers::new(limits.ray_walk)),
            streams: StreamSlots::new(limits.max_streams),
            replication,
            retries: Arc::new(Retries::new()),
            plans: Arc::new(RecentPlans::default()),
        }
    }

    /// The path every batched query (QueryBoxes, QueryPoints, CastRays) takes: refuses a
    /// batch over the limit, waits for its turn ([`QuerySlots`]), then on the blocking pool
    /// validates each item of `field` (`validate`, naming it `field[i]`), answers them all
    /// under one read-lock hold (`answer`) and builds the response from the answers and the
    /// map version they saw (`respond`). The call's time goes to `latency`.
    async fn batched<T, V, A, R>(
        &self,
        field: &'static str,
        items: Vec<T>,
        latency: &Histogram,
        validate: fn(T, Item) -> Result<V, Status>,
        answer: fn(&OccupancyMap, &V) -> Result<A, MapError>,
        respond: fn(Vec<A>, u64) -> R,
    ) -> Result<Response<R>, Status>
    where
        T: Send + 'static,
        V: 'static,
        A: 'static,
        R: Send + 'static,
    {
        let start = Instant::now();
        check_batch(field, items.len(), self.limits.max_batch)?;
        let _turn = self.queries.turn().await?;
        let lock = self.lock.clone();
        let answered = blocking(move || {
            let items = items
                .into_iter()
                .enumerate()
                .map(|(i, item)| validate(item, Item(field, i)))
                .collect::<Result<Vec<_>, _>>()?;
            let shared = lock.read();
            let answers = items
                .iter()
                .enumerate()
                .map(|(i, item)| {
                    answer(&shared.map, item)
                        .map_err(|e| status::engine(&Item(field, i).to_string(), e))
                })
                .collect::<Result<_, Status>>()?;
            Ok(Response::new(respond(answers, shared.version)))
        })
        .await;
        latency.observe(start.elapsed());
        answered
    }
}

impl MapServer {
    /// The map's description now (with the replica's place in the log, for a replica).
    /// Its statistics are those last counted ([`super::state::count_statistics`]): constant
    /// time. With `exact`, they are counted now if they are behind the map (a walk of the
    /// tree).
    pub(super) async fn info(&self, exact: bool) -> Result<pb::MapInfo, Status> {
        let server = self.clone();
        blocking(move || {
            let shared = server.lock.read();
            let (at, stats) = match exact {
                true => (shared.version, shared.stats(&server.metrics)),
                false => shared.counted(),
            };
            let mut info = convert::map_info(&stats, at, shared.frames_ingested, shared.version);
            info.replication = server.replication.as_ref().map(|r| r.info(shared.version));
            Ok(info)
        })
        .await
    }
}

/// Refuses a batch over `max` items with `ResourceExhausted` naming the field and limit.
fn check_batch(field: &str, n: usize, max: usize) -> Result<(), Status> {
    if n > max {
        return Err(Status::resource_exhausted(format!(
            "{field}: {n} items exceed the limit of {max} per call (--max-batch)"
        )));
    }
    Ok(())
}

type BoxStream<T> = Pin<Box<dyn Stream<Item = Result<T, Status>> + Send>>;

#[tonic::async_trait]
impl MapService for MapServer {
    type IngestScansStream = ReceiverStream<Result<pb::FrameAck, Status>>;

    /// Applies a stream's frames in order, one acknowledgement each, sent once the frame's
    /// log record is synced (with durability `wal`). A bad frame, or a log that cannot be
    /// written, ends the stream with its status; the frames before it stay applied.
    ///
    /// Two stages: one applies frames and appends their records; the next syncs and
    /// acknowledges them in order (see [`super::ingest`]).
    #[tracing::instrument(skip_all, fields(peer = ?request.remote_addr()))]
    async fn ingest_scans(
        &self,
        request: Request<Streaming<pb::Frame>>,
    ) -> Result<Response<Self::IngestScansStream>, Status> {
        self.ingest(request.into_inner()).map(Response::new)
    }

    #[tracing::instrument(skip_all, fields(boxes = request.get_ref().boxes.len()))]
    async fn query_boxes(
        &self,
        request: Request<pb::QueryBoxesRequest>,
    ) -> Result<Response<pb::QueryBoxesResponse>, Status> {
        let pb::QueryBoxesRequest {
            boxes,
            min_map_version: _,
        } = self.lock.at_version(request).await?;
        self.batched(
            "boxes",
            boxes,
            &self.metrics.query_boxes,
            |b, at| convert::box_m(Some(b), at),
            |map, &(lo, hi)| map.query_box(lo, hi).map(|s| convert::occupancy(s).into()),
            |states, map_version| pb::QueryBoxesResponse {
                states,
                map_version,
            },
        )
        .await
    }

    #[tracing::instrument(skip_all, fields(points = request.get_ref().points_world_m.len()))]
    async fn query_points(
        &self,
        request: Request<pb::QueryPointsRequest>,
    ) -> Result<Response<pb::QueryPointsResponse>, Status> {
        let pb::QueryPointsRequest {
            points_world_m,
            min_map_version: _,
        } = self.lock.at_version(request).await?;
        self.batched(
            "points_world_m",
            points_world_m,
            &self.metrics.query_points,
            |p, at| convert::vec3(Some(p), at),
            |map, &p| {
                let l = map.logodds_at(p)?;
                Ok(convert::point_state(l, map.model()))
            },
            |points, map_version| pb::QueryPointsResponse {
                points,
                map_version,
            },
        )
        .await
    }

    #[tracing::instrument(skip_all, fields(rays = request.get_ref().rays.len()))]
    async fn cast_rays(
        &self,
        request: Request<pb::CastRaysRequest>,
    ) -> Result<Response<pb::CastRaysResponse>, Status> {
        let pb::CastRaysRequest {
            rays,
            min_map_version: _,
        } = self.lock.at_version(request).await?;
        self.batched(
            "rays",
            rays,
            &self.metrics.cast_rays,
            convert::ray,
            |map, r| {
                let hit = map.cast_ray(r.origin_m, r.direction, r.max_range_m, r.unknown)?;
                Ok(convert::ray_result(hit))
            },
            |results, map_version| pb::CastRaysResponse {
                results,
                map_version,
            },
        )
        .await
    }

    #[tracing::instrument(skip_all)]
    async fn get_map_info(
        &self,
        request: Request<pb::GetMapInfoRequest>,
    ) -> Result<Response<pb::MapInfo>, Status> {
        let pb::GetMapInfoRequest {
            min_map_version: _,
            exact_statistics,
        } = self.lock.at_version(request).await?;
        self.info(exact_statistics).await.map(Response::new)
    }

    type StreamLeavesStream = BoxStream<pb::LeafBatch>;

    /// Walks the matching leaves in parts, each under a short read-lock hold, and sends
    /// each part as a batch with the map version it was read at, so that neither writers
    /// nor the server's memory wait on a slow client ([`super::streams`]).
    #[tracing::instrument(skip_all, fields(max_depth = request.get_ref().max_depth))]
    async fn stream_leaves(
        &self,
        request: Request<pb::StreamLeavesRequest>,
    ) -> Result<Response<Self::StreamLeavesStream>, Status> {
        let request = self.lock.at_version(request).await?;
        let q = convert::leaves_query(request)?;
        let permit = self.streams.open("StreamLeaves")?;
        let batches = LeafWalk::new(q).stream(self.lock.clone(), permit).await?;
        Ok(Response::new(Box::pin(batches)))
    }

    type ExportMapStream = BoxStream<pb::FileChunk>;

    /// Streams the file as it is written, under the read lock, or a window of the map,
    /// built under the read lock and written after it ([`super::streams`]).
    #[tracing::instrument(skip_all, fields(
        format = request.get_ref().format,
        window = request.get_ref().window_centre_m.is_some(),
    ))]
    async fn export_map(
        &self,
        request: Request<pb::ExportMapRequest>,
    ) -> Result<Response<Self::ExportMapStream>, Status> {
        let request = self.lock.at_version(request).await?;
        let request = convert::export_request(request)?;
        let permit = self.streams.open("ExportMap")?;
        let chunks = streams::export(self.lock.clone(), request, permit).await?;
        Ok(Response::new(Box::pin(chunks)))
    }

    type SubscribeChangesStream = ReceiverStream<Result<pb::MapChange, Status>>;

    /// The changes inside a box, as exact brick values per map version ([`super::changes`]).
    #[tracing::instrument(skip_all, fields(peer = ?request.remote_addr()))]
    async fn subscribe_changes(
        &self,
        request: Request<pb::SubscribeChangesRequest>,
    ) -> Result<Response<Self::SubscribeChangesStream>, Status> {
        self.open_subscription(request.into_inner())
            .await
            .map(Response::new)
    }

    /// Reads the whole file (up to the import cap), parses it outside the lock, and swaps
    /// it in; on any error the current map is kept.
    #[tracing::instrument(skip_all, fields(peer = ?request.remote_addr()))]
    async fn import_map(
        &self,
        request: Request<Streaming<pb::FileChunk>>,
    ) -> Result<Response<pb::MapInfo>, Status> {
        let (format, bytes) =
            receive_file(request.into_inner(), self.limits.max_import_bytes).await?;
        if self.replication.is_some() {
            return self.import_logged(format, bytes).await.map(Response::new);
        }
        let server = self.clone();
        let model = self.limits.model;
        blocking(move || {
            let map = match format {
                Format::Bt => OccupancyMap::read_bt_with_model(bytes.as_slice(), model),
                Format::Ot => OccupancyMap::read_ot_with_model(bytes.as_slice(), model),
                // A native file holds its own sensor model.
                Format::Native => OccupancyMap::read_native(bytes.as_slice()).map(|(map, _)| map),
            }
            .map_err(|e| status::engine("chunks.data", e))?;
            server.replace(map).map(Response::new)
        })
        .await
    }

    #[tracing::instrument(skip_all, fields(resolution_m = request.get_ref().resolution_m))]
    async fn reset_map(
        &self,
        request: Request<pb::ResetMapRequest>,
    ) -> Result<Response<pb::MapInfo>, Status> {
        let resolution = convert::reset_resolution(request.into_inner())?;
        if self.replication.is_some() {
            let resolution_m = match resolution {
                Some(r) => r,
                None => {
                    let lock = self.lock.clone();
                    blocking(move || Ok(lock.read().map.resolution_m())).await?
                }
            };
            return self.reset_logged(resolution_m).await.map(Response::new);
        }
        let server = self.clone();
        let model = self.limits.model;
        blocking(move || {
            let resolution_m = match resolution {
                Some(r) => r,
                None => server.lock.read().map.resolution_m(),
            };
            let map = OccupancyMap::with_model(resolution_m, model)
                .map_err(|e| status::engine("resolution_m", e))?;
            server.replace(map).map(Response::new)
        })
        .await
    }

    /// Checks the box against the map, then applies and logs it ([`super::edits`]), or
    /// publishes it to the replicated log and answers once it is applied here.
    #[tracing::instrument(skip_all, fields(mode = request.get_ref().mode))]
    async fn clear_box(
        &self,
        request: Request<pb::ClearBoxRequest>,
    ) -> Result<Response<pb::ClearBoxResponse>, Status> {
        let record = convert::clear_request(request.into_inner())?;
        let voxels = self.check_clear(record).await?;
        let response = if self.replication.is_some() {
            self.clear_logged(record, voxels).await?
        } else {
            self.clear_local(record, voxels).await?
        };
        Ok(Response::new(response))
    }

    /// Projects the band under the read lock, after a batched query's turn (it walks the
    /// whole map).
    #[tracing::instrument(skip_all)]
    async fn project_map(
        &self,
        request: Request<pb::ProjectMapRequest>,
    ) -> Result<Response<pb::ProjectMapResponse>, Status> {
        let request = self.lock.at_version(request).await?;
        let (min_z, max_z) = convert::project_band(&request)?;
        let _turn = self.queries.turn().await?;
        let server = self.clone();
        let max = self.limits.max_message_bytes;
        blocking(move || server.project(min_z, max_z, max))
            .await
            .map(Response::new)
    }
}

/// The file of an `ImportMap` stream: the format of its first chunk (each later chunk
/// gives the same or none) and its bytes, at most `max_bytes`.
async fn receive_file(
    mut chunks: Streaming<pb::FileChunk>,
    max_bytes: usize,
) -> Result<(Format, Vec<u8>), Status> {
    let mut format = None;
    let mut bytes = Vec::new();
    let mut index = 0usize;
    while let Some(pb::FileChunk {
        format: f,
        data,
        window: _,
    }) = chunks.message().await?
    {
        match format {
            None => format = Some(convert::format(f, "chunks[0].format")?),
            Some(first) => {
                if f != pb::MapFormat::Unspecified as i32 && f != pb::MapFormat::from(first) as i32
                {
                    return Err(Status::invalid_argument(format!(
                        "chunks[{index}].format: {f} differs from the first chunk's"
                    )));
                }
            }
        }
        if bytes.len() + data.len() > max_bytes {
            return Err(Status::resource_exhausted(format!(
                "chunks[{index}].data: the file exceeds the import limit of {max_bytes} bytes"
            )));
        }
        bytes.extend_from_slice(&data);
        index += 1;
    }
    let Some(format) = format else {
        return Err(Status::invalid_argument("chunks: no chunks sent"));
    };
    tracing::debug!(bytes = bytes.len(), chunks = index, "importing");
    Ok((format, bytes))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn server() -> MapServer {
        let limits = Limits {
            model: SensorModel::default(),
            default_max_range_m: None,
            max_points_per_frame: 1000,
            max_import_bytes: 1 << 20,
            max_batch: 100,
            max_plan_deadline: Duration::from_secs(1),
            max_concurrent_queries: NonZeroUsize::new(2).expect("non-zero"),
            ingest_yield: IngestYield::ToQueries,
            ray_walk: RayWalk::best(),
            max_streams: 2,
            max_message_bytes: 1 << 20,
        };
        let map = OccupancyMap::new(0.1).expect("a valid resolution");
        MapServer::new(
            Shared::new(map, 0, 0),
            limits,
            None,
            None,
            Arc::default(),
            4,
        )
    }

    /// With both query slots taken, a QueryBoxes call waits; it is answered as soon as one
    /// is given back.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn batched_queries_wait_for_a_free_slot() {
        let server = server();
        let call = |server: MapServer| async move {
            let boxes = vec![pb::Box {
                min_m: Some(pb::Vec3 {
                    x: 0.0,
                    y: 0.0,
                    z: 0.0,
                }),
                max_m: Some(pb::Vec3 {
                    x: 1.0,
                    y: 1.0,
                    z: 1.0,
                }),
            }];
            server
                .query_boxes(Request::new(pb::QueryBoxesRequest {
                    boxes,
                    min_map_version: 0,
                }))
                .await
        };
        let in_flight = || server.queries.in_flight();
        let first = server.queries.turn().await.expect("a slot");
        let second = server.queries.turn().await.expect("a slot");
        assert_eq!(in_flight(), 2);
        let waiting = tokio::spawn(call(server.clone()));
        tokio::time::sleep(Duration::from_millis(200)).await;
        assert!(!waiting.is_finished(), "answered without a free slot");
        assert_eq!(
            in_flight(),
            3,
            "a query waiting for a slot counts as in flight"
        );
        drop(first);
        let answer = tokio::time::timeout(Duration::from_secs(10), waiting)
            .await
            .expect("answered once a slot is free")
            .expect("the task ran")
            .expect("a valid query");
        assert_eq!(answer.into_inner().states.len(), 1);
        drop(second);
        assert_eq!(in_flight(), 0, "every turn is given back");
    }
}
