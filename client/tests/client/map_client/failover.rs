//! Connecting to several servers and failing over between them: calls, retries, resent frames.

use std::sync::atomic::Ordering;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use canopy_client::map_client::frame_from_proto;
use canopy_client::{
    ClientError, ConnectOptions, IngestOptions, LeafFilter, MapClient, MapFormat, Occupancy, Ray,
    UnknownSpace,
};

use super::{frames, ok_frames, serve, State, BOX};

/// A URL nothing listens on: a port bound, then closed.
fn closed_port() -> String {
    let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = listener.local_addr().unwrap();
    drop(listener);
    format!("http://{addr}")
}

#[tokio::test]
async fn connection_errors_say_where_and_why() {
    // A port nothing listens on: bind one, then close it.
    let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = listener.local_addr().unwrap();
    drop(listener);
    let err = MapClient::connect(&addr.to_string()).await.unwrap_err();
    assert!(matches!(err, ClientError::Connect { .. }), "{err:?}");
    let text = err.to_string();
    assert!(text.contains(&format!("http://{addr}")), "{text}");
    assert!(text.to_lowercase().contains("refused"), "{text}");

    let err = MapClient::connect("http://bad host:1").await.unwrap_err();
    assert!(matches!(err, ClientError::InvalidUrl { .. }), "{err:?}");
}

fn state(f: impl FnOnce(&mut State)) -> Arc<State> {
    let mut s = State::default();
    f(&mut s);
    Arc::new(s)
}

#[tokio::test]
async fn a_unary_call_fails_over_from_an_unavailable_server_to_the_next() {
    let down = state(|s| s.unavailable = true);
    let up = Arc::new(State::default());
    let urls = [serve(down.clone()).await, serve(up.clone()).await];
    let client = MapClient::connect_any(&urls, &ConnectOptions::default())
        .await
        .unwrap();
    // The unavailable replica accepts connections: it is current until a call fails there.
    assert_eq!(client.url(), urls[0]);
    assert_eq!(
        client.urls(),
        urls.iter().map(String::as_str).collect::<Vec<_>>()
    );
    assert_eq!(
        client.query_box(BOX.0, BOX.1).await.unwrap(),
        Occupancy::Free
    );
    assert_eq!(client.url(), urls[1], "the server that answered is current");
    assert_eq!(down.calls.load(Ordering::SeqCst), 1);
    assert_eq!(up.calls.load(Ordering::SeqCst), 1);
    // Later calls, on clones too, go straight to it.
    let clone = client.clone();
    assert_eq!(clone.info().await.unwrap().map_version, 45);
    assert_eq!(client.export(MapFormat::Bt).await.unwrap().len(), 15);
    assert_eq!(down.calls.load(Ordering::SeqCst), 1);
    assert_eq!(up.calls.load(Ordering::SeqCst), 3);
    // An error that is not Unavailable is the answer: no other server is asked.
    let ray = Ray {
        origin_world_m: [0.0; 3],
        direction_world: [1.0, 0.0, 0.0],
        max_range_m: -1.0,
        unknown_space: UnknownSpace::Blocked,
    };
    let err = client.cast_rays(&[ray]).await.unwrap_err();
    assert_eq!(err.code(), Some(tonic::Code::InvalidArgument), "{err}");
    assert_eq!(down.calls.load(Ordering::SeqCst), 1);
    assert_eq!(up.calls.load(Ordering::SeqCst), 4);
}

/// Options that try each server once.
fn one_pass() -> ConnectOptions {
    ConnectOptions {
        retry_for: Duration::ZERO,
        ..ConnectOptions::default()
    }
}

#[tokio::test]
async fn with_no_time_to_retry_each_unavailable_server_is_asked_once() {
    let a = state(|s| s.unavailable = true);
    let b = state(|s| s.unavailable = true);
    let urls = [serve(a.clone()).await, serve(b.clone()).await];
    let client = MapClient::connect_any(&urls, &one_pass()).await.unwrap();
    let err = client.info().await.unwrap_err();
    assert_eq!(err.code(), Some(tonic::Code::Unavailable), "{err}");
    assert!(err.to_string().contains("the log is unreachable"), "{err}");
    assert_eq!(a.calls.load(Ordering::SeqCst), 1);
    assert_eq!(b.calls.load(Ordering::SeqCst), 1);
    // Writes fail over the same way; a reset refused everywhere changes nothing.
    let err = client.reset(None).await.unwrap_err();
    assert_eq!(err.code(), Some(tonic::Code::Unavailable), "{err}");
    assert_eq!(a.calls.load(Ordering::SeqCst), 2);
    assert_eq!(b.calls.load(Ordering::SeqCst), 2);
    assert_eq!(client.read_floor(), 0);
}

