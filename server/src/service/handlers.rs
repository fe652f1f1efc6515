//! The `MapService` handlers: validate and convert ([`super::convert`]), run the engine
//! under the map's lock on the blocking pool, convert back.

use std::pin::Pin;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;

use std::time::{Duration, Instant};
use tokio::sync::{RwLock, RwLockReadGuard, RwLockWriteGuard, Semaphore};

use canopy_proto::v1 as pb;
use pb::map_service_server::MapService;
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tokio_stream::Stream;
use tonic::{Request, Response, Status, Streaming};
use tracing::Instrument;

use super::convert::{self, Format};
use super::metrics::Metrics;
use super::status;
use crate::map::{MapError, MapStats, OccupancyMap, RayWalk, SensorModel};
use crate::store::{Store, StoreError, Ticket};

/// Acknowledgements queued per ingest stream before the server stops reading its frames.
const ACK_QUEUE: usize = 16;
/// Leaf batches queued per `StreamLeaves` call.
const LEAF_QUEUE: usize = 4;

/// The map and its counters, under one lock so that every answer sees them together.
#[derive(Debug)]
pub(super) struct Shared {
    pub(super) map: OccupancyMap,
    /// Frames applied to this map since it was created, loaded, imported or reset.
    frames_ingested: u64,
    /// Incremented by every change (an applied frame, an import, a reset); never goes back.
    pub(super) version: u64,
    /// The map's statistics at a version: `stats()` walks the whole tree, so repeated
    /// `GetMapInfo` calls on an unchanged map reuse them.
    stats_cache: std::sync::Mutex<Option<(u64, MapStats)>>,
}

/// What the handlers need from the configuration.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Limits {
    pub model: SensorModel,
    pub default_max_range_m: Option<f64>,
    pub max_points_per_frame: usize,
    pub max_import_bytes: usize,
    /// Most boxes, points or rays in one QueryBoxes, QueryPoints or CastRays call.
    pub max_batch: usize,
    /// Longest plan deadline; also the deadline of plans that give none.
    pub max_plan_deadline: Duration,
    /// QueryBoxes, QueryPoints and CastRays calls answered at once (at least 1).
    pub max_concurrent_queries: usize,
    /// Whether a frame's walk gives its core away at its pause points while a batched
    /// query is in flight.
    pub ingest_yield: bool,
    /// How frames' rays are walked.
    pub ray_walk: RayWalk,
}

/// Refuses a batch over `max` items with `ResourceExhausted` naming the field and limit.
fn check_batch(field: &str, n: usize, max: usize) -> Result<(), Status> {
    if n > max {
        return Err(Status::resource_exhausted(format!(
            "{field}: {n} items exceed the limit of {max} per call (--max-batch)"
        )));
    }
    Ok(())
}

/// The service: one shared map (also read by [`super::planner::PlannerServer`]).
#[derive(Debug, Clone)]
pub(crate) struct MapServer {
    shared: Arc<RwLock<Shared>>,
    pub(super) limits: Limits,
    /// The data directory; `None`: nothing is kept.
    store: Option<Arc<Store>>,
    /// Wakes the thread that takes periodic snapshots (with a store).
    snapshots: Option<std::sync::mpsc::SyncSender<()>>,
    pub(super) metrics: Arc<Metrics>,
    /// One permit per open ingest stream; none left: the next stream is refused.
    ingest_streams: Arc<Semaphore>,
    max_ingest_streams: usize,
    /// Taken before the write lock, so that at most one writer waits in the lock's queue:
    /// a reader then waits for one apply step, not for every writer queued before it.
    writer_gate: Arc<std::sync::Mutex<()>>,
    /// One permit per batched query being answered (by default half the cores): more
    /// CPU-bound reads at once only slow each other and the frames being walked, so the
    /// rest wait here, in order.
    query_slots: Arc<Semaphore>,
    /// Batched queries waiting for a slot or being answered (see [`yield_to_queries`]).
    queries_in_flight: Arc<AtomicUsize>,
}

/// A batched query's turn: its slot, and its count in `queries_in_flight` from before it
/// waited for the slot until it is answered.
struct QueryTurn<'a> {
    _permit: tokio::sync::SemaphorePermit<'a>,
    _in_flight: InFlight<'a>,
}

