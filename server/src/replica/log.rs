//! The map's log in JetStream: publishing changes, following the stream, snapshots, blobs
//! and the snapshot lease.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use async_nats::jetstream::{self, consumer, context::Context, kv, object_store, stream};
use bytes::Bytes;
use futures_util::StreamExt as _;
use tokio::io::AsyncReadExt as _;

use super::ReplicaConfig;
use crate::store::record::{self, ClearRecord, FrameRecord, Record};

/// The message format this build writes and reads (header `Canopy-Record-Format`).
pub const RECORD_FORMAT: u32 = 1;
/// JetStream's duplicate window on the stream: a message id seen this recently is stored
/// once.
pub const DUPLICATE_WINDOW: Duration = Duration::from_secs(120);

const RECORD: &str = "Canopy-Record";
const FORMAT: &str = "Canopy-Record-Format";
const BLOB: &str = "Canopy-Blob";
const LEASE_KEY: &str = "snapshots";
const SNAPSHOT_PREFIX: &str = "snapshot-";
/// How long [`Log::open`] retries.
pub const OPEN_PATIENCE: Duration = Duration::from_secs(30);
/// Room left in a NATS message for the headers.
const HEADER_ROOM: usize = 4096;

/// Errors of the replicated log. Each names what it was doing.
#[non_exhaustive]
#[derive(Debug, thiserror::Error)]
pub enum LogError {
    #[error("replication: {0}")]
    Config(String),
    /// NATS or JetStream could not be reached, or refused a request.
    #[error("NATS JetStream {what}: {reason}")]
    Nats { what: &'static str, reason: String },
    /// A message of the stream that this build cannot apply.
    #[error("stream {stream}, sequence {sequence}: {reason}")]
    BadMessage {
        stream: String,
        sequence: u64,
        reason: String,
    },
    /// The stream no longer holds the messages after the state this replica has: it was
    /// purged past them (a snapshot newer than this replica's state exists).
    #[error("stream {stream}: expected sequence {expected} next, got {got} (purged past it)")]
    Gap {
        stream: String,
        expected: u64,
        got: u64,
    },
}

fn nats(what: &'static str) -> impl FnOnce(&dyn std::fmt::Display) -> LogError {
    move |e| LogError::Nats {
        what,
        reason: e.to_string(),
    }
}

/// The format of an imported file in the log.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ImportFormat {
    Bt,
    Ot,
    Native,
}

impl ImportFormat {
    fn record(self) -> &'static str {
        match self {
            ImportFormat::Bt => "import-bt",
            ImportFormat::Ot => "import-ot",
            ImportFormat::Native => "import-cmap",
        }
    }
}

/// One change in the log.
#[derive(Debug, Clone, PartialEq)]
pub enum Entry {
    /// A frame, exactly as the service accepted it.
    Frame(FrameRecord),
    /// A box cleared ([`crate::map::clear`]), validated by its publisher.
    Clear(ClearRecord),
    /// The map emptied, at this resolution.
    Reset { resolution_m: f64 },
    /// The map replaced by this file (checked by its publisher before it was logged).
    Import {
        format: ImportFormat,
        bytes: Vec<u8>,
    },
}

/// A snapshot in the bucket: the map after the message of `sequence`.
#[derive(Debug, Clone, PartialEq)]
pub struct Snapshot {
    pub sequence: u64,
    pub bytes: Vec<u8>,
}

/// A message of the log, decoded.
#[derive(Debug)]
pub struct Delivered {
    pub sequence: u64,
    /// Messages after this one in the stream when it was delivered.
    pub pending: u64,
    pub entry: Entry,
    /// The blob holding its payload, if any.
    pub blob: Option<String>,
}

/// A connection to one map's log; clones share it.
#[derive(Clone, Debug)]
pub struct Log {
    js: Context,
    stream_name: String,
    subject: String,
    blobs: Opaque<object_store::ObjectStore>,
    snapshots: Opaque<object_store::ObjectStore>,
    lease: kv::Store,
    /// This replica's name in blob names and the lease: random per process.
    id: String,
    blob_counter: Arc<AtomicU64>,
    /// Largest payload sent inline in a message.
    max_inline: usize,
}

