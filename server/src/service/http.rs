//! The HTTP/1.1 listener (`--metrics-listen`, `--http-listen`; served by hyper): `GET
//! /metrics` ([`Metrics::render`]) and, with `--http-listen`, the web viewer's routes
//! ([`super::viewer`]). One request per connection.

use std::convert::Infallible;
use std::sync::Arc;
use std::time::Duration;

use http_body_util::Full;
use hyper::body::{Bytes, Incoming};
use hyper::header::{HeaderValue, ALLOW, CONTENT_TYPE};
use hyper::server::conn::http1;
use hyper::service::service_fn;
use hyper::{Method, Request, Response, StatusCode};
use hyper_util::rt::{TokioIo, TokioTimer};
use tokio::net::TcpListener;

use super::metrics::Metrics;
use super::viewer::Viewer;

/// The longest request head read, bytes; a longer one is answered 431 and closed (hyper's
/// smallest allowed buffer).
const MAX_REQUEST_HEAD: usize = 8 << 10;
/// A connection that has not sent its request head and received the answer in this time is
/// dropped.
const REQUEST_TIMEOUT: Duration = Duration::from_secs(10);
/// The path served.
const METRICS_PATH: &str = "/metrics";
/// Content type of the text exposition format.
const EXPOSITION_TYPE: &str = "text/plain; version=0.0.4; charset=utf-8";

/// Serves `GET /metrics` (and `HEAD`), with `viewer` also the viewer's routes, over
/// HTTP/1.1 on `listener` until `shutdown` completes; one request per connection
/// (`Connection: close`). Other paths get 404, other methods 405.
pub(crate) async fn serve_http(
    listener: TcpListener,
    metrics: Arc<Metrics>,
    viewer: Option<Viewer>,
    shutdown: impl std::future::Future<Output = ()>,
) {
    tokio::pin!(shutdown);
    let mut http = http1::Builder::new();
    http.timer(TokioTimer::new())
        .header_read_timeout(REQUEST_TIMEOUT)
        .max_buf_size(MAX_REQUEST_HEAD)
        .keep_alive(false);
    loop {
        let stream = tokio::select! {
            () = &mut shutdown => return,
            r = listener.accept() => match r {
                Ok((stream, _)) => stream,
                Err(e) => {
                    // E.g. out of file descriptors: back off instead of spinning.
                    tracing::warn!(error = %e, "metrics: accept failed");
                    tokio::time::sleep(Duration::from_millis(100)).await;
                    continue;
                }
            },
        };
        let metrics = Arc::clone(&metrics);
        let viewer = viewer.clone();
        let service = service_fn(move |request: Request<Incoming>| {
            let metrics = Arc::clone(&metrics);
            let viewer = viewer.clone();
            async move { Ok::<_, Infallible>(answer(&request, &metrics, viewer.as_ref()).await) }
        });
        let connection = http.serve_connection(TokioIo::new(stream), service);
        tokio::spawn(async move {
            match tokio::time::timeout(REQUEST_TIMEOUT, connection).await {
                Ok(Ok(())) => {}
                Ok(Err(e)) => tracing::debug!(error = %e, "metrics: connection failed"),
                Err(e) => tracing::debug!(error = %e, "metrics: request timed out"),
            }
        });
    }
}

/// The answer to one request (hyper leaves the body out for `HEAD`).
async fn answer(
    request: &Request<Incoming>,
    metrics: &Metrics,
    viewer: Option<&Viewer>,
) -> Response<Full<Bytes>> {
    let plain = |status: StatusCode, body: &'static str| {
        let mut response = Response::new(Full::new(Bytes::from_static(body.as_bytes())));
        *response.status_mut() = status;
        response
            .headers_mut()
            .insert(CONTENT_TYPE, HeaderValue::from_static("text/plain"));
        response
    };
    let path = request.uri().path();
    let viewed = viewer.filter(|_| Viewer::routes(path));
    if path != METRICS_PATH && viewed.is_none() {
        return plain(StatusCode::NOT_FOUND, "not found\n");
    }
    if request.method() != Method::GET && request.method() != Method::HEAD {
        let mut response = plain(StatusCode::METHOD_NOT_ALLOWED, "method not allowed\n");
        response
            .headers_mut()
            .insert(ALLOW, HeaderValue::from_static("GET, HEAD"));
        return response;
    }
    if let Some(viewer) = viewed {
        return viewer.answer(request.uri(), request.headers()).await;
    }
    let mut response = Response::new(Full::new(Bytes::from(metrics.render())));
    response
        .headers_mut()
        .insert(CONTENT_TYPE, HeaderValue::from_static(EXPOSITION_TYPE));
    response
}

#[cfg(test)]
mod tests {
    use tokio::io::{AsyncReadExt as _, AsyncWriteExt as _};

    use super::*;

    /// Sends `request` to a fresh endpoint and returns the whole answer (the endpoint
    /// closes the connection after it).
    async fn exchange(request: &[u8]) -> String {
        exchange_with(request, None).await
    }

