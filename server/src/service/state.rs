//! The shared map and the discipline of its lock: who may wait for it, and for how long.
//!
//! One map, under one reader-writer lock, with its counters. The lock is tokio's, which is
//! fair (first come, first served): a reader that comes after a waiting writer waits for
//! that apply step, not for every writer behind it, as it would with a writer-preferring
//! lock under a steady ingest load. Writers queue on a gate before the lock, so at most one
//! is ever ahead of a reader. The lock is taken only on the blocking pool ([`blocking`]).
//!
//! Batched queries (QueryBoxes, QueryPoints, CastRays) also take a turn ([`QuerySlots`])
//! before the read lock: more CPU-bound reads at once only slow each other and the frames
//! being walked.
//!
//! The map's statistics (nodes, leaves, bounds, memory) take a walk of the whole tree to
//! count. `GetMapInfo` answers from the last count, in constant time; [`count_statistics`]
//! counts again about a second after the map changes (never more than a tenth of one
//! core's time), and an exact request counts at once.

use std::num::NonZeroUsize;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, MutexGuard, PoisonError};
use std::time::{Duration, Instant};

use canopy_proto::v1 as pb;
use tokio::sync::{watch, RwLock, RwLockReadGuard, RwLockWriteGuard, Semaphore, SemaphorePermit};
use tonic::Status;

use super::change_hub::ChangeHub;
use super::metrics::Metrics;
use crate::map::{ChangeStamp, MapStats, OccupancyMap};

/// The map and its counters, under one lock so that every answer sees them together.
#[derive(Debug)]
pub(super) struct Shared {
    pub(super) map: OccupancyMap,
    /// Frames applied to this map since it was created, loaded, imported or reset.
    pub(super) frames_ingested: u64,
    /// Incremented by every change (an applied frame, a box cleared, an import, a reset);
    /// never goes back.
    pub(super) version: u64,
    /// The map's statistics and the version they were counted at: counting walks the
    /// whole tree, so `GetMapInfo` answers from these ([`count_statistics`] keeps them
    /// about a second behind a changing map).
    stats_cache: Mutex<(u64, MapStats)>,
}

impl Shared {
    /// `frames` and `version`: where the map's numbering continues (e.g. after recovery).
    /// Counts the map's statistics (a walk of the tree, once, before the map is served).
    pub(super) fn new(map: OccupancyMap, frames: u64, version: u64) -> Self {
        let stats = map.stats();
        Self {
            map,
            frames_ingested: frames,
            version,
            stats_cache: Mutex::new((version, stats)),
        }
    }

    /// The map's statistics at the current version: those last counted if they are of
    /// it, else counted now (a walk of the whole tree), kept and published in `metrics`.
    pub(super) fn stats(&self, metrics: &Metrics) -> MapStats {
        let mut cache = self
            .stats_cache
            .lock()
            .unwrap_or_else(PoisonError::into_inner);
        if cache.0 != self.version {
            let stats = self.map.stats();
            *cache = (self.version, stats);
            metrics.set_stats(&stats);
        }
        cache.1
    }

    /// The statistics last counted and the version they were counted at, in constant
    /// time.
    pub(super) fn counted(&self) -> (u64, MapStats) {
        *self
            .stats_cache
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
    }

    /// Serves `map`, whose statistics are `stats`, from now on, at `version` (later than
    /// the current one): no frames yet.
    pub(super) fn replace(&mut self, map: OccupancyMap, stats: MapStats, version: u64) {
        self.map = map;
        self.frames_ingested = 0;
        self.version = version;
        *self
            .stats_cache
            .get_mut()
            .unwrap_or_else(PoisonError::into_inner) = (version, stats);
    }
}

/// The least time between two background counts of the map's statistics.
const STATS_INTERVAL: Duration = Duration::from_secs(1);

/// Keeps the map's statistics counted for `GetMapInfo` while the map changes: after a
/// change, waits [`STATS_INTERVAL`] or ten times the last count's walk, whichever is
/// longer (so counting takes at most a tenth of a core, and lets writers in between),
/// then counts them under the read lock. Runs as long as the runtime.
pub(super) async fn count_statistics(lock: MapLock) {
    let mut version = lock.version.subscribe();
    let mut last = Duration::ZERO;
    loop {
        if version.changed().await.is_err() {
            return;
        }
        tokio::time::sleep(STATS_INTERVAL.max(last * 10)).await;
        // Changes from here on call for the next count.
        version.borrow_and_update();
        let l = lock.clone();
        let counted = tokio::task::spawn_blocking(move || {
            let start = Instant::now();
            l.read_unrecorded().stats(&l.metrics);
            start.elapsed()
        })
        .await;
        match counted {
            Ok(took) => last = took,
            Err(_) => return,
        }
    }
}

