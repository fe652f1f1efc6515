//! The log's object stores: payload blobs swept below the oldest snapshot, and snapshots
//! (listed, read as a stream, written) under the snapshot lease.

use async_nats::jetstream::{context::Context, object_store};
use bytes::Bytes;
use futures_util::StreamExt as _;
use tokio::io::AsyncReadExt as _;

use super::{nats, Log, LogError, LEASE_KEY, SNAPSHOT_PREFIX};

/// A snapshot in the bucket, being read: the map after the message of `sequence`.
#[derive(Debug)]
pub struct Snapshot {
    pub sequence: u64,
    /// The file's size.
    pub bytes: u64,
    /// The native map file, read from the object store as it is consumed.
    pub reader: SnapshotReader,
}

/// A snapshot's bytes as they arrive from the object store ([`tokio::io::AsyncRead`]).
pub struct SnapshotReader(object_store::Object);

impl std::fmt::Debug for SnapshotReader {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("SnapshotReader")
    }
}

impl tokio::io::AsyncRead for SnapshotReader {
    fn poll_read(
        mut self: std::pin::Pin<&mut Self>,
        cx: &mut std::task::Context<'_>,
        buf: &mut tokio::io::ReadBuf<'_>,
    ) -> std::task::Poll<std::io::Result<()>> {
        std::pin::Pin::new(&mut self.0).poll_read(cx, buf)
    }
}

impl Log {
    /// Deletes the blobs no message still in the stream can name: those written longer
    /// before the first message kept (`first_kept`) than the write timeout (a message is
    /// published within it after its blob is written) and the blob slack. That
    /// covers the blobs of purged messages and of publishes never stored (given up at the
    /// timeout, or a retry stored as a duplicate of another replica's copy). Times are the
    /// NATS servers'. Returns how many were deleted.
    pub async fn sweep_blobs(&self, first_kept: u64) -> Result<usize, LogError> {
        let stream = self
            .js
            .get_stream(&self.stream_name)
            .await
            .map_err(|e| nats("sweep blobs")(&e))?;
        let kept_since = match stream.get_raw_message(first_kept).await {
            Ok(m) => m.time,
            // Nothing after the snapshot yet: wait for a later sweep.
            Err(_) => return Ok(0),
        };
        let cutoff = kept_since - (self.write_timeout + self.blob_slack);
        let mut list = self
            .blobs
            .list()
            .await
            .map_err(|e| nats("sweep blobs")(&e))?;
        let mut old = Vec::new();
        while let Some(info) = list.next().await {
            let info = info.map_err(|e| nats("sweep blobs")(&e))?;
            if !info.deleted && info.modified.is_some_and(|m| m < cutoff) {
                old.push(info.name);
            }
        }
        for name in &old {
            self.blobs
                .delete(name)
                .await
                .map_err(|e| nats("delete a large record")(&e))?;
        }
        Ok(old.len())
    }

    /// Blobs in the bucket now (not deleted).
    pub async fn blob_count(&self) -> Result<usize, LogError> {
        let mut list = self
            .blobs
            .list()
            .await
            .map_err(|e| nats("list blobs")(&e))?;
        let mut n = 0;
        while let Some(info) = list.next().await {
            n += usize::from(!info.map_err(|e| nats("list blobs")(&e))?.deleted);
        }
        Ok(n)
    }

    /// The sequences of the snapshots in the bucket, oldest first.
    pub async fn snapshot_sequences(&self) -> Result<Vec<u64>, LogError> {
        let mut list = self
            .snapshots
            .list()
            .await
            .map_err(|e| nats("list snapshots")(&e))?;
        let mut sequences = Vec::new();
        while let Some(info) = list.next().await {
            let info = info.map_err(|e| nats("list snapshots")(&e))?;
            if info.deleted {
                continue;
            }
            if let Some(seq) = info
                .name
                .strip_prefix(SNAPSHOT_PREFIX)
                .and_then(|s| s.parse::<u64>().ok())
            {
                sequences.push(seq);
            }
        }
        sequences.sort_unstable();
        Ok(sequences)
    }