    /// [`exchange`] with an endpoint that also serves `viewer`.
    async fn exchange_with(request: &[u8], viewer: Option<Viewer>) -> String {
        let listener = TcpListener::bind("127.0.0.1:0").await.expect("bind");
        let addr = listener.local_addr().expect("address");
        let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
        let server = tokio::spawn(serve_http(
            listener,
            Arc::new(Metrics::default()),
            viewer,
            async move {
                let _ = stopped.await;
            },
        ));
        let mut stream = tokio::net::TcpStream::connect(addr).await.expect("connect");
        stream.write_all(request).await.expect("send");
        let mut answer = Vec::new();
        let read = stream.read_to_end(&mut answer);
        tokio::time::timeout(Duration::from_secs(5), read)
            .await
            .expect("the endpoint closes the connection")
            .expect("read");
        let _ = stop.send(());
        server.await.expect("server task");
        String::from_utf8(answer).expect("UTF-8 answer")
    }

    #[tokio::test]
    async fn endpoint_answers_metrics_and_refuses_the_rest() {
        let get = exchange(b"GET /metrics?x=1 HTTP/1.1\r\nHost: h\r\n\r\n").await;
        assert!(get.starts_with("HTTP/1.1 200 OK\r\n"), "{get}");
        assert!(get.contains(EXPOSITION_TYPE), "{get}");
        assert!(get.contains("connection: close"), "{get}");
        assert!(get.contains("\r\n\r\n# HELP canopy_"), "{get}");
        assert!(get.ends_with("canopy_ready 0\n"), "{get}");

        let head = exchange(b"HEAD /metrics HTTP/1.1\r\nHost: h\r\n\r\n").await;
        assert!(head.starts_with("HTTP/1.1 200 OK\r\n"), "{head}");
        assert!(head.ends_with("\r\n\r\n"), "no body: {head}");

        let other = exchange(b"GET /nope HTTP/1.1\r\nHost: h\r\n\r\n").await;
        assert!(other.starts_with("HTTP/1.1 404 Not Found\r\n"), "{other}");
        let post = exchange(b"POST /metrics HTTP/1.1\r\nHost: h\r\n\r\n").await;
        assert!(
            post.starts_with("HTTP/1.1 405 Method Not Allowed\r\n"),
            "{post}"
        );
        assert!(post.contains("allow: GET, HEAD"), "{post}");

        // A head that fills the buffer without ending (exactly, so that nothing is left
        // unread when the endpoint closes, which would reset the connection).
        let mut big = b"GET /metrics HTTP/1.1\r\nX-Big: ".to_vec();
        big.resize(MAX_REQUEST_HEAD, b'a');
        let big = exchange(&big).await;
        assert!(
            big.starts_with("HTTP/1.1 431 Request Header Fields Too Large\r\n"),
            "{big}"
        );
    }

    #[tokio::test]
    async fn the_viewer_is_served_only_where_asked_and_its_data_needs_the_token() {
        let page = exchange(b"GET / HTTP/1.1\r\nHost: h\r\n\r\n").await;
        assert!(page.starts_with("HTTP/1.1 404 Not Found\r\n"), "{page}");
        let token = crate::service::BearerToken::new("s3cret").expect("valid");
        let viewer = || Some(Viewer::new(Some(token.clone())));
        let page = exchange_with(b"GET / HTTP/1.1\r\nHost: h\r\n\r\n", viewer()).await;
        assert!(page.starts_with("HTTP/1.1 200 OK\r\n"), "{page}");
        assert!(page.contains("<script src=\"viewer.js\">"), "{page}");
        let script = exchange_with(b"GET /viewer.js HTTP/1.1\r\nHost: h\r\n\r\n", viewer()).await;
        assert!(script.contains("text/javascript"), "{}", &script[..200]);
        let info = b"GET /api/info HTTP/1.1\r\nHost: h\r\n\r\n";
        let refused = exchange_with(info, viewer()).await;
        assert!(
            refused.starts_with("HTTP/1.1 401 Unauthorized\r\n"),
            "{refused}"
        );
        assert!(!refused.contains("s3cret"), "{refused}");
        let authed = b"GET /api/info HTTP/1.1\r\nHost: h\r\nAuthorization: Bearer s3cret\r\n\r\n";
        let early = exchange_with(authed, viewer()).await;
        assert!(
            early.starts_with("HTTP/1.1 503 Service Unavailable\r\n"),
            "{early}"
        );
        let post = exchange_with(b"POST / HTTP/1.1\r\nHost: h\r\n\r\n", viewer()).await;
        assert!(
            post.starts_with("HTTP/1.1 405 Method Not Allowed\r\n"),
            "{post}"
        );
        let metrics = exchange_with(b"GET /metrics HTTP/1.1\r\nHost: h\r\n\r\n", viewer()).await;
        assert!(
            metrics.starts_with("HTTP/1.1 200 OK\r\n"),
            "open: {metrics}"
        );
    }
}
