//! Security end to end: the bearer token on every Canopy service (health stays open) and TLS
//! with a CA and server certificate made for `localhost` at test time, over loopback; and the
//! `canopy` binary with `--token-file`.

use std::path::PathBuf;
use std::process::Command;

use canopy_client::recording::{Frame, Pose};
use canopy_client::{
    BearerToken, ClientError, ConnectOptions, IngestOptions, MapClient, Occupancy, PlanRequest,
};
use canopy_server::service::{ServiceConfig, TlsIdentity};
use canopy_tests::workspace_binary;
use tonic::Code;
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::health_client::HealthClient;
use tonic_health::pb::HealthCheckRequest;

use crate::service::{bounded, Server};

const TOKEN: &str = "canopy-test-token-0123456789";

fn token(t: &str) -> BearerToken {
    BearerToken::new(t).unwrap()
}

fn with_token(t: &str) -> ConnectOptions {
    ConnectOptions {
        token: Some(token(t)),
        ..ConnectOptions::default()
    }
}

fn secured() -> ServiceConfig {
    ServiceConfig {
        auth_token: Some(token(TOKEN)),
        ..ServiceConfig::default()
    }
}

fn assert_unauthenticated<T: std::fmt::Debug>(r: Result<T, ClientError>, want: &str, what: &str) {
    let e = r.expect_err(what);
    assert_eq!(e.code(), Some(Code::Unauthenticated), "{what}: {e}");
    let text = e.to_string();
    assert!(text.contains(want), "{what}: {text}");
    assert!(!text.contains(TOKEN), "{what}: the token is echoed: {text}");
}

/// One small frame: a wall of points 5 m in front of a sensor at the origin.
fn wall_frame() -> Frame {
    let points_sensor = (0..20)
        .flat_map(|i| (0..20).map(move |j| [5.0, -1.0 + 0.1 * i as f32, 0.1 * j as f32]))
        .collect();
    Frame {
        seq: 0,
        pose: Pose {
            translation_m: [0.0, 0.0, 0.0],
            rotation_wxyz: [1.0, 0.0, 0.0, 0.0],
        },
        points_sensor,
    }
}

/// Ingests one frame and checks the map knows the space it saw.
async fn ingest_and_query(client: &MapClient) {
    let summary = client
        .ingest([Ok(wall_frame())], &IngestOptions::default(), |_| {})
        .await
        .unwrap();
    assert_eq!(summary.frames, 1);
    let free = client
        .query_box([2.0, -0.1, 0.2], [2.2, 0.1, 0.4])
        .await
        .unwrap();
    assert_eq!(free, Occupancy::Free);
    let wall = client
        .query_box([4.9, -0.5, 0.2], [5.1, 0.5, 0.6])
        .await
        .unwrap();
    assert_eq!(wall, Occupancy::Occupied);
}

