//! octomap_server's services end to end: `ClearBox` and `ProjectMap` over real gRPC on
//! loopback, on the VLP-16 recording's map, against the in-process engine and the
//! brute-force references; the `canopy clear-box` and `canopy project` commands through the
//! real binaries; a cleared map recovered from the data directory after SIGKILL.

use std::path::Path;
use std::process::{Command, Output};

use canopy_client::map_client::{ClearTo, OccupancyGrid};
use canopy_client::recording::{self, Frame, RecordingError};
use canopy_client::{IngestOptions, MapClient, MapFormat, Occupancy};
use canopy_proto::v1 as pb;
use canopy_server::map::reference::{NaiveProjection, ReferenceMap};
use canopy_server::map::{ClearMode, OccupancyMap};
use canopy_server::service::ServiceConfig;
use canopy_tests::{data_dir, workspace_binary};
use tonic::Code;

use crate::service::{bounded, bt, expect_status, ot, v3, Server};
use canopy_tests::{connect, engine_map, Process};

/// The VLP-16 recording's frames, as recorded (sensor frame and pose).
fn vlp16_frames() -> Vec<Frame> {
    let path = data_dir().join("velodyne_vlp16/scans.graph");
    recording::open(&path)
        .unwrap()
        .map(Result::unwrap)
        .collect()
}

async fn ingest(client: &MapClient, frames: &[Frame]) -> u64 {
    let frames: Vec<Result<Frame, RecordingError>> = frames.iter().cloned().map(Ok).collect();
    let n = frames.len() as u64;
    let summary = client
        .ingest(frames, &IngestOptions::default(), |_| {})
        .await
        .unwrap();
    assert_eq!(summary.frames, n);
    n
}

/// The brute-force projection of `map`'s band `[min_z, max_z]`, voxel by voxel.
fn reference_projection(map: &OccupancyMap, min_z: f64, max_z: f64) -> NaiveProjection {
    let (lo, hi) = map.box_keys([0.0, 0.0, min_z], [0.0, 0.0, max_z]).unwrap();
    ReferenceMap::from_map(map)
        .unwrap()
        .project_keys(lo[2], hi[2])
}

/// Asserts that a grid (from gRPC or read back from files) is the reference projection.
fn assert_grid_is(got: &OccupancyGrid, want: &NaiveProjection, resolution_m: f64, what: &str) {
    assert_eq!(
        (got.width, got.height, got.resolution_m),
        (want.width, want.height, resolution_m),
        "{what}"
    );
    let origin = want.origin_m(resolution_m);
    for i in 0..2 {
        assert!(
            (got.origin_m[i] - origin[i]).abs() < 1e-9,
            "{what}: origin {:?}, want {origin:?}",
            got.origin_m
        );
    }
    if let Some(i) = (0..want.cells.len()).find(|&i| got.cells[i] != want.cells[i]) {
        panic!(
            "{what}: cell ({}, {}) is {}, the reference's {}",
            i % want.width,
            i / want.width,
            got.cells[i],
            want.cells[i]
        );
    }
}

/// Runs `canopy --server <url> <args>` off the runtime (the server keeps serving).
pub(crate) async fn canopy(url: &str, args: &[&str]) -> Output {
    let mut command = Command::new(workspace_binary("canopy", "canopy-client"));
    command.arg("--server").arg(url).args(args);
    tokio::task::spawn_blocking(move || command.output().expect("run canopy"))
        .await
        .unwrap()
}

