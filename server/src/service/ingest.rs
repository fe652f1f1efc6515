//! The ingest pipeline of `IngestScans`: each frame is validated, its rays walked outside
//! the lock, applied under the write lock together with its log append (so that the log
//! order is the apply order), then synced and acknowledged in order.
//!
//! Two stages per stream: the first applies frames and appends their records; the second
//! syncs and acknowledges them in order, so frame n+1 is applied while frame n is synced,
//! and one sync covers every record appended before it. A log that failed earlier is
//! healed by a snapshot before the next frame is applied.

use std::sync::atomic::Ordering::Relaxed;
use std::sync::Arc;
use std::time::{Duration, Instant};

use canopy_proto::v1 as pb;
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Status, Streaming};
use tracing::Instrument;

use super::convert;
use super::map_service::MapServer;
use super::replication::Published;
use super::retries::{Claim, FirstApply};
use super::state::{blocking, Shared};
use super::status;
use super::IngestYield;
use crate::map::{InsertStats, MapError, RayWalk, ScanUpdate, ScanWalker};
use crate::store::{FrameRecord, Store, StoreError, Ticket};

/// Acknowledgements queued per ingest stream before the server stops reading its frames.
const ACK_QUEUE: usize = 16;

/// A frame applied, and the ticket of its log record (`None`: not logged).
type Applied = (pb::FrameAck, Option<Ticket>);

/// A frame's rays walked: the walker (with its tables) and the update it made.
pub(super) type Walked = (ScanWalker, ScanUpdate);

/// What the first stage of an ingest stream hands the second, which acknowledges it.
#[derive(Debug)]
enum Staged {
    /// Applied here (and, with a log, appended): acknowledged once synced.
    Applied(Applied),
    /// Published to the replicated log: acknowledged once JetStream has acked it and this
    /// replica has applied it. Boxed: it holds the publish in flight.
    Published(Box<Published>),
}

impl MapServer {
    /// Applies a stream's frames in order, one acknowledgement each, sent once the frame's
    /// log record is synced (with durability `wal`). A bad frame, or a log that cannot be
    /// written, ends the stream with its status; the frames before it stay applied. A
    /// stream over the limit of open streams is refused with `ResourceExhausted`.
    pub(super) fn ingest(
        &self,
        mut frames: Streaming<pb::Frame>,
    ) -> Result<ReceiverStream<Result<pb::FrameAck, Status>>, Status> {
        // Held by the acknowledging stage, which ends last.
        let permit = Arc::clone(&self.ingest_streams)
            .try_acquire_owned()
            .map_err(|_| {
                Status::resource_exhausted(format!(
                    "ingest streams: {} are open, the limit (--max-ingest-streams)",
                    self.max_ingest_streams
                ))
            })?;
        let (tx, rx) = mpsc::channel(ACK_QUEUE);
        let (applied_tx, mut applied_rx) = mpsc::channel::<Result<Staged, Status>>(ACK_QUEUE);
        let server = self.clone();
        let syncer = server.clone();
        let sync_task = async move {
            let _permit = permit;
            while let Some(item) = applied_rx.recv().await {
                let result = match item {
                    Ok(Staged::Applied((ack, None))) => Ok(ack),
                    Ok(Staged::Published(p)) => syncer.acknowledge(*p).await,
                    Ok(Staged::Applied((ack, ticket))) => {
                        let s = syncer.clone();
                        let seq = ack.sequence;
                        blocking(move || s.sync_ticket(ticket))
                            .await
                            .map(|()| ack)
                            .map_err(|e| {
                                tracing::warn!(seq, error = %e.message(), "frame not acknowledged");
                                Status::new(
                                    e.code(),
                                    format!("{} (frame sequence {seq})", e.message()),
                                )
                            })
                    }
                    Err(e) => Err(e),
                };
                let failed = result.is_err();
                // The client has gone, or the stream ends with an error.
                if tx.send(result).await.is_err() || failed {
                    break;
                }
            }
        };
        tokio::spawn(sync_task.instrument(tracing::Span::current()));
        let tx = applied_tx;
        let task = async move {
            loop {
                let frame = match frames.message().await {
                    Ok(Some(frame)) => frame,
                    Ok(None) => break,
                    Err(e) => {
                        // A frame that could not be decoded (e.g. over the message size
                        // limit), or a client that went away: end the stream with it.
                        tracing::info!(error = %e, "ingest stream broke off");
                        let e = if e.code() == tonic::Code::OutOfRange {
                            Status::resource_exhausted(format!("frame: {}", e.message()))
                        } else {
                            e
                        };
                        let _ = tx.send(Err(e)).await;
                        break;
                    }
                };
                let (sensor, seq) = (frame.sensor_id.clone(), frame.sequence);
                let s = server.clone();
                let result = match &server.replication {
                    None => blocking(move || s.apply_frame(frame))
                        .await
                        .map(Staged::Applied),
                    Some(_) => s
                        .publish_frame(frame)
                        .await
                        .map(|p| Staged::Published(Box::new(p))),
                };
                let failed = match &result {
                    Ok(Staged::Applied((ack, _))) => {
                        tracing::debug!(
                            sensor,
                            seq,
                            points = ack.points_used,
                            apply_s = ack.apply_time_s,
                            version = ack.map_version,
                            "frame applied"
                        );
                        false
                    }
                    Ok(Staged::Published(_)) => {
                        tracing::debug!(sensor, seq, "frame published to the log");
                        false
                    }
                    Err(e) => {
                        tracing::info!(sensor, seq, error = %e.message(), "frame rejected");
                        true
                    }
                };
                let result = result.map_err(|e| {
                    Status::new(
                        e.code(),
                        format!("{} (frame sequence {seq}, sensor {sensor:?})", e.message()),
                    )
                });
                // The client has gone: stop reading its frames.
                if tx.send(result).await.is_err() || failed {
                    break;
                }
            }
        };
        tokio::spawn(task.instrument(tracing::Span::current()));
        Ok(ReceiverStream::new(rx))
    }

