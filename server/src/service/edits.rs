//! `ClearBox` and `ProjectMap`: octomap_server's `clear_bbx` and `projected_map`
//! ([`crate::map::clear`], [`crate::map::project`]).
//!
//! A clear is a change of the map like a frame: checked against the map's limits here,
//! then handed to the map's writer ([`super::writes`]). It is applied under the write lock
//! and, in the same hold, numbered (the map version goes up by one) and appended to the
//! write-ahead log as a [`ClearRecord`], and answered once the
//! record is synced ([`super::local`]); or published to the replicated log and applied by
//! every replica from there ([`super::replication`]). Both apply it through
//! [`MapServer::apply_clear`]. Recovery replays it ([`crate::store`]).

use canopy_proto::v1 as pb;
use tonic::Status;

use super::convert;
use super::server::MapServer;
use super::state::blocking;
use super::status;
use crate::store::ClearRecord;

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
