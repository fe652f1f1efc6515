//! The typed query helpers, leaves, export, import and reset, and the read floor the reads send.

use std::sync::Arc;

use canopy_client::map_client::{Replication, SnapshotLease};
use canopy_client::{
    ClientError, IngestOptions, LeafFilter, LeafStates, MapClient, MapFormat, Occupancy,
    PlanRequest, Ray, RayResult, UnknownSpace,
};
use canopy_proto::v1 as pb;

use super::{frames, info, ok_frames, serve, start, State, BOX};

#[tokio::test]
async fn queries_convert_both_ways() {
    let (client, _state) = start(State::default()).await;
    let states = client
        .query_boxes(&[
            ([-1.0, 0.0, 0.0], [0.0, 1.0, 1.0]),
            ([0.0; 3], [1.0; 3]),
            ([20.0, 0.0, 0.0], [21.0, 1.0, 1.0]),
        ])
        .await
        .unwrap();
    assert_eq!(
        states,
        [Occupancy::Occupied, Occupancy::Free, Occupancy::Unknown]
    );
    let versioned = client
        .query_boxes_versioned(&[([0.0; 3], [1.0; 3])])
        .await
        .unwrap();
    assert_eq!(versioned.map_version, 42);
    assert_eq!(client.query_boxes(&[]).await.unwrap(), []);
    assert_eq!(
        client.query_box([-5.0, 0.0, 0.0], [1.0; 3]).await.unwrap(),
        Occupancy::Occupied
    );
    let err = client
        .query_box([99.0, 0.0, 0.0], [100.0; 3])
        .await
        .unwrap_err();
    assert!(matches!(err, ClientError::BadResponse { .. }), "{err:?}");
    assert!(err.to_string().contains("unknown enum value 0"), "{err}");

    let voxel = client.query_point([0.0, 0.0, 0.75]).await.unwrap();
    assert_eq!(voxel.state, Occupancy::Occupied);
    assert_eq!(voxel.logodds, 0.75);
    let err = client
        .query_points(&[[0.0; 3], [0.0; 3], [0.0; 3]])
        .await
        .unwrap_err();
    assert!(
        err.to_string().contains("2 entries for 3 requested"),
        "{err}"
    );

    let ray = Ray {
        origin_world_m: [0.0; 3],
        direction_world: [1.0, 0.0, 0.0],
        max_range_m: 10.0,
        unknown_space: UnknownSpace::Blocked,
    };
    let hits = client
        .cast_rays(&[
            ray,
            Ray {
                unknown_space: UnknownSpace::Traversable,
                ..ray
            },
        ])
        .await
        .unwrap();
    assert_eq!(
        hits,
        [
            RayResult::Occupied {
                voxel_centre_world_m: [1.05, 0.05, 0.05],
                distance_m: 1.05
            },
            RayResult::Clear
        ]
    );
    let err = client
        .cast_rays(&[Ray {
            max_range_m: -1.0,
            ..ray
        }])
        .await
        .unwrap_err();
    assert_eq!(err.code(), Some(tonic::Code::InvalidArgument));
    assert!(err.to_string().contains("max_range_m"), "{err}");

    let info = client.info().await.unwrap();
    assert_eq!(info.resolution_m, 0.1);
    assert_eq!(
        info.bounds_world_m,
        Some(([-1.0, -2.0, -3.0], [1.0, 2.0, 3.0]))
    );
    assert_eq!(info.map_version, 45);
}

#[tokio::test]
async fn leaves_export_import_reset() {
    let (client, state) = start(State::default()).await;
    let leaves = client
        .stream_leaves(([0.0; 3], [1.0; 3]), LeafFilter::default())
        .await
        .unwrap();
    assert_eq!(leaves.len(), 5);
    assert!(leaves.iter().all(|l| l.occupied && l.depth == 16));
    assert!((leaves[4].min_world_m[0] - 0.4).abs() < 1e-12);
    let coarse = client
        .stream_leaves(
            ([0.0; 3], [1.0; 3]),
            LeafFilter {
                coarsest_depth: Some(12),
                ..LeafFilter::default()
            },
        )
        .await
        .unwrap();
    assert!(coarse.iter().all(|l| l.depth == 12));
    // The fake server marks its leaves occupied exactly when the request includes occupied
    // leaves.
    let free = client
        .stream_leaves(
            ([0.0; 3], [1.0; 3]),
            LeafFilter {
                states: LeafStates::Free,
                ..LeafFilter::default()
            },
        )
        .await
        .unwrap();
    assert!(free.iter().all(|l| !l.occupied));
    // Each batch with the map version it was read at.
    let mut batches = Vec::new();
    let n = client
        .stream_leaves_each(([0.0; 3], [1.0; 3]), LeafFilter::default(), |b| {
            batches.push((b.map_version, b.value.len()))
        })
        .await
        .unwrap();
    assert_eq!((n, batches), (5, vec![(7, 3), (8, 2)]));

    let bytes = client.export(MapFormat::Bt).await.unwrap();
    assert_eq!(bytes, [0, 0, 0, 0, 0, 1, 1, 1, 1, 1, 2, 2, 2, 2, 2]);
    let err = client.export(MapFormat::Ot).await.unwrap_err();
    assert_eq!(err.code(), Some(tonic::Code::InvalidArgument));

    let file: Vec<u8> = (0..(2 * 1024 * 1024 + 17))
        .map(|i| (i % 251) as u8)
        .collect();
    let info = client.import(MapFormat::Ot, &file).await.unwrap();
    assert_eq!(info.map_version, 46);
    let (format, data, chunks) = state.imported.lock().unwrap().clone().unwrap();
    assert_eq!(format, pb::MapFormat::Ot as i32);
    assert_eq!(data, file);
    assert_eq!(chunks, 3);
    client.import(MapFormat::Bt, &[]).await.unwrap();
    let (format, data, chunks) = state.imported.lock().unwrap().clone().unwrap();
    assert_eq!(
        (format, data.len(), chunks),
        (pb::MapFormat::Bt as i32, 0, 1)
    );

    assert_eq!(client.reset(None).await.unwrap().resolution_m, 0.1);
    assert_eq!(client.reset(Some(0.05)).await.unwrap().resolution_m, 0.05);
    assert_eq!(client.reset(None).await.unwrap().bounds_world_m, None);
    for bad in [0.0, -1.0, f64::NAN, f64::INFINITY] {
        let err = client.reset(Some(bad)).await.unwrap_err();
        assert!(
            matches!(
                err,
                ClientError::InvalidArgument {
                    field: "resolution_m",
                    ..
                }
            ),
            "{err:?}"
        );
    }
}

