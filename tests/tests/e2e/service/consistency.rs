//! Served maps against the engine's: serial and concurrent ingest, every ray walk, readers
//! never seeing a partly applied frame, and shutdown finishing the frames in flight.

use std::collections::BTreeSet;
use std::sync::Arc;

use canopy_client::recording;
use canopy_proto::v1 as pb;
use canopy_proto::v1::map_service_client::MapServiceClient;
use canopy_server::map::{InsertMode, OccupancyMap, RayWalk, Scan};
use canopy_server::service::{serve, ServiceConfig};
use canopy_tests::data_dir;
use tonic::transport::Channel;

use super::{
    apply, bounded, bt, export, info, ingest, layer_frame, open_ingest, ot, pack, query_boxes,
    recording_frames, unpack, v3, v3f, world_frame, Server,
};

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

/// The stop signal lets a stream that is already open finish its frames.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn shutdown_finishes_frames_in_flight() {
    bounded(async {
        let server = Server::start(ServiceConfig::default()).await;
        let mut client = server.client().await;
        let frames = recording_frames("velodyne_vlp16", "vlp16", 4);
        let (tx, mut acks) = open_ingest(&mut client, 8).await;
        tx.send(frames[0].clone()).await.unwrap();
        assert!(acks.message().await.unwrap().is_some());
        // Stopped while the stream is open; the rest of its frames follow.
        let stopped = tokio::spawn(server.stop());
        tokio::time::sleep(std::time::Duration::from_millis(100)).await;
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
        stopped.await.unwrap();
    })
    .await;
}
