//! Streaming frames over `IngestScans` with a window of unacknowledged frames.
//!
//! A blocking thread reads and packs frames (file I/O and packing stay off the async
//! reactor); one loop paces them, sends each once the window has room, and matches each ack
//! to its frame (acks come back in order), recording its latency and reopening the window by
//! one. After a failover it sends the frames still in flight to the next server first.

use std::collections::VecDeque;
use std::time::{Duration, Instant, SystemTime};

use canopy_proto::v1 as pb;
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tokio_stream::StreamExt as _;

use super::convert::frame_to_proto;
use super::error::{ClientError, Result};
use super::failover::{fails_over, Passes};
use super::MapClient;
use crate::recording::{Frame, RecordingError};

/// Frames in flight (sent, not yet acknowledged) by default.
pub const DEFAULT_WINDOW: usize = 4;

/// Sensor id sent by default.
pub const DEFAULT_SENSOR_ID: &str = "canopy";

/// An ingest session's id: 16 random bytes that name, with each frame's number in the
/// session, the frame's idempotency key (SPEC §8.4). A frame sent again with the same key
/// (after a lost acknowledgement, or to another replica after a failover) is applied once.
#[derive(Clone, Copy, PartialEq, Eq, Hash)]
pub struct IngestSession(pub [u8; 16]);

impl IngestSession {
    /// A new random session id (from the operating system's random source).
    ///
    /// # Panics
    /// If the operating system has no random source to read.
    #[must_use]
    pub fn random() -> IngestSession {
        let mut id = [0u8; 16];
        #[allow(clippy::expect_used)] // no random source: nothing sensible to fall back to
        getrandom::getrandom(&mut id).expect("the operating system's random source");
        IngestSession(id)
    }

    /// The key of the session's frame `n` (0-based), as sent.
    #[must_use]
    pub fn key(&self, n: u64) -> pb::IdempotencyKey {
        pb::IdempotencyKey {
            session_id: self.0.to_vec(),
            sequence: n,
        }
    }
}

impl std::fmt::Debug for IngestSession {
    /// The id in hex, as the server's logs print it.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        for b in self.0 {
            write!(f, "{b:02x}")?;
        }
        Ok(())
    }
}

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
    /// The ingest session the frames' idempotency keys name: frame `n` of the call
    /// (0-based) gets key (session, n). `None` (the default): a new random session per
    /// call. Give the same session to a second call only to send the same frames again
    /// (a retry of a whole call): the server applies each frame once.
    pub session: Option<IngestSession>,
}