#[tokio::test]
async fn calls_go_round_the_servers_until_one_comes_back_or_the_retry_time_ends() {
    // Both recovering: each refuses its first three calls. The default retry time
    // outlasts them: the calls succeed, after passes with pauses.
    let a = state(|s| s.unavailable_for_calls = 3);
    let b = state(|s| s.unavailable_for_calls = 3);
    let urls = [serve(a.clone()).await, serve(b.clone()).await];
    let client = MapClient::connect_any(&urls, &ConnectOptions::default())
        .await
        .unwrap();
    let started = Instant::now();
    assert_eq!(client.info().await.unwrap().map_version, 45);
    // a, b, (100 ms) a, b, (200 ms) a, b, (400 ms) a answers.
    assert_eq!(a.calls.load(Ordering::SeqCst), 4);
    assert_eq!(b.calls.load(Ordering::SeqCst), 3);
    assert!(started.elapsed() >= Duration::from_millis(700));
    assert_eq!(client.url(), urls[0]);

    // An ingest too: its frames are acknowledged once a server is back.
    let a = state(|s| s.unavailable_for_calls = 2);
    let b = state(|s| s.unavailable_for_calls = 2);
    let urls = [serve(a.clone()).await, serve(b.clone()).await];
    let client = MapClient::connect_any(&urls, &ConnectOptions::default())
        .await
        .unwrap();
    let summary = client
        .ingest(ok_frames(frames(5, 2)), &IngestOptions::default(), |_| {})
        .await
        .unwrap();
    assert_eq!(summary.frames, 5);
    assert_eq!(a.acked.load(Ordering::SeqCst), 5);
    assert_eq!(b.acked.load(Ordering::SeqCst), 0);

    // Down for good: the call fails once the retry time has passed, not before, having
    // gone round more than once.
    let a = state(|s| s.unavailable = true);
    let b = state(|s| s.unavailable = true);
    let urls = [serve(a.clone()).await, serve(b.clone()).await];
    let options = ConnectOptions {
        retry_for: Duration::from_millis(500),
        ..ConnectOptions::default()
    };
    let client = MapClient::connect_any(&urls, &options).await.unwrap();
    for _ in 0..2 {
        let started = Instant::now();
        let err = client.query_box(BOX.0, BOX.1).await.unwrap_err();
        assert_eq!(err.code(), Some(tonic::Code::Unavailable), "{err}");
        let took = started.elapsed();
        assert!(
            took >= Duration::from_millis(500) && took < Duration::from_secs(5),
            "{took:?}"
        );
        let started = Instant::now();
        let (err, seen) = ingest_until_refused(&client).await;
        assert_eq!(err.code(), Some(tonic::Code::Unavailable), "{err}");
        assert!(seen.is_empty());
        assert!(started.elapsed() >= Duration::from_millis(500));
    }
    assert!(a.calls.load(Ordering::SeqCst) >= 8, "{a:?}");
    assert!(b.calls.load(Ordering::SeqCst) >= 8, "{b:?}");

    // One server: no retry, whatever the options.
    let only = state(|s| s.unavailable_for_calls = 1);
    let client = MapClient::connect_with(&serve(only.clone()).await, &ConnectOptions::default())
        .await
        .unwrap();
    let err = client.info().await.unwrap_err();
    assert_eq!(err.code(), Some(tonic::Code::Unavailable), "{err}");
    assert_eq!(only.calls.load(Ordering::SeqCst), 1);
}

