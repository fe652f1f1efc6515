//! A replica's side of the replicated log ([`crate::replica`]): frames, boxes cleared,
//! resets and imports are published to JetStream and applied when they come back from the
//! stream, in stream order, by the follower task; snapshots go to the object store while
//! this replica holds the lease.
//!
//! A frame is acknowledged once JetStream has acked its publish (it is on a quorum) and
//! this replica has applied that sequence; the acknowledgement's `map_version` is the
//! sequence. A retry of a frame already in the stream (its idempotency key is the message
//! id) is acknowledged with the first copy's sequence, marked `duplicate`. Publishes ride
//! through a leader election or a lost node: they are tried again, with the same message
//! id, until `--nats-write-timeout-ms` (30 s by default); only then, or when the replica
//! has not applied the record by then, is the frame refused with `Unavailable`, never
//! acknowledged. A message that cannot be applied (a file that no longer
//! parses, a frame the engine refuses) leaves the map as it was on every replica alike,
//! and its sequence still becomes the map version, so replicas stay equal.

use std::sync::atomic::Ordering::Relaxed;
use std::sync::Arc;
use std::time::{Duration, Instant};

use canopy_proto::v1 as pb;
use tonic::Status;

use super::convert::{self, Format};
use super::replica::{bootstrap, PendingWalk, Replication};
use super::server::MapServer;
use super::state::blocking;
use super::status;
use crate::map::{NativeMeta, OccupancyMap};
use crate::replica::{
    Delivered, Entry, ImportFormat, LogError, PendingAck, KEEP_SNAPSHOTS, LEASE_TTL,
};
use crate::store::{ClearRecord, FrameRecord};

/// How long the follower waits for a message before asking the stream whether it is
/// behind. Short: after a stream leader is lost the consumer may go quiet rather than
/// fail, and writes wait for this replica to apply them; asking costs one request.
const QUIET: Duration = Duration::from_secs(1);

fn unavailable(what: &str, e: &LogError) -> Status {
    Status::unavailable(format!("{what}: {e}"))
}

/// What the first stage of a replicated ingest stream hands the second: the publish whose
/// ack to wait for.
#[derive(Debug)]
pub(super) struct Published {
    pub(super) ack: PendingAck,
    pub(super) sensor_id: String,
    pub(super) sequence: u64,
}

impl MapServer {
    /// Validates a frame and publishes it to the log (first stage of ingest).
    pub(super) async fn publish_frame(
        &self,
        r: &Arc<Replication>,
        frame: pb::Frame,
    ) -> Result<Published, Status> {
        let r = Arc::clone(r);
        let limits = self.limits;
        let record: FrameRecord = blocking(move || {
            Ok(convert::frame_record(
                frame,
                limits.max_points_per_frame,
                limits.default_max_range_m,
            )?)
        })
        .await?;
        let record = Arc::new(record);
        r.walks.start(Arc::clone(&record));
        // Until the walk is under way, a failure or a dropped call (the client gone while
        // the publish is retried) marks it failed, so that the follower never waits for it.
        let mut pending = PendingWalk {
            r: Arc::clone(&r),
            record: Arc::clone(&record),
            armed: true,
        };
        let ack = r
            .log
            .publish_frame(&record)
            .await
            .map_err(|e| unavailable("frame not logged", &e))?;
        // Walked while JetStream stores the frame and sends it back (to the end, even if
        // this call is dropped meanwhile).
        pending.armed = false;
        let (s, r2, walked) = (self.clone(), Arc::clone(&r), Arc::clone(&record));
        blocking(move || {
            let w = s.walk(&walked).ok();
            r2.walks.finish(&walked, w);
            Ok(())
        })
        .await?;
        let record = Arc::unwrap_or_clone(record);
        Ok(Published {
            ack,
            sensor_id: record.sensor_id,
            sequence: record.sequence,
        })
    }