/// One count in an in-flight counter, taken back when dropped (a cancelled call too).
struct InFlight<'a>(&'a AtomicUsize);

impl<'a> InFlight<'a> {
    fn new(counter: &'a AtomicUsize) -> Self {
        counter.fetch_add(1, Ordering::Relaxed);
        InFlight(counter)
    }
}

impl Drop for InFlight<'_> {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::Relaxed);
    }
}

/// The pause hook of a frame's walk (every [`crate::map::PAUSE_RAYS`] rays, about a
/// millisecond of CPU): gives the core away while a batched query is in flight, and says
/// whether it did. Walking a frame takes tens of milliseconds; without this, a query woken
/// behind it waits for the scheduler's time slice to end, which is most of a query's tail
/// latency on a small machine. With no query in flight a frame does not yield, so frames
/// do not churn among themselves.
fn yield_to_queries(in_flight: &AtomicUsize) -> bool {
    if in_flight.load(Ordering::Relaxed) == 0 {
        return false;
    }
    std::thread::yield_now();
    true
}

/// A store failure as a status: the frame or change was not made durable, so it is not
/// acknowledged; the client may retry later.
fn unavailable(e: &StoreError) -> Status {
    Status::unavailable(format!("durability: {e}"))
}

/// Runs CPU work on the blocking pool, never on the reactor.
pub(super) async fn blocking<T: Send + 'static>(
    f: impl FnOnce() -> Result<T, Status> + Send + 'static,
) -> Result<T, Status> {
    tokio::task::spawn_blocking(f)
        .await
        .map_err(|e| Status::internal(format!("map worker failed: {e}")))?
}

impl MapServer {
    /// `frames` and `version`: where the recovered map's numbering continues.
    pub(crate) fn new(
        map: OccupancyMap,
        frames: u64,
        version: u64,
        limits: Limits,
        store: Option<Arc<Store>>,
        metrics: Arc<Metrics>,
        max_ingest_streams: usize,
    ) -> Self {
        metrics.set_stats(&map.stats());
        let query_slots = Arc::new(Semaphore::new(
            limits
                .max_concurrent_queries
                .clamp(1, Semaphore::MAX_PERMITS),
        ));
        metrics
            .map_version
            .store(version, std::sync::atomic::Ordering::Relaxed);
        let shared = Arc::new(RwLock::new(Shared {
            map,
            frames_ingested: frames,
            version,
            stats_cache: std::sync::Mutex::new(None),
        }));
        let snapshots = store
            .as_ref()
            .and_then(|store| snapshot_thread(&shared, store, &metrics));
        Self {
            shared,
            limits,
            store,
            snapshots,
            metrics,
            ingest_streams: Arc::new(Semaphore::new(
                max_ingest_streams.min(Semaphore::MAX_PERMITS),
            )),
            max_ingest_streams,
            writer_gate: Arc::default(),
            query_slots,
            queries_in_flight: Arc::default(),
        }
    }

    /// Makes everything applied durable before the process exits: syncs the log (`wal`),
    /// or writes a last snapshot (`snapshot`). Blocking.
    pub(crate) fn close_store(&self) -> Result<(), StoreError> {
        let Some(store) = &self.store else {
            return Ok(());
        };
        if store.logs_frames() && store.broken().is_none() {
            return store.flush();
        }
        let shared = self.shared.blocking_read();
        store.rotate(shared.version)?;
        let start = Instant::now();
        let written = store
            .write_snapshot(&shared.map, shared.version, shared.frames_ingested)
            .map(|_| ());
        self.metrics.snapshot_write.observe(start.elapsed());
        written
    }

    /// After a failed write or sync of the log: snapshots the map as it is (frames applied
    /// but not logged included) and starts a new segment. Called under the write lock.
    fn heal(store: &Store, shared: &Shared) -> Result<(), Status> {
        tracing::info!("write-ahead log failed earlier: taking a snapshot to recover");
        let tmp = store
            .prepare_snapshot(&shared.map)
            .map_err(|e| unavailable(&e))?;
        store
            .install_snapshot(tmp, shared.version, shared.frames_ingested)
            .map_err(|e| unavailable(&e))?;
        match store.broken() {
            Some(why) => Err(unavailable(&StoreError::Broken(why))),
            None => Ok(()),
        }
    }

