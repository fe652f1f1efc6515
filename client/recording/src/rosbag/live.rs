//! The same decoding and tf rules for live topics (the `canopy-ros2` node): a point cloud
//! decoded straight from a DDS sample ([`CloudSeed`]), and a tf buffer fed message by
//! message ([`LiveTf`]).
//!
//! [`LiveTf`] is the bag reader's tf tree with tf2's memory: each dynamic link keeps the
//! samples within [`TF_CACHE`] of its newest one (tf2's default cache time), so that a node
//! running for days holds seconds of tf, not days. Lookups follow the bag reader's rules
//! (the module docs of [`super`]): static links hold at all times, dynamic ones are
//! interpolated between the samples around the stamp and never extrapolated.

use std::sync::Arc;
use std::time::Duration;

use serde::de::{Deserialize as _, DeserializeSeed, Deserializer};

use super::tf::{Kind, Origin, TfBuffer};
use super::{cloud, msg, pose_f32, DecodedCloud, MessageError, TfMessage};
use crate::Pose;

/// How long a dynamic tf link remembers its samples, before its newest one (tf2's default
/// cache time).
pub const TF_CACHE: Duration = Duration::from_secs(10);

/// Decodes a `sensor_msgs/msg/PointCloud2` from any serde deserializer of its CDR (as
/// `ros2-client`'s `Subscription::async_stream_seed` hands one over), borrowing the data
/// buffer while the points are read out: the value is the decoded cloud, or why its fields
/// and steps disagree with its data (a truncated buffer, no float x, y or z, ..). A message
/// whose CDR itself does not decode is the deserializer's error.
#[derive(Debug, Clone, Copy, Default)]
pub struct CloudSeed;

impl<'de> DeserializeSeed<'de> for CloudSeed {
    type Value = Result<DecodedCloud, MessageError>;

    fn deserialize<D: Deserializer<'de>>(self, deserializer: D) -> Result<Self::Value, D::Error> {
        let cloud = msg::PointCloud2::deserialize(deserializer)?;
        Ok(cloud::decode_points(&cloud)
            .map(|points| DecodedCloud {
                frame_id: cloud.header.frame_id.clone(),
                stamp_ns: cloud.header.stamp.as_nanos(),
                points,
            })
            .map_err(MessageError))
    }
}

/// A tf buffer fed by `/tf` and `/tf_static` messages as they arrive.
#[derive(Debug)]
pub struct LiveTf {
    tf: TfBuffer,
    cache_ns: i64,
    tf_topic: Arc<str>,
    static_topic: Arc<str>,
}

impl Default for LiveTf {
    fn default() -> Self {
        LiveTf::new(TF_CACHE)
    }
}

impl LiveTf {
    /// An empty buffer whose dynamic links remember `cache` before their newest sample.
    #[must_use]
    pub fn new(cache: Duration) -> LiveTf {
        LiveTf {
            tf: TfBuffer::default(),
            cache_ns: i64::try_from(cache.as_nanos()).unwrap_or(i64::MAX),
            tf_topic: Arc::from("/tf"),
            static_topic: Arc::from("/tf_static"),
        }
    }

    /// Adds the transforms of message `index` of `/tf` (or of `/tf_static`, whose links hold
    /// at all times), and forgets the samples that fell out of the cache. Returns why each
    /// refused transform was refused (empty frame ids, a frame linked to itself, a second
    /// parent for a frame, a link both static and dynamic); the others are kept.
    pub fn absorb(&mut self, message: &TfMessage, is_static: bool, index: u64) -> Vec<String> {
        let (kind, topic) = if is_static {
            (Kind::Static, &self.static_topic)
        } else {
            (Kind::Dynamic, &self.tf_topic)
        };
        let origin = Origin {
            topic: topic.clone(),
            index,
        };
        let mut refused = Vec::new();
        for t in &message.transforms {
            if let Err(e) =
                self.tf
                    .insert_ros(&t.header, &t.child_frame_id, &t.transform, kind, &origin)
            {
                refused.push(format!("{origin}: {e}"));
            }
        }
        if !is_static {
            self.tf.prune(self.cache_ns);
        }
        refused
    }