    /// Waits for a published frame's ack and for this replica to apply it (second stage).
    pub(super) async fn acknowledge(
        &self,
        r: &Replication,
        p: Published,
    ) -> Result<pb::FrameAck, Status> {
        let stored = p.ack.wait().await;
        self.metrics
            .log_publish_retries
            .store(r.log.write_retries(), Relaxed);
        let stored = stored.map_err(|e| unavailable("frame not acknowledged by JetStream", &e))?;
        let version = stored.sequence;
        if stored.duplicate {
            self.metrics.frames_deduplicated.fetch_add(1, Relaxed);
            tracing::info!(
                version,
                sequence = p.sequence,
                "a retried frame: already in the log, acknowledged as its first copy"
            );
        }
        self.reach_applied(r, version).await?;
        let counts = r.counts(version);
        Ok(pb::FrameAck {
            sensor_id: p.sensor_id,
            sequence: p.sequence,
            points_used: counts.points_used,
            points_skipped: counts.points_skipped,
            apply_time_s: counts.apply_time_s,
            map_version: version,
            duplicate: stored.duplicate,
        })
    }

    /// Waits until this replica has applied `version` (at most the write timeout).
    async fn reach_applied(&self, r: &Replication, version: u64) -> Result<(), Status> {
        let wait = r.config.write_timeout;
        self.lock.reach(version, wait).await.map_err(|e| {
            Status::unavailable(format!(
                "stored in the log at sequence {version}, but not yet applied here: {}",
                e.message()
            ))
        })
    }

    /// Logs an import of `bytes` (parsed first, so that only a valid file is logged), and
    /// answers once it is applied here.
    pub(super) async fn import_logged(
        &self,
        r: &Replication,
        format: Format,
        bytes: Vec<u8>,
    ) -> Result<pb::MapInfo, Status> {
        let model = self.limits.model;
        let bytes = blocking(move || {
            format
                .read(&bytes, model)
                .map_err(|e| status::engine("chunks.data", e))?;
            Ok(bytes)
        })
        .await?;
        let ack = r
            .log
            .publish_import(import_format(format), bytes)
            .await
            .map_err(|e| unavailable("import not logged", &e))?;
        self.logged_change(r, ack).await
    }

    /// Logs a box cleared (checked against the map first), and answers once it is applied
    /// here.
    pub(super) async fn clear_logged(
        &self,
        r: &Replication,
        record: ClearRecord,
        voxels: u64,
    ) -> Result<pb::ClearBoxResponse, Status> {
        let ack = r
            .log
            .publish_clear(&record)
            .await
            .map_err(|e| unavailable("clear not logged", &e))?;
        let map_version = ack
            .wait()
            .await
            .map_err(|e| unavailable("clear not acknowledged by JetStream", &e))?
            .sequence;
        self.reach_applied(r, map_version).await?;
        Ok(pb::ClearBoxResponse {
            map_version,
            voxels,
        })
    }

    /// Logs a reset to `resolution_m`, and answers once it is applied here.
    pub(super) async fn reset_logged(
        &self,
        r: &Replication,
        resolution_m: f64,
    ) -> Result<pb::MapInfo, Status> {
        OccupancyMap::with_model(resolution_m, self.limits.model)
            .map_err(|e| status::engine("resolution_m", e))?;
        let ack = r
            .log
            .publish_reset(resolution_m)
            .await
            .map_err(|e| unavailable("reset not logged", &e))?;
        self.logged_change(r, ack).await
    }

    async fn logged_change(&self, r: &Replication, ack: PendingAck) -> Result<pb::MapInfo, Status> {
        let version = ack
            .wait()
            .await
            .map_err(|e| unavailable("change not acknowledged by JetStream", &e))?
            .sequence;
        self.reach_applied(r, version).await?;
        self.info(false).await
    }

