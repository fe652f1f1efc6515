//! [`MapClient`]'s reads: box, point and ray queries, the map's info and health, and its
//! leaves. Each sends the read floor as `min_map_version` (see the parent module's docs).

use std::time::Duration;

use canopy_proto::v1 as pb;
use canopy_proto::v1::map_service_server::SERVICE_NAME as MAP_SERVICE;
use tokio_stream::StreamExt as _;
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::HealthCheckRequest;

use super::{
    bad, box_to_proto, check_count, first, vec3_from_proto, vec3_to_proto, ClientError,
    ConvertError, Leaf, LeafFilter, MapClient, MapInfo, Occupancy, Ray, RayResult, Result,
    Versioned, VoxelState,
};

impl MapClient {
    /// The state of each box `(min_world_m, max_world_m)`, in order.
    ///
    /// # Errors
    /// [`ClientError::Rpc`] (e.g. `InvalidArgument` for an inverted or non-finite box);
    /// [`ClientError::BadResponse`] if the answer does not have one known state per box.
    pub async fn query_boxes(&self, boxes: &[([f64; 3], [f64; 3])]) -> Result<Vec<Occupancy>> {
        Ok(self.query_boxes_versioned(boxes).await?.value)
    }

    /// [`MapClient::query_boxes`], with the map version the answer was read at.
    ///
    /// # Errors
    /// As [`MapClient::query_boxes`].
    pub async fn query_boxes_versioned(
        &self,
        boxes: &[([f64; 3], [f64; 3])],
    ) -> Result<Versioned<Vec<Occupancy>>> {
        const RPC: &str = "QueryBoxes";
        let request = pb::QueryBoxesRequest {
            min_map_version: self.read_floor(),
            boxes: boxes.iter().map(|&(lo, hi)| box_to_proto(lo, hi)).collect(),
        };
        let response = self
            .failover(RPC, |server| {
                let mut map = server.map.clone();
                let request = request.clone();
                async move { map.query_boxes(request).await }
            })
            .await?
            .into_inner();
        check_count(RPC, "states", response.states.len(), boxes.len())?;
        let value = response
            .states
            .iter()
            .map(|&s| Occupancy::from_proto(s, "states"))
            .collect::<Result<_, _>>()
            .map_err(|e| bad(RPC, &e))?;
        Ok(Versioned {
            value,
            map_version: response.map_version,
        })
    }

    /// The state of one box `[min_world_m, max_world_m]`.
    ///
    /// # Errors
    /// As [`MapClient::query_boxes`].
    pub async fn query_box(
        &self,
        min_world_m: [f64; 3],
        max_world_m: [f64; 3],
    ) -> Result<Occupancy> {
        let states = self.query_boxes(&[(min_world_m, max_world_m)]).await?;
        first(states, "QueryBoxes")
    }

    /// The state and log-odds of the voxel holding each point (world frame, metres).
    ///
    /// # Errors
    /// [`ClientError::Rpc`]; [`ClientError::BadResponse`] if the answer does not have one
    /// known state per point.
    pub async fn query_points(&self, points_world_m: &[[f64; 3]]) -> Result<Vec<VoxelState>> {
        Ok(self.query_points_versioned(points_world_m).await?.value)
    }

    /// [`MapClient::query_points`], with the map version the answer was read at.
    ///
    /// # Errors
    /// As [`MapClient::query_points`].
    pub async fn query_points_versioned(
        &self,
        points_world_m: &[[f64; 3]],
    ) -> Result<Versioned<Vec<VoxelState>>> {
        const RPC: &str = "QueryPoints";
        let request = pb::QueryPointsRequest {
            min_map_version: self.read_floor(),
            points_world_m: points_world_m.iter().copied().map(vec3_to_proto).collect(),
        };
        let response = self
            .failover(RPC, |server| {
                let mut map = server.map.clone();
                let request = request.clone();
                async move { map.query_points(request).await }
            })
            .await?
            .into_inner();
        check_count(RPC, "points", response.points.len(), points_world_m.len())?;
        let value = response
            .points
            .iter()
            .map(|p| {
                Ok(VoxelState {
                    state: Occupancy::from_proto(p.state, "points.state")?,
                    logodds: p.logodds,
                })
            })
            .collect::<Result<_, ConvertError>>()
            .map_err(|e| bad(RPC, &e))?;
        Ok(Versioned {
            value,
            map_version: response.map_version,
        })
    }