    /// The pose of frame `source` in frame `target` at `stamp_ns` (nanoseconds since the
    /// epoch), as the bag reader poses a cloud: f64 along the tree, rounded to f32 at the end.
    /// A stamp of 0 means the latest time known to every link between the two, as in tf2.
    ///
    /// # Errors
    /// Why there is none (yet): a frame not in the tree, frames in different trees, a stamp
    /// outside a dynamic link's samples, a non-finite or zero quaternion, a tf loop.
    pub fn pose(&self, target: &str, source: &str, stamp_ns: i64) -> Result<Pose, String> {
        // tf2's time 0: the latest time every link between the frames knows.
        let stamp_ns = match stamp_ns {
            0 => self.tf.latest_common(target, source).unwrap_or(0),
            s => s,
        };
        self.tf
            .lookup(target, source, stamp_ns)
            .map(|iso| pose_f32(&iso))
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::rosbag::msg::{Header, Quaternion, Time, Transform, TransformStamped, Vector3};
    use byteorder::{BigEndian, LittleEndian};
    use cdr_encoding::CdrDeserializer;

    fn link(parent: &str, child: &str, ns: i64, x: f64) -> TransformStamped {
        TransformStamped {
            header: Header {
                stamp: Time {
                    sec: i32::try_from(ns / 1_000_000_000).unwrap(),
                    nanosec: u32::try_from(ns % 1_000_000_000).unwrap(),
                },
                frame_id: parent.to_owned(),
            },
            child_frame_id: child.to_owned(),
            transform: Transform {
                translation: Vector3 { x, y: 0.0, z: 0.0 },
                rotation: Quaternion {
                    x: 0.0,
                    y: 0.0,
                    z: 0.0,
                    w: 1.0,
                },
            },
        }
    }

    fn message(t: TransformStamped) -> TfMessage {
        TfMessage {
            transforms: vec![t],
        }
    }

    #[test]
    fn out_of_order_samples_interpolate_and_old_ones_are_forgotten() {
        let mut tf = LiveTf::new(Duration::from_secs(2));
        let fixed = message(link("base", "lidar", 0, 0.5));
        assert!(tf.absorb(&fixed, true, 0).is_empty());
        // Samples 1 s apart at x = seconds, the second one late.
        for (i, s) in [1i64, 3, 2].into_iter().enumerate() {
            let m = message(link("odom", "base", s * 1_000_000_000, s as f64));
            assert!(tf.absorb(&m, false, i as u64).is_empty());
        }
        let p = tf.pose("odom", "lidar", 2_500_000_000).unwrap();
        assert!((p.translation_m[0] - 3.0).abs() < 1e-6, "{p:?}");
        // Not extrapolated.
        let e = tf.pose("odom", "lidar", 3_500_000_000).unwrap_err();
        assert!(e.contains("outside"), "{e}");
        // 1 s is still within 2 s of the newest (3 s); after a sample at 4 s it is not.
        assert!(tf.pose("odom", "lidar", 1_000_000_000).is_ok());
        tf.absorb(&message(link("odom", "base", 4_000_000_000, 4.0)), false, 3);
        let e = tf.pose("odom", "lidar", 1_500_000_000).unwrap_err();
        assert!(e.contains("outside"), "{e}");
        // Time 0: the newest sample, 4 s.
        let p = tf.pose("odom", "lidar", 0).unwrap();
        assert!((p.translation_m[0] - 4.5).abs() < 1e-6, "{p:?}");
        // The static link still holds, at any stamp.
        assert!(tf.pose("base", "lidar", 0).is_ok());
        assert!(tf.pose("base", "lidar", i64::MAX).is_ok());
    }

    #[test]
    fn refused_transforms_say_why_and_the_rest_are_kept() {
        let mut tf = LiveTf::default();
        let mut m = message(link("odom", "odom", 1, 0.0));
        m.transforms.push(link("odom", "base", 1, 1.0));
        let refused = tf.absorb(&m, false, 7);
        assert_eq!(refused.len(), 1, "{refused:?}");
        assert!(refused[0].contains("message 7 on /tf"), "{refused:?}");
        assert!(refused[0].contains("itself"), "{refused:?}");
        assert!(tf.pose("odom", "base", 1).is_ok());
    }

    #[test]
    fn the_seed_decodes_a_cloud_and_reports_a_bad_layout() {
        let points = [[1.0, 2.0, 3.0], [f32::NAN, 0.0, 0.0]];
        for big in [false, true] {
            let bytes = crate::rosbag::tests::cloud_msg("lidar", 5, &points, big);
            let body = bytes.get(4..).unwrap();
            let cloud = if big {
                CloudSeed.deserialize(&mut CdrDeserializer::<BigEndian>::new(body))
            } else {
                CloudSeed.deserialize(&mut CdrDeserializer::<LittleEndian>::new(body))
            };
            let cloud = cloud.unwrap().unwrap();
            assert_eq!(cloud.points.points_sensor, vec![[1.0, 2.0, 3.0]]);
            assert_eq!(cloud.points.nonfinite, 1);
            assert_eq!((cloud.frame_id.as_str(), cloud.stamp_ns), ("lidar", 5));
        }
        // One point too many for the row: the layout error names the field.
        let mut bytes = crate::rosbag::tests::cloud_msg("lidar", 5, &points, false);
        // The body: stamp (8 bytes), frame id (4 + 6, padded to 20), height (4), then width.
        let width = 4 + 24;
        bytes[width] = 3;
        let body = bytes.get(4..).unwrap();
        let cloud = CloudSeed.deserialize(&mut CdrDeserializer::<LittleEndian>::new(body));
        let e = cloud.unwrap().unwrap_err().to_string();
        assert!(e.contains("width 3"), "{e}");
    }
}
