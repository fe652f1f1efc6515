//! The gRPC service end to end: a real server on 127.0.0.1:0 in this process, the generated
//! client over loopback, the real recordings. Every map the service builds is checked
//! against the engine fed the same frames in the same order, byte for byte in `.ot`.

use std::collections::BTreeSet;
use std::future::Future;
use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

use canopy_client::recording::{self, Pose};
use canopy_proto::v1 as pb;
use canopy_proto::v1::map_service_client::MapServiceClient;
use canopy_server::map::{InsertMode, OccupancyMap, RayWalk, Scan};
use canopy_server::service::{serve, ServeError, ServiceConfig};
use canopy_tests::data_dir;
use tokio::sync::{mpsc, oneshot};
use tokio::task::JoinHandle;
use tokio_stream::wrappers::ReceiverStream;
use tonic::transport::Channel;
use tonic::{Code, Response, Status, Streaming};

/// No test may take longer (debug builds included).
const TEST_LIMIT: Duration = Duration::from_secs(300);
const MESSAGE_LIMIT: usize = 64 << 20;

pub(crate) async fn bounded<T>(f: impl Future<Output = T>) -> T {
    tokio::time::timeout(TEST_LIMIT, f)
        .await
        .expect("test exceeded its time limit")
}

/// An in-process server on an ephemeral port.
pub(crate) struct Server {
    pub(crate) addr: SocketAddr,
    stop: Option<oneshot::Sender<()>>,
    task: JoinHandle<Result<(), ServeError>>,
}

impl Server {
    pub(crate) async fn start(config: ServiceConfig) -> Server {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = listener.local_addr().unwrap();
        let (stop, stopped) = oneshot::channel();
        let task = tokio::spawn(serve(listener, config, async {
            let _ = stopped.await;
        }));
        Server {
            addr,
            stop: Some(stop),
            task,
        }
    }

    pub(crate) async fn channel(&self) -> Channel {
        tonic::transport::Endpoint::from_shared(format!("http://{}", self.addr))
            .unwrap()
            .connect()
            .await
            .unwrap()
    }

    pub(crate) async fn client(&self) -> MapServiceClient<Channel> {
        MapServiceClient::new(self.channel().await)
            .max_decoding_message_size(MESSAGE_LIMIT)
            .max_encoding_message_size(MESSAGE_LIMIT)
    }

    /// Asks the server to stop and waits until it has.
    pub(crate) async fn stop(mut self) {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
        self.task.await.unwrap().unwrap();
    }
}

/// Runs `test` within the time limit on a fresh in-process server, its configuration the
/// default changed by `configure`, with a client of it; then stops the server.
pub(crate) async fn on_server(
    configure: impl FnOnce(&mut ServiceConfig),
    test: impl AsyncFnOnce(&Server, MapServiceClient<Channel>),
) {
    bounded(async {
        let mut config = ServiceConfig::default();
        configure(&mut config);
        let server = Server::start(config).await;
        test(&server, server.client().await).await;
        server.stop().await;
    })
    .await;
}

fn pack(points: &[[f32; 3]]) -> Vec<u8> {
    points
        .iter()
        .flat_map(|p| p.iter().flat_map(|c| c.to_le_bytes()))
        .collect()
}

fn unpack(bytes: &[u8]) -> Vec<[f32; 3]> {
    bytes
        .chunks_exact(12)
        .map(|c| {
            let f = |o: usize| f32::from_le_bytes(c[o..o + 4].try_into().unwrap());
            [f(0), f(4), f(8)]
        })
        .collect()
}

pub(crate) fn v3(p: [f64; 3]) -> pb::Vec3 {
    pb::Vec3 {
        x: p[0],
        y: p[1],
        z: p[2],
    }
}

fn v3f(p: [f32; 3]) -> pb::Vec3 {
    v3(p.map(f64::from))
}

pub(crate) fn world_frame(
    sensor: &str,
    sequence: u64,
    origin: [f32; 3],
    points: &[[f32; 3]],
) -> pb::Frame {
    pb::Frame {
        sensor_id: sensor.into(),
        sequence,
        timestamp_s: 0.0,
        frame: Some(pb::frame::Frame::OriginWorldM(v3f(origin))),
        points_xyz_f32: pack(points),
        max_range_m: None,
        idempotency_key: None,
    }
}

fn sensor_frame(sensor: &str, sequence: u64, pose: &Pose, points: &[[f32; 3]]) -> pb::Frame {
    let [w, x, y, z] = pose.rotation_wxyz.map(f64::from);
    pb::Frame {
        sensor_id: sensor.into(),
        sequence,
        timestamp_s: 0.0,
        frame: Some(pb::frame::Frame::SensorToWorld(pb::Pose {
            translation_m: Some(v3f(pose.translation_m)),
            rotation: Some(pb::Quaternion { w, x, y, z }),
        })),
        points_xyz_f32: pack(points),
        max_range_m: None,
        idempotency_key: None,
    }
}

/// What the service should do with a frame, done by the engine directly.
fn apply(map: &mut OccupancyMap, f: &pb::Frame) {
    let points = unpack(&f.points_xyz_f32);
    let f32x3 = |v: &pb::Vec3| [v.x as f32, v.y as f32, v.z as f32];
    let scan = match f.frame.as_ref().unwrap() {
        pb::frame::Frame::OriginWorldM(o) => Scan::world(points, f32x3(o)),
        pb::frame::Frame::SensorToWorld(p) => {
            let q = p.rotation.unwrap();
            Scan::sensor(
                points,
                f32x3(&p.translation_m.unwrap()),
                [q.w as f32, q.x as f32, q.y as f32, q.z as f32],
            )
        }
    };
    map.insert_scan(&scan, InsertMode::fastest()).unwrap();
}