    /// Takes a periodic snapshot if one is due, on the snapshot thread (or, if it could not
    /// be started, on the blocking pool): see [`take_snapshot`].
    fn snapshot_if_due(&self, version: u64) {
        let Some(store) = &self.store else {
            return;
        };
        if !store.snapshot_due(version) {
            return;
        }
        if let Some(wake) = &self.snapshots {
            // Capacity 1, and one snapshot at a time (`snapshot_due`): a full channel
            // only means that the thread has not woken yet.
            if let Err(std::sync::mpsc::TrySendError::Disconnected(())) = wake.try_send(()) {
                store.snapshot_done();
            }
            return;
        }
        let (shared, store, metrics) = (
            Arc::clone(&self.shared),
            Arc::clone(store),
            Arc::clone(&self.metrics),
        );
        tokio::task::spawn_blocking(move || take_snapshot(&shared, &store, &metrics));
    }

    /// Waits until the frame of `ticket` is on disk. Blocking.
    fn sync(&self, ticket: Option<Ticket>) -> Result<(), Status> {
        match (&self.store, ticket) {
            (Some(store), Some(t)) => {
                let start = Instant::now();
                let synced = store.sync(t).map_err(|e| unavailable(&e));
                self.metrics.wal_sync.observe(start.elapsed());
                synced
            }
            _ => Ok(()),
        }
    }

