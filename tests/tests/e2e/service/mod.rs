//! The gRPC service end to end: a real server on 127.0.0.1:0 in this process, the generated
//! client over loopback, the real recordings. Every map the service builds is checked
//! against the engine fed the same frames in the same order, byte for byte in `.ot`.

mod consistency;
mod import_export;
mod reflection;
mod validation;

use std::time::Duration;

use canopy_client::recording::{self, Pose};
use canopy_proto::v1 as pb;
use canopy_proto::v1::map_service_client::MapServiceClient;
use canopy_server::map::{InsertMode, OccupancyMap, Scan};
use canopy_tests::data_dir;
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::transport::Channel;
use tonic::{Code, Response, Status, Streaming};

pub(crate) use canopy_tests::{bounded, on_server, Server};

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

pub(crate) fn expect_status(end: Option<Status>, code: Code, needles: &[&str]) {
    let s = end.unwrap_or_else(|| panic!("expected {code:?} with {needles:?}, got OK"));
    assert_eq!(s.code(), code, "{}", s.message());
    for n in needles {
        assert!(s.message().contains(n), "{:?} lacks {n:?}", s.message());
    }
}

/// An `ExportMap` request for the whole map in `format` (a `MapFormat` value).
pub(crate) fn whole_map(format: i32) -> pb::ExportMapRequest {
    pb::ExportMapRequest {
        format,
        window_centre_m: None,
        min_map_version: 0,
    }
}