/// Reads the map_server pair `canopy project` wrote (a YAML parser and a PGM decoder) and
/// loads it as nav2's `map_server` does in trinary mode: occupancy `(255 - v) / 255` above
/// `occupied_thresh` is occupied, below `free_thresh` free, else unknown; the image's top
/// row is the grid's last.
pub(crate) fn read_map_pair(yaml_path: &Path) -> OccupancyGrid {
    let text = std::fs::read_to_string(yaml_path).unwrap();
    let docs = yaml_rust2::YamlLoader::load_from_str(&text).unwrap();
    let [doc] = docs.as_slice() else {
        panic!("one YAML document expected:\n{text}")
    };
    let image = doc["image"].as_str().expect("image");
    assert!(!image.contains('/'), "image {image:?} is not a file name");
    assert_eq!(doc["mode"].as_str(), Some("trinary"), "{text}");
    assert_eq!(doc["negate"].as_i64(), Some(0), "{text}");
    let occupied_thresh = doc["occupied_thresh"].as_f64().expect("occupied_thresh");
    let free_thresh = doc["free_thresh"].as_f64().expect("free_thresh");
    assert_eq!(occupied_thresh, 0.65, "nav2's default");
    let resolution_m = doc["resolution"].as_f64().expect("resolution");
    let origin = doc["origin"].as_vec().expect("origin");
    let origin: Vec<f64> = origin
        .iter()
        .map(|v| v.as_f64().expect("a number"))
        .collect();
    assert_eq!(origin.len(), 3, "{text}");
    assert_eq!(origin[2], 0.0, "no yaw");

    let bytes = std::fs::read(yaml_path.with_file_name(image)).unwrap();
    assert!(bytes.starts_with(b"P5"), "not a binary PGM");
    let decoded = image::load_from_memory_with_format(&bytes, image::ImageFormat::Pnm).unwrap();
    assert_eq!(decoded.color(), image::ColorType::L8, "an 8-bit grey image");
    let img = decoded.to_luma8();
    let (width, height) = (img.width() as usize, img.height() as usize);
    let mut cells = vec![0i8; width * height];
    for (x, row, pixel) in img.enumerate_pixels() {
        let v = pixel.0[0];
        let p = (255.0 - f64::from(v)) / 255.0;
        let cell = if p > occupied_thresh {
            100
        } else if p < free_thresh {
            0
        } else {
            -1
        };
        let y = height - 1 - row as usize;
        cells[y * width + x as usize] = cell;
    }
    OccupancyGrid {
        width,
        height,
        resolution_m,
        origin_m: [origin[0], origin[1]],
        cells,
    }
}

