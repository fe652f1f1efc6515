//! Retried frames in the single-process server (SPEC §8.4): a frame whose idempotency key
//! was applied within [`DUPLICATE_WINDOW`] is not applied again, and its acknowledgement
//! carries the first apply's version and counts, as a replica's does through JetStream's
//! duplicate window.
//!
//! A key is claimed before its frame is walked. A second copy that arrives while the first
//! is being applied (a client that retried on a new stream before the old one ended) waits
//! for it: if the first is applied, the copy is its duplicate; if it failed, the copy is
//! applied in its place. A duplicate is acknowledged only once the first copy's log record
//! is synced (it waits on the same ticket), so a retry is never acknowledged ahead of the
//! frame it stands for.
//!
//! The window counts from the first apply. After a restart, the keys of the frames replayed
//! from the write-ahead log start a new window at recovery; keys of frames older than the
//! snapshot are forgotten, so a retry that comes after the window, or after a snapshot and a
//! restart, is applied again. Frames without a key are never taken for one another.

use std::collections::{HashMap, VecDeque};
use std::sync::{Condvar, Mutex, MutexGuard, PoisonError};
use std::time::{Duration, Instant};

use crate::store::{FrameKey, Ticket};

/// How long a key is remembered after its frame was applied: JetStream's duplicate window
/// on a replicated map's stream, so that both modes answer a retry alike.
pub(crate) const DUPLICATE_WINDOW: Duration = crate::replica::DUPLICATE_WINDOW;

/// What a frame's first apply gave, for the acknowledgement of a retry.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) struct FirstApply {
    pub(super) map_version: u64,
    pub(super) points_used: u64,
    pub(super) points_skipped: u64,
    pub(super) apply_time_s: f64,
    /// The first copy's log record, to sync before the retry is acknowledged.
    pub(super) ticket: Option<Ticket>,
}

#[derive(Debug)]
enum Seen {
    /// Claimed by a frame being walked and applied.
    InFlight,
    Applied(FirstApply, Instant),
}

#[derive(Debug, Default)]
struct Table {
    seen: HashMap<FrameKey, Seen>,
    /// Applied keys, oldest first, for expiry.
    order: VecDeque<(Instant, FrameKey)>,
}

/// The keys applied within the window, and those being applied.
#[derive(Debug, Default)]
pub(super) struct Retries {
    table: Mutex<Table>,
    settled: Condvar,
    window: Option<Duration>,
}

/// The outcome of [`Retries::claim`].
#[derive(Debug)]
pub(super) enum Claim<'a> {
    /// No frame with this key was applied in the window: apply it, then
    /// [`Pending::applied`].
    First(Pending<'a>),
    /// The key was applied: acknowledge with the first apply.
    Retry(FirstApply),
}

/// A key claimed by a frame being applied. Dropped without [`Pending::applied`] (the frame
/// was refused or failed), the claim is released, so that a retry may apply the frame.
#[derive(Debug)]
pub(super) struct Pending<'a> {
    retries: &'a Retries,
    key: FrameKey,
    done: bool,
}

impl Retries {
    /// A table that remembers keys for [`DUPLICATE_WINDOW`].
    pub(super) fn new() -> Retries {
        Retries::with_window(DUPLICATE_WINDOW)
    }

    fn with_window(window: Duration) -> Retries {
        Retries {
            window: Some(window),
            ..Retries::default()
        }
    }

    fn lock(&self) -> MutexGuard<'_, Table> {
        self.table.lock().unwrap_or_else(PoisonError::into_inner)
    }

    /// Remembers keys applied before this process started (replayed from its log), at
    /// their map versions.
    pub(super) fn recovered(&self, keys: impl IntoIterator<Item = (FrameKey, u64)>) {
        let now = Instant::now();
        let mut t = self.lock();
        for (key, map_version) in keys {
            let first = FirstApply {
                map_version,
                points_used: 0,
                points_skipped: 0,
                apply_time_s: 0.0,
                ticket: None,
            };
            t.seen.insert(key, Seen::Applied(first, now));
            t.order.push_back((now, key));
        }
    }

    /// Claims `key` for a frame about to be applied, or finds its first apply. Waits while
    /// another copy of the frame is being applied. Blocking.
    pub(super) fn claim(&self, key: FrameKey) -> Claim<'_> {
        let mut t = self.lock();
        self.expire(&mut t);
        loop {
            match t.seen.get(&key) {
                None => {
                    t.seen.insert(key, Seen::InFlight);
                    return Claim::First(Pending {
                        retries: self,
                        key,
                        done: false,
                    });
                }
                Some(Seen::Applied(first, _)) => return Claim::Retry(*first),
                Some(Seen::InFlight) => {
                    t = self.settled.wait(t).unwrap_or_else(PoisonError::into_inner);
                }
            }
        }
    }

    /// Forgets the keys applied longer than the window ago.
    fn expire(&self, t: &mut Table) {
        let Some(window) = self.window else { return };
        let now = Instant::now();
        while let Some(&(at, key)) = t.order.front() {
            if now.duration_since(at) < window {
                break;
            }
            t.order.pop_front();
            // Only the entry this applied time belongs to (a key applied again after its
            // window has a newer one).
            if matches!(t.seen.get(&key), Some(Seen::Applied(_, a)) if *a == at) {
                t.seen.remove(&key);
            }
        }
    }

    #[cfg(test)]
    fn len(&self) -> usize {
        self.lock().seen.len()
    }
}

