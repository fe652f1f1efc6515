//! Bad input refused naming the field, the others served meanwhile; the message size limit.

use canopy_proto::v1 as pb;
use canopy_server::service::ServiceConfig;
use tonic::Code;

use super::{
    bounded, expect_status, info, ingest, layer_frame, open_ingest, pack, v3, whole_map,
    world_frame, Server,
};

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