    // The lock is tokio's, which is fair (first come, first served): a reader that comes
    // after a waiting writer waits for that apply step, not for every writer behind it, as
    // it would with a writer-preferring lock under a steady ingest load. Writers queue on
    // `writer_gate` before the lock, so at most one is ever ahead of a reader. Both are
    // called only on the blocking pool.
    pub(super) fn read(&self) -> Result<RwLockReadGuard<'_, Shared>, Status> {
        let start = Instant::now();
        let guard = self.shared.blocking_read();
        self.metrics.read_lock_wait.observe(start.elapsed());
        Ok(guard)
    }

    /// A turn to answer a batched query (see `query_slots`); the query counts as in flight
    /// while it waits too.
    async fn query_slot(&self) -> Result<QueryTurn<'_>, Status> {
        let in_flight = InFlight::new(&self.queries_in_flight);
        let permit = self
            .query_slots
            .acquire()
            .await
            .map_err(|_| Status::unavailable("the server is shutting down"))?;
        Ok(QueryTurn {
            _permit: permit,
            _in_flight: in_flight,
        })
    }

    /// The write lock; the hold time is recorded when the guard is dropped.
    fn write(&self) -> Result<WriteGuard<'_>, Status> {
        let start = Instant::now();
        let gate = self
            .writer_gate
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        let guard = self.shared.blocking_write();
        let acquired = Instant::now();
        self.metrics
            .write_lock_wait
            .observe(acquired.duration_since(start));
        Ok(WriteGuard {
            guard,
            _gate: gate,
            acquired,
            metrics: &self.metrics,
        })
    }

    /// Validates one frame, applies it and appends its record to the log (under the same
    /// write-lock hold, so the log order is the apply order). The acknowledgement may be
    /// sent only after [`MapServer::sync`] of the returned ticket. Blocking.
    fn apply_frame(&self, frame: pb::Frame) -> Result<(pb::FrameAck, Option<Ticket>), Status> {
        let scan = convert::scan(frame, self.limits.max_points_per_frame)?;
        let record = convert::frame_record(scan, self.limits.default_max_range_m);
        // Rays are walked and the update built without any lock (it does not depend on
        // the map's contents); only applying it holds the write lock, so readers see a
        // frame all or nothing and wait at most one apply step. The record is encoded
        // here too; under the lock it only gets the map version and its checksum.
        let compute = |grid: &crate::map::Grid, pause: &mut dyn FnMut()| {
            record
                .compute_with(grid, self.limits.ray_walk, pause)
                .map_err(|e| status::engine("frame", e))
        };
        let logged = self.store.as_ref().filter(|s| s.logs_frames());
        let encoded = logged.map(|_| record.encode());
        let grid = *self.read()?.map.grid();
        let walk = Instant::now();
        let mut pause = || {
            if self.limits.ingest_yield {
                yield_to_queries(&self.queries_in_flight);
            }
        };
        let mut update = compute(&grid, &mut pause)?;
        // Bricks the frame leaves as they are (space seen before) are found now, under
        // short read-lock holds, so the write lock is held only for the others; the apply
        // step still applies any of them changed since (see `ScanUpdate`).
        update.set_aside_unchanged(|check| check(&self.shared.blocking_read().map));
        self.metrics.insert.observe(walk.elapsed());
        let mut shared = self.write()?;
        if let Some(store) = logged {
            if store.broken().is_some() {
                Self::heal(store, &shared)?;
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
        let apply_time_s = apply_time.as_secs_f64();
        shared.version += 1;
        shared.frames_ingested += 1;
        let version = shared.version;
        let ticket = match (logged, encoded) {
            (Some(store), Some(bytes)) => {
                let start = Instant::now();
                let appended = store.append(bytes, version).map_err(|e| unavailable(&e));
                self.metrics.wal_append.observe(start.elapsed());
                appended?
            }
            _ => None,
        };
        drop(shared);
        {
            use std::sync::atomic::Ordering::Relaxed;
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
        }
        self.snapshot_if_due(version);
        let ack = pb::FrameAck {
            sensor_id: record.sensor_id,
            sequence: record.sequence,
            points_used: stats.points_used as u64,
            points_skipped: (stats.points_nonfinite + stats.points_out_of_bounds) as u64,
            apply_time_s,
            map_version: version,
        };
        Ok((ack, ticket))
    }

    fn info(&self) -> Result<pb::MapInfo, Status> {
        let shared = self.read()?;
        let mut cache = shared
            .stats_cache
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        let stats = match *cache {
            Some((version, stats)) if version == shared.version => stats,
            _ => {
                let stats = shared.map.stats();
                *cache = Some((shared.version, stats));
                self.metrics.set_stats(&stats);
                stats
            }
        };
        Ok(convert::map_info(
            &stats,
            shared.frames_ingested,
            shared.version,
        ))
    }

    /// Replaces the map (import, reset); statistics are computed, and the snapshot that
    /// makes the replacement durable is written, before taking the lock. On a store error
    /// the current map is kept.
    fn replace(&self, map: OccupancyMap) -> Result<pb::MapInfo, Status> {
        let stats = map.stats();
        let tmp = match &self.store {
            Some(store) => {
                let start = Instant::now();
                let tmp = store.prepare_snapshot(&map).map_err(|e| unavailable(&e));
                self.metrics.snapshot_write.observe(start.elapsed());
                Some(tmp?)
            }
            None => None,
        };
        let mut shared = self.write()?;
        if let (Some(store), Some(tmp)) = (&self.store, tmp) {
            store
                .install_snapshot(tmp, shared.version + 1, 0)
                .map_err(|e| unavailable(&e))?;
        }
        shared.map = map;
        shared.frames_ingested = 0;
        shared.version += 1;
        let version = shared.version;
        *shared
            .stats_cache
            .get_mut()
            .unwrap_or_else(std::sync::PoisonError::into_inner) = Some((version, stats));
        self.metrics.set_stats(&stats);
        self.metrics
            .map_version
            .fetch_max(version, std::sync::atomic::Ordering::Relaxed);
        Ok(convert::map_info(&stats, 0, version))
    }
}

/// A periodic snapshot: the map is cloned and the log rotated under the read lock, and the
/// `.ot` written from the clone after releasing it. Blocking.
fn take_snapshot(shared: &RwLock<Shared>, store: &Store, metrics: &Metrics) {
    let taken = {
        let shared = shared.blocking_read();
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
    shared: &Arc<RwLock<Shared>>,
    store: &Arc<Store>,
    metrics: &Arc<Metrics>,
) -> Option<std::sync::mpsc::SyncSender<()>> {
    let (wake, woken) = std::sync::mpsc::sync_channel::<()>(1);
    let (shared, store, metrics) = (Arc::clone(shared), Arc::clone(store), Arc::clone(metrics));
    let started = std::thread::Builder::new()
        .name("canopy-snapshot".into())
        .spawn(move || {
            while woken.recv().is_ok() {
                take_snapshot(&shared, &store, &metrics);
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

/// The map's write guard; records the hold time in the metrics when dropped.
struct WriteGuard<'a> {
    // Declared before the gate: dropped first, so the lock is free when the next writer
    // passes the gate.
    guard: RwLockWriteGuard<'a, Shared>,
    _gate: std::sync::MutexGuard<'a, ()>,
    acquired: Instant,
    metrics: &'a Metrics,
}

impl std::ops::Deref for WriteGuard<'_> {
    type Target = Shared;
    fn deref(&self) -> &Shared {
        &self.guard
    }
}

impl std::ops::DerefMut for WriteGuard<'_> {
    fn deref_mut(&mut self) -> &mut Shared {
        &mut self.guard
    }
}

impl Drop for WriteGuard<'_> {
    fn drop(&mut self) {
        self.metrics
            .write_lock_hold
            .observe(self.acquired.elapsed());
    }
}

type BoxStream<T> = Pin<Box<dyn Stream<Item = Result<T, Status>> + Send>>;

#[tonic::async_trait]
impl MapService for MapServer {
    type IngestScansStream = ReceiverStream<Result<pb::FrameAck, Status>>;

    /// Applies a stream's frames in order, one acknowledgement each, sent once the frame's
    /// log record is synced (with durability `wal`). A bad frame, or a log that cannot be
    /// written, ends the stream with its status; the frames before it stay applied.
    ///
    /// Two stages: this one applies frames and appends their records; the next syncs and
    /// acknowledges them in order, so frame n+1 is applied while frame n is synced, and
    /// one sync covers every record appended before it.
    #[tracing::instrument(skip_all, fields(peer = ?request.remote_addr()))]
    async fn ingest_scans(
        &self,
        request: Request<Streaming<pb::Frame>>,
    ) -> Result<Response<Self::IngestScansStream>, Status> {
        // Held by the acknowledging stage, which ends last.
        let permit = Arc::clone(&self.ingest_streams)
            .try_acquire_owned()
            .map_err(|_| {
                Status::resource_exhausted(format!(
                    "ingest streams: {} are open, the limit (--max-ingest-streams)",
                    self.max_ingest_streams
                ))
            })?;
        let mut frames = request.into_inner();
        let (tx, rx) = mpsc::channel(ACK_QUEUE);
        let (applied_tx, mut applied_rx) =
            mpsc::channel::<Result<(pb::FrameAck, Option<Ticket>), Status>>(ACK_QUEUE);
        let server = self.clone();
        let syncer = server.clone();
        let sync_task = async move {
            let _permit = permit;
            while let Some(item) = applied_rx.recv().await {
                let result = match item {
                    Ok((ack, None)) => Ok(ack),
                    Ok((ack, ticket)) => {
                        let s = syncer.clone();
                        let seq = ack.sequence;
                        blocking(move || s.sync(ticket))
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
                let result = blocking(move || s.apply_frame(frame)).await;
                let failed = match &result {
                    Ok((ack, _)) => {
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
        Ok(Response::new(ReceiverStream::new(rx)))
    }

    #[tracing::instrument(skip_all, fields(boxes = request.get_ref().boxes.len()))]
    async fn query_boxes(
        &self,
        request: Request<pb::QueryBoxesRequest>,
    ) -> Result<Response<pb::QueryBoxesResponse>, Status> {
        let start = Instant::now();
        let pb::QueryBoxesRequest { boxes } = request.into_inner();
        check_batch("boxes", boxes.len(), self.limits.max_batch)?;
        let _slot = self.query_slot().await?;
        let server = self.clone();
        let answer = blocking(move || {
            let boxes = boxes
                .into_iter()
                .enumerate()
                .map(|(i, b)| convert::box_m(Some(b), convert::Item("boxes", i)))
                .collect::<Result<Vec<_>, _>>()?;
            let shared = server.read()?;
            let states = boxes
                .iter()
                .enumerate()
                .map(|(i, &(lo, hi))| {
                    let s = shared
                        .map
                        .query_box(lo, hi)
                        .map_err(|e| status::engine(&format!("boxes[{i}]"), e))?;
                    Ok(convert::occupancy(s).into())
                })
                .collect::<Result<_, Status>>()?;
            Ok(Response::new(pb::QueryBoxesResponse {
                states,
                map_version: shared.version,
            }))
        })
        .await;
        self.metrics.query_boxes.observe(start.elapsed());
        answer
    }

    #[tracing::instrument(skip_all, fields(points = request.get_ref().points_world_m.len()))]
    async fn query_points(
        &self,
        request: Request<pb::QueryPointsRequest>,
    ) -> Result<Response<pb::QueryPointsResponse>, Status> {
        let start = Instant::now();
        let pb::QueryPointsRequest { points_world_m } = request.into_inner();
        check_batch(
            "points_world_m",
            points_world_m.len(),
            self.limits.max_batch,
        )?;
        let _slot = self.query_slot().await?;
        let server = self.clone();
        let answer = blocking(move || {
            let points = points_world_m
                .into_iter()
                .enumerate()
                .map(|(i, p)| convert::vec3(Some(p), convert::Item("points_world_m", i)))
                .collect::<Result<Vec<_>, _>>()?;
            let shared = server.read()?;
            let model = *shared.map.model();
            let points = points
                .iter()
                .enumerate()
                .map(|(i, &p)| {
                    let l = shared
                        .map
                        .logodds_at(p)
                        .map_err(|e| status::engine(&format!("points_world_m[{i}]"), e))?;
                    Ok(convert::point_state(l, &model))
                })
                .collect::<Result<_, Status>>()?;
            Ok(Response::new(pb::QueryPointsResponse {
                points,
                map_version: shared.version,
            }))
        })
        .await;
        self.metrics.query_points.observe(start.elapsed());
        answer
    }

    #[tracing::instrument(skip_all, fields(rays = request.get_ref().rays.len()))]
    async fn cast_rays(
        &self,
        request: Request<pb::CastRaysRequest>,
    ) -> Result<Response<pb::CastRaysResponse>, Status> {
        let start = Instant::now();
        let pb::CastRaysRequest { rays } = request.into_inner();
        check_batch("rays", rays.len(), self.limits.max_batch)?;
        let _slot = self.query_slot().await?;
        let server = self.clone();
        let answer = blocking(move || {
            let rays = rays
                .into_iter()
                .enumerate()
                .map(|(i, r)| convert::ray(r, convert::Item("rays", i)))
                .collect::<Result<Vec<_>, _>>()?;
            let shared = server.read()?;
            let results = rays
                .iter()
                .enumerate()
                .map(|(i, r)| {
                    let hit = shared
                        .map
                        .cast_ray(r.origin_m, r.direction, r.max_range_m, r.ignore_unknown)
                        .map_err(|e| status::engine(&format!("rays[{i}]"), e))?;
                    Ok(convert::ray_result(hit))
                })
                .collect::<Result<_, Status>>()?;
            Ok(Response::new(pb::CastRaysResponse {
                results,
                map_version: shared.version,
            }))
        })
        .await;
        self.metrics.cast_rays.observe(start.elapsed());
        answer
    }

    #[tracing::instrument(skip_all)]
    async fn get_map_info(
        &self,
        request: Request<pb::GetMapInfoRequest>,
    ) -> Result<Response<pb::MapInfo>, Status> {
        let pb::GetMapInfoRequest {} = request.into_inner();
        let server = self.clone();
        blocking(move || server.info().map(Response::new)).await
    }

    type StreamLeavesStream = ReceiverStream<Result<pb::LeafBatch, Status>>;

    /// Collects the matching leaves under the read lock, then streams them after releasing
    /// it, so a slow client never holds writers up.
    #[tracing::instrument(skip_all, fields(max_depth = request.get_ref().max_depth))]
    async fn stream_leaves(
        &self,
        request: Request<pb::StreamLeavesRequest>,
    ) -> Result<Response<Self::StreamLeavesStream>, Status> {
        let q = convert::leaves_query(request.into_inner())?;
        let server = self.clone();
        let (leaves, grid, model) = blocking(move || {
            let shared = server.read()?;
            let map = &shared.map;
            if let Some(depth) = q.max_depth {
                if depth > map.depth() {
                    return Err(Status::invalid_argument(format!(
                        "max_depth: {depth} exceeds the tree depth {}",
                        map.depth()
                    )));
                }
            }
            let model = *map.model();
            let mut leaves = Vec::new();
            map.visit_leaves(q.min_m, q.max_m, q.max_depth, |l| {
                let occupied = model.is_occupied(l.logodds);
                if (occupied && q.include_occupied) || (!occupied && q.include_free) {
                    leaves.push(*l);
                }
            })
            .map_err(|e| status::engine("box", e))?;
            Ok((leaves, *map.grid(), model))
        })
        .await?;
        tracing::debug!(leaves = leaves.len(), "streaming leaves");
        let (tx, rx) = mpsc::channel(LEAF_QUEUE);
        tokio::task::spawn_blocking(move || {
            for chunk in leaves.chunks(q.batch) {
                let batch = pb::LeafBatch {
                    leaves: chunk
                        .iter()
                        .map(|l| convert::leaf(l, &grid, &model))
                        .collect(),
                };
                if tx.blocking_send(Ok(batch)).is_err() {
                    break;
                }
            }
        });
        Ok(Response::new(ReceiverStream::new(rx)))
    }

    type ExportMapStream = BoxStream<pb::FileChunk>;

    #[tracing::instrument(skip_all, fields(format = request.get_ref().format))]
    async fn export_map(
        &self,
        request: Request<pb::ExportMapRequest>,
    ) -> Result<Response<Self::ExportMapStream>, Status> {
        let pb::ExportMapRequest { format } = request.into_inner();
        let format = convert::format(format, "format")?;
        let server = self.clone();
        let bytes = blocking(move || {
            let shared = server.read()?;
            let mut bytes = Vec::new();
            match format {
                Format::Bt => shared.map.write_bt(&mut bytes),
                Format::Ot => shared.map.write_ot(&mut bytes),
            }
            .map_err(|e| status::engine("map", e))?;
            Ok(bytes)
        })
        .await?;
        tracing::debug!(bytes = bytes.len(), "exporting");
        let chunks = convert::file_chunks(bytes, format).map(Ok);
        Ok(Response::new(Box::pin(tokio_stream::iter(chunks))))
    }

    /// Reads the whole file (up to the import cap), parses it outside the lock, and swaps
    /// it in; on any error the current map is kept.
    #[tracing::instrument(skip_all, fields(peer = ?request.remote_addr()))]
    async fn import_map(
        &self,
        request: Request<Streaming<pb::FileChunk>>,
    ) -> Result<Response<pb::MapInfo>, Status> {
        let mut chunks = request.into_inner();
        let mut format = None;
        let mut bytes = Vec::new();
        let mut index = 0usize;
        while let Some(pb::FileChunk { format: f, data }) = chunks.message().await? {
            match format {
                None => format = Some(convert::format(f, "chunks[0].format")?),
                Some(first) => {
                    if f != pb::MapFormat::Unspecified as i32
                        && f != pb::MapFormat::from(first) as i32
                    {
                        return Err(Status::invalid_argument(format!(
                            "chunks[{index}].format: {f} differs from the first chunk's"
                        )));
                    }
                }
            }
            if bytes.len() + data.len() > self.limits.max_import_bytes {
                return Err(Status::resource_exhausted(format!(
                    "chunks[{index}].data: the file exceeds the import limit of {} bytes",
                    self.limits.max_import_bytes
                )));
            }
            bytes.extend_from_slice(&data);
            index += 1;
        }
        let Some(format) = format else {
            return Err(Status::invalid_argument("chunks: no chunks sent"));
        };
        tracing::debug!(bytes = bytes.len(), chunks = index, "importing");
        let server = self.clone();
        let model = self.limits.model;
        blocking(move || {
            let map = match format {
                Format::Bt => OccupancyMap::read_bt_with_model(bytes.as_slice(), model),
                Format::Ot => OccupancyMap::read_ot_with_model(bytes.as_slice(), model),
            }
            .map_err(|e| status::engine("chunks.data", e))?;
            server.replace(map).map(Response::new)
        })
        .await
    }

    #[tracing::instrument(skip_all, fields(resolution_m = request.get_ref().resolution_m))]
    async fn reset_map(
        &self,
        request: Request<pb::ResetMapRequest>,
    ) -> Result<Response<pb::MapInfo>, Status> {
        let resolution = convert::reset_resolution(request.into_inner())?;
        let server = self.clone();
        let model = self.limits.model;
        blocking(move || {
            let resolution_m = match resolution {
                Some(r) => r,
                None => server.read()?.map.resolution_m(),
            };
            let map = OccupancyMap::with_model(resolution_m, model)
                .map_err(|e| status::engine("resolution_m", e))?;
            server.replace(map).map(Response::new)
        })
        .await
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Mutex;

    fn server() -> MapServer {
        let limits = Limits {
            model: SensorModel::default(),
            default_max_range_m: None,
            max_points_per_frame: 1000,
            max_import_bytes: 1 << 20,
            max_batch: 100,
            max_plan_deadline: Duration::from_secs(1),
            max_concurrent_queries: 2,
            ingest_yield: true,
            ray_walk: RayWalk::best(),
        };
        let map = OccupancyMap::new(0.1).expect("a valid resolution");
        MapServer::new(map, 0, 0, limits, None, Arc::default(), 4)
    }

    /// Three writers want the map while one holds it, then a reader comes: the reader must
    /// get in before the last of them (a fair lock alone would queue it behind all three).
    /// The sleeps only let each thread reach its wait; the check is on the order.
    #[test]
    fn a_reader_waits_for_at_most_one_queued_writer() {
        let server = server();
        let order = Arc::new(Mutex::new(Vec::new()));
        let held = server.write().expect("the write lock");
        let settle = || std::thread::sleep(Duration::from_millis(100));
        std::thread::scope(|scope| {
            for name in ["writer 1", "writer 2", "writer 3"] {
                let (server, order) = (&server, Arc::clone(&order));
                scope.spawn(move || {
                    let _w = server.write().expect("the write lock");
                    order.lock().expect("not poisoned").push(name);
                });
            }
            settle();
            let (reader, order2) = (&server, Arc::clone(&order));
            scope.spawn(move || {
                let _r = reader.read().expect("the read lock");
                order2.lock().expect("not poisoned").push("reader");
            });
            settle();
            drop(held);
        });
        let order = order.lock().expect("not poisoned").clone();
        let reader = order.iter().position(|&n| n == "reader");
        assert!(
            reader.is_some_and(|i| i < 3),
            "the reader waited behind every queued writer: {order:?}"
        );
    }

    /// With both query slots taken, a QueryBoxes call waits; it is answered as soon as one
    /// is given back.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn batched_queries_wait_for_a_free_slot() {
        let server = server();
        let call = |server: MapServer| async move {
            let boxes = vec![pb::Box {
                min_m: Some(pb::Vec3 {
                    x: 0.0,
                    y: 0.0,
                    z: 0.0,
                }),
                max_m: Some(pb::Vec3 {
                    x: 1.0,
                    y: 1.0,
                    z: 1.0,
                }),
            }];
            server
                .query_boxes(Request::new(pb::QueryBoxesRequest { boxes }))
                .await
        };
        let in_flight = || server.queries_in_flight.load(Ordering::Relaxed);
        let first = server.query_slot().await.expect("a slot");
        let second = server.query_slot().await.expect("a slot");
        assert_eq!(in_flight(), 2);
        let waiting = tokio::spawn(call(server.clone()));
        tokio::time::sleep(Duration::from_millis(200)).await;
        assert!(!waiting.is_finished(), "answered without a free slot");
        assert_eq!(
            in_flight(),
            3,
            "a query waiting for a slot counts as in flight"
        );
        drop(first);
        let answer = tokio::time::timeout(Duration::from_secs(10), waiting)
            .await
            .expect("answered once a slot is free")
            .expect("the task ran")
            .expect("a valid query");
        assert_eq!(answer.into_inner().states.len(), 1);
        drop(second);
        assert_eq!(in_flight(), 0, "every turn is given back");
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_query_cancelled_while_waiting_is_no_longer_in_flight() {
        let server = server();
        let _first = server.query_slot().await.expect("a slot");
        let _second = server.query_slot().await.expect("a slot");
        let waiting = tokio::time::timeout(Duration::from_millis(100), server.query_slot()).await;
        assert!(waiting.is_err(), "no third slot");
        assert_eq!(server.queries_in_flight.load(Ordering::Relaxed), 2);
    }

    #[test]
    fn a_walk_yields_only_while_a_query_is_in_flight() {
        let in_flight = AtomicUsize::new(0);
        assert!(!yield_to_queries(&in_flight));
        let query = InFlight::new(&in_flight);
        assert!(yield_to_queries(&in_flight));
        drop(query);
        assert!(!yield_to_queries(&in_flight));
    }
}
