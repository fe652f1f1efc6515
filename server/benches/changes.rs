//! The change stream (`SubscribeChanges`) and the client's `MapMirror`, against an
//! in-process server on 127.0.0.1:0.
//!
//! `cargo bench -p canopy-server --bench changes` (options after `--`: `--quick` for fewer
//! repetitions and a 5 s load, `--duration S`). Frames are VLP-16 rotations
//! (`../shared/data/velodyne_vlp16/scans.graph`), each shifted 0.37 m in x and -0.21 m in y
//! from the last, so that every frame sees new space.
//!
//! 1. **Stream size.** A subscriber of a box holding everything reads the stream while
//!    rotations are ingested one by one: bytes (protobuf-encoded `MapChange`s) and messages
//!    per frame, against the size of a full `.ot` export after the frame.
//! 2. **Ingest with subscribers.** The same frames into a reset map, alternating: no
//!    subscriber, a live `MapMirror`, a stalled subscriber (subscribed, never read).
//! 3. **Mirror lag under load.** `canopy_client::load` (4 writers at 10 Hz, 4 readers of
//!    100-box batches) runs while a probe writer sends one rotation every 100 ms and times
//!    from its acknowledgement to the mirror holding that version.
//! 4. **Local against remote queries.** 1 m boxes in the mapped area: the mirror's
//!    `query_box` against `MapClient::query_box` (one box per call).

mod common;

use common::{args, machine, median, Server};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use canopy_client::load::{self, LoadOptions};
use canopy_client::mirror::MapMirror;
use canopy_client::{IngestOptions, MapClient, MapFormat};
use canopy_proto::v1 as pb;
use canopy_recording::{self as recording, Frame, Pose};
use canopy_server::service::ServiceConfig;
use prost::Message as _;

const ALL_MIN: [f64; 3] = [-500.0, -500.0, -60.0];
const ALL_MAX: [f64; 3] = [500.0, 500.0, 60.0];

fn recording_path() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared/data/velodyne_vlp16/scans.graph")
}

fn rotation() -> Frame {
    recording::open(&recording_path())
        .expect("open the VLP-16 recording")
        .next()
        .expect("one rotation")
        .expect("read the rotation")
}

/// Rotation `j`: shifted so that frames differ.
fn frame(base: &Frame, j: u64) -> Frame {
    let [x, y, z] = base.pose.translation_m;
    let s = j as f32;
    Frame {
        seq: j,
        pose: Pose {
            translation_m: [x + 0.37 * s, y - 0.21 * s, z],
            rotation_wxyz: base.pose.rotation_wxyz,
        },
        points_sensor: base.points_sensor.clone(),
    }
}

fn all_box() -> pb::Box {
    canopy_client::map_client::box_to_proto(ALL_MIN, ALL_MAX)
}

async fn ingest(client: &MapClient, frames: Vec<Frame>, sensor: &str) -> Vec<u64> {
    let options = IngestOptions {
        sensor_id: sensor.to_owned(),
        ..IngestOptions::default()
    };
    let mut versions = Vec::new();
    client
        .ingest(frames.into_iter().map(Ok), &options, |a| {
            versions.push(a.map_version);
        })
        .await
        .expect("ingest");
    versions
}

fn quantile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    sorted[((sorted.len() - 1) as f64 * q).round() as usize]
}