/// The shared map's lock, with the gate that writers pass first; clones share both. Every
/// method blocks: call them on the blocking pool.
#[derive(Debug, Clone)]
pub(super) struct MapLock {
    shared: Arc<RwLock<Shared>>,
    /// Taken before the write lock, so that at most one writer waits in the lock's queue:
    /// a reader then waits for one apply step, not for every writer queued before it.
    writer_gate: Arc<Mutex<()>>,
    /// The map version, published whenever a write guard is dropped: reads with a minimum
    /// version wait on it ([`MapLock::reach`]).
    version: Arc<watch::Sender<u64>>,
    metrics: Arc<Metrics>,
    /// The change streams, fed when a write guard that changed the version is dropped.
    changes: Arc<ChangeHub>,
}

impl MapLock {
    /// The lock of `shared`, whose statistics and version go to `metrics` now.
    pub(super) fn new(shared: Shared, metrics: Arc<Metrics>) -> Self {
        metrics.set_stats(&shared.map.stats());
        metrics.map_version.store(shared.version, Ordering::Relaxed);
        let version = Arc::new(watch::Sender::new(shared.version));
        Self {
            shared: Arc::new(RwLock::new(shared)),
            writer_gate: Arc::default(),
            version,
            metrics,
            changes: Arc::default(),
        }
    }

    /// The change streams' subscribers ([`super::changes`]).
    pub(crate) fn changes(&self) -> Arc<ChangeHub> {
        Arc::clone(&self.changes)
    }

    /// The map version as last published (no lock taken).
    pub(super) fn version(&self) -> u64 {
        *self.version.borrow()
    }

    /// Waits until the map is at version `min` or later (read your writes: a client's own
    /// frames may be applied on another replica first), at most `wait`. Errors:
    /// `DeadlineExceeded` naming both versions.
    pub(super) async fn reach(&self, min: u64, wait: Duration) -> Result<(), Status> {
        if min == 0 || self.version() >= min {
            return Ok(());
        }
        let mut rx = self.version.subscribe();
        let reached = tokio::time::timeout(wait, rx.wait_for(|&v| v >= min))
            .await
            .is_ok_and(|r| r.is_ok());
        match reached {
            true => Ok(()),
            false => Err(Status::deadline_exceeded(format!(
                "min_map_version: the map is at version {}, not yet at {min}, after waiting \
                 {wait:?}",
                self.version()
            ))),
        }
    }

    /// The read lock; the wait is recorded in the metrics.
    pub(super) fn read(&self) -> RwLockReadGuard<'_, Shared> {
        let start = Instant::now();
        let guard = self.shared.blocking_read();
        self.metrics.read_lock_wait.observe(start.elapsed());
        guard
    }

    /// The read lock, its wait not recorded: for the server's own short reads (setting a
    /// frame's unchanged bricks aside, snapshots), which are not a caller's wait.
    pub(super) fn read_unrecorded(&self) -> RwLockReadGuard<'_, Shared> {
        self.shared.blocking_read()
    }

    /// The write lock, after the writers' gate; the wait is recorded now, the hold time
    /// when the guard is dropped.
    pub(super) fn write(&self) -> WriteGuard<'_> {
        let start = Instant::now();
        let gate = self
            .writer_gate
            .lock()
            .unwrap_or_else(PoisonError::into_inner);
        let guard = self.shared.blocking_write();
        let acquired = Instant::now();
        self.metrics
            .write_lock_wait
            .observe(acquired.duration_since(start));
        WriteGuard {
            stamp: guard.map.change_stamp(),
            version_before: guard.version,
            guard,
            changes: &self.changes,
            _gate: gate,
            acquired,
            metrics: &self.metrics,
            published: &self.version,
        }
    }
}