impl Log {
    /// Connects to NATS and makes (or finds) the map's stream and buckets, retrying for up
    /// to [`OPEN_PATIENCE`] while NATS starts or its JetStream cluster elects a leader.
    pub async fn open(config: &ReplicaConfig) -> Result<Log, LogError> {
        config.validate()?;
        let deadline = tokio::time::Instant::now() + OPEN_PATIENCE;
        loop {
            match Log::try_open(config).await {
                Ok(log) => return Ok(log),
                Err(e @ LogError::Nats { .. }) if tokio::time::Instant::now() < deadline => {
                    tracing::info!(error = %e, "NATS JetStream not ready yet; retrying");
                    tokio::time::sleep(Duration::from_millis(500)).await;
                }
                Err(e) => return Err(e),
            }
        }
    }

    async fn try_open(config: &ReplicaConfig) -> Result<Log, LogError> {
        let client = async_nats::ConnectOptions::new()
            .connection_timeout(Duration::from_secs(5))
            .name(format!("canopy-server {}", config.map))
            .connect(config.urls.as_slice())
            .await
            .map_err(|e| nats("connect")(&e))?;
        let max_inline = client.server_info().max_payload.saturating_sub(HEADER_ROOM);
        let js = jetstream::ContextBuilder::new()
            .timeout(config.ack_timeout)
            .build(client);
        let stream_name = config.stream_name();
        let subject = format!("canopy.{}.log", config.map);
        let replicas = config.stream_replicas;
        js.get_or_create_stream(stream::Config {
            name: stream_name.clone(),
            subjects: vec![subject.clone()],
            num_replicas: replicas,
            duplicate_window: DUPLICATE_WINDOW,
            storage: stream::StorageType::File,
            ..Default::default()
        })
        .await
        .map_err(|e| nats("create the stream")(&e))?;
        let bucket = |kind: &str| format!("canopy-{}-{kind}", config.map);
        let blobs = object_bucket(&js, bucket("blobs"), replicas).await?;
        let snapshots = object_bucket(&js, bucket("snapshots"), replicas).await?;
        // The key-value bucket's stream, made directly: the client's bucket creation first
        // asks for account information in a form that nats-server 2.9 does not answer.
        let lease_bucket = bucket("lease");
        js.get_or_create_stream(stream::Config {
            name: format!("KV_{lease_bucket}"),
            subjects: vec![format!("$KV.{lease_bucket}.>")],
            max_messages_per_subject: 1,
            max_age: super::LEASE_TTL,
            storage: stream::StorageType::File,
            allow_rollup: true,
            deny_delete: true,
            allow_direct: true,
            discard: stream::DiscardPolicy::New,
            num_replicas: replicas,
            ..Default::default()
        })
        .await
        .map_err(|e| nats("create the lease bucket")(&e))?;
        let lease = js
            .get_key_value(lease_bucket)
            .await
            .map_err(|e| nats("open the lease bucket")(&e))?;
        Ok(Log {
            js,
            stream_name,
            subject,
            blobs: Opaque(blobs),
            snapshots: Opaque(snapshots),
            lease,
            id: replica_id(),
            blob_counter: Arc::default(),
            max_inline,
        })
    }

    /// The stream's name.
    pub fn stream_name(&self) -> &str {
        &self.stream_name
    }

    /// The last sequence in the stream (0: empty).
    pub async fn last_sequence(&self) -> Result<u64, LogError> {
        Ok(self.stream_state().await?.last_sequence)
    }

    /// The first sequence still in the stream, and the last.
    pub async fn stream_state(&self) -> Result<stream::State, LogError> {
        // Getting the stream fetches its info: one request.
        let stream = self
            .js
            .get_stream(&self.stream_name)
            .await
            .map_err(|e| nats("stream info")(&e))?;
        Ok(stream.cached_info().state.clone())
    }

    /// Publishes a frame; its message id makes a retry within [`DUPLICATE_WINDOW`] a
    /// duplicate. Returns once JetStream has sent the message on (the ack may still fail:
    /// see [`PendingAck::wait`]).
    pub async fn publish_frame(&self, frame: &FrameRecord) -> Result<PendingAck, LogError> {
        let mut bytes = frame.encode();
        record::seal(&mut bytes, 0);
        let id = format!(
            "frame-{}-{}",
            hex(frame.sensor_id.as_bytes()),
            frame.sequence
        );
        self.publish("frame", Bytes::from(bytes), id).await
    }