    /// Applies one message of the log at its sequence. Blocking.
    fn apply_logged(&self, r: &Replication, d: Delivered) {
        let sequence = d.sequence;
        let applied = match d.entry {
            Entry::Frame(record) => {
                let walked = r.walks.take(&record);
                if walked.is_some() {
                    self.metrics
                        .frames_walked_by_publisher
                        .fetch_add(1, Relaxed);
                }
                self.apply_record(&record, walked, |shared, stats, apply_time| {
                    // Before the version is published: its acknowledgement reads them.
                    r.keep_counts(sequence, stats, apply_time);
                    shared.version = sequence;
                    shared.frames_ingested += 1;
                    Ok(())
                })
                .map(|_| ())
            }
            Entry::Clear(record) => self.apply_clear(&record, |shared| {
                shared.version = sequence;
                Ok(())
            }),
            Entry::Reset { resolution_m } => {
                OccupancyMap::with_model(resolution_m, self.limits.model)
                    .map_err(|e| status::engine("reset", e))
                    .map(|map| self.replace_at(map, sequence))
            }
            Entry::Import { format, bytes } => file_format(format)
                .read(&bytes, self.limits.model)
                .map_err(|e| status::engine("import", e))
                .map(|map| self.replace_at(map, sequence)),
        };
        if let Err(e) = applied {
            // Every replica refuses it alike: the map stays as it was, at this version.
            tracing::error!(sequence, error = %e.message(), "log message not applied");
            let mut shared = self.lock.write();
            shared.version = sequence;
        }
        self.metrics.map_version.fetch_max(sequence, Relaxed);
    }

    fn replace_at(&self, map: OccupancyMap, sequence: u64) {
        let stats = map.stats();
        let mut shared = self.lock.write();
        shared.replace(map, stats, sequence);
        self.metrics.set_stats(&stats);
    }
}

fn import_format(format: Format) -> ImportFormat {
    match format {
        Format::Bt => ImportFormat::Bt,
        Format::Ot => ImportFormat::Ot,
        Format::Native => ImportFormat::Native,
    }
}

fn file_format(format: ImportFormat) -> Format {
    match format {
        ImportFormat::Bt => Format::Bt,
        ImportFormat::Ot => Format::Ot,
        ImportFormat::Native => Format::Native,
    }
}