/// The map's write guard; records the hold time in the metrics when dropped.
pub(super) struct WriteGuard<'a> {
    // Declared before the gate: dropped first, so the lock is free when the next writer
    // passes the gate.
    guard: RwLockWriteGuard<'a, Shared>,
    _gate: MutexGuard<'a, ()>,
    acquired: Instant,
    metrics: &'a Metrics,
    published: &'a watch::Sender<u64>,
    changes: &'a ChangeHub,
    /// The map's change stamp and version when the hold began.
    stamp: ChangeStamp,
    version_before: u64,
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
        let version = self.guard.version;
        if version != self.version_before {
            self.changes.publish(&self.guard.map, self.stamp, version);
        }
        self.published.send_if_modified(|v| {
            let newer = version != *v;
            *v = version;
            newer
        });
        self.metrics
            .write_lock_hold
            .observe(self.acquired.elapsed());
    }
}

/// Turns to answer a batched query, and the count of those in flight; clones share both.
#[derive(Debug, Clone)]
pub(super) struct QuerySlots {
    /// One permit per batched query being answered; the rest wait here, in order.
    slots: Arc<Semaphore>,
    /// Batched queries waiting for a slot or being answered (see [`yield_to_queries`]).
    in_flight: Arc<AtomicUsize>,
}

impl QuerySlots {
    /// `slots` queries answered at once.
    pub(super) fn new(slots: NonZeroUsize) -> Self {
        Self {
            slots: Arc::new(Semaphore::new(slots.get().min(Semaphore::MAX_PERMITS))),
            in_flight: Arc::default(),
        }
    }

    /// A turn to answer a batched query; the query counts as in flight while it waits too.
    pub(super) async fn turn(&self) -> Result<QueryTurn<'_>, Status> {
        let in_flight = InFlight::new(&self.in_flight);
        let permit = self
            .slots
            .acquire()
            .await
            .map_err(|_| Status::unavailable("the server is shutting down"))?;
        Ok(QueryTurn {
            _permit: permit,
            _in_flight: in_flight,
        })
    }

    /// The pause hook of a frame's walk: see [`yield_to_queries`].
    pub(super) fn yield_to_queries(&self) -> bool {
        yield_to_queries(&self.in_flight)
    }

    /// Whether a batched query is waiting for a turn or being answered.
    pub(super) fn busy(&self) -> bool {
        self.in_flight.load(Ordering::Relaxed) > 0
    }

    /// Batched queries waiting for a turn or being answered.
    #[cfg(test)]
    pub(super) fn in_flight(&self) -> usize {
        self.in_flight.load(Ordering::Relaxed)
    }
}

/// A batched query's turn: its slot, and its count in the in-flight counter from before it
/// waited for the slot until it is answered.
#[derive(Debug)]
pub(super) struct QueryTurn<'a> {
    _permit: SemaphorePermit<'a>,
    _in_flight: InFlight<'a>,
}

/// One count in an in-flight counter, taken back when dropped (a cancelled call too).
#[derive(Debug)]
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

/// A read request that may ask for a minimum map version.
pub(super) trait ReadsAtVersion {
    /// Its `min_map_version` (0: none).
    fn min_map_version(&self) -> u64;
}

macro_rules! reads_at_version {
    ($($t:ty),*) => {$(
        impl ReadsAtVersion for $t {
            fn min_map_version(&self) -> u64 {
                self.min_map_version
            }
        }
    )*};
}

reads_at_version!(
    pb::QueryBoxesRequest,
    pb::QueryPointsRequest,
    pb::CastRaysRequest,
    pb::GetMapInfoRequest,
    pb::StreamLeavesRequest,
    pb::ExportMapRequest,
    pb::ProjectMapRequest,
    pb::PlanRequest
);

impl MapLock {
    /// The request, once the map has reached its `min_map_version` (waiting at most
    /// [`version_wait`] of the call's deadline; see [`MapLock::reach`]).
    pub(super) async fn at_version<T: ReadsAtVersion>(
        &self,
        request: tonic::Request<T>,
    ) -> Result<T, Status> {
        let wait = version_wait(request.metadata());
        let request = request.into_inner();
        self.reach(request.min_map_version(), wait).await?;
        Ok(request)
    }
}

/// How long a read waits for its `min_map_version` when the call gives no deadline.
pub(super) const DEFAULT_VERSION_WAIT: Duration = Duration::from_secs(30);

/// How long a read may wait for its `min_map_version`: nine tenths of the call's deadline
/// (its `grpc-timeout`, so that the refusal, naming the versions, reaches the client before
/// its own deadline does), else [`DEFAULT_VERSION_WAIT`].
fn version_wait(metadata: &tonic::metadata::MetadataMap) -> Duration {
    metadata
        .get("grpc-timeout")
        .and_then(|v| v.to_str().ok())
        .and_then(grpc_timeout)
        .map_or(DEFAULT_VERSION_WAIT, |d| d.mul_f64(0.9))
}

