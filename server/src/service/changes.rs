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
//! - **Limits.** At most [`MAX_SUBSCRIBERS`] streams at once (`RESOURCE_EXHAUSTED` for the
//!   next). A replica's subscribers see the changes it applies from the log, through the same
//!   path.
//!
//! The hook is [`super::state::WriteGuard`]'s drop: every write-lock hold that changed the
//! version publishes what changed since the map's change stamp at the start of the hold.

use std::sync::atomic::{AtomicUsize, Ordering::Relaxed};
use std::sync::{Arc, Mutex, OnceLock, PoisonError};

use canopy_proto::v1 as pb;
use tokio::sync::{mpsc, watch};
use tokio_stream::wrappers::ReceiverStream;
use tonic::Status;

use super::convert;
use super::map_service::MapServer;
use super::state::blocking;
use crate::map::{BrickContent, BrickCoord, BrickRegion, ChangeStamp, OccupancyMap};

/// Changes queued per subscriber before it is dropped as fallen behind.
pub(super) const QUEUE_CHANGES: usize = 256;
/// Subscriptions open at once.
pub(super) const MAX_SUBSCRIBERS: usize = 64;
/// Bricks and blocks per message by default, and at most.
const DEFAULT_PER_MESSAGE: usize = 256;
const MAX_PER_MESSAGE: usize = 4096;
/// Brick coordinates of the deepest tree (keys in `[-2^23, 2^23)`).
const BRICK_LIMIT: i64 = 1 << 20;

/// Why a subscription ended from the server's side.
#[derive(Debug, Clone, Copy)]
enum End {
    /// The change of this version found the queue full.
    FellBehind {
        version: u64,
    },
    ShuttingDown,
}

#[derive(Debug)]
struct Subscriber {
    box_m: ([f64; 3], [f64; 3]),
    per_message: usize,
    tx: mpsc::Sender<Vec<pb::MapChange>>,
    end: Arc<OnceLock<End>>,
}

/// The open subscriptions (see the module docs).
#[derive(Debug)]
pub(crate) struct ChangeHub {
    subs: Mutex<Vec<Subscriber>>,
    /// `subs.len()`, read without the mutex by the apply path.
    open: AtomicUsize,
    closing: watch::Sender<bool>,
}

impl Default for ChangeHub {
    fn default() -> Self {
        Self {
            subs: Mutex::default(),
            open: AtomicUsize::new(0),
            closing: watch::Sender::new(false),
        }
    }
}

impl ChangeHub {
    /// Called under the write lock after a hold that moved the map to `version`: offers each
    /// subscriber what changed since `before`. Never waits on a subscriber.
    pub(super) fn publish(&self, map: &OccupancyMap, before: ChangeStamp, version: u64) {
        if self.open.load(Relaxed) == 0 {
            return;
        }
        let mut subs = self.subs.lock().unwrap_or_else(PoisonError::into_inner);
        let changed = map.bricks_changed_since(before);
        subs.retain(|s| {
            if s.tx.is_closed() {
                return false;
            }
            let range = brick_range(map, s.box_m);
            let messages = changed
                .as_deref()
                .and_then(|c| delta(map, c, range, version, s.per_message))
                .unwrap_or_else(|| full_state(map, range, version, s.per_message));
            match s.tx.try_send(messages) {
                Ok(()) => true,
                Err(mpsc::error::TrySendError::Full(_)) => {
                    let _ = s.end.set(End::FellBehind { version });
                    false
                }
                Err(mpsc::error::TrySendError::Closed(_)) => false,
            }
        });
        self.open.store(subs.len(), Relaxed);
    }

    /// Ends every subscription (server shutdown); later ones are refused.
    pub(crate) fn close(&self) {
        self.closing.send_replace(true);
        let mut subs = self.subs.lock().unwrap_or_else(PoisonError::into_inner);
        for s in subs.drain(..) {
            let _ = s.end.set(End::ShuttingDown);
        }
        self.open.store(0, Relaxed);
    }

    fn add(&self, s: Subscriber) -> Result<(), Status> {
        if *self.closing.borrow() {
            return Err(shutting_down());
        }
        let mut subs = self.subs.lock().unwrap_or_else(PoisonError::into_inner);
        if subs.len() >= MAX_SUBSCRIBERS {
            return Err(Status::resource_exhausted(format!(
                "SubscribeChanges: {MAX_SUBSCRIBERS} subscriptions already open"
            )));
        }
        subs.push(s);
        self.open.store(subs.len(), Relaxed);
        Ok(())
    }
}

fn shutting_down() -> Status {
    Status::unavailable("SubscribeChanges: the server is shutting down; subscribe again")
}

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
        let closing = self.lock.changes().closing.subscribe();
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

/// The bricks overlapping a box on `map`'s grid, inclusive (an empty range, min > max,
/// when the box cannot be read, which validation rules out).
fn brick_range(map: &OccupancyMap, (min, max): ([f64; 3], [f64; 3])) -> (BrickCoord, BrickCoord) {
    match map.box_keys(min, max) {
        Ok((lo, hi)) => (
            lo.map(|k| (k >> 3).clamp(-BRICK_LIMIT, BRICK_LIMIT - 1) as i32),
            hi.map(|k| (k >> 3).clamp(-BRICK_LIMIT, BRICK_LIMIT - 1) as i32),
        ),
        Err(_) => ([1; 3], [0; 3]),
    }
}

