//! Snapshots of the served map in the data directory: periodic ones, on their own thread;
//! the last one at shutdown; and the one that makes an imported or reset map durable.

use std::sync::mpsc::{self, SyncSender, TrySendError};
use std::sync::Arc;
use std::time::Instant;

use canopy_proto::v1 as pb;
use tonic::Status;

use super::convert;
use super::map_service::MapServer;
use super::metrics::Metrics;
use super::state::MapLock;
use super::status;
use crate::map::OccupancyMap;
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

impl MapServer {
    /// Makes everything applied durable before the process exits (see
    /// [`Snapshots::close`]); nothing to do without a data directory. Blocking.
    pub(crate) fn close_store(&self) -> Result<(), StoreError> {
        match &self.snapshots {
            Some(snapshots) => snapshots.close(),
            None => Ok(()),
        }
    }

    /// Replaces the map (import, reset); statistics are computed, and the snapshot that
    /// makes the replacement durable is written, before taking the lock. On a store error
    /// the current map is kept. Blocking.
    pub(super) fn replace(&self, map: OccupancyMap) -> Result<pb::MapInfo, Status> {
        let stats = map.stats();
        let tmp = match &self.store {
            Some(store) => {
                let start = Instant::now();
                let tmp = store
                    .prepare_snapshot(&map)
                    .map_err(|e| status::durability(&e));
                self.metrics.snapshot_write.observe(start.elapsed());
                Some(tmp?)
            }
            None => None,
        };
        let mut shared = self.lock.write();
        if let (Some(store), Some(tmp)) = (&self.store, tmp) {
            store
                .install_snapshot(tmp, shared.version + 1, 0)
                .map_err(|e| status::durability(&e))?;
        }
        let version = shared.version + 1;
        shared.replace(map, stats, version);
        self.metrics.set_stats(&stats);
        self.metrics
            .map_version
            .fetch_max(version, std::sync::atomic::Ordering::Relaxed);
        Ok(convert::map_info(&stats, version, 0, version))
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