#[tokio::test]
async fn a_closed_port_fails_over_to_the_next_server() {
    let up = Arc::new(State::default());
    let good = serve(up.clone()).await;
    let closed = closed_port();

    // connect_any skips a server it cannot connect to.
    let client = MapClient::connect_any(
        &[closed.as_str(), good.as_str()],
        &ConnectOptions::default(),
    )
    .await
    .unwrap();
    assert_eq!(client.url(), good);

    // A current server whose port is closed by the time of the call: the call fails over.
    let lazy = tonic::transport::Endpoint::from_shared(closed.clone())
        .unwrap()
        .connect_lazy();
    let eager = tonic::transport::Endpoint::from_shared(good.clone())
        .unwrap()
        .connect_lazy();
    let client =
        MapClient::from_channels([(lazy, closed.clone()), (eager, good.clone())], None).unwrap();
    assert_eq!(client.url(), closed);
    let leaves = client
        .stream_leaves(BOX, LeafFilter::default())
        .await
        .unwrap();
    assert_eq!(leaves.len(), 5);
    assert_eq!(client.url(), good);
    assert!(
        client.serving().await.is_err(),
        "the mock has no health service"
    );

    // None reachable: every URL with its cause.
    let other = closed_port();
    let err = MapClient::connect_any(
        &[closed.as_str(), other.as_str()],
        &ConnectOptions::default(),
    )
    .await
    .unwrap_err();
    assert!(matches!(err, ClientError::NoServerReachable { ref failures } if failures.len() == 2));
    let text = err.to_string();
    assert!(
        text.starts_with("cannot connect to any of 2 servers: cannot connect to")
            && text.contains(&closed)
            && text.contains(&other)
            && text.to_lowercase().contains("refused"),
        "{text}"
    );
    // One URL: the error of connect_with, as before.
    let err = MapClient::connect_any(&[closed.as_str()], &ConnectOptions::default())
        .await
        .unwrap_err();
    assert!(matches!(err, ClientError::Connect { .. }), "{err:?}");
    let no_urls: [&str; 0] = [];
    let err = MapClient::connect_any(&no_urls, &ConnectOptions::default())
        .await
        .unwrap_err();
    assert!(
        matches!(err, ClientError::InvalidArgument { field: "urls", .. }),
        "{err:?}"
    );
    // A bad URL anywhere in the list connects nothing.
    let err = MapClient::connect_any(
        &[good.as_str(), "http://bad host:1"],
        &ConnectOptions::default(),
    )
    .await
    .unwrap_err();
    assert!(matches!(err, ClientError::InvalidUrl { .. }), "{err:?}");
}

#[tokio::test]
async fn ingest_resends_the_unacknowledged_frames_to_the_next_server() {
    for window in [1usize, 4] {
        // The first replica acknowledges frames 0, 1 and 2, then loses its log.
        let first = state(|s| s.unavailable_after_acks = Some(3));
        let second = Arc::new(State::default());
        let urls = [serve(first.clone()).await, serve(second.clone()).await];
        let client = MapClient::connect_any(&urls, &ConnectOptions::default())
            .await
            .unwrap();
        let options = IngestOptions {
            window,
            ..IngestOptions::default()
        };
        let mut seen = Vec::new();
        let summary = client
            .ingest(ok_frames(frames(20, 3)), &options, |ack| {
                seen.push((ack.sequence, ack.map_version))
            })
            .await
            .unwrap();
        // Every frame reported acknowledged exactly once, in order: 0-2 by the first
        // replica (versions 1-3), then 3-19 by the second (its own versions 1-17).
        let expected: Vec<(u64, u64)> = (0..3)
            .map(|s| (s, s + 1))
            .chain((3..20).map(|s| (s, s - 2)))
            .collect();
        assert_eq!(seen, expected, "window {window}");
        assert_eq!(summary.frames, 20);
        assert_eq!(summary.points, 60);
        // The first replica got frames 0-2 and up to a window more; the second got exactly
        // those not acknowledged, from the first of them on, each once.
        let got = first.sequences();
        assert!(
            got.len() >= 3
                && got.len() <= 3 + window
                && got == (0..got.len() as u64).collect::<Vec<_>>(),
            "window {window}: first replica got {got:?}"
        );
        assert_eq!(
            second.sequences(),
            (3..20).collect::<Vec<_>>(),
            "window {window}"
        );
        assert_eq!(client.url(), urls[1]);
        assert!(second.max_in_flight.load(Ordering::SeqCst) <= window as u64);
        // The frames resent are those sent, byte for byte.
        let sent = frames(20, 3);
        for msg in second.frames.lock().unwrap().iter() {
            assert_eq!(frame_from_proto(msg).unwrap(), sent[msg.sequence as usize]);
        }
        // Every frame carries its idempotency key, the same on both replicas: one session
        // for the call, numbered by the frame's place in it.
        let keys: Vec<_> = first
            .frames
            .lock()
            .unwrap()
            .iter()
            .chain(second.frames.lock().unwrap().iter())
            .map(|f| (f.sequence, f.idempotency_key.clone().expect("a key")))
            .collect();
        let session = &keys[0].1.session_id;
        assert_eq!(session.len(), 16);
        for (sequence, key) in &keys {
            assert_eq!((&key.session_id, key.sequence), (session, *sequence));
        }
    }
    // Each call is a session of its own.
    let state = Arc::new(State::default());
    let client = MapClient::connect(&serve(state.clone()).await)
        .await
        .unwrap();
    for _ in 0..2 {
        client
            .ingest(ok_frames(frames(1, 3)), &IngestOptions::default(), |_| {})
            .await
            .unwrap();
    }
    let frames = state.frames.lock().unwrap();
    let session = |i: usize| frames[i].idempotency_key.clone().unwrap().session_id;
    assert_ne!(session(0), session(1), "two calls shared a session");
}

