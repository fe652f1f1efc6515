//! gRPC health and reflection (v1 and v1alpha) listing the services and their files.

use std::collections::BTreeSet;

use canopy_server::service::ServiceConfig;
use tonic::Code;

use super::{bounded, Server};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn health_serves_and_reflection_lists_the_services() {
    use tonic_health::pb::health_check_response::ServingStatus;
    use tonic_health::pb::health_client::HealthClient;
    use tonic_health::pb::HealthCheckRequest;
    use tonic_reflection::pb::v1::server_reflection_client::ServerReflectionClient;
    use tonic_reflection::pb::v1::server_reflection_request::MessageRequest;
    use tonic_reflection::pb::v1::server_reflection_response::MessageResponse;
    use tonic_reflection::pb::v1::ServerReflectionRequest;

    bounded(async {
        let server = Server::start(ServiceConfig::default()).await;
        let mut health = HealthClient::new(server.channel().await);
        for service in ["canopy.v1.MapService", "canopy.v1.PlannerService"] {
            let status = health
                .check(HealthCheckRequest {
                    service: service.into(),
                })
                .await
                .unwrap()
                .into_inner()
                .status;
            assert_eq!(status, ServingStatus::Serving as i32, "{service}");
        }

        let mut reflection = ServerReflectionClient::new(server.channel().await);
        let requests = [
            MessageRequest::ListServices(String::new()),
            MessageRequest::FileContainingSymbol("canopy.v1.MapService".into()),
            MessageRequest::FileContainingSymbol("canopy.v1.PlannerService".into()),
        ]
        .map(|m| ServerReflectionRequest {
            host: String::new(),
            message_request: Some(m),
        });
        let mut answers = reflection
            .server_reflection_info(tokio_stream::iter(requests))
            .await
            .unwrap()
            .into_inner();
        match answers.message().await.unwrap().unwrap().message_response {
            Some(MessageResponse::ListServicesResponse(l)) => {
                let names: BTreeSet<&str> = l.service.iter().map(|s| s.name.as_str()).collect();
                for want in [
                    "canopy.v1.MapService",
                    "canopy.v1.PlannerService",
                    "grpc.health.v1.Health",
                    "grpc.reflection.v1.ServerReflection",
                    "grpc.reflection.v1alpha.ServerReflection",
                ] {
                    assert!(names.contains(want), "{want} missing from {names:?}");
                }
            }
            other => panic!("expected a service list, got {other:?}"),
        }
        for _ in 0..2 {
            match answers.message().await.unwrap().unwrap().message_response {
                Some(MessageResponse::FileDescriptorResponse(f)) => {
                    assert!(!f.file_descriptor_proto.is_empty());
                }
                other => panic!("expected a file descriptor, got {other:?}"),
            }
        }
        server.stop().await;
    })
    .await;
}

/// Reflection v1alpha (the only version Python's reflection client, older grpcurl, grpc_cli,
/// Evans and Postman speak) answers as v1 does: the same services listed, the file holding
/// each Canopy service (with its new methods), and NOT_FOUND for a symbol that does not
/// exist.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn reflection_v1alpha_lists_the_services_and_their_files() {
    use prost::Message as _;
    use tonic_reflection::pb::v1alpha::server_reflection_client::ServerReflectionClient;
    use tonic_reflection::pb::v1alpha::server_reflection_request::MessageRequest;
    use tonic_reflection::pb::v1alpha::server_reflection_response::MessageResponse;
    use tonic_reflection::pb::v1alpha::ServerReflectionRequest;

    bounded(async {
        let server = Server::start(ServiceConfig::default()).await;
        let mut reflection = ServerReflectionClient::new(server.channel().await);
        let requests = [
            MessageRequest::ListServices(String::new()),
            MessageRequest::FileContainingSymbol("canopy.v1.MapService".into()),
            MessageRequest::FileContainingSymbol("canopy.v1.PlannerService".into()),
            MessageRequest::FileContainingSymbol("canopy.v1.NoSuchService".into()),
        ]
        .map(|m| ServerReflectionRequest {
            host: String::new(),
            message_request: Some(m),
        });
        let mut answers = reflection
            .server_reflection_info(tokio_stream::iter(requests))
            .await
            .unwrap()
            .into_inner();
        match answers.message().await.unwrap().unwrap().message_response {
            Some(MessageResponse::ListServicesResponse(l)) => {
                let names: BTreeSet<&str> = l.service.iter().map(|s| s.name.as_str()).collect();
                let want = BTreeSet::from([
                    "canopy.v1.MapService",
                    "canopy.v1.PlannerService",
                    "grpc.health.v1.Health",
                    "grpc.reflection.v1.ServerReflection",
                    "grpc.reflection.v1alpha.ServerReflection",
                ]);
                assert_eq!(names, want);
            }
            other => panic!("expected a service list, got {other:?}"),
        }
        for (service, method) in [("MapService", "ClearBox"), ("PlannerService", "Plan")] {
            match answers.message().await.unwrap().unwrap().message_response {
                Some(MessageResponse::FileDescriptorResponse(f)) => {
                    let files: Vec<prost_types::FileDescriptorProto> = f
                        .file_descriptor_proto
                        .iter()
                        .map(|b| prost_types::FileDescriptorProto::decode(b.as_slice()).unwrap())
                        .collect();
                    let found = files.iter().flat_map(|f| &f.service).find(|s| {
                        s.name() == service && s.method.iter().any(|m| m.name() == method)
                    });
                    assert!(found.is_some(), "{service}.{method} not in {files:?}");
                }
                other => panic!("expected a file descriptor, got {other:?}"),
            }
        }
        // tonic-reflection ends the stream with the status, as v1 does.
        let e = answers.message().await.expect_err("an unknown symbol");
        assert_eq!(e.code(), Code::NotFound, "{e}");
        assert!(e.message().contains("canopy.v1.NoSuchService"), "{e}");
        server.stop().await;
    })
    .await;
}
