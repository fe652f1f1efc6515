//! `SubscribeChanges`: the map's changes inside a box, streamed as exact brick values.
//!
//! # What a subscriber receives
//!
//! A subscriber follows the *bricks* (8×8×8 voxels, `key >> 3` per axis) that overlap its
//! box at the map's current resolution. The stream is a sequence of [`pb::MapChange`]
//! messages, each tagged with a map version; a version may span several messages (all but
//! its last have `more` set, each holds at most `max_bricks_per_message` bricks and
//! blocks). Applying every message in order (a full state drops what was held first) gives,
//! after the last message of a version, exactly the server's voxel values of the followed
//! bricks at that version: the f32 log-odds bits and which voxels are known.
//!
//! - **Full state.** With `full_state`, or with an `after_version` that is not the current
//!   version (the server keeps no history of changes, so it cannot replay an older one, and
//!   a newer one is another map's), the stream starts with the box's full state at the
//!   current version: `full_state` set on its first message (resolution, tree depth, sensor
//!   model, brick range), then every known brick in the range, with pruned nodes as
//!   [`pb::UniformBlock`]s cut to the range. With `after_version` equal to the current
//!   version, the changes follow at once.
//! - **Changes.** Every applied change (a frame; a reset, an import, and any change to come
//!   such as a box clear) is one version, and the subscriber gets one message (or several)
//!   for it, even when nothing in its box changed (no bricks: the version alone), so it
//!   always knows which version it holds. A change that the map's change log lists brick by
//!   brick is sent as the new values of its bricks inside the range. A change that may have
//!   changed anything (a reset, an import, a clear or fill, a log too long to list, a brick
//!   that became unknown), is sent as a new full state of the box at that version.
//! - **Falling behind.** Each subscriber has a queue of [`QUEUE_CHANGES`] changes. The apply
//!   path builds a change's messages under the write lock that applies it (so they are
//!   exactly that version's values) and offers them to each queue without waiting: a full
//!   queue drops the subscriber, whose stream then ends, after the changes already queued,
//!   with `ABORTED` naming the first version it missed. It must subscribe again (with
//!   `full_state`). So a slow subscriber costs the writers nothing but the copy of the
//!   changed bricks in its box.
//! - **Shutdown.** At server shutdown every stream ends with `UNAVAILABLE`.
//! - **Limits.** At most [`MAX_SUBSCRIBERS`](super::change_hub::MAX_SUBSCRIBERS) streams at
//!   once (`RESOURCE_EXHAUSTED` for the next). A replica's subscribers see the changes it
//!   applies from the log, through the same path.
//!
//! The hook is [`super::state::WriteGuard`]'s drop: every write-lock hold that changed the
//! version publishes what changed since the map's change stamp at the start of the hold.

use std::sync::{Arc, OnceLock};

use canopy_proto::v1 as pb;
use tokio::sync::{mpsc, watch};
use tokio_stream::wrappers::ReceiverStream;
use tonic::Status;

use super::change_hub::{brick_range, full_state, shutting_down, End, Subscriber, QUEUE_CHANGES};
use super::convert;
use super::server::MapServer;
use super::state::blocking;

/// Bricks and blocks per message by default, and at most.
const DEFAULT_PER_MESSAGE: usize = 256;
const MAX_PER_MESSAGE: usize = 4096;

/// Where a subscription starts.
#[derive(Debug, Clone, Copy)]
enum Start {
    FullState,
    After(u64),
}

impl MapServer {
    /// Validates the request, registers the subscriber and reads the full state (when
    /// needed) under one read-lock hold, so no change falls between the two; then streams.
    pub(super) async fn open_subscription(
        &self,
        r: pb::SubscribeChangesRequest,
    ) -> Result<ReceiverStream<Result<pb::MapChange, Status>>, Status> {
        let pb::SubscribeChangesRequest {
            r#box,
            start,
            max_bricks_per_message,
        } = r;
        let box_m = convert::box_m(r#box, "box")?;
        let start = match start {
            Some(pb::subscribe_changes_request::Start::FullState(_)) => Start::FullState,
            Some(pb::subscribe_changes_request::Start::AfterVersion(v)) => Start::After(v),
            None => {
                return Err(Status::invalid_argument(
                    "start: required (full_state or after_version)",
                ))
            }
        };
        let per_message = match max_bricks_per_message as usize {
            0 => DEFAULT_PER_MESSAGE,
            n if n > MAX_PER_MESSAGE => {
                return Err(Status::invalid_argument(format!(
                    "max_bricks_per_message: {n} exceeds the limit of {MAX_PER_MESSAGE}"
                )))
            }
            n => n,
        };
        let (tx, rx) = mpsc::channel(QUEUE_CHANGES);
        let end = Arc::new(OnceLock::new());
        let lock = self.lock.clone();
        let hub = self.lock.changes();
        let sub = Subscriber {
            box_m,
            per_message,
            tx,
            end: Arc::clone(&end),
        };
        let first = blocking(move || {
            let shared = lock.read_unrecorded();
            let fresh = match start {
                Start::After(v) => v != shared.version,
                Start::FullState => true,
            };
            hub.add(sub)?;
            let range = brick_range(&shared.map, box_m);
            Ok(fresh.then(|| full_state(&shared.map, range, shared.version, per_message)))
        })
        .await?;
        let (out, stream) = mpsc::channel(4);
        let closing = self.lock.changes().closing();
        tokio::spawn(forward(first.unwrap_or_default(), rx, out, end, closing));
        Ok(ReceiverStream::new(stream))
    }
}

/// Sends the full state, then each queued change, until the client goes, the queue is
/// dropped (fallen behind: `ABORTED`) or the server shuts down (`UNAVAILABLE`).
async fn forward(
    first: Vec<pb::MapChange>,
    mut rx: mpsc::Receiver<Vec<pb::MapChange>>,
    out: mpsc::Sender<Result<pb::MapChange, Status>>,
    end: Arc<OnceLock<End>>,
    mut closing: watch::Receiver<bool>,
) {
    for m in first {
        if !send(&out, Ok(m), &mut closing).await {
            return;
        }
    }
    loop {
        let batch = tokio::select! {
            b = rx.recv() => b,
            _ = out.closed() => return,
            _ = closing.wait_for(|&c| c) => None,
        };
        match batch {
            Some(batch) => {
                for m in batch {
                    if !send(&out, Ok(m), &mut closing).await {
                        return;
                    }
                }
            }
            None => {
                let status = match end.get() {
                    Some(End::FellBehind { version }) => Status::aborted(format!(
                        "SubscribeChanges: fell behind: the change of map version {version} \
                         found the queue of {QUEUE_CHANGES} changes full; versions before it \
                         were sent; subscribe again with full_state"
                    )),
                    Some(End::ShuttingDown) | None => shutting_down(),
                };
                let _ =
                    tokio::time::timeout(std::time::Duration::from_secs(1), out.send(Err(status)))
                        .await;
                return;
            }
        }
    }
}

/// Sends one message, unless the client went or the server is shutting down (`false`).
async fn send(
    out: &mpsc::Sender<Result<pb::MapChange, Status>>,
    m: Result<pb::MapChange, Status>,
    closing: &mut watch::Receiver<bool>,
) -> bool {
    tokio::select! {
        sent = out.send(m) => sent.is_ok(),
        _ = closing.wait_for(|&c| c) => false,
    }
}
