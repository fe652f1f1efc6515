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

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering::Relaxed};
use std::sync::{Arc, Mutex, PoisonError};
use std::time::{Duration, Instant};

use canopy_proto::v1 as pb;
use tonic::Status;

use super::convert::{self, Format};
use super::ingest::Walked;
use super::map_service::MapServer;
use super::state::blocking;
use super::status;
use crate::map::{InsertStats, NativeMeta, OccupancyMap};
use crate::replica::{
    patiently, Delivered, Entry, ImportFormat, Log, LogError, PendingAck, ReplicaConfig,
    KEEP_SNAPSHOTS, LEASE_TTL,
};
use crate::store::{ClearRecord, FrameRecord};

/// How long the follower waits for a message before asking the stream whether it is
/// behind.
const QUIET: Duration = Duration::from_secs(2);
/// Counts of frames applied recently, kept for their acknowledgements.
const KEPT_COUNTS: usize = 4096;

/// The counts of one applied frame, for its acknowledgement.
#[derive(Debug, Clone, Copy, Default)]
pub(super) struct FrameCounts {
    pub(super) points_used: u64,
    pub(super) points_skipped: u64,
    pub(super) apply_time_s: f64,
}

/// A replica's connection to its map's log, and what it knows of it.
#[derive(Debug)]
pub(crate) struct Replication {
    pub(super) log: Log,
    pub(super) config: ReplicaConfig,
    /// Counts of recently applied frames, by sequence.
    counts: Mutex<BTreeMap<u64, FrameCounts>>,
    /// The last sequence known to be in the stream.
    last_known: AtomicU64,
    /// Whether this replica holds the snapshot lease.
    lease_held: AtomicBool,
    /// Frames this replica published, walked while JetStream stores them.
    walks: Walks,
}

/// Frames walked by their publisher while JetStream stores them, so that the follower,
/// when the frame comes back from the stream, only applies the update. The update is a
/// function of the grid and the frame alone, so it is the one the follower would make; a
/// walk is used only for a frame equal to the one delivered, on the grid of the map, else
/// the follower walks the frame itself.
#[derive(Debug, Default)]
struct Walks {
    slots: Mutex<std::collections::VecDeque<WalkSlot>>,
    done: std::sync::Condvar,
}

#[derive(Debug)]
struct WalkSlot {
    record: Arc<FrameRecord>,
    /// `None` while the walk runs.
    walked: Option<Option<Walked>>,
}

/// Walks kept at most (the oldest, never taken, are dropped first).
const KEPT_WALKS: usize = 16;
/// How long the follower waits for a walk in progress before walking the frame itself.
const WALK_WAIT: Duration = Duration::from_secs(2);

impl Walks {
    /// Notes that `record` is being walked.
    fn start(&self, record: Arc<FrameRecord>) {
        let mut slots = lock(&self.slots);
        slots.push_back(WalkSlot {
            record,
            walked: None,
        });
        while slots.len() > KEPT_WALKS {
            slots.pop_front();
        }
    }

    /// The walk of `record` (`None`: it failed).
    fn finish(&self, record: &Arc<FrameRecord>, walked: Option<Walked>) {
        let mut slots = lock(&self.slots);
        if let Some(slot) = slots.iter_mut().find(|s| Arc::ptr_eq(&s.record, record)) {
            slot.walked = Some(walked);
        }
        self.done.notify_all();
    }

    /// The walk of a frame equal to `record`, waiting for it while it runs; `None`: no
    /// such walk.
    fn take(&self, record: &FrameRecord) -> Option<Walked> {
        let key = |r: &FrameRecord| (r.key, r.sensor_id.clone(), r.sequence);
        let mut slots = lock(&self.slots);
        let deadline = Instant::now() + WALK_WAIT;
        loop {
            let i = slots.iter().position(|s| key(&s.record) == key(record))?;
            if slots[i].walked.is_some() {
                let slot = slots.remove(i)?;
                return slot.walked.flatten().filter(|_| *slot.record == *record);
            }
            let left = deadline.checked_duration_since(Instant::now())?;
            slots = self
                .done
                .wait_timeout(slots, left)
                .unwrap_or_else(PoisonError::into_inner)
                .0;
        }
    }
}

/// A frame's walk slot, marked failed when dropped while armed ([`Walks::finish`]).
struct PendingWalk {
    r: Arc<Replication>,
    record: Arc<FrameRecord>,
    armed: bool,
}

impl Drop for PendingWalk {
    fn drop(&mut self) {
        if self.armed {
            self.r.walks.finish(&self.record, None);
        }
    }
}

impl Replication {
    pub(crate) fn new(log: Log, config: ReplicaConfig, last_known: u64) -> Self {
        Self {
            log,
            config,
            counts: Mutex::default(),
            last_known: AtomicU64::new(last_known),
            lease_held: AtomicBool::new(false),
            walks: Walks::default(),
        }
    }

