//! MapClient against an in-process mock `MapService` on 127.0.0.1:0: the ingest window,
//! pacing, error paths, and the typed query helpers. (Against the real server: `tests/`.)
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod failover;
mod ingest;
mod queries;

use std::pin::Pin;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use canopy_client::map_client::MAX_MESSAGE_BYTES;
use canopy_client::recording::{Frame, Pose, RecordingError};
use canopy_client::MapClient;
use canopy_proto::v1 as pb;
use canopy_proto::v1::map_service_server::{MapService, MapServiceServer};
use canopy_proto::v1::planner_service_server::{PlannerService, PlannerServiceServer};
use tokio::sync::mpsc;
use tokio_stream::wrappers::{ReceiverStream, TcpListenerStream};
use tokio_stream::{Stream, StreamExt as _};
use tonic::{Request, Response, Status, Streaming};

type BoxStream<T> = Pin<Box<dyn Stream<Item = Result<T, Status>> + Send>>;

/// What the mock saw and how it behaves.
#[derive(Debug, Default)]
struct State {
    /// Delay before each acknowledgement.
    ack_delay: Duration,
    /// Reject the frame with this sequence number (InvalidArgument).
    reject_sequence: Option<u64>,
    /// Stop acknowledging (end the stream) after this many frames.
    ack_at_most: Option<u64>,
    received: AtomicU64,
    acked: AtomicU64,
    max_in_flight: AtomicU64,
    frames: Mutex<Vec<pb::Frame>>,
    imported: Mutex<Option<(i32, Vec<u8>, usize)>>,
    /// Refuse every call with Unavailable (a replica that cannot reach its log).
    unavailable: bool,
    /// Refuse this many calls with Unavailable, then serve (a replica recovering).
    unavailable_for_calls: u64,
    /// After acknowledging this many frames, fail the ingest call with Unavailable.
    unavailable_after_acks: Option<u64>,
    /// Calls received, of any RPC.
    calls: AtomicU64,
    /// Each read's RPC and `min_map_version`, in order.
    min_versions: Mutex<Vec<(&'static str, u64)>>,
}

impl State {
    /// Counts the call; refuses it when the mock is unavailable.
    fn gate(&self) -> Result<(), Status> {
        let before = self.calls.fetch_add(1, Ordering::SeqCst);
        if self.unavailable || before < self.unavailable_for_calls {
            return Err(Status::unavailable("replica: the log is unreachable"));
        }
        Ok(())
    }

    /// Counts a read and records its `min_map_version`.
    fn read(&self, rpc: &'static str, min_map_version: u64) -> Result<(), Status> {
        self.gate()?;
        self.min_versions
            .lock()
            .unwrap()
            .push((rpc, min_map_version));
        Ok(())
    }

    /// The sequence numbers of the frames received, in order.
    fn sequences(&self) -> Vec<u64> {
        self.frames
            .lock()
            .unwrap()
            .iter()
            .map(|f| f.sequence)
            .collect()
    }
}

#[derive(Debug, Clone)]
struct Mock(Arc<State>);

fn info(version: u64) -> pb::MapInfo {
    pb::MapInfo {
        resolution_m: 0.1,
        tree_depth: 16,
        bounds_world: Some(pb::Box {
            min_m: Some(pb::Vec3 {
                x: -1.0,
                y: -2.0,
                z: -3.0,
            }),
            max_m: Some(pb::Vec3 {
                x: 1.0,
                y: 2.0,
                z: 3.0,
            }),
        }),
        nodes: 10,
        leaves: 8,
        occupied_leaves: 2,
        memory_bytes: 1234,
        frames_ingested: 7,
        map_version: version,
        replication: None,
        statistics_map_version: version,
    }
}

#[tonic::async_trait]
impl MapService for Mock {
    type IngestScansStream = BoxStream<pb::FrameAck>;
    type StreamLeavesStream = BoxStream<pb::LeafBatch>;
    type ExportMapStream = BoxStream<pb::FileChunk>;
    type SubscribeChangesStream = BoxStream<pb::MapChange>;

