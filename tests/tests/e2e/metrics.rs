//! The Prometheus endpoint: a real server with `metrics_listener` on 127.0.0.1:0, scraped
//! with a raw TCP stream after ingesting a frame and querying.

use std::collections::HashMap;
use std::sync::Arc;

use canopy_proto::v1 as pb;
use canopy_server::service::ServiceConfig;
use tokio::io::{AsyncReadExt as _, AsyncWriteExt as _};

use crate::service::{bounded, ingest, v3, world_frame, Server};

/// Sends one request and returns the status line and the body.
pub(crate) async fn get(addr: std::net::SocketAddr, path: &str) -> (String, String) {
    let mut stream = tokio::net::TcpStream::connect(addr).await.unwrap();
    let request = format!("GET {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n");
    stream.write_all(request.as_bytes()).await.unwrap();
    let mut response = String::new();
    stream.read_to_string(&mut response).await.unwrap();
    let (head, body) = response.split_once("\r\n\r\n").unwrap();
    let status = head.lines().next().unwrap().to_owned();
    (status, body.to_owned())
}

/// Sample lines (`name{labels} value`) by series.
pub(crate) fn samples(body: &str) -> HashMap<String, f64> {
    body.lines()
        .filter(|l| !l.starts_with('#') && !l.is_empty())
        .map(|l| {
            let (series, value) = l.rsplit_once(' ').unwrap();
            (series.to_owned(), value.parse().unwrap())
        })
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn metrics_count_frames_points_and_queries() {
    bounded(async {
        let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        let metrics_addr = listener.local_addr().unwrap();
        let server = Server::start(ServiceConfig {
            metrics_listener: Some(Arc::new(listener)),
            ..ServiceConfig::default()
        })
        .await;
        let mut client = server.client().await;
        let points: Vec<[f32; 3]> = (0..100).map(|i| [2.0, i as f32 * 0.05, 0.5]).collect();
        let (acks, end) = ingest(&mut client, vec![world_frame("s", 1, [0.0; 3], &points)]).await;
        assert!(end.is_none(), "{end:?}");
        assert_eq!(acks.len(), 1);
        client
            .query_points(pb::QueryPointsRequest {
                min_map_version: 0,
                points_world_m: vec![v3([2.0, 0.0, 0.5])],
            })
            .await
            .unwrap();
        client
            .query_boxes(pb::QueryBoxesRequest {
                min_map_version: 0,
                boxes: vec![pb::Box {
                    min_m: Some(v3([0.0; 3])),
                    max_m: Some(v3([1.0; 3])),
                }],
            })
            .await
            .unwrap();

        let (status, body) = get(metrics_addr, "/metrics").await;
        assert_eq!(status, "HTTP/1.1 200 OK");
        let s = samples(&body);
        let v = |k: &str| {
            *s.get(k)
                .unwrap_or_else(|| panic!("{k} missing from\n{body}"))
        };
        assert_eq!(v("canopy_frames_ingested_total"), 1.0);
        assert!(v("canopy_points_ingested_total") > 0.0);
        assert_eq!(v("canopy_points_skipped_total"), 0.0);
        assert_eq!(v("canopy_ready"), 1.0);
        assert_eq!(v("canopy_map_version"), 1.0);
        assert_eq!(v("canopy_apply_seconds_count"), 1.0);
        assert_eq!(v("canopy_insert_seconds_count"), 1.0);
        assert!(v("canopy_write_lock_wait_seconds_count") >= 1.0);
        assert!(v("canopy_write_lock_hold_seconds_count") >= 1.0);
        assert!(v("canopy_read_lock_wait_seconds_count") >= 1.0);
        assert!(v("canopy_query_seconds_count{method=\"QueryPoints\"}") >= 1.0);
        assert!(v("canopy_query_seconds_count{method=\"QueryBoxes\"}") >= 1.0);
        assert_eq!(v("canopy_query_seconds_count{method=\"CastRays\"}"), 0.0);
        assert_eq!(
            v("canopy_query_seconds_bucket{method=\"QueryPoints\",le=\"+Inf\"}"),
            v("canopy_query_seconds_count{method=\"QueryPoints\"}")
        );
        for name in [
            "canopy_plan_seconds_count",
            "canopy_wal_append_seconds_count",
            "canopy_wal_sync_seconds_count",
            "canopy_snapshot_write_seconds_count",
            "canopy_map_nodes",
            "canopy_map_memory_bytes",
        ] {
            v(name);
        }
        assert!(body.contains("# TYPE canopy_frames_ingested_total counter"));
        assert!(body.contains("# TYPE canopy_apply_seconds histogram"));

        // The same frame again and again: once its voxels are saturated, its bricks are
        // found unchanged before the write lock.
        assert_eq!(v("canopy_update_bricks_set_aside_total"), 0.0);
        let first = v("canopy_update_bricks_total");
        assert!(first > 0.0);
        let again: Vec<_> = (2..12)
            .map(|seq| world_frame("s", seq, [0.0; 3], &points))
            .collect();
        let (acks, end) = ingest(&mut client, again).await;
        assert!(end.is_none(), "{end:?}");
        assert_eq!(acks.len(), 10);
        let (_, body) = get(metrics_addr, "/metrics").await;
        let s = samples(&body);
        let set_aside = s["canopy_update_bricks_set_aside_total"];
        let total = s["canopy_update_bricks_total"];
        assert_eq!(total, 11.0 * first);
        assert!(
            set_aside >= 4.0 * first && set_aside <= total,
            "{set_aside} of {total} bricks set aside"
        );

        let (status, _) = get(metrics_addr, "/nope").await;
        assert_eq!(status, "HTTP/1.1 404 Not Found");
        server.stop().await;
    })
    .await;
}