impl Pending<'_> {
    /// The frame is applied (and its record appended): later copies are its duplicates.
    /// Called under the map's write lock, so that no reader sees the frame before a retry
    /// would.
    pub(super) fn applied(mut self, first: FirstApply) {
        let now = Instant::now();
        let mut t = self.retries.lock();
        t.seen.insert(self.key, Seen::Applied(first, now));
        t.order.push_back((now, self.key));
        self.done = true;
        drop(t);
        self.retries.settled.notify_all();
    }
}

impl Drop for Pending<'_> {
    fn drop(&mut self) {
        if self.done {
            return;
        }
        let mut t = self.retries.lock();
        if matches!(t.seen.get(&self.key), Some(Seen::InFlight)) {
            t.seen.remove(&self.key);
        }
        drop(t);
        self.retries.settled.notify_all();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn key(session: u8, sequence: u64) -> FrameKey {
        FrameKey {
            session: [session; 16],
            sequence,
        }
    }

    fn first(map_version: u64) -> FirstApply {
        FirstApply {
            map_version,
            points_used: 10,
            points_skipped: 1,
            apply_time_s: 0.5,
            ticket: None,
        }
    }

    #[test]
    fn a_key_is_applied_once_and_other_keys_are_distinct() {
        let r = Retries::new();
        let Claim::First(p) = r.claim(key(1, 0)) else {
            panic!("a new key is first")
        };
        p.applied(first(7));
        assert!(matches!(r.claim(key(1, 0)), Claim::Retry(f) if f == first(7)));
        // Same sequence, another session; same session, another sequence: new frames.
        assert!(matches!(r.claim(key(2, 0)), Claim::First(_)));
        assert!(matches!(r.claim(key(1, 1)), Claim::First(_)));
    }

    #[test]
    fn a_failed_apply_releases_its_key() {
        let r = Retries::new();
        match r.claim(key(1, 0)) {
            Claim::First(p) => drop(p),
            Claim::Retry(_) => panic!("a new key is first"),
        }
        assert_eq!(r.len(), 0);
        assert!(matches!(r.claim(key(1, 0)), Claim::First(_)));
    }

    #[test]
    fn a_copy_waits_for_the_first_and_is_its_duplicate() {
        let r = Retries::new();
        let Claim::First(p) = r.claim(key(3, 4)) else {
            panic!("a new key is first")
        };
        std::thread::scope(|s| {
            let copy = s.spawn(|| match r.claim(key(3, 4)) {
                Claim::Retry(f) => Some(f.map_version),
                Claim::First(_) => None,
            });
            std::thread::sleep(Duration::from_millis(30));
            p.applied(first(11));
            assert_eq!(copy.join().expect("the copy ran"), Some(11));
        });
    }

    #[test]
    fn keys_expire_after_the_window_and_recovered_keys_are_remembered() {
        let r = Retries::with_window(Duration::from_millis(40));
        r.recovered([(key(5, 0), 3)]);
        assert!(matches!(r.claim(key(5, 0)), Claim::Retry(f) if f.map_version == 3));
        let Claim::First(p) = r.claim(key(5, 1)) else {
            panic!("a new key is first")
        };
        p.applied(first(4));
        std::thread::sleep(Duration::from_millis(60));
        assert!(matches!(r.claim(key(5, 1)), Claim::First(_)));
        // Both expired; the claim above was dropped unapplied.
        assert_eq!(r.len(), 0);
    }
}