    /// Publishes a box cleared (header kind `clear-box`, the write-ahead log's record as
    /// payload).
    pub async fn publish_clear(&self, clear: &ClearRecord) -> Result<PendingAck, LogError> {
        let mut bytes = clear.encode();
        record::seal(&mut bytes, 0);
        let id = format!("clear-{}", self.unique());
        self.publish("clear-box", Bytes::from(bytes), id).await
    }

    /// Publishes a reset to `resolution_m`.
    pub async fn publish_reset(&self, resolution_m: f64) -> Result<PendingAck, LogError> {
        let id = format!("reset-{}", self.unique());
        let payload = Bytes::copy_from_slice(&resolution_m.to_le_bytes());
        self.publish("reset", payload, id).await
    }

    /// Publishes an import of `bytes` (the caller has checked that they parse).
    pub async fn publish_import(
        &self,
        format: ImportFormat,
        bytes: Vec<u8>,
    ) -> Result<PendingAck, LogError> {
        let id = format!("import-{}", self.unique());
        self.publish(format.record(), Bytes::from(bytes), id).await
    }

    async fn publish(
        &self,
        kind: &'static str,
        payload: Bytes,
        id: String,
    ) -> Result<PendingAck, LogError> {
        let mut message = jetstream::message::PublishMessage::build()
            .message_id(&id)
            .header(RECORD, kind)
            .header(FORMAT, RECORD_FORMAT.to_string().as_str());
        if payload.len() > self.max_inline {
            // The blob is complete (on a quorum) before the message naming it exists.
            let name = format!("{id}-{}", self.unique());
            self.blobs
                .put(name.as_str(), &mut payload.as_ref())
                .await
                .map_err(|e| nats("store a large record")(&e))?;
            message = message.header(BLOB, name.as_str());
        } else {
            message = message.payload(payload);
        }
        let ack = self
            .js
            .send_publish(self.subject.clone(), message)
            .await
            .map_err(|e| nats("publish")(&e))?;
        Ok(PendingAck(ack))
    }

    /// Follows the stream from `from` on, in order.
    pub async fn follow(&self, from: u64) -> Result<Follower, LogError> {
        let stream = self
            .js
            .get_stream(&self.stream_name)
            .await
            .map_err(|e| nats("follow the stream")(&e))?;
        let consumer = stream
            .create_consumer(consumer::pull::OrderedConfig {
                deliver_policy: consumer::DeliverPolicy::ByStartSequence {
                    start_sequence: from.max(1),
                },
                ..Default::default()
            })
            .await
            .map_err(|e| nats("follow the stream")(&e))?;
        let messages = consumer
            .messages()
            .await
            .map_err(|e| nats("follow the stream")(&e))?;
        Ok(Follower {
            log: self.clone(),
            messages: Opaque(messages),
            next: from.max(1),
        })
    }

    async fn read_blob(&self, name: &str) -> Result<Vec<u8>, LogError> {
        read_object(&self.blobs, name, "read a large record").await
    }

    /// Deletes a blob whose message was purged.
    pub async fn delete_blob(&self, name: &str) -> Result<(), LogError> {
        self.blobs
            .delete(name)
            .await
            .map_err(|e| nats("delete a large record")(&e))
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

    /// The newest snapshot, if any.
    pub async fn newest_snapshot(&self) -> Result<Option<Snapshot>, LogError> {
        let Some(&sequence) = self.snapshot_sequences().await?.last() else {
            return Ok(None);
        };
        let bytes =
            read_object(&self.snapshots, &snapshot_name(sequence), "read a snapshot").await?;
        Ok(Some(Snapshot { sequence, bytes }))
    }

    /// Stores the snapshot at `sequence`, then keeps only the newest `keep` and purges the
    /// stream below the oldest kept. Returns the first sequence left in the stream.
    pub async fn put_snapshot(
        &self,
        sequence: u64,
        bytes: &[u8],
        keep: usize,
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

    fn unique(&self) -> String {
        let n = self.blob_counter.fetch_add(1, Ordering::Relaxed);
        format!("{}-{n}", self.id)
    }
}

/// A publish on its way: wait for JetStream's ack.
#[derive(Debug)]
pub struct PendingAck(jetstream::context::PublishAckFuture);

impl PendingAck {
    /// The message's stream sequence (for a duplicate, the first copy's), once stored on a
    /// quorum. Errors: no ack within the context's timeout, or a refusal.
    pub async fn wait(self) -> Result<u64, LogError> {
        let ack = self.0.await.map_err(|e| nats("publish ack")(&e))?;
        Ok(ack.sequence)
    }
}

/// The stream's messages in order ([`Log::follow`]).
#[derive(Debug)]
pub struct Follower {
    log: Log,
    messages: Opaque<consumer::pull::Ordered>,
    next: u64,
}

/// A field whose type has no `Debug`: shown as `..`.
#[derive(Clone)]
struct Opaque<T>(T);

impl<T> std::ops::Deref for Opaque<T> {
    type Target = T;
    fn deref(&self) -> &T {
        &self.0
    }
}

impl<T> std::ops::DerefMut for Opaque<T> {
    fn deref_mut(&mut self) -> &mut T {
        &mut self.0
    }
}

impl<T> std::fmt::Debug for Opaque<T> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("..")
    }
}

