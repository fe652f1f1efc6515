//! Configured limits: each breach is refused with a status naming the field and the limit.

use std::time::Duration;

use canopy_proto::v1 as pb;
use canopy_proto::v1::planner_service_client::PlannerServiceClient;
use canopy_server::service::ServiceConfig;
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::Code;

use crate::service::{bounded, expect_status, ingest, v3, world_frame, Server};

fn a_box() -> pb::Box {
    pb::Box {
        min_m: Some(v3([0.0; 3])),
        max_m: Some(v3([1.0; 3])),
    }
}

fn a_ray() -> pb::Ray {
    pb::Ray {
        origin_world_m: Some(v3([0.0; 3])),
        direction_world: Some(v3([1.0, 0.0, 0.0])),
        max_range_m: 1.0,
        ignore_unknown: false,
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn batches_over_max_batch_are_resource_exhausted() {
    bounded(async {
        let server = Server::start(ServiceConfig {
            max_batch: 3,
            ..ServiceConfig::default()
        })
        .await;
        let mut client = server.client().await;
        // At the limit: answered.
        client
            .query_boxes(pb::QueryBoxesRequest {
                boxes: vec![a_box(); 3],
            })
            .await
            .unwrap();
        let r = client
            .query_boxes(pb::QueryBoxesRequest {
                boxes: vec![a_box(); 4],
            })
            .await;
        expect_status(r.err(), Code::ResourceExhausted, &["boxes", "4", "3"]);
        let r = client
            .query_points(pb::QueryPointsRequest {
                points_world_m: vec![v3([0.5; 3]); 4],
            })
            .await;
        expect_status(
            r.err(),
            Code::ResourceExhausted,
            &["points_world_m", "limit of 3"],
        );
        client
            .cast_rays(pb::CastRaysRequest {
                rays: vec![a_ray(); 3],
            })
            .await
            .unwrap();
        let r = client
            .cast_rays(pb::CastRaysRequest {
                rays: vec![a_ray(); 4],
            })
            .await;
        expect_status(r.err(), Code::ResourceExhausted, &["rays", "limit of 3"]);
        server.stop().await;
    })
    .await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_ingest_stream_over_the_limit_is_refused_until_one_ends() {
    bounded(async {
        let server = Server::start(ServiceConfig {
            max_ingest_streams: 1,
            ..ServiceConfig::default()
        })
        .await;
        let mut client = server.client().await;
        let points: Vec<[f32; 3]> = (0..10).map(|i| [2.0, i as f32 * 0.1, 0.5]).collect();
        // The first stream stays open (its sender is kept) after one acknowledged frame.
        let (tx, rx) = mpsc::channel(4);
        tx.send(world_frame("a", 1, [0.0; 3], &points))
            .await
            .unwrap();
        let mut acks = client
            .ingest_scans(ReceiverStream::new(rx))
            .await
            .unwrap()
            .into_inner();
        acks.message().await.unwrap().unwrap();

        let (got, end) = ingest(&mut client, vec![world_frame("b", 1, [0.0; 3], &points)]).await;
        assert!(got.is_empty());
        expect_status(end, Code::ResourceExhausted, &["ingest streams", "limit"]);

        // Once the first stream has ended, a new one is accepted.
        drop(tx);
        assert!(acks.message().await.unwrap().is_none());
        let mut accepted = false;
        for _ in 0..100 {
            let (got, end) =
                ingest(&mut client, vec![world_frame("b", 2, [0.0; 3], &points)]).await;
            if end.is_none() {
                assert_eq!(got.len(), 1);
                accepted = true;
                break;
            }
            // The permit is returned when the stream's last stage ends, just after its end.
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
        assert!(accepted, "the stream slot was not returned");
        server.stop().await;
    })
    .await;
}

/// `max_streams` counts leaf and export streams together, each until its client has read
/// it to the end or gone away.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_leaf_or_export_stream_over_the_limit_is_refused_until_one_ends() {
    bounded(async {
        let server = Server::start(ServiceConfig {
            max_streams: 1,
            ..ServiceConfig::default()
        })
        .await;
        let mut client = server.client().await;
        let points: Vec<[f32; 3]> = (0..50).map(|i| [2.0, i as f32 * 0.1, 0.5]).collect();
        let (_, end) = ingest(&mut client, vec![world_frame("a", 1, [0.0; 3], &points)]).await;
        assert!(end.is_none());
        let leaves = |batch_size| pb::StreamLeavesRequest {
            r#box: Some(pb::Box {
                min_m: Some(v3([-10.0; 3])),
                max_m: Some(v3([10.0; 3])),
            }),
            include_free: true,
            include_occupied: true,
            max_depth: 0,
            batch_size,
        };
        // One leaf per batch: far more batches than the stream queues, none read.
        let open = client.stream_leaves(leaves(1)).await.unwrap();
        let mut other = server.client().await;
        let e = other.stream_leaves(leaves(0)).await.err();
        expect_status(
            e,
            Code::ResourceExhausted,
            &["StreamLeaves", "--max-streams"],
        );
        let e = other
            .export_map(pb::ExportMapRequest {
                format: pb::MapFormat::Bt.into(),
                window_centre_m: None,
            })
            .await
            .err();
        expect_status(
            e,
            Code::ResourceExhausted,
            &["ExportMap", "limit (--max-streams)"],
        );
        drop(open);
        let mut accepted = false;
        for _ in 0..100 {
            match other
                .export_map(pb::ExportMapRequest {
                    format: pb::MapFormat::Bt.into(),
                    window_centre_m: None,
                })
                .await
            {
                Ok(chunks) => {
                    let mut chunks = chunks.into_inner();
                    let first = chunks.message().await.unwrap().unwrap();
                    assert_eq!(first.format, pb::MapFormat::Bt as i32);
                    assert!(first.data.starts_with(b"# Octomap OcTree binary file"));
                    accepted = true;
                    break;
                }
                Err(e) => assert_eq!(e.code(), Code::ResourceExhausted),
            }
            // The slot is returned once the server has seen the stream dropped.
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
        assert!(accepted, "the stream slot was not returned");
        server.stop().await;
    })
    .await;
}

fn plan_request(deadline_ms: u32) -> pb::PlanRequest {
    let state = |p| pb::KinematicState {
        position_m: Some(v3(p)),
        ..Default::default()
    };
    pb::PlanRequest {
        start: Some(state([0.0; 3])),
        goal: Some(state([1.0, 0.0, 0.0])),
        v_max_mps: 1.0,
        a_max_mps2: 1.0,
        deadline_ms,
        ..Default::default()
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_plan_deadline_over_the_cap_is_invalid() {
    bounded(async {
        let server = Server::start(ServiceConfig {
            max_plan_deadline: Duration::from_millis(500),
            ..ServiceConfig::default()
        })
        .await;
        let mut planner = PlannerServiceClient::new(server.channel().await);
        let r = planner.plan(plan_request(501)).await;
        expect_status(
            r.err(),
            Code::InvalidArgument,
            &["deadline_ms", "501", "500"],
        );
        // At the cap, and with no deadline (which gets the cap): answered (an unknown map
        // gives a planning failure, an OK answer).
        planner.plan(plan_request(500)).await.unwrap();
        planner.plan(plan_request(0)).await.unwrap();
        server.stop().await;
    })
    .await;
}