/// The recording's frames, each cut into `parts` frames of consecutive points; the parts
/// alternate between sensor-frame points with a pose and world-frame points with an origin.
pub(crate) fn recording_frames(name: &str, sensor: &str, parts: usize) -> Vec<pb::Frame> {
    let path = data_dir().join(name).join("scans.graph");
    let mut out = Vec::new();
    for frame in recording::open(&path).unwrap() {
        let frame = frame.unwrap();
        let world = frame.points_world();
        let n = frame.points_sensor.len().div_ceil(parts);
        for (i, range) in (0..frame.points_sensor.len())
            .step_by(n)
            .map(|s| s..(s + n).min(frame.points_sensor.len()))
            .enumerate()
        {
            let seq = out.len() as u64;
            out.push(if i % 2 == 0 {
                sensor_frame(sensor, seq, &frame.pose, &frame.points_sensor[range])
            } else {
                world_frame(sensor, seq, frame.origin_world(), &world[range])
            });
        }
    }
    out
}

/// QueryBoxes of `boxes`, answered.
pub(crate) async fn query_boxes(
    client: &mut MapServiceClient<Channel>,
    boxes: Vec<pb::Box>,
) -> pb::QueryBoxesResponse {
    client
        .query_boxes(pb::QueryBoxesRequest {
            boxes,
            min_map_version: 0,
        })
        .await
        .unwrap()
        .into_inner()
}

/// Tries `attempt` up to 100 times, `pause` apart, until it is accepted (gives `Some`);
/// fails the test with `failure` otherwise.
pub(crate) async fn until_accepted<T>(
    pause: Duration,
    failure: &str,
    mut attempt: impl AsyncFnMut() -> Option<T>,
) -> T {
    for _ in 0..100 {
        if let Some(accepted) = attempt().await {
            return accepted;
        }
        tokio::time::sleep(pause).await;
    }
    panic!("{failure}");
}

/// The first message of a stream call that may be refused for want of a slot: `None`
/// where it was refused, which must be with `ResourceExhausted`.
pub(crate) async fn first_if_accepted<T>(
    call: Result<Response<Streaming<T>>, Status>,
) -> Option<T> {
    match call {
        Ok(r) => Some(r.into_inner().message().await.unwrap().unwrap()),
        Err(e) => {
            assert_eq!(e.code(), Code::ResourceExhausted, "{e}");
            None
        }
    }
}

/// An ingest stream left open: the sender of its frames (`queue` of them buffered) and its
/// acknowledgements.
pub(crate) async fn open_ingest(
    client: &mut MapServiceClient<Channel>,
    queue: usize,
) -> (mpsc::Sender<pb::Frame>, Streaming<pb::FrameAck>) {
    let (tx, rx) = mpsc::channel(queue);
    let acks = client
        .ingest_scans(ReceiverStream::new(rx))
        .await
        .unwrap()
        .into_inner();
    (tx, acks)
}

/// Streams the frames on one call; the acknowledgements, then the status that ended the
/// stream if it was not OK.
pub(crate) async fn ingest(
    client: &mut MapServiceClient<Channel>,
    frames: Vec<pb::Frame>,
) -> (Vec<pb::FrameAck>, Option<Status>) {
    let mut acks = Vec::new();
    let mut stream = match client.ingest_scans(tokio_stream::iter(frames)).await {
        Ok(r) => r.into_inner(),
        Err(s) => return (acks, Some(s)),
    };
    loop {
        match stream.message().await {
            Ok(Some(ack)) => acks.push(ack),
            Ok(None) => return (acks, None),
            Err(s) => return (acks, Some(s)),
        }
    }
}

async fn export(client: &mut MapServiceClient<Channel>, format: pb::MapFormat) -> Vec<u8> {
    let mut chunks = client
        .export_map(pb::ExportMapRequest {
            window_centre_m: None,
            min_map_version: 0,
            format: format.into(),
        })
        .await
        .unwrap()
        .into_inner();
    let mut bytes = Vec::new();
    while let Some(c) = chunks.message().await.unwrap() {
        bytes.extend_from_slice(&c.data);
    }
    bytes
}

/// The map as OctoMap's `.ot` bytes (shared by the e2e modules).
pub(crate) fn ot(map: &OccupancyMap) -> Vec<u8> {
    let mut b = Vec::new();
    map.write_ot(&mut b).unwrap();
    b
}

/// The map as OctoMap's `.bt` bytes.
pub(crate) fn bt(map: &OccupancyMap) -> Vec<u8> {
    let mut b = Vec::new();
    map.write_bt(&mut b).unwrap();
    b
}

async fn info(client: &mut MapServiceClient<Channel>) -> pb::MapInfo {
    client
        .get_map_info(pb::GetMapInfoRequest {
            min_map_version: 0,
            exact_statistics: true,
        })
        .await
        .unwrap()
        .into_inner()
}

/// A fixed pseudo-random sequence (64-bit LCG), for reproducible query boxes.
struct Lcg(u64);

impl Lcg {
    fn unit(&mut self) -> f64 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (self.0 >> 11) as f64 / (1u64 << 53) as f64
    }

    /// A cube of edge 0.2 to 2 m centred within 10 m of (0, 0, 0.5).
    fn cube(&mut self) -> pb::Box {
        let c = [
            self.unit() * 20.0 - 10.0,
            self.unit() * 20.0 - 10.0,
            self.unit() * 4.0 - 1.5,
        ];
        let h = 0.1 + self.unit() * 0.9;
        pb::Box {
            min_m: Some(v3(c.map(|x| x - h))),
            max_m: Some(v3(c.map(|x| x + h))),
        }
    }
}

