//! Configured limits: each breach is refused with a status naming the field and the limit.

use std::time::Duration;

use canopy_proto::v1 as pb;
use canopy_proto::v1::map_service_client::MapServiceClient;
use canopy_proto::v1::planner_service_client::PlannerServiceClient;
use tonic::transport::Channel;
use tonic::Code;

use crate::service::{
    expect_status, first_if_accepted, ingest, on_server, open_ingest, query_boxes, until_accepted,
    v3, whole_map, world_frame,
};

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

/// A world-frame frame from the origin to `points` points 10 cm apart on a line along y at
/// x = 2 m.
fn line_frame(sensor: &str, sequence: u64, points: usize) -> pb::Frame {
    let points: Vec<[f32; 3]> = (0..points).map(|i| [2.0, i as f32 * 0.1, 0.5]).collect();
    world_frame(sensor, sequence, [0.0; 3], &points)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn batches_over_max_batch_are_resource_exhausted() {
    on_server(
        |c| c.max_batch = 3,
        async |_, mut client| {
            // At the limit: answered.
            query_boxes(&mut client, vec![a_box(); 3]).await;
            let r = client
                .query_boxes(pb::QueryBoxesRequest {
                    min_map_version: 0,
                    boxes: vec![a_box(); 4],
                })
                .await;
            expect_status(r.err(), Code::ResourceExhausted, &["boxes", "4", "3"]);
            let r = client
                .query_points(pb::QueryPointsRequest {
                    min_map_version: 0,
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
                    min_map_version: 0,
                    rays: vec![a_ray(); 3],
                })
                .await
                .unwrap();
            let r = client
                .cast_rays(pb::CastRaysRequest {
                    min_map_version: 0,
                    rays: vec![a_ray(); 4],
                })
                .await;
            expect_status(r.err(), Code::ResourceExhausted, &["rays", "limit of 3"]);
        },
    )
    .await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_ingest_stream_over_the_limit_is_refused_until_one_ends() {
    on_server(
        |c| c.max_ingest_streams = 1,
        async |_, mut client| {
            // The first stream stays open (its sender is kept) after one acknowledged frame.
            let (tx, mut acks) = open_ingest(&mut client, 4).await;
            tx.send(line_frame("a", 1, 10)).await.unwrap();
            acks.message().await.unwrap().unwrap();

            let (got, end) = ingest(&mut client, vec![line_frame("b", 1, 10)]).await;
            assert!(got.is_empty());
            expect_status(end, Code::ResourceExhausted, &["ingest streams", "limit"]);

            // Once the first stream has ended, a new one is accepted.
            drop(tx);
            assert!(acks.message().await.unwrap().is_none());
            // The permit is returned when the stream's last stage ends, just after its end.
            let got = until_accepted(
                Duration::from_millis(10),
                "the stream slot was not returned",
                async || {
                    let (got, end) = ingest(&mut client, vec![line_frame("b", 2, 10)]).await;
                    end.is_none().then_some(got)
                },
            )
            .await;
            assert_eq!(got.len(), 1);
        },
    )
    .await;
}

/// `max_streams` counts leaf and export streams together, each until its client has read
/// it to the end or gone away.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_leaf_or_export_stream_over_the_limit_is_refused_until_one_ends() {
    on_server(
        |c| c.max_streams = 1,
        async |server, mut client| {
            let (_, end) = ingest(&mut client, vec![line_frame("a", 1, 50)]).await;
            assert!(end.is_none());
            let leaves = |batch_size| pb::StreamLeavesRequest {
                min_map_version: 0,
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
            expect_streams_refused(&mut other, leaves(0)).await;
            drop(open);
            // The slot is returned once the server has seen the stream dropped.
            let first = until_accepted(
                Duration::from_millis(10),
                "the stream slot was not returned",
                async || {
                    let format = pb::MapFormat::Bt.into();
                    first_if_accepted(
                        other
                            .export_map(pb::ExportMapRequest {
                                window_centre_m: None,
                                format,
                                min_map_version: 0,
                            })
                            .await,
                    )
                    .await
                },
            )
            .await;
            assert_eq!(first.format, pb::MapFormat::Bt as i32);
            assert!(first.data.starts_with(b"# Octomap OcTree binary file"));
        },
    )
    .await;
}

/// While every `--max-streams` slot is taken, a leaf stream (`leaves`) and an export are
/// both refused, naming the flag.
pub(crate) async fn expect_streams_refused(
    client: &mut MapServiceClient<Channel>,
    leaves: pb::StreamLeavesRequest,
) {
    let e = client.stream_leaves(leaves).await.err();
    let needles = ["StreamLeaves", "limit (--max-streams)"];
    expect_status(e, Code::ResourceExhausted, &needles);
    let e = client
        .export_map(whole_map(pb::MapFormat::Bt.into()))
        .await
        .err();
    let needles = ["ExportMap", "limit (--max-streams)"];
    expect_status(e, Code::ResourceExhausted, &needles);
}

fn plan_request(deadline_ms: u32) -> pb::PlanRequest {
    let state = |p| pb::KinematicState {
        position_m: Some(v3(p)),
        ..Default::default()
    };
    pb::PlanRequest {
        min_map_version: 0,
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
    on_server(
        |c| c.max_plan_deadline = Duration::from_millis(500),
        async |server, _| {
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
        },
    )
    .await;
}