    /// Validates one frame, applies it and appends its record to the log (under the same
    /// write-lock hold, so the log order is the apply order). The acknowledgement may be
    /// sent only after [`MapServer::sync_ticket`] of the returned ticket. A frame whose
    /// idempotency key was applied within the duplicate window is not applied again: its
    /// acknowledgement is the first apply's, after the same ticket ([`super::retries`]).
    /// Blocking.
    fn apply_frame(&self, frame: pb::Frame) -> Result<Applied, Status> {
        let limits = &self.limits;
        let record = convert::frame_record(
            frame,
            limits.max_points_per_frame,
            limits.default_max_range_m,
        )?;
        let claim = match record.key {
            Some(key) => match self.retries.claim(key) {
                Claim::First(pending) => Some(pending),
                Claim::Retry(first) => {
                    // A first copy whose record failed to append is in the map, not in the
                    // log: a repair snapshot must hold it before the retry is acknowledged.
                    if let Some(store) = self.store.as_ref().filter(|s| s.logs_frames()) {
                        if store.broken().is_some() {
                            heal(store, &self.lock.write())?;
                        }
                    }
                    self.metrics.frames_deduplicated.fetch_add(1, Relaxed);
                    tracing::info!(key = %key, version = first.map_version, "a retried frame: acknowledged as its first apply");
                    let ack = pb::FrameAck {
                        sensor_id: record.sensor_id,
                        sequence: record.sequence,
                        points_used: first.points_used,
                        points_skipped: first.points_skipped,
                        apply_time_s: first.apply_time_s,
                        map_version: first.map_version,
                        duplicate: true,
                    };
                    return Ok((ack, first.ticket));
                }
            },
            None => None,
        };
        // The record is encoded before taking the lock; under it, it only gets the map
        // version and its checksum.
        let logged = self.store.as_ref().filter(|s| s.logs_frames());
        let encoded = logged.map(|_| record.encode());
        let (stats, apply_time, (version, ticket)) =
            self.apply_record(&record, None, |shared, stats, apply_time| {
                shared.version += 1;
                shared.frames_ingested += 1;
                let version = shared.version;
                let appended = match (logged, encoded) {
                    (Some(store), Some(bytes)) => {
                        let start = Instant::now();
                        let appended = store
                            .append(bytes, version)
                            .map_err(|e| status::durability(&e));
                        self.metrics.wal_append.observe(start.elapsed());
                        appended
                    }
                    _ => Ok(None),
                };
                // Under the same hold: a retry that comes once the frame is visible finds
                // it applied. The frame is in the map even when its append failed (the
                // repair snapshot keeps it), so a retry must not apply it again.
                if let Some(pending) = claim {
                    pending.applied(FirstApply {
                        map_version: version,
                        points_used: stats.points_used as u64,
                        points_skipped: (stats.points_nonfinite + stats.points_out_of_bounds)
                            as u64,
                        apply_time_s: apply_time.as_secs_f64(),
                        ticket: appended.as_ref().ok().copied().flatten(),
                    });
                }
                Ok((version, appended?))
            })?;
        let ack = pb::FrameAck {
            sensor_id: record.sensor_id,
            sequence: record.sequence,
            points_used: stats.points_used as u64,
            points_skipped: (stats.points_nonfinite + stats.points_out_of_bounds) as u64,
            apply_time_s: apply_time.as_secs_f64(),
            map_version: version,
            duplicate: false,
        };
        if let Some(snapshots) = &self.snapshots {
            snapshots.if_due(version);
        }
        Ok((ack, ticket))
    }

