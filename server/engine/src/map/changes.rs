//! Which bricks changed value, batch by batch: what lets a [`super::ScanUpdate`] checked
//! against the map at one moment be applied exactly at a later one.
//!
//! Every batch of changes (one scan applied, one fill, a clear) gets a stamp unique
//! across all maps in the process, and the log keeps the coordinates of the bricks whose
//! voxel values it changed. A map's history is the sequence of its stamps; a clone shares
//! the history up to the clone and then gets stamps of its own, so a stamp found in a
//! map's log proves that the map went through that state. The log is bounded: a stamp
//! that has fallen off it, like one from another map, answers "unknown".

use std::collections::VecDeque;
use std::sync::atomic::{AtomicU64, Ordering};

/// Stamps of change batches, unique in the process.
static NEXT_STAMP: AtomicU64 = AtomicU64::new(1);

/// Batches kept at most.
const MAX_BATCHES: usize = 64;
/// Brick coordinates kept at most over all batches (2 MB); the newest batch is always kept.
const MAX_COORDS: usize = 1 << 18;

/// One batch: its stamp and the packed coordinates of the bricks it changed, or `None`
/// when it may have changed anything (a clear, a fill).
#[derive(Debug, Clone)]
struct Batch {
    stamp: u64,
    coords: Option<Vec<u64>>,
}

/// The log (see the module docs).
#[derive(Debug, Clone)]
pub(crate) struct Changes {
    batches: VecDeque<Batch>,
    coords: usize,
}

impl Default for Changes {
    /// A new map's log: one batch, the map's creation, that nothing can come before.
    fn default() -> Self {
        let mut log = Changes {
            batches: VecDeque::new(),
            coords: 0,
        };
        log.push(None);
        log
    }
}

impl Changes {
    /// The stamp of the map's current state.
    pub fn stamp(&self) -> u64 {
        self.batches.back().map_or(0, |b| b.stamp)
    }

    /// Records a batch that changed the bricks at these packed coordinates.
    pub fn record(&mut self, coords: Vec<u64>) {
        self.push(Some(coords));
    }

    /// Records a batch that may have changed any voxel.
    pub fn record_all(&mut self) {
        self.push(None);
    }

    fn push(&mut self, coords: Option<Vec<u64>>) {
        self.coords += coords.as_ref().map_or(0, Vec::len);
        self.batches.push_back(Batch {
            stamp: NEXT_STAMP.fetch_add(1, Ordering::Relaxed),
            coords,
        });
        while self.batches.len() > MAX_BATCHES
            || (self.coords > MAX_COORDS && self.batches.len() > 1)
        {
            if let Some(old) = self.batches.pop_front() {
                self.coords -= old.coords.as_ref().map_or(0, Vec::len);
            }
        }
    }

    /// The packed coordinates of every brick changed since the state `stamp` (with
    /// repeats), or `None` when that is unknown: the stamp is not in this map's retained
    /// history, or a batch since then may have changed anything.
    pub fn since(&self, stamp: u64) -> Option<impl Iterator<Item = u64> + '_> {
        let at = self.batches.iter().rposition(|b| b.stamp == stamp)?;
        let later = self.batches.range(at + 1..);
        if later.clone().any(|b| b.coords.is_none()) {
            return None;
        }
        Some(later.flat_map(|b| b.coords.iter().flatten().copied()))
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn since_lists_later_batches_only() {
        let mut log = Changes::default();
        let s0 = log.stamp();
        log.record(vec![1, 2]);
        let s1 = log.stamp();
        log.record(vec![3]);
        assert_ne!(s0, s1);
        assert_eq!(log.since(s0).unwrap().collect::<Vec<_>>(), [1, 2, 3]);
        assert_eq!(log.since(s1).unwrap().collect::<Vec<_>>(), [3]);
        assert_eq!(log.since(log.stamp()).unwrap().count(), 0);
    }

    #[test]
    fn unknown_stamps_and_wholesale_changes_answer_none() {
        let mut log = Changes::default();
        let other = Changes::default();
        assert!(log.since(other.stamp()).is_none(), "another map's state");
        let s = log.stamp();
        log.record(vec![7]);
        log.record_all();
        assert!(log.since(s).is_none(), "a clear since");
        let after = log.stamp();
        log.record(vec![8]);
        assert_eq!(log.since(after).unwrap().collect::<Vec<_>>(), [8]);
    }

    #[test]
    fn a_clone_diverges_with_stamps_of_its_own() {
        let mut a = Changes::default();
        a.record(vec![1]);
        let shared = a.stamp();
        let mut b = a.clone();
        a.record(vec![2]);
        b.record(vec![3]);
        // `a`'s newest state never happened to `b`.
        assert!(b.since(a.stamp()).is_none());
        assert_eq!(b.since(shared).unwrap().collect::<Vec<_>>(), [3]);
    }

    #[test]
    fn the_log_is_bounded_and_forgets_old_states() {
        let mut log = Changes::default();
        let first = log.stamp();
        for i in 0..MAX_BATCHES as u64 {
            log.record(vec![i]);
        }
        assert!(log.since(first).is_none());
        let s = log.stamp();
        log.record(vec![0; MAX_COORDS + 1]);
        assert!(log.since(s).is_none(), "dropped for size");
        assert_eq!(log.since(log.stamp()).unwrap().count(), 0);
    }
}
