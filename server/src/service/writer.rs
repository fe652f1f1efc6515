//! Which way the map's changes go: the one type that knows whether this server keeps its own
//! log or is a replica of a JetStream log.
//!
//! - [`Writer::Local`]: every change (a frame, a box cleared, an import, a reset) is applied
//!   here at once and, with a data directory, appended to its write-ahead log in the same
//!   write-lock hold, with snapshots from time to time ([`super::local`]). Retried frames
//!   are found by their idempotency keys in memory ([`super::retries`]).
//! - [`Writer::Replica`]: every change is published to the map's JetStream stream and
//!   applied here when it comes back from it, in the stream's order, as on every other
//!   replica ([`super::replication`]). Retried frames are found by JetStream, whose message
//!   id is the key; snapshots go to its object store.
//!
//! The map's operations ask which one runs in one module, [`super::writes`]; everything
//! else reads the map through the lock, whoever wrote it.

use std::sync::Arc;

use canopy_proto::v1 as pb;
use tonic::Status;

use super::metrics::Metrics;
use super::replica::Replication;
use super::retries::Retries;
use super::snapshots::Snapshots;
use super::state::{MapLock, Shared};
use super::status;
use crate::store::{FrameKey, Store, StoreError};

/// How this server's changes are made durable (see the module docs).
#[derive(Debug, Clone)]
pub(super) enum Writer {
    /// This server's own log, or none.
    Local(Local),
    /// The map's replicated log.
    Replica(Arc<Replication>),
}

/// A server that writes its own map: its data directory, if any, and its idempotency keys.
#[derive(Debug, Clone)]
pub(super) struct Local {
    /// The data directory; `None`: nothing is kept.
    pub(super) store: Option<Arc<Store>>,
    /// The periodic snapshots (with a store).
    pub(super) snapshots: Option<Snapshots>,
    /// Frames' idempotency keys applied recently, with their first acknowledgements.
    pub(super) retries: Arc<Retries>,
}

impl Local {
    /// A writer of `store` (none: nothing kept), which starts the snapshot thread, and
    /// knows the keys of the frames recovered from its log (with their map versions).
    pub(super) fn new(
        store: Option<Arc<Store>>,
        recovered: Vec<(FrameKey, u64)>,
        lock: &MapLock,
        metrics: &Arc<Metrics>,
    ) -> Self {
        let retries = Arc::new(Retries::new());
        retries.recovered(recovered);
        Self {
            snapshots: store.as_ref().map(|s| Snapshots::start(s, lock, metrics)),
            store,
            retries,
        }
    }

    /// The data directory, when it logs every change (durability `wal`).
    pub(super) fn log(&self) -> Option<&Arc<Store>> {
        self.store.as_ref().filter(|s| s.logs_frames())
    }

    /// Takes a periodic snapshot if one is due at `version` (on its own thread).
    pub(super) fn snapshot_if_due(&self, version: u64) {
        if let Some(snapshots) = &self.snapshots {
            snapshots.if_due(version);
        }
    }

    /// After a failed write or sync of the log: snapshots the map as it is (frames applied
    /// but not logged included) and starts a new segment. Called under the write lock.
    pub(super) fn heal(store: &Store, shared: &Shared) -> Result<(), Status> {
        tracing::info!("write-ahead log failed earlier: taking a snapshot to recover");
        let tmp = store
            .prepare_snapshot(&shared.map)
            .map_err(|e| status::durability(&e))?;
        store
            .install_snapshot(tmp, shared.version, shared.frames_ingested)
            .map_err(|e| status::durability(&e))?;
        match store.broken() {
            Some(why) => Err(status::durability(&StoreError::Broken(why))),
            None => Ok(()),
        }
    }

    /// Heals the log if an earlier write or sync failed ([`Self::heal`]), so that the next
    /// change is applied to a map whose log holds everything before it. Called under the
    /// write lock.
    pub(super) fn heal_if_broken(&self, shared: &Shared) -> Result<(), Status> {
        match self.log() {
            Some(store) if store.broken().is_some() => Self::heal(store, shared),
            _ => Ok(()),
        }
    }
}

impl Writer {
    /// Before a change is applied under the write lock: a local log broken earlier is
    /// healed ([`Local::heal_if_broken`]); a replica has no log of its own.
    pub(super) fn heal_if_broken(&self, shared: &Shared) -> Result<(), Status> {
        match self {
            Writer::Local(local) => local.heal_if_broken(shared),
            Writer::Replica(_) => Ok(()),
        }
    }

    /// The replicated log, for a replica.
    pub(super) fn replica(&self) -> Option<&Arc<Replication>> {
        match self {
            Writer::Local(_) => None,
            Writer::Replica(r) => Some(r),
        }
    }

    /// The replica's place in the log at map version `version`, for `GetMapInfo`.
    pub(super) fn replica_info(&self, version: u64) -> Option<pb::Replication> {
        self.replica().map(|r| r.info(version))
    }

    /// Makes everything applied durable before the process exits (see
    /// [`Snapshots::close`]); nothing to do without a data directory, or for a replica,
    /// whose changes are durable once acknowledged. Blocking.
    pub(super) fn close(&self) -> Result<(), StoreError> {
        match self {
            Writer::Local(Local {
                snapshots: Some(snapshots),
                ..
            }) => snapshots.close(),
            Writer::Local(_) | Writer::Replica(_) => Ok(()),
        }
    }
}
