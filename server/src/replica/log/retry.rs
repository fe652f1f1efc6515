//! Trying JetStream calls again: [`patiently`] for the calls a replica cannot go on without,
//! [`until`] a write's deadline, both with the same backoff.

use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

use tokio::time::Instant;

use super::LogError;

/// Waits between tries of a JetStream call: from 50 ms, doubling, up to 250 ms (a new
/// leader is used within that of its election).
#[derive(Debug)]
pub(super) struct Backoff(Duration);

impl Backoff {
    pub(super) fn new() -> Backoff {
        Backoff(Duration::from_millis(50))
    }

    /// The next wait.
    pub(super) fn next(&mut self) -> Duration {
        let wait = self.0;
        self.0 = (self.0 * 2).min(Duration::from_millis(250));
        wait
    }
}

/// Calls `call` until it succeeds, for as long as it takes: a JetStream error (no quorum,
/// a leader being elected, a node lost) is logged and the call tried again with backoff.
/// Other errors are returned. For the calls a replica cannot go on without (bootstrap,
/// following), which wait for NATS rather than give up.
pub(crate) async fn patiently<T, F, Fut>(what: &str, mut call: F) -> Result<T, LogError>
where
    F: FnMut() -> Fut,
    Fut: std::future::Future<Output = Result<T, LogError>>,
{
    let mut backoff = Backoff::new();
    let mut tries = 0u32;
    loop {
        match call().await {
            Ok(v) => return Ok(v),
            Err(e @ LogError::Nats { .. }) => {
                tries += 1;
                // Every try at first, then every tenth.
                if tries <= 3 || tries.is_multiple_of(10) {
                    tracing::warn!(error = %e, tries, "{what}: NATS JetStream not ready; retrying");
                }
                tokio::time::sleep(backoff.next()).await;
            }
            Err(e) => return Err(e),
        }
    }
}

/// Calls `call` until it succeeds or `deadline` passes: a JetStream error is tried again
/// with backoff; the last error is returned once no try is left before the deadline.
pub(super) async fn until<T, F, Fut>(
    deadline: Instant,
    mut call: F,
    retries: &AtomicU64,
) -> Result<T, LogError>
where
    F: FnMut() -> Fut,
    Fut: std::future::Future<Output = Result<T, LogError>>,
{
    let mut backoff = Backoff::new();
    loop {
        match call().await {
            Ok(v) => return Ok(v),
            Err(e @ LogError::Nats { .. }) => {
                let wait = backoff.next();
                if Instant::now() + wait >= deadline {
                    return Err(e);
                }
                retries.fetch_add(1, Ordering::Relaxed);
                tracing::debug!(error = %e, "JetStream write failed; retrying");
                tokio::time::sleep(wait).await;
            }
            Err(e) => return Err(e),
        }
    }
}