fn main() {
    let a = args();
    let reps = if a.quick { 3 } else { 7 };
    let frames_per_rep = if a.quick { 10 } else { 20 };
    let duration = Duration::from_secs_f64(a.duration.unwrap_or(if a.quick { 5.0 } else { 20.0 }));
    let rt = tokio::runtime::Runtime::new().expect("client runtime");
    let base = rotation();
    let points = base.points_sensor.len();
    println!(
        "# Change stream and mirror\n\n{}; {points} points per rotation\n",
        machine()
    );

    // 1. Stream size per frame.
    let server = Server::start(ServiceConfig::default());
    rt.block_on(async {
        let client = MapClient::connect(&server.url).await.expect("connect");
        let mut raw = client.raw();
        let mut stream = raw
            .subscribe_changes(pb::SubscribeChangesRequest {
                r#box: Some(all_box()),
                start: Some(pb::subscribe_changes_request::Start::FullState(pb::FullState {})),
                max_bricks_per_message: 0,
            })
            .await
            .expect("subscribe")
            .into_inner();
        let first = stream.message().await.expect("full state").expect("a message");
        assert!(first.full_state.is_some());
        let (mut bytes, mut messages, mut ot, mut bricks) = (vec![], vec![], vec![], vec![]);
        for j in 0..frames_per_rep {
            let v = ingest(&client, vec![frame(&base, j)], "size").await[0];
            let (mut b, mut m, mut n) = (0usize, 0usize, 0usize);
            loop {
                let msg = stream.message().await.expect("change").expect("a message");
                assert_eq!(msg.map_version, v);
                b += msg.encoded_len();
                m += 1;
                n += msg.bricks.len();
                if !msg.more {
                    break;
                }
            }
            bytes.push(b as f64);
            messages.push(m as f64);
            bricks.push(n as f64);
            ot.push(client.export(MapFormat::Ot).await.expect("export").len() as f64);
        }
        println!("## Stream size per ingested rotation\n");
        println!("`cargo bench -p canopy-server --bench changes`: medians over {frames_per_rep} rotations\n");
        println!("| per frame | change stream | full `.ot` export |\n|---|---|---|");
        println!(
            "| bytes | {:.0} kB | {:.0} kB (median; {:.0} kB after the last) |",
            median(&bytes) / 1e3,
            median(&ot) / 1e3,
            ot.last().copied().unwrap_or(0.0) / 1e3
        );
        println!("| messages | {:.0} | {:.0} (1 MiB chunks) |", median(&messages), (median(&ot) / 1_048_576.0).ceil());
        println!("| bricks | {:.0} | |\n", median(&bricks));
    });
    drop(server);

    // 2. Ingest with and without subscribers.
    let server = Server::start(ServiceConfig::default());
    let (mut none, mut live, mut stalled) = (vec![], vec![], vec![]);
    rt.block_on(async {
        let client = MapClient::connect(&server.url).await.expect("connect");
        let frames: Vec<Frame> = (0..frames_per_rep).map(|j| frame(&base, j)).collect();
        let pts = (points * frames.len()) as f64;
        for rep in 0..=reps {
            for case in 0..3 {
                client.reset(None).await.expect("reset");
                let mirror = match case {
                    1 => Some(
                        MapMirror::start(&client, ALL_MIN, ALL_MAX)
                            .await
                            .expect("mirror"),
                    ),
                    _ => None,
                };
                let stall = match case {
                    2 => Some(
                        client
                            .raw()
                            .subscribe_changes(pb::SubscribeChangesRequest {
                                r#box: Some(all_box()),
                                start: Some(pb::subscribe_changes_request::Start::FullState(
                                    pb::FullState {},
                                )),
                                max_bricks_per_message: 0,
                            })
                            .await
                            .expect("subscribe"),
                    ),
                    _ => None,
                };
                let start = Instant::now();
                let n = ingest(&client, frames.clone(), &format!("rep{rep}-{case}"))
                    .await
                    .len();
                let pps = pts / start.elapsed().as_secs_f64();
                assert_eq!(n, frames.len());
                if rep > 0 {
                    [&mut none, &mut live, &mut stalled][case].push(pps);
                }
                drop((mirror, stall));
            }
        }
    });
    drop(server);
    println!("## Ingest with subscribers\n");
    println!("{frames_per_rep} rotations into a reset map per run, the three cases alternating, median of {reps} runs\n");
    println!("| subscribers | points/s | vs none |\n|---|---|---|");
    for (name, v) in [
        ("none", &none),
        ("a live MapMirror", &live),
        ("a stalled subscriber", &stalled),
    ] {
        println!(
            "| {name} | {:.2} M | {:.2} |",
            median(v) / 1e6,
            median(v) / median(&none)
        );
    }
    println!();

    // 3. Mirror lag under the mixed load, and 4. local against remote queries.
    let server = Server::start(ServiceConfig::default());
    rt.block_on(async {
        let client = MapClient::connect(&server.url).await.expect("connect");
        ingest(&client, vec![frame(&base, 0)], "seed").await;
        let mirror = MapMirror::start(&client, ALL_MIN, ALL_MAX)
            .await
            .expect("mirror");
        let options = LoadOptions {
            writers: 4,
            rate_hz: 10.0,
            readers: 4,
            duration,
            boxes_per_batch: 100,
            ..LoadOptions::new(recording_path())
        };
        let url = server.url.clone();
        let loaded = tokio::spawn(async move { load::run(&url, &options).await });
        let mut lags = Vec::new();
        let end = Instant::now() + duration;
        let mut j = 1;
        while Instant::now() < end {
            let v = ingest(&client, vec![frame(&base, j)], "probe").await[0];
            let acked = Instant::now();
            mirror
                .wait_for_version(v, Duration::from_secs(30))
                .await
                .expect("mirror lag");
            lags.push(acked.elapsed().as_secs_f64() * 1e3);
            j += 1;
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
        let report = loaded.await.expect("load task").expect("load");
        lags.sort_by(f64::total_cmp);
        println!("## Mirror lag under the mixed load\n");
        println!(
            "`canopy_client::load` for {:.0} s (4 writers at 10 Hz, 4 readers of 100-box batches; \
             {} frames acked, query batch p99 {:.1} ms) plus one probe rotation every 100 ms: \
             time from the probe's acknowledgement to the mirror holding its version, {} probes\n",
            duration.as_secs_f64(),
            report.frames,
            report.query_batch_latency.p99.as_secs_f64() * 1e3,
            lags.len()
        );
        println!("| p50 | p99 | max | mirror resubscriptions |\n|---|---|---|---|");
        println!(
            "| {:.2} ms | {:.2} ms | {:.2} ms | {} |\n",
            quantile(&lags, 0.5),
            quantile(&lags, 0.99),
            lags.last().copied().unwrap_or(f64::NAN),
            mirror.resyncs()
        );

        // 4. Boxes of 1 m around the probe's path (mapped space), quiescent now.
        let boxes: Vec<([f64; 3], [f64; 3])> = (0..200)
            .map(|i| {
                let t = i as f64;
                let c = [
                    (t * 0.77) % 30.0 - 10.0,
                    (t * 1.31) % 20.0 - 10.0,
                    (t * 0.13) % 2.0 - 1.0,
                ];
                (c, [c[0] + 1.0, c[1] + 1.0, c[2] + 1.0])
            })
            .collect();
        for (lo, hi) in &boxes {
            let remote = client.query_box(*lo, *hi).await.expect("query");
            let local = mirror.query_box(*lo, *hi).expect("local query");
            assert_eq!(
                format!("{remote:?}"),
                format!("{local:?}"),
                "same answer at {lo:?}"
            );
        }
        let mut local_us = Vec::new();
        for _ in 0..reps {
            let start = Instant::now();
            for _ in 0..50 {
                for (lo, hi) in &boxes {
                    std::hint::black_box(mirror.query_box(*lo, *hi).expect("local query"));
                }
            }
            local_us.push(start.elapsed().as_secs_f64() * 1e6 / (50 * boxes.len()) as f64);
        }
        let mut remote_us = Vec::new();
        for _ in 0..reps {
            let start = Instant::now();
            for (lo, hi) in &boxes {
                std::hint::black_box(client.query_box(*lo, *hi).await.expect("query"));
            }
            remote_us.push(start.elapsed().as_secs_f64() * 1e6 / boxes.len() as f64);
        }
        println!("## Local mirror query against gRPC\n");
        println!(
            "{} boxes of 1 m in the mapped area, same answers checked; median of {reps} passes\n",
            boxes.len()
        );
        println!("| query_box | per call |\n|---|---|");
        println!(
            "| `MapMirror::query_box` (local) | {:.2} µs |",
            median(&local_us)
        );
        println!(
            "| `MapClient::query_box` (gRPC, loopback) | {:.1} µs |\n",
            median(&remote_us)
        );
    });
    drop(server);
}
