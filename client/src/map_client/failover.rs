//! Which failures go to the next server, and how long a client of several servers keeps
//! going round them (see the parent module's docs, "Several servers: failover").
//!
//! A pass asks each server once. When every server of a pass fails over (a replica that
//! is recovering, paused, cut off from its log, or killed), the client waits and starts
//! another pass: 100 ms after the first failed pass, doubling up to 1 s, until
//! [`ConnectOptions::retry_for`](super::ConnectOptions::retry_for) has passed since the
//! call's first failure. Then the last server's error is the call's. Any answer (an
//! acknowledgement, in [`MapClient::ingest`]) starts the count again.

use std::future::Future;
use std::time::{Duration, Instant};

use super::{ClientError, MapClient, Result, Server};

/// How long a client of several servers goes on trying them round after a call first
/// fails over, by default: the server's own write timeout (`--nats-write-timeout-ms`),
/// which outlasts a NATS leader election and a replica's restart.
pub const DEFAULT_RETRY_FOR: Duration = Duration::from_secs(30);

/// The pause after the first pass in which every server failed over.
const FIRST_PAUSE: Duration = Duration::from_millis(100);

/// The longest pause between two passes.
const MAX_PAUSE: Duration = Duration::from_secs(1);

/// Whether a call that failed with `status` goes to the next server: `Unavailable`, or a
/// status the transport made from a broken connection (it carries the cause as its source;
/// a server's own statuses come without one), unless it is a deadline or a cancellation.
/// An `Unknown` status that names an HTTP/2 or connection failure is a broken connection
/// too, wherever it was made: a server passes on the error of a request stream whose
/// connection broke (seen with replicas killed behind a proxy), and no server refuses a
/// frame with it. So is a `Cancelled` one that names a closed connection: the transport
/// reports a stream whose connection closed under it that way (seen with a replica killed
/// mid-ingest), while a call the caller cancels names no connection.
pub(super) fn fails_over(status: &tonic::Status) -> bool {
    use std::error::Error as _;
    match status.code() {
        tonic::Code::Unavailable => true,
        tonic::Code::Unknown | tonic::Code::Cancelled
            if names_a_broken_connection(&with_causes(status)) =>
        {
            true
        }
        tonic::Code::Cancelled | tonic::Code::DeadlineExceeded => false,
        _ => status.source().is_some(),
    }
}

/// The status's message followed by its causes (the transport puts the connection's error
/// there: `operation was canceled`, then `transport error`, then `connection closed`).
fn with_causes(status: &tonic::Status) -> String {
    match std::error::Error::source(status) {
        Some(cause) => format!("{}: {}", status.message(), canopy_proto::error_chain(cause)),
        None => status.message().to_owned(),
    }
}

/// `message` is how hyper, h2 or the operating system names a broken connection.
fn names_a_broken_connection(message: &str) -> bool {
    message.starts_with("h2 protocol error")
        || message.starts_with("transport error")
        || ["broken pipe", "connection reset", "connection closed"]
            .iter()
            .any(|m| message.to_ascii_lowercase().contains(m))
}

/// The passes of one call (or, in an ingest, since its last acknowledgement).
#[derive(Debug)]
pub(super) struct Passes {
    retry_for: Duration,
    first_failure: Option<Instant>,
    pause: Duration,
}

impl Passes {
    pub(super) fn new(retry_for: Duration) -> Self {
        Passes {
            retry_for,
            first_failure: None,
            pause: FIRST_PAUSE,
        }
    }

    /// A server failed over: the count starts now if it has not started.
    pub(super) fn failed(&mut self) {
        self.first_failure.get_or_insert_with(Instant::now);
    }

    /// A server answered: the next failure starts the count again.
    pub(super) fn answered(&mut self) {
        self.first_failure = None;
        self.pause = FIRST_PAUSE;
    }