    /// The replica's place in the log, for `GetMapInfo`.
    pub(crate) fn info(&self, version: u64) -> pb::Replication {
        let last = self.last_known.load(Relaxed).max(version);
        pb::Replication {
            map: self.config.map.clone(),
            stream: self.log.stream_name().to_owned(),
            log_last_sequence: last,
            lag: last - version,
            snapshot_lease: self.lease_held.load(Relaxed),
        }
    }

    /// The stream is known to hold messages up to `last`.
    pub(crate) fn saw_last(&self, last: u64) {
        self.last_known.fetch_max(last, Relaxed);
    }

    fn keep_counts(&self, sequence: u64, stats: &InsertStats, apply_time: Duration) {
        let mut counts = lock(&self.counts);
        counts.insert(
            sequence,
            FrameCounts {
                points_used: stats.points_used as u64,
                points_skipped: (stats.points_nonfinite + stats.points_out_of_bounds) as u64,
                apply_time_s: apply_time.as_secs_f64(),
            },
        );
        while counts.len() > KEPT_COUNTS {
            counts.pop_first();
        }
    }

    fn counts(&self, sequence: u64) -> FrameCounts {
        lock(&self.counts)
            .get(&sequence)
            .copied()
            .unwrap_or_default()
    }
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(PoisonError::into_inner)
}

fn unavailable(what: &str, e: &LogError) -> Status {
    Status::unavailable(format!("{what}: {e}"))
}