/// ClearBox on the VLP-16 map through the real server with a data directory: each clear
/// advances the acknowledged map version by one; QueryBoxes answers FREE and UNKNOWN for
/// the boxes cleared; the exports equal the in-process engine's `clear_box` byte for byte
/// (`.ot` and `.bt`), also after `canopy clear-box`; and after SIGKILL and a restart the
/// cleared map and its version are recovered from the log. ProjectMap, over gRPC and as
/// the files `canopy project` writes, equals the brute-force reference.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn clear_box_and_project_map_on_a_recording_survive_a_restart() {
    bounded(async {
        let frames = vlp16_frames();
        let dir = tempfile::tempdir().unwrap();
        let mut server = Process::start(dir.path(), &[]);
        let client = connect(&server.url).await;
        let n = ingest(&client, &frames).await;
        let mut engine = engine_map(&frames);
        assert!(client.export(MapFormat::Ot).await.unwrap() == ot(&engine));

        // A box around the sensor (free and occupied space), made free; a larger one
        // beside it, with walls in it, made unknown.
        let origin = frames[0].pose.translation_m.map(f64::from);
        let around = |lo: [f64; 3], hi: [f64; 3]| {
            (
                [0, 1, 2].map(|i| origin[i] + lo[i]),
                [0, 1, 2].map(|i| origin[i] + hi[i]),
            )
        };
        let (free_min, free_max) = around([-3.03, -2.51, -1.27], [2.46, 3.17, 0.88]);
        let (unk_min, unk_max) = around([3.5, -8.0, -2.0], [12.3, 8.0, 3.0]);
        assert_eq!(
            engine.query_box(free_min, free_max).unwrap(),
            canopy_server::map::BoxState::Occupied,
            "the free box must hold something to clear"
        );
        assert_eq!(
            engine.query_box(unk_min, unk_max).unwrap(),
            canopy_server::map::BoxState::Occupied,
            "the unknown box must hold something to clear"
        );
        let first = client
            .clear_box(free_min, free_max, ClearTo::Free)
            .await
            .unwrap();
        assert_eq!(first.map_version, n + 1);
        let voxels = engine
            .clear_box(free_min, free_max, ClearMode::Free)
            .unwrap();
        assert_eq!(first.value, voxels);
        let second = client
            .clear_box(unk_min, unk_max, ClearTo::Unknown)
            .await
            .unwrap();
        assert_eq!(second.map_version, n + 2);
        engine
            .clear_box(unk_min, unk_max, ClearMode::Unknown)
            .unwrap();
        let states = client
            .query_boxes(&[(free_min, free_max), (unk_min, unk_max)])
            .await
            .unwrap();
        assert_eq!(states, [Occupancy::Free, Occupancy::Unknown]);
        assert!(
            client.export(MapFormat::Ot).await.unwrap() == ot(&engine),
            ".ot"
        );
        assert!(
            client.export(MapFormat::Bt).await.unwrap() == bt(&engine),
            ".bt"
        );
        let info = client.info().await.unwrap();
        assert_eq!((info.map_version, info.frames_ingested), (n + 2, n));

        // The command: a thin box through the sensor's height, unknown.
        let (cmd_min, cmd_max) = around([-6.0, -0.35, -0.2], [6.0, 0.35, 0.4]);
        let s = |v: f64| v.to_string();
        let (a, b) = (cmd_min.map(s), cmd_max.map(s));
        let args = [
            "clear-box",
            "--min",
            &a[0],
            &a[1],
            &a[2],
            "--max",
            &b[0],
            &b[1],
            &b[2],
            "--to",
            "unknown",
        ];
        let run = canopy(&server.url, &args).await;
        let stdout = String::from_utf8_lossy(&run.stdout);
        assert!(
            run.status.success(),
            "{stdout}\n{}",
            String::from_utf8_lossy(&run.stderr)
        );
        let voxels = engine
            .clear_box(cmd_min, cmd_max, ClearMode::Unknown)
            .unwrap();
        let want = format!("cleared {voxels} voxels to unknown (map version {})", n + 3);
        assert!(stdout.contains(&want), "{stdout}");
        client.raise_read_floor(n + 3);
        assert!(client.export(MapFormat::Ot).await.unwrap() == ot(&engine));

        // SIGKILL: every acknowledged clear was synced, and the log replays them.
        server.kill();
        let server = Process::start(dir.path(), &[]);
        let client = connect(&server.url).await;
        let info = client.info().await.unwrap();
        assert_eq!((info.map_version, info.frames_ingested), (n + 3, n));
        assert!(
            client.export(MapFormat::Ot).await.unwrap() == ot(&engine),
            "the recovered map differs from the engine's"
        );
        let out = server.output();
        assert!(out.contains("replayed the log"), "not replayed:\n{out}");

        // ProjectMap over gRPC, and `canopy project` read back, against the reference.
        let resolution = engine.resolution_m();
        for (lo, hi) in [(origin[2] - 0.5, origin[2] + 0.5), (-1.0, 3.0)] {
            let want = reference_projection(&engine, lo, hi);
            assert!(want.cells.contains(&100) && want.cells.contains(&0));
            let got = client.project(lo, hi).await.unwrap();
            assert_eq!(got.map_version, n + 3);
            assert_grid_is(&got.value, &want, resolution, "ProjectMap");
        }
        let (lo, hi) = (origin[2] - 0.5, origin[2] + 0.5);
        let want = reference_projection(&engine, lo, hi);
        let files = tempfile::tempdir().unwrap();
        let yaml = files.path().join("floor.yaml");
        let (lo_s, hi_s) = (lo.to_string(), hi.to_string());
        let args = [
            "project",
            "--min-z",
            &lo_s,
            "--max-z",
            &hi_s,
            "--out",
            yaml.to_str().unwrap(),
        ];
        let run = canopy(&server.url, &args).await;
        assert!(
            run.status.success(),
            "{}\n{}",
            String::from_utf8_lossy(&run.stdout),
            String::from_utf8_lossy(&run.stderr)
        );
        assert!(files.path().join("floor.pgm").exists());
        let read = read_map_pair(&yaml);
        assert_grid_is(&read, &want, resolution, "canopy project, read back");
    })
    .await;
}