fn occupancy(s: canopy_server::map::BoxState) -> i32 {
    use canopy_server::map::BoxState;
    match s {
        BoxState::Occupied => pb::Occupancy::Occupied,
        BoxState::Unknown => pb::Occupancy::Unknown,
        BoxState::Free => pb::Occupancy::Free,
    }
    .into()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn serial_ingest_matches_engine() {
    bounded(async {
        let server = Server::start(ServiceConfig::default()).await;
        let mut client = server.client().await;
        let frames = recording_frames("velodyne_vlp16", "vlp16", 8);
        let (acks, end) = ingest(&mut client, frames.clone()).await;
        assert!(end.is_none(), "ingest failed: {end:?}");
        assert_eq!(acks.len(), frames.len());
        let mut engine = OccupancyMap::new(0.1).unwrap();
        for (i, (ack, f)) in acks.iter().zip(&frames).enumerate() {
            assert_eq!(
                (ack.sensor_id.as_str(), ack.sequence),
                ("vlp16", f.sequence)
            );
            assert_eq!(
                ack.map_version,
                i as u64 + 1,
                "one version per frame, in order"
            );
            assert_eq!(
                ack.points_used + ack.points_skipped,
                f.points_xyz_f32.len() as u64 / 12
            );
            apply(&mut engine, f);
        }
        assert_eq!(export(&mut client, pb::MapFormat::Ot).await, ot(&engine));
        assert_eq!(export(&mut client, pb::MapFormat::Bt).await, bt(&engine));

        // The whole rotation in one world-frame frame gives the map OctoMap builds (the
        // parity tests check that map against graph2tree).
        let path = data_dir().join("velodyne_vlp16").join("scans.graph");
        let rec = recording::open(&path).unwrap().next().unwrap().unwrap();
        client
            .reset_map(pb::ResetMapRequest { resolution_m: 0.0 })
            .await
            .unwrap();
        let whole = world_frame("vlp16", 0, rec.origin_world(), &rec.points_world());
        let (acks, end) = ingest(&mut client, vec![whole]).await;
        assert!(end.is_none() && acks.len() == 1, "{end:?}");
        let mut parity = OccupancyMap::new(0.1).unwrap();
        let scan = Scan::world(rec.points_world(), rec.origin_world());
        parity.insert_scan(&scan, InsertMode::fastest()).unwrap();
        assert_eq!(export(&mut client, pb::MapFormat::Ot).await, ot(&parity));

        // Queries answer as the engine does.
        let mut rng = Lcg(3);
        let boxes: Vec<pb::Box> = (0..200).map(|_| rng.cube()).collect();
        let got = query_boxes(&mut client, boxes.clone()).await;
        let want: Vec<i32> = boxes
            .iter()
            .map(|b| {
                let (lo, hi) = (b.min_m.unwrap(), b.max_m.unwrap());
                occupancy(
                    parity
                        .query_box([lo.x, lo.y, lo.z], [hi.x, hi.y, hi.z])
                        .unwrap(),
                )
            })
            .collect();
        assert_eq!(got.states, want);
        assert!(
            want.iter().collect::<BTreeSet<_>>().len() == 3,
            "boxes of every state"
        );
        let probes: Vec<[f32; 3]> = rec.points_world().into_iter().step_by(97).collect();
        let got = client
            .query_points(pb::QueryPointsRequest {
                min_map_version: 0,
                points_world_m: probes.iter().map(|&p| v3f(p)).collect(),
            })
            .await
            .unwrap()
            .into_inner();
        for (p, s) in probes.iter().zip(&got.points) {
            let l = parity.logodds_at(p.map(f64::from)).unwrap();
            assert_eq!(l.unwrap_or(0.0), s.logodds, "point {p:?}");
            assert_eq!(s.state, pb::Occupancy::Occupied as i32, "end point {p:?}");
        }
        let rays = client
            .cast_rays(pb::CastRaysRequest {
                min_map_version: 0,
                rays: probes
                    .iter()
                    .map(|&p| pb::Ray {
                        origin_world_m: Some(v3f(rec.origin_world())),
                        direction_world: Some(v3f([
                            p[0] - rec.origin_world()[0],
                            p[1] - rec.origin_world()[1],
                            p[2] - rec.origin_world()[2],
                        ])),
                        max_range_m: 200.0,
                        ignore_unknown: false,
                    })
                    .collect(),
            })
            .await
            .unwrap()
            .into_inner();
        let occupied = rays
            .results
            .iter()
            .filter(|r| r.kind == pb::ray_result::Kind::Occupied as i32)
            .count();
        assert!(occupied * 2 > probes.len(), "most rays to end points hit");

        // Leaves: the engine's, filtered, over the map's bounds.
        let i = info(&mut client).await;
        let stats = parity.stats();
        assert_eq!((i.nodes, i.leaves), (stats.nodes, stats.leaves));
        assert_eq!(i.frames_ingested, 1);
        let whole_box = i.bounds_world.unwrap();
        let mut leaves = client
            .stream_leaves(pb::StreamLeavesRequest {
                min_map_version: 0,
                r#box: Some(whole_box),
                include_free: false,
                include_occupied: true,
                max_depth: 0,
                batch_size: 1000,
            })
            .await
            .unwrap()
            .into_inner();
        let mut streamed = 0;
        while let Some(batch) = leaves.message().await.unwrap() {
            assert!(batch.leaves.len() <= 1000);
            assert!(batch.leaves.iter().all(|l| l.occupied));
            streamed += batch.leaves.len();
        }
        assert_eq!(streamed as u64, stats.occupied_leaves);
        server.stop().await;
    })
    .await;
}

/// A server told to walk rays one at a time, four or eight at a time (`--ray-walk`) serves
/// the engine's map, for sensor-frame and world-frame frames, and its metrics say that walk
/// walked every frame. A walk the CPU lacks is refused by `serve` (and reported as skipped).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_ray_walk_serves_the_engines_map() {
    bounded(async {
        let frames = recording_frames("velodyne_vlp16", "vlp16", 4);
        let mut engine = OccupancyMap::new(0.1).unwrap();
        for f in &frames {
            apply(&mut engine, f);
        }
        for ray_walk in RayWalk::ALL {
            if !ray_walk.available() {
                let config = ServiceConfig {
                    ray_walk,
                    ..ServiceConfig::default()
                };
                let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
                let refused = serve(listener, config, async {}).await;
                assert!(
                    refused
                        .as_ref()
                        .is_err_and(|e| e.to_string().contains(ray_walk.name())),
                    "{ray_walk}: {refused:?}"
                );
                eprintln!(
                    "every_ray_walk_serves_the_engines_map: SKIPPED {ray_walk}: this CPU lacks it"
                );
                continue;
            }
            let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
            let metrics_addr = listener.local_addr().unwrap();
            let server = Server::start(ServiceConfig {
                ray_walk,
                metrics_listener: Some(Arc::new(listener)),
                ..ServiceConfig::default()
            })
            .await;
            let mut client = server.client().await;
            let (acks, end) = ingest(&mut client, frames.clone()).await;
            assert!(
                end.is_none() && acks.len() == frames.len(),
                "{ray_walk:?}: {end:?}"
            );
            let (_, body) = crate::metrics::get(metrics_addr, "/metrics").await;
            let walked = crate::metrics::samples(&body);
            for walk in RayWalk::ALL {
                let n = walked[&format!("canopy_frames_walked_total{{walk=\"{walk}\"}}")];
                let expected = if walk == ray_walk { frames.len() } else { 0 };
                assert_eq!(
                    n, expected as f64,
                    "asked for {ray_walk}: {n} frames by {walk}"
                );
            }
            assert!(
                export(&mut client, pb::MapFormat::Ot).await == ot(&engine),
                "{ray_walk:?}: the served map differs from the engine's"
            );
            server.stop().await;
        }
    })
    .await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn concurrent_ingest_matches_engine_in_ack_order() {
    bounded(async {
        let server = Server::start(ServiceConfig::default()).await;
        let a = recording_frames("velodyne_vlp16", "vlp16", 8);
        let b = recording_frames("octomap_scan", "octomap", 8);
        let (mut ca, mut cb, mut cq) = (
            server.client().await,
            server.client().await,
            server.client().await,
        );
        let (done_tx, mut done_rx) = tokio::sync::watch::channel(false);
        let reader = tokio::spawn(async move {
            let mut rng = Lcg(11);
            let mut last = 0;
            let mut reads = 0;
            loop {
                let boxes: Vec<pb::Box> = (0..100).map(|_| rng.cube()).collect();
                let r = query_boxes(&mut cq, boxes).await;
                assert_eq!(r.states.len(), 100);
                assert!(r.map_version >= last, "versions never go back");
                last = r.map_version;
                reads += 1;
                if *done_rx.borrow_and_update() {
                    return reads;
                }
            }
        });
        let (fa, fb) = (a.clone(), b.clone());
        let wa = tokio::spawn(async move { ingest(&mut ca, fa).await });
        let wb = tokio::spawn(async move { ingest(&mut cb, fb).await });
        let (acks_a, end_a) = wa.await.unwrap();
        let (acks_b, end_b) = wb.await.unwrap();
        done_tx.send(true).unwrap();
        let reads = reader.await.unwrap();
        assert!(end_a.is_none() && end_b.is_none(), "{end_a:?} {end_b:?}");
        assert_eq!((acks_a.len(), acks_b.len()), (a.len(), b.len()));
        for acks in [&acks_a, &acks_b] {
            assert!(
                acks.windows(2).all(|w| w[0].map_version < w[1].map_version),
                "a stream's frames are applied in order"
            );
        }
        // Every applied frame has its own version: replay in that order.
        let mut order: Vec<(u64, &pb::Frame)> = acks_a
            .iter()
            .zip(&a)
            .chain(acks_b.iter().zip(&b))
            .map(|(ack, f)| {
                assert_eq!(ack.sequence, f.sequence);
                (ack.map_version, f)
            })
            .collect();
        order.sort_by_key(|&(v, _)| v);
        let versions: Vec<u64> = order.iter().map(|&(v, _)| v).collect();
        assert_eq!(
            versions,
            (1..=(a.len() + b.len()) as u64).collect::<Vec<_>>()
        );
        let interleaved = order
            .windows(2)
            .filter(|w| w[0].1.sensor_id != w[1].1.sensor_id)
            .count();
        println!(
            "{reads} query batches during ingest; sensor switches in apply order: {interleaved}"
        );
        let mut client = server.client().await;
        assert_served_map_is_engines(&mut client, &order).await;
        assert_eq!(info(&mut client).await.frames_ingested, order.len() as u64);
        server.stop().await;
    })
    .await;
}

/// The served map, exported as `.ot`, must be the engine's fed the frames in this order.
async fn assert_served_map_is_engines(
    client: &mut MapServiceClient<Channel>,
    order: &[(u64, &pb::Frame)],
) {
    let mut engine = OccupancyMap::new(0.1).unwrap();
    for (_, f) in order {
        apply(&mut engine, f);
    }
    assert!(
        export(client, pb::MapFormat::Ot).await == ot(&engine),
        "the service's map differs from the engine's fed the frames in ack order"
    );
}

/// Two writers replay the VLP-16 rotation over and over, as `canopy load` does; every
/// other frame of the second has its points drawn in to 60 % of their range, so its hits
/// fall in space the first writer's frames have made free. Once that space is saturated,
/// each frame's unchanged bricks are set aside before the write lock, often against a map
/// the other writer changes before the frame is applied: the map must still be the
/// engine's fed the frames in acknowledgement order.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_rotation_replayed_by_two_writers_matches_engine_in_ack_order() {
    bounded(async {
        let server = Server::start(ServiceConfig::default()).await;
        let rotation = recording_frames("velodyne_vlp16", "vlp16", 1).remove(0);
        let mut near = rotation.clone();
        near.points_xyz_f32 = pack(
            &unpack(&rotation.points_xyz_f32)
                .iter()
                .map(|p| p.map(|c| c * 0.6))
                .collect::<Vec<_>>(),
        );
        let replay = |sensor: &str, other: &pb::Frame| -> Vec<pb::Frame> {
            (0..16u64)
                .map(|i| {
                    let mut f = if i % 2 == 1 { other } else { &rotation }.clone();
                    f.sensor_id = sensor.to_string();
                    f.sequence = i;
                    f
                })
                .collect()
        };
        let (a, b) = (replay("a", &rotation), replay("b", &near));
        let (mut ca, mut cb) = (server.client().await, server.client().await);
        let (fa, fb) = (a.clone(), b.clone());
        let wa = tokio::spawn(async move { ingest(&mut ca, fa).await });
        let wb = tokio::spawn(async move { ingest(&mut cb, fb).await });
        let (acks_a, end_a) = wa.await.unwrap();
        let (acks_b, end_b) = wb.await.unwrap();
        assert!(end_a.is_none() && end_b.is_none(), "{end_a:?} {end_b:?}");
        let mut order: Vec<(u64, &pb::Frame)> = acks_a
            .iter()
            .zip(&a)
            .chain(acks_b.iter().zip(&b))
            .map(|(ack, f)| (ack.map_version, f))
            .collect();
        order.sort_by_key(|&(v, _)| v);
        assert_served_map_is_engines(&mut server.client().await, &order).await;
        server.stop().await;
    })
    .await;
}

