//! The ingest pipeline of `IngestScans`: a stream's frames are taken in order, each staged
//! by the map's writer ([`super::writes`]: applied here and appended to the log, or
//! published to the replicated log), then acknowledged in order once durable.
//!
//! Two stages per stream: the first stages frames; the second waits for each to be durable
//! (its log record synced, or JetStream's ack and this replica's apply) and acknowledges
//! it. So frame n+1 is applied while frame n is synced, and one sync covers every record
//! appended before it.

use std::sync::Arc;

use canopy_proto::v1 as pb;
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Status, Streaming};
use tracing::Instrument;

use super::server::MapServer;
use super::writes::Staged;

/// Acknowledgements queued per ingest stream before the server stops reading its frames.
const ACK_QUEUE: usize = 16;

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
                    Ok(staged) => syncer.settle(staged).await,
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
                let result = server.stage_frame(frame).await;
                let failed = match &result {
                    Ok(_) => false,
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
}
