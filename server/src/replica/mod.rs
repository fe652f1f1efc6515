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
//! predates a record kind stops at it, never skips it), and JetStream's `Nats-Msg-Id`.
//!
//! A frame's message id is its idempotency key (SPEC §8.4): `frame-<session>-<n>`, the
//! 128-bit ingest session its client made (32 hex digits) and the frame's number in that
//! session. A frame sent again with the same key within the stream's duplicate window
//! ([`DUPLICATE_WINDOW`], two minutes from the first copy), through this replica or
//! another, is stored once, and its publisher is answered with the first copy's sequence,
//! which its acknowledgement carries (marked `duplicate`). After the window, the same key
//! is a new message: a retry that late is applied again. A frame without a key gets an id
//! no other message has (this replica's random id and a counter), so it is never taken
//! for another frame. Sensor ids and sequences are labels only. Every other record's id
//! is unique the same way.
//!
//! A payload too large for one NATS message (the server's `max_payload`, 1 MB by default;
//! an Ouster frame is 1.3 MB, an import up to a gigabyte) is put into the object store
//! bucket `canopy-<NAME>-blobs` first, under a unique name, and the message holds only
//! that name (header `Canopy-Blob`). A blob is written before its message is published,
//! and never changed, so every replica reads the same bytes.
//!
//! # Writes through faults
//!
//! A write (a blob put, a publish and its ack) is tried again with backoff, with the same
//! message id, on every error JetStream gives while a stream leader is elected or a node
//! is lost, until [`ReplicaConfig::write_timeout`] (30 s by default) has passed since the
//! call began; only then, or on an error no retry can mend (a payload over the limit), is
//! the frame refused (`Unavailable`). A resend that JetStream had stored already comes
//! back as a duplicate of itself, so a write is stored once. Every other JetStream call a
//! replica makes (opening the stream, listing and reading snapshots, following the stream,
//! the lease) is retried the same way without a deadline: a replica started while a
//! quorum is electing waits for it. The stream is made with `--nats-replicas` copies,
//! by default the cluster's size up to 3, as the first server reached reports it.
//!
//! # Snapshots and bootstrap
//!
//! One replica at a time, the holder of the lease `snapshots` in the key-value bucket
//! `canopy-<NAME>-lease` (an entry that expires [`LEASE_TTL`] after its last renewal),
//! writes snapshots: native map files ([`crate::map::native`]) named
//! `snapshot-<sequence, 20 digits>` in the object store bucket `canopy-<NAME>-snapshots`.
//! It keeps the newest [`KEEP_SNAPSHOTS`], purges the stream below the oldest one kept
//! (unless `--nats-keep-log`, [`ReplicaConfig::keep_log`]), and then sweeps the blob bucket: a blob written well before the oldest message kept
//! (by more than the write timeout and a slack) can be named by no message left, whether
//! its message was purged or never stored, and is deleted ([`Log::sweep_blobs`]), so the
//! buckets stay bounded. A new or restarted replica streams the newest snapshot from the
//! object store into the map reader (never holding the whole file) and consumes the
//! stream from the next sequence; with no snapshot, from the start.

mod log;
#[cfg(any(test, feature = "test-support"))]
pub mod testing;

pub(crate) use log::patiently;
pub use log::{
    Delivered, Entry, Follower, ImportFormat, Log, LogError, PendingAck, Snapshot, SnapshotReader,
    Stored, DUPLICATE_WINDOW, RECORD_FORMAT,
};

use std::time::Duration;

/// How long the snapshot lease lasts without renewal: a dead holder's lease passes to
/// another replica this long after its last renewal.
pub const LEASE_TTL: Duration = Duration::from_secs(10);
/// Snapshots kept in the bucket; the stream is purged below the oldest.
pub const KEEP_SNAPSHOTS: usize = 2;
/// How long a write is tried by default ([`ReplicaConfig::write_timeout`]).
pub const DEFAULT_WRITE_TIMEOUT: Duration = Duration::from_secs(30);
/// [`ReplicaConfig::blob_slack`] by default.
pub const DEFAULT_BLOB_SLACK: Duration = Duration::from_secs(120);

/// Where a replica's map log is, and how it is kept.
#[derive(Debug, Clone, PartialEq)]
pub struct ReplicaConfig {
    /// NATS servers (`nats://host:port`), tried in turn.
    pub urls: Vec<String>,
    /// The map's name: letters, digits, `-` and `_` (it names the stream and buckets).
    pub map: String,
    /// Servers holding each message of the stream and buckets when they are made; `None`:
    /// one per server of the NATS cluster, up to 3 (as the first server reached knows the
    /// cluster). An existing stream keeps its own.
    pub stream_replicas: Option<usize>,
    /// How long a write is tried (a publish and its ack, a large record's blob, tried again
    /// with backoff through a leader election or a node lost, and then the replica applying
    /// it) before it is refused with `Unavailable`.
    pub write_timeout: Duration,
    /// How much older than the oldest message kept, beyond the write timeout, a blob must
    /// be before it is swept as named by no message: room for NATS nodes' clocks that
    /// differ and for a publish delayed in the network (default [`DEFAULT_BLOB_SLACK`]).
    pub blob_slack: Duration,
    /// The lease holder writes a snapshot after this many messages since its last.
    pub snapshot_every: u64,
    /// Keep every message of the stream: snapshots are still written (replicas bootstrap
    /// from them), but the stream is never purged below them and no blob is swept, so the
    /// whole history stays readable from sequence 1 (an audit trail, a replay from the
    /// start, or a checker's read). The stream and buckets then grow without bound.
    pub keep_log: bool,
}

impl ReplicaConfig {
    /// `urls` and `map` with the defaults: stream replicas from the cluster's size, a 30 s
    /// write timeout, a snapshot every 1,000 messages.
    pub fn new(urls: Vec<String>, map: impl Into<String>) -> Self {
        Self {
            urls,
            map: map.into(),
            stream_replicas: None,
            write_timeout: DEFAULT_WRITE_TIMEOUT,
            blob_slack: DEFAULT_BLOB_SLACK,
            snapshot_every: 1000,
            keep_log: false,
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
        if let Some(n) = self.stream_replicas.filter(|n| !(1..=5).contains(n)) {
            return Err(LogError::Config(format!(
                "stream replicas {n}: JetStream allows 1 to 5"
            )));
        }
        Ok(())
    }
}
