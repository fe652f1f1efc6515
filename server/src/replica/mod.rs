//! Replication: a map's log in a NATS JetStream stream, read by every replica.
//!
//! `canopy-server serve --nats URLS --map NAME` keeps no log of its own. Its map's log is
//! the JetStream stream `CANOPY_<NAME>` (subject `canopy.<NAME>.log`), replicated on
//! `--nats-replicas` servers of the NATS cluster. Every change is one message in it: a
//! frame or a box cleared (the write-ahead log's own record, [`crate::store::record`]), a
//! reset, or an imported file. The stream sequence orders them all, and the map version of
//! a replica is the sequence of the last message it applied. Every replica applies every
//! message in sequence order through the engine's one scan-update and apply path (and one
//! clear path), so replicas at the same version hold byte-identical maps ([`Entry`]).
//!
//! # Messages
//!
//! Each message carries the header `Canopy-Record` (`frame`, `clear-box`, `reset`,
//! `import-bt`, `import-ot` or `import-cmap`), the header `Canopy-Record-Format`
//! ([`RECORD_FORMAT`]: a replica refuses a newer one rather than skip it, and a build that
//! predates a record kind stops at it, never skips it), and JetStream's `Nats-Msg-Id`. A
//! frame's id is its sensor id (hex) and sequence, so a frame retried within the stream's
//! duplicate window ([`DUPLICATE_WINDOW`]) is stored once, and its publisher is answered
//! with the first copy's sequence. A payload too large for one NATS message (the server's
//! `max_payload`, 1 MB by default; an Ouster frame is 1.3 MB, an import up to a gigabyte)
//! is put into the object store bucket `canopy-<NAME>-blobs` first, under a unique name,
//! and the message holds only that name (header `Canopy-Blob`). A blob is written before
//! its message is published, and never changed, so every replica reads the same bytes.
//!
//! # Snapshots and bootstrap
//!
//! One replica at a time, the holder of the lease `snapshots` in the key-value bucket
//! `canopy-<NAME>-lease` (an entry that expires [`LEASE_TTL`] after its last renewal),
//! writes snapshots: native map files ([`crate::map::native`]) named
//! `snapshot-<sequence, 20 digits>` in the object store bucket `canopy-<NAME>-snapshots`.
//! It keeps the newest [`KEEP_SNAPSHOTS`], purges the stream below the oldest one kept,
//! and deletes the blobs of the purged messages. A new or restarted replica loads the
//! newest snapshot and consumes the stream from the next sequence; with no snapshot, from
//! the start.

mod log;
#[cfg(any(test, feature = "test-support"))]
pub mod testing;

pub use log::{
    Delivered, Entry, Follower, ImportFormat, Log, LogError, PendingAck, Snapshot,
    DUPLICATE_WINDOW, OPEN_PATIENCE, RECORD_FORMAT,
};

use std::time::Duration;

/// How long the snapshot lease lasts without renewal: a dead holder's lease passes to
/// another replica this long after its last renewal.
pub const LEASE_TTL: Duration = Duration::from_secs(10);
/// Snapshots kept in the bucket; the stream is purged below the oldest.
pub const KEEP_SNAPSHOTS: usize = 2;

/// Where a replica's map log is, and how it is kept.
#[derive(Debug, Clone, PartialEq)]
pub struct ReplicaConfig {
    /// NATS servers (`nats://host:port`), tried in turn.
    pub urls: Vec<String>,
    /// The map's name: letters, digits, `-` and `_` (it names the stream and buckets).
    pub map: String,
    /// Servers holding each message of the stream and buckets (3 on a 3-node cluster).
    pub stream_replicas: usize,
    /// How long a publish waits for JetStream's ack (and the replica for applying it)
    /// before the frame is refused with `Unavailable`.
    pub ack_timeout: Duration,
    /// The lease holder writes a snapshot after this many messages since its last.
    pub snapshot_every: u64,
}

impl ReplicaConfig {
    /// `urls` and `map` with the defaults: one stream replica, a 5 s ack timeout, a
    /// snapshot every 1,000 messages.
    pub fn new(urls: Vec<String>, map: impl Into<String>) -> Self {
        Self {
            urls,
            map: map.into(),
            stream_replicas: 1,
            ack_timeout: Duration::from_secs(5),
            snapshot_every: 1000,
        }
    }

    /// The JetStream stream of the map's log.
    pub fn stream_name(&self) -> String {
        format!("CANOPY_{}", self.map)
    }

    /// Checks the map name: it must be usable in stream, subject and bucket names.
    pub fn validate(&self) -> Result<(), LogError> {
        let ok = !self.map.is_empty()
            && self.map.len() <= 64
            && self
                .map
                .bytes()
                .all(|b| b.is_ascii_alphanumeric() || b == b'-' || b == b'_');
        if !ok {
            return Err(LogError::Config(format!(
                "map name {:?}: use 1 to 64 letters, digits, '-' or '_'",
                self.map
            )));
        }
        if self.urls.is_empty() {
            return Err(LogError::Config("no NATS server URL given".into()));
        }
        if self.stream_replicas == 0 || self.stream_replicas > 5 {
            return Err(LogError::Config(format!(
                "stream replicas {}: JetStream allows 1 to 5",
                self.stream_replicas
            )));
        }
        Ok(())
    }
}
