//! The open change subscriptions, and the messages the apply path builds for them under the
//! write lock that applies a change ([`super::state::WriteGuard`]'s drop): a leaf below the
//! map's lock. What a subscriber receives is [`super::changes`]'s.

use std::sync::atomic::{AtomicUsize, Ordering::Relaxed};
use std::sync::{Arc, Mutex, OnceLock, PoisonError};

use canopy_proto::v1 as pb;
use tokio::sync::{mpsc, watch};
use tonic::Status;

use crate::map::{BrickContent, BrickCoord, BrickRegion, ChangeStamp, OccupancyMap};

/// Changes queued per subscriber before it is dropped as fallen behind.
pub(super) const QUEUE_CHANGES: usize = 256;
/// Subscriptions open at once.
pub(super) const MAX_SUBSCRIBERS: usize = 64;
/// Brick coordinates of the deepest tree (keys in `[-2^23, 2^23)`).
const BRICK_LIMIT: i64 = 1 << 20;

/// Why a subscription ended from the server's side.
#[derive(Debug, Clone, Copy)]
pub(super) enum End {
    /// The change of this version found the queue full.
    FellBehind {
        version: u64,
    },
    ShuttingDown,
}

/// One subscription: its box, its message size, its queue and why it ended.
#[derive(Debug)]
pub(super) struct Subscriber {
    pub(super) box_m: ([f64; 3], [f64; 3]),
    pub(super) per_message: usize,
    pub(super) tx: mpsc::Sender<Vec<pb::MapChange>>,
    pub(super) end: Arc<OnceLock<End>>,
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

    /// Turns true at shutdown ([`Self::close`]).
    pub(super) fn closing(&self) -> watch::Receiver<bool> {
        self.closing.subscribe()
    }

    /// Registers a subscriber. Errors: shutting down, or [`MAX_SUBSCRIBERS`] open.
    pub(super) fn add(&self, s: Subscriber) -> Result<(), Status> {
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

pub(super) fn shutting_down() -> Status {
    Status::unavailable("SubscribeChanges: the server is shutting down; subscribe again")
}

/// The bricks overlapping a box on `map`'s grid, inclusive (an empty range, min > max,
/// when the box cannot be read, which validation rules out).
pub(super) fn brick_range(
    map: &OccupancyMap,
    (min, max): ([f64; 3], [f64; 3]),
) -> (BrickCoord, BrickCoord) {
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
