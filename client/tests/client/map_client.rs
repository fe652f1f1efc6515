//! MapClient against an in-process mock `MapService` on 127.0.0.1:0: the ingest window,
//! pacing, error paths, and the typed query helpers. (Against the real server: `tests/`.)
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::pin::Pin;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use canopy_client::map_client::{
    frame_from_proto, frame_to_proto, Replication, SnapshotLease, MAX_MESSAGE_BYTES,
};
use canopy_client::recording::{Frame, Pose, RecordingError};
use canopy_client::{
    ClientError, ConnectOptions, IngestOptions, LeafFilter, LeafStates, MapClient, MapFormat,
    Occupancy, PlanRequest, Ray, RayResult, UnknownSpace,
};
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

/// A URL nothing listens on: a port bound, then closed.
fn closed_port() -> String {
    let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = listener.local_addr().unwrap();
    drop(listener);
    format!("http://{addr}")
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

#[tokio::test]
async fn ingest_respects_the_window_and_matches_acks() {
    for window in [1usize, 4] {
        let (client, state) = start(State {
            ack_delay: Duration::from_millis(5),
            ..State::default()
        })
        .await;
        let sent = frames(20, 7);
        let options = IngestOptions {
            window,
            sensor_id: "lidar".into(),
            max_range_m: Some(25.0),
            ..IngestOptions::default()
        };
        let mut seen = Vec::new();
        let summary = client
            .ingest(ok_frames(sent.clone()), &options, |ack| {
                seen.push(ack.sequence)
            })
            .await
            .unwrap();
        assert_eq!(summary.frames, 20);
        assert_eq!(summary.points, 140);
        assert_eq!(summary.points_used, 120);
        assert_eq!(summary.points_skipped, 20);
        assert_eq!(seen, (0..20).collect::<Vec<_>>());
        assert_eq!(summary.acks.last().unwrap().map_version, 20);
        assert!(summary.acks.iter().all(|a| a.sensor_id == "lidar"));
        assert!(summary.latency_quantile(0.5).unwrap() >= Duration::from_millis(5));
        let max = state.max_in_flight.load(Ordering::SeqCst);
        assert_eq!(
            max, window as u64,
            "window {window}: {max} frames in flight at most"
        );
        // The server got exactly the frames, packed and posed as sent.
        let got = state.frames.lock().unwrap().clone();
        assert_eq!(got.len(), 20);
        for (msg, frame) in got.iter().zip(&sent) {
            assert_eq!(frame_from_proto(msg).unwrap(), *frame);
            assert_eq!(msg.sensor_id, "lidar");
            assert_eq!(msg.max_range_m, Some(25.0));
            assert!(msg.timestamp_s > 1.6e9, "timestamp {}", msg.timestamp_s);
        }
    }
}

#[tokio::test]
async fn ingest_paces_to_the_rate() {
    let (client, _state) = start(State::default()).await;
    let options = IngestOptions {
        rate_hz: Some(50.0),
        ..IngestOptions::default()
    };
    let start = Instant::now();
    let summary = client
        .ingest(ok_frames(frames(11, 3)), &options, |_| {})
        .await
        .unwrap();
    // Frame 10 is due 200 ms after the start.
    assert!(
        start.elapsed() >= Duration::from_millis(200),
        "{:?}",
        start.elapsed()
    );
    assert!(start.elapsed() < Duration::from_secs(5));
    assert_eq!(summary.frames, 11);
}

#[tokio::test]
async fn a_frame_of_400k_points_fits_the_message_limit() {
    let (client, state) = start(State::default()).await;
    let summary = client
        .ingest(
            ok_frames(frames(1, 400_000)),
            &IngestOptions::default(),
            |_| {},
        )
        .await
        .unwrap();
    assert_eq!(summary.points, 400_000);
    assert_eq!(
        state.frames.lock().unwrap()[0].points_xyz_f32.len(),
        4_800_000
    );
}

#[tokio::test]
async fn recording_errors_come_after_the_frames_before_them() {
    let (client, state) = start(State::default()).await;
    let source =
        ok_frames(frames(3, 2)).chain(std::iter::once(Err(RecordingError::NotARecording {
            path: "bad.graph".into(),
            reason: "test".into(),
        })));
    let err = client
        .ingest(source, &IngestOptions::default(), |_| {})
        .await
        .unwrap_err();
    assert!(
        matches!(err, ClientError::Recording { frames_sent: 3, .. }),
        "{err:?}"
    );
    assert!(err.to_string().contains("bad.graph"), "{err}");
    assert_eq!(state.acked.load(Ordering::SeqCst), 3);
}

#[tokio::test]
async fn a_rejected_frame_fails_the_ingest_with_the_status() {
    let (client, _state) = start(State {
        reject_sequence: Some(5),
        ..State::default()
    })
    .await;
    let err = client
        .ingest(ok_frames(frames(50, 2)), &IngestOptions::default(), |_| {})
        .await
        .unwrap_err();
    assert_eq!(err.code(), Some(tonic::Code::InvalidArgument), "{err:?}");
    let text = err.to_string();
    assert!(
        text.starts_with("IngestScans: InvalidArgument: frame 5: points_xyz_f32"),
        "{text}"
    );
}

#[tokio::test]
async fn an_ack_stream_ending_early_is_a_bad_response() {
    let (client, _state) = start(State {
        ack_at_most: Some(3),
        ..State::default()
    })
    .await;
    let result = tokio::time::timeout(
        Duration::from_secs(10),
        client.ingest(ok_frames(frames(20, 2)), &IngestOptions::default(), |_| {}),
    )
    .await
    .expect("no hang");
    let err = result.unwrap_err();
    assert!(matches!(err, ClientError::BadResponse { .. }), "{err:?}");
    assert!(err.to_string().contains("after 3 frames"), "{err}");
}

#[tokio::test]
async fn invalid_ingest_options_send_nothing() {
    let (client, state) = start(State::default()).await;
    let options = IngestOptions {
        window: 0,
        ..IngestOptions::default()
    };
    let err = client
        .ingest(ok_frames(frames(2, 2)), &options, |_| {})
        .await
        .unwrap_err();
    assert!(
        matches!(
            err,
            ClientError::InvalidArgument {
                field: "window",
                ..
            }
        ),
        "{err:?}"
    );
    assert_eq!(state.received.load(Ordering::SeqCst), 0);
}

#[tokio::test]
async fn queries_convert_both_ways() {
    let (client, _state) = start(State::default()).await;
    let states = client
        .query_boxes(&[
            ([-1.0, 0.0, 0.0], [0.0, 1.0, 1.0]),
            ([0.0; 3], [1.0; 3]),
            ([20.0, 0.0, 0.0], [21.0, 1.0, 1.0]),
        ])
        .await
        .unwrap();
    assert_eq!(
        states,
        [Occupancy::Occupied, Occupancy::Free, Occupancy::Unknown]
    );
    let versioned = client
        .query_boxes_versioned(&[([0.0; 3], [1.0; 3])])
        .await
        .unwrap();
    assert_eq!(versioned.map_version, 42);
    assert_eq!(client.query_boxes(&[]).await.unwrap(), []);
    assert_eq!(
        client.query_box([-5.0, 0.0, 0.0], [1.0; 3]).await.unwrap(),
        Occupancy::Occupied
    );
    let err = client
        .query_box([99.0, 0.0, 0.0], [100.0; 3])
        .await
        .unwrap_err();
    assert!(matches!(err, ClientError::BadResponse { .. }), "{err:?}");
    assert!(err.to_string().contains("unknown enum value 0"), "{err}");

    let voxel = client.query_point([0.0, 0.0, 0.75]).await.unwrap();
    assert_eq!(voxel.state, Occupancy::Occupied);
    assert_eq!(voxel.logodds, 0.75);
    let err = client
        .query_points(&[[0.0; 3], [0.0; 3], [0.0; 3]])
        .await
        .unwrap_err();
    assert!(
        err.to_string().contains("2 entries for 3 requested"),
        "{err}"
    );

    let ray = Ray {
        origin_world_m: [0.0; 3],
        direction_world: [1.0, 0.0, 0.0],
        max_range_m: 10.0,
        unknown_space: UnknownSpace::Blocked,
    };
    let hits = client
        .cast_rays(&[
            ray,
            Ray {
                unknown_space: UnknownSpace::Traversable,
                ..ray
            },
        ])
        .await
        .unwrap();
    assert_eq!(
        hits,
        [
            RayResult::Occupied {
                voxel_centre_world_m: [1.05, 0.05, 0.05],
                distance_m: 1.05
            },
            RayResult::Clear
        ]
    );
    let err = client
        .cast_rays(&[Ray {
            max_range_m: -1.0,
            ..ray
        }])
        .await
        .unwrap_err();
    assert_eq!(err.code(), Some(tonic::Code::InvalidArgument));
    assert!(err.to_string().contains("max_range_m"), "{err}");

    let info = client.info().await.unwrap();
    assert_eq!(info.resolution_m, 0.1);
    assert_eq!(
        info.bounds_world_m,
        Some(([-1.0, -2.0, -3.0], [1.0, 2.0, 3.0]))
    );
    assert_eq!(info.map_version, 45);
}

#[tokio::test]
async fn leaves_export_import_reset() {
    let (client, state) = start(State::default()).await;
    let leaves = client
        .stream_leaves(([0.0; 3], [1.0; 3]), LeafFilter::default())
        .await
        .unwrap();
    assert_eq!(leaves.len(), 5);
    assert!(leaves.iter().all(|l| l.occupied && l.depth == 16));
    assert!((leaves[4].min_world_m[0] - 0.4).abs() < 1e-12);
    let coarse = client
        .stream_leaves(
            ([0.0; 3], [1.0; 3]),
            LeafFilter {
                coarsest_depth: Some(12),
                ..LeafFilter::default()
            },
        )
        .await
        .unwrap();
    assert!(coarse.iter().all(|l| l.depth == 12));
    // The fake server marks its leaves occupied exactly when the request includes occupied
    // leaves.
    let free = client
        .stream_leaves(
            ([0.0; 3], [1.0; 3]),
            LeafFilter {
                states: LeafStates::Free,
                ..LeafFilter::default()
            },
        )
        .await
        .unwrap();
    assert!(free.iter().all(|l| !l.occupied));
    // Each batch with the map version it was read at.
    let mut batches = Vec::new();
    let n = client
        .stream_leaves_each(([0.0; 3], [1.0; 3]), LeafFilter::default(), |b| {
            batches.push((b.map_version, b.value.len()))
        })
        .await
        .unwrap();
    assert_eq!((n, batches), (5, vec![(7, 3), (8, 2)]));

    let bytes = client.export(MapFormat::Bt).await.unwrap();
    assert_eq!(bytes, [0, 0, 0, 0, 0, 1, 1, 1, 1, 1, 2, 2, 2, 2, 2]);
    let err = client.export(MapFormat::Ot).await.unwrap_err();
    assert_eq!(err.code(), Some(tonic::Code::InvalidArgument));

    let file: Vec<u8> = (0..(2 * 1024 * 1024 + 17))
        .map(|i| (i % 251) as u8)
        .collect();
    let info = client.import(MapFormat::Ot, &file).await.unwrap();
    assert_eq!(info.map_version, 46);
    let (format, data, chunks) = state.imported.lock().unwrap().clone().unwrap();
    assert_eq!(format, pb::MapFormat::Ot as i32);
    assert_eq!(data, file);
    assert_eq!(chunks, 3);
    client.import(MapFormat::Bt, &[]).await.unwrap();
    let (format, data, chunks) = state.imported.lock().unwrap().clone().unwrap();
    assert_eq!(
        (format, data.len(), chunks),
        (pb::MapFormat::Bt as i32, 0, 1)
    );

    assert_eq!(client.reset(None).await.unwrap().resolution_m, 0.1);
    assert_eq!(client.reset(Some(0.05)).await.unwrap().resolution_m, 0.05);
    assert_eq!(client.reset(None).await.unwrap().bounds_world_m, None);
    for bad in [0.0, -1.0, f64::NAN, f64::INFINITY] {
        let err = client.reset(Some(bad)).await.unwrap_err();
        assert!(
            matches!(
                err,
                ClientError::InvalidArgument {
                    field: "resolution_m",
                    ..
                }
            ),
            "{err:?}"
        );
    }
}

#[tokio::test]
async fn connection_errors_say_where_and_why() {
    // A port nothing listens on: bind one, then close it.
    let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = listener.local_addr().unwrap();
    drop(listener);
    let err = MapClient::connect(&addr.to_string()).await.unwrap_err();
    assert!(matches!(err, ClientError::Connect { .. }), "{err:?}");
    let text = err.to_string();
    assert!(text.contains(&format!("http://{addr}")), "{text}");
    assert!(text.to_lowercase().contains("refused"), "{text}");

    let err = MapClient::connect("http://bad host:1").await.unwrap_err();
    assert!(matches!(err, ClientError::InvalidUrl { .. }), "{err:?}");
}

#[test]
fn frame_to_proto_is_what_ingest_sends() {
    let frame = &frames(1, 2)[0];
    let msg = frame_to_proto(frame, "s", None);
    assert_eq!(frame_from_proto(&msg).unwrap(), *frame);
}

#[tokio::test]
async fn ingest_can_be_spawned() {
    let (client, _state) = start(State::default()).await;
    // Load generators run many ingests as tasks: the future must be Send + 'static.
    let task = tokio::spawn(async move {
        client
            .ingest(ok_frames(frames(3, 2)), &IngestOptions::default(), |_| {})
            .await
    });
    assert_eq!(task.await.unwrap().unwrap().frames, 3);
}

fn state(f: impl FnOnce(&mut State)) -> Arc<State> {
    let mut s = State::default();
    f(&mut s);
    Arc::new(s)
}

const BOX: ([f64; 3], [f64; 3]) = ([0.0; 3], [1.0; 3]);

#[tokio::test]
async fn a_unary_call_fails_over_from_an_unavailable_server_to_the_next() {
    let down = state(|s| s.unavailable = true);
    let up = Arc::new(State::default());
    let urls = [serve(down.clone()).await, serve(up.clone()).await];
    let client = MapClient::connect_any(&urls, &ConnectOptions::default())
        .await
        .unwrap();
    // The unavailable replica accepts connections: it is current until a call fails there.
    assert_eq!(client.url(), urls[0]);
    assert_eq!(
        client.urls(),
        urls.iter().map(String::as_str).collect::<Vec<_>>()
    );
    assert_eq!(
        client.query_box(BOX.0, BOX.1).await.unwrap(),
        Occupancy::Free
    );
    assert_eq!(client.url(), urls[1], "the server that answered is current");
    assert_eq!(down.calls.load(Ordering::SeqCst), 1);
    assert_eq!(up.calls.load(Ordering::SeqCst), 1);
    // Later calls, on clones too, go straight to it.
    let clone = client.clone();
    assert_eq!(clone.info().await.unwrap().map_version, 45);
    assert_eq!(client.export(MapFormat::Bt).await.unwrap().len(), 15);
    assert_eq!(down.calls.load(Ordering::SeqCst), 1);
    assert_eq!(up.calls.load(Ordering::SeqCst), 3);
    // An error that is not Unavailable is the answer: no other server is asked.
    let ray = Ray {
        origin_world_m: [0.0; 3],
        direction_world: [1.0, 0.0, 0.0],
        max_range_m: -1.0,
        unknown_space: UnknownSpace::Blocked,
    };
    let err = client.cast_rays(&[ray]).await.unwrap_err();
    assert_eq!(err.code(), Some(tonic::Code::InvalidArgument), "{err}");
    assert_eq!(down.calls.load(Ordering::SeqCst), 1);
    assert_eq!(up.calls.load(Ordering::SeqCst), 4);
}

/// Options that try each server once.
fn one_pass() -> ConnectOptions {
    ConnectOptions {
        retry_for: Duration::ZERO,
        ..ConnectOptions::default()
    }
}

#[tokio::test]
async fn with_no_time_to_retry_each_unavailable_server_is_asked_once() {
    let a = state(|s| s.unavailable = true);
    let b = state(|s| s.unavailable = true);
    let urls = [serve(a.clone()).await, serve(b.clone()).await];
    let client = MapClient::connect_any(&urls, &one_pass()).await.unwrap();
    let err = client.info().await.unwrap_err();
    assert_eq!(err.code(), Some(tonic::Code::Unavailable), "{err}");
    assert!(err.to_string().contains("the log is unreachable"), "{err}");
    assert_eq!(a.calls.load(Ordering::SeqCst), 1);
    assert_eq!(b.calls.load(Ordering::SeqCst), 1);
    // Writes fail over the same way; a reset refused everywhere changes nothing.
    let err = client.reset(None).await.unwrap_err();
    assert_eq!(err.code(), Some(tonic::Code::Unavailable), "{err}");
    assert_eq!(a.calls.load(Ordering::SeqCst), 2);
    assert_eq!(b.calls.load(Ordering::SeqCst), 2);
    assert_eq!(client.read_floor(), 0);
}

#[tokio::test]
async fn calls_go_round_the_servers_until_one_comes_back_or_the_retry_time_ends() {
    // Both recovering: each refuses its first three calls. The default retry time
    // outlasts them: the calls succeed, after passes with pauses.
    let a = state(|s| s.unavailable_for_calls = 3);
    let b = state(|s| s.unavailable_for_calls = 3);
    let urls = [serve(a.clone()).await, serve(b.clone()).await];
    let client = MapClient::connect_any(&urls, &ConnectOptions::default())
        .await
        .unwrap();
    let started = Instant::now();
    assert_eq!(client.info().await.unwrap().map_version, 45);
    // a, b, (100 ms) a, b, (200 ms) a, b, (400 ms) a answers.
    assert_eq!(a.calls.load(Ordering::SeqCst), 4);
    assert_eq!(b.calls.load(Ordering::SeqCst), 3);
    assert!(started.elapsed() >= Duration::from_millis(700));
    assert_eq!(client.url(), urls[0]);

    // An ingest too: its frames are acknowledged once a server is back.
    let a = state(|s| s.unavailable_for_calls = 2);
    let b = state(|s| s.unavailable_for_calls = 2);
    let urls = [serve(a.clone()).await, serve(b.clone()).await];
    let client = MapClient::connect_any(&urls, &ConnectOptions::default())
        .await
        .unwrap();
    let summary = client
        .ingest(ok_frames(frames(5, 2)), &IngestOptions::default(), |_| {})
        .await
        .unwrap();
    assert_eq!(summary.frames, 5);
    assert_eq!(a.acked.load(Ordering::SeqCst), 5);
    assert_eq!(b.acked.load(Ordering::SeqCst), 0);

    // Down for good: the call fails once the retry time has passed, not before, having
    // gone round more than once.
    let a = state(|s| s.unavailable = true);
    let b = state(|s| s.unavailable = true);
    let urls = [serve(a.clone()).await, serve(b.clone()).await];
    let options = ConnectOptions {
        retry_for: Duration::from_millis(500),
        ..ConnectOptions::default()
    };
    let client = MapClient::connect_any(&urls, &options).await.unwrap();
    for _ in 0..2 {
        let started = Instant::now();
        let err = client.query_box(BOX.0, BOX.1).await.unwrap_err();
        assert_eq!(err.code(), Some(tonic::Code::Unavailable), "{err}");
        let took = started.elapsed();
        assert!(
            took >= Duration::from_millis(500) && took < Duration::from_secs(5),
            "{took:?}"
        );
        let started = Instant::now();
        let (err, seen) = ingest_until_refused(&client).await;
        assert_eq!(err.code(), Some(tonic::Code::Unavailable), "{err}");
        assert!(seen.is_empty());
        assert!(started.elapsed() >= Duration::from_millis(500));
    }
    assert!(a.calls.load(Ordering::SeqCst) >= 8, "{a:?}");
    assert!(b.calls.load(Ordering::SeqCst) >= 8, "{b:?}");

    // One server: no retry, whatever the options.
    let only = state(|s| s.unavailable_for_calls = 1);
    let client = MapClient::connect_with(&serve(only.clone()).await, &ConnectOptions::default())
        .await
        .unwrap();
    let err = client.info().await.unwrap_err();
    assert_eq!(err.code(), Some(tonic::Code::Unavailable), "{err}");
    assert_eq!(only.calls.load(Ordering::SeqCst), 1);
}

#[tokio::test]
async fn a_closed_port_fails_over_to_the_next_server() {
    let up = Arc::new(State::default());
    let good = serve(up.clone()).await;
    let closed = closed_port();

    // connect_any skips a server it cannot connect to.
    let client = MapClient::connect_any(
        &[closed.as_str(), good.as_str()],
        &ConnectOptions::default(),
    )
    .await
    .unwrap();
    assert_eq!(client.url(), good);

    // A current server whose port is closed by the time of the call: the call fails over.
    let lazy = tonic::transport::Endpoint::from_shared(closed.clone())
        .unwrap()
        .connect_lazy();
    let eager = tonic::transport::Endpoint::from_shared(good.clone())
        .unwrap()
        .connect_lazy();
    let client =
        MapClient::from_channels([(lazy, closed.clone()), (eager, good.clone())], None).unwrap();
    assert_eq!(client.url(), closed);
    let leaves = client
        .stream_leaves(BOX, LeafFilter::default())
        .await
        .unwrap();
    assert_eq!(leaves.len(), 5);
    assert_eq!(client.url(), good);
    assert!(
        client.serving().await.is_err(),
        "the mock has no health service"
    );

    // None reachable: every URL with its cause.
    let other = closed_port();
    let err = MapClient::connect_any(
        &[closed.as_str(), other.as_str()],
        &ConnectOptions::default(),
    )
    .await
    .unwrap_err();
    assert!(matches!(err, ClientError::NoServerReachable { ref failures } if failures.len() == 2));
    let text = err.to_string();
    assert!(
        text.starts_with("cannot connect to any of 2 servers: cannot connect to")
            && text.contains(&closed)
            && text.contains(&other)
            && text.to_lowercase().contains("refused"),
        "{text}"
    );
    // One URL: the error of connect_with, as before.
    let err = MapClient::connect_any(&[closed.as_str()], &ConnectOptions::default())
        .await
        .unwrap_err();
    assert!(matches!(err, ClientError::Connect { .. }), "{err:?}");
    let no_urls: [&str; 0] = [];
    let err = MapClient::connect_any(&no_urls, &ConnectOptions::default())
        .await
        .unwrap_err();
    assert!(
        matches!(err, ClientError::InvalidArgument { field: "urls", .. }),
        "{err:?}"
    );
    // A bad URL anywhere in the list connects nothing.
    let err = MapClient::connect_any(
        &[good.as_str(), "http://bad host:1"],
        &ConnectOptions::default(),
    )
    .await
    .unwrap_err();
    assert!(matches!(err, ClientError::InvalidUrl { .. }), "{err:?}");
}

#[tokio::test]
async fn ingest_resends_the_unacknowledged_frames_to_the_next_server() {
    for window in [1usize, 4] {
        // The first replica acknowledges frames 0, 1 and 2, then loses its log.
        let first = state(|s| s.unavailable_after_acks = Some(3));
        let second = Arc::new(State::default());
        let urls = [serve(first.clone()).await, serve(second.clone()).await];
        let client = MapClient::connect_any(&urls, &ConnectOptions::default())
            .await
            .unwrap();
        let options = IngestOptions {
            window,
            ..IngestOptions::default()
        };
        let mut seen = Vec::new();
        let summary = client
            .ingest(ok_frames(frames(20, 3)), &options, |ack| {
                seen.push((ack.sequence, ack.map_version))
            })
            .await
            .unwrap();
        // Every frame reported acknowledged exactly once, in order: 0-2 by the first
        // replica (versions 1-3), then 3-19 by the second (its own versions 1-17).
        let expected: Vec<(u64, u64)> = (0..3)
            .map(|s| (s, s + 1))
            .chain((3..20).map(|s| (s, s - 2)))
            .collect();
        assert_eq!(seen, expected, "window {window}");
        assert_eq!(summary.frames, 20);
        assert_eq!(summary.points, 60);
        // The first replica got frames 0-2 and up to a window more; the second got exactly
        // those not acknowledged, from the first of them on, each once.
        let got = first.sequences();
        assert!(
            got.len() >= 3
                && got.len() <= 3 + window
                && got == (0..got.len() as u64).collect::<Vec<_>>(),
            "window {window}: first replica got {got:?}"
        );
        assert_eq!(
            second.sequences(),
            (3..20).collect::<Vec<_>>(),
            "window {window}"
        );
        assert_eq!(client.url(), urls[1]);
        assert!(second.max_in_flight.load(Ordering::SeqCst) <= window as u64);
        // The frames resent are those sent, byte for byte.
        let sent = frames(20, 3);
        for msg in second.frames.lock().unwrap().iter() {
            assert_eq!(frame_from_proto(msg).unwrap(), sent[msg.sequence as usize]);
        }
        // Every frame carries its idempotency key, the same on both replicas: one session
        // for the call, numbered by the frame's place in it.
        let keys: Vec<_> = first
            .frames
            .lock()
            .unwrap()
            .iter()
            .chain(second.frames.lock().unwrap().iter())
            .map(|f| (f.sequence, f.idempotency_key.clone().expect("a key")))
            .collect();
        let session = &keys[0].1.session_id;
        assert_eq!(session.len(), 16);
        for (sequence, key) in &keys {
            assert_eq!((&key.session_id, key.sequence), (session, *sequence));
        }
    }
    // Each call is a session of its own.
    let state = Arc::new(State::default());
    let client = MapClient::connect(&serve(state.clone()).await)
        .await
        .unwrap();
    for _ in 0..2 {
        client
            .ingest(ok_frames(frames(1, 3)), &IngestOptions::default(), |_| {})
            .await
            .unwrap();
    }
    let frames = state.frames.lock().unwrap();
    let session = |i: usize| frames[i].idempotency_key.clone().unwrap().session_id;
    assert_ne!(session(0), session(1), "two calls shared a session");
}

/// Ingests 20 frames through `client`, which must be refused: the error and the sequences
/// acknowledged before it.
async fn ingest_until_refused(client: &MapClient) -> (ClientError, Vec<u64>) {
    let mut seen = Vec::new();
    let err = client
        .ingest(ok_frames(frames(20, 2)), &IngestOptions::default(), |ack| {
            seen.push(ack.sequence)
        })
        .await
        .unwrap_err();
    (err, seen)
}

#[tokio::test]
async fn ingest_reports_no_frame_acknowledged_that_no_server_acknowledged() {
    let first = state(|s| s.unavailable_after_acks = Some(2));
    let second = state(|s| s.unavailable_after_acks = Some(3));
    let urls = [serve(first.clone()).await, serve(second.clone()).await];
    let client = MapClient::connect_any(&urls, &one_pass()).await.unwrap();
    let (err, seen) = ingest_until_refused(&client).await;
    // 0-1 on the first, 2-4 on the second; after the second's ack the first is tried
    // again, and refuses at once (its ack budget is spent), which ends the pass and, with
    // no time to retry, the call.
    assert_eq!(err.code(), Some(tonic::Code::Unavailable), "{err}");
    assert_eq!(seen, [0, 1, 2, 3, 4]);
    assert_eq!(client.read_floor(), 3);

    // One server: no failover, the status is the error, as before.
    let only = state(|s| s.unavailable_after_acks = Some(2));
    let client = MapClient::connect(&serve(only.clone()).await)
        .await
        .unwrap();
    let (err, seen) = ingest_until_refused(&client).await;
    assert_eq!(err.code(), Some(tonic::Code::Unavailable), "{err}");
    assert_eq!(seen, [0, 1]);
}

#[tokio::test]
async fn reads_send_the_highest_version_acknowledged_for_the_clients_writes() {
    let mock = Arc::new(State::default());
    let client = MapClient::connect(&serve(mock.clone()).await)
        .await
        .unwrap();
    let reads = |client: MapClient| async move {
        client.query_boxes(&[BOX]).await.unwrap();
        client.query_points(&[[0.0; 3]]).await.unwrap();
        let ray = Ray {
            origin_world_m: [0.0; 3],
            direction_world: [1.0, 0.0, 0.0],
            max_range_m: 1.0,
            unknown_space: UnknownSpace::Blocked,
        };
        client.cast_rays(&[ray]).await.unwrap();
        client.info().await.unwrap();
        client
            .stream_leaves(BOX, LeafFilter::default())
            .await
            .unwrap();
        client.export(MapFormat::Bt).await.unwrap();
        let err = client
            .plan(&PlanRequest::new([0.0; 3], [1.0; 3]))
            .await
            .unwrap_err();
        assert_eq!(err.code(), Some(tonic::Code::FailedPrecondition), "{err}");
    };
    let taken = |mock: &State| std::mem::take(&mut *mock.min_versions.lock().unwrap());
    let all = |v: u64| {
        [
            "QueryBoxes",
            "QueryPoints",
            "CastRays",
            "GetMapInfo",
            "StreamLeaves",
            "ExportMap",
            "Plan",
        ]
        .map(|rpc| (rpc, v))
    };

    // A new client waits for nothing.
    assert_eq!(client.read_floor(), 0);
    reads(client.clone()).await;
    assert_eq!(taken(&mock), all(0));

    // Each ack raises it (the mock's versions count its acks: 1..=5).
    let mut floors = Vec::new();
    let observer = client.clone();
    client
        .ingest(ok_frames(frames(5, 2)), &IngestOptions::default(), |ack| {
            floors.push((ack.map_version, observer.read_floor()))
        })
        .await
        .unwrap();
    assert_eq!(floors, (1..=5).map(|v| (v, v)).collect::<Vec<_>>());
    assert_eq!(client.read_floor(), 5);
    reads(client.clone()).await;
    assert_eq!(taken(&mock), all(5));

    // Import and reset return the map's version; the floor takes it if higher (the mock's
    // import is at 46, its reset at 0).
    client.import(MapFormat::Bt, &[1, 2, 3]).await.unwrap();
    assert_eq!(client.read_floor(), 46);
    client.reset(None).await.unwrap();
    assert_eq!(client.read_floor(), 46);

    // A caller raises it with a version learnt elsewhere; it never goes down; clones share it.
    let planner = client.clone();
    assert_eq!(planner.raise_read_floor(100), 100);
    assert_eq!(planner.raise_read_floor(50), 100);
    assert_eq!(client.read_floor(), 100);
    reads(client.clone()).await;
    assert_eq!(taken(&mock), all(100));
    // A client of its own does not share it.
    let fresh = MapClient::connect(client.url()).await.unwrap();
    assert_eq!(fresh.read_floor(), 0);
}

#[tokio::test]
async fn info_carries_the_replication_state() {
    let (client, _) = start(State::default()).await;
    assert_eq!(client.info().await.unwrap().replication, None);
    let info = canopy_client::MapInfo::try_from(pb::MapInfo {
        replication: Some(pb::Replication {
            map: "yard".into(),
            stream: "CANOPY_yard".into(),
            log_last_sequence: 9,
            lag: 2,
            snapshot_lease: true,
        }),
        ..info(7)
    })
    .unwrap();
    assert_eq!(
        info.replication,
        Some(Replication {
            map: "yard".into(),
            stream: "CANOPY_yard".into(),
            log_last_sequence: 9,
            lag: 2,
            snapshot_lease: SnapshotLease::Held,
        })
    );
}

/// A TCP proxy on 127.0.0.1:0 in front of `upstream`, whose connections `cut` drops at once
/// (as a killed server's would go), refusing new ones from then on.
struct Proxy {
    url: String,
    tasks: Arc<Mutex<Vec<tokio::task::JoinHandle<()>>>>,
}

impl Proxy {
    async fn start(upstream: &str) -> Proxy {
        let upstream = upstream.trim_start_matches("http://").to_owned();
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let url = format!("http://{}", listener.local_addr().unwrap());
        let tasks: Arc<Mutex<Vec<tokio::task::JoinHandle<()>>>> = Arc::default();
        let registry = tasks.clone();
        let accept = tokio::spawn(async move {
            while let Ok((mut inbound, _)) = listener.accept().await {
                let upstream = upstream.clone();
                let pipe = tokio::spawn(async move {
                    if let Ok(mut outbound) = tokio::net::TcpStream::connect(upstream).await {
                        let _ = tokio::io::copy_bidirectional(&mut inbound, &mut outbound).await;
                    }
                });
                registry.lock().unwrap().push(pipe);
            }
        });
        tasks.lock().unwrap().push(accept);
        Proxy { url, tasks }
    }

    /// Drops every connection and the listener.
    fn cut(&self) {
        for task in self.tasks.lock().unwrap().drain(..) {
            task.abort();
        }
    }
}

#[tokio::test]
async fn ingest_goes_on_at_the_next_server_when_the_connection_breaks() {
    let first = Arc::new(State {
        ack_delay: Duration::from_millis(2),
        ..State::default()
    });
    let second = Arc::new(State::default());
    let proxy = Proxy::start(&serve(first.clone()).await).await;
    let second_url = serve(second.clone()).await;
    let client = MapClient::connect_any(
        &[proxy.url.as_str(), &second_url],
        &ConnectOptions::default(),
    )
    .await
    .unwrap();
    let observer = client.clone();
    let mut seen = Vec::new();
    let summary = client
        .ingest(ok_frames(frames(30, 2)), &IngestOptions::default(), |ack| {
            seen.push((ack.sequence, observer.url().to_owned()));
            if ack.sequence == 9 {
                // The first server "dies" with frames in flight and acks on the wire.
                proxy.cut();
            }
        })
        .await
        .unwrap();
    assert_eq!(summary.frames, 30);
    let sequences: Vec<u64> = seen.iter().map(|(s, _)| *s).collect();
    assert_eq!(
        sequences,
        (0..30).collect::<Vec<_>>(),
        "each frame acked once"
    );
    // The frames acknowledged through the first server, then the rest through the second,
    // which got exactly those, from the first one not acknowledged.
    let k = seen.iter().take_while(|(_, url)| *url == proxy.url).count() as u64;
    assert!(k >= 10, "{k}");
    assert!(seen[k as usize..].iter().all(|(_, url)| *url == second_url));
    assert_eq!(second.sequences(), (k..30).collect::<Vec<_>>());
}

/// A clear raises the read floor to its version; a projection reads at the floor, and a
/// grid value other than -1, 0 or 100 is a bad response naming the cell.
#[tokio::test]
async fn clear_box_raises_the_floor_and_a_bad_grid_is_refused() {
    let (client, mock) = start(State::default()).await;
    let cleared = client
        .clear_box(
            [0.0; 3],
            [1.0; 3],
            canopy_client::map_client::ClearTo::Unknown,
        )
        .await
        .unwrap();
    assert_eq!((cleared.value, cleared.map_version), (8, 47));
    assert_eq!(client.read_floor(), 47);
    let e = client.project(0.0, 1.0).await.unwrap_err();
    assert!(
        matches!(&e, ClientError::BadResponse { rpc: "ProjectMap", reason } if reason.contains("cells[1] is 7")),
        "{e}"
    );
    assert_eq!(
        mock.min_versions.lock().unwrap().last(),
        Some(&("ProjectMap", 47))
    );
}