    /// The newest snapshot, if any, open for reading: its bytes come from the object store
    /// as they are read, so that a map is loaded without holding its whole file.
    pub async fn newest_snapshot(&self) -> Result<Option<Snapshot>, LogError> {
        let Some(&sequence) = self.snapshot_sequences().await?.last() else {
            return Ok(None);
        };
        let object = self
            .snapshots
            .get(snapshot_name(sequence))
            .await
            .map_err(|e| nats("read a snapshot")(&e))?;
        Ok(Some(Snapshot {
            sequence,
            bytes: object.info().size as u64,
            reader: SnapshotReader(object),
        }))
    }

    /// Stores the snapshot at `sequence`, then keeps only the newest `keep` and, with
    /// `purge`, purges the stream below the oldest kept. Returns the first sequence left in
    /// the stream (without `purge`, 1: nothing was purged).
    pub async fn put_snapshot(
        &self,
        sequence: u64,
        bytes: &[u8],
        keep: usize,
        purge: bool,
    ) -> Result<u64, LogError> {
        self.snapshots
            .put(snapshot_name(sequence).as_str(), &mut &bytes[..])
            .await
            .map_err(|e| nats("store a snapshot")(&e))?;
        let sequences = self.snapshot_sequences().await?;
        let cut = sequences.len().saturating_sub(keep.max(1));
        for &old in &sequences[..cut] {
            self.snapshots
                .delete(snapshot_name(old))
                .await
                .map_err(|e| nats("delete an old snapshot")(&e))?;
        }
        if !purge {
            return Ok(1);
        }
        let oldest = sequences[cut..].first().copied().unwrap_or(sequence);
        let stream = self
            .js
            .get_stream(&self.stream_name)
            .await
            .map_err(|e| nats("purge the stream")(&e))?;
        stream
            .purge()
            .sequence(oldest + 1)
            .await
            .map_err(|e| nats("purge the stream")(&e))?;
        Ok(oldest + 1)
    }

    /// Takes or renews the snapshot lease: `held` is the revision this replica last got.
    /// `Some(revision)`: this replica holds the lease now; `None`: another does.
    pub async fn lease(&self, held: Option<u64>) -> Result<Option<u64>, LogError> {
        let value = Bytes::from(self.id.clone());
        let result = match held {
            Some(revision) => self.lease.update(LEASE_KEY, value, revision).await.ok(),
            None => self.lease.create(LEASE_KEY, value).await.ok(),
        };
        if result.is_none() && held.is_none() {
            // Tell "held by another" from "NATS unreachable".
            self.lease
                .status()
                .await
                .map_err(|e| nats("snapshot lease")(&e))?;
        }
        Ok(result)
    }

    /// Gives the lease up (at shutdown), if this replica holds it at `revision`.
    pub async fn release(&self, revision: u64) {
        let _ = self
            .lease
            .delete_expect_revision(LEASE_KEY, Some(revision))
            .await;
    }
}

pub(super) async fn object_bucket(
    js: &Context,
    bucket: String,
    replicas: usize,
) -> Result<object_store::ObjectStore, LogError> {
    if let Ok(store) = js.get_object_store(&bucket).await {
        return Ok(store);
    }
    js.create_object_store(object_store::Config {
        bucket,
        num_replicas: replicas,
        ..Default::default()
    })
    .await
    .map_err(|e| nats("create an object store bucket")(&e))
}

/// The whole object `name` of `store`.
pub(super) async fn read_object(
    store: &object_store::ObjectStore,
    name: &str,
    what: &'static str,
) -> Result<Vec<u8>, LogError> {
    let mut object = store.get(name).await.map_err(|e| nats(what)(&e))?;
    let mut bytes = Vec::new();
    object
        .read_to_end(&mut bytes)
        .await
        .map_err(|e| nats(what)(&e))?;
    Ok(bytes)
}

pub(super) fn snapshot_name(sequence: u64) -> String {
    format!("{SNAPSHOT_PREFIX}{sequence:020}")
}
