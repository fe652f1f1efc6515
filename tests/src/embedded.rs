//! Servers inside the test's own process: [`serve`] on an ephemeral port of 127.0.0.1, local
//! or a replica (as its [`ServiceConfig`] says), stopped when dropped.

// Test support: a failure panics, naming the step.
#![allow(clippy::unwrap_used, clippy::missing_panics_doc)]

use std::future::Future;
use std::net::SocketAddr;
use std::time::Duration;

use canopy_proto::v1::map_service_client::MapServiceClient;
use canopy_server::service::{serve, ServeError, ServiceConfig};
use tokio::sync::oneshot;
use tokio::task::JoinHandle;
use tonic::transport::Channel;

/// No test may take longer (debug builds included).
const TEST_LIMIT: Duration = Duration::from_secs(300);
/// The largest message the test clients send and take.
const MESSAGE_LIMIT: usize = 64 << 20;

/// Runs `f` within the time limit of every test; fails the test past it.
pub async fn bounded<T>(f: impl Future<Output = T>) -> T {
    tokio::time::timeout(TEST_LIMIT, f)
        .await
        .expect("test exceeded its time limit")
}

/// An in-process server on an ephemeral port. [`Server::stop`] stops it and checks that
/// serving ended well; dropping it without (a test that failed) asks it to stop and aborts
/// it.
#[derive(Debug)]
pub struct Server {
    /// Where it listens.
    pub addr: SocketAddr,
    stop: Option<oneshot::Sender<()>>,
    task: Option<JoinHandle<Result<(), ServeError>>>,
}

impl Server {
    /// Serves `config` on a fresh port of 127.0.0.1.
    pub async fn start(config: ServiceConfig) -> Server {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = listener.local_addr().unwrap();
        let (stop, stopped) = oneshot::channel();
        let task = tokio::spawn(serve(listener, config, async {
            let _ = stopped.await;
        }));
        Server {
            addr,
            stop: Some(stop),
            task: Some(task),
        }
    }

    /// A channel to the server.
    pub async fn channel(&self) -> Channel {
        tonic::transport::Endpoint::from_shared(format!("http://{}", self.addr))
            .unwrap()
            .connect()
            .await
            .unwrap()
    }

    /// A `MapService` client of the server, with messages up to 64 MiB.
    pub async fn client(&self) -> MapServiceClient<Channel> {
        MapServiceClient::new(self.channel().await)
            .max_decoding_message_size(MESSAGE_LIMIT)
            .max_encoding_message_size(MESSAGE_LIMIT)
    }

    /// Asks the server to stop, waits until it has, and fails the test if serving failed.
    pub async fn stop(mut self) {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
        if let Some(task) = self.task.take() {
            task.await.unwrap().unwrap();
        }
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
        if let Some(task) = self.task.take() {
            task.abort();
        }
    }
}

/// Runs `test` within the time limit on a fresh in-process server, its configuration the
/// default changed by `configure`, with a client of it; then stops the server.
pub async fn on_server(
    configure: impl FnOnce(&mut ServiceConfig),
    test: impl AsyncFnOnce(&Server, MapServiceClient<Channel>),
) {
    bounded(async {
        let mut config = ServiceConfig::default();
        configure(&mut config);
        let server = Server::start(config).await;
        test(&server, server.client().await).await;
        server.stop().await;
    })
    .await;
}
