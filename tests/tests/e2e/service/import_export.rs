//! Import and export round trips, corrupt imports keeping the map, and the import cap.

use canopy_proto::v1 as pb;
use canopy_server::service::ServiceConfig;
use tonic::Code;

use super::{bounded, expect_status, export, info, ingest, recording_frames, Server};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn import_export_round_trip_and_corrupt_import_keeps_the_map() {
    bounded(async {
        let server = Server::start(ServiceConfig::default()).await;
        let mut client = server.client().await;
        let (acks, end) = ingest(&mut client, recording_frames("velodyne_vlp16", "vlp16", 1)).await;
        assert!(end.is_none() && acks.len() == 1, "{end:?}");
        let (ot0, bt0) = (
            export(&mut client, pb::MapFormat::Ot).await,
            export(&mut client, pb::MapFormat::Bt).await,
        );
        assert!(ot0.len() > 1 << 20, "the export spans several chunks");
        let chunks = |bytes: &[u8], format: pb::MapFormat| {
            bytes
                .chunks(100_000)
                .enumerate()
                .map(|(i, c)| pb::FileChunk {
                    window: None,
                    format: if i == 0 { format.into() } else { 0 },
                    data: c.to_vec(),
                })
                .collect::<Vec<_>>()
        };

        let reset = client
            .reset_map(pb::ResetMapRequest { resolution_m: 0.0 })
            .await
            .unwrap()
            .into_inner();
        assert_eq!((reset.nodes, reset.resolution_m), (0, 0.1));
        let before = reset.map_version;
        let imported = client
            .import_map(tokio_stream::iter(chunks(&ot0, pb::MapFormat::Ot)))
            .await
            .unwrap()
            .into_inner();
        assert_eq!(imported.map_version, before + 1);
        assert_eq!(export(&mut client, pb::MapFormat::Ot).await, ot0);

        // A .bt import holds the max-likelihood map: its .bt is the same file.
        client
            .import_map(tokio_stream::iter(chunks(&bt0, pb::MapFormat::Bt)))
            .await
            .unwrap();
        assert_eq!(export(&mut client, pb::MapFormat::Bt).await, bt0);
        client
            .import_map(tokio_stream::iter(chunks(&ot0, pb::MapFormat::Ot)))
            .await
            .unwrap();

        // Corrupt files are refused with the offset; the map stays.
        let version = info(&mut client).await.map_version;
        let truncated = &ot0[..ot0.len() / 2];
        let e = client
            .import_map(tokio_stream::iter(chunks(truncated, pb::MapFormat::Ot)))
            .await
            .err();
        expect_status(e, Code::InvalidArgument, &["chunks.data", "byte"]);
        let e = client
            .import_map(tokio_stream::iter(chunks(
                b"# not a map\n",
                pb::MapFormat::Bt,
            )))
            .await
            .err();
        expect_status(e, Code::InvalidArgument, &["not an OctoMap"]);
        let e = client
            .import_map(tokio_stream::iter(Vec::new()))
            .await
            .err();
        expect_status(e, Code::InvalidArgument, &["no chunks"]);
        assert_eq!(info(&mut client).await.map_version, version);
        assert_eq!(export(&mut client, pb::MapFormat::Ot).await, ot0);
        server.stop().await;

        // An import over the cap is refused while it streams.
        let server = Server::start(ServiceConfig {
            max_import_bytes: 150_000,
            ..ServiceConfig::default()
        })
        .await;
        let mut client = server.client().await;
        let e = client
            .import_map(tokio_stream::iter(chunks(&ot0, pb::MapFormat::Ot)))
            .await
            .err();
        expect_status(e, Code::ResourceExhausted, &["chunks[1].data", "150000"]);
        assert_eq!(info(&mut client).await.nodes, 0);
        server.stop().await;
    })
    .await;
}
