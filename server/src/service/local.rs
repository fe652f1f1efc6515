//! A server that writes its own map ([`Writer::Local`](super::writer::Writer::Local)): each
//! change is applied here and, with a data directory, appended to its write-ahead log in the
//! same write-lock hold (so the log order is the apply order), then synced before it is
//! answered. Imports and resets are made durable by a snapshot written before the map is
//! swapped. A frame retried within the duplicate window is answered as its first apply
//! ([`super::retries`]). Recovery replays the log ([`crate::store`]).

use std::sync::atomic::Ordering::Relaxed;
use std::time::Instant;

use canopy_proto::v1 as pb;
use tonic::Status;

use super::convert;
use super::retries::{Claim, FirstApply};
use super::server::MapServer;
use super::state::blocking;
use super::status;
use super::writer::Local;
use crate::map::OccupancyMap;
use crate::store::{ClearRecord, Record, Ticket};

/// A frame applied, and the ticket of its log record (`None`: not logged).
pub(super) type Applied = (pb::FrameAck, Option<Ticket>);

impl MapServer {
    /// Validates one frame, applies it and appends its record to the log (under the same
    /// write-lock hold, so the log order is the apply order). The acknowledgement may be
    /// sent only after [`MapServer::sync_ticket`] of the returned ticket. A frame whose
    /// idempotency key was applied within the duplicate window is not applied again: its
    /// acknowledgement is the first apply's, after the same ticket ([`super::retries`]).
    /// Blocking.
    pub(super) fn apply_frame(&self, local: &Local, frame: pb::Frame) -> Result<Applied, Status> {
        let limits = &self.limits;
        let record = convert::frame_record(
            frame,
            limits.max_points_per_frame,
            limits.default_max_range_m,
        )?;
        let claim = match record.key {
            Some(key) => match local.retries.claim(key) {
                Claim::First(pending) => Some(pending),
                Claim::Retry(first) => {
                    // A first copy whose record failed to append is in the map, not in the
                    // log: a repair snapshot must hold it before the retry is acknowledged.
                    if let Some(store) = local.log().filter(|s| s.broken().is_some()) {
                        Local::heal(store, &self.lock.write())?;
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
        let logged = local.log();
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
        local.snapshot_if_due(version);
        Ok((ack, ticket))
    }

    /// Waits until the change (frame or clear) of `ticket` is on disk. Blocking.
    pub(super) fn sync_ticket(&self, local: &Local, ticket: Option<Ticket>) -> Result<(), Status> {
        match (&local.store, ticket) {
            (Some(store), Some(t)) => {
                let start = Instant::now();
                let synced = store.sync(t).map_err(|e| status::durability(&e));
                self.metrics.wal_sync.observe(start.elapsed());
                synced
            }
            _ => Ok(()),
        }
    }

    /// Applies, numbers and logs a clear on a server with its own log (or none), and
    /// answers once its record is synced.
    pub(super) async fn clear_local(
        &self,
        local: &Local,
        record: ClearRecord,
        voxels: u64,
    ) -> Result<pb::ClearBoxResponse, Status> {
        let (server, local) = (self.clone(), local.clone());
        blocking(move || {
            let logged = local.log();
            let encoded = logged.map(|_| Record::Clear(record).encode());
            let (map_version, ticket) = server.apply_clear(&record, |shared| {
                shared.version += 1;
                let version = shared.version;
                let ticket: Option<Ticket> = match (logged, encoded) {
                    (Some(store), Some(bytes)) => {
                        let start = Instant::now();
                        let appended = store
                            .append(bytes, version)
                            .map_err(|e| status::durability(&e));
                        server.metrics.wal_append.observe(start.elapsed());
                        appended?
                    }
                    _ => None,
                };
                Ok((version, ticket))
            })?;
            server.sync_ticket(&local, ticket)?;
            local.snapshot_if_due(map_version);
            Ok(pb::ClearBoxResponse {
                map_version,
                voxels,
            })
        })
        .await
    }

    /// Replaces the map (import, reset); statistics are computed, and the snapshot that
    /// makes the replacement durable is written, before taking the lock. On a store error
    /// the current map is kept. Blocking.
    pub(super) fn replace(&self, local: &Local, map: OccupancyMap) -> Result<pb::MapInfo, Status> {
        let stats = map.stats();
        let tmp = match &local.store {
            Some(store) => {
                let start = Instant::now();
                let tmp = store
                    .prepare_snapshot(&map)
                    .map_err(|e| status::durability(&e));
                self.metrics.snapshot_write.observe(start.elapsed());
                Some(tmp?)
            }
            None => None,
        };
        let mut shared = self.lock.write();
        if let (Some(store), Some(tmp)) = (&local.store, tmp) {
            store
                .install_snapshot(tmp, shared.version + 1, 0)
                .map_err(|e| status::durability(&e))?;
        }
        let version = shared.version + 1;
        shared.replace(map, stats, version);
        self.metrics.set_stats(&stats);
        self.metrics
            .map_version
            .fetch_max(version, std::sync::atomic::Ordering::Relaxed);
        Ok(convert::map_info(&stats, version, 0, version))
    }
}