/// Ingests 20 frames through `client`, which must be refused: the error and the sequences
/// acknowledged before it.
async fn ingest_until_refused(client: &MapClient) -> (ClientError, Vec<u64>) {
    let mut seen = Vec::new();
    let err = client
        .ingest(ok_frames(frames(20, 2)), &IngestOptions::default(), |ack| {
            seen.push(ack.sequence)
        })
        .await
        .unwrap_err();
    (err, seen)
}

#[tokio::test]
async fn ingest_reports_no_frame_acknowledged_that_no_server_acknowledged() {
    let first = state(|s| s.unavailable_after_acks = Some(2));
    let second = state(|s| s.unavailable_after_acks = Some(3));
    let urls = [serve(first.clone()).await, serve(second.clone()).await];
    let client = MapClient::connect_any(&urls, &one_pass()).await.unwrap();
    let (err, seen) = ingest_until_refused(&client).await;
    // 0-1 on the first, 2-4 on the second; after the second's ack the first is tried
    // again, and refuses at once (its ack budget is spent), which ends the pass and, with
    // no time to retry, the call.
    assert_eq!(err.code(), Some(tonic::Code::Unavailable), "{err}");
    assert_eq!(seen, [0, 1, 2, 3, 4]);
    assert_eq!(client.read_floor(), 3);

    // One server: no failover, the status is the error, as before.
    let only = state(|s| s.unavailable_after_acks = Some(2));
    let client = MapClient::connect(&serve(only.clone()).await)
        .await
        .unwrap();
    let (err, seen) = ingest_until_refused(&client).await;
    assert_eq!(err.code(), Some(tonic::Code::Unavailable), "{err}");
    assert_eq!(seen, [0, 1]);
}

/// A TCP proxy on 127.0.0.1:0 in front of `upstream`, whose connections `cut` drops at once
/// (as a killed server's would go), refusing new ones from then on.
struct Proxy {
    url: String,
    tasks: Arc<Mutex<Vec<tokio::task::JoinHandle<()>>>>,
}

impl Proxy {
    async fn start(upstream: &str) -> Proxy {
        let upstream = upstream.trim_start_matches("http://").to_owned();
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let url = format!("http://{}", listener.local_addr().unwrap());
        let tasks: Arc<Mutex<Vec<tokio::task::JoinHandle<()>>>> = Arc::default();
        let registry = tasks.clone();
        let accept = tokio::spawn(async move {
            while let Ok((mut inbound, _)) = listener.accept().await {
                let upstream = upstream.clone();
                let pipe = tokio::spawn(async move {
                    if let Ok(mut outbound) = tokio::net::TcpStream::connect(upstream).await {
                        let _ = tokio::io::copy_bidirectional(&mut inbound, &mut outbound).await;
                    }
                });
                registry.lock().unwrap().push(pipe);
            }
        });
        tasks.lock().unwrap().push(accept);
        Proxy { url, tasks }
    }

    /// Drops every connection and the listener.
    fn cut(&self) {
        for task in self.tasks.lock().unwrap().drain(..) {
            task.abort();
        }
    }
}

#[tokio::test]
async fn ingest_goes_on_at_the_next_server_when_the_connection_breaks() {
    let first = Arc::new(State {
        ack_delay: Duration::from_millis(2),
        ..State::default()
    });
    let second = Arc::new(State::default());
    let proxy = Proxy::start(&serve(first.clone()).await).await;
    let second_url = serve(second.clone()).await;
    let client = MapClient::connect_any(
        &[proxy.url.as_str(), &second_url],
        &ConnectOptions::default(),
    )
    .await
    .unwrap();
    let observer = client.clone();
    let mut seen = Vec::new();
    let summary = client
        .ingest(ok_frames(frames(30, 2)), &IngestOptions::default(), |ack| {
            seen.push((ack.sequence, observer.url().to_owned()));
            if ack.sequence == 9 {
                // The first server "dies" with frames in flight and acks on the wire.
                proxy.cut();
            }
        })
        .await
        .unwrap();
    assert_eq!(summary.frames, 30);
    let sequences: Vec<u64> = seen.iter().map(|(s, _)| *s).collect();
    assert_eq!(
        sequences,
        (0..30).collect::<Vec<_>>(),
        "each frame acked once"
    );
    // The frames acknowledged through the first server, then the rest through the second,
    // which got exactly those, from the first one not acknowledged.
    let k = seen.iter().take_while(|(_, url)| *url == proxy.url).count() as u64;
    assert!(k >= 10, "{k}");
    assert!(seen[k as usize..].iter().all(|(_, url)| *url == second_url));
    assert_eq!(second.sequences(), (k..30).collect::<Vec<_>>());
}