async fn health(channel: tonic::transport::Channel) -> i32 {
    HealthClient::new(channel)
        .check(HealthCheckRequest {
            service: "canopy.v1.MapService".into(),
        })
        .await
        .unwrap()
        .into_inner()
        .status
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn token_is_required_on_map_and_planner_but_not_on_health() {
    bounded(async {
        let server = Server::start(secured()).await;
        let url = format!("http://{}", server.addr);

        let anonymous = MapClient::connect(&url).await.unwrap();
        assert_unauthenticated(anonymous.info().await, "missing", "map, no token");
        let plan = PlanRequest::new([1.0, 0.0, 0.5], [2.0, 0.0, 0.5]);
        assert_unauthenticated(anonymous.plan(&plan).await, "missing", "planner, no token");
        // A stream is refused too, before any frame is applied.
        assert_unauthenticated(
            anonymous
                .ingest([Ok(wall_frame())], &IngestOptions::default(), |_| {})
                .await,
            "missing",
            "ingest, no token",
        );

        let wrong = MapClient::connect_with(&url, &with_token("not-the-token"))
            .await
            .unwrap();
        assert_unauthenticated(wrong.info().await, "invalid", "map, wrong token");
        assert_unauthenticated(wrong.plan(&plan).await, "invalid", "planner, wrong token");
        let prefix = MapClient::connect_with(&url, &with_token(&TOKEN[..TOKEN.len() - 1]))
            .await
            .unwrap();
        assert_unauthenticated(prefix.info().await, "invalid", "map, token prefix");

        let client = MapClient::connect_with(&url, &with_token(TOKEN))
            .await
            .unwrap();
        assert_eq!(client.info().await.unwrap().frames_ingested, 0);
        ingest_and_query(&client).await;
        // The planner answers (the plan itself may fail: the call is what is checked).
        client.plan(&plan).await.unwrap();
        assert_eq!(client.info().await.unwrap().frames_ingested, 1);

        // Health needs no token, so probes and load balancers work.
        assert_eq!(
            health(server.channel().await).await,
            ServingStatus::Serving as i32
        );
        server.stop().await;
    })
    .await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn reflection_v1_and_v1alpha_require_the_token() {
    use tonic_reflection::pb::v1::server_reflection_client::ServerReflectionClient;
    use tonic_reflection::pb::v1::server_reflection_request::MessageRequest;
    use tonic_reflection::pb::v1::ServerReflectionRequest;

    bounded(async {
        let server = Server::start(secured()).await;
        let request = || {
            tokio_stream::iter([ServerReflectionRequest {
                host: String::new(),
                message_request: Some(MessageRequest::ListServices(String::new())),
            }])
        };
        let mut reflection = ServerReflectionClient::new(server.channel().await);
        let e = reflection
            .server_reflection_info(request())
            .await
            .expect_err("no token");
        assert_eq!(e.code(), Code::Unauthenticated, "{e}");

        let attach = canopy_client::map_client::AttachToken::new(Some(&token(TOKEN)));
        let mut reflection =
            ServerReflectionClient::with_interceptor(server.channel().await, attach);
        let mut answers = reflection
            .server_reflection_info(request())
            .await
            .unwrap()
            .into_inner();
        assert!(answers.message().await.unwrap().is_some());

        // v1alpha is behind the same check.
        use tonic_reflection::pb::v1alpha;
        let alpha_request = || {
            tokio_stream::iter([v1alpha::ServerReflectionRequest {
                host: String::new(),
                message_request: Some(
                    v1alpha::server_reflection_request::MessageRequest::ListServices(String::new()),
                ),
            }])
        };
        let mut alpha =
            v1alpha::server_reflection_client::ServerReflectionClient::new(server.channel().await);
        let e = alpha
            .server_reflection_info(alpha_request())
            .await
            .expect_err("no token");
        assert_eq!(e.code(), Code::Unauthenticated, "{e}");
        let attach = canopy_client::map_client::AttachToken::new(Some(&token(TOKEN)));
        let mut alpha = v1alpha::server_reflection_client::ServerReflectionClient::with_interceptor(
            server.channel().await,
            attach,
        );
        let mut answers = alpha
            .server_reflection_info(alpha_request())
            .await
            .unwrap()
            .into_inner();
        assert!(answers.message().await.unwrap().is_some());
        server.stop().await;
    })
    .await;
}

/// A CA, and a server certificate for `localhost` signed by it, both PEM.
struct Pki {
    ca_pem: String,
    cert_pem: String,
    key_pem: String,
}

fn make_pki() -> Pki {
    use rcgen::{BasicConstraints, CertificateParams, IsCa, Issuer, KeyPair};
    let ca_key = KeyPair::generate().unwrap();
    let mut ca_params = CertificateParams::new(Vec::<String>::new()).unwrap();
    ca_params.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
    ca_params
        .distinguished_name
        .push(rcgen::DnType::CommonName, "Canopy test CA");
    let ca_cert = ca_params.self_signed(&ca_key).unwrap();
    let issuer = Issuer::new(ca_params, ca_key);
    let key = KeyPair::generate().unwrap();
    let params = CertificateParams::new(vec!["localhost".to_owned()]).unwrap();
    let cert = params.signed_by(&key, &issuer).unwrap();
    Pki {
        ca_pem: ca_cert.pem(),
        cert_pem: cert.pem(),
        key_pem: key.serialize_pem(),
    }
}

fn tls_config(pki: &Pki) -> ServiceConfig {
    ServiceConfig {
        tls: Some(
            TlsIdentity::from_pem(pki.cert_pem.clone().into(), pki.key_pem.clone().into()).unwrap(),
        ),
        ..secured()
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tls_with_the_ca_and_token_ingests_and_queries() {
    bounded(async {
        let pki = make_pki();
        let server = Server::start(tls_config(&pki)).await;
        let url = format!("https://localhost:{}", server.addr.port());
        let options = ConnectOptions {
            token: Some(token(TOKEN)),
            ca_cert_pem: Some(pki.ca_pem.clone().into()),
            ..ConnectOptions::default()
        };
        let client = MapClient::connect_with(&url, &options).await.unwrap();
        ingest_and_query(&client).await;

        // TLS without the token is still refused.
        let anonymous = MapClient::connect_with(
            &url,
            &ConnectOptions {
                token: None,
                ..options.clone()
            },
        )
        .await
        .unwrap();
        assert_unauthenticated(anonymous.info().await, "missing", "TLS, no token");

        // An IP-address URL with the certificate's name as the domain.
        let by_ip = format!("https://{}", server.addr);
        let client = MapClient::connect_with(
            &by_ip,
            &ConnectOptions {
                domain: Some("localhost".into()),
                ..options.clone()
            },
        )
        .await
        .unwrap();
        assert_eq!(client.info().await.unwrap().frames_ingested, 1);
        server.stop().await;
    })
    .await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tls_refuses_clients_without_the_ca_and_plaintext_clients() {
    bounded(async {
        let pki = make_pki();
        let server = Server::start(tls_config(&pki)).await;
        let port = server.addr.port();
        let url = format!("https://localhost:{port}");

        // No CA: the server's certificate cannot be verified.
        let e = MapClient::connect_with(&url, &with_token(TOKEN))
            .await
            .expect_err("no CA");
        assert!(matches!(e, ClientError::Connect { .. }), "{e}");

        // Another CA: the handshake fails too.
        let other = make_pki();
        let e = MapClient::connect_with(
            &url,
            &ConnectOptions {
                token: Some(token(TOKEN)),
                ca_cert_pem: Some(other.ca_pem.into()),
                ..ConnectOptions::default()
            },
        )
        .await
        .expect_err("wrong CA");
        assert!(matches!(e, ClientError::Connect { .. }), "{e}");
        assert!(e.to_string().to_lowercase().contains("certificate"), "{e}");

        // Plaintext HTTP/2 to the TLS port: the connection or the first call fails, never
        // with an answer.
        let plain = format!("http://127.0.0.1:{port}");
        match MapClient::connect_with(&plain, &with_token(TOKEN)).await {
            Err(e) => assert!(matches!(e, ClientError::Connect { .. }), "{e}"),
            Ok(client) => {
                let e = client.info().await.expect_err("plaintext to a TLS port");
                // Which transport status depends on timing (Unavailable, Cancelled, or
                // Internal for an h2 frame error): any but an answer from the service.
                assert!(
                    matches!(
                        e.code(),
                        Some(Code::Unavailable | Code::Cancelled | Code::Internal | Code::Unknown)
                    ),
                    "{e}"
                );
            }
        }

        // A CA with a plaintext URL is refused before connecting (the token would go out
        // unencrypted).
        let e = MapClient::connect_with(
            &plain,
            &ConnectOptions {
                ca_cert_pem: Some(pki.ca_pem.clone().into()),
                ..ConnectOptions::default()
            },
        )
        .await
        .expect_err("CA with http://");
        assert!(
            matches!(
                e,
                ClientError::InvalidArgument {
                    field: "ca_cert_pem",
                    ..
                }
            ),
            "{e}"
        );
        server.stop().await;
    })
    .await;
}

#[test]
fn tls_identity_refuses_a_key_of_another_certificate() {
    let a = make_pki();
    let b = make_pki();
    let e = TlsIdentity::from_pem(a.cert_pem.into(), b.key_pem.into()).expect_err("mismatch");
    assert!(e.to_string().contains("does not match"), "{e}");
}

fn canopy_binary() -> PathBuf {
    workspace_binary("canopy", "canopy-client")
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn canopy_cli_sends_the_token_from_its_file() {
    bounded(async {
        let bin = canopy_binary();
        assert!(
            bin.exists(),
            "{} is missing: build it with `cargo build -p canopy-client --bin canopy`",
            bin.display()
        );
        let server = Server::start(secured()).await;
        let url = format!("http://{}", server.addr);
        let dir = tempfile::tempdir().unwrap();
        let token_file = dir.path().join("token");
        std::fs::write(&token_file, format!("{TOKEN}\n")).unwrap();
        let run = |with_token: bool| {
            let mut command = Command::new(&bin);
            command.arg("--server").arg(&url);
            if with_token {
                command.arg("--token-file").arg(&token_file);
            }
            command.arg("info");
            tokio::task::spawn_blocking(move || command.output().expect("run canopy"))
        };
        let ok = run(true).await.unwrap();
        assert!(
            ok.status.success(),
            "stderr: {}",
            String::from_utf8_lossy(&ok.stderr)
        );
        assert!(String::from_utf8_lossy(&ok.stdout).contains("resolution"));
        let refused = run(false).await.unwrap();
        assert!(!refused.status.success());
        let stderr = String::from_utf8_lossy(&refused.stderr);
        assert!(
            stderr.contains("Unauthenticated") && stderr.contains("missing"),
            "{stderr}"
        );
        server.stop().await;
    })
    .await;
}