    /// The state and log-odds of the voxel holding one point.
    ///
    /// # Errors
    /// As [`MapClient::query_points`].
    pub async fn query_point(&self, point_world_m: [f64; 3]) -> Result<VoxelState> {
        let states = self.query_points(&[point_world_m]).await?;
        first(states, "QueryPoints")
    }

    /// What each ray finds, in order.
    ///
    /// # Errors
    /// [`ClientError::Rpc`] (e.g. `InvalidArgument` for a zero direction or a
    /// non-positive range); [`ClientError::BadResponse`] if the answer does not have one
    /// result per ray, or a hit without its voxel.
    pub async fn cast_rays(&self, rays: &[Ray]) -> Result<Vec<RayResult>> {
        const RPC: &str = "CastRays";
        let request = pb::CastRaysRequest {
            min_map_version: self.read_floor(),
            rays: rays
                .iter()
                .map(|r| pb::Ray {
                    origin_world_m: Some(vec3_to_proto(r.origin_world_m)),
                    direction_world: Some(vec3_to_proto(r.direction_world)),
                    max_range_m: r.max_range_m,
                    ignore_unknown: r.unknown_space.to_proto(),
                })
                .collect(),
        };
        let response = self
            .failover(RPC, |server| {
                let mut map = server.map.clone();
                let request = request.clone();
                async move { map.cast_rays(request).await }
            })
            .await?
            .into_inner();
        check_count(RPC, "results", response.results.len(), rays.len())?;
        response
            .results
            .iter()
            .map(ray_result_from_proto)
            .collect::<Result<_, _>>()
            .map_err(|e| bad(RPC, &e))
    }

    /// The map's resolution, bounds, sizes, frames ingested and version, the sizes counted
    /// at the version answered: when the server's background count is behind the map, it
    /// walks the whole tree for this call ([`MapClient::info_counted`] never does).
    ///
    /// # Errors
    /// [`ClientError::Rpc`]; [`ClientError::BadResponse`] for bounds without a corner.
    pub async fn info(&self) -> Result<MapInfo> {
        self.get_info(true).await
    }

    /// As [`MapClient::info`], in constant time on the server whatever the map's size: the
    /// bounds and sizes are those of the server's last background count, about a second
    /// behind a changing map ([`MapInfo::statistics_map_version`] says at which version).
    /// For monitoring.
    ///
    /// # Errors
    /// As [`MapClient::info`].
    pub async fn info_counted(&self) -> Result<MapInfo> {
        self.get_info(false).await
    }

    async fn get_info(&self, exact_statistics: bool) -> Result<MapInfo> {
        const RPC: &str = "GetMapInfo";
        let request = pb::GetMapInfoRequest {
            min_map_version: self.read_floor(),
            exact_statistics,
        };
        let response = self
            .failover(RPC, |server| {
                let mut map = server.map.clone();
                async move { map.get_map_info(request).await }
            })
            .await?
            .into_inner();
        MapInfo::try_from(response).map_err(|e| bad(RPC, &e))
    }

    /// Whether `canopy.v1.MapService` is ready (gRPC health `SERVING`). It is not while
    /// the server recovers its map at start, and from the start of a shutdown; map calls
    /// then fail with `Unavailable`. Asks the current server (failing over, like any call,
    /// when it cannot be reached).
    ///
    /// # Errors
    /// [`ClientError::Rpc`] for a failed health call (e.g. `Unavailable` when the server
    /// cannot be reached, `NotFound` from a server without the service).
    pub async fn serving(&self) -> Result<bool> {
        const RPC: &str = "grpc.health.v1.Health/Check";
        let request = HealthCheckRequest {
            service: MAP_SERVICE.to_owned(),
        };
        let response = self
            .failover(RPC, |server| {
                let mut health = server.health.clone();
                let request = request.clone();
                async move { health.check(request).await }
            })
            .await?
            .into_inner();
        Ok(response.status == ServingStatus::Serving as i32)
    }