/// Follows the log from the map's version on, applying each message, for as long as the
/// process runs. A lost connection is followed again from where it stopped; a message this
/// build cannot read stops the replica's map at the version before it (logged as an error;
/// ingest then times out with `Unavailable`).
pub(crate) async fn follow(server: MapServer, r: Arc<Replication>) {
    loop {
        let from = server.lock.version() + 1;
        let mut follower = match r.log.follow(from).await {
            Ok(f) => f,
            Err(e) => {
                tracing::warn!(error = %e, "cannot follow the log; retrying");
                tokio::time::sleep(Duration::from_millis(500)).await;
                continue;
            }
        };
        loop {
            // A consumer may go quiet rather than fail when the NATS node it was on went
            // away: when nothing came for a while but the stream holds more, follow anew.
            let item = match tokio::time::timeout(QUIET, follower.next()).await {
                Ok(Some(item)) => item,
                Ok(None) => break,
                Err(_) => match r.log.stream_state().await {
                    // Purged past this map while it was away: nothing after it is left to
                    // deliver, so go on from the newest snapshot.
                    Ok(state) if state.first_sequence > server.lock.version() + 1 => {
                        r.saw_last(state.last_sequence);
                        tracing::warn!(
                            first = state.first_sequence,
                            version = server.lock.version(),
                            "the log was purged past this replica's map; loading the newest \
                             snapshot to go on"
                        );
                        catch_up_from_snapshot(&server, &r).await;
                        break;
                    }
                    Ok(state) if state.last_sequence > server.lock.version() => {
                        r.saw_last(state.last_sequence);
                        tracing::info!(
                            last = state.last_sequence,
                            "the log's consumer went quiet; following again"
                        );
                        break;
                    }
                    _ => continue,
                },
            };
            match item {
                Ok(d) => {
                    r.saw_last(d.sequence + d.pending);
                    let (s, r2) = (server.clone(), Arc::clone(&r));
                    let applied = blocking(move || {
                        s.apply_logged(&r2, d);
                        Ok(())
                    })
                    .await;
                    if let Err(e) = applied {
                        tracing::error!(error = %e.message(), "applying a log message failed");
                    }
                }
                Err(e @ LogError::Nats { .. }) => {
                    tracing::warn!(error = %e, "following the log broke off; following again");
                    break;
                }
                Err(e @ LogError::Gap { .. }) => {
                    // Purged past this map while it was away (paused, cut off): start again
                    // from the newest snapshot, which is past the purge.
                    tracing::warn!(
                        error = %e,
                        "the log was purged past this replica's map; loading the newest \
                         snapshot to go on"
                    );
                    catch_up_from_snapshot(&server, &r).await;
                    break;
                }
                Err(e) => {
                    tracing::error!(error = %e, "the log cannot be followed further");
                    return;
                }
            }
        }
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
}

/// Replaces the map with the newest snapshot, if it is newer than the map (after a gap in
/// the stream: the messages after the map were purged).
async fn catch_up_from_snapshot(server: &MapServer, r: &Arc<Replication>) {
    let model = server.limits.model;
    // Without a snapshot the stream must start at 1 (no gap): the map is not replaced.
    match bootstrap(&r.log, || OccupancyMap::with_model(0.1, model)).await {
        Ok((map, frames, version)) if version > server.lock.version() => {
            let s = server.clone();
            let replaced = blocking(move || {
                s.replace_at(map, version);
                s.lock.write().frames_ingested = frames;
                Ok(())
            })
            .await;
            match replaced {
                Ok(()) => tracing::info!(version, "the map is the snapshot's; following on"),
                Err(e) => tracing::error!(error = %e.message(), "the snapshot was not loaded"),
            }
        }
        Ok((_, _, version)) => {
            tracing::error!(version, "no snapshot past the gap yet; trying again");
            tokio::time::sleep(Duration::from_secs(1)).await;
        }
        Err(e) => {
            tracing::error!(error = %e, "loading the newest snapshot failed; trying again");
            tokio::time::sleep(Duration::from_secs(1)).await;
        }
    }
}

/// While this replica holds the snapshot lease (taken when free, renewed every third of
/// [`LEASE_TTL`]), writes a snapshot to the object store every `snapshot_every` messages,
/// then purges the stream below the oldest one kept and deletes the purged messages'
/// blobs.
pub(crate) async fn snapshots(server: MapServer, r: Arc<Replication>) {
    let mut held: Option<u64> = None;
    let mut last: Option<u64> = None;
    loop {
        tokio::time::sleep(LEASE_TTL / 3).await;
        held = match r.log.lease(held).await {
            Ok(h) => h,
            Err(e) => {
                tracing::warn!(error = %e, "snapshot lease");
                None
            }
        };
        r.lease_held.store(held.is_some(), Relaxed);
        let Some(_) = held else { continue };
        let newest = match last {
            Some(v) => v,
            None => match r.log.snapshot_sequences().await {
                Ok(s) => *last.insert(s.last().copied().unwrap_or(0)),
                Err(e) => {
                    tracing::warn!(error = %e, "listing snapshots");
                    continue;
                }
            },
        };
        let version = server.lock.version();
        if version < newest + r.config.snapshot_every.max(1) {
            continue;
        }
        let start = Instant::now();
        let s = server.clone();
        let written = blocking(move || {
            let (map, version, frames) = {
                let shared = s.lock.read_unrecorded();
                (shared.map.clone(), shared.version, shared.frames_ingested)
            };
            let mut bytes = Vec::new();
            let meta = NativeMeta {
                map_version: version,
                frames,
            };
            map.write_native(&mut bytes, meta)
                .map_err(|e| status::engine("snapshot", e))?;
            Ok((version, bytes))
        })
        .await;
        let (version, bytes) = match written {
            Ok(w) => w,
            Err(e) => {
                tracing::error!(error = %e.message(), "snapshot not written");
                continue;
            }
        };
        let purge = !r.config.keep_log;
        match r
            .log
            .put_snapshot(version, &bytes, KEEP_SNAPSHOTS, purge)
            .await
        {
            Ok(first_kept) => {
                last = Some(version);
                server.metrics.snapshot_write.observe(start.elapsed());
                tracing::info!(
                    version,
                    bytes = bytes.len(),
                    first_kept,
                    purged = purge,
                    "snapshot stored"
                );
                // With the whole log kept, every blob may still be named.
                if purge {
                    match r.log.sweep_blobs(first_kept).await {
                        Ok(0) => {}
                        Ok(n) => tracing::info!(deleted = n, "blobs no kept message names deleted"),
                        Err(e) => tracing::warn!(error = %e, "blobs not swept"),
                    }
                }
            }
            Err(e) => tracing::warn!(error = %e, "snapshot not stored"),
        }
    }
}