/// Frame `k` of the consistency test: rays in the horizontal plane z = 0.05 + 0.4 k m, so
/// each frame touches its own voxel layer only; the returned probes are end points, which
/// the frame makes occupied (a hit beats a miss within a scan) and which are unknown
/// before it.
fn layer_frame(k: usize, points: usize) -> (pb::Frame, Vec<pb::Vec3>) {
    let z = 0.05 + 0.4 * k as f32;
    let pts: Vec<[f32; 3]> = (0..points)
        .map(|i| {
            let a = i as f32 / points as f32 * std::f32::consts::TAU;
            let r = 2.0 + (i % 37) as f32 * 0.1;
            [r * a.cos(), r * a.sin(), z]
        })
        .collect();
    let probes = pts.iter().step_by(points / 64).map(|&p| v3f(p)).collect();
    (world_frame("layers", k as u64, [0.0, 0.0, z], &pts), probes)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn readers_never_see_a_partly_applied_frame() {
    bounded(async {
        const FRAMES: usize = 24;
        let server = Server::start(ServiceConfig::default()).await;
        let (frames, probes): (Vec<_>, Vec<_>) =
            (0..FRAMES).map(|k| layer_frame(k, 20_000)).unzip();
        let per_frame = probes[0].len();
        let all: Vec<pb::Vec3> = probes.concat();
        let (done_tx, done_rx) = tokio::sync::watch::channel(false);
        let mut readers = Vec::new();
        for _ in 0..2 {
            let mut c = server.client().await;
            let all = all.clone();
            let mut done = done_rx.clone();
            readers.push(tokio::spawn(async move {
                let mut versions = BTreeSet::new();
                loop {
                    let finished = *done.borrow_and_update();
                    let r = c
                        .query_points(pb::QueryPointsRequest {
                            min_map_version: 0,
                            points_world_m: all.clone(),
                        })
                        .await
                        .unwrap()
                        .into_inner();
                    // One writer, starting from version 0: version v means frames 0..v.
                    let applied = r.map_version as usize;
                    for (k, states) in r.points.chunks(per_frame).enumerate() {
                        let occupied = states
                            .iter()
                            .filter(|s| s.state == pb::Occupancy::Occupied as i32)
                            .count();
                        let unknown = states
                            .iter()
                            .filter(|s| s.state == pb::Occupancy::Unknown as i32)
                            .count();
                        let want = if k < applied {
                            (per_frame, 0)
                        } else {
                            (0, per_frame)
                        };
                        assert_eq!(
                            (occupied, unknown),
                            want,
                            "frame {k} at map version {}: {occupied} of {per_frame} probes \
                             occupied, {unknown} unknown",
                            r.map_version
                        );
                    }
                    versions.insert(r.map_version);
                    if finished {
                        return versions;
                    }
                }
            }));
        }
        let mut writer = server.client().await;
        let (acks, end) = ingest(&mut writer, frames).await;
        assert!(end.is_none() && acks.len() == FRAMES, "{end:?}");
        done_tx.send(true).unwrap();
        for r in readers {
            let versions = r.await.unwrap();
            println!("a reader saw {} distinct map versions", versions.len());
            assert!(
                versions.contains(&(FRAMES as u64)),
                "the final version is seen"
            );
        }
        server.stop().await;
    })
    .await;
}

pub(crate) fn expect_status(end: Option<Status>, code: Code, needles: &[&str]) {
    let s = end.unwrap_or_else(|| panic!("expected {code:?} with {needles:?}, got OK"));
    assert_eq!(s.code(), code, "{}", s.message());
    for n in needles {
        assert!(s.message().contains(n), "{:?} lacks {n:?}", s.message());
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_input_is_rejected_naming_the_field() {
    bounded(async {
        let server = Server::start(ServiceConfig {
            max_points_per_frame: 1000,
            ..ServiceConfig::default()
        })
        .await;
        // A well-behaved client streaming alongside the bad ones, one frame per case.
        let mut good = server.client().await;
        let (good_tx, mut good_acks) = open_ingest(&mut good, 1).await;
        let (_, probes) = layer_frame(0, 640);
        let ok_points: Vec<[f32; 3]> = (0..100)
            .map(|i| [1.0 + i as f32 * 0.01, 0.5, 0.5])
            .collect();
        let ok = |seq| world_frame("bad", seq, [0.0; 3], &ok_points);
        let with_points = |points: Vec<u8>| pb::Frame {
            points_xyz_f32: points,
            ..ok(1)
        };
        let pose = |w: f64, x: f64| pb::Frame {
            frame: Some(pb::frame::Frame::SensorToWorld(pb::Pose {
                translation_m: Some(v3([0.0; 3])),
                rotation: Some(pb::Quaternion {
                    w,
                    x,
                    y: 0.0,
                    z: 0.0,
                }),
            })),
            ..ok(1)
        };
        let cases: Vec<(&str, pb::Frame, Code, &str)> = vec![
            (
                "NaN point",
                with_points(pack(&[[0.0, f32::NAN, 0.0]])),
                Code::InvalidArgument,
                "frame.points_xyz_f32: point 0 has a non-finite coordinate (y = NaN)",
            ),
            (
                "infinite point",
                with_points(pack(&[[1.0; 3], [f32::INFINITY, 0.0, 0.0]])),
                Code::InvalidArgument,
                "frame.points_xyz_f32: point 1 has a non-finite coordinate (x = inf)",
            ),
            (
                "empty frame",
                with_points(Vec::new()),
                Code::InvalidArgument,
                "frame.points_xyz_f32: empty frame",
            ),
            (
                "13 bytes",
                with_points(vec![0; 13]),
                Code::InvalidArgument,
                "frame.points_xyz_f32: length 13 is not a multiple of 12",
            ),
            (
                "long quaternion",
                pose(1.01, 0.0),
                Code::InvalidArgument,
                "frame.sensor_to_world.rotation: not a unit quaternion",
            ),
            (
                "NaN quaternion",
                pose(1.0, f64::NAN),
                Code::InvalidArgument,
                "frame.sensor_to_world.rotation.x: must be finite",
            ),
            (
                "over the point cap",
                with_points(pack(&vec![[1.0; 3]; 1001])),
                Code::ResourceExhausted,
                "frame.points_xyz_f32: 1001 points exceed the limit of 1000",
            ),
            (
                "negative max range",
                pb::Frame {
                    max_range_m: Some(-1.0),
                    ..ok(1)
                },
                Code::InvalidArgument,
                "frame.max_range_m",
            ),
            (
                "no frame of reference",
                pb::Frame {
                    frame: None,
                    ..ok(1)
                },
                Code::InvalidArgument,
                "frame.frame: missing",
            ),
            (
                "NaN origin",
                pb::Frame {
                    frame: Some(pb::frame::Frame::OriginWorldM(v3([0.0, 0.0, f64::NAN]))),
                    ..ok(1)
                },
                Code::InvalidArgument,
                "frame.origin_world_m.z",
            ),
        ];
        let mut bad = server.client().await;
        let mut other = server.client().await;
        for (i, (name, frame, code, needle)) in cases.into_iter().enumerate() {
            let before = info(&mut other).await.frames_ingested;
            let (acks, end) = ingest(&mut bad, vec![ok(0), frame, ok(2)]).await;
            assert_eq!(
                acks.len(),
                1,
                "{name}: the frame before the bad one is acknowledged"
            );
            expect_status(end, code, &[needle, "frame sequence 1"]);
            // The earlier frame stays applied; the others keep being served.
            assert_eq!(info(&mut other).await.frames_ingested, before + 1, "{name}");
            good_tx.send(ok(i as u64)).await.unwrap();
            let ack = good_acks.message().await.unwrap().unwrap();
            assert_eq!(ack.sequence, i as u64, "{name}");
        }

        // Unary calls.
        let b = |lo: [f64; 3], hi: [f64; 3]| pb::Box {
            min_m: Some(v3(lo)),
            max_m: Some(v3(hi)),
        };
        let e = bad
            .query_boxes(pb::QueryBoxesRequest {
                min_map_version: 0,
                boxes: vec![b([0.0; 3], [1.0; 3]), b([0.0, 1.0, 0.0], [1.0, 0.0, 1.0])],
            })
            .await
            .err();
        expect_status(e, Code::InvalidArgument, &["boxes[1]: inverted on axis y"]);
        let e = bad
            .query_boxes(pb::QueryBoxesRequest {
                min_map_version: 0,
                boxes: vec![pb::Box {
                    min_m: None,
                    max_m: Some(v3([1.0; 3])),
                }],
            })
            .await
            .err();
        expect_status(e, Code::InvalidArgument, &["boxes[0].min_m: missing"]);
        let mut nan_probe = probes.clone();
        nan_probe[3].x = f64::NAN;
        let e = bad
            .query_points(pb::QueryPointsRequest {
                min_map_version: 0,
                points_world_m: nan_probe,
            })
            .await
            .err();
        expect_status(
            e,
            Code::InvalidArgument,
            &["points_world_m[3].x: must be finite"],
        );
        let e = bad
            .cast_rays(pb::CastRaysRequest {
                min_map_version: 0,
                rays: vec![pb::Ray {
                    origin_world_m: Some(v3([0.0; 3])),
                    direction_world: Some(v3([0.0; 3])),
                    max_range_m: 5.0,
                    ignore_unknown: false,
                }],
            })
            .await
            .err();
        expect_status(
            e,
            Code::InvalidArgument,
            &["rays[0].direction_world: must be non-zero"],
        );
        for (format, needle) in [
            (7, "format: unknown MapFormat value 7"),
            (0, "format: MAP_FORMAT_UNSPECIFIED"),
        ] {
            let e = bad.export_map(whole_map(format)).await.err();
            expect_status(e, Code::InvalidArgument, &[needle]);
        }
        let e = bad
            .import_map(tokio_stream::iter(vec![pb::FileChunk {
                window: None,
                format: 9,
                data: vec![1, 2, 3],
            }]))
            .await
            .err();
        expect_status(
            e,
            Code::InvalidArgument,
            &["chunks[0].format: unknown MapFormat value 9"],
        );
        let e = bad
            .stream_leaves(pb::StreamLeavesRequest {
                min_map_version: 0,
                r#box: Some(b([0.0; 3], [1.0; 3])),
                include_free: false,
                include_occupied: false,
                max_depth: 0,
                batch_size: 0,
            })
            .await
            .err();
        expect_status(e, Code::InvalidArgument, &["include_free"]);
        let e = bad
            .stream_leaves(pb::StreamLeavesRequest {
                min_map_version: 0,
                r#box: Some(b([0.0; 3], [1.0; 3])),
                include_free: true,
                include_occupied: true,
                max_depth: 17,
                batch_size: 0,
            })
            .await
            .err();
        expect_status(
            e,
            Code::InvalidArgument,
            &["max_depth: 17 exceeds the tree depth 16"],
        );
        let e = bad
            .reset_map(pb::ResetMapRequest { resolution_m: -0.1 })
            .await
            .err();
        expect_status(
            e,
            Code::InvalidArgument,
            &["resolution_m: must be finite and > 0"],
        );

        // Still serving everyone.
        let cases_applied = info(&mut other).await.frames_ingested;
        assert_eq!(cases_applied, 2 * 10, "one frame per case on each stream");
        drop(good_tx);
        assert!(good_acks.message().await.unwrap().is_none());
        server.stop().await;
    })
    .await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_300k_point_frame_is_accepted_and_a_larger_message_refused() {
    bounded(async {
        let server = Server::start(ServiceConfig::default()).await;
        let mut client = server.client().await;
        // Short rays: the test is about the message size, not the insertion.
        let points: Vec<[f32; 3]> = (0..300_000)
            .map(|i| {
                let a = i as f32 * 0.001;
                [0.3 * a.cos(), 0.3 * a.sin(), (i % 7) as f32 * 0.05]
            })
            .collect();
        let frame = world_frame("big", 0, [0.0; 3], &points);
        assert!(frame.points_xyz_f32.len() == 3_600_000);
        let (acks, end) = ingest(&mut client, vec![frame.clone()]).await;
        assert!(end.is_none(), "{end:?}");
        assert_eq!(acks[0].points_used, 300_000);
        server.stop().await;

        // Over the message size limit: refused, and the server goes on.
        let server = Server::start(ServiceConfig {
            max_message_bytes: 1 << 20,
            ..ServiceConfig::default()
        })
        .await;
        let mut client = server.client().await;
        let (acks, end) = ingest(&mut client, vec![frame]).await;
        assert!(acks.is_empty());
        expect_status(end, Code::ResourceExhausted, &["frame: ", "1048576"]);
        assert_eq!(info(&mut client).await.frames_ingested, 0);
        server.stop().await;
    })
    .await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn import_export_round_trip_and_corrupt_import_keeps_the_map() {
    bounded(async {
        let server = Server::start(ServiceConfig::default()).await;
        let mut client = server.client().await;
        let (acks, end) = ingest(&mut client, recording_frames("velodyne_vlp16", "vlp16", 1)).await;
        assert!(end.is_none() && acks.len() == 1, "{end:?}");
        let (ot0, bt0) = (
            export(&mut client, pb::MapFormat::Ot).await,
            export(&mut client, pb::MapFormat::Bt).await,
        );
        assert!(ot0.len() > 1 << 20, "the export spans several chunks");
        let chunks = |bytes: &[u8], format: pb::MapFormat| {
            bytes
                .chunks(100_000)
                .enumerate()
                .map(|(i, c)| pb::FileChunk {
                    window: None,
                    format: if i == 0 { format.into() } else { 0 },
                    data: c.to_vec(),
                })
                .collect::<Vec<_>>()
        };

        let reset = client
            .reset_map(pb::ResetMapRequest { resolution_m: 0.0 })
            .await
            .unwrap()
            .into_inner();
        assert_eq!((reset.nodes, reset.resolution_m), (0, 0.1));
        let before = reset.map_version;
        let imported = client
            .import_map(tokio_stream::iter(chunks(&ot0, pb::MapFormat::Ot)))
            .await
            .unwrap()
            .into_inner();
        assert_eq!(imported.map_version, before + 1);
        assert_eq!(export(&mut client, pb::MapFormat::Ot).await, ot0);

        // A .bt import holds the max-likelihood map: its .bt is the same file.
        client
            .import_map(tokio_stream::iter(chunks(&bt0, pb::MapFormat::Bt)))
            .await
            .unwrap();
        assert_eq!(export(&mut client, pb::MapFormat::Bt).await, bt0);
        client
            .import_map(tokio_stream::iter(chunks(&ot0, pb::MapFormat::Ot)))
            .await
            .unwrap();

        // Corrupt files are refused with the offset; the map stays.
        let version = info(&mut client).await.map_version;
        let truncated = &ot0[..ot0.len() / 2];
        let e = client
            .import_map(tokio_stream::iter(chunks(truncated, pb::MapFormat::Ot)))
            .await
            .err();
        expect_status(e, Code::InvalidArgument, &["chunks.data", "byte"]);
        let e = client
            .import_map(tokio_stream::iter(chunks(
                b"# not a map\n",
                pb::MapFormat::Bt,
            )))
            .await
            .err();
        expect_status(e, Code::InvalidArgument, &["not an OctoMap"]);
        let e = client
            .import_map(tokio_stream::iter(Vec::new()))
            .await
            .err();
        expect_status(e, Code::InvalidArgument, &["no chunks"]);
        assert_eq!(info(&mut client).await.map_version, version);
        assert_eq!(export(&mut client, pb::MapFormat::Ot).await, ot0);
        server.stop().await;

        // An import over the cap is refused while it streams.
        let server = Server::start(ServiceConfig {
            max_import_bytes: 150_000,
            ..ServiceConfig::default()
        })
        .await;
        let mut client = server.client().await;
        let e = client
            .import_map(tokio_stream::iter(chunks(&ot0, pb::MapFormat::Ot)))
            .await
            .err();
        expect_status(e, Code::ResourceExhausted, &["chunks[1].data", "150000"]);
        assert_eq!(info(&mut client).await.nodes, 0);
        server.stop().await;
    })
    .await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn health_serves_and_reflection_lists_the_services() {
    use tonic_health::pb::health_check_response::ServingStatus;
    use tonic_health::pb::health_client::HealthClient;
    use tonic_health::pb::HealthCheckRequest;
    use tonic_reflection::pb::v1::server_reflection_client::ServerReflectionClient;
    use tonic_reflection::pb::v1::server_reflection_request::MessageRequest;
    use tonic_reflection::pb::v1::server_reflection_response::MessageResponse;
    use tonic_reflection::pb::v1::ServerReflectionRequest;

    bounded(async {
        let server = Server::start(ServiceConfig::default()).await;
        let mut health = HealthClient::new(server.channel().await);
        for service in ["canopy.v1.MapService", "canopy.v1.PlannerService"] {
            let status = health
                .check(HealthCheckRequest {
                    service: service.into(),
                })
                .await
                .unwrap()
                .into_inner()
                .status;
            assert_eq!(status, ServingStatus::Serving as i32, "{service}");
        }

        let mut reflection = ServerReflectionClient::new(server.channel().await);
        let requests = [
            MessageRequest::ListServices(String::new()),
            MessageRequest::FileContainingSymbol("canopy.v1.MapService".into()),
            MessageRequest::FileContainingSymbol("canopy.v1.PlannerService".into()),
        ]
        .map(|m| ServerReflectionRequest {
            host: String::new(),
            message_request: Some(m),
        });
        let mut answers = reflection
            .server_reflection_info(tokio_stream::iter(requests))
            .await
            .unwrap()
            .into_inner();
        match answers.message().await.unwrap().unwrap().message_response {
            Some(MessageResponse::ListServicesResponse(l)) => {
                let names: BTreeSet<&str> = l.service.iter().map(|s| s.name.as_str()).collect();
                for want in [
                    "canopy.v1.MapService",
                    "canopy.v1.PlannerService",
                    "grpc.health.v1.Health",
                    "grpc.reflection.v1.ServerReflection",
                    "grpc.reflection.v1alpha.ServerReflection",
                ] {
                    assert!(names.contains(want), "{want} missing from {names:?}");
                }
            }
            other => panic!("expected a service list, got {other:?}"),
        }
        for _ in 0..2 {
            match answers.message().await.unwrap().unwrap().message_response {
                Some(MessageResponse::FileDescriptorResponse(f)) => {
                    assert!(!f.file_descriptor_proto.is_empty());
                }
                other => panic!("expected a file descriptor, got {other:?}"),
            }
        }
        server.stop().await;
    })
    .await;
}

/// Reflection v1alpha (the only version Python's reflection client, older grpcurl, grpc_cli,
/// Evans and Postman speak) answers as v1 does: the same services listed, the file holding
/// each Canopy service (with its new methods), and NOT_FOUND for a symbol that does not
/// exist.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn reflection_v1alpha_lists_the_services_and_their_files() {
    use prost::Message as _;
    use tonic_reflection::pb::v1alpha::server_reflection_client::ServerReflectionClient;
    use tonic_reflection::pb::v1alpha::server_reflection_request::MessageRequest;
    use tonic_reflection::pb::v1alpha::server_reflection_response::MessageResponse;
    use tonic_reflection::pb::v1alpha::ServerReflectionRequest;

    bounded(async {
        let server = Server::start(ServiceConfig::default()).await;
        let mut reflection = ServerReflectionClient::new(server.channel().await);
        let requests = [
            MessageRequest::ListServices(String::new()),
            MessageRequest::FileContainingSymbol("canopy.v1.MapService".into()),
            MessageRequest::FileContainingSymbol("canopy.v1.PlannerService".into()),
            MessageRequest::FileContainingSymbol("canopy.v1.NoSuchService".into()),
        ]
        .map(|m| ServerReflectionRequest {
            host: String::new(),
            message_request: Some(m),
        });
        let mut answers = reflection
            .server_reflection_info(tokio_stream::iter(requests))
            .await
            .unwrap()
            .into_inner();
        match answers.message().await.unwrap().unwrap().message_response {
            Some(MessageResponse::ListServicesResponse(l)) => {
                let names: BTreeSet<&str> = l.service.iter().map(|s| s.name.as_str()).collect();
                let want = BTreeSet::from([
                    "canopy.v1.MapService",
                    "canopy.v1.PlannerService",
                    "grpc.health.v1.Health",
                    "grpc.reflection.v1.ServerReflection",
                    "grpc.reflection.v1alpha.ServerReflection",
                ]);
                assert_eq!(names, want);
            }
            other => panic!("expected a service list, got {other:?}"),
        }
        for (service, method) in [("MapService", "ClearBox"), ("PlannerService", "Plan")] {
            match answers.message().await.unwrap().unwrap().message_response {
                Some(MessageResponse::FileDescriptorResponse(f)) => {
                    let files: Vec<prost_types::FileDescriptorProto> = f
                        .file_descriptor_proto
                        .iter()
                        .map(|b| prost_types::FileDescriptorProto::decode(b.as_slice()).unwrap())
                        .collect();
                    let found = files.iter().flat_map(|f| &f.service).find(|s| {
                        s.name() == service && s.method.iter().any(|m| m.name() == method)
                    });
                    assert!(found.is_some(), "{service}.{method} not in {files:?}");
                }
                other => panic!("expected a file descriptor, got {other:?}"),
            }
        }
        // tonic-reflection ends the stream with the status, as v1 does.
        let e = answers.message().await.expect_err("an unknown symbol");
        assert_eq!(e.code(), Code::NotFound, "{e}");
        assert!(e.message().contains("canopy.v1.NoSuchService"), "{e}");
        server.stop().await;
    })
    .await;
}

/// The stop signal lets a stream that is already open finish its frames.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn shutdown_finishes_frames_in_flight() {
    bounded(async {
        let mut server = Server::start(ServiceConfig::default()).await;
        let mut client = server.client().await;
        let frames = recording_frames("velodyne_vlp16", "vlp16", 4);
        let (tx, mut acks) = open_ingest(&mut client, 8).await;
        tx.send(frames[0].clone()).await.unwrap();
        assert!(acks.message().await.unwrap().is_some());
        let _ = server.stop.take().map(|s| s.send(()));
        for f in &frames[1..] {
            tx.send(f.clone()).await.unwrap();
        }
        drop(tx);
        let mut n = 1;
        while let Some(ack) = acks.message().await.unwrap() {
            n += 1;
            assert_eq!(ack.map_version, n);
        }
        assert_eq!(n as usize, frames.len());
        server.task.await.unwrap().unwrap();
    })
    .await;
}

/// An `ExportMap` request for the whole map in `format` (a `MapFormat` value).
pub(crate) fn whole_map(format: i32) -> pb::ExportMapRequest {
    pb::ExportMapRequest {
        format,
        window_centre_m: None,
        min_map_version: 0,
    }
}