#[tokio::test]
async fn reads_send_the_highest_version_acknowledged_for_the_clients_writes() {
    let mock = Arc::new(State::default());
    let client = MapClient::connect(&serve(mock.clone()).await)
        .await
        .unwrap();
    let reads = |client: MapClient| async move {
        client.query_boxes(&[BOX]).await.unwrap();
        client.query_points(&[[0.0; 3]]).await.unwrap();
        let ray = Ray {
            origin_world_m: [0.0; 3],
            direction_world: [1.0, 0.0, 0.0],
            max_range_m: 1.0,
            unknown_space: UnknownSpace::Blocked,
        };
        client.cast_rays(&[ray]).await.unwrap();
        client.info().await.unwrap();
        client
            .stream_leaves(BOX, LeafFilter::default())
            .await
            .unwrap();
        client.export(MapFormat::Bt).await.unwrap();
        let err = client
            .plan(&PlanRequest::new([0.0; 3], [1.0; 3]))
            .await
            .unwrap_err();
        assert_eq!(err.code(), Some(tonic::Code::FailedPrecondition), "{err}");
    };
    let taken = |mock: &State| std::mem::take(&mut *mock.min_versions.lock().unwrap());
    let all = |v: u64| {
        [
            "QueryBoxes",
            "QueryPoints",
            "CastRays",
            "GetMapInfo",
            "StreamLeaves",
            "ExportMap",
            "Plan",
        ]
        .map(|rpc| (rpc, v))
    };

    // A new client waits for nothing.
    assert_eq!(client.read_floor(), 0);
    reads(client.clone()).await;
    assert_eq!(taken(&mock), all(0));

    // Each ack raises it (the mock's versions count its acks: 1..=5).
    let mut floors = Vec::new();
    let observer = client.clone();
    client
        .ingest(ok_frames(frames(5, 2)), &IngestOptions::default(), |ack| {
            floors.push((ack.map_version, observer.read_floor()))
        })
        .await
        .unwrap();
    assert_eq!(floors, (1..=5).map(|v| (v, v)).collect::<Vec<_>>());
    assert_eq!(client.read_floor(), 5);
    reads(client.clone()).await;
    assert_eq!(taken(&mock), all(5));

    // Import and reset return the map's version; the floor takes it if higher (the mock's
    // import is at 46, its reset at 0).
    client.import(MapFormat::Bt, &[1, 2, 3]).await.unwrap();
    assert_eq!(client.read_floor(), 46);
    client.reset(None).await.unwrap();
    assert_eq!(client.read_floor(), 46);

    // A caller raises it with a version learnt elsewhere; it never goes down; clones share it.
    let planner = client.clone();
    assert_eq!(planner.raise_read_floor(100), 100);
    assert_eq!(planner.raise_read_floor(50), 100);
    assert_eq!(client.read_floor(), 100);
    reads(client.clone()).await;
    assert_eq!(taken(&mock), all(100));
    // A client of its own does not share it.
    let fresh = MapClient::connect(client.url()).await.unwrap();
    assert_eq!(fresh.read_floor(), 0);
}

#[tokio::test]
async fn info_carries_the_replication_state() {
    let (client, _) = start(State::default()).await;
    assert_eq!(client.info().await.unwrap().replication, None);
    let info = canopy_client::MapInfo::try_from(pb::MapInfo {
        replication: Some(pb::Replication {
            map: "yard".into(),
            stream: "CANOPY_yard".into(),
            log_last_sequence: 9,
            lag: 2,
            snapshot_lease: true,
        }),
        ..info(7)
    })
    .unwrap();
    assert_eq!(
        info.replication,
        Some(Replication {
            map: "yard".into(),
            stream: "CANOPY_yard".into(),
            log_last_sequence: 9,
            lag: 2,
            snapshot_lease: SnapshotLease::Held,
        })
    );
}

/// A clear raises the read floor to its version; a projection reads at the floor, and a
/// grid value other than -1, 0 or 100 is a bad response naming the cell.
#[tokio::test]
async fn clear_box_raises_the_floor_and_a_bad_grid_is_refused() {
    let (client, mock) = start(State::default()).await;
    let cleared = client
        .clear_box(
            [0.0; 3],
            [1.0; 3],
            canopy_client::map_client::ClearTo::Unknown,
        )
        .await
        .unwrap();
    assert_eq!((cleared.value, cleared.map_version), (8, 47));
    assert_eq!(client.read_floor(), 47);
    let e = client.project(0.0, 1.0).await.unwrap_err();
    assert!(
        matches!(&e, ClientError::BadResponse { rpc: "ProjectMap", reason } if reason.contains("cells[1] is 7")),
        "{e}"
    );
    assert_eq!(
        mock.min_versions.lock().unwrap().last(),
        Some(&("ProjectMap", 47))
    );
}