    async fn subscribe_changes(
        &self,
        _: Request<pb::SubscribeChangesRequest>,
    ) -> Result<Response<Self::SubscribeChangesStream>, Status> {
        Err(Status::unimplemented("the mock has no change stream"))
    }

    async fn ingest_scans(
        &self,
        request: Request<Streaming<pb::Frame>>,
    ) -> Result<Response<Self::IngestScansStream>, Status> {
        self.0.gate()?;
        let mut frames = request.into_inner();
        let state = self.0.clone();
        // Read ahead eagerly (unbounded) so that the only limit on frames in flight is the
        // client's window; acknowledge slowly.
        let (queue_tx, mut queue_rx) = mpsc::unbounded_channel::<pb::Frame>();
        let reader_state = state.clone();
        tokio::spawn(async move {
            while let Some(Ok(frame)) = frames.next().await {
                let received = reader_state.received.fetch_add(1, Ordering::SeqCst) + 1;
                let in_flight = received - reader_state.acked.load(Ordering::SeqCst);
                reader_state
                    .max_in_flight
                    .fetch_max(in_flight, Ordering::SeqCst);
                reader_state.frames.lock().unwrap().push(frame.clone());
                if queue_tx.send(frame).is_err() {
                    break;
                }
            }
        });
        let (ack_tx, ack_rx) = mpsc::channel(16);
        tokio::spawn(async move {
            while let Some(frame) = queue_rx.recv().await {
                if state.ack_at_most == Some(state.acked.load(Ordering::SeqCst)) {
                    return;
                }
                if state.unavailable_after_acks == Some(state.acked.load(Ordering::SeqCst)) {
                    let _ = ack_tx
                        .send(Err(Status::unavailable(
                            "replica: JetStream publish timed out",
                        )))
                        .await;
                    return;
                }
                tokio::time::sleep(state.ack_delay).await;
                if state.reject_sequence == Some(frame.sequence) {
                    let _ = ack_tx
                        .send(Err(Status::invalid_argument(format!(
                            "frame {}: points_xyz_f32: NaN",
                            frame.sequence
                        ))))
                        .await;
                    return;
                }
                let points = (frame.points_xyz_f32.len() / 12) as u64;
                let version = state.acked.fetch_add(1, Ordering::SeqCst) + 1;
                let ack = pb::FrameAck {
                    sensor_id: frame.sensor_id,
                    sequence: frame.sequence,
                    points_used: points.saturating_sub(1),
                    points_skipped: points.min(1),
                    apply_time_s: 0.001,
                    duplicate: false,
                    map_version: version,
                };
                if ack_tx.send(Ok(ack)).await.is_err() {
                    return;
                }
            }
        });
        Ok(Response::new(Box::pin(ReceiverStream::new(ack_rx))))
    }

    async fn query_boxes(
        &self,
        request: Request<pb::QueryBoxesRequest>,
    ) -> Result<Response<pb::QueryBoxesResponse>, Status> {
        let request = request.into_inner();
        self.0.read("QueryBoxes", request.min_map_version)?;
        let boxes = request.boxes;
        // x of the min corner picks the answer; 99 makes a bad (unspecified) answer.
        let states = boxes
            .iter()
            .map(|b| match b.min_m.as_ref().map_or(0.0, |v| v.x) {
                99.0 => pb::Occupancy::Unspecified as i32,
                x if x < 0.0 => pb::Occupancy::Occupied as i32,
                x if x < 10.0 => pb::Occupancy::Free as i32,
                _ => pb::Occupancy::Unknown as i32,
            })
            .collect();
        Ok(Response::new(pb::QueryBoxesResponse {
            states,
            map_version: 42,
        }))
    }

