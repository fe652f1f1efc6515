//! What a reader left out of a recording without stopping: counted per reason, with the
//! first example of each.

use std::fmt;
use std::sync::{Arc, Mutex, PoisonError};

/// Why a message or a point was left out.
#[non_exhaustive]
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum SkipReason {
    /// A point-cloud message that does not decode as its type (CDR).
    CloudUndecodable,
    /// A point cloud whose fields or steps disagree with each other or its data length.
    CloudLayout,
    /// A point cloud whose sensor pose cannot be found (a missing tf link, a stamp outside
    /// the dynamic transforms, a non-finite quaternion, a tf loop).
    CloudNoTransform,
    /// A tf or odometry message that does not decode as its type.
    TfUndecodable,
    /// A transform that the tf tree refuses (a second parent for a frame, a self link, ..).
    TfRefused,
}

impl SkipReason {
    /// A short description, as the summary prints it.
    #[must_use]
    pub fn describe(self) -> &'static str {
        match self {
            SkipReason::CloudUndecodable => "clouds that do not decode",
            SkipReason::CloudLayout => "clouds whose fields or steps disagree with their data",
            SkipReason::CloudNoTransform => "clouds without a transform to the fixed frame",
            SkipReason::TfUndecodable => "tf or odometry messages that do not decode",
            SkipReason::TfRefused => "transforms the tf tree refused",
        }
    }

    /// Whether the reason drops a whole frame (point cloud).
    #[must_use]
    pub fn drops_a_frame(self) -> bool {
        matches!(
            self,
            SkipReason::CloudUndecodable | SkipReason::CloudLayout | SkipReason::CloudNoTransform
        )
    }
}

/// How often one reason occurred, and its first occurrence.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SkipCount {
    /// The reason.
    pub reason: SkipReason,
    /// How many messages it left out.
    pub count: u64,
    /// The first one, naming the message (its 0-based index on its topic) and the topic.
    pub first: String,
}

/// Everything a reader left out so far.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct SkipSummary {
    /// One entry per reason that occurred, in [`SkipReason`] order.
    pub counts: Vec<SkipCount>,
    /// Points left out for a NaN or infinite coordinate, over all frames read.
    pub nonfinite_points: u64,
}

impl SkipSummary {
    /// Whether nothing was left out.
    #[must_use]
    pub fn is_empty(&self) -> bool {
        self.counts.is_empty() && self.nonfinite_points == 0
    }

    /// Frames (point clouds) left out, over all reasons.
    #[must_use]
    pub fn frames_skipped(&self) -> u64 {
        self.counts
            .iter()
            .filter(|c| c.reason.drops_a_frame())
            .map(|c| c.count)
            .sum()
    }
}

impl fmt::Display for SkipSummary {
    /// `skipped N frames; M non-finite points left out`, then one line per reason with its
    /// first example.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "skipped {} frames; {} non-finite points left out",
            self.frames_skipped(),
            self.nonfinite_points
        )?;
        for c in &self.counts {
            write!(
                f,
                "\n  {} {}; first: {}",
                c.count,
                c.reason.describe(),
                c.first
            )?;
        }
        Ok(())
    }
}

/// A shared, growing [`SkipSummary`]: the reader adds to it while it is iterated, and a
/// clone taken before (see [`Recording::skips`](super::Recording::skips)) reads it after the
/// recording was handed to a consumer.
#[derive(Debug, Clone, Default)]
pub struct Skips(Arc<Mutex<SkipSummary>>);

impl Skips {
    /// What was left out so far.
    #[must_use]
    pub fn summary(&self) -> SkipSummary {
        self.0
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .clone()
    }

    /// Counts one message left out for `reason`; `example` describes it (kept for the first
    /// of each reason).
    #[cfg_attr(not(feature = "rosbag"), allow(dead_code))]
    pub(crate) fn record(&self, reason: SkipReason, example: impl FnOnce() -> String) {
        let mut s = self.0.lock().unwrap_or_else(PoisonError::into_inner);
        match s.counts.iter_mut().find(|c| c.reason == reason) {
            Some(c) => c.count += 1,
            None => {
                s.counts.push(SkipCount {
                    reason,
                    count: 1,
                    first: example(),
                });
                s.counts.sort_by_key(|c| c.reason);
            }
        }
    }

    /// Counts `n` points left out for a non-finite coordinate.
    #[cfg_attr(not(feature = "rosbag"), allow(dead_code))]
    pub(crate) fn nonfinite(&self, n: u64) {
        if n > 0 {
            self.0
                .lock()
                .unwrap_or_else(PoisonError::into_inner)
                .nonfinite_points += n;
        }
    }
}
