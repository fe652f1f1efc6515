//! The `MapService` handlers: each validates and converts its request ([`super::convert`]),
//! calls one operation of the map ([`MapServer`]) and converts the answer back. Batched
//! reads are answered under the map's read lock on the blocking pool ([`super::state`]);
//! frames go through the ingest pipeline ([`super::ingest`]); imports, resets and boxes
//! cleared go to the map's writer ([`super::writes`]); leaves and exported files are
//! streamed in bounded memory ([`super::streams`]).

use std::pin::Pin;

use canopy_proto::v1 as pb;
use pb::map_service_server::MapService;
use tokio_stream::wrappers::ReceiverStream;
use tokio_stream::Stream;
use tonic::{Request, Response, Status, Streaming};

use super::convert::{self, Format};
use super::server::MapServer;
use super::state::blocking;
use super::streams::{self, LeafWalk};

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
        self.import(format, bytes).await.map(Response::new)
    }

    #[tracing::instrument(skip_all, fields(resolution_m = request.get_ref().resolution_m))]
    async fn reset_map(
        &self,
        request: Request<pb::ResetMapRequest>,
    ) -> Result<Response<pb::MapInfo>, Status> {
        let resolution_m = convert::reset_resolution(request.into_inner())?;
        self.reset(resolution_m).await.map(Response::new)
    }

    /// Checks the box against the map, then applies and logs it ([`super::edits`]), or
    /// publishes it to the replicated log and answers once it is applied here.
    #[tracing::instrument(skip_all, fields(mode = request.get_ref().mode))]
    async fn clear_box(
        &self,
        request: Request<pb::ClearBoxRequest>,
    ) -> Result<Response<pb::ClearBoxResponse>, Status> {
        let record = convert::clear_request(request.into_inner())?;
        self.clear(record).await.map(Response::new)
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
    use std::num::NonZeroUsize;
    use std::sync::Arc;
    use std::time::Duration;

    use super::super::metrics::Metrics;
    use super::super::server::Limits;
    use super::super::state::{MapLock, Shared};
    use super::super::writer::{Local, Writer};
    use super::super::IngestYield;
    use super::*;
    use crate::map::{OccupancyMap, RayWalk, SensorModel};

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
        let metrics = Arc::<Metrics>::default();
        let lock = MapLock::new(Shared::new(map, 0, 0), Arc::clone(&metrics));
        let writer = Writer::Local(Local::new(None, Vec::new(), &lock, &metrics));
        MapServer::new(lock, writer, limits, metrics, 4)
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