fn inside(c: BrickCoord, (min, max): (BrickCoord, BrickCoord)) -> bool {
    (0..3).all(|i| min[i] <= c[i] && c[i] <= max[i])
}

fn coord(c: BrickCoord) -> pb::BrickCoord {
    pb::BrickCoord {
        x: c[0],
        y: c[1],
        z: c[2],
    }
}

fn voxels(c: BrickCoord, known: &[u64; 8], values: &[f32]) -> pb::VoxelBrick {
    let mut mask = Vec::with_capacity(64);
    for w in known {
        mask.extend_from_slice(&w.to_le_bytes());
    }
    let mut logodds = Vec::with_capacity(values.len() * 4);
    for v in values {
        logodds.extend_from_slice(&v.to_le_bytes());
    }
    pb::VoxelBrick {
        coord: Some(coord(c)),
        content: Some(pb::voxel_brick::Content::Voxels(pb::BrickVoxels {
            known_mask: mask,
            logodds_f32: logodds,
        })),
    }
}

/// Splits bricks and blocks into messages of at most `per` items, all of `version`; the
/// first carries `start`. At least one message.
fn messages(
    version: u64,
    start: Option<pb::FullStateStart>,
    bricks: Vec<pb::VoxelBrick>,
    blocks: Vec<pb::UniformBlock>,
    per: usize,
) -> Vec<pb::MapChange> {
    let mut out = vec![pb::MapChange {
        map_version: version,
        full_state: start,
        bricks: Vec::new(),
        blocks: Vec::new(),
        more: false,
    }];
    let mut room = per;
    let new = |out: &mut Vec<pb::MapChange>| {
        out.push(pb::MapChange {
            map_version: version,
            full_state: None,
            bricks: Vec::new(),
            blocks: Vec::new(),
            more: false,
        });
    };
    for b in bricks {
        if room == 0 {
            new(&mut out);
            room = per;
        }
        if let Some(last) = out.last_mut() {
            last.bricks.push(b);
        }
        room -= 1;
    }
    for b in blocks {
        if room == 0 {
            new(&mut out);
            room = per;
        }
        if let Some(last) = out.last_mut() {
            last.blocks.push(b);
        }
        room -= 1;
    }
    let n = out.len();
    for m in &mut out[..n - 1] {
        m.more = true;
    }
    out
}

/// The new values of the listed bricks inside `range`, or `None` when one became unknown
/// (the caller sends a full state).
fn delta(
    map: &OccupancyMap,
    changed: &[BrickCoord],
    range: (BrickCoord, BrickCoord),
    version: u64,
    per: usize,
) -> Option<Vec<pb::MapChange>> {
    let mut bricks = Vec::new();
    for &c in changed.iter().filter(|&&c| inside(c, range)) {
        bricks.push(match map.brick_content(c) {
            BrickContent::Unknown => return None,
            BrickContent::Uniform(v) => pb::VoxelBrick {
                coord: Some(coord(c)),
                content: Some(pb::voxel_brick::Content::UniformLogodds(v)),
            },
            BrickContent::Voxels { known, values } => voxels(c, &known, &values),
        });
    }
    Some(messages(version, None, bricks, Vec::new(), per))
}

/// The full state of the bricks in `range` at `version`.
pub(super) fn full_state(
    map: &OccupancyMap,
    range: (BrickCoord, BrickCoord),
    version: u64,
    per: usize,
) -> Vec<pb::MapChange> {
    let m = map.model();
    let start = pb::FullStateStart {
        resolution_m: map.resolution_m(),
        tree_depth: map.depth(),
        hit_logodds: m.hit,
        miss_logodds: m.miss,
        clamp_min_logodds: m.clamp_min,
        clamp_max_logodds: m.clamp_max,
        occupancy_threshold_logodds: m.occupancy_threshold,
        min_brick: Some(coord(range.0)),
        max_brick: Some(coord(range.1)),
    };
    let (mut bricks, mut blocks) = (Vec::new(), Vec::new());
    if (0..3).all(|i| range.0[i] <= range.1[i]) {
        map.visit_bricks(range.0, range.1, |r| match r {
            BrickRegion::Voxels {
                coord: c,
                known,
                values,
            } => bricks.push(voxels(c, known, values)),
            BrickRegion::Uniform { min, max, logodds } => blocks.push(pb::UniformBlock {
                min: Some(coord(min)),
                max: Some(coord(max)),
                logodds,
            }),
        });
    }
    messages(version, Some(start), bricks, blocks, per)
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn messages_are_split_with_more_on_all_but_the_last() {
        let brick = |x| pb::VoxelBrick {
            coord: Some(coord([x, 0, 0])),
            content: Some(pb::voxel_brick::Content::UniformLogodds(1.0)),
        };
        let m = messages(7, None, (0..5).map(brick).collect(), Vec::new(), 2);
        assert_eq!(m.len(), 3);
        assert_eq!(
            m.iter().map(|m| m.bricks.len()).collect::<Vec<_>>(),
            [2, 2, 1]
        );
        assert_eq!(
            m.iter().map(|m| m.more).collect::<Vec<_>>(),
            [true, true, false]
        );
        assert!(m.iter().all(|m| m.map_version == 7));
        let empty = messages(8, None, Vec::new(), Vec::new(), 2);
        assert_eq!(empty.len(), 1);
        assert!(!empty[0].more && empty[0].bricks.is_empty());
    }
}