    async fn query_points(
        &self,
        request: Request<pb::QueryPointsRequest>,
    ) -> Result<Response<pb::QueryPointsResponse>, Status> {
        let request = request.into_inner();
        self.0.read("QueryPoints", request.min_map_version)?;
        let mut points: Vec<pb::PointState> = request
            .points_world_m
            .iter()
            .map(|p| pb::PointState {
                state: if p.z > 0.0 {
                    pb::Occupancy::Occupied as i32
                } else {
                    pb::Occupancy::Unknown as i32
                },
                logodds: p.z as f32,
            })
            .collect();
        // Three points: answer only two (a contract violation).
        if points.len() == 3 {
            points.pop();
        }
        Ok(Response::new(pb::QueryPointsResponse {
            points,
            map_version: 43,
        }))
    }

    async fn cast_rays(
        &self,
        request: Request<pb::CastRaysRequest>,
    ) -> Result<Response<pb::CastRaysResponse>, Status> {
        let request = request.into_inner();
        self.0.read("CastRays", request.min_map_version)?;
        let results = request
            .rays
            .iter()
            .map(|r| {
                if r.max_range_m <= 0.0 {
                    return Err(Status::invalid_argument(
                        "rays[0].max_range_m: not positive",
                    ));
                }
                Ok(if r.ignore_unknown {
                    pb::RayResult {
                        kind: pb::ray_result::Kind::Clear as i32,
                        voxel_centre_world_m: None,
                        distance_m: 0.0,
                    }
                } else {
                    pb::RayResult {
                        kind: pb::ray_result::Kind::Occupied as i32,
                        voxel_centre_world_m: Some(pb::Vec3 {
                            x: 1.05,
                            y: 0.05,
                            z: 0.05,
                        }),
                        distance_m: 1.05,
                    }
                })
            })
            .collect::<Result<_, _>>()?;
        Ok(Response::new(pb::CastRaysResponse {
            results,
            map_version: 44,
        }))
    }

    async fn get_map_info(
        &self,
        request: Request<pb::GetMapInfoRequest>,
    ) -> Result<Response<pb::MapInfo>, Status> {
        self.0
            .read("GetMapInfo", request.into_inner().min_map_version)?;
        Ok(Response::new(info(45)))
    }

    async fn stream_leaves(
        &self,
        request: Request<pb::StreamLeavesRequest>,
    ) -> Result<Response<Self::StreamLeavesStream>, Status> {
        let req = request.into_inner();
        self.0.read("StreamLeaves", req.min_map_version)?;
        let leaf = |i: u32| pb::Leaf {
            min_world_m: Some(pb::Vec3 {
                x: f64::from(i) * 0.1,
                y: 0.0,
                z: 0.0,
            }),
            size_m: 0.1,
            depth: if req.max_depth == 0 {
                16
            } else {
                req.max_depth
            },
            logodds: 2.0,
            occupied: req.include_occupied,
        };
        let batches = vec![
            Ok(pb::LeafBatch {
                leaves: (0..3).map(leaf).collect(),
                map_version: 7,
            }),
            Ok(pb::LeafBatch {
                leaves: (3..5).map(leaf).collect(),
                map_version: 8,
            }),
        ];
        Ok(Response::new(Box::pin(tokio_stream::iter(batches))))
    }

    async fn export_map(
        &self,
        request: Request<pb::ExportMapRequest>,
    ) -> Result<Response<Self::ExportMapStream>, Status> {
        let request = request.into_inner();
        self.0.read("ExportMap", request.min_map_version)?;
        let format = request.format;
        if format != pb::MapFormat::Bt as i32 {
            return Err(Status::invalid_argument("format: only bt in this mock"));
        }
        let chunks = (0u8..3).map(|i| {
            Ok(pb::FileChunk {
                format: 0,
                data: vec![i; 5],
                window: None,
            })
        });
        Ok(Response::new(Box::pin(tokio_stream::iter(chunks))))
    }

