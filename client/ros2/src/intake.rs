//! Clouds and tf in: each cloud waits (up to `tf_timeout`) for its transform into the fixed
//! frame at its stamp, then goes to the server as a posed frame.
//!
//! tf2's rules, as [`LiveTf`] keeps them: interpolation between the samples around the
//! stamp, no extrapolation, `/tf_static` links at all times, a 10 s cache, and a stamp of 0
//! meaning the latest time every link knows. A cloud whose
//! lookup fails is retried as tf arrives and every 10 ms, in arrival order, and dropped
//! with a warning naming the lookup's last error once it has waited `tf_timeout`; a
//! transform that can never be a pose (a NaN or zero quaternion, a tf loop) drops it at
//! once. Clouds that resolve go on in the order they resolve.

use std::collections::VecDeque;
use std::sync::mpsc::{SyncSender, TrySendError};
use std::sync::Arc;
use std::time::{Duration, Instant, SystemTime};

use canopy_client::recording::rosbag::{DecodedCloud, LiveTf};
use canopy_client::recording::Frame;
use tracing::warn;

use crate::metrics::{Dropped, Metrics};

/// How often clouds waiting for tf are tried again.
pub(crate) const RETRY: Duration = Duration::from_millis(10);

/// A cloud on its way to the server.
#[derive(Debug)]
pub(crate) struct Outgoing {
    pub(crate) frame: Frame,
    /// When it was published (its DDS source timestamp), or else received.
    pub(crate) published: SystemTime,
}

#[derive(Debug)]
struct Waiting {
    seq: u64,
    cloud: DecodedCloud,
    published: SystemTime,
    arrived: Instant,
}

/// The clouds waiting for tf, and the buffer they wait on.
#[derive(Debug)]
pub(crate) struct Intake {
    pub(crate) tf: LiveTf,
    fixed_frame: String,
    timeout: Duration,
    max_points: usize,
    waiting: VecDeque<Waiting>,
    to_server: SyncSender<Outgoing>,
    metrics: Arc<Metrics>,
}

/// Whether a lookup error can only get worse with time (no more tf will mend it).
fn hopeless(error: &str) -> bool {
    error.contains("non-finite") || error.contains("tf loop")
}

impl Intake {
    pub(crate) fn new(
        fixed_frame: String,
        timeout: Duration,
        max_points: usize,
        to_server: SyncSender<Outgoing>,
        metrics: Arc<Metrics>,
    ) -> Intake {
        Intake {
            tf: LiveTf::default(),
            fixed_frame,
            timeout,
            max_points,
            waiting: VecDeque::new(),
            to_server,
            metrics,
        }
    }

    /// Decoded cloud `seq` (its number among the clouds received), published at
    /// `published`: posed now or later.
    pub(crate) fn cloud(&mut self, seq: u64, cloud: DecodedCloud, published: SystemTime) {
        let points = cloud.points.points_sensor.len();
        if points > self.max_points {
            warn!(
                "cloud {seq} dropped: {points} points, over max_points {}",
                self.max_points
            );
            self.metrics.count_drop(Dropped::TooBig);
            return;
        }
        self.metrics
            .points_nonfinite
            .fetch_add(cloud.points.nonfinite, std::sync::atomic::Ordering::Relaxed);
        self.waiting.push_back(Waiting {
            seq,
            cloud,
            published,
            arrived: Instant::now(),
        });
        self.resolve();
    }

    /// Clouds waiting for tf.
    pub(crate) fn waiting(&self) -> usize {
        self.waiting.len()
    }

    /// Tries every waiting cloud: sends those with a pose, drops those past hope or time.
    pub(crate) fn resolve(&mut self) {
        let mut still = VecDeque::with_capacity(self.waiting.len());
        while let Some(w) = self.waiting.pop_front() {
            let stamp = w.cloud.stamp_ns;
            match self.tf.pose(&self.fixed_frame, &w.cloud.frame_id, stamp) {
                Ok(pose) => self.send(Outgoing {
                    frame: Frame {
                        seq: w.seq,
                        pose,
                        points_sensor: w.cloud.points.points_sensor,
                    },
                    published: w.published,
                }),
                Err(e) if hopeless(&e) => {
                    warn!(
                        "cloud {} dropped: its transform {:?} -> {:?} at {stamp} ns is not a \
                         pose: {e}",
                        w.seq, w.cloud.frame_id, self.fixed_frame
                    );
                    self.metrics.count_drop(Dropped::BadTransform);
                }
                Err(e) if w.arrived.elapsed() >= self.timeout => {
                    warn!(
                        "cloud {} dropped: no transform {:?} -> {:?} at {stamp} ns within {} ms: \
                         {e}",
                        w.seq,
                        w.cloud.frame_id,
                        self.fixed_frame,
                        self.timeout.as_millis()
                    );
                    self.metrics.count_drop(Dropped::NoTransform);
                }
                Err(_) => still.push_back(w),
            }
        }
        self.waiting = still;
    }

    fn send(&self, out: Outgoing) {
        let seq = out.frame.seq;
        match self.to_server.try_send(out) {
            Ok(()) => {}
            Err(TrySendError::Full(_)) => {
                warn!("cloud {seq} dropped: the server is behind and its queue is full");
                self.metrics.count_drop(Dropped::QueueFull);
            }
            Err(TrySendError::Disconnected(_)) => {
                warn!("cloud {seq} dropped: the node is stopping");
            }
        }
    }
}