/// Bad ClearBox and ProjectMap requests are refused with `InvalidArgument` naming the
/// field; the map is not changed (its version stays) and the server keeps serving.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_clear_box_and_project_map_requests_name_the_field() {
    bounded(async {
        let server = Server::start(ServiceConfig::default()).await;
        let mut raw = server.client().await;
        let url = format!("http://{}", server.addr);
        let client = MapClient::connect(&url).await.unwrap();
        ingest(&client, &vlp16_frames()).await;
        let before = client.info().await.unwrap().map_version;
        let b = |min: [f64; 3], max: [f64; 3]| {
            Some(pb::Box {
                min_m: Some(v3(min)),
                max_m: Some(v3(max)),
            })
        };
        let free = pb::ClearMode::Free as i32;
        let cases: Vec<(pb::ClearBoxRequest, &[&str])> = vec![
            (
                pb::ClearBoxRequest {
                    r#box: b([0.0, 0.0, 1.0], [1.0, 1.0, 0.0]),
                    mode: free,
                },
                &["box", "inverted on axis z"],
            ),
            (
                pb::ClearBoxRequest {
                    r#box: b([0.0, f64::NAN, 0.0], [1.0; 3]),
                    mode: free,
                },
                &["box.min_m.y", "finite"],
            ),
            (
                pb::ClearBoxRequest {
                    r#box: b([0.0; 3], [1.0, 1.0, f64::INFINITY]),
                    mode: free,
                },
                &["box.max_m.z", "finite"],
            ),
            (
                pb::ClearBoxRequest {
                    r#box: None,
                    mode: free,
                },
                &["box", "missing"],
            ),
            (
                pb::ClearBoxRequest {
                    r#box: b([0.0; 3], [1.0; 3]),
                    mode: 7,
                },
                &["mode", "unknown ClearMode value 7"],
            ),
            (
                pb::ClearBoxRequest {
                    r#box: b([0.0; 3], [1.0; 3]),
                    mode: pb::ClearMode::Unspecified as i32,
                },
                &["mode", "CLEAR_MODE_UNSPECIFIED"],
            ),
            (
                pb::ClearBoxRequest {
                    r#box: b([-100.0; 3], [100.0; 3]),
                    mode: pb::ClearMode::Unknown as i32,
                },
                &["box", "voxels, more than the limit"],
            ),
        ];
        for (request, needles) in cases {
            let e = raw.clear_box(request).await.err();
            expect_status(e, Code::InvalidArgument, needles);
        }
        let band = |min_z_m: f64, max_z_m: f64| pb::ProjectMapRequest {
            min_z_m,
            max_z_m,
            min_map_version: 0,
        };
        for (request, needles) in [
            (band(1.0, 0.0), ["min_z_m", "inverted"]),
            (band(f64::NAN, 1.0), ["min_z_m", "finite"]),
            (band(0.0, f64::NEG_INFINITY), ["max_z_m", "finite"]),
        ] {
            let e = raw.project_map(request).await.err();
            expect_status(e, Code::InvalidArgument, &needles);
        }
        // Still serving, the map unchanged.
        let info = client.info().await.unwrap();
        assert_eq!(
            info.map_version, before,
            "a refused clear changed the version"
        );
        let grid = client.project(-0.5, 0.5).await.unwrap();
        assert!(grid.value.width > 0);
        server.stop().await;
    })
    .await;
}