    async fn import_map(
        &self,
        request: Request<Streaming<pb::FileChunk>>,
    ) -> Result<Response<pb::MapInfo>, Status> {
        self.0.gate()?;
        let mut chunks = request.into_inner();
        let mut format = None;
        let mut data = Vec::new();
        let mut count = 0;
        while let Some(chunk) = chunks.next().await {
            let chunk = chunk?;
            format.get_or_insert(chunk.format);
            data.extend_from_slice(&chunk.data);
            count += 1;
        }
        *self.0.imported.lock().unwrap() = Some((format.unwrap_or(0), data, count));
        Ok(Response::new(info(46)))
    }

    async fn reset_map(
        &self,
        request: Request<pb::ResetMapRequest>,
    ) -> Result<Response<pb::MapInfo>, Status> {
        self.0.gate()?;
        let r = request.into_inner().resolution_m;
        Ok(Response::new(pb::MapInfo {
            resolution_m: if r == 0.0 { 0.1 } else { r },
            tree_depth: 16,
            bounds_world: None,
            map_version: 0,
            ..pb::MapInfo::default()
        }))
    }

    async fn clear_box(
        &self,
        _request: Request<pb::ClearBoxRequest>,
    ) -> Result<Response<pb::ClearBoxResponse>, Status> {
        self.0.gate()?;
        Ok(Response::new(pb::ClearBoxResponse {
            map_version: 47,
            voxels: 8,
        }))
    }

    /// A grid whose second cell is not a grid value.
    async fn project_map(
        &self,
        request: Request<pb::ProjectMapRequest>,
    ) -> Result<Response<pb::ProjectMapResponse>, Status> {
        self.0
            .read("ProjectMap", request.into_inner().min_map_version)?;
        Ok(Response::new(pb::ProjectMapResponse {
            width: 2,
            height: 1,
            resolution_m: 0.1,
            cells: vec![0, 7],
            ..pb::ProjectMapResponse::default()
        }))
    }
}

#[tonic::async_trait]
impl PlannerService for Mock {
    async fn plan(
        &self,
        request: Request<pb::PlanRequest>,
    ) -> Result<Response<pb::PlanResponse>, Status> {
        self.0.read("Plan", request.into_inner().min_map_version)?;
        // The mock plans nothing; the test only needs the request.
        Err(Status::failed_precondition("mock: no planner"))
    }
}

/// Starts the mock (map and planner) on 127.0.0.1:0; returns its URL.
async fn serve(state: Arc<State>) -> String {
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let service = MapServiceServer::new(Mock(state.clone()))
        .max_decoding_message_size(MAX_MESSAGE_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES);
    tokio::spawn(
        tonic::transport::Server::builder()
            .add_service(service)
            .add_service(PlannerServiceServer::new(Mock(state)))
            .serve_with_incoming(TcpListenerStream::new(listener)),
    );
    format!("http://{addr}")
}

/// Starts the mock on 127.0.0.1:0 and connects a client to it.
async fn start(state: State) -> (MapClient, Arc<State>) {
    let state = Arc::new(state);
    let url = serve(state.clone()).await;
    let client = MapClient::connect(&url).await.unwrap();
    (client, state)
}

fn frames(n: u64, points: usize) -> Vec<Frame> {
    (0..n)
        .map(|seq| Frame {
            seq,
            pose: Pose {
                translation_m: [seq as f32, -1.0, 0.5],
                rotation_wxyz: [1.0, 0.0, 0.0, 0.0],
            },
            points_sensor: (0..points)
                .map(|i| [i as f32 * 0.01, -(seq as f32), 1.5])
                .collect(),
        })
        .collect()
}

fn ok_frames(frames: Vec<Frame>) -> impl Iterator<Item = Result<Frame, RecordingError>> {
    frames.into_iter().map(Ok)
}

const BOX: ([f64; 3], [f64; 3]) = ([0.0; 3], [1.0; 3]);
