//! Snapshots of the served map in the data directory: periodic ones, on their own thread,
//! and the last one at shutdown. The one that makes an imported or reset map durable is
//! written before the swap ([`super::local`]).

use std::sync::mpsc::{self, SyncSender, TrySendError};
use std::sync::Arc;
use std::time::Instant;

use super::metrics::Metrics;
use super::state::MapLock;
use crate::store::{Store, StoreError};

/// The periodic snapshots of a map kept in a data directory; clones share the thread.
#[derive(Debug, Clone)]
pub(super) struct Snapshots {
    store: Arc<Store>,
    lock: MapLock,
    metrics: Arc<Metrics>,
    /// Wakes the thread that takes them; `None`: it could not be started, so they are
    /// taken on the blocking pool.
    wake: Option<SyncSender<()>>,
}

impl Snapshots {
    /// Starts the snapshot thread of `store`'s map, the one under `lock`.
    pub(super) fn start(store: &Arc<Store>, lock: &MapLock, metrics: &Arc<Metrics>) -> Self {
        Self {
            wake: snapshot_thread(lock, store, metrics),
            store: Arc::clone(store),
            lock: lock.clone(),
            metrics: Arc::clone(metrics),
        }
    }

    /// Takes a periodic snapshot if one is due at `version`, on the snapshot thread (or, if
    /// it could not be started, on the blocking pool): see [`take_snapshot`].
    pub(super) fn if_due(&self, version: u64) {
        if !self.store.snapshot_due(version) {
            return;
        }
        if let Some(wake) = &self.wake {
            // Capacity 1, and one snapshot at a time (`snapshot_due`): a full channel
            // only means that the thread has not woken yet.
            if let Err(TrySendError::Disconnected(())) = wake.try_send(()) {
                self.store.snapshot_done();
            }
            return;
        }
        let (lock, store, metrics) = (
            self.lock.clone(),
            Arc::clone(&self.store),
            Arc::clone(&self.metrics),
        );
        tokio::task::spawn_blocking(move || take_snapshot(&lock, &store, &metrics));
    }

    /// Makes everything applied durable before the process exits: syncs the log (`wal`),
    /// or writes a last snapshot (`snapshot`, or a log that failed). Blocking.
    pub(super) fn close(&self) -> Result<(), StoreError> {
        let store = &self.store;
        if store.logs_frames() && store.broken().is_none() {
            return store.flush();
        }
        let shared = self.lock.read_unrecorded();
        store.rotate(shared.version)?;
        let start = Instant::now();
        let written = store
            .write_snapshot(&shared.map, shared.version, shared.frames_ingested)
            .map(|_| ());
        self.metrics.snapshot_write.observe(start.elapsed());
        written
    }
}

/// A periodic snapshot: the map is cloned and the log rotated under the read lock, and the
/// `.ot` written from the clone after releasing it. Blocking.
fn take_snapshot(lock: &MapLock, store: &Store, metrics: &Metrics) {
    let taken = {
        let shared = lock.read_unrecorded();
        store
            .rotate(shared.version)
            .map(|()| (shared.map.clone(), shared.version, shared.frames_ingested))
    };
    let start = Instant::now();
    let result =
        taken.and_then(|(map, version, frames)| store.write_snapshot(&map, version, frames));
    metrics.snapshot_write.observe(start.elapsed());
    if let Err(e) = result {
        tracing::error!(error = %e, "periodic snapshot failed");
    }
    store.snapshot_done();
}

/// Starts the thread that takes periodic snapshots when woken; it ends when the last
/// sender is dropped. One long-lived thread, rather than any thread of the blocking pool,
/// so that every map clone is allocated in the same allocator arena and reuses the last
/// one's memory: resident memory stays flat from snapshot to snapshot. `None` (logged)
/// if the thread cannot be started.
fn snapshot_thread(
    lock: &MapLock,
    store: &Arc<Store>,
    metrics: &Arc<Metrics>,
) -> Option<SyncSender<()>> {
    let (wake, woken) = mpsc::sync_channel::<()>(1);
    let (lock, store, metrics) = (lock.clone(), Arc::clone(store), Arc::clone(metrics));
    let started = std::thread::Builder::new()
        .name("canopy-snapshot".into())
        .spawn(move || {
            while woken.recv().is_ok() {
                take_snapshot(&lock, &store, &metrics);
            }
        });
    match started {
        Ok(_) => Some(wake),
        Err(e) => {
            tracing::error!(error = %e, "no snapshot thread: snapshots use the blocking pool");
            None
        }
    }
}