impl Default for IngestOptions {
    fn default() -> Self {
        IngestOptions {
            rate_hz: None,
            sensor_id: DEFAULT_SENSOR_ID.to_owned(),
            max_range_m: None,
            window: DEFAULT_WINDOW,
            session: None,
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
    /// The frame was a retry of one applied before (its idempotency key was seen): it was
    /// not applied again, and `map_version` is the first apply's.
    pub duplicate: bool,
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
    /// The frame as sent, kept to resend it to the next server after a failover (only when
    /// the client has another server to fail over to).
    copy: Option<pb::Frame>,
}

/// How the frame source ended.
#[derive(Debug)]
enum SourceEnd {
    /// Every frame was read.
    Done,
    /// The frame source failed after the frames before it.
    Recording(RecordingError),
}

const RPC: &str = "IngestScans";

impl MapClient {
    /// Streams `frames` to the map over one `IngestScans` call and waits for every
    /// acknowledgement; `on_ack` is called for each, in order, as it arrives. Each
    /// acknowledgement raises the read floor ([`MapClient::read_floor`]) to its map version.
    ///
    /// At most `options.window` frames are unacknowledged at any time; frames are paced to
    /// `options.rate_hz` when given. Frames are read and packed on a blocking thread, one
    /// window ahead of the sends. Each frame is sent with `timestamp_s` set to the send time
    /// (seconds since the Unix epoch).
    ///
    /// With several servers ([`MapClient::connect_any`]), a call failure that fails over
    /// (`Unavailable`, a broken connection: see the module docs) starts a new `IngestScans`
    /// call on the next server, which first gets the frames not yet acknowledged, in order,
    /// then the rest. Every frame carries its idempotency key (the call's
    /// [`IngestSession`] and the frame's number in the call), kept across failover, and the
    /// server deduplicates on it, so a frame that was applied but whose acknowledgement was
    /// lost is applied once; frames of different calls are never taken for one another,
    /// whatever their sensor ids and sequences. Only an
    /// acknowledgement from a server makes a frame acknowledged. When every server has
    /// failed over since the last acknowledgement, the client pauses and goes round them
    /// again, until [`ConnectOptions::retry_for`](super::ConnectOptions::retry_for) has
    /// passed since the first of those failures; then the last failure is returned. An
    /// acknowledgement's latency counts from the frame's first send.
    ///
    /// # Errors
    /// - [`ClientError::InvalidArgument`] for invalid `options` (nothing is sent);
    /// - [`ClientError::Rpc`] if the server fails the call (a rejected frame ends it) and no
    ///   other server takes over;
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

        // Read and pack on a blocking thread. It stops when this call goes away.
        let (read_tx, mut read_rx) = mpsc::channel(window);
        let frames = frames.into_iter();
        let sensor_id = options.sensor_id.clone();
        let max_range_m = options.max_range_m;
        let session = options.session.unwrap_or_else(IngestSession::random);
        tokio::task::spawn_blocking(move || {
            for (n, item) in (0u64..).zip(frames) {
                let packed = item.map(|f| {
                    let points = f.points_sensor.len() as u64;
                    let mut msg = frame_to_proto(&f, &sensor_id, max_range_m);
                    msg.idempotency_key = Some(session.key(n));
                    (msg, points)
                });
                let failed = packed.is_err();
                if read_tx.blocking_send(packed).is_err() || failed {
                    break;
                }
            }
        });

        let servers = self.server_count();
        let keep_copies = servers > 1;
        let mut server = self.server(self.current_index()).0;
        // Servers still to fail over to in this pass; the passes since the last
        // acknowledgement.
        let mut failovers_left = servers - 1;
        let mut passes = Passes::new(self.retry_for());
        let mut in_flight: VecDeque<InFlight> = VecDeque::with_capacity(window);
        // The next frame, read and not yet sent.
        let mut next: Option<(pb::Frame, u64)> = None;
        let mut source_end: Option<SourceEnd> = None;
        let mut sent = 0u64;
        let mut summary = IngestSummary::default();

        // One `IngestScans` call per server tried.
        let failure = 'calls: loop {
            // `window` places: the frames in flight, then new ones while fewer are in flight.
            let (send_tx, send_rx) = mpsc::channel::<pb::Frame>(window);
            for frame in &in_flight {
                if let Some(copy) = &frame.copy {
                    // Cannot fail: the channel is new, open and has room for a window.
                    let _ = send_tx.try_send(copy.clone());
                }
            }
            let mut send_tx = Some(send_tx);
            let mut grpc = self.server(server).1.map.clone();
            // The sends must go on while the call starts: a server may wait for the first
            // frame before it answers with headers.
            let mut call =
                Box::pin(async move { grpc.ingest_scans(ReceiverStream::new(send_rx)).await });
            let mut acks: Option<tonic::Streaming<pb::FrameAck>> = None;
            let status = loop {
                if source_end.is_some() && next.is_none() {
                    // Everything is sent: end the request stream, so that the server ends
                    // the ack stream once it has acknowledged it all.
                    send_tx = None;
                }
                let due = match options.rate_hz {
                    #[allow(clippy::cast_precision_loss)]
                    Some(rate) => Duration::try_from_secs_f64(sent as f64 / rate)
                        .ok()
                        .and_then(|d| start.checked_add(d))
                        .unwrap_or(start),
                    None => start,
                };
                let can_send = next.is_some() && in_flight.len() < window;
                tokio::select! {
                    item = read_rx.recv(), if next.is_none() && source_end.is_none() => {
                        match item {
                            Some(Ok(packed)) => next = Some(packed),
                            Some(Err(e)) => source_end = Some(SourceEnd::Recording(e)),
                            None => source_end = Some(SourceEnd::Done),
                        }
                    }
                    () = tokio::time::sleep_until(due.into()), if can_send => {
                        if let Some((mut msg, points)) = next.take() {
                            msg.timestamp_s = SystemTime::now()
                                .duration_since(SystemTime::UNIX_EPOCH)
                                .map_or(0.0, |d| d.as_secs_f64());
                            in_flight.push_back(InFlight {
                                sequence: msg.sequence,
                                points,
                                sent_at: Instant::now(),
                                copy: keep_copies.then(|| msg.clone()),
                            });
                            // Never full (at most `window` frames are in flight); closed
                            // only when the call is gone, and then its status comes below.
                            if let Some(tx) = &send_tx {
                                let _ = tx.try_send(msg);
                            }
                            sent += 1;
                        }
                    }
                    response = &mut call, if acks.is_none() => match response {
                        Ok(response) => acks = Some(response.into_inner()),
                        Err(status) => break status,
                    },
                    msg = next_ack(&mut acks) => match msg {
                        Some(Ok(msg)) => {
                            let ack = match_ack(&mut in_flight, msg)?;
                            failovers_left = servers - 1;
                            passes.answered();
                            self.raise_read_floor(ack.map_version);
                            on_ack(&ack);
                            summary.frames += 1;
                            summary.points += ack.points_sent;
                            summary.points_used += ack.points_used;
                            summary.points_skipped += ack.points_skipped;
                            summary.acks.push(ack);
                        }
                        Some(Err(status)) => break status,
                        None => break 'calls None,
                    },
                }
            };
            if !fails_over(&status) {
                break Some(status);
            }
            passes.failed();
            if failovers_left > 0 {
                failovers_left -= 1;
            } else {
                // Every server failed over in this pass: pause, then another pass.
                match passes.next_pass() {
                    Some(pause) => tokio::time::sleep(pause).await,
                    None => break Some(status),
                }
                failovers_left = servers - 1;
            }
            server = self.server(server + 1).0;
            self.set_current(server);
        };
        if let Some(status) = failure {
            return Err(ClientError::rpc(RPC)(status));
        }
        summary.wall = start.elapsed();

        let unacked = in_flight.len();
        let all_sent = next.is_none() && source_end.is_some();
        match source_end {
            Some(SourceEnd::Done) if all_sent && unacked == 0 => Ok(summary),
            Some(SourceEnd::Recording(error)) if all_sent && unacked == 0 => {
                Err(ClientError::Recording {
                    frames_sent: summary.frames,
                    error,
                })
            }
            _ => Err(ClientError::bad_response(
                RPC,
                format!(
                    "the server ended the acknowledgement stream after {} frames, with {unacked} \
                     frames unacknowledged{}",
                    summary.frames,
                    if all_sent { "" } else { " and more to send" }
                ),
            )),
        }
    }
}

/// The next acknowledgement once the call has started; never ready before.
async fn next_ack(
    acks: &mut Option<tonic::Streaming<pb::FrameAck>>,
) -> Option<std::result::Result<pb::FrameAck, tonic::Status>> {
    match acks {
        Some(acks) => acks.next().await,
        None => std::future::pending().await,
    }
}

/// Matches an acknowledgement to the oldest frame in flight (acks come in order).
fn match_ack(in_flight: &mut VecDeque<InFlight>, msg: pb::FrameAck) -> Result<Ack> {
    let Some(frame) = in_flight.pop_front() else {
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
    Ok(Ack {
        duplicate: msg.duplicate,
        sensor_id: msg.sensor_id,
        sequence: msg.sequence,
        points_sent: frame.points,
        points_used: msg.points_used,
        points_skipped: msg.points_skipped,
        apply_time_s: msg.apply_time_s,
        map_version: msg.map_version,
        latency: frame.sent_at.elapsed(),
    })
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
