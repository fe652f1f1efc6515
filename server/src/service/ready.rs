//! Services that are routed from the start but installed only once the map is ready.
//!
//! The server answers gRPC health (and reflection, v1 and v1alpha) while it recovers its map,
//! so that probes see `NOT_SERVING` rather than a closed port. A [`Deferred`] service stands
//! in for the map and planner services meanwhile: every call fails with `Unavailable` until
//! [`Deferred::install`] gives it the real service.

use std::convert::Infallible;
use std::sync::{Arc, OnceLock};
use std::task::{Context, Poll};

use tonic::body::Body;
use tonic::codegen::{http, BoxFuture, Service};
use tonic::server::NamedService;
use tonic::Status;

/// A service that answers `Unavailable` with `message` until one is installed (once), then
/// forwards every call to it. Clones share the slot.
#[derive(Debug)]
pub(crate) struct Deferred<S> {
    slot: Arc<OnceLock<S>>,
    message: &'static str,
}

impl<S> Clone for Deferred<S> {
    fn clone(&self) -> Self {
        Self {
            slot: Arc::clone(&self.slot),
            message: self.message,
        }
    }
}

impl<S> Deferred<S> {
    /// An empty slot; calls fail with `Unavailable` and `message` until [`Self::install`].
    pub(crate) fn new(message: &'static str) -> Self {
        Self {
            slot: Arc::new(OnceLock::new()),
            message,
        }
    }

    /// Serves `service` from now on. A second install is ignored (the first stays).
    pub(crate) fn install(&self, service: S) {
        let _ = self.slot.set(service);
    }
}

impl<S: NamedService> NamedService for Deferred<S> {
    const NAME: &'static str = S::NAME;
}

impl<S, B> Service<http::Request<B>> for Deferred<S>
where
    S: Service<http::Request<B>, Response = http::Response<Body>, Error = Infallible>
        + Clone
        + Send
        + 'static,
    S::Future: Send + 'static,
    B: Send + 'static,
{
    type Response = http::Response<Body>;
    type Error = Infallible;
    type Future = BoxFuture<Self::Response, Self::Error>;

    fn poll_ready(&mut self, _cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        // The installed service is readied per call (tonic's generated servers always are).
        Poll::Ready(Ok(()))
    }

    fn call(&mut self, request: http::Request<B>) -> Self::Future {
        match self.slot.get() {
            Some(service) => {
                let mut service = service.clone();
                Box::pin(async move {
                    std::future::poll_fn(|cx| service.poll_ready(cx)).await?;
                    service.call(request).await
                })
            }
            None => {
                let status = Status::unavailable(self.message);
                Box::pin(std::future::ready(Ok(status.into_http())))
            }
        }
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]

    use super::*;

    /// Answers every request with an empty 200 response and counts the calls.
    #[derive(Clone, Default)]
    struct Echo(Arc<std::sync::atomic::AtomicUsize>);

    impl NamedService for Echo {
        const NAME: &'static str = "test.Echo";
    }

    impl Service<http::Request<()>> for Echo {
        type Response = http::Response<Body>;
        type Error = Infallible;
        type Future = BoxFuture<Self::Response, Self::Error>;

        fn poll_ready(&mut self, _cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
            Poll::Ready(Ok(()))
        }

        fn call(&mut self, _request: http::Request<()>) -> Self::Future {
            self.0.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            Box::pin(std::future::ready(Ok(http::Response::new(Body::empty()))))
        }
    }

    fn grpc_status(response: &http::Response<Body>) -> Option<&str> {
        response
            .headers()
            .get("grpc-status")
            .and_then(|v| v.to_str().ok())
    }

    #[tokio::test]
    async fn unavailable_until_installed_then_forwarded() {
        assert_eq!(<Deferred<Echo> as NamedService>::NAME, "test.Echo");
        let mut deferred = Deferred::<Echo>::new("recovering");
        let waiting = deferred.call(http::Request::new(())).await.unwrap();
        // 14 is UNAVAILABLE.
        assert_eq!(grpc_status(&waiting), Some("14"));
        assert_eq!(waiting.headers().get("grpc-message").unwrap(), "recovering");

        let echo = Echo::default();
        let calls = Arc::clone(&echo.0);
        // A clone shares the slot: installing through it serves the original.
        deferred.clone().install(echo);
        let served = deferred.call(http::Request::new(())).await.unwrap();
        assert_eq!(grpc_status(&served), None);
        assert_eq!(calls.load(std::sync::atomic::Ordering::Relaxed), 1);
    }
}
