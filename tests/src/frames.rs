//! Frames for the service tests: the VLP-16 rotation split into small frames, a stream of
//! distinct frames made from them, the engine fed a stream as the service feeds it (the
//! reference every served map is compared with), and a client that waits for its server.

// Test support: a failure panics, naming the step.
#![allow(clippy::unwrap_used, clippy::missing_panics_doc)]

use std::time::{Duration, Instant};

use canopy_client::recording::{self, Frame, Pose};
use canopy_client::MapClient;
use canopy_server::map::{OccupancyMap, Scan, ScanWalker};

use crate::data_dir;

/// Points per frame: the VLP-16 rotation is cut into parts of about this many.
pub const POINTS_PER_FRAME: usize = 2500;

/// The VLP-16 rotation cut into parts of about [`POINTS_PER_FRAME`] points (frame splitting for
/// streams of many small frames).
pub fn parts() -> Vec<Frame> {
    let path = data_dir().join("velodyne_vlp16/scans.graph");
    let mut out = Vec::new();
    for frame in recording::open(&path).unwrap() {
        let frame = frame.unwrap();
        for (i, chunk) in frame.points_sensor.chunks(POINTS_PER_FRAME).enumerate() {
            out.push(Frame {
                seq: i as u64,
                pose: frame.pose,
                points_sensor: chunk.to_vec(),
            });
        }
    }
    out
}

/// Frame `j` of a stream: part `j` (cyclically), its pose shifted so that frames differ.
pub fn stream_frame(parts: &[Frame], j: u64) -> Frame {
    let p = &parts[(j as usize) % parts.len()];
    let [x, y, z] = p.pose.translation_m;
    let s = j as f32;
    Frame {
        seq: j,
        pose: Pose {
            translation_m: [x + 0.37 * s, y - 0.21 * s, z + 0.05 * (s % 3.0)],
            rotation_wxyz: p.pose.rotation_wxyz,
        },
        points_sensor: p.points_sensor.clone(),
    }
}

/// Applies `scan` to `map` the way the service does: the best scan walker, then the update.
pub fn apply_scan(map: &mut OccupancyMap, scan: &Scan) {
    let u = ScanWalker::best()
        .compute(map.grid(), scan, &mut || {})
        .unwrap();
    map.apply_update(&u).unwrap();
}

/// Applies a recorded frame (points in the sensor frame, and its pose) to `map` the way the
/// service does.
pub fn apply_frame(map: &mut OccupancyMap, f: &Frame) {
    let scan = Scan::sensor(
        f.points_sensor.clone(),
        f.pose.translation_m,
        f.pose.rotation_wxyz,
    );
    apply_scan(map, &scan);
}

/// The engine at 0.1 m fed `frames` in order, the way the service applies them.
pub fn engine_map<'a>(frames: impl IntoIterator<Item = &'a Frame>) -> OccupancyMap {
    let mut map = OccupancyMap::new(0.1).unwrap();
    for f in frames {
        apply_frame(&mut map, f);
    }
    map
}

/// The engine fed stream frames `js` ([`stream_frame`]), in order, the way the service
/// inserts them, as `.ot` bytes.
pub fn engine_ot_of(parts: &[Frame], js: impl IntoIterator<Item = u64>) -> Vec<u8> {
    let frames: Vec<Frame> = js.into_iter().map(|j| stream_frame(parts, j)).collect();
    let mut ot = Vec::new();
    engine_map(&frames).write_ot(&mut ot).unwrap();
    ot
}

/// Connects, retrying while the fresh process starts, and waits until it has recovered its
/// map (health `SERVING`).
pub async fn connect(url: &str) -> MapClient {
    let deadline = Instant::now() + Duration::from_secs(20);
    loop {
        match MapClient::connect(url).await {
            Ok(c) => {
                c.wait_until_serving(Duration::from_secs(60)).await.unwrap();
                return c;
            }
            Err(e) if Instant::now() < deadline => {
                let _ = e;
                tokio::time::sleep(Duration::from_millis(20)).await;
            }
            Err(e) => panic!("connect {url}: {e}"),
        }
    }
}
