//! Streaming frames over `IngestScans` with a window of unacknowledged frames.
//!
//! Three stages run at once: a blocking thread reads and packs frames (file I/O and packing
//! stay off the async reactor), a pump paces them and sends each once the window has room,
//! and the acknowledgement loop matches each ack to its frame (acks come back in order),
//! records its latency and reopens the window by one.

use std::collections::VecDeque;
use std::sync::Mutex;
use std::time::{Duration, Instant, SystemTime};

use canopy_proto::v1 as pb;
use tokio::sync::{mpsc, Semaphore};
use tokio_stream::wrappers::ReceiverStream;
use tokio_stream::StreamExt as _;

use super::convert::frame_to_proto;
use super::error::{ClientError, Result};
use super::MapClient;
use crate::recording::{Frame, RecordingError};

/// Frames in flight (sent, not yet acknowledged) by default.
pub const DEFAULT_WINDOW: usize = 4;

/// Sensor id sent by default.
pub const DEFAULT_SENSOR_ID: &str = "canopy";

/// How [`MapClient::ingest`] sends frames.
#[derive(Debug, Clone, PartialEq)]
pub struct IngestOptions {
    /// Send frames at this rate, frames per second (frame `n` is sent `n / rate_hz` seconds
    /// after the start, or as soon as the window allows if that is later); `None`: as fast
    /// as the window allows. Must be positive and finite.
    pub rate_hz: Option<f64>,
    /// The sensor id put in every frame (default [`DEFAULT_SENSOR_ID`]).
    pub sensor_id: String,
    /// Max range put in every frame, metres; `None` (the default): the server's default.
    /// Must be positive and finite.
    pub max_range_m: Option<f64>,
    /// At most this many frames are sent and not yet acknowledged (default
    /// [`DEFAULT_WINDOW`]); at least 1. A window of 1 sends each frame after the previous
    /// one's acknowledgement.
    pub window: usize,
}

impl Default for IngestOptions {
    fn default() -> Self {
        IngestOptions {
            rate_hz: None,
            sensor_id: DEFAULT_SENSOR_ID.to_owned(),
            max_range_m: None,
            window: DEFAULT_WINDOW,
        }
    }
}

impl IngestOptions {
    fn validate(&self) -> Result<()> {
        let invalid = |field, reason: &str| {
            Err(ClientError::InvalidArgument {
                field,
                reason: reason.to_owned(),
            })
        };
        if self.window == 0 {
            return invalid("window", "must be at least 1");
        }
        if let Some(rate) = self.rate_hz {
            if !(rate.is_finite() && rate > 0.0) {
                return invalid("rate_hz", &format!("{rate} is not a positive finite rate"));
            }
        }
        if let Some(range) = self.max_range_m {
            if !(range.is_finite() && range > 0.0) {
                return invalid(
                    "max_range_m",
                    &format!("{range} is not a positive finite range"),
                );
            }
        }
        Ok(())
    }
}

/// One frame's acknowledgement, as [`MapClient::ingest`] reports it.
#[derive(Debug, Clone, PartialEq)]
pub struct Ack {
    /// The sensor id echoed by the server.
    pub sensor_id: String,
    /// The frame's sequence number.
    pub sequence: u64,
    /// Points the client sent in the frame.
    pub points_sent: u64,
    /// Points the server inserted.
    pub points_used: u64,
    /// Points the server skipped (NaN, infinite).
    pub points_skipped: u64,
    /// How long the server took to apply the frame, seconds.
    pub apply_time_s: f64,
    /// The map version after this frame.
    pub map_version: u64,
    /// From handing the frame to the transport to receiving its acknowledgement.
    pub latency: Duration,
}

/// What [`MapClient::ingest`] did.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct IngestSummary {
    /// Frames sent and acknowledged.
    pub frames: u64,
    /// Points sent.
    pub points: u64,
    /// Points the server inserted.
    pub points_used: u64,
    /// Points the server skipped.
    pub points_skipped: u64,
    /// From the call to the last acknowledgement.
    pub wall: Duration,
    /// Every acknowledgement, in order.
    pub acks: Vec<Ack>,
}

impl IngestSummary {
    /// Points sent per second of wall time (0 when no time passed).
    #[must_use]
    pub fn points_per_s(&self) -> f64 {
        let s = self.wall.as_secs_f64();
        #[allow(clippy::cast_precision_loss)] // a rate; 2^53 points is far off
        if s > 0.0 {
            self.points as f64 / s
        } else {
            0.0
        }
    }