impl Follower {
    /// The next message, decoded; `None` when the consumer ended. A message this build
    /// cannot decode is [`LogError::BadMessage`], a purged stretch [`LogError::Gap`].
    pub async fn next(&mut self) -> Option<Result<Delivered, LogError>> {
        let message = match self.messages.next().await? {
            Ok(m) => m,
            Err(e) => return Some(Err(nats("follow the stream")(&e))),
        };
        Some(self.decode(message).await)
    }

    async fn decode(&mut self, message: jetstream::Message) -> Result<Delivered, LogError> {
        let (sequence, pending) = {
            let info = message.info().map_err(|e| nats("follow the stream")(&e))?;
            (info.stream_sequence, info.pending)
        };
        if sequence != self.next {
            return Err(LogError::Gap {
                stream: self.log.stream_name.clone(),
                expected: self.next,
                got: sequence,
            });
        }
        let bad = |reason: String| LogError::BadMessage {
            stream: self.log.stream_name.clone(),
            sequence,
            reason,
        };
        let headers = message.headers.clone().unwrap_or_default();
        let header = |name: &str| headers.get(name).map(|v| v.as_str().to_owned());
        let format = header(FORMAT).and_then(|f| f.parse::<u32>().ok());
        if format != Some(RECORD_FORMAT) {
            return Err(bad(format!(
                "record format {format:?}: this build reads {RECORD_FORMAT}; run the newer build"
            )));
        }
        let blob = header(BLOB);
        let payload = match &blob {
            Some(name) => self.log.read_blob(name).await?,
            None => message.payload.to_vec(),
        };
        let kind = header(RECORD).unwrap_or_default();
        let entry = match kind.as_str() {
            "frame" | "clear-box" => {
                let decoded = record::decode(&payload).map_err(|e| bad(format!("{kind}: {e}")))?;
                match (kind.as_str(), decoded.record) {
                    ("frame", Record::Frame(frame)) => Entry::Frame(frame),
                    ("clear-box", Record::Clear(clear)) => Entry::Clear(clear),
                    (kind, _) => return Err(bad(format!("{kind}: holds another record kind"))),
                }
            }
            "reset" => {
                let b: [u8; 8] = payload
                    .as_slice()
                    .try_into()
                    .map_err(|_| bad(format!("reset of {} bytes, not 8", payload.len())))?;
                Entry::Reset {
                    resolution_m: f64::from_le_bytes(b),
                }
            }
            "import-bt" | "import-ot" | "import-cmap" => Entry::Import {
                format: match kind.as_str() {
                    "import-bt" => ImportFormat::Bt,
                    "import-ot" => ImportFormat::Ot,
                    _ => ImportFormat::Native,
                },
                bytes: payload,
            },
            other => return Err(bad(format!("unknown record kind {other:?}"))),
        };
        self.next = sequence + 1;
        Ok(Delivered {
            sequence,
            pending,
            entry,
            blob,
        })
    }
}

async fn object_bucket(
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
async fn read_object(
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

fn snapshot_name(sequence: u64) -> String {
    format!("{SNAPSHOT_PREFIX}{sequence:020}")
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// A name for this process among the replicas: its start time and process id.
fn replica_id() -> String {
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos());
    format!("{:x}{:x}", nanos, std::process::id())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frame_ids_are_the_sensor_and_sequence_and_safe_in_a_header() {
        assert_eq!(hex("lidar/0".as_bytes()), "6c696461722f30");
        assert_eq!(snapshot_name(42), "snapshot-00000000000000000042");
    }
}
