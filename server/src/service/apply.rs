//! The step every change of the map takes under the write lock, whoever wrote it: this
//! server's own frames and clears ([`super::local`]) and a replica's, from the log
//! ([`super::replication`]). A frame's rays are walked before, with no lock held.

use std::sync::atomic::Ordering::Relaxed;
use std::time::{Duration, Instant};

use tonic::Status;

use super::server::MapServer;
use super::state::Shared;
use super::status;
use super::walkers::Walked;
use super::IngestYield;
use crate::map::{InsertStats, MapError};
use crate::store::{ClearRecord, FrameRecord};

impl MapServer {
    /// Applies a validated frame: its rays are walked and the update built without any
    /// lock (it does not depend on the map's contents); only applying it holds the write
    /// lock, so readers see a frame all or nothing and wait at most one apply step.
    /// `commit` runs under that same hold after the apply, with its counts and time (it
    /// numbers the change and logs it). Returns the insertion's counts, the apply time and
    /// what `commit` returned. Blocking.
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
        self.writer.heal_if_broken(&shared)?;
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

    /// Applies a clear under the write lock; `commit` runs under the same hold after it
    /// (it numbers the change and logs it). A log broken by an earlier failure is healed
    /// first, as for frames. The path of every clear: the server's own and a replica's,
    /// from the replicated log. Blocking.
    pub(super) fn apply_clear<T>(
        &self,
        record: &ClearRecord,
        commit: impl FnOnce(&mut Shared) -> Result<T, Status>,
    ) -> Result<T, Status> {
        let mut shared = self.lock.write();
        self.writer.heal_if_broken(&shared)?;
        let start = Instant::now();
        shared
            .map
            .clear_box(record.min_m, record.max_m, record.mode)
            .map_err(|e| status::engine("box", e))?;
        self.metrics.apply.observe(start.elapsed());
        let committed = commit(&mut shared)?;
        self.metrics
            .map_version
            .fetch_max(shared.version, std::sync::atomic::Ordering::Relaxed);
        Ok(committed)
    }
}