    /// The `q`-quantile (0 ≤ q ≤ 1, nearest rank) of the acknowledgement latencies;
    /// `None` without acknowledgements or for `q` outside [0, 1] or NaN.
    #[must_use]
    pub fn latency_quantile(&self, q: f64) -> Option<Duration> {
        let mut latencies: Vec<Duration> = self.acks.iter().map(|a| a.latency).collect();
        latencies.sort_unstable();
        quantile_sorted(&latencies, q)
    }
}

/// Nearest-rank `q`-quantile of sorted values: the smallest value with at least `q * n`
/// values at or below it. `None` if empty or `q` is not in [0, 1].
#[must_use]
pub fn quantile_sorted<T: Copy>(sorted: &[T], q: f64) -> Option<T> {
    if sorted.is_empty() || !(0.0..=1.0).contains(&q) {
        return None;
    }
    #[allow(
        clippy::cast_precision_loss,
        clippy::cast_possible_truncation,
        clippy::cast_sign_loss
    )] // q * n is in [0, n]
    let rank = (q * sorted.len() as f64).ceil() as usize;
    sorted.get(rank.saturating_sub(1)).copied()
}

/// A frame sent and not yet acknowledged.
#[derive(Debug)]
struct InFlight {
    sequence: u64,
    points: u64,
    sent_at: Instant,
}

/// Why the pump stopped early.
#[derive(Debug)]
enum PumpEnd {
    /// Every frame was sent.
    Done,
    /// The frame source failed after this many frames were sent.
    Recording(RecordingError),
    /// The RPC went away (the ack loop reports why).
    Closed,
}

const RPC: &str = "IngestScans";

impl MapClient {
    /// Streams `frames` to the map over one `IngestScans` call and waits for every
    /// acknowledgement; `on_ack` is called for each, in order, as it arrives.
    ///
    /// At most `options.window` frames are unacknowledged at any time; frames are paced to
    /// `options.rate_hz` when given. Frames are read and packed on a blocking thread, one
    /// window ahead of the sends. Each frame is sent with `timestamp_s` set to the send time
    /// (seconds since the Unix epoch).
    ///
    /// # Errors
    /// - [`ClientError::InvalidArgument`] for invalid `options` (nothing is sent);
    /// - [`ClientError::Rpc`] if the server fails the call (a rejected frame ends it);
    /// - [`ClientError::BadResponse`] for an acknowledgement out of order, or the ack stream
    ///   ending before every frame is acknowledged;
    /// - [`ClientError::Recording`] if `frames` yields an error: the frames before it are
    ///   sent and acknowledged first, and the error says how many.
    pub async fn ingest<I>(
        &self,
        frames: I,
        options: &IngestOptions,
        mut on_ack: impl FnMut(&Ack),
    ) -> Result<IngestSummary>
    where
        I: IntoIterator<Item = std::result::Result<Frame, RecordingError>>,
        I::IntoIter: Send + 'static,
    {
        options.validate()?;
        let start = Instant::now();
        let window = options.window;

        // Stage 1: read and pack on a blocking thread. It stops when the pump goes away.
        let (read_tx, mut read_rx) = mpsc::channel(window);
        let frames = frames.into_iter();
        let sensor_id = options.sensor_id.clone();
        let max_range_m = options.max_range_m;
        tokio::task::spawn_blocking(move || {
            for item in frames {
                let packed = item.map(|f| {
                    let points = f.points_sensor.len() as u64;
                    (frame_to_proto(&f, &sensor_id, max_range_m), points)
                });
                let failed = packed.is_err();
                if read_tx.blocking_send(packed).is_err() || failed {
                    break;
                }
            }
        });

        // Stage 2: the pump. Each send takes a window permit; each ack gives one back.
        let permits = Semaphore::new(window);
        let in_flight: Mutex<VecDeque<InFlight>> = Mutex::new(VecDeque::with_capacity(window));
        let (send_tx, send_rx) = mpsc::channel::<pb::Frame>(window);
        let rate_hz = options.rate_hz;
        let pump = async {
            let send_tx = send_tx;
            let mut sent = 0u64;
            while let Some(item) = read_rx.recv().await {
                let (mut msg, points) = match item {
                    Ok(packed) => packed,
                    Err(e) => return PumpEnd::Recording(e),
                };
                if let Some(rate) = rate_hz {
                    #[allow(clippy::cast_precision_loss)]
                    let due = Duration::try_from_secs_f64(sent as f64 / rate)
                        .ok()
                        .and_then(|d| start.checked_add(d));
                    if let Some(due) = due {
                        tokio::time::sleep_until(due.into()).await;
                    }
                }
                match permits.acquire().await {
                    Ok(permit) => permit.forget(),
                    Err(_) => return PumpEnd::Closed,
                }
                msg.timestamp_s = SystemTime::now()
                    .duration_since(SystemTime::UNIX_EPOCH)
                    .map_or(0.0, |d| d.as_secs_f64());
                lock(&in_flight).push_back(InFlight {
                    sequence: msg.sequence,
                    points,
                    sent_at: Instant::now(),
                });
                // The channel holds `window` frames and at most `window` are unacknowledged,
                // so this never waits on the transport; it fails only if the call is gone.
                if send_tx.send(msg).await.is_err() {
                    return PumpEnd::Closed;
                }
                sent += 1;
            }
            PumpEnd::Done
        };
        tokio::pin!(pump);

        let mut client = self.raw();
        // The pump must run while the call starts: a server may wait for the first frame
        // before it answers with headers.
        let call = client.ingest_scans(ReceiverStream::new(send_rx));
        tokio::pin!(call);
        let mut pump_end: Option<PumpEnd> = None;
        let response = loop {
            tokio::select! {
                end = &mut pump, if pump_end.is_none() => pump_end = Some(end),
                response = &mut call => break response.map_err(ClientError::rpc(RPC))?,
            }
        };
        let mut acks = response.into_inner();

        // Stage 3: acknowledgements, in order.
        let mut summary = IngestSummary::default();
        loop {
            let next = tokio::select! {
                end = &mut pump, if pump_end.is_none() => {
                    pump_end = Some(end);
                    continue;
                }
                next = acks.next() => next,
            };
            let msg = match next {
                Some(Ok(msg)) => msg,
                Some(Err(status)) => return Err(ClientError::rpc(RPC)(status)),
                None => break,
            };
            let Some(frame) = lock(&in_flight).pop_front() else {
                return Err(ClientError::bad_response(
                    RPC,
                    format!(
                        "acknowledgement for sequence {} with no frame in flight",
                        msg.sequence
                    ),
                ));
            };
            if msg.sequence != frame.sequence {
                return Err(ClientError::bad_response(
                    RPC,
                    format!(
                        "acknowledgement for sequence {} while the oldest frame in flight is {}",
                        msg.sequence, frame.sequence
                    ),
                ));
            }
            permits.add_permits(1);
            let ack = Ack {
                sensor_id: msg.sensor_id,
                sequence: msg.sequence,
                points_sent: frame.points,
                points_used: msg.points_used,
                points_skipped: msg.points_skipped,
                apply_time_s: msg.apply_time_s,
                map_version: msg.map_version,
                latency: frame.sent_at.elapsed(),
            };
            on_ack(&ack);
            summary.frames += 1;
            summary.points += ack.points_sent;
            summary.points_used += ack.points_used;
            summary.points_skipped += ack.points_skipped;
            summary.acks.push(ack);
        }
        summary.wall = start.elapsed();

        let unacked = lock(&in_flight).len();
        match pump_end {
            Some(PumpEnd::Done) if unacked == 0 => Ok(summary),
            Some(PumpEnd::Recording(error)) if unacked == 0 => Err(ClientError::Recording {
                frames_sent: summary.frames,
                error,
            }),
            _ => Err(ClientError::bad_response(
                RPC,
                format!(
                    "the server ended the acknowledgement stream after {} frames, with {unacked} \
                     frames unacknowledged{}",
                    summary.frames,
                    if pump_end.is_none() {
                        " and more to send"
                    } else {
                        ""
                    }
                ),
            )),
        }
    }
}

