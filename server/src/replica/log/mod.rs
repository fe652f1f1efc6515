//! The map's log in JetStream: publishing changes, following the stream, snapshots, blobs
//! and the snapshot lease.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use tokio::time::Instant;

use async_nats::jetstream::{self, consumer, context::Context, kv, object_store, stream};
use bytes::Bytes;
use futures_util::StreamExt as _;

use super::ReplicaConfig;
use crate::store::record::{self, ClearRecord, FrameRecord, Record};

mod objects;
mod retry;

use objects::{object_bucket, read_object};
pub use objects::{Snapshot, SnapshotReader};
pub(crate) use retry::patiently;
use retry::{until, Backoff};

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
/// Room left in a NATS message for the headers.
const HEADER_ROOM: usize = 4096;
/// How long one JetStream request, or one wait for a publish ack, lasts before it is tried
/// again (within the write timeout, for writes).
const ATTEMPT_TIMEOUT: Duration = Duration::from_secs(2);
/// How often the client pings the NATS server it is connected to: a server that stopped
/// answering (SIGSTOP, a cut link) is left for another after two pings unanswered.
const PING_INTERVAL: Duration = Duration::from_secs(2);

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
    /// This replica's name in blob names, keyless frames' message ids and the lease:
    /// unique per process.
    id: String,
    blob_counter: Arc<AtomicU64>,
    /// Largest payload sent inline in a message.
    max_inline: usize,
    /// How long a write (a publish and its ack, a blob) is tried before it is refused.
    write_timeout: Duration,
    /// [`ReplicaConfig::blob_slack`].
    blob_slack: Duration,
    /// Publishes and blob writes tried again so far.
    retries: Arc<AtomicU64>,
    /// The stream's replicas, as JetStream holds it.
    replicas: usize,
}

impl Log {
    /// Connects to NATS and makes (or finds) the map's stream and buckets. While NATS
    /// starts, or its JetStream cluster has no quorum or elects a leader, it waits and tries
    /// again, for as long as it takes (logging each try): it never gives up on a timeout.
    /// Errors: a configuration NATS refuses for good.
    pub async fn open(config: &ReplicaConfig) -> Result<Log, LogError> {
        config.validate()?;
        patiently("open the map's log", || Log::try_open(config)).await
    }