    /// Applies a validated frame: its rays are walked and the update built without any
    /// lock (it does not depend on the map's contents); only applying it holds the write
    /// lock, so readers see a frame all or nothing and wait at most one apply step.
    /// `commit` runs under that same hold after the apply, with its counts and time (it
    /// numbers the change and logs it). Returns the insertion's counts, the apply time and what `commit` returned.
    /// Blocking.
    pub(super) fn apply_record<T>(
        &self,
        record: &FrameRecord,
        walked: Option<Walked>,
        commit: impl FnOnce(&mut Shared, &InsertStats, Duration) -> Result<T, Status>,
    ) -> Result<(InsertStats, Duration, T), Status> {
        let (mut walker, mut update) = match walked {
            Some(w) => w,
            None => self.walk(record)?,
        };
        let mut compute = |grid: &crate::map::Grid, pause: &mut dyn FnMut()| {
            walker
                .compute(grid, &record.scan, pause)
                .map_err(|e| status::engine("frame", e))
        };
        // Bricks the frame leaves as they are (space seen before) are found now, under
        // short read-lock holds, so the write lock is held only for the others; the apply
        // step still applies any of them changed since (see `ScanUpdate`).
        update.set_aside_unchanged(|check| check(&self.lock.read_unrecorded().map));
        let mut shared = self.lock.write();
        if let Some(store) = self.store.as_ref().filter(|s| s.logs_frames()) {
            if store.broken().is_some() {
                heal(store, &shared)?;
            }
        }
        let start = Instant::now();
        let stats = match shared.map.apply_update(&update) {
            // The map was reset or imported at another resolution meanwhile: walk again
            // (under the write lock, so without yielding).
            Err(MapError::GridMismatch { .. }) => {
                let grid = *shared.map.grid();
                shared.map.apply_update(&compute(&grid, &mut || {})?)
            }
            other => other,
        }
        .map_err(|e| status::engine("frame", e))?;
        let apply_time = start.elapsed();
        self.metrics.apply.observe(apply_time);
        let committed = commit(&mut shared, &stats, apply_time)?;
        let version = shared.version;
        drop(shared);
        let m = &self.metrics;
        m.frames_ingested.fetch_add(1, Relaxed);
        m.points_ingested
            .fetch_add(stats.points_used as u64, Relaxed);
        m.points_skipped.fetch_add(
            (stats.points_nonfinite + stats.points_out_of_bounds) as u64,
            Relaxed,
        );
        m.update_bricks.fetch_add(update.bricks() as u64, Relaxed);
        m.update_bricks_set_aside
            .fetch_add(update.set_aside() as u64, Relaxed);
        m.map_version.fetch_max(version, Relaxed);
        m.frames_walked(update.walk()).fetch_add(1, Relaxed);
        self.walkers.keep(walker, update);
        Ok((stats, apply_time, committed))
    }