/// Locks the in-flight queue; a poisoned lock (a panic elsewhere while it was held, which
/// no code here can cause) still holds a consistent queue.
fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn options_are_validated() {
        assert!(IngestOptions::default().validate().is_ok());
        for bad in [
            IngestOptions {
                window: 0,
                ..IngestOptions::default()
            },
            IngestOptions {
                rate_hz: Some(0.0),
                ..IngestOptions::default()
            },
            IngestOptions {
                rate_hz: Some(f64::NAN),
                ..IngestOptions::default()
            },
            IngestOptions {
                max_range_m: Some(-1.0),
                ..IngestOptions::default()
            },
        ] {
            assert!(
                matches!(bad.validate(), Err(ClientError::InvalidArgument { .. })),
                "{bad:?}"
            );
        }
    }

    #[test]
    fn nearest_rank_quantiles() {
        let v: Vec<u32> = (1..=100).collect();
        assert_eq!(quantile_sorted(&v, 0.5), Some(50));
        assert_eq!(quantile_sorted(&v, 0.99), Some(99));
        assert_eq!(quantile_sorted(&v, 1.0), Some(100));
        assert_eq!(quantile_sorted(&v, 0.0), Some(1));
        assert_eq!(quantile_sorted(&[7u32], 0.99), Some(7));
        assert_eq!(quantile_sorted::<u32>(&[], 0.5), None);
        assert_eq!(quantile_sorted(&v, 1.5), None);
        assert_eq!(quantile_sorted(&v, f64::NAN), None);
    }
}
