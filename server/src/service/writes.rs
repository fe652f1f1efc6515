//! The map's changes, one way in each: a frame of an ingest stream (staged, then settled),
//! an import, a reset and a box cleared. This is the one module that asks which
//! [`Writer`] runs; it hands the change to this server's own log ([`super::local`]) or to
//! the replicated one ([`super::replication`]), and answers the same either way.

use canopy_proto::v1 as pb;
use tonic::Status;

use super::convert::Format;
use super::local::Applied;
use super::replication::Published;
use super::server::MapServer;
use super::state::blocking;
use super::status;
use super::writer::Writer;
use crate::map::OccupancyMap;
use crate::store::ClearRecord;

/// What the first stage of an ingest stream hands the second, which acknowledges it.
#[derive(Debug)]
pub(super) enum Staged {
    /// Applied here (and, with a log, appended): acknowledged once synced.
    Applied(Applied),
    /// Published to the replicated log: acknowledged once JetStream has acked it and this
    /// replica has applied it. Boxed: it holds the publish in flight.
    Published(Box<Published>),
}

impl MapServer {
    /// The first stage of a frame: validated, then applied and appended to the log, or
    /// published to the replicated log (and walked meanwhile).
    pub(super) async fn stage_frame(&self, frame: pb::Frame) -> Result<Staged, Status> {
        let (sensor, seq) = (frame.sensor_id.clone(), frame.sequence);
        match &self.writer {
            Writer::Local(local) => {
                let (s, local) = (self.clone(), local.clone());
                let applied = blocking(move || s.apply_frame(&local, frame)).await?;
                let ack = &applied.0;
                tracing::debug!(
                    sensor,
                    seq,
                    points = ack.points_used,
                    apply_s = ack.apply_time_s,
                    version = ack.map_version,
                    "frame applied"
                );
                Ok(Staged::Applied(applied))
            }
            Writer::Replica(r) => {
                let published = self.publish_frame(r, frame).await?;
                tracing::debug!(sensor, seq, "frame published to the log");
                Ok(Staged::Published(Box::new(published)))
            }
        }
    }

    /// The second stage of a frame: its acknowledgement, once its log record is synced, or
    /// once JetStream has stored it and this replica has applied it.
    pub(super) async fn settle(&self, staged: Staged) -> Result<pb::FrameAck, Status> {
        match (staged, &self.writer) {
            (Staged::Applied((ack, None)), _) => Ok(ack),
            (Staged::Applied((ack, ticket)), Writer::Local(local)) => {
                let (s, local) = (self.clone(), local.clone());
                let seq = ack.sequence;
                blocking(move || s.sync_ticket(&local, ticket))
                    .await
                    .map(|()| ack)
                    .map_err(|e| {
                        tracing::warn!(seq, error = %e.message(), "frame not acknowledged");
                        Status::new(e.code(), format!("{} (frame sequence {seq})", e.message()))
                    })
            }
            (Staged::Published(p), Writer::Replica(r)) => {
                let seq = p.sequence;
                self.acknowledge(r, *p).await.inspect_err(|e| {
                    tracing::warn!(seq, error = %e.message(), "frame not acknowledged");
                })
            }
            (Staged::Applied(_), Writer::Replica(_)) | (Staged::Published(_), Writer::Local(_)) => {
                Err(Status::internal("a frame staged by another writer"))
            }
        }
    }

    /// Replaces the map with a file's (parsed outside the lock; on any error the current
    /// map is kept).
    pub(super) async fn import(
        &self,
        format: Format,
        bytes: Vec<u8>,
    ) -> Result<pb::MapInfo, Status> {
        match &self.writer {
            Writer::Local(local) => {
                let (s, local) = (self.clone(), local.clone());
                let model = self.limits.model;
                blocking(move || {
                    let map = format
                        .read(bytes.as_slice(), model)
                        .map_err(|e| status::engine("chunks.data", e))?;
                    s.replace(&local, map)
                })
                .await
            }
            Writer::Replica(r) => self.import_logged(r, format, bytes).await,
        }
    }

    /// Replaces the map with an empty one at `resolution_m` (`None`: the current one).
    pub(super) async fn reset(&self, resolution_m: Option<f64>) -> Result<pb::MapInfo, Status> {
        let resolution_m = match resolution_m {
            Some(r) => r,
            None => {
                let lock = self.lock.clone();
                blocking(move || Ok(lock.read().map.resolution_m())).await?
            }
        };
        match &self.writer {
            Writer::Local(local) => {
                let (s, local) = (self.clone(), local.clone());
                let model = self.limits.model;
                blocking(move || {
                    let map = OccupancyMap::with_model(resolution_m, model)
                        .map_err(|e| status::engine("resolution_m", e))?;
                    s.replace(&local, map)
                })
                .await
            }
            Writer::Replica(r) => self.reset_logged(r, resolution_m).await,
        }
    }

    /// Checks a clear against the map ([`MapServer::check_clear`]), then applies and logs
    /// it, or publishes it and answers once it is applied here.
    pub(super) async fn clear(&self, record: ClearRecord) -> Result<pb::ClearBoxResponse, Status> {
        let voxels = self.check_clear(record).await?;
        match &self.writer {
            Writer::Local(local) => self.clear_local(local, record, voxels).await,
            Writer::Replica(r) => self.clear_logged(r, record, voxels).await,
        }
    }
}