    /// Waits until [`MapClient::serving`] says yes (the map is recovered), asking every
    /// 50 ms for at most `timeout`. Transient health-call failures are retried too.
    ///
    /// # Errors
    /// [`ClientError::NotReady`] when the map is not ready in time (carrying the last
    /// answer or health-call error).
    pub async fn wait_until_serving(&self, timeout: Duration) -> Result<()> {
        let deadline = tokio::time::Instant::now() + timeout;
        loop {
            let last = match self.serving().await {
                Ok(true) => return Ok(()),
                Ok(false) => "NOT_SERVING".to_owned(),
                Err(e) => e.to_string(),
            };
            if tokio::time::Instant::now() >= deadline {
                return Err(ClientError::NotReady {
                    service: MAP_SERVICE,
                    waited: timeout,
                    last,
                });
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    }

    /// The leaves overlapping the box `(min_world_m, max_world_m)` that pass `filter`, in the
    /// server's order, collected from all batches. The server reads the map in parts, so
    /// with frames arriving meanwhile the batches may see different map versions
    /// ([`MapClient::stream_leaves_each`] gives each batch's).
    ///
    /// # Errors
    /// As [`MapClient::stream_leaves_each`].
    pub async fn stream_leaves(
        &self,
        box_world_m: ([f64; 3], [f64; 3]),
        filter: LeafFilter,
    ) -> Result<Vec<Leaf>> {
        let mut out = Vec::new();
        self.stream_leaves_each(box_world_m, filter, |batch| out.extend(batch.value))
            .await?;
        Ok(out)
    }

    /// [`MapClient::stream_leaves`], handing each batch to `on_batch` as it arrives (for maps
    /// too large to hold as one list), with the map version it was read at: the server
    /// reads each batch under its own short read lock, so versions never decrease from one
    /// batch to the next, and later batches may see frames applied since the earlier ones.
    /// Returns the number of leaves. The call fails over to another server only before the
    /// stream starts: a failure after batches were handed out ends it.
    ///
    /// # Errors
    /// [`ClientError::Rpc`] (e.g. `InvalidArgument` for an inverted box or a depth beyond
    /// the tree's); [`ClientError::BadResponse`] for a leaf without its corner.
    pub async fn stream_leaves_each(
        &self,
        box_world_m: ([f64; 3], [f64; 3]),
        filter: LeafFilter,
        mut on_batch: impl FnMut(Versioned<Vec<Leaf>>),
    ) -> Result<u64> {
        const RPC: &str = "StreamLeaves";
        let LeafFilter {
            states,
            coarsest_depth,
        } = filter;
        let (include_free, include_occupied) = states.to_proto();
        let request = pb::StreamLeavesRequest {
            min_map_version: self.read_floor(),
            r#box: Some(box_to_proto(box_world_m.0, box_world_m.1)),
            include_free,
            include_occupied,
            // 0 on the wire means voxel level.
            max_depth: coarsest_depth.unwrap_or(0),
            batch_size: 0,
        };
        let mut batches = self
            .failover(RPC, |server| {
                let mut map = server.map.clone();
                async move { map.stream_leaves(request).await }
            })
            .await?
            .into_inner();
        let mut count = 0u64;
        while let Some(batch) = batches.next().await {
            let batch = batch.map_err(ClientError::rpc(RPC))?;
            let leaves = batch
                .leaves
                .iter()
                .map(|l| {
                    let min = l.min_world_m.as_ref().ok_or_else(|| {
                        ClientError::bad_response(RPC, "leaves.min_world_m: missing")
                    })?;
                    Ok(Leaf {
                        min_world_m: vec3_from_proto(min),
                        size_m: l.size_m,
                        depth: l.depth,
                        logodds: l.logodds,
                        occupied: l.occupied,
                    })
                })
                .collect::<Result<Vec<_>>>()?;
            count += leaves.len() as u64;
            on_batch(Versioned {
                value: leaves,
                map_version: batch.map_version,
            });
        }
        Ok(count)
    }
}

fn ray_result_from_proto(r: &pb::RayResult) -> Result<RayResult, ConvertError> {
    use pb::ray_result::Kind;
    let hit = || -> Result<([f64; 3], f64), ConvertError> {
        let centre = r
            .voxel_centre_world_m
            .as_ref()
            .ok_or(ConvertError::Missing {
                field: "results.voxel_centre_world_m",
            })?;
        Ok((vec3_from_proto(centre), r.distance_m))
    };
    match Kind::try_from(r.kind) {
        Ok(Kind::Clear) => Ok(RayResult::Clear),
        Ok(Kind::Occupied) => {
            let (voxel_centre_world_m, distance_m) = hit()?;
            Ok(RayResult::Occupied {
                voxel_centre_world_m,
                distance_m,
            })
        }
        Ok(Kind::Unknown) => {
            let (voxel_centre_world_m, distance_m) = hit()?;
            Ok(RayResult::Unknown {
                voxel_centre_world_m,
                distance_m,
            })
        }
        Ok(Kind::Unspecified) | Err(_) => Err(ConvertError::UnknownEnum {
            field: "results.kind",
            value: r.kind,
        }),
    }
}