/// A `grpc-timeout` value: at most 8 digits and a unit (H, M, S, m, u or n).
fn grpc_timeout(value: &str) -> Option<Duration> {
    let (digits, unit) = value.split_at(value.len().checked_sub(1)?);
    if digits.is_empty() || digits.len() > 8 || !digits.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    let n: u64 = digits.parse().ok()?;
    Some(match unit {
        "H" => Duration::from_secs(n * 3600),
        "M" => Duration::from_secs(n * 60),
        "S" => Duration::from_secs(n),
        "m" => Duration::from_millis(n),
        "u" => Duration::from_micros(n),
        "n" => Duration::from_nanos(n),
        _ => return None,
    })
}

/// Runs CPU work on the blocking pool, never on the reactor.
pub(super) async fn blocking<T: Send + 'static>(
    f: impl FnOnce() -> Result<T, Status> + Send + 'static,
) -> Result<T, Status> {
    tokio::task::spawn_blocking(f)
        .await
        .map_err(|e| Status::internal(format!("map worker failed: {e}")))?
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    fn slots() -> QuerySlots {
        QuerySlots::new(NonZeroUsize::new(2).expect("non-zero"))
    }

    /// Three writers want the map while one holds it, then a reader comes: the reader must
    /// get in before the last of them (a fair lock alone would queue it behind all three).
    /// The sleeps only let each thread reach its wait; the check is on the order.
    #[test]
    fn a_reader_waits_for_at_most_one_queued_writer() {
        let map = OccupancyMap::new(0.1).expect("a valid resolution");
        let lock = MapLock::new(Shared::new(map, 0, 0), Arc::default());
        let order = Arc::new(Mutex::new(Vec::new()));
        let held = lock.write();
        let settle = || std::thread::sleep(Duration::from_millis(100));
        std::thread::scope(|scope| {
            for name in ["writer 1", "writer 2", "writer 3"] {
                let (lock, order) = (&lock, Arc::clone(&order));
                scope.spawn(move || {
                    let _w = lock.write();
                    order.lock().expect("not poisoned").push(name);
                });
            }
            settle();
            let (reader, order2) = (&lock, Arc::clone(&order));
            scope.spawn(move || {
                let _r = reader.read();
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

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_query_cancelled_while_waiting_is_no_longer_in_flight() {
        let slots = slots();
        let _first = slots.turn().await.expect("a slot");
        let _second = slots.turn().await.expect("a slot");
        let waiting = tokio::time::timeout(Duration::from_millis(100), slots.turn()).await;
        assert!(waiting.is_err(), "no third slot");
        assert_eq!(slots.in_flight(), 2);
    }

    #[test]
    fn grpc_timeouts_parse_by_unit_and_refuse_malformed_values() {
        assert_eq!(grpc_timeout("250m"), Some(Duration::from_millis(250)));
        assert_eq!(grpc_timeout("2S"), Some(Duration::from_secs(2)));
        assert_eq!(grpc_timeout("1H"), Some(Duration::from_secs(3600)));
        assert_eq!(grpc_timeout("7n"), Some(Duration::from_nanos(7)));
        for bad in ["", "m", "123456789m", "12x", "-1S", "1.5S"] {
            assert_eq!(grpc_timeout(bad), None, "{bad:?}");
        }
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_read_waits_for_its_minimum_version_or_names_both_versions() {
        let map = OccupancyMap::new(0.1).expect("a valid resolution");
        let lock = MapLock::new(Shared::new(map, 0, 4), Arc::default());
        lock.reach(4, Duration::ZERO).await.expect("already there");
        let e = lock
            .reach(6, Duration::from_millis(50))
            .await
            .expect_err("version 6 never comes");
        assert_eq!(e.code(), tonic::Code::DeadlineExceeded);
        assert!(
            e.message().contains("version 4") && e.message().contains("at 6"),
            "{e}"
        );
        let waiting = {
            let lock = lock.clone();
            tokio::spawn(async move { lock.reach(5, Duration::from_secs(10)).await })
        };
        let writer = lock.clone();
        tokio::task::spawn_blocking(move || writer.write().version = 5)
            .await
            .expect("the writer ran");
        waiting
            .await
            .expect("the reader ran")
            .expect("version 5 is reached");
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