    /// Walks a frame's rays into its update, with a walker of the pool (not under any lock:
    /// the update depends on the map's grid only). Blocking.
    pub(super) fn walk(&self, record: &FrameRecord) -> Result<Walked, Status> {
        let mut walker = self.walkers.take()?;
        let grid = *self.lock.read().map.grid();
        // Frames give the cores to batched queries: while one is in flight a frame is
        // walked on one thread (the other frames' walks and the queries share the rest),
        // and every thread walking a share of the frame yields at its pause points.
        let (ingest_yield, queries) = (self.limits.ingest_yield, &self.queries);
        let threads = match ingest_yield {
            IngestYield::ToQueries if queries.busy() => 1,
            _ => self.walkers.threads.load(Relaxed),
        };
        walker.set_threads(threads);
        let pause = || match ingest_yield {
            IngestYield::ToQueries => {
                queries.yield_to_queries();
            }
            IngestYield::Never => {}
        };
        let start = Instant::now();
        let update = walker
            .compute_shared(&grid, &record.scan, &pause)
            .map_err(|e| status::engine("frame", e))?;
        self.metrics.insert.observe(start.elapsed());
        Ok((walker, update))
    }

    /// Waits until the change (frame or clear) of `ticket` is on disk. Blocking.
    pub(super) fn sync_ticket(&self, ticket: Option<Ticket>) -> Result<(), Status> {
        match (&self.store, ticket) {
            (Some(store), Some(t)) => {
                let start = Instant::now();
                let synced = store.sync(t).map_err(|e| status::durability(&e));
                self.metrics.wal_sync.observe(start.elapsed());
                synced
            }
            _ => Ok(()),
        }
    }
}

/// Ray walkers kept from frame to frame with their tables (a VLP-16 rotation's are 3 MB):
/// one per frame being walked, up to [`Walkers::KEPT`] kept. A frame is walked on up to
/// [`Walkers::set_threads`] threads (`serve --walk-threads`; see
/// [`super::ServiceConfig::walk_threads`]), on one while a batched query is in flight.
#[derive(Debug)]
pub(crate) struct Walkers {
    walk: RayWalk,
    threads: std::sync::atomic::AtomicUsize,
    kept: std::sync::Mutex<Vec<ScanWalker>>,
}

impl Walkers {
    const KEPT: usize = 4;

    /// Walkers of `walk`, one thread per frame until [`Self::set_threads`].
    pub(crate) fn new(walk: RayWalk) -> Walkers {
        Walkers {
            walk,
            threads: std::sync::atomic::AtomicUsize::new(1),
            kept: std::sync::Mutex::new(Vec::new()),
        }
    }

    /// Lets each frame's rays be walked on up to `threads` threads (from the next frame).
    pub(crate) fn set_threads(&self, threads: usize) {
        self.threads.store(threads.max(1), Relaxed);
    }

    /// A kept walker, else a new one. Errors: a walk this CPU lacks (`serve` refuses such
    /// a configuration before serving).
    fn take(&self) -> Result<ScanWalker, Status> {
        let kept = self
            .kept
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
            .pop();
        match kept {
            Some(w) => Ok(w),
            None => ScanWalker::new(self.walk).map_err(|e| status::engine("frame", e)),
        }
    }

    /// Keeps `walker`, with the tables of `update`, for a later frame.
    fn keep(&self, mut walker: ScanWalker, update: ScanUpdate) {
        walker.recycle(update);
        let mut kept = self
            .kept
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        if kept.len() < Self::KEPT {
            kept.push(walker);
        }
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