    async fn try_open(config: &ReplicaConfig) -> Result<Log, LogError> {
        let client = async_nats::ConnectOptions::new()
            .connection_timeout(Duration::from_secs(5))
            .ping_interval(PING_INTERVAL)
            .name(format!("canopy-server {}", config.map))
            .connect(config.urls.as_slice())
            .await
            .map_err(|e| nats("connect")(&e))?;
        let info = client.server_info();
        let max_inline = info.max_payload.saturating_sub(HEADER_ROOM);
        let replicas = match config.stream_replicas {
            Some(n) => n,
            None => {
                // The cluster's servers: those this one knows of (itself included; a
                // node just started may not know them all yet) or those given, whichever
                // are more; up to 3.
                let mut known: std::collections::BTreeSet<String> =
                    info.connect_urls.iter().cloned().collect();
                known.insert(format!("{}:{}", info.host, info.port));
                let given: std::collections::BTreeSet<&str> = config
                    .urls
                    .iter()
                    .map(|u| u.rsplit("://").next().unwrap_or(u).trim_end_matches('/'))
                    .collect();
                let n = known.len().max(given.len()).clamp(1, 3);
                tracing::info!(
                    servers = known.len(),
                    replicas = n,
                    "--nats-replicas not given: the stream and buckets get one replica per \
                     NATS server of the cluster, up to 3"
                );
                n
            }
        };
        let js = jetstream::ContextBuilder::new()
            .timeout(ATTEMPT_TIMEOUT.min(config.write_timeout))
            .build(client);
        let stream_name = config.stream_name();
        let subject = format!("canopy.{}.log", config.map);
        let mut log_stream = js
            .get_or_create_stream(stream::Config {
                name: stream_name.clone(),
                subjects: vec![subject.clone()],
                num_replicas: replicas,
                duplicate_window: DUPLICATE_WINDOW,
                storage: stream::StorageType::File,
                ..Default::default()
            })
            .await
            .map_err(|e| nats("create the stream")(&e))?;
        let held = log_stream
            .info()
            .await
            .map_err(|e| nats("stream info")(&e))?
            .config
            .num_replicas;
        if held != replicas {
            tracing::warn!(
                stream = %stream_name,
                held,
                asked = replicas,
                "the stream exists with another replica count, kept as it is"
            );
        } else {
            tracing::info!(stream = %stream_name, replicas, "the map's log");
        }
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
            write_timeout: config.write_timeout,
            blob_slack: config.blob_slack,
            retries: Arc::default(),
            replicas: held,
        })
    }

    /// The stream's replica count, as JetStream holds it.
    pub fn replicas(&self) -> usize {
        self.replicas
    }

    /// Publishes and blob writes tried again since the log was opened (each try after the
    /// first of one write counts once).
    pub fn write_retries(&self) -> u64 {
        self.retries.load(Ordering::Relaxed)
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

    /// Publishes a frame. Its message id is its idempotency key (`frame-<key>`), so a
    /// retry within [`DUPLICATE_WINDOW`], from this replica or another, is a duplicate; a
    /// frame without a key gets an id no other message has (`frame-<replica>-<n>`).
    /// Returns once the message is sent (the ack may still fail: see [`PendingAck::wait`]).
    pub async fn publish_frame(&self, frame: &FrameRecord) -> Result<PendingAck, LogError> {
        let mut bytes = frame.encode();
        record::seal(&mut bytes, 0);
        self.publish("frame", Bytes::from(bytes), frame_message_id(frame, self))
            .await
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

    /// Sends one change: its blob first when it is too large for a message, then the
    /// message. Each is tried again with backoff on JetStream's errors (no quorum, a leader
    /// being elected, a node lost) until the write timeout, always with the same message id
    /// and blob name, so that a retry is stored once.
    async fn publish(
        &self,
        kind: &'static str,
        payload: Bytes,
        id: String,
    ) -> Result<PendingAck, LogError> {
        let deadline = Instant::now() + self.write_timeout;
        let mut message = jetstream::message::PublishMessage::build()
            .message_id(&id)
            .header(RECORD, kind)
            .header(FORMAT, RECORD_FORMAT.to_string().as_str());
        if payload.len() > self.max_inline {
            // The blob is complete (on a quorum) before the message naming it exists. A
            // blob whose message is never stored is deleted by the sweep
            // ([`Log::sweep_blobs`]), never here: a publish that timed out may still have
            // been stored.
            let name = format!("{id}-{}", self.unique());
            until(
                deadline,
                || async {
                    self.blobs
                        .put(name.as_str(), &mut payload.as_ref())
                        .await
                        .map(|_| ())
                        .map_err(|e| nats("store a large record")(&e))
                },
                &self.retries,
            )
            .await?;
            message = message.header(BLOB, name.as_str());
        } else {
            message = message.payload(payload);
        }
        let mut pending = PendingAck {
            log: self.clone(),
            message,
            deadline,
            sent: None,
        };
        pending.send().await?;
        Ok(pending)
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

    fn unique(&self) -> String {
        let n = self.blob_counter.fetch_add(1, Ordering::Relaxed);
        format!("{}-{n}", self.id)
    }
}

/// A publish on its way: wait for JetStream's ack.
#[derive(Debug)]
pub struct PendingAck {
    log: Log,
    message: jetstream::message::PublishMessage,
    deadline: Instant,
    /// The ack of the last send, until it is awaited.
    sent: Option<Opaque<jetstream::context::PublishAckFuture>>,
}

/// A change stored in the stream.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Stored {
    /// Its stream sequence; for a duplicate, the first copy's.
    pub sequence: u64,
    /// The stream held a message with the same id (a retry): this one was not stored again.
    pub duplicate: bool,
}

impl PendingAck {
    /// Sends the message (again), until it is sent or the deadline passes.
    async fn send(&mut self) -> Result<(), LogError> {
        let log = &self.log;
        let message = &self.message;
        let ack = until(
            self.deadline,
            || async {
                log.js
                    .send_publish(log.subject.clone(), message.clone())
                    .await
                    .map_err(|e| nats("publish")(&e))
            },
            &log.retries,
        )
        .await?;
        self.sent = Some(Opaque(ack));
        Ok(())
    }

    /// The message's stream sequence (for a duplicate, the first copy's), once stored on a
    /// quorum. A missing or failed ack (a leader election, a node lost) sends the message
    /// again, with the same id, until the write timeout. Errors: the timeout passed (the
    /// message may or may not be stored), or JetStream refused it for good.
    pub async fn wait(mut self) -> Result<Stored, LogError> {
        let mut backoff = Backoff::new();
        loop {
            let ack = match self.sent.take() {
                Some(ack) => ack.0.await,
                None => {
                    self.send().await?;
                    continue;
                }
            };
            let e = match ack {
                Ok(ack) => {
                    return Ok(Stored {
                        sequence: ack.sequence,
                        duplicate: ack.duplicate,
                    })
                }
                Err(e) => e,
            };
            let permanent = matches!(
                e.kind(),
                jetstream::context::PublishErrorKind::MaxPayloadExceeded
                    | jetstream::context::PublishErrorKind::WrongLastMessageId
                    | jetstream::context::PublishErrorKind::WrongLastSequence
            );
            let wait = backoff.next();
            if permanent || Instant::now() + wait >= self.deadline {
                return Err(LogError::Nats {
                    what: "publish ack",
                    reason: if permanent {
                        e.to_string()
                    } else {
                        format!(
                            "{e} (tried for {:.1} s, the write timeout)",
                            self.log.write_timeout.as_secs_f64()
                        )
                    },
                });
            }
            self.log.retries.fetch_add(1, Ordering::Relaxed);
            tracing::debug!(error = %e, "publish not acknowledged; sending it again");
            tokio::time::sleep(wait).await;
        }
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
    /// A message before the next one expected (delivered again when the consumer was made
    /// anew after a fault) is skipped: it was applied.
    pub async fn next(&mut self) -> Option<Result<Delivered, LogError>> {
        loop {
            let message = match self.messages.next().await? {
                Ok(m) => m,
                Err(e) => return Some(Err(nats("follow the stream")(&e))),
            };
            if message
                .info()
                .is_ok_and(|info| info.stream_sequence < self.next)
            {
                continue;
            }
            return Some(self.decode(message).await);
        }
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

/// A frame's message id: `frame-<idempotency key>`, or for a frame without one
/// `frame-<replica>-<n>`, which no other message has.
fn frame_message_id(frame: &FrameRecord, log: &Log) -> String {
    match &frame.key {
        Some(key) => format!("frame-{key}"),
        None => format!("frame-{}", log.unique()),
    }
}

/// A name for this process among the replicas: its start time and process id.
/// 64 random bits, after the start time and process id (which alone could meet on two
/// machines), in hex.
fn replica_id() -> String {
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos());
    let mut random = [0u8; 8];
    // Without a random source, the time and process id still tell replicas apart.
    let _ = getrandom::getrandom(&mut random);
    format!(
        "{:x}{:x}{:016x}",
        nanos,
        std::process::id(),
        u64::from_le_bytes(random)
    )
}

#[cfg(test)]
mod tests {
    use super::objects::snapshot_name;

    #[test]
    fn snapshot_names_sort_by_sequence() {
        assert_eq!(snapshot_name(42), "snapshot-00000000000000000042");
        assert!(snapshot_name(9) < snapshot_name(10));
    }
}