    /// Every server of a pass failed over: how long to wait before the next pass, or `None`
    /// when `retry_for` has passed since the first failure (the call fails).
    pub(super) fn next_pass(&mut self) -> Option<Duration> {
        let since = self
            .first_failure
            .get_or_insert_with(Instant::now)
            .elapsed();
        let left = self.retry_for.checked_sub(since).filter(|l| !l.is_zero())?;
        let pause = self.pause.min(left);
        self.pause = (self.pause * 2).min(MAX_PAUSE);
        Some(pause)
    }
}

impl MapClient {
    /// Runs `call` on the current server and, while it fails over (see [`fails_over`]), on
    /// the next ones, in passes (see the module docs). The server that answers becomes
    /// current.
    pub(super) async fn failover<T, F, Fut>(&self, rpc: &'static str, mut call: F) -> Result<T>
    where
        F: FnMut(&Server) -> Fut,
        Fut: Future<Output = std::result::Result<T, tonic::Status>>,
    {
        let start = self.current_index();
        let n = self.server_count();
        let mut passes = Passes::new(self.retry_for());
        let mut tried = 0;
        loop {
            let (index, server) = self.server(start + tried);
            tried += 1;
            match call(server).await {
                Err(status) if fails_over(&status) => {
                    passes.failed();
                    if tried % n == 0 {
                        match passes.next_pass() {
                            Some(pause) => tokio::time::sleep(pause).await,
                            None => return Err(ClientError::rpc(rpc)(status)),
                        }
                    }
                }
                answer => {
                    if index != start {
                        self.set_current(index);
                    }
                    return answer.map_err(ClientError::rpc(rpc));
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::{fails_over, Passes, MAX_PAUSE};
    use std::time::Duration;
    use tonic::{Code, Status};

    #[test]
    fn broken_connections_fail_over_and_refusals_do_not() {
        let broken = "h2 protocol error: error reading a body from connection: stream closed \
                      because of a broken pipe";
        assert!(fails_over(&Status::new(Code::Unknown, broken)));
        assert!(fails_over(&Status::new(
            Code::Unavailable,
            "frame not logged"
        )));
        assert!(!fails_over(&Status::new(
            Code::Unknown,
            "frame.points: NaN at 3"
        )));
        assert!(!fails_over(&Status::new(Code::InvalidArgument, broken)));
        // A stream whose connection closed under it, as tonic reports it; and a call the
        // caller cancelled.
        let closed = "operation was canceled: transport error: operation was canceled: \
                      connection closed";
        assert!(fails_over(&Status::new(Code::Cancelled, closed)));
        assert!(!fails_over(&Status::new(
            Code::Cancelled,
            "the call was dropped"
        )));
        // The same with the connection's error as the status's cause, as tonic makes it.
        let io = std::io::Error::new(std::io::ErrorKind::BrokenPipe, "connection closed");
        let mut caused = Status::new(Code::Cancelled, "operation was canceled");
        caused.set_source(std::sync::Arc::new(io));
        assert!(fails_over(&caused));
        assert!(!fails_over(&Status::new(
            Code::DeadlineExceeded,
            "deadline"
        )));
    }

    #[test]
    fn passes_pause_longer_each_time_up_to_a_second_and_stop_at_the_deadline() {
        let mut passes = Passes::new(Duration::from_secs(60));
        let pauses: Vec<Duration> = (0..6)
            .map(|_| passes.next_pass().expect("time left"))
            .collect();
        let ms: Vec<u128> = pauses.iter().map(Duration::as_millis).collect();
        assert_eq!(ms, [100, 200, 400, 800, 1000, 1000]);
        assert!(pauses.iter().all(|&p| p <= MAX_PAUSE));
        // An answer starts over.
        passes.answered();
        assert_eq!(passes.next_pass(), Some(Duration::from_millis(100)));

        // No time to retry: one pass.
        let mut once = Passes::new(Duration::ZERO);
        once.failed();
        assert_eq!(once.next_pass(), None);
        // A pause never outlasts the deadline.
        let mut short = Passes::new(Duration::from_millis(30));
        short.failed();
        assert!(short.next_pass().expect("time left") <= Duration::from_millis(30));
        std::thread::sleep(Duration::from_millis(40));
        assert_eq!(short.next_pass(), None);
    }
}
