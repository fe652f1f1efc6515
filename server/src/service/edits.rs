//! `ClearBox` and `ProjectMap`: octomap_server's `clear_bbx` and `projected_map`
//! ([`crate::map::clear`], [`crate::map::project`]).
//!
//! A clear is a change of the map like a frame: checked against the map's limits first,
//! then applied under the write lock and, in the same hold, numbered (the map version goes
//! up by one) and appended to the write-ahead log as a [`ClearRecord`]; it is answered once
//! the record is synced. A replica publishes the record to the replicated log instead, and
//! every replica applies it from there through [`MapServer::apply_clear`]
//! ([`super::replication`]). Recovery replays it ([`crate::store`]).

use std::time::Instant;

use canopy_proto::v1 as pb;
use tonic::Status;

use super::convert;
use super::map_service::MapServer;
use super::state::{blocking, Shared};
use super::status;
use crate::store::{ClearRecord, Record, Ticket};

impl MapServer {
    /// Checks a clear against the map (its voxel count, its reach): the number of voxels
    /// it selects.
    pub(super) async fn check_clear(&self, record: ClearRecord) -> Result<u64, Status> {
        let lock = self.lock.clone();
        blocking(move || {
            lock.read()
                .map
                .check_clear_box(record.min_m, record.max_m, record.mode)
                .map_err(|e| status::engine("box", e))
        })
        .await
    }

    /// Applies, numbers and logs a clear on a server with its own log (or none), and
    /// answers once its record is synced.
    pub(super) async fn clear_local(
        &self,
        record: ClearRecord,
        voxels: u64,
    ) -> Result<pb::ClearBoxResponse, Status> {
        let server = self.clone();
        blocking(move || {
            let logged = server.store.as_ref().filter(|s| s.logs_frames());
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
            server.sync_ticket(ticket)?;
            if let Some(snapshots) = &server.snapshots {
                snapshots.if_due(map_version);
            }
            Ok(pb::ClearBoxResponse {
                map_version,
                voxels,
            })
        })
        .await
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
        if let Some(store) = self.store.as_ref().filter(|s| s.logs_frames()) {
            if store.broken().is_some() {
                super::ingest::heal(store, &shared)?;
            }
        }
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

    /// The projection of a band, read under the read lock; a grid larger than the message
    /// limit is `ResourceExhausted`. Blocking.
    pub(super) fn project(
        &self,
        min_z: f64,
        max_z: f64,
        max_message_bytes: usize,
    ) -> Result<pb::ProjectMapResponse, Status> {
        let shared = self.lock.read();
        let p = shared
            .map
            .project(min_z, max_z)
            .map_err(|e| status::engine("min_z_m, max_z_m", e))?;
        let (resolution_m, version) = (shared.map.resolution_m(), shared.version);
        drop(shared);
        // Room for the other fields and the message's framing.
        if p.cells.len().saturating_add(1024) > max_message_bytes {
            return Err(Status::resource_exhausted(format!(
                "the grid of {} by {} cells exceeds the message limit of {max_message_bytes} \
                 bytes: project a smaller map",
                p.width, p.height
            )));
        }
        convert::projection(&p, resolution_m, version)
    }
}