/// Loads the newest snapshot of the map's log (none: `initial`), for [`follow`] to
/// continue from. Returns the map, its frame count and version (the snapshot's sequence).
/// The snapshot is streamed from the object store into the map reader, never held whole.
/// While JetStream cannot answer (no quorum, an election), it waits and tries again.
pub(crate) async fn bootstrap(
    log: &Log,
    initial: impl FnOnce() -> Result<OccupancyMap, crate::map::MapError>,
) -> Result<(OccupancyMap, u64, u64), super::ServeError> {
    let loaded = patiently("load the newest snapshot", || async {
        let Some(snapshot) = log.newest_snapshot().await? else {
            return Ok(None);
        };
        let start = Instant::now();
        let sequence = snapshot.sequence;
        let reader = tokio_util::io::SyncIoBridge::new(snapshot.reader);
        let read = tokio::task::spawn_blocking(move || {
            OccupancyMap::read_native(std::io::BufReader::with_capacity(1 << 20, reader))
        })
        .await
        .map_err(|e| LogError::Nats {
            what: "read a snapshot",
            reason: e.to_string(),
        })?;
        match read {
            Ok((map, meta)) => {
                tracing::info!(
                    sequence,
                    frames = meta.frames,
                    load_s = start.elapsed().as_secs_f64(),
                    "loaded the newest snapshot of the log"
                );
                Ok(Some((map, meta.frames, sequence)))
            }
            // The object store's stream broke off mid-file: read it again.
            Err(e @ crate::map::FileError::Io { .. }) => Err(LogError::Nats {
                what: "read a snapshot",
                reason: e.to_string(),
            }),
            Err(e) => Err(LogError::BadMessage {
                stream: log.stream_name().to_owned(),
                sequence,
                reason: format!("snapshot: {e}"),
            }),
        }
    })
    .await?;
    match loaded {
        Some(loaded) => Ok(loaded),
        None => {
            let state = patiently("read the stream's state", || log.stream_state()).await?;
            if state.first_sequence > 1 {
                return Err(super::ServeError::Replication(LogError::Gap {
                    stream: log.stream_name().to_owned(),
                    expected: 1,
                    got: state.first_sequence,
                }));
            }
            Ok((initial()?, 0, 0))
        }
    }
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
    fn replication(&self) -> Result<&Arc<Replication>, Status> {
        self.replication
            .as_ref()
            .ok_or_else(|| Status::internal("not a replica"))
    }

    /// Validates a frame and publishes it to the log (first stage of ingest).
    pub(super) async fn publish_frame(&self, frame: pb::Frame) -> Result<Published, Status> {
        let r = Arc::clone(self.replication()?);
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
    pub(super) async fn acknowledge(&self, p: Published) -> Result<pb::FrameAck, Status> {
        let r = self.replication()?;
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
        self.reach_applied(version).await?;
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
    async fn reach_applied(&self, version: u64) -> Result<(), Status> {
        let wait = self.replication()?.config.write_timeout;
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
        format: Format,
        bytes: Vec<u8>,
    ) -> Result<pb::MapInfo, Status> {
        let r = Arc::clone(self.replication()?);
        let model = self.limits.model;
        let bytes = blocking(move || {
            parse_import(import_format(format), &bytes, model)
                .map_err(|e| status::engine("chunks.data", e))?;
            Ok(bytes)
        })
        .await?;
        let ack = r
            .log
            .publish_import(import_format(format), bytes)
            .await
            .map_err(|e| unavailable("import not logged", &e))?;
        self.logged_change(ack).await
    }

    /// Logs a box cleared (checked against the map first), and answers once it is applied
    /// here.
    pub(super) async fn clear_logged(
        &self,
        record: ClearRecord,
        voxels: u64,
    ) -> Result<pb::ClearBoxResponse, Status> {
        let ack = self
            .replication()?
            .log
            .publish_clear(&record)
            .await
            .map_err(|e| unavailable("clear not logged", &e))?;
        let map_version = ack
            .wait()
            .await
            .map_err(|e| unavailable("clear not acknowledged by JetStream", &e))?
            .sequence;
        self.reach_applied(map_version).await?;
        Ok(pb::ClearBoxResponse {
            map_version,
            voxels,
        })
    }

    /// Logs a reset to `resolution_m`, and answers once it is applied here.
    pub(super) async fn reset_logged(&self, resolution_m: f64) -> Result<pb::MapInfo, Status> {
        OccupancyMap::with_model(resolution_m, self.limits.model)
            .map_err(|e| status::engine("resolution_m", e))?;
        let ack = self
            .replication()?
            .log
            .publish_reset(resolution_m)
            .await
            .map_err(|e| unavailable("reset not logged", &e))?;
        self.logged_change(ack).await
    }

    async fn logged_change(&self, ack: PendingAck) -> Result<pb::MapInfo, Status> {
        let version = ack
            .wait()
            .await
            .map_err(|e| unavailable("change not acknowledged by JetStream", &e))?
            .sequence;
        self.reach_applied(version).await?;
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
            Entry::Import { format, bytes } => parse_import(format, &bytes, self.limits.model)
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

fn parse_import(
    format: ImportFormat,
    bytes: &[u8],
    model: crate::map::SensorModel,
) -> Result<OccupancyMap, crate::map::FileError> {
    match format {
        ImportFormat::Bt => OccupancyMap::read_bt_with_model(bytes, model),
        ImportFormat::Ot => OccupancyMap::read_ot_with_model(bytes, model),
        ImportFormat::Native => OccupancyMap::read_native(bytes).map(|(map, _)| map),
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
        match r.log.put_snapshot(version, &bytes, KEEP_SNAPSHOTS).await {
            Ok(first_kept) => {
                last = Some(version);
                server.metrics.snapshot_write.observe(start.elapsed());
                tracing::info!(
                    version,
                    bytes = bytes.len(),
                    first_kept,
                    "snapshot stored; log purged below it"
                );
                match r.log.sweep_blobs(first_kept).await {
                    Ok(0) => {}
                    Ok(n) => tracing::info!(deleted = n, "blobs no kept message names deleted"),
                    Err(e) => tracing::warn!(error = %e, "blobs not swept"),
                }
            }
            Err(e) => tracing::warn!(error = %e, "snapshot not stored"),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::map::ScanWalker;
    use crate::store::record::tests::sample;

    fn walked(record: &FrameRecord) -> Walked {
        let map = OccupancyMap::new(0.1).expect("a valid resolution");
        let mut walker = ScanWalker::best();
        let update = walker
            .compute(map.grid(), &record.scan, &mut || {})
            .expect("a valid scan");
        (walker, update)
    }

    /// A walk is handed over once, only for an equal frame; one in progress is waited for.
    #[test]
    fn a_publishers_walk_is_taken_once_and_only_for_the_same_frame() {
        let walks = Walks::default();
        let (a, b) = (Arc::new(sample(0)), Arc::new(sample(1)));
        walks.start(Arc::clone(&a));
        walks.finish(&a, Some(walked(&a)));
        assert!(walks.take(&b).is_none(), "no walk of another frame");
        assert!(walks.take(&a).is_some());
        assert!(walks.take(&a).is_none(), "taken once");

        // The same sensor and sequence with other points: not this walk.
        let mut other = sample(0);
        other.scan.points.push([9.0, 9.0, 9.0]);
        walks.start(Arc::clone(&a));
        walks.finish(&a, Some(walked(&a)));
        assert!(walks.take(&other).is_none());

        // A walk still running is waited for.
        walks.start(Arc::clone(&b));
        std::thread::scope(|scope| {
            let taker = scope.spawn(|| walks.take(&b).is_some());
            std::thread::sleep(Duration::from_millis(50));
            walks.finish(&b, Some(walked(&b)));
            assert!(
                taker.join().expect("the taker ran"),
                "the finished walk is taken"
            );
        });
    }
}
